"""Many agents in one process, on one transport (``cmda agent SCENARIO --id a1-a500``).

An :class:`AgentHost` holds one :class:`agent.node.AgentNode` per agent -- each with its own state,
adaptive law, plan buffer, incarnation gate, clock, record, state file, keys and inbox, exactly as
one agent per process has -- and drives them all from one thread:

1. wait until a message arrives for some agent (each node's inbox, when it is put into, also wakes
   the host) or until the earliest *due* time of any node (a tick, a deadline, a silence timeout:
   :meth:`agent.hosting.Hosted.due`);
2. give every agent that got a message or is due one non-blocking turn
   (:meth:`agent.hosting.Hosted.service`); a window that closes leaves its step pending;
3. apply every pending step at once: agents whose parameters share a batch key (one linear model,
   one feature basis, one ``U``, ``Gamma``, ``epsilon``: :func:`agent.core.batch_key`) in one
   vectorized :func:`agent.core.step_batch` over their stacked states, the others one by one;
   then go back to 2 for those agents (their next window opens at its tick).

Restart state: one file for the whole host (:mod:`agent.hoststate`), rewritten at most once per sample
time after the turns' rows have been streamed to the agents' records, instead of one file per agent and
step (``state_files``, what an agent alone does).

The order in which one agent sees its own messages and steps is the one it would see alone, so a
lockstep run gives the same trajectories hosted or not (tests/integration/test_swarm.py). The
coordinator does not know or care: each agent still publishes on ``obs/<id>`` and reads
``cmd/<id>``.
"""

from __future__ import annotations

import queue
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from agent import core, hoststate
from agent.hostwire import BATCH, HostLink
from agent.node import AgentNode
from cmda.node.clock import Clock
from cmda.scenario.experiment import Experiment
from cmda.transport.base import Transport

WAKE_S = 0.1  # the longest the host sleeps without looking at its stop event
META_PER_AGENT_S = 0.02  # a hosted record's counters are rewritten every (agents x this) s, at least every 1 s


class _Inbox(queue.Queue):
    """An agent's inbox whose ``put`` also tells the host which agent has a message."""

    def __init__(self, wake: queue.SimpleQueue, index: int):
        super().__init__()
        self._wake, self._index = wake, index

    def put(self, item: Any, block: bool = True, timeout: float | None = None) -> None:
        super().put(item, block, timeout)
        self._wake.put(self._index)


