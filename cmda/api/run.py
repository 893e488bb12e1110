"""``cmda.run``, ``cmda.check``, ``cmda.sweep``: what ``cmda run`` / ``cmda check`` / ``cmda sweep`` do, as functions.

``cmda run`` is a thin layer over :func:`run`: it parses its options, calls ``cmda.run`` with them
(every option is an argument of the same name and default, tested) and prints what the result says
(:meth:`Result.report`, :attr:`Result.exit_message`) and exits with :attr:`Result.exit_status`. The
output folder (``DIR.partial`` -> ``DIR`` or ``DIR.failed``, :mod:`cmda.harness.outdir`), the
progress on stderr (:mod:`cmda.harness.progress`), the verdicts and the exit status
(:mod:`cmda.harness.summary`) live here and in the harness, so both give the same run.
"""

from __future__ import annotations

import contextlib
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterator, Literal, Mapping, Sequence

from cmda.api.experiment import Experiment, ScenarioError
from cmda.api.result import SCENARIO_FILE, Comparison, Result

if TYPE_CHECKING:
    import pandas

__all__ = ["ArgumentError", "Check", "CheckRow", "RunError", "check", "run", "sweep"]

Transport = Literal["zenoh", "inproc"]
Clock = Literal["lockstep", "realtime"]
Viewer = Literal["save", "serve", "spawn", "none", "notebook"]


class RunError(RuntimeError):
    """A run that produced no result (a node failed, the governor is infeasible, the folder could not be
    written). ``exit_status``: what ``cmda run`` exits with (1; 2 when the scenario cannot run at all)."""

    def __init__(self, message: str, exit_status: int = 1):
        super().__init__(message)
        self.exit_status = int(exit_status)



def arm_hard_stop() -> None:
    """After SIGTERM/Ctrl-C: the process is gone within 2 s whatever it is doing (:mod:`cmda.harness.interrupt`;
    the CLI's signal handler calls it, before the orderly stop that needs the interpreter)."""
    from cmda.harness.interrupt import arm_hard_stop as arm

    arm()

class ArgumentError(ValueError):
    """A bad argument of :func:`run` (``argument``: its name); nothing was run and nothing was changed."""

    exit_status = 2

    def __init__(self, argument: str, message: str):
        self.argument, self.message = argument, message
        super().__init__(f"{argument}: {message}")


@dataclass(frozen=True)
class CheckRow:
    """One line of ``cmda check``: ``holds`` is True, False or None (unknown: not computed or not finite)."""

    agent: str
    name: str
    holds: bool | None
    detail: str


@dataclass(frozen=True)
class Check:
    """The assumption report of an experiment (``cmda check``)."""

    rows: tuple[CheckRow, ...]
    runnable: bool

    def __iter__(self) -> Iterator[CheckRow]:
        return iter(self.rows)

    def __len__(self) -> int:
        return len(self.rows)

    def to_dataframe(self) -> pandas.DataFrame:
        import pandas as pd

        return pd.DataFrame([r.__dict__ for r in self.rows], columns=["agent", "name", "holds", "detail"])

    def __str__(self) -> str:
        from cmda.harness.assumptions import format_rows

        return format_rows(list(self.rows))


def check(experiment: Experiment) -> Check:
    """Which of the paper's assumptions hold for ``experiment`` (the rows of ``cmda check``); like ``cmda check``
    it then builds what ``cmda run`` builds, and a scenario that would not build raises :class:`RunError`
    (``exit_status`` 2) with the line ``cmda check`` prints."""
    from cmda.harness import assumptions, build

    try:
        rows = build.check(experiment.resolved)
    except build.BuildError as exc:
        raise RunError(str(exc), exit_status=2) from None
    return Check(tuple(CheckRow(r.agent, r.name, r.holds, r.detail) for r in rows), bool(assumptions.runnable(rows)))



