"""The agent engine: everything an agent knows and does per step, sans IO.

No transport, no clock, no threads: the node (``agent/node.py``) decides *when* a step's window
closes and passes every timestamp in. The engine holds the state ``(step, x, K)``, the newest
command plan and the copies an emulated link still has in flight (virtual time), chooses ``u^m``
(:func:`agent.buffer.select`: fresh command, buffered plan, or fallback), steps the numeric
core (:func:`agent.core.step`), counts and records.

Per step ``t``::

    obs = engine.observation(header, sent_at=now)      # x_t, u^a_t, what was applied at t-1
    engine.offer(cmd, received_at=now)                 # any number of commands, any order
    report = engine.advance(received=..., deadline_missed=...)
    report.telemetry(header)                           # -> AgentTelemetry
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from agent import adaptive
from agent import buffer as buf
from agent.core import AgentParams, AgentState, StepOutput, adaptive_component, initial_state, step
from cmda.records import percentiles
from cmda.wire.messages import AgentTelemetry, Command, Header, Observation

RECORDS = ("x", "u_mpc", "u_adapt", "u", "K", "V_a", "source", "saturated", "x_ref", "u_ref", "rtt_ms")
_DUE_TOL = 1e-12  # an emulated copy due exactly at the cutoff is in time


@dataclass(frozen=True)
class StepReport:
    """What one step did: the fields of :class:`cmda.wire.messages.AgentTelemetry` but the header."""

    step: int
    t: float
    x: np.ndarray          # x_t (before the step)
    x_ref: np.ndarray      # x^r_t of the command for t (nan if none)
    u_ref: np.ndarray
    u_m: np.ndarray
    u_a: np.ndarray        # applied adaptive component (0 when the fallback drops it)
    u: np.ndarray
    K: np.ndarray          # K_{t+1}
    weight_error: float    # ||K_{t+1} + W||_F
    V_a: float             # V_a(K_{t+1})
    source: int
    saturated: bool
    deadline_misses: int
    rtt_ms: float

    def telemetry(self, header: Header) -> AgentTelemetry:
        return AgentTelemetry(header, self.t, self.x, self.x_ref, self.u_ref, self.u_m, self.u_a, self.u, self.K,
                              self.weight_error, self.V_a, self.source, self.saturated, self.deadline_misses,
                              self.rtt_ms)


class AgentEngine:
    """One agent from step 0 in ``x0`` with ``K = 0``, to step ``steps``; ``fallback`` and ``use_buffer``
    as in :func:`agent.buffer.select`."""

    def __init__(self, params: AgentParams, x0: np.ndarray, *, steps: int, fallback: str, use_buffer: bool = True):
        self.params, self.steps = params, steps
        self.fallback, self.use_buffer = fallback, use_buffer
        self.W, self.Gi = params.W, params.Gamma_inv
        self.state: AgentState = initial_state(x0, params.model.m, params.features.q)
        self.resumed_from: int | None = None
        self.plan: buf.Plan | None = None
        self.last_u_m = np.zeros(params.model.m)
        self.last_sel: buf.Selection | None = None
        self.last_cmd: Command | None = None
        self.held: list[tuple[float, int, Command]] = []  # emulated copies in flight: (arrival, plan id, cmd)
        self.sent_at: dict[int, float] = {}  # step -> when its observation was sent (node's timestamps)
        self.rtt_ms: list[float] = []
        self.deadline_misses = 0
        self.commands_missed = 0
        self.plan_steps = 0
        self.fallback_steps = 0
        self.saturated_steps = 0
        self.nonfinite_inputs = 0  # non-finite u^m (or weight updates) replaced before they reached the plant
        self._V_next: float | None = None  # V_a of the K the next step starts from
        self.rec: dict[str, list[Any]] = {k: [] for k in RECORDS}

    @property
    def step(self) -> int:
        return self.state.step

    @property
    def done(self) -> bool:
        return self.state.step >= self.steps

    # ----------------------------------------------------------------- restarts

    def restore(self, step: int, x: np.ndarray, K: np.ndarray, last_u_m: np.ndarray) -> None:
        """Continue from ``(step, x, K)`` of an earlier incarnation (raises ValueError on a shape mismatch)."""
        if K.shape != self.state.K.shape or x.shape != self.state.x.shape:
            raise ValueError(f"expected K {self.state.K.shape} and x {self.state.x.shape}, "
                             f"got K {K.shape} and x {x.shape}")
        self.state = AgentState(int(step), x, K)
        self.last_u_m = last_u_m
        self.resumed_from = int(step)

    def snapshot(self) -> dict[str, Any]:
        """What a restart needs: ``restore(**snapshot())``-compatible keys ``step, x, K, last_u_m``."""
        return {"step": self.state.step, "x": self.state.x, "K": self.state.K, "last_u_m": self.last_u_m}

    # ----------------------------------------------------------------- in

    def observation(self, header: Header, *, sent_at: float, final: bool = False) -> Observation:
        """The observation of the current step; ``sent_at`` (any monotonic clock) starts its round trip."""
        s = self.state
        _, u_a = adaptive_component(self.params, s)
        sel = self.last_sel
        self.sent_at[s.step] = sent_at
        return Observation(header, s.x, u_a, sel.plan_id if sel else -1, sel.plan_index if sel else -1,
                           self.last_u_m, sel.source if sel else -1, final)

    def offer(self, cmd: Command, arrival: float | None = None, *, received_at: float | None = None) -> None:
        """A command has arrived (``arrival`` None; ``received_at`` on the clock of ``sent_at`` closes its
        round trip) or will arrive at virtual time ``arrival`` (an emulated link: held until
        :meth:`release` reaches it). The newest plan wins."""
        if arrival is not None:
            self.held.append((float(arrival), cmd.plan_id, cmd))
            return
        sent = self.sent_at.pop(cmd.start_step, None)
        if sent is not None and received_at is not None:
            self.rtt_ms.append((received_at - sent) * 1e3)
        incoming = buf.Plan(cmd.plan_id, cmd.start_step, cmd.u_plan)
        if buf.newer(self.plan, incoming):
            self.plan = incoming
            self.last_cmd = cmd

    def release(self, cutoff: float, *, received_at: float) -> None:
        """Offer the held copies that arrive by virtual time ``cutoff``, in arrival order."""
        self.held.sort(key=lambda p: (p[0], p[1]))
        due = [p for p in self.held if p[0] <= cutoff + _DUE_TOL]
        self.held = [p for p in self.held if p[0] > cutoff + _DUE_TOL]
        for _, _, cmd in due:
            self.offer(cmd, received_at=received_at)

    def has_plan_for(self, t: int) -> bool:
        """The plan held starts at step ``t`` (its command arrived)."""
        return self.plan is not None and self.plan.start_step == t

    # ----------------------------------------------------------------- step

    def advance(self, *, received: bool, deadline_missed: bool = False) -> StepReport:
        """Apply one step with the best available ``u^m``; ``received``: the command for this step arrived
        in its window; ``deadline_missed``: the window closed by its deadline."""
        t, m = self.state.step, self.params.model.m
        sel = buf.select(self.plan, t, self.fallback, self.last_u_m, m, self.use_buffer)
        if not np.all(np.isfinite(sel.u_m)):  # never reaches the plant (a validated command cannot carry one)
            self.nonfinite_inputs += 1
            held = self.last_u_m if np.all(np.isfinite(self.last_u_m)) else np.zeros(m)
            sel = buf.select(None, t, self.fallback, held, m, self.use_buffer)
        if deadline_missed:
            self.deadline_misses += 1
        if not received:
            self.commands_missed += 1
        if sel.source == buf.PLAN:
            self.plan_steps += 1
        elif sel.source == buf.FALLBACK:
            self.fallback_steps += 1
        s0 = self.state
        self.state, out = step(self.params, s0, sel.u_m, sel.apply_adaptive)
        if not np.all(np.isfinite(out.K_next)):  # keep the weights finite: skip a non-finite update
            self.nonfinite_inputs += 1
            self.state = AgentState(self.state.step, self.state.x, s0.K)
            out = replace(out, K_next=s0.K)
        self.last_sel, self.last_u_m = sel, np.asarray(sel.u_m, float)
        return self._record(s0, out, sel)

    def _record(self, s0: AgentState, out: StepOutput, sel: buf.Selection) -> StepReport:
        r, d, m = self.rec, self.params.model.d, self.params.model.m
        r["x"].append(s0.x)
        r["u_mpc"].append(out.u_m)
        r["u_adapt"].append(out.u_a if sel.apply_adaptive else np.zeros_like(out.u_a))
        r["u"].append(out.u)
        r["K"].append(s0.K)
        V_t = self._V_next if self._V_next is not None else adaptive.lyapunov(s0.K, self.W, self.Gi)
        r["V_a"].append(V_t)
        r["source"].append(sel.source)
        r["saturated"].append(out.saturated)
        self.saturated_steps += int(out.saturated)
        c = self.last_cmd
        x_ref = c.x_ref if c is not None and c.start_step == s0.step else np.full(d, np.nan)
        u_ref = c.u_ref if c is not None and c.start_step == s0.step else np.full(m, np.nan)
        r["x_ref"].append(x_ref)
        r["u_ref"].append(u_ref)
        rtt = self.rtt_ms[-1] if self.rtt_ms and sel.source == buf.FRESH else float("nan")
        r["rtt_ms"].append(rtt)
        Kn = out.K_next
        self._V_next = adaptive.lyapunov(Kn, self.W, self.Gi)  # V_a(K_{t+1}): reported now, recorded next
        return StepReport(s0.step, s0.step * self.params.dt, s0.x, x_ref, u_ref, out.u_m, r["u_adapt"][-1], out.u,
                          Kn, float(np.linalg.norm(Kn + self.W)), self._V_next, sel.source, out.saturated,
                          self.deadline_misses, rtt)

    def finish(self) -> None:
        """Close the records with the final state ``x_T``, ``K_T``, ``V_a(K_T)``."""
        self.rec["x"].append(self.state.x)
        self.rec["K"].append(self.state.K)
        self.rec["V_a"].append(self._V_next if self._V_next is not None
                               else adaptive.lyapunov(self.state.K, self.W, self.Gi))

    # ----------------------------------------------------------------- out

    def arrays(self) -> dict[str, np.ndarray]:
        r = self.rec
        T = len(r["u"])
        out = {k: np.asarray(v, dtype=float) for k, v in r.items()}
        out["t"] = (np.arange(T + 1) + (self.resumed_from or 0)) * self.params.dt
        out["source"] = np.asarray(r["source"], dtype=np.int8)
        out["saturated"] = np.asarray(r["saturated"], dtype=bool)
        return out

    def counters(self) -> dict[str, Any]:
        return {"steps": len(self.rec["u"]), "deadline_misses": self.deadline_misses,
                "commands_missed": self.commands_missed, "plan_steps": self.plan_steps,
                "fallback_steps": self.fallback_steps, "saturated_steps": self.saturated_steps,
                "nonfinite_inputs": self.nonfinite_inputs,
                "round_trip_ms": percentiles(self.rtt_ms), "resumed_from": self.resumed_from}
