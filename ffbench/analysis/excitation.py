"""The excitation of a frequency-response measurement and the estimates from its periods: its options, the signal, H1 and the three-point estimates."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

from ..errors import InputError, check_seed
from .sampled import MAX_TRANSIENT_PERIODS


KINDS = ("multisine", "noise", "sweep")


#: The names of the measured FRFs (JSON keys under ``frf``).
RESPONSES = ("plant", "sensitivity", "process_sensitivity", "complementary", "open_loop")


# -- excitation ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Options:
    """How to excite and how long (the CLI flags of ``ffbench frf``).

    Attributes:
        kind: "multisine" (default), "noise" or "sweep".
        band: lowest and highest excited frequency [Hz] (None: 1 / period to a quarter of the control rate).
        amplitude: RMS of the excitation force [N].
        amplitudes: each channel's RMS instead, one per joint in actuator order (None: `amplitude` on every channel).
        period: length of one period of the excitation [s], a whole number of ticks; the lines are 1 / period apart.
        periods: measured periods per realisation (at least 2).
        realisations: multisine: sets of random phases, each measured after its own transient.
        seed: the random phases' (or the noise's) seed.
        transient: periods discarded at the start of each realisation (None: from the model's slowest pole).
        move: run the scenario's move instead of resting at the start.
    """

    kind: str = "multisine"
    band: tuple[float, float] | None = None
    amplitude: float = 1.0
    amplitudes: tuple[float, ...] | None = None
    period: float = 2.0
    periods: int = 4
    realisations: int = 2
    seed: int = 0
    transient: int | None = None
    move: bool = False


@dataclass(frozen=True)
class Excitation:
    """The excitation of a whole measurement, per tick, and where its analysed blocks are.

    Attributes:
        options: what was asked for.
        rate: the control rate [Hz].
        band: the excited band [Hz].
        samples: ticks per period.
        transient: periods discarded at the start of each realisation.
        force: the excitation at every tick [N].
        lines: the FFT bins of one period analysed (the excited ones).
        blocks: start ticks of the analysed periods.
        realisation_of: the realisation of each block.
    """

    options: Options
    rate: float
    band: tuple[float, float]
    samples: int
    transient: int
    force: np.ndarray = field(repr=False)
    lines: np.ndarray = field(repr=False)
    blocks: np.ndarray = field(repr=False)
    realisation_of: np.ndarray = field(repr=False)

    @property
    def frequency_hz(self) -> np.ndarray:
        return self.lines * self.rate / self.samples

    @property
    def ticks(self) -> int:
        return len(self.force)

    @property
    def duration(self) -> float:
        """Simulated time of the measurement [s]."""
        return self.ticks / self.rate


def check_options(o: Options, rate: float, source: str = "ffbench frf") -> tuple[int, tuple[float, float]]:
    """Ticks per period and the band, or an `InputError` naming the flag."""
    if o.kind not in KINDS:
        raise InputError("--excitation", o.kind, f"one of {', '.join(KINDS)}")
    for a in (o.amplitude,) + tuple(o.amplitudes or ()):
        if not (math.isfinite(a) and a > 0):
            raise InputError("--amplitude", f"{a:g}", "the excitation's RMS force must be finite and > 0 [N]")
    if not (math.isfinite(o.period) and o.period > 0):
        raise InputError("--period", f"{o.period:g}", "must be finite and > 0 [s]")
    if o.periods < 2:
        raise InputError("--periods", str(o.periods), "too few periods: at least 2 are measured, to average over")
    if o.realisations < 1:
        raise InputError("--realisations", str(o.realisations), "must be at least 1")
    if o.transient is not None and o.transient < 0:
        raise InputError("--transient", str(o.transient), "must be >= 0")
    from ..scenario import BYTES_PER_TICK, _available_memory

    big = lambda i: float(min(i, 10**300))  # noqa: E731  (a float, however long the int)
    transient = o.transient if o.transient is not None else MAX_TRANSIENT_PERIODS

    def ticks(periods, realisations, transient):  # in floats, before the period's ticks are rounded (1e308 s has no integer tick count)
        return o.period * rate * big(realisations if o.kind == "multisine" else 1) * (big(periods) + big(transient))

    fits = lambda *a: ticks(*a) * BYTES_PER_TICK <= 0.5 * _available_memory()  # noqa: E731  (inf never fits)
    if not fits(o.periods, o.realisations, transient):
        # the flag that makes it too long: the transient's periods when the measured ones alone fit, and so on
        flag, value = next(((f, v) for f, v, ok in (("--transient", str(o.transient), o.transient is not None and fits(o.periods, o.realisations, 0)),
                                                    ("--periods", str(o.periods), fits(2, o.realisations, transient)),
                                                    ("--realisations", str(o.realisations), fits(o.periods, 1, transient))) if ok), ("--period", f"{o.period:g}"))
        n_ticks = ticks(o.periods, o.realisations, transient)
        size = f"{n_ticks:.3g} ticks, about {n_ticks * BYTES_PER_TICK / 1e9:.3g} GB of memory: more than half of what is available" if n_ticks < 1e300 \
            else "more ticks than any memory holds"
        raise InputError(flag, value, f"with {o.periods} periods x {o.realisations} realisations (and the transient) the measurement is {size}")
    n = round(o.period * rate)
    if n < 4 or abs(n - o.period * rate) > 1e-6 * max(1.0, n):
        raise InputError("--period", f"{o.period:g}", f"must be a whole number of control ticks (of 1 / {rate:g} s), at least 4")
    check_seed("--seed", o.seed)
    nyquist = rate / 2
    resolution = rate / n
    lo, hi = o.band if o.band is not None else (resolution, min(rate / 4, nyquist))
    band_text = f"{lo:g},{hi:g}"
    flag = "--band" if o.band is not None else "--period"  # the default band follows from the period
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi):
        raise InputError(flag, band_text if o.band is not None else f"{o.period:g}", "expected LOW,HIGH in Hz with 0 < LOW < HIGH" if o.band is not None else
                         f"too short: its first line ({lo:g} Hz, 1 / period) is not below the default band's top ({hi:g} Hz, a quarter of the control rate)")
    if hi > nyquist:
        raise InputError(flag, band_text if o.band is not None else f"{o.period:g}", f"{hi:g} Hz is beyond the Nyquist frequency of the control rate, controller.rate / 2 = {nyquist:g} Hz")
    if math.floor(hi / resolution + 1e-9) < math.ceil(lo / resolution - 1e-9):
        raise InputError(flag, band_text if o.band is not None else f"{o.period:g}", (f"no line of the period inside the band {band_text} Hz:" if o.band is None else "no line of the period inside it:") + f" the lines are {resolution:g} Hz apart (1 / --period)")
    return n, (float(lo), float(hi))


def excitation(o: Options, rate: float, transient: int) -> Excitation:
    """The excitation signal of a measurement (see the module docstring)."""
    n, band = check_options(o, rate)
    resolution = rate / n
    k_lo = max(1, math.ceil(band[0] / resolution - 1e-9))
    k_hi = min(math.floor(band[1] / resolution + 1e-9), (n - 1) // 2)  # never the Nyquist bin (it has no phase)
    lines = np.arange(k_lo, k_hi + 1)
    rng = np.random.default_rng(o.seed)
    R = o.realisations if o.kind == "multisine" else 1  # sweep and noise: one record
    P = o.periods
    per = transient + P  # periods per realisation
    with np.errstate(over="ignore", invalid="ignore"):  # an amplitude near the largest double: refused below, in one line
        force = _signal(o, rate, n, band, lines, rng, R, per)
    if not np.all(np.isfinite(force)):
        raise InputError("--amplitude", f"{o.amplitude:g}", "too large: the excitation's forces are not finite (beyond the largest double)")
    blocks, of = [], []
    for r in range(R):
        for p in range(P):
            blocks.append((r * per + transient + p) * n)
            of.append(r)
    return Excitation(o, float(rate), band, n, transient, force, lines, np.asarray(blocks), np.asarray(of))


def _signal(o: Options, rate: float, n: int, band: tuple[float, float], lines: np.ndarray, rng, R: int, per: int) -> np.ndarray:
    """The excitation's forces: R realisations of `per` periods of n ticks (one record for a sweep or noise)."""
    resolution = rate / n
    if o.kind == "multisine":
        parts = []
        for _ in range(R):
            spectrum = np.zeros(n // 2 + 1, dtype=complex)
            spectrum[lines] = np.exp(2j * math.pi * rng.random(len(lines)))
            one = np.fft.irfft(spectrum, n)
            parts.append(np.tile(one / np.sqrt(np.mean(one**2)) * o.amplitude, per))
        force = np.concatenate(parts)
    elif o.kind == "sweep":
        from scipy import signal

        t = np.arange(n) / rate
        f0, f1 = lines[0] * resolution, lines[-1] * resolution
        one = signal.chirp(t, f0, o.period, f1, method="logarithmic", phi=-90)  # starts at 0
        force = np.tile(one / np.sqrt(np.mean(one**2)) * o.amplitude, per)
    else:
        white = rng.standard_normal(per * n)
        spectrum = np.fft.rfft(white)
        f = np.fft.rfftfreq(per * n, 1.0 / rate)
        spectrum[(f < band[0]) | (f > band[1])] = 0
        noise = np.fft.irfft(spectrum, per * n)
        force = noise / np.sqrt(np.mean(noise**2)) * o.amplitude
    return force


@dataclass(frozen=True)
class Frf:
    """Measured (and model) frequency responses on a set of lines.

    Attributes:
        frequency_hz: the lines [Hz].
        responses: name (`RESPONSES`) -> complex FRF.
        coherence: per line, the smaller of the coherences of the position and of the command with the excitation.
        coherence_position, coherence_command: each of them.
        load: the process sensitivity of the load (excitation to the load's position; the measured mass for a sliding mass).
        model: name -> the model's complex FRF at the same lines (only "plant" without a controller model).
        model_load: the model's load process sensitivity (None without a controller model).
    """

    frequency_hz: np.ndarray
    responses: Mapping[str, np.ndarray]
    coherence: np.ndarray
    coherence_position: np.ndarray
    coherence_command: np.ndarray
    load: np.ndarray
    model: Mapping[str, np.ndarray]
    model_load: np.ndarray | None = None


def _h1(w_blocks: np.ndarray, y_blocks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """H1 estimate sum W* Y / sum |W|^2 and coherence |sum W* Y|^2 / (sum |W|^2 sum |Y|^2), over blocks (axis 0)."""
    cross = np.sum(np.conj(w_blocks) * y_blocks, axis=0)
    ww = np.sum(np.abs(w_blocks) ** 2, axis=0)
    yy = np.sum(np.abs(y_blocks) ** 2, axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        coh = np.where(yy > 0, np.abs(cross) ** 2 / (ww * yy), 0.0)
    return cross / ww, np.clip(coh, 0.0, 1.0)


def response(ex: Excitation, w: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Lines, the H1 estimate of Y / W and its coherence (periodic kinds: over the analysed periods; noise: Welch)."""
    n = ex.samples
    if ex.options.kind == "noise":
        from scipy import signal

        start = ex.blocks[0]
        seg = dict(fs=ex.rate, nperseg=n, noverlap=n // 2, window="hann", detrend=False)
        f, pww = signal.welch(w[start:], **seg)
        _, pwy = signal.csd(w[start:], y[start:], **seg)
        _, pyy = signal.welch(y[start:], **seg)
        keep = (f >= ex.band[0]) & (f <= ex.band[1]) & (f > 0)
        with np.errstate(divide="ignore", invalid="ignore"):  # a joint the excitation does not move: pyy = 0
            return f[keep], (pwy / pww)[keep], (np.abs(pwy) ** 2 / (pww * pyy))[keep]
    idx = ex.blocks[:, None] + np.arange(n)[None, :]
    fft = lambda sig: np.fft.rfft(sig[idx], axis=1)[:, ex.lines]  # noqa: E731
    h, coh = _h1(fft(w), fft(y))
    return ex.frequency_hz, h, coh


def estimate(ex: Excitation, w: np.ndarray, u: np.ndarray, x: np.ndarray, load: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray]:
    """Lines, the measured FRFs, the two coherences and the load's process sensitivity from the recorded signals."""
    f, ps, coh_x = response(ex, w, x)
    _, sens, coh_u = response(ex, w, u)
    _, ld, _ = response(ex, w, load)
    with np.errstate(divide="ignore", invalid="ignore"):
        responses = {
            "plant": ps / sens,
            "sensitivity": sens,
            "process_sensitivity": ps,
            "complementary": 1.0 - sens,
            "open_loop": (1.0 - sens) / sens,
        }
    return f, responses, coh_x, coh_u, ld
