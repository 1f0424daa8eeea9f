"""Independent references for the tests: exact discretisations and ruckig used directly.

Nothing here imports ffbench's loop, setpoint or metrics code.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from ruckig import InputParameter, Result, Ruckig, Trajectory

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ROOT / "scenarios"

#: A 5 cm move of the model file's sliding mass (no [plant]: its mass is the model's), as the fuzz report wrote it.
PLAIN_MOVE = """\
duration = 1.0
[trajectory]
order = 2
distance = 0.05
max_velocity = 0.2
max_acceleration = 1.0
start = 0.1
[expect]
max_abs_error = 1.0
"""


def zoh(A: np.ndarray, B: np.ndarray, T: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation: Phi = e^(A T), Gamma = int_0^T e^(A s) ds B (Van Loan)."""
    from scipy.linalg import expm

    n, m = A.shape[0], B.shape[1]
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = A, B
    E = expm(M * T)
    return E[:n, :n], E[:n, n:]


def sliding_mass(m: float, b: float) -> tuple[np.ndarray, np.ndarray]:
    """State (x, v): m x'' + b x' = F."""
    return np.array([[0.0, 1.0], [0.0, -b / m]]), np.array([[0.0], [1.0 / m]])


def two_mass(ma: float, mb: float, k: float, c: float, b: float) -> tuple[np.ndarray, np.ndarray]:
    """State (xa, va, xb, vb): force on A, spring-damper k, c between A and B, viscous b on A."""
    A = np.array(
        [
            [0, 1, 0, 0],
            [-k / ma, -(c + b) / ma, k / ma, c / ma],
            [0, 0, 0, 1],
            [k / mb, c / mb, -k / mb, -c / mb],
        ],
        dtype=float,
    )
    B = np.array([[0.0], [1.0 / ma], [0.0], [0.0]])
    return A, B


def sampled_loop(
    A: np.ndarray,
    B: np.ndarray,
    rate: float,
    r: np.ndarray,
    rv: np.ndarray,
    ff: np.ndarray,
    kp: float,
    kv: float,
    delay_ticks: int = 0,
    measured: int = 0,
) -> np.ndarray:
    """The sampled PD loop on the exactly discretised plant; returns the state at every tick.

    u_k = kp (r_k - x_k) + kv (r'_k - v_k) + ff_k, applied at tick k + delay_ticks,
    held over one period. ``measured`` is the index of the fed-back position state
    (its velocity is the next state).
    """
    Phi, Gam = zoh(A, B, 1.0 / rate)
    n = len(r)
    X = np.zeros((n, A.shape[0]))
    u = np.zeros(n + delay_ticks)
    x = np.zeros(A.shape[0])
    for k in range(n):
        X[k] = x
        u[k + delay_ticks] = kp * (r[k] - x[measured]) + kv * (rv[k] - x[measured + 1]) + ff[k]
        x = Phi @ x + Gam[:, 0] * u[k]
    return X


def ruckig_profile(distance: float, vmax: float, amax: float, jmax: float = math.inf):
    """A ruckig trajectory from rest at 0 to rest at `distance`."""
    inp = InputParameter(1)
    inp.current_position, inp.target_position = [0.0], [distance]
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = [vmax], [amax], [jmax]
    traj = Trajectory(1)
    assert Ruckig(1).calculate(inp, traj) == Result.Working
    return traj


def ruckig_sample(traj, t: np.ndarray, start: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Position, velocity, acceleration of a ruckig trajectory at times t (at rest outside it)."""
    p, v, a = np.zeros(len(t)), np.zeros(len(t)), np.zeros(len(t))
    for i, ti in enumerate(t):
        tau = min(max(ti - start, 0.0), traj.duration)
        pi, vi, ai = traj.at_time(tau)
        p[i] = pi[0]
        if 0.0 <= ti - start <= traj.duration:
            v[i], a[i] = vi[0], ai[0]
    return p, v, a
