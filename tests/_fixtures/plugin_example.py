"""Plug-in model and features used by the scenario and model tests (imported as ``plugin_example:...``).

Not a test module: pytest does not collect it.
"""

from __future__ import annotations

import casadi as ca


def pendulum_ode(x, u, params):
    """Damped pendulum, continuous time: integrate with ``substeps`` (RK4)."""
    g_l = params.get("g_over_l", 9.81)
    c = params.get("damping", 0.1)
    return ca.vertcat(x[1], -g_l * ca.sin(x[0]) - c * x[1] + u[0])


def affine_map(x, u, params):
    """Discrete map ``x+ = a x + b u`` (2 states, 2 inputs) with ``a``, ``b`` scalars from params."""
    a, b = params.get("a", 0.9), params.get("b", 0.5)
    return ca.vertcat(a * x[0] + b * u[0], a * x[1] + b * u[1] + 0.1 * u[0])


def wrong_dim_map(x, u, params):
    return ca.vertcat(x[0], x[1], x[0])


def raising_map(x, u, params):
    raise RuntimeError("boom")


def trig_features(x, t, params):
    w = params.get("omega", 1.0)
    return ca.vertcat(ca.sin(w * t), ca.cos(x[0]), x[1] ** 2)


not_a_function = 42
