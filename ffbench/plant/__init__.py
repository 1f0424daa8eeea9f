"""Plants: an MJCF model with the scenario's parameters applied through `mujoco.MjSpec`.

A model is recognised by its element names (see models/README.md):
- sliding mass: slide joint ``slide`` with an actuator on it, its body the mass;
- two mass: slide joints ``slide_a`` (actuated, friction to the ground) and
  ``slide_b``, joined by the fixed tendon ``spring``;
- rotary inertia: hinge joint ``hinge`` with an actuator on it, its body the inertia;
- two inertia: hinge joints ``hinge_a`` (actuated, friction to the ground) and
  ``hinge_b`` about a common axis, joined by the fixed tendon ``shaft``.

The rotary plants are the linear ones with an angle for the position, a torque
for the force and an inertia for the mass (`Plant.rotary`; their parameters
under the linear names: `ffbench.scenario.Plant.generic`).
"""

from __future__ import annotations

import contextlib
import dataclasses
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from ..errors import InputError
from ..scenario import Plant as PlantParams, Scenario

from ..resources import MODELS_DIR
BUILTIN = ("sliding_mass", "two_mass", "hinge", "two_inertia", "scara")

SLIDING_KEYS = ("mass", "viscous", "coulomb")
TWO_MASS_KEYS = ("mass_a", "mass_b", "viscous", "coulomb", "stiffness", "damping")
ROTARY_KEYS = ("inertia", "viscous", "coulomb")
TWO_INERTIA_KEYS = ("inertia_a", "inertia_b", "viscous", "coulomb", "stiffness", "damping")

#: kind -> (joint of A, joint of B or None, the tendon joining them or None, joint type, the [plant] keys).
KINDS = {
    "sliding_mass": ("slide", None, None, "slide", SLIDING_KEYS),
    "two_mass": ("slide_a", "slide_b", "spring", "slide", TWO_MASS_KEYS),
    "rotary_inertia": ("hinge", None, None, "hinge", ROTARY_KEYS),
    "two_inertia": ("hinge_a", "hinge_b", "shaft", "hinge", TWO_INERTIA_KEYS),
}


@dataclass(frozen=True)
class Channel:
    """One actuated joint of a plant: what the loop drives and what it feeds back.

    Attributes:
        name: the driven joint's name (it names the trace columns and metrics of a plant with several).
        unit: its position unit, "m" (slide) or "rad" (hinge).
        actuator: the actuator's index.
        qpos_a, dof_a: qpos and dof address of the driven joint A.
        qpos_b, dof_b: those of the load joint B behind a spring, fed back with ``controller.measure = "b"``
            (A's own for a channel without a load).
    """

    name: str
    unit: str
    actuator: int
    qpos_a: int
    dof_a: int
    qpos_b: int
    dof_b: int

    @property
    def force_unit(self) -> str:
        return "N m" if self.unit == "rad" else "N"


