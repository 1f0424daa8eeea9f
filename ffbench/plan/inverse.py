"""Model-based feedforward: the plant inverse, continuous ("model") and sampled ("sampled", ZPETC).

Both are designed from the plant parameters scaled by (1 + model_error): the
model a designer has, not the simulator's truth. Each returns the
feedforward force parts at the control ticks and the reference for the
feedback: the trajectory the *measured* mass must follow so that the
*target* mass follows the setpoint (the setpoint itself when they are the
same mass).

Continuous inverse (BACKGROUND.md section 3), force on A, friction on A:
- sliding mass: F = m r'' + b r' + Fc sign(r').
- two_mass, target b: the spring force must accelerate B along r, so
  c d' + k d = mB r'' for d = xA - r; with tau = c / k that is
  d = (mB / k) LPF(r'') and xA* = r + d; then
  F = mA xA*'' + b xA*' + Fc sign(xA*') + mB r''. For c = 0,
  F = (mA + mB) r'' + (mA mB / k) r'''' + ...
- two_mass, target a: B follows A = r through (c s + k) / (mB s^2 + c s + k);
  F = mA r'' + b r' + Fc sign(r') + mB xB''.

Sampled inverse: the linear plant (viscous friction included) discretised
exactly with a zero-order hold at the control rate, the input delay added as
z^-n: G(z^-1) = z^-d Ba(z^-1) Bu(z^-1) / A(z^-1). Zeros outside the unit
circle, or on the left half-plane within `zpetc_margin` of it (sampling zeros
whose inverse rings at the Nyquist rate), go in Bu and are handled by ZPETC
(Tomizuka 1987): u(k) = A(q^-1) Bu(q) / (Ba(q^-1) Bu(1)^2) r(k + d), which
needs d + deg Bu samples of the future setpoint. Without such zeros it is
the exact inverse: the sampled model output equals the setpoint at every
tick. Coulomb friction is added as Fc times the sign of the model's motion of
A over the period in which the force acts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping

import numpy as np

from ..scenario import INERTIAS, MODEL_PARAMETERS, Plant as PlantParams, Scenario
from .setpoint import Samples, Setpoint


class DesignError(ValueError):
    """A model-based design that cannot be computed for the model's parameters (the message says why)."""


@dataclass(frozen=True)
class Design:
    """A feedforward design at the control ticks.

    Attributes:
        parts: trace column -> force [N] (summed into the feedforward).
        reference: position reference of the fed-back mass [m].
        reference_velocity: its velocity [m/s].
    """

    parts: dict[str, np.ndarray]
    reference: np.ndarray
    reference_velocity: np.ndarray


def model_parameters(true: PlantParams, error) -> dict[str, float]:
    """The designer's parameters: the plant's scaled by (1 + error), per parameter or for all.

    A rotary plant's inertias come out under the masses' names (`INERTIAS`): the
    designs are the same with torque, angle and inertia for force, position and mass.
    """
    out = {}
    for name in MODEL_PARAMETERS:
        value = getattr(true, name)
        if value is None:
            continue
        e = error.get(name, 0.0) if isinstance(error, Mapping) else error
        out[INERTIAS.get(name, name)] = value * (1.0 + e)
    return out


def _signal():
    # scipy.signal costs about 70 MB of resident memory: imported only by the modes that need it.
    from scipy import signal

    return signal


