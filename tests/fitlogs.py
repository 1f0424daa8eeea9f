"""Machine logs from an independent simulator (not ffbench, not MuJoCo), for the fit's tests.

- The stage: m x'' = F - b x' - Fc sign(x'), with stick-slip, integrated exactly over each tick: between
  events the motion is the closed-form exponential solution; a velocity reaching zero is found exactly and the
  mass sticks there while |F| <= Fc.
- The two-mass drive: the linear plant (tests/reference.py `two_mass`) discretised exactly (ZOH, Van Loan).
- The loop: PD at `rate` on the quantised motor encoder (velocity by backward difference), plus a multisine
  on the force; the force is applied `delay` ticks after it is computed. The log is what the machine would
  record: the force before the delay, the quantised encoder(s).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from reference import two_mass, zoh


def multisine(n: int, rate: float, rms: float, f_lo: float, f_hi: float, period: float = 2.0, seed: int = 0) -> np.ndarray:
    """A periodic multisine, lines every 1/period Hz in [f_lo, f_hi], random (Schroeder-like) phases, scaled to `rms`."""
    rng = np.random.default_rng(seed)
    f = np.arange(math.ceil(f_lo * period), math.floor(f_hi * period) + 1) / period
    t = np.arange(n) / rate
    phases = rng.uniform(0, 2 * np.pi, len(f))
    u = np.sin(2 * np.pi * f[None, :] * t[:, None] + phases[None, :]).sum(axis=1)
    return u * rms / np.sqrt(np.mean(u**2))


def _stage_tick(x: float, v: float, u: float, m: float, b: float, fc: float, T: float) -> tuple[float, float]:
    """Advance the stick-slip stage exactly over one tick of constant force u."""
    tau = T
    while tau > 0:
        if v == 0.0:
            if abs(u) <= fc:
                return x, 0.0  # sticks for the rest of the tick
            s = math.copysign(1.0, u)
        else:
            s = math.copysign(1.0, v)
        a = (u - s * fc) / b  # the terminal velocity while moving in direction s
        r = b / m
        if s * a < 0:  # decelerating towards zero: when does it stop?
            t_stop = math.log((a - v) / a) / r
            if t_stop < tau:
                x += a * t_stop + (v - a) / r * (1 - math.exp(-r * t_stop))
                v, tau = 0.0, tau - t_stop
                continue
        e = math.exp(-r * tau)
        x += a * tau + (v - a) / r * (1 - e)
        v = a + (v - a) * e
        tau = 0.0
    return x, v


def _loop(n: int, rate: float, kp: float, kv: float, delay: int, excitation: np.ndarray, setpoint: np.ndarray, step, q: float):
    """The PD loop on the quantised encoder; `step(u)` advances the plant one tick and returns its encoder positions."""
    T = 1.0 / rate
    forces = np.zeros(n)
    applied = np.zeros(n + delay)
    ys = []
    y = step(None)  # the encoders at rest
    prev = y[0]
    for k in range(n):
        ys.append(y)
        r, rv = setpoint[k], (setpoint[k] - setpoint[k - 1]) * rate if k else 0.0
        vhat = (y[0] - prev) * rate
        prev = y[0]
        forces[k] = kp * (r - y[0]) + kv * (rv - vhat) + excitation[k]
        applied[k + delay] = forces[k]
        y = step(applied[k])
    return forces, np.array(ys)


def quantise(x, q):
    return np.round(np.asarray(x) / q) * q if q else np.asarray(x)


def stage_log(m=2.0, b=5.0, fc=3.0, delay=3, rate=1000.0, duration=16.0, q=1e-6, rms=6.0, seed=0):
    """A stage log: t, force, position (quantised), setpoint; a slow back-and-forth move plus a 0.5-60 Hz multisine."""
    n = int(duration * rate)
    t = np.arange(n) / rate
    setpoint = 0.1 * (1 - np.cos(2 * np.pi * 0.25 * t))
    wn = 2 * np.pi * 8.0
    kp, kv = m * wn**2, 2 * 0.7 * m * wn
    state = [0.0, 0.0]

    def step(u):
        if u is not None:
            state[0], state[1] = _stage_tick(state[0], state[1], float(u), m, b, fc, 1.0 / rate)
        return (float(quantise(state[0], q)),)

    forces, ys = _loop(n, rate, kp, kv, delay, multisine(n, rate, rms, 0.5, 60.0, seed=seed), setpoint, step, q)
    return {"t": t, "force": forces, "position": ys[:, 0], "setpoint": setpoint}


def two_mass_log(ma=1.0, mb=0.5, k=400.0, c=0.8, b=2.0, delay=2, rate=1000.0, duration=16.0, q=1e-6, rms=3.0, seed=1):
    """A two-mass drive's log with motor and load encoders: t, force, position, position_b, setpoint (exact ZOH plant)."""
    n = int(duration * rate)
    t = np.arange(n) / rate
    setpoint = 0.1 * (1 - np.cos(2 * np.pi * 0.25 * t))
    Phi, Gam = zoh(*two_mass(ma, mb, k, c, b), 1.0 / rate)
    wn = 2 * np.pi * 4.0
    m = ma + mb
    kp, kv = m * wn**2, 2 * 0.7 * m * wn
    x = np.zeros(4)

    def step(u):
        nonlocal x
        if u is not None:
            x = Phi @ x + Gam[:, 0] * u
        return (float(quantise(x[0], q)), float(quantise(x[2], q)))

    forces, ys = _loop(n, rate, kp, kv, delay, multisine(n, rate, rms, 0.5, 80.0, seed=seed), setpoint, step, q)
    return {"t": t, "force": forces, "position": ys[:, 0], "position_b": ys[:, 1], "setpoint": setpoint}


