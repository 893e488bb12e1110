"""Merge the record pieces of one node (its first run and every restart) into one record.

Each incarnation of a node streams a piece (:mod:`cmda.records`): ``agent-a1.0.rec`` for the first run,
``agent-a1.1.rec`` after a restart, ... Rows are keyed by step: the pieces are concatenated in
incarnation order and, for a step recorded twice (an agent killed after it recorded a step but
before it saved its state resumes one step earlier), the later piece wins. An agent's steps that no
piece holds (a record damaged beyond its last complete chunk) become rows of NaN with ``source -1``,
listed in the record's ``missing_steps``, so that every array stays aligned with the steps.

Counters: those of the last piece (the node's latest state), with the per-incarnation counts summed
over the pieces and the events of all pieces in order; ``restarts`` is the number of pieces minus one.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import numpy as np

from agent.engine import ROW, agent_arrays
from cmda.records import load_pieces, percentiles
from coordinator.record import COLUMNS, coordinator_arrays

AGENT_SUMS = ("deadline_misses", "commands_missed", "plan_steps", "fallback_steps", "saturated_steps",
              "nonfinite_inputs", "decode_errors", "stalls")
COORD_SUMS = ("mpc_failures", "solves", "observations_missed", "superseded", "losses", "lost_s", "laws_sent",
              "late", "deferred", "tardy")


def _dedupe(steps: np.ndarray) -> np.ndarray:
    """Indices that keep the last occurrence of each step, in step order."""
    rev = steps[::-1]
    _, first_in_rev = np.unique(rev, return_index=True)
    return np.sort(len(steps) - 1 - first_in_rev)


def _sum_dicts(dicts: list[Mapping[str, int]]) -> dict[str, int]:
    out: dict[str, int] = {}
    for d in dicts:
        for k, v in (d or {}).items():
            out[k] = out.get(k, 0) + int(v)
    return out


def link_delays(nodes: Path, aid: str) -> tuple[set[int], dict[int, float]]:
    """From the saved link traces (empty without them): the steps whose observation (``<aid>/up``) or
    command (``<aid>/down``) an emulated link dropped (every copy), and per step the emulated delay [s]
    of its observation plus its command (first copies)."""
    from netem.trace import load_trace

    late: set[int] = set()
    delay: dict[int, float] = {}
    for d in ("up", "down"):
        p = nodes / f"link-{aid}-{d}.json.gz"
        if not p.exists():
            continue
        first: dict[int, float | None] = {}
        for r in load_trace(p):
            if r.step is None:
                continue
            s = int(r.step)
            dt = r.deliver_at - r.sent_at if r.fate == "delivered" and r.deliver_at is not None else None
            if dt is not None and (first.get(s) is None or dt < first[s]):
                first[s] = dt
            else:
                first.setdefault(s, None)
        for s, dt in first.items():
            if dt is None:
                late.add(s)
            else:
                delay[s] = delay.get(s, 0.0) + dt
    return late, delay


def link_missed(rows: Mapping[str, np.ndarray], nodes: Path, aid: str, window_s: float,
                coord: Mapping[str, np.ndarray] | None) -> np.ndarray:
    """Which deadline misses the emulated link caused (counterfactually): the link dropped the step's
    observation or command, or it delayed them and without that delay the command would have been in time
    -- the coordinator's time for that step plus the run's typical rest of a round trip (the median over its
    fresh steps of round trip minus link delay minus coordinator time) fits in the window. A miss that the
    coordinator and transport alone would have made is not the link's."""
    missed = rows["deadline_missed"].astype(bool)
    lost, delay = link_delays(nodes, aid)
    if not (lost or delay) or not missed.any():
        return np.zeros_like(missed)
    steps = rows["step"]
    c_ms: dict[int, float] = {}
    if coord is not None and f"{aid}/steps" in coord:
        c_ms = dict(zip(coord[f"{aid}/steps"].tolist(), coord[f"{aid}/step_ms"].tolist()))
    rest = [r / 1e3 - delay.get(int(s), 0.0) - c_ms.get(int(s), 0.0) / 1e3
            for s, r, src in zip(steps, rows["rtt_ms"], rows["source"]) if src == 0 and np.isfinite(r)]
    overhead = float(np.median(rest)) if rest else 0.0
    out = np.zeros_like(missed)
    for i in np.nonzero(missed)[0]:
        s = int(steps[i])
        alone = c_ms.get(s, 0.0) / 1e3 + max(overhead, 0.0)
        out[i] = s in lost or (delay.get(s, 0.0) > 0 and alone <= window_s)
    return out


