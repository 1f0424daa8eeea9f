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

import dataclasses
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from ..errors import InputError

#: --plant names -> the lumped kind, its built-in model, the fitted [plant] keys.
PLANTS = {
    "sliding_mass": ("sliding_mass", "sliding_mass", ("mass", "viscous", "coulomb")),
    "hinge": ("rotary_inertia", "hinge", ("inertia", "viscous", "coulomb")),
    "two_mass": ("two_mass", "two_mass", ("mass_a", "mass_b", "stiffness", "damping", "viscous", "coulomb")),
    "two_inertia": ("two_inertia", "two_inertia", ("inertia_a", "inertia_b", "stiffness", "damping", "viscous", "coulomb")),
}
def two_body(kind: str) -> bool:
    """Whether a --plant name is a two-body plant (its lumped kind's joint B: `ffbench.plant.KINDS`)."""
    from ..plant import KINDS

    return KINDS[PLANTS[kind][0]][1] is not None


#: The window of one shooting segment [s] and the least log the fit takes (windows for the fit and for validation).
WINDOW = 0.2
MIN_WINDOWS = 8
MAX_WINDOWS = 24
#: Share of a log kept for validation when no second log is given.
VALIDATION_SHARE = 0.25


@dataclass(frozen=True)
class Log:
    """A machine's log: ticks, the controller's forces (before any delay) and the encoders.

    Attributes:
        path: where it came from, for messages.
        t: the control ticks [s].
        force: the commanded force at each tick [N or N m]; (n, channels) for a log of several joints.
        position: the driven joint's encoder [m or rad]; (n, joints) for a log of several joints.
        position_b: the load encoder (two-body plants; None without one).
        setpoint: the setpoint, if logged (None otherwise).
        keys: the ``# key = value`` lines.
        joints: the joints of a log of several (`position_<joint>` columns, in the model's order); () for one.
        driven: the actuated joints among them, one per channel (`force_<joint>` columns, the actuators' order).
    """

    path: str
    t: np.ndarray
    force: np.ndarray
    position: np.ndarray
    position_b: np.ndarray | None = None
    setpoint: np.ndarray | None = None
    keys: dict = field(default_factory=dict)
    joints: tuple[str, ...] = ()
    driven: tuple[str, ...] = ()

    @property
    def rate(self) -> float:
        return float(f"{1.0 / float(np.median(np.diff(self.t))):.9g}")  # 1000, not the 999.9999999999991 of a CSV's rounded ticks

    @property
    def n(self) -> int:
        return len(self.t)

    def part(self, k0: int, k1: int) -> "Log":
        cut = lambda a: None if a is None else a[k0:k1]  # noqa: E731
        return Log(self.path, self.t[k0:k1], self.force[k0:k1], self.position[k0:k1], cut(self.position_b), cut(self.setpoint), self.keys, self.joints, self.driven)

    def channel(self, c: int) -> "Log":
        """The one-joint log of channel c (its force and its joint's encoder) of a log of several joints."""
        return Log(self.path, self.t, self.force[:, c], self.position[:, self.joints.index(self.driven[c])], keys=self.keys)


