"""One directed, emulated link in virtual time (pure and deterministic: no I/O, threads, clocks).

Per ``send`` (netem enqueue order, see docs/_netem_notes.md):

1. duplicate draw (duplicate stream; originals only, a copy is never duplicated again);
2. loss draw (loss stream): per message (``clock: message``) or the cached fate of the control
   step (``clock: step``; the chain is advanced once per step, through skipped steps too);
3. outage check (deterministic, after the draws so outages never shift the random streams);
4. netem count rule: lost + duplicated => exactly one copy survives (the copy, no new loss
   draw); not lost + duplicated => the copy re-enters with its own loss draw (the chain's
   next-packet loss probability, no advance) and its own reorder/delay draws -- all copy draws
   come from the duplicate stream so duplication never changes the originals' draws;
5. reorder/gap: after gap-1 normally delayed messages, with probability P the message goes out
   immediately (deliver_at = now) and the counter restarts;
6. delay, then rate: deliver_at = max(now + delay, last) + tx_time; without a rate
   ``order: fifo`` uses deliver_at = max(now + delay, last) and ``order: reorder`` leaves
   now + delay (jitter may reorder).  ``last`` is the latest deliver_at of a normally scheduled
   message.

Fates are decided at send time; ``poll(now)`` hands out due messages in deliver_at order
(stable for ties).
"""

from __future__ import annotations

import hashlib
import heapq
import math
from collections import Counter
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from .config import DelayConfig, LinkConfig, LinksConfig, RateConfig, ReorderConfig
from .delay import DelaySampler
from .loss import LossModel, UniformStream, make_loss_model

__all__ = [
    "Delivery",
    "TraceRecord",
    "Link",
    "stable_hash",
    "link_seed_sequence",
    "links_for_agent",
    "tx_time",
    "STREAMS",
]

#: order of the SeedSequence children of a link
STREAMS = ("loss", "delay", "duplicate", "reorder")


def stable_hash(name: str) -> int:
    """64-bit, process-independent hash of a link name (blake2b; never Python's salted hash())."""
    return int.from_bytes(hashlib.blake2b(name.encode("utf-8"), digest_size=8).digest(), "little")


def link_seed_sequence(seed: int, name: str) -> np.random.SeedSequence:
    return np.random.SeedSequence(seed, spawn_key=(stable_hash(name),))


def tx_time(size: int, rate: RateConfig) -> float:
    """Serialisation time in seconds (0 without a rate)."""
    if rate.bytes_per_s is None:
        return 0.0
    wire = size + rate.overhead_bytes
    if rate.cell_size:
        wire = math.ceil(wire / rate.cell_size) * (rate.cell_size + rate.cell_overhead)
    return max(0, wire) / rate.bytes_per_s


@dataclass(frozen=True, slots=True)
class Delivery:
    payload: object
    sent_at: float
    deliver_at: float
    seq: int
    duplicate: bool = False


@dataclass(frozen=True, slots=True)
class TraceRecord:
    """One copy of one message.  fate: "delivered" (scheduled for deliver_at) or "dropped".
    reason: "" | "reorder" (sent immediately by the gap rule) for delivered copies,
    "loss" | "outage" for dropped ones.  duplicate: this is the extra copy."""

    seq: int
    sent_at: float
    step: int | None
    fate: str
    deliver_at: float | None
    reason: str
    duplicate: bool = False
    size: int = 0


