"""The identification experiment for `ffbench fit`: what a machine should play so that its log determines the plant.

A slow move back and forth (motion in both directions and through zero velocity: Coulomb and viscous friction)
plus a periodic multisine on the force (random phases, flat spectrum) from 0.5 Hz up to well beyond the
loop's bandwidth and the plant's modes (the mass, the spring). The plan is a CSV at the control rate:
columns t, setpoint (the position the loop tracks) and excitation (the force added to the controller's
output); `# key = value` lines give the rate, the units and the excitation's band and rms. The machine's
log of the experiment adds force (the controller's output with the excitation, before any delay) and
position (and position_b), which is the format `ffbench fit` reads.
"""

from __future__ import annotations

import math

import numpy as np

from ..scenario import Scenario


def _channels(s: Scenario, p) -> dict[str, np.ndarray]:
    """Per channel: the move's distance, velocity and acceleration limits, the moving mass (inertia), the Coulomb
    level and the position gain. A lumped plant's mass is all its bodies' (what its loop moves at low frequency);
    an MJCF's the inertia each joint sees with the others free, 1 / (M^-1)_jj at the start pose."""
    from ..plant.robot import per_joint

    tr = s.trajectory
    if p.lumped:
        pp = p.params.generic()
        mass = np.array([sum(v for k, v in vars(pp).items() if k in ("mass", "mass_a", "mass_b") and v)])
        coulomb = np.array([pp.coulomb or 0.0])
    else:
        import mujoco

        d = mujoco.MjData(p.model)
        d.qpos[:] = p.home
        mujoco.mj_forward(p.model, d)
        full = np.zeros((p.model.nv, p.model.nv))
        mujoco.mj_fullM(p.model, d, full)
        mass = 1.0 / np.diag(np.linalg.inv(full))[[c.dof_a for c in p.channels]]
        coulomb = np.asarray(p.coulomb, dtype=float)
    if tr.target is None:
        distance = np.full(p.n, tr.distance)
    else:
        distance = per_joint(s, p, "trajectory.target") - p.home[[c.qpos_a for c in p.channels]]
    key = (lambda k: per_joint(s, p, k)) if p.n > 1 else (lambda k: np.array([float(np.ravel(getattr(getattr(s, k.split(".")[0]), k.split(".")[1]))[0])]))
    return {"distance": distance, "vmax": key("trajectory.max_velocity"), "amax": key("trajectory.max_acceleration"),
            "mass": mass, "coulomb": coulomb, "kp": key("controller.kp")}


def band(s: Scenario, p=None) -> tuple[float, float]:
    """The excited band [Hz]: 0.5 Hz up to 5x the loop's bandwidth (the fastest channel's) and 2x the plant's fastest mode, at most a quarter of the rate."""
    from ..plant import linear
    from .. import plant as plant_mod

    p = p or plant_mod.build(s)
    ch = _channels(s, p)
    loop = float(np.max(np.sqrt(np.maximum(ch["kp"], 1e-12) / np.maximum(ch["mass"], 1e-12)))) / (2 * math.pi)
    try:
        modes = [m.frequency for m in linear.plant_modes(p) if not m.real]
    except linear.NotLinearisable:
        modes = []
    high = max(5 * loop, 2 * max(modes, default=0.0), 10.0)
    return 0.5, min(high, s.controller.rate / 4)


#: The multisine's period [s]: its lines are 1 / LINES_PERIOD apart, and an experiment holds at least one period.
LINES_PERIOD = 2.0


