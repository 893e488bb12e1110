"""Generated agents and agent selections (issue #22): drawn once, seeded per agent, resolvable in part."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cmda.scenario.errors import ScenarioError
from cmda.scenario.ids import SelectionError, compact, describe, expand, select
from cmda.scenario.load import load_experiment, parse_experiment, read_scenario_data

SWARM = Path(__file__).parents[4] / "scenarios" / "swarm.yaml"


def _data(**agents):
    data, _ = read_scenario_data(SWARM)
    data["agents"] = {**data["agents"], **agents}
    return data


def test_selections_ranges_and_lists():
    ids = [f"a{i}" for i in range(1, 11)] + ["b", "x-1"]
    assert select("a1-a3,a7", ids) == ["a1", "a2", "a3", "a7"]
    assert select("x-1,b", ids) == ["x-1", "b"]  # an id with a dash is an id first
    assert describe(ids) == "a1-a10, b, x-1"
    assert compact(["a1", "a2", "a3", "a7", "b"]) == "a1-a3,a7,b"
    assert expand("a1-a3,a7,b") == ["a1", "a2", "a3", "a7", "b"]
    assert expand(compact(ids)) == ids


@pytest.mark.parametrize("spec,says", [("a1-a20", "'a11', which is not an agent"), ("zz", "got 'zz'"),
                                       ("a3-a1", "n <= k"), ("a1,a2,a1", "'a1' twice"), ("", "separated by commas"),
                                       ("a1,,a2", "separated by commas"), ("a1-b3", "one prefix")])
def test_bad_selections_say_what_is_wrong_in_one_line(spec, says):
    with pytest.raises(SelectionError) as e:
        select(spec, [f"a{i}" for i in range(1, 11)])
    assert says in str(e.value) and "\n" not in str(e.value)


def test_generated_agents_are_seeded_inside_x_and_around_wbar():
    exp = load_experiment(SWARM)
    assert [a.id for a in exp.agents] == [f"a{i}" for i in range(1, 1001)]
    X = exp.agents[0].X
    x0 = np.stack([a.x0 for a in exp.agents])
    c, h = (X.lo + X.hi) / 2, (X.hi - X.lo) / 2
    assert np.all(np.abs(x0 - c) <= 0.5 * h)  # within: 0.5
    assert np.all(x0.std(axis=0) > 0.2 * h)   # spread over the box, not one point
    base = np.array([[0.1414, 0.5504, -0.0624, 0.0095, 0.0215]]) * 180 / np.pi  # disturbance_scale applies
    ratio = np.stack([a.W / base for a in exp.agents])
    assert np.all((ratio > 4 * 0.85) & (ratio < 6 * 1.15))  # s in [4, 6], 1 + 0.05 n, |n| <= 3
    for a in exp.agents[:50]:
        assert a.w_bound == pytest.approx(1.01 * np.linalg.norm(a.W))
    assert all(a.model is exp.agents[0].model and a.features is exp.agents[0].features for a in exp.agents)
    again = load_experiment(SWARM)
    assert all(np.array_equal(a.W, b.W) and np.array_equal(a.x0, b.x0) for a, b in zip(exp.agents, again.agents))


def test_a_process_resolves_only_its_agents_with_the_same_numbers():
    full = load_experiment(SWARM)
    part = load_experiment(SWARM, "a7,a500-a502")
    assert [(a.id, a.index) for a in part.agents] == [("a7", 6), ("a500", 499), ("a501", 500), ("a502", 501)]
    for a in part.agents:
        b = full.agent(a.id)
        assert np.array_equal(a.W, b.W) and np.array_equal(a.x0, b.x0) and a.w_bound == b.w_bound
    with pytest.raises(SelectionError, match="a1001"):
        load_experiment(SWARM, "a999-a1001")


def test_the_count_is_overridable_and_bounded():
    assert len(load_experiment(SWARM, count=5).agents) == 5
    assert len(parse_experiment(_data(count=3), "s.yaml").agents) == 3
    with pytest.raises(ScenarioError, match="agents.count"):
        parse_experiment(_data(count=0), "s.yaml")
    with pytest.raises(ScenarioError, match="agents.count"):
        parse_experiment(_data(count=10_001), "s.yaml")
    with pytest.raises(ScenarioError, match="generated agents"):
        load_experiment(SWARM.with_name("wingrock.yaml"), count=5)


def test_a_seed_changes_the_draws_and_a_bad_base_is_named():
    a = parse_experiment(_data(count=3, seed=1), "s.yaml").agents
    b = parse_experiment(_data(count=3, seed=2), "s.yaml").agents
    assert not np.array_equal(a[0].x0, b[0].x0)
    with pytest.raises(ScenarioError, match=r"agents\[0\]\.W: expected 1x5, got 1x4"):
        parse_experiment(_data(count=3, W={"base": [[1.0, 2.0, 3.0, 4.0]]}), "s.yaml")
