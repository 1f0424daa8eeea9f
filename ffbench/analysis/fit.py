"""Fitting a plant to a machine's log: output error of ffbench's own MuJoCo plant over short windows.

The log (a CSV, `read_log`) holds the controller's force at every tick, before any delay, and the encoder
readings. Differencing an encoder twice amplifies its quantisation, so the fit simulates instead: the log
is cut into windows of a fraction of a second, each simulated from its own initial state (multiple shooting;
the initial positions and velocities are fitted too, starting from the encoder and a local polynomial's
slope), with the logged forces shifted by the input delay. The delay is a whole number of ticks: every
candidate is fitted and its cost reported, the least wins. The intervals come from the Jacobian of the
residuals at the optimum (Gauss-Newton covariance, the window states included as nuisance parameters);
a parameter whose 95 % interval is wider than its value is not determined by the log.

Validation replays the last part of the log (or a second log) open loop: the same forces, the same delay,
from its initial state fitted to the first window (as MATLAB's compare estimates it); the % fit is MATLAB's `compare`, 100 (1 - ||y - y_sim|| / ||y - mean y||).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from ..errors import InputError
from .fit_log import MAX_WINDOWS, MIN_WINDOWS, VALIDATION_SHARE, WINDOW, _slope, two_body
from .fit_log import LOG_KEYS, Log, PLANTS, check_units, read_log, unknown_keys  # noqa: F401  (re-exported: the names users import from here)
from .fit_outputs import figure, fitted_mjcf, record, scenario_dict  # noqa: F401  (re-exported: the names users import from here)
from .fit_sim import MjcfSimulator
from .fit_sim import Simulator, mjcf_joints  # noqa: F401  (re-exported: the names users import from here)


@dataclass(frozen=True)
class Parameter:
    """A fitted parameter: its value and 95 % interval, in the plant's units, and whether the log determines it."""

    value: float
    low: float
    high: float
    determined: bool


@dataclass
class Fit:
    """What `fit` found.

    Attributes:
        kind: the plant fitted ("sliding_mass", "hinge", "two_mass", "two_inertia").
        parameters: name -> `Parameter`, in the [plant] keys' units.
        delay_ticks: the input delay in whole control ticks; rate the control rate [Hz].
        costs: delay candidate (ticks) -> the fit's cost there (half the sum of squared position residuals [m^2 or rad^2]).
        rms: the residuals' rms at the optimum [m or rad].
        fit_percent, max_error: the validation's % fit (the worst encoder's) and largest error [m or rad].
        validation: t, measured (n, ny), simulated (n, ny) of the replay, and its outputs' names.
        seconds: the fit's wall time.
    """

    kind: str
    parameters: dict[str, Parameter]
    delay_ticks: int
    rate: float
    costs: dict[int, float]
    rms: float
    fit_percent: float = math.nan
    max_error: float = math.nan
    outputs: dict[str, dict[str, float]] = field(default_factory=dict)
    validation: tuple = ()
    seconds: float = 0.0
    windows: int = 0
    regression: dict[int, float] = field(default_factory=dict)
    unit: str = "m"

    @property
    def delay(self) -> float:
        return self.delay_ticks / self.rate

    @property
    def values(self) -> dict[str, float]:
        return {k: p.value for k, p in self.parameters.items()}

    def to_json(self) -> dict:
        return {"plant": self.kind,
                "parameters": {k: {"value": p.value, "low": p.low, "high": p.high, "determined": p.determined} for k, p in self.parameters.items()},
                "delay": {"value": self.delay, "ticks": self.delay_ticks, "cost": {str(k): v for k, v in self.costs.items()}},
                "fit_percent": self.fit_percent, "max_error": self.max_error, "outputs": self.outputs,
                "rms_residual": self.rms, "windows": self.windows, "seconds": self.seconds}


#: The shortest window [ticks] (--window): each window's initial state is fitted on it.
MIN_WINDOW_TICKS = 20


def _windows(log: Log, k0: int, k1: int, w: int) -> np.ndarray:
    """Start ticks of the windows of w ticks inside [k0, k1)."""
    return np.arange(k0, k1 - w + 1, w)


