"""The scenario file's schema (pydantic v2): every key, its type and its range; unknown keys rejected.

Only :mod:`cmda.scenario.load` and :mod:`cmda.scenario.resolve` use these classes: the rest of
cmda reads the resolved :class:`cmda.scenario.experiment.Experiment`.

Strict and bounded (docs/reliability.md, "scenario files"): numbers must be numbers (a YAML
boolean is not 1, a string is not a number), finite, and every size that decides how much is
built -- horizons, state/input/feature dimensions, matrix rows, agents -- has an upper bound
(the ``MAX_*`` constants), checked before anything is built.

Size: every key of the file format in one module (docs/schema.md is generated from it); split, one schema
would be scattered over several files.
"""

from __future__ import annotations

import re
from typing import Annotated, Any, Literal, Union

from pydantic import BaseModel, ConfigDict, Discriminator, Field, Tag, field_validator, model_validator

from cmda import models as M

MAX_STATE_DIM = 64
MAX_INPUT_DIM = 16
MAX_FEATURES = 256
MAX_MPC_HORIZON = 500
MAX_GOVERNOR_HORIZON = 5000
MAX_AGENTS = 1000            # agents listed one by one
MAX_GENERATED_AGENTS = 10_000  # agents of a generator (``agents: {count: M, ...}``, cmda.scenario.generate)
MAX_STEPS = 100_000_000
MAX_TEXT = 10_000
MAX_COUPLINGS = 64
# Physical ranges (docs/reliability.md, "Scenario files"). A sampling period is a period some node keeps
# on a clock: below a microsecond none can (Linux's default timer slack alone is 50 us), and an ODE model's
# RK4 step dt/substeps would lose f(x, u) dt in the rounding of x (dt 1e-300: x+ = x, B = 0).
MIN_DT = 1e-6
_ROW = max(MAX_STATE_DIM, MAX_FEATURES)

Number = float
Vector = Annotated[list[float], Field(max_length=_ROW)]
MatrixLike = Union[float, Vector, Annotated[list[Vector], Field(max_length=_ROW)]]


class _Strict(BaseModel):
    # strict: no bool-for-number, no string-for-number; allow_inf_nan=False: every float is finite
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False)


# --------------------------------------------------------------------------- schema


class LinearModelCfg(_Strict):
    kind: Literal["linear"]
    A: Annotated[list[Annotated[list[float], Field(max_length=MAX_STATE_DIM)]], Field(max_length=MAX_STATE_DIM)]
    B: Annotated[list[Annotated[list[float], Field(max_length=MAX_INPUT_DIM)]], Field(max_length=MAX_STATE_DIM)]


class CstrModelCfg(_Strict):
    kind: Literal["cstr"]
    substeps: int = Field(4, ge=1, le=1000)
    theta: list[float] = Field(default_factory=lambda: list(M.CSTR_THETA), min_length=6, max_length=6)


class PluginModelCfg(_Strict):
    kind: Literal["plugin"]
    function: str = Field(max_length=200)
    state_dim: int = Field(ge=1, le=MAX_STATE_DIM)
    input_dim: int = Field(ge=1, le=MAX_INPUT_DIM)
    substeps: int | None = Field(None, ge=1, le=1000, description="if set, `function` is an ODE integrated by RK4")
    linear: bool = False
    params: dict[str, Any] = Field(default_factory=dict)


ModelCfg = Annotated[Union[LinearModelCfg, CstrModelCfg, PluginModelCfg], Field(discriminator="kind")]


class _FeaturesBase(_Strict):
    disturbance_scale: float = Field(
        1.0, gt=0, description="known unit factor of the matched disturbance: the plant sees disturbance_scale * W phi "
                               "and the coordinator's bound is disturbance_scale * w_bound, while phi and epsilon keep "
                               "the units in which W is stated (e.g. the paper's W on radian features, input in deg)")


class SinTFeaturesCfg(_FeaturesBase):
    kind: Literal["sin_t"]


class WingrockFeaturesCfg(_FeaturesBase):
    kind: Literal["wingrock"]
    threshold: float | Literal["auto"] = "auto"
    threshold_fraction: float = Field(0.1, gt=0)
    input_scale: float = Field(1.0, gt=0,
                               description="state units -> feature units, e.g. pi/180 for degrees -> radians")
    output_scale: float = Field(1.0, gt=0, description="multiplies phi: a feature scale, which also rescales epsilon's "
                                                       "meaning (eps + ||phi||^2); for a unit conversion of the "
                                                       "disturbance use disturbance_scale")


class PluginFeaturesCfg(_FeaturesBase):
    kind: Literal["plugin"]
    function: str = Field(max_length=200)
    feature_dim: int = Field(ge=1, le=MAX_FEATURES)
    time_dependent: bool = True
    params: dict[str, Any] = Field(default_factory=dict)


