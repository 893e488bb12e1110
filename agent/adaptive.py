"""The agent's weight update law (paper eq. ``weight_update``), pure numpy.

    K_{t+1} = K_t - Gamma g(x_t)^+ (x_{t+1} - Fbar(x_t, u^m_t)) phi(x_t)^T / (eps + ||phi(x_t)||^2)

``g^+`` is the Moore-Penrose pseudo-inverse. ``K`` is held when ``g(x_t) = 0``.

The innovation ``g^+ (x_{t+1} - Fbar(x_t, u^m_t))`` is the paper's estimate of
``u~_t = (K_t + W) phi(x_t)``. This module computes it from the input actually applied,
``u~_t = u^a_t + g^+ (x_{t+1} - F(x_t, u_t))``, which is the same quantity when
``u_t = u^m_t + u^a_t`` and stays exact when the total input was saturated to ``U`` or replaced
by a fallback (docs/reproduction.md, "adaptive law under saturation").
"""

from __future__ import annotations

import numpy as np

G_ZERO = 1e-14


def innovation(u_a: np.ndarray, g: np.ndarray, x_next: np.ndarray, x_pred_applied: np.ndarray) -> np.ndarray | None:
    """Estimate of ``u~ = (K + W) phi``; ``None`` when ``g = 0`` (no information)."""
    if float(np.max(np.abs(g))) <= G_ZERO:
        return None
    return u_a + np.linalg.pinv(g) @ (x_next - x_pred_applied)


def weight_update(K: np.ndarray, phi: np.ndarray, u_tilde: np.ndarray | None, Gamma: np.ndarray,
                  eps: float) -> np.ndarray:
    if u_tilde is None:
        return K
    return K - (Gamma @ np.outer(u_tilde, phi)) / (eps + float(phi @ phi))


def lyapunov(K: np.ndarray, W: np.ndarray, Gamma_inv: np.ndarray) -> float:
    """``V_a(K) = tr(K~^T Gamma^-1 K~)`` with ``K~ = K + W`` (needs the truth: plant side only)."""
    Kt = K + W
    return float(np.trace(Kt.T @ Gamma_inv @ Kt))
