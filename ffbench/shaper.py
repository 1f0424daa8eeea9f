"""Command shaping: impulse sequences that cancel a mode, and setpoints convolved with them.

Closed forms, for a mode of natural frequency f [Hz] and damping ratio zeta,
damped period Td = 1 / (f sqrt(1 - zeta^2)), K = exp(-zeta pi / sqrt(1 - zeta^2)):
- zv (Singer & Seering 1990): [1, K] / (1 + K) at 0, Td/2.
- zvd: [1, 2K, K^2] / (1 + K)^2 at 0, Td/2, Td.
- mzv: three impulses a third of the damped period apart whose damped
  phasors (at 0, 120 and 240 degrees) cancel: [1, K^(2/3), K^(4/3)], normalised,
  at 0, Td/3, 2 Td/3. Shorter than zvd, more robust than zv.
- ei (extra-insensitive, Singhose, Seering & Singer): three impulses at 0,
  about Td/2 and Td that leave at most `tolerance` of the vibration at the
  design frequency and are flat around it. Undamped: [(1+V)/4, (1-V)/2, (1+V)/4];
  damped: Singhose's published curve fits in V and zeta.
- 2hump_ei (two-hump EI, Singhose et al. 1997, V = 5 %): four impulses at
  about 0, Td/2, Td, 3Td/2, zero vibration at the design frequency and two
  humps of V around it; undamped closed form with
  X = (V^2 (sqrt(1 - V^2) + 1))^(1/3): A1 = A4 = (3X^2 + 2X + 3V^2) / (16 X),
  A2 = A3 = 1/2 - A1; damped: Singhose's curve fits (accurate for zeta <= 0.3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .setpoint import DERIVATIVES, Samples, Setpoint

KINDS = ("zv", "zvd", "mzv", "ei", "2hump_ei")


@dataclass(frozen=True)
class Impulses:
    """A shaper: amplitudes (summing to 1) at times [s]."""

    amplitudes: np.ndarray
    times: np.ndarray

    @property
    def duration(self) -> float:
        """The move-time penalty: the time of the last impulse [s]."""
        return float(self.times[-1])


def _normalised(a, t) -> Impulses:
    a = np.asarray(a, dtype=float)
    return Impulses(a / a.sum(), np.asarray(t, dtype=float))


# Singhose's curve fits: each coefficient is a polynomial in zeta (constant term first).
_TWO_HUMP_TIMES = ((0.0, 0.0, 0.0, 0.0), (0.49890, 0.16270, -0.54262, 6.16180), (0.99748, 0.18382, -1.58270, 8.17120), (1.49920, -0.09297, -0.28338, 1.85710))
_TWO_HUMP_AMPS = ((0.16054, 0.76699, 2.26560, -1.22750), (0.33911, 0.45081, -2.58080, 1.73650), (0.34089, -0.61533, -0.68765, 0.42261), (0.15997, -0.60246, 1.00280, -0.93145))


def _poly(coefs, x: float) -> float:
    return sum(c * x**i for i, c in enumerate(coefs))


def impulses(kind: str, frequency: float, damping: float, tolerance: float = 0.05) -> Impulses:
    """The impulses of a shaper for a mode of `frequency` [Hz] and `damping` (ratio < 1)."""
    z = damping
    if not 0 <= z < 1:
        raise ValueError(f"damping ratio {z} must be in [0, 1) for a shaper")
    root = math.sqrt(1 - z * z)
    td = 1.0 / (frequency * root)
    K = math.exp(-z * math.pi / root)
    if kind == "zv":
        return _normalised([1, K], [0, td / 2])
    if kind == "zvd":
        return _normalised([1, 2 * K, K * K], [0, td / 2, td])
    if kind == "mzv":
        k3 = K ** (2 / 3)
        return _normalised([1, k3, k3 * k3], [0, td / 3, 2 * td / 3])
    if kind == "ei":
        V = tolerance
        if z == 0:
            return _normalised([(1 + V) / 4, (1 - V) / 2, (1 + V) / 4], [0, td / 2, td])
        a1 = 0.24968 + 0.24961 * V + (0.80008 + 1.23328 * V) * z + (0.49599 + 3.17316 * V) * z * z
        a3 = 0.25149 + 0.21474 * V + (-0.83249 + 1.41498 * V) * z + (0.85181 - 4.90094 * V) * z * z
        t2 = 0.4999 + (0.46159 + 8.57843 * V) * V * z + (4.26169 - 108.644 * V) * V * z * z + (1.75601 + 336.989 * V) * V * z**3
        return _normalised([a1, 1 - a1 - a3, a3], [0, t2 * td, td])
    if kind == "2hump_ei":
        if z == 0:
            V = 0.05
            X = (V * V * (math.sqrt(1 - V * V) + 1)) ** (1 / 3)
            a1 = (3 * X * X + 2 * X + 3 * V * V) / (16 * X)
            return _normalised([a1, 0.5 - a1, 0.5 - a1, a1], [0, td / 2, td, 1.5 * td])
        period = 1.0 / frequency  # the fits are in undamped periods
        return _normalised([_poly(c, z) for c in _TWO_HUMP_AMPS], [_poly(c, z) * period for c in _TWO_HUMP_TIMES])
    raise ValueError(f"unknown shaper {kind!r}")


def residual_vibration(imp: Impulses, frequency: float, damping: float) -> float:
    """The vibration a shaper leaves on a mode, relative to one unit impulse (Singer & Seering)."""
    w = 2 * math.pi * frequency
    wd = w * math.sqrt(1 - damping**2)
    decay = np.exp(damping * w * (imp.times - imp.times[-1]))
    c = np.sum(imp.amplitudes * decay * np.cos(wd * imp.times))
    s = np.sum(imp.amplitudes * decay * np.sin(wd * imp.times))
    return float(math.hypot(c, s))


@dataclass(frozen=True)
class Shaped:
    """A setpoint convolved with a shaper's impulses (its derivatives too)."""

    base: Setpoint
    impulses: Impulses

    @property
    def end(self) -> float:
        return self.base.end + self.impulses.duration

    def sample(self, t: np.ndarray) -> Samples:
        t = np.asarray(t, dtype=float)
        parts = [(a, self.base.sample(t - ti)) for a, ti in zip(self.impulses.amplitudes, self.impulses.times)]
        return Samples(t=t, **{f: sum(a * np.asarray(getattr(x, f), dtype=float) for a, x in parts) for f in DERIVATIVES})
