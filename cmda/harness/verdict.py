"""The verdict of a run: ``ok``, ``degraded`` or ``failed``, with the reasons (docs/reliability.md).

``failed``: the run is not a valid result -- an agent left ``X`` by more than the scenario's
``verdict.state_tolerance`` (a diverging plant does), its state or input is not finite, or it left no
record; the coordinator failed (governor infeasible, a solver error).
``degraded``: a valid run that did not go as designed -- more failed MPC solves or deadline misses
than the scenario's rates allow, an agent that lost its coordinator or that the coordinator lost at
any time of the run (``verdict.degrade_on_lost``), an agent the coordinator gave up, a node that was
restarted, steps missing from a record. Lost messages alone are not a degradation: a lossy run whose
agents play the plan they hold when a message is lost is ``ok`` (a window that closed because an
emulated link dropped its observation or command is counted apart, ``deadline_misses_link``).
A node whose controller could not be designed (its governor is infeasible) fails the run.
``cmda run`` exits 0 only for ``ok``, 3 for ``degraded`` (0 with ``--allow-degraded``), 1 for ``failed``.
Pure: ``judge(experiment, metrics)`` reads the metrics :mod:`cmda.harness.report` builds.
"""

from __future__ import annotations

from typing import Any

from cmda.scenario.experiment import Experiment

OK, DEGRADED, FAILED = "ok", "degraded", "failed"


def judge(exp: Experiment, met: dict[str, Any]) -> dict[str, Any]:
    v = exp.verdict
    failed: list[str] = []
    degraded: list[str] = []
    coord = met.get("coordinator", {})
    if coord.get("failed"):
        failed.append(f"the coordinator failed: {coord['failed']}")
    if coord.get("rejected", {}).get("internal-error"):
        degraded.append(f"the coordinator could not handle {coord['rejected']['internal-error']} message(s) (an "
                        f"internal error, logged; the run went on)")
    for aid in met.get("missing_agents", []):
        failed.append(f"agent {aid} left no record")
    for r in met.get("restarts", []) or []:
        degraded.append(f"{r['node']} died ({r['signal']}) and was restarted")
    for aid, m in met.get("agents", {}).items():
        if m.get("design_failed"):
            failed.append(f"agent {aid}: no controller: {m['design_failed']}")
        if m.get("given_up"):
            degraded.append(f"the coordinator gave up agent {aid} ({m['given_up']})")
        if m.get("missing_steps"):
            ms = m["missing_steps"]
            degraded.append(f"agent {aid}: its record misses {len(ms)} steps ({ms[0]}..{ms[-1]})")
        if m.get("rejected", {}).get("internal-error"):
            degraded.append(f"agent {aid} could not handle {m['rejected']['internal-error']} message(s) (an internal "
                            f"error, logged; the run went on)")
        if not m.get("finite", True):
            failed.append(f"agent {aid}: non-finite state or input (diverged)")
        viol = float(m.get("max_state_violation", 0.0))
        if m.get("finite", True) and viol > v.state_tolerance:
            what = "diverged, " if viol > v.divergence_margin else ""
            failed.append(f"agent {aid}: {what}constraint violated, the state left X by {viol:.3g} "
                          f"(tolerance {v.state_tolerance:g})")
        solves, fails = int(m.get("solves", 0)), int(m.get("mpc_failures", 0))
        if fails and fails > v.mpc_failure_rate * max(1, solves):
            degraded.append(f"agent {aid}: MPC failures in {fails} of {solves} solves "
                            f"(rate {fails / max(1, solves):.3g} > {v.mpc_failure_rate:g})")
        steps, misses = int(m.get("steps", 0)), int(m.get("deadline_misses", 0))
        if misses and misses > v.deadline_miss_rate * max(1, steps):
            degraded.append(f"agent {aid}: deadline misses in {misses} of {steps} steps "
                            f"(rate {misses / max(1, steps):.3g} > {v.deadline_miss_rate:g})")
        if v.degrade_on_lost and (m.get("coordinator_lost") or m.get("coordinator_losses")):
            degraded.append(f"agent {aid} lost its coordinator ({m.get('coordinator_losses') or 1} time(s), "
                            f"{m.get('lost_s', 0.0):.2f} s, {m.get('fallback_steps', 0)} fallback steps)")
        if v.degrade_on_lost and (m.get("lost_by_coordinator") or m.get("losses_by_coordinator")):
            degraded.append(f"the coordinator lost agent {aid} ({m.get('losses_by_coordinator') or 1} time(s))")
    for name, c in (met.get("couplings") or {}).items():  # issue #27: the true closed loop keeps each coupling
        if float(c.get("least_slack", 0.0)) < -v.state_tolerance:
            failed.append(f"coupling {name} violated: its least true slack is {c['least_slack']:.3g} at step "
                          f"{c.get('step')} (tolerance {v.state_tolerance:g})")
    status = FAILED if failed else DEGRADED if degraded else OK
    return {"status": status, "reasons": failed + degraded}


def worst(statuses: list[str]) -> str:
    order = {OK: 0, DEGRADED: 1, FAILED: 2}
    return max(statuses, key=lambda s: order.get(s, 2)) if statuses else OK


def summary_line(verdict: dict[str, Any], mode: str | None = None) -> str:
    head = f"verdict{f' ({mode})' if mode else ''}: {verdict['status']}"
    return head if not verdict["reasons"] else head + " -- " + "; ".join(verdict["reasons"])
