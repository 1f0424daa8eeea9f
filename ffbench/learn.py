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

The learned force is added to the scenario's feedforward. Learning stops at
convergence (the error norm improves by less than 1 %) or after the trials
given; a trial whose error norm grows by more than 5 % is a divergence,
reported, and learning stops. The converged signal is fitted onto the
feedforward basis (acceleration, velocity, Coulomb, jerk, snap): gains that
carry over to other moves.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import inverse, runner, setpoint as setpoint_mod
from .plant import build as build_plant
from .scenario import Scenario


@dataclass
class Trial:
    """One trial: its error norm, maximum error and the learned signal it ran with."""

    index: int
    rms_error: float
    max_abs_error: float
    learned: np.ndarray = field(repr=False)
    error: np.ndarray = field(repr=False)
    t: np.ndarray = field(repr=False)


@dataclass
class Learning:
    scenario: Scenario
    trials: list[Trial]
    converged: bool
    diverged: bool
    gains: dict[str, float]
    fit_rms: float  # rms residual of the basis fit [N]

    @property
    def improvement(self) -> float:
        return self.trials[0].max_abs_error / self.trials[-1].max_abs_error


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
    if fc >= rate / 2:
        return lambda x: x
    b, a = signal.butter(2, fc, fs=rate)
    return lambda x: signal.filtfilt(b, a, x, padlen=min(3 * max(len(a), len(b)), len(x) - 1))


def fit_basis(s: Scenario, t: np.ndarray, force: np.ndarray, two_mass: bool) -> tuple[dict[str, float], float]:
    """Least-squares gains of a feedforward force on the setpoint's derivatives (samples in motion)."""
    sp = setpoint_mod.build(s).sample(t + 0.5 / s.controller.rate)
    names = ["kfa", "kfv", "kfc"] + (["kfj", "kfs"] if two_mass else [])
    cols = {"kfa": sp.acceleration, "kfv": sp.velocity, "kfc": np.sign(sp.velocity), "kfj": sp.jerk, "kfs": np.broadcast_to(sp.snap, t.shape)}
    moving = np.abs(sp.velocity) > 1e-9
    A = np.column_stack([cols[n][moving] for n in names])
    theta, *_ = np.linalg.lstsq(A, force[moving], rcond=None)
    resid = force[moving] - A @ theta
    return dict(zip(names, map(float, theta))), float(np.sqrt(np.mean(resid**2))) if len(resid) else 0.0


def learn(
    s: Scenario,
    trials: int = 10,
    gain: float = 1.0,
    lead: int | None = None,
    cutoff: float | None = None,
    model_error=0.0,
) -> Learning:
    """Run up to `trials` trials of iterative learning on the scenario's move."""
    L = _learning_operator(s, model_error, lead, gain)
    Q = _q_filter(s.controller.rate, cutoff)
    f = np.zeros(s.n_ticks)
    out: list[Trial] = []
    converged = diverged = False
    for j in range(trials):
        res = runner.run(s, learned=f)
        tr = res.trace
        e = tr["setpoint"] - tr["sensor_position"]
        if len(e) < s.n_ticks:  # the trial diverged: nothing to learn from
            out.append(Trial(j, float("inf"), float("inf"), f.copy(), e, tr.t))
            diverged = True
            break
        out.append(Trial(j, float(np.sqrt(np.mean(e**2))), float(np.max(np.abs(e))), f.copy(), e, tr.t))
        if j > 0:
            prev, now = out[-2].rms_error, out[-1].rms_error
            if now > 1.05 * prev:
                diverged = True
                break
            if now > 0.99 * prev:
                converged = True
                break
        f = Q(f + L(e))
    last = out[-1]
    two = build_plant(s).two_mass
    total = runner.run(s, learned=last.learned).trace["force_feedforward"]
    gains, fit_rms = fit_basis(s, last.t, total, two)
    return Learning(s, out, converged, diverged, gains, fit_rms)
