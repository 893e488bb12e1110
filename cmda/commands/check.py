"""``cmda check SCENARIO``: which of the paper's assumptions hold (exit 1 when not runnable).

Every row is computed: ``holds``, ``FAILS`` or ``unknown`` with the reason (cmda.harness.assumptions);
the model bounds of an ODE model take about a minute of CPU. Then what ``cmda run`` builds for each agent
(cmda.harness.build): a design that would not build in ``run`` is refused here with the same line (exit 2).
"""

from __future__ import annotations

import argparse

from cmda.commands.base import CliError, ExitCode, design, load_experiment


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario")
    p.add_argument("--agents", type=int, metavar="M", help="M agents, for a scenario whose agents are generated")


def run(args: argparse.Namespace) -> int:
    from cmda.harness import assumptions, build

    exp = load_experiment(args.scenario, count=args.agents)
    designs = design(exp)
    try:
        refs = build.references(exp, designs)
        rows = assumptions.report(exp, designs, refs=refs)
    except Exception as exc:  # noqa: BLE001 - a solver error in the report: one line naming it
        raise CliError(f"{exp.source}: assumption report: {type(exc).__name__}: {exc}") from None
    try:  # what cmda run builds at each join (tracking MPC, fallback law): check and run agree on what runs
        build.build(exp, designs, refs)
    except build.BuildError as exc:
        raise CliError(str(exc)) from None
    print(f"scenario {exp.name} ({exp.source}):")
    print(assumptions.format_rows(rows))
    ok = sum(1 for r in rows if r.holds is True)
    unknown = sum(1 for r in rows if r.holds is None)
    runnable = assumptions.runnable(rows)
    print(f"{ok} of {len(rows)} checks hold, {unknown} unknown; {'runnable' if runnable else 'NOT runnable'}")
    return ExitCode.OK if runnable else ExitCode.FAILED
