"""A random smooth plug-in model that is not affine in ``u`` (imported as ``plugin_nonaffine:smooth_map``).

``x+ = x + dt (tanh(M x) + b(x) u + c sin(u) (1 + x0^2 / 4) + e u^2 x1 / 10)``; coefficients in ``params``.
Not a test module: pytest does not collect it.
"""

from __future__ import annotations

import casadi as ca


def smooth_map(x, u, params):
    dt = params["dt"]
    M = ca.DM(params["M"])
    b = params["b"]
    c, e = params["c"], params["e"]
    gain = b[0] + b[1] * ca.cos(x[0]) + b[2] * ca.tanh(x[1])
    dx = ca.tanh(ca.mtimes(M, x)) + ca.vertcat(0, gain * u[0] + c * ca.sin(u[0]) * (1 + x[0] ** 2 / 4)
                                               + e * u[0] ** 2 * x[1] / 10)
    return x + dt * dx
