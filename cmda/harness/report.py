"""Merging node records into one run's outputs: trajectories.npz, metrics.json, figures/."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from cmda.records import atomic_write_bytes, load_record, percentiles
from cmda.scenario.experiment import Experiment

LYAPUNOV_TOL = 1e-9


def load_nodes(nodes_dir: Path, exp: Experiment) -> tuple[dict[str, np.ndarray], dict[str, Any], dict[str, tuple]]:
    c_arr, c_meta = load_record(nodes_dir / "coordinator")
    agents = {}
    for a in exp.agents:
        p = nodes_dir / f"agent-{a.id}"
        if p.with_suffix(".npz").exists():
            agents[a.id] = load_record(p)
    return c_arr, c_meta, agents


def reference_series(gov_x: np.ndarray, gov_u: np.ndarray, x_e: np.ndarray, u_e: np.ndarray, T: int):
    """``x^r_0..x^r_T`` and ``u^r_0..u^r_{T-1}``, padded with the equilibrium."""
    N = gov_u.shape[0]
    xr = np.array([gov_x[t] if t <= N else x_e for t in range(T + 1)]).reshape(T + 1, -1)
    ur = np.array([gov_u[t] if t < N else u_e for t in range(T)]).reshape(T, -1)
    return xr, ur


def merge(exp: Experiment, c_arr: dict[str, np.ndarray], agents: dict[str, tuple]) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for a in exp.agents:
        if a.id not in agents:
            continue
        arr, _ = agents[a.id]
        T = arr["u"].shape[0]
        xr, ur = reference_series(c_arr[f"{a.id}/gov_x"], c_arr[f"{a.id}/gov_u"], a.x_e, a.u_e, T)
        m, q = a.W.shape
        out.update({
            f"{a.id}/t": arr["t"], f"{a.id}/x": arr["x"], f"{a.id}/x_ref": xr, f"{a.id}/u_ref": ur,
            f"{a.id}/u_mpc": arr["u_mpc"], f"{a.id}/u_adapt": arr["u_adapt"], f"{a.id}/u": arr["u"],
            f"{a.id}/K": arr["K"].reshape(-1, m, q), f"{a.id}/V_a": arr["V_a"], f"{a.id}/source": arr["source"],
            f"{a.id}/saturated": arr["saturated"],
        })
    return out


def agent_metrics(exp: Experiment, aid: str, traj: dict[str, np.ndarray], counters: dict[str, Any]) -> dict[str, Any]:
    a = exp.agent(aid)
    Q, R = a.mpc.Q, a.mpc.R
    x, xr, u, ur = (traj[f"{aid}/{k}"] for k in ("x", "x_ref", "u", "u_ref"))
    T = u.shape[0]
    dt = exp.dt
    err_e = np.linalg.norm(x - a.x_e, axis=1)
    tail = err_e[T - max(1, T // 4) + 1:] if T >= 4 else err_e
    ex = x[:T] - xr[:T]
    eu = u - ur
    cost = float(np.einsum("ti,ij,tj->", ex, Q, ex) + np.einsum("ti,ij,tj->", eu, R, eu))
    V = traj[f"{aid}/V_a"]
    K_T = traj[f"{aid}/K"][-1]
    return {
        "final_error": float(err_e[-1]),
        "tail_rms": float(np.sqrt(np.mean(tail ** 2))),
        "tracking_iae": float(np.sum(np.linalg.norm(ex, axis=1)) * dt),
        "cost": cost,
        "max_state_violation": float(max(a.X.distance_outside(v) for v in x)),
        "max_input_violation": float(max(a.U.distance_outside(v) for v in u)),
        "weight_error": float(np.linalg.norm(K_T + a.W)),
        "lyapunov_monotone": bool(np.all(np.diff(V) <= LYAPUNOV_TOL * max(1.0, float(V[0])))),
        "saturated_steps": int(np.sum(traj[f"{aid}/saturated"])),
        "deadline_misses": int(counters.get("deadline_misses", 0)),
        "commands_missed": int(counters.get("commands_missed", 0)),
        "plan_steps": int(counters.get("plan_steps", 0)),
        "fallback_steps": int(counters.get("fallback_steps", 0)),
        "round_trip_ms": counters.get("round_trip_ms", percentiles([])),
        "decode_errors": int(counters.get("decode_errors", 0)),
        "rejected": dict(counters.get("rejected", {})),  # dropped messages per reason (docs/security.md)
        "nonfinite_inputs": int(counters.get("nonfinite_inputs", 0)),
    }


def build_metrics(exp: Experiment, mode: str, transport: str, clock: str, traj: dict[str, np.ndarray],
                  c_meta: dict[str, Any], agents: dict[str, tuple],
                  extra: dict[str, Any] | None = None) -> dict[str, Any]:
    steps = max((agents[a][0]["u"].shape[0] for a in agents), default=0)
    met: dict[str, Any] = {
        "scenario": exp.name, "mode": mode, "transport": transport, "clock": clock, "steps": steps, "dt": exp.dt,
        "seed": exp.seed,
        "agents": {aid: agent_metrics(exp, aid, traj, agents[aid][1]) for aid in agents},
        "solve_ms": c_meta.get("solve_ms"), "step_ms": c_meta.get("step_ms"),
        "coordinator": {"decode_errors": c_meta.get("decode_errors", 0), "rejected": c_meta.get("rejected", {}),
                        "incarnation": c_meta.get("incarnation"), "sessions": c_meta.get("sessions"),
                        "agents": c_meta.get("agents", {}), "events": c_meta.get("events", [])},
    }
    for aid in agents:
        ca = c_meta.get("agents", {}).get(aid, {})
        met["agents"][aid]["observations_missed"] = int(ca.get("observations_missed", 0))
        met["agents"][aid]["mpc_failures"] = int(ca.get("mpc_failures", 0))
        met["agents"][aid]["acknowledged"] = ca.get("acknowledged", {})
    links = {}
    for aid, (_, meta) in agents.items():
        up = meta.get("links", {}).get("up")
        down = c_meta.get("links", {}).get(aid, {}).get("down")
        if up is not None or down is not None:
            links[aid] = {"up": up, "down": down}
    if links:
        met["links"] = links
    if extra:
        met.update(extra)
    return met


def write_outputs(out: Path, exp: Experiment, traj: dict[str, np.ndarray], metrics: dict[str, Any],
                  *, figures: bool = True, compare_with: dict[str, np.ndarray] | None = None) -> None:
    import io

    out.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    np.savez(buf, **traj)
    atomic_write_bytes(out / "trajectories.npz", buf.getvalue())
    atomic_write_bytes(out / "metrics.json", json.dumps(metrics, indent=2).encode())
    if figures:
        from cmda.harness.figures import write_figures

        write_figures(out / "figures", exp, traj, baseline=compare_with)
