"""Disturbance forces (`[[disturbance]]`): what acts on the masses besides the actuator.

Open-loop kinds are computed for the whole run before it starts, like the
setpoint: "step" (``force`` from ``start`` on), "sine" (``force sin(2 pi
frequency (t - start) + phase)``), "noise" (white, standard deviation
``force``, held over each control period, seeded). "ripple" depends on the
position of the mass it acts on, ``force sin(2 pi x / pitch + phase)`` (motor
force ripple, cogging): the loop evaluates it at each tick and holds it over
the period, like the actuator's force.

A `measured` disturbance is one a sensor reports: the feedforward subtracts
it at the same tick (through the same delay line as every command). On the
actuated mass that cancels it up to the sampling. On the load behind a
spring (``on = "b"``) the force on A cancels the pair's net force, and with
feedback on A its reference moves by -d/k (the spring's static inverse, with
the design model's stiffness), so that B comes back to the setpoint once the
spring has taken the load; what remains is the transient, which would need
the spring's full (dynamic) inverse.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .errors import InputError
from .loop import Ripple
from .scenario import Scenario


@dataclass(frozen=True)
class Forces:
    """The disturbances of a run at the ticks.

    Attributes:
        on_a, on_b: open-loop forces on A and on B [N] (None where none act).
        ripples: the position-dependent ones, for the loop.
        compensation: minus the measured open-loop forces, the feedforward part ``ff_disturbance`` [N].
        measured_on_b: the measured open-loop forces on B [N] (for the spring's static inverse).
    """

    on_a: np.ndarray | None
    on_b: np.ndarray | None
    ripples: tuple[Ripple, ...]
    compensation: np.ndarray
    measured_on_b: np.ndarray

    @property
    def any(self) -> bool:
        return self.on_a is not None or self.on_b is not None or bool(self.ripples)


def forces(s: Scenario, t: np.ndarray, two_mass: bool) -> Forces:
    """The scenario's disturbances at the ticks `t` [s]."""
    n = len(t)
    on = {"a": None, "b": None}
    compensation = np.zeros(n)
    measured_b = np.zeros(n)
    ripples = []
    for i, dist in enumerate(s.disturbance):
        if dist.on == "b" and not two_mass:
            raise InputError(s.source, f"disturbance[{i}].on", "'b' needs a two_mass plant; a sliding_mass has one mass")
        if dist.kind == "ripple":
            ripples.append(Ripple(dist.force, 2 * math.pi / dist.pitch, dist.phase, dist.on == "b", dist.measured, dist.start))
            continue
        active = t >= dist.start
        if dist.kind == "step":
            f = dist.force * active
        elif dist.kind == "sine":
            f = dist.force * np.sin(2 * math.pi * dist.frequency * (t - dist.start) + dist.phase) * active
        else:  # noise
            f = np.random.default_rng(dist.seed).normal(0.0, dist.force, n) * active
        on[dist.on] = f if on[dist.on] is None else on[dist.on] + f
        if dist.measured:
            compensation -= f
            if dist.on == "b":
                measured_b += f
    return Forces(on["a"], on["b"], tuple(ripples), compensation, measured_b)