class _LinkCore:
    """Queue, poll, counters and trace shared by Link and ReplayLink."""

    def __init__(self, name: str, record_trace: bool = True) -> None:
        self.name = name
        self._heap: list[tuple[float, int, int, bool, float, object]] = []
        self._order = 0
        self._seq = 0
        self._sent = self._duplicated = self._delivered = self._dropped = 0
        self._gap_reordered = 0
        self._inversions = 0
        self._max_seq_delivered = -1
        self._orig_dropped = 0
        self._run = 0
        self._bursts: Counter[int] = Counter()
        self._drop_reasons: Counter[str] = Counter()
        self._delays: list[float] = []
        self._trace: list[TraceRecord] | None = [] if record_trace else None
        self._last_now = -math.inf

    # ---------------------------------------------------------------- helpers
    def _check_now(self, now: float) -> float:
        now = float(now)
        if not math.isfinite(now):
            raise ValueError(f"expected finite now, got {now!r}")
        if now < self._last_now:
            raise ValueError(f"expected non-decreasing send times, got now={now!r} < {self._last_now!r}")
        self._last_now = now
        return now

    def _note_original(self, dropped: bool) -> None:
        if dropped:
            self._orig_dropped += 1
            self._run += 1
        elif self._run:
            self._bursts[self._run] += 1
            self._run = 0

    def _drop(self, seq: int, now: float, step: int | None, size: int, dup: bool, reason: str) -> None:
        self._dropped += 1
        self._drop_reasons[reason] += 1
        if self._trace is not None:
            self._trace.append(TraceRecord(seq, now, step, "dropped", None, reason, dup, size))

    def _schedule(
        self, payload: object, seq: int, now: float, step: int | None, size: int, dup: bool, tts: float, reason: str
    ) -> None:
        heapq.heappush(self._heap, (tts, self._order, seq, dup, now, payload))
        self._order += 1
        if self._trace is not None:
            self._trace.append(TraceRecord(seq, now, step, "delivered", tts, reason, dup, size))

    # ---------------------------------------------------------------- public
    def poll(self, now: float) -> list[Delivery]:
        """Messages with deliver_at <= now, in deliver_at order (send order for ties)."""
        out: list[Delivery] = []
        heap = self._heap
        while heap and heap[0][0] <= now:
            tts, _, seq, dup, sent_at, payload = heapq.heappop(heap)
            out.append(Delivery(payload, sent_at, tts, seq, dup))
            self._delays.append(tts - sent_at)
            if seq < self._max_seq_delivered:
                self._inversions += 1
            else:
                self._max_seq_delivered = seq
        self._delivered += len(out)
        return out

    def next_due(self) -> float | None:
        return self._heap[0][0] if self._heap else None

    @property
    def in_flight(self) -> int:
        return len(self._heap)

    @property
    def trace(self) -> list[TraceRecord]:
        return [] if self._trace is None else self._trace

    def brief(self) -> dict[str, float]:
        """Cheap per-step summary (for telemetry): counts, realised loss rate, last delay [s]."""
        return {"sent": self._sent, "delivered": self._delivered, "dropped": self._dropped,
                "duplicated": self._duplicated, "in_flight": len(self._heap),
                "loss_rate": self._orig_dropped / self._sent if self._sent else 0.0,
                "last_delay": self._delays[-1] if self._delays else math.nan}

    def counters(self, bins: int = 20) -> dict[str, Any]:
        """Statistics; ``sent + duplicated == delivered + dropped + in_flight`` always holds.

        realised_loss_rate / burst stats are over *original* messages (a message counts as
        lost when its original copy was dropped); reordered counts deliveries whose seq is below
        one already delivered; gap_reordered counts messages sent immediately by the gap rule.
        """
        bursts = Counter(self._bursts)
        if self._run:
            bursts[self._run] += 1
        n_b = sum(bursts.values())
        d = np.asarray(self._delays, dtype=float)
        if d.size:
            lo, hi = float(d.min()), float(d.max())
            min_width = bins * 4 * float(np.spacing(max(abs(lo), abs(hi), 1.0)))
            if hi - lo < min_width:  # (near-)constant delays: one tiny range instead of an error
                hi = lo + min_width
            counts, edges = np.histogram(d, bins=bins, range=(lo, hi))
            hist = {"edges": edges.tolist(), "counts": counts.tolist()}
            mean, p50, p99 = float(d.mean()), float(np.percentile(d, 50)), float(np.percentile(d, 99))
        else:
            hist = {"edges": [], "counts": []}
            mean = p50 = p99 = math.nan
        return {
            "sent": self._sent,
            "delivered": self._delivered,
            "dropped": self._dropped,
            "duplicated": self._duplicated,
            "reordered": self._inversions,
            "gap_reordered": self._gap_reordered,
            "in_flight": len(self._heap),
            "dropped_by_reason": dict(self._drop_reasons),
            "realised_loss_rate": self._orig_dropped / self._sent if self._sent else math.nan,
            "mean_burst": (sum(k * v for k, v in bursts.items()) / n_b) if n_b else math.nan,
            "burst_lengths": dict(sorted(bursts.items())),
            "delay_hist": hist,
            "delay_mean": mean,
            "delay_p50": p50,
            "delay_p99": p99,
        }


class _Phase:
    """The currently active (schedule-dependent) impairment parameters."""

    __slots__ = ("delay_cfg", "delay", "duplicate", "reorder", "rate")

    def __init__(self, delay: DelayConfig, duplicate: float, reorder: ReorderConfig, rate: RateConfig) -> None:
        self.delay_cfg = delay
        self.delay = DelaySampler(delay)
        self.duplicate = duplicate
        self.reorder = reorder
        self.rate = rate


