"""Shaper selection in the spirit of Klipper's ``calibrate_shaper``: the mode to cancel, every shaper's cost and robustness.

The mode comes from a measured frequency response (`ffbench.analysis.frequency`): the
process sensitivity of the load (excitation to the load's position: mass B of
a two-mass plant, else the measured mass), whose poles are the closed loop's,
the ones a shaped reference excites. Around each of its largest peaks (half to twice its frequency) a
discrete transfer function of order 4 (2 below 5 lines) is fitted to the lines
(Levy's linear least squares with Sanathanan-Koerner reweighting, after the
known input delay is removed), and the least damped oscillatory pole near a
peak is the mode. Or it comes from ``modes``: the least damped oscillatory
pole of the linearised sampled closed loop (the shaper's default).

For every shaper kind (`ffbench.plan.shaper.KINDS`), designed for that mode: its
duration (the move-time penalty), its residual vibration at the mode and its
worst over a band of frequency error (+-10 % and +-20 % by default, the
mode's damping kept), relative to an unshaped move (Singer and Seering's
percentage vibration). The recommendation is the shortest shaper whose worst
vibration over the chosen band stays below the threshold (ties: the lower
vibration). There is none when the measurement is not the linear loop's
(`ffbench.analysis.frequency.Caveat`), or when the model's closed loop contradicts the
fitted mode (no lightly damped mode, or one outside the frequency-error band).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..plan import shaper as shaper_mod
from ..errors import InputError

#: The fit around a peak at f uses the lines from f / WINDOW to f x WINDOW, and keeps the poles there (a damped
#: mode's peak lies below its natural frequency: at sqrt(1 - 2 zeta^2) of it).
WINDOW = 2.0

#: The frequency-error bands every kind is scored over (fractions of the mode's frequency).
BANDS = (0.1, 0.2)


@dataclass(frozen=True)
class Mode:
    """The mode to cancel.

    Attributes:
        frequency: natural frequency [Hz].
        damping: damping ratio.
        source: "frf" (fitted to the measured FRF) or "modes" (the linearised closed loop).
        peak_hz: the FRF line with the peak the mode was fitted at (None from modes).
    """

    frequency: float
    damping: float
    source: str
    peak_hz: float | None = None


def fit_poles(f: np.ndarray, h: np.ndarray, rate: float, order: int, iterations: int = 10) -> np.ndarray:
    """Continuous poles s [1/s] of a discrete transfer function N(z)/D(z) of `order` fitted to h at lines f [Hz]."""
    z = np.exp(2j * math.pi * np.asarray(f, dtype=float) / rate)
    weight = np.ones(len(z))
    a = np.ones(1)
    for _ in range(iterations):
        # h (z^n + a_(n-1) z^(n-1) + ... + a_0) = b_n z^n + ... + b_0, linear in a and b.
        cols = [h * z**k for k in range(order)] + [-(z**k) for k in range(order + 1)]
        M = np.array(cols).T * weight[:, None]
        rhs = -h * z**order * weight
        sol = np.linalg.lstsq(np.vstack([M.real, M.imag]), np.concatenate([rhs.real, rhs.imag]), rcond=None)[0]
        a = np.concatenate([[1.0], sol[:order][::-1]])
        den = np.abs(np.polyval(a, z))
        if not np.all(den > 0):
            break
        weight = 1.0 / den
    roots = np.roots(a)
    roots = roots[np.abs(roots) > 0]
    return np.log(roots.astype(complex)) * rate


def mode_from_frf(f: np.ndarray, h: np.ndarray, rate: float, delay_ticks: int = 0, peaks: int = 5) -> Mode | None:
    """The least damped oscillatory pole fitted near the largest peaks of h (see the module docstring); None if none."""
    f = np.asarray(f, dtype=float)
    h = np.asarray(h) * np.exp(2j * math.pi * f / rate * delay_ticks)  # the known delay removed
    mag = np.abs(h)
    ok = np.isfinite(mag)
    cand = [i for i in range(1, len(f) - 1) if ok[i] and mag[i] >= mag[i - 1] and mag[i] >= mag[i + 1]]
    cand = sorted(cand, key=lambda i: -mag[i])[:peaks]
    best = None
    for i in cand:
        sel = ok & (f > f[i] / WINDOW) & (f < f[i] * WINDOW)
        order = 4 if sel.sum() >= 5 else 2
        if sel.sum() < 3:
            continue
        for s in fit_poles(f[sel], h[sel], rate, order):
            wn = abs(s)
            if s.imag <= 0 or not math.isfinite(wn) or wn == 0:
                continue
            fn, zeta = wn / (2 * math.pi), -s.real / wn
            if not (f[i] / WINDOW < fn < f[i] * WINDOW and 0 <= zeta < LIGHT_DAMPING):
                continue
            if best is None or zeta < best.damping:
                best = Mode(float(fn), float(zeta), "frf", float(f[i]))
    return best


#: A mode more damped than this barely rings (a step overshoots it by at most 25 %): nothing for a shaper
#: to cancel, and beyond where the ei family's curve fits hold.
LIGHT_DAMPING = 0.4


def mode_from_modes(s: Any, light: bool = True, j: int | None = None) -> Mode | None:
    """The least damped oscillatory pole of the linearised sampled closed loop (`ffbench modes`); with `light`, None unless lightly damped.
    With `j`, the least damped that channel j's joint sees (`linear.least_damped_seen_at`; the loop's for one channel)."""
    from ..plant import linear
    from .. import plant as plant_mod

    try:
        plant = plant_mod.build(s)
        md = linear.least_damped_oscillatory(linear.closed_loop_modes(plant, s)) if j is None else linear.least_damped_seen_at(plant, s, j)
    except linear.NotLinearisable as exc:
        raise InputError(s.source, "plant", str(exc)) from None
    return None if md is None or (light and md.damping >= LIGHT_DAMPING) else Mode(float(md.frequency), float(md.damping), "modes")


def mode_caveat(s: Any, sel: "Selection", j: int | None = None) -> tuple[Mode | None, float | None, Any]:
    """The model's least damped closed-loop mode, the residual vibration the would-be recommendation of `sel` leaves on it,
    and a `ffbench.analysis.frequency.Caveat` when the model contradicts the fit: no lightly damped mode, or that vibration above
    the threshold (a shaper for the fitted mode that does not calm the model's); else None."""
    from .frequency import Caveat

    md = mode_from_modes(s, light=False, j=j)
    fit = f"the fitted mode ({sel.mode.frequency:.4g} Hz, damping {sel.mode.damping:.3g}) is not the model's: its linearised closed loop"
    if md is None or md.damping >= LIGHT_DAMPING:
        there = "has no oscillatory mode" if md is None else f"has its least damped mode at {md.frequency:.4g} Hz, damping {md.damping:.3g}: nothing to shape"
        return md, None, Caveat("mode", f"{fit} {there} (ffbench modes)", None, None if md is None else md.frequency, sel.mode.frequency)
    c = sel.chosen
    left = None if c is None else shaper_mod.residual_vibration(c.impulses, md.frequency, md.damping)
    if left is None or left <= sel.threshold:
        return md, left, None
    return md, left, Caveat("mode", f"{fit} has it at {md.frequency:.4g} Hz, damping {md.damping:.3g} (ffbench modes), where {c.kind} for the fitted "
                            f"one leaves {100 * left:.3g} % of the vibration, above the threshold", None, left, md.frequency)


@dataclass(frozen=True)
class Candidate:
    """One shaper kind for the mode.

    Attributes:
        kind: the shaper.
        impulses: its impulses (None where its definition does not hold at this damping).
        duration: the move-time penalty [s].
        vibration: residual vibration at the mode (fraction of an unshaped move's).
        worst: band (fraction of frequency error) -> the worst vibration over mode frequency x (1 +- band).
        note: why it is not defined here ("" if it is).
    """

    kind: str
    impulses: shaper_mod.Impulses | None
    duration: float | None
    vibration: float | None
    worst: dict[float, float] = field(default_factory=dict)
    note: str = ""

    def to_json(self) -> dict[str, Any]:
        return {"kind": self.kind, "duration": self.duration, "vibration": self.vibration,
                "worst": {f"{100 * b:g}%": v for b, v in self.worst.items()}, "note": self.note or None,
                "impulses": None if self.impulses is None else self.impulses.to_json()}


def vibration_curve(imp: shaper_mod.Impulses, frequency: np.ndarray, damping: float) -> np.ndarray:
    """The residual vibration of `imp` on modes at each of `frequency` [Hz] with `damping`."""
    return np.array([shaper_mod.residual_vibration(imp, float(q), damping) for q in np.atleast_1d(frequency)])


def worst_over(imp: shaper_mod.Impulses, mode: Mode, band: float, points: int = 401) -> float:
    """The largest vibration over mode.frequency x [1 - band, 1 + band] (the band's ends included)."""
    return float(np.max(vibration_curve(imp, mode.frequency * np.linspace(1 - band, 1 + band, points), mode.damping)))


@dataclass(frozen=True)
class Selection:
    """The outcome of ``ffbench shaper``.

    Attributes:
        mode: the mode to cancel.
        threshold: the vibration allowed (fraction of an unshaped move's).
        band: the frequency error the recommendation must tolerate (fraction).
        candidates: every kind, in `ffbench.plan.shaper.KINDS` order.
        recommended: the chosen kind, or None if none keeps below the threshold or there are caveats.
        measurement: the `ffbench.analysis.frequency.Measurement` the mode was found in (None from modes).
        caveats: why the measured FRF, or the mode fitted to it, is not the linear loop's (`ffbench.analysis.frequency.Caveat`);
            with any, nothing is recommended.
        model_mode: the model's least damped closed-loop mode, beside a fitted one (None without a model).
        on_model_mode: the residual vibration the recommendation (or, with caveats, the would-be one) leaves on it.
        joint: the channel whose mode this is (a plant of several: the one with the least damped fitted mode, whose
            recommendation is the kind for every joint, `shaper.kind` being one).
        channels: a plant of several: each channel's selection on its own mode (those with a lightly damped one).
        without: a plant of several: the joints with no lightly damped mode fitted.
    """

    mode: Mode
    threshold: float
    band: float
    candidates: tuple[Candidate, ...]
    recommended: str | None
    measurement: Any = field(default=None, repr=False)
    caveats: tuple = ()
    model_mode: Mode | None = None
    on_model_mode: float | None = None
    joint: str = ""
    channels: tuple["Selection", ...] = ()
    without: tuple[str, ...] = ()

    @property
    def chosen(self) -> Candidate | None:
        return next((c for c in self.candidates if c.kind == self.recommended), None)

    def to_json(self) -> dict[str, Any]:
        """One channel: the selection's keys; several: those of the chosen channel's, ``joint``, and each channel's under ``<key>_<joint>``."""
        from ..files import json_safe

        out = self._json()
        if self.channels:
            out["joint"], out["without"] = self.joint, list(self.without)
            for c in self.channels:
                out.update({f"{k}_{c.joint}": v for k, v in c._json().items() if k not in ("threshold", "band")})
        return json_safe(out)

    def _json(self) -> dict[str, Any]:
        return ({"mode": {"frequency": self.mode.frequency, "damping": self.mode.damping, "source": self.mode.source,
                                   "peak_hz": self.mode.peak_hz},
                          "threshold": self.threshold, "band": self.band, "recommended": self.recommended,
                          "linear": not self.caveats, "caveats": [c.to_json() for c in self.caveats],
                          "model_mode": None if self.model_mode is None else {"frequency": self.model_mode.frequency, "damping": self.model_mode.damping},
                          "on_model_mode": self.on_model_mode,
                          "kinds": [c.to_json() for c in self.candidates],
                          "margins": None if self.measurement is None else self.measurement.margins.to_json()})


def candidates(mode: Mode, bands=BANDS, tolerance: float = 0.05) -> tuple[Candidate, ...]:
    """Every shaper kind designed for `mode`, scored (see the module docstring)."""
    out = []
    for kind in shaper_mod.KINDS:
        try:
            imp = shaper_mod.impulses(kind, mode.frequency, mode.damping, tolerance)
        except ValueError as exc:
            out.append(Candidate(kind, None, None, None, {}, str(exc)))
            continue
        out.append(Candidate(kind, imp, imp.duration, shaper_mod.residual_vibration(imp, mode.frequency, mode.damping),
                             {b: worst_over(imp, mode, b) for b in bands}))
    return tuple(out)


def check_options(threshold: float, band: float) -> None:
    if not (math.isfinite(threshold) and 0 < threshold < 1):
        raise InputError("--threshold", f"{threshold:g}", "the vibration allowed is a fraction of an unshaped move's, in (0, 1)")
    if not (math.isfinite(band) and 0 <= band < 1):
        raise InputError("--frequency-error", f"{band:g}", "a fraction of the mode's frequency, in [0, 1)")


def select(mode: Mode, threshold: float = 0.05, band: float = 0.1, measurement: Any = None, caveats: tuple = ()) -> Selection:
    """Score every kind for `mode` and recommend the shortest that keeps below `threshold` over +-`band` (none with `caveats`)."""
    check_options(threshold, band)
    bands = tuple(sorted(set(BANDS) | {band}))
    cands = candidates(mode, bands)
    ok = [c for c in cands if c.impulses is not None and c.worst[band] <= threshold]
    best = min(ok, key=lambda c: (round(c.duration, 12), c.worst[band])) if ok and not caveats else None
    return Selection(mode, threshold, band, cands, None if best is None else best.kind, measurement, tuple(caveats))


def shaper_selection(s: Any, source: str = "frf", threshold: float = 0.05, band: float = 0.1, options: Any = None, progress=None) -> Selection:
    """The mode of scenario `s` (measured, or from modes) and the shaper for it.

    Args:
        source: "frf" (measure the loop, `ffbench.analysis.frequency.measure` with `options`) or "modes".
        options: `ffbench.analysis.frequency.Options` for the measurement (default: `SHAPER_MEASUREMENT`).
        progress: the measurement's (`ffbench.analysis.frequency.measure`).
    """
    from . import frequency

    check_options(threshold, band)
    if source not in ("frf", "modes"):
        raise InputError("--from", str(source), "frf (fit the measured FRF) or modes (the linearised closed loop)")
    if source == "modes":
        if s.controller.law is not None:
            raise InputError(s.source, "controller.law", "your own law has no model: use the measured FRF (--from frf)")
        mode, m = mode_from_modes(s), None
        if mode is None:
            raise InputError(s.source, "--from", f"no lightly damped oscillatory mode (damping ratio below {LIGHT_DAMPING:g}) found ({source}): nothing for a shaper to cancel")
        return select(mode, threshold, band)
    ms = frequency.measure_all(s, options if options is not None else SHAPER_MEASUREMENT, progress)
    several = len(ms.channels) > 1
    found = [sel for j, m in enumerate(ms.channels) if (sel := _channel_selection(s, m, j, threshold, band)) is not None]
    if not found:
        raise InputError(s.source, "--from", f"no lightly damped oscillatory mode (damping ratio below {LIGHT_DAMPING:g}) found ({source}"
                         + (f" on any of the joints {', '.join(ms.joints)}" if several else "") + "): nothing for a shaper to cancel")
    if not several:
        return found[0]
    top = min(found, key=lambda sel: sel.mode.damping)  # one shaper.kind for every joint: the least damped mode's choice
    return dataclasses.replace(top, channels=tuple(found), without=tuple(m.joint for m in ms.channels if m.joint not in {c.joint for c in found}))


def _channel_selection(s: Any, m: Any, j: int, threshold: float, band: float) -> Selection | None:
    """Channel j's selection on the mode fitted to its measured load response (None: no lightly damped mode there)."""
    mode = mode_from_frf(m.frf.frequency_hz, m.frf.load, s.controller.rate, m.model.delay)
    if mode is None:
        return None
    sel = select(mode, threshold, band, m)
    model_mode, left, contradiction = mode_caveat(s, sel, j) if s.controller.law is None else (None, None, None)
    notes = m.caveats + ((contradiction,) if contradiction is not None else ())
    return dataclasses.replace(select(mode, threshold, band, m, notes) if notes else sel, model_mode=model_mode, on_model_mode=left, joint=m.joint)


def _shaper_options():
    from .frequency import Options

    # Long periods: the lines must resolve a low, lightly damped mode (0.05 Hz apart); a single realisation
    # (the fit needs no coherence); two periods to average.
    return Options(period=20.0, periods=2, realisations=1)


SHAPER_MEASUREMENT = _shaper_options()
