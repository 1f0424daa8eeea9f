"""Iterative learning control (``ffbench learn``): f_(j+1) = Q (f_j + alpha L e_j) over repeated trials.

- e_j: the error the sensor reports in trial j (setpoint minus reading).
- L, from a model: the inverse of the process sensitivity P S = P / (1 + C P),
  that is P^-1 + C, with P the sampled plant (delay included) inverted by
  ZPETC from the plant parameters times (1 + model_error), and C the PD(+I)
  law applied to the error. One trial then corrects the error the closed
  loop would leave, not just the plant's.
- L, without a model: a gain times the error `lead` samples ahead.
- Q: a zero-phase low-pass (Butterworth, forward and backward), which keeps
  what the model cannot follow from accumulating.

The learned force is added to the scenario's feedforward. After each trial,
on the error norm (rms of e_j):

- diverged: the trial's run diverged; or its error norm is over
  `WORSE_THAN_FIRST` times the first trial's (learning made it worse than not
  learning); or it rose in each of the last `RISING_TRIALS` trials and is
  over `ABOVE_BEST` times the best so far (sustained growth: a learning that
  diverges grows geometrically, trial after trial, where one that has reached
  its floor wobbles up and down). A learning that fell 3x and then rose by a
  few percent has not diverged.
- converged: the norm changed by under 1 % from the trial before; or no
  trial beat the best for `STALLED_TRIALS` trials (the floor of what L and Q
  can learn); or the norm is at the floor the simulation's rounding and the
  sensor leave (`floor`).
- stopped: the trials given ran out while it was still improving.

The best trial (lowest error norm) is kept: its total feedforward force is
fitted onto the feedforward basis (acceleration, velocity, Coulomb, jerk,
snap), evaluated where that force acts (after the input delay, at the middle
of the hold): gains that carry over to other moves, for a feedforward that
looks ahead by the delay plus half a period.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from . import inverse, runner, setpoint as setpoint_mod
from .errors import InputError
from .plant import build as build_plant
from .scenario import Scenario

STATES = ("converged", "stopped", "diverged")
#: Diverged: the error norm over this multiple of the first trial's.
WORSE_THAN_FIRST = 1.05
#: Diverged: the norm rose in each of this many trials in a row ...
RISING_TRIALS = 3
#: ... and is over this multiple of the best so far (a steady rise, not a wobble at the floor).
ABOVE_BEST = 1.2
#: Converged: no new best for this many trials.
STALLED_TRIALS = 3
#: Converged: the norm changed by less than this fraction from the trial before.
SETTLED_CHANGE = 0.01
#: Rounding floor of the error norm [m]: the physics matches the exact sampled loop to about 1e-11 of the motion.
ROUNDING_FLOOR = 1e-12


@dataclass
class Trial:
    """One trial: its error norm, maximum error and the learned signal it ran with."""

    index: int
    rms_error: float
    max_abs_error: float
    learned: np.ndarray = field(repr=False)
    error: np.ndarray = field(repr=False)
    t: np.ndarray = field(repr=False)
    feedforward: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))  # the total feedforward force [N]


@dataclass
class Learning:
    """The outcome of ``ffbench learn``.

    Attributes:
        scenario: the scenario learned on.
        trials: every trial, in order.
        state: "converged", "stopped" or "diverged" (see the module's docstring).
        reason: why it ended in that state.
        best: the index of the best trial (lowest error norm), the one the fit uses.
        gains: the best trial's feedforward fitted on the basis.
        fit_rms: rms residual of the basis fit [N].
        settings: the learning's settings (gain, lead, cutoff, model_error, trials).
    """

    scenario: Scenario
    trials: list[Trial]
    state: str
    reason: str
    best: int
    gains: dict[str, float]
    fit_rms: float
    settings: dict[str, Any] = field(default_factory=dict)

    @property
    def converged(self) -> bool:
        return self.state == "converged"

    @property
    def diverged(self) -> bool:
        return self.state == "diverged"

    @property
    def best_trial(self) -> Trial:
        return self.trials[self.best]

    @property
    def improvement(self) -> float:
        """The first trial's max error over the best trial's."""
        best = self.best_trial.max_abs_error
        return self.trials[0].max_abs_error / best if best else math.inf

    def to_json(self) -> dict[str, Any]:
        """The JSON layout of ``ffbench learn --json`` (non-finite numbers as "inf"/null)."""
        from .files import json_safe

        return json_safe({
            "name": self.scenario.name,
            "scenario": self.scenario.to_dict(),
            "settings": dict(self.settings),
            "state": self.state,
            "reason": self.reason,
            "best_trial": self.best,
            "improvement": self.improvement,
            "trials": [{"index": t.index, "rms_error": t.rms_error, "max_abs_error": t.max_abs_error} for t in self.trials],
            "gains": dict(self.gains),
            "fit_rms": self.fit_rms,
        })


def check_settings(s: Scenario, trials: int, gain: float, lead: int | None, cutoff: float | None, model_error) -> None:
    """Raise `InputError` (named by the CLI flag) for a setting learning cannot use."""
    if not isinstance(trials, int) or trials < 1:
        raise InputError("--trials", str(trials), "must be at least 1")
    if not (isinstance(gain, (int, float)) and math.isfinite(gain) and gain > 0):
        raise InputError("--gain", str(gain), "must be a finite number > 0 (the learning gain alpha)")
    if lead is not None and lead < 0:
        raise InputError("--lead", str(lead), "must be >= 0 samples")
    nyquist = s.controller.rate / 2
    if cutoff is not None and not (math.isfinite(cutoff) and 0 < cutoff < nyquist):
        raise InputError("--cutoff", str(cutoff), f"must be > 0 Hz and below the Nyquist frequency, {nyquist:g} Hz (half the control rate)")
    values = model_error.values() if isinstance(model_error, Mapping) else [model_error]
    for v in values:
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > -1):
            raise InputError("--model-error", str(model_error), "must be a finite number > -1 (the model's parameters are the plant's times 1 + error)")


def _learning_operator(s: Scenario, model_error, lead: int | None, gain: float):
    """L as a function of an error signal over the ticks."""
    c, rate = s.controller, s.controller.rate
    if lead is not None:
        def l_gain(e: np.ndarray) -> np.ndarray:
            out = np.zeros_like(e)
            out[: len(e) - lead] = e[lead:]
            return gain * out
        return l_gain

    from scipy import signal

    plant = build_plant(s)
    p = inverse.model_parameters(plant.params, model_error)
    A, B = inverse.plant_state_space(p, plant.two_mass)
    nx = A.shape[0]
    measured = 2 if plant.two_mass and c.measure == "b" else 0
    Phi, Gam, *_ = signal.cont2discrete((A, B, np.eye(nx), np.zeros((nx, 1))), 1.0 / rate, method="zoh")
    C = np.zeros((1, nx))
    C[0, measured] = 1.0
    num, den = signal.ss2tf(Phi, Gam, C, np.zeros((1, 1)))
    z = inverse.zpetc_design(num[0], den, s.delay_ticks, s.feedforward.zpetc_margin)

    def l_model(e: np.ndarray) -> np.ndarray:
        padded = np.concatenate([e, np.full(z.preview, e[-1])])
        plant_inverse = z.feedforward(padded)[: len(e)]
        feedback = c.kp * e + c.kv * np.gradient(e) * rate + c.ki / rate * np.cumsum(e)
        return gain * (plant_inverse + feedback)

    return l_model


def _q_filter(rate: float, cutoff: float | None):
    from scipy import signal

    fc = cutoff if cutoff else rate / 20
    b, a = signal.butter(2, fc, fs=rate)
    return lambda x: signal.filtfilt(b, a, x, padlen=min(3 * max(len(a), len(b)), len(x) - 1))


def fit_basis(s: Scenario, t: np.ndarray, force: np.ndarray, two_mass: bool) -> tuple[dict[str, float], float]:
    """Least-squares gains of a feedforward force on the setpoint's derivatives (samples in motion).

    The force computed at tick k acts after the input delay, over the period
    that follows: the derivatives are taken at t + (delay ticks + 1/2) / rate.
    """
    sp = setpoint_mod.build(s).sample(t + (s.delay_ticks + 0.5) / s.controller.rate)
    names = ["kfa", "kfv", "kfc"] + (["kfj", "kfs"] if two_mass else [])
    cols = {"kfa": sp.acceleration, "kfv": sp.velocity, "kfc": np.sign(sp.velocity), "kfj": sp.jerk, "kfs": np.broadcast_to(sp.snap, t.shape)}
    moving = np.abs(sp.velocity) > 1e-9
    A = np.column_stack([cols[n][moving] for n in names])
    theta, *_ = np.linalg.lstsq(A, force[moving], rcond=None)
    resid = force[moving] - A @ theta
    return dict(zip(names, map(float, theta))), float(np.sqrt(np.mean(resid**2))) if len(resid) else 0.0


def floor(s: Scenario) -> float:
    """The error norm below which there is nothing left to learn [m]: rounding, or what the sensor alone reports."""
    sensor = math.sqrt(s.sensor.noise**2 + s.sensor.resolution**2 / 12)
    return max(ROUNDING_FLOOR, 2.0 * sensor)


def _verdict(trials: list[Trial], best: int, level: float) -> tuple[str, str] | None:
    """The state after the latest trial, with its reason, or None to go on learning."""
    now = trials[-1]
    j = now.index
    if not math.isfinite(now.rms_error):
        return "diverged", f"trial {j}'s run diverged"
    if now.rms_error <= level:
        return "converged", f"the error norm {now.rms_error:.3g} m is at the floor of rounding and the sensor ({level:.3g} m)"
    if j == 0:
        return None
    first, prev = trials[0].rms_error, trials[-2].rms_error
    if now.rms_error > WORSE_THAN_FIRST * first:
        return "diverged", f"trial {j}'s error norm {now.rms_error:.3g} m is above the first trial's ({first:.3g} m): learning made it worse"
    norms = [t.rms_error for t in trials]
    rising = len(norms) > RISING_TRIALS and all(b > a for a, b in zip(norms[-RISING_TRIALS - 1 :], norms[-RISING_TRIALS:]))
    if rising and now.rms_error > ABOVE_BEST * norms[best]:
        return "diverged", f"the error norm rose for {RISING_TRIALS} trials, to {now.rms_error / norms[best]:.3g}x the best (trial {best})"
    if abs(now.rms_error - prev) <= SETTLED_CHANGE * prev:
        return "converged", f"the error norm changed by under {SETTLED_CHANGE:.0%} from trial {j - 1}"
    if j - best >= STALLED_TRIALS:
        return "converged", f"no trial beat trial {best} for {STALLED_TRIALS} trials: the floor of what L and Q learn"
    return None


def learn(
    s: Scenario,
    trials: int = 10,
    gain: float = 1.0,
    lead: int | None = None,
    cutoff: float | None = None,
    model_error=0.0,
) -> Learning:
    """Run up to `trials` trials of iterative learning on the scenario's move (see the module's docstring)."""
    from .plant import build_lumped

    build_lumped(s, "ffbench learn")
    check_settings(s, trials, gain, lead, cutoff, model_error)
    L = _learning_operator(s, model_error, lead, gain)
    Q = _q_filter(s.controller.rate, cutoff)
    f = np.zeros(s.n_ticks)
    out: list[Trial] = []
    best = 0
    level = floor(s)
    state, reason = "stopped", f"the {trials} trials ran out while the error was still improving"
    for j in range(trials):
        tr = runner.whole(runner.run(s, learned=f)).trace
        e = tr["setpoint"] - tr["sensor_position"]
        if len(e) < s.n_ticks:  # the trial diverged: nothing to learn from
            out.append(Trial(j, math.inf, math.inf, f.copy(), e, tr.t, tr["force_feedforward"]))
        else:
            out.append(Trial(j, float(np.sqrt(np.mean(e**2))), float(np.max(np.abs(e))), f.copy(), e, tr.t, tr["force_feedforward"]))
            if out[-1].rms_error < out[best].rms_error:
                best = j
        verdict = _verdict(out, best, level)
        if verdict:
            state, reason = verdict
            break
        f = Q(f + L(e))
    if state == "stopped" and trials == 1:
        reason = "one trial: nothing learned yet"
    b = out[best]
    gains, fit_rms = fit_basis(s, b.t, b.feedforward, build_plant(s).two_mass) if math.isfinite(b.rms_error) else ({}, math.nan)
    settings = {"trials": trials, "gain": gain, "lead": lead, "cutoff": cutoff if cutoff else s.controller.rate / 20, "model_error": model_error}
    return Learning(s, out, state, reason, best, gains, fit_rms, settings)
