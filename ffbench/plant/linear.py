"""Linear analysis: the plant's modes from MuJoCo's linearisation, and the poles of the sampled loop.

The plant is linearised by MuJoCo itself (`mujoco.mjd_transitionFD`, finite
differences of one physics step) with Coulomb friction removed, which is not
linear. One control period is that step map applied `steps_per_tick` times
with the force held: the sampled plant as the loop sees it, integrator
included. Closing the loop adds the delay line and the integral state.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import mujoco
import numpy as np

from . import Plant, mujoco_warnings
from ..scenario import Scenario


@dataclass(frozen=True)
class Mode:
    """One eigenvalue, as a continuous-time pole.

    A discrete pole z of a map over T seconds is the pole s = log(z) / T. A
    negative real z has no continuous counterpart below the Nyquist frequency:
    it alternates in sign every period and decays by |z| per period, so it is
    reported at the Nyquist frequency 1 / (2T), with s = (log|z| + i pi) / T.

    Attributes:
        s: the pole [1/s].
        frequency: natural frequency |s| / (2 pi) [Hz]; for a real pole the corner
            frequency 1 / (2 pi time_constant); for a negative real z the Nyquist frequency.
        damping: damping ratio -Re(s) / |s| (1 for a real pole; 0 for a pole at 0).
        z: the discrete pole of the sampled loop (None for plant modes).
    """

    s: complex
    frequency: float
    damping: float
    z: complex | None = None

    @property
    def oscillatory(self) -> bool:
        return abs(self.s.imag) > 1e-9 * max(1.0, abs(self.s))

    @property
    def real(self) -> bool:
        """A real pole: it decays (or grows) without oscillating; a negative real z is not one (it alternates)."""
        return not self.oscillatory

    @property
    def nyquist(self) -> bool:
        """A negative real discrete pole: its sign alternates every period, at the Nyquist frequency."""
        return self.z is not None and bool(abs(np.angle(self.z)) > math.pi - _NYQUIST_ANGLE)

    @property
    def time_constant(self) -> float:
        """-1 / Re(s) [s]: the time in which the mode (its envelope, if it oscillates) decays by e.

        Infinite for a pole at 0 or on the imaginary axis, 0 for z = 0, negative for a growing mode.
        """
        return -1.0 / self.s.real if self.s.real != 0 else math.inf


#: How close to pi the angle of a discrete pole is taken as a negative real pole (a repeated one comes out of eig a little off the axis).
_NYQUIST_ANGLE = 1e-6


def _mode(s: complex, z: complex | None = None) -> Mode:
    if abs(s) < 1e-4:  # a rigid-body pole, which finite differences leave a rounding error off 0
        s = 0j
    mag = abs(s)
    return Mode(s=s, frequency=mag / (2 * math.pi), damping=(-s.real / mag) if mag > 1e-12 else 0.0, z=z)


def _discrete_mode(z: complex, period: float, keep_z: bool = True) -> Mode:
    """The mode of an eigenvalue z of a map over `period` seconds (see `Mode`)."""
    zz = z if keep_z else None
    if abs(z) < 1e-300:  # gone after one period
        return Mode(s=complex(-math.inf), frequency=math.inf, damping=1.0, z=zz)
    if abs(np.angle(z)) > math.pi - _NYQUIST_ANGLE:
        s = complex(math.log(abs(z)), math.pi) / period
        return Mode(s=s, frequency=0.5 / period, damping=-s.real / abs(s), z=zz)
    if abs(z.imag) <= 1e-12 * abs(z):  # real and positive: a real pole, not a rounding error's pair
        z = complex(z.real, 0.0)
    return _mode(complex(np.log(z)) / period, zz)


def step_matrices(plant: Plant) -> tuple[np.ndarray, np.ndarray]:
    """A, B of one physics step about rest, friction removed: dx+ = A dx + B du, x = (q, v).

    MuJoCo's `mjd_transitionFD` does the finite differences, except under RK4
    (which it does not support): there the step map itself is differenced
    centrally here, exact up to rounding for a linear plant.
    """
    with mujoco_warnings() as messages:
        A, B = _step_matrices(plant)
    if messages or not (np.all(np.isfinite(A)) and np.all(np.isfinite(B))):
        raise NotLinearisable("MuJoCo cannot linearise this plant (its step is not finite" + (f": {messages[0]})" if messages else ")"))
    return A, B


class NotLinearisable(ValueError):
    """The plant's step map is not finite at rest (parameters far beyond what MuJoCo integrates)."""


