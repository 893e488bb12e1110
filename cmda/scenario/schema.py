"""Scenario files: schema (pydantic, unknown keys rejected), loading and resolution.

``load_scenario(path)`` validates the YAML, checks every matrix shape against the model
dimensions and the paper's hard requirements (``Gamma`` symmetric positive definite with
``lambda_max < 2``, ``epsilon > 0``, ``R`` positive definite, ...), and returns a
:class:`Scenario` whose agents are resolved into numpy arrays and built models.

Every problem raises :class:`ScenarioError` whose message names the file and the YAML path,
e.g. ``wingrock.yaml: agents[1].W: expected 1x5, got 1x4``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal, Union

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from cmda import models as M
from cmda.models import Box

try:  # the link section is owned by netem/
    from netem.config import LinksConfig
except ImportError:  # pragma: no cover - netem is part of the same distribution
    LinksConfig = None  # type: ignore[assignment,misc]

Number = float
MatrixLike = Union[float, list[float], list[list[float]]]


class ScenarioError(ValueError):
    """A scenario that cannot be used, with the place it comes from."""

    def __init__(self, source: str, path: str, message: str):
        self.source, self.path, self.message = source, path, message
        where = f"{source}: {path}: " if path else f"{source}: "
        super().__init__(where + message)


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


# --------------------------------------------------------------------------- schema


class LinearModelCfg(_Strict):
    kind: Literal["linear"]
    A: list[list[float]]
    B: list[list[float]]


class CstrModelCfg(_Strict):
    kind: Literal["cstr"]
    substeps: int = Field(4, ge=1, le=1000)
    theta: list[float] = Field(default_factory=lambda: list(M.CSTR_THETA), min_length=6, max_length=6)


class PluginModelCfg(_Strict):
    kind: Literal["plugin"]
    function: str
    state_dim: int = Field(ge=1)
    input_dim: int = Field(ge=1)
    substeps: int | None = Field(None, ge=1, description="if set, `function` is an ODE integrated by RK4")
    linear: bool = False
    params: dict[str, Any] = Field(default_factory=dict)


ModelCfg = Annotated[Union[LinearModelCfg, CstrModelCfg, PluginModelCfg], Field(discriminator="kind")]


class SinTFeaturesCfg(_Strict):
    kind: Literal["sin_t"]


class WingrockFeaturesCfg(_Strict):
    kind: Literal["wingrock"]
    threshold: float | Literal["auto"] = "auto"
    threshold_fraction: float = Field(0.1, gt=0)
    input_scale: float = Field(1.0, gt=0, description="state units -> feature units, e.g. pi/180 for degrees -> radians")
    output_scale: float = Field(1.0, gt=0)


class PluginFeaturesCfg(_Strict):
    kind: Literal["plugin"]
    function: str
    feature_dim: int = Field(ge=1)
    time_dependent: bool = True
    params: dict[str, Any] = Field(default_factory=dict)


FeaturesCfg = Annotated[Union[SinTFeaturesCfg, WingrockFeaturesCfg, PluginFeaturesCfg], Field(discriminator="kind")]


class BoxCfg(_Strict):
    lo: list[float]
    hi: list[float]


class ConstraintsCfg(_Strict):
    x: BoxCfg
    u: BoxCfg


class EquilibriumCfg(_Strict):
    x: list[float]
    u: list[float]


class GovernorCfg(_Strict):
    horizon: int = Field(ge=1)
    Q: MatrixLike = 1.0
    R: MatrixLike = 1.0
    max_horizon: int | None = Field(None, ge=1, description="longest horizon tried when reporting the shortest feasible one")


class TighteningGivenCfg(_Strict):
    mode: Literal["given"]
    x: BoxCfg
    u: BoxCfg


class TighteningAutoCfg(_Strict):
    mode: Literal["auto"]
    alpha: float = Field(1e-3, gt=0, lt=1)
    Q: MatrixLike | None = None
    R: MatrixLike | None = None


class TighteningNoneCfg(_Strict):
    mode: Literal["none"]


TighteningCfg = Annotated[Union[TighteningGivenCfg, TighteningAutoCfg, TighteningNoneCfg], Field(discriminator="mode")]


class MpcCfg(_Strict):
    horizon: int = Field(ge=1)
    Q: MatrixLike = 1.0
    R: MatrixLike = 1.0
    Qf: MatrixLike | Literal["lqr"] = "lqr"
    beta: float = Field(1.0, ge=1.0)
    max_iter: int = Field(200, ge=1)


class AdaptationCfg(_Strict):
    Gamma: MatrixLike
    epsilon: float

    @field_validator("epsilon")
    @classmethod
    def _eps(cls, v: float) -> float:
        if not v > 0:
            raise ValueError(f"expected > 0, got {v}")
        return v


class AgentCfg(_Strict):
    id: str
    x0: list[float]
    W: MatrixLike
    w_bound: float = Field(description="bound on ||W||_F known to the coordinator (it never reads W)")
    model: ModelCfg | None = None
    features: FeaturesCfg | None = None
    constraints: ConstraintsCfg | None = None
    equilibrium: EquilibriumCfg | None = None

    @field_validator("id")
    @classmethod
    def _id(cls, v: str) -> str:
        if not re.fullmatch(r"[A-Za-z0-9_\-]{1,64}", v):
            raise ValueError(f"expected 1-64 characters of [A-Za-z0-9_-], got {v!r}")
        return v

    @field_validator("w_bound")
    @classmethod
    def _wb(cls, v: float) -> float:
        if not v >= 0:
            raise ValueError(f"expected >= 0, got {v}")
        return v


class RuntimeCfg(_Strict):
    deadline: float = Field(0.5, gt=0, le=1.0, description="command deadline, fraction of dt after the tick")
    fallback: Literal["zero", "hold", "adaptive-only"] = "hold"
    plan_buffer: bool = True
    observation_policy: Literal["predict", "hold"] = "predict"
    coordinator_timeout: float = Field(10.0, gt=0, description="seconds an agent waits in lockstep before it declares its coordinator lost")


class ScenarioCfg(_Strict):
    name: str | None = None
    description: str = ""
    dt: float = Field(gt=0)
    steps: int = Field(ge=1)
    seed: int = 0
    model: ModelCfg
    features: FeaturesCfg
    constraints: ConstraintsCfg
    equilibrium: EquilibriumCfg
    governor: GovernorCfg
    tightening: TighteningCfg
    mpc: MpcCfg
    adaptation: AdaptationCfg
    agents: list[AgentCfg] = Field(min_length=1)
    runtime: RuntimeCfg = Field(default_factory=RuntimeCfg)
    links: Any = None  # validated by netem.config.LinksConfig below


# --------------------------------------------------------------------------- resolution


@dataclass(frozen=True)
class AgentSpec:
    """One agent, resolved. ``W`` is the truth and is read by the agent's plant only."""

    id: str
    index: int
    x0: np.ndarray
    W: np.ndarray
    w_bound: float
    model: M.Model
    features: M.Features
    X: Box
    U: Box
    x_e: np.ndarray
    u_e: np.ndarray
    tightening: Any  # the agent's TighteningCfg (may be overridden later)