def _scenario_file(experiment: Experiment, tmp: Path) -> Path:
    """The file the Zenoh nodes load: the experiment's own file, or its data written into ``tmp``
    (with its name, which would otherwise become the file's)."""
    if experiment.path is not None:
        return experiment.path
    data = experiment.data
    data.setdefault("name", experiment.name)
    p = tmp / SCENARIO_FILE
    p.write_text(Experiment(data, source=experiment.source).to_yaml())
    return p


def _with_count(experiment: Experiment, agents: int) -> Experiment:
    """The experiment with ``M = agents`` generated agents (its ``agents`` must be a generator)."""
    if not isinstance(experiment.data.get("agents"), Mapping):
        raise ArgumentError("agents", f"expected a scenario whose agents are generated (agents: {{count: M, ...}}, "
                            f"e.g. scenarios/swarm.yaml), got {experiment.source} with a list of agents")
    try:
        return experiment.replace(agents={"count": int(agents)})
    except ScenarioError as exc:
        raise ArgumentError("agents", exc.message) from None


def _validate(experiment: Experiment, *, out: str | Path | None, transport: str, clock: str, steps: int | None,
              seed: int | None, time_scale: float, viewer: str, save: bool) -> None:
    if not isinstance(experiment, Experiment):
        raise ArgumentError("experiment", f"expected a cmda.Experiment (cmda.load(...)), got "
                            f"{type(experiment).__name__}")
    if transport not in ("zenoh", "inproc"):
        raise ArgumentError("transport", f"expected 'zenoh' or 'inproc', got {transport!r}")
    if clock not in ("lockstep", "realtime"):
        raise ArgumentError("clock", f"expected 'lockstep' or 'realtime', got {clock!r}")
    if transport == "inproc" and clock == "realtime":
        raise ArgumentError("clock", "expected 'lockstep' with transport 'inproc' (the in-process runner is "
                            "lockstep), got 'realtime'")
    if viewer not in ("save", "serve", "spawn", "none", "notebook"):
        raise ArgumentError("viewer", f"expected one of save, serve, spawn, none, notebook, got {viewer!r}")
    if steps is not None and int(steps) < 1:
        raise ArgumentError("steps", f"expected >= 1, got {steps}")
    if seed is not None and int(seed) < 0:
        raise ArgumentError("seed", f"expected >= 0, got {seed}")
    if not time_scale > 0:
        raise ArgumentError("time_scale", f"expected > 0, got {time_scale}")
    if out is not None and not save:
        raise ArgumentError("save", f"expected save=True with out={str(out)!r} (save=False writes no folder)")


