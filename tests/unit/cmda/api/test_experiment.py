"""cmda.Experiment: built in code it equals the same scenario loaded from YAML, and invalid input
raises the same named error (ScenarioError, same path and message) as the same mistake in a file."""

from __future__ import annotations

import copy
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

import cmda

ROOT = Path(__file__).resolve().parents[4]
WINGROCK = ROOT / "scenarios" / "wingrock.yaml"


def _data() -> dict:
    return yaml.safe_load(WINGROCK.read_text())


def test_import_cmda_is_light():
    code = ("import sys, cmda; heavy = [m for m in ('numpy', 'casadi', 'zenoh', 'rerun', 'xarray', 'pandas', "
            "'cmda.api', 'cmda.harness') if m in sys.modules]; print(heavy)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"
    assert set(cmda.__all__) == set(cmda._LAZY)


def test_from_dict_equals_from_yaml():
    a = cmda.load(WINGROCK)
    b = cmda.Experiment(_data())
    assert a == b
    assert a.name == "wingrock" and a.agent_ids == ["a1", "a2"]
    assert cmda.Experiment.from_dict(_data()) == a


def test_equality_is_after_resolution_and_can_fail():
    d = _data()
    d["mpc"]["Q"] = [[1.0, 0.0], [0.0, 1.0]]  # the shortcut Q: 1.0, written out
    assert cmda.Experiment(d) == cmda.load(WINGROCK)
    d["mpc"]["Q"] = [[1.0, 0.0], [0.0, 2.0]]
    assert cmda.Experiment(d) != cmda.load(WINGROCK)


def test_overrides_return_new_validated_experiments():
    exp = cmda.load(WINGROCK)
    s = exp.with_seed(7)
    assert s.seed == 7 and exp.seed == 0 and s != exp
    assert s.path is None and exp.path == WINGROCK
    moved = exp.with_agents(a1={"x0": [-5.0, 3.0]})
    assert np.array_equal(moved.resolved.agent("a1").x0, [-5.0, 3.0])
    assert np.array_equal(moved.resolved.agent("a2").x0, exp.resolved.agent("a2").x0)
    one = exp.with_agents([exp.data["agents"][0]])
    assert one.agent_ids == ["a1"]
    g = exp.replace(adaptation={"Gamma": 0.5})
    assert float(g.resolved.Gamma.reshape(-1)[0]) == 0.5 and g.resolved.epsilon == exp.resolved.epsilon
    d = _data()
    d["seed"] = 7
    assert cmda.Experiment(d) == s
    assert cmda.Experiment(yaml.safe_load(exp.to_yaml())) == exp


@pytest.mark.parametrize("change,path", [
    (lambda d: d["agents"][1].__setitem__("W", [[1.0, 2.0, 3.0, 4.0]]), "agents[1].W"),
    (lambda d: d.__setitem__("colour", "red"), "colour"),
    (lambda d: d["adaptation"].__setitem__("Gamma", 2.5), "adaptation.Gamma"),
    (lambda d: d.pop("dt"), "dt"),
    (lambda d: d.__setitem__("dt", float("nan")), "dt"),
    (lambda d: d["agents"][0].__setitem__("x0", [True, 1.0]), "agents[0].x0[0]"),
])
def test_invalid_dict_raises_the_same_error_as_yaml(tmp_path: Path, change, path: str):
    d = _data()
    change(d)
    f = tmp_path / "bad.yaml"
    f.write_text(yaml.safe_dump(d))
    with pytest.raises(cmda.ScenarioError) as from_file:
        cmda.load(f)
    with pytest.raises(cmda.ScenarioError) as from_code:
        cmda.Experiment(copy.deepcopy(d), source="bad.yaml")
    assert str(from_code.value) == str(from_file.value)
    assert from_code.value.path == path
    with pytest.raises(cmda.ScenarioError) as default_source:
        cmda.Experiment(copy.deepcopy(d))
    assert str(default_source.value) == str(from_file.value).replace("bad.yaml", "<scenario>", 1)


def test_invalid_overrides_raise_named_errors():
    exp = cmda.load(WINGROCK)
    with pytest.raises(cmda.ScenarioError, match=r"wingrock.yaml: agents: expected an agent id"):
        exp.with_agents(a3={"x0": [0.0, 0.0]})
    with pytest.raises(cmda.ScenarioError, match=r"wingrock.yaml: agents\[0\].x0"):
        exp.with_agents(a1={"x0": [0.0, 0.0, 0.0]})
    with pytest.raises(cmda.ScenarioError, match="top level"):
        cmda.Experiment([1, 2])  # type: ignore[arg-type]