@dataclass(frozen=True)
class Scenario:
    cfg: ScenarioCfg
    source: str
    name: str
    agents: tuple[AgentSpec, ...]
    Gamma: np.ndarray
    links: Any  # netem LinksConfig or None

    @property
    def dt(self) -> float:
        return self.cfg.dt

    def agent(self, agent_id: str) -> AgentSpec:
        for a in self.agents:
            if a.id == agent_id:
                return a
        raise KeyError(f"agent: expected one of {[a.id for a in self.agents]}, got {agent_id!r}")

    def matrix(self, value: Any, n: int, path: str) -> np.ndarray:
        return as_matrix(value, n, n, path, self.source)


def _shape(a: np.ndarray) -> str:
    return "x".join(str(s) for s in a.shape) if a.ndim == 2 else (f"1x{a.shape[0]}" if a.ndim == 1 else "scalar")


def as_matrix(value: Any, rows: int, cols: int, path: str, source: str, *, square_shortcuts: bool = True) -> np.ndarray:
    """A scalar ``s`` means ``s*I``, a flat list of length n means ``diag`` (square only)."""
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ScenarioError(source, path, f"expected a {rows}x{cols} matrix of numbers, got {value!r}") from None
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
        raise ScenarioError(source, path, "expected a rectangular matrix (rows of equal length), got ragged rows") from None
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


