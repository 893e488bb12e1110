"""agent.buffer: which MPC component is applied at a step (fresh, buffered plan, fallback)."""

from __future__ import annotations

import numpy as np
import pytest

from agent import buffer

PLAN = buffer.Plan(plan_id=7, start_step=10, u=np.array([[1.0], [2.0], [3.0]]))
LAST = np.array([9.0])


def test_select_fresh_element():
    s = buffer.select(PLAN, 10, "hold", LAST, 1)
    assert (s.source, s.plan_id, s.plan_index, s.apply_adaptive) == (buffer.FRESH, 7, 0, True)
    np.testing.assert_array_equal(s.u_m, [1.0])


@pytest.mark.parametrize("step, index", [(11, 1), (12, 2)])
def test_select_buffered_plan_element(step, index):
    s = buffer.select(PLAN, step, "zero", LAST, 1)
    assert (s.source, s.plan_id, s.plan_index, s.apply_adaptive) == (buffer.PLAN, 7, index, True)
    np.testing.assert_array_equal(s.u_m, PLAN.u[index])


def test_select_without_buffer_uses_only_fresh_elements():
    assert buffer.select(PLAN, 10, "zero", LAST, 1, use_buffer=False).source == buffer.FRESH
    s = buffer.select(PLAN, 11, "zero", LAST, 1, use_buffer=False)
    assert s.source == buffer.FALLBACK and s.plan_id == -1 and s.plan_index == -1


@pytest.mark.parametrize("step", [13, 14, 100, 9, 0])
@pytest.mark.parametrize("fallback, u_m, apply", [("zero", [0.0], False), ("hold", [9.0], True),
                                                  ("adaptive-only", [0.0], True)])
def test_select_expired_or_future_plan_falls_back(step, fallback, u_m, apply):
    s = buffer.select(PLAN, step, fallback, LAST, 1)
    assert s.source == buffer.FALLBACK
    assert (s.plan_id, s.plan_index) == (-1, -1)
    assert s.apply_adaptive is apply
    np.testing.assert_array_equal(s.u_m, u_m)


@pytest.mark.parametrize("fallback, u_m, apply", [("zero", [0.0, 0.0], False), ("hold", [1.5, -2.0], True),
                                                  ("adaptive-only", [0.0, 0.0], True)])
def test_select_no_plan_falls_back(fallback, u_m, apply):
    last = np.array([1.5, -2.0])
    s = buffer.select(None, 0, fallback, last, 2)
    assert s.source == buffer.FALLBACK and s.apply_adaptive is apply
    np.testing.assert_array_equal(s.u_m, u_m)


def test_select_hold_returns_a_copy_of_last_u_m():
    last = np.array([4.0])
    s = buffer.select(None, 0, "hold", last, 1)
    last[0] = -1.0
    np.testing.assert_array_equal(s.u_m, [4.0])


def test_select_unknown_fallback_rejected():
    with pytest.raises(ValueError, match="fallback"):
        buffer.select(None, 0, "retry", LAST, 1)
    # a valid plan element does not consult the fallback at all
    assert buffer.select(PLAN, 10, "retry", LAST, 1).source == buffer.FRESH


def test_newer():
    assert buffer.newer(None, PLAN)
    assert buffer.newer(PLAN, buffer.Plan(8, 5, PLAN.u))       # higher id wins even with an older start
    assert not buffer.newer(PLAN, buffer.Plan(7, 11, PLAN.u))  # same id: duplicate
    assert not buffer.newer(PLAN, buffer.Plan(6, 12, PLAN.u))  # reordered, older
