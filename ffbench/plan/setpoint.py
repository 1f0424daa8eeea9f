"""Setpoints: position and its derivatives as functions of time.

Point-to-point moves are piecewise polynomials with a constant highest
derivative per segment (`Piecewise`): orders 2 and 3 take their segments from
ruckig's offline profile (exact jerk per phase), order 1 is a constant-velocity
ramp, order 0 a step, order 4 the jerk-limited profile smoothed by a moving
average (`smooth`, exact: constant snap per segment). A cosine path is
analytic (`Cosine`). Both sample
vectorised at any times, so the feedforward can look ahead between ticks.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
from ruckig import InputParameter, Result, Ruckig, Trajectory as RuckigTrajectory

from ..errors import InputError
from ..scenario import Scenario, Trajectory

DERIVATIVES = ("position", "velocity", "acceleration", "jerk", "snap")


@dataclass(frozen=True)
class Samples:
    """A setpoint sampled at times ``t`` [s]: position [m] and derivatives up to snap [m/s^4].

    Each derivative is an array (ticks,) for one joint, or (ticks, joints) for several.
    """

    t: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    jerk: np.ndarray
    snap: np.ndarray

    def joint(self, j: int) -> "Samples":
        """Joint j's samples, as a one-joint setpoint's ((ticks,) arrays)."""
        if np.ndim(self.position) == 1:
            return self
        return Samples(self.t, *(np.broadcast_to(getattr(self, name), np.shape(self.position))[:, j] for name in DERIVATIVES))


class Setpoint(Protocol):
    """Anything that samples a setpoint at given times."""

    #: time at which the setpoint comes to rest for good [s] (inf: never).
    end: float

    def sample(self, t: np.ndarray) -> Samples: ...


@dataclass(frozen=True)
class Piecewise:
    """A piecewise polynomial: segment i starts at ``t0[i]`` in state ``state[i]``.

    ``state[i] = (p, v, a, j, s)`` at the start of the segment; the snap ``s``
    is constant over it. Before the first segment the setpoint rests at the
    first segment's position; the last segment lasts for ever. States may jump
    between segments (a step, a velocity jump): sampling is right-continuous.
    """

    t0: np.ndarray
    state: np.ndarray
    end: float

    def sample(self, t: np.ndarray) -> Samples:
        t = np.asarray(t, dtype=float)
        i = np.clip(np.searchsorted(self.t0, t, side="right") - 1, 0, len(self.t0) - 1)
        h = np.maximum(t - self.t0[i], 0.0)
        p, v, a, j, s = (self.state[i, n] for n in range(5))
        return Samples(
            t=t,
            position=p + h * (v + h * (a / 2 + h * (j / 6 + h * s / 24))),
            velocity=v + h * (a + h * (j / 2 + h * s / 6)),
            acceleration=a + h * (j + h * s / 2),
            jerk=j + h * s,
            snap=s + 0.0 * h,
        )

    def integral(self, t: np.ndarray) -> np.ndarray:
        """The antiderivative of the position (from the first breakpoint) [m s]."""
        t = np.asarray(t, dtype=float)
        widths = np.diff(self.t0)
        p, v, a, j, s = (self.state[:-1, n] for n in range(5))
        w = widths
        full = w * (p + w * (v / 2 + w * (a / 6 + w * (j / 24 + w * s / 120))))
        cum = np.concatenate([[0.0], np.cumsum(full)])
        i = np.clip(np.searchsorted(self.t0, t, side="right") - 1, 0, len(self.t0) - 1)
        h = np.maximum(t - self.t0[i], 0.0)
        p, v, a, j, s = (self.state[i, n] for n in range(5))
        return cum[i] + h * (p + h * (v / 2 + h * (a / 6 + h * (j / 24 + h * s / 120))))


def smooth(base: Piecewise, window: float) -> Piecewise:
    """The moving average of `base` over `window` seconds, exactly: it gains one order.

    s(t) = (1/T) int_(t-T)^t p, so s^(n) = (p^(n-1)(t) - p^(n-1)(t-T)) / T: a
    constant-jerk profile becomes one with constant snap between the
    breakpoints of the original and those shifted by T.
    """
    T = window

    def on_breakpoints(times: np.ndarray) -> np.ndarray:
        # t0 + T - T may land a rounding error before t0, in the previous phase: put it back on t0.
        i = np.clip(np.searchsorted(base.t0, times), 0, len(base.t0) - 1)
        for j in (i, np.maximum(i - 1, 0)):
            close = np.abs(times - base.t0[j]) <= 1e-9 * max(1.0, T)
            times = np.where(close, base.t0[j], times)
        return times

    knots = np.unique(np.concatenate([base.t0, base.t0 + T]))
    now, before = base.sample(on_breakpoints(knots)), base.sample(on_breakpoints(knots - T))
    state = np.column_stack(
        [
            (base.integral(knots) - base.integral(knots - T)) / T,
            (now.position - before.position) / T,
            (now.velocity - before.velocity) / T,
            (now.acceleration - before.acceleration) / T,
            (now.jerk - before.jerk) / T,
        ]
    )
    return Piecewise(t0=knots, state=state, end=base.end + T)


@dataclass(frozen=True)
class Cosine:
    """r(t) = amplitude (1 - cos(w (t - start))) for t >= start, at rest (0) before."""

    amplitude: float
    frequency: float
    start: float
    end: float = math.inf

    def sample(self, t: np.ndarray) -> Samples:
        t = np.asarray(t, dtype=float)
        w = 2 * math.pi * self.frequency
        on = t >= self.start
        phase = w * (t - self.start)
        c, s = np.cos(phase) * on, np.sin(phase) * on
        amp = self.amplitude
        return Samples(
            t=t,
            position=amp * (on - c),
            velocity=amp * w * s,
            acceleration=amp * w**2 * c,
            jerk=-amp * w**3 * s,
            snap=-amp * w**4 * c,
        )


# -- point-to-point moves ---------------------------------------------------------


def _ruckig_segments(tr: Trajectory, source: str) -> tuple[list[float], list[list[float]]]:
    """Phase start times and states of a ruckig profile from rest to rest over `tr.distance`."""
    inp = InputParameter(1)
    inp.current_position = [0.0]
    inp.target_position = [tr.distance]
    inp.max_velocity = [tr.max_velocity]
    inp.max_acceleration = [tr.max_acceleration]
    inp.max_jerk = [tr.max_jerk if tr.order == 3 else math.inf]
    traj = RuckigTrajectory(1)
    limits = (f"distance {tr.distance:g} m, max_velocity {tr.max_velocity:g} m/s, max_acceleration {tr.max_acceleration:g} m/s^2"
              + (f", max_jerk {tr.max_jerk:g} m/s^3" if tr.order == 3 else ""))
    try:
        result = Ruckig(1).calculate(inp, traj)
    except Exception as exc:  # RuckigError: its numerics fail on limits many orders of magnitude apart
        detail = " ".join(str(exc).split()).split(" input:")[0]
        raise InputError(source, "trajectory", f"ruckig cannot plan this move ({limits}): {detail}; bring the limits closer to the distance's scale") from None
    if result != Result.Working:
        raise InputError(source, "trajectory", f"ruckig cannot plan this move ({limits}): {result}")
    if not all(math.isfinite(x) for k in range(7) for x in (traj.profiles[0][0].t[k], traj.profiles[0][0].p[k], traj.profiles[0][0].v[k], traj.profiles[0][0].a[k])):
        raise InputError(source, "trajectory", f"ruckig planned a move with non-finite phases ({limits}): bring the limits closer to the distance's scale")
    prof = traj.profiles[0][0]
    times, states, t = [], [], 0.0
    for k in range(7):
        if prof.t[k] > 0:
            times.append(t)
            states.append([prof.p[k], prof.v[k], prof.a[k], prof.j[k], 0.0])
            t += prof.t[k]
    times.append(t)
    states.append([tr.distance, 0.0, 0.0, 0.0, 0.0])
    return times, states


def _single_move(tr: Trajectory, source: str) -> tuple[list[float], list[list[float]]]:
    """Segments of one move from 0 to `tr.distance`, starting at time 0."""
    if tr.order == 0:
        return [0.0], [[tr.distance, 0, 0, 0, 0]]
    if tr.order == 1:
        v = math.copysign(tr.max_velocity, tr.distance)
        return [0.0, abs(tr.distance) / tr.max_velocity], [[0, v, 0, 0, 0], [tr.distance, 0, 0, 0, 0]]
    return _ruckig_segments(tr, source)


def point_to_point(tr: Trajectory, source: str = "<dict>") -> Piecewise:
    """The move of `tr` (order 0-4), optionally there and back with a pause.

    Order 4 is the order-3 (jerk-limited) move smoothed by a moving average of
    T = max_jerk / max_snap, which keeps velocity, acceleration and jerk within
    their limits and bounds the snap by max_jerk / T = max_snap, unless the
    jerk reverses within T; then T is doubled, which bounds it again.
    """
    if tr.order == 4:
        base = point_to_point(dataclasses.replace(tr, order=3), source)
        window = tr.max_jerk / tr.max_snap
        sm = smooth(base, window)
        if np.max(np.abs(sm.state[:, 4])) > tr.max_snap * (1 + 1e-9):
            sm = smooth(base, 2 * window)
        return sm
    times, states = _single_move(tr, source)
    move_time = times[-1]
    t0 = [tr.start + t for t in times]
    st = [list(map(float, s)) for s in states]
    if tr.back_and_forth:
        back = tr.start + move_time + tr.pause
        t0 = t0 + [back + t for t in times]
        st = st + [[tr.distance - s[0], *(-x for x in s[1:])] for s in states]
    # The rest state before the move.
    t0 = [min(0.0, tr.start) - 1.0] + t0
    st = [[0.0, 0, 0, 0, 0]] + st
    end = t0[-1]
    return Piecewise(t0=np.array(t0), state=np.array(st, dtype=float), end=end)


def sequence(moves: list[Trajectory], start: float, source: str = "<dict>") -> Piecewise:
    """A program of moves, each planned from rest (ruckig), one after the other, each followed by its pause."""
    t0, states = [min(0.0, start) - 1.0], [[0.0, 0, 0, 0, 0]]
    t, x = start, 0.0
    for move in moves:
        one = point_to_point(move, source)
        keep = one.t0 > one.t0[0]  # drop the rest state before the move
        t0 += list(t + one.t0[keep])
        st = one.state[keep].copy()
        st[:, 0] += x
        states += st.tolist()
        t, x = t + one.end + move.pause, x + move.distance
    return Piecewise(t0=np.array(t0), state=np.array(states, dtype=float), end=t0[-1])


@dataclass(frozen=True)
class Sampled:
    """A setpoint from samples (a CSV): a quintic interpolant, or the given derivatives.

    Between the samples: ``scipy.interpolate.make_interp_spline`` of degree 5,
    whose derivatives up to snap are continuous up to the 4th; for a smooth
    profile sampled every h its error is O(h^6) in position and O(h^(6-n))
    in the n-th derivative. Where consecutive samples repeat a position (a
    dwell) the setpoint rests exactly there, and each move between dwells
    (or the file's ends, where the setpoint rests too) is its own spline,
    clamped to start and stop at rest (zero velocity and acceleration), so a
    dwell has no ringing of the interpolant. Given derivative columns (velocity,
    acceleration, jerk) are used instead: ``BPoly.from_derivatives`` matches
    position and every given derivative at every sample (a Hermite
    interpolant), so samples of an exact profile are reproduced exactly at
    the samples. Before the first sample the setpoint rests at the first
    position; after the last it holds the last position, at rest.
    """

    t_samples: np.ndarray
    interpolant: object
    end: float
    given: np.ndarray | None = None  # the file's columns (position, then the derivatives it gives), one row per sample

    def sample(self, t: np.ndarray) -> Samples:
        t = np.asarray(t, dtype=float)
        lo, hi = self.t_samples[0], self.t_samples[-1]
        inside = (t >= lo) & (t <= hi)
        tc = np.clip(t, lo, hi)
        f = self.interpolant
        values = [np.asarray(f(tc, n), dtype=float) * (1.0 if n == 0 else inside) for n in range(5)]
        if self.given is not None:  # at a sample's time, the sample itself (the interpolant's rounding aside)
            i = np.clip(np.searchsorted(self.t_samples, t), 0, len(self.t_samples) - 1)
            at = self.t_samples[i] == t
            for n in range(self.given.shape[1]):
                values[n] = np.where(at, self.given[i, n], values[n])
        return Samples(t, *values)


@dataclass(frozen=True)
class _Moves:
    """Quintic splines of the moves between dwells; the dwells themselves exactly at rest."""

    t: np.ndarray
    x: np.ndarray
    splines: tuple  # (t_start, t_end, spline) of each move

    def __call__(self, tc: np.ndarray, nu: int) -> np.ndarray:
        i = np.clip(np.searchsorted(self.t, tc, side="right") - 1, 0, len(self.t) - 1)
        out = self.x[i] if nu == 0 else np.zeros_like(tc)
        for lo, hi, spline in self.splines:
            inside = (tc >= lo) & (tc <= hi)
            if np.any(inside):
                out = np.where(inside, spline(np.where(inside, tc, lo), nu), out)
        return out


def _quintic_moves(t: np.ndarray, x: np.ndarray, source: str, key: str, path: Path) -> _Moves:
    from scipy.interpolate import make_interp_spline

    resting = x[1:] == x[:-1]  # interval i, between samples i and i + 1
    splines, i, n = [], 0, len(t)
    rest = [(1, 0.0), (2, 0.0)]
    while i < n - 1:
        if resting[i]:
            i += 1
            continue
        j = i
        while j < n - 1 and not resting[j]:
            j += 1
        try:
            spline = make_interp_spline(t[i : j + 1], x[i : j + 1], k=5, bc_type=(rest, rest))
        except (ValueError, np.linalg.LinAlgError) as exc:  # for example times of 0 and 1e300 s: a singular collocation
            raise InputError(source, key, f"{path}: the samples of t = {t[i]:g} to {t[j]:g} s cannot be interpolated ({' '.join(str(exc).split())})") from None
        splines.append((t[i], t[j], spline))
        i = j
    return _Moves(t, x, tuple(splines))


def from_file(path: Path, source: str = "<dict>", key: str = "trajectory.path", joints: tuple[str, ...] = ()) -> "Sampled | JointSpace":
    """The setpoint of a CSV file: columns t and position, optionally velocity, acceleration, jerk.

    For several joints (`joints`) the columns are ``position_<joint>`` (and ``velocity_<joint>``, ...), one
    set per joint, and the setpoint is a `JointSpace` of one `Sampled` per joint.
    """
    try:
        text = path.read_text(encoding="utf-8-sig")  # a spreadsheet's byte-order mark is not part of the first column's name
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(source, key, f"cannot read {str(path)!r}: {exc.strerror if isinstance(exc, OSError) else exc}") from None
    every = text.splitlines()
    first = next((i for i, line in enumerate(every) if line.strip() and not line.lstrip().startswith("#")), len(every))
    if first >= len(every) or not any(line.strip() and not line.lstrip().startswith("#") for line in every[first + 1:]):
        raise InputError(source, key, f"{path}: expected a header row and samples")
    header = [h.strip() for h in every[first].split(",")]
    bases = ("position", "velocity", "acceleration", "jerk")
    suffixes = [f"_{j}" for j in joints] if joints else [""]
    known = ("t",) + tuple(b + x for x in suffixes for b in bases)
    for name in header:
        if name not in known:
            raise InputError(source, key, f"{path}: unknown column {name!r}; columns are {', '.join(known)}" + _separator_hint(every[first]))
    for name in ("t",) + tuple(f"position{x}" for x in suffixes):
        if name not in header:
            raise InputError(source, key, f"{path}: missing column {name!r} (t and {', '.join(f'position{x}' for x in suffixes)} are required)")
    if len(set(header)) != len(header):
        raise InputError(source, key, f"{path}: a column appears twice")
    numbered = [(i + 1, line) for i, line in enumerate(every) if i > first and line.strip() and not line.lstrip().startswith("#")]
    lineno = [n for n, _ in numbered]  # the file's line number of each sample (comment and blank lines skipped)
    data = _numbers([line for _, line in numbered], len(header))
    if data is None:  # numpy's parser refused a line: find it, and say what is wrong with it
        rows = []
        for i, line in numbered:
            cells = line.split(",")
            if len(cells) != len(header):
                raise InputError(source, key, f"{path}: line {i}: {len(cells)} values for {len(header)} columns" + _separator_hint(line))
            try:
                rows.append([float(c) for c in cells])
            except ValueError:
                raise InputError(source, key, f"{path}: line {i}: not a number in {line.strip()!r}") from None
        data = np.array(rows, dtype=float)
    if not np.all(np.isfinite(data)):
        bad = lineno[int(np.flatnonzero(~np.all(np.isfinite(data), axis=1))[0])]
        raise InputError(source, key, f"{path}: line {bad}: NaN or infinite value")
    col = {name: data[:, i] for i, name in enumerate(header)}
    t = col["t"]
    if len(t) < 2 or np.any(np.diff(t) <= 0):
        raise InputError(source, key, f"{path}: t must increase strictly from sample to sample" + (" (it needs two samples)" if len(t) < 2 else
                         f" (line {lineno[int(np.flatnonzero(np.diff(t) <= 0)[0]) + 1]})"))
    each = [_sampled(t, {b: col[b + x] for b in bases if b + x in col}, source, key, path) for x in suffixes]
    return JointSpace(tuple(each), end=max(e.end for e in each)) if joints else each[0]


def _separator_hint(line: str) -> str:
    """For a line split on commas that holds semicolons or tabs instead: the words that say the separator is a comma."""
    return "" if "," in line or not (";" in line or "\t" in line) else " (the columns are separated by commas, not semicolons or tabs)"


def _numbers(lines: list[str], columns: int) -> np.ndarray | None:
    """The samples' lines (comment and blank lines among them skipped) as a (rows, columns) array by numpy's C parser
    (a million rows in about a second; float() line by line took 15 s), or None where it refuses a line or finds
    none (the caller finds the line and names it)."""
    import io
    import warnings

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "input contained no data": None, and the caller's check says so
            data = np.loadtxt(io.StringIO("\n".join(lines)), delimiter=",", dtype=float, ndmin=2, comments=None)
    except ValueError:
        return None
    return data if data.ndim == 2 and data.shape[0] >= 1 and data.shape[1] == columns else None


def hermite(t: np.ndarray, values: np.ndarray):
    """``scipy.interpolate.BPoly.from_derivatives(t, values)`` (values: (samples, derivatives)), built for all intervals at once.

    The same Bernstein coefficients as scipy's ``_construct_from_derivatives``, which loops over the
    intervals in Python (1.5 s for 12,001 samples against milliseconds here).
    """
    from scipy.interpolate import BPoly
    from scipy.special import comb, poch

    n = values.shape[1]
    k = 2 * n  # scipy's n: the coefficients of a polynomial of degree 2 n - 1
    h = np.diff(t)
    ya, yb = values[:-1].T, values[1:].T
    c = np.empty((2 * n, len(h)))
    for q in range(n):
        c[q] = ya[q] / poch(k - q, q) * h**q
        for j in range(q):
            c[q] -= (-1) ** (j + q) * comb(q, j) * c[j]
    for q in range(n):
        c[-q - 1] = yb[q] / poch(k - q, q) * (-1) ** q * h**q
        for j in range(q):
            c[-q - 1] -= (-1) ** (j + 1) * comb(q, j + 1) * c[-q + j]
    return BPoly(c, t)


def _sampled(t: np.ndarray, col: dict[str, np.ndarray], source: str, key: str, path: Path) -> Sampled:
    """One joint's setpoint from its CSV columns (position, and the derivatives given)."""
    given = [name for name in ("velocity", "acceleration", "jerk") if name in col]
    if given:
        order = ("position", "velocity", "acceleration", "jerk")
        n = max(order.index(g) for g in given)
        missing = [order[i] for i in range(1, n + 1) if order[i] not in col]
        if missing:
            raise InputError(source, key, f"{path}: {given[-1]} given without {', '.join(missing)}: give the derivatives in order")
        values = np.column_stack([col[order[i]] for i in range(n + 1)])
        return Sampled(t_samples=t, interpolant=hermite(t, values), end=float(t[-1]), given=values)
    return Sampled(t_samples=t, interpolant=_quintic_moves(t, col["position"], source, key, path), end=float(t[-1]), given=col["position"][:, None])


def build(scenario: Scenario, joints: tuple[str, ...] = ()) -> Setpoint:
    """The setpoint of a scenario's one joint; for the cosine and file kinds also of several `joints` (a `JointSpace`)."""
    tr = scenario.trajectory
    if tr.kind == "cosine":
        if joints:
            amplitude, frequency = (np.broadcast_to(np.asarray(v, dtype=float), (len(joints),)) for v in (tr.amplitude, tr.frequency))
            return JointSpace(tuple(Cosine(float(a), float(f), tr.start) for a, f in zip(amplitude, frequency)), end=math.inf)
        return Cosine(tr.amplitude, tr.frequency, tr.start)
    if tr.kind == "sequence":
        from ..scenario import move_trajectories

        return sequence(move_trajectories(scenario), tr.start, scenario.source)
    if tr.kind == "file":
        path = Path(tr.path)
        if not path.is_absolute() and scenario.source not in ("<dict>", ""):
            path = Path(scenario.source).parent / path
        return from_file(path, scenario.source, joints=joints)
    return point_to_point(tr, scenario.source)


def phases(sp: Samples) -> np.ndarray:
    """The motion phase of each sample, as an index into `ffbench.results.trace.PHASES`.

    at rest (0): no velocity, acceleration, jerk or snap; accelerating (1): speed
    rising (including starting from rest, which a jerk- or snap-limited move does
    with only its jerk or snap non-zero at the first tick); constant velocity (2);
    decelerating (3): speed falling. Thresholds are 1e-9 of the profile's peak of
    each derivative, so rounding inside a phase does not flip it.
    """
    v, a = sp.velocity, sp.acceleration
    j, s = np.broadcast_to(sp.jerk, v.shape), np.broadcast_to(sp.snap, v.shape)

    def nonzero(x: np.ndarray) -> np.ndarray:
        return np.abs(x) > 1e-9 * max(float(np.max(np.abs(x), initial=0.0)), 1e-12)

    moving = nonzero(v)
    pushing = nonzero(a)
    starting = ~moving & ~pushing & (nonzero(j) | nonzero(s))
    out = np.zeros(len(v), dtype=np.int8)
    out[(pushing & ((a * v > 0) | ~moving)) | starting] = 1
    out[moving & ~pushing] = 2
    out[moving & pushing & (a * v < 0)] = 3
    return out


# -- joint space (several joints) -------------------------------------------------


@dataclass(frozen=True)
class JointSpace:
    """A setpoint per channel (one-joint setpoints: `Piecewise`, `Cosine`, shaped ones...), sampled together.

    Its samples are (ticks, joints) arrays; a plant of one joint has one.
    """

    joints: tuple
    end: float

    def sample(self, t: np.ndarray) -> Samples:
        t = np.asarray(t, dtype=float)
        each = [p.sample(t) for p in self.joints]
        return Samples(t, *(np.column_stack([np.broadcast_to(np.asarray(getattr(e, name), dtype=float), t.shape) for e in each])
                            for name in DERIVATIVES))


@dataclass(frozen=True)
class JointMove:
    """One joint-space move: from `start` to `target` within per-joint limits (arrays of one value per joint)."""

    order: int
    start: np.ndarray
    target: np.ndarray
    max_velocity: np.ndarray
    max_acceleration: np.ndarray
    max_jerk: np.ndarray
    max_snap: np.ndarray


def _ruckig_joint_segments(mv: JointMove, source: str) -> list[tuple[list[float], list[list[float]]]]:
    """Per joint, phase start times and states of ruckig's time-synchronised multi-DoF profile from rest to rest."""
    n = len(mv.start)
    inp = InputParameter(n)
    inp.current_position = list(map(float, mv.start))
    inp.target_position = list(map(float, mv.target))
    inp.max_velocity = list(map(float, mv.max_velocity))
    inp.max_acceleration = list(map(float, mv.max_acceleration))
    inp.max_jerk = list(map(float, mv.max_jerk)) if mv.order == 3 else [math.inf] * n
    traj = RuckigTrajectory(n)
    try:
        result = Ruckig(n).calculate(inp, traj)
    except Exception as exc:
        detail = " ".join(str(exc).split()).split(" input:")[0]
        raise InputError(source, "trajectory", f"ruckig cannot plan this joint-space move: {detail}; bring the limits closer to the move's scale") from None
    if result != Result.Working:
        raise InputError(source, "trajectory", f"ruckig cannot plan this joint-space move: {result}")
    out = []
    for j in range(n):
        prof = traj.profiles[0][j]
        times, states, t = [], [], 0.0
        for k in range(7):
            if not all(math.isfinite(x) for x in (prof.t[k], prof.p[k], prof.v[k], prof.a[k])):
                raise InputError(source, "trajectory", "ruckig planned a joint-space move with non-finite phases: bring the limits closer to the move's scale")
            if prof.t[k] > 0:
                times.append(t)
                states.append([prof.p[k], prof.v[k], prof.a[k], prof.j[k], 0.0])
                t += prof.t[k]
        times.append(t)
        states.append([float(mv.target[j]), 0.0, 0.0, 0.0, 0.0])
        out.append((times, states))
    return out


def _joint_move_segments(mv: JointMove, source: str) -> list[tuple[list[float], list[list[float]]]]:
    """Per joint, the segments of one move starting at time 0 (orders 0 to 3)."""
    d = mv.target - mv.start
    if mv.order == 0:
        return [([0.0], [[float(mv.target[j]), 0, 0, 0, 0]]) for j in range(len(d))]
    if mv.order == 1:  # every joint at constant velocity, all taking the slowest joint's time
        T = float(np.max(np.abs(d) / mv.max_velocity))
        if T == 0:
            return [([0.0], [[float(mv.target[j]), 0, 0, 0, 0]]) for j in range(len(d))]
        return [([0.0, T], [[float(mv.start[j]), float(d[j] / T), 0, 0, 0], [float(mv.target[j]), 0, 0, 0, 0]]) for j in range(len(d))]
    return _ruckig_joint_segments(mv, source)


def joint_window(mv: JointMove) -> float:
    """The order-4 smoothing window shared by every joint (so they stay synchronised): max_j max_jerk_j / max_snap_j."""
    return float(np.max(mv.max_jerk / mv.max_snap))


def joint_space(moves: list[JointMove], start: float, pause: list[float], source: str = "<dict>") -> JointSpace:
    """A program of joint-space moves, each from rest to rest, every joint starting and ending together.

    Orders 1 to 3 are ruckig's time-synchronised multi-DoF profiles (order 1 a
    synchronised ramp); order 4 smooths the order-3 profile of each joint by
    one moving average whose window keeps every joint's snap within its limit
    (`joint_window`, doubled if a jerk reverses within it, as for one joint).
    Each move is followed by its pause.
    """
    n = len(moves[0].start)
    t0 = [[min(0.0, start) - 1.0] for _ in range(n)]
    st = [[[float(moves[0].start[j]), 0, 0, 0, 0]] for j in range(n)]
    t = start
    for mv, rest in zip(moves, pause):
        if mv.order == 4:
            base_mv = dataclasses.replace(mv, order=3)
            segments = _joint_move_segments(base_mv, source)
            bases = [Piecewise(np.array([-1.0] + times), np.array([[float(mv.start[j]), 0, 0, 0, 0]] + states, dtype=float), times[-1])
                     for j, (times, states) in enumerate(segments)]
            window = joint_window(mv)
            smoothed = [smooth(b, window) for b in bases]
            if any(np.max(np.abs(sm.state[:, 4])) > mv.max_snap[j] * (1 + 1e-9) for j, sm in enumerate(smoothed)):
                smoothed = [smooth(b, 2 * window) for b in bases]
            duration = max(sm.end for sm in smoothed)
            for j, sm in enumerate(smoothed):
                keep = sm.t0 >= -1e-12  # from the move's start: the rest before it is the previous move's end
                t0[j] += list(t + sm.t0[keep])
                st[j] += sm.state[keep].tolist()
        else:
            segments = _joint_move_segments(mv, source)
            duration = max(times[-1] for times, _ in segments)
            for j, (times, states) in enumerate(segments):
                t0[j] += [t + x for x in times]
                st[j] += [list(map(float, s)) for s in states]
        t += duration + rest
    pieces = tuple(Piecewise(t0=np.array(t0[j]), state=np.array(st[j], dtype=float), end=t0[j][-1]) for j in range(n))
    return JointSpace(pieces, end=max(p.end for p in pieces))