def merge_agent(nodes: Path, aid: str, dt: float, window_s: float | None = None,
                coord: Mapping[str, np.ndarray] | None = None) -> tuple[dict[str, np.ndarray], dict[str, Any]] | None:
    """The merged record of agent ``aid`` (None: no piece at all); ``window_s``: how long a step's window
    stays open for its command (realtime: ``deadline * dt / time_scale``; None: misses are not attributed),
    ``coord``: the coordinator's merged arrays (its time per step, :func:`link_missed`)."""
    ps = load_pieces(nodes, f"agent-{aid}")
    ps = [p for p in ps if p[0].get("step") is not None and len(p[0]["step"])]
    if not ps:
        return None
    rows = {k: np.concatenate([p[0][k] for p in ps]) for k in ROW}
    keep = _dedupe(rows["step"])
    rows = {k: v[keep] for k, v in rows.items()}
    steps = rows["step"]
    full = np.arange(steps[0], steps[-1] + 1)
    missing = np.setdiff1d(full, steps)
    if missing.size:
        idx = np.searchsorted(full, steps)
        filled = {}
        for k, v in rows.items():
            fill = -1 if k in ("step", "source") else (False if v.dtype == bool else np.nan)
            a = np.full((full.size, *v.shape[1:]), fill, dtype=v.dtype)
            a[idx] = v
            filled[k] = a
        filled["step"] = full
        rows = filled
    arrays = agent_arrays(rows, dt)
    metas = [p[2] for p in ps]
    meta = dict(metas[-1]) if metas[-1] else {"agent": aid}
    for k in AGENT_SUMS:
        meta[k] = int(sum(int(m.get(k, 0) or 0) for m in metas))
    meta["rejected"] = _sum_dicts([m.get("rejected", {}) for m in metas])
    meta["events"] = [e for m in metas for e in m.get("events", [])]
    meta["steps"] = int(len(rows["step"]) - missing.size)
    meta["restarts"] = len(ps) - 1
    meta["missing_steps"] = [int(s) for s in missing]
    meta["truncated_pieces"] = [i for i, p in enumerate(ps) if p[3]]
    meta["round_trip_ms"] = percentiles(rows["rtt_ms"])
    if not metas[-1]:  # killed before it ever wrote its counters: what the rows tell
        src = rows["source"]
        meta.update(plan_steps=int(np.sum(src == 1)), fallback_steps=int(np.sum(src == 2)),
                    commands_missed=int(np.sum(~rows["received"] & (src >= 0))))
    # a window that an emulated link closed by itself (it dropped the step's observation or command, or delayed
    # them past the window) is the scenario's channel at work (the agent plays the plan it holds), not a late
    # coordinator: counted apart
    missed = rows["deadline_missed"].astype(bool)
    by_link = link_missed(rows, nodes, aid, window_s, coord) if window_s is not None else np.zeros_like(missed)
    meta["deadline_misses"] = int(np.sum(missed & ~by_link))
    meta["deadline_misses_link"] = int(np.sum(by_link))
    return arrays, meta


def merge_coordinator(nodes: Path, dims: Mapping[str, tuple[int, int]],
                      name: str = "coordinator") -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The merged record of the coordinator (``name``: of one shard, cmda.harness.shards) over its incarnations
    (FileNotFoundError: none at all)."""
    ps = load_pieces(nodes, name)
    if not ps:
        raise FileNotFoundError(f"{nodes}: no coordinator record")
    rows: dict[str, np.ndarray] = {}
    static: dict[str, np.ndarray] = {}
    for aid in dims:
        per = [p[0] for p in ps if p[0].get(f"{aid}/steps") is not None]
        if per:
            cols = {c: np.concatenate([r[f"{aid}/{c}"] for r in per]) for c in COLUMNS}
            keep = _dedupe(cols["steps"])
            rows.update({f"{aid}/{c}": v[keep] for c, v in cols.items()})
        for p in ps:  # the first join's reference (a rebuilt one is solved from the same join)
            if f"{aid}/gov_x" in p[1]:
                static.update({k: v for k, v in p[1].items() if k.startswith(f"{aid}/")})
                break
    arrays = coordinator_arrays(dims, rows, static)
    metas = [p[2] for p in ps if p[2]]
    meta: dict[str, Any] = dict(metas[-1]) if metas else {"agents": {}, "events": []}
    agents = {aid: dict(meta.get("agents", {}).get(aid, {})) for aid in dims}
    for aid, a in agents.items():
        for k in COORD_SUMS:
            a[k] = sum(m.get("agents", {}).get(aid, {}).get(k, 0) or 0 for m in metas)
        a["solves"] = int(arrays[f"{aid}/steps"].shape[0])
        a["mpc_failures"] = int(np.sum(~arrays[f"{aid}/ok"]))
        a["solve_ms"] = percentiles(arrays[f"{aid}/solve_ms"])
        a["step_ms"] = percentiles(arrays[f"{aid}/step_ms"])
    meta["agents"] = agents
    meta["events"] = [e for m in metas for e in m.get("events", [])]
    meta["rejected"] = _sum_dicts([m.get("rejected", {}) for m in metas])
    meta["decode_errors"] = int(sum(int(m.get("decode_errors", 0) or 0) for m in metas))
    meta["failed"] = next((m["failed"] for m in metas if m.get("failed")), None)
    meta["restarts"] = len(ps) - 1
    meta["incarnations"] = [m.get("incarnation") for m in metas]
    meta["truncated_pieces"] = [i for i, p in enumerate(ps) if p[3]]
    all_solve = np.concatenate([arrays[f"{a}/solve_ms"] for a in dims]) if dims else np.zeros(0)
    all_step = np.concatenate([arrays[f"{a}/step_ms"] for a in dims]) if dims else np.zeros(0)
    meta["solve_ms"], meta["step_ms"] = percentiles(all_solve), percentiles(all_step)
    return arrays, meta
