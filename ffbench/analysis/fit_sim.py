"""The plant a fit simulates: a shipped plant's scenario, or an MJCF's joints, run by MuJoCo over the log's forces."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Sequence

import numpy as np

from ..errors import InputError
from .fit_log import Log, PLANTS, _slope, two_body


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

    def joint_units(self) -> dict[str, str]:
        """Each joint's unit, m or rad (a lumped plant: one, its motor's, under the name "")."""
        return {"": self.units(self.model(np.ones(len(self.keys))))[0]}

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

    def joint_units(self) -> dict[str, str]:
        return dict(zip(self.joints, self.units(self.base)))


def mjcf_scenario(model: str | Path, rate: float, n: int, source: str = "<fit>", **physics):
    """A minimal scenario on an MJCF file of n channels (the engine's checks of its actuators, the physics at `rate`)."""
    from ..scenario import from_dict

    move = {k: [1.0] * n for k in ("target", "max_velocity", "max_acceleration", "max_jerk")} if n > 1 else {}
    ctrl = {"kp": [1.0] * n, "kv": [1.0] * n} if n > 1 else {}
    return from_dict({"duration": 1.0, "plant": {"model": str(model)}, "physics": physics, "controller": {"rate": rate, **ctrl}, "trajectory": move},
                     source=source, default_name="fit")
