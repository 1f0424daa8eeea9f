"""Command shaping: impulse sequences that cancel a mode, and setpoints convolved with them.

The shapers as the field knows them, for a mode of natural frequency f [Hz]
and damping ratio zeta, with the damped period Td = 1 / (f sqrt(1 - zeta^2))
and K = exp(-zeta pi / sqrt(1 - zeta^2)); every set of amplitudes is
normalised to sum to 1:

- zv (Singer & Seering 1990): [1, K] at 0, Td/2. Zero vibration at f.
- zvd (Singer & Seering 1990): [1, 2K, K^2] at 0, Td/2, Td. Zero vibration
  and zero slope at f.
- mzv: no literature definition; the de facto one is Klipper's
  (klippy/extras/shaper_defs.py, also RepRapFirmware's AxisShaper.cpp, which
  takes it from Klipper): [1 - 1/sqrt(2), (sqrt(2) - 1) Km, (1 - 1/sqrt(2)) Km^2]
  at 0, 3/8 Td, 3/4 Td, Km = exp(-0.75 zeta pi / sqrt(1 - zeta^2)). Zero
  vibration at f (its second zero at 5/3 f), 3/4 of zvd's duration.
- ei (extra-insensitive, Singhose, Seering & Singer 1994), tolerance V: three
  impulses that leave V of the vibration at f, where the curve peaks, with
  zeros on either side. Undamped, exactly: [(1+V)/4, (1-V)/2, (1+V)/4] at
  0, Td/2, Td. Damped: Singhose's curve fits in zeta and V,
  A1 = 0.24968 + 0.24961 V + (0.80008 + 1.23328 V) zeta + (0.49599 + 3.17316 V) zeta^2,
  A3 = 0.25149 + 0.21474 V + (-0.83249 + 1.41498 V) zeta + (0.85181 - 4.90094 V) zeta^2,
  A2 = 1 - A1 - A3, at 0, t2 Td, Td with t2 = 0.4999 + (0.46159 + 8.57843 V) V zeta
  + (4.26169 - 108.644 V) V zeta^2 + (1.75601 + 336.989 V) V zeta^3.
- 2hump_ei (Singhose, Porter, Tuttle & Singer 1997), V = 5 %: four impulses,
  zero vibration at f between two humps of height V. Undamped, exactly:
  X = (V^2 (sqrt(1 - V^2) + 1))^(1/3), A1 = A4 = (3X^2 + 2X + 3V^2) / (16X),
  A2 = A3 = 1/2 - A1, at 0, T/2, T, 3T/2 (T = 1/f).
- 3hump_ei (the same paper), V = 5 %: five impulses, three humps of height V,
  the middle one at f. Undamped, exactly: A1 = A5 = (1 + 3V + 2 sqrt(2V(V+1))) / 16,
  A2 = A4 = (1 - V) / 4, A3 = 1 - 2 (A1 + A2), at 0, T/2, T, 3T/2, 2T.
- Damped 2hump_ei and 3hump_ei: Singhose's curve fits, each amplitude and
  each time (in undamped periods 1/f) a cubic in zeta (`_HUMP_FITS`).

Which definitions, and why. The damped ei, 2hump_ei and 3hump_ei above are
the published curve fits exactly as Klipper has used them since September
2025 (before that it scaled the undamped solutions by powers of K, which,
damped, fills in the zeros beside the humps: to 0.7 % for ei and 1.6 % for
2hump_ei at zeta = 0.1) and, for the two multi-hump shapers, as
RepRapFirmware uses them (it scales their times by the damped period
instead of 1/f, which puts 2hump_ei's zero 2 % below f at zeta = 0.2; the
undamped period is the one that cancels the mode). At zeta = 0 exactly the
fits are not used but the exact undamped solutions they approximate: the
fits, evaluated at zeta = 0 as Klipper does, leave 0.32 % at f instead of 0
(2hump_ei) and humps of 4.88-5.37 % instead of 5 %, and are off the exact
amplitudes by up to 1.3e-3. So a shaper for zeta = 0 is the textbook one and
one for zeta > 0 is Klipper's, to its last digit.

Where the fits hold: they were fitted over a damping range and, for ei, small
tolerances, and `MAX_DAMPING` holds Klipper's limits (ei 0.4, 2hump_ei 0.3,
3hump_ei 0.2). Measured here at V = 5 % within those limits: ei leaves
4.6-5.1 % at f, 2hump_ei at most 0.15 % with humps of 4.8-5.1 %, 3hump_ei
humps of 4.1-5.6 % (4.9-5.1 % at zeta 0.05). Damped ei fits with
tolerances above `MAX_DAMPED_EI_TOLERANCE` (0.1) drift (at V = 0.2 and
zeta = 0.4 the zeros beside the hump rise to 10 %): refused.

Not kept: the earlier ffbench "mzv" (three impulses Td/3 apart with equal
damped phasors) is in no literature or firmware, and buys less robustness per
second of delay than either neighbour: undamped, it keeps the vibration below
5 % over a frequency band 8.3 % wide for 2/3 Td (12.4 % per Td), zv 6.4 % for
1/2 Td (12.7 %), mzv 10.3 % for 3/4 Td (13.8 %).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from .setpoint import DERIVATIVES, Samples, Setpoint

KINDS = ("zv", "zvd", "mzv", "ei", "2hump_ei", "3hump_ei")

#: The damping ratio up to which each shaper's definition holds (the curve fits' range; Klipper's limits).
MAX_DAMPING = {"zv": 1.0, "zvd": 1.0, "mzv": 1.0, "ei": 0.4, "2hump_ei": 0.3, "3hump_ei": 0.2}

#: The largest ei tolerance for which the damped curve fits hold.
MAX_DAMPED_EI_TOLERANCE = 0.1

#: The vibration the multi-hump shapers allow at their humps (their fits are for this value only).
HUMP_TOLERANCE = 0.05


@dataclass(frozen=True)
class Impulses:
    """A shaper: amplitudes (summing to 1) at times [s], and the mode it was designed for.

    Attributes:
        amplitudes: the impulses' amplitudes, summing to 1.
        times: their times [s], the first at 0.
        kind: the shaper ("zv", "zvd", ...).
        frequency: the design mode's natural frequency [Hz].
        damping: the design mode's damping ratio.
    """

    amplitudes: np.ndarray
    times: np.ndarray
    kind: str = ""
    frequency: float = math.nan
    damping: float = math.nan

    @property
    def duration(self) -> float:
        """The move-time penalty: the time of the last impulse [s]."""
        return float(self.times[-1])

    def to_json(self) -> dict[str, Any]:
        """The layout of the `shaper` key of ``ffbench run --json``."""
        return {"kind": self.kind, "frequency": self.frequency, "damping": self.damping,
                "times": [float(t) for t in self.times], "amplitudes": [float(a) for a in self.amplitudes]}


# Singhose's curve fits: (times in undamped periods, amplitudes), each a cubic in zeta, constant term first.
_HUMP_FITS = {
    "2hump_ei": (
        ((0.0, 0.0, 0.0, 0.0), (0.49890, 0.16270, -0.54262, 6.16180), (0.99748, 0.18382, -1.58270, 8.17120), (1.49920, -0.09297, -0.28338, 1.85710)),
        ((0.16054, 0.76699, 2.26560, -1.22750), (0.33911, 0.45081, -2.58080, 1.73650), (0.34089, -0.61533, -0.68765, 0.42261), (0.15997, -0.60246, 1.00280, -0.93145)),
    ),
    "3hump_ei": (
        ((0.0, 0.0, 0.0, 0.0), (0.49974, 0.23834, 0.44559, 12.4720), (0.99849, 0.29808, -2.36460, 23.3990), (1.49870, 0.10306, -2.01390, 17.0320), (1.99960, -0.28231, 0.61536, 5.40450)),
        ((0.11275, 0.76632, 3.29160, -1.44380), (0.23698, 0.61164, -2.57850, 4.85220), (0.30008, -0.19062, -2.14560, 0.13744), (0.23775, -0.73297, 0.46885, -2.08650), (0.11244, -0.45439, 0.96382, -1.46000)),
    ),
}


def _poly(coefs, x: float) -> float:
    return sum(c * x**i for i, c in enumerate(coefs))


def _amplitudes_and_times(kind: str, frequency: float, z: float, V: float) -> tuple[list[float], list[float]]:
    root = math.sqrt(1 - z * z)
    td = 1.0 / (frequency * root)
    K = math.exp(-z * math.pi / root)
    if kind == "zv":
        return [1, K], [0, td / 2]
    if kind == "zvd":
        return [1, 2 * K, K * K], [0, td / 2, td]
    if kind == "mzv":
        km = math.exp(-0.75 * z * math.pi / root)
        a = 1 - 1 / math.sqrt(2)
        return [a, (math.sqrt(2) - 1) * km, a * km * km], [0, 0.375 * td, 0.75 * td]
    if kind == "ei":
        if z == 0:
            return [(1 + V) / 4, (1 - V) / 2, (1 + V) / 4], [0, td / 2, td]
        a1 = 0.24968 + 0.24961 * V + (0.80008 + 1.23328 * V) * z + (0.49599 + 3.17316 * V) * z * z
        a3 = 0.25149 + 0.21474 * V + (-0.83249 + 1.41498 * V) * z + (0.85181 - 4.90094 * V) * z * z
        t2 = 0.4999 + (0.46159 + 8.57843 * V) * V * z + (4.26169 - 108.644 * V) * V * z * z + (1.75601 + 336.989 * V) * V * z**3
        return [a1, 1 - a1 - a3, a3], [0, t2 * td, td]
    period = 1.0 / frequency
    V = HUMP_TOLERANCE
    if z == 0 and kind == "2hump_ei":
        X = (V * V * (math.sqrt(1 - V * V) + 1)) ** (1 / 3)
        a1 = (3 * X * X + 2 * X + 3 * V * V) / (16 * X)
        return [a1, 0.5 - a1, 0.5 - a1, a1], [0, period / 2, period, 1.5 * period]
    if z == 0 and kind == "3hump_ei":
        a1 = (1 + 3 * V + 2 * math.sqrt(2 * V * (V + 1))) / 16
        a2 = (1 - V) / 4
        return [a1, a2, 1 - 2 * (a1 + a2), a2, a1], [0, period / 2, period, 1.5 * period, 2 * period]
    if kind in _HUMP_FITS:
        times, amps = _HUMP_FITS[kind]
        return [_poly(c, z) for c in amps], [_poly(c, z) * period for c in times]
    raise ValueError(f"unknown shaper {kind!r}: one of {', '.join(KINDS)}")


def impulses(kind: str, frequency: float, damping: float, tolerance: float = 0.05) -> Impulses:
    """The impulses of a shaper for a mode of `frequency` [Hz] and `damping` (ratio).

    Args:
        kind: one of `KINDS`.
        frequency: natural frequency of the mode [Hz], > 0.
        damping: its damping ratio, from 0 up to `MAX_DAMPING[kind]` (below 1).
        tolerance: ei only: the vibration left at the design frequency, in (0, 1)
            (at most `MAX_DAMPED_EI_TOLERANCE` when damped).

    Raises:
        ValueError: for an unknown kind or a value outside those ranges.
    """
    if kind not in KINDS:
        raise ValueError(f"unknown shaper {kind!r}: one of {', '.join(KINDS)}")
    if not (math.isfinite(frequency) and frequency > 0):
        raise ValueError(f"frequency {frequency} must be finite and > 0")
    limit = MAX_DAMPING[kind]
    if not (0 <= damping < 1 and damping <= limit):
        raise ValueError(f"damping ratio {damping} must be in [0, {limit:g}{')' if limit == 1 else ']'} for {kind}")
    if kind == "ei":
        if not 0 < tolerance < 1:
            raise ValueError(f"tolerance {tolerance} must be in (0, 1)")
        if damping > 0 and tolerance > MAX_DAMPED_EI_TOLERANCE:
            raise ValueError(f"tolerance {tolerance} is above {MAX_DAMPED_EI_TOLERANCE:g}, the largest the damped ei curve fits hold for")
    a, t = _amplitudes_and_times(kind, frequency, damping, tolerance)
    a = np.asarray(a, dtype=float)
    return Impulses(a / a.sum(), np.asarray(t, dtype=float), kind, float(frequency), float(damping))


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