@dataclass(frozen=True)
class Plant:
    """A compiled plant of N channels (one joint is N = 1) and the ids the loop needs, resolved once.

    Attributes:
        model: the compiled MuJoCo model, the true plant (auto-reset disabled; a robot's error motions applied).
        kind: "sliding_mass", "two_mass", "rotary_inertia", "two_inertia" (`KINDS`: a lumped model whose
            linear parameters ffbench knows), or "mjcf" (any other model: a robot, a user's MJCF).
        params: the effective physical parameters (scenario values, else the file's).
        channels: the actuated joints, in actuator order.
        home: the start pose, the whole qpos (the model's "home" keyframe, else qpos0).
        design: the feedforward's model of an "mjcf" plant (nominal geometry, scaled masses; None for a lumped one).
        tool: the tool site's id (None: the model has none, or a lumped plant).
        coulomb: each channel's Coulomb level in the design [N or N m] (None for a lumped plant: `params.coulomb`).
        errors: the error motions applied to the true plant (name -> value).

    A rotary plant's inertia is its mass, its angle the position and its torque the force.
    """

    model: mujoco.MjModel
    kind: str
    params: PlantParams
    channels: tuple[Channel, ...]
    home: np.ndarray
    design: mujoco.MjModel | None = None
    tool: int | None = None
    coulomb: np.ndarray | None = None
    errors: dict = dataclasses.field(default_factory=dict)

    @property
    def n(self) -> int:
        """How many channels (actuated joints)."""
        return len(self.channels)

    @property
    def joints(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.channels)

    @property
    def units(self) -> tuple[str, ...]:
        return tuple(c.unit for c in self.channels)

    @property
    def actuators(self) -> tuple[int, ...]:
        return tuple(c.actuator for c in self.channels)

    @property
    def qpos(self) -> tuple[int, ...]:
        """Each channel's driven joint's qpos address."""
        return tuple(c.qpos_a for c in self.channels)

    @property
    def dof(self) -> tuple[int, ...]:
        return tuple(c.dof_a for c in self.channels)

    def force_unit(self, j: int) -> str:
        return self.channels[j].force_unit

    @property
    def lumped(self) -> bool:
        """Its linear parameters (mass, friction, stiffness) are known: what the sampled inverse and the two-body designs need (`CAPABILITIES`)."""
        return self.kind in KINDS

    # The one-channel queries of a lumped plant (its channel 0).
    @property
    def actuator(self) -> int:
        return self.channels[0].actuator

    @property
    def qpos_a(self) -> int:
        return self.channels[0].qpos_a

    @property
    def qvel_a(self) -> int:
        return self.channels[0].dof_a

    @property
    def qpos_b(self) -> int:
        return self.channels[0].qpos_b

    @property
    def qvel_b(self) -> int:
        return self.channels[0].dof_b

    @property
    def two_mass(self) -> bool:
        """Two bodies joined by a spring: two_mass, or its rotary twin two_inertia (everything downstream is the same)."""
        return self.kind in ("two_mass", "two_inertia")

    @property
    def rotary(self) -> bool:
        """Hinge joints: angles in rad, velocities in rad/s, torques in N m, inertias in kg m^2."""
        return all(u == "rad" for u in self.units)

    @property
    def keys(self) -> tuple[str, ...]:
        """The [plant] keys of its kind (() for an "mjcf" plant: its parameters are its MJCF's)."""
        return KINDS[self.kind][4] if self.kind in KINDS else ()


#: What needs a lumped model (`Plant.lumped`): feature -> why. Every refusal for an "mjcf" plant comes from here.
CAPABILITIES: dict[str, str] = {
    "feedforward.mode = \"sampled\"": "the sampled inverse and ZPETC invert the exact sampled transfer function of the lumped linear model",
}


def require_lumped(plant: "Plant", feature: str, source: str, key: str) -> None:
    """Refuse `feature` (a key of `CAPABILITIES`) on a plant without a lumped model, in one line with the reason."""
    if not plant.lumped:
        raise InputError(source, key, f"{feature} needs a lumped plant (sliding_mass, two_mass, hinge, two_inertia): {CAPABILITIES[feature]}; "
                         f"this model's joints: {', '.join(plant.joints)}")


def model_path(name: str, source: str = "<dict>") -> Path:
    """The MJCF file of a built-in model name or a path (relative to the scenario file)."""
    if name in BUILTIN:
        return MODELS_DIR / name / f"{name}.xml"
    path = Path(name)
    if not path.is_absolute() and source not in ("<dict>", ""):
        path = Path(source).parent / path
    if not path.is_file():
        raise InputError(source, "plant.model", f"unknown model {name!r}: not one of {', '.join(BUILTIN)} and no such file")
    return path


def is_rotary(s: Scenario) -> bool:
    """Whether a scenario's plant has hinge joints (rad, N m): from its inertia keys or a built-in model's name, else by compiling it."""
    if s.plant.rotary:
        return True
    if s.plant.model in BUILTIN:
        return s.plant.model in ("hinge", "two_inertia")
    return build(s).rotary


def _find(items, name: str):
    for item in items:
        if item.name == name:
            return item
    return None


