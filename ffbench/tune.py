"""Feedforward tuning (``ffbench tune``): the course notes' procedure, done automatically and scored.

The experiment is the notes' tuning move: forward and back with a pause, each
move about a third accelerating, a third at constant velocity and a third
decelerating, on the scenario's PD loop (integral action off). Two
identifications of the feedforward gains, each iterated run by run with the
previous estimate fed forward:

- least squares: the applied force regressed on the setpoint's derivatives
  (acceleration, velocity, sign of velocity; jerk and snap for two_mass),
  evaluated at the middle of each hold period, samples at rest left out
  (friction at rest is not Fc sign(v)). As the estimate improves the motion
  follows the setpoint, so the regression's bias (it uses the setpoint, not
  the motion) vanishes.
- the phase procedure of the notes, from the error the sensor reports: in
  each phase's second half, kp e ~ dm a + db v + dFc sign(v) (the error
  dynamics at quasi-steady state). Kfc from the error decelerating forward
  against accelerating backward, Kfv from the error's slope while the
  velocity ramps (db a / kp), Kfa from the error while accelerating.

Both stop when the maximum error stops improving. The scorecard compares the
gains with the true plant values, which only a simulator knows.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from dataclasses import dataclass

import numpy as np

from . import runner, setpoint as setpoint_mod
from .scenario import Feedforward, Scenario, Shaper, Trajectory
from .trace import Trace

GAINS = ("kfa", "kfv", "kfc")
FLEX_GAINS = ("kfj", "kfs")


def experiment(s: Scenario, two_mass: bool = False, warn=lambda msg: print(f"ffbench: warning: {msg}", file=sys.stderr)) -> Scenario:
    """The tuning experiment for a scenario: its own back-and-forth move, or one built from its limits.

    A two-mass plant gets a snap-limited (order 4) move: the spring's terms (jerk, snap) can only be
    identified from a move that has them.
    """
    tr = s.trajectory
    if s.controller.ki:
        warn(f"{s.source}: controller.ki = {s.controller.ki:g} is switched off for tuning: integral action hides the error profile")
    if tr.kind == "point_to_point" and tr.back_and_forth and tr.order >= (4 if two_mass else 2):
        move = tr
        one = setpoint_mod.point_to_point(dataclasses.replace(tr, back_and_forth=False)).end - tr.start
    else:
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
        one = setpoint_mod.point_to_point(dataclasses.replace(move, back_and_forth=False)).end - move.start
    duration = move.start + 2 * one + move.pause + max(1.0, one / 2)
    return s.replace(
        name=f"{s.name}-tuning",
        trajectory=move,
        duration=float(round(duration * s.controller.rate) / s.controller.rate),
        controller=dataclasses.replace(s.controller, ki=0.0),
        feedforward=Feedforward(),
        shaper=Shaper(),
        expect={},
    )


def true_gains(s: Scenario, two_mass: bool) -> dict[str, float]:
    """The ideal gains for the fed-back mass to follow the setpoint: plant parameters.

    Two-mass, to fourth order in s: feedback on A (A follows, B through
    (c s + k) / (mB s^2 + c s + k) = 1 - (mB / k) s^2 + ...) needs
    F = (mA + mB) a + b v + Fc sign(v) - (mB^2 / k) snap; feedback on B (the load
    follows) needs (mA + mB) a + b (v + mB jerk / k) + Fc sign(v) + (mA mB / k) snap.
    """
    p = s.plant
    if not two_mass:
        return {"kfa": p.mass, "kfv": p.viscous, "kfc": p.coulomb}
    rigid = {"kfa": p.mass_a + p.mass_b, "kfv": p.viscous, "kfc": p.coulomb}
    if s.controller.measure == "b":
        return rigid | {"kfj": p.viscous * p.mass_b / p.stiffness, "kfs": p.mass_a * p.mass_b / p.stiffness}
    return rigid | {"kfj": 0.0, "kfs": -p.mass_b**2 / p.stiffness}


def with_gains(s: Scenario, gains: dict[str, float]) -> Scenario:
    return s.replace(feedforward=Feedforward(**{k: float(v) for k, v in gains.items()}))


def measured_error(tr: Trace) -> np.ndarray:
    """The error a user sees: setpoint minus the sensor's reading."""
    return tr["setpoint"] - tr["sensor_position"]


def _least_squares_step(s: Scenario, tr: Trace, names: tuple[str, ...]) -> dict[str, float]:
    sp = setpoint_mod.build(s)
    mid = tr.t + 0.5 / s.controller.rate - s.delay_ticks / s.controller.rate  # when the force applied at k acts
    x = sp.sample(mid)
    columns = {"kfa": x.acceleration, "kfv": x.velocity, "kfc": np.sign(x.velocity), "kfj": x.jerk, "kfs": np.broadcast_to(x.snap, mid.shape)}
    moving = (tr["phase"] != 0) & (np.abs(x.velocity) > 1e-9)
    A = np.column_stack([columns[n][moving] for n in names])
    theta, *_ = np.linalg.lstsq(A, tr["force"][moving], rcond=None)
    return dict(zip(names, map(float, theta)))


