"""A discrete map that overflows on part of X (imported as ``plugin_blowup:overflow_map``). Not a test module."""

from __future__ import annotations

import casadi as ca


def overflow_map(x, u, params):
    return ca.vertcat(x[0] + 0.1 * x[1], x[1] + 0.1 * ca.exp(x[0] ** 2) * (1 + 0.1 * u[0] ** 2) + 0.1 * u[0])
