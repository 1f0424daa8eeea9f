"""The tuning experiment and its identifications (``ffbench tune``): the loop's timing, the notes' tuning move
built from the scenario's limits, the true gains a simulator knows, the least-squares and phase steps on the
setpoint's derivatives, and the iteration of a method run by run. `ffbench.analysis.tuning` judges and reports
(see its docstring for the procedure)."""

from __future__ import annotations

import dataclasses
import math
import sys
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..sim import runner
from ..plan import setpoint as setpoint_mod
from ..scenario import Feedforward, Scenario, Shaper, Trajectory
from ..results.trace import Trace

GAINS = ("kfa", "kfv", "kfc")
FLEX_GAINS = ("kfj", "kfs")

#: The phase procedure's constant-acceleration stretches last at least this many closed-loop time constants.
SETTLED_TIME_CONSTANTS = 2.0
#: A tuning move built from the scenario's limits is slowed down to at most this many physics steps per run.
MAX_STEPS_PER_RUN = 100_000
#: The tuned gains must cut the maximum error by at least this factor.
MIN_IMPROVEMENT = 10.0
#: The PD-alone error must be this many times the sensor's noise or resolution.
MIN_ERROR_OVER_SENSOR = 100.0
#: Largest condition number of the least-squares regressors (column-normalised).
MAX_CONDITION = 100.0
#: A gain whose share of the force (rms of its term / rms of the applied force) is below this is negligible.
NEGLIGIBLE_SHARE = 0.01
#: The mass term must be at least this share of the force: else the move hardly accelerates the mass and kfa is not determined.
MIN_MASS_SHARE = 0.05
#: Converged: one more update changes the feedforward force by less than this share of the applied force.
CONVERGED_SHARE = 0.01


def _warn(msg: str) -> None:
    print(f"ffbench: warning: {msg}", file=sys.stderr)


# -- the loop's timing ------------------------------------------------------------------


@dataclass(frozen=True)
class LoopTiming:
    """How fast the sampled closed loop (friction removed) forgets a disturbance.

    Attributes:
        stable: no discrete pole outside the unit circle (|z| <= 1 + 1e-9, as ``ffbench modes`` says).
        max_abs_z: the largest discrete pole magnitude.
        time_constant: 1 / |Re s| of the slowest pole [s] (inf when a pole does not decay).
    """

    stable: bool
    max_abs_z: float
    time_constant: float


def loop_timing(s: Scenario) -> LoopTiming | None:
    """The closed loop's timing, or None for a user's own feedback law (not the PD that it is computed for)."""
    if s.controller.law:
        return None
    from ..plant import linear
    from .. import plant as plant_mod

    modes = linear.closed_loop_modes(plant_mod.build(s), s)
    rho = max(abs(m.z) for m in modes)
    decay = min(-m.s.real for m in modes)
    return LoopTiming(rho <= 1 + 1e-9, float(rho), 1.0 / decay if decay > 0 else math.inf)


# -- constant-acceleration stretches ---------------------------------------------------


def _runs(mask: np.ndarray) -> list[np.ndarray]:
    idx = np.flatnonzero(mask)
    return np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1) if len(idx) else []


def _stretches(phase: np.ndarray, v: np.ndarray, a: np.ndarray, jerk: np.ndarray) -> dict[tuple[int, int], np.ndarray]:
    """(phase, direction) -> the ticks of its longest stretch of constant acceleration (accelerating 1, decelerating 3)."""
    eps = 1e-9 * max(float(np.max(np.abs(jerk), initial=0.0)), 1e-12)
    out = {}
    for code in (1, 3):
        for direction in (1, -1):
            runs = _runs((phase == code) & (np.sign(v) == direction) & (np.abs(jerk) <= eps) & (a != 0))
            if runs:
                out[(code, direction)] = max(runs, key=len)
    return out


