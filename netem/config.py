"""Pydantic v2 configuration models for the link emulator (the scenario ``links:`` section).

Size: one small model per netem option (loss models, delay, reorder, rate, outages, schedule)
and their cross-field rules: the whole ``links:`` schema reads best in one place.

Every model is ``extra="forbid", frozen=True``.  Range errors are raised as
``ValueError("expected <what>, got <value>")`` so that pydantic reports them under the
offending field's location (for example ``loss.bernoulli.p``).  Cross-field errors are
raised at model level and name the fields in the message itself.

Units: times in seconds (simulation time), sizes in bytes, probabilities in [0, 1].
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal, Union

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

__all__ = [
    "NoLoss",
    "BernoulliLoss",
    "MarkovLoss",
    "GilbertElliottLoss",
    "BurstLoss",
    "FourStateLoss",
    "LossConfig",
    "DelayConfig",
    "ReorderConfig",
    "RateConfig",
    "OutageConfig",
    "ScheduleEntry",
    "LinkConfig",
    "DirectionPair",
    "AgentLinkOverride",
    "LinksConfig",
]


def _check_prob(name: str, v: float) -> float:
    if not (0.0 <= v <= 1.0):  # also rejects NaN
        raise ValueError(f"expected {name} in [0, 1], got {v!r}")
    return v


def _check_nonneg(name: str, v: float) -> float:
    if not (math.isfinite(v) and v >= 0.0):
        raise ValueError(f"expected finite {name} >= 0, got {v!r}")
    return v


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


# --------------------------------------------------------------------------- loss models


class NoLoss(_Model):
    """Perfect link: nothing is lost."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    model: Literal["none"] = "none"


class BernoulliLoss(_Model):
    """i.i.d. loss with probability ``p`` (netem ``loss random P``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    model: Literal["bernoulli"] = "bernoulli"
    p: float

    @field_validator("p")
    @classmethod
    def _v_p(cls, v: float, info: Any) -> float:
        return _check_prob(info.field_name, v)


class MarkovLoss(_Model):
    """Correlated Bernoulli that keeps the marginal ``p`` and has lag-1 autocorrelation ``rho``.

    P(loss | previous lost) = p + rho (1 - p),  P(loss | previous ok) = p (1 - rho).
    Replaces netem's biased ``loss random P rho`` (see docs/_netem_notes.md).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)
    model: Literal["markov"] = "markov"
    p: float
    rho: float = 0.0

    @field_validator("p")
    @classmethod
    def _v_p(cls, v: float, info: Any) -> float:
        return _check_prob(info.field_name, v)

    @field_validator("rho")
    @classmethod
    def _v_rho(cls, v: float) -> float:
        if not (0.0 <= v < 1.0):
            raise ValueError(f"expected rho in [0, 1), got {v!r}")
        return v


class GilbertElliottLoss(_Model):
    """netem ``loss gemodel p [r [1-h [1-k]]]``.

    p = P(Good->Bad), r = P(Bad->Good) (default 1 - p), one_minus_h = loss probability in Bad,
    one_minus_k = loss probability in Good.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)
    model: Literal["gilbert_elliott"] = "gilbert_elliott"
    p: float
    r: float | None = None
    one_minus_h: float = 1.0
    one_minus_k: float = 0.0

    @field_validator("p", "r", "one_minus_h", "one_minus_k")
    @classmethod
    def _v_prob(cls, v: float | None, info: Any) -> float | None:
        return None if v is None else _check_prob(info.field_name, v)

    @property
    def r_eff(self) -> float:
        """Recovery probability with the tc default ``r = 1 - p`` applied."""
        return 1.0 - self.p if self.r is None else self.r


class BurstLoss(_Model):
    """Helper: simple Gilbert chain with loss rate ``rate`` and mean loss run ``mean_burst``.

    Maps to gilbert_elliott with r = 1/L, p = P / (L (1 - P)), 1-h = 1, 1-k = 0.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)
    model: Literal["burst"] = "burst"
    rate: float
    mean_burst: float

    @field_validator("rate")
    @classmethod
    def _v_rate(cls, v: float) -> float:
        if not (0.0 <= v < 1.0):
            raise ValueError(f"expected rate in [0, 1), got {v!r}")
        return v

    @field_validator("mean_burst")
    @classmethod
    def _v_mb(cls, v: float) -> float:
        if not (math.isfinite(v) and v >= 1.0):
            raise ValueError(f"expected mean_burst >= 1 (messages), got {v!r}")
        return v

    @model_validator(mode="after")
    def _v_p(self) -> "BurstLoss":
        p = self.gilbert_p
        if p > 1.0:
            raise ValueError(
                "rate/mean_burst: expected p = rate / (mean_burst (1 - rate)) <= 1 for the "
                f"equivalent Gilbert chain, got p={p:.6g} (rate={self.rate!r}, "
                f"mean_burst={self.mean_burst!r}); increase mean_burst or lower rate"
            )
        return self

    @property
    def gilbert_p(self) -> float:
        return self.rate / (self.mean_burst * (1.0 - self.rate))

    @property
    def gilbert_r(self) -> float:
        return 1.0 / self.mean_burst

    def to_gilbert_elliott(self) -> GilbertElliottLoss:
        return GilbertElliottLoss(p=self.gilbert_p, r=self.gilbert_r, one_minus_h=1.0, one_minus_k=0.0)


