"""Plants with several actuated joints (robots): the MJCF model, its kinematics and inverse dynamics.

A model with more than one actuator is a robot: every actuator is a plain
motor on its own hinge or slide joint, and the joints are named after the
model's joints, in the model's actuator order. Hinge joints are in rad and
N m, slide joints in m and N. A site named ``tool`` (or, failing that, the
model's last site) is the tool point whose path the trace and the metrics
follow.

Three models of the same robot are built from one MJCF file:
- ``model``: the true plant, with the scenario's error motions applied to its
  geometry (the SCARA's ``plant.eps_*`` and ``plant.delta_*``, handbook ch. 10);
- ``design``: what the feedforward knows: the nominal geometry, masses and
  inertias scaled by ``1 + feedforward.model_error``; its Coulomb friction is
  left to the feedforward (by the sign of the setpoint velocity), not to
  MuJoCo's friction constraint, which inverse dynamics cannot evaluate;
- the design's geometry is also the nominal one through which the setpoint's
  joint positions become the commanded tool point.
"""

from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path

import mujoco
import numpy as np

from ..errors import InputError
from . import Channel, Plant, check_motor, model_path, physics_options, stiffen_friction
from ..scenario import PER_JOINT, Scenario, joint_values

#: The error motions of the SCARA (handbook Table 10.2), their unit and how they are applied.
ERROR_MOTIONS: dict[str, tuple[str, str]] = {
    "eps_z1": ("rad", "the first arm's frame turned about the shoulder's vertical axis"),
    "eps_z2": ("rad", "the second arm's frame turned about the elbow's vertical axis"),
    "eps_x3": ("rad", "the quill's frame tilted about x"),
    "eps_y3": ("rad", "the quill's frame tilted about y"),
    "delta_z3": ("m", "the quill's frame shifted along its axis"),
    "delta_l1": ("m", "the first arm longer by this (the second arm's frame moved along the first arm)"),
    "delta_l2": ("m", "the second arm longer by this (the quill's frame moved along the second arm)"),
}
#: The bodies the error motions act on (the scara model's).
_BODIES = {"eps_z1": "arm1", "eps_z2": "arm2", "eps_x3": "quill", "eps_y3": "quill", "delta_z3": "quill", "delta_l1": "arm2", "delta_l2": "quill"}

_NAME = re.compile(r"[A-Za-z][A-Za-z0-9_]*")


#: A robot is a plant like any other: N channels (`ffbench.plant.Plant`, kind "mjcf").
Robot = Plant


def joint_names(scenario: Scenario) -> tuple[str, ...]:
    """The actuated joints' names of a model with several actuators, in actuator order (() for one actuator or a model that cannot be read)."""
    path = model_path(scenario.plant.model, scenario.source)
    try:
        spec = mujoco.MjSpec.from_file(str(path))
    except Exception:
        return ()
    if len(spec.actuators) <= 1:
        return ()
    return tuple(a.target for a in spec.actuators)


def actuator_count(scenario: Scenario) -> int:
    """How many actuators the scenario's model has (0 if it cannot be read: the plant's build reports why)."""
    path = model_path(scenario.plant.model, scenario.source)
    try:
        return len(mujoco.MjSpec.from_file(str(path)).actuators)
    except Exception:
        return 0


