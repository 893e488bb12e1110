"""Per-host batched messages at an agent host (issue #22, ``runtime.host_messages``, docs/protocol.md).

With ``runtime.host_messages`` a host (:mod:`agent.host`) collects the observations its agents publish in
one turn and sends them as one :class:`~cmda.wire.messages.ObservationBatch` on ``obsb/<host>`` (one per
``(d, m)`` and per :data:`cmda.wire.batches.MAX_BATCH` agents), and takes the coordinator's
:class:`~cmda.wire.messages.CommandBatch` on ``cmdb/<host>`` apart: each row goes to its agent's inbox as
the :class:`~cmda.wire.messages.Command` it would have got alone, and meets the same checks there
(:meth:`agent.node.AgentNode._admit`: shapes, step window, incarnation gate). A batch is checked as a
whole first (size bound, run, sender ``coordinator``, header, columns: :mod:`cmda.wire.batches`); rows for
agents this host does not host are dropped and counted. Emulated uplinks, the join's and the final
observations, statuses, fallback laws and final acknowledgements stay per agent.
"""

from __future__ import annotations

import queue
import time
from collections.abc import Callable, Mapping
from typing import Any

from cmda.node.base import NodeBase
from cmda.transport.base import Transport
from cmda.wire import batches, codec, keys, validate
from cmda.wire.messages import CommandBatch, Observation, ObservationBatch

BATCH = -1  # the host's wake-up index for "a command batch has arrived"


class HostLink(NodeBase):
    """A host's end of the batched messages: its own header sequence, drops and counters."""

    def __init__(self, run_id: str, host: str, transport: Transport, wake: queue.SimpleQueue, shapes: list[Any], *,
                 monotonic: Callable[[], float] = time.monotonic):
        super().__init__(run_id, host, monotonic=monotonic)
        self.tr = transport
        self._wake = wake
        self._out: list[Observation] = []
        self._k_obsb = keys.obs_batch(run_id, host)
        big = validate.Shapes(max(s.d for s in shapes), max(s.m for s in shapes), max(s.horizon for s in shapes))
        self._max_cmdb = batches.command_batch_bytes(batches.MAX_BATCH, big)
        self.batches_out = self.batches_in = 0
        self.superseded = 0  # observations not sent: the same agent's newer one went in the same batch
        transport.subscribe(keys.cmd_batch(run_id, host), self._arrived)

    def _arrived(self, key: str, payload: bytes) -> None:  # the transport's thread: only enqueue
        self.inbox.put((key, payload))
        self._wake.put(BATCH)

    def send(self, obs: Observation) -> None:
        """An agent's observation for this turn's batch."""
        self._out.append(obs)

    def flush(self) -> None:
        """Send this turn's observations (one batch per shape and per MAX_BATCH agents)."""
        if not self._out:
            return
        newest: dict[str, Observation] = {}
        for o in self._out:  # an agent that stepped twice in one turn (a missed deadline): its newest only, as
            newest[o.header.sender] = o  # the coordinator would serve it (the older one: superseded)
        self.superseded += len(self._out) - len(newest)
        self._out = []
        groups: dict[tuple[int, int], list[Observation]] = {}
        for o in newest.values():
            groups.setdefault((o.x.shape[0], o.u_a.shape[0]), []).append(o)
        for g in groups.values():
            for i in range(0, len(g), batches.MAX_BATCH):
                chunk = g[i:i + batches.MAX_BATCH]
                b = ObservationBatch.of(self.header(max(o.header.step for o in chunk)), chunk)
                self.tr.publish(self._k_obsb, codec.encode(b))
                self.batches_out += 1

    def distribute(self, inboxes: Mapping[str, Any]) -> int:
        """Take every command batch that has arrived apart into the agents' inboxes; the rows delivered."""
        n = 0
        while True:
            try:
                key, payload = self.inbox.get_nowait()
            except queue.Empty:
                return n
            b = self.accept(payload, CommandBatch, sender=keys.COORDINATOR, max_bytes=self._max_cmdb)
            if b is None:
                continue
            try:
                batches.check_command_batch(b)
            except validate.DecodeError as exc:
                self.reject(validate.reason(exc), str(exc))
                continue
            self.batches_in += 1
            for aid, cmd in b.rows():
                box = inboxes.get(aid)
                if box is None:
                    self.reject("not-hosted", f"a command for agent {aid[:80]!r}, which this host does not host")
                    continue
                box.put((key, cmd))
                n += 1

    def counters(self) -> dict[str, Any]:
        return {"batches_out": self.batches_out, "batches_in": self.batches_in, "superseded": self.superseded,
                "decode_errors": self.decode_errors, "rejected": dict(self.rejected)}