def plan(s: Scenario, duration: float = 20.0, rms: float | None = None, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """t, setpoint, excitation and the plan's keys for scenario `s` (its rate, distance and velocity limit).

    A plant of several channels gets a setpoint and an excitation per channel, (n, channels), each channel's
    multisine with its own phases (uncorrelated: every joint's response to every force is separable); the keys
    then give each channel's value, comma-separated.
    """
    from .. import plant as plant_mod

    from ..errors import InputError, check_seed, check_span

    rate = s.controller.rate
    check_span("--duration", duration, rate, "the experiment")
    if duration < LINES_PERIOD:  # 1e-9 s wrote a plan of one row, which ffbench fit refuses
        raise InputError("--duration", f"{duration:g}", f"must be at least {LINES_PERIOD:g} s: one period of the multisine (its lines are {1 / LINES_PERIOD:g} Hz apart)")
    check_seed("--seed", seed)
    p = plant_mod.build(s)
    n = int(round(duration * rate)) + 1
    t = np.arange(n) / rate
    ch = _channels(s, p)
    period = np.maximum(math.pi * np.abs(ch["distance"]) / ch["vmax"], 2.0)  # 1 - cos reaches vmax at its middle
    setpoint = 0.5 * ch["distance"] * (1 - np.cos(2 * np.pi * t[:, None] / period))
    if p.n > 1:  # a file setpoint of several joints holds absolute positions; one joint's is from its home (`ffbench.plan`)
        setpoint += p.home[[c.qpos_a for c in p.channels]]
    lo, hi = band(s, p)
    # enough to move the plant's mass at the move's acceleration, and above the friction level
    rms_ = np.full(p.n, rms) if rms is not None else np.maximum(np.maximum(2 * ch["coulomb"], ch["mass"] * ch["amax"]), 1e-3)
    rng = np.random.default_rng(seed)
    f = np.arange(math.ceil(lo * LINES_PERIOD), math.floor(hi * LINES_PERIOD) + 1) / LINES_PERIOD
    u = np.zeros((n, p.n))
    for j in range(p.n):
        phases = rng.uniform(0, 2 * np.pi, len(f))
        for fi, ph in zip(f, phases):
            u[:, j] += np.sin(2 * np.pi * fi * t + ph)
        with np.errstate(over="ignore", invalid="ignore"):  # an rms near the largest double: refused below, in one line
            u[:, j] *= rms_[j] / np.sqrt(np.mean(u[:, j] ** 2))
    if not np.all(np.isfinite(u)):
        raise InputError("--amplitude", f"{rms:g}", "too large: the excitation's forces are not finite (beyond the largest double)")
    from ..sim.loop import MAX_FORCE

    if np.max(np.abs(u)) >= MAX_FORCE:  # a plan no simulation (nor ffbench fit, on its log) takes
        raise InputError("--amplitude", f"{rms:g}", f"too large: the excitation's peak force {np.max(np.abs(u)):.3g} is beyond MuJoCo's limit of {MAX_FORCE:g}")
    units = p.units if not p.lumped else ("rad" if plant_mod.is_rotary(s) else "m",)  # the plant's own joints decide (hinge, two_inertia, a user's MJCF)
    each = (lambda vals, fmt: fmt(vals[0])) if p.n == 1 else (lambda vals, fmt: ", ".join(f"{c.name} {fmt(v)}" for c, v in zip(p.channels, vals)))
    keys = {"rate": f"{rate:g}", "units": each(units, str), "band": f"{lo:g} .. {hi:g} Hz", "excitation_rms": each(rms_, lambda v: f"{v:.6g}"),
            "move_period": each(period, lambda v: f"{v:.6g} s")}
    if p.n > 1:
        keys["joints"] = ", ".join(p.joints)
        return t, setpoint, u, keys
    return t, setpoint[:, 0], u[:, 0], keys


def csv_text(t: np.ndarray, setpoint: np.ndarray, excitation: np.ndarray, keys: dict) -> str:
    """The plan as CSV: t, setpoint, excitation; for several channels setpoint_<joint>, excitation_<joint> (`keys["joints"]`)."""
    if setpoint.ndim == 1:
        header, data = "t,setpoint,excitation", np.column_stack([t, setpoint, excitation])
    else:
        joints = [j.strip() for j in keys["joints"].split(",")]
        header = ",".join(["t"] + [f"setpoint_{j}" for j in joints] + [f"excitation_{j}" for j in joints])
        data = np.column_stack([t, setpoint, excitation])
    lines = [f"# {k} = {v}" for k, v in keys.items()] + [header]
    lines += [",".join(f"{v:.9g}" for v in row) for row in data]
    return "\n".join(lines) + "\n"
