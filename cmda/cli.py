"""The ``cmda`` command line: run, check, coordinator, agent, dashboard."""

from __future__ import annotations

import argparse
import datetime as _dt
import os
import re
import shutil
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

from cmda.commands.base import CliError

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def _load(path: str):
    from cmda.scenario.errors import ScenarioError
    from cmda.scenario.load import load_experiment

    try:
        return load_experiment(path)
    except ScenarioError as exc:
        raise CliError(str(exc)) from None


def _run_id(text: str) -> str:
    rid = re.sub(r"[^A-Za-z0-9_\-]", "-", text)[:64]
    if not rid:
        raise CliError(f"--run-id: expected 1-64 characters of [A-Za-z0-9_-], got {text!r}")
    return rid


def _fresh_out(path: Path) -> None:
    if path.exists() and (not path.is_dir() or any(path.iterdir())):
        raise CliError(f"--out: expected a new or empty directory, got existing {str(path)!r} (nothing was changed)")


# --------------------------------------------------------------------------- run


def _execute(exp, scenario_path: Path, work: Path, *, mode: str, transport: str, clock: str, time_scale: float,
             steps: int | None, viewer: str, quiet: bool, zenoh_config: str | None,
             replay_links: str | None = None) -> dict[str, Any]:
    from cmda.harness import report

    adapt = mode == "adaptive"
    nodes = work / "nodes"
    run_id = _run_id(f"{exp.name}-{mode}-{os.getpid()}-{int(time.time())}")
    total = steps if steps is not None else exp.steps
    bar = None
    if not quiet:
        from tqdm import tqdm

        bar = tqdm(total=total, desc=f"{exp.name} ({mode}, {transport})", unit="step", leave=True,
                   file=sys.stderr, dynamic_ncols=True)
    try:
        if transport == "inproc":
            from cmda.harness.inproc import RunFailed, run_inproc, save_nodes

            observer = None
            dash = None
            if viewer != "none":
                from cmda.dashboard import Dashboard

                dash = Dashboard(run_id, mode=viewer, rrd_path=str(work / "run.rrd"))
                observer = dash.handle

            def progress(k: int) -> None:
                if bar is not None:
                    bar.n = k
                    bar.refresh()

            try:
                run = run_inproc(exp, run_id, adapt=adapt, steps=steps, observer=observer, progress=progress,
                                 replay_links=Path(replay_links) if replay_links else None)
            except (RunFailed, FileNotFoundError) as exc:
                raise CliError(str(exc)) from None
            finally:
                if dash is not None:
                    dash.close()
            save_nodes(run, nodes)
        else:
            from cmda.harness.launch import Launch, LaunchFailed

            launch = Launch(scenario_path, run_id, work, adapt=adapt, steps=steps, clock=clock,
                            time_scale=time_scale, viewer=viewer, zenoh_config=zenoh_config, seed=exp.seed,
                            replay_links=replay_links, keep_viewer=not quiet and sys.stdin.isatty())
            progress_step = [0]

            def on_step(k: int) -> None:  # called on a Zenoh thread: only store
                progress_step[0] = max(progress_step[0], k)

            def tick() -> None:
                if bar is not None and bar.n != progress_step[0]:
                    bar.n = progress_step[0]
                    bar.refresh()

            try:
                launch.run([a.id for a in exp.agents], on_progress=tick, on_step=None if quiet else on_step)
            except LaunchFailed as exc:
                raise CliError(f"run failed: {exc}") from None
        if bar is not None:
            bar.n = total
            bar.refresh()
    finally:
        if bar is not None:
            bar.close()
    c_arr, c_meta, agents = report.load_nodes(nodes, exp)
    if c_meta.get("failed"):
        raise CliError(f"run failed: {c_meta['failed']}")
    traj = report.merge(exp, c_arr, agents)
    met = report.build_metrics(exp, mode, transport, clock, traj, c_meta, agents)
    return {"traj": traj, "metrics": met}


def _sigterm_as_interrupt() -> None:
    """SIGTERM to ``cmda run`` behaves like Ctrl-C: ``<out>.failed`` is left, not ``<out>.partial``."""

    def handler(signum, frame):  # noqa: ARG001
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, handler)


