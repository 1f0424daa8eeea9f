"""A user's feedforward function: the rigid-body terms, a smoothed Coulomb term and cogging compensation.

Used by ``cogging_ff.toml`` as ``function = "cogging_ff.py:feedforward"`` with its
``[feedforward.params]``. ffbench calls it once before the run with the whole
setpoint (see ``ffbench.protocols.FeedforwardFunction``) and adds the force it
returns at every control tick:

    F = kfa r'' + kfv r' + kfc tanh(r' / smoothing) - ripple sin(2 pi r / pitch + phase)

- ``kfc tanh(r' / smoothing)`` is the Coulomb term made continuous: it equals
  kfc sign(r') once the speed is well above ``smoothing`` and passes through
  zero smoothly when the motion reverses, instead of jumping by 2 kfc.
- The last term cancels a position-dependent force (a motor's cogging, the
  ``[[disturbance]]`` of kind "ripple"), evaluated where the setpoint says the
  mass will be: something a gain on the setpoint's derivatives cannot do.
"""

from __future__ import annotations

import numpy as np


def feedforward(setpoint, plant, kfa: float, kfv: float, kfc: float, smoothing: float = 1e-3,
                ripple: float = 0.0, pitch: float = 1.0, phase: float = 0.0) -> np.ndarray:
    """The feedforward force at every control tick [N].

    Args:
        setpoint: the setpoint at the ticks (arrays ``position``, ``velocity``, ``acceleration`` ...).
        plant: the plant's parameters (``plant.mass``, ...); this function takes its gains from the params.
        kfa: acceleration gain, the mass [kg].
        kfv: viscous gain [N s/m].
        kfc: Coulomb level [N].
        smoothing: the speed over which the Coulomb term rises, tanh(v / smoothing) [m/s].
        ripple, pitch, phase: the cogging force to cancel, ripple sin(2 pi x / pitch + phase) [N, m, rad].
    """
    if smoothing <= 0 or pitch <= 0:
        raise ValueError(f"smoothing and pitch must be > 0, got {smoothing!r} and {pitch!r}")
    v = setpoint.velocity
    return (kfa * setpoint.acceleration + kfv * v + kfc * np.tanh(v / smoothing)
            - ripple * np.sin(2 * np.pi * setpoint.position / pitch + phase))