class _Problem:
    """The multiple-shooting least-squares problem at one delay: theta (the plant keys), then each window's initial state."""

    def __init__(self, sim: Simulator, log: Log, starts: np.ndarray, w: int, delay: int):
        self.sim, self.w, self.delay = sim, w, delay
        self.y = sim.measured(log)  # (n, ny)
        idx = starts[:, None] + np.arange(w)[None, :]
        self.meas = self.y[idx]  # (nwin, w, ny)
        self.forces = log.force[idx[:, :-1] - delay]  # force commanded at k - delay acts over tick k
        self.s0 = sim.states(log, starts)
        self.nwin, self.ns = self.s0.shape
        self.np = len(sim.keys)

    def split(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return z[: self.np], z[self.np :].reshape(self.nwin, self.ns)

    def residuals(self, z: np.ndarray) -> np.ndarray:
        theta, s = self.split(z)
        sim = self.sim.run(theta, s, self.forces)
        pred = np.concatenate([s[:, None, : self.meas.shape[2]], sim], axis=1)  # the measured positions lead each state
        return (pred - self.meas).ravel()

    def sparsity(self):
        from scipy.sparse import lil_matrix

        ny = self.meas.shape[2]
        rows = self.nwin * self.w * ny
        J = lil_matrix((rows, self.np + self.nwin * self.ns), dtype=int)
        J[:, : self.np] = 1
        for i in range(self.nwin):
            J[i * self.w * ny : (i + 1) * self.w * ny, self.np + i * self.ns : self.np + (i + 1) * self.ns] = 1
        return J


def _refine_states(problem: _Problem, theta: np.ndarray, passes: int = 3) -> None:
    """Each window's initial state by damped Gauss-Newton on its own residuals at `theta`.

    The sensitivities by finite differences, all windows at once; a step is kept for a window only where it
    lowers that window's residuals (halved up to three times otherwise): stick-slip makes them non-smooth.
    """
    def per_window(s0):
        return problem.residuals(np.r_[theta, s0.ravel()]).reshape(problem.nwin, -1)

    base = per_window(problem.s0)
    for _ in range(passes):
        cols = []
        for j in range(problem.ns):
            h = 1e-6 if j < problem.ns // 2 else 1e-4
            s = problem.s0.copy()
            s[:, j] += h
            cols.append((per_window(s) - base) / h)
        S = np.stack(cols, axis=2)  # (nwin, w ny, ns)
        step = np.stack([np.linalg.lstsq(S[i], -base[i], rcond=None)[0] for i in range(problem.nwin)])
        before = np.sum(base**2, axis=1)
        todo = np.ones(problem.nwin, bool)
        for _ in range(4):
            trial = problem.s0 + np.where(todo[:, None], step, 0.0)
            r = per_window(trial)
            better = todo & (np.sum(r**2, axis=1) < before)
            problem.s0[better] = trial[better]
            base[better] = r[better]
            todo &= ~better
            step *= 0.5
            if not todo.any():
                break


def _solve(problem: _Problem, theta0: np.ndarray, max_nfev: int = 40, robust: bool = False):
    """Least squares over theta and the window states (trust region, sparse finite-difference Jacobian).

    robust: a soft-L1 loss whose scale is three robust standard deviations of the residuals at the start:
    a few ticks the plant cannot follow (MuJoCo's soft friction right at a velocity reversal, about 30 um
    on a stick-slip stage) weigh as outliers instead of bending every parameter towards them.
    """
    from scipy.optimize import least_squares

    _refine_states(problem, theta0)
    extra = {}
    if robust:
        r = problem.residuals(np.r_[theta0, problem.s0.ravel()])
        extra = {"loss": "soft_l1", "f_scale": max(3 * 1.4826 * float(np.median(np.abs(r - np.median(r)))), 1e-15)}
    npos = problem.ns // 2
    sscale = np.tile(np.r_[np.full(npos, 1e-6), np.full(npos, 1e-4)], problem.nwin)
    z0 = np.r_[theta0, problem.s0.ravel()]
    # masses and stiffness > 0, friction and damping >= 0; the window states free
    lo = np.r_[[0.0 if k in ("coulomb", "damping", "viscous") else 1e-12 for k in problem.sim.keys], np.full(z0.size - len(theta0), -np.inf)]
    z0[: len(theta0)] = np.maximum(z0[: len(theta0)], lo[: len(theta0)] + 1e-12)
    res = least_squares(problem.residuals, z0, jac_sparsity=problem.sparsity(), bounds=(lo, np.inf), x_scale=np.r_[np.abs(theta0) + 1e-9, sscale],
                        method="trf", tr_solver="lsmr", max_nfev=max_nfev, xtol=1e-8, ftol=1e-10, gtol=1e-10, **extra)
    res.f_scale = extra.get("f_scale")
    return res


def _guess(sim: Simulator, log: Log, k0: int, k1: int, delay: int) -> tuple[np.ndarray, float]:
    """Starting values from a linear regression on smoothed derivatives of the encoders (rough, but near), and its rms force residual."""
    rate = log.rate
    k = np.arange(max(k0, delay + 12), k1 - 12)
    def deriv(y):
        v = _slope(y, k, rate, 10)
        j = np.arange(-10, 11)
        c = (j**2 - (j**2).mean())
        a = y[np.clip(k[:, None] + j[None, :], 0, len(y) - 1)] @ (2 * c / (c @ (j**2))) * rate**2
        return v, a
    u = log.force[k - delay]
    va, aa = deriv(log.position)
    A = np.column_stack([aa, va, np.sign(va)])
    rigid = np.linalg.lstsq(A, u, rcond=None)[0]
    rms = float(np.sqrt(np.mean((A @ rigid - u) ** 2)))
    mass, b, fc = max(rigid[0], 1e-6), max(rigid[1], 0.0), max(rigid[2], 0.0)
    if not sim.two:
        return np.array([mass, max(b, 1e-3 * mass), max(fc, 1e-3 * mass)]), rms
    if log.position_b is not None:
        xa, xb = log.position[k], log.position_b[k]
        vb, ab = deriv(log.position_b)
        kb = np.linalg.lstsq(np.column_stack([xa - xb, va - vb]), ab, rcond=None)[0]  # ab = k/mb (xa - xb) + c/mb (va - vb)
        # total force: u - b va - fc sign(va) = ma aa + mb ab
        mm = np.linalg.lstsq(np.column_stack([aa, ab]), u - b * va - fc * np.sign(va), rcond=None)[0]
        ma, mb = max(mm[0], 0.05 * mass), max(mm[1], 0.05 * mass)
        stiff, damp = max(kb[0] * mb, 1e-6), max(kb[1] * mb, 0.0)
        rms = float(np.sqrt(np.mean((np.column_stack([aa, ab]) @ mm - (u - b * va - fc * np.sign(va))) ** 2)))
    else:
        ma, mb = 0.5 * mass, 0.5 * mass
        stiff, damp = mass * (2 * math.pi * rate / 50) ** 2, 0.01
    return np.array([ma, mb, stiff, max(damp, 1e-3 * math.sqrt(stiff * mb)), max(b, 1e-3 * mass), max(fc, 1e-3 * mass)]), rms


def _mjcf_start(sim: "MjcfSimulator", log: Log, k0: int, k1: int, delay: int) -> tuple[np.ndarray, float]:
    """An MJCF's starting values and rank at a delay: each channel's rigid regression (`_guess`: mass, viscous,
    Coulomb) starts the parameters of its joint (damping, frictionloss; a body's mass too where the model has
    one joint), the MJCF's own values the rest; the rank is the channels' rms force residual."""
    logs = [log.channel(c) for c in range(len(log.driven))] if log.joints else [log]
    guesses = {j: _guess(sim, part, k0, k1, delay) for j, part in zip(sim.driven, logs)}
    role = {"mass": 0, "damping": 1, "frictionloss": 2}
    theta = []
    for name, v in zip(sim.keys, sim.start):
        element, _, attr = name.rpartition(".")
        g = guesses.get(element) if attr != "mass" else (next(iter(guesses.values())) if len(sim.joints) == 1 else None)
        theta.append(g[0][role[attr]] if g is not None and attr in role else max(v, 1e-3))
    return np.array(theta), float(np.sqrt(np.mean([r**2 for _, r in guesses.values()])))


def _jacobian(problem: _Problem, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The residuals and their Jacobian at z by forward differences: one rollout per parameter, one per state component (all windows at once)."""
    r0 = problem.residuals(z)
    J = np.zeros((r0.size, z.size))
    for j in range(problem.np):
        h = 1e-6 * max(abs(z[j]), 1e-3)
        zz = z.copy()
        zz[j] += h
        J[:, j] = (problem.residuals(zz) - r0) / h
    rows = problem.w * problem.meas.shape[2]
    for c in range(problem.ns):
        h = 1e-7 if c < problem.ns // 2 else 1e-5
        zz = z.copy()
        cols = problem.np + np.arange(problem.nwin) * problem.ns + c
        zz[cols] += h
        d = (problem.residuals(zz) - r0) / h
        for i, col in enumerate(cols):
            J[i * rows : (i + 1) * rows, col] = d[i * rows : (i + 1) * rows]
    return r0, J


def _intervals(res, problem: _Problem, f_scale: float | None) -> tuple[np.ndarray, float]:
    """Half-widths of the 95 % intervals of theta, and the residuals' rms.

    The covariance is the cluster-robust sandwich H^-1 (sum over windows of g g^T) H^-1 (each window a cluster,
    g its score, H the Gauss-Newton Hessian, the window states included as nuisance parameters, the robust
    loss's weights applied): residuals within a window are correlated where the plant cannot follow the log
    exactly, which the plain Gauss-Newton covariance s^2 (J^T J)^-1 would take for independent noise. Student's
    t with (windows - 1) degrees of freedom. An infinite half-width: the log does not determine that parameter.
    """
    from scipy.stats import t as student

    r, J = _jacobian(problem, res.x)
    w = np.ones_like(r) if f_scale is None else 1.0 / np.sqrt(1.0 + (r / f_scale) ** 2)  # soft-L1's rho'
    norms = np.linalg.norm(J, axis=0)
    ok = norms > 0
    Js = J[:, ok] / norms[ok]
    H = Js.T @ (Js * w[:, None])
    U, S, Vt = np.linalg.svd(H)
    tiny = S < S[0] * 1e-12
    Hinv = (Vt.T * np.where(tiny, 0.0, 1.0 / np.where(tiny, 1.0, S))) @ Vt
    rows = problem.w * problem.meas.shape[2]
    G = problem.nwin
    scores = np.stack([Js[i * rows : (i + 1) * rows].T @ (w * r)[i * rows : (i + 1) * rows] for i in range(G)])
    cov = Hinv @ (scores.T @ scores) @ Hinv * G / max(G - 1, 1)
    var = np.full(J.shape[1], np.inf)
    var[ok] = np.diag(cov) / norms[ok] ** 2
    var_theta = var[: problem.np]
    if tiny.any():  # a direction of theta in H's null space: not determined
        null = Vt[tiny][:, : int(ok[: problem.np].sum())]
        var_theta[np.flatnonzero(ok[: problem.np])[np.any(np.abs(null) > 1e-3, axis=0)]] = np.inf
    return student.ppf(0.975, max(G - 1, 1)) * np.sqrt(var_theta), float(np.sqrt(np.mean(r**2)))


def replay(kind: str, values: dict[str, float], log: Log, delay: int, measured_b: bool = True, sim: Simulator | None = None,
           window: float = WINDOW) -> tuple[np.ndarray, np.ndarray]:
    """Replay a log's forces into ffbench's plant open loop, from its state at the first tick the delay allows.

    That initial state is estimated as MATLAB's compare does ("InitialCondition", "estimate"): fitted to the
    first `window` seconds with the parameters held; the rest of the log is pure simulation.
    Returns the measured (n, ny) and simulated (n, ny) positions over ticks k0.. (k0 = delay + the slope's half window).
    """
    sim = sim or Simulator(kind, log.rate, measured_b and log.position_b is not None)
    k0 = max(delay, 10)
    theta = np.array([values[k] for k in sim.keys])
    head = _Problem(sim, log, np.array([k0]), min(int(round(window * log.rate)), log.n - k0), delay)
    _refine_states(head, theta)
    prob = _Problem(sim, log, np.array([k0]), log.n - k0, delay)
    prob.s0 = head.s0
    sim_y = sim.run(theta, prob.s0, prob.forces)[0]
    meas = prob.meas[0]
    simulated = np.vstack([prob.s0[:, : meas.shape[1]], sim_y])
    return meas, simulated


def percent_fit(y: np.ndarray, y_sim: np.ndarray) -> float:
    """MATLAB compare's normalised root mean square fit: 100 (1 - ||y - y_sim|| / ||y - mean y||)."""
    return float(100 * (1 - np.linalg.norm(y - y_sim) / np.linalg.norm(y - y.mean())))


def fit(log: Log, plant: str = "sliding_mass", validate: Log | None = None, max_delay: int = 10, window: float = WINDOW,
        delays: Sequence[int] | None = None, progress: Callable[[str], None] | None = None, params: Sequence[str] = (),
        windows: int | None = None) -> Fit:
    """Fit the lumped plant `plant` to `log`; validate on `validate` or the log's last quarter.

    Args:
        log: the machine's log (`read_log`).
        plant: "sliding_mass", "hinge", "two_mass" or "two_inertia", or an MJCF file of hinge and slide joints (then `params`; several joints: a log of force_<joint>, position_<joint>).
        params: for an MJCF, the parameters to fit, ELEMENT.ATTRIBUTE (a body's mass, a joint's damping, frictionloss, armature).
        validate: a second log for validation (None: the last `VALIDATION_SHARE` of `log`, not used in the fit).
        max_delay: the delay candidates are 0 .. max_delay ticks (or `delays`).
        window: the shooting window [s].
        windows: the final fit's windows, at most (None: `MAX_WINDOWS`, half that for a two-body plant).

    MuJoCo's warnings while the optimiser tries parameters (an unstable trial plant) are the search's, not the
    user's: collected, not printed, and no MUJOCO_LOG.TXT in the working folder.
    """
    from ..plant import mujoco_warnings

    with mujoco_warnings():
        return _fit(log, plant, validate, max_delay, window, delays, progress, params, windows)


def _fit(log: Log, plant: str, validate: Log | None, max_delay: int, window: float, delays: Sequence[int] | None,
         progress: Callable[[str], None] | None, params: Sequence[str], windows: int | None) -> Fit:
    start = time.perf_counter()
    rate = log.rate
    if plant not in PLANTS:
        if not plant.endswith(".xml"):
            raise InputError("--plant", plant, f"not a plant ffbench fits: one of {', '.join(PLANTS)}, or an MJCF file (.xml) with --param")
        if not Path(plant).is_file():
            raise InputError("--plant", plant, "no such MJCF file")
        sim = MjcfSimulator(plant, params, rate)
    if not (window > 0 and window * rate <= log.n):  # nan, inf and 1e308 too (round would overflow)
        raise InputError("--window", f"{window:g}", f"must be > 0 s and at most the log's length, {log.n / rate:g} s")
    w = int(round(window * rate))
    if w < MIN_WINDOW_TICKS:  # it was raised to 20 ticks silently, and the result said "windows of 1e-09 s"
        raise InputError("--window", f"{window:g}", f"must be at least {MIN_WINDOW_TICKS} ticks ({MIN_WINDOW_TICKS / rate:g} s at {rate:g} Hz): "
                         "a window's initial state is fitted, and shorter ones leave it nothing to fit against")
    two = plant in PLANTS and two_body(plant)
    measured_b = two and log.position_b is not None
    if plant in PLANTS:
        sim = Simulator(plant, rate, measured_b)
    check_units(log, sim.joint_units())
    if validate is not None:
        check_units(validate, sim.joint_units())
    n_fit = log.n if validate is not None else int(log.n * (1 - VALIDATION_SHARE))
    k0 = max(max_delay if delays is None else max(delays), 11)
    starts = _windows(log, k0, n_fit, w)
    need = MIN_WINDOWS * w + k0
    if len(starts) < MIN_WINDOWS or (validate is None and log.n - n_fit < w):
        raise InputError(log.path, "t", f"too short: {log.n} ticks ({log.n / rate:g} s); the fit needs at least {MIN_WINDOWS} windows of "
                         f"{w} ticks{'' if validate is not None else ' and a quarter more for validation'} (about {need / rate / (1 if validate is not None else 1 - VALIDATION_SHARE):.3g} s)"
                         + (f", after the {k0} ticks of --max-delay" if k0 > 11 and k0 * 2 > MIN_WINDOWS * w else ""))
    candidates = list(range(0, max_delay + 1)) if delays is None else list(delays)
    # The search: the regression ranks every candidate (cheap); the output-error fit runs at the best and its
    # neighbours on a subset of the windows, and its cost decides; the final fit uses every window (at most MAX_WINDOWS).
    if progress:
        progress(f"{len(starts)} windows of {w} ticks; delay candidates {candidates[0]}..{candidates[-1]} ticks ranked by regression")
    ranked = {d: (_guess if plant in PLANTS else _mjcf_start)(sim, log, k0, n_fit, d) for d in candidates}
    first = min(candidates, key=lambda d: ranked[d][1])
    coarse = starts[np.linspace(0, len(starts) - 1, min(len(starts), 6)).round().astype(int)]
    costs: dict[int, float] = {}
    thetas: dict[int, np.ndarray] = {}
    def coarse_fit(d: int, start: np.ndarray) -> None:
        prob = _Problem(sim, log, coarse, w, d)
        res = _solve(prob, start, max_nfev=10)
        if d not in costs or res.cost < costs[d]:
            costs[d], thetas[d] = float(res.cost), res.x[: prob.np]

    todo = [first, first - 1, first + 1]
    while todo:
        d = todo.pop(0)
        if d not in candidates or d in costs:
            continue
        coarse_fit(d, ranked[d][0])
        if progress:
            progress(f"delay {d} ticks: cost {costs[d]:.6g}")
        if min(costs, key=costs.get) == d and d != first:  # a new minimum at an edge: look one further
            todo += [d - 1, d + 1]
    # The best's neighbours again, started from the best's fit: ten evaluations from the regression's start can
    # leave the true delay's cost above a neighbour's (seen on ffbench's own stage: 3 ticks read as 4).
    tried = set()
    while (best := min(costs, key=costs.get)) not in tried:
        tried.add(best)
        for d in (best - 1, best + 1):
            if d in candidates:
                coarse_fit(d, thetas[best])
    d = min(costs, key=costs.get)
    theta = thetas[d]
    most = windows or MAX_WINDOWS * 2 // sim.states(log, starts[:1]).shape[1]  # a window of a two-body plant or several joints carries more states and encoders
    use = starts if len(starts) <= most else starts[np.linspace(0, len(starts) - 1, most).round().astype(int)]
    if progress:
        progress(f"the final fit: delay {d} ticks, {len(use)} windows")
    prob = _Problem(sim, log, use, w, d)
    res = _solve(prob, theta, max_nfev=30, robust=True)
    theta = res.x[: prob.np]
    half, rms = _intervals(res, prob, res.f_scale)
    params = {}
    for k, v, h in zip(sim.keys, theta, half):
        determined = bool(np.isfinite(h) and h < abs(v))
        params[k] = Parameter(float(v), float(v - h) if np.isfinite(h) else -math.inf, float(v + h) if np.isfinite(h) else math.inf, determined)
    units = sim.units(sim.model(theta))
    out = Fit(plant, params, d, rate, dict(sorted(costs.items())), rms, windows=len(use), regression={k: v[1] for k, v in ranked.items()},
              unit=" or ".join(dict.fromkeys(units)))
    vlog = validate if validate is not None else log.part(n_fit - max(d, 10), log.n)
    meas, simulated = replay(plant, out.values, vlog, d, measured_b, sim)
    names = sim.names
    for j, name in enumerate(names):
        out.outputs[name] = {"fit_percent": percent_fit(meas[:, j], simulated[:, j]), "max_error": float(np.max(np.abs(meas[:, j] - simulated[:, j]))),
                             "unit": units[j]}
    out.fit_percent = min(o["fit_percent"] for o in out.outputs.values())
    out.max_error = max(o["max_error"] for o in out.outputs.values())
    k = max(d, 10)
    out.validation = (vlog.t[k:], meas, simulated, tuple(names))
    out.seconds = time.perf_counter() - start
    return out