class Link(_LinkCore):
    """One directed link, e.g. ``Link(cfg, seed=7, name="a1/up")``.

    Random streams: ``SeedSequence(seed, spawn_key=(stable_hash(name),)).spawn(4)`` ->
    loss, delay, duplicate, reorder (``STREAMS``).
    """

    def __init__(self, config: LinkConfig, seed: int, name: str, *, record_trace: bool = True) -> None:
        super().__init__(name, record_trace)
        self.config = config
        self.seed = int(seed)
        children = link_seed_sequence(self.seed, name).spawn(len(STREAMS))
        self._u = {k: UniformStream(np.random.default_rng(s)) for k, s in zip(STREAMS, children)}
        self._u_loss = self._u["loss"]
        self._u_delay = self._u["delay"]
        self._u_dup = self._u["duplicate"]
        self._u_reorder = self._u["reorder"]
        self.loss_model: LossModel = make_loss_model(config.loss)
        self._phase = _Phase(config.delay, config.duplicate, config.reorder, config.rate)
        self._schedule_entries = list(config.schedule)
        self._sched_i = 0
        self._outages = [(o.start, o.end) for o in config.outages]
        self._step_clock = config.clock == "step"
        self._loss_step = -1
        self._step_lost = False
        self._counter = 0  # netem reorder counter
        self._last_tts = -math.inf

    # ---------------------------------------------------------------- schedule / clocks
    def _apply_schedule(self, now: float) -> None:
        entries = self._schedule_entries
        while self._sched_i < len(entries) and entries[self._sched_i].at <= now:
            e = entries[self._sched_i]
            self._sched_i += 1
            ph = self._phase
            if e.loss is not None:
                self.loss_model = make_loss_model(e.loss)
            self._phase = _Phase(
                e.delay if e.delay is not None else ph.delay_cfg,
                e.duplicate if e.duplicate is not None else ph.duplicate,
                e.reorder if e.reorder is not None else ph.reorder,
                e.rate if e.rate is not None else ph.rate,
            )

    def _advance_to(self, step: int) -> None:
        if step < self._loss_step:
            raise ValueError(f"expected non-decreasing step, got step={step!r} < {self._loss_step!r}")
        lost, u = self.loss_model.lost, self._u_loss
        while self._loss_step < step:
            self._loss_step += 1
            self._step_lost = lost(u)

    def tick(self, now: float, step: int | None = None) -> None:
        """Advance without sending: apply the schedule up to ``now`` and, with ``clock: step``,
        advance the loss chain to ``step``.  Calling this once per control step makes the
        per-step loss pattern independent of when messages are sent (exact CRN with schedules)."""
        now = self._check_now(now)
        self._apply_schedule(now)
        if self._step_clock and step is not None:
            self._advance_to(int(step))

    def in_outage(self, t: float) -> bool:
        return any(a <= t < b for a, b in self._outages)

    # ---------------------------------------------------------------- send
    def send(self, payload: object, now: float, *, size: int = 0, step: int | None = None) -> None:
        now = self._check_now(now)
        self._apply_schedule(now)
        seq = self._seq
        self._seq += 1
        self._sent += 1
        ph = self._phase

        dup = ph.duplicate > 0.0 and self._u_dup() < ph.duplicate
        if self._step_clock:
            if step is None:
                raise ValueError(f"link {self.name!r} has clock 'step': expected step=<int>, got None")
            self._advance_to(int(step))
            lost = self._step_lost
        else:
            lost = self.loss_model.lost(self._u_loss)
        outage = self.in_outage(now)
        if dup:
            self._duplicated += 1

        if lost or outage:
            self._note_original(True)
            self._drop(seq, now, step, size, False, "outage" if outage else "loss")
            if dup:
                if outage or self._step_clock:  # a blackout / erased control step takes every copy
                    self._drop(seq, now, step, size, True, "outage" if outage else "loss")
                else:  # netem: count = 2 - 1 = 1, one copy survives without a further loss draw
                    self._enqueue(payload, seq, now, step, size, True, self._u_dup, self._u_dup)
            return

        self._note_original(False)
        self._enqueue(payload, seq, now, step, size, False, self._u_reorder, self._u_delay)
        if dup:
            # the copy re-enters with its own loss draw; in step clock the step is not erased
            if not self._step_clock and self._u_dup() < self.loss_model.next_loss_probability():
                self._drop(seq, now, step, size, True, "loss")
            else:
                self._enqueue(payload, seq, now, step, size, True, self._u_dup, self._u_dup)

    def _enqueue(
        self,
        payload: object,
        seq: int,
        now: float,
        step: int | None,
        size: int,
        dup: bool,
        u_reorder: Callable[[], float],
        u_delay: Callable[[], float],
    ) -> None:
        ph = self._phase
        ro = ph.reorder
        if ro.probability > 0.0 and self._counter >= ro.gap - 1 and u_reorder() < ro.probability:
            self._counter = 0
            self._gap_reordered += 1
            self._schedule(payload, seq, now, step, size, dup, now, "reorder")
            return
        d = ph.delay.sample(u_delay)
        if ph.rate.bytes_per_s is not None:
            tts = max(now + d, self._last_tts) + tx_time(size, ph.rate)
        else:
            tts = now + d
            if ph.delay_cfg.order == "fifo" and tts < self._last_tts:
                tts = self._last_tts
        if tts > self._last_tts:
            self._last_tts = tts
        self._counter += 1
        self._schedule(payload, seq, now, step, size, dup, tts, "")


def links_for_agent(
    links: LinksConfig, agent_id: str, seed: int, *, record_trace: bool = True
) -> tuple[Link, Link]:
    """(up, down) Links for ``agent_id``, named ``"<agent>/up"`` and ``"<agent>/down"``."""
    up, down = links.resolve(agent_id)
    return (
        Link(up, seed, f"{agent_id}/up", record_trace=record_trace),
        Link(down, seed, f"{agent_id}/down", record_trace=record_trace),
    )
