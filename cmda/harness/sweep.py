"""The intermittent-channel study behind ``cmda sweep`` (loss rate, burstiness, outages x fallback policy).

For every point of the grid the scenario's YAML data is copied and changed in three places only:

* ``links.default.up`` and ``links.default.down`` are replaced by
  ``{clock: step, loss: <model>}`` (plus the scenario's own ``delay`` of that direction, if it has
  one; per-agent ``links.agents`` overrides and every other impairment are dropped, so the sweep
  alone decides the channel). The loss model is ``{model: none}`` for ``p == 0``,
  ``{model: bernoulli, p: p}`` for a mean burst ``L == 1`` and
  ``{model: burst, rate: p, mean_burst: L}`` otherwise. An outage of ``L`` steps is a
  deterministic blackout on both links with no random loss,
  ``outages: [{start: (20 - 1/2) dt, duration: L dt}]``: the half-step offset keeps the window's
  edges off every send time (observations are sent at ``k dt``, commands up to ``dt/2`` later),
  so exactly the messages of steps ``20 .. 19 + L`` are lost in both directions;
* ``runtime``: the policy, ``buffer`` = ``{plan_buffer: true, fallback: hold}``, ``buffer-open`` = the same
  with ``plan_feedback: false`` (the plan played open loop, not about its planned state: agent/buffer.py),
  ``feedback`` = the buffer, then the design's local feedback law (``fallback: feedback``, the runtime default),
  ``hold`` = ``{plan_buffer: false, fallback: hold}``, ``zero`` = ``{plan_buffer: false, fallback: zero}``;
* ``seed``: the scenario's seed + k, k = 0 .. seeds-1. The loss clock is ``step`` and the fate
  streams are spawned from (seed, link name), so for a given seed every policy and mode sees the
  same loss pattern (paired samples, common random numbers).

Sweeps: ``--loss`` (Bernoulli, L = 1), ``--burst`` (mean burst L at loss ``--burst-loss``) and
``--outage`` (blackouts of L steps starting at step 20). Identical variants (e.g. the burst sweep's
L = 1 and the loss sweep at the same rate) are run once. Each run is an in-process lockstep run
(:mod:`cmda.harness.sweep_run`: the agents' designs computed once per worker process, no telemetry)
on an executor (:mod:`cmda.harness.sweep_exec`: local ``spawn`` worker processes by default, or a
Dask cluster); only YAML dicts cross the process boundary. Per run also the plan and prediction
errors of :mod:`cmda.harness.channel_metrics`. Outputs:
``sweep.csv`` (one row per run), ``summary.json`` (medians / quartiles per grid point,
``longest_outage_survived``) and ``cost_vs_loss.png``, ``cost_vs_burst.png``,
``outage.png``.
"""

from __future__ import annotations

import copy
import csv
import io
import json
import math
from dataclasses import dataclass, field
from typing import Any, Iterable

POLICIES: dict[str, dict[str, Any]] = {
    "buffer": {"plan_buffer": True, "fallback": "hold", "plan_feedback": True},
    "buffer-open": {"plan_buffer": True, "fallback": "hold", "plan_feedback": False},
    "feedback": {"plan_buffer": True, "fallback": "feedback", "plan_feedback": True},
    "hold": {"plan_buffer": False, "fallback": "hold", "plan_feedback": True},
    "zero": {"plan_buffer": False, "fallback": "zero", "plan_feedback": True},
}
OUTAGE_START_STEP = 20
CONVERGED_FRACTION = 0.1  # converged: final_error < 10 % of ||x0 - x_e|| for every agent
DEFAULT_LOSS = "0,0.1,0.2,0.3,0.4,0.5"

BASE_COLUMNS = [
    "sweep", "loss", "burst", "outage", "policy", "mode", "seed",
    "cost", "state_cost", "tracking_iae", "tail_rms", "final_error", "final_error_ratio",
    "max_state_violation", "max_input_violation", "within_x", "converged",
    "commands_missed", "observations_missed", "plan_steps", "fallback_steps", "mpc_failures",
    "plan_error_median", "plan_error_max", "prediction_error_median", "prediction_error_max", "mismatch_median",
    "loss_up", "loss_down", "wall_s",
]


# --------------------------------------------------------------------------- grid


def loss_model(p: float, burst: float) -> dict[str, Any]:
    """The ``loss:`` dict for rate ``p`` and mean burst ``burst`` (none / bernoulli / burst)."""
    if p == 0:
        return {"model": "none"}
    if burst == 1:
        return {"model": "bernoulli", "p": float(p)}
    return {"model": "burst", "rate": float(p), "mean_burst": float(burst)}


def link_dict(base: dict[str, Any] | None, *, p: float = 0.0, burst: float = 1.0, outage: int = 0,
              dt: float = 1.0) -> dict[str, Any]:
    """One direction's link dict: step clock, the loss model, the scenario's delay if any, an outage."""
    out: dict[str, Any] = {"clock": "step", "loss": loss_model(p, burst)}
    if isinstance(base, dict) and base.get("delay") is not None:
        out["delay"] = copy.deepcopy(base["delay"])
    if outage > 0:
        out["outages"] = [{"start": (OUTAGE_START_STEP - 0.5) * dt, "duration": outage * dt}]
    return out


