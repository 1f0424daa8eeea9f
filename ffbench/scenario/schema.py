"""The scenario schema: one frozen dataclass per section, each key with its default, unit, check and help."""

from __future__ import annotations

import dataclasses
import difflib
import math
import re
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence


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


def joint_values(value: Any) -> tuple:
    """A per-joint key's values: its list, or a scalar as a list of one."""
    return tuple(value) if isinstance(value, (tuple, list)) else (value,)


def thaw(value: Any) -> Any:
    """Plain data (dicts and lists) from a scenario's read-only tables."""
    if isinstance(value, Mapping):
        return {k: thaw(v) for k, v in value.items()}
    if isinstance(value, tuple):
        return [thaw(v) for v in value]
    return value
