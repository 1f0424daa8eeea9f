"""The learner's design (``ffbench learn``): the loop's lifted model, the learning operators, the predicted contraction, and
the model re-identified from a trial. `ffbench.analysis.learning` runs the trials on it (see its docstring for the method)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import numpy as np

from ..errors import InputError
from ..plan import inverse
from ..plant import Plant, linear
from ..scenario import Scenario

#: Norm-optimal input weight w over ||J||^2.
WEIGHT = 1e-6
#: The inverse method's w over ||J||^2: regularised against rounding only.
INVERSE_WEIGHT = 1e-12
#: The range of a given w over ||J||^2: below it w is lost in the rounding of ||J||^2 (a double's 2.2e-16); above it
#: the error at the loop's peak gain shrinks by w / (1 + w), less than 0.1 % per trial (no learning).
WEIGHT_RANGE = (1e-16, 1e3)
#: Where the condition fails over the model-error range, w is multiplied by this, at most `FALLBACKS` times.
FALLBACK = 10.0
FALLBACKS = 8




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
        fit_percent: the identified model's % fit replaying the trial's last quarter open loop; seconds the fit's wall time.
        old_fit_percent: the model's own % fit on that quarter (the same replay); used: whether the identified model
            fits it better, with at least `IDENTIFY_MIN_FIT` %, and the learner was redesigned on it (else the model
            is kept: a fit that cannot follow the trial, as on a loop that friction alone holds, is no better model).
        contraction: the old design's predicted contraction (the new one is the learning's).
    """

    trial: int
    old: dict[str, float]
    new: dict[str, float]
    tolerance: dict[str, float]
    determined: dict[str, bool]
    fit_percent: float
    seconds: float
    old_fit_percent: float = math.nan
    used: bool = True
    contraction: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


#: The fit's windows (of `fit.WINDOW` s) for re-identifying the model from a trial: a quarter of ffbench fit's default for a
#: two-body log, for a quarter of its time (each window is a MuJoCo rollout per evaluation).
IDENTIFY_WINDOWS = 6
#: The re-identified model is used only where it replays the trial's last quarter with at least this % fit (and better
#: than the model it would replace): under half the motion explained is no model to design on.
IDENTIFY_MIN_FIT = 50.0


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
    # Used only where it explains the trial better than the model the learner has: both replayed open loop on the
    # trial's last quarter (the fit's own validation), the same forces and delay.
    tail = log.part(log.n - log.n // 4, log.n)
    fits = {}
    for name, values in (("new", new), ("old", old)):
        with np.errstate(all="ignore"):
            try:
                meas, sim = fit.replay(kind, values, tail, s.delay_ticks, log.position_b is not None)
                fits[name] = min(fit.percent_fit(meas[:, i], sim[:, i]) for i in range(meas.shape[1]))
            except (ValueError, np.linalg.LinAlgError):
                fits[name] = -math.inf
        fits[name] = fits[name] if math.isfinite(fits[name]) else -math.inf
    used = fits["new"] > fits["old"] and fits["new"] >= IDENTIFY_MIN_FIT
    return Identified(j, old, new, tolerance, determined, fits["new"], found.seconds, fits["old"], used)


def robust_steps(es: list[np.ndarray], responses: list[list[np.ndarray]], fixed: bool = False) -> tuple[list[float], float, float]:
    """The step in (0, 1] per channel along an update whose error responses J_i df are given (per channel: the model's
    first, then each plant of the model-error range) that minimises that channel's predicted error norm ||e - s J df||
    (1 if `fixed`), and the predicted ratios ||e_next|| / ||e|| of the whole error (every channel's) on the models and
    at worst over the range. One joint is one channel."""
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
