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

from ..errors import InputError
from ..sim.loop import Ripple
from ..plant import KINDS
from ..scenario import Scenario


@dataclass(frozen=True)
class Forces:
    """The disturbances of a run at the ticks: (ticks, N) arrays, one column per channel.

    Attributes:
        on_a, on_b: open-loop forces on each channel's driven joint A and its load B [N] (None where none act).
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


def target(s: Scenario, i: int, plant) -> tuple[int, bool]:
    """Where disturbance i acts: (the channel, on its load joint B). `on` is "a", "b" (a two-body plant's load) or a joint's name."""
    on = s.disturbance[i].on
    if on == "b":
        if not plant.two_mass:
            raise InputError(s.source, f"disturbance[{i}].on", "'b' needs a two_mass or two_inertia plant (a load behind a spring)")
        return 0, True
    if on == "a":
        return 0, False
    if on in plant.joints:
        return plant.joints.index(on), False
    if plant.two_mass and on == KINDS[plant.kind][1]:  # the load joint by its name (slide_b, hinge_b)
        return 0, True
    names = ['"a"'] + (['"b"'] if plant.two_mass else []) + [f'"{j}"' for j in plant.joints if j not in ("a", "b")] \
        + ([f'"{KINDS[plant.kind][1]}"'] if plant.two_mass else [])
    raise InputError(s.source, f"disturbance[{i}].on", f"{on!r} is not a joint of this plant: {', '.join(names[:-1])} or {names[-1]}" if len(names) > 1
                     else f"{on!r} is not a joint of this plant: {names[0]}")


def forces(s: Scenario, t: np.ndarray, plant) -> Forces:
    """The scenario's disturbances at the ticks `t` [s], on the plant's channels."""
    n, nc = len(t), plant.n
    on = {False: None, True: None}
    compensation = np.zeros((n, nc))
    measured_b = np.zeros((n, nc))
    ripples = []
    for i, dist in enumerate(s.disturbance):
        j, on_b = target(s, i, plant)
        if dist.kind == "ripple":
            ripples.append(Ripple(dist.force, 2 * math.pi / dist.pitch, dist.phase, on_b, dist.measured, dist.start, j))
            continue
        active = t >= dist.start
        if dist.kind == "step":
            f = dist.force * active
        elif dist.kind == "sine":
            f = dist.force * np.sin(2 * math.pi * dist.frequency * (t - dist.start) + dist.phase) * active
        else:  # noise
            f = np.random.default_rng(dist.seed).normal(0.0, dist.force, n) * active
        if on[on_b] is None:
            on[on_b] = np.zeros((n, nc))
        on[on_b][:, j] += f
        if dist.measured:
            compensation[:, j] -= f
            if on_b:
                measured_b[:, j] += f
    return Forces(on[False], on[True], tuple(ripples), compensation, measured_b)