class FourStateLoss(_Model):
    """netem ``loss state p13 [p31 [p32 [p23 [p14]]]]`` (defaults as tc: p31 = 1 - p13)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    model: Literal["four_state"] = "four_state"
    p13: float
    p31: float | None = None
    p32: float = 0.0
    p23: float = 1.0
    p14: float = 0.0

    @field_validator("p13", "p31", "p32", "p23", "p14")
    @classmethod
    def _v_prob(cls, v: float | None, info: Any) -> float | None:
        return None if v is None else _check_prob(info.field_name, v)

    @property
    def p31_eff(self) -> float:
        return 1.0 - self.p13 if self.p31 is None else self.p31

    @model_validator(mode="after")
    def _v_rows(self) -> "FourStateLoss":
        if self.p13 + self.p14 > 1.0 + 1e-12:
            raise ValueError(f"p13/p14: expected p13 + p14 <= 1, got {self.p13 + self.p14!r}")
        if self.p31_eff + self.p32 > 1.0 + 1e-12:
            raise ValueError(f"p31/p32: expected p31 + p32 <= 1, got {self.p31_eff + self.p32!r}")
        return self


LossConfig = Annotated[
    Union[NoLoss, BernoulliLoss, MarkovLoss, GilbertElliottLoss, BurstLoss, FourStateLoss],
    Field(discriminator="model"),
]


# --------------------------------------------------------------------------- other impairments


class DelayConfig(_Model):
    """Per-message delay = max(0, base + jitter * F^-1(U)); see netem/delay.py for each F."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    base: float = 0.0
    jitter: float = 0.0
    distribution: Literal["uniform", "normal", "pareto", "paretonormal"] = "uniform"
    order: Literal["fifo", "reorder"] = "fifo"

    @field_validator("base", "jitter")
    @classmethod
    def _v_nonneg(cls, v: float, info: Any) -> float:
        return _check_nonneg(info.field_name, v)


class ReorderConfig(_Model):
    """netem ``reorder P gap G``: after G-1 normally delayed messages, the next one is sent
    immediately (zero delay) with probability P; the counter restarts after each such send."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    probability: float = 0.0
    gap: int = 1

    @field_validator("probability")
    @classmethod
    def _v_p(cls, v: float, info: Any) -> float:
        return _check_prob(info.field_name, v)

    @field_validator("gap")
    @classmethod
    def _v_gap(cls, v: int) -> int:
        if v < 1:
            raise ValueError(f"expected gap >= 1, got {v!r}")
        return v

    @property
    def enabled(self) -> bool:
        return self.probability > 0.0


class RateConfig(_Model):
    """Serialisation: tx_time = wire_len / bytes_per_s with wire_len = size + overhead_bytes
    (and, if cell_size is set, ceil(wire_len / cell_size) * (cell_size + cell_overhead))."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    bytes_per_s: float | None = None
    overhead_bytes: int = 0
    cell_size: int | None = None
    cell_overhead: int = 0

    @field_validator("bytes_per_s")
    @classmethod
    def _v_rate(cls, v: float | None) -> float | None:
        if v is not None and not (math.isfinite(v) and v > 0.0):
            raise ValueError(f"expected bytes_per_s > 0 or null, got {v!r}")
        return v

    @field_validator("cell_size")
    @classmethod
    def _v_cell(cls, v: int | None) -> int | None:
        if v is not None and v <= 0:
            raise ValueError(f"expected cell_size > 0 or null, got {v!r}")
        return v

    @property
    def enabled(self) -> bool:
        return self.bytes_per_s is not None


class OutageConfig(_Model):
    """Blackout window [start, start + duration): every message sent inside is dropped."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    start: float
    duration: float

    @field_validator("start")
    @classmethod
    def _v_start(cls, v: float, info: Any) -> float:
        return _check_nonneg(info.field_name, v)

    @field_validator("duration")
    @classmethod
    def _v_dur(cls, v: float) -> float:
        if not (math.isfinite(v) and v > 0.0):
            raise ValueError(f"expected finite duration > 0, got {v!r}")
        return v

    @property
    def end(self) -> float:
        return self.start + self.duration


class ScheduleEntry(_Model):
    """Replace the given sub-configs (whole sub-config, not field-wise) from sim time ``at`` on.

    A new loss model starts from its initial state; the random streams continue.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)
    at: float
    loss: LossConfig | None = None
    delay: DelayConfig | None = None
    duplicate: float | None = None
    reorder: ReorderConfig | None = None
    rate: RateConfig | None = None

    @field_validator("at")
    @classmethod
    def _v_at(cls, v: float, info: Any) -> float:
        return _check_nonneg(info.field_name, v)

    @field_validator("duplicate")
    @classmethod
    def _v_dup(cls, v: float | None, info: Any) -> float | None:
        return None if v is None else _check_prob(info.field_name, v)

    @model_validator(mode="after")
    def _v_nonempty(self) -> "ScheduleEntry":
        if all(getattr(self, k) is None for k in ("loss", "delay", "duplicate", "reorder", "rate")):
            raise ValueError(
                "expected at least one of loss/delay/duplicate/reorder/rate in a schedule entry, got none"
            )
        return self


