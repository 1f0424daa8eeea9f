"""Run a scenario: scenario -> plant + setpoint + controller -> loop -> trace -> metrics."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from . import feedforward, inverse, linear, loop, metrics, plant as plant_mod, scenario as scenario_mod, setpoint as setpoint_mod, shaper as shaper_mod
from .errors import InputError
from .files import json_safe
from .scenario import Scenario
from .trace import Trace


@dataclass(frozen=True)
class Result:
    """The outcome of one run.

    Attributes:
        scenario: the resolved scenario (plant parameters as the model has them).
        trace: the time series.
        metrics: metric name -> value (None where it does not apply).
        shaper: the shaper's impulses and the mode they were designed for (None without a shaper).
    """

    scenario: Scenario
    trace: Trace
    metrics: Mapping[str, float | None]
    shaper: shaper_mod.Impulses | None = None

    @property
    def name(self) -> str:
        return self.scenario.name

    @property
    def diverged(self) -> bool:
        return self.trace.diverged

    @property
    def diverged_at(self) -> float | None:
        return self.trace.diverged_at

    def plot(self):
        """A matplotlib figure of the run: position, error with its bounds, forces (as ``ffbench run --plot``)."""
        from . import plots

        return plots.figure([self])

    def to_json(self) -> dict[str, Any]:
        """The JSON layout of ``ffbench run --json``: non-finite numbers as "inf"/"-inf"/null."""
        return json_safe(
            {
                "name": self.name,
                "scenario": self.scenario.to_dict(),
                "metrics": dict(self.metrics),
                "diverged": self.diverged,
                "diverged_at": self.diverged_at,
                "shaper": None if self.shaper is None else self.shaper.to_json(),
            }
        )



def _per_channel(s: Scenario, plant: plant_mod.Plant | None, key: str) -> tuple:
    """A per-joint key's values, one per channel (a scalar for a scenario without a plant: one channel)."""
    from .robot import per_joint
    from .scenario import joint_values

    if plant is None:
        return tuple(float(v) for v in joint_values(getattr(getattr(s, key.split(".")[0]), key.split(".")[1])))[:1]
    return tuple(float(v) for v in per_joint(s, plant, key))


def gains_of(s: Scenario, plant: plant_mod.Plant | None = None) -> loop.Gains:
    """The loop's gains of a scenario, one value per channel of `plant` (None: one channel)."""
    c = s.controller
    n = 1 if plant is None else plant.n
    return loop.Gains(
        kp=_per_channel(s, plant, "controller.kp"),
        kv=_per_channel(s, plant, "controller.kv"),
        ki=_per_channel(s, plant, "controller.ki"),
        rate=c.rate,
        delay_ticks=tuple(int(round(d * c.rate)) for d in _per_channel(s, plant, "controller.delay")),
        force_limit=_per_channel(s, plant, "controller.force_limit"),
        steps_per_tick=s.steps_per_tick,
        divergence_limit=s.physics.divergence_limit,
        measure_b=(c.measure == "b",) * n,
        resolution=_per_channel(s, plant, "sensor.resolution"),
        velocity_difference=(s.sensor.velocity == "difference",) * n,
    )


@dataclass(frozen=True)
class _Plan:
    """Everything open loop, computed for the whole run before it starts: (ticks, N) arrays, one column per channel."""

    t: np.ndarray
    ref: setpoint_mod.Samples  # the setpoint (after the shapers)
    reference: np.ndarray  # what the feedback compares the measured joint with
    reference_velocity: np.ndarray
    ff_parts: dict[str, np.ndarray]
    ff: np.ndarray
    phase: np.ndarray  # (ticks,)
    shapers: tuple  # each channel's Impulses (None: not shaped)
    disturbance: Any = None  # disturbance.Forces
    tip_setpoint: np.ndarray | None = None  # (ticks, 3)
    hold: np.ndarray | None = None  # each channel's command at rest before the run

    @property
    def shaper(self) -> shaper_mod.Impulses | None:
        """The shaper of a plant of one channel."""
        return self.shapers[0] if len(self.shapers) == 1 else None


def _mode_for_shaper(s: Scenario, plant: plant_mod.Plant, j: int):
    """The closed loop's least damped oscillatory mode, the shaper's default (a lumped plant's)."""
    if s.controller.law is not None:
        raise InputError(s.source, "shaper.frequency", "with your own controller.law the closed loop's modes are not known to ffbench: give frequency and damping")
    mode = linear.least_damped_of_channel(plant, s, j)
    if mode is None:
        joint = "" if plant.n == 1 else f" that moves joint {plant.joints[j]} most"
        raise InputError(s.source, "shaper.frequency", f"the closed loop has no oscillatory mode{joint} to shape for: give frequency and damping")
    return mode