def variant_data(data: dict[str, Any], *, loss: float = 0.0, burst: float = 1.0, outage: int = 0,
                 policy: str = "buffer", seed_offset: int = 0) -> dict[str, Any]:
    """A deep copy of the scenario's YAML data with the links, runtime policy and seed of one run."""
    if policy not in POLICIES:
        raise ValueError(f"expected a policy in {sorted(POLICIES)}, got {policy!r}")
    d = copy.deepcopy(data)
    links = d.get("links") if isinstance(d.get("links"), dict) else {}
    default = links.get("default") if isinstance(links.get("default"), dict) else {}
    dt = float(d["dt"])
    d["links"] = {"default": {direction: link_dict(default.get(direction), p=loss, burst=burst, outage=outage, dt=dt)
                              for direction in ("up", "down")}}
    runtime = dict(d.get("runtime") or {})
    runtime.update(POLICIES[policy])
    d["runtime"] = runtime
    d["seed"] = int(d.get("seed", 0)) + int(seed_offset)
    return d


@dataclass
class Point:
    """One row of the study (before its result is known)."""

    sweep: str
    loss: float
    burst: float
    outage: int
    policy: str
    mode: str
    seed: int
    key: str  # identifies the run (identical variants share it)


class SweepFailed(RuntimeError):
    """A run of the grid failed: the sweep writes no result."""


@dataclass
class Task:
    key: str
    data: dict[str, Any]
    adapt: bool
    steps: int | None
    run_id: str


@dataclass
class Grid:
    points: list[Point] = field(default_factory=list)
    tasks: dict[str, Task] = field(default_factory=dict)


def _key(data: dict[str, Any], mode: str, steps: int | None) -> str:
    return json.dumps({"data": data, "mode": mode, "steps": steps}, sort_keys=True, default=str)


def build_grid(data: dict[str, Any], *, losses: Iterable[float] = (), bursts: Iterable[float] = (),
               burst_loss: float = 0.2, outages: Iterable[int] = (), policies: Iterable[str] = ("buffer",),
               seeds: int = 1, modes: Iterable[str] = ("adaptive",), steps: int | None = None) -> Grid:
    """Every point of the three sweeps; identical variants become one task."""
    grid = Grid()
    losses, bursts, outages, policies, modes = list(losses), list(bursts), list(outages), list(policies), list(modes)
    specs: list[tuple[str, float, float, int]] = []
    specs += [("loss", float(p), 1.0, 0) for p in losses]
    specs += [("burst", float(burst_loss), float(L), 0) for L in bursts]
    specs += [("outage", 0.0, 1.0, int(L)) for L in outages]
    for sweep, p, L, out in specs:
        for policy in policies:
            for mode in modes:
                for k in range(seeds):
                    d = variant_data(data, loss=p, burst=L, outage=out, policy=policy, seed_offset=k)
                    key = _key(d, mode, steps)
                    if key not in grid.tasks:
                        grid.tasks[key] = Task(key, d, mode == "adaptive", steps, f"sweep-{len(grid.tasks)}")
                    grid.points.append(Point(sweep, p, L, out, policy, mode, d["seed"], key))
    return grid


def describe(d: dict[str, Any], adapt: bool) -> str:
    up = d["links"]["default"]["up"]
    rt = d["runtime"]
    return (f"seed {d['seed']}, {'adaptive' if adapt else 'baseline'}, loss {json.dumps(up['loss'])}, "
            f"outages {json.dumps(up.get('outages', []))}, plan_buffer {rt['plan_buffer']}, fallback {rt['fallback']}")


# --------------------------------------------------------------------------- rows, CSV, summary


def make_rows(grid: Grid, results: dict[str, dict[str, Any]], agent_ids: list[str]) -> list[dict[str, Any]]:
    rows = []
    for pt in grid.points:
        r = results[pt.key]
        row: dict[str, Any] = {"sweep": pt.sweep, "loss": pt.loss, "burst": pt.burst, "outage": pt.outage,
                               "policy": pt.policy, "mode": pt.mode, "seed": pt.seed}
        for c in BASE_COLUMNS[7:]:
            row[c] = r[c]
        for aid in agent_ids:
            row[f"cost_{aid}"] = r["agent_cost"].get(aid, math.nan)
        rows.append(row)
    return rows


def columns(agent_ids: list[str]) -> list[str]:
    i = BASE_COLUMNS.index("cost") + 1
    return BASE_COLUMNS[:i] + [f"cost_{a}" for a in agent_ids] + BASE_COLUMNS[i:]


def csv_bytes(rows: list[dict[str, Any]], agent_ids: list[str]) -> bytes:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=columns(agent_ids), lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in r.items()})
    return buf.getvalue().encode()


def _quantiles(values: list[float]) -> dict[str, float]:
    import numpy as np

    v = np.asarray(values, dtype=float)
    return {"median": float(np.median(v)), "q25": float(np.percentile(v, 25)), "q75": float(np.percentile(v, 75))}


