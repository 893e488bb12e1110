"""``cmda check SCENARIO``: which of the paper's assumptions hold (exit 1 when not runnable).

Every row is computed: ``holds``, ``FAILS`` or ``unknown`` with the reason (cmda.harness.assumptions);
the model bounds of an ODE model run on generated C (CasADi's VM without a compiler). Then what
``cmda run`` builds for each agent (cmda.harness.build.check, shared with ``cmda.check``): a design
that would not build in ``run`` is refused here with the same line (exit 2).
"""

from __future__ import annotations

import argparse

from cmda.commands.base import CliError, ExitCode, load_experiment


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario")
    p.add_argument("--agents", type=int, metavar="M", help="M agents, for a scenario whose agents are generated")


def run(args: argparse.Namespace) -> int:
    from cmda.harness import assumptions, build

    exp = load_experiment(args.scenario, count=args.agents)
    try:
        rows = build.check(exp)
    except build.BuildError as exc:
        raise CliError(str(exc)) from None
    print(f"scenario {exp.name} ({exp.source}):")
    print(assumptions.format_rows(rows))
    ok = sum(1 for r in rows if r.holds is True)
    unknown = sum(1 for r in rows if r.holds is None)
    runnable = assumptions.runnable(rows)
    print(f"{ok} of {len(rows)} checks hold, {unknown} unknown; {'runnable' if runnable else 'NOT runnable'}")
    return ExitCode.OK if runnable else ExitCode.FAILED