@contextlib.contextmanager
def mujoco_warnings():
    """MuJoCo's warnings, collected (a list of one-line texts) instead of printed and written to MUJOCO_LOG.TXT."""
    messages: list[str] = []
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(lambda text: messages.append(" ".join(str(text).split())))
    try:
        yield messages
    finally:
        mujoco.set_mju_user_warning(previous)


def target_is_b(s: Scenario, two_mass: bool | None = None) -> bool:
    """Whether a scenario is about the load B: feedback on B, or a two-mass inverse (model, sampled) whose target is B.

    Args:
        s: the scenario.
        two_mass: whether its plant has two masses (default: from the model's name,
            or by compiling the model when it is a file of the user's).
    """
    ff = s.feedforward
    if s.controller.measure == "b":
        return True
    if ff.mode not in ("model", "sampled") or ff.target != "b":
        return False
    if two_mass is None:
        if s.plant.model in ("two_mass", "sliding_mass", "hinge", "two_inertia"):
            two_mass = s.plant.model in ("two_mass", "two_inertia")
        else:
            two_mass = build(s).two_mass
    return two_mass


def physics_options(spec: mujoco.MjSpec, s: Scenario) -> None:
    """The scenario's `[physics]` on a model's spec: step, integrator, the noslip solver that makes friction stick."""
    spec.option.timestep = s.timestep
    spec.option.integrator = getattr(mujoco.mjtIntegrator, f"mjINT_{s.physics.integrator.upper()}")
    spec.option.noslip_iterations = s.physics.noslip_iterations
    spec.option.noslip_tolerance = s.physics.noslip_tolerance
    # A blow-up must be reported, not silently reset to the initial state.
    spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_AUTORESET


def check_motor(model: mujoco.MjModel, i: int, path: Path, src: str) -> None:
    """Actuator i must be a plain motor on a joint, gear 1, unlimited, undelayed: its control is the force the trace reports."""
    name = model.actuator(i).name or f"#{i}"
    what = f"{path}: actuator {name!r}"
    if model.actuator_trntype[i] != mujoco.mjtTrn.mjTRN_JOINT:
        raise InputError(src, "plant.model", f"{what} does not act on a joint")
    if model.actuator_gear[i, 0] != 1.0:
        raise InputError(src, "plant.model", f"{what} has gear {model.actuator_gear[i, 0]:g}: the force would be gear times the command; use gear 1")
    if (model.actuator_dyntype[i] != mujoco.mjtDyn.mjDYN_NONE or model.actuator_gaintype[i] != mujoco.mjtGain.mjGAIN_FIXED
            or model.actuator_gainprm[i, 0] != 1.0 or model.actuator_biastype[i] != mujoco.mjtBias.mjBIAS_NONE):
        raise InputError(src, "plant.model", f"{what} is not a plain force actuator (a position, velocity or filtered actuator "
                         "adds feedback or dynamics of its own); use <motor> with gear 1")
    if model.actuator_ctrllimited[i] or model.actuator_forcelimited[i]:
        raise InputError(src, "plant.model", f"{what} limits its control or force (ctrlrange/forcerange clip it silently); "
                         "remove the range and use controller.force_limit, which the trace reports")
    jid = int(model.actuator_trnid[i, 0])
    if model.jnt_actfrclimited[jid]:
        lo, hi = model.jnt_actfrcrange[jid]
        raise InputError(src, "plant.model", f"{what}: its joint {model.joint(jid).name!r} limits the actuator force to [{lo:g}, {hi:g}] "
                         "(actuatorfrcrange clips it silently, so the trace would report forces MuJoCo does not apply); "
                         "remove it and use controller.force_limit, which the trace reports")
    if model.actuator_delay[i] > 0:
        raise InputError(src, "plant.model", f"{what} has a delay of its own; remove it and use controller.delay")