def _apply_errors(spec: mujoco.MjSpec, errors: dict[str, float], src: str, path: Path) -> None:
    """The error motions, as changes of the bodies' frames (exact, not linearised)."""
    bodies = {}
    for key in errors:
        name = _BODIES[key]
        body = next((b for b in spec.bodies if b.name == name), None)
        if body is None:
            raise InputError(src, f"plant.{key}", f"{path}: no body {name!r}: the error motions are those of the scara model (bodies arm1, arm2, quill)")
        bodies[key] = body

    def turn(body, axis: np.ndarray, angle: float) -> None:
        q = np.zeros(4)
        mujoco.mju_axisAngle2Quat(q, axis, angle)
        out = np.zeros(4)
        mujoco.mju_mulQuat(out, np.asarray(body.quat, dtype=float), q)
        body.quat = out

    for key, value in errors.items():
        body = bodies[key]
        if key == "eps_z1" or key == "eps_z2":
            turn(body, np.array([0.0, 0.0, 1.0]), value)
        elif key == "eps_x3":
            turn(body, np.array([1.0, 0.0, 0.0]), value)
        elif key == "eps_y3":
            turn(body, np.array([0.0, 1.0, 0.0]), value)
        elif key == "delta_z3":
            body.pos = np.asarray(body.pos, dtype=float) + [0.0, 0.0, value]
        else:  # an arm's length: the next frame along the arm (its direction in the parent's frame)
            pos = np.asarray(body.pos, dtype=float)
            along = np.array([pos[0], pos[1], 0.0])
            norm = float(np.linalg.norm(along))
            body.pos = pos + (along / norm if norm else np.array([1.0, 0.0, 0.0])) * value


def _scale_masses(model: mujoco.MjModel, error, src: str) -> None:
    """The design's masses and inertias: every body's (as compiled, so also those its geoms give it) and the rotor
    inertia (armature) of the joints that move it, scaled by 1 + error (a number, or a table per body name)."""
    names = {model.body(b).name: b for b in range(1, model.nbody)}
    per_body = dict(error) if hasattr(error, "items") else None
    if per_body is not None:
        for name in per_body:
            if name not in names:
                raise InputError(src, "feedforward.model_error", f"no body {name!r} in the model (its bodies: {', '.join(sorted(names))})")
    for name, b in names.items():
        e = float(per_body.get(name, 0.0)) if per_body is not None else float(error)
        if e:
            model.body_mass[b] *= 1 + e
            model.body_inertia[b] *= 1 + e
            for dof in range(model.nv):
                if model.dof_bodyid[dof] == b:
                    model.dof_armature[dof] *= 1 + e
    mujoco.mj_setConst(model, mujoco.MjData(model))  # the constants derived from them (dof_M0, subtree masses)


def _compile(spec: mujoco.MjSpec, src: str, path: Path, friction: str = "soft") -> mujoco.MjModel:
    try:
        model = spec.compile()
    except Exception as exc:
        raise InputError(src, "plant.model", f"cannot compile {path}: {str(exc).strip().splitlines()[0]}") from None
    if friction == "stiff":
        stiffen_friction(model)
    return model


def build(scenario: Scenario) -> Robot:
    """Compile the robot of a scenario (true plant and design); `InputError` for what it cannot use."""
    s, src, p = scenario, scenario.source, scenario.plant
    path = model_path(p.model, src)
    for key in (f.name for f in dataclasses.fields(p)):
        if key != "model" and key not in ERROR_MOTIONS and getattr(p, key) is not None:
            raise InputError(src, f"plant.{key}", f"does not apply to a model with several joints; edit the MJCF (its keys here: {', '.join(ERROR_MOTIONS)})")
    errors = {k: float(getattr(p, k)) for k in ERROR_MOTIONS if getattr(p, k) is not None and getattr(p, k) != 0.0}

    def load() -> mujoco.MjSpec:
        try:
            spec = mujoco.MjSpec.from_file(str(path))
        except Exception as exc:
            raise InputError(src, "plant.model", f"cannot load {path}: {str(exc).strip().splitlines()[0]}") from None
        physics_options(spec, s)
        return spec

    true_spec = load()
    _apply_errors(true_spec, errors, src, path)
    model = _compile(true_spec, src, path, s.physics.friction)
    design = _compile(load(), src, path, s.physics.friction)
    if s.feedforward.mode == "model":
        _scale_masses(design, s.feedforward.model_error, src)

    channels, home = channels_of(model, src, path)
    tool = None
    if model.nsite:
        named = [i for i in range(model.nsite) if model.site(i).name == "tool"]
        tool = named[0] if named else model.nsite - 1
    robot = Plant(model=model, kind="mjcf", params=p, channels=channels, home=home, design=design, tool=tool,
                  coulomb=np.array([design.dof_frictionloss[c.dof_a] for c in channels]), errors=errors)
    _check_lists(s, robot)
    return robot