def cmd_run(args: argparse.Namespace) -> int:
    from cmda.harness import assumptions as check
    from cmda.harness import report

    _sigterm_as_interrupt()
    exp = _load(args.scenario)
    if args.seed is not None:
        exp = _with_seed(exp, args.seed)
    out = Path(args.out) if args.out else Path("runs") / f"{exp.name}-{_dt.datetime.now():%Y%m%d-%H%M%S}"
    _fresh_out(out)
    if args.transport == "inproc" and args.clock == "realtime":
        raise CliError("--clock realtime: expected --transport zenoh (the in-process runner is lockstep), got inproc")
    rows = check.report(exp)
    if not args.quiet:
        print(f"cmda: scenario {exp.name} ({exp.source}): assumptions", file=sys.stderr)
        print(check.format_rows(rows), file=sys.stderr)
    if not check.runnable(rows):
        bad = [r.detail for r in rows if r.name == "governor feasible" and not r.holds]
        raise CliError(f"{exp.source}: governor: {bad[0]}")
    modes = ["adaptive", "baseline"] if args.compare else (["baseline"] if args.no_adapt else ["adaptive"])
    work = out.with_name(out.name + ".partial")
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    try:
        results = {}
        for mode in modes:
            sub = work / mode if args.compare else work
            results[mode] = _execute(exp, Path(args.scenario), sub, mode=mode, transport=args.transport,
                                     clock=args.clock, time_scale=args.time_scale, steps=args.steps,
                                     viewer=args.viewer, quiet=args.quiet, zenoh_config=args.zenoh_config,
                                     replay_links=_replay_dir(args, mode))
        if args.compare:
            for mode in modes:
                report.write_outputs(work / mode, exp, results[mode]["traj"], results[mode]["metrics"], figures=False)
            from cmda.harness.figures import write_figures

            write_figures(work / "figures", exp, results["adaptive"]["traj"], baseline=results["baseline"]["traj"])
        else:
            r = results[modes[0]]
            report.write_outputs(work, exp, r["traj"], r["metrics"])
    except BaseException:
        failed = out.with_name(out.name + ".failed")
        if failed.exists():
            shutil.rmtree(failed)
        work.rename(failed)
        print(f"cmda: no result written; logs are in {failed}", file=sys.stderr)
        raise
    if out.exists():
        out.rmdir()
    work.rename(out)
    _summary(results, out, args.quiet)
    return 0


def _summary(results: dict[str, Any], out: Path, quiet: bool) -> None:
    for mode, r in results.items():
        for aid, m in r["metrics"]["agents"].items():
            print(f"{mode:9s} {aid}: final_error={m['final_error']:.4g} tail_rms={m['tail_rms']:.4g} "
                  f"cost={m['cost']:.4g} weight_error={m['weight_error']:.4g} "
                  f"max_state_violation={m['max_state_violation']:.3g} saturated_steps={m['saturated_steps']}")
        for aid, links in r["metrics"].get("links", {}).items():
            for d, c in links.items():
                if c:
                    print(f"{mode:9s} {aid}/{d}: sent={c['sent']} delivered={c['delivered']} dropped={c['dropped']} "
                          f"duplicated={c['duplicated']} in_flight={c['in_flight']} "
                          f"loss={c['realised_loss_rate']:.3f} mean_burst={c['mean_burst']:.2f}")
    print(f"outputs in {out}")


def _replay_dir(args: argparse.Namespace, mode: str) -> str | None:
    """``--replay-links RUN``: the recorded link traces of an earlier run (its ``nodes/``)."""
    if not args.replay_links:
        return None
    base = Path(args.replay_links)
    for cand in (base / "nodes", base / mode / "nodes", base):
        if any(cand.glob("link-*.json.gz")):
            return str(cand)
    raise CliError(f"--replay-links: expected a run directory with recorded link traces, got {str(base)!r}")


def _with_seed(exp, seed: int):
    from cmda.scenario.experiment import with_seed

    return with_seed(exp, seed)


# --------------------------------------------------------------------------- check


def cmd_check(args: argparse.Namespace) -> int:
    from cmda.harness import assumptions as check

    exp = _load(args.scenario)
    rows = check.report(exp)
    print(f"scenario {exp.name} ({exp.source}):")
    print(check.format_rows(rows))
    ok = sum(1 for r in rows if r.holds)
    print(f"{ok} of {len(rows)} checks hold; {'runnable' if check.runnable(rows) else 'NOT runnable'}")
    return 0 if check.runnable(rows) else 1


# --------------------------------------------------------------------------- nodes


def _stop_event() -> threading.Event:
    stop = threading.Event()

    def handler(signum, frame):  # noqa: ARG001
        stop.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    return stop


