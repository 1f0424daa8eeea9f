"""A disturbance observer: a user's feedback law that estimates an unknown force and cancels it.

Used by ``disturbance_observer.toml`` as ``law = "disturbance_observer.py:DisturbanceObserver"``.

The plant model is the sliding mass with the disturbance as a third state,
held constant over each control period like the actuator's force:

    x' = v,   m v' = u + d - b v,   d' = 0

Its exact zero-order-hold discretisation at the control period T (Van Loan's
matrix exponential), z_(k+1) = Phi z_k + Gamma u_k with z = (x, v, d), gives
the observer (the predictor form of a Luenberger observer)

    z^_(k+1) = Phi z^_k + Gamma u_k + L (y_k - x^_k)

from the position reading y_k and the force u_k the law commands (it is the
only force commanded: the scenario has no [feedforward], the law computes its
own). The gain L puts the estimation error's poles at s = -2 pi bandwidth
(1, 1.25, 1.5) (scipy.signal.place_poles on the dual system). The law is PD
feedback plus the rigid-body feedforward m r'' + b r' minus the estimate:

    u_k = kp (r_k - y_k) + kv (r'_k - y'_k) + m r''_k + b r'_k - d^_k

and it records the estimate every tick (``info.record("estimate", d^_k)``: the
trace column ``user_estimate``).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg import expm
from scipy.signal import place_poles


def observer_matrices(mass: float, viscous: float, rate: float, bandwidth: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Phi, Gamma and the observer gain L of the (x, v, d) model at the control rate.

    Args:
        mass: the mass [kg].
        viscous: the viscous friction [N s/m].
        rate: the control rate [Hz].
        bandwidth: the observer's slowest pole [Hz].
    """
    A = np.array([[0.0, 1.0, 0.0], [0.0, -viscous / mass, 1.0 / mass], [0.0, 0.0, 0.0]])
    B = np.array([[0.0], [1.0 / mass], [0.0]])
    M = np.zeros((4, 4))
    M[:3, :3], M[:3, 3:] = A, B
    E = expm(M / rate)
    phi, gamma = E[:3, :3], E[:3, 3]
    C = np.array([[1.0, 0.0, 0.0]])
    poles = np.exp(-2 * math.pi * bandwidth * np.array([1.0, 1.25, 1.5]) / rate)
    L = place_poles(phi.T, C.T, poles).gain_matrix.T[:, 0]
    return phi, gamma, L


class DisturbanceObserver:
    """PD + rigid-body feedforward + disturbance cancellation from a (x, v, d) observer.

    Args:
        kp: proportional gain [N/m].
        kv: derivative gain [N s/m].
        bandwidth: the observer's slowest pole [Hz].
        compensate: subtract the estimate from the command (false: only estimate it).
    """

    def __init__(self, kp: float, kv: float, bandwidth: float = 5.0, compensate: bool = True) -> None:
        self.kp, self.kv, self.bandwidth, self.compensate = float(kp), float(kv), float(bandwidth), bool(compensate)

    def reset(self, info) -> None:
        if info.kind != "sliding_mass" or info.delay_ticks:
            raise ValueError("this observer models a sliding mass without input delay")
        self.mass, self.viscous = info.plant["mass"], info.plant["viscous"]
        self.phi, self.gamma, self.L = observer_matrices(self.mass, self.viscous, info.rate, self.bandwidth)
        self.z = np.zeros(3)
        self.record = info.record

    def __call__(self, k: int, reading) -> float:
        z = self.z
        d_hat = float(z[2])
        u = (self.kp * (reading.setpoint - reading.position) + self.kv * (reading.setpoint_velocity - reading.velocity)
             + self.mass * reading.setpoint_acceleration + self.viscous * reading.setpoint_velocity)
        if self.compensate:
            u -= d_hat
        self.record("estimate", d_hat)
        self.z = self.phi @ z + self.gamma * u + self.L * (reading.position - z[0])
        return u
