"""The agent node: one loop that drives the agent's engine over a transport, under any clock.

Per step ``t``: at the tick of ``t`` (the clock's) publish the observation; hand every command
that comes to the engine; the *window* of ``t`` closes when the command for ``t`` arrives (or,
from an emulated link in virtual time, the Envelope of step ``t``: what has arrived by the
clock's cutoff is released), or when the clock's deadline for ``t`` passes (a deadline miss).
Then the engine applies one step (``sat_U(u^m + u^a)`` to the true plant, ``K`` update) and the
node publishes its telemetry. The join (step 0) has no deadline, since the coordinator solves the
governor first; its answer anchors the clock. A lost coordinator (liveliness token gone, or
silence for ``coordinator_timeout`` while waiting without a deadline) is reported once; the
engine then plays the buffered plan, then the fallback, paced by the clock's deadlines (a
clock without deadlines plays on at once).

Drivers: :meth:`run` blocks on the inbox (a process over Zenoh); :meth:`poll` handles what the
inbox holds and what the clock says is due, and returns (the in-process scheduler,
:mod:`cmda.harness.inproc`, and tests). Transport callbacks only enqueue.

Nothing reaches :meth:`agent.engine.AgentEngine.offer` unchecked: every payload is bounded in
size and decoded (:meth:`cmda.node.base.NodeBase.accept`), checked against the scenario
(:func:`cmda.wire.validate.check_command`: an ``N x m`` plan of finite numbers for a step in
``[own step - 4N, own step]``; Envelopes likewise) and then passes the incarnation gate
(:mod:`agent.gate`, in :meth:`_admit`): the agent follows one coordinator incarnation at a time.
Anything else is dropped and counted per reason.
"""

from __future__ import annotations

import queue
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from agent import gate
from agent.buffer import FALLBACK
from agent.contact import Contact
from agent.core import AgentParams
from agent.engine import AgentEngine
from agent.hosting import Hosted
from agent.records import META_PERIOD_S, Records
from cmda.models import ancillary_gain
from cmda.node.base import NodeBase
from cmda.node.clock import Clock, LinkSender, LockstepClock
from cmda.records import StreamWriter
from cmda.scenario.experiment import Experiment
from cmda.transport.base import Transport
from cmda.wire import codec, keys, validate
from cmda.wire.messages import AgentInfo, Command, Envelope, Event, FallbackLaw, FinalAck

TOKEN = "__coordinator_token__/"  # inbox marker: a coordinator token appeared (b"1") or disappeared (b"0")
LAG = 4  # a command older than LAG * N steps is dropped (no element of it could still be played)
STATUS_PERIOD_S = 1.0  # while lost, the status is repeated this often (a restarted coordinator learns the join)
STALL_PERIODS = 2      # realtime: a tick overdue by more than this many periods is a stall of this process


