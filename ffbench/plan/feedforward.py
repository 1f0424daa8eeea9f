"""Feedforward laws: pure functions of the (known, future) setpoint.

Feedforward is open loop: it depends only on the setpoint, so it is computed
for the whole run before the loop starts, sampled at ``t + lookahead``.
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from ..scenario import Feedforward
from .setpoint import Samples

#: The trace columns of the feedforward parts, in the order they are summed.
PARTS = ("ff_acceleration", "ff_velocity", "ff_coulomb", "ff_jerk", "ff_snap", "ff_inverse", "ff_function", "ff_learned", "ff_disturbance")


def static_terms(sp: Samples, ff: Feedforward | Mapping[str, Any]) -> dict[str, np.ndarray]:
    """Hand-set gains, Fff = kfa a + kfv v + kfc sign(v) + kfj jerk + kfs snap, part by part [N].

    The gains are numbers, or one per joint (arrays broadcast over (ticks, joints) samples).
    """
    g = ff if isinstance(ff, Mapping) else {k: getattr(ff, k) for k in ("kfa", "kfv", "kfc", "kfj", "kfs")}
    return {
        "ff_acceleration": g["kfa"] * sp.acceleration,
        "ff_velocity": g["kfv"] * sp.velocity,
        "ff_coulomb": g["kfc"] * np.sign(sp.velocity),
        "ff_jerk": g["kfj"] * sp.jerk,
        "ff_snap": g["kfs"] * np.broadcast_to(sp.snap, np.shape(sp.position)),
    }


def complete(parts: dict[str, np.ndarray], shape) -> dict[str, np.ndarray]:
    """Every part in `PARTS` as an array of `shape`, zeros where a design has none (so traces of all modes have the same columns)."""
    return {name: np.asarray(parts[name], dtype=float).reshape(shape) if name in parts else np.zeros(shape) for name in PARTS}


def total(parts: dict[str, np.ndarray]) -> np.ndarray:
    """The feedforward force: the sum of its parts [N]."""
    return np.sum([parts[name] for name in PARTS if name in parts], axis=0)
