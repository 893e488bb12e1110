"""Scenario-level couplings (issue #27): resolved with their agents, pairs and outputs; bad input is one
ScenarioError naming ``couplings[i].<key>``."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest

from cmda.scenario.errors import ScenarioError
from cmda.scenario.load import load_experiment, parse_experiment, read_scenario_data

ROOT = Path(__file__).resolve().parents[4]
SEP = {"name": "apart", "kind": "separation", "output": [[1, 0, 0, 0], [0, 1, 0, 0]], "d_min": 1.0}


def _formation(couplings):
    data, src = read_scenario_data(ROOT / "scenarios" / "formation.yaml")
    data = copy.deepcopy(data)
    data["couplings"] = couplings
    return data, src


def test_the_shipped_formation_resolves_its_three_couplings():
    exp = load_experiment(ROOT / "scenarios" / "formation.yaml")
    kinds = {c.name: c.kind for c in exp.couplings}
    assert kinds == {"apart": "separation", "budget": "input_budget", "flock": "consensus"}
    sep = exp.couplings[0]
    assert sep.agents == ("v1", "v2", "v3", "v4") and len(sep.pairs) == 6 and sep.C.shape == (2, 4)
    assert exp.couplings[1].total == 10.0 and exp.couplings[1].is_constraint
    assert not exp.couplings[2].is_constraint and np.all(exp.couplings[2].offsets == 0)


def test_a_scenario_without_couplings_has_none():
    assert load_experiment(ROOT / "scenarios" / "wingrock.yaml").couplings == ()


def test_listed_agents_and_pairs_and_offsets():
    form = {"name": "f", "kind": "formation", "agents": ["v3", "v1"], "output": [[1, 0, 0, 0]], "weight": 2.0,
            "offsets": {"v3": [1.5]}}
    pairs = dict(SEP, agents=["v1", "v2", "v4"], pairs=[["v4", "v1"], ["v1", "v4"]])
    exp = parse_experiment(*_formation([form, pairs]))
    f, s = exp.couplings
    assert f.agents == ("v1", "v3") and f.offsets.tolist() == [[0.0], [1.5]]  # scenario order
    assert s.pairs == ((0, 2),)  # [v4, v1] and [v1, v4] are one pair


@pytest.mark.parametrize(("coupling", "path", "words"), [
    (dict(SEP, agents=["v1", "nobody"]), "couplings[0].agents[1]", "agent id"),
    (dict(SEP, agents=["v1", "v1"]), "couplings[0].agents[1]", "distinct"),
    (dict(SEP, output=[[1, 0]]), "couplings[0].output", "rows of 4"),
    (dict(SEP, output=[[0, 0, 0, 0]]), "couplings[0].output", "nonzero"),
    (dict(SEP, pairs=[["v1", "v1"]]), "couplings[0].pairs[0]", "two different"),
    (dict(SEP, agents=["v1", "v2"], pairs=[["v1", "v3"]]), "couplings[0].pairs[0]", "agents of this coupling"),
    ({"name": "c", "kind": "consensus", "output": [[1, 0, 0, 0]], "weight": 1.0, "offsets": {"v1": [1.0]}},
     "couplings[0].offsets", "consensus"),
    ({"name": "f", "kind": "formation", "output": [[1, 0, 0, 0]], "weight": 1.0, "offsets": {"v1": [1.0, 2.0]}},
     "couplings[0].offsets.v1", "1 entries"),
])
def test_bad_couplings_name_the_place(coupling, path, words):
    with pytest.raises(ScenarioError) as e:
        parse_experiment(*_formation([coupling]))
    assert e.value.path == path and words in e.value.message


@pytest.mark.parametrize(("coupling", "words"), [
    (dict(SEP, d_min=-1.0), "greater than 0"),
    ({"name": "b", "kind": "input_budget", "total": 0.0}, "greater than 0"),
    ({"name": "b", "kind": "budget", "total": 1.0}, "input_budget"),
    (dict(SEP, agents=["v1"]), "at least two agent ids"),
    (dict(SEP, name="has space"), "pattern"),
])
def test_the_schema_refuses(coupling, words):
    with pytest.raises(ScenarioError, match=words):
        parse_experiment(*_formation([coupling]))


def test_names_are_unique():
    with pytest.raises(ScenarioError, match="unique coupling name") as e:
        parse_experiment(*_formation([SEP, SEP]))
    assert e.value.path == "couplings[1].name"


def test_nonlinear_agents_cannot_be_coupled():
    data, src = read_scenario_data(ROOT / "scenarios" / "cstr.yaml")
    data = copy.deepcopy(data)
    data["agents"] = [dict(data["agents"][0]), dict(data["agents"][0], id="second")]
    data["couplings"] = [{"name": "b", "kind": "input_budget", "total": 1.0}]
    with pytest.raises(ScenarioError, match="linear models") as e:
        parse_experiment(data, src)
    assert e.value.path == "couplings[0].agents"
