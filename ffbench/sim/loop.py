"""The fixed-rate control loop around MuJoCo: it orchestrates, nothing more.

A plant is N channels (`ffbench.plant.Channel`): an actuator, the joint it
drives (A) and the joint fed back (A, or the load B behind a spring). One
joint is N = 1. At each tick k (time k / rate), for each channel j, the
controller reads the measured position x and velocity x' of its fed-back
joint and computes

    u_k = kp e_k + kv (r'_k - x'_k) + ki I_k + Fff_k,    e_k = r_k - x_k,
    I_k = I_(k-1) + e_k / rate,

puts u_k in the channel's delay line of n_j = delay_j * rate ticks (holding,
before the run, the command at rest: zero, or what holds a joint against
gravity), clips the force leaving the line to +-force_limit_j, writes it to
the actuator and lets MuJoCo advance the physics steps of one control period
with it held (zero-order hold). The delay line is the command history
itself: the force applied at tick k is u_(k-n_j).

Everything open loop (setpoint, feedforward, ``kp r + kv r' + Fff``) is
computed for the whole run beforehand, as (ticks, N) arrays; the hot loop is a
scalar kernel over the channels that touches cached views and plain floats
only, with no per-step allocation or callback (measured: numpy work per tick
costs more than a scalar loop up to 15-20 joints).
"""

from __future__ import annotations

from array import array
from dataclasses import dataclass
from math import floor, sin
from time import perf_counter
from typing import Callable

import mujoco
import numpy as np

from ..plant import mujoco_warnings
from .usercode import describe

#: Every MuJoCo warning of a running simulation (state, control, constraint or contact overflow) ends the run as diverged.
_BAD = tuple(range(int(mujoco.mjtWarning.mjNWARNING)))
_WARNING_MASK = 255  # MuJoCo's warnings and the whole state are checked every 256 ticks (the channels' joints and forces every tick)
#: MuJoCo zeroes (and warns about) a control beyond this magnitude (mjMAXVAL): such a force is never applied.
MAX_FORCE = 1e10


@dataclass(frozen=True)
class Gains:
    """Feedback gains and actuator limits of the sampled loop, one value per channel.

    Attributes:
        kp: proportional gains [N/m or N m/rad].
        kv: derivative gains [N s/m].
        ki: integral gains [N/(m s)].
        rate: control rate [Hz].
        delay_ticks: input delays in whole ticks.
        force_limit: saturations [N or N m].
        steps_per_tick: physics steps per control period.
        divergence_limit: |position| beyond this counts as diverged [m or rad].
        measure_b: feed back the channel's load joint B instead of A.
        resolution: sensor quantisation steps [m] (0: none).
        velocity_difference: the velocity fed back is the backward difference of the reading.
    """

    kp: tuple[float, ...]
    kv: tuple[float, ...]
    ki: tuple[float, ...]
    rate: float
    delay_ticks: tuple[int, ...]
    force_limit: tuple[float, ...]
    steps_per_tick: int
    divergence_limit: float
    measure_b: tuple[bool, ...] = (False,)
    resolution: tuple[float, ...] = (0.0,)
    velocity_difference: tuple[bool, ...] = (False,)

    @property
    def n(self) -> int:
        return len(self.kp)


@dataclass(frozen=True)
class Ripple:
    """A position-dependent disturbance force, F sin(2 pi x / pitch + phase), evaluated at each tick and held.

    Attributes:
        force: amplitude [N].
        wavenumber: 2 pi / pitch [rad/m].
        phase: [rad].
        on_b: acts on the channel's load joint B instead of its driven joint A.
        measured: the feedforward subtracts it (from the sensor's reading of that joint).
        start: when it starts acting [s].
        channel: the channel whose joint it acts on.
    """

    force: float
    wavenumber: float
    phase: float
    on_b: bool
    measured: bool
    start: float
    channel: int = 0


@dataclass(frozen=True)
class Extras:
    """What the loop does beyond the built-in law: a user's law, disturbance forces (None/empty: nothing).

    Attributes:
        law: the user's controller, called as law(k, reading) once per tick (replaces the PD(+I)).
        reading: the `ffbench.protocols.Reading` object it is given, updated in place.
        info: the `ffbench.protocols.RunInfo` (its tick counter is advanced for `record`).
        setpoint: the setpoint at the ticks (`Samples` of (ticks, N) arrays), for the reading.
        reference_velocity: the feedback reference's velocity at the ticks (ticks, N).
        force_a, force_b: open-loop disturbance forces on each channel's joints A and B at each tick,
            (ticks, N) [N] (None: none).
        ripples: position-dependent disturbances.
    """

    law: Callable[[int, object], object] | None = None
    reading: object | None = None
    info: object | None = None
    setpoint: object | None = None
    reference_velocity: np.ndarray | None = None
    force_a: np.ndarray | None = None
    force_b: np.ndarray | None = None
    ripples: tuple[Ripple, ...] = ()