def _loc(loc: tuple[Any, ...], data: Any = None) -> str:
    """A YAML path from a pydantic ``loc``: keep the parts that index into the input data.

    Pydantic inserts union-member names (``float``, ``list[float]``) and discriminator tags
    (``linear``) that are not keys of the file; walking the input alongside drops exactly those.
    """
    out = ""
    node = data
    for part in loc:
        if isinstance(part, int) and isinstance(node, list) and 0 <= part < len(node):
            out += f"[{part}]"
            node = node[part]
        elif isinstance(part, str) and isinstance(node, dict) and part in node:
            out += ("." if out else "") + part
            node = node[part]
        elif isinstance(part, str) and isinstance(node, dict) and part in [v for v in node.values() if isinstance(v, str)]:
            continue  # a discriminated-union tag (the value of kind/mode/model), not a key
        elif data is None and isinstance(part, str):
            out += ("." if out else "") + part
        elif isinstance(part, str) and isinstance(node, dict) and not any(c in part for c in "[]()',"):
            # a key that is missing or unknown: still name it, it is where the problem is
            if part not in ("float", "int", "str", "bool", "none", "function-after", "function-before"):
                out += ("." if out else "") + part
                node = None
    return out


def _pydantic_error(source: str, err: ValidationError, data: Any = None) -> ScenarioError:
    e = err.errors()[0]
    path = _loc(tuple(e.get("loc", ())), data)
    typ = e.get("type", "")
    got = e.get("input")
    if typ == "extra_forbidden":
        return ScenarioError(source, path, "unknown key (expected one of the documented keys, see docs/scenarios.md)")
    if typ == "missing":
        return ScenarioError(source, path, "expected this key, got nothing")
    msg = e.get("msg", "invalid").removeprefix("Value error, ")
    if "expected" not in msg:
        msg = f"expected {msg[0].lower() + msg[1:]}, got {got!r}" if msg else f"invalid, got {got!r}"
    return ScenarioError(source, path, msg)


