"""The coordinator's membership (issue #20): who is served, lost, back, given up or failed; the joins
(also mid-run, rebuilt from an agent's report), the fallback laws, the run's end, and the counters.

A mixin of :class:`coordinator.node.CoordinatorNode` (it uses the node's transport, clock, served
agents and events): the node module keeps the wire protocol and the serving loop.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from cmda.records import percentiles
from cmda.wire import codec, keys, validate
from cmda.wire.messages import AgentStatus, DesignInfo, FallbackLaw
from coordinator.controller import Joined
from coordinator.fallback import FallbackDesign, design_fallback
from coordinator.mpc import MpcResult, describe_attempts
from coordinator.served import Served, give_up_reason, warm_start

FLUSH_S = 0.5         # a streamed record is appended to this often (and its counters rewritten)


class Membership:
    """Methods of the coordinator node about its agents' membership (see the module docstring)."""

    @property
    def done(self) -> bool:
        """Every agent has finished, been given up or failed, or ``runtime.run_timeout`` has passed."""
        return self.timed_out or all(s.finished for s in self.served.values())

    def housekeeping(self) -> None:
        """Apply the membership timeouts and stream the record (wall clock: the process driver calls this,
        never the in-process one)."""
        now = self._monotonic()
        if self.recorder.directory is not None and now - self._flushed_at >= FLUSH_S:
            self.recorder.flush()
            self.recorder.write_meta(self.counters())
            self._flushed_at = now
        t = self.timeouts
        if t.run is not None and not self.timed_out and now - self.started_at > t.run:
            self.timed_out = True
            left = [a for a, s in self.served.items() if not s.finished]
            self.event("warn", f"runtime.run_timeout = {t.run:g} s passed: stopping, agents {left} have not finished")
        for aid, s in self.served.items():
            why = give_up_reason(s, now, self.started_at, t)
            if why is not None:
                s.given_up = why
                self.event("warn", f"agent {aid} given up: {why}")

    def _liveliness(self, aid: str, alive: bool) -> None:
        s = self.served.get(aid)
        if s is None:
            return
        if alive:
            if s.lost:
                was = s.given_up
                gone = s.back(self._monotonic())
                self.event("info", f"agent {aid} is back after {gone:.2f} s" + (f" (it had been given up: {was})"
                                                                                 if was else ""))
            return
        if not s.done and not s.lost:
            s.lose(self._monotonic())
            noticed = (time.time() - s.last_seen) * 1e3 if s.last_seen else float("nan")
            self.event("warn", f"agent {aid} disappeared at step {s.last_step} "
                               f"(noticed {noticed:.1f} ms after its last message); serving the others")

    def _on_status(self, aid: str, s: Served, st: AgentStatus) -> None:
        """What the agent reports: its join (a coordinator that has not joined it rebuilds from it), the plan
        it holds (the rebuilt MPC's warm start) and whether it holds a fallback law (else it gets one)."""
        try:
            validate.check_status(st, self.shapes[aid])
        except validate.DecodeError as exc:
            return self.reject(validate.reason(exc), f"agent {aid}: {exc}")
        s.last_seen = time.time()
        if s.joined is None:
            s.join = (st.join_step, np.asarray(st.join_x, float))
            warm = warm_start(st.plan_start, st.u_plan, st.header.step, st.join_x, s.ctrl.agent.model)
            if warm is not None and s.last_result is None and st.join_step < st.header.step:
                s.last_result = warm
        elif not st.has_law and s.failed is None:
            self._send_law(aid, s)

    def _law(self, aid: str) -> FallbackDesign | None:
        if aid not in self._laws:
            self._laws[aid] = design_fallback(self.served[aid].ctrl.design)
        return self._laws[aid]

    def _send_law(self, aid: str, s: Served) -> None:
        """The agent's fallback law, straight on ``cmd/<id>`` (control plane: never emulated)."""
        f = self._law(aid)
        if f is None:
            return
        ref = s.joined.ref if s.joined is not None else None
        law = FallbackLaw(self.header(max(s.last_step, 0)), self.incarnation, f.x_e, f.u_e, f.K, f.P,
                          f.level_nominal, f.level_robust, s.joined.offset if s.joined is not None else 0,
                          ref.x if ref is not None else np.zeros((0, f.x_e.size)),
                          ref.u if ref is not None else np.zeros((0, f.u_e.size)))
        self.tr.publish(keys.cmd(self.run_id, aid), codec.encode(law))
        s.law_sent += 1

    def _join(self, aid: str, s: Served, step: int, x: np.ndarray) -> Joined | None:
        """Design the agent's controller: the governor from its join state (reported in its status when it
        joins mid-run; else this observation's), its fallback law; None (the agent failed) when infeasible."""
        j_step, j_x = s.join if s.join is not None and s.join[0] <= step else (step, np.asarray(x, float))
        try:
            joined = s.joined = s.ctrl.join(j_x, offset=j_step)
        except Exception as exc:  # GovernorInfeasible or a solver error: this agent fails, the others go on
            s.failed = f"agent {aid}: {exc}"
            self.failed = self.failed or s.failed
            self.event("error", s.failed)
            return None
        ref = joined.ref
        d = s.ctrl.design
        self.recorder.put_static(f"{aid}/gov_x", ref.x)
        self.recorder.put_static(f"{aid}/gov_u", ref.u)
        self.recorder.put_static(f"{aid}/gov_offset", np.asarray(joined.offset, dtype=np.int64))
        info = DesignInfo(self.header(step), aid, d.X_r.lo, d.X_r.hi, d.U_r.lo, d.U_r.hi, ref.x, ref.u)
        k = keys.telemetry(self.run_id, "design", aid)
        if self.tr.has_subscribers(k):
            self.tr.publish(k, codec.encode(info))
        s.rebuilt = j_step < step
        how = (f"rebuilt from its report (join at step {j_step})" if s.rebuilt else
               f"joined at step {step}" + (" mid-run, without a status: the reference starts here" if step else ""))
        self.event("info" if not step or s.rebuilt else "warn",
                   f"agent {aid} {how}; governor solved in {ref.solve_ms:.1f} ms")
        self._send_law(aid, s)
        return joined

    def prepare(self, budget_s: float | None = None) -> None:
        """Every agent's governor from the scenario's ``x0`` and its MPC, before serving
        (:meth:`AgentController.prepare`); a failing one is left to the join, which reports it. ``budget_s``: stop
        after that long; the others are prepared while the node is idle (:meth:`prepare_next`) or at their join,
        so that a large fleet's first commands do not wait for every agent's governor (issue #22)."""
        t_end = None if budget_s is None else time.perf_counter() + budget_s
        while self._unprepared and (t_end is None or time.perf_counter() < t_end):
            self.prepare_next()

    def prepare_next(self) -> bool:
        """Prepare the next agent not yet prepared nor joined (governor, MPC, fallback law); False when there is
        none."""
        while self._unprepared:
            aid = self._unprepared.pop()
            s = self.served[aid]
            if s.joined is None and s.failed is None:
                try:
                    s.ctrl.prepare()
                    self._law(aid)  # its fallback law (and certificate), sent at the join
                except Exception:  # noqa: BLE001, S110 - the join solves again and reports the failure as an event
                    pass
                return True
        return False

    def _count_solve(self, aid: str, s: Served, step: int, r: MpcResult) -> None:
        """Count a retried or failed solve and report it as an event with the solver's own statuses."""
        s.mpc_retries += int(r.retried)
        if not r.ok:
            s.mpc_failures += 1
            self.event("warn", f"agent {aid} step {step}: MPC failed, the shifted previous plan is applied: "
                               f"{describe_attempts(r.attempts) or r.status}")
        elif r.retried:
            self.event("info", f"agent {aid} step {step}: MPC solved on retry: {describe_attempts(r.attempts)}")

    def counters(self) -> dict[str, Any]:
        agents = {}
        for aid, s in self.served.items():
            d = s.ctrl.design
            agents[aid] = {"joined": s.joined is not None, "done": s.done, "lost": s.lost,
                           "given_up": s.given_up, "failed": s.failed, "losses": s.losses,
                           "lost_s": round(s.lost_total, 3), "rebuilt": s.rebuilt, "superseded": s.superseded,
                           "late": s.late, "deferred": s.deferred, "tardy": s.tardy,
                           "laws_sent": s.law_sent,
                           "fallback": (lambda f: None if f is None else
                                        {"certificate": f.certificate, "level_nominal": f.level_nominal,
                                         "level_robust": f.level_robust, "why": f.why})(self._law(aid)),
                           "mpc_failures": s.mpc_failures, "mpc_retries": s.mpc_retries, "solves": s.solves,
                           "observations_missed": s.observations_missed,
                           "acknowledged": dict(s.acked),
                           "solve_ms": percentiles(s.solve_ms), "step_ms": percentiles(s.step_ms),
                           "governor_ms": s.joined.ref.solve_ms if s.joined is not None else None,
                           "X_r": [d.X_r.lo.tolist(), d.X_r.hi.tolist()], "U_r": [d.U_r.lo.tolist(), d.U_r.hi.tolist()],
                           "ua_max": d.ua_max, "w_prime": d.w_prime if np.isfinite(d.w_prime) else None}
        all_solve = [v for s in self.served.values() for v in s.solve_ms]
        all_step = [v for s in self.served.values() for v in s.step_ms]
        return {"agents": agents, "solve_ms": percentiles(all_solve), "step_ms": percentiles(all_step),
                "decode_errors": self.decode_errors, "rejected": dict(self.rejected), "failed": self.failed,
                "incarnation": self.incarnation, "timed_out": self.timed_out, "ticks": self.tick_counters(),
                "host_messages": self.hostwire_counters(),
                "sessions": ({"impostor_attempts": self.sessions.impostor_attempts,
                              "unknown_sessions": self.sessions.unknown_sessions,
                              "bound": sorted(self.sessions.seen)}
                             if self.sessions is not None else None),
                "events": self.events,
                "links": {aid: {"down": link.counters()} for aid, link in self.downlinks.items()}}