def holding_forces(plant: Plant) -> np.ndarray:
    """The actuator forces that hold the plant at rest at its home pose (gravity and passive forces; zero for the lumped plants)."""
    u0 = np.zeros(plant.model.nu)
    if plant.lumped:
        return u0
    m = plant.model
    d = mujoco.MjData(m)
    d.qpos[:] = plant.home
    mujoco.mj_forward(m, d)
    for c in plant.channels:
        u0[c.actuator] = d.qfrc_bias[c.dof_a] - d.qfrc_passive[c.dof_a]
    return u0


def _step_matrices(plant: Plant) -> tuple[np.ndarray, np.ndarray]:
    """The step map's Jacobians about rest at the home pose, held there by `holding_forces`."""
    m = copy.copy(plant.model)
    m.dof_frictionloss[:] = 0.0
    m.opt.noslip_iterations = 0
    d = mujoco.MjData(m)
    u0 = holding_forces(plant)
    d.qpos[:] = plant.home
    d.ctrl[:] = u0
    mujoco.mj_forward(m, d)
    nx = 2 * m.nv + m.na
    A = np.zeros((nx, nx))
    B = np.zeros((nx, m.nu))
    if m.opt.integrator != mujoco.mjtIntegrator.mjINT_RK4:
        mujoco.mjd_transitionFD(m, d, 1e-6, True, A, B, None, None)
        return A, B
    if m.nq != m.nv or m.na:
        raise ValueError("linearising RK4 needs a model whose positions are its degrees of freedom (slide and hinge joints)")
    eps = 1e-6

    def step(x: np.ndarray, u: np.ndarray) -> np.ndarray:
        mujoco.mj_resetData(m, d)
        d.qpos[:], d.qvel[:], d.ctrl[:] = x[: m.nq], x[m.nq :], u
        mujoco.mj_step(m, d)
        return np.concatenate([d.qpos, d.qvel])

    x0 = np.concatenate([np.asarray(plant.home, dtype=float), np.zeros(m.nv)])
    for i in range(nx):
        dx = np.zeros(nx)
        dx[i] = eps
        A[:, i] = (step(x0 + dx, u0) - step(x0 - dx, u0)) / (2 * eps)
    for j in range(m.nu):
        du = np.zeros(m.nu)
        du[j] = eps
        B[:, j] = (step(x0, u0 + du) - step(x0, u0 - du)) / (2 * eps)
    return A, B