def _impulses(s: Scenario, plant: plant_mod.Plant, j: int, frequency: float | None, damping: float | None) -> shaper_mod.Impulses:
    """Channel j's shaper impulses; frequency and damping default to the closed loop's least damped mode.

    Raises:
        InputError: no mode to shape for; a frequency above the Nyquist frequency of
            the control rate; a damping ratio beyond where the shaper's definition holds
            (`shaper.MAX_DAMPING`); a damped ei with a tolerance beyond its curve fits.
    """
    sh = s.shaper
    given_f, given_d = frequency, damping
    if frequency is None or damping is None:
        mode = _mode_for_shaper(s, plant, j)
        frequency = mode.frequency if frequency is None else frequency
        damping = mode.damping if damping is None else damping
    nyquist = s.controller.rate / 2
    if frequency > nyquist:
        where = "" if given_f is not None else " (the closed loop's least damped mode)"
        raise InputError(s.source, "shaper.frequency", f"{frequency:g} Hz{where} is above the Nyquist frequency of the control rate, controller.rate / 2 = {nyquist:g} Hz")
    where = "" if given_d is not None else " (the closed loop's least damped mode)"
    if damping < 0:
        raise InputError(s.source, "shaper.damping", f"the closed loop is unstable (negative damping {damping:g}): give frequency and damping")
    limit = shaper_mod.MAX_DAMPING[sh.kind]
    if not damping < 1 or damping > limit:
        raise InputError(s.source, "shaper.damping", f"{damping:g}{where} is above {limit:g}, the damping up to which the {sh.kind} curve fits hold "
                         "(zv, zvd and mzv are exact at any damping below 1)")
    if sh.kind == "ei" and damping > 0 and sh.tolerance > shaper_mod.MAX_DAMPED_EI_TOLERANCE:
        raise InputError(s.source, "shaper.tolerance", f"{sh.tolerance:g} with damping {damping:g}{where}: the damped ei curve fits hold up to "
                         f"{shaper_mod.MAX_DAMPED_EI_TOLERANCE:g} (undamped, damping = 0, ei is exact for any tolerance below 1)")
    return shaper_mod.impulses(sh.kind, frequency, damping, sh.tolerance)


def _shaper_values(s: Scenario, plant: plant_mod.Plant, key: str) -> list:
    value = getattr(s.shaper, key)
    if value is None:
        return [None] * plant.n
    return list(_per_channel(s, plant, f"shaper.{key}"))


def shaped(s: Scenario, plant: plant_mod.Plant, sp: setpoint_mod.Setpoint) -> tuple[setpoint_mod.Setpoint, shaper_mod.Impulses | None]:
    """A one-joint setpoint after the scenario's shaper (see `_impulses`), and the impulses (None without a shaper)."""
    if s.shaper.kind == "none":
        return sp, None
    imp = _impulses(s, plant, 0, _shaper_values(s, plant, "frequency")[0], _shaper_values(s, plant, "damping")[0])
    return shaper_mod.Shaped(sp, imp), imp


def _shape(s: Scenario, plant: plant_mod.Plant, sp) -> tuple[Any, tuple]:
    """The setpoint of every channel after its shaper: each joint shaped for its own mode."""
    if s.shaper.kind == "none":
        return sp, (None,) * plant.n
    freqs, damps = _shaper_values(s, plant, "frequency"), _shaper_values(s, plant, "damping")
    imps = tuple(_impulses(s, plant, j, freqs[j], damps[j]) for j in range(plant.n))
    if isinstance(sp, setpoint_mod.JointSpace):
        joints = tuple(shaper_mod.Shaped(p, imp) for p, imp in zip(sp.joints, imps))
        return setpoint_mod.JointSpace(joints, end=max(p.end for p in joints)), imps
    return _ShapedColumns(sp, imps), imps


@dataclass(frozen=True)
class _ShapedColumns:
    """A setpoint of several joints (the user's own) with each joint's column convolved with its own shaper."""

    base: Any
    impulses: tuple

    @property
    def end(self) -> float:
        return self.base.end + max(imp.duration for imp in self.impulses)

    def sample(self, t: np.ndarray) -> setpoint_mod.Samples:
        t = np.asarray(t, dtype=float)
        out = {f: np.zeros((len(t), len(self.impulses))) for f in setpoint_mod.DERIVATIVES}
        for j, imp in enumerate(self.impulses):
            for a, ti in zip(imp.amplitudes, imp.times):
                x = self.base.sample(t - ti)
                for f in setpoint_mod.DERIVATIVES:
                    out[f][:, j] += a * np.broadcast_to(np.asarray(getattr(x, f), dtype=float), (len(t), len(self.impulses)))[:, j]
        return setpoint_mod.Samples(t=t, **out)


def _plant_parameters(plant: plant_mod.Plant) -> dict[str, float]:
    return {k: float(getattr(plant.params, k)) for k in plant.keys}


def _squeezed(plant: plant_mod.Plant, sp: setpoint_mod.Samples) -> setpoint_mod.Samples:
    """What user code is given: one joint's samples as (ticks,) arrays, several joints' as (ticks, joints)."""
    return sp.joint(0) if plant.n == 1 else sp


