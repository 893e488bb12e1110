"""The coordinator node: serves agents as they come, and survives them going and coming back.

On an agent's first observation it designs its controller (offline, nominal information
only), solves the reference governor from the agent's join state, sends it its fallback law
(``coordinator/fallback.py``) and then answers every observation with a command packet (the
whole planned sequence). Agents that disappear (liveliness token gone) are reported with how fast
that was noticed and re-admitted when they come back; the others keep being served; the node
runs until every agent has finished, or has been given up by the scenario's timeouts
(:mod:`coordinator.served`), or ``runtime.run_timeout`` has passed. A stall never ends it. Missing
observations (netem) are bridged by predicting the state with the nominal model and the inputs the
agent acknowledged.

Restarts: an agent that joins mid-run (this coordinator replaces a crashed or stalled one) is rebuilt from what it
reports in its :class:`~cmda.wire.messages.AgentStatus`: the governor is solved from the agent's join state (the
same reference the first coordinator had) and indexed by the agent's step, the MPC warm-started from the plan the
agent holds. The process driver (:meth:`CoordinatorNode.run`) handles everything waiting in its inbox at once and
serves only each agent's newest observation (older ones are ``superseded``), so a coordinator that was frozen
resumes from the agents' present, not from its backlog. Those are served as one *tick* (:mod:`coordinator.serving`):
scheduled longest-unserved first, deferred or dropped as late under overload (:mod:`coordinator.ticks`), solved
together where they share a linear design (:mod:`coordinator.batching`), reported in one telemetry message. The
joins of a turn take at most ``join_budget_s``; the others wait for the next turn, and idle time prepares the next
agents' governors ahead of their joins.

Every input is checked before use (:mod:`cmda.wire.validate`): a payload is bounded in size before it is decoded, an
observation must have the scenario's shapes and finite numbers, and its step must lie within a window of the last
step served to that agent that only time widens: as many steps ahead as the time since it was last served allows,
plus the horizon (an agent moves at most one step per period, or per ``dt`` while paced without its coordinator). An
observation beyond the window is dropped and counted and changes nothing, however many come (issue #21). A final
observation is taken at any step. Any exception while handling one message is an event and a counted drop
(``internal-error``), never the end of the node.

The coordinator draws a fresh incarnation id when it starts: its liveliness token is ``alive/coordinator/<incarnation>``
and every command carries the id (``agent/gate.py``). On a secured run (the coordinator's session is the Zenoh
router) it also watches which sessions connect (:func:`cmda.transport.security.on_link`): a second session with a
known certificate, or one with no identity of the run, is reported as a warning. A shard (``fleet``: the agents
of the other shards, :mod:`cmda.harness.shards`) serves its agents and ignores the others' messages.

Drivers, as for the agent: :meth:`CoordinatorNode.run` blocks on the inbox (a process over Zenoh),
:meth:`CoordinatorNode.poll` handles what the inbox holds and returns (the in-process scheduler). Transport
callbacks only enqueue. The clock only decides the emulated links' time base
(:meth:`cmda.node.clock.Clock.link_sender`) and, in real time, the observations' deadlines.
"""

from __future__ import annotations

import math
import secrets
import time
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from cmda.node.base import NodeBase
from cmda.node.clock import Clock, LinkSender, LockstepClock
from cmda.records import StreamWriter
from cmda.scenario.experiment import Experiment
from cmda.transport import security
from cmda.transport.base import Transport
from cmda.wire import codec, keys, validate
from cmda.wire.messages import AgentStatus, Envelope, Event, FinalAck, Observation
from coordinator.batching import BATCH_MIN
from coordinator.controller import controllers
from coordinator.design import AgentDesign, design_all
from coordinator.drivers import ALIVE, LINK, Drivers
from coordinator.fallback import FallbackDesign
from coordinator.hostwire import HostWire
from coordinator.membership import Membership
from coordinator.record import coordinator_arrays
from coordinator.served import Served, Timeouts
from coordinator.serving import Request, Serving

ROLE = keys.COORDINATOR
SLACK_S = 1.0         # realtime: seconds of network delay and jitter allowed in an observation's step window
REPORT_WAIT_S = 2.0   # an agent met mid-run is joined from its report (AgentStatus, sent at least every second
#                       while it is lost); only after this long without one from its current state