def tick_matrices(plant: Plant, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """The map over one control period of `steps` physics steps with the force held."""
    A, B = step_matrices(plant)
    Phi = np.linalg.matrix_power(A, steps)
    Gam = sum(np.linalg.matrix_power(A, i) for i in range(steps)) @ B
    return Phi, Gam


def plant_modes(plant: Plant) -> list[Mode]:
    """The plant's poles (friction removed), from MuJoCo's linearisation of one physics step."""
    A, _ = step_matrices(plant)
    dt = plant.model.opt.timestep
    return sorted((_discrete_mode(complex(z), dt, keep_z=False) for z in np.linalg.eigvals(A)), key=lambda md: md.frequency)


def closed_loop_matrix(plant: Plant, s: Scenario) -> np.ndarray:
    """The sampled closed loop of every channel, about rest at the home pose, for zero setpoint (see `closed_loop`)."""
    return closed_loop(plant, s)[0]


def closed_loop(plant: Plant, s: Scenario, tick: tuple[np.ndarray, np.ndarray] | None = None,
                open: tuple[int, ...] = ()) -> tuple[np.ndarray, np.ndarray]:
    """The sampled closed loop of every channel and where a feedforward force enters it: M, Bf with x+ = M x + Bf f.

    State: x (MuJoCo's (qpos, qvel) order), then for each channel j its delay line u_(k-1) .. u_(k-n_j)
    and its integral I_(k-1) (left out where ki_j = 0: a pole at 1 the loop does not have). For channel j,
    u_k = -kp y_k - kv y'_k + (ki / rate) I_k + f_k, I_k = I_(k-1) - y_k, and the
    force applied over period k is u_(k-n_j), n_j its delay in ticks. `tick` replaces the
    plant's own one-period map (Phi, Gam) (a model's, as `ffbench learn` designs on); Bf has a column per channel.
    The channels in `open` are left open: no feedback, no delay line, no integral, their force f_j applied directly
    (the plant as channel j's loop sees it with the other loops closed, `ffbench frf`; M = Phi for one open channel).
    """
    from ..plant.robot import per_joint

    c = s.controller
    Phi, Gam = tick if tick is not None else tick_matrices(plant, s.steps_per_tick)
    nv = plant.model.nv
    nx = Phi.shape[0]
    kp, kv, ki = (per_joint(s, plant, f"controller.{k}") for k in ("kp", "kv", "ki"))
    delays = [int(round(d * c.rate)) for d in per_joint(s, plant, "controller.delay")]
    for j in open:
        kp[j] = kv[j] = ki[j] = 0.0
        delays[j] = 0
    # Where each channel's states are: its delay line, then its integral.
    starts, at = [], nx
    for nd in delays:
        starts.append(at)
        at += nd + 1
    n = at
    M = np.zeros((n, n))
    Bf = np.zeros((n, plant.n))
    M[:nx, :nx] = Phi
    for j, ch in enumerate(plant.channels):
        iq, iv = (ch.qpos_b, ch.dof_b) if c.measure == "b" else (ch.qpos_a, ch.dof_a)
        C = np.zeros(nx)
        C[iq] = 1.0
        Cv = np.zeros(nx)
        Cv[nv + iv] = 1.0
        kidt = ki[j] / c.rate
        Kx = -(kp[j] + kidt) * C - kv[j] * Cv  # u_k = Kx x_k + kidt I_(k-1)
        nd, line = delays[j], starts[j]
        ii = line + nd  # index of I_(k-1)
        g = Gam[:, ch.actuator]
        if nd == 0:
            M[:nx, :nx] += np.outer(g, Kx)
            M[:nx, ii] = g * kidt
            Bf[:nx, j] = g
        else:
            Bf[line, j] = 1.0
            M[:nx, line + nd - 1] = g  # the oldest command is applied
            M[line, :nx] = Kx  # u_k enters the line
            M[line, ii] = kidt
            for i in range(1, nd):
                M[line + i, line + i - 1] = 1.0
        M[ii, :nx] = -C
        M[ii, ii] = 1.0
    keep = [i for i in range(n) if not any(i == starts[j] + delays[j] and ki[j] == 0 for j in range(plant.n))]
    return M[np.ix_(keep, keep)], Bf[keep]


def closed_loop_modes(plant: Plant, s: Scenario) -> list[Mode]:
    """Poles of the sampled closed loop, largest |z| first."""
    period = 1.0 / s.controller.rate
    modes = [_discrete_mode(complex(z), period) for z in np.linalg.eigvals(closed_loop_matrix(plant, s))]
    return sorted(modes, key=lambda md: -abs(md.z))


def least_damped_oscillatory(modes: list[Mode]) -> Mode | None:
    """The oscillatory mode with the smallest damping ratio (below the Nyquist frequency)."""
    osc = [md for md in modes if md.oscillatory and math.isfinite(md.frequency) and not md.nyquist]
    return min(osc, key=lambda md: md.damping) if osc else None


def least_damped_of_channel(plant: Plant, s: Scenario, j: int) -> Mode | None:
    """Channel j's least damped oscillatory mode of the closed loop: of the modes that move its joint most (of all joints,
    by the eigenvector's position entries), the least damped; the loop's least damped one for a plant of one channel."""
    if plant.n == 1:
        return least_damped_oscillatory(closed_loop_modes(plant, s))
    period = 1.0 / s.controller.rate
    values, vectors = np.linalg.eig(closed_loop_matrix(plant, s))
    rows = [c.qpos_b if s.controller.measure == "b" else c.qpos_a for c in plant.channels]
    own = []
    for z, v in zip(values, vectors.T):
        share = np.abs(v[rows])
        if share[j] >= share.max() and share[j] > 0:
            own.append(_discrete_mode(complex(z), period))
    return least_damped_oscillatory(own)


#: A mode is seen at a joint when the eigenvector moves that joint at least this fraction as much as the joint it moves most.
SEEN = 0.05


def least_damped_seen_at(plant: Plant, s: Scenario, j: int) -> Mode | None:
    """The least damped oscillatory mode of the closed loop that channel j's joint sees (moved at least `SEEN` as much as the joint
    the mode moves most): the modes a response measured at joint j shows (`ffbench shaper`); the loop's least damped one for one channel."""
    if plant.n == 1:
        return least_damped_oscillatory(closed_loop_modes(plant, s))
    period = 1.0 / s.controller.rate
    values, vectors = np.linalg.eig(closed_loop_matrix(plant, s))
    rows = [c.qpos_b if s.controller.measure == "b" else c.qpos_a for c in plant.channels]
    seen = [_discrete_mode(complex(z), period) for z, v in zip(values, vectors.T)
            if np.abs(v[rows]).max() > 0 and abs(v[rows[j]]) >= SEEN * np.abs(v[rows]).max()]
    return least_damped_oscillatory(seen)
