"""Where a measured FRF is not the linear plant's: friction, disagreement with the model, low coherence."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..scenario import Scenario
from .excitation import Excitation, Frf
from .sampled import Controller, Margins, SampledPlant


#
# A measured FRF is the loop's only where the loop is linear at the excitation's level. Four checks, each a
# `Caveat` with its cause and remedy:
#
# friction: Coulomb friction Fc at the driven joint acts, on a velocity that is close to Gaussian (many lines
#   with random phases), like a viscous damping b = sqrt(2 / pi) Fc / sigma_v (statistical linearisation,
#   Booton 1954, Caughey 1963: the gain that minimises the mean-square error of Fc sign(v) ~ b v). sigma_v is
#   the rms velocity the excitation drives through the model's closed loop with b added (u_plant = u - b v),
#   so b is a fixed point, solved on the excited lines; none exists when the excitation's rms is below
#   sqrt(2 / pi) Fc (the joint sticks). b scales the open loop by 1 / (1 + b Pv) (Pv the plant's force to
#   driven-velocity response): the caveat holds when |b Pv / (1 + b Pv)| exceeds `FRICTION_TOLERANCE` at the
#   model's gain crossovers. The suggested amplitude is the one whose fixed point meets the tolerance.
# model: the measured open loop against the model's over the lines within a factor `NEAR` of the model's gain
#   crossovers, median relative difference above `MODEL_TOLERANCE`.
# coherence: below `COHERENCE_FLOOR` at a line next to where a measured margin is read.
# saturation: the force reached controller.force_limit; the suggested amplitude keeps the peak below it.

#: The Coulomb friction's equivalent damping may change the model's open loop at its gain crossover by this fraction.
FRICTION_TOLERANCE = 0.05

#: The measured open loop may differ from the model's by this fraction (median over the lines near its crossover).
MODEL_TOLERANCE = 0.1

#: Lines within this factor of a crossover are "near" it.
NEAR = 1.5

#: Below this coherence a line's FRF is not trusted where a margin is read.
COHERENCE_FLOOR = 0.9

#: sqrt(2 / pi): E[v sign(v)] / E[v^2] x sigma for a Gaussian v.
GAUSSIAN_SIGN = math.sqrt(2.0 / math.pi)


@dataclass(frozen=True)
class Caveat:
    """Why a measured FRF is not the linear loop's, and the remedy.

    Attributes:
        cause: "friction", "saturation", "model" (the measurement contradicts the model) or "coherence".
        message: one sentence with the numbers and the remedy.
        suggested_amplitude: an excitation rms [N] that removes the cause (None: no amplitude does).
        value: the figure judged: friction's change of L at the crossover, the saturated fraction of ticks, the
            median relative difference from the model, or the lowest coherence at a margin's line.
        frequency_hz: where it was judged [Hz] (None for saturation).
    """

    cause: str
    message: str
    suggested_amplitude: float | None = None
    value: float | None = None
    frequency_hz: float | None = None

    def to_json(self) -> dict[str, Any]:
        return dict(self.__dict__)


def _round(x: float, up: bool) -> float:
    """x rounded up (or down) to two significant figures: a suggested amplitude on the safe side of what it must clear."""
    q = 10 ** (math.floor(math.log10(x)) - 1)
    return float(f"{(math.ceil(x / q - 1e-9) if up else math.floor(x / q + 1e-9)) * q:.12g}")


def _friction_loop(plant: SampledPlant, ctrl: Controller, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The model's open loop L and the plant's force to driven-velocity response Pv (no delay: friction acts on the joint)."""
    x, _ = plant._resolvent(f)
    return ctrl.open_loop(plant, f), x @ (plant.velocity if plant.drive is None else plant.drive)


def velocity_rms(plant: SampledPlant, ctrl: Controller, f: np.ndarray, damping: float, power: np.ndarray | None = None) -> float:
    """RMS of the driven joint's velocity [m/s] per N rms of an excitation on lines f, with `damping` [N s/m] added.

    Args:
        power: the excitation's share of its power at each line (None: flat).
    """
    L, pv = _friction_loop(plant, ctrl, f)
    friction = 1.0 + damping * pv
    v2 = np.abs(pv / friction / (1.0 + L / friction)) ** 2
    return float(np.sqrt(np.mean(v2) if power is None else np.sum(power * v2) / np.sum(power)))


def equivalent_damping(plant: SampledPlant, ctrl: Controller, f: np.ndarray, amplitude: float, coulomb: float,
                       power: np.ndarray | None = None) -> float:
    """The viscous damping [N s/m] that Coulomb friction `coulomb` [N] acts as under an excitation of `amplitude` N rms (inf: it sticks)."""
    from scipy.optimize import brentq

    if amplitude <= GAUSSIAN_SIGN * coulomb:
        return math.inf
    gap = lambda lb: math.exp(lb) * amplitude * velocity_rms(plant, ctrl, f, math.exp(lb), power) - GAUSSIAN_SIGN * coulomb  # noqa: E731
    lo, hi = math.log(1e-12 * coulomb / amplitude + 1e-300), math.log(1e12)
    if gap(lo) >= 0:
        return 0.0
    return math.exp(brentq(gap, lo, hi, xtol=1e-10)) if gap(hi) > 0 else math.inf


