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
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import InputError
from ..scenario import Scenario
from .caveats import caveats
from .caveats import Caveat, GAUSSIAN_SIGN, equivalent_damping  # noqa: F401  (re-exported: the names users import from here)
from .excitation import Excitation, Frf, estimate, excitation, response
from .excitation import Options, RESPONSES, check_options  # noqa: F401  (re-exported: the names users import from here)
from .sampled import Margins, SampledPlant, margins, model_margins, model_responses, open_plant, sampled_plant, transient_periods
from .sampled import controller_of  # noqa: F401  (re-exported: the names users import from here)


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
