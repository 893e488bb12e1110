"""Config validation: messages name the field and say "expected ..., got ..."; overrides merge."""

import pytest
from pydantic import ValidationError

from netem import (
    BernoulliLoss,
    BurstLoss,
    FourStateLoss,
    GilbertElliottLoss,
    LinkConfig,
    LinksConfig,
    MarkovLoss,
    NoLoss,
)


def err(fn, *a, **kw):
    with pytest.raises(ValidationError) as ei:
        fn(*a, **kw)
    return ei.value


def locs(e):
    return [".".join(map(str, x["loc"])) for x in e.errors()]


def test_probability_out_of_range_names_field():
    e = err(BernoulliLoss, p=1.5)
    assert locs(e) == ["p"] and "expected p in [0, 1], got 1.5" in str(e)
    e = err(LinkConfig.model_validate, {"loss": {"model": "bernoulli", "p": -0.1}})
    assert locs(e) == ["loss.bernoulli.p"] and "got -0.1" in str(e)
    e = err(LinkConfig, duplicate=2)
    assert locs(e) == ["duplicate"] and "expected duplicate in [0, 1], got 2" in str(e)
    e = err(MarkovLoss, p=0.1, rho=1.0)
    assert locs(e) == ["rho"] and "expected rho in [0, 1), got 1.0" in str(e)
    e = err(LinkConfig.model_validate, {"reorder": {"probability": 3}, "delay": {"base": 0.1}})
    assert locs(e) == ["reorder.probability"] and "expected probability in [0, 1]" in str(e)


def test_negative_delay_rejected():
    e = err(LinkConfig.model_validate, {"delay": {"base": -0.01}})
    assert locs(e) == ["delay.base"] and "expected finite base >= 0, got -0.01" in str(e)
    e = err(LinkConfig.model_validate, {"delay": {"jitter": float("nan")}})
    assert locs(e) == ["delay.jitter"] and "expected finite jitter >= 0" in str(e)


def test_reorder_without_delay_rejected():
    e = err(LinkConfig.model_validate, {"reorder": {"probability": 0.25, "gap": 5}})
    assert "reorder.probability: expected delay.base > 0" in str(e) and "got delay.base=0.0" in str(e)
    LinkConfig.model_validate({"reorder": {"probability": 0.25, "gap": 5}, "delay": {"base": 0.01}})
    e = err(LinkConfig.model_validate, {"reorder": {"probability": 0.5}, "delay": {"base": 0.01},
                                        "schedule": [{"at": 1.0, "delay": {"base": 0.0}}]})
    assert "schedule[0]" in str(e) and "expected delay.base > 0" in str(e)
    e = err(LinkConfig.model_validate, {"delay": {"base": 0.01}, "reorder": {"probability": 0.5, "gap": 0}})
    assert locs(e) == ["reorder.gap"] and "expected gap >= 1, got 0" in str(e)


def test_gilbert_elliott_and_four_state_validation():
    assert GilbertElliottLoss(p=0.2).r_eff == pytest.approx(0.8)  # tc default r = 1 - p
    e = err(GilbertElliottLoss, p=0.1, r=0.3, one_minus_h=1.2)
    assert locs(e) == ["one_minus_h"] and "expected one_minus_h in [0, 1], got 1.2" in str(e)
    e = err(FourStateLoss, p13=0.6, p14=0.5)
    assert "expected p13 + p14 <= 1, got 1.1" in str(e) and "p13/p14" in str(e)
    e = err(FourStateLoss, p13=0.1, p31=0.7, p32=0.5)
    assert "expected p31 + p32 <= 1, got 1.2" in str(e)
    assert FourStateLoss(p13=0.1).p31_eff == pytest.approx(0.9)


def test_burst_helper_rejects_p_above_one():
    e = err(BurstLoss, rate=0.6, mean_burst=1)
    assert "expected p = rate / (mean_burst (1 - rate)) <= 1" in str(e) and "got p=1.5" in str(e)
    e = err(BurstLoss, rate=0.1, mean_burst=0.5)
    assert locs(e) == ["mean_burst"] and "expected mean_burst >= 1" in str(e)
    assert BurstLoss(rate=0.5, mean_burst=2).gilbert_p == pytest.approx(0.5)


def test_discriminated_union_extra_forbid_frozen():
    e = err(LinkConfig.model_validate, {"loss": {"model": "gauss", "p": 0.1}})
    assert "model" in str(e) and "gauss" in str(e)
    e = err(LinkConfig.model_validate, {"loss": {"model": "bernoulli", "p": 0.1, "q": 1}})
    assert locs(e) == ["loss.bernoulli.q"]
    e = err(LinkConfig.model_validate, {"delay": {"mean": 0.1}})
    assert locs(e) == ["delay.mean"]
    cfg = LinkConfig()
    assert isinstance(cfg.loss, NoLoss)
    with pytest.raises(ValidationError):
        cfg.duplicate = 0.5  # frozen
    e = err(LinkConfig.model_validate, {"clock": "slot"})
    assert locs(e) == ["clock"]