@dataclass(frozen=True)
class LoopData:
    """What the loop measured and commanded, tick by tick: (ticks, N) arrays up to ``ticks`` (fewer on divergence).

    Attributes:
        x: true position of each channel's fed-back joint [m or rad].
        xm: the sensor's reading of it (noise, quantisation), what the feedback sees.
        v: the velocity the feedback sees.
        y: position of the channel's other joint (the same joint for a channel without a load).
        integral: I_k, the running sum of e / rate up to tick k [m s].
        command: u_k computed at each tick [N].
        applied: the force applied over the period after each tick [N].
        feedback: the user's law's output at each tick (None for the built-in law).
        disturbance: the disturbance force applied over the period after each tick, the channel's joints together (None: none).
        compensation: the measured ripple the feedforward subtracted at each tick (None: none).
        qpos: the whole qpos at each tick (ticks, nq), when the model has joints no channel covers (None: x and y hold every joint).
        ticks: how many ticks ran.
        diverged: a position left the divergence limit, went non-finite, the force to apply
            was non-finite or beyond `MAX_FORCE`, or MuJoCo warned.
        reason: why it diverged ("" if it did not).
        interrupted: Ctrl-C (or SIGTERM) stopped the run after `ticks` ticks.
        failure: the user's law failed at tick `ticks`: (what, the exception or None); None if it did not.
    """

    x: np.ndarray
    xm: np.ndarray
    v: np.ndarray
    y: np.ndarray
    integral: np.ndarray
    command: np.ndarray
    applied: np.ndarray
    ticks: int
    diverged: bool
    reason: str = ""
    interrupted: bool = False
    feedback: np.ndarray | None = None
    disturbance: np.ndarray | None = None
    compensation: np.ndarray | None = None
    qpos: np.ndarray | None = None
    failure: tuple[str, BaseException | None] | None = None


Progress = Callable[[LoopData], None]


def _buffer(values: np.ndarray | None, n: int) -> array:
    """Plain doubles (8 bytes each, no float objects) that numpy reads without a copy: `values`, or n zeros."""
    return array("d", bytes(8 * n)) if values is None else array("d", np.ascontiguousarray(values, dtype=float).tobytes())


def _columns(values: np.ndarray | None, n: int, nc: int) -> list[array]:
    """One buffer per channel of a (ticks, N) array (None: zeros)."""
    if values is None:
        return [array("d", bytes(8 * n)) for _ in range(nc)]
    values = np.asarray(values, dtype=float).reshape(n, nc)
    return [_buffer(values[:, j], n) for j in range(nc)]


def _as_float(out) -> float | None:
    """A law's output for one channel as a float (a Python or numpy real number), else None."""
    if isinstance(out, bool):
        return None
    if isinstance(out, (int, float)):
        return float(out)
    if getattr(out, "shape", None) == () and getattr(out, "dtype", None) is not None and out.dtype.kind in "iuf":
        return float(out)
    return None


