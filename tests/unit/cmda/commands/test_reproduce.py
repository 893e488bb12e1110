"""``cmda reproduce`` (issue #9): generated sections, claims, and the doc agrees with its JSON.

The runs themselves: tests/integration/test_reproduce_quick.py (the quick form on the wing-rock cases)
and tests/integration/test_examples.py (the CSTR claims, with margins).
"""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np

from cmda.commands import reproduce as R
from cmda.harness.inproc import run_inproc
from cmda.scenario.load import load_experiment

ROOT = Path(__file__).resolve().parents[4]
DOC = ROOT / "docs" / "reproduction.md"
REF = ROOT / "docs" / "reproduction.json"


def test_replace_sections_only_touches_named_generated_sections():
    text = ("intro\n<!-- BEGIN GENERATED: a -->\nold a\n<!-- END GENERATED: a -->\nmiddle\n"
            "<!-- BEGIN GENERATED: b -->\nold b\n<!-- END GENERATED: b -->\nend\n")
    new, done = R.replace_sections(text, {"a": "NEW A", "c": "unused"}, "stamp")
    assert done == ["a"]
    assert "NEW A" in new and "old a" not in new and "old b" in new
    assert new.startswith("intro\n") and "\nmiddle\n" in new and new.endswith("end\n")
    again, _ = R.replace_sections(new, {"a": "NEW A"}, "stamp")
    assert again == new  # idempotent


def _fake(tail_a: float | None, tail_b: float, kw: float = 0.0) -> dict:
    m = {"tail_rms": tail_a, "cost": 1.0, "weight_error": kw, "lyapunov_monotone": True,
         "max_state_violation": 0.0, "max_input_violation": 0.0}
    b = dict(m, tail_rms=tail_b, cost=2.0, weight_error=2.0)
    return {"modes": {"adaptive": {"r": m}, "baseline": {"r": b}}}


def test_claims_and_changed_claims():
    good = _fake(0.1, 0.2)
    c = R.claims(good)
    assert c["r: adaptive tail_rms < baseline"] is True and c["r: K -> -W (||K_T + W|| < 1e-09)"] is True
    assert R.claims(_fake(None, 0.2))["r: adaptive tail_rms < baseline"] is None  # shorter than the window
    ref = {"cases": {"x": {"claims": c}}}
    assert R.changed_claims({"x": dict(good, claims=c)}, ref) == []
    worse = _fake(0.3, 0.2, kw=1.0)
    diffs = R.changed_claims({"x": dict(worse, claims=R.claims(worse))}, ref)
    assert len(diffs) == 2 and any("tail_rms" in d for d in diffs) and any("K -> -W" in d for d in diffs)
    assert R.changed_claims({"y": dict(good, claims=c)}, ref) == ["y: not in the reference"]


def test_the_doc_is_what_its_json_renders():
    """docs/reproduction.md's generated sections are exactly the tables of docs/reproduction.json: a hand edit
    of a number, or a JSON regenerated without the doc, fails here."""
    doc = json.loads(REF.read_text())
    secs = R.tables(doc["cases"])
    text = DOC.read_text()
    for name in secs:
        assert f"<!-- BEGIN GENERATED: {name} -->" in text, name
    stamp = text.split("<!-- written by `cmda reproduce`, ", 1)[1].split("; do not edit -->", 1)[0]
    again, done = R.replace_sections(text, secs, stamp)
    assert sorted(done) == sorted(secs)
    assert again == text
    assert not doc["quick"] and set(doc["cases"]) == {c.name for c in R.CASES}


def test_inprocess_runs_are_bit_reproducible():
    """Same scenario and seed twice (lossy links: random fates from the seed) give identical records (timings aside)."""
    exp = load_experiment(ROOT / "scenarios" / "wingrock_lossy.yaml")
    a, b = (run_inproc(copy.deepcopy(exp), "rep", steps=30) for _ in range(2))
    assert a.coordinator.arrays().keys() == b.coordinator.arrays().keys()
    for na, nb in zip(a.agents, b.agents):
        ra, rb = na.arrays(), nb.arrays()
        assert sorted(ra) == sorted(rb)
        for k in (k for k in ra if not k.endswith("_ms")):  # wall-clock timings are not part of the run
            assert np.array_equal(ra[k], rb[k], equal_nan=ra[k].dtype.kind == "f"), k
