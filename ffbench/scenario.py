"""Scenario files: the schema, loading, ``--set`` overrides and validation.

A scenario is a TOML file with a few top-level keys and the sections
``[plant]``, ``[physics]``, ``[trajectory]``, ``[controller]``,
``[feedforward]`` and ``[expect]``. The dataclasses below *are* the schema:
each field carries its unit, documentation and check, and the loader, the
``--set`` resolver and the README's key table are all derived from them.
Units are SI throughout.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import os
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any, Callable, Iterable, Mapping, Sequence

from .errors import InputError
from .results.metrics import METRIC_NAMES, SWEEP_METRIC_NAMES, is_metric, is_sweep_metric

# -- field helpers --------------------------------------------------------------

Check = Callable[[Any], str | None]


def _positive(value: float) -> str | None:
    return None if value > 0 else "must be > 0"


def _nonnegative(value: float) -> str | None:
    return None if value >= 0 else "must be >= 0"


def _finite(value: float) -> str | None:
    return None if math.isfinite(value) else "must be finite"


def _small_error(value: float) -> str | None:
    """An error motion: small by definition (at most 1 rad or 1 m)."""
    return None if -1.0 <= value <= 1.0 else "must be within +-1 (rad or m): an error motion is small"


def _positive_finite(value: float) -> str | None:
    return _finite(value) or _positive(value)


def _nonnegative_finite(value: float) -> str | None:
    return _finite(value) or _nonnegative(value)


def _one_of(*choices: Any) -> Check:
    def check(value: Any) -> str | None:
        if value in choices:
            return None
        return "must be one of " + ", ".join(repr(c) for c in choices)

    return check


def param(
    default: Any,
    kind: type,
    unit: str = "",
    doc: str = "",
    check: Check | None = None,
    optional: bool = False,
    per_joint: bool = False,
) -> Any:
    """A schema field: default, type, unit and check, stored as dataclass metadata.

    Args:
        default: the value when the file does not give one (``None`` with
            ``optional``: the model file's own value, or "not used").
        kind: ``float``, ``int``, ``str`` or ``bool``.
        unit: the SI unit, in words as in the docs ("N s/m").
        doc: one line for the README's key table.
        check: returns an error text for a bad value, or None.
        optional: the key may be absent (``None``).
        per_joint: a plant with several joints takes a list, one value per joint in the
            model's actuator order (a scalar applies to every joint of the same unit).
    """
    meta = {"kind": kind, "unit": unit, "doc": doc, "check": check, "optional": optional, "per_joint": per_joint}
    return field(default=default, metadata=meta)


# -- the schema -----------------------------------------------------------------


@dataclass(frozen=True)
class Plant:
    """The plant: an MJCF model and the physical parameters that override its values."""

    model: str = param("sliding_mass", str, doc="a model in models/ (sliding_mass, two_mass, hinge, two_inertia, scara) or a path to an MJCF file")
    mass: float | None = param(None, float, "kg", "mass of the carriage (sliding_mass)", _positive_finite, True)
    viscous: float | None = param(None, float, "N s/m", "viscous friction to the ground (on mass A for two_mass; N m s/rad, on the motor, for two_inertia)", _nonnegative_finite, True)
    coulomb: float | None = param(None, float, "N", "Coulomb friction level (on mass A for two_mass; N m, on the motor, for two_inertia)", _nonnegative_finite, True)
    mass_a: float | None = param(None, float, "kg", "motor-side mass A (two_mass)", _positive_finite, True)
    mass_b: float | None = param(None, float, "kg", "load-side mass B (two_mass)", _positive_finite, True)
    stiffness: float | None = param(None, float, "N/m", "spring between A and B (two_mass; N m/rad, the shaft's torsional stiffness, for two_inertia)", _positive_finite, True)
    damping: float | None = param(None, float, "N s/m", "damper between A and B (two_mass; N m s/rad, the shaft's, for two_inertia)", _nonnegative_finite, True)
    inertia: float | None = param(None, float, "kg m^2", "inertia about the hinge axis (a model with one hinge joint 'hinge')", _positive_finite, True)
    inertia_a: float | None = param(None, float, "kg m^2", "motor-side inertia A about the axis (two_inertia)", _positive_finite, True)
    inertia_b: float | None = param(None, float, "kg m^2", "load-side inertia B about the axis (two_inertia)", _positive_finite, True)
    # Error motions of the SCARA (handbook ch. 10, Table 10.2), applied to the true plant's geometry; the design and the setpoint's tool point keep the nominal one.
    eps_z1: float | None = param(None, float, "rad", "scara: angular error of the first rotary joint (about its vertical axis)", _small_error, True)
    eps_z2: float | None = param(None, float, "rad", "scara: angular error of the second rotary joint", _small_error, True)
    eps_x3: float | None = param(None, float, "rad", "scara: tilt of the quill about x", _small_error, True)
    eps_y3: float | None = param(None, float, "rad", "scara: tilt of the quill about y", _small_error, True)
    delta_z3: float | None = param(None, float, "m", "scara: axial error of the quill", _small_error, True)
    delta_l1: float | None = param(None, float, "m", "scara: length error of the first arm", _small_error, True)
    delta_l2: float | None = param(None, float, "m", "scara: length error of the second arm", _small_error, True)

    @property
    def rotary(self) -> bool:
        """A hinge-joint plant (angles in rad, torques in N m): known once resolved (`plant.build`'s params, a result's scenario)."""
        return any(getattr(self, name) is not None for name in INERTIAS)

    def generic(self) -> "Plant":
        """The parameters under the linear plants' names: each inertia plays its mass (`INERTIAS`), the equations are the same."""
        return dataclasses.replace(self, **{INERTIAS[n]: getattr(self, n) for n in INERTIAS if getattr(self, n) is not None})


@dataclass(frozen=True)
class Physics:
    """How MuJoCo integrates the plant."""

    timestep: float | None = param(None, float, "s", "physics timestep (default: the control period, split into whole steps of at most 1 ms; 0.25 ms for two_inertia)", _positive_finite, True)
    integrator: str = param("RK4", str, doc="MuJoCo integrator (RK4 at the default step is converged on the shipped plants: see the README)", check=_one_of("implicitfast", "implicit", "Euler", "RK4"))
    noslip_iterations: int = param(20, int, doc="MuJoCo noslip passes, which make Coulomb friction stick (0: MuJoCo's soft friction, which creeps); a lumped plant's one friction needs two, the SCARA's coupled joints about 20", check=lambda v: None if 0 <= v <= MAX_NOSLIP else f"must be in 0 .. {MAX_NOSLIP}")
    noslip_tolerance: float = param(1e-15, float, doc="noslip stops when a pass improves its cost by less than this (MuJoCo's default 1e-6 stops the SCARA's passes early: its shoulder then creeps 8e-6 rad/s at rest)", check=lambda v: None if 0 <= v < 1 and math.isfinite(v) else "must be in 0 .. 1")
    divergence_limit: float = param(1e3, float, "m", "a position beyond +-this counts as diverged (m or rad)", _positive_finite)
    friction: str = param("soft", str, doc='the joint friction (frictionloss) constraint: "soft", the model\'s own solref and solimp (MuJoCo\'s defaults on the lumped plants) (below about 15 mm/s a 2 kg slide with 3 N feels less than the full level: 2 N at 10 mm/s); "stiff", solref two timesteps and solimp 0.9999 (the full level down to about 5 mm/s, stiction holding), what ffbench fit identifies with', check=_one_of("soft", "stiff"))


_MOVE_KEYS = ("distance", "target", "order", "max_velocity", "max_acceleration", "max_jerk", "max_snap", "pause")


def _moves(value: Any) -> str | None:
    if not isinstance(value, (list, tuple)) or not value:
        return "expected a non-empty list of moves, [[trajectory.moves]] tables"
    for i, move in enumerate(value):
        if not isinstance(move, Mapping):
            return f"move {i + 1}: expected a table, got {type(move).__name__}"
        if ("distance" in move) == ("target" in move):
            return f"move {i + 1}: needs a distance (one joint) or a target (several joints), not both"
        for key in move:
            if key not in _MOVE_KEYS:
                return f"move {i + 1}: unknown key {key!r}{_suggest(key, _MOVE_KEYS)}; one of {', '.join(_MOVE_KEYS)}"
    return None


@dataclass(frozen=True)
class Trajectory:
    """The setpoint: a point-to-point move of order 0-4, or a cosine path."""

    kind: str = param("point_to_point", str, doc='"point_to_point", "cosine", "file" (samples from a CSV) or "sequence" (a program of moves)', check=_one_of("point_to_point", "cosine", "file", "sequence"))
    order: int = param(2, int, doc="0 step, 1 velocity-limited, 2 acceleration-limited, 3 jerk-limited, 4 snap-limited", check=_one_of(0, 1, 2, 3, 4))
    distance: float = param(1.0, float, "m", "signed length of the move (m or rad: the joint's units, rad on a rotary plant)", _finite)
    max_velocity: float = param(0.2, float, "m/s", "velocity limit (order >= 1) (m/s or rad/s)", _positive_finite)
    max_acceleration: float = param(0.05, float, "m/s^2", "acceleration limit (order >= 2) (m/s^2 or rad/s^2)", _positive_finite)
    max_jerk: float = param(0.05, float, "m/s^3", "jerk limit (order >= 3) (m/s^3 or rad/s^3)", _positive_finite)
    max_snap: float = param(0.05, float, "m/s^4", "snap limit (order 4) (m/s^4 or rad/s^4)", _positive_finite)
    start: float = param(0.0, float, "s", "time at rest before the move (or before the cosine starts)", _nonnegative_finite)
    back_and_forth: bool = param(False, bool, doc="move, pause, then move back to the start")
    pause: float = param(0.5, float, "s", "pause between the two moves of back_and_forth, and after each move of a sequence", _nonnegative_finite)
    amplitude: float = param(1.0, float, "m", "cosine: r(t) = amplitude (1 - cos(2 pi frequency (t - start))) (m or rad)", _finite)
    frequency: float = param(0.2, float, "Hz", "cosine frequency", _positive_finite)
    path: str | None = param(None, str, doc='file: a CSV with columns t and position, optionally velocity, acceleration, jerk (relative to the scenario)', optional=True)
    moves: Any = param(None, list, doc="sequence: the moves, [[trajectory.moves]] each with distance and optionally its own order, limits and pause (after it)", check=lambda v: _moves(v), optional=True)
    target: Any = param(None, float, "m or rad", "several joints: the joint positions to move to, one per joint in the model's actuator order (a joint-space move from the start pose, every joint starting and ending together)", _finite, True)


@dataclass(frozen=True)
class Controller:
    """The fixed-rate PD(+I) feedback loop, its input delay and saturation."""

    rate: float = param(1000.0, float, "Hz", "control rate; the period must be a whole number of physics steps", _positive_finite)
    kp: float = param(40.0, float, "N/m", "proportional gain (N/m or N m/rad)", _nonnegative_finite)
    kv: float = param(8.0, float, "N s/m", "derivative gain, on (setpoint velocity - measured velocity) (N s/m or N m s/rad)", _nonnegative_finite)
    ki: float = param(0.0, float, "N/(m s)", "integral gain, on the running integral of the error (N/(m s) or N m/(rad s))", _nonnegative_finite)
    delay: float = param(0.0, float, "s", "input delay; a force computed at tick k is applied from tick k + delay*rate", _nonnegative_finite)
    force_limit: float = param(math.inf, float, "N", "actuator saturation, +-force_limit (N, or N m: a torque on a rotary plant)", _positive)
    measure: str = param("a", str, doc='two_mass and two_inertia: the mass (inertia) whose position is fed back, "a" or "b"', check=_one_of("a", "b"))
    law: str | None = param(None, str, doc='your own feedback law instead of the PD(+I): "my_law.py:MyController" (relative to the scenario) or "module:Class" (see ffbench.protocols)', optional=True)
    params: Any = param(None, dict, doc="keyword arguments for the law's constructor, a table", optional=True)


#: Limits on values that have no physical upper bound but beyond which a run makes no sense
#: (or would not fit in memory, or in MuJoCo's integers): refused with the limit in the message.
MAX_STEPS_PER_TICK = 10_000
MAX_NOSLIP = 1000
MAX_MODEL_ERROR = 100.0
MAX_NAME = 100
#: Bytes of memory a run needs per control tick (loop buffers, the open-loop plan, the trace), measured generously.
BYTES_PER_TICK = 1000

#: The longest physics step the default takes [s]: RK4 at 1 ms reproduces the exact sampled loop of the shipped plants.
MAX_AUTO_TIMESTEP = 1e-3
#: Shipped models whose fast modes need a finer default step to stay converged: two_inertia's motor loops reach
#: 65 Hz, where RK4 at 1 ms is 2e-5 off the exact sampled loop and at 0.25 ms 1e-7.
AUTO_TIMESTEP = {"two_inertia": 2.5e-4}

#: The shipped models with one actuated joint (their model_error tables name plant parameters, not bodies).
ONE_JOINT_MODELS = ("sliding_mass", "two_mass", "hinge", "two_inertia")
MODEL_PARAMETERS = ("mass", "viscous", "coulomb", "mass_a", "mass_b", "stiffness", "damping", "inertia", "inertia_a", "inertia_b")
#: A rotary plant's inertias and the masses they play in the linear plants' equations (torque for force, angle for position).
INERTIAS = {"inertia": "mass", "inertia_a": "mass_a", "inertia_b": "mass_b"}


def _model_error(value: Any) -> str | None:
    if isinstance(value, Mapping):
        for key, v in value.items():
            if key not in MODEL_PARAMETERS and not (isinstance(key, str) and re.fullmatch(r"[A-Za-z_][\w.-]*", key)):
                return f"unknown plant parameter {key!r}{_suggest(key, MODEL_PARAMETERS)}; one of {', '.join(MODEL_PARAMETERS)} (or, for a model with several joints, a body's name)"
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not -1 < v <= MAX_MODEL_ERROR:
                return f"{key}: expected a relative error in (-1, {MAX_MODEL_ERROR:g}], got {v!r}"
        return None
    return None if -1 < value <= MAX_MODEL_ERROR else f"must be a relative error in (-1, {MAX_MODEL_ERROR:g}] (0.05 for +5 %)"


@dataclass(frozen=True)
class Feedforward:
    """Feedforward: hand-set gains (mode "gains"), the plant inverse ("model"), its sampled inverse ("sampled") or your function ("function")."""

    mode: str = param("gains", str, doc='"gains": kfa a + kfv v + kfc sign(v) + kfj jerk + kfs snap; "model": the continuous plant inverse from the plant parameters; "sampled": the exact inverse of the ZOH-sampled loop, ZPETC for zeros it cannot invert; "function": your own function of the setpoint', check=_one_of("gains", "model", "sampled", "function"))
    kfa: float = param(0.0, float, "N s^2/m", "acceleration term (the mass; the inertia, N m s^2/rad, on a rotary plant)", _finite)
    kfv: float = param(0.0, float, "N s/m", "viscous term (N s/m or N m s/rad)", _finite)
    kfc: float = param(0.0, float, "N", "Coulomb term, kfc sign(setpoint velocity) (N or N m)", _finite)
    kfj: float = param(0.0, float, "N s^3/m", "jerk term (N s^3/m or N m s^3/rad)", _finite)
    kfs: float = param(0.0, float, "N s^4/m", "snap term (N s^4/m or N m s^4/rad)", _finite)
    lookahead: float = param(0.0, float, "s", "feedforward evaluated on the setpoint at t + lookahead (gains, model)", _nonnegative_finite)
    hold_compensation: bool = param(False, bool, doc="add half a control period to the lookahead: the zero-order hold's average delay (gains, model)")
    target: str = param("b", str, doc='two_mass and two_inertia, model and sampled modes: the mass (inertia) that must follow the setpoint, "a" or "b" (the load)', check=_one_of("a", "b"))
    model_error: Any = param(0.0, float, "", "model and sampled modes: design from plant parameters scaled by (1 + error); a number, or a table per parameter ({mass_b = 0.1}, {inertia_b = 0.1})", _model_error)
    function: str | None = param(None, str, doc='function mode: "my_ff.py:name" or "module:name", called once as name(setpoint, plant, **params), returning the force at every tick', optional=True)
    params: Any = param(None, dict, doc="function mode: keyword arguments for the function, a table", optional=True)
    zpetc_margin: float = param(0.01, float, "", "sampled mode: a zero outside the unit circle, or on the left half-plane within this margin of it (its inverse would ring at the Nyquist rate for over 1/margin ticks), is not inverted but handled by ZPETC", _nonnegative_finite)


@dataclass(frozen=True)
class Shaper:
    """Command shaping: the reference and its derivatives convolved with a shaper's impulses."""

    kind: str = param("none", str, doc='"none", "zv", "zvd", "mzv", "ei", "2hump_ei" or "3hump_ei" (as Klipper and the literature define them: see Shapers)', check=_one_of("none", "zv", "zvd", "mzv", "ei", "2hump_ei", "3hump_ei"))
    # A shaper stretches the move by up to two periods of its mode, and it lives on the control ticks: a mode slower than 1e-3 Hz
    # (a period above 1000 s) or faster than the Nyquist frequency (checked at run time, against controller.rate) is no mode to shape for.
    frequency: float | None = param(None, float, "Hz", "natural frequency of the mode to cancel, 0.001 Hz up to the Nyquist frequency controller.rate / 2 (default: the least damped oscillatory mode of the closed loop, as `ffbench modes` reports it)",
                                    lambda v: _finite(v) or (None if v >= 1e-3 else "must be >= 0.001 Hz (a period over 1000 s is no mode a shaper can cancel)"), True)
    damping: float | None = param(None, float, "", "damping ratio of that mode, in [0, 1) (default: the closed loop's, as with frequency); ei, 2hump_ei and 3hump_ei follow curve fits up to 0.4, 0.3 and 0.2",
                                  lambda v: _nonnegative_finite(v) or (None if v < 1 else "must be < 1 (a mode with damping ratio >= 1 does not ring: there is nothing to shape)"), True)
    # V is the fraction of the unshaped vibration that ei leaves at its design frequency: V -> 0 is zvd, V >= 1 leaves as much as no
    # shaper (and makes the middle impulse (1 - V)/2 zero or negative), so only 0 < V < 1 is an ei shaper.
    tolerance: float = param(0.05, float, "", "ei: the fraction of the vibration left at the design frequency, in (0, 1) (0.05: 5 %; at most 0.1 when damped, where the curve fits hold)",
                             lambda v: None if 0 < v < 1 else "must be in (0, 1): the fraction of the unshaped vibration ei leaves at the design frequency (0 is zvd, 1 no reduction)")


@dataclass(frozen=True)
class Sensor:
    """The position sensor the feedback reads (the defaults: ideal)."""

    noise: float = param(0.0, float, "m", "standard deviation of white position noise (m or rad)", _nonnegative_finite)
    resolution: float = param(0.0, float, "m", "encoder quantisation step (0: none) (m or rad)", _nonnegative_finite)
    velocity: str = param("measured", str, doc='"measured": the joint velocity; "difference": backward difference of the measured position', check=_one_of("measured", "difference"))
    seed: int = param(0, int, doc="seed of the noise (the same seed, the same noise)", check=_nonnegative)

    @property
    def ideal(self) -> bool:
        return all(v == 0 for v in joint_values(self.noise) + joint_values(self.resolution)) and self.velocity == "measured"


def _sweep_table(value: Any) -> str | None:
    if not isinstance(value, Mapping):
        return "expected a table"
    known = [k for k in schema_keys() if not k.startswith("sweep.")]
    for key in value:
        if key not in known:
            return f"unknown scenario key {key!r}{_suggest(key, known)}"
    return None


@dataclass(frozen=True)
class Sweep:
    """The robustness study that `ffbench sweep` and the p50_/p95_/p99_/pmax_ bounds of `ffbench check` run."""

    vary: Any = param(None, dict, "", 'Monte Carlo sources, key = width: {"plant.mass" = "5%", "plant.coulomb" = "normal:2%"} (uniform by default; absolute without %)', _sweep_table, True)
    grid: Any = param(None, dict, "", 'grid, key = list of values: {"controller.kp" = [20, 40, 80]} (the cartesian product)', _sweep_table, True)
    samples: int = param(100, int, doc="Monte Carlo draws per grid point, and per source one at a time", check=_positive)
    seed: int = param(0, int, doc="the sweep's seed; sample i draws from default_rng([seed, i])", check=_nonnegative)


@dataclass(frozen=True)
class Disturbance:
    """A force on one mass, not commanded by the controller: `[[disturbance]]` entries, any number."""

    kind: str = param("step", str, doc='"step", "sine", "noise" (white, held per tick) or "ripple" (position dependent: cogging, motor force ripple)', check=_one_of("step", "sine", "noise", "ripple"))
    force: float = param(0.0, float, "N", "the step's level; the sine's and the ripple's amplitude; the noise's standard deviation (N, or N m on a rotary plant)", _finite)
    start: float = param(0.0, float, "s", "when it starts acting", _nonnegative_finite)
    frequency: float = param(1.0, float, "Hz", "sine: its frequency", _positive_finite)
    pitch: float = param(0.01, float, "m", "ripple: force sin(2 pi x / pitch + phase), x the position of the mass it acts on", _positive_finite)
    phase: float = param(0.0, float, "rad", "sine and ripple: the phase", _finite)
    seed: int = param(0, int, doc="noise: its seed", check=_nonnegative)
    on: str = param("a", str, doc='the joint it acts on: "a" (the actuated one; a robot\'s first joint) or "b" (two_mass, two_inertia: the load), or a robot\'s joint by name',
                  check=lambda v: None if re.fullmatch(r"[A-Za-z][A-Za-z0-9_]*", v) else "must be \"a\", \"b\" or a joint's name")
    measured: bool = param(False, bool, doc="measured: the feedforward subtracts it at the same tick (on B it cancels the net force, and with feedback on A the spring's static deflection; B's transient remains)")


@dataclass(frozen=True)
class Analysis:
    """Settings of the metrics."""

    settle_band: float = param(1e-3, float, "m", "settling_time: the band around the final setpoint the load must stay in (m or rad)", _positive_finite)


def _fields_of(keys: Sequence[str]) -> tuple[dataclasses.Field, ...]:
    classes = {"trajectory": Trajectory, "controller": Controller, "feedforward": Feedforward, "shaper": Shaper, "sensor": Sensor}
    out = []
    for key in keys:
        section, name = key.split(".")
        out.append(next(f for f in dataclasses.fields(classes[section]) if f.name == name))
    return tuple(out)


SECTIONS: dict[str, type] = {
    "plant": Plant,
    "physics": Physics,
    "trajectory": Trajectory,
    "controller": Controller,
    "feedforward": Feedforward,
    "shaper": Shaper,
    "sensor": Sensor,
    "analysis": Analysis,
    "sweep": Sweep,
}
TOP_LEVEL = ("name", "description", "duration")
#: Arrays of tables: key -> the dataclass of each entry.
LISTS: dict[str, type] = {"disturbance": Disturbance}


@dataclass(frozen=True)
class Scenario:
    """A validated scenario: every key resolved to its value.

    Attributes:
        name: the scenario's name (default: the file's stem).
        description: what it shows.
        duration: simulated time, in seconds.
        expect: upper bounds on metrics, checked by ``ffbench check``.
        source: where it came from (a path, or "<dict>"), for messages.
    """

    name: str
    description: str
    duration: float
    plant: Plant = Plant()
    physics: Physics = Physics()
    trajectory: Trajectory = Trajectory()
    controller: Controller = Controller()
    feedforward: Feedforward = Feedforward()
    shaper: Shaper = Shaper()
    sensor: Sensor = Sensor()
    analysis: Analysis = Analysis()
    sweep: Sweep = Sweep()
    disturbance: tuple[Disturbance, ...] = ()
    expect: Mapping[str, float] = field(default_factory=dict)
    source: str = "<dict>"

    # Derived once, checked at validation: the loop never re-derives them.
    @property
    def steps_per_tick(self) -> int:
        """Physics steps per control period."""
        longest = AUTO_TIMESTEP.get(self.plant.model, MAX_AUTO_TIMESTEP)
        ratio = 1.0 / (self.controller.rate * (longest if self.physics.timestep is None else self.physics.timestep))
        if not ratio <= 1e15:  # absurd (or infinite): the consistency check refuses it with the limit
            return 10**15
        if self.physics.timestep is None:
            return max(1, math.ceil(ratio - 1e-9))
        return round(ratio)

    @property
    def timestep(self) -> float:
        """The physics timestep [s]: `physics.timestep`, or the control period split into whole steps of at most 1 ms."""
        if self.physics.timestep is None:
            return 1.0 / (self.controller.rate * self.steps_per_tick)
        return self.physics.timestep

    @property
    def delay_ticks(self) -> int:
        """The input delay in whole control ticks (the longest joint's, for several joints)."""
        return max(round(d * self.controller.rate) for d in joint_values(self.controller.delay))

    @property
    def n_ticks(self) -> int:
        """Control ticks in the run: t = k / rate for k = 0 .. n_ticks - 1, the last at `duration`."""
        return int(math.floor(self.duration * self.controller.rate + 1e-9)) + 1

    def to_dict(self) -> dict[str, Any]:
        """The resolved scenario as plain data (the TOML layout); unset optional keys are left out."""
        out: dict[str, Any] = {"name": self.name, "description": self.description, "duration": self.duration}
        for section in SECTIONS:
            values = {f.name: thaw(getattr(getattr(self, section), f.name)) for f in dataclasses.fields(SECTIONS[section])}
            out[section] = {k: v for k, v in values.items() if v is not None}
        if self.disturbance:
            out["disturbance"] = [dataclasses.asdict(d) for d in self.disturbance]
        out["expect"] = dict(self.expect)
        return out

    def __post_init__(self) -> None:
        _validate(self)

    def with_overrides(self, overrides: Sequence[str] | Mapping[str, Any] = (), **sections: Any) -> "Scenario":
        """A scenario derived from this one, validated like a file.

        Args:
            overrides: ``--set`` strings (``["controller.kp=80"]``) or a mapping of
                dotted keys to values (``{"controller.kp": 80, "duration": 5}``).
            sections: whole sections or top-level keys by name, as plain data
                (``trajectory={"order": 3}`` changes only the keys given).

        Raises:
            InputError: naming the key, for a value the schema refuses.
        """
        data = self.to_dict()
        for name, value in sections.items():
            if isinstance(value, Mapping) and isinstance(data.get(name), dict):
                data[name] = {**data[name], **value}
            else:
                data[name] = value
        if isinstance(overrides, Mapping):
            for key, value in overrides.items():
                if key in TOP_LEVEL or key.split(".", 1)[0] in SECTIONS or key.startswith("expect."):
                    if "." in key:
                        section, name = key.split(".", 1)
                        if section not in SECTIONS and section != "expect":
                            raise InputError("with_overrides", key, "unknown key" + _suggest(key, list(schema_keys())))
                        if section == "expect" and not (is_metric(name) or is_sweep_metric(name)):
                            raise InputError("with_overrides", key, "unknown metric" + _suggest(name, METRIC_NAMES + SWEEP_METRIC_NAMES))
                        if section != "expect" and key not in schema_keys():
                            raise InputError("with_overrides", key, "unknown key" + _suggest(key, list(schema_keys())))
                        data.setdefault(section, {})[name] = value
                    else:
                        data[key] = value
                else:
                    raise InputError("with_overrides", key, "unknown key" + _suggest(key, list(schema_keys()) + list(TOP_LEVEL)))
        else:
            if isinstance(overrides, (str, bytes)):
                raise TypeError(f"overrides are a list of 'KEY=VALUE' strings or a mapping, got {overrides!r:.80}")
            data = apply_overrides(data, list(overrides))
        return from_dict(data, source=self.source, default_name=self.name)

    def replace(self, **changes: Any) -> "Scenario":
        """A copy with some fields changed, validated like a scenario file (an invalid one raises `InputError`)."""
        return dataclasses.replace(self, **changes)


# -- loading --------------------------------------------------------------------


def schema_keys() -> dict[str, dataclasses.Field]:
    """Every settable dotted key (``section.key``) with its schema field."""
    keys: dict[str, dataclasses.Field] = {}
    for section, cls in SECTIONS.items():
        for f in dataclasses.fields(cls):
            keys[f"{section}.{f.name}"] = f
    return keys


def _suggest(name: str, candidates: Sequence[str]) -> str:
    close = difflib.get_close_matches(name, candidates, n=1, cutoff=0.6)
    return f" (did you mean '{close[0]}'?)" if close else ""


#: Keys a plant with several joints takes as lists, one value per joint (a scalar: the same for every joint of one unit).
PER_JOINT = ("trajectory.target", "trajectory.amplitude", "trajectory.frequency", "trajectory.max_velocity", "trajectory.max_acceleration", "trajectory.max_jerk", "trajectory.max_snap",
             "controller.kp", "controller.kv", "controller.ki", "controller.delay", "controller.force_limit",
             "feedforward.kfa", "feedforward.kfv", "feedforward.kfc", "feedforward.kfj", "feedforward.kfs",
             "shaper.frequency", "shaper.damping", "sensor.noise", "sensor.resolution")
_PER_JOINT_FIELDS = _fields_of(PER_JOINT)
#: The most joints a list may give values for.
MAX_JOINTS = 64


def joint_values(value: Any) -> tuple:
    """A per-joint key's values: its list, or a scalar as a list of one."""
    return tuple(value) if isinstance(value, (tuple, list)) else (value,)


def _per_joint(f: dataclasses.Field) -> bool:
    return any(f is g for g in _PER_JOINT_FIELDS)


def _coerce(source: str, key: str, value: Any, f: dataclasses.Field) -> Any:
    if isinstance(value, (list, tuple)) and _per_joint(f):
        if not 1 <= len(value) <= MAX_JOINTS:
            raise InputError(source, key, f"expected one value per joint (1 to {MAX_JOINTS}), got a list of {len(value)}")
        for i, v in enumerate(value):
            if isinstance(v, (list, tuple, Mapping)):
                raise InputError(source, f"{key}[{i}]", f"expected a number (one per joint), got {type(v).__name__} {_show(v)}")
        values = tuple(_coerce(source, f"{key}[{i}]", v, f) for i, v in enumerate(value))
        return values[0] if len(values) == 1 and f.name != "target" else values
    kind = f.metadata["kind"]
    if f.name == "model_error" and isinstance(value, Mapping):
        ok = True
        try:
            value = {k: float(v) if isinstance(v, int) and not isinstance(v, bool) else v for k, v in value.items()}
        except OverflowError:
            raise InputError(source, key, "a value too large for a floating-point number") from None
    elif kind is dict:
        ok = isinstance(value, Mapping)
    elif kind is list:
        ok = isinstance(value, (list, tuple))
    elif kind is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        if ok:
            try:
                value = float(value)
            except OverflowError:
                raise InputError(source, key, f"{_show(value)} is too large for a floating-point number") from None
    elif kind is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    else:
        ok = isinstance(value, kind)
    if not ok:
        raise InputError(source, key, f"expected {'a table' if kind is dict else kind.__name__}, got {type(value).__name__} {_show(value)}")
    check = f.metadata["check"]
    problem = check(value) if check else None
    if problem:
        raise InputError(source, key, f"{problem} (got {_show(value)})")
    return value


def _show(value: Any, limit: int = 60) -> str:
    """A value for a one-line message: its repr, shortened."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 5] + "...'" if isinstance(value, str) else text[: limit - 3] + "..."


def parse_override(text: str) -> tuple[str, Any]:
    """``KEY=VALUE`` from ``--set``: VALUE in TOML syntax, a bare word taken as a string."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise InputError("--set", text, "expected KEY=VALUE, e.g. controller.kp=200")
    try:
        doc = tomllib.loads(f"v = {raw.strip()}")
    except tomllib.TOMLDecodeError:
        return key, raw.strip()
    except ValueError as exc:  # e.g. an integer of more digits than Python converts
        raise InputError("--set", key, f"cannot read the value: {exc}") from None
    if list(doc) != ["v"]:
        raise InputError("--set", key, f"expected one TOML value, got {raw.strip()!r:.60}")
    return key, doc["v"]


def apply_overrides(raw: dict[str, Any], overrides: Sequence[str]) -> dict[str, Any]:
    """A copy of the raw scenario data with ``--set`` overrides applied (keys checked)."""
    data = {k: (dict(v) if isinstance(v, dict) else v) for k, v in raw.items()}
    known = list(schema_keys()) + list(TOP_LEVEL)
    for text in overrides:
        key, value = parse_override(text)
        if key in TOP_LEVEL:
            data[key] = value
            continue
        section, _, name = key.partition(".")
        if section == "expect" and name:
            if not (is_metric(name) or is_sweep_metric(name)):
                raise InputError("--set", key, "unknown metric" + _suggest(name, METRIC_NAMES + SWEEP_METRIC_NAMES))
        elif key not in known:
            raise InputError("--set", key, "unknown key" + _suggest(key, known))
        sub = data.setdefault(section, {})
        if not isinstance(sub, dict):
            raise InputError("--set", key, f"[{section}] is not a table in the scenario")
        sub[name] = value
    return data


def _build_section(source: str, section: str, cls: type, raw: Any) -> Any:
    if not isinstance(raw, dict):
        raise InputError(source, section, f"expected a table [{section}], got {type(raw).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for key in raw:
        if key not in fields:
            raise InputError(source, f"{section}.{key}", "unknown key" + _suggest(key, list(fields)))
    values = {key: _coerce(source, f"{section}.{key}", value, fields[key]) for key, value in raw.items()}
    return cls(**values)


def _build_expect(source: str, raw: Any) -> dict[str, float]:
    if not isinstance(raw, dict):
        raise InputError(source, "expect", f"expected a table [expect], got {type(raw).__name__}")
    out = {}
    for key, value in raw.items():
        if not (is_metric(key) or is_sweep_metric(key)):
            raise InputError(source, f"expect.{key}", "unknown metric" + _suggest(key, METRIC_NAMES + SWEEP_METRIC_NAMES))
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not value >= 0:
            raise InputError(source, f"expect.{key}", f"expected a bound >= 0, got {_show(value)}")
        try:
            out[key] = float(value)
        except OverflowError:
            raise InputError(source, f"expect.{key}", f"{_show(value)} is too large for a floating-point number") from None
    return out


def _check_consistency(s: Scenario) -> None:
    """Cross-key rules: whole physics steps per tick, whole delay ticks, a move that fits."""
    src = s.source
    if s.steps_per_tick > MAX_STEPS_PER_TICK:
        raise InputError(src, "physics.timestep" if s.physics.timestep is not None else "controller.rate",
                         f"{s.steps_per_tick:.3g} physics steps of {s.timestep:.3g} s per control period of {1 / s.controller.rate:.3g} s: "
                         f"more than {MAX_STEPS_PER_TICK:,} is not sensible (raise physics.timestep or the control rate)")
    delay = max(joint_values(s.controller.delay))
    if delay > s.duration:
        raise InputError(src, "controller.delay", f"{delay:g} s is longer than the run ({s.duration:g} s): no delayed force would ever act")
    ratio = 1.0 / (s.controller.rate * s.timestep)
    if round(ratio) < 1 or abs(ratio - round(ratio)) > 1e-6 * ratio:
        raise InputError(
            src,
            "controller.rate",
            f"control period 1/{s.controller.rate:g} s is not a whole number of physics steps "
            f"of {s.timestep:g} s ({ratio:.6g} steps)",
        )
    for d in joint_values(s.controller.delay):
        ticks = d * s.controller.rate
        if abs(ticks - round(ticks)) > 1e-6 * max(1.0, ticks):
            raise InputError(
                src,
                "controller.delay",
                f"{d:g} s is not a whole number of control ticks at {s.controller.rate:g} Hz ({ticks:.6g} ticks)",
            )
    if s.duration * s.controller.rate < 1:
        raise InputError(src, "duration", f"{s.duration:g} s is shorter than one control period")
    joints = max(len(joint_values(getattr(getattr(s, k.split(".")[0]), k.split(".")[1]))) for k in PER_JOINT)
    need = (s.duration * s.controller.rate + delay * s.controller.rate) * BYTES_PER_TICK * joints
    available = _available_memory()
    if need > 0.5 * available:
        raise InputError(src, "duration", f"{s.duration:g} s at {s.controller.rate:g} Hz is {s.duration * s.controller.rate:.3g} control ticks, "
                         f"about {need / 1e9:.3g} GB of memory: more than half of the {available / 1e9:.3g} GB available")
    for q in joint_values(s.sensor.resolution):
        if q and q < s.physics.divergence_limit * 2.0**-50:
            raise InputError(src, "sensor.resolution", f"{q:g} m is below what a double resolves over +-{s.physics.divergence_limit:g} m "
                             f"(physics.divergence_limit): at least {s.physics.divergence_limit * 2.0**-50:.3g} m, or 0 for none")
    for noise in joint_values(s.sensor.noise):
        if noise >= s.physics.divergence_limit:
            raise InputError(src, "sensor.noise", f"{noise:g} m is not below physics.divergence_limit ({s.physics.divergence_limit:g} m)")
    ff = s.feedforward
    if hasattr(ff.model_error, "items") and s.plant.model in ONE_JOINT_MODELS:  # a table per body is for a robot's own model
        for key in ff.model_error:
            if key not in MODEL_PARAMETERS:
                raise InputError(src, "feedforward.model_error", f"unknown plant parameter {key!r}{_suggest(key, MODEL_PARAMETERS)}; one of {', '.join(MODEL_PARAMETERS)}")
    if ff.mode != "gains":
        for key in ("kfa", "kfv", "kfc", "kfj", "kfs"):
            if any(v != 0.0 for v in joint_values(getattr(ff, key))):
                raise InputError(src, f"feedforward.{key}", f"set, but mode = {ff.mode!r} derives the feedforward from the plant; use mode = \"gains\" for hand-set gains")
    if (ff.mode == "function") != (ff.function is not None):
        raise InputError(src, "feedforward.function" if ff.function is None else "feedforward.mode",
                         'mode = "function" needs feedforward.function = "file.py:name"' if ff.function is None else
                         f'feedforward.function is set, so mode must be "function" (got {ff.mode!r})')
    if ff.params is not None and ff.mode != "function":
        raise InputError(src, "feedforward.params", 'only for mode = "function"')
    if s.controller.params is not None and s.controller.law is None:
        raise InputError(src, "controller.params", "only with controller.law")
    tr = s.trajectory
    if (tr.kind == "file") != (tr.path is not None):
        raise InputError(src, "trajectory.path" if tr.path is None else "trajectory.kind",
                         'kind = "file" needs trajectory.path = "profile.csv"' if tr.path is None else f'trajectory.path is set, so kind must be "file" (got {tr.kind!r})')
    if tr.moves is not None:
        move_trajectories(s)  # each move's keys checked like [trajectory]'s
    if tr.kind == "sequence" and tr.back_and_forth:
        raise InputError(src, "trajectory.back_and_forth", 'not used with kind = "sequence" (each move goes to its target): '
                         "add the way back as the last [[trajectory.moves]] entry")
    nyquist = s.controller.rate / 2
    for i, d in enumerate(s.disturbance):
        if d.kind == "noise" and d.force < 0:
            raise InputError(src, f"disturbance[{i}].force", f"{d.force:g}: a noise's force is its standard deviation, >= 0")
        if d.kind == "sine" and d.frequency > nyquist:
            raise InputError(src, f"disturbance[{i}].frequency", f"{d.frequency:g} Hz is above the Nyquist frequency of the control rate, "
                             f"controller.rate / 2 = {nyquist:g} Hz: the force is applied per tick, so the sine would alias")
    if (tr.kind == "sequence") != (tr.moves is not None):
        raise InputError(src, "trajectory.moves" if tr.moves is None else "trajectory.kind",
                         'kind = "sequence" needs [[trajectory.moves]]' if tr.moves is None else f'trajectory.moves is set, so kind must be "sequence" (got {tr.kind!r})')
    if ff.mode == "sampled" and (ff.lookahead or ff.hold_compensation):
        raise InputError(src, "feedforward.lookahead" if ff.lookahead else "feedforward.hold_compensation",
                         "not used in mode = \"sampled\": its look-ahead is the delay plus what ZPETC needs, taken from the known setpoint")


def move_trajectories(s: Scenario) -> list[Trajectory]:
    """The moves of a sequence, each a point-to-point Trajectory: the scenario's limits, overridden by the move's own keys."""
    base = dataclasses.replace(s.trajectory, kind="point_to_point", back_and_forth=False, start=0.0, path=None, moves=None)
    out = []
    for i, move in enumerate(s.trajectory.moves or ()):
        fields = {f.name: f for f in dataclasses.fields(Trajectory)}
        values = {key: _coerce(s.source, f"trajectory.moves[{i}].{key}", value, fields[key]) for key, value in move.items()}
        out.append(dataclasses.replace(base, **values))
    return out


def _freeze(value: Any) -> Any:
    """Tables and lists inside a validated scenario, made read-only (a frozen scenario stays valid)."""
    if isinstance(value, Mapping):
        return MappingProxyType({k: _freeze(v) for k, v in value.items()})
    if isinstance(value, (list, tuple)):
        return tuple(_freeze(v) for v in value)
    return value


def thaw(value: Any) -> Any:
    """Plain data (dicts and lists) from a scenario's read-only tables."""
    if isinstance(value, Mapping):
        return {k: thaw(v) for k, v in value.items()}
    if isinstance(value, tuple):
        return [thaw(v) for v in value]
    return value


def _available_memory() -> float:
    """Bytes of memory available now (MemAvailable), or the machine's total where that is not known."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return float(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return float(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return math.inf


_NAME = re.compile(r"[\w+-][\w.+ -]*")


def check_name(source: str, name: Any) -> str | None:
    """What is wrong with a scenario name (it becomes file names and entity paths), or None."""
    if not isinstance(name, str):
        return f"expected a string, got {type(name).__name__}"
    if len(name) > MAX_NAME:
        return f"{len(name)} characters: at most {MAX_NAME} (it names files)"
    if not _NAME.fullmatch(name) or name.endswith(" "):
        return (f"{name!r} is not a usable name: it names files and recording entities, so letters, digits, "
                "'_', '-', '+', '.' and inner spaces only, not starting with '.' (no '/', no control characters)")
    return None


def safe_name(text: str) -> str:
    """A usable name made from any text (a file's stem): other characters become '_'."""
    out = re.sub(r"[^\w.+ -]", "_", text).strip()[:MAX_NAME].rstrip()
    out = out.lstrip(".") or "scenario"
    return out if _NAME.fullmatch(out) else "scenario"


def _validate(s: Scenario) -> None:
    """Every field of a scenario, however it was built (from_dict, the constructor, replace)."""
    src = s.source
    problem = check_name(src, s.name)
    if problem:
        raise InputError(src, "name", problem)
    if not isinstance(s.description, str):
        raise InputError(src, "description", f"expected a string, got {type(s.description).__name__}")
    d = s.duration
    if isinstance(d, bool) or not isinstance(d, (int, float)) or not (0 < d < math.inf):
        raise InputError(src, "duration", f"expected a finite number of seconds > 0, got {_show(d)}")
    try:
        object.__setattr__(s, "duration", float(d))
    except OverflowError:
        raise InputError(src, "duration", f"{_show(d)} is too large for a floating-point number") from None
    for section, cls in SECTIONS.items():
        value = getattr(s, section)
        if not isinstance(value, cls):
            raise InputError(src, section, f"expected an ffbench.scenario.{cls.__name__}, got {type(value).__name__}")
        coerced = {f.name: _freeze(_coerce(src, f"{section}.{f.name}", getattr(value, f.name), f))
                   for f in dataclasses.fields(cls) if not (f.metadata["optional"] and getattr(value, f.name) is None)}
        object.__setattr__(s, section, dataclasses.replace(value, **coerced))
    if not isinstance(s.disturbance, (tuple, list)) or not all(isinstance(d, Disturbance) for d in s.disturbance):
        raise InputError(src, "disturbance", "expected a tuple of ffbench.scenario.Disturbance")
    object.__setattr__(s, "disturbance", tuple(
        dataclasses.replace(d, **{f.name: _coerce(src, f"disturbance[{i}].{f.name}", getattr(d, f.name), f) for f in dataclasses.fields(Disturbance)})
        for i, d in enumerate(s.disturbance)))
    if not isinstance(s.expect, Mapping):
        raise InputError(src, "expect", f"expected a table of bounds, got {type(s.expect).__name__}")
    object.__setattr__(s, "expect", _freeze(_build_expect(src, dict(s.expect))))
    _check_consistency(s)


def from_dict(raw: Mapping[str, Any], source: str = "<dict>", default_name: str = "scenario") -> Scenario:
    """Validate raw scenario data (as read from TOML) into a `Scenario`.

    Raises:
        InputError: naming the source, the key and what is wrong.
    """
    if not isinstance(raw, Mapping):
        raise InputError(source, "", f"expected a table of scenario keys, got {type(raw).__name__}")
    allowed = list(TOP_LEVEL) + list(SECTIONS) + list(LISTS) + ["expect"]
    for key in raw:
        if key not in allowed:
            raise InputError(source, key, "unknown key" + _suggest(key, allowed))
    if not isinstance(raw, Mapping):
        raise InputError(source, "", f"expected a table of scenario keys, got {type(raw).__name__}")
    if "duration" not in raw:
        raise InputError(source, "duration", "missing required key (simulated time in seconds)")
    duration = raw["duration"]
    if isinstance(duration, bool) or not isinstance(duration, (int, float)) or not (0 < duration < math.inf):
        raise InputError(source, "duration", f"expected a finite number of seconds > 0, got {_show(duration)}")
    try:
        duration = float(duration)
    except OverflowError:
        raise InputError(source, "duration", f"{_show(duration)} is too large for a floating-point number") from None
    for key in ("name", "description"):
        if key in raw and not isinstance(raw[key], str):
            raise InputError(source, key, f"expected a string, got {type(raw[key]).__name__}")
    sections = {name: _build_section(source, name, cls, raw.get(name, {})) for name, cls in SECTIONS.items()}
    for name, cls in LISTS.items():
        entries = raw.get(name, [])
        if isinstance(entries, dict):
            entries = [entries]
        if not isinstance(entries, list):
            raise InputError(source, name, f"expected [[{name}]] tables, got {type(entries).__name__}")
        sections[name] = tuple(_build_section(source, f"{name}[{i}]", cls, e) for i, e in enumerate(entries))
    return Scenario(
        name=raw.get("name", safe_name(default_name)),
        description=raw.get("description", ""),
        duration=float(duration),
        expect=_build_expect(source, raw.get("expect", {})),
        source=source,
        **sections,
    )


def read_toml(path: str | Path) -> dict[str, Any]:
    """The raw data of a TOML file; unreadable or invalid files raise `InputError`."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(str(path), "", "no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(str(path), "", f"cannot read: {exc}") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(str(path), "", f"invalid TOML: {exc}") from None
    except ValueError as exc:  # e.g. an integer of more digits than Python converts
        raise InputError(str(path), "", f"cannot read: {exc}") from None


def load(path: str | Path, overrides: Sequence[str] = ()) -> Scenario:
    """Load and validate a scenario file, with ``--set`` style overrides (``"controller.kp=200"``)."""
    if not isinstance(path, (str, os.PathLike)):
        raise TypeError(f"ffbench.load expects a path (str or pathlib.Path), got {type(path).__name__}")
    if overrides is None:
        overrides = ()
    if not isinstance(overrides, (str, bytes)) and isinstance(overrides, Iterable):
        overrides = list(overrides)
    if not isinstance(overrides, list) or not all(isinstance(o, str) for o in overrides):
        raise TypeError(f"overrides must be a list of 'KEY=VALUE' strings, e.g. ['controller.kp=200'], got {overrides!r:.80}")
    if "\0" in str(path):
        raise InputError(repr(str(path)), "", "not a usable path (NUL character)")
    path = Path(path)
    raw = apply_overrides(read_toml(path), overrides)
    return from_dict(raw, source=str(path), default_name=path.stem)
