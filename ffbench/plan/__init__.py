"""The plan of a run: everything open loop, computed for the whole run before the loop starts.

scenario + plant -> each channel's setpoint (the scenario's moves, or the user's own), shaped per
joint -> the feedforward design (hand-set gains, the lumped inverse, MuJoCo's inverse dynamics, the
user's function) -> disturbances -> the commanded tool point: (ticks, N) arrays, one column per
channel. The loop (`ffbench.sim.loop`) then only orchestrates.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from . import feedforward, inverse, setpoint as setpoint_mod, shaper as shaper_mod
from ..plant import linear
from .. import plant as plant_mod, scenario as scenario_mod
from ..errors import InputError
from ..scenario import Scenario


def per_channel(s: Scenario, plant: plant_mod.Plant | None, key: str) -> tuple:
    """A per-joint key's values, one per channel (a scalar for a scenario without a plant: one channel)."""
    from ..plant.robot import per_joint
    from ..scenario import joint_values

    if plant is None:
        return tuple(float(v) for v in joint_values(getattr(getattr(s, key.split(".")[0]), key.split(".")[1])))[:1]
    return tuple(float(v) for v in per_joint(s, plant, key))


@dataclass(frozen=True)
class Plan:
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
    return list(per_channel(s, plant, f"shaper.{key}"))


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


def plant_parameters(plant: plant_mod.Plant) -> dict[str, float]:
    return {k: float(getattr(plant.params, k)) for k in plant.keys}


def squeezed(plant: plant_mod.Plant, sp: setpoint_mod.Samples) -> setpoint_mod.Samples:
    """What user code is given: one joint's samples as (ticks,) arrays, several joints' as (ticks, joints)."""
    return sp.joint(0) if plant.n == 1 else sp


def _user_array(s: Scenario, plant: plant_mod.Plant, key: str, when: str, out: Any, n: int, what: str) -> np.ndarray:
    """User code's array of one `what` (a noun: "force") per tick (and joint): as (ticks, N) floats, or a clear `UserCodeError`."""
    from ..sim.usercode import UserCodeError

    if np.ma.isMaskedArray(out) and np.ma.getmaskarray(out).any():  # np.asarray would give the values under the mask
        k = int(np.argwhere(np.ma.getmaskarray(out))[0][0])
        raise UserCodeError(s.source, key, when, f"returned a masked array, masked at tick {k} (t = {k / s.controller.rate:g} s): "
                            f"every {what} must be given (fill the masked ones, e.g. .filled(0.0))")
    raw = np.asarray(out) if not isinstance(out, (str, bytes)) else np.asarray([out])
    if raw.dtype.kind not in "iuf" or raw.dtype == bool:
        raise UserCodeError(s.source, key, when, f"returned {type(out).__name__} of {raw.dtype}, not an array of real numbers ({what}s)")
    values = raw.astype(float)
    want = (n,) if plant.n == 1 else (n, plant.n)
    if values.shape not in (want, (n, plant.n)):
        raise UserCodeError(s.source, key, when, f"returned shape {values.shape}: expected one {what} per tick" + ("" if plant.n == 1 else " and joint") + f", {want}")
    values = values.reshape(n, plant.n)
    bad = np.argwhere(~np.isfinite(values))
    if len(bad):
        k = int(bad[0][0])
        raise UserCodeError(s.source, key, when, f"returned {float(values[k, bad[0][1]])!r} at tick {k} (t = {k / s.controller.rate:g} s): {what}s must be finite")
    return values


def _user_feedforward(s: Scenario, plant: plant_mod.Plant, fn: Callable, at: setpoint_mod.Samples) -> np.ndarray:
    """The user's feedforward function, called once: one finite force per tick (and joint), or a clear error."""
    from ..protocols import Parameters
    from ..sim.usercode import UserCodeError, describe, refused

    key = "feedforward.function"
    params = dict(s.feedforward.params or {})
    why = refused(fn, params, None, None)
    if why is not None:  # as a law's: the call does not fit the function (exit 2), not the function failing
        fits = params and refused(fn, {}, None, None, partial=True) is None
        raise InputError(s.source, "feedforward.params" if fits else key, f"{s.feedforward.function or getattr(fn, '__name__', 'the function')} "
                         + ("does not take these parameters" if fits else "must take (setpoint, plant, **params)") + f": {why}")
    try:
        out = fn(read_only(squeezed(plant, at)), Parameters(plant_parameters(plant)), **params)
    except (Exception, SystemExit) as exc:  # sys.exit() in it is its failure, not the command's end
        raise UserCodeError(s.source, key, "before the run", describe(exc), exc) from None
    return _user_array(s, plant, key, "before the run", out, len(at.t), "force")


