"""The tick scheduler (coordinator.ticks): late observations dropped, the longest-unserved served first,
and under overload every agent served in turn (simulated time: the cost of a solve is given, not measured)."""

from __future__ import annotations

from collections import Counter

import pytest

from coordinator.ticks import Due, ewma, schedule


def test_without_deadlines_everyone_is_served_longest_unserved_first():
    due = [Due("b", None, 2.0, 1.0), Due("a", None, 2.0, 1.0), Due("c", None, 1.0, 5.0)]
    p = schedule(due, now=100.0)
    assert p.serve == ("c", "a", "b") and p.late == () and p.deferred == () and not p.overloaded


def test_those_that_cannot_make_it_are_deferred_and_then_the_late_ones_dropped():
    now = 10.0
    due = [Due("late", 9.9, 0.0, 0.1), Due("first", 10.5, 1.0, 0.3), Due("second", 10.5, 2.0, 0.3),
           Due("roomy", 12.0, 3.0, 0.3)]
    p = schedule(due, now)
    assert p.serve == ("first", "roomy") and p.deferred == ("second",) and p.overloaded
    assert p.late == ("late",) and p.tardy == ()


def test_without_overload_the_late_ones_are_served_last():
    due = [Due("late", 9.9, 0.0, 0.1), Due("b", 10.5, 1.0, 0.1), Due("a", None, 2.0, 0.1)]
    p = schedule(due, now=10.0)
    assert p.serve == ("b", "a", "late") and p.tardy == ("late",) and p.late == () and not p.overloaded
    everyone_late = schedule([Due("x", 9.0, 1.0, 0.1), Due("y", 9.5, 0.0, 0.1)], now=10.0)
    assert everyone_late.serve == ("y", "x") == everyone_late.tardy


def test_the_first_is_served_even_when_its_estimate_exceeds_its_slack():
    p = schedule([Due("a", 10.1, 0.0, 5.0), Due("b", 10.1, 1.0, 0.01)], now=10.0)
    assert p.serve == ("a",) and p.deferred == ("b",)


def test_ewma():
    assert ewma(None, 2.0) == 2.0
    assert ewma(2.0, 4.0, 0.5) == pytest.approx(3.0)


def _simulate(policy, M: int = 12, ticks: int = 300, cost: float = 0.01, period: float = 0.05,
              deadline: float = 0.5) -> Counter:
    """M agents observing every period; each tick starts at the period and can serve what fits before the
    deadline (here: 0.025 s / 0.01 s = 2 of 12); returns how many times each agent was served."""
    served_at = {f"a{i:02d}": -1.0 for i in range(M)}
    count: Counter = Counter()
    for k in range(ticks):
        now = k * period
        due = [Due(a, now + deadline * period, served_at[a], cost) for a in served_at]
        for a in policy(due, now):
            served_at[a] = now
            count[a] += 1
    return count


def test_under_overload_no_agent_starves():
    count = _simulate(lambda due, now: schedule(due, now).serve)
    assert sum(count.values()) == 300 * 2  # the capacity is used: 2 agents per tick
    assert len(count) == 12 and max(count.values()) - min(count.values()) <= 1  # evenly
    # first come, first served (the order the inbox delivered, every tick the same) starves all but two
    fifo = _simulate(lambda due, now: [d.aid for d in due][:2])
    assert len(fifo) == 2


def test_an_agent_ahead_of_its_fair_share_is_held_even_alone():
    """Under overload an agent that got ticks of its own is held back (not served, counted apart from capacity)."""
    from coordinator.ticks import ahead

    assert ahead({"a1": 9, "a2": 5, "a3": 4, "a4": 3}, {"a1", "a2", "a3", "a4"}) == ({"a1", "a2"}, 3)
    assert ahead({"a1": 9, "a3": 3}, {"a1"}) == (set(), 9)  # a3 stopped sending: it does not hold a1 back
    assert ahead({"a1": 2}, set()) == (set(), 0)
    plan = schedule([Due("a1", 10.0, 0, 0.01, ahead=True)], 0.0)
    assert plan.serve == () and plan.held == ("a1",) and not plan.overloaded
    plan = schedule([Due("a1", 10.0, 0, 0.01, ahead=True), Due("a3", 10.0, 5, 0.01)], 0.0)
    assert plan.serve == ("a3",) and plan.held == ("a1",)
    plan = schedule([Due("a1", None, 0, 0.01, ahead=True)], 0.0)  # no deadline (lockstep, a join): served
    assert plan.serve == ("a1",) and plan.held == ()