def new_incarnation() -> str:
    """A fresh coordinator incarnation id: 64 random bits as 16 lowercase hex digits."""
    return secrets.token_hex(8)


class CoordinatorNode(Membership, Serving, HostWire, Drivers, NodeBase):
    def __init__(self, exp: Experiment, transport: Transport, run_id: str, *, clock: Clock | None = None,
                 adapt: bool = True, designs: dict[str, AgentDesign] | None = None,
                 downlinks: dict[str, Any] | None = None, incarnation: str | None = None,
                 sessions: Mapping[str, str] | None = None, monotonic: Any = time.monotonic,
                 record_dir: Path | None = None, batch_min: int = BATCH_MIN,
                 hosts: Mapping[str, Sequence[str]] | None = None, record_name: str = "coordinator",
                 fleet: frozenset[str] = frozenset()):
        super().__init__(run_id, ROLE, monotonic=monotonic)
        self.exp, self.tr, self.adapt = exp, transport, adapt
        self.incarnation = incarnation if incarnation is not None else new_incarnation()
        self.sessions = security.Sessions(dict(sessions)) if sessions is not None else None
        self.clock: Clock = clock if clock is not None else LockstepClock(exp.dt, exp.runtime.deadline)
        self.designs = designs or design_all(exp)
        self.served = {aid: Served(c) for aid, c in controllers(self.designs, adapt=adapt).items()}
        self._init_serving(batch_min)
        self.shapes = {aid: validate.Shapes(d.agent.model.d, d.agent.model.m, d.agent.mpc.horizon)
                       for aid, d in self.designs.items()}
        self._init_hostwire(hosts)  # hosts: host -> the agents its certificate names (None: insecure, any)
        self.downlinks: dict[str, LinkSender] = {}
        self._from_agents = 0  # messages enqueued from agents (observations, statuses, liveliness)
        for aid, link in (downlinks or {}).items():
            k = keys.cmd(run_id, aid)
            self.downlinks[aid] = self.clock.link_sender(link, lambda data, k=k: self.tr.publish(k, data), self.header)
        self.failed: str | None = None        # the first agent whose controller could not be designed
        rt = exp.runtime
        self.timeouts = Timeouts(rt.join_timeout, rt.rejoin_timeout, rt.run_timeout)
        self.started_at = self._monotonic()
        self.timed_out = False
        self._laws: dict[str, FallbackDesign | None] = {}
        # record_dir: stream to <dir>/coordinator.<k>.rec (readable after a SIGKILL); else in memory
        self.recorder = StreamWriter(record_name, record_dir)
        self.fleet = fleet - set(self.served)  # a shard: the other shards' agents (their messages are ignored)
        self._flushed_at = self._monotonic()
        self._k_tel = keys.telemetry(run_id, "coordinator", ROLE)
        self._k_event = keys.telemetry(run_id, "event", ROLE)
        transport.subscribe(keys.all_obs(run_id), self.enqueue)
        transport.watch_liveliness(keys.all_alive(run_id, "agent"), self._on_agent_alive)
        if self.sessions is not None:
            transport.watch_sessions(self._on_session)
        transport.declare_token(keys.coordinator_token(run_id, self.incarnation))

    def agent_waiting(self) -> bool:
        """Has anything come from an agent (not only session link events)? Asked before serving starts."""
        return self._from_agents > 0

    def enqueue(self, key: str, payload: bytes) -> None:  # the transport's thread
        self._from_agents += 1
        self.inbox.put((key, payload))

    def _on_session(self, zid: str, identity: str | None, up: bool) -> None:  # the transport's thread
        self.inbox.put((LINK + zid, (b"1" if up else b"0") + (identity or "").encode()))

    def _on_agent_alive(self, key: str, alive: bool) -> None:
        self._from_agents += 1
        self.inbox.put((ALIVE + keys.last_chunk(key), b"1" if alive else b"0"))

    def event(self, level: str, text: str) -> None:
        self.log(level, text)
        if self.tr.has_subscribers(self._k_event):
            self.tr.publish(self._k_event, codec.encode(Event(self.header(0), level, text)))

    # ----------------------------------------------------------------- protocol

    def handle(self, key: str, payload: bytes) -> None:
        """One message from the inbox: an observation, an emulated-link Envelope, an agent's status or a
        liveliness change."""
        if key.startswith(ALIVE):
            return self._liveliness(keys.last_chunk(key), payload == b"1")
        if key.startswith(LINK):
            return self._session(key[len(LINK):], payload[1:].decode(errors="replace") or None, payload[:1] == b"1")
        if self.is_batch_key(key):
            for aid, obs in self.split_batch(key, payload):
                self.safely(self.dispatch, aid, obs)
            return
        got = self._decode(key, payload)
        if got is not None:
            self.dispatch(*got)

    def _decode(self, key: str, payload: bytes) -> tuple[str, object] | None:
        aid = keys.last_chunk(key)
        if aid in self.fleet:  # another shard's agent (cmda.harness.shards): not for us
            return None
        if aid not in self.served:
            self.reject("unknown-agent", f"a message on {key[:120]}: not an agent of this scenario")
            return None
        shapes = self.shapes[aid]
        bound = max(shapes.envelope_bytes(shapes.observation_bytes), shapes.status_bytes)
        msg = self.accept(payload, (Observation, Envelope, AgentStatus), sender=aid, max_bytes=bound)
        if msg is None:
            return None
        if not isinstance(msg, AgentStatus):
            self.came_alone(aid)
        return aid, msg

    def dispatch(self, aid: str, msg: object) -> None:
        """A decoded message of agent ``aid``: checked against the scenario, then used."""
        s = self.served[aid]
        if isinstance(msg, AgentStatus):
            return self._on_status(aid, s, msg)
        if self._valid(aid, s, msg):
            self._use(aid, s, msg)

    def _valid(self, aid: str, s: Served, msg: object) -> bool:
        """An observation or Envelope checked against the scenario and the step window; else dropped, counted."""
        shapes = self.shapes[aid]
        try:
            if isinstance(msg, Envelope):  # (a final observation is never emulated)
                validate.check_envelope(msg, f"{aid}/up", max_payload=shapes.observation_bytes,
                                        window=self._window(s, msg.header.step))
            else:
                validate.check_observation(msg, shapes, window=self._window(s, msg.header.step, msg.final))
        except validate.DecodeError as exc:
            self.reject(validate.reason(exc), f"agent {aid}: {exc}")
            return False
        return True

    def _use(self, aid: str, s: Served, msg: object) -> None:
        if not isinstance(msg, Envelope):
            return self._on_observation(aid, s, msg)
        step = msg.header.step
        if msg.deliver_at.size == 0:
            return self._on_missing(aid, s, step)
        shapes = self.shapes[aid]
        obs = self.accept(msg.payload, Observation, sender=aid, max_bytes=shapes.observation_bytes)
        if obs is None:
            return
        try:
            validate.check_observation(obs, shapes, window=(step, step))
        except validate.DecodeError as exc:
            return self.reject(validate.reason(exc), f"agent {aid}: {exc}")
        self._on_observation(aid, s, obs, arrival=float(msg.deliver_at[0]))

    def _window(self, s: Served, step: int, final: bool = False) -> tuple[int, int | None]:
        """The steps an observation of this agent may carry now: ``[0, last served + lead]``, the lead bounded by
        the time since it was last served (an agent moves at most one step per period of its clock, and one
        paced while lost moves one per ``dt``): ``N + 1 + 2 ceil((elapsed + slack) / period)``. Time, not the
        messages, moves the window: a far-future observation is dropped and changes nothing, however many."""
        if final or s.last_step < 0:
            return 0, None
        period = getattr(self.clock, "period", None) or self.exp.dt  # lockstep: agents paced at dt while lost
        lead = s.ctrl.agent.mpc.horizon + 1 + 2 * math.ceil((self._monotonic() - s.served_at + SLACK_S) / period)
        return 0, s.last_step + lead

    def _session(self, zid: str, identity: str | None, up: bool) -> None:
        if self.sessions is None:
            return
        self.sessions, ev = security.on_link(self.sessions, zid, identity, up)
        if ev is not None:
            self.event(ev.level, ev.text)

    def _on_missing(self, aid: str, s: Served, step: int) -> None:
        """Lockstep, lost observation: predict ``x_t`` with the nominal model and answer anyway."""
        s.last_seen = time.time()
        joined = s.joined
        if step <= s.last_step or joined is None or s.x_hat is None:
            return
        s.observations_missed += 1
        a = s.ctrl.agent
        if self.exp.runtime.observation_policy == "hold":
            x_pred = s.x_hat  # solve on the last known state
        else:  # predict: the nominal model with the MPC component the agent applied if our last command
            # arrived; u^a is taken to cancel the disturbance, as in the MPC's own prediction
            x_pred = a.model.step(s.x_hat, a.U.clip(s.u_m + s.u_a) - s.u_a)
        self._request(Request(aid, s, joined, step, x_pred, s.u_a, True, None, time.perf_counter(), None))

    def _on_observation(self, aid: str, s: Served, obs: Observation, arrival: float | None = None) -> None:
        t_in = time.perf_counter()
        s.last_seen = time.time()
        if obs.final:
            if s.lost:  # its token went just before its final observation came: that was it leaving, not a loss
                s.back(self._monotonic())
                s.losses -= 1
            s.done = True
            link = self.downlinks.get(aid)
            if link is not None:
                link.finish(self.clock.tick_at(obs.header.step))
            self.tr.publish(keys.cmd(self.run_id, aid), codec.encode(FinalAck(self.header(obs.header.step),
                                                                             self.incarnation)))
            return
        step = obs.header.step
        restarted = obs.header.seq < s.last_seq  # a new incarnation of the agent (sequence restarted)
        s.last_seq = obs.header.seq
        if restarted and s.joined is not None:
            self.event("info", f"agent {aid} restarted; resuming at step {step}")
            s.last_step = min(s.last_step, step - 1)
            if s.lost:
                s.back(self._monotonic())
            self._send_law(aid, s)
        if step <= s.last_step or s.failed is not None:
            return  # duplicate or stale; or an agent without a controller
        joined = s.joined
        if joined is None:
            if step > 0 and s.join is None:  # mid-run without its report: wait (bounded) for its AgentStatus
                now = self._monotonic()
                s.report_wait = now if s.report_wait is None else s.report_wait
                if now - s.report_wait < REPORT_WAIT_S:
                    return
            if self._collect is not None and self._join_spent > self.join_budget_s:
                self._backlog[aid] = (obs, arrival)  # this turn's joins have had their time: the next turn's
                return
            t_join = time.perf_counter()
            joined = self._join(aid, s, step, obs.x)
            self._join_spent += time.perf_counter() - t_join
            if joined is None:
                return
            codegen_error = getattr(joined.mpc, "codegen_error", None)
            if codegen_error:
                self.event("warn", f"agent {aid}: MPC not compiled to C, using CasADi's virtual machine "
                                   f"(slower): {codegen_error.splitlines()[0]}")
        s.observations_missed += max(0, step - s.last_step - 1)  # realtime: gaps in the steps received
        src = {0: "fresh", 1: "plan", 2: "fallback"}.get(obs.applied_source)
        if src is not None:
            s.acked[src] += 1
        u_a = obs.u_a if self.adapt else np.zeros_like(obs.u_a)
        self._request(Request(aid, s, joined, step, obs.x, u_a, False, arrival, t_in,
                              self._deadline(step, obs.header.send_time)))

    # ----------------------------------------------------------------- outputs

    def arrays(self) -> dict[str, np.ndarray]:
        """This incarnation's record (read back from its piece when streamed), every agent's keys present."""
        rows, static = self.recorder.read()
        return coordinator_arrays({a: (s.ctrl.agent.model.d, s.ctrl.agent.model.m) for a, s in self.served.items()},
                                  rows, static)

    def save(self, directory: Path) -> None:
        self.recorder.save(directory, self.counters())
        if self.downlinks:
            from cmda.transport.emulated import save_traces

            save_traces(directory, list(self.downlinks.values()))