def read_only(sp: setpoint_mod.Samples) -> setpoint_mod.Samples:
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
        from ..sim.usercode import UserCodeError, describe

        t = np.asarray(t, dtype=float)
        try:
            out = self.sp.sample(t.copy())
        except (Exception, SystemExit) as exc:
            raise UserCodeError(self.s.source, "setpoint", "sampling it before the run", describe(exc), exc) from None
        arrays = {}
        for f in setpoint_mod.DERIVATIVES:
            value = getattr(out, f, None)
            if value is None:
                raise UserCodeError(self.s.source, "setpoint", "sampling it before the run",
                                    f"sample(t) returned {type(out).__name__} without {f!r}: expected ffbench.plan.setpoint.Samples")
            if f == "snap" and np.ndim(value) == 0:
                value = np.full(len(t), float(value))
            values = _user_array(self.s, self.plant, "setpoint", "sampling it before the run", value, len(t), f"{f} value")
            arrays[f] = values[:, 0] if self.plant.n == 1 else values  # one joint: a one-joint setpoint, as the scenario's
        return setpoint_mod.Samples(t=t, **arrays)


def _joint_moves(s: Scenario, plant: plant_mod.Plant) -> tuple[list, list[float]]:
    """The joint-space moves of a scenario (point to point, back and forth, or a sequence of targets) and the pause after each."""
    from ..plant.robot import per_joint, used_limits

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
    if tr.kind in ("cosine", "file"):  # every joint its own column: the cosine from its home position, the file's absolute positions
        each = setpoint_mod.build(s, plant.joints)
        if tr.kind == "cosine":
            home = plant.home[list(plant.qpos)]
            each = setpoint_mod.JointSpace(tuple(_Offset(c, float(h)) if h else c for c, h in zip(each.joints, home)), end=each.end)
        return each, 0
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
        gains = {k: np.array(per_channel(s, plant, f"feedforward.{k}")) for k in ("kfa", "kfv", "kfc", "kfj", "kfs")}
        return feedforward.static_terms(at(), gains), ref.position, ref.velocity
    if not plant.lumped:  # mode model on any MJCF: MuJoCo's inverse dynamics of the design model
        from ..plant import robot

        x = at()
        ident, coulomb = robot.inverse_dynamics_parts(plant, x.position, x.velocity, x.acceleration)
        return {"ff_inverse": ident, "ff_coulomb": coulomb}, ref.position, ref.velocity
    one = sp.joints[0]
    if ff.mode == "model":
        design = inverse.continuous(s, plant.params, plant.two_mass, one, t, ahead)
    else:
        design, _ = inverse.sampled(s, plant.params, plant.two_mass, one, t)
    return {k: col(v) for k, v in design.parts.items()}, col(design.reference), col(design.reference_velocity)


def plan(s: Scenario, plant: plant_mod.Plant, learned: np.ndarray | None = None, feedforward_fn: Callable | None = None,
          setpoint: Any = None) -> Plan:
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
        from ..plant import robot

        tip = robot.tool_positions(plant.design, plant.home, plant.qpos, ref.position, plant.tool)
    if not plant.lumped and ff.mode == "model":
        from ..plant import robot

        rest = plant.home[list(plant.qpos)][None, :]
        hold = sum(robot.inverse_dynamics_parts(plant, rest, np.zeros_like(rest), np.zeros_like(rest)))[0]
    return Plan(t, ref, reference, reference_velocity, parts, feedforward.total(parts), _phase(ref, lead), imps, dist, tip, hold)


def design_notes(s: Scenario, plant: plant_mod.Plant) -> tuple[str, ...]:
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


def safe_plan(s: Scenario, plant: plant_mod.Plant, *args) -> Plan:
    """The plan, or one line saying what could not be computed: non-finite setpoints or designs are bad input, not runs."""
    from ..sim.usercode import UserCodeError

    try:
        with np.errstate(all="ignore"):
            out = plan(s, plant, *args)
    except linear.NotLinearisable as exc:
        raise InputError(s.source, "plant", f"{exc}: the shaper's default mode and model-based designs need it") from None
    except inverse.DesignError as exc:
        raise InputError(s.source, "feedforward.mode", str(exc)) from None
    except (np.linalg.LinAlgError, OverflowError, ZeroDivisionError) as exc:
        raise InputError(s.source, "feedforward" if s.feedforward.mode != "gains" else "plant",
                         f"the design cannot be computed for these parameters ({type(exc).__name__}: {' '.join(str(exc).split())})") from None
    except UserCodeError:
        raise
    for key, values in (("trajectory", out.ref.position), ("trajectory", out.ref.velocity), ("trajectory", out.ref.acceleration),
                        ("feedforward", out.ff), ("feedforward", out.reference)):
        bad = np.flatnonzero(~np.all(np.isfinite(values), axis=1))
        if len(bad):
            raise InputError(s.source, key, f"not finite at t = {out.t[bad[0]]:g} s: the values are beyond what a double holds")
    return out