def _setpoint_stretches(s: Scenario) -> dict[tuple[int, int], float]:
    """(phase, direction) -> duration of the longest constant-acceleration stretch of the scenario's setpoint [s]."""
    t = np.arange(s.n_ticks) / s.controller.rate
    x = setpoint_mod.build(s).sample(t)
    st = _stretches(setpoint_mod.phases(x), x.velocity, x.acceleration, x.jerk)
    return {k: len(v) / s.controller.rate for k, v in st.items()}


# -- the experiment ---------------------------------------------------------------------


def _one_way(move: Trajectory, s: Scenario) -> float:
    """How long the move takes one way [s]; a joint-space move (a target per joint) as its time-synchronised joints take it."""
    there = dataclasses.replace(move, back_and_forth=False)
    if move.target is None:
        return setpoint_mod.point_to_point(there).end - move.start
    from ..plan import _setpoint
    from .. import plant as plant_mod

    return _setpoint(s.replace(trajectory=there), plant_mod.build(s), None)[0].end - move.start


def _slowed(move: Trajectory, lam: float) -> Trajectory:
    """The same profile `lam` times slower (every phase `lam` times longer)."""
    return dataclasses.replace(move, max_velocity=move.max_velocity / lam, max_acceleration=move.max_acceleration / lam**2,
                               max_jerk=move.max_jerk / lam**3, max_snap=move.max_snap / lam**4, pause=move.pause * lam)


def _with_move(s: Scenario, move: Trajectory) -> Scenario:
    one_way = _one_way(move, s)
    duration = move.start + 2 * one_way + move.pause + max(1.0, one_way / 2)
    return s.replace(trajectory=move, duration=float(math.ceil(duration * s.controller.rate) / s.controller.rate))


def own_move(s: Scenario, two_mass: bool) -> bool:
    """The scenario's trajectory is a tuning move itself: back and forth, order 2 or more (4 for two_mass)."""
    tr = s.trajectory
    return tr.kind == "point_to_point" and tr.back_and_forth and tr.order >= (4 if two_mass else 2)


def experiment(s: Scenario, two_mass: bool = False, warn: Callable[[str], None] = _warn) -> Scenario:
    """The tuning experiment for a scenario: its own back-and-forth move, or one built from its limits.

    A two-mass plant gets a snap-limited (order 4) move: the spring's terms
    (jerk, snap) can only be identified from a move that has them. A built move
    is slowed down until its constant-acceleration stretches last
    `SETTLED_TIME_CONSTANTS` closed-loop time constants (within
    `MAX_STEPS_PER_RUN`). The feedforward runs in gains mode, looking ahead by
    the loop's input delay and by half a period (hold compensation), so that
    each tick's feedforward is what the plant needs while that force acts:
    then gains equal to the plant's parameters make the error vanish, and the
    identifications converge to them.
    """
    tr = s.trajectory
    from ..scenario import joint_values

    if any(joint_values(s.controller.ki)):
        ki = s.controller.ki
        shown = f"{ki:g}" if np.ndim(ki) == 0 else "[" + ", ".join(f"{k:g}" for k in ki) + "]"
        warn(f"{s.source}: controller.ki = {shown} is switched off for tuning: integral action hides the error profile")
    ff = Feedforward(lookahead=s.delay_ticks / s.controller.rate, hold_compensation=True)
    base = s.replace(name=f"{s.name}-tuning", controller=dataclasses.replace(s.controller, ki=0.0), feedforward=ff, shaper=Shaper(), expect={})
    if own_move(s, two_mass):
        return _with_move(base, tr)
    if tr.target is not None:  # a joint-space move: the scenario's own, there and back
        return _with_move(base, tr if tr.back_and_forth else dataclasses.replace(tr, back_and_forth=True, pause=max(tr.pause, 0.3)))
    d = abs(tr.distance) if tr.kind == "point_to_point" else abs(2 * tr.amplitude)
    d = d or 1.0
    # Thirds: d = 2 v T / 3 and a = 3 v / T = 2 v^2 / d, within the scenario's limits.
    v = min(tr.max_velocity, math.sqrt(tr.max_acceleration * d / 2))
    T = 1.5 * d / v
    order = 4 if two_mass else (3 if tr.order >= 3 else 2)
    a = 3 * v / T
    jerk = 12 * a / T  # jerk and snap phases of T / 12
    move = Trajectory(
        kind="point_to_point", order=order, distance=d, max_velocity=v, max_acceleration=a,
        max_jerk=jerk if order >= 3 else tr.max_jerk, max_snap=12 * jerk / T, start=0.2, back_and_forth=True, pause=max(0.3, T / 6),
    )
    exp = _with_move(base, move)
    timing = loop_timing(exp)
    if timing is None or not timing.stable or not math.isfinite(timing.time_constant):
        return exp
    stretches = _setpoint_stretches(exp)
    shortest = min(stretches.values(), default=0.0)
    if not shortest:
        return exp
    lam = SETTLED_TIME_CONSTANTS * timing.time_constant / shortest * 1.02  # 2 %: the stretches are whole ticks
    if lam <= 1:
        return exp
    slow = _with_move(base, _slowed(move, lam))
    cap = MAX_STEPS_PER_RUN * exp.timestep  # the longest run [s]
    for _ in range(5):  # the duration grows about linearly with lam
        if slow.duration <= cap or lam <= 1:
            break
        lam = max(1.0, lam * (cap - move.start - 1.0) / (slow.duration - move.start - 1.0) * 0.99)
        slow = _with_move(base, _slowed(move, lam))
    return slow