def run(experiment: Experiment, *, out: str | Path | None = None, transport: Transport = "zenoh",
        adapt: bool = True, compare: bool = False, steps: int | None = None, seed: int | None = None,
        clock: Clock = "lockstep", time_scale: float = 1.0, viewer: Viewer = "save",
        keep_viewer: bool | None = None, zenoh_config: str | None = None, replay_links: str | Path | None = None,
        quiet: bool = False, allow_degraded: bool = False, insecure: bool = False,
        save: bool = True, agents: int | None = None, agents_per_process: int | None = None,
        shards: int | None = None) -> Result | Comparison:
    """Run an experiment, write its run folder and return its :class:`Result` (a :class:`Comparison` with
    ``compare=True``): what ``cmda run`` does, with the same arguments and defaults (``--time-scale`` is
    ``time_scale``, ``--no-adapt`` is ``adapt=False``).

    - ``out``: the run folder (default ``runs/<scenario>-<time>``); written as ``out.partial`` and
      renamed when everything succeeded, ``out.failed`` otherwise; an existing non-empty ``out`` is refused;
    - ``transport``: ``"zenoh"`` (one process per node over Zenoh on loopback, secured) or ``"inproc"``
      (every node in this process, deterministic and fast: what a notebook usually wants);
    - ``adapt=False``: the baseline (the same tube MPC without adaptation); ``compare``: adaptive and
      baseline with the same scenario and seed; ``steps``: default the scenario's; ``seed``: override it;
    - ``clock``: ``"lockstep"`` or ``"realtime"`` (Zenoh only); ``time_scale``: realtime speed-up;
    - ``viewer``: the Rerun dashboard: ``"save"`` (``run.rrd``), ``"serve"`` (web viewer), ``"spawn"``
      (native viewer), ``"none"``, and, in Python only, ``"notebook"``: the inline viewer of Jupyter,
      streamed live while the run goes (in-process; over Zenoh shown when the run ends);
      ``keep_viewer``: serve: keep the web viewer up after the run until Ctrl-C (default: when stdin is
      a terminal and not ``quiet``);
    - ``zenoh_config``: a Zenoh configuration file; ``replay_links``: replay the realised link traces
      of an earlier run folder; ``insecure``: Zenoh without TLS and access control (said on stderr);
    - ``quiet``: no assumption table, no progress (a bar in a terminal, a line every few seconds otherwise);
    - ``allow_degraded``: a ``degraded`` verdict counts as success in :attr:`Result.exit_status`;
    - ``save=False`` (Python only): write no run folder, keep the results in memory (``out`` must be None);
    - ``agents``: ``M`` of a scenario whose agents are generated (``agents: {count: ...}``, e.g.
      scenarios/swarm.yaml); ``agents_per_process``: over Zenoh, agents hosted per process (default: the
      scenario's ``runtime.agents_per_process``, ``auto``: one each up to 16 agents, else 4 hosts;
      cmda.harness.packing); ``shards``: over Zenoh, coordinator processes, each serving a slice of the agents
      (default: the scenario's ``runtime.shards``, 1; cmda.harness.shards).

    Raises :class:`ArgumentError` (a ``ValueError``) for a bad argument and :class:`RunError` for a run
    that produced no result. A run that produced a result is returned whatever its verdict
    (``result.verdict``, ``result.exit_status``): a failed run is evidence.

    ``viewer="notebook"`` here shows the viewer at once, but a Jupyter kernel delivers what it is sent
    only once the cell ends (it handles the widget's messages between cells): to watch a run live use
    :func:`cmda.start`, which runs it in the background.
    """
    return _run(experiment, out=out, transport=transport, adapt=adapt, compare=compare, steps=steps, seed=seed,
                clock=clock, time_scale=time_scale, viewer=viewer, keep_viewer=keep_viewer, zenoh_config=zenoh_config,
                replay_links=replay_links, quiet=quiet, allow_degraded=allow_degraded, insecure=insecure, save=save,
                live=None, agents=agents, agents_per_process=agents_per_process, shards=shards)