def read_log(path: str | Path, joints: Sequence[str] = (), driven: Sequence[str] = ()) -> Log:
    """Read and check a log: columns t, force, position, optionally position_b, setpoint; for a model of several
    joints (`joints`, the actuated ones `driven`) position_<joint> for each joint and force_<joint> for each driven one.

    Raises `InputError` naming the file, the column or key, and the problem.
    """
    path = Path(path)
    src = str(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(src, "", f"cannot read the log: {exc.strerror if isinstance(exc, OSError) else exc}") from None
    keys: dict[str, str] = {}
    lines = []
    for line in text.splitlines():
        s = line.strip()
        if s.startswith("#"):
            if "=" in s:
                k, v = s[1:].split("=", 1)
                keys[k.strip()] = v.strip()
        elif s:
            lines.append(s)
    if len(lines) < 2:
        raise InputError(src, "", "expected a header row (t, force, position) and samples")
    header = [h.strip() for h in lines[0].split(",")]
    if len(set(header)) != len(header):
        raise InputError(src, "", "a column appears twice in the header")
    forces = [f"force_{j}" for j in driven] if joints else ["force"]
    positions = [f"position_{j}" for j in joints] if joints else ["position"]
    for name in ("t", *forces, *positions):
        if name not in header:
            raise InputError(src, name, f"missing column (the log needs t, {', '.join(forces + positions)}; it has {', '.join(header)})")
    rows = []
    for i, line in enumerate(lines[1:], start=2):
        cells = line.split(",")
        if len(cells) != len(header):
            raise InputError(src, f"line {i}", f"{len(cells)} values for {len(header)} columns")
        try:
            rows.append([float(c) for c in cells])
        except ValueError:
            raise InputError(src, f"line {i}", f"not a number in {line!r}") from None
    data = np.array(rows, dtype=float)
    col = {h: data[:, i] for i, h in enumerate(header)}
    for name in header:
        bad = np.flatnonzero(~np.isfinite(col[name]))
        if len(bad):
            raise InputError(src, name, f"NaN or infinite value at sample {bad[0] + 1} (t = {col['t'][bad[0]]:g} s)" if name != "t" else f"NaN or infinite time at sample {bad[0] + 1}")
    t = col["t"]
    dt = np.diff(t)
    if len(t) < 3 or np.any(dt <= 0):
        raise InputError(src, "t", "needs at least three samples" if len(t) < 3 else f"not increasing at sample {int(np.flatnonzero(dt <= 0)[0]) + 2} (t = {t[int(np.flatnonzero(dt <= 0)[0]) + 1]:g} s)")
    period = float(np.median(dt))
    jitter = np.abs(dt - period)
    if np.any(jitter > 1e-3 * period):
        k = int(np.argmax(jitter))
        raise InputError(src, "t", f"irregular: the ticks must be one control period apart ({period:g} s), but t[{k + 1}] - t[{k}] = {dt[k]:g} s")
    if "rate" in keys:
        try:
            rate = float(keys["rate"])
        except ValueError:
            raise InputError(src, "rate", f"not a number: {keys['rate']!r}") from None
        if not abs(rate * period - 1) < 1e-3:
            raise InputError(src, "rate", f"{rate:g} Hz, but the ticks are {period:g} s apart ({1 / period:g} Hz)")
    for name in forces:
        if not np.any(col[name] != 0):
            raise InputError(src, name, "zero throughout: the log shows no force, so nothing to fit")
    for name in positions:
        if np.ptp(col[name]) == 0:
            raise InputError(src, name, "never changes: the force never moved the plant, so the log determines nothing")
    if not joints:
        return Log(src, t, col["force"], col["position"], col.get("position_b"), col.get("setpoint"), keys)
    return Log(src, t, np.column_stack([col[n] for n in forces]), np.column_stack([col[n] for n in positions]), None, None, keys,
               tuple(joints), tuple(driven))


# -- the plant, simulated by MuJoCo -----------------------------------------------------


#: The physics the fit identifies with: the friction constraint "stiff" (stiction holding), the default step.
FIT_PHYSICS = {"friction": "stiff"}


def plant_scenario(kind: str, values: dict[str, float], rate: float, physics: dict | None = None):
    """The scenario of ffbench's lumped plant `kind` with `values` for its [plant] keys, at the log's rate."""
    from ..scenario import from_dict

    raw = {"duration": 1.0, "plant": {"model": PLANTS[kind][1], **{k: float(v) for k, v in values.items()}}, "controller": {"rate": rate}}
    return from_dict({**raw, "physics": physics or FIT_PHYSICS}, source="<fit>", default_name="fit")


class Simulator:
    """Open-loop windows of ffbench's plant: initial states and forces in, encoder positions at the ticks out.

    The states are the positions of the model's joints, then their velocities; the measured outputs are the
    first `ny` positions (a lumped plant: A, and B where the log has its encoder; an MJCF: every joint).
    """

    def __init__(self, kind: str, rate: float, measured_b: bool):
        self.kind, self.rate, self.measured_b = kind, rate, measured_b
        self.keys = PLANTS[kind][2]
        self.two = two_body(kind)
        self.names = ("position", "position_b") if self.two and measured_b else ("position",)
        self.physics = FIT_PHYSICS

    def model(self, theta: np.ndarray):
        from .. import plant as plant_mod

        return plant_mod.build(plant_scenario(self.kind, dict(zip(self.keys, theta)), self.rate, self.physics))

    def measured(self, log: Log) -> np.ndarray:
        """The log's encoders this plant is fitted to (n, ny)."""
        return np.stack([log.position] + ([log.position_b] if self.two and self.measured_b else []), axis=1)

    def states(self, log: Log, starts: np.ndarray) -> np.ndarray:
        """Each window's initial state from the encoders: the positions, and the slopes of a local quadratic (nwin, nq + nv)."""
        ys = [log.position] + ([log.position_b if log.position_b is not None else log.position] if self.two else [])
        return np.stack([y[starts] for y in ys] + [_slope(y, starts, log.rate) for y in ys], axis=1)

    def columns(self, p) -> list[int]:
        return [p.qpos_a] + ([p.qpos_b] if self.two and self.measured_b else [])

    def units(self, p) -> list[str]:
        """Each measured output's unit (m or rad)."""
        return [p.units[0]] * len(self.names)

    def run(self, theta: np.ndarray, x0: np.ndarray, forces: np.ndarray) -> np.ndarray:
        """Positions at ticks 1..W-1 of each window (nwin, W-1, ny) from states x0 (nwin, nq + nv) and applied forces (nwin, W-1[, nu])."""
        import mujoco
        from mujoco import rollout

        p = self.model(theta)
        m = p.model
        steps = round(1.0 / (self.rate * m.opt.timestep))
        d = mujoco.MjData(m)
        spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        size = mujoco.mj_stateSize(m, spec)
        nwin, w1 = forces.shape[:2]
        nq = m.nq
        states = np.empty((nwin, size))
        for i in range(nwin):
            d.qpos[:] = x0[i, :nq]
            d.qvel[:] = x0[i, nq:]
            d.time = 0.0
            mujoco.mj_getState(m, d, states[i], spec)
        ctrl = np.repeat(forces.reshape(nwin, w1, -1), steps, axis=1)
        out, _ = rollout.rollout(m, d, states, ctrl, nstep=w1 * steps)
        qpos = out[:, steps - 1 :: steps, 1 : 1 + nq]  # FULLPHYSICS: time, qpos, qvel, ...
        return qpos[:, :, self.columns(p)]


#: What --param may name in an MJCF: element.attribute -> the MjSpec element list and how to read and set it.
MJCF_ATTRIBUTES = {
    "mass": ("bodies", lambda e: e.mass, lambda e, v: (setattr(e, "explicitinertial", True), setattr(e, "mass", v))),
    "damping": ("joints", lambda e: e.damping[0], lambda e, v: e.damping.__setitem__(0, v)),
    "frictionloss": ("joints", lambda e: e.frictionloss, lambda e, v: setattr(e, "frictionloss", v)),
    "armature": ("joints", lambda e: e.armature, lambda e, v: setattr(e, "armature", v)),
}


def mjcf_joints(path: str | Path) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """The joints an MJCF's log must hold (every joint, in the model's order) and the driven ones (one per actuator), or ((), ()) for a model of one joint."""
    sim = MjcfSimulator(path, ("-",), 1000.0, check_params=False)
    return (sim.joints, sim.driven) if len(sim.joints) > 1 else ((), ())


class MjcfSimulator(Simulator):
    """Windows of a user's MJCF: every joint a hinge or slide, each actuator a plain motor on one (`ffbench.plant.robot`);
    the parameters are `--param` names, element.attribute."""

    def __init__(self, path: str | Path, params: Sequence[str], rate: float, check_params: bool = True):
        import mujoco

        from ..plant import build

        self.kind, self.rate, self.measured_b, self.two = "mjcf", rate, False, False
        self.path, self.keys = Path(path), tuple(params)
        if not self.keys:
            raise InputError("--param", "", "an MJCF plant needs the parameters to fit: --param BODY.mass, --param JOINT.damping, JOINT.frictionloss, JOINT.armature")
        try:
            spec = mujoco.MjSpec.from_file(str(self.path))
            model = spec.compile()
        except Exception as exc:
            raise InputError(str(path), "--plant", f"cannot load the MJCF: {str(exc).strip().splitlines()[0]}") from None
        slide_or_hinge = (int(mujoco.mjtJoint.mjJNT_SLIDE), int(mujoco.mjtJoint.mjJNT_HINGE))
        if model.njnt == 0 or any(int(model.jnt_type[j]) not in slide_or_hinge for j in range(model.njnt)):
            raise InputError(str(path), "--plant", "ffbench fit takes an MJCF whose joints are all hinges or slides (each one's position logged)")
        self.joints = tuple(model.joint(j).name for j in range(model.njnt))
        if len(self.joints) > 1 and not all(self.joints):
            raise InputError(str(path), "--plant", "every joint needs a name: it names the log's position_<joint> column")
        # The plant as ffbench runs it: its channels checked by the engine's own rules, the fit's physics.
        self.scenario = mjcf_scenario(self.path.resolve(), rate, model.nu, str(path), **FIT_PHYSICS)
        try:
            self.base = build(self.scenario)
        except InputError as exc:
            raise InputError(str(path), "--plant", exc.message) from None
        self.driven = tuple(c.name for c in self.base.channels)
        self.names = ("position",) if len(self.joints) == 1 else tuple(f"position_{j}" for j in self.joints)
        self.start = []
        for name in self.keys if check_params else ():
            element, _, attr = name.rpartition(".")
            if attr not in MJCF_ATTRIBUTES or not element:
                raise InputError("--param", name, f"expected ELEMENT.ATTRIBUTE with ATTRIBUTE one of {', '.join(MJCF_ATTRIBUTES)}")
            group, get, _ = MJCF_ATTRIBUTES[attr]
            found = next((e for e in getattr(spec, group) if e.name == element), None)
            if found is None:
                raise InputError("--param", name, f"{self.path.name} has no {dict(bodies='body', joints='joint')[group]} named {element!r}")
            self.start.append(float(get(found)))

    def spec(self, theta: np.ndarray):
        """The MJCF's spec with the parameters set to theta."""
        import mujoco

        spec = mujoco.MjSpec.from_file(str(self.path))
        for name, v in zip(self.keys, theta):
            element, _, attr = name.rpartition(".")
            group, _, put = MJCF_ATTRIBUTES[attr]
            put(next(e for e in getattr(spec, group) if e.name == element), float(v))
        return spec

    def model(self, theta: np.ndarray):
        from ..plant import physics_options, stiffen_friction

        spec = self.spec(theta)
        physics_options(spec, self.scenario)
        m = spec.compile()
        stiffen_friction(m)
        return dataclasses.replace(self.base, model=m, design=m)

    def measured(self, log: Log) -> np.ndarray:
        return log.position.reshape(log.n, -1)

    def states(self, log: Log, starts: np.ndarray) -> np.ndarray:
        y = self.measured(log)
        return np.concatenate([y[starts], np.stack([_slope(y[:, j], starts, log.rate) for j in range(y.shape[1])], axis=1)], axis=1)

    def columns(self, p) -> list[int]:
        m = p.model
        return [int(m.jnt_qposadr[j]) for j in range(m.njnt)]

    def units(self, p) -> list[str]:
        import mujoco

        return ["rad" if int(p.model.jnt_type[j]) == int(mujoco.mjtJoint.mjJNT_HINGE) else "m" for j in range(p.model.njnt)]


def _slope(y: np.ndarray, k: np.ndarray, rate: float, half: int = 10) -> np.ndarray:
    """The velocity at ticks k: the slope of a quadratic fitted over +-half ticks (a Savitzky-Golay derivative)."""
    j = np.arange(-half, half + 1)
    weights = j / (j @ j) * rate  # the quadratic's slope at the centre: its even part does not enter
    idx = np.clip(k[:, None] + j[None, :], 0, len(y) - 1)
    return y[idx] @ weights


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
    """
    start = time.perf_counter()
    rate = log.rate
    if plant not in PLANTS:
        if not plant.endswith(".xml"):
            raise InputError("--plant", plant, f"not a plant ffbench fits: one of {', '.join(PLANTS)}, or an MJCF file (.xml) with --param")
        if not Path(plant).is_file():
            raise InputError("--plant", plant, "no such MJCF file")
        sim = MjcfSimulator(plant, params, rate)
    w = max(int(round(window * rate)), 20)
    two = plant in PLANTS and two_body(plant)
    measured_b = two and log.position_b is not None
    if plant in PLANTS:
        sim = Simulator(plant, rate, measured_b)
    n_fit = log.n if validate is not None else int(log.n * (1 - VALIDATION_SHARE))
    k0 = max(max_delay if delays is None else max(delays), 11)
    starts = _windows(log, k0, n_fit, w)
    need = MIN_WINDOWS * w + k0
    if len(starts) < MIN_WINDOWS or (validate is None and log.n - n_fit < w):
        raise InputError(log.path, "t", f"too short: {log.n} ticks ({log.n / rate:g} s); the fit needs at least {MIN_WINDOWS} windows of "
                         f"{w} ticks{'' if validate is not None else ' and a quarter more for validation'} (about {need / rate / (1 if validate is not None else 1 - VALIDATION_SHARE):.3g} s)")
    candidates = list(range(0, max_delay + 1)) if delays is None else list(delays)
    # The search: the regression ranks every candidate (cheap); the output-error fit runs at the best and its
    # neighbours on a subset of the windows, and its cost decides; the final fit uses every window (at most MAX_WINDOWS).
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


# -- outputs: the fitted scenario, the figure, the recording -----------------------------


def fitted_mjcf(path: str | Path, params: Sequence[str], values: dict[str, float], rate: float):
    """The MJCF with the fitted values (MjSpec.to_xml; its mesh and texture folders made absolute, so that it loads
    from anywhere) and the fitted plant as the fit simulated it."""
    sim = MjcfSimulator(path, params, rate)
    theta = np.array([values[k] for k in sim.keys])
    spec = sim.spec(theta)
    here = Path(path).resolve().parent
    spec.meshdir, spec.texturedir = (str(here / d) for d in (spec.meshdir, spec.texturedir))
    return spec.to_xml(), sim.model(theta)


def _move_limits(y: np.ndarray, rate: float) -> tuple[float, float, float]:
    """A move as large and fast as an encoder's: its range, its 95th-percentile speed and an acceleration to reach it."""
    k = np.arange(10, len(y) - 10)
    vmax = float(max(np.percentile(np.abs(_slope(y, k, rate)), 95), 1e-6))
    return float(np.ptp(y)), vmax, float(max(4 * vmax, 1e-6) * 2)


def scenario_dict(result: Fit, log: Log, name: str, source: str, model: tuple | None = None) -> dict:
    """A scenario on the fitted plant, ready to run: the log's rate and delay, feedforward from the fitted
    parameters (looking ahead by the delay), a move as large and fast as the log's, and for a lumped plant a
    [sweep] that varies each parameter uniformly over its 95 % interval (determined parameters only).

    model: for an MJCF, the fitted model's file name (beside the scenario) and plant (`fitted_mjcf`); its feedforward
    is the fitted model's inverse dynamics and its gains come from the mass matrix at the start pose.
    """
    v = result.values
    rate = result.rate
    def key(k: str) -> float | None:
        try:
            return float(log.keys[k]) if k in log.keys else None
        except ValueError:
            raise InputError(log.path, k, f"not a number: {log.keys[k]!r}") from None
    # PD at a fiftieth of the rate (at most 20 Hz), slower where the delay (plus the hold's half tick) would take
    # more than 35 deg of phase at the crossover (about 1.5 wn at damping 0.7)
    wn = min(2 * math.pi * min(rate / 50, 20.0), 0.4 / (result.delay + 0.5 / rate))
    undetermined = [kk for kk, p in result.parameters.items() if not p.determined]
    if model is None:
        # the moving mass (inertia): the whole of a two-body plant's
        mass = np.array([v.get("mass") or v.get("inertia") or v.get("mass_a", 0.0) + v.get("mass_b", 0.0) or v.get("inertia_a", 0.0) + v.get("inertia_b", 0.0)])
        ys = [log.position]
        plant = {"model": PLANTS[result.kind][1], **{kk: float(x) for kk, x in v.items()}}
        ff = {"mode": "gains", "kfa": float(mass[0]), "kfv": float(v.get("viscous", 0.0)), "kfc": float(v.get("coulomb", 0.0))}
    else:
        import mujoco

        file, built = model
        m, d = built.model, mujoco.MjData(built.model)
        d.qpos[:] = built.home
        mujoco.mj_forward(m, d)
        full = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, full)
        # the inertia each joint sees with the others free, 1 / (M^-1)_jj (below M_jj on a coupled arm): gains
        # designed on M_jj would put a joint's crossover higher than designed (3x on a two-link arm), past the delay's margin
        mass = 1.0 / np.diag(np.linalg.inv(full))[[c.dof_a for c in built.channels]]
        ys = [log.channel(c).position for c in range(len(log.driven))] if log.joints else [log.position]
        plant = {"model": file}
        ff = {"mode": "model", "hold_compensation": True}
        start = np.array([built.home[c.qpos_a] for c in built.channels])
    gains = [key("kp"), key("kv")]
    kp = gains[0] if gains[0] is not None else mass * wn**2
    kv = gains[1] if gains[1] is not None else 2 * 0.7 * mass * wn
    limits = np.array([_move_limits(y, rate) for y in ys])  # (channels, 3): distance, vmax, amax
    duration = round(0.2 + 2 * float(np.max(limits[:, 0] / limits[:, 1] + limits[:, 1] / limits[:, 2])) + 1.0, 3)
    one = len(ys) == 1
    if not one:  # several joints move to target positions, from the start pose
        limits[:, 0] += start
    joint = (lambda a: float(np.asarray(a).ravel()[0])) if one else (lambda a: [float(x) for x in np.broadcast_to(a, (len(ys),))])
    half = {kk: (p.high - p.value) for kk, p in result.parameters.items() if p.determined and p.high > p.value} if model is None else {}
    what = result.kind if model is None else Path(source).name
    return {
        "name": name,
        "description": (f"Fitted by ffbench fit to {Path(log.path).name} ({what}, delay {result.delay_ticks} ticks): validation fit "
                        f"{result.fit_percent:.1f} %, max error {result.max_error:.3g}." + (f" Not determined by the log: {', '.join(undetermined)}." if undetermined else "")),
        "duration": duration,
        "plant": plant,
        "physics": {"friction": "stiff"},  # the friction model the fit identified with
        "trajectory": {"kind": "point_to_point", "order": 3, ("distance" if one else "target"): joint(limits[:, 0]), "max_velocity": joint(limits[:, 1]),
                       "max_acceleration": joint(limits[:, 2]), "max_jerk": joint(limits[:, 2] * 20), "start": 0.2, "back_and_forth": True, "pause": 0.3},
        "controller": {"rate": rate, "kp": joint(kp), "kv": joint(kv), "delay": result.delay},
        "feedforward": {**ff, "lookahead": result.delay},
        **({"sweep": {"samples": 20, "seed": 0, "vary": {f"plant.{kk}": float(h) for kk, h in half.items()}}} if half else {}),
    }