def stiffen_friction(model: mujoco.MjModel) -> None:
    """physics.friction = "stiff": every joint's friction constraint at solref (two timesteps, 1) and solimp 0.9999.

    MuJoCo's friction is a soft constraint: with the default solref (0.02 s) and solimp (0.9, 0.95) a slide of
    2 kg and 3 N of friction feels less than the full level below about 15 mm/s (measured: 2 N at 10 mm/s, 1 N
    at 5 mm/s), a viscous slope that an exact stick-slip machine does not have. Two timesteps (MuJoCo's
    shortest) and 0.9999 give the full level down to about 5 mm/s; stiction still holds (no creep).
    """
    model.dof_solref[:] = [2 * model.opt.timestep, 1.0]
    model.dof_solimp[:, :2] = 0.9999


def _check_one_joint(s: Scenario) -> None:
    """One joint: every per-joint key is one value (lists of several are for models with several actuators)."""
    from ..scenario import PER_JOINT, joint_values

    for key in PER_JOINT:
        section, name = key.split(".")
        value = getattr(getattr(s, section), name)
        if name == "target" and value is not None:
            raise InputError(s.source, key, "a joint-space target is for a model with several joints; one joint moves by trajectory.distance")
        if len(joint_values(value)) > 1:
            raise InputError(s.source, key, f"{len(value)} values, but the plant has one joint: give one value")
    from ..scenario import MODEL_PARAMETERS, _suggest

    error = s.feedforward.model_error
    if hasattr(error, "items"):
        for key in error:
            if key not in MODEL_PARAMETERS:
                raise InputError(s.source, "feedforward.model_error", f"unknown plant parameter {key!r}{_suggest(key, MODEL_PARAMETERS)}; one of {', '.join(MODEL_PARAMETERS)}")
    for move in s.trajectory.moves or ():
        if "target" in move:
            raise InputError(s.source, "trajectory.moves", "a move's target is for a model with several joints; one joint moves by distance")


