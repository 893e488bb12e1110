"""The agent's true plant: ``x+ = F(x, u + W phi(x, t))`` (``F`` the sampled nominal map).

For the CSTR the disturbance ``w_t = W sin t`` enters the ODE with the input and is held over
the sample with it (zero-order hold); for linear models this is ``A x + B (u + W phi)``.
Pure: the plant knows ``W`` (ground truth of the simulation), nothing else does.
"""

from __future__ import annotations

import numpy as np

from cmda.models import Features, Model


def plant_step(model: Model, features: Features, W: np.ndarray, x: np.ndarray, u: np.ndarray, t: float) -> np.ndarray:
    return model.step(x, u + W @ features(x, t))