def _transport(name: str, args: argparse.Namespace, *, listen_default: list[str] | None):
    from cmda.transport.zenoh import ZenohTransport

    listen = args.listen or listen_default
    try:
        return ZenohTransport(name, listen=listen, connect=args.connect, config_file=args.zenoh_config)
    except Exception as exc:  # zenoh.ZError and config errors: one line for the user
        raise CliError(f"zenoh: could not open a session ({exc})") from None


def cmd_coordinator(args: argparse.Namespace) -> int:
    from coordinator.node import CoordinatorNode

    exp = _load(args.scenario)
    if args.seed is not None:
        exp = _with_seed(exp, args.seed)
    run_id = _run_id(args.run_id or exp.name)
    stop = _stop_event()
    # by hand, the coordinator listens on tcp/127.0.0.1:7447 unless told where (or given a config)
    tr = _transport("coordinator", args,
                    listen_default=None if (args.connect or args.zenoh_config) else [DEFAULT_ENDPOINT])
    try:
        from cmda.transport.emulated import coordinator_downlinks

        try:
            downlinks = coordinator_downlinks(exp, args.replay_links)
        except FileNotFoundError as exc:
            raise CliError(str(exc)) from None
        node = CoordinatorNode(exp, tr, run_id, adapt=not args.no_adapt, downlinks=downlinks, clock=args.clock)
        print(f"coordinator: run {run_id}, serving {[a.id for a in exp.agents]}", flush=True)
        node.run(stop)
        if args.record_dir:
            node.save(Path(args.record_dir))
        for e in node.events:
            print(f"coordinator: {e['level']}: {e['text']}", flush=True)
    finally:
        tr.close()
    if node.failed:
        print(f"cmda coordinator: {node.failed}", file=sys.stderr)
        return 1
    return 0 if node.done else 130


def cmd_agent(args: argparse.Namespace) -> int:
    from agent.node import AgentNode
    from cmda.wire import keys

    exp = _load(args.scenario)
    ids = [a.id for a in exp.agents]
    if args.id not in ids:
        raise CliError(f"--id: expected one of {ids}, got {args.id!r}")
    if args.seed is not None:
        exp = _with_seed(exp, args.seed)
    run_id = _run_id(args.run_id or exp.name)
    stop = _stop_event()
    tr = _transport(f"agent-{args.id}", args, listen_default=None)
    try:
        from cmda.transport.emulated import agent_uplink

        try:
            uplink = agent_uplink(exp, args.id, args.replay_links)
        except FileNotFoundError as exc:
            raise CliError(str(exc)) from None
        node = AgentNode(exp, args.id, tr, run_id, adapt=not args.no_adapt, steps=args.steps, clock=args.clock,
                         time_scale=args.time_scale, uplink=uplink, state_file=args.state_file)
        try:
            if node.resume():
                print(f"agent {args.id}: resumed at step {node.resumed_from} (learned weights restored)", flush=True)
        except (ValueError, OSError, KeyError) as exc:
            raise CliError(f"--state-file: {exc}") from None
        # wait for the coordinator's liveliness token before starting (agents may start first)
        seen = threading.Event()
        tr.watch_liveliness(keys.all_alive(run_id, "coordinator"), lambda k, alive: alive and seen.set())
        t_end = time.monotonic() + args.wait
        while not seen.is_set() and not stop.is_set():
            if time.monotonic() > t_end:
                raise CliError(f"agent {args.id}: no coordinator for run {run_id!r} within {args.wait:g} s")
            seen.wait(0.1)
        if stop.is_set():
            return 130
        runner = threading.Thread(target=node.run, daemon=True)
        runner.start()
        while runner.is_alive() and not stop.is_set():
            runner.join(0.1)
        if args.record_dir and node.done:
            node.save(Path(args.record_dir))
        for e in node.events:
            print(f"agent {args.id}: {e['level']}: {e['text']}", flush=True)
    finally:
        tr.close()
    return 0 if node.done else 130


def cmd_dashboard(args: argparse.Namespace) -> int:
    from cmda import dashboard

    argv = ["--run-id", args.run_id, "--viewer", args.viewer]
    for ep in args.connect or []:
        argv += ["--connect", ep]
    for ep in args.listen or []:
        argv += ["--listen", ep]
    if args.zenoh_config:
        argv += ["--zenoh-config", args.zenoh_config]
    if args.out:
        argv += ["--out", args.out]
    if args.ready_file:
        argv += ["--ready-file", args.ready_file]
    return int(dashboard.main(argv) or 0)


# --------------------------------------------------------------------------- parser