def mjcf_scenario(model: str | Path, rate: float, n: int, source: str = "<fit>", **physics):
    """A minimal scenario on an MJCF file of n channels (the engine's checks of its actuators, the physics at `rate`)."""
    from ..scenario import from_dict

    move = {k: [1.0] * n for k in ("target", "max_velocity", "max_acceleration", "max_jerk")} if n > 1 else {}
    ctrl = {"kp": [1.0] * n, "kv": [1.0] * n} if n > 1 else {}
    return from_dict({"duration": 1.0, "plant": {"model": str(model)}, "physics": physics, "controller": {"rate": rate, **ctrl}, "trajectory": move},
                     source=source, default_name="fit")


def figure(result: Fit, path: Path) -> None:
    """Measured against simulated positions over the validation part, and the residuals."""
    from ..outputs import plots  # noqa: F401  (the Agg backend)
    import matplotlib.pyplot as plt

    from ..files import atomic_path

    t, meas, sim, names = result.validation
    units = list(dict.fromkeys(result.outputs[n].get("unit", result.unit) for n in names))  # one pair of axes per unit
    fig, grid = plt.subplots(2, len(units), sharex=True, figsize=(9 if len(units) == 1 else 6 * len(units), 6), squeeze=False)
    for j, name in enumerate(names):
        unit = result.outputs[name].get("unit", result.unit)
        top, bottom = grid[:, units.index(unit)]
        line = top.plot(t, meas[:, j], label=f"{name} measured")[0]
        top.plot(t, sim[:, j], "--", color=line.get_color(), alpha=0.8, label=f"{name} simulated (fitted plant)")
        bottom.plot(t, meas[:, j] - sim[:, j], color=line.get_color(), label=f"{name}: {result.outputs[name]['fit_percent']:.1f} % fit")
    for c, unit in enumerate(units):
        grid[0, c].set_ylabel(f"position [{unit}]")
        grid[1, c].set_ylabel(f"measured - simulated [{unit}]")
        grid[1, c].set_xlabel("t [s]")
    for a in grid.ravel():
        a.legend(loc="best", fontsize=8)
        a.grid(True, alpha=0.3)
    fig.suptitle(f"validation of the fitted {Path(result.kind).name}: {result.fit_percent:.1f} % fit (the worst encoder's), delay {result.delay_ticks} ticks")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