def parse_scenario(data: Any, source: str = "<scenario>") -> Scenario:
    if not isinstance(data, dict):
        raise ScenarioError(source, "", f"expected a mapping at the top level, got {type(data).__name__}")
    try:
        cfg = ScenarioCfg.model_validate(data)
    except ValidationError as err:
        raise _pydantic_error(source, err, data) from None
    links = None
    if cfg.links is not None:
        if LinksConfig is None:  # pragma: no cover
            raise ScenarioError(source, "links", "expected the netem package to be installed, got none")
        try:
            links = LinksConfig.model_validate(cfg.links)
        except ValidationError as err:
            e = _pydantic_error(source, err, cfg.links)
            raise ScenarioError(source, "links." + e.path if e.path else "links", e.message) from None
        except ValueError as err:
            raise ScenarioError(source, "links", str(err)) from None

    G = cfg.adaptation.Gamma
    agents: list[AgentSpec] = []
    seen: set[str] = set()
    Gamma = None
    for i, a in enumerate(cfg.agents):
        p = f"agents[{i}]"
        if a.id in seen:
            raise ScenarioError(source, f"{p}.id", f"expected a unique id, got a second {a.id!r}")
        seen.add(a.id)
        mpath = f"{p}.model" if a.model is not None else "model"
        model = _build_model(a.model or cfg.model, cfg.dt, mpath, source)
        cons = a.constraints or cfg.constraints
        cpath = f"{p}.constraints" if a.constraints is not None else "constraints"
        X = as_box(cons.x, model.d, f"{cpath}.x", source)
        U = as_box(cons.u, model.m, f"{cpath}.u", source)
        fpath = f"{p}.features" if a.features is not None else "features"
        feats = _build_features(a.features or cfg.features, model.d, X, fpath, source)
        eq = a.equilibrium or cfg.equilibrium
        epath = f"{p}.equilibrium" if a.equilibrium is not None else "equilibrium"
        x_e = as_vector(eq.x, model.d, f"{epath}.x", source)
        u_e = as_vector(eq.u, model.m, f"{epath}.u", source)
        x0 = as_vector(a.x0, model.d, f"{p}.x0", source)
        if not X.contains(x0):
            raise ScenarioError(source, f"{p}.x0", f"expected a state inside constraints.x, got {x0.tolist()}")
        if not X.contains(x_e) or not U.contains(u_e):
            raise ScenarioError(source, epath, "expected an equilibrium inside the constraint sets, got one outside")
        W = as_matrix(a.W, model.m, feats.q, f"{p}.W", source, square_shortcuts=False)
        g = as_matrix(G, model.m, model.m, "adaptation.Gamma", source)
        check_psd(g, "adaptation.Gamma", source, strict=True)
        lam = float(np.max(np.linalg.eigvalsh(g)))
        if not lam < 2:
            raise ScenarioError(source, "adaptation.Gamma",
                                f"expected symmetric positive definite with lambda_max < 2, got lambda_max = {lam:g}")
        if Gamma is not None and Gamma.shape != g.shape:
            raise ScenarioError(source, "adaptation.Gamma", f"expected one input dimension for all agents, got {g.shape}")
        Gamma = g
        for key, val, strict in (("Q", cfg.mpc.Q, False), ("R", cfg.mpc.R, True)):
            n = model.d if key == "Q" else model.m
            check_psd(as_matrix(val, n, n, f"mpc.{key}", source), f"mpc.{key}", source, strict=strict)
        for key, val, strict in (("Q", cfg.governor.Q, False), ("R", cfg.governor.R, True)):
            n = model.d if key == "Q" else model.m
            check_psd(as_matrix(val, n, n, f"governor.{key}", source), f"governor.{key}", source, strict=strict)
        if cfg.mpc.Qf != "lqr":
            check_psd(as_matrix(cfg.mpc.Qf, model.d, model.d, "mpc.Qf", source), "mpc.Qf", source, strict=True)
        elif not model.linear:
            raise ScenarioError(source, "mpc.Qf", "expected a matrix for a nonlinear model ('lqr' needs A, B), got 'lqr'")
        tcfg = cfg.tightening
        if isinstance(tcfg, TighteningAutoCfg) and not model.linear:
            raise ScenarioError(source, "tightening.mode",
                                "expected 'given' or 'none' for a nonlinear model ('auto' needs a linear model), got 'auto'")
        if isinstance(tcfg, TighteningGivenCfg):
            as_box(tcfg.x, model.d, "tightening.x", source)
            as_box(tcfg.u, model.m, "tightening.u", source)
        agents.append(AgentSpec(a.id, i, x0, W, float(a.w_bound), model, feats, X, U, x_e, u_e, tcfg))
    name = cfg.name or Path(source).stem
    assert Gamma is not None  # at least one agent (schema min_length=1)
    return Scenario(cfg, source, name, tuple(agents), Gamma, links)


def load_scenario(path: str | Path) -> Scenario:
    p = Path(path)
    source = p.name
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise ScenarioError(source, "", f"expected a scenario file, got no file at {str(p)!r}") from None
    except (IsADirectoryError, PermissionError, UnicodeDecodeError) as exc:
        raise ScenarioError(source, "", f"expected a readable YAML file, got {type(exc).__name__}") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else "?"
        raise ScenarioError(source, "", f"expected valid YAML, got a syntax error at {where}") from None
    return parse_scenario(data, source)
