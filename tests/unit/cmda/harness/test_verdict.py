"""The run verdict (cmda/harness/verdict.py): which metrics make a run ``ok``, ``degraded`` or ``failed``."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest

from cmda.harness.verdict import DEGRADED, FAILED, OK, judge, summary_line, worst
from cmda.scenario.load import load_experiment

ROOT = Path(__file__).resolve().parents[4]


@pytest.fixture(scope="module")
def exp():
    return load_experiment(ROOT / "scenarios" / "wingrock.yaml")


def _clean(exp) -> dict:
    agent = {"finite": True, "max_state_violation": 0.0, "solves": 400, "mpc_failures": 0, "steps": 400,
             "deadline_misses": 0, "coordinator_lost": False, "lost_by_coordinator": False}
    return {"coordinator": {"failed": None}, "missing_agents": [], "agents": {a.id: dict(agent) for a in exp.agents}}


def _with(exp, **agent) -> dict:
    met = copy.deepcopy(_clean(exp))
    met["agents"][exp.agents[0].id].update(agent)
    return met


def test_a_clean_run_is_ok(exp):
    assert judge(exp, _clean(exp)) == {"status": OK, "reasons": []}


def test_lost_messages_within_the_deadline_rate_are_ok(exp):
    # a lossy link: some deadlines missed (the agent played its plan), fewer than the scenario's rate
    assert judge(exp, _with(exp, deadline_misses=int(0.05 * 400)))["status"] == OK


@pytest.mark.parametrize("agent, words", [
    ({"deadline_misses": 21}, "deadline misses in 21 of 400"),
    ({"mpc_failures": 1}, "MPC failures in 1 of 400"),
    ({"coordinator_lost": True}, "lost its coordinator"),
    ({"lost_by_coordinator": True}, "the coordinator lost agent"),
])
def test_degraded_with_the_reason(exp, agent, words):
    v = judge(exp, _with(exp, **agent))
    assert v["status"] == DEGRADED and any(words in r for r in v["reasons"]), v


@pytest.mark.parametrize("agent, words", [
    ({"max_state_violation": 1e-3}, "constraint violated"),
    ({"max_state_violation": 5.0}, "diverged"),
    ({"finite": False, "max_state_violation": float("inf")}, "non-finite"),
])
def test_failed_with_the_reason(exp, agent, words):
    v = judge(exp, _with(exp, **agent, mpc_failures=3))  # failed wins over degraded; both reasons are given
    assert v["status"] == FAILED and words in v["reasons"][0] and any("MPC" in r for r in v["reasons"]), v


def test_a_failed_coordinator_or_a_missing_record_fails(exp):
    met = _clean(exp)
    met["coordinator"]["failed"] = "governor infeasible"
    met["missing_agents"] = ["x9"]
    v = judge(exp, met)
    assert v["status"] == FAILED and len(v["reasons"]) == 2


def test_worst_and_the_summary_line():
    assert worst([OK, DEGRADED]) == DEGRADED and worst([DEGRADED, FAILED, OK]) == FAILED and worst([]) == OK
    assert summary_line({"status": OK, "reasons": []}) == "verdict: ok"
    assert summary_line({"status": FAILED, "reasons": ["a", "b"]}, "baseline") == "verdict (baseline): failed -- a; b"


def test_a_broken_coupling_fails_the_run_and_a_kept_one_does_not(exp):
    """Issue #27: a coupling constraint the true closed loop broke is a failed run (the honest outcome)."""
    met = _clean(exp)
    met["couplings"] = {"budget": {"least_slack": 0.0, "step": 3, "kept": True},
                        "apart": {"least_slack": -1e-7, "step": 9, "kept": False}}  # within the state tolerance
    assert judge(exp, met)["status"] == OK
    met["couplings"]["budget"] = {"least_slack": -1.27, "step": 17, "kept": False}
    v = judge(exp, met)
    assert v["status"] == FAILED and v["reasons"] == [
        "coupling budget violated: its least true slack is -1.27 at step 17 (tolerance 1e-06)"]
