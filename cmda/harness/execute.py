"""One mode of one run (adaptive or baseline), in-process or over Zenoh, merged into results.

:func:`execute` drives the nodes (``inproc``: on one bus in this process; ``zenoh``: one
process per node via :mod:`cmda.harness.launch`), then reads the node records and builds the
trajectories and metrics. ``viewer="notebook"``: in-process, the dashboard streams to Rerun's inline
viewer while the run goes (:mod:`cmda.dashboard.notebook`); over Zenoh the dashboard process saves
``run.rrd`` (the caller shows it after the run). With a viewer, the dashboard's report (what it received per agent) is
checked against the steps the nodes recorded (:func:`check_recording`): ``metrics["dashboard"]``,
and warnings when the recording holds no data or misses steps. The caller owns the output
folder and the terminal (it prints ``ModeResult.warnings``).
"""

from __future__ import annotations

import re
import secrets
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from cmda.harness import report
from cmda.harness.inproc import RunFailed, run_inproc, save_nodes
from cmda.scenario.experiment import Experiment, signals_of
from coordinator.design import AgentDesign

__all__ = ["ModeResult", "RunFailed", "execute", "replay_dir", "run_id_for"]

@dataclass(frozen=True)
class ModeResult:
    traj: dict[str, np.ndarray]
    metrics: dict[str, Any]
    warnings: tuple[str, ...] = ()


def run_id_for(exp: Experiment, mode: str) -> str:
    """A fresh run id of a fixed length per scenario and mode: ``<name[:40]>-<mode>-<12 random hex>``.

    Fixed length on purpose: the run id is in every message's header, so its length is part of every
    message's size, which an emulated link with a ``rate`` turns into transmission time (and the
    link trace records). An id built from the pid and the time (as before) changed length with the
    pid's digits, so a replay in another process could see other sizes (issue #19).
    """
    name = re.sub(r"[^A-Za-z0-9_\-]", "-", exp.name)[:40]
    return f"{name}-{mode}-{secrets.token_hex(6)}"


def execute(exp: Experiment, scenario_path: Path, work: Path, *, mode: str, transport: str, clock: str,
            time_scale: float, steps: int | None, viewer: str, zenoh_config: str | None,
            replay_links: str | None = None, designs: Mapping[str, AgentDesign] | None = None,
            progress: Callable[[int], None] | None = None, poll: Callable[[], None] | None = None,
            keep_viewer: bool = False, insecure: bool = False, notebook: Any = None,
            agents_per_process: int | None = None, shards: int | None = None) -> ModeResult:
    """Run ``mode`` of ``exp`` with its records in ``work/nodes``; raises :class:`RunFailed`.

    ``progress(k)`` is called with the number of steps every agent has completed (in-process:
    on this thread; Zenoh: ``poll()`` is called on this thread while the launch runs and
    ``progress`` from a Zenoh thread, so it must only store). ``notebook``: the notebook viewer shown
    for this mode (:class:`cmda.dashboard.notebook.LiveViewer`; in-process, ``viewer="notebook"``).
    """
    adapt = mode == "adaptive"
    nodes = work / "nodes"
    run_id = run_id_for(exp, mode)
    dash_report: dict[str, Any] | None = None
    no_report: str | None = None
    restarts: list[dict[str, Any]] = []
    if transport == "inproc":
        observer = None
        dash = None
        if viewer != "none":
            from cmda.dashboard.app import Dashboard

            work.mkdir(parents=True, exist_ok=True)
            dash = Dashboard(run_id, mode=viewer, rrd_path=str(work / "run.rrd"),
                             signals={a.id: signals_of(a) for a in exp.agents}, notebook=notebook,
                             couplings=exp.couplings)
            observer = dash.handle
        try:
            run = run_inproc(exp, run_id, adapt=adapt, steps=steps, observer=observer, progress=progress,
                             replay_links=Path(replay_links) if replay_links else None, designs=designs)
        except (RunFailed, FileNotFoundError) as exc:
            raise RunFailed(str(exc)) from None
        finally:
            if dash is not None:
                dash.close()
        if dash is not None:
            dash_report = dash.summary()
        save_nodes(run, nodes)
    else:
        from cmda.harness.launch import Launch, LaunchFailed

        rt = exp.runtime
        n = steps if steps is not None else exp.steps
        timeout = (rt.run_timeout + 120.0 if rt.run_timeout is not None
                   else max(1800.0, 3.0 * n * exp.dt / (time_scale if clock == "realtime" else 1.0) + 300.0))
        # the notebook viewer lives in this process: over Zenoh the dashboard process saves run.rrd, shown after
        launch = Launch(scenario_path, run_id, work, adapt=adapt, steps=steps, clock=clock, time_scale=time_scale,
                        viewer="save" if viewer == "notebook" else viewer, zenoh_config=zenoh_config,
                        seed=exp.seed, replay_links=replay_links, keep_viewer=keep_viewer, insecure=insecure,
                        restart=rt.restart, timeout=timeout,
                        agents_per_process=agents_per_process or rt.agents_per_process,
                        shards=shards or rt.shards)
        try:
            launch.run([a.id for a in exp.agents], on_progress=poll, on_step=progress)
        except LaunchFailed as exc:
            raise RunFailed(f"run failed: {exc}") from None
        dash_report, no_report = launch.dashboard_report()
        restarts = launch.restarted
    c_arr, c_meta, agents = report.load_nodes(nodes, exp, time_scale if clock == "realtime" else 1.0)
    if c_meta.get("failed"):
        raise RunFailed(f"run failed: {c_meta['failed']}")
    traj = report.merge(exp, c_arr, agents)
    security = "in-process" if transport == "inproc" else ("insecure" if insecure else "mtls+acl")
    met = report.build_metrics(exp, mode, transport, clock, traj, c_meta, agents,
                               extra={"security": security, "restarts": restarts})
    warnings: tuple[str, ...] = ()
    if viewer != "none":
        met["dashboard"], warnings = check_recording(dash_report, no_report, traj, c_arr, [a.id for a in exp.agents])
    return ModeResult(traj, met, warnings)