def channels_of(model: mujoco.MjModel, src: str, path: Path) -> tuple[tuple[Channel, ...], np.ndarray]:
    """The channels of a model (one per <motor>, in actuator order) and its start pose; `InputError` for what ffbench cannot drive."""
    channels: list[Channel] = []
    hinge, slide = int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)
    if model.nu == 0:
        raise InputError(src, "plant.model", f"{path}: no actuator: ffbench drives a model through <motor> actuators on its joints")
    for i in range(model.nu):
        jid = int(model.actuator_trnid[i, 0])
        jtype = int(model.jnt_type[jid]) if model.actuator_trntype[i] == mujoco.mjtTrn.mjTRN_JOINT else None
        if jtype is not None and jtype not in (hinge, slide):  # before the gear: a ball or free joint's gear has 6 entries
            raise InputError(src, "plant.model", f"{path}: actuator {model.actuator(i).name or i!r} drives a {'free' if jtype == 0 else 'ball'} joint; ffbench drives hinge and slide joints")
        check_motor(model, i, path, src)  # a plain motor on a joint (so jtype is a hinge's or a slide's from here on)
        name = model.joint(jid).name
        if not name or not _NAME.fullmatch(name):
            raise InputError(src, "plant.model", f"{path}: the joint of actuator {i} needs a name of letters, digits and '_' (it names trace columns and metrics), got {name!r}")
        if name in (c.name for c in channels):
            raise InputError(src, "plant.model", f"{path}: two actuators drive joint {name!r}")
        adr, dof = int(model.jnt_qposadr[jid]), int(model.jnt_dofadr[jid])
        channels.append(Channel(name, "rad" if jtype == hinge else "m", i, adr, dof, adr, dof))
    key = next((k for k in range(model.nkey) if model.key(k).name == "home"), None)
    home = np.array(model.key_qpos[key] if key is not None else model.qpos0, dtype=float)
    for c in channels:  # the start pose within each limited joint's range
        jid = int(model.actuator_trnid[c.actuator, 0])
        lo, hi = model.jnt_range[jid]
        if model.jnt_limited[jid] and not lo <= home[c.qpos_a] <= hi:
            raise InputError(src, "plant.model", f"{path}: the start pose puts joint {c.name} at {home[c.qpos_a]:g} {c.unit}, outside its range [{lo:g}, {hi:g}]")
    return tuple(channels), home


#: Per-joint keys whose unit does not depend on the joint's (seconds, hertz, a ratio): a scalar serves joints of mixed units.
_SAME_UNIT = ("controller.delay", "shaper.frequency", "shaper.damping", "trajectory.frequency")


def per_joint(s: Scenario, robot: Robot, key: str, shown: str | None = None) -> np.ndarray:
    """A per-joint key's values, one per joint: its list, or a scalar for every joint (refused across units).

    `shown` names the key in messages (a move's: trajectory.moves[0].target); default `key`.
    """
    section, name = key.split(".")
    where = shown or key
    value = getattr(getattr(s, section), name)
    values = joint_values(value)
    if len(values) == 1 and robot.n > 1:
        if name == "target":
            raise InputError(s.source, where, f"expected {robot.n} joint positions ({', '.join(robot.joints)}), got one")
        # A limit the user left out takes its default, the same number in every joint's unit; one value the user gives
        # for joints of different units is refused (it cannot mean the same for a hinge and a slide), as are left-out gains.
        default = next((f.default for f in dataclasses.fields(getattr(s, section)) if f.name == name), None)
        if len(set(robot.units)) > 1 and values[0] not in (0.0, math.inf) and key not in _SAME_UNIT and not (value == default and section == "trajectory"):
            if value == default and shown is None:
                raise InputError(s.source, where, f"not given, and its default ({default:g}) cannot serve joints of mixed units ({_joint_list(robot)}): "
                                                  f"give a list of {robot.n}, one per joint")
            raise InputError(s.source, where, f"one value for joints of mixed units ({_joint_list(robot)}): give a list of {robot.n}, one per joint")
        values = values * robot.n
    if len(values) != robot.n:
        raise InputError(s.source, where, f"{len(values)} values for {robot.n} joints ({', '.join(robot.joints)}): give one per joint, in this order")
    return np.array(values, dtype=float)


