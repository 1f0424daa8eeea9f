"""Frequency responses measured in closed loop, as a drive's FRF tool measures them, beside the exact model's.

The excitation w is added to the controller's output u_k before the delay
line (`ffbench.sim.loop`): the command entering the line is u_total = u + w.
With x the measured position (the sensor's reading), the three-point method
gives, line by line,

    PS = X / W       process sensitivity (excitation to position)
    S  = U_total / W sensitivity (at the plant input)
    P  = PS / S      the plant, command entering the delay line to measured
                     position: the delay and the hold included
    T  = 1 - S       complementary sensitivity
    L  = (1 - S) / S the open loop, broken at the plant input (P C when the
                     controller reads only the position)

with H1 averaging over the measured blocks (X = sum W* X / sum |W|^2) and the
coherence of each block's response with the excitation. The excitation is a
periodic multisine by default (flat amplitude on the lines k / period inside
the band, random phases, a new set of phases per realisation), a periodic
logarithmic sweep, or band-limited Gaussian noise (Welch, Hann windows of one
period). The period is a whole number of ticks and the periodic kinds are
analysed on whole periods, so there is no leakage; a few periods are
discarded after the start of each realisation for the transient (the slowest
closed-loop pole of the model decays to `TRANSIENT_DECAY` of its start).

The coherence of a periodic excitation is 1 for any system whose response is
periodic, linear or not; the nonlinear distortion shows when the phases
change between realisations (Pintelon and Schoukens' robust method), so the
default measures two realisations. With Coulomb friction the plant is not
linear: its FRF depends on the excitation's amplitude and the coherence drops
at small amplitudes (stick-slip). The measurement says so (`Caveat`, the
linearity section below): friction against the excitation's level, with the
amplitude that clears it; a measurement that contradicts the model; a low
coherence where a margin is read; saturation.

The model: the sampled plant as state space (Phi, Gamma and output rows for
the measured position and velocity) over one control period, the delay as
z^-n: the exact zero-order-hold discretisation for the sliding mass, MuJoCo's
linearisation (`ffbench.plant.linear.tick_matrices`) for the other plants. Any
plant given as those matrices works (`SampledPlant`). Its controller is the
built-in PD(+I) with the loop's velocity (the joint's, or the backward
difference of the reading); a user's law has no model (only P's).

Margins of an open loop L on a set of lines, interpolated between them:
`gain_margin_db` (-20 log10 |L| where the phase crosses -180 degrees; of
several, the one closest to 0 dB, as python-control's `margin`),
`phase_margin_deg` (180 + the phase of L where |L| = 1; of several, the
smallest in magnitude), `modulus_margin` (min |1 + L|, the inverse of the
peak of |S|) and `bandwidth_hz` (the first frequency where |L| = 1).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from ..errors import InputError
from ..scenario import Scenario

KINDS = ("multisine", "noise", "sweep")

#: The transient is over when the model's slowest closed-loop pole has decayed to this fraction.
TRANSIENT_DECAY = 1e-6

#: At most this many periods are discarded for the transient of each realisation.
MAX_TRANSIENT_PERIODS = 50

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
    n = round(o.period * rate)
    if n < 4 or abs(n - o.period * rate) > 1e-6 * max(1.0, n):
        raise InputError("--period", f"{o.period:g}", f"must be a whole number of control ticks (of 1 / {rate:g} s), at least 4")
    if o.periods < 2:
        raise InputError("--periods", str(o.periods), "too few periods: at least 2 are measured, to average over")
    if o.realisations < 1:
        raise InputError("--realisations", str(o.realisations), "must be at least 1")
    if o.transient is not None and o.transient < 0:
        raise InputError("--transient", str(o.transient), "must be >= 0")
    if o.seed < 0:
        raise InputError("--seed", str(o.seed), "must be a whole number >= 0")
    from ..scenario import BYTES_PER_TICK, _available_memory

    ticks = n * (o.periods + (o.transient if o.transient is not None else MAX_TRANSIENT_PERIODS)) * (o.realisations if o.kind == "multisine" else 1)
    if ticks * BYTES_PER_TICK > 0.5 * _available_memory():
        raise InputError("--period", f"{o.period:g}", f"with {o.periods} periods x {o.realisations} realisations (and the transient) the measurement is "
                         f"{ticks:.3g} ticks, about {ticks * BYTES_PER_TICK / 1e9:.3g} GB of memory: more than half of what is available")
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
    blocks, of = [], []
    for r in range(R):
        for p in range(P):
            blocks.append((r * per + transient + p) * n)
            of.append(r)
    return Excitation(o, float(rate), band, n, transient, force, lines, np.asarray(blocks), np.asarray(of))


# -- the model ------------------------------------------------------------------------------


@dataclass(frozen=True)
class SampledPlant:
    """A plant sampled at the control rate: x+ = phi x + gamma u over one period (force held), u applied `delay` ticks late.

    Attributes:
        phi, gamma: the map over one control period.
        position, velocity: output rows of the measured position and velocity (the feedback's).
        load: output row of the position whose vibration matters (the load B of a two-mass plant).
        delay: the input delay in ticks.
        rate: the control rate [Hz].
        source: where the matrices come from ("exact zero-order hold", "MuJoCo linearisation").
        drive: output row of the driven joint's velocity, where the Coulomb friction acts (None: `velocity`).
    """

    phi: np.ndarray
    gamma: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    load: np.ndarray
    delay: int
    rate: float
    source: str = ""
    drive: np.ndarray | None = None

    def _resolvent(self, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(zI - phi)^-1 gamma at z = e^(j 2 pi f / rate), one column per frequency, and z."""
        z = np.exp(2j * math.pi * np.asarray(f, dtype=float) / self.rate)
        nx = self.phi.shape[0]
        g = self.gamma.reshape(nx)
        out = np.linalg.solve(z[:, None, None] * np.eye(nx)[None] - self.phi[None], np.broadcast_to(g, (len(z), nx))[..., None])[..., 0]
        return out, z

    def response(self, f: np.ndarray, row: np.ndarray | None = None) -> np.ndarray:
        """The FRF from the command entering the delay line to an output (default the measured position)."""
        x, z = self._resolvent(f)
        return (x @ (self.position if row is None else row)) * z ** (-self.delay)


@dataclass(frozen=True)
class Controller:
    """The built-in PD(+I) as the sampled loop runs it: u_k = -(kp + ki/rate / (1 - z^-1)) x - kv v.

    Attributes:
        kp, kv, ki: the gains.
        rate: the control rate [Hz].
        difference: the velocity is the backward difference of the reading (else the joint's).
    """

    kp: float
    kv: float
    ki: float
    rate: float
    difference: bool = False

    def open_loop(self, plant: SampledPlant, f: np.ndarray) -> np.ndarray:
        """L at the plant input: the loop gain seen by the excitation, L = K(z) (zI - phi)^-1 gamma z^-n."""
        x, z = plant._resolvent(f)
        pos, vel = x @ plant.position, x @ plant.velocity
        zi = 1.0 / z
        with np.errstate(divide="ignore", invalid="ignore"):
            integral = self.ki / self.rate / (1.0 - zi) if self.ki else 0.0
        k_pos = self.kp + integral + (self.kv * self.rate * (1.0 - zi) if self.difference else 0.0)
        u = k_pos * pos + (0.0 if self.difference else self.kv * vel)
        return u * zi**plant.delay


def sampled_plant(s: Scenario, plant: Any, j: int = 0) -> SampledPlant:
    """Channel j's plant over one control period, as its loop sees it with the other channels' loops closed (`linear.closed_loop`
    with channel j open; with a user's law, every loop open: the law has no model): exact ZOH for the sliding mass, else
    MuJoCo's linearisation. One channel: the plant itself."""
    from ..plant import linear
    from ..plant.robot import per_joint

    c = s.controller
    measure_b = c.measure == "b"
    if plant.kind == "sliding_mass":
        from scipy.linalg import expm

        from ..plan.inverse import plant_state_space

        A, B = plant_state_space({"mass": plant.params.mass, "viscous": plant.params.viscous}, False)
        M = np.zeros((3, 3))
        M[:2, :2], M[:2, 2:] = A, B
        E = expm(M / c.rate)
        e = np.eye(2)
        return SampledPlant(E[:2, :2], E[:2, 2], e[0], e[1], e[0], s.delay_ticks, c.rate, "exact zero-order hold")
    try:
        tick = linear.tick_matrices(plant, s.steps_per_tick)
        opened = tuple(range(plant.n)) if c.law is not None else (j,)
        phi, gam = linear.closed_loop(plant, s, tick, open=opened)
    except linear.NotLinearisable as exc:
        raise InputError(s.source, "plant", str(exc)) from None
    nx = phi.shape[0]
    nv = plant.model.nv
    e = np.eye(nx)
    ch = plant.channels[j]
    iq, iv = (ch.qpos_b, ch.dof_b) if measure_b else (ch.qpos_a, ch.dof_a)
    delay = int(round(per_joint(s, plant, "controller.delay")[j] * c.rate))
    return SampledPlant(phi, gam[:, j], e[iq], e[nv + iv], e[ch.qpos_b], delay, c.rate, "MuJoCo linearisation", e[nv + ch.dof_a])


def open_plant(s: Scenario, plant: Any, f: np.ndarray) -> np.ndarray:
    """The model's plant matrix P[line, i, j] (every loop open): channel j's command entering its delay line to channel i's measured position."""
    from ..plant import linear
    from ..plant.robot import per_joint

    c = s.controller
    try:
        phi, gam = linear.tick_matrices(plant, s.steps_per_tick)
    except linear.NotLinearisable as exc:
        raise InputError(s.source, "plant", str(exc)) from None
    e = np.eye(phi.shape[0])
    delays = [int(round(d * c.rate)) for d in per_joint(s, plant, "controller.delay")]
    out = np.zeros((len(f), plant.n, plant.n), dtype=complex)
    for i, ci in enumerate(plant.channels):
        row = e[ci.qpos_b if c.measure == "b" else ci.qpos_a]
        for j, cj in enumerate(plant.channels):
            out[:, i, j] = SampledPlant(phi, gam[:, cj.actuator], row, row, row, delays[j], c.rate).response(f)
    return out


def controller_of(s: Scenario, plant: Any = None, j: int = 0) -> Controller | None:
    """Channel j's built-in controller (None for a user's law)."""
    c = s.controller
    if c.law is not None:
        return None
    if plant is None:
        return Controller(c.kp, c.kv, c.ki, c.rate, s.sensor.velocity == "difference")
    from ..plant.robot import per_joint

    kp, kv, ki = (float(per_joint(s, plant, f"controller.{k}")[j]) for k in ("kp", "kv", "ki"))
    return Controller(kp, kv, ki, c.rate, s.sensor.velocity == "difference")


def transient_periods(s: Scenario, plant: Any, samples: int) -> int:
    """Periods in which the model's slowest closed-loop pole decays to `TRANSIENT_DECAY` (at least 1)."""
    from ..plant import linear

    if s.controller.law is not None:
        return 1
    try:
        rho = max(abs(np.linalg.eigvals(linear.closed_loop_matrix(plant, s))))
    except linear.NotLinearisable as exc:
        raise InputError(s.source, "plant", str(exc)) from None
    if not rho < 1:
        raise InputError(s.source, "controller", f"the closed loop is not stable (largest discrete pole |z| = {rho:.6g}): it has no frequency response to measure")
    ticks = math.log(TRANSIENT_DECAY) / math.log(rho) if rho > 0 else 0
    return int(min(MAX_TRANSIENT_PERIODS, max(1, math.ceil(ticks / samples))))


# -- estimation ------------------------------------------------------------------------------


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


def model_responses(plant: SampledPlant, ctrl: Controller | None, f: np.ndarray) -> tuple[dict[str, np.ndarray], np.ndarray | None]:
    """The model's FRFs at `f` (see the module docstring), and its load process sensitivity."""
    p = plant.response(f)
    out = {"plant": p}
    if ctrl is None:
        return out, None
    L = ctrl.open_loop(plant, f)
    S = 1.0 / (1.0 + L)
    out.update(sensitivity=S, process_sensitivity=p * S, complementary=L * S, open_loop=L)
    return out, plant.response(f, plant.load) * S


# -- margins ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Margins:
    """Stability margins of an open loop (see the module docstring); None where there is no crossing.

    Attributes:
        gain_margin_db: at the phase crossover [dB].
        phase_margin_deg: at the gain crossover [deg].
        modulus_margin: min |1 + L|.
        bandwidth_hz: the first frequency where |L| = 1 [Hz].
        phase_crossover_hz: where the gain margin is read [Hz].
        gain_crossover_hz: where the phase margin is read [Hz].
        modulus_frequency_hz: where |1 + L| is smallest [Hz].
    """

    gain_margin_db: float | None
    phase_margin_deg: float | None
    modulus_margin: float | None
    bandwidth_hz: float | None
    phase_crossover_hz: float | None = None
    gain_crossover_hz: float | None = None
    modulus_frequency_hz: float | None = None

    def to_json(self) -> dict[str, float | None]:
        return {k: (None if v is None else float(v)) for k, v in self.__dict__.items()}


def margins(f: np.ndarray, L: np.ndarray, refine=None) -> Margins:
    """Margins of L on lines `f`, interpolated between lines (log |L| and the unwrapped phase linear in log f).

    Args:
        refine: a function f -> L to solve the crossings exactly with (a model); None: interpolate.
    """
    from scipy.optimize import brentq, minimize_scalar

    f = np.asarray(f, dtype=float)
    ok = np.isfinite(L) & (f > 0)
    f, L = f[ok], L[ok]
    if len(f) < 2:
        return Margins(None, None, None, None)
    lf = np.log(f)
    mag = np.log(np.abs(L))
    ph = np.unwrap(np.angle(L))

    # gain crossovers: |L| = 1
    gc = []
    for i in np.flatnonzero(np.sign(mag[:-1]) * np.sign(mag[1:]) < 0):
        if refine is not None:
            fc = brentq(lambda q: math.log(abs(refine(np.array([q]))[0])), f[i], f[i + 1], xtol=1e-12 * f[i])
            phase = float(np.angle(refine(np.array([fc]))[0]))
        else:
            frac = mag[i] / (mag[i] - mag[i + 1])
            fc = math.exp(lf[i] + frac * (lf[i + 1] - lf[i]))
            phase = ph[i] + frac * (ph[i + 1] - ph[i])
        gc.append((fc, float(np.remainder(math.degrees(phase), 360.0) - 180.0)))  # python-control's convention, [-180, 180)
    # phase crossovers: the phase through -180 (mod 360) with L on the negative real axis
    shifted = ph + math.pi  # zero at -180 deg
    branch = np.floor(shifted / (2 * math.pi))
    pc = []
    for i in np.flatnonzero(branch[:-1] != branch[1:]):  # the phase passes a multiple of 360 degrees from -180
        target = 2 * math.pi * max(branch[i], branch[i + 1])
        a, b = shifted[i] - target, shifted[i + 1] - target
        if a * b > 0 or a == b:
            continue
        if refine is not None:
            def g(q):
                v = refine(np.array([q]))[0]
                return math.atan2(-v.imag, -v.real)  # the angle of -L: 0 where L is on the negative real axis
            try:
                fp = brentq(g, f[i], f[i + 1], xtol=1e-12 * f[i])
            except ValueError:
                continue
            v = refine(np.array([fp]))[0]
            if v.real > 0:
                continue
            gm = -20 * math.log10(abs(v))
        else:
            frac = a / (a - b)
            fp = math.exp(lf[i] + frac * (lf[i + 1] - lf[i]))
            gm = -20 * (mag[i] + frac * (mag[i + 1] - mag[i])) / math.log(10)
        pc.append((fp, gm))
    # modulus margin: min |1 + L|, refined around the smallest line by a parabola (or the model)
    d = np.abs(1.0 + L)
    i = int(np.argmin(d))
    fm, mm = f[i], float(d[i])
    if refine is not None and 0 < i < len(f) - 1:
        r = minimize_scalar(lambda q: abs(1.0 + refine(np.array([q]))[0]), bounds=(f[i - 1], f[i + 1]), method="bounded",
                            options={"xatol": 1e-10 * f[i]})
        if r.fun < mm:
            fm, mm = float(r.x), float(r.fun)
    elif 0 < i < len(f) - 1:
        x0, x1, x2 = lf[i - 1 : i + 2]
        y0, y1, y2 = d[i - 1 : i + 2]
        den = (x0 - x1) * (x0 - x2) * (x1 - x2)
        A = (x2 * (y1 - y0) + x1 * (y0 - y2) + x0 * (y2 - y1)) / den
        B = (x2 * x2 * (y0 - y1) + x1 * x1 * (y2 - y0) + x0 * x0 * (y1 - y2)) / den
        if A > 0:
            xv = -B / (2 * A)
            if x0 < xv < x2:
                C = y1 - A * x1 * x1 - B * x1
                fm, mm = math.exp(xv), float(min(mm, A * xv * xv + B * xv + C))
    gm_pick = min(pc, key=lambda p: abs(p[1])) if pc else None
    pm_pick = min(gc, key=lambda p: abs(p[1])) if gc else None
    return Margins(
        gain_margin_db=None if gm_pick is None else float(gm_pick[1]),
        phase_margin_deg=None if pm_pick is None else float(pm_pick[1]),
        modulus_margin=mm,
        bandwidth_hz=float(gc[0][0]) if gc else None,
        phase_crossover_hz=None if gm_pick is None else float(gm_pick[0]),
        gain_crossover_hz=None if pm_pick is None else float(pm_pick[0]),
        modulus_frequency_hz=float(fm),
    )


def model_margins(plant: SampledPlant, ctrl: Controller, low: float = 1e-3) -> Margins:
    """The model's margins over (`low`, Nyquist), on a fine grid with every crossing solved exactly."""
    nyq = plant.rate / 2
    f = np.geomspace(low, nyq * (1 - 1e-9), 20000)
    return margins(f, ctrl.open_loop(plant, f), refine=lambda q: ctrl.open_loop(plant, q))


# -- linearity -------------------------------------------------------------------------------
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


# -- the measurement --------------------------------------------------------------------------


@dataclass(frozen=True)
class _Rest:
    """The setpoint of a measurement at rest: the start position, held (`start`: each joint's home position; None: 0, one joint)."""

    end: float = 0.0
    start: tuple[float, ...] | None = None

    def sample(self, t):
        from ..plan.setpoint import Samples

        t = np.asarray(t, dtype=float)
        z = np.zeros_like(t) if self.start is None else np.zeros((len(t), len(self.start)))
        return Samples(t=t, position=z if self.start is None else z + np.asarray(self.start), velocity=z, acceleration=z, jerk=z, snap=z)


@dataclass(frozen=True)
class Measurement:
    """The outcome of ``ffbench frf``.

    Attributes:
        scenario: the scenario as measured (its duration the measurement's).
        excitation: the excitation.
        frf: measured and model FRFs.
        margins: of the measured open loop.
        model_margins: of the model's open loop (None for a user's law).
        model: the sampled plant used as the model.
        result: the run (its trace has the column force_excitation).
        caveats: why the measurement is not the linear loop's (empty: it is).
        joint: the excited channel's joint (its loop's with the other channels' loops closed, on a plant of several).
    """

    scenario: Scenario
    excitation: Excitation
    frf: Frf
    margins: Margins
    model_margins: Margins | None
    model: SampledPlant
    result: Any = field(repr=False, default=None)
    caveats: tuple[Caveat, ...] = ()
    joint: str = ""

    @property
    def linear(self) -> bool:
        """No caveat: the measured FRF and margins are the linear loop's."""
        return not self.caveats

    @property
    def name(self) -> str:
        return self.scenario.name

    def frf_json(self) -> dict[str, Any]:
        """The ``frf`` object of ``ffbench frf --json``: the lines, coherences, every FRF's Bode (and the model's)."""
        fr = self.frf
        frf = {"frequency_hz": fr.frequency_hz.tolist(), "coherence": fr.coherence.tolist(),
               "coherence_position": fr.coherence_position.tolist(), "coherence_command": fr.coherence_command.tolist()}
        frf.update({name: bode(h) for name, h in fr.responses.items()})
        frf["model"] = {name: bode(h) for name, h in fr.model.items()}
        return frf

    def excitation_json(self) -> dict[str, Any]:
        o = self.excitation.options
        return {"kind": o.kind, "band_hz": list(self.excitation.band), "amplitude": o.amplitude, "period": o.period, "periods": o.periods,
                "realisations": o.realisations if o.kind == "multisine" else 1, "seed": o.seed, "transient_periods": self.excitation.transient,
                "duration": self.excitation.duration, "lines": len(self.frf.frequency_hz), "move": o.move}

    def to_json(self) -> dict[str, Any]:
        """The layout of ``ffbench frf --json``."""
        from ..files import json_safe

        return json_safe({"name": self.name, "excitation": self.excitation_json(), "model": self.model.source, "frf": self.frf_json(),
                          "margins": self.margins.to_json(), "model_margins": None if self.model_margins is None else self.model_margins.to_json(),
                          "linear": self.linear, "caveats": [c.to_json() for c in self.caveats],
                          "diverged": self.result.diverged if self.result is not None else False})


def bode(h: np.ndarray) -> dict[str, list[float]]:
    """Magnitude [dB] and unwrapped phase [deg] as lists (JSON)."""
    with np.errstate(divide="ignore"):
        return {"magnitude_db": (20 * np.log10(np.abs(h))).tolist(), "phase_deg": phase_deg(h).tolist()}


@dataclass(frozen=True)
class Coupling:
    """The N x N responses of a plant of N channels, from N experiments (channel j excited in the j-th).

    With W_j channel j's excitation, X_i channel i's measured position and U_i its command entering the delay line,
    H1 over the blocks gives the columns PS[:, j] = X / W_j and S[:, j] = U / W_j; X = P U makes the plant matrix
    P = PS S^-1 at each line (the open plant, whatever the loops closed around it).

    Attributes:
        joints: the channels' joints.
        frequency_hz: the lines [Hz].
        process_sensitivity, sensitivity: measured, [line, i, j] (output i, excitation j).
        coherence: [line, i, j], the smaller of the position's and the command's.
        plant: the measured plant matrix P = PS S^-1 [line, i, j].
        model_plant: the model's (every loop open), [line, i, j].
    """

    joints: tuple[str, ...]
    frequency_hz: np.ndarray
    process_sensitivity: np.ndarray
    sensitivity: np.ndarray
    coherence: np.ndarray
    plant: np.ndarray
    model_plant: np.ndarray

    @staticmethod
    def ratio(p: np.ndarray) -> np.ndarray:
        """Peak over the lines of |P_ij| / |P_jj| [i, j]: how much input j moves axis i against its own axis (1 on the diagonal)."""
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.nanmax(np.abs(p) / np.abs(np.diagonal(p, axis1=1, axis2=2))[:, None, :], axis=0)

    @property
    def peak(self) -> np.ndarray:
        return self.ratio(self.plant)

    @property
    def model_peak(self) -> np.ndarray:
        return self.ratio(self.model_plant)

    def to_json(self) -> dict[str, Any]:
        pairs = lambda r: {f"{a}_from_{b}": float(r[i, j]) for i, a in enumerate(self.joints) for j, b in enumerate(self.joints) if i != j}  # noqa: E731
        entries = {f"{a}_from_{b}": {**bode(self.plant[:, i, j]), "coherence": self.coherence[:, i, j].tolist(), "model": bode(self.model_plant[:, i, j]),
                                     "process_sensitivity": bode(self.process_sensitivity[:, i, j]), "sensitivity": bode(self.sensitivity[:, i, j])}
                   for i, a in enumerate(self.joints) for j, b in enumerate(self.joints)}
        return {"joints": list(self.joints), "peak_ratio": pairs(self.peak), "model_peak_ratio": pairs(self.model_peak), "plant": entries}


@dataclass(frozen=True)
class Measurements:
    """``ffbench frf`` on a plant of N channels: one experiment per channel, each a `Measurement` of its own loop (the others
    closed), and the N x N `Coupling`. One channel: its `Measurement` is the whole (``to_json`` is its layout)."""

    channels: tuple[Measurement, ...]
    coupling: Coupling

    @property
    def joints(self) -> tuple[str, ...]:
        return self.coupling.joints

    @property
    def name(self) -> str:
        return self.channels[0].name

    @property
    def scenario(self) -> Scenario:
        return self.channels[0].scenario

    @property
    def excitation(self) -> Excitation:
        return self.channels[0].excitation

    @property
    def linear(self) -> bool:
        return all(m.linear for m in self.channels)

    def to_json(self) -> dict[str, Any]:
        """One channel: `Measurement.to_json`. Several: its keys per joint, ``<key>_<joint>``, and ``coupling``."""
        from ..files import json_safe

        if len(self.channels) == 1:
            return self.channels[0].to_json()
        out: dict[str, Any] = {"name": self.name, "joints": list(self.joints), "excitation": self.channels[0].excitation_json(),
                               "model": self.channels[0].model.source}
        out["excitation"].update({f"amplitude_{m.joint}": m.excitation.options.amplitude for m in self.channels})
        out["duration"] = sum(m.excitation.duration for m in self.channels)
        for m in self.channels:
            out.update({f"frf_{m.joint}": m.frf_json(), f"margins_{m.joint}": m.margins.to_json(),
                        f"model_margins_{m.joint}": None if m.model_margins is None else m.model_margins.to_json(),
                        f"linear_{m.joint}": m.linear, f"caveats_{m.joint}": [c.to_json() for c in m.caveats]})
        out.update(linear=self.linear, caveats=[{**c.to_json(), "joint": m.joint} for m in self.channels for c in m.caveats],
                   diverged=any(m.result is not None and m.result.diverged for m in self.channels), coupling=self.coupling.to_json())
        return json_safe(out)


def phase_deg(h: np.ndarray) -> np.ndarray:
    """The phase in degrees, unwrapped along the lines, the first in (-270, 90] (a double integrator's -180, not +180)."""
    h = np.asarray(h)
    ok = np.isfinite(h) & (h != 0)
    out = np.full(h.shape, np.nan)
    if np.any(ok):
        ph = np.degrees(np.unwrap(np.angle(h[ok])))
        first = ph[0]
        out[ok] = ph + 360.0 * np.ceil((-270.0 - first) / 360.0 + 1e-12) if first > 90.0 or first <= -270.0 else ph
    return out


def measure(s: Scenario, options: Options = Options(), progress=None) -> Measurement | Measurements:
    """`measure_all`, squeezed at the edge: a plant of one channel gives its `Measurement`."""
    out = measure_all(s, options, progress)
    return out.channels[0] if len(out.channels) == 1 else out


def measure_all(s: Scenario, options: Options = Options(), progress=None) -> Measurements:
    """Measure the scenario's loop in the frequency domain (see the module docstring): one experiment per channel, the
    excitation on that channel's command, every channel recorded.

    Args:
        progress: called as progress(simulated, total) [s] a few times a second of wall time while the loops run.

    Raises:
        InputError: bad options, a closed loop that is not stable, a run that diverges.
    """
    from .. import plant as plant_mod
    from ..plant.robot import per_joint
    from ..sim import runner

    rate = s.controller.rate
    n, _ = check_options(options, rate)
    plant = plant_mod.build(s)
    N = plant.n
    transient = options.transient if options.transient is not None else transient_periods(s, plant, n)
    ex = excitation(options, rate, transient)
    ms = s.replace(duration=(ex.ticks - 1) / rate)
    limits = per_joint(ms, plant, "controller.force_limit")
    if options.amplitudes is not None and len(options.amplitudes) != N:
        raise InputError("--amplitude", ",".join(f"{a:g}" for a in options.amplitudes),
                         f"{len(options.amplitudes)} amplitudes for {N} joints ({', '.join(plant.joints)}): give one, or one per joint in this order")
    each = [ex if options.amplitudes is None else excitation(dataclasses.replace(options, amplitude=a, amplitudes=None), rate, transient)
            for a in (options.amplitudes or (options.amplitude,) * N)]
    rest = _Rest() if N == 1 else _Rest(start=tuple(float(q) for q in plant.home[list(plant.qpos)]))
    name = (lambda base, j: base) if N == 1 else (lambda base, j: f"{base}_{plant.joints[j]}")  # noqa: E731
    channels, ps, sens, coh = [], np.zeros((0,)), None, None
    for j in range(N):
        ex = each[j]
        model = sampled_plant(ms, plant, j)
        ctrl = controller_of(ms, plant, j)
        done = j * ms.duration
        report = None if progress is None else (lambda piece, done=done: progress(done + (float(piece.t[-1]) if len(piece.t) else 0.0), N * ms.duration))
        force = ex.force if N == 1 else np.zeros((ex.ticks, N))
        if N > 1:
            force[:, j] = ex.force
        result = runner.whole(runner.run(ms, report, setpoint=None if options.move else rest, excitation=force))
        tr = result.trace
        if tr.interrupted_at is not None:  # Ctrl-C or SIGTERM during the run: no whole measurement to estimate from
            raise KeyboardInterrupt
        if result.diverged:
            raise InputError(s.source, "--amplitude", f"the measurement diverged at t = {result.diverged_at:g} s ({tr.divergence}): lower the amplitude")
        col = lambda base, i=j: tr[name(base, i)]  # noqa: E731
        load = tr["position_b"] if "position_b" in tr else col("position")
        w = col("force_excitation")
        f, responses, coh_x, coh_u, load_ps = estimate(ex, w, col("force_command"), col("sensor_position"), load)
        model_fr, model_load = model_responses(model, ctrl, f)
        frf = Frf(f, responses, np.minimum(coh_x, coh_u), coh_x, coh_u, load_ps, model_fr, model_load)
        measured = margins(f, responses["open_loop"])
        exact = model_margins(model, ctrl, low=min(1e-2, f[0] / 10)) if ctrl is not None else None
        coulomb = float(plant.model.dof_frictionloss[plant.channels[j].dof_a])  # the true plant's, at the driven joint
        own = tr if N == 1 else {"force": col("force"), "force_command": col("force_command")}
        notes = caveats(ms, ex, frf, measured, exact, model, ctrl, coulomb, own, plant.force_unit(j), float(limits[j]))
        channels.append(Measurement(ms, ex, frf, measured, exact, model, result, notes, plant.joints[j]))
        if sens is None:
            ps = np.zeros((len(f), N, N), dtype=complex)
            sens, coh = np.zeros_like(ps), np.zeros((len(f), N, N))
        for i in range(N):
            _, ps[:, i, j], cx = response(ex, w, col("sensor_position", i))
            _, sens[:, i, j], cu = response(ex, w, col("force_command", i))
            coh[:, i, j] = np.minimum(cx, cu)
    with np.errstate(divide="ignore", invalid="ignore"):
        P = ps @ np.linalg.inv(sens)
    f = channels[0].frf.frequency_hz
    return Measurements(tuple(channels), Coupling(plant.joints, f, ps, sens, coh, P, open_plant(ms, plant, f)))