def true_gains(s: Scenario, two_mass: bool) -> dict[str, float]:
    """The ideal gains for the fed-back mass to follow the setpoint: plant parameters.

    Two-mass, to fourth order in s: feedback on A (A follows, B through
    (c s + k) / (mB s^2 + c s + k) = 1 - (mB / k) s^2 + ...) needs
    F = (mA + mB) a + b v + Fc sign(v) - (mB^2 / k) snap; feedback on B (the load
    follows) needs (mA + mB) a + b (v + mB jerk / k) + Fc sign(v) + (mA mB / k) snap.
    """
    p = s.plant.generic()  # a rotary plant's inertias as the masses
    if not two_mass:
        return {"kfa": p.mass, "kfv": p.viscous, "kfc": p.coulomb}
    rigid = {"kfa": p.mass_a + p.mass_b, "kfv": p.viscous, "kfc": p.coulomb}
    if s.controller.measure == "b":
        return rigid | {"kfj": p.viscous * p.mass_b / p.stiffness, "kfs": p.mass_a * p.mass_b / p.stiffness}
    return rigid | {"kfj": 0.0, "kfs": -p.mass_b**2 / p.stiffness}


def with_gains(s: Scenario, gains: dict[str, float]) -> Scenario:
    """The scenario with these feedforward gains (gains mode; its look-ahead and hold compensation kept)."""
    ff = s.feedforward
    value = lambda v: float(v) if np.ndim(v) == 0 else tuple(map(float, v))  # noqa: E731  (a list: one gain per joint)
    return s.replace(feedforward=Feedforward(lookahead=ff.lookahead, hold_compensation=ff.hold_compensation, **{k: value(v) for k, v in gains.items()}))


def measured_error(tr: Trace) -> np.ndarray:
    """The error a user sees: setpoint minus the sensor's reading."""
    return tr["setpoint"] - tr["sensor_position"]


# -- the two identifications ------------------------------------------------------------


class _Failed(Exception):
    """A procedure that cannot produce gains from a run (the reason is the message)."""