def _user_array(s: Scenario, plant: plant_mod.Plant, key: str, when: str, out: Any, n: int, what: str) -> np.ndarray:
    """User code's array of one value per tick (per joint): as (ticks, N) floats, or a clear `UserCodeError`."""
    from .usercode import UserCodeError

    raw = np.asarray(out) if not isinstance(out, (str, bytes)) else np.asarray([out])
    if raw.dtype.kind not in "iuf" or raw.dtype == bool:
        raise UserCodeError(s.source, key, when, f"returned {type(out).__name__} of {raw.dtype}, not an array of real {what}")
    values = raw.astype(float)
    shapes = [(n,)] if plant.n == 1 else []
    shapes.append((n, plant.n))
    if values.shape not in shapes:
        want = " or ".join(str(sh) for sh in shapes)
        raise UserCodeError(s.source, key, when, f"returned shape {values.shape}: expected one of {what} per tick" + ("" if plant.n == 1 else " and joint") + f", {want}")
    values = values.reshape(n, plant.n)
    bad = np.argwhere(~np.isfinite(values))
    if len(bad):
        k = int(bad[0][0])
        raise UserCodeError(s.source, key, when, f"returned {values[k, bad[0][1]]!r} at tick {k} (t = {k / s.controller.rate:g} s): {what} must be finite")
    return values


def _user_feedforward(s: Scenario, plant: plant_mod.Plant, fn: Callable, at: setpoint_mod.Samples) -> np.ndarray:
    """The user's feedforward function, called once: one finite force per tick (and joint), or a clear error."""
    from .protocols import Parameters
    from .usercode import UserCodeError, describe

    key = "feedforward.function"
    params = dict(s.feedforward.params or {})
    try:
        out = fn(_read_only(_squeezed(plant, at)), Parameters(_plant_parameters(plant)), **params)
    except Exception as exc:
        raise UserCodeError(s.source, key, "before the run", describe(exc), exc) from None
    return _user_array(s, plant, key, "before the run", out, len(at.t), "forces")


def _read_only(sp: setpoint_mod.Samples) -> setpoint_mod.Samples:
    """Samples whose arrays user code cannot change (it is given the run's own setpoint)."""
    def frozen(a):
        a = np.array(a, dtype=float)
        a.flags.writeable = False
        return a

    return setpoint_mod.Samples(*(frozen(getattr(sp, f)) for f in ("t",) + setpoint_mod.DERIVATIVES))


class _UserSetpoint:
    """The user's setpoint object, checked: its samples (ticks,) for one joint or (ticks, N), finite, and its failures theirs."""

    def __init__(self, s: Scenario, plant: plant_mod.Plant, sp: Any) -> None:
        self.s, self.plant, self.sp = s, plant, sp
        try:
            self.end = float(sp.end)
        except (TypeError, ValueError):
            raise TypeError(f"setpoint: .end must be a time in seconds, got {type(sp.end).__name__}") from None

    def sample(self, t: np.ndarray) -> setpoint_mod.Samples:
        from .usercode import UserCodeError, describe

        t = np.asarray(t, dtype=float)
        try:
            out = self.sp.sample(t.copy())
        except Exception as exc:
            raise UserCodeError(self.s.source, "setpoint", "sampling it before the run", describe(exc), exc) from None
        arrays = {}
        for f in setpoint_mod.DERIVATIVES:
            value = getattr(out, f, None)
            if value is None:
                raise UserCodeError(self.s.source, "setpoint", "sampling it before the run",
                                    f"sample(t) returned {type(out).__name__} without {f!r}: expected ffbench.setpoint.Samples")
            if f == "snap" and np.ndim(value) == 0:
                value = np.full(len(t), float(value))
            values = _user_array(self.s, self.plant, "setpoint", "sampling it before the run", value, len(t), f"{f} values")
            arrays[f] = values[:, 0] if self.plant.n == 1 else values  # one joint: a one-joint setpoint, as the scenario's
        return setpoint_mod.Samples(t=t, **arrays)


def _joint_moves(s: Scenario, plant: plant_mod.Plant) -> tuple[list, list[float]]:
    """The joint-space moves of a scenario (point to point, back and forth, or a sequence of targets) and the pause after each."""
    from .robot import per_joint, used_limits

    tr = s.trajectory
    start = plant.home[list(plant.qpos)]

    def move(t: scenario_mod.Trajectory, frm: np.ndarray, key: str) -> setpoint_mod.JointMove:
        one = s.replace(trajectory=t)
        used = used_limits(t.order)
        limits = (per_joint(one, plant, f"trajectory.{k}", f"{key}.{k}") if f"trajectory.{k}" in used else np.full(plant.n, np.inf)
                  for k in ("max_velocity", "max_acceleration", "max_jerk", "max_snap"))
        target = per_joint(one, plant, "trajectory.target", f"{key}.target")
        for j, (x, c) in enumerate(zip(target, plant.channels)):
            jid = int(plant.model.actuator_trnid[c.actuator, 0])
            lo, hi = plant.model.jnt_range[jid]
            if plant.model.jnt_limited[jid] and not lo <= x <= hi:
                raise InputError(s.source, f"{key}.target[{j}]", f"{x:g} {c.unit} is beyond joint {c.name}'s range [{lo:g}, {hi:g}] in the model")
        return setpoint_mod.JointMove(t.order, frm, target, *limits)

    if tr.kind == "sequence":
        moves, pauses, at = [], [], start
        for i, t in enumerate(scenario_mod.move_trajectories(s)):
            if "target" not in s.trajectory.moves[i]:
                raise InputError(s.source, f"trajectory.moves[{i}]", "several joints: each move needs a target, one position per joint")
            mv = move(t, at, f"trajectory.moves[{i}]")
            moves.append(mv)
            pauses.append(t.pause)
            at = mv.target
        return moves, pauses
    there = move(tr, start, "trajectory")
    if tr.back_and_forth:
        back = dataclasses.replace(there, start=there.target, target=start)
        return [there, back], [tr.pause, 0.0]
    return [there], [0.0]


