"""Adapters that put a :class:`netem.Link` between a node and its transport.

The emulation sits in the *sending* node (egress, as netem does): the coordinator owns the
downlinks ``<agent>/down``, each agent its uplink ``<agent>/up``. Both draw from streams
spawned from ``(seed, link name)``, so a given seed gives every message the same fate
in-process and across processes. Which sender a node gets is its clock's choice
(:meth:`cmda.node.clock.Clock.link_sender`); both have one interface,
``send(data, step, at) -> bool``, ``finish(at)``, ``counters()``:

* :class:`LockstepSender` (virtual time ``t = step * dt``): the fate of each message is
  decided at send time and an :class:`cmda.wire.messages.Envelope` carrying the virtual arrival
  times of the surviving copies is *always* published, so that the receiver can advance
  deterministically; the receiver holds the payload until its virtual clock reaches the
  arrival time, and gets nothing but the fact of the step for a lost message.
* :class:`RealtimeSender` (monotonic time since the node started): a dispatcher thread
  publishes each surviving copy when it is due; lost copies are never sent.
"""

from __future__ import annotations

import threading
import time
from typing import Callable

import numpy as np

from cmda.wire import codec
from cmda.wire.messages import Envelope, Header, LinkTelemetry
from netem.link import Link
from netem.trace import ReplayLink, save_trace

Publish = Callable[[bytes], None]
MakeHeader = Callable[[int], Header]


def link_telemetry(header, sender):
    """A :class:`cmda.wire.messages.LinkTelemetry` from a sender's cheap counters."""
    b = sender.link.brief()
    return LinkTelemetry(header, sender.name, b["sent"], b["delivered"], b["dropped"], b["duplicated"], b["in_flight"],
                         b["loss_rate"], b["last_delay"] * 1e3)


def trace_path(directory, name: str):
    """Where a node saves (and a replay reads) the realised trace of link ``name``."""
    from pathlib import Path

    return Path(directory) / f"link-{name.replace('/', '-')}.json.gz"


def _replay(replay_dir, name: str):
    path = trace_path(replay_dir, name)
    if not path.exists():
        raise FileNotFoundError(f"--replay-links: expected a recorded trace {str(path)!r}, got no file")
    return ReplayLink.from_file(path, name=name)


def agent_uplink(exp, agent_id: str, replay_dir=None):
    """The agent's uplink ``<agent>/up`` from the scenario's ``links:`` (None without one), or
    the recorded trace of an earlier run when ``replay_dir`` is given."""
    spec = exp.agent(agent_id)
    if spec.links is None:
        return None
    if replay_dir is not None:
        return _replay(replay_dir, f"{agent_id}/up")
    return Link(spec.links[0], exp.seed, f"{agent_id}/up")


def coordinator_downlinks(exp, replay_dir=None) -> dict:
    """The coordinator's downlinks ``<agent>/down`` for every agent (empty without ``links:``)."""
    if not exp.has_links:
        return {}
    if replay_dir is not None:
        return {a.id: _replay(replay_dir, f"{a.id}/down") for a in exp.agents}
    return {a.id: Link(a.links[1], exp.seed, f"{a.id}/down") for a in exp.agents if a.links is not None}


def save_traces(directory, senders) -> None:
    for snd in senders:
        if snd is not None:
            save_trace(trace_path(directory, snd.name), snd.link)


class LockstepSender:
    """Virtual time: the fate is decided at send time and an Envelope is always published."""

    def __init__(self, link: Link, publish: Publish, header: MakeHeader):
        self.link, self.publish, self.header = link, publish, header
        self._last_now = 0.0

    @property
    def name(self) -> str:
        return self.link.name

    def fate(self, data: bytes, now: float, step: int) -> np.ndarray:
        """Send one message at virtual time ``now``; return the arrival times of the copies that survive."""
        now = max(now, self._last_now)
        self._last_now = now
        n = len(self.link.trace)
        self.link.send(data, now, size=len(data), step=step)
        times = sorted(r.deliver_at for r in self.link.trace[n:] if r.fate == "delivered")
        self.link.poll(now)  # virtual-time bookkeeping: copies due by now count as delivered
        return np.asarray(times, dtype=float)

    def send(self, data: bytes, step: int, at: float) -> bool:
        """Decide the fate of ``data`` sent at virtual time ``at`` and publish its Envelope; True: the
        link's counters already hold this message's fate."""
        arrivals = self.fate(data, at, step)
        self.publish(codec.encode(Envelope(self.header(step), self.name, arrivals, data if arrivals.size else b"")))
        return True

    def finish(self, at: float) -> None:
        """At the end of the run: copies due by ``at`` are delivered, the rest stay in flight."""
        self.link.poll(max(at, self._last_now))

    def counters(self) -> dict:
        return self.link.counters()


class RealtimeSender:
    """Monotonic time: a dispatcher thread publishes each surviving copy when it is due."""

    def __init__(self, link: Link, publish: Publish, monotonic: Callable[[], float] = time.perf_counter):
        self.link, self.publish, self._monotonic = link, publish, monotonic
        self.t0 = monotonic()
        self._cv = threading.Condition()
        self._stop = False
        self._thread = threading.Thread(target=self._loop, name=f"netem-{link.name}", daemon=True)
        self._thread.start()

    @property
    def name(self) -> str:
        return self.link.name

    def now(self) -> float:
        return self._monotonic() - self.t0

    def send(self, data: bytes, step: int, at: float | None = None) -> bool:
        """Hand ``data`` to the link at the sender's own monotonic time (``at`` is not used); False: the
        fate is decided later, by the dispatcher."""
        with self._cv:
            self.link.send(data, self.now(), size=len(data), step=step)
            self._cv.notify()
        return False

    def _loop(self) -> None:
        while True:
            with self._cv:
                if self._stop:
                    return
                due = self.link.next_due()
                wait = None if due is None else max(0.0, due - self.now())
                if wait is None or wait > 0:
                    self._cv.wait(timeout=wait if wait is not None else 0.5)
                ready = self.link.poll(self.now())
            for d in ready:
                self.publish(d.payload)  # outside the lock: publishing may block briefly

    def finish(self, at: float | None = None) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify()
        self._thread.join(2.0)

    def counters(self) -> dict:
        return self.link.counters()