def friction_caveat(plant: SampledPlant, ctrl: Controller, f: np.ndarray, amplitude: float, coulomb: float,
                    crossovers: list[float], unit: str = "N", power: np.ndarray | None = None) -> Caveat | None:
    """The friction check of the linearity section, or None when the friction is negligible at this amplitude."""
    from scipy.optimize import brentq

    if not coulomb > 0 or not crossovers:
        return None
    _, pv = _friction_loop(plant, ctrl, np.asarray(crossovers, dtype=float))
    change = lambda b: float(np.max(np.abs(b * pv / (1.0 + b * pv))))  # noqa: E731
    b = equivalent_damping(plant, ctrl, f, amplitude, coulomb, power)
    if math.isfinite(b) and change(b) <= FRICTION_TOLERANCE:
        return None
    allowed = math.exp(brentq(lambda lb: change(math.exp(lb)) - FRICTION_TOLERANCE, -60.0, 60.0, xtol=1e-10))
    suggested = _round(GAUSSIAN_SIGN * coulomb / (allowed * velocity_rms(plant, ctrl, f, allowed, power)), up=True)
    where = crossovers[int(np.argmax(np.abs(pv)))]
    speed = "N m s/rad" if unit == "N m" else "N s/m"
    what = ("the excitation's rms is below sqrt(2/pi) x the friction, so the joint mostly sticks" if not math.isfinite(b) else
            f"it acts as a damping of {b:.3g} {speed} (statistical linearisation), which changes the open loop at the model's "
            f"crossover ({where:.4g} Hz) by {100 * change(b):.0f} %")
    return Caveat("friction", f"Coulomb friction of {coulomb:g} {unit} against an excitation of {amplitude:g} {unit} rms: {what}; "
                  f"--amplitude {suggested:g} keeps it below {100 * FRICTION_TOLERANCE:g} %", suggested,
                  change(b) if math.isfinite(b) else math.inf, float(where))


def caveats(s: Scenario, ex: Excitation, frf: Frf, measured: Margins, model_m: Margins | None, model: SampledPlant,
            ctrl: Controller | None, coulomb: float, trace: Any, unit: str = "N", limit: float | None = None) -> tuple[Caveat, ...]:
    """Every reason the measurement is not the linear loop's (see the linearity section).

    Args:
        coulomb: the Coulomb level at the driven joint [N or N m].
        trace: the measurement's trace, or the channel's columns under the base names "force" and "force_command" (for saturation).
        unit: the force's unit.
        limit: the channel's force limit (None: controller.force_limit).
    """
    out = []
    f, L = frf.frequency_hz, frf.responses["open_loop"]
    amplitude = ex.options.amplitude
    crossovers = [] if model_m is None else sorted({q for q in (model_m.bandwidth_hz, model_m.gain_crossover_hz) if q is not None})
    if ctrl is not None:
        power = None  # flat: the multisine's lines, the noise's Welch bins
        if ex.options.kind == "sweep":
            power = np.abs(np.fft.rfft(ex.force[ex.blocks[0]: ex.blocks[0] + ex.samples])[ex.lines]) ** 2
        c = friction_caveat(model, ctrl, f, amplitude, coulomb, crossovers, unit, power)
        if c is not None:
            out.append(c)
        near = np.zeros(len(f), dtype=bool)
        for q in crossovers:
            near |= (f >= q / NEAR) & (f <= q * NEAR)
        if np.any(near):
            with np.errstate(divide="ignore", invalid="ignore"):
                dev = float(np.nanmedian(np.abs(L[near] / frf.model["open_loop"][near] - 1.0)))
            if not dev <= MODEL_TOLERANCE:
                out.append(Caveat("model", f"the measured open loop differs from the model's by {100 * dev:.0f} % (median) around its crossover "
                                  f"({', '.join(f'{q:.4g}' for q in crossovers)} Hz): the loop is not linear at this amplitude, or the model is not "
                                  "the plant", None, dev, crossovers[0]))
    read = [q for q in (measured.gain_crossover_hz, measured.phase_crossover_hz, measured.modulus_frequency_hz) if q is not None]
    low = [(float(np.min(frf.coherence[max(0, i - 1): i + 1])), q) for q in read for i in [int(np.searchsorted(f, q).clip(1, len(f) - 1))]]
    low = [(c, q) for c, q in low if c < COHERENCE_FLOOR]
    if low:
        c, q = min(low)
        out.append(Caveat("coherence", f"the coherence is {c:.3g} (below {COHERENCE_FLOOR:g}) where a measured margin is read ({q:.4g} Hz): "
                          "the response there is not the excitation's alone (nonlinearity across the realisations, or noise)", None, c, q))
    limit = s.controller.force_limit if limit is None else limit
    if math.isfinite(limit) and "force" in trace:
        sat = float(np.mean(np.abs(trace["force"]) >= limit * (1 - 1e-12)))
        if sat > 0:
            keep = _round(0.9 * amplitude * limit / float(np.max(np.abs(trace["force_command"]))), up=False)
            clash = next((c.suggested_amplitude for c in out if c.cause == "friction" and c.suggested_amplitude > keep), None)
            out.append(Caveat("saturation", f"the force is at its limit ({limit:g} {unit}) in {100 * sat:.3g} % of the ticks: "
                              f"--amplitude {keep:g} keeps the peak command below it" + ("" if clash is None else
                              f", below the {clash:g} the friction needs: no amplitude measures the linear loop here"), keep, sat, None))
    return tuple(out)