def used_limits(order: int) -> tuple[str, ...]:
    """The trajectory keys a move of this order uses (the others may stay at their defaults)."""
    return ("trajectory.target",) + tuple(f"trajectory.{k}" for k in ("max_velocity", "max_acceleration", "max_jerk", "max_snap")[: max(order, 0)])


def _joint_list(robot: Robot) -> str:
    return ", ".join(f"{j} [{u}]" for j, u in zip(robot.joints, robot.units))


def _check_lists(s: Scenario, robot: Robot) -> None:
    """Every per-joint key has one value per joint, and what needs a lumped model or one joint is refused by name."""
    from . import require_lumped

    tr = s.trajectory
    one = robot.n == 1 and tr.target is None and not any("target" in m for m in (tr.moves or ()))  # one joint moved as a one-joint plant is
    if not one and tr.kind == "point_to_point" and tr.target is None and tr.order is not None:
        raise InputError(s.source, "trajectory.target", f"a model with several joints moves in joint space: give target = [...], one position per joint ({_joint_list(robot)})")
    used = {"file": (), "cosine": ("trajectory.amplitude", "trajectory.frequency")}.get(tr.kind, used_limits(tr.order))  # a CSV uses no limit
    for key in PER_JOINT:
        if key.startswith("trajectory.") and key not in used:
            continue
        section, name = key.split(".")
        if getattr(getattr(s, section), name) is None:
            continue
        per_joint(s, robot, key)
    if not one:
        if tr.distance != 1.0:
            raise InputError(s.source, "trajectory.distance", f"is for one joint; a model with several joints moves to trajectory.target = [...] ({_joint_list(robot)})")
        if tr.kind == "sequence" and tr.target is not None:
            raise InputError(s.source, "trajectory.target", 'with kind = "sequence" each [[trajectory.moves]] gives its own target')
        if tr.kind == "sequence" and tr.back_and_forth:
            raise InputError(s.source, "trajectory.back_and_forth", 'not with kind = "sequence": make the way back a move of its own')
    if s.controller.measure != "a":
        raise InputError(s.source, "controller.measure", f"'b' feeds back a load joint behind a spring: this model's channels ({_joint_list(robot)}) have none")
    if s.feedforward.mode == "sampled":
        require_lumped(robot, 'feedforward.mode = "sampled"', s.source, "feedforward.mode")
    for i, dist in enumerate(s.disturbance):
        if dist.on not in ("a",) + robot.joints:
            raise InputError(s.source, f"disturbance[{i}].on", f"{dist.on!r} is not a joint of this model: one of {', '.join(robot.joints)} (or 'a', the first)")
    ff = s.feedforward
    if ff.mode == "gains" and ff.model_error not in (0, 0.0):
        raise InputError(s.source, "feedforward.model_error", 'only for mode = "model"')


# -- kinematics and inverse dynamics ------------------------------------------


def _rows(base: np.ndarray, columns: list[int], values: np.ndarray) -> np.ndarray:
    """Whole-vector rows (ticks, len(base)): `base` with `columns` set from `values` (ticks, len(columns))."""
    out = np.repeat(np.asarray(base, dtype=float)[None, :], len(values), axis=0)
    out[:, columns] = values
    return out