def write_log(path: Path, columns: dict, keys: dict | None = None) -> Path:
    names = list(columns)
    lines = [f"# {k} = {v}" for k, v in (keys or {}).items()] + [",".join(names)]
    data = np.column_stack([columns[k] for k in names])
    lines += [",".join(f"{v:.9g}" for v in row) for row in data]
    Path(path).write_text("\n".join(lines) + "\n")
    return Path(path)


#: A planar two-link arm in the horizontal plane (hinges about z, so gravity does no work): link i has its mass
#: at `com` along the link, a rotational inertia `izz` about its centre of mass, and the joints viscous damping.
ARM = {"length": 0.3, "com": (0.15, 0.12), "izz": (0.004, 0.002)}


def arm_mjcf(m1: float, m2: float, b1: float, b2: float) -> str:
    """The arm as MJCF (what `ffbench fit --plant arm.xml` is given); the log comes from `arm_log`, not from MuJoCo."""
    (c1, c2), (i1, i2), length = ARM["com"], ARM["izz"], ARM["length"]
    return f"""<mujoco model="arm">
  <option gravity="0 0 -9.81"/>
  <worldbody>
    <body name="link1">
      <joint name="shoulder" type="hinge" axis="0 0 1" damping="{b1}"/>
      <inertial pos="{c1} 0 0" mass="{m1}" diaginertia="{i1} {i1} {i1}"/>
      <body name="link2" pos="{length} 0 0">
        <joint name="elbow" type="hinge" axis="0 0 1" damping="{b2}"/>
        <inertial pos="{c2} 0 0" mass="{m2}" diaginertia="{i2} {i2} {i2}"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="shoulder" joint="shoulder"/>
    <motor name="elbow" joint="elbow"/>
  </actuator>
</mujoco>
"""


def _arm_derivative(x: np.ndarray, u: np.ndarray, m1: float, m2: float, b: np.ndarray) -> np.ndarray:
    """The two-link arm's Lagrange equations M(q) q'' + c(q, q') + b q' = u (the textbook planar 2R arm)."""
    (c1, c2), (i1, i2), length = ARM["com"], ARM["izz"], ARM["length"]
    q2, v1, v2 = x[1], x[2], x[3]
    h = m2 * length * c2
    m11 = i1 + m1 * c1**2 + i2 + m2 * (length**2 + c2**2) + 2 * h * math.cos(q2)
    m12 = i2 + m2 * c2**2 + h * math.cos(q2)
    m22 = i2 + m2 * c2**2
    c = (-h * math.sin(q2) * (2 * v1 * v2 + v2**2), h * math.sin(q2) * v1**2)
    r1, r2 = u[0] - c[0] - b[0] * v1, u[1] - c[1] - b[1] * v2
    det = m11 * m22 - m12 * m12
    return np.array([v1, v2, (m22 * r1 - m12 * r2) / det, (m11 * r2 - m12 * r1) / det])


def arm_log(m1=1.2, m2=0.6, b1=0.05, b2=0.03, delay=2, rate=1000.0, duration=8.0, q=1e-6, rms=(0.6, 0.25), substeps=4, seed=5):
    """The arm's log, PD per joint on 1 urad encoders plus a multisine per joint: t, force_<joint>, position_<joint>
    (RK4 with `substeps` steps per tick of held force: a reference converged far below the encoder's resolution)."""
    n = int(duration * rate)
    t = np.arange(n) / rate
    sp = np.stack([0.8 * (1 - np.cos(2 * np.pi * 0.3 * t)), -0.6 * (1 - np.cos(2 * np.pi * 0.2 * t))], axis=1)
    ex = np.stack([multisine(n, rate, rms[j], 0.5, 40.0, seed=seed + j) for j in range(2)], axis=1)
    wn = 2 * np.pi * 5.0
    inertia = np.array([0.15, 0.02])  # about the arm's diagonal inertia: the loop's gains, not its model
    kp, kv = inertia * wn**2, 2 * 0.7 * inertia * wn
    b = np.array([b1, b2])
    x = np.zeros(4)
    h = 1.0 / (rate * substeps)
    forces = np.zeros((n, 2))
    applied = np.zeros((n + delay, 2))
    ys = np.zeros((n, 2))
    prev = np.zeros(2)
    for k in range(n):
        y = quantise(x[:2], q)
        ys[k] = y
        rv = (sp[k] - sp[k - 1]) * rate if k else np.zeros(2)
        forces[k] = kp * (sp[k] - y) + kv * (rv - (y - prev) * rate) + ex[k]
        prev = y
        applied[k + delay] = forces[k]
        u = applied[k]
        for _ in range(substeps):
            k1 = _arm_derivative(x, u, m1, m2, b)
            k2 = _arm_derivative(x + h / 2 * k1, u, m1, m2, b)
            k3 = _arm_derivative(x + h / 2 * k2, u, m1, m2, b)
            k4 = _arm_derivative(x + h * k3, u, m1, m2, b)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return {"t": t, "force_shoulder": forces[:, 0], "force_elbow": forces[:, 1], "position_shoulder": ys[:, 0], "position_elbow": ys[:, 1]}
