"""Feedforward laws: pure functions of the (known, future) setpoint.

Feedforward is open loop: it depends only on the setpoint, so it is computed
for the whole run before the loop starts, sampled at ``t + lookahead``.
"""

from __future__ import annotations

import numpy as np

from .scenario import Feedforward
from .setpoint import Samples

#: The trace columns of the feedforward parts, in the order they are summed.
PARTS = ("ff_acceleration", "ff_velocity", "ff_coulomb")


def static_terms(sp: Samples, ff: Feedforward) -> dict[str, np.ndarray]:
    """The course notes' feedforward, Fff = kfa a + kfv v + kfc sign(v), part by part [N]."""
    return {
        "ff_acceleration": ff.kfa * sp.acceleration,
        "ff_velocity": ff.kfv * sp.velocity,
        "ff_coulomb": ff.kfc * np.sign(sp.velocity),
    }


def total(parts: dict[str, np.ndarray]) -> np.ndarray:
    """The feedforward force: the sum of its parts [N]."""
    return np.sum([parts[name] for name in PARTS], axis=0)
