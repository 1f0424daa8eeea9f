"""``ffbench tune`` on a plant without a lumped model (a robot, a user's MJCF): each joint's gains on its own basis.

No true gains exist to score against, so each joint's least-squares fit is judged as one joint's is
(excitation, conditioning, physical signs, convergence) and by what its gains do on the scenario's own
move, beside the inverse-dynamics feedforward. The one-joint procedure's pieces (`ffbench.analysis.tuning`:
the experiment, the basis, the regression, the iteration) are used as they are, on each joint's columns
of the run (`channel_trace`).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..errors import InputError
from ..plan import setpoint as setpoint_mod
from ..results.trace import Trace
from ..scenario import Feedforward, Scenario
from ..sim import runner
from .tuning import _physical
from .tuning_experiment import (CONVERGED_SHARE, GAINS, MAX_CONDITION, MIN_IMPROVEMENT, MIN_MASS_SHARE, LoopTiming, Method, _basis,
                                _iterate, _least_squares_step, condition, experiment, loop_timing, measured_error, with_gains)

def channel_trace(tr: Trace, j: int) -> Trace:
    """Channel j of a run as a one-joint trace: its columns under their base names, its phases from its own setpoint.

    A run of one joint is itself.
    """
    if not tr.joints:
        return tr
    from ..results.trace import CHANNEL_COLUMNS

    suffix = f"_{tr.joints[j]}"
    cols = {base: tr[base + suffix] for base in CHANNEL_COLUMNS if base + suffix in tr}
    x = setpoint_mod.Samples(tr.t, *(cols[f"setpoint_{d}" if d != "position" else "setpoint"] for d in setpoint_mod.DERIVATIVES))
    return Trace({"t": tr.t, "phase": setpoint_mod.phases(x).astype(float), **cols}, tr.rate, tr.diverged_at, tr.divergence, tr.interrupted_at)


@dataclass
class ChannelTuning:
    """One joint's outcome of ``ffbench tune`` on a plant without a lumped model.

    Attributes:
        joint, unit: the joint and its position unit ("m" or "rad"; forces in N or N m).
        least_squares: the fit of the joint's force on its own setpoint's derivatives (`Method`).
        error_before: its max error on the tuning move under PD alone [m or rad].
        residual: rms of the force the fit does not explain / rms of the force, on the best run's moving ticks:
            what the joint's own acceleration, velocity and direction cannot express (on an arm, the coupling).
        scenario_before, scenario_after: its max |error| while moving on the scenario's own move, PD alone and with the tuned gains.
        inverse_dynamics: the same with the inverse-dynamics feedforward (feedforward.mode = "model"; None: not available).
    """

    joint: str
    unit: str
    least_squares: Method
    error_before: float
    residual: float | None = None
    scenario_before: float | None = None
    scenario_after: float | None = None
    inverse_dynamics: float | None = None

    @property
    def reliable(self) -> bool:
        return self.least_squares.reliable


@dataclass
class ChannelsTuning:
    """The outcome of ``ffbench tune`` on a plant without a lumped model (a robot, a user's MJCF).

    No true gains exist to score against: each joint's least-squares fit (its force on its own setpoint's
    derivatives) is judged as one joint's is (excitation, conditioning, physical signs, convergence) and by
    what its gains do: the scenario run again with them, per joint, beside the inverse-dynamics feedforward.

    Attributes:
        channels: one `ChannelTuning` per joint, in actuator order.
        notes: what the per-joint basis misses, measured (its residual, the inverse dynamics' error).
        tip: the tool point's metrics (`TIP_METRICS`) on the scenario's run: [PD alone, tuned, inverse dynamics].
    """

    scenario: Scenario
    experiment: Scenario
    channels: list[ChannelTuning]
    timing: LoopTiming | None = None
    problems: list[str] = field(default_factory=list)
    advice: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    tip: dict[str, list[float]] = field(default_factory=dict)

    @property
    def joints(self) -> tuple[str, ...]:
        return tuple(c.joint for c in self.channels)

    @property
    def reliable(self) -> bool:
        return not self.problems and all(c.reliable for c in self.channels)

    @property
    def gains(self) -> dict[str, list[float]]:
        """The gains to use, per joint in actuator order (0 where a joint's move does not determine a gain)."""
        each = [c.least_squares.result or {n: 0.0 for n in GAINS} for c in self.channels]
        return {n: [g[n] for g in each] for n in GAINS}


def _combined(gains: list[dict[str, float]]) -> dict:
    """Channels' gains as the scenario's feedforward keys: one value for one channel, a list (actuator order) for several."""
    return dict(gains[0]) if len(gains) == 1 else {k: [g[k] for g in gains] for k in gains[0]}


#: A plant of several joints rests this many closed-loop time constants (its slowest pole, integral action on) before each tuning move.
REST_TIME_CONSTANTS = 5.0


def _hold(exp: Scenario, tr: Trace) -> float:
    """The force holding a joint at rest just before the move (gravity on a vertical axis; 0 on a free one) [N or N m].

    The feedback's: the feedforward may already act at that tick (it looks ahead by the delay and half a period).
    """
    rest = tr["force_feedback"][tr.t < exp.trajectory.start]
    return float(rest[-1]) if len(rest) else 0.0


def _moving_error(exp: Scenario, tr: Trace) -> float:
    """The max |error| from the move's start on: what feedforward acts on (not the settling under gravity before it)."""
    e = measured_error(tr)[tr.t >= exp.trajectory.start]
    return float(np.max(np.abs(e))) if len(e) else 0.0


def _judge_channel(c: ChannelTuning, exp: Scenario, tr: Trace, x: setpoint_mod.Samples, max_runs: int) -> None:
    """Fill in a joint's shares, residual, condition, error after and problems, as `_judge` does for one joint."""
    m = c.least_squares
    if m.gains is None:
        return
    A, moving = _basis(exp, tr, GAINS, x)
    force = tr["force"][moving] - _hold(exp, tr)
    rms_f = float(np.sqrt(np.mean(force**2))) if len(force) else 0.0
    theta = np.array([m.gains[n] for n in GAINS])
    if rms_f > 0:
        m.shares = {n: float(np.sqrt(np.mean((A[:, i] * theta[i]) ** 2))) / rms_f for i, n in enumerate(GAINS)}
        c.residual = float(np.sqrt(np.mean((force - A @ theta) ** 2))) / rms_f
    m.error_after = _moving_error(exp, tr) if len(tr) == exp.n_ticks else math.inf
    for n in GAINS:
        why = _physical(n, m.gains[n], m.shares.get(n, 0.0), False, "a")
        if why:
            m.problems.append(f"non-physical gain: {why}")
    if m.shares and m.shares.get("kfa", 0.0) < MIN_MASS_SHARE:
        m.problems.append(f"too little excitation: the kfa term is {m.shares.get('kfa', 0.0):.2%} of the force "
                          f"(under {MIN_MASS_SHARE:.0%}), so the joint's inertia is not determined")
        m.advice.append(f"move {c.joint} further or faster (its trajectory.target, max_acceleration)")
    m.condition, pair = condition(exp, tr, GAINS, x)
    if m.condition > MAX_CONDITION:
        m.problems.append(f"too little excitation: poorly conditioned regression (condition number {m.condition:.3g} > {MAX_CONDITION:g}): "
                          f"the move hardly separates {pair[0]} from {pair[1]}")
        m.advice.append("use a move with distinct phases (about a third each accelerating, at constant velocity, decelerating)")
    best = next(r for r in m.history if r.gains == m.gains)
    if best.update is not None and rms_f > 0:
        change = float(np.sqrt(np.mean((A @ np.array([best.update[n] - m.gains[n] for n in GAINS])) ** 2))) / rms_f
        if change > CONVERGED_SHARE:
            m.problems.append(f"not converged in {m.runs} runs: one more update would change the feedforward by {change:.1%} of the force")
            m.advice.append("allow more runs (--runs)")
    if not m.error_after < c.error_before:
        m.problems.append(f"the gains do not lower {c.joint}'s error on its tuning move ({c.error_before:.3g} -> {m.error_after:.3g} {c.unit})")


def tune_channels(s: Scenario, plant, max_runs: int = 10, progress: Callable[[str], None] | None = None) -> ChannelsTuning:
    """``ffbench tune`` on a plant without a lumped model: each joint's least-squares fit, judged by what its gains do.

    The experiment moves one joint at a time, as a drive is commissioned: joint j goes to its
    trajectory.target and back (`experiment`) while the others hold their home positions under PD. Its
    force, less the force that held it at rest (gravity), is regressed on its own setpoint's
    acceleration, velocity and direction, run by run with the estimate fed forward (`_iterate`, as for
    one joint). Moving the joints together would let each joint's fit absorb the others' coupling torques
    (they accelerate in step), gains right for that move only and of any sign. The notes' phase procedure
    is not run: it reads the error through one mass's error dynamics, which joints of an arm do not have.
    """
    from ..plan import _setpoint
    from ..plant.robot import per_joint

    tr_ = s.trajectory
    if tr_.kind != "point_to_point" or tr_.target is None:
        raise InputError(s.source, "trajectory.kind" if tr_.kind != "point_to_point" else "trajectory.target", f"ffbench tune on a plant of several joints ({', '.join(plant.joints)}) moves each joint "
                         "to its target and back: give a point-to-point move with trajectory.target, one position per joint")
    home = plant.home[list(plant.qpos)]
    target = per_joint(s, plant, "trajectory.target")
    problems: list[str] = []
    advice: list[str] = []
    timing = loop_timing(s)
    if timing is not None and not timing.stable:
        problems.append(f"the loop is unstable: its largest discrete pole has |z| = {timing.max_abs_z:.9g} > 1, so no run settles")
        advice.append("stabilise the loop first: lower controller.kp or raise controller.kv (see ffbench modes)")
        empty = [ChannelTuning(c.name, c.unit, Method("least squares", None, [], failed="not run: the loop is unstable"), math.inf) for c in plant.channels]
        return ChannelsTuning(s, s, empty, timing, problems, advice)
    # At rest long enough for the integral action (kept: least squares reads the force, not the error profile) to hold gravity.
    rest = max(tr_.start, REST_TIME_CONSTANTS * timing.time_constant) if timing is not None and math.isfinite(timing.time_constant) else tr_.start
    channels: list[ChannelTuning] = []
    exps: list[Scenario] = []
    for j, ch in enumerate(plant.channels):
        alone = tuple(float(target[i] if i == j else home[i]) for i in range(plant.n))
        one = s.replace(trajectory=dataclasses.replace(tr_, target=alone, start=rest), controller=dataclasses.replace(s.controller, ki=0.0))
        exp = experiment(one)
        exp = exp.replace(controller=dataclasses.replace(exp.controller, ki=s.controller.ki))
        exps.append(exp)
        if alone[j] == home[j]:
            channels.append(ChannelTuning(ch.name, ch.unit, Method("least squares", None, [], failed="its target is its home position: it does not move"), 0.0))
            continue
        x = _setpoint(exp, plant, None)[0].sample(np.arange(exp.n_ticks) / exp.controller.rate + 0.5 / exp.controller.rate).joint(j)

        def play(g, exp=exp, j=j):
            return channel_trace(runner.whole(runner.run(with_gains(exp, _combined([g if i == j else dict.fromkeys(GAINS, 0.0) for i in range(plant.n)])))).trace, j)

        before = _moving_error(exp, play(dict.fromkeys(GAINS, 0.0)))
        if progress is not None:
            progress(f"{ch.name} alone, PD: max error {before:.3g} {ch.unit}")
        m = _iterate("least squares", exp, dict.fromkeys(GAINS, 0.0), lambda tr, g, exp=exp, x=x: _least_squares_step(exp, tr, GAINS, x, _hold(exp, tr)),
                     max_runs, None if progress is None else (lambda line, u=ch.unit: progress(f"{line} {u}")), play=play, shown=f"{ch.name} least squares",
                     error=lambda tr, exp=exp: _moving_error(exp, tr))
        c = ChannelTuning(ch.name, ch.unit, m, before)
        if m.gains is not None:
            _judge_channel(c, exp, play(m.gains), x, max_runs)
        channels.append(c)
    out = ChannelsTuning(s, exps[0], channels, timing, problems, advice)
    if any(c.least_squares.gains is not None for c in channels):
        _verdict_runs(out)
    return out


MOVING = ("accelerating", "constant_velocity", "decelerating")


#: The tool point's metrics the verdict reports, where the plant has a tool point.
TIP_METRICS = ("max_tip_error", "rms_tip_error")


def _max_errors(s: Scenario, joints: tuple[str, ...], tip: dict[str, list], rms: list) -> list[float]:
    """Each joint's max |error| while the setpoint moves (what feedforward acts on) on a run of the scenario.

    Its tool point's metrics are appended to `tip`, each joint's rms error to `rms` (one list per run).
    """
    metrics = runner.run(s).metrics
    for k in TIP_METRICS:
        if metrics.get(k) is not None:
            tip.setdefault(k, []).append(float(metrics[k]))
    rms.append([float(metrics.get(f"rms_error_{j}") or 0.0) for j in joints])
    return [max(float(metrics.get(f"max_abs_error_{p}_{j}") or 0.0) for p in MOVING) for j in joints]


def _verdict_runs(t: ChannelsTuning) -> None:
    """Judge the gains by what they do: the scenario run as given, with the tuned gains, and with the inverse dynamics."""
    s, exp, joints = t.scenario, t.experiment, t.joints
    ff = exp.feedforward
    tuned = s.replace(feedforward=Feedforward(lookahead=ff.lookahead, hold_compensation=True, **{k: tuple(v) for k, v in t.gains.items()}))
    tip, rms = t.tip, []
    # Before: PD alone (the scenario's own feedforward, which the tuned gains replace, is what the inverse dynamics run shows for a model).
    before, after = _max_errors(s.replace(feedforward=Feedforward()), joints, tip, rms), _max_errors(tuned, joints, tip, rms)
    try:
        inverse = _max_errors(s.replace(feedforward=Feedforward(mode="model", lookahead=ff.lookahead, hold_compensation=True)), joints, tip, rms)
    except InputError:
        inverse = [None] * len(joints)
    worse = [(c, b, a) for c, b, a in zip(t.channels, rms[0], rms[1]) if a > b]
    if worse:
        t.notes.append("coupling: on the scenario's move the rms error rises for " + ", ".join(f"{c.joint} ({b:.3g} -> {a:.3g} {c.unit})" for c, b, a in worse)
                       + ": what the joints do to each other is not in a per-joint basis")
    for c, b, a, i in zip(t.channels, before, after, inverse):
        c.scenario_before, c.scenario_after, c.inverse_dynamics = b, a, i
        if c.least_squares.gains is not None and not a < b:
            c.least_squares.problems.append(f"the tuned gains do not lower {c.joint}'s error on the scenario's own move ({b:.3g} -> {a:.3g} {c.unit})")
    for c in t.channels:
        m = c.least_squares
        if m.gains is None or not m.error_after:
            continue
        alone = c.error_before / m.error_after
        if alone < MIN_IMPROVEMENT or (c.residual or 0.0) > CONVERGED_SHARE:
            bar = f" (under one joint's bar of {MIN_IMPROVEMENT:g}x)" if alone < MIN_IMPROVEMENT else ""
            t.notes.append(f"{c.joint}: moving alone its max error fell {alone:.3g}x{bar}; the fit leaves "
                           f"{c.residual:.1%} of its force unexplained: what its own acceleration, velocity and direction cannot express "
                           "(friction that is not Fc sign(v) about a reversal or at rest, the other joints' reaction)")
    coupled = [c for c in t.channels if c.least_squares.error_after and c.scenario_after and c.scenario_before
               and c.scenario_before / c.scenario_after < 0.5 * c.error_before / c.least_squares.error_after]
    if coupled:
        each = ", ".join(f"{c.joint} {c.error_before / c.least_squares.error_after:.3g}x alone but {c.scenario_before / c.scenario_after:.3g}x "
                         "on the scenario's move" for c in coupled)
        t.notes.append(f"coupling: with the joints moving together the tuned gains do much less ({each}): a per-joint basis cannot express "
                       "what couples the joints (the arm's pose-dependent inertia, the other joints' accelerations, Coriolis and centrifugal forces)")
    better = [c for c in t.channels if c.inverse_dynamics is not None and c.scenario_after and c.inverse_dynamics < c.scenario_after]
    if better:
        ratio = max(c.scenario_after / c.inverse_dynamics for c in better if c.inverse_dynamics)
        t.notes.append(f"the inverse-dynamics feedforward (feedforward.mode = \"model\"), which has the coupling, leaves up to {ratio:.3g}x less error "
                       "than the tuned gains on the scenario's move: use it where the model is known")