def _filter(num, den, t: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Continuous filter num/den applied to u(t) from rest, on a grid fine enough for it."""
    signal = _signal()
    poles = np.roots(den) if len(den) > 1 else np.array([])
    fastest = max([abs(p) for p in poles] + [1e-9])
    h = min(t[1] - t[0] if len(t) > 1 else 1.0, 0.05 / fastest, 1e-3)
    points = (t[-1] - t[0]) / h
    if not points < 2e7:
        raise DesignError(f"the continuous inverse filters on steps of {h:.3g} s for the model's fastest pole ({fastest:.3g} rad/s): "
                          f"{points:.3g} points; use mode = \"sampled\" for a plant this stiff")
    fine = np.arange(t[0], t[-1] + h, h)
    _, y, _ = signal.lsim((num, den), np.interp(fine, t, u), fine)
    return np.interp(t, fine, y)


def _fine_samples(sp: Setpoint, t: np.ndarray, h: float) -> tuple[np.ndarray, Samples]:
    fine = np.arange(min(t[0], 0.0), t[-1] + h, h)
    return fine, sp.sample(fine)


def continuous(s: Scenario, true: PlantParams, two_mass: bool, sp: Setpoint, t: np.ndarray, ahead: float) -> Design:
    """The continuous plant inverse (mode "model"): forces at t + ahead, reference at t."""
    p = model_parameters(true, s.feedforward.model_error)
    measure_b = s.controller.measure == "b"
    ref_now = sp.sample(t)
    if not two_mass:
        sa = sp.sample(t + ahead)
        parts = {
            "ff_acceleration": p["mass"] * sa.acceleration,
            "ff_velocity": p["viscous"] * sa.velocity,
            "ff_coulomb": p["coulomb"] * np.sign(sa.velocity),
        }
        return Design(parts, ref_now.position, ref_now.velocity)

    ma, mb, k, c, b, fc = (p[n] for n in ("mass_a", "mass_b", "stiffness", "damping", "viscous", "coulomb"))
    now, later = ref_now, sp.sample(t + ahead)
    # Filtered signals run on a fine grid of their own from rest, then are sampled; the rest is sampled directly.
    h = min(1e-3, 0.02 * math.sqrt(mb / k))
    fine, f = _fine_samples(sp, np.concatenate([t, t + ahead]), h)

    def filtered(num, den, field: str):
        y = _filter(num, den, fine, getattr(f, field))
        return lambda when: np.interp(when, fine, y)

    if s.feedforward.target == "b":
        tau = c / k

        def offset(field: str):  # d = xA* - r and its derivatives: (mB / k) LPF of r'', r''' and the snap
            if tau == 0:
                return lambda when: mb / k * getattr(sp.sample(when), field)
            return filtered([mb / k], [tau, 1.0], field)

        d, dv, da = offset("acceleration"), offset("jerk"), offset("snap")
        va_later = later.velocity + dv(t + ahead)
        parts = {
            "ff_acceleration": (ma + mb) * later.acceleration,
            "ff_snap": ma * da(t + ahead),  # (mA mB / k) snap when c = 0: the spring's share
            "ff_velocity": b * va_later,
            "ff_coulomb": fc * np.sign(np.where(np.abs(va_later) > 1e-12, va_later, 0.0)),
        }
        xa, va = now.position + d(t), now.velocity + dv(t)
        xb, vb = now.position, now.velocity
    else:
        H = ([c, k], [mb, c, k])
        ab = filtered(*H, "acceleration")
        parts = {
            "ff_acceleration": ma * later.acceleration + mb * ab(t + ahead),
            "ff_velocity": b * later.velocity,
            "ff_coulomb": fc * np.sign(later.velocity),
        }
        xa, va = now.position, now.velocity
        xb, vb = filtered(*H, "position")(t), filtered(*H, "velocity")(t)
    ref, ref_v = (xb, vb) if measure_b else (xa, va)
    return Design(parts, ref, ref_v)

# -- sampled inverse ---------------------------------------------------------------------


def plant_state_space(p: dict[str, float], two_mass: bool) -> tuple[np.ndarray, np.ndarray]:
    """The linear plant, force on A: state (x, v) or (xa, va, xb, vb)."""
    if not two_mass:
        m, b = p["mass"], p["viscous"]
        return np.array([[0.0, 1.0], [0.0, -b / m]]), np.array([[0.0], [1.0 / m]])
    ma, mb, k, c, b = (p[n] for n in ("mass_a", "mass_b", "stiffness", "damping", "viscous"))
    A = np.array([[0, 1, 0, 0], [-k / ma, -(c + b) / ma, k / ma, c / ma], [0, 0, 0, 1], [k / mb, c / mb, -k / mb, -c / mb]], dtype=float)
    return A, np.array([[0.0], [1.0 / ma], [0.0], [0.0]])


@dataclass(frozen=True)
class Zpetc:
    """A ZPETC design for a discrete plant z^-d Ba Bu / A (polynomials in z^-1, highest power last).

    Attributes:
        a: A(z^-1), monic.
        ba: Ba(z^-1), the invertible part with the gain.
        bu: Bu(z^-1), monic, the zeros that are not inverted.
        d: the delay in ticks (the hold's relative degree plus the input delay).
        zeros: every zero of the plant.
        unacceptable: the zeros in Bu.
    """

    a: np.ndarray
    ba: np.ndarray
    bu: np.ndarray
    d: int
    zeros: np.ndarray
    unacceptable: np.ndarray

    @property
    def preview(self) -> int:
        """Future samples of the setpoint needed: d + deg Bu."""
        return self.d + len(self.bu) - 1

    def feedforward(self, r: np.ndarray) -> np.ndarray:
        """u(k) for k = 0 .. len(r) - preview - 1, from r(k) given for k = 0 .. len(r) - 1 (at rest before 0)."""
        signal = _signal()
        n = len(r) - self.preview
        w = np.zeros(n)
        for i, coef in enumerate(self.bu):  # Bu(q): the reversed polynomial, future samples
            w += coef * r[self.d + i : self.d + i + n]
        return signal.lfilter(self.a, self.ba, w) / np.sum(self.bu) ** 2


def zpetc_design(num_z: np.ndarray, den_z: np.ndarray, delay_ticks: int, margin: float) -> Zpetc:
    """Split a discrete transfer function N(z)/D(z) (coefficients in z, highest power first) for ZPETC."""
    num = np.asarray(num_z, dtype=float)
    scale = np.max(np.abs(num))
    lead = 0
    while lead < len(num) - 1 and abs(num[lead]) <= 1e-10 * scale:
        lead += 1
    bc = num[lead:]
    a = np.asarray(den_z, dtype=float) / den_z[0]
    rel = len(a) - len(bc)  # relative degree: the hold's delay
    zeros = np.roots(bc) if len(bc) > 1 else np.array([])
    bad = (np.abs(zeros) >= 1.0) | ((zeros.real < 0) & (np.abs(zeros) > 1.0 - margin))
    ba = bc[0] * np.real(np.poly(zeros[~bad])) if np.any(~bad) else np.array([bc[0]])
    bu = np.real(np.poly(zeros[bad])) if np.any(bad) else np.array([1.0])
    return Zpetc(a=a, ba=np.atleast_1d(ba), bu=np.atleast_1d(bu), d=rel + delay_ticks, zeros=zeros, unacceptable=zeros[bad])


def sampled(s: Scenario, true: PlantParams, two_mass: bool, sp: Setpoint, t: np.ndarray) -> tuple[Design, Zpetc]:
    """The sampled inverse (mode "sampled") with ZPETC; see the module docstring."""
    signal = _signal()
    c, ff = s.controller, s.feedforward
    p = model_parameters(true, ff.model_error)
    A, B = plant_state_space(p, two_mass)
    target = 2 if two_mass and ff.target == "b" else 0
    measured = 2 if two_mass and c.measure == "b" else 0
    nx = A.shape[0]
    T = 1.0 / c.rate
    Phi, Gam, _, _, _ = signal.cont2discrete((A, B, np.eye(nx), np.zeros((nx, 1))), T, method="zoh")
    C = np.zeros((1, nx))
    C[0, target] = 1.0
    num, den = signal.ss2tf(Phi, Gam, C, np.zeros((1, 1)))
    z = zpetc_design(num[0], den, s.delay_ticks, ff.zpetc_margin)

    n, nd = len(t), s.delay_ticks
    horizon = np.arange(n + z.preview + nd + 1) / c.rate
    r = sp.sample(horizon).position
    u = z.feedforward(r)[: n + nd + 1]  # commands computed at ticks 0 .. n + nd

    # The model driven by these commands (applied nd ticks later): its states at the ticks.
    X = np.zeros((n + nd + 2, nx))
    for k in range(n + nd + 1):
        applied = u[k - nd] if k >= nd else 0.0
        X[k + 1] = Phi @ X[k] + Gam[:, 0] * applied
    ref_now = sp.sample(t)
    if measured == target:
        ref, ref_v = ref_now.position, ref_now.velocity
    else:
        ref, ref_v = X[:n, measured], X[:n, measured + 1]
    # Feedback the model would see; the feedforward is what remains of u.
    e = ref - X[:n, measured]
    fb = c.kp * e + c.kv * (ref_v - X[:n, measured + 1]) + c.ki / c.rate * np.cumsum(e)
    # Coulomb friction on A: the direction A moves while this tick's force acts (nd ticks on).
    moves = np.sign(np.round(X[nd + 1 : n + nd + 1, 0] - X[nd : n + nd, 0], 15))
    parts = {"ff_inverse": u[:n] - fb, "ff_coulomb": p["coulomb"] * moves}
    return Design(parts, ref, ref_v), z