def check_recording(dash: dict[str, Any] | None, no_report: str | None, traj: Mapping[str, np.ndarray],
                    coord: Mapping[str, np.ndarray], agent_ids: list[str],
                    rrd: str = "run.rrd") -> tuple[dict[str, Any], tuple[str, ...]]:
    """Compare the dashboard's report with the steps the nodes recorded: (metrics entry, warnings).

    Per agent, the recording should hold one ``AgentTelemetry`` row per step the agent recorded and
    one coordinator row per step the coordinator served it.
    """
    if dash is None:
        return {"report": None}, (f"{rrd}: {no_report or 'no dashboard report'}; it may be incomplete",)
    warnings = []
    out: dict[str, Any] = {k: dash.get(k) for k in ("received", "dropped", "rejected", "ignored", "overflow",
                                                     "samples")}
    out["agents"] = {}
    got_any = False
    for aid in agent_ids:
        want_agent = int(traj[f"{aid}/u"].shape[0]) if f"{aid}/u" in traj else 0
        want_coord = int(np.asarray(coord.get(f"{aid}/solve_ms", ())).shape[0])
        s = dash.get("agents", {}).get(aid)
        got_agent = int(s["agent"]["count"]) if s else 0
        got_coord = int(s["coordinator"]["count"]) if s else 0
        got_any = got_any or got_agent > 0 or got_coord > 0
        out["agents"][aid] = {"agent": got_agent, "agent_expected": want_agent, "coordinator": got_coord,
                              "coordinator_expected": want_coord, "agent_info": bool(s and s["agent_info"] is not None),
                              "first_step": s["agent"]["first_step"] if s else None}
        if got_agent < want_agent or got_coord < want_coord:
            warnings.append(f"{rrd} holds {got_agent} of {want_agent} steps of {aid} "
                            f"(and {got_coord} of {want_coord} coordinator rows)"
                            + (f", from step {s['agent']['first_step']}" if s and s["agent"]["count"] else ""))
        elif s and s["agent_info"] is None:
            warnings.append(f"{rrd}: no AgentInfo of {aid} arrived (its bounds and -W are not shown)")
    if not got_any:
        warnings = [f"{rrd} holds no data: the dashboard received {dash.get('received', 0)} telemetry samples of "
                    f"this run (see logs/dashboard.log)"]
    return out, tuple(warnings)


def replay_dir(replay_links: str | None, mode: str) -> str | None:
    """``--replay-links RUN``: the recorded link traces of an earlier run (its ``nodes/``)."""
    if not replay_links:
        return None
    base = Path(replay_links)
    for cand in (base / "nodes", base / mode / "nodes", base):
        if any(cand.glob("link-*.json.gz")):
            return str(cand)
    raise RunFailed(f"--replay-links: expected a run directory with recorded link traces, got {str(base)!r}")