def _run(experiment: Experiment, *, out: str | Path | None, transport: str, adapt: bool, compare: bool,
         steps: int | None, seed: int | None, clock: str, time_scale: float, viewer: str, keep_viewer: bool | None,
         zenoh_config: str | None, replay_links: str | Path | None, quiet: bool, allow_degraded: bool,
         insecure: bool, save: bool, live: Mapping[str, Any] | None, agents: int | None = None,
         agents_per_process: int | None = None, shards: int | None = None) -> Result | Comparison:
    """:func:`run`; ``live``: per mode, the notebook viewer already shown (:func:`cmda.start`)."""
    from cmda.harness import assumptions, build
    from cmda.harness.execute import RunFailed, execute, replay_dir
    from cmda.harness.outdir import OutDir, OutDirError, check_fresh, default_out
    from cmda.harness.progress import Progress

    _validate(experiment, out=out, transport=transport, clock=clock, steps=steps, seed=seed, time_scale=time_scale,
              viewer=viewer, save=save)
    if agents is not None:
        experiment = _with_count(experiment, agents)
    if agents_per_process is not None and int(agents_per_process) < 1:
        raise ArgumentError("agents_per_process", f"expected >= 1, got {agents_per_process}")
    if shards is not None and not 1 <= int(shards) <= len(experiment.resolved.agents):
        raise ArgumentError("shards", f"expected 1 to {len(experiment.resolved.agents)} (one agent at least per "
                            f"shard), got {shards}")
    node_source = experiment
    if seed is not None:
        experiment = experiment.with_seed(int(seed))
    exp = experiment.resolved
    modes = ["adaptive", "baseline"] if compare else (["adaptive"] if adapt else ["baseline"])
    try:
        replay = {m: replay_dir(str(replay_links) if replay_links else None, m) for m in modes}
    except RunFailed as exc:
        raise ArgumentError("replay_links", str(exc).removeprefix("--replay-links: ")) from None
    if out is not None:
        try:
            check_fresh(Path(out))
        except OutDirError as exc:
            raise ArgumentError("out", str(exc)) from None
    if transport == "zenoh" and insecure:
        print("cmda run: INSECURE (--insecure): every node is a plain TCP peer without authentication; anyone who "
              "can reach the coordinator's port can command the agents and read every message", file=sys.stderr,
              flush=True)
    try:
        designs = build.designs(exp)
    except build.BuildError as exc:
        raise RunError(str(exc), exit_status=2) from None
    refs = build.references(exp, designs)
    if quiet:  # runnable = every governor feasible; the full report (model bounds: cmda check) only when shown
        rows = [assumptions.governor_row(exp, a, designs[a.id], refs[a.id]) for a in exp.agents]
    else:
        rows = assumptions.report(exp, designs, bounds=False, refs=refs)
        print(f"cmda: scenario {exp.name} ({exp.source}): assumptions", file=sys.stderr)
        print(assumptions.format_rows(rows), file=sys.stderr, flush=True)
    if not assumptions.runnable(rows):
        bad = [r.detail for r in rows if r.name == "governor feasible" and not r.holds]
        raise RunError(f"{exp.source}: governor: {bad[0] if bad else 'not runnable'}", exit_status=2)
    try:  # what the coordinator builds at each join, built here first (cmda check builds the same)
        build.build(exp, designs, refs)
    except build.BuildError as exc:
        raise RunError(str(exc), exit_status=2) from None
    keep = keep_viewer if keep_viewer is not None else (not quiet and bool(sys.stdin) and sys.stdin.isatty())
    with contextlib.ExitStack() as stack:
        tmp = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="cmda-run-")))
        folder = None
        if save:
            folder = OutDir(Path(out) if out is not None else default_out(exp.name))
            try:
                work = folder.create()
            except OutDirError as exc:
                raise ArgumentError("out", str(exc)) from None
        else:
            work = tmp / "run"
        scenario_path = _scenario_file(node_source, tmp) if transport == "zenoh" else Path(exp.source)
        try:
            results: dict[str, Result] = {}
            for mode in modes:
                sub = work / mode if compare else work
                total = steps if steps is not None else exp.steps
                bar = Progress(total, f"{exp.name} ({mode}, {transport})", quiet=quiet)
                update = bar.update if transport == "zenoh" else (lambda k, b=bar: (b.update(k), b.poll()))
                try:
                    r = execute(exp, scenario_path, sub, mode=mode, transport=transport, clock=clock,
                                time_scale=time_scale, steps=steps, viewer=viewer, zenoh_config=zenoh_config,
                                replay_links=replay[mode], designs=designs, progress=None if quiet else update,
                                poll=bar.poll, keep_viewer=keep, insecure=insecure,
                                agents_per_process=agents_per_process, shards=shards,
                                notebook=(live or {}).get(mode))
                except BaseException:
                    bar.close(done=False)
                    raise
                bar.close()
                for w in r.warnings:  # the recording asked for holds no data, or misses steps
                    print(f"cmda: warning: {mode}: {w}", file=sys.stderr, flush=True)
                rrd = sub / "run.rrd"
                results[mode] = Result(experiment, r.traj, r.metrics, r.warnings,
                                       recording=rrd.read_bytes() if viewer != "none" and rrd.is_file() else None)
            result: Result | Comparison = (Comparison(results["adaptive"], results["baseline"]) if compare
                                           else results[modes[0]])
            if folder is not None:
                result.save(work)
        except BaseException as exc:
            if folder is not None:
                failed = folder.fail()
                print(f"cmda: no result written; logs are in {failed}", file=sys.stderr, flush=True)
            if isinstance(exc, RunFailed):
                raise RunError(str(exc)) from None
            if isinstance(exc, OSError):
                raise RunError(f"writing the outputs: {exc}") from None
            raise
        if folder is not None:
            try:
                result.folder = folder.commit()
            except OutDirError as exc:
                raise ArgumentError("out", str(exc)) from None
    result.allow_degraded = bool(allow_degraded)
    if viewer == "notebook" and transport == "zenoh":  # in-process it was shown live, while it ran
        for res in results.values():
            res.show()
    return result