class AgentNode(Contact, Records, Hosted, NodeBase):
    def __init__(self, exp: Experiment, agent_id: str, transport: Transport, run_id: str, *,
                 clock: Clock | None = None, adapt: bool = True, steps: int | None = None, uplink: Any = None,
                 state_file: Path | None = None, monotonic: Any = time.monotonic, record_dir: Path | None = None,
                 inbox: Any = None):
        super().__init__(run_id, agent_id, monotonic=monotonic)
        if inbox is not None:  # a host's (agent/host.py): its put also wakes the host
            self.inbox = inbox
        self.exp, self.tr = exp, transport
        self.spec = spec = exp.agent(agent_id)
        rt = exp.runtime
        self.fallback = rt.fallback
        self.clock: Clock = clock if clock is not None else LockstepClock(exp.dt, rt.deadline)
        params = AgentParams(spec.model, spec.features, spec.W, spec.U, exp.Gamma, exp.epsilon, exp.dt, adapt)
        own = ancillary_gain(spec.model, spec.x_e, spec.u_e, spec.mpc.Q, spec.mpc.R)
        self.own_gain = own[0] if own is not None else None  # K_f: this agent's own design (checks the law's K)
        self.engine = AgentEngine(params, spec.x0, steps=steps if steps is not None else exp.steps,
                                  fallback=rt.fallback, use_buffer=rt.plan_buffer,
                                  plan_gain=self.own_gain if rt.plan_feedback else None)
        self.steps = self.engine.steps
        self.state_file = Path(state_file) if state_file else None
        # record_dir: stream every step to <dir>/agent-<id>.<k>.rec (readable after a SIGKILL); else in memory
        self.recorder = StreamWriter(f"agent-{agent_id}", record_dir)
        self._meta_at = -np.inf
        self.meta_period = META_PERIOD_S  # seconds between rewrites of the record's counters (a host: longer)
        self.done = False
        self.final_acked = False  # the coordinator has taken the final observation (FinalAck)
        self.coordinator_lost = False
        self.lost_since: float | None = None   # monotonic time the coordinator was lost
        self.losses, self.lost_total = 0, 0.0  # how often and how long [s] over the run
        self.stalls = 0                        # realtime: times this process was frozen past a tick
        self._status_at = -np.inf              # monotonic time of the last status
        self._last_source: int | None = None
        self._paced_at: float | None = None    # lockstep while lost: when the open window began (wall clock)
        self.coordinator_seen = threading.Event()  # set on the transport's thread when a coordinator token appears
        self.gate = gate.Gate()
        self.shapes = validate.Shapes(spec.model.d, spec.model.m, spec.mpc.horizon)
        self._max_cmd = self.shapes.command_bytes
        self._max_env = max(validate.Shapes.envelope_bytes(self._max_cmd),
                            self.shapes.fallback_law_bytes(max(spec.governor.horizon, spec.governor.max_horizon or 0)))
        self._k_down = f"{agent_id}/down"
        self._started = False
        self._open: int | None = None  # the step whose window is open (its observation is out)
        self.batched = False  # hosted (agent/host.py): a closed window's step waits in _pending for the host
        self.obs_sink: Any = None  # hosted with runtime.host_messages: observations go to the host's batch
        self._pending: tuple[bool, bool] | None = None  # (received, deadline_missed) of the step to apply
        self._heard_at = 0.0  # monotonic time of the last message or opened window (the host's silence check)
        self._done_at: float | None = None
        self._k_cmd = keys.cmd(run_id, agent_id)
        self._k_obs = keys.obs(run_id, agent_id)
        self._k_tel = keys.telemetry(run_id, "agent", agent_id)
        self._k_info = keys.telemetry(run_id, "agent_info", agent_id)
        self._k_event = keys.telemetry(run_id, "event", agent_id)
        self._k_status = keys.telemetry(run_id, "status", agent_id)
        # netem: this agent's uplink (a netem.Link, None: no emulation); the downlink is the coordinator's
        self.uplink: LinkSender | None = None
        if uplink is not None:
            self.uplink = self.clock.link_sender(uplink, lambda data: self.tr.publish(self._k_obs, data), self.header)
            self._k_link = keys.telemetry(run_id, "link", f"{agent_id}-up")
        transport.subscribe(self._k_cmd, self.enqueue)
        transport.watch_liveliness(keys.all_alive(run_id, keys.COORDINATOR), self._on_coordinator)

    @property
    def resumed_from(self) -> int | None:
        return self.engine.resumed_from

    def _on_coordinator(self, key: str, alive: bool) -> None:  # the transport's thread: only enqueue
        self.inbox.put((TOKEN + key, b"1" if alive else b"0"))
        if alive:
            self.coordinator_seen.set()

    # ----------------------------------------------------------------- restarts

    # ----------------------------------------------------------------- publishing

    def start(self) -> None:
        """Declare the token, publish the agent's info, its status and the observation of its first step."""
        self.tr.declare_token(keys.alive(self.run_id, "agent", self.sender))
        self.publish_info()
        self._started = True
        self.clock.start(self.engine.step)
        self.publish_status()
        self._open_window()

    def publish_info(self) -> None:
        s = self.spec
        info = AgentInfo(self.header(self.engine.step), s.X.lo, s.X.hi, s.U.lo, s.U.hi, -s.W, self.exp.dt,
                         self.steps)
        self.tr.publish(self._k_info, codec.encode(info))

    def event(self, level: str, text: str) -> None:
        self.log(level, text)
        self.tr.publish(self._k_event, codec.encode(Event(self.header(self.engine.step), level, text)))

    def _publish_obs(self, final: bool = False) -> None:
        t = self.engine.step
        obs = self.engine.observation(self.header(t), sent_at=time.perf_counter(), final=final)
        if self.obs_sink is not None and self.uplink is None and not final:
            return self.obs_sink(obs)  # its host's batch of this turn (agent/hostwire.py)
        data = codec.encode(obs)
        if self.uplink is None or final or t == 0:
            # the join (step 0) and the final observation are control-plane: never emulated
            self.tr.publish(self._k_obs, data)
        else:
            self.uplink.send(data, t, self.clock.tick_at(t))
        if self.uplink is not None and not final:
            from cmda.transport.emulated import link_telemetry

            self.tr.publish(self._k_link, codec.encode(link_telemetry(self.header(t), self.uplink)))

    # ----------------------------------------------------------------- the step window

    def _open_window(self) -> None:
        self._open = self.engine.step
        self._opened_at = self._heard_at = self._monotonic()
        self._publish_obs()

    def _deadline(self, t: int) -> float | None:
        return None if t == 0 else self.clock.deadline(t)  # the join waits for the governor

    def _close(self, *, received: bool, deadline_missed: bool = False) -> None:
        """The window of the current step has closed: apply the step and publish what follows (hosted: the
        step is left pending for the host, which applies many agents' steps at once, agent/hosting.py)."""
        if self.batched:
            self._pending = (received, deadline_missed)
            return
        self._closed(self.engine.advance(received=received, deadline_missed=deadline_missed))

    def _closed(self, report: Any) -> None:
        t, self._open = self._open, None
        self._record()
        self._persist()
        self.tr.publish(self._k_tel, codec.encode(report.telemetry(self.header(report.step))))
        if report.source != self._last_source:
            if report.source == FALLBACK and self._last_source is not None:
                law = self.engine.law
                how = (f"its fallback law (certificate region {self.engine.region()})" if law is not None
                       and self.fallback == "feedback" else f"the '{self.fallback}' fallback")
                self.event("warn", f"plan ran out at step {report.step}: applying {how}")
            elif self._last_source == FALLBACK:
                self.event("info", f"back on the coordinator's plan at step {report.step}")
            self._last_source = report.source
            self.publish_status()
        elif self.coordinator_lost and self._monotonic() - self._status_at >= STATUS_PERIOD_S:
            self.publish_status()
        if self.engine.done:
            self._finish()
        elif t == 0:
            self.clock.start(1)  # the join's answer anchors the clock: the governor's solve is not plant time

    def _finish(self) -> None:
        if self.uplink is not None:
            self.uplink.finish(self.clock.tick_at(self.engine.step))
        self.engine.finish()
        self._publish_obs(final=True)
        self.done = True
        self._done_at = self._monotonic()

    def _on_message(self, key: str, payload: bytes) -> None:
        self._heard_at = self._monotonic()
        if key.startswith(TOKEN):
            return self._on_token(key[len(TOKEN):], payload == b"1")
        if isinstance(payload, Command):  # a row of its host's CommandBatch, which the host accepted as a whole
            msg: Any = payload
        else:
            msg = self.accept(payload, (Command, Envelope, FallbackLaw, FinalAck), sender=keys.COORDINATOR,
                              max_bytes=self._max_env)
        if isinstance(msg, FinalAck):
            if self.done and msg.incarnation == self.gate.current:
                self.final_acked = True
            return
        if msg is None or self.done:
            return
        if isinstance(msg, Envelope):
            return self._on_envelope(msg)
        if isinstance(msg, FallbackLaw):
            return self._on_law(msg)
        if self._admit(msg):
            self._on_command(msg)

    def _window(self) -> tuple[int, int]:
        own = self.engine.step
        return own - LAG * self.shapes.horizon, own

    def _admit(self, cmd: Command) -> bool:
        """Check a decoded command against the scenario and the incarnation gate; False: dropped and counted."""
        try:
            validate.check_command(cmd, self.shapes, window=self._window())
        except validate.DecodeError as exc:
            self.reject(validate.reason(exc), str(exc))
            return False
        self.gate, v = gate.on_command(self.gate, cmd.incarnation, cmd.plan_id)
        if not v.accepted:
            self.reject(v.reason, f"a command of incarnation {cmd.incarnation} (plan {cmd.plan_id}); following "
                                  f"{self.gate.current or 'none'}", level="info" if v.reason == gate.STALE else "warn")
            return False
        if v.adopted:
            was = f" instead of {v.replaced} (its token is gone)" if v.replaced else ""
            self.event("info", f"following coordinator incarnation {v.adopted}{was} at step {self.engine.step}")
        return True

    def _on_token(self, key: str, alive: bool) -> None:
        inc = keys.incarnation_of(key)
        self.gate, ev = gate.on_token(self.gate, inc, alive)
        if ev.bad:
            self.reject(gate.BAD_TOKEN, f"a coordinator token that names no incarnation: {key[:120]!r}")
        if self.done:
            return
        if ev.lost:
            self._lose(f"the liveliness token of incarnation {ev.lost} disappeared")
        elif ev.resumed and self.coordinator_lost:
            self._found(f"coordinator incarnation {ev.resumed} back at step {self.engine.step}")
        elif not alive and self.gate.current is None and not self.gate.alive:
            self._lose("its liveliness token disappeared before it sent a command")
        if alive and self._started:
            self.publish_status()  # a (new) coordinator learns where this agent stands

    def _on_command(self, cmd: Command) -> None:
        self.engine.offer(cmd, received_at=time.perf_counter())
        if self.coordinator_lost:
            self._found(f"coordinator back at step {self.engine.step}")
        if cmd.start_step == self._open:
            self._close(received=True)

    def _on_envelope(self, env: Envelope) -> None:
        """The coordinator's step ``s`` has passed (virtual time); release what has arrived by our cutoff."""
        try:
            validate.check_envelope(env, self._k_down, max_payload=self._max_cmd, window=self._window())
        except validate.DecodeError as exc:
            return self.reject(validate.reason(exc), str(exc))
        if env.deliver_at.size:
            cmd = self.accept(env.payload, Command, sender=keys.COORDINATOR, max_bytes=self._max_cmd)
            if cmd is not None and self._admit(cmd):
                for t_arr in env.deliver_at:
                    self.engine.offer(cmd, float(t_arr))
        if not self.gate.alive:  # an envelope tells that a step has passed only while a coordinator is there
            if not env.deliver_at.size:
                self.reject(gate.NO_TOKEN, f"an envelope of step {env.header.step} while no coordinator token is "
                                           f"alive")
            return
        t = self._open
        if t is None or env.header.step != t:
            return
        self.engine.release(self.clock.cutoff(t), received_at=time.perf_counter())
        self._close(received=self.engine.has_plan_for(t))

    # ----------------------------------------------------------------- the loop

    def _turn(self, timeout: float | None) -> int | None:
        """One turn of the loop: open the next window at its tick, close the open one at its deadline, or
        handle one message. ``timeout`` None never blocks and returns None when nothing is due;
        otherwise it is how long the coordinator may stay silent while a window waits without deadline."""
        if self._pending is not None:  # hosted: nothing happens until the host has applied the step
            return None
        t = self.engine.step
        if self._open is None:  # between windows: the tick of t
            tick = self.clock.tick_at(t)
            period = getattr(self.clock, "period", None)
            late = -self.clock.until(tick)
            if period is not None and late > STALL_PERIODS * period:
                # this process was frozen (SIGSTOP, starved): the plant's clock resumes from here, without a
                # burst of the ticks it slept through
                self.stalls += 1
                self.event("warn", f"stalled {late:.2f} s before step {t}: its clock re-anchored there")
                self.clock.start(t)
                tick = self.clock.tick_at(t)
            if timeout is None and self.clock.until(tick) > 0:
                return None
            self.clock.sleep_until(tick)
            self._open_window()
            return 0
        deadline = self._deadline(t)
        paced = deadline is None and self.coordinator_lost  # lockstep, no coordinator: dt of wall time per step
        if deadline is not None:
            wait: float | None = self.clock.until(deadline)
            if wait <= 0:
                self._close(received=False, deadline_missed=True)
                return 0
        elif paced:
            wait = max(0.0, self._opened_at + self.exp.dt - self._monotonic())
        else:
            wait = timeout
        try:
            if timeout is None or not wait:
                key, payload = self.inbox.get_nowait()
            else:
                key, payload = self.inbox.get(timeout=wait)
        except queue.Empty:
            if paced:
                if wait > 0 and timeout is None:
                    return None  # poll(): not due yet
                self._close(received=False)  # the plant's clock has run one step without a coordinator
                return 0
            if timeout is None:
                return None
            if deadline is None:
                self._lose(f"no command for step {t} within {timeout:g} s")
            return 0
        try:
            self._on_message(key, payload)
        except Exception as exc:  # noqa: BLE001 - no input from the wire ends a node (issue #21)
            self.reject("internal-error", f"{type(exc).__name__}: {str(exc)[:200]}", level="error")
        return 1

    def run(self, stop: Any = None, *, coordinator_timeout: float | None = None) -> None:
        """Start, then drive the node until its last step (or until ``stop`` is set), blocking on the inbox."""
        timeout = coordinator_timeout or self.exp.runtime.coordinator_timeout
        self.start()
        while not self.done and not (stop is not None and stop.is_set()):
            self._turn(timeout)
        # stay until the coordinator has taken the final observation (bounded: lease), so that leaving is
        # never mistaken for a loss; a coordinator that is gone or never answers costs at most that long
        t_end = self._monotonic() + self.exp.runtime.lease
        while (self.done and not self.final_acked and not self.coordinator_lost and self._monotonic() < t_end
               and not (stop is not None and stop.is_set())):
            try:
                key, payload = self.inbox.get(timeout=0.05)
            except queue.Empty:
                continue
            self._on_message(key, payload)

    def poll(self) -> int:
        """Handle what the inbox holds and what the clock says is due, without blocking; the number of
        messages handled. Call :meth:`start` first."""
        if not self._started:
            raise RuntimeError(f"agent {self.sender}: poll() before start()")
        n = 0
        while not self.done:
            got = self._turn(None)
            if got is None:
                break
            n += got
        return n

    # ----------------------------------------------------------------- outputs
