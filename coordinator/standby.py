"""A coordinator under a lease (issue #26): the active one of a run with hot standbys, or a standby.

:class:`LeasedCoordinator` is a :class:`~coordinator.node.CoordinatorNode` whose transport is wrapped in a
:class:`Gated` one: while it is a standby it receives everything the active one receives (observations,
statuses, liveliness), joins and solves for every agent as if it served them (its controllers stay warm,
its governors are the same: solved from the same join states), but nothing it would send to an agent or an
observer leaves the process; only its lease beats do. The newest command it held back for each agent is
kept. The lease itself is :mod:`coordinator.lease` (pure); this module feeds it the beats
(``cmda/<run>/lease/*``), the coordinator tokens and the time, and acts on what it decides:

* **take over**: the next term, a fresh incarnation if ours was active before (the agents retired it), the
  gate opened, and the held commands re-sent at once under the new term (the agents' newest observations
  have been solved already: the failover costs the detection and one publish, not a solve);
* **stand down** (a higher term heard): the gate closes; a fresh incarnation and token for a later take-over.

What it did is in :meth:`lease_report` (the harness puts it in ``metrics.json``): every take-over with the
wall time it was decided, why, and the time of its first command.

``outages`` (user-space partitions, tests and benchmarks): ``[(what, start, end)]`` with ``what`` an agent id
or ``"lease"``, seconds since the first observation: inside the window this coordinator neither hears nor
sends to that agent (or the other coordinators' beats), as a netem outage on both directions of the link.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

from cmda.transport.base import Transport
from cmda.wire import codec, keys
from cmda.wire.messages import Command, LeaseBeat
from coordinator import lease as lz
from coordinator.node import CoordinatorNode, new_incarnation

LEASE = "__lease__/"      # inbox marker: a lease beat (the payload as received)
CTOKEN = "__ctoken__/"    # inbox marker: a coordinator token appeared (b"1") or went (b"0")


class Gated(Transport):
    """A transport that sends only while ``open`` (lease keys always); the newest held command per agent key."""

    def __init__(self, inner: Transport, run_id: str):
        self.inner, self.name = inner, inner.name
        self.open = False
        self.held: dict[str, bytes] = {}
        self._lease_prefix = f"{keys.ROOT}/{run_id}/lease/"
        self._cmd_prefix = f"{keys.ROOT}/{run_id}/cmd/"
        self.cut: set[str] = set()  # agent ids (and "lease") inside an emulated outage now
        self.sent_after_open = 0
        self.first_command_at: float | None = None  # wall time of the first command after the gate last opened

    def publish(self, key: str, payload: bytes) -> None:
        if key.startswith(self._lease_prefix):
            if "lease" not in self.cut:
                self.inner.publish(key, payload)
            return
        if key.startswith(self._cmd_prefix) and keys.last_chunk(key) in self.cut:
            return
        if self.open:
            self.inner.publish(key, payload)
            if key.startswith(self._cmd_prefix):
                self.sent_after_open += 1
                if self.first_command_at is None:
                    self.first_command_at = time.time()
        elif key.startswith(self._cmd_prefix) and payload[2:3] == bytes([Command.TYPE_ID]):
            self.held[key] = payload

    def subscribe(self, pattern: str, callback: Any) -> Any:
        return self.inner.subscribe(pattern, callback)

    def declare_token(self, key: str) -> Any:
        return self.inner.declare_token(key)

    def watch_liveliness(self, pattern: str, callback: Any) -> Any:
        return self.inner.watch_liveliness(pattern, callback)

    def watch_sessions(self, callback: Any) -> Any:
        return self.inner.watch_sessions(callback)

    def wait_matched(self, key: str, timeout: float, stop: Any = None) -> bool:
        return self.inner.wait_matched(key, timeout, stop)

    def has_subscribers(self, key: str) -> bool:
        return self.open and self.inner.has_subscribers(key)

    def close(self) -> None:
        self.inner.close()


class LeasedCoordinator(CoordinatorNode):
    def __init__(self, exp: Any, transport: Transport, run_id: str, *, standby: bool, name: str = "coordinator",
                 lease_s: float = lz.LEASE_S, outages: list[tuple[str, float, float]] | None = None, **kw: Any):
        gated = Gated(transport, run_id)
        self.gated = gated
        self.name = name
        self.outages = list(outages or [])
        self._t0: float | None = None  # the first observation (outage windows count from it)
        super().__init__(exp, gated, run_id, **kw)
        now = self._monotonic()
        self.lease = lz.start(self.incarnation, active=not standby, now=now, lease_s=lease_s)
        self.term = self.lease.term
        gated.open = not standby
        self._beat_at = 0.0
        self.takeovers: list[dict[str, Any]] = []
        self.standdowns: list[dict[str, Any]] = []
        transport.subscribe(keys.all_leases(run_id), lambda k, p: self.inbox.put((LEASE + keys.last_chunk(k), p)))
        transport.watch_liveliness(keys.all_alive(run_id, keys.COORDINATOR),
                                   lambda k, alive: self.inbox.put((CTOKEN + keys.last_chunk(k),
                                                                    b"1" if alive else b"0")))
        self.log("info", f"{name}: {'standby' if standby else 'active, term 1'} (incarnation {self.incarnation}, "
                         f"lease {lease_s:g} s)")

    @property
    def active(self) -> bool:
        return self.lease.active

    # ----------------------------------------------------------------- the inbox

    def enqueue(self, key: str, payload: bytes) -> None:  # the transport's thread: an emulated outage drops here
        if self.gated.cut and keys.last_chunk(key) in self.gated.cut:
            return
        super().enqueue(key, payload)

    def _turn(self, batch: list[tuple[str, bytes]]) -> None:
        rest = []
        for key, payload in batch:
            if key.startswith(LEASE):
                self.safely(self._on_beat, payload)
            elif key.startswith(CTOKEN):
                self.safely(self._on_ctoken, key[len(CTOKEN):], payload == b"1")
            else:
                rest.append((key, payload))
        if self._t0 is None and any(not k.startswith(("__",)) for k, _ in rest):
            self._t0 = self._monotonic()
        super()._turn(rest)

    def handle(self, key: str, payload: bytes) -> None:  # poll() (in-process driver)
        if key.startswith(LEASE):
            return self._on_beat(payload)
        if key.startswith(CTOKEN):
            return self._on_ctoken(key[len(CTOKEN):], payload == b"1")
        super().handle(key, payload)

    def _on_beat(self, payload: bytes) -> None:
        if "lease" in self.gated.cut:
            return
        b = self.accept(payload, LeaseBeat, max_bytes=256)
        if b is None or not keys.is_incarnation(b.incarnation) or b.term < 0:
            return
        self.lease, ch = lz.on_beat(self.lease, b.incarnation, int(b.term), self._monotonic())
        self._act(ch)

    def _on_ctoken(self, chunk: str, alive: bool) -> None:
        if keys.is_incarnation(chunk):
            self.lease, ch = lz.on_token(self.lease, chunk, alive, self._monotonic())
            self._act(ch)

    def housekeeping(self) -> None:
        super().housekeeping()
        now = self._monotonic()
        if self._t0 is not None and self.outages:
            t = now - self._t0
            self.gated.cut = {w for w, a, b in self.outages if a <= t < b}
        self.lease, ch = lz.on_tick(self.lease, now)
        self._act(ch)
        self.beat()

    def beat(self) -> None:
        """A lease beat, if we hold the lease and the last is BEAT_S old (also called while the process driver
        has not started: waiting for the dashboard)."""
        now = self._monotonic()
        if self.lease.active and now - self._beat_at >= lz.BEAT_S:
            self._beat_at = now
            step = max((s.last_step for s in self.served.values()), default=-1)
            self.tr.publish(keys.lease(self.run_id, self.incarnation),
                            codec.encode(LeaseBeat(self.header(max(step, 0)), self.incarnation, self.lease.term,
                                                   step)))

    # ----------------------------------------------------------------- acting on the lease

    def _act(self, ch: lz.Change) -> None:
        if ch.action == lz.TAKE_OVER:
            self._take_over(ch.why)
        elif ch.action == lz.STAND_DOWN:
            self._stand_down(ch.why)

    def _fresh_token(self) -> None:
        old = self.incarnation
        self.incarnation = new_incarnation()
        tok, self._token = self._token, self.tr.declare_token(keys.coordinator_token(self.run_id, self.incarnation))
        for t in (tok,):
            try:
                if t is not None:
                    t.undeclare()
            except Exception:  # noqa: BLE001 - a transport without undeclare: the old token stays until we exit
                pass
        self.log("info", f"{self.name}: incarnation {self.incarnation} (was {old})")

    def _take_over(self, why: str) -> None:
        wall, t_mono = time.time(), self._monotonic()
        if self.lease.took_over or self.lease.stood_down:  # ours was active before: the agents retired it
            self._fresh_token()
        self.lease = lz.take_over(self.lease, t_mono, self.incarnation)
        self.term = self.lease.term
        self.gated.open = True
        self.gated.first_command_at = None
        resent = 0
        for key, data in sorted(self.gated.held.items()):
            try:
                cmd = codec.decode(data, Command)
            except codec.DecodeError:
                continue
            if keys.last_chunk(key) in self.gated.cut:
                continue
            step = cmd.header.step
            self.tr.publish(key, codec.encode(dataclasses.replace(cmd, header=self.header(step),
                                                                  incarnation=self.incarnation, term=self.term)))
            resent += 1
        self.gated.held.clear()
        self.takeovers.append({"term": self.term, "incarnation": self.incarnation, "at": wall, "why": why,
                               "resent": resent, "first_command_at": self.gated.first_command_at})
        self._beat_at = 0.0
        self.event("warn", f"{self.name} took over as term {self.term} (incarnation {self.incarnation}): {why}; "
                           f"re-sent {resent} held commands")

    def _stand_down(self, why: str) -> None:
        self.gated.open = False
        self.gated.held.clear()
        self.term = self.lease.term
        self.standdowns.append({"term": self.lease.term, "at": time.time(), "why": why})
        self.log("warn", f"{self.name} stands down: {why}")
        self._fresh_token()

    def lease_report(self) -> dict[str, Any]:
        for t in self.takeovers:  # a take-over with nothing held: its first command came later
            if t["first_command_at"] is None and t is self.takeovers[-1]:
                t["first_command_at"] = self.gated.first_command_at
        return {"name": self.name, "active": self.lease.active, "term": self.lease.term,
                "incarnation": self.incarnation, "takeovers": self.takeovers, "standdowns": self.standdowns,
                "commands_sent_while_active": self.gated.sent_after_open}

    def counters(self) -> dict[str, Any]:
        c = super().counters()
        c["lease"] = self.lease_report()
        return c
