"""The agent's weight update law (paper eq. ``weight_update``), pure numpy.

    K_{t+1} = K_t - Gamma g(x_t)^+ (x_{t+1} - Fbar(x_t, u^m_t)) phi(x_t)^T / (eps + ||phi(x_t)||^2)

``g^+`` is the Moore-Penrose pseudo-inverse. ``K`` is held when ``g(x_t) = 0``.

The innovation ``g^+ (x_{t+1} - Fbar(x_t, u^m_t))`` is the paper's estimate of
``u~_t = (K_t + W) phi(x_t)``. The agent evaluates it at the nominal part of the input that was
actually applied, ``u^m_eff = u_t - u^a_t`` (``u_t`` the saturated applied input, ``u^a_t = K_t phi(x_t)``
whether it was applied or not, e.g. under the ``zero`` fallback):

    u~_t = g(x_t, u^m_eff)^+ (x_{t+1} - F(x_t, u^m_eff))                     (:func:`innovation`)

The plant is ``x_{t+1} = F(x_t, u_t + W phi) = F(x_t, u^m_eff + u~_t)``, so this is exactly zero at
``K = -W`` for any ``F``, and it equals the paper's law whenever nothing saturates
(``u^m_eff = u^m_t``). Only for ``F`` affine in ``u`` with a constant ``g = B`` of full column rank
is it exactly ``u~_t``, and only there does Lemma 1 apply verbatim (``V_a`` non-increasing for
``lambda_max(Gamma) < 2``). For any other ``F`` the estimate is ``C u~_t`` with ``C = g^+ gbar``
(``gbar`` the secant of ``F`` in ``u`` over ``[u^m_eff, u^m_eff + u~_t]``), and one update cannot
increase ``V_a`` exactly when :func:`secant_condition` is ``>= 0`` (sufficient; for ``m = 1`` also
necessary). For linear models with full-column-rank ``B`` the agent uses the algebraically equal
:func:`innovation_affine`, which is the previous release's expression, bit for bit.
"""

from __future__ import annotations

import numpy as np

G_ZERO = 1e-14


def innovation(g: np.ndarray, x_next: np.ndarray, x_pred_nominal: np.ndarray) -> np.ndarray | None:
    """``g(x, v)^+ (x_{t+1} - F(x, v))`` at ``v = u^m_eff``, the estimate of ``u~ = (K + W) phi``;
    ``None`` when ``g = 0`` (no information)."""
    if float(np.max(np.abs(g))) <= G_ZERO:
        return None
    return np.linalg.pinv(g) @ (x_next - x_pred_nominal)


def innovation_affine(u_a: np.ndarray, B: np.ndarray, x_next: np.ndarray,
                      x_pred_applied: np.ndarray) -> np.ndarray | None:
    """The same estimate for ``F(x, u) = A x + B u`` with ``B^+ B = I``, written as
    ``u^a + B^+ (x_{t+1} - F(x_t, u_t))`` (``u_t`` the applied input): exactly ``u~``."""
    if float(np.max(np.abs(B))) <= G_ZERO:
        return None
    return u_a + np.linalg.pinv(B) @ (x_next - x_pred_applied)


def weight_update(K: np.ndarray, phi: np.ndarray, u_tilde: np.ndarray | None, Gamma: np.ndarray,
                  eps: float) -> np.ndarray:
    if u_tilde is None:
        return K
    return K - (Gamma @ np.outer(u_tilde, phi)) / (eps + float(phi @ phi))


def lyapunov(K: np.ndarray, W: np.ndarray, Gamma_inv: np.ndarray) -> float:
    """``V_a(K) = tr(K~^T Gamma^-1 K~)`` with ``K~ = K + W`` (needs the truth: plant side only)."""
    Kt = K + W
    return float(np.trace(Kt.T @ Gamma_inv @ Kt))


def secant_condition(C: np.ndarray, Gamma: np.ndarray, phi: np.ndarray, eps: float) -> float:
    """Smallest eigenvalue of ``sym(C) - c/2 C^T Gamma C`` with ``c = ||phi||^2 / (eps + ||phi||^2)``.

    With ``u~_est = C u~`` one update changes ``V_a`` by
    ``-u~^T [2 sym(C) - c C^T Gamma C] u~ / (eps + ||phi||^2)``, so ``>= 0`` means it cannot increase.
    ``C = I`` (input-affine ``F``) gives ``1 - c lambda_max(Gamma) / 2``, positive for ``lambda_max < 2``.
    """
    c = float(phi @ phi) / (eps + float(phi @ phi))
    M = 0.5 * (C + C.T) - 0.5 * c * C.T @ Gamma @ C
    return float(np.min(np.linalg.eigvalsh(0.5 * (M + M.T))))