def record(result: Fit, path: Path) -> None:
    """A rerun recording of the validation: measured and simulated positions and their difference."""
    import uuid

    import rerun as rr
    import rerun.blueprint as rrb

    from ..files import atomic_path

    t, meas, sim, names = result.validation
    bp = rrb.Blueprint(rrb.Vertical(rrb.TimeSeriesView(name="position: measured and simulated", origin="/fit/position"),
                                    rrb.TimeSeriesView(name="measured - simulated", origin="/fit/residual")), collapse_panels=True)
    with atomic_path(path) as tmp:
        rec = rr.RecordingStream("ffbench", recording_id=str(uuid.uuid4()))
        rec.set_sinks(rr.FileSink(str(tmp)), default_blueprint=bp)
        times = rr.TimeColumn("sim_time", duration=np.asarray(t, dtype=float) - float(t[0]))
        for j, name in enumerate(names):
            for what, values in (("measured", meas[:, j]), ("simulated", sim[:, j])):
                rec.send_columns(f"fit/position/{name}_{what}", indexes=[times], columns=rr.Scalars.columns(scalars=values))
            rec.send_columns(f"fit/residual/{name}", indexes=[times], columns=rr.Scalars.columns(scalars=meas[:, j] - sim[:, j]))
        rec.flush()
        rec.disconnect()