def _nanmedian(values: list[float]) -> float:
    """Median of the finite values (a run without plan steps has no plan error); nan if none."""
    import numpy as np

    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    return float(np.median(v)) if v.size else float("nan")


def aggregate(rows: list[dict[str, Any]], sweep: str) -> list[dict[str, Any]]:
    """Per (policy, mode, grid value): medians and quartiles over seeds, worst cases, counts."""
    xkey = {"loss": "loss", "burst": "burst", "outage": "outage"}[sweep]
    groups: dict[tuple, list[dict[str, Any]]] = {}
    for r in rows:
        if r["sweep"] == sweep:
            groups.setdefault((r["policy"], r["mode"], r[xkey]), []).append(r)
    out = []
    for (policy, mode, x), rs in groups.items():
        g: dict[str, Any] = {"policy": policy, "mode": mode, xkey: x, "seeds": len(rs)}
        for metric in ("cost", "state_cost", "tracking_iae"):
            q = _quantiles([r[metric] for r in rs])
            g.update({f"{metric}_median": q["median"], f"{metric}_q25": q["q25"], f"{metric}_q75": q["q75"]})
        g.update({f"{k}_median": _nanmedian([r.get(f"{k}_median", math.nan) for r in rs])
                  for k in ("plan_error", "prediction_error", "mismatch")})
        g.update({
             "tail_rms_median": _quantiles([r["tail_rms"] for r in rs])["median"],
             "final_error_ratio_max": max(r["final_error_ratio"] for r in rs),
             "max_state_violation_median": _quantiles([r["max_state_violation"] for r in rs])["median"],
             "max_state_violation_max": max(r["max_state_violation"] for r in rs),
             "max_input_violation_max": max(r["max_input_violation"] for r in rs),
             "seeds_within_x": sum(1 for r in rs if r["within_x"]),
             "seeds_converged": sum(1 for r in rs if r["converged"]),
             "commands_missed_mean": sum(r["commands_missed"] for r in rs) / len(rs),
             "observations_missed_mean": sum(r["observations_missed"] for r in rs) / len(rs),
             "plan_steps_mean": sum(r["plan_steps"] for r in rs) / len(rs),
             "fallback_steps_mean": sum(r["fallback_steps"] for r in rs) / len(rs),
             "loss_up_mean": sum(r["loss_up"] for r in rs) / len(rs),
             "loss_down_mean": sum(r["loss_down"] for r in rs) / len(rs)})
        if sweep != "outage":
            g["burst" if sweep == "loss" else "loss"] = rs[0]["burst" if sweep == "loss" else "loss"]
        out.append(g)
    out.sort(key=lambda g: (g["mode"], g["policy"], g[xkey]))
    return out


def longest_outage_survived(rows: list[dict[str, Any]], mode: str = "adaptive") -> dict[str, int | None]:
    """Per policy: the longest outage L (steps) for which every seed stays within X and converges."""
    out: dict[str, int | None] = {}
    by: dict[tuple[str, int], list[dict[str, Any]]] = {}
    for r in rows:
        if r["sweep"] == "outage" and r["mode"] == mode:
            by.setdefault((r["policy"], r["outage"]), []).append(r)
    for policy in dict.fromkeys(p for p, _ in by):
        ok = [L for (p, L), rs in by.items() if p == policy and all(r["within_x"] and r["converged"] for r in rs)]
        out[policy] = max(ok) if ok else None
    return out


def build_summary(exp, source: str, flags: dict[str, Any], rows: list[dict[str, Any]], *,
                  n_tasks: int, wall_s: float) -> dict[str, Any]:
    summary: dict[str, Any] = {
        "scenario": exp.name, "source": source, "base_seed": exp.seed,
        "steps": flags["steps"] if flags["steps"] is not None else exp.steps, "dt": exp.dt,
        "grid": {"loss": flags["losses"], "burst": flags["bursts"], "burst_loss": flags["burst_loss"],
                 "outage": flags["outages"], "outage_start_step": OUTAGE_START_STEP,
                 "policy": flags["policies"], "modes": flags["modes"], "seeds": flags["seeds"]},
        "policies": {p: POLICIES[p] for p in flags["policies"]},
        "runs": len(rows), "distinct_runs": n_tasks, "jobs": flags["jobs"],
        "executor": flags.get("executor", "local"), "wall_s": wall_s,
        "survival_criterion": (f"every seed: max_state_violation == 0 (within X at every step) and, for every "
                               f"agent, final_error < {CONVERGED_FRACTION:g} * ||x0 - x_e|| (converged)"),
    }
    for sweep in ("loss", "burst", "outage"):
        agg = aggregate(rows, sweep)
        if agg:
            summary[sweep] = agg
    if flags["outages"]:
        summary["longest_outage_survived"] = longest_outage_survived(rows, flags["modes"][0])
        summary["longest_outage_survived_by_mode"] = {m: longest_outage_survived(rows, m) for m in flags["modes"]}
    return summary