def _phase(ref: setpoint_mod.Samples, lead: int) -> np.ndarray:
    """One motion phase per tick: at rest when every joint is; else the phase of the leading joint (the one that sets the move's time)."""
    phase = setpoint_mod.phases(ref.joint(lead)).astype(float)
    if ref.position.shape[1] == 1:
        return phase
    moving = np.zeros(len(ref.t), dtype=bool)
    for j in range(ref.position.shape[1]):
        moving |= setpoint_mod.phases(ref.joint(j)) != 0
    phase[moving & (phase == 0)] = 1.0  # another joint still moving
    phase[~moving] = 0.0
    return phase


class _Offset:
    """A one-joint setpoint moved to start from a joint's home position."""

    def __init__(self, sp, home: float) -> None:
        self.sp, self.home, self.end = sp, home, sp.end

    def sample(self, t: np.ndarray) -> setpoint_mod.Samples:
        x = self.sp.sample(t)
        return dataclasses.replace(x, position=x.position + self.home)


def _setpoint(s: Scenario, plant: plant_mod.Plant, given: Any) -> tuple[Any, int]:
    """Every channel's setpoint before shaping, and the leading channel (whose phases the trace's are)."""
    if given is not None:
        sp = _UserSetpoint(s, plant, given)
        return (setpoint_mod.JointSpace((sp,), end=sp.end) if plant.n == 1 else sp), 0
    tr = s.trajectory
    joint_space = tr.target is not None or any("target" in m for m in (tr.moves or ()))
    if plant.n == 1 and not joint_space:  # one joint moves as the one-joint setpoints do, from its home position
        one = setpoint_mod.build(s)
        home = float(plant.home[plant.qpos_a])
        return setpoint_mod.JointSpace((one if home == 0.0 else _Offset(one, home),), end=one.end), 0
    moves, pauses = _joint_moves(s, plant)
    lead = int(np.argmax(np.abs(moves[0].target - moves[0].start) / moves[0].max_velocity))
    return setpoint_mod.joint_space(moves, s.trajectory.start, pauses, s.source), lead


def _design(s: Scenario, plant: plant_mod.Plant, sp, ref: setpoint_mod.Samples, t: np.ndarray, ahead: float,
            feedforward_fn: Callable | None) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
    """The feedforward parts (ticks, N), and the feedback's reference and its velocity."""
    ff = s.feedforward
    col = lambda a: np.asarray(a, dtype=float).reshape(len(t), -1)  # noqa: E731
    at = (lambda: sp.sample(t + ahead) if ahead else ref)
    if feedforward_fn is not None:
        return {"ff_function": _user_feedforward(s, plant, feedforward_fn, at())}, ref.position, ref.velocity
    if ff.mode == "gains":
        gains = {k: np.array(_per_channel(s, plant, f"feedforward.{k}")) for k in ("kfa", "kfv", "kfc", "kfj", "kfs")}
        return feedforward.static_terms(at(), gains), ref.position, ref.velocity
    if not plant.lumped:  # mode model on any MJCF: MuJoCo's inverse dynamics of the design model
        from . import robot

        x = at()
        ident, coulomb = robot.inverse_dynamics_parts(plant, x.position, x.velocity, x.acceleration)
        return {"ff_inverse": ident, "ff_coulomb": coulomb}, ref.position, ref.velocity
    one = sp.joints[0]
    if ff.mode == "model":
        design = inverse.continuous(s, plant.params, plant.two_mass, one, t, ahead)
    else:
        design, _ = inverse.sampled(s, plant.params, plant.two_mass, one, t)
    return {k: col(v) for k, v in design.parts.items()}, col(design.reference), col(design.reference_velocity)


def _plan(s: Scenario, plant: plant_mod.Plant, learned: np.ndarray | None = None, feedforward_fn: Callable | None = None,
          setpoint: Any = None) -> _Plan:
    from . import disturbance

    base, lead = _setpoint(s, plant, setpoint)
    sp, imps = _shape(s, plant, base)
    t = np.arange(s.n_ticks) / s.controller.rate
    ref = sp.sample(t)
    ff = s.feedforward
    ahead = ff.lookahead + (0.5 / s.controller.rate if ff.hold_compensation else 0.0)
    parts, reference, reference_velocity = _design(s, plant, sp, ref, t, ahead, feedforward_fn)
    if learned is not None:
        parts["ff_learned"] = np.asarray(learned, dtype=float).reshape(len(t), plant.n)
    dist = disturbance.forces(s, t, plant)
    if s.disturbance:
        parts["ff_disturbance"] = dist.compensation
        if plant.two_mass and s.controller.measure == "a" and np.any(dist.measured_on_b):
            k = inverse.model_parameters(plant.params, ff.model_error)["stiffness"]
            reference = reference - dist.measured_on_b / k
    parts = feedforward.complete(parts, (len(t), plant.n))
    tip = hold = None
    if plant.tool is not None:
        from . import robot

        tip = robot.tool_positions(plant.design, plant.home, plant.qpos, ref.position, plant.tool)
    if not plant.lumped and ff.mode == "model":
        from . import robot

        rest = plant.home[list(plant.qpos)][None, :]
        hold = sum(robot.inverse_dynamics_parts(plant, rest, np.zeros_like(rest), np.zeros_like(rest)))[0]
    return _Plan(t, ref, reference, reference_velocity, parts, feedforward.total(parts), _phase(ref, lead), imps, dist, tip, hold)