def _basis(s: Scenario, tr: Trace, names: tuple[str, ...], x: setpoint_mod.Samples | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The regressors at the moving ticks (one column per gain) and the mask of those ticks.

    The force applied after tick k is held for a period: it acts, on average, at its middle. `x`: the
    channel's setpoint sampled there (default: the one-joint scenario's, `_mid_samples`).
    """
    mid = tr.t + 0.5 / s.controller.rate
    x = setpoint_mod.build(s).sample(mid) if x is None else x
    columns = {"kfa": x.acceleration, "kfv": x.velocity, "kfc": np.sign(x.velocity), "kfj": x.jerk, "kfs": np.broadcast_to(x.snap, mid.shape)}
    moving = (tr["phase"] != 0) & (np.abs(x.velocity) > 1e-9)
    return np.column_stack([columns[n][moving] for n in names]), moving


def _least_squares_step(s: Scenario, tr: Trace, names: tuple[str, ...], x: setpoint_mod.Samples | None = None, hold: float = 0.0) -> dict[str, float]:
    """One run's gains: the applied force, less the force holding the joint at rest (`hold`), regressed on the basis."""
    A, moving = _basis(s, tr, names, x)
    if len(A) < len(names):
        raise _Failed("the setpoint hardly moves: nothing to regress")
    theta, *_ = np.linalg.lstsq(A, tr["force"][moving] - hold, rcond=None)
    return dict(zip(names, map(float, theta)))


def condition(s: Scenario, tr: Trace, names: tuple[str, ...], x: setpoint_mod.Samples | None = None) -> tuple[float, tuple[str, str]]:
    """Condition number of the column-normalised regressors, and the two gains the move separates worst."""
    A, _ = _basis(s, tr, names, x)
    norms = np.linalg.norm(A, axis=0)
    if np.any(norms == 0):
        zero = names[int(np.argmin(norms))]
        return math.inf, (zero, zero)
    _, sv, vt = np.linalg.svd(A / norms, full_matrices=False)
    worst = np.argsort(-np.abs(vt[-1]))[:2]
    return float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf, (names[worst[0]], names[worst[1]])


