"""``cmda.run``, ``cmda.check``, ``cmda.sweep``: the CLI's run, check and sweep as functions.

They call the same harness code as ``cmda run`` / ``cmda check`` / ``cmda sweep``
(:func:`cmda.harness.execute.execute`, :func:`cmda.harness.assumptions.report`, the sweep grid and
workers of :mod:`cmda.harness.sweep`), so a run gives the same trajectories and metrics from
both (tested). What the CLI adds is the terminal: progress bar, tables and the output folder.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Iterator, Literal, Sequence

from cmda.api.experiment import Experiment
from cmda.api.result import SCENARIO_FILE, Comparison, Result

if TYPE_CHECKING:
    import pandas

__all__ = ["Check", "CheckRow", "RunError", "check", "run", "sweep"]

Transport = Literal["inproc", "zenoh"]
Clock = Literal["lockstep", "realtime"]
Viewer = Literal["none", "save", "serve", "spawn", "notebook"]


class RunError(RuntimeError):
    """A run that produced no result (a node failed, the governor is infeasible, bad arguments)."""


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
    """Which of the paper's assumptions hold for ``experiment`` (the rows of ``cmda check``)."""
    from cmda.harness import assumptions

    rows = assumptions.report(experiment.resolved)
    return Check(tuple(CheckRow(r.agent, r.name, r.holds, r.detail) for r in rows), bool(assumptions.runnable(rows)))


def _scenario_file(experiment: Experiment, work: Path) -> Path:
    """The file the Zenoh nodes load: the experiment's own file, or its data written into ``work``."""
    if experiment.path is not None:
        return experiment.path
    p = work / SCENARIO_FILE
    p.write_text(experiment.to_yaml())
    return p


def run(experiment: Experiment, *, transport: Transport = "inproc", clock: Clock = "lockstep",
        steps: int | None = None, compare: bool = False, adapt: bool = True, viewer: Viewer = "none",
        out: str | Path | None = None, time_scale: float = 1.0, zenoh_config: str | None = None,
        replay_links: str | Path | None = None, insecure: bool = False) -> Result | Comparison:
    """Run an experiment and return its :class:`Result` (a :class:`Comparison` with ``compare=True``).

    - ``transport``: ``"inproc"`` (every node in this process, deterministic) or ``"zenoh"``
      (one process per node over Zenoh on loopback, as ``cmda run``);
    - ``clock``: ``"lockstep"`` or ``"realtime"`` (Zenoh only); ``time_scale``: realtime speed-up;
    - ``steps``: the number of steps (default: the scenario's);
    - ``compare``: adaptive and baseline with the same seed; ``adapt=False``: the baseline alone;
    - ``viewer``: the Rerun dashboard, as ``cmda run --viewer`` (``"save"`` writes
      ``<out>/run.rrd``, so it needs ``out``); ``"notebook"`` shows the recording inline;
    - ``out``: also write the run folder there, as ``cmda run --out`` (plus ``scenario.yaml``);
    - ``insecure``: Zenoh without TLS and access control (``cmda run --insecure``; secured by default).
    """
    from cmda.harness import assumptions
    from cmda.harness.execute import RunFailed, execute, replay_dir
    from coordinator.design import design_all

    if transport not in ("inproc", "zenoh"):
        raise ValueError(f"transport: expected 'inproc' or 'zenoh', got {transport!r}")
    if clock not in ("lockstep", "realtime"):
        raise ValueError(f"clock: expected 'lockstep' or 'realtime', got {clock!r}")
    if transport == "inproc" and clock == "realtime":
        raise ValueError("clock: expected 'lockstep' with transport 'inproc' (the in-process runner is lockstep), "
                         "got 'realtime'")
    if viewer not in ("none", "save", "serve", "spawn", "notebook"):
        raise ValueError(f"viewer: expected one of none, save, serve, spawn, notebook, got {viewer!r}")
    if steps is not None and int(steps) < 1:
        raise ValueError(f"steps: expected >= 1, got {steps}")
    if viewer == "save" and out is None:
        raise ValueError("viewer: 'save' writes <out>/run.rrd: expected out=..., got None")
    if out is not None and Path(out).exists() and (not Path(out).is_dir() or any(Path(out).iterdir())):
        raise ValueError(f"out: expected a new or empty directory, got existing {str(out)!r} (nothing was changed)")
    exp = experiment.resolved
    designs = design_all(exp)
    # runnable = every governor feasible (the rule of `cmda run`); the full report is cmda.check
    rows = [assumptions.governor_row(exp, a, designs[a.id]) for a in exp.agents]
    if not assumptions.runnable(rows):
        bad = [r.detail for r in rows if r.name == "governor feasible" and not r.holds]
        raise RunError(f"{exp.source}: governor: {bad[0] if bad else 'not runnable'}")
    modes = ["adaptive", "baseline"] if compare else (["adaptive"] if adapt else ["baseline"])
    results: dict[str, Result] = {}
    with tempfile.TemporaryDirectory(prefix="cmda-run-") as tmp:
        base = Path(out) if out is not None else Path(tmp)
        base.mkdir(parents=True, exist_ok=True)
        scenario_path = _scenario_file(experiment, Path(tmp)) if transport == "zenoh" else Path(exp.source)
        dash_mode = "save" if viewer == "notebook" else viewer
        for mode in modes:
            work = base / mode if compare else base
            try:
                r = execute(exp, scenario_path, work, mode=mode, transport=transport, clock=clock,
                            time_scale=time_scale, steps=steps, viewer=dash_mode, zenoh_config=zenoh_config,
                            replay_links=replay_dir(str(replay_links) if replay_links else None, mode),
                            designs=designs, insecure=insecure)
            except RunFailed as exc:
                raise RunError(str(exc)) from None
            rrd = (work / "run.rrd").read_bytes() if viewer != "none" and (work / "run.rrd").is_file() else None
            results[mode] = Result(experiment, r.traj, r.metrics, r.warnings, recording=rrd)
            if viewer == "notebook":
                results[mode].show()
        result: Result | Comparison = (Comparison(results["adaptive"], results["baseline"]) if compare
                                       else results[modes[0]])
        if out is not None:
            result.save(base)
    return result