def run(
    plant,
    gains: Gains,
    r: np.ndarray,
    open_loop: np.ndarray,
    progress: Progress | None = None,
    progress_every: float = 0.25,
    noise: np.ndarray | None = None,
    extras: Extras | None = None,
    excitation: np.ndarray | None = None,
    hold: np.ndarray | None = None,
) -> LoopData:
    """Run the sampled loop for ``len(r)`` ticks.

    Args:
        plant: the compiled `ffbench.plant.Plant` (its channels, home pose and model).
        gains: feedback gains and loop timing, one value per channel.
        r: setpoint position at each tick (ticks, N) (for the integral); (ticks,) for one channel.
        open_loop: ``kp r + kv r' + Fff`` at each tick (ticks, N) [N]: the part of u_k
            that does not depend on the measurement (``Fff`` alone with a user's law).
        progress: called with the data so far (views, valid until the loop
            ends) about every `progress_every` seconds of wall time, for
            streaming; not called for the final data, which is returned.
        progress_every: wall-clock seconds between progress calls.
        noise: position noise added to the reading at each tick (ticks, N) (None: none).
        extras: a user's law and disturbances (None: the built-in law alone, the fast path).
        excitation: a force added to u_k at each tick before it enters the delay line (ticks, N)
            (None: none), as a drive's frequency-response tool injects it; with the built-in
            law it is folded into the open-loop part, so the fast path does not change.
        hold: each channel's command at rest before the run, what its delay line holds (None: zeros).
    """
    m = plant.model
    d = mujoco.MjData(m)
    d.qpos[:] = plant.home
    ch = plant.channels
    nc = len(ch)
    J = range(nc)
    n = len(r)
    nd = list(gains.delay_ticks)
    law_given = extras is not None and extras.law is not None
    if excitation is not None and not law_given:
        open_loop = np.asarray(open_loop, dtype=float).reshape(n, nc) + np.asarray(excitation, dtype=float).reshape(n, nc)
    R, C = _columns(r, n, nc), _columns(open_loop, n, nc)
    E = _columns(excitation, n, nc) if excitation is not None and law_given else None
    NS = _columns(noise, n, nc)
    X, XM, V, I = ([array("d", bytes(8 * n)) for _ in J] for _ in range(4))
    load = [c.qpos_a != c.qpos_b for c in ch]
    Y = [array("d", bytes(8 * n)) if load[j] else X[j] for j in J]  # a channel without a load: its other body is itself
    U = [array("d", bytes(8 * (n + nd[j]))) for j in J]
    for j in J:  # before the run the plant was at rest and held: the delay lines hold that command
        for i in range(nd[j]):
            U[j][i] = 0.0 if hold is None else float(hold[j])
    mb = [bool(b) for b in gains.measure_b]
    iq = [c.qpos_b if b else c.qpos_a for c, b in zip(ch, mb)]
    iv = [c.dof_b if b else c.dof_a for c, b in zip(ch, mb)]
    io = [c.qpos_a if b else c.qpos_b for c, b in zip(ch, mb)]
    act = [c.actuator for c in ch]
    names = plant.joints
    units = plant.units
    qres, diff, rate = list(gains.resolution), list(gains.velocity_difference), gains.rate
    previous = [0.0] * nc  # the last readings, for velocity by difference
    # Memoryviews of MuJoCo's own buffers: indexing them reads and writes plain floats.
    qpos, qvel, ctrl = memoryview(d.qpos), memoryview(d.qvel), memoryview(d.ctrl)
    step, nstep = mujoco.mj_step, gains.steps_per_tick
    warnings = [d.warning[i] for i in _BAD]
    kp, kv, kidt = list(gains.kp), list(gains.kv), [k / rate for k in gains.ki]
    fl, lim = list(gains.force_limit), gains.divergence_limit
    flm, clips = [min(f, MAX_FORCE) for f in fl], [f < MAX_FORCE for f in fl]
    integral = [0.0] * nc
    ticks, diverged, reason, interrupted, failure = n, False, "", False, None
    covered = {c.qpos_a for c in ch} | {c.qpos_b for c in ch}
    Q = np.zeros((n, m.nq)) if m.nq > len(covered) else None  # joints no channel covers: keep the whole qpos (the tool point)

    # MuJoCo's warnings (and streaming) are looked at every 256 ticks, or about every 2,560 physics steps if fewer.
    mask = min(_WARNING_MASK, (1 << max(0, (2560 // nstep).bit_length() - 1)) - 1)
    ex = extras or Extras()
    law = ex.law
    disturbed = ex.force_a is not None or ex.force_b is not None or bool(ex.ripples)
    extra = law is not None or disturbed
    FB = [array("d", bytes(8 * n)) for _ in J] if law is not None else None
    FD = [array("d", bytes(8 * n)) for _ in J] if disturbed else None
    FC = [array("d", bytes(8 * n)) for _ in J] if any(rp.measured for rp in ex.ripples) else None
    data = _views(X, XM, V, Y, I, U, nd, fl, FB, FD, FC, Q)
    if extra:
        qfrc = memoryview(d.qfrc_applied)
        dof_a, dof_b = [c.dof_a for c in ch], [c.dof_b for c in ch]
        qa, qb = [c.qpos_a for c in ch], [c.qpos_b for c in ch]
        two = [c.qpos_a != c.qpos_b for c in ch]
        DA, DB = _columns(ex.force_a, n, nc), _columns(ex.force_b, n, nc)
        ripples = [[(rp.force, rp.wavenumber, rp.phase, rp.on_b, rp.measured, rp.start) for rp in ex.ripples if rp.channel == j] for j in J]
        reading, info = ex.reading, ex.info
        fb_out = [0.0] * nc
        if law is not None:
            sp = ex.setpoint
            S_p, S_v, S_a, S_j, S_s = (_columns(np.broadcast_to(a, (n, nc)) if np.ndim(a) < 2 else a, n, nc)
                                       for a in (sp.position, sp.velocity, sp.acceleration, sp.jerk, np.broadcast_to(sp.snap, (n,)) if np.ndim(sp.snap) == 0 else sp.snap))
            RV = _columns(ex.reference_velocity, n, nc)
            one = nc == 1
            if one:
                S_p, S_v, S_a, S_j, S_s, RV, R0, C0 = S_p[0], S_v[0], S_a[0], S_j[0], S_s[0], RV[0], R[0], C[0]
            else:
                def frozen(values) -> np.ndarray:
                    out = np.array(values, dtype=float)
                    out.flags.writeable = False
                    return out
    next_progress = perf_counter() + progress_every
    k = 0
    # One channel and the built-in law alone, the common case: the same kernel with the channel's values in plain
    # locals (measured: the loop over channels costs about 2 us a tick more at N = 1, 6 % of bench_loop's throughput).
    one_fast = nc == 1 and not extra and Q is None
    # MuJoCo's warnings come to us (they end the run), not to a MUJOCO_LOG.TXT in the user's folder.
    with mujoco_warnings() as messages:
        try:
            if one_fast:
                x_q, y_q, v_q, a0, load0 = iq[0], io[0], iv[0], act[0], load[0]
                X0, XM0, V0, Y0, I0, U0, R0_, C0_, N0 = X[0], XM[0], V[0], Y[0], I[0], U[0], R[0], C[0], NS[0]
                nd0, kp0, kv0, ki0, q0, diff0 = nd[0], kp[0], kv[0], kidt[0], qres[0], diff[0]
                fl0, flm0, clips0, integral0, previous0 = fl[0], flm[0], clips[0], 0.0, 0.0
            for k in range(n) if one_fast else ():
                x = qpos[x_q]
                if not -lim < x < lim:
                    ticks, diverged, reason = k, True, f"the position left +-{lim:g} {units[0]} (physics.divergence_limit)"
                    break
                if load0:
                    y = qpos[y_q]
                    if not -lim < y < lim:
                        ticks, diverged, reason = k, True, f"the position left +-{lim:g} {units[0]} (physics.divergence_limit)"
                        break
                    Y0[k] = y
                xm = x + N0[k]
                if q0:
                    xm = floor(xm / q0 + 0.5) * q0
                if diff0:
                    v = (xm - previous0) * rate if k else 0.0
                    previous0 = xm
                else:
                    v = qvel[v_q]
                X0[k] = x
                XM0[k] = xm
                V0[k] = v
                integral0 += R0_[k] - xm
                I0[k] = integral0
                U0[k + nd0] = C0_[k] - kp0 * xm - kv0 * v + ki0 * integral0
                f = U0[k]
                if not -flm0 < f < flm0:
                    if clips0 and f == f:
                        f = fl0 if f > 0 else -fl0
                    else:
                        ticks, diverged, reason = k, True, _force_reason(f, 1, names[0], units[0])
                        break
                ctrl[a0] = f
                step(m, d, nstep)
                if not k & mask:
                    if any(w.number for w in warnings):
                        ticks, diverged = k + 1, True
                        break
                    if progress is not None and perf_counter() >= next_progress:
                        progress(data(k + 1, False))
                        next_progress = perf_counter() + progress_every
            for k in range(n) if not one_fast else ():
                for j in J:
                    x = qpos[iq[j]]
                    # Comparisons with NaN are false, so a non-finite state lands here too
                    # (a non-finite velocity makes the position non-finite one step later).
                    if not -lim < x < lim:
                        ticks, diverged = k, True
                        reason = f"the position{'' if nc == 1 else ' of ' + names[j]} left +-{lim:g} {units[j]} (physics.divergence_limit)"
                        break
                    if load[j]:  # the channel's other body (two-body plants): recorded and checked too
                        y = qpos[io[j]]
                        if not -lim < y < lim:
                            ticks, diverged = k, True
                            reason = f"the position{'' if nc == 1 else ' of ' + names[j] + ' or its load'} left +-{lim:g} {units[j]} (physics.divergence_limit)"
                            break
                        Y[j][k] = y
                    xm = x + NS[j][k]
                    q = qres[j]
                    if q:
                        xm = floor(xm / q + 0.5) * q
                    if diff[j]:
                        v = (xm - previous[j]) * rate if k else 0.0
                        previous[j] = xm
                    else:
                        v = qvel[iv[j]]
                    X[j][k] = x
                    XM[j][k] = xm
                    V[j][k] = v
                    integral[j] += R[j][k] - xm
                    I[j][k] = integral[j]
                    if not extra:  # the built-in law alone: command, delay line, limit and actuator in the same pass
                        line = U[j]
                        line[k + nd[j]] = C[j][k] - kp[j] * xm - kv[j] * v + kidt[j] * integral[j]
                        f = line[k]
                        if not -flm[j] < f < flm[j]:  # one comparison in the common case; then the limit, or a divergence
                            if clips[j] and f == f:
                                f = fl[j] if f > 0 else -fl[j]
                            else:
                                ticks, diverged, reason = k, True, _force_reason(f, nc, names[j], units[j])
                                break
                        ctrl[act[j]] = f
                if diverged:
                    break
                if extra:
                    t = k / rate
                    if law is not None:
                        reading.k, reading.t = k, t
                        if one:
                            xm, v = XM[0][k], V[0][k]
                            reading.position, reading.velocity = xm, v
                            reading.setpoint, reading.setpoint_velocity, reading.setpoint_acceleration = S_p[k], S_v[k], S_a[k]
                            reading.setpoint_jerk, reading.setpoint_snap = S_j[k], S_s[k]
                            reading.reference, reading.reference_velocity = R0[k], RV[k]
                            reading.force_feedforward = C0[k]
                            reading.force_applied = ctrl[act[0]] if k else 0.0
                            if two[0]:
                                if mb[0]:
                                    reading.position_a, reading.velocity_a, reading.position_b, reading.velocity_b = qpos[qa[0]], qvel[dof_a[0]], xm, v
                                else:
                                    reading.position_a, reading.velocity_a, reading.position_b, reading.velocity_b = xm, v, qpos[qb[0]], qvel[dof_b[0]]
                        else:
                            reading.position = frozen([XM[j][k] for j in J])
                            reading.velocity = frozen([V[j][k] for j in J])
                            reading.setpoint = frozen([S_p[j][k] for j in J])
                            reading.setpoint_velocity = frozen([S_v[j][k] for j in J])
                            reading.setpoint_acceleration = frozen([S_a[j][k] for j in J])
                            reading.setpoint_jerk = frozen([S_j[j][k] for j in J])
                            reading.setpoint_snap = frozen([S_s[j][k] for j in J])
                            reading.reference = frozen([R[j][k] for j in J])
                            reading.reference_velocity = frozen([RV[j][k] for j in J])
                            reading.force_feedforward = frozen([C[j][k] for j in J])
                            reading.force_applied = frozen([ctrl[a] if k else 0.0 for a in act])
                        info._k = k
                        try:
                            out = law(k, reading)
                        except KeyboardInterrupt:  # Ctrl-C or SIGTERM while the law ran: an interrupted run, not the law's failure
                            raise
                        except BaseException as exc:  # the user's code (sys.exit() too): reported as theirs, with the tick
                            ticks, failure = k, (describe(exc), exc)
                            break
                        problem = _law_output(out, nc, fb_out, names)
                        if problem:
                            ticks, failure = k, (problem, None)
                            break
                    for j in J:
                        if law is None:
                            u = C[j][k] - kp[j] * XM[j][k] - kv[j] * V[j][k] + kidt[j] * integral[j]
                        else:
                            fb = fb_out[j]
                            FB[j][k] = fb
                            u = C[j][k] + fb
                            if E is not None:
                                u += E[j][k]
                        if disturbed:
                            fa, fbd = DA[j][k], DB[j][k]
                            for amp, wn, ph, on_b, measured, start in ripples[j]:
                                if t >= start:
                                    f_r = amp * sin(wn * (qpos[qb[j]] if on_b else qpos[qa[j]]) + ph)
                                    if on_b:
                                        fbd += f_r
                                    else:
                                        fa += f_r
                                    if measured:  # the sensor's reading where it reads that joint, else the joint's
                                        seen = XM[j][k] if (on_b == mb[j]) else (qpos[qb[j]] if on_b else qpos[qa[j]])
                                        comp = amp * sin(wn * seen + ph)
                                        FC[j][k] += comp
                                        u -= comp
                            qfrc[dof_a[j]] = fa
                            if two[j]:
                                qfrc[dof_b[j]] = fbd
                            FD[j][k] = fa + fbd
                        U[j][k + nd[j]] = u
                    for j in J:
                        f = U[j][k]
                        if not -flm[j] < f < flm[j]:
                            if clips[j] and f == f:
                                f = fl[j] if f > 0 else -fl[j]
                            else:
                                ticks, diverged, reason = k, True, _force_reason(f, nc, names[j], units[j])
                                break
                        ctrl[act[j]] = f
                if diverged:
                    break
                if Q is not None:
                    Q[k] = d.qpos
                step(m, d, nstep)
                if not k & mask:
                    if any(w.number for w in warnings):
                        ticks, diverged = k + 1, True
                        break
                    if Q is not None and not np.all(np.abs(d.qpos) < lim):  # a joint no channel reads (a passive body)
                        ticks, diverged, reason = k + 1, True, f"a joint that no actuator drives left +-{lim:g} (physics.divergence_limit)"
                        break
                    if progress is not None and perf_counter() >= next_progress:
                        progress(data(k + 1, False))
                        next_progress = perf_counter() + progress_every
            if not diverged and failure is None and any(w.number for w in warnings):
                diverged = True
        except KeyboardInterrupt:  # Ctrl-C or SIGTERM: stop here and keep what ran
            ticks, interrupted = min(k, n), True
    if diverged and not reason:
        reason = "MuJoCo: " + (messages[0] if messages else "a warning about the state")
    return data(ticks, diverged, reason, interrupted, failure)


def _force_reason(f: float, nc: int, name: str, unit: str) -> str:
    u = "N m" if unit == "rad" else "N"
    return f"the force to apply{'' if nc == 1 else ' to ' + name} is {f:g} {u}: non-finite or beyond MuJoCo's limit of {MAX_FORCE:g} {u}"


def _law_output(out, nc: int, into: list[float], names: tuple[str, ...] | list[str] = ()) -> str:
    """Check a law's output (a force, or one per channel) into `into`; the problem in words, or ""."""
    if nc == 1:
        values = [out]
    else:
        try:
            values = list(out) if not isinstance(out, (str, bytes)) else None
        except TypeError:
            values = None
        if values is None or len(values) != nc:
            return f"returned {type(out).__name__} {out!r:.60}: expected {nc} forces, one per joint"
    for j, value in enumerate(values):
        f = _as_float(value)
        joint = "" if nc == 1 else f" (joint {names[j] if j < len(names) else j})"
        if f is None:
            return f"returned {type(value).__name__} {value!r:.60}, not a number" + joint
        if not -MAX_FORCE < f < MAX_FORCE:
            return f"returned {f!r}: not a finite force below {MAX_FORCE:g} N" + joint
        into[j] = f
    return ""


def _views(X, XM, V, Y, I, U, nd: list[int], fl: list[float], FB=None, FD=None, FC=None, Q=None):
    """A function making LoopData of the first `ticks` ticks from the loop's buffers."""
    nc = len(X)

    def cols(bufs, ticks: int, lo=None) -> np.ndarray:
        if bufs is None:
            return None
        out = np.empty((ticks, nc))
        for j, b in enumerate(bufs):
            start = 0 if lo is None else lo[j]
            out[:, j] = np.frombuffer(b, dtype=float)[start:start + ticks]
        return out

    def data(ticks: int, diverged: bool, reason: str = "", interrupted: bool = False, failure=None) -> LoopData:
        applied = cols(U, ticks)
        return LoopData(
            x=cols(X, ticks),
            xm=cols(XM, ticks),
            v=cols(V, ticks),
            y=cols(Y, ticks),
            integral=cols(I, ticks),
            command=cols(U, ticks, nd),
            applied=np.clip(applied, -np.array(fl), np.array(fl)),
            ticks=ticks,
            diverged=diverged,
            reason=reason,
            interrupted=interrupted,
            feedback=cols(FB, ticks),
            disturbance=cols(FD, ticks),
            compensation=cols(FC, ticks),
            qpos=None if Q is None else Q[:ticks],
            failure=failure,
        )

    return data