def tool_positions(model: mujoco.MjModel, home: np.ndarray, qpos_adr: tuple[int, ...], q: np.ndarray, site: int,
                   full: np.ndarray | None = None) -> np.ndarray:
    """The tool site's world position at each row of joint positions `q` (n, joints): MuJoCo's forward kinematics.

    `full` gives the whole qpos at each row instead (for models with joints that are not actuated).
    """
    d = mujoco.MjData(model)
    Q = np.ascontiguousarray(full if full is not None else _rows(home, list(qpos_adr), q))
    out = np.empty((len(Q), 3))
    qpos, xpos, kinematics = d.qpos, d.site_xpos[site], mujoco.mj_kinematics
    for k in range(len(Q)):
        qpos[:] = Q[k]
        kinematics(model, d)
        out[k] = xpos
    return out


def inverse_dynamics_parts(robot: Robot, position: np.ndarray, velocity: np.ndarray, acceleration: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The joint forces that make the design model follow the setpoint: `mj_inverse` at each tick, and Coulomb by sign(v).

    Args:
        position, velocity, acceleration: (ticks, joints) of the setpoint.

    Returns:
        (rigid, coulomb), each (ticks, joints) [N m or N]: inertia with its coupling, Coriolis and
        centrifugal terms, gravity and joint damping (MuJoCo's inverse dynamics of
        the design model with its friction constraint disabled); and each joint's
        Coulomb level times the sign of its setpoint velocity. Joints that are
        not actuated are at their home position and at rest in the design.
    """
    m = robot.design
    d = mujoco.MjData(m)
    saved = m.opt.disableflags
    m.opt.disableflags = saved | mujoco.mjtDisableBit.mjDSBL_FRICTIONLOSS
    dof = list(robot.dof)
    Q = _rows(robot.home, list(robot.qpos), position)
    V = _rows(np.zeros(m.nv), dof, velocity)
    A = _rows(np.zeros(m.nv), dof, acceleration)
    out = np.empty((len(position), m.nv))
    qpos, qvel, qacc, qfrc, inverse = d.qpos, d.qvel, d.qacc, d.qfrc_inverse, mujoco.mj_inverse
    try:
        for k in range(len(position)):
            qpos[:] = Q[k]
            qvel[:] = V[k]
            qacc[:] = A[k]
            inverse(m, d)
            out[k] = qfrc
    finally:
        m.opt.disableflags = saved
    return out[:, dof], robot.coulomb * np.sign(velocity)


def error_motion_jacobian(scenario: Scenario, q: np.ndarray, keys=tuple(ERROR_MOTIONS), h: float = 1e-6) -> dict[str, np.ndarray]:
    """d(tool point)/d(error motion) at joint positions `q`: central differences of MuJoCo's kinematics of the perturbed geometry.

    Each error motion changes the model's geometry through MjSpec (as the
    true plant's are applied), so this is the first-order propagation of the
    handbook's chapter 10 computed from the model itself.
    """
    out = {}
    for key in keys:
        tips = []
        for sign in (1.0, -1.0):
            value = (getattr(scenario.plant, key) or 0.0) + sign * h
            r = build(scenario.replace(plant=dataclasses.replace(scenario.plant, **{key: value})))
            tips.append(tool_positions(r.model, r.home, r.qpos, q[None, :], r.tool)[0])
        out[key] = (tips[0] - tips[1]) / (2 * h)
    return out


# -- drawing ----------------------------------------------------------------------


def shapes(model: mujoco.MjModel) -> list[tuple[str, str, list[float], tuple[int, int, int]]]:
    """The model's visible geoms as (name, kind, size, colour): kind "box" (half sizes), "cylinder" (radius, half length),
    "sphere" (radius) or "capsule" (radius, half length); planes and meshes are left out."""
    kinds = {int(mujoco.mjtGeom.mjGEOM_BOX): "box", int(mujoco.mjtGeom.mjGEOM_CYLINDER): "cylinder",
             int(mujoco.mjtGeom.mjGEOM_SPHERE): "sphere", int(mujoco.mjtGeom.mjGEOM_CAPSULE): "capsule",
             int(mujoco.mjtGeom.mjGEOM_ELLIPSOID): "sphere"}
    out = []
    for g in range(model.ngeom):
        kind = kinds.get(int(model.geom_type[g]))
        if kind is None or model.geom_rgba[g, 3] == 0:
            continue
        name = model.geom(g).name or f"geom{g}"
        color = tuple(int(round(255 * c)) for c in model.geom_rgba[g, :3])
        out.append((re.sub(r"[^\w-]", "_", name), kind, [float(x) for x in model.geom_size[g]], color, g))
    return out


def geom_poses(model: mujoco.MjModel, home: np.ndarray, qpos_adr, x: np.ndarray, geoms: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """World positions (frames, geoms, 3) and quaternions (frames, geoms, 4; x y z w as rerun takes them) of the geoms
    with the joints at `qpos_adr` at positions `x` (frames, joints), the rest of qpos at `home`."""
    d = mujoco.MjData(model)
    Q = _rows(home, list(qpos_adr), x)
    pos = np.empty((len(Q), len(geoms), 3))
    quat = np.empty((len(Q), len(geoms), 4))
    q = np.empty(4)
    for k in range(len(Q)):
        d.qpos[:] = Q[k]
        mujoco.mj_kinematics(model, d)
        for i, g in enumerate(geoms):
            pos[k, i] = d.geom_xpos[g]
            mujoco.mju_mat2Quat(q, d.geom_xmat[g])
            quat[k, i] = (q[1], q[2], q[3], q[0])
    return pos, quat


# -- the tool-point error budget (handbook ch. 10) ---------------------------------


def end_pose(scenario: Scenario) -> np.ndarray:
    """The joint positions where the scenario's setpoint ends."""
    tr = scenario.trajectory
    if tr.kind == "sequence":
        from ..scenario import move_trajectories

        return np.array(move_trajectories(scenario)[-1].target, dtype=float)
    if tr.back_and_forth:
        r = build(scenario)
        return r.home[list(r.qpos)]
    return np.array(joint_values(tr.target), dtype=float)


def tool_point(scenario: Scenario, q: np.ndarray) -> np.ndarray:
    """The true plant's tool point at joint positions q, its error motions applied exactly (MuJoCo's kinematics)."""
    r = build(scenario)
    return tool_positions(r.model, r.home, r.qpos, q[None, :], r.tool)[0]


def first_order(scenario: Scenario, sigmas: dict[str, float], samples: list[dict[str, float]] = ()) -> dict:
    """The first-order budget of the static tool-point error at the end pose, and the exact Monte Carlo of the same.

    Args:
        scenario: the nominal scenario.
        sigmas: the standard deviation of each varied error motion.
        samples: drawn error-motion values (each a dict of the varied ones), for the exact check.

    Returns:
        {"pose": q, "motions": {name: {"sensitivity": |d tip / d e| [m per unit], "sigma", "contribution": sensitivity * sigma [m]}},
        "rss": root-sum-square of the contributions [m] (the rms of the error's length, to first order),
        "monte_carlo_rms": rms over the samples of the exact tool-point displacement [m] (None without samples)}
    """
    q = end_pose(scenario)
    jac = error_motion_jacobian(scenario, q, tuple(sigmas))
    motions = {k: {"sensitivity": float(np.linalg.norm(jac[k])), "sigma": float(sigmas[k]),
                   "contribution": float(np.linalg.norm(jac[k]) * sigmas[k])} for k in sigmas}
    rss = math.sqrt(sum(m["contribution"] ** 2 for m in motions.values()))
    mc = None
    if samples:
        nominal = tool_point(scenario, q)
        d2 = []
        for values in samples:
            moved = tool_point(scenario.replace(plant=dataclasses.replace(scenario.plant, **{k: float(v) for k, v in values.items()})), q)
            d2.append(float(np.sum((moved - nominal) ** 2)))
        mc = math.sqrt(float(np.mean(d2)))
    return {"pose": [float(x) for x in q], "motions": motions, "rss": rss, "monte_carlo_rms": mc}