def test_outages_and_schedule_validation():
    e = err(LinkConfig.model_validate, {"outages": [{"start": 1.0, "duration": 0}]})
    assert locs(e) == ["outages.0.duration"] and "expected finite duration > 0, got 0" in str(e)
    e = err(LinkConfig.model_validate, {"schedule": [{"at": 2.0, "duplicate": 0.1}, {"at": 1.0, "duplicate": 0.0}]})
    assert "expected entries sorted by 'at', got at=[2.0, 1.0]" in str(e)
    e = err(LinkConfig.model_validate, {"schedule": [{"at": 1.0}]})
    assert "expected at least one of loss/delay/duplicate/reorder/rate" in str(e)
    e = err(LinkConfig.model_validate, {"rate": {"bytes_per_s": 0}})
    assert locs(e) == ["rate.bytes_per_s"] and "expected bytes_per_s > 0 or null, got 0" in str(e)


BRIEF_YAML = {
    "default": {
        "up": {"delay": {"base": 0.01, "jitter": 0.002}, "loss": {"model": "bernoulli", "p": 0.1}},
        "down": {"clock": "step", "loss": {"model": "gilbert_elliott", "p": 0.02, "r": 0.25},
                 "outages": [{"start": 5.0, "duration": 1.0}]},
    },
    "agents": {
        "a2": {"down": {"loss": {"p": 0.05}}, "up": {"delay": {"jitter": 0.01}}},
        "a3": {"down": {"loss": {"model": "burst", "rate": 0.1, "mean_burst": 4}, "outages": []}},
    },
}


def test_links_resolve_merges_fieldwise():
    links = LinksConfig.model_validate(BRIEF_YAML)
    up1, down1 = links.resolve("a1")  # no override
    assert up1 == links.default.up and down1 == links.default.down
    up2, down2 = links.resolve("a2")
    assert up2.delay.base == 0.01 and up2.delay.jitter == 0.01 and up2.loss.p == 0.1
    assert isinstance(down2.loss, GilbertElliottLoss) and down2.loss.p == 0.05 and down2.loss.r == 0.25
    assert down2.clock == "step" and down2.outages[0].start == 5.0
    _, down3 = links.resolve("a3")
    assert isinstance(down3.loss, BurstLoss) and down3.outages == () and down3.clock == "step"
    # tc-style default r = 1 - p is re-derived after a merge, not inherited
    l2 = LinksConfig.model_validate({"default": {"down": {"loss": {"model": "gilbert_elliott", "p": 0.1}}},
                                     "agents": {"a": {"down": {"loss": {"p": 0.3}}}}})
    assert l2.resolve("a")[1].loss.r_eff == pytest.approx(0.7)
    # python-constructed defaults (model tag not explicitly set) still merge
    l3 = LinksConfig(default={"up": LinkConfig(loss=BernoulliLoss(p=0.2))}, agents={"z": {"up": {"loss": {"p": 0.4}}}})
    assert l3.resolve("z")[0].loss.p == 0.4


def test_links_invalid_override_names_agent_and_field():
    bad = {"default": {}, "agents": {"a7": {"down": {"loss": {"model": "bernoulli", "p": 7}}}}}
    e = err(LinksConfig.model_validate, bad)
    assert "agents.a7.down.loss.bernoulli.p" in str(e) and "expected p in [0, 1], got 7" in str(e)
    e = err(LinksConfig.model_validate, {"agents": {"a1": {"sideways": {}}}})
    assert "agents.a1.sideways" in locs(e)


def test_yaml_section_from_the_brief():
    yaml = pytest.importorskip("yaml")
    doc = yaml.safe_load(
        """
links:
  default:
    up:   {clock: step, delay: {base: 0.01, jitter: 0.002, distribution: normal, order: fifo},
           loss: {model: markov, p: 0.1, rho: 0.5}}
    down:
      clock: message
      delay: {base: 0.02}
      loss: {model: four_state, p13: 0.02, p31: 0.3, p32: 0.2, p23: 0.4, p14: 0.01}
      duplicate: 0.01
      reorder: {probability: 0.1, gap: 3}
      rate: {bytes_per_s: 125000, overhead_bytes: 40}
      outages: [{start: 5.0, duration: 1.0}]
      schedule: [{at: 10.0, loss: {model: burst, rate: 0.1, mean_burst: 4}, delay: {base: 0.05}}]
  agents:
    a2: {down: {loss: {model: gilbert_elliott, p: 0.01, r: 0.3}}}
"""
    )
    links = LinksConfig.model_validate(doc["links"])
    up, down = links.resolve("a2")
    assert isinstance(up.loss, MarkovLoss) and up.clock == "step"
    assert isinstance(down.loss, GilbertElliottLoss) and down.rate.bytes_per_s == 125000
    assert down.schedule[0].loss.mean_burst == 4 and down.reorder.gap == 3
    assert isinstance(links.resolve("a1")[1].loss, FourStateLoss)
