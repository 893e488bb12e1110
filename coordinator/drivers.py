"""The coordinator's drivers: :meth:`Drivers.poll` (in process: one message at a time, each served alone)
and :meth:`Drivers.run` (a process: each turn takes everything waiting in the inbox and serves every agent's
newest observation in one tick, :mod:`coordinator.serving`).

A mixin of :class:`coordinator.node.CoordinatorNode` (it uses the node's inbox, decoding, checks,
membership and serving).
"""

from __future__ import annotations

import queue
from typing import Any

from cmda.wire.messages import AgentStatus, Observation
from coordinator.serving import INTERNAL

ALIVE = "__alive__/"  # inbox marker: an agent's liveliness token appeared (b"1") or disappeared (b"0")
LINK = "__link__/"    # inbox marker: a remote session connected (b"1<zid> <identity>") or left (b"0...")
HOUSEKEEPING_S = 0.05  # the process driver applies the membership timeouts (and streams the record) this often


class Drivers:
    """How the coordinator node is driven (see the module docstring)."""

    def poll(self) -> int:
        """Handle what the inbox holds, without blocking; the number of messages handled."""
        n = 0
        while True:
            try:
                key, payload = self.inbox.get_nowait()
            except queue.Empty:
                return n
            self.safely(self.handle, key, payload)
            n += 1

    def safely(self, fn: Any, *args: Any) -> None:
        """``fn(*args)`` for one message: whatever it raises is a counted drop and an event, never the end of the
        node (issue #21; the verdict reports any such error)."""
        try:
            fn(*args)
        except Exception as exc:  # noqa: BLE001 - no input from the wire ends a node
            self.reject(INTERNAL, f"{type(exc).__name__}: {str(exc)[:200]}", level="error")

    def run(self, stop: Any = None, *, wake: float = 0.2) -> None:
        """Serve until :attr:`done` (or ``stop`` is set, looked at every ``wake`` seconds).

        Each turn takes everything waiting in the inbox: liveliness, session events, statuses and final
        observations are handled in order; of each agent's observations only the newest is served (the
        older ones are counted as ``superseded``): after a stall the coordinator answers where the agents
        are now, not where they were."""
        kept = 0.0
        while not self.done and not (stop is not None and stop.is_set()):
            try:
                batch = [self.inbox.get(timeout=0.0 if self._backlog or self._unprepared else wake)]
            except queue.Empty:
                if self._backlog:
                    batch = []  # joins waiting from the last turn
                else:
                    self.prepare_next()  # idle: the next agent's governor and MPC ahead of its join
                    batch = None
            if batch is not None:
                while True:
                    try:
                        batch.append(self.inbox.get_nowait())
                    except queue.Empty:
                        break
                self._turn(batch)
            if self._monotonic() - kept >= HOUSEKEEPING_S:  # timeouts are seconds: not after every turn of M agents
                self.housekeeping()
                kept = self._monotonic()

    def _turn(self, batch: list[tuple[str, bytes]]) -> None:
        newest: dict[str, object] = {}
        for key, payload in batch:
            if key.startswith((ALIVE, LINK)):
                self.safely(self.handle, key, payload)
                continue
            if self.is_batch_key(key):  # a host's batch: each row as if it had come alone
                for aid, msg in self.split_batch(key, payload):
                    self._newest(newest, aid, msg)
                continue
            got = self._decode(key, payload)
            if got is not None:
                self._newest(newest, *got)
        self._serve_newest(newest)

    def _newest(self, newest: dict[str, object], aid: str, msg: object) -> None:
        """One decoded message of a turn: a status or a final observation is handled now; an observation or
        Envelope that passes its checks is kept if it is the agent's newest of the turn."""
        if isinstance(msg, AgentStatus) or (isinstance(msg, Observation) and msg.final):
            if isinstance(msg, Observation):
                self._backlog.pop(aid, None)
            if aid in newest and isinstance(msg, Observation):
                self.safely(self._use, aid, self.served[aid], newest.pop(aid))  # its step before the final
            self.safely(self.dispatch, aid, msg)
            return
        if not self._valid(aid, self.served[aid], msg):  # only what passes competes for "newest"
            return
        old = newest.get(aid)
        if old is not None:
            if old.header.step > msg.header.step:  # type: ignore[attr-defined]
                old, msg = msg, old
            self.served[aid].superseded += 1
        newest[aid] = msg

    def _serve_newest(self, newest: dict[str, object]) -> None:
        """One tick: every agent's newest observation (and the joins left from the last turn), served together."""
        self._collect = []
        self._join_spent = 0.0
        waiting, self._backlog = self._backlog, {}
        try:
            for aid, (obs, arrival) in waiting.items():  # joins left over from the last turn, unless superseded
                if aid in newest:
                    continue
                if self._join_spent > self.join_budget_s:
                    self._backlog[aid] = (obs, arrival)  # still waiting (not handled again: O(M) a turn)
                else:
                    self.safely(self._on_observation, aid, self.served[aid], obs, arrival)
            for aid, msg in newest.items():
                self.safely(self._use, aid, self.served[aid], msg)
        finally:
            reqs, self._collect = self._collect, None
        if reqs:
            self.safely(self._serve_tick, reqs)

