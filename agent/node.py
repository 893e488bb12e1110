"""The agent node: wires the agent's numeric core to a transport.

Per step ``t``: publish the observation (``x_t``, ``u^a_t``, what was applied at ``t-1``),
wait for the command for ``t`` (lockstep: until it comes; realtime: until the deadline),
choose ``u^m`` (fresh command, buffered plan, or fallback), apply ``sat_U(u^m + u^a)`` to the
true plant, update ``K``, publish telemetry. The same class runs in-process (driven by
:meth:`cmda.transport.InprocBus.pump`) and in its own process (driven by :meth:`run`).
"""

from __future__ import annotations

import queue
import time
from pathlib import Path
from typing import Any

import numpy as np

from agent import adaptive
from agent import buffer as buf
from agent.core import AgentParams, AgentState, StepOutput, adaptive_component, initial_state, step
from cmda.node.base import NodeBase
from cmda.records import percentiles, save_record
from cmda.scenario.experiment import Experiment
from cmda.transport.base import Transport
from cmda.transport.inproc import InprocTransport
from cmda.wire import codec, keys
from cmda.wire.messages import AgentInfo, AgentTelemetry, Command, Envelope, Event, Observation


class AgentNode(NodeBase):
    def __init__(self, exp: Experiment, agent_id: str, transport: Transport, run_id: str, *, adapt: bool = True,
                 steps: int | None = None, clock: str = "lockstep", time_scale: float = 1.0,
                 uplink: Any = None, state_file: Path | None = None):
        super().__init__(run_id, agent_id)
        self.exp, self.tr = exp, transport
        spec = exp.agent(agent_id)
        self.spec = spec
        rt = exp.runtime
        self.fallback, self.use_buffer = rt.fallback, rt.plan_buffer
        self.params = AgentParams(spec.model, spec.features, spec.W, spec.U, exp.Gamma, exp.epsilon,
                                  exp.dt, adapt)
        self.steps = steps if steps is not None else exp.steps
        self.clock, self.time_scale = clock, time_scale
        self.state: AgentState = initial_state(spec.x0, spec.model.m, spec.features.q)
        self.state_file = Path(state_file) if state_file else None
        self.resumed_from: int | None = None
        self.plan: buf.Plan | None = None
        self.last_u_m = np.zeros(spec.model.m)
        self.last_sel: buf.Selection | None = None
        self.last_cmd: Command | None = None
        self.done = False
        self.coordinator_lost = False
        self.deadline_misses = 0
        self.commands_missed = 0
        self.plan_steps = 0
        self.fallback_steps = 0
        self.saturated_steps = 0
        self.sent_at: dict[int, float] = {}
        self.rtt_ms: list[float] = []
        # netem: this agent's uplink (a netem.Link, None: no emulation); the downlink is the coordinator's
        self.uplink = None
        self.pending: list[tuple[float, int, Command]] = []  # lockstep: commands not yet arrived (virtual time)
        self.deadline_frac = rt.deadline
        self.Gi = self.params.Gamma_inv
        self._V_next: float | None = None  # V_a of the K the next step starts from
        self.rec: dict[str, list[Any]] = {k: [] for k in
                                          ("x", "u_mpc", "u_adapt", "u", "K", "V_a", "source", "saturated",
                                           "x_ref", "u_ref", "rtt_ms")}
        self._k_cmd = keys.cmd(run_id, agent_id)
        self._k_obs = keys.obs(run_id, agent_id)
        self._k_tel = keys.telemetry(run_id, "agent", agent_id)
        self._k_info = keys.telemetry(run_id, "agent_info", agent_id)
        self._k_event = keys.telemetry(run_id, "event", agent_id)
        self.direct = isinstance(transport, InprocTransport)
        if uplink is not None:
            from cmda.transport.emulated import LockstepSender, RealtimeSender

            self.uplink = (RealtimeSender(uplink, lambda data: self.tr.publish(self._k_obs, data))
                           if clock == "realtime" else LockstepSender(uplink))
            self._k_link = keys.telemetry(run_id, "link", f"{agent_id}-up")
        transport.subscribe(self._k_cmd, self._on_bytes)
        transport.watch_liveliness(keys.all_alive(run_id, keys.COORDINATOR), self._on_coordinator)
        self._coordinator_seen = False

    # ----------------------------------------------------------------- transport callbacks

    def _on_bytes(self, key: str, payload: bytes) -> None:
        if self.direct:
            self.handle(key, payload)
        else:
            self.enqueue(key, payload)

    def _on_coordinator(self, key: str, alive: bool) -> None:
        if alive:
            self._coordinator_seen = True
        elif not self.done:
            self.inbox.put(("__coordinator_lost__", b""))

    # ----------------------------------------------------------------- protocol

    def resume(self) -> bool:
        """Restore ``(step, x, K)`` from the state file of an earlier incarnation, if there is one."""
        if self.state_file is None or not self.state_file.exists():
            return False
        with np.load(self.state_file) as z:
            K, x, step = z["K"], z["x"], int(z["step"])
            last_u_m = z["last_u_m"]
        if K.shape != self.state.K.shape or x.shape != self.state.x.shape:
            raise ValueError(f"{self.state_file}: expected K {self.state.K.shape} and x {self.state.x.shape}, "
                             f"got K {K.shape} and x {x.shape}")
        self.state = AgentState(step, x, K)
        self.last_u_m = last_u_m
        self.resumed_from = step
        self.log("info", f"resumed at step {step} with the learned weights of {self.state_file}")
        return True

    def _persist(self) -> None:
        if self.state_file is None:
            return
        import io

        from cmda.records import atomic_write_bytes

        b = io.BytesIO()
        np.savez(b, step=self.state.step, x=self.state.x, K=self.state.K, last_u_m=self.last_u_m)
        atomic_write_bytes(self.state_file, b.getvalue())

    def start(self) -> None:
        self.tr.declare_token(keys.alive(self.run_id, "agent", self.sender))
        self.publish_info()
        self._publish_obs()

    def publish_info(self) -> None:
        s = self.spec
        info = AgentInfo(self.header(self.state.step), s.X.lo, s.X.hi, s.U.lo, s.U.hi, -s.W, self.exp.dt, self.steps)
        self.tr.publish(self._k_info, codec.encode(info))

    def event(self, level: str, text: str) -> None:
        self.log(level, text)
        self.tr.publish(self._k_event, codec.encode(Event(self.header(self.state.step), level, text)))

    def _publish_obs(self, final: bool = False) -> None:
        s = self.state
        _, u_a = adaptive_component(self.params, s)
        sel = self.last_sel
        obs = Observation(self.header(s.step), s.x, u_a,
                          sel.plan_id if sel else -1, sel.plan_index if sel else -1,
                          self.last_u_m, sel.source if sel else -1, final)
        self.sent_at[s.step] = time.perf_counter()
        data = codec.encode(obs)
        if self.uplink is None or final or s.step == 0:
            # the join (step 0) and the final observation are control-plane: never emulated
            self.tr.publish(self._k_obs, data)
        elif self.clock == "realtime":
            self.uplink.send(data, s.step)
        else:
            arrivals = self.uplink.fate(data, s.step * self.exp.dt, s.step)
            env = Envelope(self.header(s.step), self.uplink.name, arrivals, data if arrivals.size else b"")
            self.tr.publish(self._k_obs, codec.encode(env))
        if self.uplink is not None and not final:
            self._publish_link_telemetry(s.step)

    def _publish_link_telemetry(self, step: int) -> None:
        from cmda.transport.emulated import link_telemetry

        self.tr.publish(self._k_link, codec.encode(link_telemetry(self.header(step), self.uplink)))

    def handle(self, key: str, payload: bytes) -> None:
        """Lockstep handling of one incoming command or emulated-link envelope."""
        msg = self.accept(payload, (Command, Envelope), sender=keys.COORDINATOR)
        if msg is None or self.done:
            return
        if isinstance(msg, Envelope):
            return self._on_envelope(msg)
        self._store(msg)
        if msg.start_step == self.state.step:
            self._advance(received=True)

    def _on_envelope(self, env: Envelope) -> None:
        """The coordinator's step ``s`` has passed; release what has arrived by our deadline."""
        if env.deliver_at.size:
            cmd = self.accept(env.payload, Command, sender=keys.COORDINATOR)
            if cmd is not None:
                for t_arr in env.deliver_at:
                    self.pending.append((float(t_arr), cmd.plan_id, cmd))
        if env.header.step != self.state.step:
            return
        t = self.state.step
        now = (t + self.deadline_frac) * self.exp.dt
        self.pending.sort(key=lambda p: (p[0], p[1]))
        due = [p for p in self.pending if p[0] <= now + 1e-12]
        self.pending = [p for p in self.pending if p[0] > now + 1e-12]
        for _, _, cmd in due:
            self._store(cmd)
        received = self.plan is not None and self.plan.start_step == t
        self._advance(received=received)

    def _store(self, cmd: Command) -> None:
        t_rx = time.perf_counter()
        sent = self.sent_at.pop(cmd.start_step, None)
        if sent is not None:
            self.rtt_ms.append((t_rx - sent) * 1e3)
        incoming = buf.Plan(cmd.plan_id, cmd.start_step, cmd.u_plan)
        if buf.newer(self.plan, incoming):
            self.plan = incoming
            self.last_cmd = cmd

    def _advance(self, *, received: bool) -> None:
        """Apply one step with the best available ``u^m`` and publish what follows."""
        t = self.state.step
        sel = buf.select(self.plan, t, self.fallback, self.last_u_m, self.spec.model.m, self.use_buffer)
        if not received:
            self.commands_missed += 1
        if sel.source == buf.PLAN:
            self.plan_steps += 1
        elif sel.source == buf.FALLBACK:
            self.fallback_steps += 1
        s0 = self.state
        self.state, out = step(self.params, s0, sel.u_m, sel.apply_adaptive)
        self.last_sel, self.last_u_m = sel, np.asarray(sel.u_m, float)
        self._record(s0, out, sel)
        self._persist()
        if self.state.step >= self.steps:
            self._finish()
        elif self.clock != "realtime":
            self._publish_obs()  # realtime: published at the next tick

    def _record(self, s0: AgentState, out: StepOutput, sel: buf.Selection) -> None:
        r = self.rec
        r["x"].append(s0.x)
        r["u_mpc"].append(out.u_m)
        r["u_adapt"].append(out.u_a if sel.apply_adaptive else np.zeros_like(out.u_a))
        r["u"].append(out.u)
        r["K"].append(s0.K)
        V_t = self._V_next if self._V_next is not None else adaptive.lyapunov(s0.K, self.spec.W, self.Gi)
        r["V_a"].append(V_t)
        r["source"].append(sel.source)
        r["saturated"].append(out.saturated)
        self.saturated_steps += int(out.saturated)
        c = self.last_cmd
        x_ref = c.x_ref if c is not None and c.start_step == s0.step else np.full(self.spec.model.d, np.nan)
        u_ref = c.u_ref if c is not None and c.start_step == s0.step else np.full(self.spec.model.m, np.nan)
        r["x_ref"].append(x_ref)
        r["u_ref"].append(u_ref)
        rtt = self.rtt_ms[-1] if self.rtt_ms and sel.source == buf.FRESH else float("nan")
        r["rtt_ms"].append(rtt)
        Kn = out.K_next
        self._V_next = adaptive.lyapunov(Kn, self.spec.W, self.Gi)  # V_a(K_{t+1}): telemetry now, record next
        tel = AgentTelemetry(self.header(s0.step), s0.step * self.exp.dt, s0.x, x_ref, u_ref, out.u_m,
                             r["u_adapt"][-1], out.u, Kn, float(np.linalg.norm(Kn + self.spec.W)),
                             self._V_next, sel.source, out.saturated, self.deadline_misses, rtt)
        self.tr.publish(self._k_tel, codec.encode(tel))

    def _finish(self) -> None:
        if self.uplink is not None:
            self.uplink.finish(self.state.step * self.exp.dt)
        self.rec["x"].append(self.state.x)
        self.rec["K"].append(self.state.K)
        self.rec["V_a"].append(self._V_next if self._V_next is not None
                               else adaptive.lyapunov(self.state.K, self.spec.W, self.Gi))
        self._publish_obs(final=True)
        self.done = True

    # ----------------------------------------------------------------- process drivers

    def run(self, *, coordinator_timeout: float | None = None) -> None:
        """Drive the node from its inbox (Zenoh): lockstep or realtime."""
        timeout = coordinator_timeout or self.exp.runtime.coordinator_timeout
        if self.clock == "realtime":
            return self._run_realtime(timeout)
        self.start()
        while not self.done:
            if self.coordinator_lost:
                self._drain_nonblocking()
                if not self.done:
                    self._advance(received=False)
                continue
            try:
                key, payload = self.inbox.get(timeout=timeout)
            except queue.Empty:
                self._lose_coordinator(f"no command for step {self.state.step} within {timeout:g} s")
                continue
            if key == "__coordinator_lost__":
                self._lose_coordinator("its liveliness token disappeared")
                continue
            self.handle(key, payload)

    def _drain_nonblocking(self) -> None:
        while True:
            try:
                key, payload = self.inbox.get_nowait()
            except queue.Empty:
                return
            if key.startswith("__"):
                continue
            cmd = self.accept(payload, Command, sender=keys.COORDINATOR)
            if cmd is not None:
                self._store(cmd)
                if self.coordinator_lost:
                    self.coordinator_lost = False
                    self.event("info", f"coordinator back at step {self.state.step}")

    def _lose_coordinator(self, why: str) -> None:
        if not self.coordinator_lost:
            self.coordinator_lost = True
            self.event("warn", f"lost the coordinator at step {self.state.step} ({why}); "
                               f"playing the buffered plan, then the '{self.fallback}' fallback")

    def _run_realtime(self, timeout: float) -> None:
        """Tick on the wall clock at ``dt / time_scale``; a late command is a deadline miss."""
        period = self.exp.dt / self.time_scale
        deadline = self.exp.runtime.deadline * period
        self.start()
        # step 0 waits for the first command (the coordinator solves the governor at join)
        while not self.done and self.state.step == 0:
            try:
                key, payload = self.inbox.get(timeout=timeout)
            except queue.Empty:
                self._lose_coordinator(f"no first command within {timeout:g} s")
                self._advance(received=False)
                break
            if key.startswith("__"):
                continue
            self.handle(key, payload)
        t0 = time.perf_counter() - period * self.state.step
        while not self.done:
            t = self.state.step
            tick = t0 + t * period
            delay = tick - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            self._publish_obs()
            received = False
            while True:
                remaining = tick + deadline - time.perf_counter()
                if remaining <= 0:
                    break
                try:
                    key, payload = self.inbox.get(timeout=remaining)
                except queue.Empty:
                    break
                if key.startswith("__"):
                    self._lose_coordinator("its liveliness token disappeared")
                    continue
                cmd = self.accept(payload, Command, sender=keys.COORDINATOR)
                if cmd is None:
                    continue
                self._store(cmd)
                if cmd.start_step == t:
                    received = True
                    break
            if not received:
                self.deadline_misses += 1
            self._advance(received=received)

    # ----------------------------------------------------------------- outputs

    def arrays(self) -> dict[str, np.ndarray]:
        r = self.rec
        T = len(r["u"])
        out = {k: np.asarray(v, dtype=float) for k, v in r.items()}
        out["t"] = (np.arange(T + 1) + (self.resumed_from or 0)) * self.exp.dt
        out["source"] = np.asarray(r["source"], dtype=np.int8)
        out["saturated"] = np.asarray(r["saturated"], dtype=bool)
        return out

    def counters(self) -> dict[str, Any]:
        return {"agent": self.sender, "steps": len(self.rec["u"]), "deadline_misses": self.deadline_misses,
                "commands_missed": self.commands_missed, "plan_steps": self.plan_steps,
                "fallback_steps": self.fallback_steps, "saturated_steps": self.saturated_steps,
                "decode_errors": self.decode_errors, "rejected": dict(self.rejected),
                "round_trip_ms": percentiles(self.rtt_ms),
                "coordinator_lost": self.coordinator_lost, "resumed_from": self.resumed_from, "events": self.events,
                "links": {"up": self.uplink.counters()} if self.uplink is not None else {}}

    def save(self, directory: Path) -> None:
        save_record(directory / f"agent-{self.sender}", self.arrays(), self.counters())
        if self.uplink is not None:
            from cmda.transport.emulated import save_traces

            save_traces(directory, [self.uplink])
