"""Scenario-level couplings between agents (issue #27): the schema's ``couplings`` list, resolved.

Each coupling names the agents it couples (``all`` or a list of ids of the scenario), and is checked
here against them: known and distinct ids, unique coupling names, ``output`` rows as long as the
coupled agents' state, offsets for coupled agents only, pairs of coupled agents, and a linear model
for every coupled agent (the central MPC solves a coupled group in one QP, coordinator.coupling).
Every problem is a :class:`~cmda.scenario.errors.ScenarioError` naming ``couplings[i].<key>``.
"""

from __future__ import annotations

from itertools import combinations
from typing import Any, Mapping, Sequence

import numpy as np

from cmda.scenario.errors import ScenarioError
from cmda.scenario.experiment import Coupling
from cmda.scenario.schema import FormationCfg, InputBudgetCfg, SeparationCfg


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


def _agents(cfg: Any, ids: Sequence[str], p: str, source: str) -> tuple[str, ...]:
    if cfg.agents == "all":
        if len(ids) < 2:
            raise ScenarioError(source, f"{p}.agents", f"expected at least two agents to couple, got {len(ids)}")
        return tuple(ids)
    if len(cfg.agents) < 2:
        raise ScenarioError(source, f"{p}.agents", f"expected 'all' or at least two agent ids, got {cfg.agents}")
    known = set(ids)
    seen: set[str] = set()
    for k, aid in enumerate(cfg.agents):
        if aid not in known:
            raise ScenarioError(source, f"{p}.agents[{k}]", f"expected an agent id of the scenario, got {aid!r}")
        if aid in seen:
            raise ScenarioError(source, f"{p}.agents[{k}]", f"expected distinct agents, got a second {aid!r}")
        seen.add(aid)
    order = {aid: i for i, aid in enumerate(ids)}
    return tuple(sorted(cfg.agents, key=order.__getitem__))


def _pairs(cfg: Any, agents: tuple[str, ...], p: str, source: str) -> tuple[tuple[int, int], ...]:
    if cfg.pairs == "all":
        return tuple(combinations(range(len(agents)), 2))
    index = {aid: i for i, aid in enumerate(agents)}
    out: set[tuple[int, int]] = set()
    for k, (a, b) in enumerate(cfg.pairs):
        for aid in (a, b):
            if aid not in index:
                raise ScenarioError(source, f"{p}.pairs[{k}]", f"expected agents of this coupling, got {aid!r}")
        if a == b:
            raise ScenarioError(source, f"{p}.pairs[{k}]", f"expected two different agents, got [{a!r}, {b!r}]")
        i, j = sorted((index[a], index[b]))
        out.add((i, j))
    return tuple(sorted(out))


def _output(rows: list[list[float]], d: int | None, p: str, source: str) -> np.ndarray:
    C = np.asarray(rows, dtype=float)
    if C.ndim != 2 or (d is not None and C.shape[1] != d):
        got = f"rows of {sorted({len(r) for r in rows})}" if rows else "none"
        raise ScenarioError(source, f"{p}.output", f"expected rows of {d} entries (the coupled agents' state), "
                            f"got {got}")
    if not np.any(C):
        raise ScenarioError(source, f"{p}.output", "expected a nonzero output matrix C, got zeros")
    return C


def resolve_couplings(cfgs: Sequence[Any], ids: Sequence[str], dims: Mapping[str, tuple[int, int, bool]],
                      source: str) -> tuple[Coupling, ...]:
    """``dims``: ``(d, m, linear)`` of every built agent (a process that builds only some checks those)."""
    out: list[Coupling] = []
    names: set[str] = set()
    for i, c in enumerate(cfgs):
        p = f"couplings[{i}]"
        if c.name in names:
            raise ScenarioError(source, f"{p}.name", f"expected a unique coupling name, got a second {c.name!r}")
        names.add(c.name)
        agents = _agents(c, ids, p, source)
        known = [dims[a] for a in agents if a in dims]
        for aid in agents:
            if aid in dims and not dims[aid][2]:
                raise ScenarioError(source, f"{p}.agents", f"expected agents with linear models (a coupled group is "
                                    f"solved in one QP), got {aid!r} with a nonlinear model")
        if len({k[:2] for k in known}) > 1:
            raise ScenarioError(source, f"{p}.agents", "expected coupled agents of one state and input dimension, "
                                f"got {sorted({k[:2] for k in known})}")
        d = known[0][0] if known else None
        if isinstance(c, InputBudgetCfg):
            out.append(Coupling(c.name, c.kind, agents, total=float(c.total)))
        elif isinstance(c, SeparationCfg):
            C = _output(c.output, d, p, source)
            out.append(Coupling(c.name, c.kind, agents, C=_frozen(C), d_min=float(c.d_min),
                                pairs=_pairs(c, agents, p, source)))
        elif isinstance(c, FormationCfg):
            C = _output(c.output, d, p, source)
            off = np.zeros((len(agents), C.shape[0]))
            if c.offsets is not None:
                if c.kind == "consensus":
                    raise ScenarioError(source, f"{p}.offsets", "expected no offsets for consensus (all outputs "
                                        "agree), got offsets: use kind formation")
                index = {aid: k for k, aid in enumerate(agents)}
                for aid, o in c.offsets.items():
                    if aid not in index:
                        raise ScenarioError(source, f"{p}.offsets", f"expected agents of this coupling, got {aid!r}")
                    if len(o) != C.shape[0]:
                        raise ScenarioError(source, f"{p}.offsets.{aid}", f"expected {C.shape[0]} entries (rows of "
                                            f"output), got {len(o)}")
                    off[index[aid]] = o
            out.append(Coupling(c.name, c.kind, agents, C=_frozen(C), weight=float(c.weight), offsets=_frozen(off),
                                pairs=_pairs(c, agents, p, source)))
    return tuple(out)
