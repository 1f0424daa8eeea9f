"""Setpoints: position and its derivatives as functions of time.

Point-to-point moves are piecewise polynomials with a constant highest
derivative per segment (`Piecewise`): orders 2 and 3 take their segments from
ruckig's offline profile (exact jerk per phase), order 1 is a constant-velocity
ramp, order 0 a step. A cosine path is analytic (`Cosine`). Both sample
vectorised at any times, so the feedforward can look ahead between ticks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from ruckig import InputParameter, Result, Ruckig, Trajectory as RuckigTrajectory

from .errors import InputError
from .scenario import Scenario, Trajectory

DERIVATIVES = ("position", "velocity", "acceleration", "jerk", "snap")


@dataclass(frozen=True)
class Samples:
    """A setpoint sampled at times ``t`` [s]: position [m] and derivatives up to snap [m/s^4]."""

    t: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    jerk: np.ndarray
    snap: np.ndarray


class Setpoint(Protocol):
    """Anything that samples a setpoint at given times."""

    #: time at which the setpoint comes to rest for good [s] (inf: never).
    end: float

    def sample(self, t: np.ndarray) -> Samples: ...


@dataclass(frozen=True)
class Piecewise:
    """A piecewise polynomial: segment i starts at ``t0[i]`` in state ``state[i]``.

    ``state[i] = (p, v, a, j, s)`` at the start of the segment; the snap ``s``
    is constant over it. Before the first segment the setpoint rests at the
    first segment's position; the last segment lasts for ever. States may jump
    between segments (a step, a velocity jump): sampling is right-continuous.
    """

    t0: np.ndarray
    state: np.ndarray
    end: float

    def sample(self, t: np.ndarray) -> Samples:
        t = np.asarray(t, dtype=float)
        i = np.clip(np.searchsorted(self.t0, t, side="right") - 1, 0, len(self.t0) - 1)
        h = np.maximum(t - self.t0[i], 0.0)
        p, v, a, j, s = (self.state[i, n] for n in range(5))
        return Samples(
            t=t,
            position=p + h * (v + h * (a / 2 + h * (j / 6 + h * s / 24))),
            velocity=v + h * (a + h * (j / 2 + h * s / 6)),
            acceleration=a + h * (j + h * s / 2),
            jerk=j + h * s,
            snap=s,
        )


@dataclass(frozen=True)
class Cosine:
    """r(t) = amplitude (1 - cos(w (t - start))) for t >= start, at rest (0) before."""

    amplitude: float
    frequency: float
    start: float
    end: float = math.inf

    def sample(self, t: np.ndarray) -> Samples:
        t = np.asarray(t, dtype=float)
        w = 2 * math.pi * self.frequency
        on = t >= self.start
        phase = w * (t - self.start)
        c, s = np.cos(phase) * on, np.sin(phase) * on
        amp = self.amplitude
        return Samples(
            t=t,
            position=amp * (on - c),
            velocity=amp * w * s,
            acceleration=amp * w**2 * c,
            jerk=-amp * w**3 * s,
            snap=-amp * w**4 * c,
        )


# -- point-to-point moves ---------------------------------------------------------


def _ruckig_segments(tr: Trajectory, source: str) -> tuple[list[float], list[list[float]]]:
    """Phase start times and states of a ruckig profile from rest to rest over `tr.distance`."""
    inp = InputParameter(1)
    inp.current_position = [0.0]
    inp.target_position = [tr.distance]
    inp.max_velocity = [tr.max_velocity]
    inp.max_acceleration = [tr.max_acceleration]
    inp.max_jerk = [tr.max_jerk if tr.order == 3 else math.inf]
    traj = RuckigTrajectory(1)
    result = Ruckig(1).calculate(inp, traj)
    if result != Result.Working:
        raise InputError(source, "trajectory", f"ruckig cannot plan this move ({result})")
    prof = traj.profiles[0][0]
    times, states, t = [], [], 0.0
    for k in range(7):
        if prof.t[k] > 0:
            times.append(t)
            states.append([prof.p[k], prof.v[k], prof.a[k], prof.j[k], 0.0])
            t += prof.t[k]
    times.append(t)
    states.append([tr.distance, 0.0, 0.0, 0.0, 0.0])
    return times, states


def _single_move(tr: Trajectory, source: str) -> tuple[list[float], list[list[float]]]:
    """Segments of one move from 0 to `tr.distance`, starting at time 0."""
    if tr.order == 0:
        return [0.0], [[tr.distance, 0, 0, 0, 0]]
    if tr.order == 1:
        v = math.copysign(tr.max_velocity, tr.distance)
        return [0.0, abs(tr.distance) / tr.max_velocity], [[0, v, 0, 0, 0], [tr.distance, 0, 0, 0, 0]]
    return _ruckig_segments(tr, source)


def point_to_point(tr: Trajectory, source: str = "<dict>") -> Piecewise:
    """The move of `tr` (order 0-3), optionally there and back with a pause."""
    times, states = _single_move(tr, source)
    move_time = times[-1]
    t0 = [tr.start + t for t in times]
    st = [list(map(float, s)) for s in states]
    if tr.back_and_forth:
        back = tr.start + move_time + tr.pause
        t0 = t0 + [back + t for t in times]
        st = st + [[tr.distance - s[0], *(-x for x in s[1:])] for s in states]
    # The rest state before the move.
    t0 = [min(0.0, tr.start) - 1.0] + t0
    st = [[0.0, 0, 0, 0, 0]] + st
    end = t0[-1]
    return Piecewise(t0=np.array(t0), state=np.array(st, dtype=float), end=end)


def build(scenario: Scenario) -> Setpoint:
    """The setpoint of a scenario."""
    tr = scenario.trajectory
    if tr.kind == "cosine":
        return Cosine(tr.amplitude, tr.frequency, tr.start)
    return point_to_point(tr, scenario.source)


def phases(sp: Samples) -> np.ndarray:
    """The motion phase of each sample, as an index into `ffbench.trace.PHASES`.

    at rest (0): no velocity and no acceleration; accelerating (1): speed rising
    (including starting from rest); constant velocity (2); decelerating (3):
    speed falling. Thresholds are 1e-9 of the profile's peak velocity and
    acceleration, so rounding inside a phase does not flip it.
    """
    v, a = sp.velocity, sp.acceleration
    eps_v = 1e-9 * max(float(np.max(np.abs(v), initial=0.0)), 1e-12)
    eps_a = 1e-9 * max(float(np.max(np.abs(a), initial=0.0)), 1e-12)
    moving = np.abs(v) > eps_v
    pushing = np.abs(a) > eps_a
    out = np.zeros(len(v), dtype=np.int8)
    out[pushing & ((a * v > 0) | ~moving)] = 1
    out[moving & ~pushing] = 2
    out[moving & pushing & (a * v < 0)] = 3
    return out
