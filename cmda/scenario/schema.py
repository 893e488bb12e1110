"""The scenario file's schema (pydantic v2): every key, its type and its range; unknown keys rejected.

Only :mod:`cmda.scenario.load` and :mod:`cmda.scenario.resolve` use these classes: the rest of
cmda reads the resolved :class:`cmda.scenario.experiment.Experiment`.
"""

from __future__ import annotations

import re
from typing import Annotated, Any, Literal, Union

from pydantic import BaseModel, ConfigDict, Field, field_validator

from cmda import models as M

Number = float
MatrixLike = Union[float, list[float], list[list[float]]]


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
    input_scale: float = Field(1.0, gt=0,
                               description="state units -> feature units, e.g. pi/180 for degrees -> radians")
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
    max_horizon: int | None = Field(None, ge=1,
                                    description="longest horizon tried when reporting the shortest feasible one")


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
    max_iter: int = Field(200, ge=1, description="iteration limit of ipopt and sqp")
    solver: Literal["auto", "ipopt", "sqp", "rti", "daqp", "osqp"] = Field(
        "auto", description="auto: daqp for a linear model, ipopt otherwise (docs/performance.md)")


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
        if v == "coordinator":  # the coordinator's node id: its keys (tel/event/coordinator, ...) would collide
            raise ValueError("expected an id other than 'coordinator' (reserved for the coordinator), "
                             "got 'coordinator'")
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
    coordinator_timeout: float = Field(
        10.0, gt=0, description="seconds an agent waits in lockstep before it declares its coordinator lost")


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
