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


def band(s: Scenario) -> tuple[float, float]:
    """The excited band [Hz]: 0.5 Hz up to 5x the loop's bandwidth and 2x the plant's fastest mode, at most a quarter of the rate."""
    from . import linear
    from .. import plant as plant_mod

    p = plant_mod.build(s)
    mass = sum(v for k, v in vars(p.params.generic()).items() if k in ("mass", "mass_a", "mass_b") and v)
    loop = math.sqrt(max(s.controller.kp, 1e-12) / max(mass, 1e-12)) / (2 * math.pi)
    modes = [m.frequency for m in linear.plant_modes(p) if not m.real]
    high = max(5 * loop, 2 * max(modes, default=0.0), 10.0)
    return 0.5, min(high, s.controller.rate / 4)


def plan(s: Scenario, duration: float = 20.0, rms: float | None = None, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """t, setpoint, excitation and the plan's keys for scenario `s` (its rate, distance and velocity limit)."""
    rate = s.controller.rate
    n = int(round(duration * rate)) + 1
    t = np.arange(n) / rate
    distance, vmax = s.trajectory.distance, s.trajectory.max_velocity
    period = max(math.pi * abs(distance) / vmax, 2.0)  # 1 - cos reaches vmax at its middle
    setpoint = 0.5 * distance * (1 - np.cos(2 * np.pi * t / period))
    lo, hi = band(s)
    if rms is None:  # enough to move the plant's mass at the move's acceleration, and above the friction level
        from .. import plant as plant_mod

        pp = plant_mod.build(s).params.generic()
        mass = sum(v for k, v in vars(pp).items() if k in ("mass", "mass_a", "mass_b") and v)
        rms = max(2 * (pp.coulomb or 0.0), mass * s.trajectory.max_acceleration, 1e-3)
    rng = np.random.default_rng(seed)
    lines_period = 2.0
    f = np.arange(math.ceil(lo * lines_period), math.floor(hi * lines_period) + 1) / lines_period
    phases = rng.uniform(0, 2 * np.pi, len(f))
    u = np.zeros(n)
    for fi, ph in zip(f, phases):
        u += np.sin(2 * np.pi * fi * t + ph)
    u *= rms / np.sqrt(np.mean(u**2))
    from .. import plant as plant_mod

    unit = "rad" if plant_mod.is_rotary(s) else "m"  # the plant's own joints decide (hinge, two_inertia, a user's MJCF)
    keys = {"rate": f"{rate:g}", "units": unit, "band": f"{lo:g} .. {hi:g} Hz", "excitation_rms": f"{rms:.6g}", "move_period": f"{period:.6g} s"}
    return t, setpoint, u, keys


def csv_text(t: np.ndarray, setpoint: np.ndarray, excitation: np.ndarray, keys: dict) -> str:
    lines = [f"# {k} = {v}" for k, v in keys.items()] + ["t,setpoint,excitation"]
    lines += [f"{a:.9g},{b:.9g},{c:.9g}" for a, b, c in zip(t, setpoint, excitation)]
    return "\n".join(lines) + "\n"
