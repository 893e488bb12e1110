"""The generator form of ``agents`` (``agents: {count: M, W: {base: ...}, ...}``): M agents drawn once, seeded.

Agent ``i`` (0-based) is ``<id_prefix><i+1>`` and draws from its own stream
``numpy.random.default_rng([seed, i])``, in a fixed order: its initial state (uniform in
``centre(X) +- within * halfwidth(X)``), its weight factor ``s_i`` (uniform in ``scale``), its
entries' noise (standard normal, clipped to +-3). So a process that resolves only some agents
(:func:`cmda.scenario.load.load_experiment` with ``agents=``) gets the same numbers for them as one
that resolves all, and nothing is drawn again after resolution (resolve-once).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from cmda.scenario.errors import ScenarioError
from cmda.scenario.schema import AgentCfg, AgentsGenerateCfg, ScenarioCfg


def agent_ids(cfg: ScenarioCfg) -> list[str]:
    """Every agent id of the scenario, in order (nothing is drawn or built)."""
    a = cfg.agents
    if isinstance(a, AgentsGenerateCfg):
        return [f"{a.id_prefix}{i + 1}" for i in range(a.count)]
    return [x.id for x in a]


def draw(gen: AgentsGenerateCfg, i: int, x_lo: Sequence[float], x_hi: Sequence[float], source: str) -> AgentCfg:
    """Agent ``i`` of the generator (its own stream: see the module docstring)."""
    rng = np.random.default_rng([gen.seed, i])
    lo, hi = np.asarray(x_lo, float), np.asarray(x_hi, float)
    c, h = (lo + hi) / 2, (hi - lo) / 2 * gen.x0.within
    x0 = c + h * rng.uniform(-1.0, 1.0, lo.shape)
    try:
        base = np.atleast_2d(np.asarray(gen.W.base, float))
    except ValueError:
        raise ScenarioError(source, "agents.W.base", "expected a rectangular matrix (m x q)") from None
    s = rng.uniform(gen.W.scale[0], gen.W.scale[1])
    noise = np.clip(rng.standard_normal(base.shape), -3.0, 3.0)
    W = s * base * (1.0 + gen.W.spread * noise)
    w_bound = gen.W.w_bound_margin * float(np.linalg.norm(W))
    return AgentCfg.model_validate({"id": f"{gen.id_prefix}{i + 1}", "x0": x0.tolist(), "W": W.tolist(),
                                    "w_bound": w_bound})


def entries(cfg: ScenarioCfg, source: str, only: Sequence[str] | None = None) -> list[tuple[int, str, AgentCfg]]:
    """``(index, YAML path, entry)`` of the agents to resolve: all, or those of ``only`` (ids of the scenario,
    in the scenario's order)."""
    a = cfg.agents
    ids = agent_ids(cfg)
    keep = range(len(ids)) if only is None else sorted(_indices(ids, only))
    if isinstance(a, AgentsGenerateCfg):
        xb = cfg.constraints.x
        return [(i, f"agents[{i}]", draw(a, i, xb.lo, xb.hi, source)) for i in keep]
    return [(i, f"agents[{i}]", a[i]) for i in keep]


def _indices(ids: list[str], only: Sequence[str]) -> set[int]:
    pos = {x: i for i, x in enumerate(ids)}
    return {pos[x] for x in only}