def _windows(tr: Trace) -> list[dict]:
    """The second half of each motion phase of each direction: mean error, a, v and the error's slope."""
    out = []
    phase, v = tr["phase"], tr["setpoint_velocity"]
    e = measured_error(tr)
    for code in (1, 2, 3):
        for direction in (1, -1):
            mask = (phase == code) & (np.sign(v) == direction)
            idx = np.flatnonzero(mask)
            if len(idx) < 8:
                continue
            # Contiguous runs; the longest is the phase of this direction.
            runs = np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1)
            run = max(runs, key=len)
            half = run[len(run) // 2 :]
            t = tr.t[half]
            slope = np.polyfit(t, e[half], 1)[0] if len(half) > 2 else 0.0
            out.append({"phase": code, "dir": direction, "e": float(np.mean(e[half])), "a": float(np.mean(tr["setpoint_acceleration"][half])),
                        "v": float(np.mean(v[half])), "slope": float(slope)})
    return out


def _phase_step(s: Scenario, tr: Trace) -> dict[str, float]:
    """One run's corrections (dkfa, dkfv, dkfc) by the notes' phase procedure."""
    kp = s.controller.kp
    w = {(x["phase"], x["dir"]): x for x in _windows(tr)}
    ramps = [x for x in w.values() if x["phase"] in (1, 3) and abs(x["a"]) > 0]
    # Kfv: while the velocity ramps, the viscous mismatch makes the error slope by db a / kp.
    db = float(np.mean([kp * x["slope"] / x["a"] for x in ramps])) if ramps else 0.0
    # Kfc: decelerating forward vs accelerating backward (both a < 0): their difference is 2 (dFc + db v).
    dfc = 0.0
    if (3, 1) in w and (1, -1) in w:
        df, ab = w[(3, 1)], w[(1, -1)]
        dfc = kp * (df["e"] - ab["e"]) / 2 - db * (df["v"] - ab["v"]) / 2
    # Kfa: what is left of the error while accelerating and decelerating.
    dm = float(np.mean([(kp * x["e"] - db * x["v"] - dfc * x["dir"]) / x["a"] for x in ramps])) if ramps else 0.0
    return {"kfa": dm, "kfv": db, "kfc": dfc}


@dataclass
class Method:
    """One identification method's outcome."""

    name: str
    gains: dict[str, float]
    history: list[tuple[dict[str, float], float]]  # (gains, max error of the run with them)

    @property
    def runs(self) -> int:
        return len(self.history)


def _iterate(name: str, exp: Scenario, start: dict[str, float], update, max_runs: int) -> Method:
    gains = dict(start)
    history: list[tuple[dict[str, float], float]] = []
    best = (math.inf, gains)
    for _ in range(max_runs):
        tr = runner.run(with_gains(exp, gains)).trace
        err = float(np.max(np.abs(measured_error(tr))))
        history.append((dict(gains), err))
        if err < best[0] * (1 - 1e-3):
            best = (err, dict(gains))
        elif len(history) > 2:
            break  # stopped improving
        gains = update(tr, gains)
    return Method(name, best[1], history)


@dataclass
class Tuning:
    """The outcome of ``ffbench tune``."""

    scenario: Scenario
    experiment: Scenario
    truth: dict[str, float]
    least_squares: Method
    phase: Method
    error_before: float
    error_after: dict[str, float]
    overcompensated_before: bool
    overcompensated_after: dict[str, bool]


def overcompensated(tr: Trace) -> bool:
    """Feedforward overdoes it: while accelerating, the error has the opposite sign to the acceleration."""
    acc = (tr["phase"] == 1) & (np.abs(tr["setpoint_acceleration"]) > 0)
    if not np.any(acc):
        return False
    return bool(np.mean(measured_error(tr)[acc] * np.sign(tr["setpoint_acceleration"][acc])) < 0)


def tune(s: Scenario, max_runs: int = 10) -> Tuning:
    """Identify the feedforward gains of a scenario's plant by both methods and score them."""
    from .plant import build

    two = build(s).two_mass
    exp = experiment(s, two)
    base = runner.run(exp)
    names = GAINS + (FLEX_GAINS if two else ())
    truth = true_gains(base.scenario, two)
    zero = {n: 0.0 for n in names}
    ls = _iterate("least squares", exp, zero, lambda tr, g: _least_squares_step(exp, tr, names), max_runs)

    def phase_update(tr, g):
        d = _phase_step(exp, tr)
        return {n: g[n] + d[n] for n in GAINS}

    # The notes' procedure tunes the rigid-body gains only.
    ph = _iterate("phase procedure", exp, {n: 0.0 for n in GAINS}, phase_update, max_runs)
    before = base.trace
    after = {m.name: runner.run(with_gains(exp, m.gains)).trace for m in (ls, ph)}
    return Tuning(
        scenario=s,
        experiment=exp,
        truth=truth,
        least_squares=ls,
        phase=ph,
        error_before=float(np.max(np.abs(measured_error(before)))),
        error_after={k: float(np.max(np.abs(measured_error(v)))) for k, v in after.items()},
        overcompensated_before=overcompensated(before),
        overcompensated_after={k: overcompensated(v) for k, v in after.items()},
    )