def _check_reorder_delay(where: str, reorder: ReorderConfig, delay: DelayConfig) -> None:
    if reorder.enabled and delay.base <= 0.0:
        raise ValueError(
            f"{where}reorder.probability: expected delay.base > 0 when reorder is enabled "
            f"(netem rule: reorder needs a delay), got delay.base={delay.base!r}"
        )


class LinkConfig(_Model):
    """One directed link."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    clock: Literal["message", "step"] = "message"
    delay: DelayConfig = DelayConfig()
    loss: LossConfig = NoLoss()
    duplicate: float = 0.0
    reorder: ReorderConfig = ReorderConfig()
    rate: RateConfig = RateConfig()
    outages: tuple[OutageConfig, ...] = ()
    schedule: tuple[ScheduleEntry, ...] = ()

    @field_validator("duplicate")
    @classmethod
    def _v_dup(cls, v: float, info: Any) -> float:
        return _check_prob(info.field_name, v)

    @model_validator(mode="after")
    def _v_cross(self) -> "LinkConfig":
        _check_reorder_delay("", self.reorder, self.delay)
        ats = [e.at for e in self.schedule]
        if any(b < a for a, b in zip(ats, ats[1:])):
            raise ValueError(f"schedule: expected entries sorted by 'at', got at={ats}")
        reorder, delay = self.reorder, self.delay
        for i, e in enumerate(self.schedule):
            reorder = e.reorder if e.reorder is not None else reorder
            delay = e.delay if e.delay is not None else delay
            _check_reorder_delay(f"schedule[{i}] (at={e.at}): ", reorder, delay)
        return self


# --------------------------------------------------------------------------- links section


class DirectionPair(_Model):
    """``up``: agent -> coordinator (observations); ``down``: coordinator -> agent (commands)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    up: LinkConfig = LinkConfig()
    down: LinkConfig = LinkConfig()


class AgentLinkOverride(_Model):
    """Partial LinkConfig dicts merged field-wise (recursively) over ``default``."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    up: dict[str, Any] | None = None
    down: dict[str, Any] | None = None


def _deep_merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """Recursive dict merge; a sub-dict whose ``model`` tag differs replaces the base wholesale;
    lists/tuples and scalars replace."""
    out = dict(base)
    for k, v in over.items():
        b = out.get(k)
        if isinstance(v, dict) and isinstance(b, dict) and v.get("model", b.get("model")) == b.get("model"):
            out[k] = _deep_merge(b, v)
        else:
            out[k] = v
    return out


def _dump_set(obj: Any) -> Any:
    """Dump only explicitly set fields (so tc-style defaults such as r = 1 - p are re-derived
    after merging), but always keep the ``model`` discriminator."""
    if isinstance(obj, BaseModel):
        keys = set(obj.model_fields_set)
        if "model" in type(obj).model_fields:
            keys.add("model")
        return {k: _dump_set(getattr(obj, k)) for k in sorted(keys)}
    if isinstance(obj, (list, tuple)):
        return [_dump_set(x) for x in obj]
    if isinstance(obj, dict):
        return {k: _dump_set(v) for k, v in obj.items()}
    return obj


def _merge_link(base: LinkConfig, over: dict[str, Any] | None) -> LinkConfig:
    if not over:
        return base
    merged = _deep_merge(_dump_set(base), over)
    return LinkConfig.model_validate(merged)


class LinksConfig(_Model):
    """The scenario's ``links:`` section."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    default: DirectionPair = DirectionPair()
    agents: dict[str, AgentLinkOverride] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _v_overrides(self) -> "LinksConfig":
        problems: list[str] = []
        for aid, ov in self.agents.items():
            for direction in ("up", "down"):
                try:
                    _merge_link(getattr(self.default, direction), getattr(ov, direction))
                except ValidationError as exc:
                    for err in exc.errors():
                        loc = ".".join(str(x) for x in err["loc"])
                        path = f"agents.{aid}.{direction}" + (f".{loc}" if loc else "")
                        problems.append(f"{path}: {err['msg']}")
        if problems:
            raise ValueError("; ".join(problems))
        return self

    def resolve(self, agent_id: str) -> tuple[LinkConfig, LinkConfig]:
        """(up, down) for ``agent_id``: the default with that agent's overrides merged in."""
        ov = self.agents.get(agent_id)
        if ov is None:
            return self.default.up, self.default.down
        return _merge_link(self.default.up, ov.up), _merge_link(self.default.down, ov.down)
