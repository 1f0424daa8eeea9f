"""Scenario files: the schema, loading, ``--set`` overrides and validation.

A scenario is a TOML file with a few top-level keys and the sections
``[plant]``, ``[physics]``, ``[trajectory]``, ``[controller]``,
``[feedforward]`` and ``[expect]``. The dataclasses of
`ffbench.scenario.schema` *are* the schema: each field carries its unit,
documentation and check, and the loader (this module), the ``--set`` resolver
and the README's key table are all derived from them. Units are SI throughout.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any, Iterable, Mapping, Sequence

from ..errors import InputError
from ..results.metrics import METRIC_NAMES, SWEEP_METRIC_NAMES, is_metric, is_sweep_metric
from .schema import AUTO_TIMESTEP, Analysis, Controller, MAX_AUTO_TIMESTEP, MAX_NAME, MAX_STEPS_PER_TICK, ONE_JOINT_MODELS, Physics, Sensor, Sweep, _fields_of, thaw
from .schema import BYTES_PER_TICK, Disturbance, Feedforward, INERTIAS, LISTS, MAX_MODEL_ERROR, MAX_NOSLIP, MODEL_PARAMETERS, Plant, SECTIONS, Shaper, TOP_LEVEL, Trajectory, _suggest, joint_values, param, schema_keys  # noqa: F401  (re-exported: the names users import from here)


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


#: Keys a plant with several joints takes as lists, one value per joint (a scalar: the same for every joint of one unit).
PER_JOINT = ("trajectory.target", "trajectory.amplitude", "trajectory.frequency", "trajectory.max_velocity", "trajectory.max_acceleration", "trajectory.max_jerk", "trajectory.max_snap",
             "controller.kp", "controller.kv", "controller.ki", "controller.delay", "controller.force_limit",
             "feedforward.kfa", "feedforward.kfv", "feedforward.kfc", "feedforward.kfj", "feedforward.kfs",
             "shaper.frequency", "shaper.damping", "sensor.noise", "sensor.resolution")
_PER_JOINT_FIELDS = _fields_of(PER_JOINT)
#: The most joints a list may give values for.
MAX_JOINTS = 64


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
    except RecursionError:
        raise InputError("--set", key, "cannot read the value: nested too deeply") from None
    if list(doc) != ["v"]:
        raise InputError("--set", key, f"expected one TOML value, got {raw.strip()!r:.60}")
    return key, doc["v"]


def user_param(key: str) -> bool:
    """Whether `key` is one keyword argument of the user's law or feedforward function: controller.params.NAME,
    feedforward.params.NAME (its [controller.params] table's NAME)."""
    section, _, name = key.partition(".")
    return section in ("controller", "feedforward") and name.startswith("params.") and len(name) > len("params.")


def apply_overrides(raw: dict[str, Any], overrides: Sequence[str]) -> dict[str, Any]:
    """A copy of the raw scenario data with ``--set`` overrides applied (keys checked)."""
    data = {k: (dict(v) if isinstance(v, dict) else v) for k, v in raw.items()}
    known = list(schema_keys()) + list(TOP_LEVEL)
    seen: set[str] = set()
    for text in overrides:
        key, value = parse_override(text)
        if key in seen:  # the last one won, silently (as a flag given twice did)
            raise InputError("--set", key, "set 2 times: one value is used, give it once")
        seen.add(key)
        if key in TOP_LEVEL:
            data[key] = value
            continue
        section, _, name = key.partition(".")
        if section == "expect" and name:
            if not (is_metric(name) or is_sweep_metric(name)):
                raise InputError("--set", key, "unknown metric" + _suggest(name, METRIC_NAMES + SWEEP_METRIC_NAMES))
        elif user_param(key):  # one keyword argument of the user's law or feedforward function (its [controller.params] table)
            sub = data.setdefault(section, {})
            if not isinstance(sub, dict):
                raise InputError("--set", key, f"[{section}] is not a table in the scenario")
            params = sub.get("params")
            if params is not None and not isinstance(params, dict):
                raise InputError("--set", key, f"{section}.params is not a table in the scenario")
            sub["params"] = {**(params or {}), name[len("params."):]: value}
            continue
        elif section == "disturbance":  # an array of tables: its entries are written in the file
            raise InputError("--set", key, "[[disturbance]] is a list of tables: write them in the scenario file ([[disturbance]] kind = ..., on = ...)")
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
    if not math.isfinite(need):
        raise InputError(src, "duration", f"{s.duration:g} s at {s.controller.rate:g} Hz is more control ticks than a computer holds")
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
        if d.kind == "ripple" and d.pitch < MIN_PITCH:
            raise InputError(src, f"disturbance[{i}].pitch", f"{d.pitch:g} is below {MIN_PITCH:g} (a nanometre or nanoradian): "
                             "no motor's pole pitch or screw's lead is that short, and sin(2 pi x / pitch) would be rounding noise")
        if d.kind == "sine" and d.frequency > nyquist:
            raise InputError(src, f"disturbance[{i}].frequency", f"{d.frequency:g} Hz is above the Nyquist frequency of the control rate, "
                             f"controller.rate / 2 = {nyquist:g} Hz: the force is applied per tick, so the sine would alias")
    if (tr.kind == "sequence") != (tr.moves is not None):
        raise InputError(src, "trajectory.moves" if tr.moves is None else "trajectory.kind",
                         'kind = "sequence" needs [[trajectory.moves]]' if tr.moves is None else f'trajectory.moves is set, so kind must be "sequence" (got {tr.kind!r})')
    if ff.mode == "sampled" and (ff.lookahead or ff.hold_compensation):
        raise InputError(src, "feedforward.lookahead" if ff.lookahead else "feedforward.hold_compensation",
                         "not used in mode = \"sampled\": its look-ahead is the delay plus what ZPETC needs, taken from the known setpoint")


#: The shortest ripple pitch accepted, in the travel's unit (m or rad).
MIN_PITCH = 1e-9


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
        text = path.read_text(encoding="utf-8-sig")  # a byte-order mark (Windows editors) is not part of the TOML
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
    except RecursionError:  # tomllib recurses per level of nesting
        raise InputError(str(path), "", "invalid TOML: arrays or tables nested too deeply") from None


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
    _here(path, raw, overrides)
    return from_dict(raw, source=str(path), default_name=path.stem)


#: The keys that name a file, as the scenario's folder resolves it (a law or function as "file.py:Name").
FILE_KEYS = ("plant.model", "controller.law", "feedforward.function", "trajectory.path")


def _here(path: Path, raw: dict, overrides: Sequence[str]) -> None:
    """A file a ``--set`` names on a shipped scenario is the user's, in the working folder (the scenario's own folder is
    the installed package's, and no shipped scenario reads a file): made absolute there."""
    from .. import resources

    try:
        shipped = path.resolve().parent == Path(resources.SCENARIOS_DIR).resolve()
    except OSError:
        return
    if not shipped:
        return
    for text in overrides:
        key = text.partition("=")[0].strip()
        section, _, name = key.partition(".")
        value = raw.get(section, {}).get(name) if key in FILE_KEYS and isinstance(raw.get(section), dict) else None
        if not isinstance(value, str) or not value:
            continue
        file, colon, rest = value.rpartition(":") if key in ("controller.law", "feedforward.function") else (value, "", "")
        if file and not Path(file).is_absolute() and (key != "plant.model" or file.endswith(".xml")):
            raw[section][name] = str(Path.cwd() / file) + colon + rest
