"""``cmda run SCENARIO``: run a scenario, print the assumption report, write the outputs.

Over Zenoh by default (one process per node, :mod:`cmda.harness.launch`), or in-process.
``--compare`` runs adaptive and baseline with the same scenario and seed. The outputs are
written into ``DIR.partial`` and renamed to ``DIR`` only when everything succeeded; a run
that fails leaves ``DIR.failed`` (logs only; ``DIR.failed.2``, ... if that exists). One run per
folder: ``DIR.partial`` is created exclusively and locked for the whole run (a second run on the
same ``--out`` refuses); nothing the run did not create is ever deleted (docs/reliability.md).

Exit status: 0 only when the verdict (in ``metrics.json`` and on stdout, :mod:`cmda.harness.verdict`) is
``ok``; 3 for ``degraded`` (0 with ``--allow-degraded``); 1 for ``failed`` or a run that did not complete.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import errno
import os
import signal
import sys
from pathlib import Path
from typing import Any

from cmda.commands.base import CliError, ExitCode, fresh_output_dir, load_experiment, positive_steps


def add_arguments(r: argparse.ArgumentParser) -> None:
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
    r.add_argument("--keep-viewer", action="store_true",
                   help="--viewer serve: keep the web viewer up after the run until Ctrl-C (default: only when "
                        "run from a terminal without --quiet)")
    r.add_argument("--zenoh-config", metavar="FILE.json5")
    r.add_argument("--replay-links", metavar="RUN_DIR",
                   help="replay the realised link traces of an earlier run instead of drawing new fates")
    r.add_argument("--quiet", action="store_true", help="no progress bar, no assumption table")
    r.add_argument("--allow-degraded", action="store_true",
                   help="exit 0 when the verdict is 'degraded' (a valid run that did not go as designed)")
    r.add_argument("--insecure", action="store_true",
                   help="over Zenoh: plain TCP peers, no certificates, no access control (default: an ephemeral CA, "
                        "mutual TLS and the run's access-control list; docs/security.md)")


def _sigterm_as_interrupt() -> None:
    """SIGTERM to ``cmda run`` behaves like Ctrl-C: ``<out>.failed`` is left, not ``<out>.partial``."""

    def handler(signum, frame):  # noqa: ARG001
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, handler)


def _execute_mode(exp: Any, args: argparse.Namespace, work: Path, mode: str, designs: Any) -> Any:
    from cmda.harness.execute import RunFailed, execute, replay_dir

    total = args.steps if args.steps is not None else exp.steps
    bar = None
    if not args.quiet:
        from tqdm import tqdm

        bar = tqdm(total=total, desc=f"{exp.name} ({mode}, {args.transport})", unit="step", leave=True,
                   file=sys.stderr, dynamic_ncols=True)
    seen = [0]

    def progress(k: int) -> None:  # Zenoh: called on a Zenoh thread, only store
        seen[0] = max(seen[0], k)
        if args.transport == "inproc":
            poll()

    def poll() -> None:
        if bar is not None and bar.n != seen[0]:
            bar.n = seen[0]
            bar.refresh()

    try:
        replay = replay_dir(args.replay_links, mode)
    except RunFailed as exc:  # a bad --replay-links: a usage error (exit status 2)
        raise CliError(str(exc)) from None
    try:
        res = execute(exp, Path(args.scenario), work, mode=mode, transport=args.transport, clock=args.clock,
                      time_scale=args.time_scale, steps=args.steps, viewer=args.viewer,
                      zenoh_config=args.zenoh_config, replay_links=replay,
                      designs=designs, progress=None if args.quiet else progress, poll=poll,
                      keep_viewer=args.keep_viewer or (not args.quiet and sys.stdin.isatty()),
                      insecure=args.insecure)
    except RunFailed as exc:  # the run started and did not complete: exit status 1
        raise CliError(str(exc), ExitCode.FAILED) from None
    if bar is not None:
        bar.n = total
        bar.refresh()
        bar.close()
    for w in res.warnings:  # the recording asked for holds no data, or misses steps
        print(f"cmda: warning: {mode}: {w}", file=sys.stderr, flush=True)
    return res


class _OutDir:
    """``DIR.partial`` for one run: created exclusively, locked while the run writes, then renamed."""

    def __init__(self, out: Path):
        self.out = out
        self.work = out.with_name(out.name + ".partial")
        self._lock: Any = None

    def create(self) -> None:
        import fcntl

        try:
            self.work.parent.mkdir(parents=True, exist_ok=True)
            os.mkdir(self.work)
        except FileExistsError:
            if self._locked_by_other():
                raise CliError(f"--out: another cmda run is writing {str(self.out)!r} (its {self.work.name} is locked);"
                               f" nothing was changed") from None
            raise CliError(f"--out: {str(self.work)!r} exists (left by a run that did not finish?); remove it or "
                           f"choose another --out (nothing was changed)") from None
        except OSError as exc:
            raise CliError(f"--out: cannot create {str(self.work)!r} ({exc.strerror or exc})") from None
        try:
            self._lock = open(self.work / ".lock", "w")
            fcntl.flock(self._lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            self._lock.write(f"{os.getpid()}\n")
            self._lock.flush()
        except OSError as exc:
            raise CliError(f"--out: cannot lock {str(self.work)!r} ({exc.strerror or exc})") from None

    def _locked_by_other(self) -> bool:
        import fcntl
        import time

        t_end = time.monotonic() + 1.0  # a run that has just made the folder locks it within microseconds
        while not (self.work / ".lock").exists() and time.monotonic() < t_end:
            time.sleep(0.02)
        try:
            with open(self.work / ".lock") as fh:
                try:
                    fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except BlockingIOError:
                    return True
                fcntl.flock(fh, fcntl.LOCK_UN)
                return False
        except OSError:
            return False  # no lock file a second after: a folder left by the user or by an older run

    def _unlock(self) -> None:
        if self._lock is not None:
            try:
                os.unlink(self.work / ".lock")
            except OSError:
                pass
            self._lock.close()
            self._lock = None

    def commit(self) -> None:
        """``DIR.partial`` -> ``DIR`` (an empty ``DIR`` made by the user is replaced, a non-empty one kept)."""
        self._unlock()
        try:
            os.rename(self.work, self.out)
        except OSError as exc:
            if exc.errno in (errno.ENOTEMPTY, errno.EEXIST, errno.ENOTDIR):
                kept = self.fail()
                raise CliError(f"--out: {str(self.out)!r} appeared meanwhile and is not empty; the results are in "
                               f"{str(kept)!r}") from None
            raise CliError(f"--out: cannot rename {str(self.work)!r} to {str(self.out)!r} ({exc.strerror})") from None

    def fail(self) -> Path:
        """``DIR.partial`` -> the first free ``DIR.failed``, ``DIR.failed.2``, ... (nothing is deleted)."""
        self._unlock()
        for i in range(1, 1000):
            cand = self.out.with_name(self.out.name + (".failed" if i == 1 else f".failed.{i}"))
            if cand.exists():
                continue
            try:
                os.rename(self.work, cand)
                return cand
            except OSError:
                continue
        return self.work


def run(args: argparse.Namespace) -> int:
    from cmda.harness import assumptions, report
    from cmda.harness.figures import write_figures
    from cmda.harness.verdict import summary_line, worst
    from coordinator.design import design_all

    positive_steps(args.steps)
    _sigterm_as_interrupt()
    exp = load_experiment(args.scenario, args.seed)
    out = Path(args.out) if args.out else Path("runs") / f"{exp.name}-{_dt.datetime.now():%Y%m%d-%H%M%S}"
    try:
        fresh_output_dir(out)
    except OSError as exc:
        raise CliError(f"--out: cannot read {str(out)!r} ({exc.strerror or exc})") from None
    if args.transport == "inproc" and args.clock == "realtime":
        raise CliError("--clock realtime: expected --transport zenoh (the in-process runner is lockstep), got inproc")
    if args.transport == "zenoh" and args.insecure:
        print("cmda run: INSECURE (--insecure): every node is a plain TCP peer without authentication; anyone who "
              "can reach the coordinator's port can command the agents and read every message", file=sys.stderr,
              flush=True)
    designs = design_all(exp)
    rows = assumptions.report(exp, designs, bounds=False)  # model bounds: `cmda check`
    if not args.quiet:
        print(f"cmda: scenario {exp.name} ({exp.source}): assumptions", file=sys.stderr)
        print(assumptions.format_rows(rows), file=sys.stderr)
    if not assumptions.runnable(rows):
        bad = [r.detail for r in rows if r.name == "governor feasible" and not r.holds]
        raise CliError(f"{exp.source}: governor: {bad[0]}")
    modes = ["adaptive", "baseline"] if args.compare else (["baseline"] if args.no_adapt else ["adaptive"])
    folder = _OutDir(out)
    folder.create()
    work = folder.work
    try:
        results = {}
        for mode in modes:
            sub = work / mode if args.compare else work
            results[mode] = _execute_mode(exp, args, sub, mode, designs)
        if args.compare:
            for mode in modes:
                report.write_outputs(work / mode, exp, results[mode].traj, results[mode].metrics, figures=False)
            write_figures(work / "figures", exp, results["adaptive"].traj, baseline=results["baseline"].traj)
        else:
            r = results[modes[0]]
            report.write_outputs(work, exp, r.traj, r.metrics)
    except BaseException as exc:
        failed = folder.fail()
        print(f"cmda: no result written; logs are in {failed}", file=sys.stderr)
        if isinstance(exc, OSError):
            raise CliError(f"writing the outputs: {exc}", ExitCode.FAILED) from None
        raise
    folder.commit()
    _summary(results, out)
    status = worst([r.metrics["verdict"]["status"] for r in results.values()])
    for mode, r in results.items():
        print(summary_line(r.metrics["verdict"], mode if args.compare else None))
    if status == "ok" or (status == "degraded" and args.allow_degraded):
        return ExitCode.OK
    code = ExitCode.FAILED if status == "failed" else ExitCode.DEGRADED
    print(f"cmda: the verdict is {status!r} (see {out / 'metrics.json' if not args.compare else out}); exit status "
          f"{int(code)}", file=sys.stderr)
    return code


def _g(v: float | None) -> str:
    return "n/a (run shorter than the tail window)" if v is None else f"{v:.4g}"


def _summary(results: dict[str, Any], out: Path) -> None:
    for mode, r in results.items():
        for aid, m in r.metrics["agents"].items():
            print(f"{mode:9s} {aid}: final_error={m['final_error']:.4g} tail_rms={_g(m['tail_rms'])} "
                  f"cost={m['cost']:.4g} weight_error={m['weight_error']:.4g} "
                  f"max_state_violation={m['max_state_violation']:.3g} saturated_steps={m['saturated_steps']}")
        for aid, links in r.metrics.get("links", {}).items():
            for d, c in links.items():
                if c:
                    print(f"{mode:9s} {aid}/{d}: sent={c['sent']} delivered={c['delivered']} dropped={c['dropped']} "
                          f"duplicated={c['duplicated']} in_flight={c['in_flight']} "
                          f"loss={c['realised_loss_rate']:.3f} mean_burst={c['mean_burst']:.2f}")
    print(f"outputs in {out}")