def _windows(s: Scenario, tr: Trace) -> dict[tuple[int, int], dict]:
    """The second half of the longest constant-acceleration stretch of each phase and direction: mean error, a, v, slope."""
    e = measured_error(tr)
    out = {}
    for key, run in _stretches(tr["phase"], tr["setpoint_velocity"], tr["setpoint_acceleration"], tr["setpoint_jerk"]).items():
        half = run[len(run) // 2 :]
        if len(half) < 4:
            continue
        out[key] = {"dir": key[1], "e": float(np.mean(e[half])), "a": float(np.mean(tr["setpoint_acceleration"][half])),
                    "v": float(np.mean(tr["setpoint_velocity"][half])), "slope": float(np.polyfit(tr.t[half], e[half], 1)[0])}
    return out


def _phase_step(s: Scenario, tr: Trace, gains: dict[str, float]) -> dict[str, float]:
    """One run's corrections (dkfa, dkfv, dkfc) by the notes' phase procedure."""
    kp, kv = s.controller.kp, s.controller.kv
    w = _windows(s, tr)
    if (3, 1) not in w or (1, -1) not in w:
        raise _Failed("no stretch of constant acceleration decelerating forward and accelerating backward to compare")
    if kp <= 0:
        raise _Failed("kp = 0: the error does not settle to a level to read")
    ramps = list(w.values())
    # Kfv: while the velocity ramps, the viscous mismatch makes the error slope by db a / kp.
    db = float(np.mean([kp * x["slope"] / x["a"] for x in ramps]))
    # Kfc: decelerating forward vs accelerating backward (both a < 0, equal): their difference is 2 dFc + db (v_f - v_b).
    df, ab = w[(3, 1)], w[(1, -1)]
    dfc = kp * (df["e"] - ab["e"]) / 2 - db * (df["v"] - ab["v"]) / 2
    # Kfa: what is left of the error while accelerating and decelerating (with the slope's own offset, (kv + b) db a / kp).
    b = gains.get("kfv", 0.0) + db
    dm = float(np.mean([(kp * x["e"] - db * x["v"] - dfc * x["dir"]) / x["a"] + (kv + b) * db / kp for x in ramps]))
    return {"kfa": dm, "kfv": db, "kfc": dfc}


@dataclass
class Run:
    """One run of an iteration: the gains it ran with, its max error, and the update its trace gives."""

    gains: dict[str, float]
    max_error: float
    update: dict[str, float] | None  # None when the procedure could not read this run
    failure: str | None = None


@dataclass
class Method:
    """One identification method's outcome.

    Attributes:
        name: "least squares" or "phase procedure".
        gains: the best run's gains; None when the procedure failed (see `failed`).
        history: every run, in order.
        failed: why the procedure produced no gains (None: it did).
        problems: why its gains are unreliable (empty: reliable).
        advice: what to change, for the problems.
        shares: each gain's share of the applied force on the tuning move (rms of its term / rms of the force).
        condition: least squares: the condition number of its regressors.
        error_after: the max error with its gains [m] (None when it failed).
        overcompensated_after: the over-compensation note on the run with its gains.
    """

    name: str
    gains: dict[str, float] | None
    history: list[Run]
    failed: str | None = None
    problems: list[str] = field(default_factory=list)
    advice: list[str] = field(default_factory=list)
    shares: dict[str, float] = field(default_factory=dict)
    condition: float | None = None
    error_after: float | None = None
    overcompensated_after: bool = False

    @property
    def runs(self) -> int:
        return len(self.history)

    @property
    def reliable(self) -> bool:
        return self.gains is not None and not self.failed and not self.problems

    @property
    def undetermined(self) -> list[str]:
        """The gains whose term is under `NEGLIGIBLE_SHARE` of the force on the tuning move: the move does not determine them."""
        return [n for n, sh in self.shares.items() if n != "kfa" and sh < NEGLIGIBLE_SHARE]

    @property
    def result(self) -> dict[str, float]:
        """The gains to use: the determined ones, 0 for those the move does not determine."""
        return {n: (0.0 if n in self.undetermined else g) for n, g in (self.gains or {}).items()}


def _iterate(name: str, exp: Scenario, start: dict[str, float], update, max_runs: int, progress: Callable[[str], None] | None = None,
             play: Callable[[dict[str, float]], Trace] | None = None, shown: str | None = None, error: Callable[[Trace], float] | None = None) -> Method:
    """Run, update, run again until the max error stops improving; the best run's gains.

    `play`: the trace a run with these gains gives (default: the experiment's, with them); `shown`: the
    method's name in the progress lines (default `name`); `error`: a whole run's error (default: its max
    |measured_error|).
    """
    if play is None:
        play = lambda g: runner.whole(runner.run(with_gains(exp, g))).trace  # noqa: E731
    if error is None:
        error = lambda tr: float(np.max(np.abs(measured_error(tr))))  # noqa: E731
    gains = dict(start)
    history: list[Run] = []
    best: Run | None = None
    for i in range(max_runs):
        tr = play(gains)
        err = error(tr) if len(tr) == exp.n_ticks else math.inf
        if progress is not None:
            progress(f"{shown or name} run {i + 1} (at most {max_runs}): max error {err:.3g}")
        try:
            nxt, why = (update(tr, gains), None) if math.isfinite(err) else (None, "the run diverged")
        except _Failed as exc:
            nxt, why = None, str(exc)
        run = Run(dict(gains), err, nxt, why)
        history.append(run)
        if best is None or err < best.max_error * (1 - 1e-3):
            best = run
        elif len(history) > 2:
            break  # stopped improving
        if nxt is None:
            break
        gains = nxt
    assert best is not None
    if best is history[0]:  # never better than where it started (PD alone)
        reason = history[0].failure or (f"no improvement over PD alone in {len(history)} runs" if len(history) > 1 else "no improvement over PD alone")
        return Method(name, None, history, failed=reason)
    return Method(name, best.gains, history)