def _zenoh_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run-id", help="run id shared by every node of a run (default: the scenario name)")
    p.add_argument("--listen", action="append", metavar="ENDPOINT", help="Zenoh endpoint to listen on (repeatable)")
    p.add_argument("--connect", action="append", metavar="ENDPOINT", help="Zenoh endpoint to connect to (repeatable)")
    p.add_argument("--zenoh-config", metavar="FILE.json5", help="a Zenoh configuration file (honoured as given)")
    p.add_argument("--seed", type=int, help="override the scenario seed (every node of a run must agree)")
    p.add_argument("--replay-links", metavar="DIR", help="replay the link traces recorded in DIR (a run's nodes/)")


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="cmda", description="Centralized MPC with distributed adaptation over Zenoh.")
    sub = ap.add_subparsers(dest="command", required=True)

    r = sub.add_parser("run", help="run a scenario (coordinator + one process per agent over Zenoh by default)")
    r.add_argument("scenario")
    r.add_argument("--out", metavar="DIR", help="output directory (default runs/<scenario>-<time>/)")
    r.add_argument("--transport", choices=["zenoh", "inproc"], default="zenoh")
    g = r.add_mutually_exclusive_group()
    g.add_argument("--no-adapt", action="store_true", help="baseline: the same tube MPC without adaptation")
    g.add_argument("--compare", action="store_true", help="run adaptive and baseline with the same scenario and seed")
    r.add_argument("--steps", type=int, help="number of steps (default: the scenario's)")
    r.add_argument("--seed", type=int, help="override the scenario seed")
    r.add_argument("--clock", choices=["lockstep", "realtime"], default="lockstep")
    r.add_argument("--time-scale", type=float, default=1.0, metavar="S", help="realtime: tick every dt/S seconds")
    r.add_argument("--viewer", choices=["spawn", "serve", "save", "none"], default="save",
                   help="Rerun dashboard: save run.rrd (default), serve the web viewer, spawn the native viewer")
    r.add_argument("--zenoh-config", metavar="FILE.json5")
    r.add_argument("--replay-links", metavar="RUN_DIR",
                   help="replay the realised link traces of an earlier run instead of drawing new fates")
    r.add_argument("--quiet", action="store_true", help="no progress bar, no assumption table")
    r.set_defaults(fn=cmd_run)

    c = sub.add_parser("check", help="evaluate the paper's assumptions for a scenario")
    c.add_argument("scenario")
    c.set_defaults(fn=cmd_check)

    co = sub.add_parser("coordinator", help="run the coordinator node")
    co.add_argument("scenario")
    _zenoh_flags(co)
    co.add_argument("--record-dir", metavar="DIR", help="write the node's record here when it finishes")
    co.add_argument("--no-adapt", action="store_true")
    co.add_argument("--clock", choices=["lockstep", "realtime"], default="lockstep",
                    help="the agents' clock (decides how emulated links deliver)")
    co.set_defaults(fn=cmd_coordinator)

    ag = sub.add_parser("agent", help="run one agent node")
    ag.add_argument("scenario")
    ag.add_argument("--id", required=True)
    _zenoh_flags(ag)
    ag.add_argument("--record-dir", metavar="DIR")
    ag.add_argument("--no-adapt", action="store_true")
    ag.add_argument("--steps", type=int)
    ag.add_argument("--clock", choices=["lockstep", "realtime"], default="lockstep")
    ag.add_argument("--time-scale", type=float, default=1.0)
    ag.add_argument("--wait", type=float, default=120.0, help="seconds to wait for the coordinator")
    ag.add_argument("--state-file", metavar="FILE.npz",
                    help="persist (step, x, K) after every step and resume from it after a restart")
    ag.set_defaults(fn=cmd_agent)

    d = sub.add_parser("dashboard", help="attach the Rerun dashboard to a running deployment")
    d.add_argument("--run-id", required=True)
    d.add_argument("--listen", action="append", metavar="ENDPOINT")
    d.add_argument("--connect", action="append", metavar="ENDPOINT")
    d.add_argument("--zenoh-config", metavar="FILE.json5")
    d.add_argument("--viewer", choices=["spawn", "serve", "save"], default="serve")
    d.add_argument("--out", metavar="FILE.rrd")
    d.add_argument("--ready-file", help=argparse.SUPPRESS)
    d.set_defaults(fn=cmd_dashboard)

    from cmda.harness import sweep

    sweep.add_parser(sub)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    if getattr(args, "steps", None) is not None and args.steps < 1:
        print(f"cmda: --steps: expected >= 1, got {args.steps}", file=sys.stderr)
        return 2
    try:
        return int(args.fn(args) or 0)
    except CliError as exc:
        print(f"cmda: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("cmda: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
