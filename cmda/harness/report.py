"""Merging node records into one run's outputs: trajectories.npz, metrics.json, figures/."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from cmda.harness.verdict import judge
from cmda.records import atomic_write_bytes, percentiles
from cmda.scenario.experiment import Experiment

LYAPUNOV_TOL = 1e-9
SETTLE_FRACTION = 0.02  # settling: ||x_t - x_e|| stays within 2 % of ||x_0 - x_e|| from then on
MIN_TAIL_STEPS = 20
TAIL_RULE = "x_t for N_gov + 2 N_mpc <= t <= T (reference at x_e, then one more MPC horizon to settle)"
DEFINITIONS = {
    "final_error": "||x_T - x_e||",
    "tail_rms": "sqrt(mean ||x_t - x_e||^2) over the tail window; null when the run is shorter than the window",
    "tail_max": "max ||x_t - x_e|| over the tail window",
    "tracking_iae": "dt sum_{t<T} ||x_t - x^r_t||",
    "cost": "sum_{t<T} ||x_t - x^r_t||^2_Q + ||u_t - u^r_t||^2_R",
    "settling_step": f"first t with ||x_s - x_e|| <= {SETTLE_FRACTION:g} ||x_0 - x_e|| for every s >= t (null: never)",
}


def tail_window(gov_horizon: int, mpc_horizon: int, T: int) -> dict[str, Any]:
    """The window of the tail metrics, the same for every mode: ``N_gov + 2 N_mpc <= t <= T``.

    The reference ``x^r`` reaches ``x_e`` at ``N_gov`` (the governor's terminal constraint); from
    ``N_gov + N_mpc`` on the MPC's whole horizon sits at ``x_e``, and one more MPC horizon lets the
    transient the terminal cost caused before ``N_gov`` decay (the CSTR variant with the equilibrium
    terminal still decays until about ``N_gov + 2 N_mpc = 320``: RMS 1.35e-3 on [280, 300] against
    4e-5 after). A run too short for the rule (fewer than ``MIN_TAIL_STEPS`` states in the window) is
    ``valid: false`` and its tail metrics are ``None``: no number rather than one that still holds
    the transient.
    """
    start = int(gov_horizon + 2 * mpc_horizon)
    n = max(0, T + 1 - start)
    return {"start_step": start, "end_step": int(T), "steps": int(n), "rule": TAIL_RULE,
            "valid": bool(n >= MIN_TAIL_STEPS)}


def settling_step(err: np.ndarray, fraction: float = SETTLE_FRACTION) -> int | None:
    """First ``t`` with ``err_s <= fraction err_0`` for every ``s >= t`` (``None``: never within the run)."""
    band = fraction * float(err[0])
    outside = np.nonzero(err > band)[0]
    if outside.size == 0:
        return 0
    t = int(outside[-1]) + 1
    return t if t < err.size else None


def load_nodes(nodes_dir: Path, exp: Experiment,
               time_scale: float = 1.0) -> tuple[dict[str, np.ndarray], dict[str, Any], dict[str, tuple]]:
    """The coordinator's and every agent's record, each merged over its pieces (:mod:`cmda.harness.pieces`);
    ``time_scale``: the realtime clock's (how long a step's window was open: ``deadline * dt / time_scale``)."""
    from cmda.harness.pieces import merge_agent
    from cmda.harness.shards import merge_coordinators

    c_arr, c_meta = merge_coordinators(nodes_dir, {a.id: (a.model.d, a.model.m) for a in exp.agents})
    agents = {}
    for a in exp.agents:
        got = merge_agent(nodes_dir, a.id, exp.dt, exp.runtime.deadline * exp.dt / time_scale, c_arr)
        if got is not None:
            agents[a.id] = got
    return c_arr, c_meta, agents


def reference_series(gov_x: np.ndarray, gov_u: np.ndarray, x_e: np.ndarray, u_e: np.ndarray, T: int,
                     first: int = 0, offset: int = 0):
    """``x^r`` and ``u^r`` at the steps ``first .. first + T`` (``T`` inputs), the reference solved at step
    ``offset`` (indexed by ``step - offset``; NaN before it), padded with the equilibrium."""
    N = gov_u.shape[0]
    nan_x, nan_u = np.full_like(np.asarray(x_e, float), np.nan), np.full_like(np.asarray(u_e, float), np.nan)
    ks = np.arange(T + 1) + first - offset
    xr = np.array([nan_x if k < 0 else gov_x[k] if k <= N else x_e for k in ks]).reshape(T + 1, -1)
    ur = np.array([nan_u if k < 0 else gov_u[k] if k < N else u_e for k in ks[:-1]]).reshape(T, -1)
    return xr, ur


def merge(exp: Experiment, c_arr: dict[str, np.ndarray], agents: dict[str, tuple]) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for a in exp.agents:
        if a.id not in agents:
            continue
        arr, _ = agents[a.id]
        T = arr["u"].shape[0]
        first = int(round(arr["t"][0] / exp.dt))
        xr, ur = reference_series(c_arr[f"{a.id}/gov_x"], c_arr[f"{a.id}/gov_u"], a.x_e, a.u_e, T, first,
                                  int(c_arr.get(f"{a.id}/gov_offset", 0)))
        m, q = a.W.shape
        out.update({
            f"{a.id}/t": arr["t"], f"{a.id}/x": arr["x"], f"{a.id}/x_ref": xr, f"{a.id}/u_ref": ur,
            f"{a.id}/u_mpc": arr["u_mpc"], f"{a.id}/u_adapt": arr["u_adapt"], f"{a.id}/u": arr["u"],
            f"{a.id}/K": arr["K"].reshape(-1, m, q), f"{a.id}/V_a": arr["V_a"], f"{a.id}/source": arr["source"],
            f"{a.id}/saturated": arr["saturated"],
        })
    return out


def _max_outside(box, vs: np.ndarray) -> float:
    """Largest distance outside ``box`` over the rows of ``vs``; inf if a row is not finite."""
    if vs.size == 0:
        return 0.0
    if not np.all(np.isfinite(vs)):
        return float("inf")
    return float(max(box.distance_outside(v) for v in vs))


def agent_metrics(exp: Experiment, aid: str, traj: dict[str, np.ndarray], counters: dict[str, Any]) -> dict[str, Any]:
    a = exp.agent(aid)
    Q, R = a.mpc.Q, a.mpc.R
    x, xr, u, ur = (traj[f"{aid}/{k}"] for k in ("x", "x_ref", "u", "u_ref"))
    T = u.shape[0]
    dt = exp.dt
    err_e = np.linalg.norm(x - a.x_e, axis=1)
    win = tail_window(a.governor.horizon, a.mpc.horizon, T)
    tail = err_e[win["start_step"]:] if win["valid"] else None
    # steps no record piece holds (cmda.harness.pieces: NaN rows) are left out of what follows
    missing = set(counters.get("missing_steps", ()))
    first = int(round(float(traj[f"{aid}/t"][0]) / dt)) if missing else 0
    keep_u = np.array([first + i not in missing for i in range(T)], dtype=bool)
    keep_x = np.r_[keep_u, True]
    ex = (x[:T] - xr[:T])[keep_u]
    eu = (u - ur)[keep_u]
    cost = float(np.einsum("ti,ij,tj->", ex, Q, ex) + np.einsum("ti,ij,tj->", eu, R, eu))
    V = traj[f"{aid}/V_a"][keep_x]
    K_T = traj[f"{aid}/K"][-1]
    x, u = x[keep_x], u[keep_u]
    finite = bool(np.all(np.isfinite(x)) and np.all(np.isfinite(u)))
    return {
        "final_error": float(err_e[-1]),
        "tail_rms": float(np.sqrt(np.mean(tail ** 2))) if tail is not None else None,
        "tail_max": float(np.max(tail)) if tail is not None else None,
        "tail_window": win,
        "settling_step": settling_step(err_e),
        "tracking_iae": float(np.sum(np.linalg.norm(ex, axis=1)) * dt),
        "cost": cost,
        "max_state_violation": _max_outside(a.X, x),
        "max_input_violation": _max_outside(a.U, u),
        "weight_error": float(np.linalg.norm(K_T + a.W)),
        "lyapunov_monotone": bool(np.all(np.diff(V) <= LYAPUNOV_TOL * max(1.0, float(V[0])))),
        "saturated_steps": int(np.sum(traj[f"{aid}/saturated"])),
        "deadline_misses": int(counters.get("deadline_misses", 0)),
        "deadline_misses_link": int(counters.get("deadline_misses_link", 0)),
        "commands_missed": int(counters.get("commands_missed", 0)),
        "plan_steps": int(counters.get("plan_steps", 0)),
        "fallback_steps": int(counters.get("fallback_steps", 0)),
        "round_trip_ms": counters.get("round_trip_ms", percentiles([])),
        "decode_errors": int(counters.get("decode_errors", 0)),
        "rejected": dict(counters.get("rejected", {})),  # dropped messages per reason (docs/security.md)
        "nonfinite_inputs": int(counters.get("nonfinite_inputs", 0)),
        "steps": T,
        "finite": finite,
        "coordinator_lost": bool(counters.get("coordinator_lost", False)),
        "coordinator_losses": int(counters.get("coordinator_losses", 0)),
        "lost_s": float(counters.get("lost_s", 0.0)),
        "stalls": int(counters.get("stalls", 0)),
        "restarts": int(counters.get("restarts", 0)),
        "missing_steps": list(counters.get("missing_steps", [])),
    }


def build_metrics(exp: Experiment, mode: str, transport: str, clock: str, traj: dict[str, np.ndarray],
                  c_meta: dict[str, Any], agents: dict[str, tuple],
                  extra: dict[str, Any] | None = None) -> dict[str, Any]:
    steps = max((agents[a][0]["u"].shape[0] for a in agents), default=0)
    met: dict[str, Any] = {
        "scenario": exp.name, "mode": mode, "transport": transport, "clock": clock, "steps": steps, "dt": exp.dt,
        "seed": exp.seed,
        "definitions": DEFINITIONS,
        "agents": {aid: agent_metrics(exp, aid, traj, agents[aid][1]) for aid in agents},
        "solve_ms": c_meta.get("solve_ms"), "step_ms": c_meta.get("step_ms"),
        "coordinator": {"decode_errors": c_meta.get("decode_errors", 0), "rejected": c_meta.get("rejected", {}),
                        "incarnation": c_meta.get("incarnation"), "sessions": c_meta.get("sessions"),
                        "failed": c_meta.get("failed"), "restarts": int(c_meta.get("restarts", 0)),
                        "timed_out": bool(c_meta.get("timed_out", False)),
                        "ticks": c_meta.get("ticks"),  # serving in ticks: overloaded, late, deferred (issue #22)
                        "agents": c_meta.get("agents", {}), "events": c_meta.get("events", []),
                        **({"shards": c_meta["shards"]} if c_meta.get("shards") else {})},  # cmda.harness.shards
        "missing_agents": sorted(a.id for a in exp.agents if a.id not in agents),
    }
    for aid in agents:
        ca = c_meta.get("agents", {}).get(aid, {})
        met["agents"][aid]["observations_missed"] = int(ca.get("observations_missed", 0))
        met["agents"][aid]["mpc_failures"] = int(ca.get("mpc_failures", 0))
        met["agents"][aid]["solves"] = int(ca.get("solves", 0))
        met["agents"][aid]["lost_by_coordinator"] = bool(ca.get("lost", False))
        met["agents"][aid]["losses_by_coordinator"] = int(ca.get("losses", 0))
        met["agents"][aid]["given_up"] = ca.get("given_up")
        met["agents"][aid]["design_failed"] = ca.get("failed")
        met["agents"][aid]["acknowledged"] = ca.get("acknowledged", {})
    links = {}
    for aid, (_, meta) in agents.items():
        up = meta.get("links", {}).get("up")
        down = c_meta.get("links", {}).get(aid, {}).get("down")
        if up is not None or down is not None:
            links[aid] = {"up": up, "down": down}
    if links:
        met["links"] = links
    if exp.couplings:  # issue #27: each coupling constraint on the true states and applied inputs
        met["couplings"] = coupling_metrics(exp, traj)
    if extra:
        met.update(extra)
    met["verdict"] = judge(exp, met)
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


def coupling_metrics(exp: Experiment, traj: dict[str, np.ndarray]) -> dict[str, Any]:
    """Per coupling constraint its least true slack over the run (>= 0: kept; cmda.harness.coupled_loop.true_slack)
    and the step of it; only when every coupled agent has a trajectory."""
    from cmda.harness.coupled_loop import true_slack

    ids = tuple(a.id for a in exp.agents if f"{a.id}/x" in traj)
    if not ids:
        return {}
    T = min(traj[f"{a}/u"].shape[0] for a in ids)
    X = np.stack([traj[f"{a}/x"][:T + 1] for a in ids], axis=1)
    U = np.stack([traj[f"{a}/u"][:T] for a in ids], axis=1)
    out: dict[str, Any] = {}
    present = [c for c in exp.couplings if set(c.agents) <= set(ids)]
    for name, s in true_slack(present, ids, X, U).items():
        out[name] = {"least_slack": float(s.min()), "step": int(s.argmin()), "kept": bool(s.min() >= 0.0)}
    return out