def _columns(ready: "Prepared", data: loop.LoopData, k0: int, k1: int, signals: Mapping[str, np.ndarray] = {},
             excitation: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """The trace columns of ticks k0 .. k1-1, elementwise from the loop's data (so any slice equals the whole's).

    One set of columns per channel: base names for one joint, ``<base>_<joint>`` for several.
    """
    s, plant, plan = ready.scenario, ready.plant, ready.plan
    c, ref, sl = s.controller, plan.ref, slice(k0, k1)
    gains = ready.gains
    several = plant.n > 1
    cols: dict[str, np.ndarray] = {"t": plan.t[sl]}
    for j in range(plant.n):
        nm = (lambda base: f"{base}_{plant.joints[j]}") if several else (lambda base: base)
        x, xm, v = data.x[sl, j], data.xm[sl, j], data.v[sl, j]
        r = ref.position[sl, j]
        ex = plan.reference[sl, j] - xm
        cols.update({
            nm("setpoint"): r,
            nm("setpoint_velocity"): ref.velocity[sl, j],
            nm("setpoint_acceleration"): ref.acceleration[sl, j],
            nm("setpoint_jerk"): ref.jerk[sl, j],
            nm("setpoint_snap"): np.broadcast_to(ref.snap, ref.position.shape)[sl, j].astype(float),
            nm("reference"): plan.reference[sl, j],
            nm("reference_velocity"): plan.reference_velocity[sl, j],
            nm("position"): x,
            nm("sensor_position"): xm,
            nm("velocity"): v,
            nm("error"): r - x,
        })
        if data.feedback is None:
            cols[nm("force_p")] = gains.kp[j] * ex
            cols[nm("force_i")] = gains.ki[j] / c.rate * data.integral[sl, j]
            cols[nm("force_d")] = gains.kv[j] * (plan.reference_velocity[sl, j] - v)
            cols[nm("force_feedback")] = cols[nm("force_p")] + cols[nm("force_i")] + cols[nm("force_d")]
        else:  # the user's law: its output is the feedback
            cols[nm("force_feedback")] = data.feedback[sl, j]
        cols.update({nm(part): values[sl, j] for part, values in plan.ff_parts.items()})
        cols[nm("force_feedforward")] = plan.ff[sl, j] if data.compensation is None else plan.ff[sl, j] - data.compensation[sl, j]
        if data.disturbance is not None:
            cols[nm("force_disturbance")] = data.disturbance[sl, j]
        if excitation is not None:
            cols[nm("force_excitation")] = excitation[sl, j]
        cols[nm("force_command")] = data.command[sl, j]
        cols[nm("force")] = data.applied[sl, j]
    for signal, values in signals.items():
        cols[f"user_{signal}"] = values[sl]
    cols["phase"] = plan.phase[sl]
    if plant.two_mass:
        x, y, r = data.x[sl, 0], data.y[sl, 0], ref.position[sl, 0]
        xa, xb = (y, x) if c.measure == "b" else (x, y)
        cols.update(position_a=xa, position_b=xb, error_a=r - xa, error_b=r - xb)
    if plan.tip_setpoint is not None:
        from . import robot

        full = None if data.qpos is None else data.qpos[sl]
        tip = robot.tool_positions(plant.model, plant.home, plant.qpos, data.x[sl], plant.tool, full)
        want = plan.tip_setpoint[sl]
        for i, a in enumerate("xyz"):
            cols[f"tip_{a}"] = tip[:, i]
        for i, a in enumerate("xyz"):
            cols[f"tip_setpoint_{a}"] = want[:, i]
        cols["tip_error"] = np.linalg.norm(want - tip, axis=1)
    return cols


#: Called during a run with each new stretch of the trace, in order (for streaming).
OnChunk = Callable[[Trace], None]


@dataclass(frozen=True)
class Prepared:
    """A scenario ready to run: its plant compiled and everything open loop planned.

    Building it does all that can fail before the simulation (the model, the
    setpoint, the shapers, the feedforward design), so that several scenarios
    can be checked before any runs.

    Attributes:
        scenario: the scenario.
        plant: the compiled plant (N channels).
        plan: the setpoint, reference and feedforward at every tick.
        notes: warnings about the design (e.g. a load-side inverse on a setpoint without a finite snap).
        law: the user's controller (None: the built-in PD(+I)).
    """

    scenario: Scenario
    plant: plant_mod.Plant
    plan: _Plan
    notes: tuple[str, ...] = ()
    law: Any = None

    @property
    def robot(self) -> plant_mod.Plant:
        return self.plant

    @property
    def gains(self) -> loop.Gains:
        return gains_of(self.scenario, self.plant)


#: A plant of several joints is prepared like any other.
PreparedJoints = Prepared


def _design_notes(s: Scenario, plant: plant_mod.Plant) -> tuple[str, ...]:
    """Designs that cannot do what they are meant to, with the reason."""
    ff, tr = s.feedforward, s.trajectory
    notes = []
    if plant.two_mass and ff.mode in ("model", "sampled") and ff.target == "b":
        if tr.kind == "point_to_point" and tr.order < 4:
            notes.append(f"the load-side inverse needs the setpoint's snap, and an order-{tr.order} setpoint has none that is finite "
                         f"(its {('position', 'velocity', 'acceleration', 'jerk')[tr.order]} jumps): B cannot follow it exactly; use trajectory.order = 4")
        elif tr.kind == "cosine":
            notes.append("the cosine path jumps in acceleration at its start (infinite jerk and snap there): the load-side inverse cannot make B follow "
                         "its first instants, so judge B after the start transient (rms_error_b)")
    return tuple(notes)


def _controller_of(s: Scenario, controller: Any) -> Any:
    """The user's law: the object given, or the scenario's controller.law built with its params (None: the built-in PD)."""
    from .usercode import UserCodeError, describe, load_object

    if controller is None and s.controller.law is None:
        return None
    key = "controller.law"
    if controller is None:
        target = load_object(s.controller.law, s.source, key)
        params = dict(s.controller.params or {})
        if isinstance(target, type):
            try:
                controller = target(**params)
            except TypeError as exc:
                raise InputError(s.source, "controller.params", f"{s.controller.law} does not take these parameters: {describe(exc)}") from None
            except Exception as exc:
                raise UserCodeError(s.source, key, "constructing it", describe(exc), exc) from None
        elif params:
            raise InputError(s.source, "controller.params", f"{s.controller.law} is not a class: it takes no parameters")
        else:
            controller = target
    if not callable(controller):
        raise TypeError(f"controller: expected a callable law(k, reading) -> force (see ffbench.protocols.Controller), got {type(controller).__name__}")
    return controller


def _check_expect(s: Scenario, plant: plant_mod.Plant) -> None:
    """Every `[expect]` key names a metric this plant has."""
    applies = set(metrics.names(plant.joints if plant.n > 1 else (), plant.tool is not None, plant.two_mass))
    for key in s.expect:
        name = key.split("_", 1)[1] if key.split("_", 1)[0] in metrics.SWEEP_PREFIXES and not metrics.is_metric(key) else key
        if name in applies:
            continue
        joint = metrics.joint_of(name)
        if plant.n == 1 and joint is not None:
            raise InputError(s.source, f"expect.{key}", f"a metric of joint {joint!r}, but the plant has one joint: bound {name[: -len(joint) - 1]}")
        if plant.n > 1 and joint is not None and joint not in plant.joints:
            raise InputError(s.source, f"expect.{key}", f"no joint {joint!r} (the joints: {', '.join(plant.joints)})")
        if name in metrics.TIP_METRICS:
            raise InputError(s.source, f"expect.{key}", f"{name} is a tool point's: this model has no tool site" + (" (bound max_abs_error)" if plant.n == 1 else ""))
        if plant.n > 1:
            raise InputError(s.source, f"expect.{key}", f"{name} does not apply to a model with several joints (bound max_tip_error or a joint's metric, "
                             f"e.g. max_abs_error_{plant.joints[0]})")
        raise InputError(s.source, f"expect.{key}", f"{name} does not apply to this plant")


def prepare(s: Scenario, learned: np.ndarray | None = None, controller: Any = None, feedforward: Callable | None = None,
            setpoint: Any = None, on_chunk: Any = None) -> Prepared:
    """Compile the plant and plan the run (see `Prepared`); raises `InputError` for what cannot run.

    `controller`, `feedforward` and `setpoint` are the user's own (see
    `ffbench.protocols`); each replaces the scenario's.
    """
    from .usercode import load_object

    if not isinstance(s, Scenario):
        raise TypeError(f"expected an ffbench Scenario (ffbench.load(path) or ffbench.from_dict(data) makes one), got {type(s).__name__}")
    if setpoint is not None and not (hasattr(setpoint, "sample") and hasattr(setpoint, "end")):
        raise TypeError(f"setpoint: expected an object with .end [s] and .sample(t) -> Samples (see ffbench.setpoint.Setpoint), got {type(setpoint).__name__}")
    if feedforward is not None and not callable(feedforward):
        raise TypeError(f"feedforward: expected a callable fn(setpoint, plant, **params) -> forces, got {type(feedforward).__name__}")
    if on_chunk is not None and not callable(on_chunk):
        raise TypeError(f"on_chunk: expected a callable, called with each new stretch of the trace, got {type(on_chunk).__name__}")
    plant = plant_mod.build(s)
    _check_expect(s, plant)
    if learned is not None:
        raw = np.asarray(learned) if not isinstance(learned, str) else np.asarray([learned])
        if raw.dtype.kind not in "iuf":
            raise InputError(s.source, "learned", f"expected {s.n_ticks} forces as numbers, got an array of {raw.dtype}")
        with np.errstate(over="ignore"):
            try:
                learned = raw.astype(float)
            except OverflowError:
                learned = np.full(raw.shape, np.inf)
        shapes = ((s.n_ticks,),) * (plant.n == 1) + ((s.n_ticks, plant.n),)
        if learned.shape not in shapes or not np.all(np.isfinite(learned)):
            raise InputError(s.source, "learned", f"expected {s.n_ticks} finite forces (one per control tick{'' if plant.n == 1 else ' and joint'}), "
                             f"got an array of shape {learned.shape}" + ("" if learned.shape not in shapes else " with non-finite values"))
    if feedforward is None and s.feedforward.mode == "function":
        feedforward = load_object(s.feedforward.function, s.source, "feedforward.function")
        if not callable(feedforward):
            raise InputError(s.source, "feedforward.function", f"{s.feedforward.function} is not callable")
    law = _controller_of(s, controller)
    ready = Prepared(s, plant, _safe_plan(s, plant, learned, feedforward, setpoint), _design_notes(s, plant))
    return dataclasses.replace(ready, law=law) if law is not None else ready


def _safe_plan(s: Scenario, plant: plant_mod.Plant, *args) -> _Plan:
    """The plan, or one line saying what could not be computed: non-finite setpoints or designs are bad input, not runs."""
    from .usercode import UserCodeError

    try:
        with np.errstate(all="ignore"):
            plan = _plan(s, plant, *args)
    except linear.NotLinearisable as exc:
        raise InputError(s.source, "plant", f"{exc}: the shaper's default mode and model-based designs need it") from None
    except inverse.DesignError as exc:
        raise InputError(s.source, "feedforward.mode", str(exc)) from None
    except (np.linalg.LinAlgError, OverflowError, ZeroDivisionError) as exc:
        raise InputError(s.source, "feedforward" if s.feedforward.mode != "gains" else "plant",
                         f"the design cannot be computed for these parameters ({type(exc).__name__}: {' '.join(str(exc).split())})") from None
    except UserCodeError:
        raise
    for key, values in (("trajectory", plan.ref.position), ("trajectory", plan.ref.velocity), ("trajectory", plan.ref.acceleration),
                        ("feedforward", plan.ff), ("feedforward", plan.reference)):
        bad = np.flatnonzero(~np.all(np.isfinite(values), axis=1))
        if len(bad):
            raise InputError(s.source, key, f"not finite at t = {plan.t[bad[0]]:g} s: the values are beyond what a double holds")
    return plan


def _extras(ready: Prepared) -> tuple[loop.Extras | None, Any]:
    """The loop's extras for a prepared run (a law, disturbances), and the law's RunInfo."""
    from .protocols import Reading, RunInfo
    from .usercode import UserCodeError, describe

    s, plan, dist, plant = ready.scenario, ready.plan, ready.plan.disturbance, ready.plant
    if ready.law is None and not dist.any:
        return None, None
    info = None
    if ready.law is not None:
        info = RunInfo(rate=s.controller.rate, delay_ticks=s.delay_ticks, plant=_plant_parameters(plant),
                       kind=plant.kind, measure=s.controller.measure, setpoint=_read_only(_squeezed(plant, plan.ref)), n_ticks=s.n_ticks,
                       joints=plant.joints, units=plant.units)
        reset = getattr(ready.law, "reset", None)
        if reset is not None:
            try:
                reset(info)
            except (Exception, SystemExit) as exc:
                raise UserCodeError(s.source, "controller.law", "in reset(info), before the run", describe(exc), exc) from None
    return loop.Extras(law=ready.law, reading=Reading(), info=info, setpoint=plan.ref, reference_velocity=plan.reference_velocity,
                       force_a=dist.on_a, force_b=dist.on_b, ripples=dist.ripples), info


def zero_columns(ready: Prepared) -> tuple[str, ...]:
    """Trace columns that are zero at every tick of this run, known before it runs: the feedforward parts its
    design has none of, and the integral part without integral action (the recording leaves them out)."""
    plant, plan = ready.plant, ready.plan
    out = []
    for j in range(plant.n):
        nm = (lambda base: f"{base}_{plant.joints[j]}") if plant.n > 1 else (lambda base: base)
        out += [nm(part) for part, values in plan.ff_parts.items() if not np.any(values[:, j])]
        if ready.gains.ki[j] == 0 and ready.law is None:
            out.append(nm("force_i"))
    return tuple(out)


def run(s: Scenario | Prepared, on_chunk: OnChunk | None = None, learned: np.ndarray | None = None, *,
        controller: Any = None, feedforward: Callable | None = None, setpoint: Any = None, excitation: np.ndarray | None = None) -> Result:
    """Simulate a validated scenario and measure it.

    Args:
        s: the scenario (or one already prepared by `prepare`).
        on_chunk: if given, called during the run with consecutive pieces of
            the trace as they are simulated (about four times a second of wall
            time), and with the last piece at the end; the pieces together
            equal the result's trace, sample for sample.
        learned: an extra feedforward force at each tick [N] ((ticks,) for one joint, (ticks, N) for several).
        controller: your own feedback law (`ffbench.protocols.Controller`), instead of the PD(+I).
        feedforward: your own feedforward function (`ffbench.protocols.FeedforwardFunction`).
        setpoint: your own setpoint (`ffbench.setpoint.Setpoint`), instead of [trajectory].
        excitation: a force added to the command at each tick before the delay line [N]
            ((ticks,) or (ticks, N); `ffbench.frequency`'s excitation; trace column ``force_excitation``).

    Raises:
        InputError: for a scenario that cannot run.
        UserCodeError: the user's law or feedforward function failed; ``.result``
            holds the run up to the tick where it did.
    """
    from .usercode import UserCodeError

    custom = learned is not None or controller is not None or feedforward is not None or setpoint is not None
    if on_chunk is not None and not callable(on_chunk):
        raise TypeError(f"on_chunk: expected a callable, called with each new stretch of the trace, got {type(on_chunk).__name__}")
    if isinstance(s, Prepared) and not custom:
        ready = s
    else:
        ready = prepare(s.scenario if isinstance(s, Prepared) else s, learned, controller, feedforward, setpoint, on_chunk)
    s, plant, plan = ready.scenario, ready.plant, ready.plan
    c, gains = s.controller, ready.gains
    if excitation is not None:
        excitation = np.asarray(excitation, dtype=float)
        shapes = ((s.n_ticks,),) * (plant.n == 1) + ((s.n_ticks, plant.n),)
        if excitation.shape not in shapes or not np.all(np.isfinite(excitation)):
            raise InputError(s.source, "excitation", f"expected {s.n_ticks} finite forces (one per control tick{'' if plant.n == 1 else ' and joint'}), "
                             f"got an array of shape {excitation.shape}")
        excitation = excitation.reshape(s.n_ticks, plant.n)
    extras, info = _extras(ready)
    trace_of = lambda cols, **kw: Trace(cols, rate=c.rate, joints=plant.joints if plant.n > 1 else (), units=plant.units if plant.n > 1 else (), **kw)  # noqa: E731
    signals_of = lambda: info._signals if info is not None and info._signals is not None else {}  # noqa: E731
    sent = 0

    def chunk(data: loop.LoopData, diverged_at: float | None = None) -> None:
        nonlocal sent
        if on_chunk is not None and data.ticks > sent:
            on_chunk(trace_of(_columns(ready, data, sent, data.ticks, signals_of(), excitation), diverged_at=diverged_at))
            sent = data.ticks

    with np.errstate(over="ignore", invalid="ignore"):  # a force that overflows is a divergence the loop reports
        open_loop = plan.ff if ready.law is not None else np.array(gains.kp) * plan.reference + np.array(gains.kv) * plan.reference_velocity + plan.ff
    noise = None
    levels = _per_channel(s, plant, "sensor.noise")
    if any(levels):
        noise = np.zeros((s.n_ticks, plant.n))
        for j, level in enumerate(levels):  # joint j's noise from seed + j: the same as a one-joint run seeded so
            if level:
                noise[:, j] = np.random.default_rng(s.sensor.seed + j).normal(0.0, level, s.n_ticks)
    data = loop.run(plant, gains, plan.reference, open_loop, progress=chunk if on_chunk else None, noise=noise, extras=extras,
                    excitation=excitation, hold=plan.hold)
    at = float(plan.t[min(data.ticks, len(plan.t) - 1)])
    diverged_at = at if data.diverged else None
    chunk(data, diverged_at)
    trace = trace_of(_columns(ready, data, 0, data.ticks, signals_of(), excitation), diverged_at=diverged_at,
                     divergence=data.reason, interrupted_at=at if data.interrupted else None)
    measured = metrics.compute(trace, settle_band=s.analysis.settle_band)
    measured["shaper_duration"] = max((imp.duration for imp in plan.shapers if imp is not None), default=0.0)
    result = Result(scenario=s.replace(plant=plant.params), trace=trace, metrics=measured, shaper=plan.shaper)
    if data.failure is not None:
        problem, original = data.failure
        err = UserCodeError(s.source, "controller.law", f"tick {data.ticks} (t = {at:.6g} s)", problem, original)
        err.result = result
        raise err
    return result


def load(path: str | Path, overrides: Sequence[str] = ()) -> Scenario:
    """Load a scenario file, or a shipped scenario by name (see `ffbench.scenario.load`)."""
    from . import resources

    if isinstance(path, str) and not Path(path).exists() and (shipped := resources.shipped_scenario(path)) is not None:
        path = shipped
    return scenario_mod.load(path, overrides)


def from_dict(raw: Mapping[str, Any], name: str = "scenario") -> Scenario:
    """Build a scenario from a dict in the TOML layout."""
    return scenario_mod.from_dict(raw, source="<dict>", default_name=name)