def build(scenario: Scenario) -> Plant:
    """Compile the scenario's plant; raises `InputError` for a model it cannot use."""
    src, p = scenario.source, scenario.plant
    path = model_path(p.model, src)
    try:
        spec = mujoco.MjSpec.from_file(str(path))
    except Exception as exc:  # MuJoCo raises ValueError with the parser's message
        raise InputError(src, "plant.model", f"cannot load {path}: {str(exc).strip().splitlines()[0]}") from None

    kind = next((k for k in ("two_mass", "two_inertia", "sliding_mass", "rotary_inertia") if _find(spec.joints, KINDS[k][0]) is not None), None)
    if len(spec.actuators) != 1 or kind is None:  # no lumped model: any MJCF, each actuated joint a channel
        from . import robot

        return robot.build(scenario)
    name_a, name_b, name_tendon, joint_type, allowed = KINDS[kind]
    two = name_b is not None
    joint_a = _find(spec.joints, name_a)
    joint_b = _find(spec.joints, name_b) if two else joint_a
    tendon = _find(spec.tendons, name_tendon) if two else None
    if two and (joint_b is None or tendon is None):
        what = "two-mass" if kind == "two_mass" else "two-inertia"
        raise InputError(src, "plant.model", f"{path}: a {what} model needs joint {name_b!r} and tendon {name_tendon!r}")
    wanted = getattr(mujoco.mjtJoint, f"mjJNT_{joint_type.upper()}")
    for joint in (joint_a, joint_b):
        if joint.type != wanted:
            raise InputError(src, "plant.model", f"{path}: joint {joint.name!r} must be a {joint_type} joint")

    _check_one_joint(scenario)
    error = scenario.feedforward.model_error
    for key in (error if hasattr(error, "items") else ()):
        if key not in allowed:
            raise InputError(src, "feedforward.model_error", f"{key!r} is not a parameter of a {kind} plant (its parameters: {', '.join(allowed)})")
    for f in dataclasses.fields(PlantParams):
        if f.name != "model" and getattr(p, f.name) is not None and f.name not in allowed:
            raise InputError(src, f"plant.{f.name}", f"does not apply to a {kind} plant (its keys: {', '.join(allowed)})")
    if scenario.controller.measure == "b" and not two:
        raise InputError(src, "controller.measure", f"'b' needs a two_mass or two_inertia plant; a {kind} has one {'inertia' if joint_type == 'hinge' else 'mass'}")

    body_a = joint_a.parent
    body_b = joint_b.parent
    def set_mass(body, mass: float) -> None:
        body.explicitinertial = True  # a body without <inertial> would take its mass from geoms
        if not any(body.inertia):
            body.inertia = [1e-3, 1e-3, 1e-3]
        body.mass = mass

    def set_inertia(body, joint, inertia: float) -> None:
        # The inertia about the hinge axis is exactly `inertia`: the centre of mass on the axis (at the joint),
        # isotropic inertia there, no armature (the body's mass is kept: it does not act on a balanced hinge).
        body.explicitinertial = True
        body.ipos = joint.pos
        body.iquat = [1.0, 0.0, 0.0, 0.0]
        body.fullinertia = [float("nan")] + [0.0] * 5
        body.inertia = [inertia, inertia, inertia]
        if not body.mass > 0:
            body.mass = 1.0
        joint.armature = 0.0

    if p.viscous is not None:
        joint_a.damping[0] = p.viscous  # MuJoCo 4: damping is a polynomial, [0] the linear term
    if p.coulomb is not None:
        joint_a.frictionloss = p.coulomb
    if two:
        if p.mass_a is not None:
            set_mass(body_a, p.mass_a)
        if p.mass_b is not None:
            set_mass(body_b, p.mass_b)
        if p.inertia_a is not None:
            set_inertia(body_a, joint_a, p.inertia_a)
        if p.inertia_b is not None:
            set_inertia(body_b, joint_b, p.inertia_b)
        if p.stiffness is not None:
            tendon.stiffness[0] = p.stiffness
        if p.damping is not None:
            tendon.damping[0] = p.damping
    elif p.mass is not None:
        set_mass(body_a, p.mass)
    elif p.inertia is not None:
        set_inertia(body_a, joint_a, p.inertia)

    physics_options(spec, scenario)
    try:
        model = spec.compile()
    except Exception as exc:
        raise InputError(src, "plant.model", f"cannot compile {path}: {str(exc).strip().splitlines()[0]}") from None

    if scenario.physics.friction == "stiff":
        stiffen_friction(model)
    ja = model.joint(joint_a.name)
    jb = model.joint(joint_b.name)
    actuators = [i for i in range(model.nu) if model.actuator_trnid[i, 0] == ja.id]
    if not actuators:
        raise InputError(src, "plant.model", f"{path}: no actuator on joint {joint_a.name!r}")
    check_motor(model, actuators[0], path, src)
    body_ids = (model.jnt_bodyid[ja.id], model.jnt_bodyid[jb.id])
    if joint_type == "hinge":  # the inertia about the axis: the joint-space mass at rest, armature included
        inertias = {"inertia_a": float(model.dof_M0[ja.dofadr[0]]), "inertia_b": float(model.dof_M0[jb.dofadr[0]])} if two else {"inertia": float(model.dof_M0[ja.dofadr[0]])}
        masses = {}
    else:
        inertias = {}
        masses = {"mass_a": float(model.body_mass[body_ids[0]]), "mass_b": float(model.body_mass[body_ids[1]])} if two else {"mass": float(model.body_mass[body_ids[0]])}
    if two:
        ten = model.tendon(name_tendon).id
        params = dataclasses.replace(
            p,
            **masses,
            **inertias,
            viscous=float(model.dof_damping[ja.dofadr[0]]),
            coulomb=float(model.dof_frictionloss[ja.dofadr[0]]),
            stiffness=float(model.tendon_stiffness[ten]),
            damping=float(model.tendon_damping[ten]),
        )
    else:
        params = dataclasses.replace(
            p,
            **masses,
            **inertias,
            viscous=float(model.dof_damping[ja.dofadr[0]]),
            coulomb=float(model.dof_frictionloss[ja.dofadr[0]]),
        )
    unit = "rad" if joint_type == "hinge" else "m"
    channel = Channel(joint_a.name, unit, actuators[0], int(ja.qposadr[0]), int(ja.dofadr[0]), int(jb.qposadr[0]), int(jb.dofadr[0]))
    return Plant(model=model, kind=kind, params=params, channels=(channel,), home=np.array(model.qpos0, dtype=float))
