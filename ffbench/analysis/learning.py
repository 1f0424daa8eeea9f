"""Iterative learning control (``ffbench learn``): f_(j+1) = Q (f_j + alpha L e_j) over repeated trials.

The design works on the loop's exact lifted model (BACKGROUND.md section 6):
over a trial of N ticks the sampled closed loop (the lumped plant with the
parameters times 1 + model_error, discretised exactly with the zero-order
hold, the input delay line, the PD(+I) law) maps the learned force samples f
to the tracking error samples linearly, e = e0 - J f, with J the N x N
lower-triangular Toeplitz matrix of its impulse response (`Lifted`). The
error is the sensor's (r - reading), or the load's (r - x_B) where the
scenario's feedforward targets B of a two-mass plant. J feeds back the
joint's velocity (sensor.velocity = "measured"); with a velocity by
difference, sensor noise or resolution it is the loop's linear part only.

A plant without a lumped model (a robot, a user's MJCF of several joints) learns per channel: channel j's
learned force from its own error, on the lifted model of MuJoCo's linearisation of the loop about the home
pose (`linearised`: the diagonal of the MIMO lifted model, whose (ticks N)^2 entries are not needed), each
channel's step chosen on its own model. Coupling and the change of the inertia along the move are not in
those models, so no contraction is guaranteed; the norm is the rms over every channel (each in its own
unit), `Trial.rms_channels` each channel's. On decoupled axes (an XY stage) each axis learns exactly as
the one-joint plant it is. lq needs the lumped model (it inverts its transfer function).

Where the lumped design cannot guarantee contraction over the model-error range, the model is
re-identified from trial 0 (`identify`, ``ffbench fit``) and the learner redesigned on it.

Methods (L):
- norm-optimal (default; Amann, Owens and Rogers 1996): each update minimises
  ||e_(j+1)||^2 + w ||f_(j+1) - f_j||^2 on the model, L = (J^T J + w I)^-1 J^T,
  solved exactly over the finite horizon by a backward Riccati recursion. On
  an exact model the trial map I - J L = w (J J^T + w I)^-1 never grows the
  error, for any w > 0. w = `WEIGHT` ||J||^2: the error is learned at every
  frequency where the loop's gain |J| is above a hundredth of its largest,
  slowly where it is below (there its components shrink by w / (|J|^2 + w)
  per trial).
- inverse: the same with w = `INVERSE_WEIGHT` ||J||^2, the lifted inverse (one
  trial on an exact model; it amplifies model error).
- lq: today's frequency-domain learner, L = P^-1 (ZPETC of the sampled
  plant) + C (the feedback law), with the zero-phase Butterworth Q filter run
  without end padding (`scipy.signal.filtfilt` pads by odd reflection by
  default, which fed the end of the trial back into itself: a trial map of
  spectral radius 1.8-2.1 on notes-pd-order2).
- `lead` (no model): L = gain times the error `lead` samples ahead, with Q.

Before the first learned trial the trial map's contraction is predicted (see
`Design`): its norm on the model and at worst over the model-error range (the
design must tolerate plants whose parameters are the model's divided by
1 +- |model_error|, all together and one at a time): the lifted map's for
short trials, sup over frequency of |Q (1 - alpha L J)| for long ones; for lq
and lead also the spectral radius of the lifted map of the learned force,
Q (I - alpha L J), the trial's ends included. Where the norm-optimal
condition fails over the range the weight is raised (`FALLBACK`) until it
holds; where no weight makes it hold, the learner says so, and a trial that
makes the error worse than the best sends it back to the best trial with a
quarter of the step (`BACKOFFS`). Each update's step is the one that
minimises the model's predicted error (at most 1; `lead` keeps its step,
it has no model). Beside each trial: the
measured ratio rms_j / rms_base (base: the trial the update was computed
from, the one before unless backing off) and the ratio the model predicted
for it (worst over the range too).

States, by one norm (rms of the error):
- diverged: a trial's run diverged; or the norm is over `WORSE_THAN_FIRST`
  times the first trial's; or it rose in each of the last `RISING_TRIALS`
  trials and is over `ABOVE_BEST` times the best (geometric growth).
- converged: the norm is at most `CONVERGED` of the first trial's, or at the
  floor that rounding and the sensor leave (`floor`).
- stalled: no trial beat the best for `STALLED_TRIALS` trials, or the norm
  changed by under `SETTLED_CHANGE`, above those levels: the floor is named
  (sensor noise or encoder resolution, Coulomb friction, which the linear J
  does not have, the Q cut-off, or the finite horizon: what no force within
  the trial can reach on the model).
- stopped: the trials ran out while it was still improving.

Only a converged or stalled learn's best trial is fitted onto the
feedforward basis (acceleration, velocity, Coulomb, jerk, snap), evaluated
where that force acts (after the input delay, at the middle of the hold):
gains that carry over to other moves, with the fit's rms residual.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import numpy as np

from ..plan import feedforward, inverse, setpoint as setpoint_mod
from ..plant import linear
from ..sim import runner
from ..errors import InputError
from ..plant import Plant
from ..scenario import Scenario

METHODS = ("norm-optimal", "inverse", "lq")
STATES = ("converged", "stalled", "stopped", "diverged")
#: Norm-optimal input weight w over ||J||^2.
WEIGHT = 1e-6
#: The inverse method's w over ||J||^2: regularised against rounding only.
INVERSE_WEIGHT = 1e-12
#: Where the condition fails over the model-error range, w is multiplied by this, at most `FALLBACKS` times.
FALLBACK = 10.0
FALLBACKS = 8
#: A model-based learner whose trial is worse than the best goes back to the best with a quarter of the step, at most this often in a row.
BACKOFFS = 3
#: Diverged: the error norm over this multiple of the first trial's.
WORSE_THAN_FIRST = 1.05
#: Diverged: the norm rose in each of this many trials in a row ...
RISING_TRIALS = 3
#: ... and is over this multiple of the best so far (a steady rise, not a wobble at the floor).
ABOVE_BEST = 1.2
#: Converged: the error norm at most this fraction of the first trial's.
CONVERGED = 1e-3
#: Stalled: no new best for this many trials ...
STALLED_TRIALS = 3
#: ... or the norm changed by less than this fraction from the trial before.
SETTLED_CHANGE = 0.01
#: Rounding floor of the error norm [m]: the physics matches the exact sampled loop to about 1e-11 of the motion.
ROUNDING_FLOOR = 1e-12


@dataclass
class Trial:
    """One trial: its error norm, maximum error, the learned signal it ran with, and its rate.

    `measured_ratio` is rms_j / rms_base (the trial its update was computed from: the one before, unless
    the learner backed off to the best); `predicted_ratio` what the model predicted for it
    (`predicted_worst`: at worst over the model-error range); NaN for trial 0.
    """

    index: int
    rms_error: float
    max_abs_error: float
    learned: np.ndarray = field(repr=False)
    error: np.ndarray = field(repr=False)
    t: np.ndarray = field(repr=False)
    feedforward: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))  # the total feedforward force [N]
    measured_ratio: float = math.nan
    predicted_ratio: float = math.nan
    predicted_worst: float = math.nan
    rms_channels: list[float] = field(default_factory=list)  # each channel's rms error (a plant of several joints: in their order)


@dataclass
class Learning:
    """The outcome of ``ffbench learn``.

    Attributes:
        scenario: the scenario learned on.
        trials: every trial, in order.
        state: one of `STATES` (see the module's docstring).
        reason: why it ended in that state.
        best: the index of the best trial (lowest error norm), the one the fit uses.
        gains: the best trial's feedforward fitted on the basis (empty unless converged or stalled, and for several channels).
        fit_rms: rms residual of the basis fit [N].
        settings: the learning's settings (method, weight, gain, lead, cutoff, model_error, trials).
        contraction: the predicted contraction per trial before the first learned one (see `Design`).
        inverse_force: the force the plant's exact sampled inverse needs at each tick [N] (None: not known).
        floor: the stalled learn's floor ("" otherwise).
        identified: the model re-identified from trial 0 where the design could not guarantee contraction over the
            model-error range (`Identified`; None: the model was kept). `contraction` and `settings` are then the new design's.
    """

    scenario: Scenario
    trials: list[Trial]
    state: str
    reason: str
    best: int
    gains: dict[str, float]
    fit_rms: float
    settings: dict[str, Any] = field(default_factory=dict)
    contraction: dict[str, Any] = field(default_factory=dict)
    inverse_force: np.ndarray | None = field(default=None, repr=False)
    floor: str = ""
    identified: "Identified | None" = None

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
        """The first trial's error norm (rms) over the best trial's: the norm the best trial is chosen by."""
        best = self.best_trial.rms_error
        return self.trials[0].rms_error / best if best else math.inf

    def to_json(self) -> dict[str, Any]:
        """The JSON layout of ``ffbench learn --json`` (non-finite numbers as "inf"/null)."""
        from ..files import json_safe

        return json_safe({
            "name": self.scenario.name,
            "scenario": self.scenario.to_dict(),
            "settings": dict(self.settings),
            "contraction": dict(self.contraction),
            "state": self.state,
            "reason": self.reason,
            "floor": self.floor,
            "best_trial": self.best,
            "improvement": self.improvement,
            "trials": [{"index": t.index, "rms_error": t.rms_error, "max_abs_error": t.max_abs_error, "measured_ratio": t.measured_ratio,
                        "predicted_ratio": t.predicted_ratio, "predicted_worst": t.predicted_worst, "rms_channels": t.rms_channels} for t in self.trials],
            "gains": dict(self.gains),
            "fit_rms": self.fit_rms,
            "identified": self.identified.to_json() if self.identified else None,
        })


def check_settings(s: Scenario, trials: int, gain: float, lead: int | None, cutoff: float | None, model_error, method: str, weight: float | None) -> None:
    """Raise `InputError` (named by the CLI flag) for a setting learning cannot use."""
    if not isinstance(trials, int) or trials < 1:
        raise InputError("--trials", str(trials), "must be at least 1")
    if not (isinstance(gain, (int, float)) and math.isfinite(gain) and gain > 0):
        raise InputError("--gain", str(gain), "must be a finite number > 0 (the learning gain alpha)")
    if lead is not None and lead < 0:
        raise InputError("--lead", str(lead), "must be >= 0 samples")
    if method not in METHODS:
        raise InputError("--method", str(method), f"must be one of {', '.join(METHODS)}")
    if weight is not None and not (math.isfinite(weight) and weight > 0):
        raise InputError("--weight", str(weight), "must be a finite number > 0 (norm-optimal's w over ||J||^2)")
    nyquist = s.controller.rate / 2
    if cutoff is not None and not (math.isfinite(cutoff) and 0 < cutoff < nyquist):
        raise InputError("--cutoff", str(cutoff), f"must be > 0 Hz and below the Nyquist frequency, {nyquist:g} Hz (half the control rate)")
    values = model_error.values() if isinstance(model_error, Mapping) else [model_error]
    for v in values:
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > -1):
            raise InputError("--model-error", str(model_error), "must be a finite number > -1 (the model's parameters are the plant's times 1 + error)")


# -- the lifted model ----------------------------------------------------------------------


@dataclass(frozen=True)
class Lifted:
    """The lifted model of one trial: (J f)_k = C x_k, x_(k+1) = A x_k + B f_k from x_0 = 0.

    Attributes:
        A, B, C: the sampled closed loop (`ffbench.plant.linear.closed_loop` on the model's one-period map),
            the feedforward force in, the target body's position out.
        h: J's first column, the impulse response (h_0 = 0: the hold; a delay of n ticks adds n more zeros).
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    h: np.ndarray

    def __matmul__(self, f: np.ndarray) -> np.ndarray:
        from scipy import signal

        return signal.fftconvolve(self.h, f)[: len(f)]

    def transpose(self, e: np.ndarray) -> np.ndarray:
        """J^T e."""
        from scipy import signal

        return np.ascontiguousarray(signal.fftconvolve(self.h, e[::-1])[: len(e)][::-1])

    def response(self, w: np.ndarray) -> np.ndarray:
        """The loop's frequency response C (e^jw I - A)^-1 B at w [rad per tick]."""
        n = len(self.B)
        Z = np.exp(1j * w)[:, None, None] * np.eye(n) - self.A
        return np.linalg.solve(Z, np.broadcast_to(self.B, (len(w), n)).astype(complex)[..., None])[..., 0] @ self.C

    def matrix(self) -> np.ndarray:
        """J as a dense N x N matrix (for short trials)."""
        from scipy.linalg import toeplitz

        return toeplitz(self.h, np.zeros(len(self.h)))

    @property
    def stable(self) -> bool:
        return bool(np.max(np.abs(np.linalg.eigvals(self.A))) < 1.0)

    def norm(self) -> float:
        """||J||, the largest singular value (power iteration on J^T J; 60 steps fix it to well under a percent)."""
        v = np.ones(len(self.h))
        sigma = 0.0
        for _ in range(60):
            u = self.transpose(self @ v)
            sigma, v = math.sqrt(np.linalg.norm(u)), u / np.linalg.norm(u)
        return sigma


def _tick(p: Mapping[str, float], plant: Plant, rate: float) -> tuple[np.ndarray, np.ndarray]:
    """The model's exact zero-order-hold map over one period, in MuJoCo's state order (qpos, qvel)."""
    from scipy.linalg import expm

    A, B = inverse.plant_state_space(p, plant.two_mass)
    ch, nv = plant.channels[0], plant.model.nv
    n = A.shape[0]
    # Phi and Gam in one matrix exponential of [[A, B], [0, 0]] / rate.
    E = expm(np.block([[A, B], [np.zeros((1, n + 1))]]) / rate)
    order = [ch.qpos_a, nv + ch.dof_a] + ([ch.qpos_b, nv + ch.dof_b] if plant.two_mass else [])
    Phi, Gam = np.zeros((2 * nv, 2 * nv)), np.zeros((2 * nv, plant.model.nu))
    Phi[np.ix_(order, order)] = E[:n, :n]
    Gam[order, ch.actuator] = E[:n, n]
    return Phi, Gam


def target_b(s: Scenario, plant: Plant) -> bool:
    """The learned error is the load's (r - x_B): a two-mass plant whose feedforward targets B."""
    return plant.two_mass and s.feedforward.target == "b"


def lifted(s: Scenario, plant: Plant, p: Mapping[str, float]) -> Lifted:
    """The lifted model of the scenario's loop with the lumped parameters `p` (see `Lifted`)."""
    A, Bf = linear.closed_loop(plant, s, _tick(p, plant, s.controller.rate))
    ch = plant.channels[0]
    return _channel(A, Bf, 0, ch.qpos_b if target_b(s, plant) else ch.qpos_a, s.n_ticks)


def _channel(A: np.ndarray, Bf: np.ndarray, j: int, out: int, n: int) -> Lifted:
    """The lifted model of channel j of a sampled closed loop x+ = A x + Bf f: its force in, the position at state `out` out."""
    C = np.zeros(A.shape[0])
    C[out] = 1.0
    B = Bf[:, j]
    h = np.zeros(n)
    x = B.copy()
    for k in range(1, n):
        h[k] = C @ x
        x = A @ x
    return Lifted(A, B, C, h)


def linearised(s: Scenario, plant: Plant) -> list[Lifted]:
    """Per channel, the lifted model of MuJoCo's linearisation of the loop about the home pose (`linear.closed_loop`):
    channel j's learned force in, its joint's position out, the other channels' feedback closed but their
    forces and errors not modelled (the diagonal of the MIMO lifted model: coupling is left out, as is the
    change of the robot's inertia along the move)."""
    A, Bf = linear.closed_loop(plant, s)
    return [_channel(A, Bf, j, ch.qpos_a, s.n_ticks) for j, ch in enumerate(plant.channels)]


def error_range(plant: Plant, model: Mapping[str, float], model_error) -> list[dict[str, float]]:
    """The plants the design must tolerate: the model's parameters over 1 +- |error|, all together and one at a time."""
    from ..scenario import INERTIAS

    linear_keys = [k for k in model if k != "coulomb"]
    named = {INERTIAS.get(k, k): v for k, v in model_error.items()} if isinstance(model_error, Mapping) else {}
    size = {k: abs(named.get(k, 0.0) if isinstance(model_error, Mapping) else model_error) for k in linear_keys}
    out = []
    for sign in (1.0, -1.0):
        groups = [linear_keys] + ([[k] for k in linear_keys] if len(linear_keys) > 1 else [])
        for group in groups:
            if any(size[k] for k in group):
                out.append({k: v / (1.0 + sign * size[k]) if k in group else v for k, v in model.items()})
    return out


class NormOptimal:
    """The norm-optimal update Δf = (J^T J + w I)^-1 J^T e, exact over the horizon: the LQ tracking problem
    min sum_k (e_k - C x_k)^2 + w Δf_k^2 on the lifted model's state space, by a backward Riccati recursion."""

    def __init__(self, model: Lifted, w: float):
        A, B, C = model.A, model.B, model.C
        n, N = len(B), len(model.h)
        self.model, self.w = model, w
        self.K, self.r = np.zeros((N, n)), np.ones(N)
        P, CC = np.outer(C, C), np.outer(C, C)
        for k in range(N - 2, -1, -1):
            PB = P @ B
            self.r[k] = w + B @ PB
            self.K[k] = PB @ A / self.r[k]
            P = CC + A.T @ P @ A - self.r[k] * np.outer(self.K[k], self.K[k])
            P = 0.5 * (P + P.T)

    def __call__(self, e: np.ndarray) -> np.ndarray:
        A, B, C = self.model.A, self.model.B, self.model.C
        At, K, r = A.T, self.K, self.r
        N = len(e)
        g = np.zeros(N)
        s = C * e[-1]
        for k in range(N - 2, -1, -1):
            Bs = B @ s
            g[k] = Bs / r[k]
            s = C * e[k] + At @ s - K[k] * Bs
        u = np.zeros(N)
        x = np.zeros(len(B))
        for k in range(N - 1):
            u[k] = g[k] - K[k] @ x
            x = A @ x + B * u[k]
        return u


def _lq_operator(s: Scenario, plant: Plant, p: Mapping[str, float], lead: int | None) -> Callable[[np.ndarray], np.ndarray]:
    """The lq learner's L (P^-1 by ZPETC, plus the feedback law C), or without a model the error `lead` samples ahead."""
    c, rate = s.controller, s.controller.rate
    if lead is not None:
        def l_lead(e: np.ndarray) -> np.ndarray:
            out = np.zeros_like(e)
            out[: len(e) - lead] = e[lead:]
            return out
        return l_lead

    from scipy import signal

    ch = plant.channels[0]
    Phi, Gam = _tick(p, plant, rate)
    out = np.zeros((1, Phi.shape[0]))
    out[0, ch.qpos_b if c.measure == "b" else ch.qpos_a] = 1.0
    num, den = signal.ss2tf(Phi, Gam[:, [ch.actuator]], out, np.zeros((1, 1)))
    z = inverse.zpetc_design(num[0], den, s.delay_ticks, s.feedforward.zpetc_margin)

    def l_model(e: np.ndarray) -> np.ndarray:
        padded = np.concatenate([e, np.full(z.preview, e[-1])])
        return z.feedforward(padded)[: len(e)] + c.kp * e + c.kv * np.gradient(e) * rate + c.ki / rate * np.cumsum(e)

    return l_model


def _q_filter(rate: float, cutoff: float) -> Callable[[np.ndarray], np.ndarray]:
    """Zero-phase Butterworth low-pass, forward and backward, without end padding (odd padding feeds the trial's end back into itself)."""
    from scipy import signal

    b, a = signal.butter(2, cutoff, fs=rate)
    return lambda x: signal.filtfilt(b, a, x, padtype=None)


@dataclass
class Design:
    """The learning operator: the update f -> f_next from the trial's error, and its predicted contraction.

    contraction: "nominal" and "worst": the trial map's norm on the model and at worst over the model-error
    range (`lifted`: the dense lifted map, for trials of at most `DENSE_TICKS`, past the first ticks no force
    reaches; else sup over frequency of |Q (1 - alpha L J)|; None where the feedback loop is unstable and the
    trial long); "halving_below_hz": up to which frequency the error halves per trial on the model;
    "radius": the spectral radius of the lifted map of the learned force (lq and lead: the trial's ends
    included); "guaranteed": the worst norm is at most 1; "note": what the design did, or could not do.
    """

    update: Callable[[np.ndarray, np.ndarray], np.ndarray]
    model: Lifted
    family: list[Lifted]
    contraction: dict[str, Any]
    settings: dict[str, Any]


#: Trials of at most this many ticks are checked on the dense lifted map (exact, the trial's ends included); longer
#: ones in the frequency domain, on the trial's interior.
DENSE_TICKS = 1200


def _power_norm(apply: Callable[[np.ndarray], np.ndarray], apply_t: Callable[[np.ndarray], np.ndarray], n: int, steps: int = 100) -> float:
    """The spectral norm of a linear map from its products (power iteration on A^T A)."""
    v = np.random.default_rng(0).standard_normal(n)
    sigma = 0.0
    for _ in range(steps):
        u = apply_t(apply(v))
        size = np.linalg.norm(u)
        if size == 0:
            return 0.0
        sigma, v = math.sqrt(size), u / size
    return sigma


def _radius(apply: Callable[[np.ndarray], np.ndarray], n: int, steps: int = 300) -> float:
    """The spectral radius of a linear map: the mean growth per step of its powers, over the second half of `steps`."""
    v = np.random.default_rng(0).standard_normal(n)
    logs = []
    for _ in range(steps):
        v = apply(v)
        size = float(np.linalg.norm(v))
        if not 0 < size < math.inf:
            return 0.0 if size == 0 else math.inf
        logs.append(math.log(size))
        v /= size
    return math.exp(float(np.mean(logs[steps // 2 :])))


def _halving(omega: np.ndarray, mag: np.ndarray, rate: float) -> float:
    """Up to which frequency [Hz] the trial map at least halves the error (0: not even at the lowest)."""
    above = np.nonzero(mag > 0.5)[0]
    top = omega[above[0] - 1] if len(above) and above[0] > 0 else (omega[-1] if not len(above) else 0.0)
    return float(top * rate / (2 * math.pi))


def _design(s: Scenario, plant: Plant, method: str, weight: float | None, gain: float, lead: int | None, cutoff: float | None, model_error,
            p: Mapping[str, float] | None = None, models: tuple[Lifted, list[Lifted]] | None = None) -> Design:
    """The learner on the model `p` (None: the plant's parameters times 1 + model_error) that must tolerate `model_error` (`error_range`),
    or on `models`: a lifted model and the range it must tolerate (a channel of a plant without a lumped model)."""
    if models is None:
        p = inverse.model_parameters(plant.params, model_error) if p is None else p
        models = lifted(s, plant, p), [lifted(s, plant, q) for q in error_range(plant, p, model_error)]
    model, family = models
    N, rate = s.n_ticks, s.controller.rate
    model_based = lead is None and method != "lq"
    dense = N <= DENSE_TICKS
    stable = model.stable and all(m.stable for m in family)
    size = 2 * N
    omega = 2 * math.pi * np.arange(size // 2 + 1) / size
    G = [m.response(omega) for m in [model] + family] if stable and not dense else []
    norm2 = (float(np.abs(G[0]).max()) if G else model.norm()) ** 2  # a stable loop's ||J||: its peak gain, to which a long trial's tends
    w = (weight if weight is not None else WEIGHT if method == "norm-optimal" else INVERSE_WEIGHT) * norm2
    fc = cutoff if cutoff else (None if model_based else rate / 20)
    lag = int(np.argmax(model.h != 0))  # the first ticks' error no force in the trial reaches
    delta = np.zeros(N)
    delta[N // 2] = 1.0

    Q = _q_filter(rate, fc) if fc else (lambda x: x)
    lq = None if model_based else _lq_operator(s, plant, p, lead)
    mats = [m.matrix() for m in [model] + family] if dense else []

    def rates(w: float) -> tuple[list[float], float, float | None]:
        """The trial map's norm on the model and each plant of the range, its halving band, the lifted radius (lq, lead)."""
        from scipy import signal

        radius = None
        if lq is not None:
            radius = _radius(lambda f: Q(f - gain * lq(model @ f)), N)
        if dense:
            I = np.eye(N)
            J = mats[0]
            Lm = gain * np.linalg.solve(J.T @ J + w * I, J.T) if lq is None else np.column_stack([gain * lq(col) for col in I])
            Qm = np.column_stack([Q(col) for col in I]) if fc else I
            if fc:  # the learned force's map Q (I - alpha L J): its convergence
                maps = [Qm - Qm @ Lm @ J for J in mats]
            else:  # the error's map I - alpha J L, past the first ticks that nothing reaches
                maps = [(I - J @ Lm)[lag:, lag:] for J in mats]
            norms = [_power_norm(lambda v, M=M: M @ v, lambda v, M=M: M.T @ v, len(M)) for M in maps]
            return norms, math.nan, radius
        if not G:
            return [], math.nan, radius
        if lq is None:
            Lw = gain * np.conj(G[0]) / (np.abs(G[0]) ** 2 + w)
        else:
            k = lq(delta)
            buf = np.zeros(size)
            buf[: N - N // 2], buf[size - N // 2 :] = k[N // 2 :], k[: N // 2]
            Lw = gain * np.fft.rfft(buf)
        Qw = np.abs(signal.freqz(*signal.butter(2, fc, fs=rate), worN=omega)[1]) ** 2 if fc else 1.0
        mags = [np.abs(Qw * (1 - Lw * g)) for g in G]
        return [float(m.max()) for m in mags], _halving(omega, mags[0], rate), radius

    note = ""
    norms, band, radius = rates(w)

    def holds(norms, radius) -> bool:
        return (not norms or max(norms) <= 1.0 + 1e-9) and (radius is None or radius < 1.0)

    ok = holds(norms, radius)
    if not ok and model_based:  # the safe design: a larger weight (kept only where it makes the map contract)
        first = (w, norms, band)
        for _ in range(FALLBACKS):
            w *= FALLBACK
            norms, band, radius = rates(w)
            if holds(norms, radius):
                ok, note = True, f"raised w to {w / norm2:.3g} ||J||^2 so that the trial map contracts over the model-error range"
                break
        if not ok:
            w, norms, band = first
    if not ok:
        note = "the trial map is not predicted to contract" + (f" (norm up to {max(norms):.4g})" if norms else "") + (
            f" (lifted spectral radius {radius:.3g})" if radius is not None and radius >= 1 else "") + (
            "" if lead is not None else "; a trial that makes the error worse sends the learner back to the best trial with a quarter of the step")
    elif not norms:
        note = "the feedback loop is unstable: no frequency-domain bound; the per-trial prediction on the lifted model stands"
    L = NormOptimal(model, w) if model_based else lq
    contraction = {"nominal": norms[0] if norms else None, "worst": max(norms) if norms else None, "lifted": dense,
                   "halving_below_hz": None if math.isnan(band) else band, "radius": radius, "guaranteed": bool(ok and norms), "note": note}
    settings = {"method": "lead" if lead is not None else method, "weight": w / norm2 if model_based else None, "norm_J": math.sqrt(norm2), "cutoff": fc}

    def update(f: np.ndarray, e: np.ndarray) -> np.ndarray:
        return Q(f + gain * L(e))

    return Design(update, model, family, contraction, settings)


@dataclass
class Identified:
    """The model re-identified from a trial (`identify`): the lumped parameters before and after, and what the new design tolerates.

    Attributes:
        trial: the trial whose force and encoders were fitted.
        old, new: the model's parameters before and after (the plant's [plant] keys; a parameter the trial does not
            determine keeps its old value).
        tolerance: the model-error range the new design must tolerate, per parameter: the 95 % interval's half-width
            over the value (a parameter not determined: the old range).
        determined: which parameters the trial determined.
        fit_percent: the fit's validation (% fit on the trial's last quarter); seconds its wall time.
        contraction: the old design's predicted contraction (the new one is the learning's).
    """

    trial: int
    old: dict[str, float]
    new: dict[str, float]
    tolerance: dict[str, float]
    determined: dict[str, bool]
    fit_percent: float
    seconds: float
    contraction: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


#: The fit's windows (of `fit.WINDOW` s) for re-identifying the model from a trial: a quarter of ffbench fit's default for a
#: two-body log, for a quarter of its time (each window is a MuJoCo rollout per evaluation).
IDENTIFY_WINDOWS = 6


def identify(s: Scenario, plant: Plant, trace, j: int, p: Mapping[str, float], model_error) -> Identified | None:
    """Re-identify the model's lumped parameters from trial j's trace with ``ffbench fit`` (`fit.fit`): the force the
    controller commanded at each tick and the encoders the learner reads (the load's too where it learns the load's
    error), the delay known. None where the plant is not one fit models, the trial is too short for its windows, or the fit fails."""
    from ..scenario import INERTIAS
    from . import fit

    kind = next((k for k, (lumped, _, _) in fit.PLANTS.items() if lumped == plant.kind), None)
    if kind is None:
        return None
    log = fit.Log(f"<trial {j}>", trace.t, trace["force_command"], trace["sensor_position"], trace["position_b"] if target_b(s, plant) else None)
    try:
        found = fit.fit(log, kind, delays=[s.delay_ticks], windows=IDENTIFY_WINDOWS)
    except (InputError, ValueError, np.linalg.LinAlgError):  # too short for the fit's windows, or a trial the fit cannot follow: keep the model
        return None
    size = lambda k: abs(model_error.get(k, 0.0) if isinstance(model_error, Mapping) else model_error)  # noqa: E731
    keys = {k: INERTIAS.get(k, k) for k in found.parameters}  # the [plant] key -> the model's name for it
    old = {k: float(p[m]) for k, m in keys.items()}
    new, tolerance, determined = {}, {}, {}
    for k, q in found.parameters.items():
        ok = q.determined and q.value > 0
        new[k] = q.value if ok else old[k]
        tolerance[k] = (q.high - q.low) / 2 / q.value if ok else size(k)
        determined[k] = bool(ok)
    return Identified(j, old, new, tolerance, determined, found.fit_percent, found.seconds)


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


def inverse_force(s: Scenario, plant: Plant, t: np.ndarray) -> np.ndarray | None:
    """The feedforward the true plant's exact sampled inverse needs in this loop (the feedback acting on r): None where
    the inverse is not exact (zeros left to ZPETC) or cannot be designed."""
    c = s.controller
    exact = dataclasses.replace(s, feedforward=dataclasses.replace(s.feedforward, model_error=0.0, zpetc_margin=0.0))
    try:
        d, z = inverse.sampled(exact, plant.params, plant.two_mass, setpoint_mod.build(s), t)
    except inverse.DesignError:
        return None
    if len(z.unacceptable):
        return None
    r = setpoint_mod.build(s).sample(t)
    gap = r.position - d.reference  # the loop's feedback acts on r, the design's on its reference (zero error on it)
    return sum(d.parts.values()) - (c.kp * gap + c.kv * (r.velocity - d.reference_velocity) + c.ki / c.rate * np.cumsum(gap))


def floor(s: Scenario) -> float:
    """The error norm below which there is nothing left to learn [m]: rounding, or what the sensor alone reports."""
    sensor = _sensor_rms(s)
    return max(ROUNDING_FLOOR, 2.0 * sensor)


def _sensor_rms(s: Scenario) -> float:
    """The rms the sensor alone reports (noise and resolution; the largest channel's where they are per joint)."""
    noise, resolution = (float(np.max(np.asarray(v, dtype=float))) for v in (s.sensor.noise, s.sensor.resolution))
    return math.sqrt(noise**2 + resolution**2 / 12)


def _floor_name(s: Scenario, plant: Plant, trial: Trial, cutoff: float | None, models: list[Lifted] = ()) -> str:
    """What a stalled learn's floor is (`models`: the lifted models the learner designed on)."""
    sensor = _sensor_rms(s)
    if sensor > 0 and trial.rms_error <= 10 * sensor:
        return f"sensor noise and encoder resolution (their rms {sensor:.3g})"
    modes = [z for m in models for z in np.linalg.eigvals(m.A)]
    z = max(modes, key=abs, default=0.0)
    if abs(z) >= 1.0:
        hz = abs(np.angle(z)) * s.controller.rate / (2 * math.pi)
        return (f"the model's unstable loop (a {hz:.3g} Hz mode of |z| = {abs(z):.4g} per tick): its response grows over the trial, "
                f"so ||J||, and the weight w (a multiple of ||J||^2) with it, are so large that each update is all but zero")
    if plant.lumped and plant.params.coulomb:
        return f"Coulomb friction ({plant.params.coulomb:g}): stick and slip, which the linear model J does not have"
    if cutoff:
        return f"the Q filter's cut-off ({cutoff:g} Hz): what it removes is not learned"
    if trial.predicted_ratio > 0.9:
        return "the finite horizon: what no force within the trial can change on the model (its first ticks, its slow modes)"
    return "the model error: the plant does not follow the model's prediction"


def _verdict(trials: list[Trial], best: int, level: float) -> tuple[str, str] | None:
    """The state after the latest trial, with its reason, or None to go on learning."""
    now = trials[-1]
    j = now.index
    if not math.isfinite(now.rms_error):
        return "diverged", f"trial {j}'s run diverged"
    if now.rms_error <= level:
        return "converged", f"the error norm {now.rms_error:.3g} is at the floor of rounding and the sensor ({level:.3g})"
    if j == 0:
        return None
    first, prev = trials[0].rms_error, trials[-2].rms_error
    if now.rms_error > WORSE_THAN_FIRST * first:
        return "diverged", f"trial {j}'s error norm {now.rms_error:.3g} is above the first trial's ({first:.3g}): learning made it worse"
    norms = [t.rms_error for t in trials]
    rising = len(norms) > RISING_TRIALS and all(b > a for a, b in zip(norms[-RISING_TRIALS - 1 :], norms[-RISING_TRIALS:]))
    if rising and now.rms_error > ABOVE_BEST * norms[best]:
        return "diverged", f"the error norm rose for {RISING_TRIALS} trials, to {now.rms_error / norms[best]:.3g}x the best (trial {best})"
    settled = abs(now.rms_error - prev) <= SETTLED_CHANGE * prev
    if settled or j - best >= STALLED_TRIALS:
        why = f"the error norm changed by under {SETTLED_CHANGE:.0%} from trial {j - 1}" if settled else f"no trial beat trial {best} for {STALLED_TRIALS} trials"
        if norms[best] <= CONVERGED * first:
            return "converged", f"{why}, at {norms[best] / first:.3g} of the first trial's"
        return "stalled", why
    return None


def robust_step(e: np.ndarray, responses: list[np.ndarray], fixed: bool = False) -> tuple[float, float, float]:
    """The step s in (0, 1] along an update whose error responses J_i df are given (the model's first, then each
    plant of the model-error range) that minimises the model's predicted error norm ||e - s J df|| (1 if `fixed`),
    with the predicted ratios ||e_next|| / ||e|| on the model and at worst over the range."""
    ee = float(e @ e)
    if ee == 0:
        return 1.0, math.nan, math.nan
    coef = [(float(e @ r), float(r @ r)) for r in responses]
    c, d = coef[0]
    step = min(1.0, max(c / d, 0.0)) if d > 0 and not fixed else 1.0
    ratios = [math.sqrt(max(ee - 2 * step * c + step * step * d, 0.0) / ee) for c, d in coef]
    return step, ratios[0], max(ratios)


def robust_steps(es: list[np.ndarray], responses: list[list[np.ndarray]], fixed: bool = False) -> tuple[list[float], float, float]:
    """`robust_step` for channels that learn each on its own model: per channel the step that minimises its predicted error
    norm, and the predicted ratios of the whole error (every channel's) on the models and at worst over the range."""
    ee = [float(e @ e) for e in es]
    total = sum(ee)
    if total == 0:
        return [1.0] * len(es), math.nan, math.nan
    steps, sums = [], None
    for e, rs, eej in zip(es, responses, ee):
        coef = [(float(e @ r), float(r @ r)) for r in rs]
        c, d = coef[0]
        step = min(1.0, max(c / d, 0.0)) if d > 0 and not fixed else 1.0
        steps.append(step)
        left = [eej - 2 * step * c + step * step * d for c, d in coef]
        sums = left if sums is None else [a + b for a, b in zip(sums, left)]
    ratios = [math.sqrt(max(x, 0.0) / total) for x in sums]
    return steps, ratios[0], max(ratios)


#: The note of a plant without a lumped model: what its per-channel models leave out.
LINEARISED = ("each channel learns on its own lifted model from MuJoCo's linearisation about the home pose (the diagonal of the "
              "MIMO model): coupling between the channels and the change of the robot's inertia along the move are not in it, "
              "so no contraction is guaranteed")


def _view(designs: list[Design], note: str) -> Design:
    """The design as reported: the one channel's, or every channel's together (the worst norms, `channels` each one's)."""
    if len(designs) == 1 and not note:
        return designs[0]
    cs = [d.contraction for d in designs]
    nums = lambda key: [c[key] for c in cs if c[key] is not None]  # noqa: E731
    contraction = {"nominal": max(nums("nominal"), default=None), "worst": max(nums("worst"), default=None), "lifted": all(c["lifted"] for c in cs),
                   "halving_below_hz": min(nums("halving_below_hz"), default=None), "radius": max(nums("radius"), default=None), "guaranteed": False,
                   "note": "; ".join(dict.fromkeys([note] + [c["note"] for c in cs if c["note"]])), "channels": cs}  # each note once
    settings = {**designs[0].settings, "norm_J": max(d.settings["norm_J"] for d in designs)}
    return Design(designs[0].update, designs[0].model, [], contraction, settings)


def _ratio(a: float, b: float) -> float:
    return a / b if b > 0 and math.isfinite(a) and math.isfinite(b) else math.nan


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x**2)))


def learn(
    s: Scenario,
    trials: int = 10,
    gain: float = 1.0,
    lead: int | None = None,
    cutoff: float | None = None,
    model_error=None,
    method: str = "norm-optimal",
    weight: float | None = None,
    report: Callable[[Any], None] | None = None,
) -> Learning:
    """Run up to `trials` trials of iterative learning on the scenario's move (see the module's docstring).

    model_error: the model's parameters are the plant's times 1 + model_error (None: the scenario's
    feedforward.model_error); the design must tolerate that much. weight: norm-optimal's w over ||J||^2.
    report: called with the `Design` before the first trial, then with each `Trial` as it ends.
    """
    from ..plant import build

    plant = build(s)
    model_error = s.feedforward.model_error if model_error is None else model_error
    check_settings(s, trials, gain, lead, cutoff, model_error, method, weight)
    if not plant.lumped and method == "lq" and lead is None:
        raise InputError("--method", method, f"lq inverts the lumped model's sampled transfer function; this plant ({', '.join(plant.joints)}) has none: use norm-optimal or inverse")
    p = inverse.model_parameters(plant.params, model_error) if plant.lumped else None
    if plant.lumped:  # the exact sampled loop of the lumped model, over the model-error range
        designs = [_design(s, plant, method, weight, gain, lead, cutoff, model_error, p)]
    else:  # each channel on its own, on MuJoCo's linearisation about the home pose
        designs = [_design(s, plant, method, weight, gain, lead, cutoff, model_error, models=(m, [])) for m in linearised(s, plant)]
    design = _view(designs, "" if plant.lumped else LINEARISED)
    identified: Identified | None = None
    if report:
        report(design)
    on_b = target_b(s, plant)
    n = plant.n
    f = np.zeros((s.n_ticks, n))
    out: list[Trial] = []
    best = 0
    level = floor(s)
    state, reason = "stopped", f"the {trials} trials ran out while the error was still improving"
    predicted = worst = math.nan
    scale, backoffs, base = 1.0, 0, 0
    ready = runner.prepare(s, learned=f)  # planned once: each trial changes only its learned part

    def run(f: np.ndarray):
        parts = {**ready.plan.ff_parts, "ff_learned": f}
        return runner.whole(runner.run(dataclasses.replace(ready, plan=dataclasses.replace(ready.plan, ff_parts=parts, ff=feedforward.total(parts))))).trace

    def shaped(x: np.ndarray) -> np.ndarray:  # one channel's signals as one column, as ever; several as (ticks, channels)
        return x[:, 0].copy() if x.ndim == 2 and x.shape[1] == 1 else x

    for j in range(trials):
        tr = run(f)
        col = lambda base, i: base if not tr.joints else f"{base}_{tr.joints[i]}"  # noqa: E731
        e = np.column_stack([tr[col("setpoint", i)] - (tr["position_b"] if on_b else tr[col("sensor_position", i)]) for i in range(n)])
        ff = np.column_stack([tr[col("force_feedforward", i)] for i in range(n)])
        finite = len(e) == s.n_ticks
        out.append(Trial(j, _rms(e) if finite else math.inf, float(np.max(np.abs(e))) if finite else math.inf, shaped(f.copy()), shaped(e), tr.t, shaped(ff)))
        out[-1].rms_channels = [_rms(e[:, i]) if finite else math.inf for i in range(n)]
        if j:
            out[-1].measured_ratio = _ratio(out[-1].rms_error, out[base].rms_error)
            out[-1].predicted_ratio, out[-1].predicted_worst = predicted, worst
        if report:
            report(out[-1])
        worse = j > 0 and not out[-1].rms_error <= out[best].rms_error * (1 + SETTLED_CHANGE)
        if out[-1].rms_error < out[best].rms_error:
            best = j
        if worse and design.settings["method"] != "lead":  # a model-based learner backs off to the best trial, with a smaller step
            backoffs += 1
            if backoffs > BACKOFFS:
                state, reason = "stalled", f"{BACKOFFS} ever smaller steps from trial {best} each made the error worse"
                break
            scale /= 4
        else:
            backoffs = 0
            verdict = _verdict(out, best, level)
            if verdict:
                state, reason = verdict
                break
        if j == trials - 1:
            break
        if j == 0 and not design.contraction["guaranteed"] and design.settings["method"] in ("norm-optimal", "inverse") and plant.lumped:
            # The model is not good enough to promise contraction: re-identify it from the trial just run, design on that.
            found = identify(s, plant, tr, j, p, model_error)
            if found is not None:
                from ..scenario import INERTIAS

                found.contraction = design.contraction
                p = {INERTIAS.get(k, k): v for k, v in found.new.items()}
                designs = [_design(s, plant, method, weight, gain, lead, cutoff, found.tolerance, p)]
                design = _view(designs, "")
                identified = found
                if report:
                    report(found)
                    report(design)
        base = best if worse and design.settings["method"] != "lead" else j
        f0, e0 = out[base].learned.reshape(s.n_ticks, n), out[base].error.reshape(s.n_ticks, n)
        change = np.column_stack([d.update(f0[:, i], e0[:, i]) - f0[:, i] for i, d in enumerate(designs)])
        steps, predicted, worst = robust_steps([e0[:, i] for i in range(n)], [[m @ change[:, i] for m in [d.model] + d.family] for i, d in enumerate(designs)],
                                               fixed=design.settings["method"] == "lead")
        f = f0 + scale * np.asarray(steps) * change
        if scale < 1:
            predicted, worst = math.nan, math.nan
    first = out[0].rms_error
    if state == "stopped" and trials == 1:
        reason = "one trial: nothing learned yet"
    elif state == "stopped" and out[best].rms_error <= CONVERGED * first:
        state, reason = "converged", f"the error norm fell to {out[best].rms_error / first:.3g} of the first trial's (at most {CONVERGED:g})"
    name = _floor_name(s, plant, out[-1], design.settings["cutoff"], [d.model for d in designs]) if state == "stalled" else ""
    if name:
        reason = f"{reason}: stalled at {out[best].rms_error / first:.3g} of the first trial's; the floor is {name}"
    b = out[best]
    fitted = state in ("converged", "stalled") and math.isfinite(b.rms_error) and b.feedforward.ndim == 1  # the basis: one channel's
    gains, fit_rms = fit_basis(s, b.t, b.feedforward, plant.two_mass) if fitted else ({}, math.nan)
    settings = {"trials": trials, "gain": gain, "lead": lead, "model_error": model_error, **design.settings}
    inv = inverse_force(s, plant, out[0].t) if plant.lumped else None
    return Learning(s, out, state, reason, best, gains, fit_rms, settings, design.contraction, inv, name, identified)
