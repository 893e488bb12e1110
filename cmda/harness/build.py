"""The build step of ``cmda run`` without running it: what the coordinator builds for each agent.

``cmda check`` and ``cmda run`` both call :func:`references` (the reference governor from the
scenario's initial state) and, when every governor is feasible, :func:`build` (what the
coordinator builds at an agent's join: the shared condensed QP of a linear design, the tracking
MPC on the governor's reference, the fallback law). So a scenario that ``check`` calls runnable
builds in ``run``, and a build that would fail in ``run`` is refused by both with one line
(docs/reliability.md, "Scenario files"). A nonlinear MPC is built here on CasADi's virtual machine
(the generated C of the run is the same NLP; its compiler failing falls back to the same VM).
"""

from __future__ import annotations

from coordinator.controller import scenario_mpc, shared_condensed
from coordinator.design import AgentDesign, design_agent, nominal
from coordinator.fallback import design_fallback
from coordinator.governor import GovernorInfeasible, Reference, solve_governor


class BuildError(RuntimeError):
    """A design that cannot be built: one line naming the scenario, the agent and the step."""


def designs(exp) -> dict[str, AgentDesign]:
    """Every agent's offline design (bounds, sets, LQR terms); a failure is one line naming the agent."""
    out = {}
    for i, a in enumerate(exp.agents):
        try:
            out[a.id] = design_agent(exp, nominal(a))
        except Exception as exc:  # noqa: BLE001 - a DARE or tightening failure: one line for the user
            raise BuildError(f"{exp.source}: agents[{i}] ({a.id}): design: {type(exc).__name__}: {exc}") from None
    return out


def references(exp, designs: dict[str, AgentDesign]) -> dict[str, Reference | GovernorInfeasible]:
    """Each agent's governor reference from its scenario ``x0``, or why none exists."""
    out: dict[str, Reference | GovernorInfeasible] = {}
    for a in exp.agents:
        d, g = designs[a.id], a.governor
        try:
            out[a.id] = solve_governor(a.model, a.x0, a.x_e, a.u_e, g.horizon, d.Q_gov, d.R_gov, d.X_r, d.U_r,
                                       max_horizon=g.max_horizon)
        except GovernorInfeasible as exc:
            out[a.id] = exc
    return out


def build(exp, designs: dict[str, AgentDesign], refs: dict[str, Reference | GovernorInfeasible]) -> None:
    """Build every agent's tracking MPC (on its reference) and fallback law, as the coordinator does at its
    join; raise :class:`BuildError` (one line) on the first that fails. Agents without a reference are skipped."""
    step = "condensed QP"
    try:
        qp = shared_condensed({aid: d for aid, d in designs.items() if isinstance(refs.get(aid), Reference)})
    except Exception as exc:  # noqa: BLE001 - a Cholesky of a meaningless Hessian, ...: one line
        raise BuildError(f"{exp.source}: tracking MPC: {step}: {type(exc).__name__}: {exc}") from None
    for i, a in enumerate(exp.agents):
        d, ref = designs[a.id], refs.get(a.id)
        if not isinstance(ref, Reference):
            continue
        try:
            step = "tracking MPC"
            scenario_mpc(d, ref, condensed=qp.get(a.id), compile=False)  # the coordinator's builder
            step = "fallback law"
            design_fallback(d)
        except Exception as exc:  # noqa: BLE001 - what the coordinator would die of at the join: one line
            raise BuildError(f"{exp.source}: agents[{i}] ({a.id}): {step}: {type(exc).__name__}: {exc}") from None


def check(exp) -> list:
    """What ``cmda check`` and ``cmda.check`` compute: every design, every governor, the full assumption
    report (with the model bounds), then :func:`build`; a design or build that fails raises
    :class:`BuildError` (one line), the same that ``cmda run`` refuses the scenario with."""
    from cmda.harness import assumptions

    ds = designs(exp)
    refs = references(exp, ds)
    try:
        rows = assumptions.report(exp, ds, refs=refs)
    except Exception as exc:  # noqa: BLE001 - a solver error in the report: one line naming it
        raise BuildError(f"{exp.source}: assumption report: {type(exc).__name__}: {exc}") from None
    build(exp, ds, refs)  # what cmda run builds at each join: check and run agree on what runs
    if exp.couplings:
        from cmda.harness.coupling_check import coupling_rows

        try:
            rows = rows + coupling_rows(exp, ds, refs)  # each coupling's tightening and feasibility (issue #27)
        except Exception as exc:  # noqa: BLE001 - a coupled QP that cannot be built: one line
            raise BuildError(f"{exp.source}: couplings: {type(exc).__name__}: {exc}") from None
    return rows
