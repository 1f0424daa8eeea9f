"""A machine's log as `ffbench fit` reads it: the plants it fits, the CSV's columns and checks, the fitting windows."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from ..errors import InputError


#: --plant names -> the lumped kind, its built-in model, the fitted [plant] keys.
PLANTS = {
    "sliding_mass": ("sliding_mass", "sliding_mass", ("mass", "viscous", "coulomb")),
    "hinge": ("rotary_inertia", "hinge", ("inertia", "viscous", "coulomb")),
    "two_mass": ("two_mass", "two_mass", ("mass_a", "mass_b", "stiffness", "damping", "viscous", "coulomb")),
    "two_inertia": ("two_inertia", "two_inertia", ("inertia_a", "inertia_b", "stiffness", "damping", "viscous", "coulomb")),
}
def two_body(kind: str) -> bool:
    """Whether a --plant name is a two-body plant (its lumped kind's joint B: `ffbench.plant.KINDS`)."""
    from ..plant import KINDS

    return KINDS[PLANTS[kind][0]][1] is not None


#: The window of one shooting segment [s] and the least log the fit takes (windows for the fit and for validation).
WINDOW = 0.2
MIN_WINDOWS = 8
MAX_WINDOWS = 24
#: Share of a log kept for validation when no second log is given.
VALIDATION_SHARE = 0.25


@dataclass(frozen=True)
class Log:
    """A machine's log: ticks, the controller's forces (before any delay) and the encoders.

    Attributes:
        path: where it came from, for messages.
        t: the control ticks [s].
        force: the commanded force at each tick [N or N m]; (n, channels) for a log of several joints.
        position: the driven joint's encoder [m or rad]; (n, joints) for a log of several joints.
        position_b: the load encoder (two-body plants; None without one).
        setpoint: the setpoint, if logged (None otherwise).
        keys: the ``# key = value`` lines.
        joints: the joints of a log of several (`position_<joint>` columns, in the model's order); () for one.
        driven: the actuated joints among them, one per channel (`force_<joint>` columns, the actuators' order).
    """

    path: str
    t: np.ndarray
    force: np.ndarray
    position: np.ndarray
    position_b: np.ndarray | None = None
    setpoint: np.ndarray | None = None
    keys: dict = field(default_factory=dict)
    joints: tuple[str, ...] = ()
    driven: tuple[str, ...] = ()

    @property
    def rate(self) -> float:
        return float(f"{1.0 / float(np.median(np.diff(self.t))):.9g}")  # 1000, not the 999.9999999999991 of a CSV's rounded ticks

    @property
    def n(self) -> int:
        return len(self.t)

    def part(self, k0: int, k1: int) -> "Log":
        cut = lambda a: None if a is None else a[k0:k1]  # noqa: E731
        return Log(self.path, self.t[k0:k1], self.force[k0:k1], self.position[k0:k1], cut(self.position_b), cut(self.setpoint), self.keys, self.joints, self.driven)

    def channel(self, c: int) -> "Log":
        """The one-joint log of channel c (its force and its joint's encoder) of a log of several joints."""
        return Log(self.path, self.t, self.force[:, c], self.position[:, self.joints.index(self.driven[c])], keys=self.keys)


#: The ``# key = value`` lines a log may carry: the fit reads rate, units, kp and kv; `ffbench experiment`'s plan
#: also writes the others, which a log recorded from it may keep. Any other key is named in a note (a typo, say).
LOG_KEYS = ("rate", "units", "kp", "kv", "band", "excitation_rms", "move_period", "joints")


def unknown_keys(log: Log) -> list[str]:
    """The log's ``# key = value`` keys that ffbench does not read (`LOG_KEYS`)."""
    return [k for k in log.keys if k not in LOG_KEYS]


def check_units(log: Log, units: dict[str, str]) -> None:
    """The log's ``# units`` against the plant's: one unit for every joint, or "joint unit, ..." as `ffbench experiment`
    writes them for several; `units` maps each of the plant's joints to m or rad."""
    given = log.keys.get("units")
    if given is None:
        return
    parts = [p.split() for p in given.split(",")]
    if len(parts) == 1 and len(parts[0]) == 1:
        pairs = [(j, parts[0][0]) for j in units]
    elif all(len(p) == 2 for p in parts):
        pairs = [(p[0], p[1]) for p in parts]
    else:
        raise InputError(log.path, "units", f"expected m or rad, or 'joint unit, ...' for several joints (got {given!r})")
    for joint, unit in pairs:
        if unit not in ("m", "rad"):
            raise InputError(log.path, "units", f"{unit!r} is not a unit ffbench fits in: m (a slide) or rad (a hinge)")
        if joint not in units:
            joints = "it has one: give one unit" if len(units) == 1 else f"its joints: {', '.join(units)}"
            raise InputError(log.path, "units", f"names the joint {joint!r}, which the plant does not have ({joints})")
        if units[joint] != unit:
            which = f"joint {joint}" if len(units) > 1 else "plant"
            other = {"m": "hinge or two_inertia", "rad": "sliding_mass or two_mass"}[units[joint]]
            raise InputError(log.path, "units", f"the log is in {unit}, but the {which} moves in {units[joint]}: fitted so, a mass would be "
                             f"an inertia (or the reverse); fit a plant in {unit}" + (f" (--plant {other})" if len(units) == 1 and "" in units else ""))


def read_log(path: str | Path, joints: Sequence[str] = (), driven: Sequence[str] = ()) -> Log:
    """Read and check a log: columns t, force, position, optionally position_b, setpoint; for a model of several
    joints (`joints`, the actuated ones `driven`) position_<joint> for each joint and force_<joint> for each driven one.

    Raises `InputError` naming the file, the column or key, and the problem.
    """
    path = Path(path)
    src = str(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(src, "", f"cannot read the log: {exc.strerror if isinstance(exc, OSError) else exc}") from None
    keys: dict[str, str] = {}
    lines, numbers = [], []  # the header and sample lines, and their line numbers in the file (comments and blanks counted)
    for number, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if s.startswith("#"):
            if "=" in s:
                k, v = s[1:].split("=", 1)
                keys[k.strip()] = v.strip()
        elif s:
            lines.append(s)
            numbers.append(number)
    if len(lines) < 2:
        raise InputError(src, "", "expected a header row (t, force, position) and samples")
    header = [h.strip() for h in lines[0].split(",")]
    if len(set(header)) != len(header):
        raise InputError(src, "", "a column appears twice in the header")
    forces = [f"force_{j}" for j in driven] if joints else ["force"]
    positions = [f"position_{j}" for j in joints] if joints else ["position"]
    for name in ("t", *forces, *positions):
        if name not in header:
            raise InputError(src, name, f"missing column (the log needs t, {', '.join(forces + positions)}; it has {', '.join(header)})")
    rows = []
    for i, line in zip(numbers[1:], lines[1:]):
        cells = line.split(",")
        if len(cells) != len(header):
            raise InputError(src, f"line {i}", f"{len(cells)} values for {len(header)} columns")
        try:
            rows.append([float(c) for c in cells])
        except ValueError:
            raise InputError(src, f"line {i}", f"not a number in {line!r}") from None
    data = np.array(rows, dtype=float)
    col = {h: data[:, i] for i, h in enumerate(header)}
    for name in header:
        bad = np.flatnonzero(~np.isfinite(col[name]))
        if len(bad):
            raise InputError(src, name, f"NaN or infinite value at sample {bad[0] + 1} (t = {col['t'][bad[0]]:g} s)" if name != "t" else f"NaN or infinite time at sample {bad[0] + 1}")
    from ..sim.loop import MAX_FORCE

    for name in forces:  # 1e300 N: the fit overflowed (numpy warnings) and printed a mass of 1e298 kg
        big = np.flatnonzero(np.abs(col[name]) >= MAX_FORCE)
        if len(big):
            raise InputError(src, name, f"{col[name][big[0]]:g} at sample {big[0] + 1} (t = {col['t'][big[0]]:g} s): beyond MuJoCo's limit of {MAX_FORCE:g}")
    t = col["t"]
    dt = np.diff(t)
    if len(t) < 3 or np.any(dt <= 0):
        raise InputError(src, "t", "needs at least three samples" if len(t) < 3 else f"not increasing at sample {int(np.flatnonzero(dt <= 0)[0]) + 2} (t = {t[int(np.flatnonzero(dt <= 0)[0]) + 1]:g} s)")
    period = float(np.median(dt))
    jitter = np.abs(dt - period)
    if np.any(jitter > 1e-3 * period):
        k = int(np.argmax(jitter))
        raise InputError(src, "t", f"irregular: the ticks must be one control period apart ({period:g} s), but t[{k + 1}] - t[{k}] = {dt[k]:g} s")
    if "rate" in keys:
        try:
            rate = float(keys["rate"])
        except ValueError:
            raise InputError(src, "rate", f"not a number: {keys['rate']!r}") from None
        if not abs(rate * period - 1) < 1e-3:
            raise InputError(src, "rate", f"{rate:g} Hz, but the ticks are {period:g} s apart ({1 / period:g} Hz)")
    for gain in ("kp", "kv"):  # the written scenario's gains: checked here, not after the fit
        if gain in keys:
            try:
                value = float(keys[gain])
            except ValueError:
                raise InputError(src, gain, f"not a number: {keys[gain]!r}") from None
            if not (math.isfinite(value) and value > 0):
                raise InputError(src, gain, f"{keys[gain]}: the written scenario's gain must be a finite number > 0")
    for name in forces:
        if not np.any(col[name] != 0):
            raise InputError(src, name, "zero throughout: the log shows no force, so nothing to fit")
    for name in positions:
        if np.ptp(col[name]) == 0:
            raise InputError(src, name, "never changes: the force never moved the plant, so the log determines nothing")
    if not joints:
        return Log(src, t, col["force"], col["position"], col.get("position_b"), col.get("setpoint"), keys)
    return Log(src, t, np.column_stack([col[n] for n in forces]), np.column_stack([col[n] for n in positions]), None, None, keys,
               tuple(joints), tuple(driven))


def _slope(y: np.ndarray, k: np.ndarray, rate: float, half: int = 10) -> np.ndarray:
    """The velocity at ticks k: the slope of a quadratic fitted over +-half ticks (a Savitzky-Golay derivative)."""
    j = np.arange(-half, half + 1)
    weights = j / (j @ j) * rate  # the quadratic's slope at the centre: its even part does not enter
    idx = np.clip(k[:, None] + j[None, :], 0, len(y) - 1)
    return y[idx] @ weights