def sweep(experiment: Experiment, *, loss: Sequence[float] = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5),
          burst: Sequence[float] = (), burst_loss: float = 0.2, outage: Sequence[int] = (),
          policy: Sequence[str] = ("buffer", "hold", "zero"), seeds: int = 20, compare: bool = False,
          steps: int | None = None, jobs: int | None = None, executor: Literal["local", "dask"] = "local",
          scheduler: str | None = None) -> pandas.DataFrame:
    """The intermittent-channel study of ``cmda sweep``: one row per run, the columns of ``sweep.csv``.

    ``loss``: Bernoulli loss rates on both links; ``burst``: mean burst lengths at ``burst_loss``;
    ``outage``: blackout lengths in steps; ``policy``: ``buffer`` | ``buffer-open`` | ``feedback`` |
    ``hold`` | ``zero``; ``seeds``: the scenario seed + 0..seeds-1 per point;
    ``executor``: ``"local"`` (``jobs`` worker processes; default 1: in this process) or ``"dask"``
    (``cmda[dask]``: the Dask scheduler at ``scheduler``, or a LocalCluster of ``jobs`` processes started
    and closed here); the table is the same. Each process designs each agent once.

    Raises :class:`ArgumentError` (a ``ValueError``) for a bad argument and :class:`RunError` for a run that
    failed or a scheduler that cannot be reached (one line, ``exit_status`` 2).
    """
    import pandas as pd

    from cmda.harness.sweep import POLICIES, SweepFailed, build_grid, columns, make_rows
    from cmda.harness.sweep_exec import EXECUTORS, ExecutorError, run_tasks

    bad = [p for p in policy if p not in POLICIES]
    if bad:
        raise ArgumentError("policy", f"expected a subset of {', '.join(POLICIES)}, got {bad[0]!r}")
    if not (loss or burst or outage):
        raise ArgumentError("loss/burst/outage", "expected at least one sweep, got none")
    if int(seeds) < 1:
        raise ArgumentError("seeds", f"expected >= 1, got {seeds}")
    if executor not in EXECUTORS:
        raise ArgumentError("executor", f"expected one of {', '.join(map(repr, EXECUTORS))}, got {executor!r}")
    if scheduler is not None and executor != "dask":
        raise ArgumentError("scheduler", f"expected with executor='dask', got executor={executor!r}")
    grid = build_grid(experiment.data, losses=sorted(set(map(float, loss))), bursts=sorted(set(map(float, burst))),
                      burst_loss=float(burst_loss), outages=sorted(set(map(int, outage))),
                      policies=list(dict.fromkeys(policy)), seeds=int(seeds),
                      modes=["adaptive", "baseline"] if compare else ["adaptive"], steps=steps)
    tasks = list(grid.tasks.values())
    for t in tasks:  # every variant is valid before anything runs (the same error as a file)
        Experiment(t.data, source=experiment.source)
    try:
        results = run_tasks(tasks, int(jobs or 1), executor=executor, scheduler=scheduler, quiet=True)
    except SweepFailed as exc:
        raise RunError(str(exc)) from None
    except ExecutorError as exc:  # its text names the CLI's flags: --scheduler ADDRESS is scheduler ADDRESS
        raise RunError(str(exc).removeprefix("--"), exit_status=2) from None
    ids = experiment.agent_ids
    return pd.DataFrame(make_rows(grid, results, ids), columns=columns(ids))
