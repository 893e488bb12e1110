"""``cmda run SCENARIO``: parse the options, call :func:`cmda.run`, print what it says, exit with its status.

A thin layer over the Python API: every option is an argument of :func:`cmda.api.run.run` with the same
name (``--time-scale`` is ``time_scale``, ``--no-adapt`` is ``adapt=False``) and the same default
(tests/unit/cmda/commands/test_run_cli.py checks both sets agree). The run itself -- the assumption
report, the output folder (``DIR.partial`` -> ``DIR`` or ``DIR.failed``), the progress, the verdicts
and the exit status -- is the API's and the harness's (docs/reliability.md). Exit status: 0 only when
the verdict is ``ok``; 3 for ``degraded`` (0 with ``--allow-degraded``); 1 for ``failed`` or a run that
did not complete; 2 for bad input.
"""

from __future__ import annotations

import argparse
import signal
import sys

from cmda.commands.base import CliError


def add_arguments(r: argparse.ArgumentParser) -> None:
    r.add_argument("scenario")
    r.add_argument("--out", metavar="DIR", help="output directory (default runs/<scenario>-<time>/)")
    r.add_argument("--transport", choices=["zenoh", "inproc"], default="zenoh")
    g = r.add_mutually_exclusive_group()
    g.add_argument("--no-adapt", dest="adapt", action="store_false",
                   help="baseline: the same tube MPC without adaptation")
    g.add_argument("--compare", action="store_true", help="run adaptive and baseline with the same scenario and seed")
    r.add_argument("--steps", type=int, help="number of steps (default: the scenario's)")
    r.add_argument("--seed", type=int, help="override the scenario seed")
    r.add_argument("--clock", choices=["lockstep", "realtime"], default="lockstep")
    r.add_argument("--time-scale", type=float, default=1.0, metavar="S", help="realtime: tick every dt/S seconds")
    r.add_argument("--viewer", choices=["save", "serve", "spawn", "none"], default="save",
                   help="Rerun dashboard: save run.rrd (default), serve the web viewer, spawn the native viewer")
    r.add_argument("--keep-viewer", action="store_const", const=True, default=None,
                   help="--viewer serve: keep the web viewer up after the run until Ctrl-C (default: only when "
                        "run from a terminal without --quiet)")
    r.add_argument("--zenoh-config", metavar="FILE.json5")
    r.add_argument("--replay-links", metavar="RUN_DIR",
                   help="replay the realised link traces of an earlier run instead of drawing new fates")
    r.add_argument("--quiet", action="store_true",
                   help="no progress, no assumption table (progress: a bar in a terminal, else a line every few s)")
    r.add_argument("--allow-degraded", action="store_true",
                   help="exit 0 when the verdict is 'degraded' (a valid run that did not go as designed)")
    r.add_argument("--agents", type=int, metavar="M",
                   help="M agents, for a scenario whose agents are generated (e.g. scenarios/swarm.yaml)")
    r.add_argument("--agents-per-process", type=int, metavar="N",
                   help="over Zenoh: host N agents per process on one Zenoh session (default: the scenario's "
                        "runtime.agents_per_process, auto: one each up to 16 agents, else 4 processes)")
    r.add_argument("--shards", type=int, metavar="N",
                   help="over Zenoh: N coordinator processes, each serving a slice of the agents, supervised as one "
                        "run (default: the scenario's runtime.shards, 1; docs/deployment.md)")
    r.add_argument("--insecure", action="store_true",
                   help="over Zenoh: plain TCP peers, no certificates, no access control (default: an ephemeral CA, "
                        "mutual TLS and the run's access-control list; docs/security.md)")


def _sigterm_as_interrupt() -> None:
    """SIGTERM to ``cmda run`` behaves like Ctrl-C: ``<out>.failed`` is left, not ``<out>.partial``."""

    def handler(signum, frame):  # noqa: ARG001
        from cmda.api.run import arm_hard_stop

        arm_hard_stop()  # the orderly stop below needs the interpreter; this one does not (within 2 s, issue #21)
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, handler)


def run(args: argparse.Namespace) -> int:
    from cmda.api.experiment import Experiment, ScenarioError
    from cmda.api.run import ArgumentError, RunError
    from cmda.api.run import run as api_run

    _sigterm_as_interrupt()
    options = {k: v for k, v in vars(args).items() if k != "scenario"}
    try:
        exp = Experiment.from_yaml(args.scenario)
    except ScenarioError as exc:  # a bad scenario: one line naming the place, exit status 2
        raise CliError(str(exc)) from None
    try:
        result = api_run(exp, **options)
    except ArgumentError as exc:
        raise CliError(f"--{exc.argument.replace('_', '-')}: {exc.message}", exc.exit_status) from None
    except RunError as exc:
        raise CliError(str(exc), exc.exit_status) from None
    print(result.report())
    if result.exit_message:
        print(result.exit_message, file=sys.stderr)
    return result.exit_status
