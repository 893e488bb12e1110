"""Pure, deterministic message-level link emulation (netem semantics, virtual time).

See docs/_netem_notes.md for formulas and where this departs from Linux netem.
"""

from .config import (
    AgentLinkOverride,
    BernoulliLoss,
    BurstLoss,
    DelayConfig,
    DirectionPair,
    FourStateLoss,
    GilbertElliottLoss,
    LinkConfig,
    LinksConfig,
    LossConfig,
    MarkovLoss,
    NoLoss,
    OutageConfig,
    RateConfig,
    ReorderConfig,
    ScheduleEntry,
)
from .delay import QUANTILES, UNIT_STD, DelaySampler
from .link import STREAMS, Delivery, Link, TraceRecord, link_seed_sequence, links_for_agent, stable_hash, tx_time
from .loss import (
    BernoulliModel,
    FourStateModel,
    GilbertElliottModel,
    LossModel,
    MarkovModel,
    NoLossModel,
    UniformStream,
    hmm_mean_run,
    make_loss_model,
)
from .trace import ReplayLink, load_trace, save_trace

__all__ = [
    # config
    "LinksConfig", "DirectionPair", "AgentLinkOverride", "LinkConfig", "DelayConfig", "LossConfig",
    "NoLoss", "BernoulliLoss", "MarkovLoss", "GilbertElliottLoss", "BurstLoss", "FourStateLoss",
    "ReorderConfig", "RateConfig", "OutageConfig", "ScheduleEntry",
    # models
    "LossModel", "NoLossModel", "BernoulliModel", "MarkovModel", "GilbertElliottModel", "FourStateModel",
    "make_loss_model", "hmm_mean_run", "UniformStream", "DelaySampler", "QUANTILES", "UNIT_STD",
    # link
    "Link", "Delivery", "TraceRecord", "links_for_agent", "stable_hash", "link_seed_sequence", "tx_time",
    "STREAMS",
    # trace
    "save_trace", "load_trace", "ReplayLink",
]