def sweep(experiment: Experiment, *, loss: Sequence[float] = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5),
          burst: Sequence[float] = (), burst_loss: float = 0.2, outage: Sequence[int] = (),
          policy: Sequence[str] = ("buffer", "hold", "zero"), seeds: int = 20, compare: bool = False,
          steps: int | None = None, jobs: int | None = None) -> pandas.DataFrame:
    """The intermittent-channel study of ``cmda sweep``: one row per run, the columns of ``sweep.csv``.

    ``loss``: Bernoulli loss rates on both links; ``burst``: mean burst lengths at ``burst_loss``;
    ``outage``: blackout lengths in steps; ``policy``: ``buffer`` | ``hold`` | ``zero``;
    ``seeds``: the scenario seed + 0..seeds-1 per point; ``jobs``: worker processes (default 1).
    """
    import pandas as pd

    from cmda.harness.sweep import POLICIES, SweepFailed, build_grid, columns, make_rows, run_tasks

    bad = [p for p in policy if p not in POLICIES]
    if bad:
        raise ValueError(f"policy: expected a subset of {', '.join(POLICIES)}, got {bad[0]!r}")
    if not (loss or burst or outage):
        raise ValueError("loss/burst/outage: expected at least one sweep, got none")
    if int(seeds) < 1:
        raise ValueError(f"seeds: expected >= 1, got {seeds}")
    grid = build_grid(experiment.data, losses=sorted(set(map(float, loss))), bursts=sorted(set(map(float, burst))),
                      burst_loss=float(burst_loss), outages=sorted(set(map(int, outage))),
                      policies=list(dict.fromkeys(policy)), seeds=int(seeds),
                      modes=["adaptive", "baseline"] if compare else ["adaptive"], steps=steps)
    tasks = list(grid.tasks.values())
    for t in tasks:  # every variant is valid before anything runs (the same error as a file)
        Experiment(t.data, source=experiment.source)
    try:
        results = run_tasks(tasks, int(jobs or 1), quiet=True)
    except SweepFailed as exc:
        raise RunError(str(exc)) from None
    ids = experiment.agent_ids
    return pd.DataFrame(make_rows(grid, results, ids), columns=columns(ids))
