"""The exact sampled model of a one-joint loop (plant and controller), its responses, and gain and phase margins."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import InputError
from ..scenario import Scenario


#: The transient is over when the model's slowest closed-loop pole has decayed to this fraction.
TRANSIENT_DECAY = 1e-6

#: At most this many periods are discarded for the transient of each realisation.
MAX_TRANSIENT_PERIODS = 50


@dataclass(frozen=True)
class SampledPlant:
    """A plant sampled at the control rate: x+ = phi x + gamma u over one period (force held), u applied `delay` ticks late.

    Attributes:
        phi, gamma: the map over one control period.
        position, velocity: output rows of the measured position and velocity (the feedback's).
        load: output row of the position whose vibration matters (the load B of a two-mass plant).
        delay: the input delay in ticks.
        rate: the control rate [Hz].
        source: where the matrices come from ("exact zero-order hold", "MuJoCo linearisation").
        drive: output row of the driven joint's velocity, where the Coulomb friction acts (None: `velocity`).
    """

    phi: np.ndarray
    gamma: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    load: np.ndarray
    delay: int
    rate: float
    source: str = ""
    drive: np.ndarray | None = None

    def _resolvent(self, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(zI - phi)^-1 gamma at z = e^(j 2 pi f / rate), one column per frequency, and z."""
        z = np.exp(2j * math.pi * np.asarray(f, dtype=float) / self.rate)
        nx = self.phi.shape[0]
        g = self.gamma.reshape(nx)
        out = np.linalg.solve(z[:, None, None] * np.eye(nx)[None] - self.phi[None], np.broadcast_to(g, (len(z), nx))[..., None])[..., 0]
        return out, z

    def response(self, f: np.ndarray, row: np.ndarray | None = None) -> np.ndarray:
        """The FRF from the command entering the delay line to an output (default the measured position)."""
        x, z = self._resolvent(f)
        return (x @ (self.position if row is None else row)) * z ** (-self.delay)


@dataclass(frozen=True)
class Controller:
    """The built-in PD(+I) as the sampled loop runs it: u_k = -(kp + ki/rate / (1 - z^-1)) x - kv v.

    Attributes:
        kp, kv, ki: the gains.
        rate: the control rate [Hz].
        difference: the velocity is the backward difference of the reading (else the joint's).
    """

    kp: float
    kv: float
    ki: float
    rate: float
    difference: bool = False

    def open_loop(self, plant: SampledPlant, f: np.ndarray) -> np.ndarray:
        """L at the plant input: the loop gain seen by the excitation, L = K(z) (zI - phi)^-1 gamma z^-n."""
        x, z = plant._resolvent(f)
        pos, vel = x @ plant.position, x @ plant.velocity
        zi = 1.0 / z
        with np.errstate(divide="ignore", invalid="ignore"):
            integral = self.ki / self.rate / (1.0 - zi) if self.ki else 0.0
        k_pos = self.kp + integral + (self.kv * self.rate * (1.0 - zi) if self.difference else 0.0)
        u = k_pos * pos + (0.0 if self.difference else self.kv * vel)
        return u * zi**plant.delay


def sampled_plant(s: Scenario, plant: Any, j: int = 0) -> SampledPlant:
    """Channel j's plant over one control period, as its loop sees it with the other channels' loops closed (`linear.closed_loop`
    with channel j open; with a user's law, every loop open: the law has no model): exact ZOH for the sliding mass, else
    MuJoCo's linearisation. One channel: the plant itself."""
    from ..plant import linear
    from ..plant.robot import per_joint

    c = s.controller
    measure_b = c.measure == "b"
    if plant.kind == "sliding_mass":
        from scipy.linalg import expm

        from ..plan.inverse import plant_state_space

        A, B = plant_state_space({"mass": plant.params.mass, "viscous": plant.params.viscous}, False)
        M = np.zeros((3, 3))
        M[:2, :2], M[:2, 2:] = A, B
        E = expm(M / c.rate)
        e = np.eye(2)
        return SampledPlant(E[:2, :2], E[:2, 2], e[0], e[1], e[0], s.delay_ticks, c.rate, "exact zero-order hold")
    try:
        tick = linear.tick_matrices(plant, s.steps_per_tick)
        opened = tuple(range(plant.n)) if c.law is not None else (j,)
        phi, gam = linear.closed_loop(plant, s, tick, open=opened)
    except linear.NotLinearisable as exc:
        raise InputError(s.source, "plant", str(exc)) from None
    nx = phi.shape[0]
    nv = plant.model.nv
    e = np.eye(nx)
    ch = plant.channels[j]
    iq, iv = (ch.qpos_b, ch.dof_b) if measure_b else (ch.qpos_a, ch.dof_a)
    delay = int(round(per_joint(s, plant, "controller.delay")[j] * c.rate))
    return SampledPlant(phi, gam[:, j], e[iq], e[nv + iv], e[ch.qpos_b], delay, c.rate, "MuJoCo linearisation", e[nv + ch.dof_a])


def open_plant(s: Scenario, plant: Any, f: np.ndarray) -> np.ndarray:
    """The model's plant matrix P[line, i, j] (every loop open): channel j's command entering its delay line to channel i's measured position."""
    from ..plant import linear
    from ..plant.robot import per_joint

    c = s.controller
    try:
        phi, gam = linear.tick_matrices(plant, s.steps_per_tick)
    except linear.NotLinearisable as exc:
        raise InputError(s.source, "plant", str(exc)) from None
    e = np.eye(phi.shape[0])
    delays = [int(round(d * c.rate)) for d in per_joint(s, plant, "controller.delay")]
    out = np.zeros((len(f), plant.n, plant.n), dtype=complex)
    for i, ci in enumerate(plant.channels):
        row = e[ci.qpos_b if c.measure == "b" else ci.qpos_a]
        for j, cj in enumerate(plant.channels):
            out[:, i, j] = SampledPlant(phi, gam[:, cj.actuator], row, row, row, delays[j], c.rate).response(f)
    return out


def controller_of(s: Scenario, plant: Any = None, j: int = 0) -> Controller | None:
    """Channel j's built-in controller (None for a user's law)."""
    c = s.controller
    if c.law is not None:
        return None
    if plant is None:
        return Controller(c.kp, c.kv, c.ki, c.rate, s.sensor.velocity == "difference")
    from ..plant.robot import per_joint

    kp, kv, ki = (float(per_joint(s, plant, f"controller.{k}")[j]) for k in ("kp", "kv", "ki"))
    return Controller(kp, kv, ki, c.rate, s.sensor.velocity == "difference")


def transient_periods(s: Scenario, plant: Any, samples: int) -> int:
    """Periods in which the model's slowest closed-loop pole decays to `TRANSIENT_DECAY` (at least 1)."""
    from ..plant import linear

    if s.controller.law is not None:
        return 1
    try:
        rho = max(abs(np.linalg.eigvals(linear.closed_loop_matrix(plant, s))))
    except linear.NotLinearisable as exc:
        raise InputError(s.source, "plant", str(exc)) from None
    if not rho < 1:
        raise InputError(s.source, "controller", f"the closed loop is not stable (largest discrete pole |z| = {rho:.6g}): it has no frequency response to measure")
    ticks = math.log(TRANSIENT_DECAY) / math.log(rho) if rho > 0 else 0
    return int(min(MAX_TRANSIENT_PERIODS, max(1, math.ceil(ticks / samples))))


def model_responses(plant: SampledPlant, ctrl: Controller | None, f: np.ndarray) -> tuple[dict[str, np.ndarray], np.ndarray | None]:
    """The model's FRFs at `f` (see the module docstring), and its load process sensitivity."""
    p = plant.response(f)
    out = {"plant": p}
    if ctrl is None:
        return out, None
    L = ctrl.open_loop(plant, f)
    S = 1.0 / (1.0 + L)
    out.update(sensitivity=S, process_sensitivity=p * S, complementary=L * S, open_loop=L)
    return out, plant.response(f, plant.load) * S


# -- margins ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Margins:
    """Stability margins of an open loop (see the module docstring); None where there is no crossing.

    Attributes:
        gain_margin_db: at the phase crossover [dB].
        phase_margin_deg: at the gain crossover [deg].
        modulus_margin: min |1 + L|.
        bandwidth_hz: the first frequency where |L| = 1 [Hz].
        phase_crossover_hz: where the gain margin is read [Hz].
        gain_crossover_hz: where the phase margin is read [Hz].
        modulus_frequency_hz: where |1 + L| is smallest [Hz].
    """

    gain_margin_db: float | None
    phase_margin_deg: float | None
    modulus_margin: float | None
    bandwidth_hz: float | None
    phase_crossover_hz: float | None = None
    gain_crossover_hz: float | None = None
    modulus_frequency_hz: float | None = None

    def to_json(self) -> dict[str, float | None]:
        return {k: (None if v is None else float(v)) for k, v in self.__dict__.items()}


def margins(f: np.ndarray, L: np.ndarray, refine=None) -> Margins:
    """Margins of L on lines `f`, interpolated between lines (log |L| and the unwrapped phase linear in log f).

    Args:
        refine: a function f -> L to solve the crossings exactly with (a model); None: interpolate.
    """
    from scipy.optimize import brentq, minimize_scalar

    f = np.asarray(f, dtype=float)
    ok = np.isfinite(L) & (f > 0)
    f, L = f[ok], L[ok]
    if len(f) < 2:
        return Margins(None, None, None, None)
    lf = np.log(f)
    mag = np.log(np.abs(L))
    ph = np.unwrap(np.angle(L))

    # gain crossovers: |L| = 1
    gc = []
    for i in np.flatnonzero(np.sign(mag[:-1]) * np.sign(mag[1:]) < 0):
        if refine is not None:
            fc = brentq(lambda q: math.log(abs(refine(np.array([q]))[0])), f[i], f[i + 1], xtol=1e-12 * f[i])
            phase = float(np.angle(refine(np.array([fc]))[0]))
        else:
            frac = mag[i] / (mag[i] - mag[i + 1])
            fc = math.exp(lf[i] + frac * (lf[i + 1] - lf[i]))
            phase = ph[i] + frac * (ph[i + 1] - ph[i])
        gc.append((fc, float(np.remainder(math.degrees(phase), 360.0) - 180.0)))  # python-control's convention, [-180, 180)
    # phase crossovers: the phase through -180 (mod 360) with L on the negative real axis
    shifted = ph + math.pi  # zero at -180 deg
    branch = np.floor(shifted / (2 * math.pi))
    pc = []
    for i in np.flatnonzero(branch[:-1] != branch[1:]):  # the phase passes a multiple of 360 degrees from -180
        target = 2 * math.pi * max(branch[i], branch[i + 1])
        a, b = shifted[i] - target, shifted[i + 1] - target
        if a * b > 0 or a == b:
            continue
        if refine is not None:
            def g(q):
                v = refine(np.array([q]))[0]
                return math.atan2(-v.imag, -v.real)  # the angle of -L: 0 where L is on the negative real axis
            try:
                fp = brentq(g, f[i], f[i + 1], xtol=1e-12 * f[i])
            except ValueError:
                continue
            v = refine(np.array([fp]))[0]
            if v.real > 0:
                continue
            gm = -20 * math.log10(abs(v))
        else:
            frac = a / (a - b)
            fp = math.exp(lf[i] + frac * (lf[i + 1] - lf[i]))
            gm = -20 * (mag[i] + frac * (mag[i + 1] - mag[i])) / math.log(10)
        pc.append((fp, gm))
    # modulus margin: min |1 + L|, refined around the smallest line by a parabola (or the model)
    d = np.abs(1.0 + L)
    i = int(np.argmin(d))
    fm, mm = f[i], float(d[i])
    if refine is not None and 0 < i < len(f) - 1:
        r = minimize_scalar(lambda q: abs(1.0 + refine(np.array([q]))[0]), bounds=(f[i - 1], f[i + 1]), method="bounded",
                            options={"xatol": 1e-10 * f[i]})
        if r.fun < mm:
            fm, mm = float(r.x), float(r.fun)
    elif 0 < i < len(f) - 1:
        x0, x1, x2 = lf[i - 1 : i + 2]
        y0, y1, y2 = d[i - 1 : i + 2]
        den = (x0 - x1) * (x0 - x2) * (x1 - x2)
        A = (x2 * (y1 - y0) + x1 * (y0 - y2) + x0 * (y2 - y1)) / den
        B = (x2 * x2 * (y0 - y1) + x1 * x1 * (y2 - y0) + x0 * x0 * (y1 - y2)) / den
        if A > 0:
            xv = -B / (2 * A)
            if x0 < xv < x2:
                C = y1 - A * x1 * x1 - B * x1
                fm, mm = math.exp(xv), float(min(mm, A * xv * xv + B * xv + C))
    gm_pick = min(pc, key=lambda p: abs(p[1])) if pc else None
    pm_pick = min(gc, key=lambda p: abs(p[1])) if gc else None
    return Margins(
        gain_margin_db=None if gm_pick is None else float(gm_pick[1]),
        phase_margin_deg=None if pm_pick is None else float(pm_pick[1]),
        modulus_margin=mm,
        bandwidth_hz=float(gc[0][0]) if gc else None,
        phase_crossover_hz=None if gm_pick is None else float(gm_pick[0]),
        gain_crossover_hz=None if pm_pick is None else float(pm_pick[0]),
        modulus_frequency_hz=float(fm),
    )


def model_margins(plant: SampledPlant, ctrl: Controller, low: float = 1e-3) -> Margins:
    """The model's margins over (`low`, Nyquist), on a fine grid with every crossing solved exactly."""
    nyq = plant.rate / 2
    f = np.geomspace(low, nyq * (1 - 1e-9), 20000)
    return margins(f, ctrl.open_loop(plant, f), refine=lambda q: ctrl.open_loop(plant, q))
