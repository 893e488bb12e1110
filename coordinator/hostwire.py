"""Per-host batched messages at the coordinator (issue #22, ``runtime.host_messages``, docs/protocol.md).

A host of many agents (:mod:`agent.host`) sends its agents' observations in one
:class:`~cmda.wire.messages.ObservationBatch` on ``obsb/<host>``; the coordinator splits it into the
observations each agent would have sent alone and handles each exactly as one that came on ``obs/<id>``
(the same checks, the same newest-per-agent rule in a turn). An agent whose latest observation came in a
batch of host ``h`` gets its command in that tick's :class:`~cmda.wire.messages.CommandBatch` on
``cmdb/<h>``, one message per host and tick instead of one per agent (an agent on an emulated downlink,
and every control-plane message -- fallback law, final acknowledgement -- stays on ``cmd/<id>``).

Who may speak for whom: secured, the router's ACL lets only host ``h``'s certificate put on ``obsb/<h>``
(and receive ``cmdb/<h>``), and each host certificate names its agents (signed by the run's CA): a batch
row for an agent the host's certificate does not name is dropped and counted (``not-hosted``). Insecure
(no certificates, no ACL), any peer may send any agent's observation on ``obs/<id>`` anyway; a batch
is then accepted for any agent of the scenario, no more than that.

A mixin of :class:`coordinator.node.CoordinatorNode`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from cmda.wire import batches, codec, keys, validate
from cmda.wire.messages import Command, CommandBatch, ObservationBatch

OBSB = "obsb"  # the key chunk of observation batches: cmda/<run>/obsb/<host>


class HostWire:
    """Methods of the coordinator node for host batches (see the module docstring)."""

    def _init_hostwire(self, hosts: Mapping[str, Sequence[str]] | None) -> None:
        self.host_messages = bool(self.exp.runtime.host_messages)
        self.hosted_by: dict[str, frozenset[str]] | None = (
            None if hosts is None else {h: frozenset(a) for h, a in hosts.items()})
        self._via: dict[str, str] = {}  # agent -> the host whose batch carried its latest observation
        self._outbox: dict[str, list[tuple[str, Command]]] = {}  # host -> this tick's commands
        self._k_cmdb: dict[str, str] = {}
        self.batches_in = self.batches_out = 0
        if self.host_messages:
            shapes = list(self.shapes.values())
            big = validate.Shapes(max(s.d for s in shapes), max(s.m for s in shapes), max(s.horizon for s in shapes))
            self._max_obsb = batches.observation_batch_bytes(batches.MAX_BATCH, big)
            self.tr.subscribe(keys.all_obs_batches(self.run_id), self.enqueue)

    def is_batch_key(self, key: str) -> bool:
        return self.host_messages and key.rsplit("/", 2)[-2:-1] == [OBSB]

    def split_batch(self, key: str, payload: bytes) -> list[tuple[str, object]]:
        """The (agent, observation) rows of one host's batch that may enter (the others dropped and counted);
        each row is then handled as an observation on ``obs/<agent>`` is (checked against the scenario)."""
        host = keys.last_chunk(key)
        b = self.accept(payload, ObservationBatch, sender=host, max_bytes=self._max_obsb)
        if b is None:
            return []
        try:
            batches.check_observation_batch(b)
        except validate.DecodeError as exc:
            self.reject(validate.reason(exc), f"host {host}: {exc}")
            return []
        allowed = None if self.hosted_by is None else self.hosted_by.get(host, frozenset())
        self.batches_in += 1
        out = []
        for obs in b.rows():
            aid = obs.header.sender
            if aid in self.fleet:  # another shard's agent (cmda.harness.shards): not for us
                continue
            if aid not in self.served:
                self.reject("unknown-agent", f"host {host}: a row for {aid[:80]!r}: not an agent of this scenario")
            elif allowed is not None and aid not in allowed:
                self.reject("not-hosted", f"host {host}: a row for agent {aid}, which its certificate does not name")
            else:
                self._via[aid] = host
                out.append((aid, obs))
        return out

    def came_alone(self, aid: str) -> None:
        """An observation of ``aid`` came on its own key: its commands go back there."""
        if self._via:
            self._via.pop(aid, None)

    def queue_command(self, aid: str, cmd: Command) -> bool:
        """Hold ``cmd`` for this tick's batch of the agent's host; False: send it alone (not hosted)."""
        host = self._via.get(aid)
        if host is None:
            return False
        self._outbox.setdefault(host, []).append((aid, cmd))
        return True

    def flush_hosts(self) -> None:
        """Send each host its tick's commands in one batch (several if a host has more than MAX_BATCH)."""
        if not self._outbox:
            return
        out, self._outbox = self._outbox, {}
        for host, items in out.items():
            k = self._k_cmdb.get(host)
            if k is None:
                k = self._k_cmdb[host] = keys.cmd_batch(self.run_id, host)
            groups: dict[tuple[Any, ...], list[tuple[str, Command]]] = {}
            for a, c in items:  # one batch stacks plans of one shape
                groups.setdefault((c.u_plan.shape, c.x_plan.shape), []).append((a, c))
            for i, chunk in ((i, g[i:i + batches.MAX_BATCH]) for g in groups.values()
                             for i in range(0, len(g), batches.MAX_BATCH)):
                step = max(c.start_step for _, c in chunk)
                b = CommandBatch.of(self.header(step), self.incarnation, [a for a, _ in chunk], [c for _, c in chunk])
                self.tr.publish(k, codec.encode(b))
                self.batches_out += 1

    def hostwire_counters(self) -> dict[str, Any]:
        return {"enabled": self.host_messages, "batches_in": self.batches_in, "batches_out": self.batches_out,
                "hosts": sorted(set(self._via.values()))}