class AgentHost:
    def __init__(self, exp: Experiment, agent_ids: Sequence[str], transport: Transport, run_id: str, *,
                 clock: Callable[[], Clock], adapt: bool = True, steps: int | None = None,
                 uplinks: Mapping[str, Any] | None = None, state_files: Mapping[str, Path] | None = None,
                 state_file: Path | None = None, record_dir: Path | None = None, host: str | None = None,
                 monotonic: Callable[[], float] = time.monotonic):
        """``clock()`` makes one clock per agent (each is anchored at its own join). Restart state: one file
        for the whole host (``state_file``, :mod:`agent.hoststate`) or one per agent (``state_files``)."""
        if state_file is not None and state_files:
            raise ValueError("AgentHost: expected state_file (one for the host) or state_files (one per agent)")
        self._wake: queue.SimpleQueue = queue.SimpleQueue()
        self._monotonic = monotonic
        self.nodes: list[AgentNode] = []
        for i, aid in enumerate(agent_ids):
            node = AgentNode(exp, aid, transport, run_id, clock=clock(), adapt=adapt, steps=steps,
                             uplink=(uplinks or {}).get(aid), state_file=(state_files or {}).get(aid),
                             monotonic=monotonic, record_dir=record_dir, inbox=_Inbox(self._wake, i))
            node.batched = True
            # the counters beside each record are rewritten every n x 20 ms rather than every second: one
            # small file per agent per second is, at 250 agents, most of a host's time (benchmarks/swarm.py)
            node.meta_period = max(node.meta_period, META_PER_AGENT_S * len(agent_ids))
            self.nodes.append(node)
        self.timeout = exp.runtime.coordinator_timeout
        # runtime.host_messages: one observation batch per turn, one command batch per coordinator tick
        self.link: HostLink | None = None
        if exp.runtime.host_messages:
            self.link = HostLink(run_id, host or agent_ids[0], transport, self._wake, [n.shapes for n in self.nodes],
                                 monotonic=monotonic)
            origin = self.nodes[0].clock.now() if hasattr(self.nodes[0].clock, "now") else 0.0  # the clocks' time base
            for n in self.nodes:
                n.obs_sink = self.link.send
                if hasattr(n.clock, "align"):  # realtime: all its agents tick together (one batch per tick)
                    n.clock.align(origin)
        self._inboxes = {n.sender: n.inbox for n in self.nodes}
        self.batches = 0        # vectorized calls of agent.core.step_batch
        self.batched_steps = 0  # agent-steps applied in them
        self.single_steps = 0   # agent-steps applied one by one (no batch key, or alone in the turn)
        self._started = False
        self.state_file = Path(state_file) if state_file is not None else None
        self.persist_period = hoststate.PERSIST_PERIODS * exp.dt  # wall-clock seconds between host state files
        self._persisted_at = -np.inf
        self.state_writes = 0   # host state files written
        self._dirty = False     # agents have stepped since the last one

    def resume(self) -> list[AgentNode]:
        """Restore every agent found in the host's state file (or in its own, per agent); the nodes resumed.
        ValueError names the file and what does not match."""
        if self.state_file is None:
            return [n for n in self.nodes if n.resume()]
        if not self.state_file.exists():
            return []
        snaps = hoststate.read(self.state_file)
        resumed = []
        for n in self.nodes:
            snap = snaps.get(n.sender)
            if snap is None:
                continue
            try:
                hoststate.restore(n.engine, snap)
            except ValueError as exc:
                raise ValueError(f"{self.state_file}: agent {n.sender}: {exc}") from None
            n.log("info", f"resumed at step {snap['step']} with the learned weights of {self.state_file}")
            resumed.append(n)
        return resumed

    def persist(self, force: bool = False) -> bool:
        """Write the host's state file if a period has passed since the last one (or ``force``); True: written."""
        if self.state_file is None:
            return False
        now = self._monotonic()
        if not force and now - self._persisted_at < self.persist_period:
            return False
        hoststate.write(self.state_file, ((n.sender, n.engine.snapshot()) for n in self.nodes))
        self._persisted_at, self._dirty = now, False
        self.state_writes += 1
        return True

    @property
    def done(self) -> bool:
        return all(n.done for n in self.nodes)

    def start(self) -> None:
        """Every agent's token, info, status and first observation (:meth:`agent.node.AgentNode.start`)."""
        for n in self.nodes:
            n.start()
        self._started = True
        self._flush()

    def run(self, stop: Any = None) -> None:
        """Start, then drive every agent until each has finished (or ``stop`` is set)."""
        if not self._started:
            self.start()
        M = len(self.nodes)
        due = np.full(M, np.inf)
        active = np.ones(M, bool)
        self._turn(range(M), due, active)
        while active.any() and not (stop is not None and stop.is_set()):
            wait = float(due.min()) - self._monotonic()
            touched: set[int] = set()
            if wait > 0:
                try:
                    touched.add(self._wake.get(timeout=min(wait, WAKE_S)))
                except queue.Empty:
                    pass
            while True:  # everything that has arrived: one turn per agent, then one batch
                if BATCH in touched:  # a command batch: its rows into the agents' inboxes (they wake us again)
                    touched.discard(BATCH)
                    self.link.distribute(self._inboxes)  # type: ignore[union-attr]
                try:
                    touched.add(self._wake.get_nowait())
                except queue.Empty:
                    break
            touched.update(np.flatnonzero(due <= self._monotonic()).tolist())
            if touched:
                self._turn(touched, due, active)
        if self._dirty:
            self.persist(force=True)

    def poll(self) -> int:
        """One non-blocking turn of every agent (tests; the in-process scheduler); the agents stepped."""
        M = len(self.nodes)
        while True:
            try:
                self._wake.get_nowait()
            except queue.Empty:
                break
        if self.link is not None:
            self.link.distribute(self._inboxes)
        return self._turn(range(M), np.full(M, np.inf), np.ones(M, bool))

    def _turn(self, which: Any, due: np.ndarray, active: np.ndarray) -> int:
        work = [i for i in which if active[i]]
        stepped = 0
        while work:
            for i in work:
                self.nodes[i].service(self.timeout)
            pending = [(i, p) for i in work if (p := self.nodes[i].take_pending()) is not None]
            self._apply(pending)
            stepped += len(pending)
            for i in work:
                n = self.nodes[i]
                if n.finished:
                    active[i], due[i] = False, np.inf
                else:
                    d = n.due(self.timeout)
                    due[i] = np.inf if d is None else d
            work = [i for i, _ in pending if active[i]]  # their next window may be due at once (lockstep)
        self._flush()
        self._dirty |= stepped > 0
        if self._dirty:  # after the records have the rows (each node streamed its own in apply)
            self.persist(force=self.done)
        return stepped

    def _flush(self) -> None:
        if self.link is not None:
            self.link.flush()

    def _apply(self, pending: list[tuple[int, Any]]) -> None:
        groups: dict[Any, list[tuple[int, Any]]] = {}
        for i, p in pending:
            groups.setdefault(core.batch_key(self.nodes[i].engine.params), []).append((i, p))
        for key, items in groups.items():
            nodes = [self.nodes[i] for i, _ in items]
            if key is None or len(items) == 1:
                for n, (_, p) in zip(nodes, items):
                    n.apply(p, *core.step(n.engine.params, p.s0, p.sel.u_m, p.sel.apply_adaptive))
                self.single_steps += len(items)
                continue
            results = core.step_batch([n.engine.params for n in nodes], [p.s0 for _, p in items],
                                      np.stack([np.asarray(p.sel.u_m, float) for _, p in items]),
                                      np.array([bool(p.sel.apply_adaptive) for _, p in items]))
            for n, (_, p), (state, out) in zip(nodes, items, results):
                n.apply(p, state, out)
            self.batches += 1
            self.batched_steps += len(items)

    def counters(self) -> dict[str, Any]:
        return {"agents": len(self.nodes), "batches": self.batches, "batched_steps": self.batched_steps,
                "single_steps": self.single_steps, "state_writes": self.state_writes,
                "host_messages": self.link.counters() if self.link is not None else None}
