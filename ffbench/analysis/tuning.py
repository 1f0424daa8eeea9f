"""Feedforward tuning (``ffbench tune``): the course notes' procedure, done automatically, checked and scored.

The experiment is the notes' tuning move: forward and back with a pause, each
move about a third accelerating, a third at constant velocity and a third
decelerating, on the scenario's PD loop (integral action off). Two
identifications of the feedforward gains, each iterated run by run with the
previous estimate fed forward:

- least squares: the applied force regressed on the setpoint's derivatives
  (acceleration, velocity, sign of velocity; jerk and snap for two_mass),
  evaluated at the middle of the period over which the force is held,
  samples at rest left out (friction at rest is not Fc sign(v)). As the
  estimate improves the motion follows the setpoint, so the regression's bias
  (it uses the setpoint, not the motion) vanishes.
- the phase procedure of the notes, from the error the sensor reports: in the
  second half of each constant-acceleration stretch, the error dynamics
  m e'' + (kv + b) e' + kp e = dm a + db v + dFc sign(v) are at quasi-steady
  state, kp e = dm a + db v + dFc sign(v) - (kv + b) db a / kp. Kfc from the
  error decelerating forward against accelerating backward, Kfv from the
  error's slope while the velocity ramps (db a / kp), Kfa from the error
  while accelerating.

Both stop when the maximum error stops improving and keep the best run. The
feedforward of the experiment looks ahead by the loop's input delay and by
half a period (hold compensation): each tick's feedforward is then what the
plant needs while that force acts, so gains equal to the plant's parameters
leave no error and both iterations converge to them.

Whether the result can be trusted is judged from the experiment and the
outcome, not from the true plant (`Method.problems`; the loop's settling time
is the scenario model's, as ``ffbench modes`` computes it):

- The loop must be stable and settle within the move's phases. The phase
  procedure reads quasi-steady errors: its constant-acceleration stretches
  must last `SETTLED_TIME_CONSTANTS` closed-loop time constants (the slowest
  pole's 1 / |Re s|), so that the second half of each starts a time constant
  after the transient. A move built from the scenario's limits is slowed down
  until they do (a profile's time scale stretches by l with v / l, a / l^2,
  j / l^3, s / l^4), within `MAX_STEPS_PER_RUN` physics steps per run; the
  scenario's own tuning move is used as it is, and the verdict says how much
  to slow it (or how to make the loop settle faster).
- The error must be readable: PD alone, at least `MIN_ERROR_OVER_SENSOR`
  times the sensor's noise or resolution (the gains are read from it).
- The move must accelerate the mass: the kfa term at least `MIN_MASS_SHARE`
  of the applied force, else the mass is not determined.
- The gains must be physical: kfa > 0, kfv, kfc (and kfj) not negative, the
  snap gain of the sign the spring gives it. A gain whose term is under
  `NEGLIGIBLE_SHARE` of the force is not determined by the move: its sign is
  not judged and the result (`Method.result`) sets it to 0.
- Least squares must be well conditioned: the condition number of its
  column-normalised regressors at most `MAX_CONDITION`.
- Each method must have converged: one more update from the best run
  changes the feedforward force by less than `CONVERGED_SHARE` of the
  applied force.
- The gains must work: the maximum error at least `MIN_IMPROVEMENT` times
  below PD alone.
- Two methods that pass must agree: their rigid gains' terms differ by less
  than `CONVERGED_SHARE` of the force, else something they do not model
  biases one of them, and neither is trusted.

The scorecard compares the gains with the true plant values, which only a
simulator knows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable

import numpy as np

from ..sim import runner
from ..errors import InputError
from ..scenario import Scenario, Trajectory
from ..results.trace import Trace
from .tuning_experiment import (  # noqa: F401 (the experiment's names, re-exported: callers import them from here)
    GAINS, FLEX_GAINS, SETTLED_TIME_CONSTANTS, MAX_STEPS_PER_RUN, MIN_IMPROVEMENT, MIN_ERROR_OVER_SENSOR,
    MAX_CONDITION, NEGLIGIBLE_SHARE, MIN_MASS_SHARE, CONVERGED_SHARE, LoopTiming, loop_timing, _runs,
    _setpoint_stretches, _slowed, own_move, experiment, true_gains, with_gains, measured_error, _basis,
    _least_squares_step, condition, _phase_step, Run, Method, _iterate)

if TYPE_CHECKING:
    from .tuning_channels import ChannelsTuning


# -- over-compensation ------------------------------------------------------------------


@dataclass(frozen=True)
class Overcompensation:
    """The over-compensation check of one run (see `overcompensation`).

    Attributes:
        flagged: the feedforward over-compensates.
        judged: the run could be judged (a settled stretch of acceleration exists).
        excess: -mean(e sign(a)) / (m mean|a| / kp) over the settled stretches: the
            equivalent relative excess of kfa over the mass (None when not judged).
        dominance: -mean(e sign(a)) / rms(e) over the same samples (None when not judged).
        reason: why it was not judged, or the figures.
    """

    flagged: bool
    judged: bool
    excess: float | None
    dominance: float | None
    reason: str


#: Over-compensation: the opposite-sign error is at least this share of the error PD alone would have (m a / kp) ...
OVER_EXCESS = 0.1
#: ... and at least this share of the error's rms in the same samples.
OVER_DOMINANCE = 0.5


def overcompensation(tr: Trace, s: Scenario) -> Overcompensation:
    """Whether the feedforward overdoes it: while accelerating, the settled error opposes the acceleration.

    Physics: with feedforward gains kfa, kfv, kfc on a mass m (friction b, Fc) the
    error obeys m e'' + (kv + b) e' + kp e = (m - kfa) a + (b - kfv) v + (Fc - kfc) sign(v),
    so once the loop has settled in a stretch of acceleration the error is
    (m - kfa) a / kp plus the friction terms: its sign is that of the acceleration
    when the feedforward falls short, the opposite when it overdoes it (the
    notes' "over-tuned gains reverse the sign of the error profile").

    The judgement, on the error of the mass the design targets (two_mass:
    feedforward.target for the model and sampled designs; the fed-back mass for
    gains, which are tuned against it; the sensor's reading for the fed-back
    mass, the true position for the other):

    - Only settled samples: accelerating (phase 1; decelerating would confuse an
      under-compensated friction, which opposes the acceleration there, with an
      over-compensated mass), at least `SETTLED_TIME_CONSTANTS` closed-loop time
      constants (slowest pole) after the stretch began. Before that the error is
      the transient of the step in force (and, on a flexible plant, the load's
      ringing), whose sign says nothing about the gains. No such samples (an
      unstable or slowly settling loop, short phases, a cosine path slower to
      settle than its quarter period): not judged, no note.
    - Significant against the physics: -mean(e sign(a)) at least `OVER_EXCESS`
      (10 %) of m mean|a| / kp, the error PD alone would have; that is, the
      feedforward exceeds what the mass needs by a tenth or more. Smaller
      excesses are within ordinary model uncertainty (5-20 % in mass and
      damping) and within what the error's remaining transient leaves.
    - Significant against the run's own error: at least `OVER_DOMINANCE` of the
      rms error over the same samples, so the reversed sign is the profile's
      main feature and not a small offset under ringing or a residual of
      another cause.
    - Beyond the sensor: more than 3 sigma / sqrt(n) of the position noise (the
      mean over n samples) plus one resolution step (quantisation can bias a
      mean by up to half a step).
    """
    no = lambda why: Overcompensation(False, False, None, None, why)  # noqa: E731
    if tr.joints:
        return no("a plant with several joints: its joints' feedforward is not judged one by one")
    if not len(tr) or s.controller.kp <= 0:
        return no("no feedback to settle against (kp = 0)" if len(tr) else "empty run")
    two = "error_b" in tr
    p, c = s.plant.generic(), s.controller
    if None in ((p.mass_a, p.mass_b) if two else (p.mass,)):  # left to the model file: its value, as the run had it
        from .. import plant as plant_mod

        p = plant_mod.build(s).params.generic()
    if two:
        target = c.measure if s.feedforward.mode == "gains" else s.feedforward.target
        e = measured_error(tr) if target == c.measure else (tr["error_b"] if target == "b" else tr["error_a"])
        mass = (p.mass_a or 0.0) + (p.mass_b or 0.0)
    else:
        target, e, mass = c.measure, measured_error(tr), p.mass or 0.0
    a = tr["setpoint_acceleration"]
    runs = _runs((tr["phase"] == 1) & (a != 0))
    if not runs:
        return no("no acceleration")
    timing = loop_timing(s)
    if timing is None or not timing.stable:
        return no("the loop is not a stable PD loop: it does not settle")
    settle = SETTLED_TIME_CONSTANTS * timing.time_constant
    ticks = [r[tr.t[r] - tr.t[r[0]] >= settle] for r in runs]
    idx = np.concatenate(ticks) if ticks else np.array([], dtype=int)
    if len(idx) < 4:
        return no(f"no stretch of acceleration outlasts {SETTLED_TIME_CONSTANTS:g} closed-loop time constants ({settle:.3g} s)")
    opposite = -float(np.mean(e[idx] * np.sign(a[idx])))
    scale = mass * float(np.mean(np.abs(a[idx]))) / c.kp
    if not scale > 0:
        return no("no mass to compare the error against")
    rms = float(np.sqrt(np.mean(e[idx] ** 2)))
    measured = target == c.measure
    floor = (3 * s.sensor.noise / math.sqrt(len(idx)) + s.sensor.resolution) if measured else 0.0
    excess, dominance = opposite / scale, (opposite / rms if rms else 0.0)
    flagged = excess >= OVER_EXCESS and dominance >= OVER_DOMINANCE and opposite > floor
    return Overcompensation(flagged, True, excess, dominance,
                            f"settled error while accelerating {-opposite:+.3g} m against m a / kp = {scale:.3g} m ({-excess:+.1%}), {-dominance:+.2f} of its rms")


def overcompensated(tr: Trace, s: Scenario) -> bool:
    """See `overcompensation`."""
    return overcompensation(tr, s).flagged


# -- the whole procedure -----------------------------------------------------------------


@dataclass
class Tuning:
    """The outcome of ``ffbench tune``.

    Attributes:
        problems: what makes the experiment itself unfit (an unstable loop, an unreadable error);
            each method has its own in `Method.problems` too.
        chosen: the reliable method with the lower error (None: no reliable gains).
    """

    scenario: Scenario
    experiment: Scenario
    truth: dict[str, float]
    least_squares: Method
    phase: Method
    error_before: float
    error_after: dict[str, float | None]
    overcompensated_before: bool
    overcompensated_after: dict[str, bool]
    timing: LoopTiming | None = None
    shortest_stretch: float = 0.0
    own_move: bool = False
    problems: list[str] = field(default_factory=list)
    advice: list[str] = field(default_factory=list)

    @property
    def methods(self) -> tuple[Method, Method]:
        return (self.least_squares, self.phase)

    @property
    def chosen(self) -> Method | None:
        ok = [m for m in self.methods if m.reliable]
        return min(ok, key=lambda m: m.error_after) if ok else None

    @property
    def reliable(self) -> bool:
        return self.chosen is not None


def _fmt_limits(move: Trajectory, lam: float) -> str:
    m = _slowed(move, lam)
    keys = ["max_velocity", "max_acceleration"] + (["max_jerk"] if move.order >= 3 else []) + (["max_snap"] if move.order >= 4 else [])
    return " ".join(f"--set trajectory.{k}={getattr(m, k):.4g}" for k in keys) + (f" --set trajectory.pause={m.pause:.3g}" if lam > 1 else "")


def _physical(name: str, value: float, share: float, two: bool, measure: str) -> str | None:
    """Why a gain is not physical (None: it is)."""
    if name == "kfa":
        return None if value > 0 else f"kfa = {value:.4g}: a mass must be positive"
    if share < NEGLIGIBLE_SHARE:
        return None
    if name in ("kfv", "kfc", "kfj") and value < 0:
        what = {"kfv": "viscous friction", "kfc": "Coulomb friction", "kfj": "the jerk term b mB / k"}[name]
        return f"{name} = {value:.4g} ({share:.1%} of the force): {what} cannot be negative"
    if name == "kfs" and two:
        want = 1 if measure == "b" else -1
        if np.sign(value) != want:
            return f"kfs = {value:.4g} ({share:.1%} of the force): the spring makes it {'positive (mA mB / k)' if want > 0 else 'negative (-mB^2 / k)'}"
    return None


def _judge(m: Method, exp: Scenario, tuning_problems: list[str], before: float, two: bool, trace_of, max_runs: int,
           settle_advice: list[str]) -> None:
    """Fill in a method's shares, condition, error after and problems."""
    m.problems += tuning_problems
    if m.gains is None:
        return
    tr = trace_of(m.gains)
    used = tuple(m.gains)
    A, moving = _basis(exp, tr, used)
    force = tr["force"][moving]
    rms_f = float(np.sqrt(np.mean(force**2))) if len(force) else 0.0
    theta = np.array([m.gains[n] for n in used])
    if rms_f > 0:
        m.shares = {n: float(np.sqrt(np.mean((A[:, i] * theta[i]) ** 2)) / rms_f) for i, n in enumerate(used)}
    m.error_after = float(np.max(np.abs(measured_error(tr)))) if len(tr) == exp.n_ticks else math.inf
    m.overcompensated_after = overcompensated(tr, exp)
    for n in used:
        why = _physical(n, m.gains[n], m.shares.get(n, 0.0), two, exp.controller.measure)
        if why:
            m.problems.append(f"non-physical gain: {why}")
    if m.shares and m.shares.get("kfa", 0.0) < MIN_MASS_SHARE:
        m.problems.append(f"the move hardly accelerates the mass: the kfa term is {m.shares.get('kfa', 0.0):.2%} of the force "
                          f"(under {MIN_MASS_SHARE:.0%}), so the mass is not determined")
        m.advice.append("use a move with more acceleration (raise trajectory.max_acceleration), or one the loop settles in faster (raise controller.kv)")
    if m.name == "least squares":
        m.condition, pair = condition(exp, tr, used)
        if m.condition > MAX_CONDITION:
            m.problems.append(f"poorly conditioned regression (condition number {m.condition:.3g} > {MAX_CONDITION:g}): the move hardly separates {pair[0]} from {pair[1]}")
            m.advice.append("use a move with distinct phases (about a third each accelerating, at constant velocity, decelerating)")
    best = next(r for r in m.history if r.gains == m.gains)
    if best.update is not None and rms_f > 0:
        delta = np.array([best.update.get(n, 0.0) - m.gains[n] for n in used])
        change = float(np.sqrt(np.mean((A @ delta) ** 2))) / rms_f
        if change > CONVERGED_SHARE:
            if m.runs >= max_runs and m.history[-1] is best:
                m.problems.append(f"not converged in {m.runs} runs (still improving): one more update would change the feedforward by {change:.1%} of the force")
                m.advice.append("allow more runs (--runs)")
            else:
                m.problems.append(f"did not converge: the error stopped improving after {m.runs} runs while one more update would still change the feedforward by {change:.1%} of the force")
    if m.error_after and before / m.error_after < MIN_IMPROVEMENT:
        m.problems.append(f"too little improvement: the max error fell only {before / m.error_after:.3g}x (under {MIN_IMPROVEMENT:g}x)")
        if exp.delay_ticks and exp.feedforward.lookahead < exp.controller.delay:
            m.advice.append(f"the loop has an input delay of {exp.controller.delay:g} s that gains alone cannot make up: set feedforward.lookahead = {exp.controller.delay:g} (and hold_compensation = true)")
        elif two:
            m.advice.append("the load rings (flexible plant): slow the move down, or design with feedforward.mode = \"model\"")
    if m.problems and settle_advice:
        m.advice += [a for a in settle_advice if a not in m.advice]


def _settling_problems(s: Scenario, exp: Scenario, two: bool, timing: LoopTiming | None, shortest: float,
                       truth: dict[str, float]) -> tuple[list[str], list[str]]:
    """The phase procedure's problem when the loop does not settle within the move's constant-acceleration stretches, and what to change.

    The numbers of the advice come from the scenario's plant (the user's model of it).
    """
    if timing is None:
        return [], []
    tau = timing.time_constant
    if shortest >= SETTLED_TIME_CONSTANTS * tau:
        return [], []
    if shortest == 0:
        return ["the move has no stretch of constant acceleration in each phase and direction to read the error in"], \
               ["use an order 2, 3 or 4 point-to-point move, back and forth"]
    if not math.isfinite(tau):
        return ["the loop does not settle (a closed-loop pole on the unit circle): the error never reaches a level to read"], \
               ["damp the loop: raise controller.kv (see ffbench modes)"]
    why = (f"loop too slow for the move's phases: the shortest stretch of constant acceleration lasts {shortest:.3g} s, "
           f"under {SETTLED_TIME_CONSTANTS:g} closed-loop time constants ({SETTLED_TIME_CONSTANTS:g} x {tau:.3g} s): its error never settles to a level to read")
    advice = []
    if own_move(s, two):
        lam = SETTLED_TIME_CONSTANTS * tau / shortest * 1.02
        advice.append(f"slow the tuning move down {lam:.2g}x: {_fmt_limits(s.trajectory, lam)}")
    else:
        advice.append(f"a tuning run of at most {MAX_STEPS_PER_RUN} physics steps cannot outlast the loop's settling")
    c, m, b = s.controller, truth["kfa"], truth.get("kfv", 0.0)
    if two or exp.delay_ticks or c.kp <= 0:  # no closed form for the loop's settling: its slowest pole
        advice.append(f"or damp the loop faster: its slowest pole decays in {tau:.3g} s (see ffbench modes)")
    elif SETTLED_TIME_CONSTANTS * math.sqrt(m / c.kp) > shortest:  # even critically damped, tau = sqrt(m / kp), too slow
        kp = m * (SETTLED_TIME_CONSTANTS * 1.1 / shortest) ** 2
        advice.append(f"or make the loop faster: at best (critically damped) tau = sqrt(m / kp) = {math.sqrt(m / c.kp):.3g} s; "
                      f"with this move it needs controller.kp >= {kp:.3g} N/m and controller.kv = 2 sqrt(kp m) - b = {2 * math.sqrt(kp * m) - b:.3g} N s/m")
    elif c.kv + b < 2 * math.sqrt(c.kp * m):
        advice.append(f"or damp the loop faster: tau = 2 m / (kv + b) = {2 * m / (c.kv + b):.3g} s while underdamped: "
                      f"raise controller.kv (towards critical damping, 2 sqrt(kp m) - b = {2 * math.sqrt(c.kp * m) - b:.3g} N s/m)")
    else:
        advice.append(f"or speed the overdamped loop up: its slow pole is about kp / (kv + b): raise controller.kp (towards (kv + b)^2 / (4 m) = {(c.kv + b) ** 2 / (4 * m):.3g} N/m)")
    return [why], advice


def _cross_check(ls: Method, ph: Method, exp: Scenario, trace_of) -> None:
    """Two otherwise reliable methods must agree on the rigid gains: else something they do not model biases one of them."""
    if not (ls.reliable and ph.reliable):
        return
    tr = trace_of(ls.gains)
    A, moving = _basis(exp, tr, GAINS)
    rms_f = float(np.sqrt(np.mean(tr["force"][moving] ** 2)))
    for i, n in enumerate(GAINS):
        share = abs(ls.gains[n] - ph.gains[n]) * float(np.sqrt(np.mean(A[:, i] ** 2))) / rms_f
        if share > CONVERGED_SHARE:
            why = (f"the two methods disagree on {n} ({ls.gains[n]:.4g} and {ph.gains[n]:.4g}, {share:.1%} of the force): "
                   "something the gains do not model biases at least one of them")
            for m in (ls, ph):
                m.problems.append(why)
            return


def tune(s: Scenario, max_runs: int = 10, progress: Callable[[str], None] | None = None) -> "Tuning | ChannelsTuning":
    """Identify the feedforward gains of a scenario's plant by both methods, judge and score them.

    `progress` is called with a line after each run (the CLI prints them on stderr as they come). A plant
    without a lumped model (no true gains) is tuned joint by joint (`ffbench.analysis.tuning_channels`).
    """
    from .. import plant as plant_mod

    if max_runs < 1:
        raise InputError("tune", "max_runs", f"must be at least 1 (got {max_runs})")
    plant = plant_mod.build(s)
    if not plant.lumped:  # no true gains to score against: each joint's fit is judged by what its gains do
        from .tuning_channels import tune_channels

        return tune_channels(s, plant, max_runs, progress)
    two = plant.two_mass
    exp = experiment(s, two)
    names = GAINS + (FLEX_GAINS if two else ())
    truth = true_gains(s.replace(plant=plant.params), two)
    timing = loop_timing(exp)
    stretches = _setpoint_stretches(exp)
    shortest = min(stretches.values(), default=0.0) if len(stretches) == 4 else 0.0
    problems: list[str] = []
    advice: list[str] = []
    if timing is not None and not timing.stable:
        problems.append(f"the PD loop (friction removed) is unstable: its largest discrete pole has |z| = {timing.max_abs_z:.9g} > 1, so no run settles")
        advice.append("stabilise the loop first: lower controller.kp or raise controller.kv (see ffbench modes)")
        empty = lambda n: Method(n, None, [], failed="not run: the loop is unstable", problems=list(problems), advice=list(advice))  # noqa: E731
        return Tuning(s, exp, truth, empty("least squares"), empty("phase procedure"), math.inf, {"least squares": None, "phase procedure": None},
                      False, {"least squares": False, "phase procedure": False}, timing, shortest, own_move(s, two), problems, advice)
    ph_problems, ph_advice = _settling_problems(s, exp, two, timing, shortest, truth)
    base = runner.whole(runner.run(exp))
    before = float(np.max(np.abs(measured_error(base.trace))))
    if progress is not None:
        progress(f"PD alone: max error {before:.3g}")
    sensor = max(s.sensor.noise, s.sensor.resolution)
    if sensor and before < MIN_ERROR_OVER_SENSOR * sensor:
        problems.append(f"the error PD alone ({before:.3g} m) is under {MIN_ERROR_OVER_SENSOR:g}x the sensor's noise or resolution ({sensor:.3g} m): too small to read")
        advice.append("lower controller.kp (the error is m a / kp) or move faster")
    travel = base.metrics.get("travel") or 0.0
    ls = _iterate("least squares", exp, {n: 0.0 for n in names}, lambda tr, g: _least_squares_step(exp, tr, names), max_runs, progress)

    def phase_update(tr, g):
        d = _phase_step(exp, tr, g)
        return {n: g[n] + d[n] for n in GAINS}

    # The notes' procedure tunes the rigid-body gains only.
    ph = _iterate("phase procedure", exp, {n: 0.0 for n in GAINS}, phase_update, max_runs, progress)
    ph.problems += ph_problems
    cache: dict[tuple, Trace] = {}

    def trace_of(g: dict[str, float]) -> Trace:
        key = tuple(sorted(g.items()))
        if key not in cache:
            cache[key] = runner.whole(runner.run(with_gains(exp, g))).trace
        return cache[key]

    for m in (ls, ph):
        _judge(m, exp, problems, before, two, trace_of, max_runs, ph_advice)
        if m.failed and travel < 0.5 * abs(exp.trajectory.distance):
            m.advice.append(f"under PD alone the mass moved only {travel:.3g} m of the {abs(exp.trajectory.distance):g} m move (friction holds it): raise controller.kp")
    _cross_check(ls, ph, exp, trace_of)
    for m in (ls, ph):
        m.advice = [a for a in advice if a not in m.advice] + m.advice
    return Tuning(
        scenario=s,
        experiment=exp,
        truth=truth,
        least_squares=ls,
        phase=ph,
        error_before=before,
        error_after={m.name: m.error_after for m in (ls, ph)},
        overcompensated_before=overcompensated(base.trace, exp),
        overcompensated_after={m.name: m.overcompensated_after for m in (ls, ph)},
        timing=timing,
        shortest_stretch=shortest,
        own_move=own_move(s, two),
        problems=problems,
        advice=advice,
    )
