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
from agent import fallback as fb
from agent.core import AgentParams, AgentState, StepOutput, adaptive_component, initial_state, step
from cmda.records import percentiles
from cmda.wire.messages import AgentTelemetry, Command, Header, Observation

# one row per step (cmda.records streams them): x, K, V_a at the step and after it (x_next, ...), so that a
# record cut short by a SIGKILL still ends in a state
ROW = ("step", "x", "u_mpc", "u_adapt", "u", "K", "V_a", "source", "saturated", "x_ref", "u_ref", "rtt_ms",
       "received", "deadline_missed", "x_next", "K_next", "V_next",
       "x_planned")  # x_planned: the state the applied plan element was planned for (nan: fallback)
RTT_KEPT = 4096  # round trips kept for the node's own percentiles (the record keeps every one)
SENT_KEPT = 512  # send times of observations still waiting for their command
_DUE_TOL = 1e-12  # an emulated copy due exactly at the cutoff is in time


@dataclass(frozen=True)
class Pending:
    """A step chosen but not yet applied (:meth:`AgentEngine.prepare`): the state it starts from and ``u^m``."""

    s0: AgentState
    sel: buf.Selection
    received: bool
    deadline_missed: bool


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
    as in :func:`agent.buffer.select` (``plan_gain``: plan elements applied about the state they were planned
    for), plus ``fallback="feedback"``: the local feedback law of :mod:`agent.fallback` once one has been
    set (:meth:`set_law`; before that it holds like ``hold``)."""

    def __init__(self, params: AgentParams, x0: np.ndarray, *, steps: int, fallback: str, use_buffer: bool = True,
                 plan_gain: np.ndarray | None = None):
        self.params, self.steps = params, steps
        self.fallback, self.use_buffer = fallback, use_buffer
        self.plan_gain = plan_gain  # K_f: plan elements applied about the state they were planned for (buffer.py)
        self.W, self.Gi = params.W, params.Gamma_inv
        self.state: AgentState = initial_state(x0, params.model.m, params.features.q)
        self.join_step, self.join_x = 0, self.state.x.copy()  # what the governor reference is solved from
        self.law: fb.Law | None = None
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
        self.rows: list[dict[str, Any]] = []  # recorded steps not yet taken by the node (take_rows)
        self.steps_done = 0

    @property
    def step(self) -> int:
        return self.state.step

    @property
    def done(self) -> bool:
        return self.state.step >= self.steps

    # ----------------------------------------------------------------- restarts

    def restore(self, step: int, x: np.ndarray, K: np.ndarray, last_u_m: np.ndarray, join_step: int | None = None,
                join_x: np.ndarray | None = None) -> None:
        """Continue from ``(step, x, K)`` of an earlier incarnation (raises ValueError on a shape mismatch);
        ``join_step``/``join_x``: where its reference was solved from (default: step 0 from this ``x0``)."""
        if K.shape != self.state.K.shape or x.shape != self.state.x.shape:
            raise ValueError(f"expected K {self.state.K.shape} and x {self.state.x.shape}, "
                             f"got K {K.shape} and x {x.shape}")
        if join_x is not None and (np.shape(join_x) != x.shape or not 0 <= int(join_step or 0) <= int(step)):
            raise ValueError(f"expected join_x {x.shape} and 0 <= join_step <= step, got join_x {np.shape(join_x)} "
                             f"and join_step {join_step} (step {step})")
        self.state = AgentState(int(step), x, K)
        self.last_u_m = last_u_m
        self.resumed_from = int(step)
        if join_x is not None:
            self.join_step, self.join_x = int(join_step or 0), np.asarray(join_x, float)

    def snapshot(self) -> dict[str, Any]:
        """What a restart needs: ``restore(**snapshot())``-compatible keys ``step, x, K, last_u_m, join_step,
        join_x``."""
        return {"step": self.state.step, "x": self.state.x, "K": self.state.K, "last_u_m": self.last_u_m,
                "join_step": self.join_step, "join_x": self.join_x}

    def set_law(self, law: fb.Law) -> None:
        """The fallback law to run once the plan runs out (checked by the caller: :func:`agent.fallback.check`)."""
        self.law = law

    def region(self) -> int:
        """Where the current state lies in the law's certified level sets (:func:`agent.fallback.region`)."""
        return fb.region(self.law, self.state.x)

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
            if len(self.rtt_ms) > 2 * RTT_KEPT:
                del self.rtt_ms[:-RTT_KEPT]
        incoming = buf.Plan(cmd.plan_id, cmd.start_step, cmd.u_plan, cmd.x_plan, bool(cmd.predicted))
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
        pending = self.prepare(received=received, deadline_missed=deadline_missed)
        return self.complete(pending, *step(self.params, pending.s0, pending.sel.u_m, pending.sel.apply_adaptive))

    def prepare(self, *, received: bool, deadline_missed: bool = False) -> Pending:
        """The first half of :meth:`advance`: choose ``u^m`` and count. The core step of the returned
        :class:`Pending` (``agent.core.step``, or ``step_batch`` over many agents: agent/host.py) goes to
        :meth:`complete`."""
        t, m = self.state.step, self.params.model.m
        mode = "hold" if self.fallback == "feedback" else self.fallback
        sel = buf.select(self.plan, t, mode, self.last_u_m, m, self.use_buffer, x=self.state.x, gain=self.plan_gain)
        if sel.source == buf.FALLBACK and self.fallback == "feedback" and self.law is not None:
            sel = buf.Selection(fb.feedback(self.law, self.state.x, t), True, buf.FALLBACK, -1, -1)
        if not np.all(np.isfinite(sel.u_m)):  # never reaches the plant (a validated command cannot carry one)
            self.nonfinite_inputs += 1
            held = self.last_u_m if np.all(np.isfinite(self.last_u_m)) else np.zeros(m)
            sel = buf.select(None, t, "hold" if mode == "hold" else mode, held, m, self.use_buffer)
        if deadline_missed:
            self.deadline_misses += 1
        if not received:
            self.commands_missed += 1
        if sel.source == buf.PLAN:
            self.plan_steps += 1
        elif sel.source == buf.FALLBACK:
            self.fallback_steps += 1
        return Pending(self.state, sel, received, deadline_missed)

    def complete(self, pending: Pending, state: AgentState, out: StepOutput) -> StepReport:
        """The second half of :meth:`advance`: take the core step's result, record it."""
        s0, sel = pending.s0, pending.sel
        self.state = state
        if not np.all(np.isfinite(out.K_next)):  # keep the weights finite: skip a non-finite update
            self.nonfinite_inputs += 1
            self.state = AgentState(self.state.step, self.state.x, s0.K)
            out = replace(out, K_next=s0.K)
        self.last_sel, self.last_u_m = sel, np.asarray(sel.u_m, float)
        if len(self.sent_at) > SENT_KEPT:  # observations whose command never came (lost): forget the oldest
            for k in sorted(self.sent_at)[:-SENT_KEPT // 2]:
                del self.sent_at[k]
        return self._record(s0, out, sel, pending.received, pending.deadline_missed)

    def _record(self, s0: AgentState, out: StepOutput, sel: buf.Selection, received: bool,
                deadline_missed: bool) -> StepReport:
        d, m = self.params.model.d, self.params.model.m
        V_t = self._V_next if self._V_next is not None else adaptive.lyapunov(s0.K, self.W, self.Gi)
        self.saturated_steps += int(out.saturated)
        c = self.last_cmd
        x_ref = c.x_ref if c is not None and c.start_step == s0.step else np.full(d, np.nan)
        u_ref = c.u_ref if c is not None and c.start_step == s0.step else np.full(m, np.nan)
        rtt = self.rtt_ms[-1] if self.rtt_ms and sel.source == buf.FRESH else float("nan")
        Kn = out.K_next
        self._V_next = adaptive.lyapunov(Kn, self.W, self.Gi)  # V_a(K_{t+1}): reported now, recorded next
        u_adapt = out.u_a if sel.apply_adaptive else np.zeros_like(out.u_a)
        self.rows.append({"step": s0.step, "x": s0.x, "u_mpc": out.u_m, "u_adapt": u_adapt, "u": out.u, "K": s0.K,
                          "V_a": V_t, "source": sel.source, "saturated": out.saturated, "x_ref": x_ref,
                          "u_ref": u_ref, "rtt_ms": rtt, "received": received, "deadline_missed": deadline_missed,
                          "x_next": out.x_next, "K_next": Kn, "V_next": self._V_next,
                          "x_planned": sel.x_planned if sel.x_planned is not None else np.full(d, np.nan)})
        self.steps_done += 1
        return StepReport(s0.step, s0.step * self.params.dt, s0.x, x_ref, u_ref, out.u_m, u_adapt, out.u,
                          Kn, float(np.linalg.norm(Kn + self.W)), self._V_next, sel.source, out.saturated,
                          self.deadline_misses, rtt)

    def finish(self) -> None:
        """The run is over (the records already end in ``x_T``, ``K_T``, ``V_a(K_T)``: every row holds the state
        after its step)."""

    # ----------------------------------------------------------------- out

    def take_rows(self) -> list[dict[str, Any]]:
        """The rows recorded since the last call (the node streams them: memory stays flat)."""
        rows, self.rows = self.rows, []
        return rows

    def arrays(self) -> dict[str, np.ndarray]:
        """The arrays of the rows not taken (all of them unless the node streams)."""
        cols = {k: [r[k] for r in self.rows] for k in ROW}
        return agent_arrays({k: np.asarray(v) for k, v in cols.items()}, self.params.dt)

    def counters(self) -> dict[str, Any]:
        return {"steps": self.steps_done, "deadline_misses": self.deadline_misses,
                "commands_missed": self.commands_missed, "plan_steps": self.plan_steps,
                "fallback_steps": self.fallback_steps, "saturated_steps": self.saturated_steps,
                "nonfinite_inputs": self.nonfinite_inputs,
                "round_trip_ms": percentiles(self.rtt_ms), "resumed_from": self.resumed_from}


def agent_arrays(rows: dict[str, np.ndarray], dt: float) -> dict[str, np.ndarray]:
    """An agent's record arrays from its row columns (:data:`ROW`, steps in order): ``x``, ``K``, ``V_a``
    have one entry more than the inputs (the state after the last step); ``t = step * dt``."""
    if rows.get("step") is None or len(rows["step"]) == 0:
        return {}
    T = len(rows["step"])
    out = {k: np.asarray(rows[k], dtype=float) for k in ("u_mpc", "u_adapt", "u", "x_ref", "u_ref", "rtt_ms")}
    if rows.get("x_planned") is not None:  # x_{t|s} of the applied element (records written before it lack it)
        out["x_planned"] = np.asarray(rows["x_planned"], dtype=float)
    for k in ("x", "K", "V_a"):
        out[k] = np.concatenate([np.asarray(rows[k], dtype=float), np.asarray(rows[f"{k}_next" if k != "V_a" else
                                                                                   "V_next"], dtype=float)[-1:]])
    first = int(rows["step"][0])
    out["t"] = (np.arange(T + 1) + first) * dt
    out["step"] = np.asarray(rows["step"], dtype=np.int64)
    out["source"] = np.asarray(rows["source"], dtype=np.int8)
    out["saturated"] = np.asarray(rows["saturated"], dtype=bool)
    out["received"] = np.asarray(rows["received"], dtype=bool)
    out["deadline_missed"] = np.asarray(rows["deadline_missed"], dtype=bool)
    return out