FeaturesCfg = Annotated[Union[SinTFeaturesCfg, WingrockFeaturesCfg, PluginFeaturesCfg], Field(discriminator="kind")]


class BoxCfg(_Strict):
    lo: Vector
    hi: Vector


class ConstraintsCfg(_Strict):
    x: BoxCfg
    u: BoxCfg


class EquilibriumCfg(_Strict):
    x: Vector
    u: Vector


class GovernorCfg(_Strict):
    horizon: int = Field(ge=1, le=MAX_GOVERNOR_HORIZON)
    Q: MatrixLike = 1.0
    R: MatrixLike = 1.0
    max_horizon: int | None = Field(None, ge=1, le=MAX_GOVERNOR_HORIZON,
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
    horizon: int = Field(ge=1, le=MAX_MPC_HORIZON)
    Q: MatrixLike = 1.0
    R: MatrixLike = 1.0
    Qf: MatrixLike | Literal["lqr"] = "lqr"
    beta: float = Field(1.0, ge=1.0)
    terminal: M.Terminal = Field(
        M.DEFAULT_TERMINAL,
        description="terminal cost about x_e (the paper's beta ||x_N - x_e||^2_Qf) or about x^r_{t+N}")
    max_iter: int = Field(200, ge=1, le=100_000, description="iteration limit of the warm-started first attempt of "
                          "ipopt, sqp and rti")
    retry_max_iter: int = Field(200, ge=1, le=100_000, description="iteration limit of the cold-start retries of a "
                                "failed ipopt, sqp or rti solve (coordinator.mpc.retry)")
    time_budget_ms: float | None = Field(None, gt=0, description="per-solve time budget of sqp and rti: past it the "
                                         "current (feasible) iterate is returned; null: none (docs/performance.md)")
    solver: Literal["auto", "ipopt", "sqp", "rti", "daqp", "osqp"] = Field(
        "auto", description="auto: daqp for a linear model, sqp otherwise (docs/performance.md)")


class AdaptationCfg(_Strict):
    Gamma: MatrixLike
    epsilon: float

    @field_validator("epsilon")
    @classmethod
    def _eps(cls, v: float) -> float:
        if not v > 0:
            raise ValueError(f"expected > 0, got {v}")
        return v


_PRINTABLE = r"^[^\x00-\x1f\x7f]*$"


class SignalCfg(_Strict):
    """One state, input or feature of a model: a short name, what it is, its unit (all text, shown on axes)."""

    name: str = Field(min_length=1, max_length=64, pattern=_PRINTABLE, description="short name, e.g. phi")
    label: str = Field("", max_length=200, pattern=_PRINTABLE, description="what it is, e.g. roll angle")
    unit: str = Field("", max_length=64, pattern=_PRINTABLE,
                      description="e.g. deg, deg/s, dimensionless (say so rather than leave it empty)")


SignalEntry = Union[Annotated[str, Field(min_length=1, max_length=64, pattern=_PRINTABLE)], SignalCfg]


class NamesCfg(_Strict):
    """Names and units of the model's states, inputs and features, in order (each list optional:
    without it they are x1.., u1.., phi1.., unitless, as before). A bare string is the name."""

    states: Annotated[list[SignalEntry], Field(max_length=MAX_STATE_DIM)] | None = None
    inputs: Annotated[list[SignalEntry], Field(max_length=MAX_INPUT_DIM)] | None = None
    features: Annotated[list[SignalEntry], Field(max_length=MAX_FEATURES)] | None = None


class AgentCfg(_Strict):
    id: str = Field(max_length=200)
    x0: Vector
    W: MatrixLike
    w_bound: float = Field(description="bound on ||W||_F known to the coordinator (it never reads W)")
    model: ModelCfg | None = None
    features: FeaturesCfg | None = None
    constraints: ConstraintsCfg | None = None
    equilibrium: EquilibriumCfg | None = None
    names: NamesCfg | None = Field(None, description="this agent's names and units (an agent with its own model)")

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


class GeneratedX0Cfg(_Strict):
    """Initial states drawn uniformly in the box ``centre(X) +- within * halfwidth(X)`` (inside ``X``)."""

    within: float = Field(0.5, gt=0, le=1.0, description="fraction of X's half-widths about its centre")


class GeneratedWCfg(_Strict):
    """Weights ``W_i = s_i * Wbar * (1 + spread * n_i)``: ``s_i`` uniform in ``scale``, ``n_i`` standard
    normal entries clipped to +-3 (as stated: the scenario's ``disturbance_scale`` applies after)."""

    base: MatrixLike = Field(description="Wbar (m x q)")
    scale: Annotated[list[float], Field(min_length=2, max_length=2)] = Field(
        default_factory=lambda: [1.0, 1.0], description="[lo, hi] of the uniform factor s_i")
    spread: float = Field(0.0, ge=0, le=10.0, description="relative standard deviation of each entry")
    w_bound_margin: float = Field(1.01, ge=1.0, le=100.0,
                                  description="w_bound_i = margin * ||W_i||_F (what the coordinator is told)")

    @field_validator("scale")
    @classmethod
    def _scale(cls, v: list[float]) -> list[float]:
        if not 0 <= v[0] <= v[1]:
            raise ValueError(f"expected 0 <= lo <= hi, got {v}")
        return v


class AgentsGenerateCfg(_Strict):
    """``M`` agents drawn once, seeded, when the scenario is resolved (cmda.scenario.generate): ids
    ``<id_prefix>1 .. <id_prefix>M``, each agent's draws from its own stream ``(seed, index)``, so a
    process that resolves only some of them gets the same numbers for those."""

    count: int = Field(ge=1, le=MAX_GENERATED_AGENTS, description="M, the number of agents")
    id_prefix: str = Field("a", pattern=r"^[A-Za-z_][A-Za-z0-9_]{0,40}$")
    seed: int = Field(0, ge=0, le=2**63 - 1, description="the draws' seed (not the run's --seed: links)")
    x0: GeneratedX0Cfg = GeneratedX0Cfg()
    W: GeneratedWCfg


AGENT_LIST, AGENT_GENERATOR = "agent-list", "agent-generator"  # tags of the two forms (not keys of the file)


def _agents_kind(v: Any) -> str:
    return AGENT_GENERATOR if isinstance(v, (dict, AgentsGenerateCfg)) else AGENT_LIST


class RestartCfg(_Strict):
    """How ``cmda run`` restarts a node that crashed (docs/reliability.md)."""

    max_restarts: int = Field(3, ge=0, le=1000, description="restarts per node before the run fails (0: none)")
    backoff: float = Field(0.5, ge=0, le=600.0, description="seconds before the first restart of a node")
    backoff_max: float = Field(8.0, ge=0, le=3600.0, description="the wait doubles per restart up to this")


class RuntimeCfg(_Strict):
    deadline: float = Field(0.5, gt=0, le=1.0, description="command deadline, fraction of dt after the tick")
    fallback: Literal["feedback", "zero", "hold", "adaptive-only"] = Field(
        "feedback", description="what an agent applies once its plan runs out: its design's local feedback "
                                "(feedback), the last u^m (hold), u^a only (adaptive-only) or nothing (zero)")
    plan_buffer: bool = True
    plan_feedback: bool = Field(True, description="apply a plan element about the state it was planned for: "
                                "u^m + K_f (x_t - x_{t|s}), K_f the LQR gain of the nominal model at the "
                                "equilibrium (agent/buffer.py); false: open loop")
    observation_policy: Literal["predict", "hold"] = "predict"
    lease: float = Field(2.0, ge=0.1, le=3600.0,
                         description="Zenoh lease [s]: a frozen or vanished node is noticed after about this long")
    coordinator_timeout: float = Field(
        10.0, gt=0, le=86_400.0,
        description="seconds of silence while waiting without a deadline before an agent declares its coordinator "
                    "lost (>= lease)")
    run_timeout: float | None = Field(None, gt=0, le=1e7, description="seconds the coordinator serves before it "
                                      "stops waiting for agents that have not finished (none: no limit)")
    join_timeout: float = Field(60.0, gt=0, le=86_400.0, description="seconds the coordinator waits for an agent "
                                "that has never joined before it gives it up (>= lease)")
    rejoin_timeout: float = Field(60.0, gt=0, le=86_400.0, description="seconds the coordinator waits for a lost "
                                  "agent to come back before it gives it up (>= lease)")
    restart: RestartCfg = RestartCfg()
    agents_per_process: Annotated[int, Field(ge=1, le=MAX_GENERATED_AGENTS)] | Literal["auto"] = Field(
        "auto", description="cmda run over Zenoh: agents hosted per agent process (one Zenoh session each); "
                            "auto: one per process up to 16 agents, else 4 processes (cmda.harness.packing)")
    host_messages: bool = Field(False, description="a host of many agents sends their observations in one "
                                "ObservationBatch per turn and gets one CommandBatch per coordinator tick "
                                "(docs/protocol.md, host batches); false: one message per agent")
    shards: int = Field(1, ge=1, le=64, description="cmda run over Zenoh: coordinator processes, each serving a "
                        "contiguous slice of the agents, supervised as one run (cmda.harness.shards)")

    @model_validator(mode="after")
    def _consistent(self) -> "RuntimeCfg":
        for name in ("coordinator_timeout", "join_timeout", "rejoin_timeout"):
            if getattr(self, name) < self.lease:
                raise ValueError(f"expected {name} >= lease (silence must not declare a loss sooner than liveliness "
                                 f"would), got {name} = {getattr(self, name):g} s < lease = {self.lease:g} s")
        return self


class VerdictCfg(_Strict):
    """When a run is ``ok``, ``degraded`` or ``failed`` (docs/reliability.md)."""

    state_tolerance: float = Field(1e-6, ge=0, description="failed: a state left X by more than this")
    divergence_margin: float = Field(0.5, ge=0, le=1000, description="agents report divergence outside X widened "
                                     "by this fraction of its width on each side")
    mpc_failure_rate: float = Field(0.0, ge=0, le=1, description="degraded: more failed MPC solves than this")
    deadline_miss_rate: float = Field(0.05, ge=0, le=1, description="degraded: more deadline misses than this")
    degrade_on_lost: bool = True  # degraded: an agent lost its coordinator, or the coordinator an agent


_Id = Annotated[str, Field(max_length=64)]
_Ids = Annotated[list[_Id], Field(max_length=MAX_GENERATED_AGENTS)]  # at least two: checked on resolve
_Pairs = Annotated[list[Annotated[list[_Id], Field(min_length=2, max_length=2)]], Field(min_length=1, max_length=10**5)]
_Output = Annotated[list[Annotated[list[float], Field(max_length=MAX_STATE_DIM)]], Field(min_length=1, max_length=16)]


class _CouplingBase(_Strict):  # a coupling between agents in the central MPC (issue #27, cmda.scenario.couplings)
    name: str = Field(pattern=r"^[A-Za-z0-9_\-]{1,64}$", description="the coupling's name (reports, figures)")
    agents: Union[Literal["all"], _Ids] = Field("all", description="all, or a list of at least two agent ids")


class InputBudgetCfg(_CouplingBase):
    kind: Literal["input_budget"]
    total: float = Field(gt=0, description="U_total >= sum_i ||u_i||_1 per step, u_i the applied u^m + u^a")


class SeparationCfg(_CouplingBase):
    kind: Literal["separation"]
    output: _Output = Field(description="C: ||C x_i - C x_j||_2 >= d_min for every pair")
    d_min: float = Field(gt=0)
    pairs: Union[Literal["all"], _Pairs] = Field("all", description="all pairs of `agents`, or [id, id] pairs")


class FormationCfg(_CouplingBase):
    kind: Literal["formation", "consensus"]
    output: _Output = Field(description="C: weight sum_pairs sum_k ||C (x_i,k - x_j,k) - (o_i - o_j)||^2 added")
    weight: float = Field(gt=0, le=1e6)
    offsets: dict[str, Annotated[list[float], Field(max_length=16)]] | None = Field(None, description="o_i (or 0)")
    pairs: Union[Literal["all"], _Pairs] = Field("all", description="all pairs of `agents`, or [id, id] pairs")


CouplingCfg = Annotated[Union[InputBudgetCfg, SeparationCfg, FormationCfg], Field(discriminator="kind")]


class ScenarioCfg(_Strict):
    name: str | None = Field(None, max_length=200)
    description: str = Field("", max_length=MAX_TEXT)
    dt: float = Field(gt=0, le=3600.0, description="sampling period [s]; at least 1 us (MIN_DT)")
    steps: int = Field(ge=1, le=MAX_STEPS)
    seed: int = Field(0, ge=0, le=2**63 - 1)
    model: ModelCfg
    features: FeaturesCfg
    constraints: ConstraintsCfg
    equilibrium: EquilibriumCfg
    governor: GovernorCfg
    tightening: TighteningCfg
    mpc: MpcCfg
    adaptation: AdaptationCfg
    agents: Annotated[Union[Annotated[Annotated[list[AgentCfg], Field(min_length=1, max_length=MAX_AGENTS)],
                                      Tag(AGENT_LIST)],
                            Annotated[AgentsGenerateCfg, Tag(AGENT_GENERATOR)]],
                      Discriminator(_agents_kind)] = Field(
        description="a list of agents, or a generator of M agents (a mapping with count)")
    runtime: RuntimeCfg = Field(default_factory=RuntimeCfg)
    verdict: VerdictCfg = Field(default_factory=VerdictCfg)
    links: Any = None  # validated by netem.config.LinksConfig below
    names: NamesCfg | None = Field(None, description="names and units of the states, inputs and features")
    couplings: Annotated[list[CouplingCfg], Field(max_length=MAX_COUPLINGS)] = Field(
        default_factory=list, description="constraints and costs that couple agents in the central MPC (issue #27)")

    @field_validator("dt")
    @classmethod
    def _dt(cls, v: float) -> float:
        if not v >= MIN_DT:
            raise ValueError(f"expected >= {MIN_DT:g} s (no node keeps a shorter sampling period, and an ODE model's "
                             f"step would vanish in the rounding of x), got {v:g}")
        return v
