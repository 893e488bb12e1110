"""Resolution: a validated :class:`ScenarioCfg` becomes one frozen, numeric :class:`Experiment`.

The only home of the converters (``as_matrix``, ``as_vector``, ``as_box``, ``check_psd``): a
matrix shortcut (a scalar ``s`` means ``s*I``, a flat list ``diag``), a shape or a definiteness
is checked here once, with the YAML path in the error, and never again downstream.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cmda import models as M
from cmda.models import Box
from cmda.scenario import generate
from cmda.scenario.couplings import resolve_couplings
from cmda.scenario.errors import ScenarioError, brief
from cmda.scenario.experiment import (
    MAX_WEIGHT_SPREAD,
    MIN_ADAPTATION_GAIN,
    AgentSpec,
    AutoTightening,
    Experiment,
    GivenTightening,
    GovernorSettings,
    MpcSettings,
    NoTightening,
    RestartPolicy,
    RuntimePolicy,
    Signal,
    Signals,
    Tightening,
    VerdictPolicy,
)
from cmda.scenario.schema import (
    MAX_GOVERNOR_HORIZON,
    BoxCfg,
    CstrModelCfg,
    LinearModelCfg,
    NamesCfg,
    PluginFeaturesCfg,
    PluginModelCfg,
    ScenarioCfg,
    SignalCfg,
    SinTFeaturesCfg,
    TighteningAutoCfg,
    TighteningGivenCfg,
    WingrockFeaturesCfg,
)


def _shape(a: np.ndarray) -> str:
    return "x".join(str(s) for s in a.shape) if a.ndim == 2 else (f"1x{a.shape[0]}" if a.ndim == 1 else "scalar")


def as_matrix(value: Any, rows: int, cols: int, path: str, source: str, *, square_shortcuts: bool = True) -> np.ndarray:
    """A scalar ``s`` means ``s*I``, a flat list of length n means ``diag`` (square only)."""
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ScenarioError(source, path, f"expected a {rows}x{cols} matrix of numbers, got {brief(value)}") from None
    if not np.all(np.isfinite(a)):
        raise ScenarioError(source, path, "expected finite numbers, got inf/nan")
    if square_shortcuts and rows == cols:
        if a.ndim == 0:
            return float(a) * np.eye(rows)
        if a.ndim == 1 and a.shape[0] == rows:
            return np.diag(a)
    if a.ndim == 1 and rows == 1:
        a = a.reshape(1, -1)
    if a.ndim == 0 and rows == 1 and cols == 1:
        a = a.reshape(1, 1)
    if a.shape != (rows, cols):
        raise ScenarioError(source, path, f"expected {rows}x{cols}, got {_shape(a)}")
    if not np.all(np.isfinite(a)):
        raise ScenarioError(source, path, "expected finite numbers, got inf/nan")
    return a


def as_vector(value: list[float], n: int, path: str, source: str) -> np.ndarray:
    a = np.asarray(value, dtype=float)
    if a.shape != (n,):
        raise ScenarioError(source, path, f"expected {n} values, got {a.size}")
    if not np.all(np.isfinite(a)):
        raise ScenarioError(source, path, "expected finite numbers, got inf/nan")
    return a


def as_box(cfg: BoxCfg, n: int, path: str, source: str) -> Box:
    lo = as_vector(cfg.lo, n, f"{path}.lo", source)
    hi = as_vector(cfg.hi, n, f"{path}.hi", source)
    if np.any(lo > hi):
        raise ScenarioError(source, path, f"expected lo <= hi, got lo={lo.tolist()} hi={hi.tolist()}")
    return Box(lo, hi)


def check_psd(a: np.ndarray, path: str, source: str, *, strict: bool) -> None:
    if not np.allclose(a, a.T, atol=1e-12):
        raise ScenarioError(source, path, "expected a symmetric matrix, got an asymmetric one")
    lam = float(np.min(np.linalg.eigvalsh(a)))
    if strict and lam <= 0:
        raise ScenarioError(source, path, f"expected positive definite, got smallest eigenvalue {lam:g}")
    if not strict and lam < -1e-12:
        raise ScenarioError(source, path, f"expected positive semi-definite, got smallest eigenvalue {lam:g}")


def _rect(value: Any, path: str, source: str) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ScenarioError(source, path,
                            "expected a rectangular matrix (rows of equal length), got ragged rows") from None
    if not np.all(np.isfinite(a)):
        raise ScenarioError(source, path, "expected finite numbers, got inf/nan")
    return a


def _build_model(cfg: Any, dt: float, path: str, source: str) -> M.Model:
    try:
        if isinstance(cfg, LinearModelCfg):
            A = _rect(cfg.A, f"{path}.A", source)
            if A.ndim != 2 or A.shape[0] != A.shape[1]:
                raise ScenarioError(source, f"{path}.A", f"expected a square matrix, got {_shape(A)}")
            d = A.shape[0]
            B = _rect(cfg.B, f"{path}.B", source)
            if B.ndim != 2 or B.shape[0] != d:
                raise ScenarioError(source, f"{path}.B", f"expected {d}xm, got {_shape(B)}")
            return M.linear_model(A, B, dt)
        if isinstance(cfg, CstrModelCfg):
            return M.cstr_model(dt, cfg.substeps, tuple(cfg.theta))
        if isinstance(cfg, PluginModelCfg):
            return M.plugin_model(cfg.function, cfg.state_dim, cfg.input_dim, dt, cfg.params, cfg.substeps)
    except M.ModelError as exc:
        raise ScenarioError(source, path, str(exc)) from None
    raise ScenarioError(source, path, f"expected a model, got {cfg!r}")  # pragma: no cover


def _build_features(cfg: Any, d: int, X: Box, path: str, source: str) -> M.Features:
    try:
        if isinstance(cfg, SinTFeaturesCfg):
            return M.sin_t_features(d)
        if isinstance(cfg, WingrockFeaturesCfg):
            if d != 2:
                raise ScenarioError(source, path, f"wingrock features: expected a 2-state model, got {d} states")
            c = cfg.threshold
            if c == "auto":
                c = M.wingrock_threshold(X.lo, X.hi, cfg.input_scale, cfg.threshold_fraction)
            return M.wingrock_features(float(c), cfg.input_scale, cfg.output_scale)
        if isinstance(cfg, PluginFeaturesCfg):
            return M.plugin_features(cfg.function, d, cfg.feature_dim, cfg.params, cfg.time_dependent)
    except M.ModelError as exc:
        raise ScenarioError(source, path, str(exc)) from None
    raise ScenarioError(source, path, f"expected features, got {cfg!r}")  # pragma: no cover


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


def _frozen_box(b: Box) -> Box:
    return Box(_frozen(b.lo), _frozen(b.hi))


def _psd(value: Any, n: int, path: str, source: str, *, strict: bool) -> np.ndarray:
    a = as_matrix(value, n, n, path, source)
    check_psd(a, path, source, strict=strict)
    return _frozen(a)


def _tightening(cfg: ScenarioCfg, model: M.Model, Q_mpc: np.ndarray, R_mpc: np.ndarray, source: str) -> Tightening:
    t = cfg.tightening
    if isinstance(t, TighteningAutoCfg):
        if not model.linear:
            raise ScenarioError(source, "tightening.mode", "expected 'given' or 'none' for a nonlinear model "
                                "('auto' needs a linear model), got 'auto'")
        d, m = model.d, model.m
        Qt = _frozen(as_matrix(t.Q, d, d, "tightening.Q", source)) if t.Q is not None else None
        Rt = _frozen(as_matrix(t.R, m, m, "tightening.R", source)) if t.R is not None else None
        return AutoTightening(float(t.alpha), Qt, Rt)
    if isinstance(t, TighteningGivenCfg):
        return GivenTightening(_frozen_box(as_box(t.x, model.d, "tightening.x", source)),
                               _frozen_box(as_box(t.u, model.m, "tightening.u", source)))
    return NoTightening()


_KINDS = (("states", "state", "x"), ("inputs", "input", "u"), ("features", "feature", "phi"))


def _signals(top: NamesCfg | None, own: NamesCfg | None, dims: tuple[int, int, int], p: str, source: str,
             own_model: bool) -> Signals:
    """An agent's names: its own list of a kind, else the scenario's, else the defaults; one per component
    (``own_model``: the agent has a model of its own, which an error about the scenario's list names)."""
    out = []
    for (kind, what, prefix), n in zip(_KINDS, dims):
        entries, path = getattr(own, kind, None), f"{p}.names.{kind}"
        if entries is None:
            entries, path = getattr(top, kind, None), f"names.{kind}"
        if entries is None:
            out.append(tuple(Signal(f"{prefix}{i + 1}", given=False) for i in range(n)))
            continue
        if len(entries) != n:
            whose = f" of {p}" if own_model and not path.startswith(p) else ""
            raise ScenarioError(source, path, f"expected {n} entries (the {what} dimension{whose}), "
                                f"got {len(entries)}")
        sigs = tuple(Signal(e.name, e.label, e.unit) if isinstance(e, SignalCfg) else Signal(e) for e in entries)
        seen = [s.name for s in sigs]
        dup = next((x for i, x in enumerate(seen) if x in seen[:i]), None)
        if dup is not None:
            raise ScenarioError(source, path, f"expected unique names, got {dup!r} twice")
        out.append(sigs)
    return Signals(*out)


def _spread(source: str, path: str, R: np.ndarray, weights: dict[str, np.ndarray]) -> None:
    """Refuse weights whose largest eigenvalue is more than MAX_WEIGHT_SPREAD times R's smallest."""
    r = float(np.min(np.linalg.eigvalsh(R)))
    for name, w in weights.items():
        top = float(np.max(np.linalg.eigvalsh(w)))
        if not top <= MAX_WEIGHT_SPREAD * r:
            raise ScenarioError(source, f"{path}.{name}", f"expected lambda_max({name}) <= {MAX_WEIGHT_SPREAD:g} x "
                                f"lambda_min(R) (weights over more than 12 decades leave the plan to rounding), got "
                                f"{top:.3g} vs lambda_min(R) = {r:.3g}")


MAX_MPC_STATE_ROWS = 4000   # mpc.horizon x state dimension (the condensed prediction matrix has its square / m)
MAX_MPC_INPUTS = 1000       # mpc.horizon x input dimension (the condensed QP's variables)
MAX_GOVERNOR_VARS = 100_000  # governor.horizon x (state + input dimension) (a sparse QP / NLP)


def _dims(model: Any) -> tuple[int, int]:
    """State and input dimension of a model configuration, before anything is built."""
    if isinstance(model, LinearModelCfg):
        return len(model.A), (len(model.B[0]) if model.B and isinstance(model.B[0], list) else 0)
    if isinstance(model, PluginModelCfg):
        return model.state_dim, model.input_dim
    return 2, 1  # cstr


def _check_sizes(cfg: ScenarioCfg, source: str) -> None:
    """Products of sizes that decide how much is built (checked before any model or solver exists)."""
    own = [a.model for a in cfg.agents] if isinstance(cfg.agents, list) else [None]  # a generator: the scenario's
    for i, model in enumerate(own):
        d, m = _dims(model or cfg.model)
        where = f"agents[{i}].model" if model is not None else "model"
        N, Ng = cfg.mpc.horizon, cfg.governor.horizon
        if N * d > MAX_MPC_STATE_ROWS or N * m > MAX_MPC_INPUTS:
            raise ScenarioError(source, "mpc.horizon", f"expected mpc.horizon x state dimension <= {MAX_MPC_STATE_ROWS}"
                                f" and x input dimension <= {MAX_MPC_INPUTS}, got {N} x {d} and {N} x {m} ({where})")
        if Ng * (d + m) > MAX_GOVERNOR_VARS:
            raise ScenarioError(source, "governor.horizon", f"expected governor.horizon x (state + input dimension) "
                                f"<= {MAX_GOVERNOR_VARS}, got {Ng} x {d + m} ({where})")


def resolve(cfg: ScenarioCfg, source: str, links: Any = None, only: Sequence[str] | None = None) -> Experiment:
    """Build every agent's arrays, models and settings once; raise :class:`ScenarioError` on the first problem.

    ``only``: resolve just these agents (ids of the scenario; a process hosting them needs no other); the
    others are neither drawn nor built. Agents that share the scenario's model, features and constraints
    share one :class:`~cmda.models.Model` and :class:`~cmda.models.Features` object (built once: M agents
    cost one model, and hosts batch agents of one model, agent/host.py).
    """
    _check_sizes(cfg, source)
    ids = generate.agent_ids(cfg)
    seen: set[str] = set()
    for i, aid in enumerate(ids):
        if aid in seen:
            raise ScenarioError(source, f"agents[{i}].id", f"expected a unique id, got a second {aid!r}")
        seen.add(aid)
    G = cfg.adaptation.Gamma
    agents: list[AgentSpec] = []
    Gamma = None
    shared: dict[Any, Any] = {}  # built once for every agent that uses the scenario's own configuration

    def once(key: Any, build: Any) -> Any:
        if key not in shared:
            shared[key] = build()
        return shared[key]

    for i, p, a in generate.entries(cfg, source, only):
        mpath = f"{p}.model" if a.model is not None else "model"
        model = (_build_model(a.model, cfg.dt, mpath, source) if a.model is not None else
                 once("model", lambda: _build_model(cfg.model, cfg.dt, mpath, source)))
        cons = a.constraints or cfg.constraints
        cpath = f"{p}.constraints" if a.constraints is not None else "constraints"
        X = as_box(cons.x, model.d, f"{cpath}.x", source)
        U = as_box(cons.u, model.m, f"{cpath}.u", source)
        fpath = f"{p}.features" if a.features is not None else "features"
        fcfg = a.features or cfg.features
        if a.features is None and a.constraints is None and a.model is None:
            feats = once("features", lambda: _build_features(fcfg, model.d, X, fpath, source))
        else:
            feats = _build_features(fcfg, model.d, X, fpath, source)
        eq = a.equilibrium or cfg.equilibrium
        epath = f"{p}.equilibrium" if a.equilibrium is not None else "equilibrium"
        x_e = as_vector(eq.x, model.d, f"{epath}.x", source)
        u_e = as_vector(eq.u, model.m, f"{epath}.u", source)
        x0 = as_vector(a.x0, model.d, f"{p}.x0", source)
        if not X.contains(x0):
            raise ScenarioError(source, f"{p}.x0", f"expected a state inside constraints.x, got {x0.tolist()}")
        if not X.contains(x_e) or not U.contains(u_e):
            raise ScenarioError(source, epath, "expected an equilibrium inside the constraint sets, got one outside")
        # units: the plant's disturbance is disturbance_scale * W phi, W as stated (e.g. the paper's); phi and
        # epsilon are untouched, so the adaptive law is the paper's and K learns -disturbance_scale * W
        scale = float(fcfg.disturbance_scale)
        W = scale * as_matrix(a.W, model.m, feats.q, f"{p}.W", source, square_shortcuts=False)
        g = as_matrix(G, model.m, model.m, "adaptation.Gamma", source)
        check_psd(g, "adaptation.Gamma", source, strict=True)
        lam = float(np.max(np.linalg.eigvalsh(g)))
        if not float(np.min(np.linalg.eigvalsh(g))) >= MIN_ADAPTATION_GAIN:
            raise ScenarioError(source, "adaptation.Gamma", f"expected lambda_min >= {MIN_ADAPTATION_GAIN:g} (a "
                                "smaller gain moves K by under 1e-4 of the error in 1e8 steps: use --no-adapt), got "
                                f"{float(np.min(np.linalg.eigvalsh(g))):.3g}")
        if not lam < 2:
            raise ScenarioError(source, "adaptation.Gamma",
                                f"expected symmetric positive definite with lambda_max < 2, got lambda_max = {lam:g}")
        if Gamma is not None and Gamma.shape != g.shape:
            raise ScenarioError(source, "adaptation.Gamma",
                                f"expected one input dimension for all agents, got {g.shape}")
        Gamma = g
        d, m = model.d, model.m
        Q_mpc = _psd(cfg.mpc.Q, d, "mpc.Q", source, strict=False)
        R_mpc = _psd(cfg.mpc.R, m, "mpc.R", source, strict=True)
        Q_gov = _psd(cfg.governor.Q, d, "governor.Q", source, strict=False)
        R_gov = _psd(cfg.governor.R, m, "governor.R", source, strict=True)
        _spread(source, "governor", R_gov, {"Q": Q_gov, "R": R_gov})
        _spread(source, "mpc", R_mpc, {"Q": Q_mpc, "R": R_mpc})
        if cfg.mpc.Qf != "lqr":
            Qf = _psd(cfg.mpc.Qf, d, "mpc.Qf", source, strict=True)
            _spread(source, "mpc", R_mpc, {"Qf": Qf, "beta Qf": float(cfg.mpc.beta) * Qf})
        elif not model.linear:
            raise ScenarioError(source, "mpc.Qf",
                                "expected a matrix for a nonlinear model ('lqr' needs A, B), got 'lqr'")
        else:
            Qf = None
        tightening = _tightening(cfg, model, Q_mpc, R_mpc, source)
        solver = cfg.mpc.solver
        if solver == "auto":
            solver = "daqp" if model.linear else "sqp"
        elif solver in ("daqp", "osqp") and not model.linear:
            raise ScenarioError(source, "mpc.solver", f"expected ipopt, sqp or rti for a nonlinear model "
                                f"({solver!r} solves the linear model's QP), got {solver!r}")
        mpc = MpcSettings(cfg.mpc.horizon, Q_mpc, R_mpc, Qf, float(cfg.mpc.beta), cfg.mpc.max_iter, solver,
                          cfg.mpc.terminal, cfg.mpc.retry_max_iter, cfg.mpc.time_budget_ms)
        max_h = cfg.governor.max_horizon or min(10 * cfg.governor.horizon, MAX_GOVERNOR_HORIZON)
        gov = GovernorSettings(cfg.governor.horizon, Q_gov, R_gov, max(max_h, cfg.governor.horizon))
        agent_links = links.resolve(a.id) if links is not None else None
        signals = _signals(cfg.names, a.names, (d, m, feats.q), p, source, a.model is not None)
        agents.append(AgentSpec(a.id, i, _frozen(x0), _frozen(W), scale * float(a.w_bound), model, feats,
                                _frozen_box(X), _frozen_box(U), _frozen(x_e), _frozen(u_e), mpc, gov, tightening,
                                agent_links, signals))
    name = cfg.name or Path(source).stem
    assert Gamma is not None  # at least one agent (schema min_length=1)
    rt = cfg.runtime
    runtime = RuntimePolicy(rt.deadline, rt.fallback, rt.plan_buffer, rt.observation_policy, rt.coordinator_timeout,
                            rt.lease, rt.run_timeout, rt.join_timeout, rt.rejoin_timeout,
                            RestartPolicy(rt.restart.max_restarts, rt.restart.backoff, rt.restart.backoff_max),
                            rt.plan_feedback,
                            None if rt.agents_per_process == "auto" else int(rt.agents_per_process),
                            rt.host_messages, int(rt.shards))
    couplings = resolve_couplings(cfg.couplings, ids, {a.id: (a.model.d, a.model.m, bool(a.model.linear))
                                                       for a in agents}, source)
    v = cfg.verdict
    verdict = VerdictPolicy(v.state_tolerance, v.divergence_margin, v.mpc_failure_rate, v.deadline_miss_rate,
                            v.degrade_on_lost)
    return Experiment(name, source, cfg.description, float(cfg.dt), int(cfg.steps), int(cfg.seed), _frozen(Gamma),
                      float(cfg.adaptation.epsilon), runtime, tuple(agents), verdict, couplings)
