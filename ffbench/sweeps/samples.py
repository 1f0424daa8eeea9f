"""The samples of a sweep: `--grid` and `--vary`, the scenarios they make, their validation, one sample's run."""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import itertools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..errors import InputError
from ..results import metrics as metrics_mod
from ..plant import robot
from ..results.metrics import METRIC_NAMES
from ..scenario import MODEL_PARAMETERS, Scenario, _coerce, parse_override, schema_keys, user_param


PERCENTILES = {"p50": 50.0, "p95": 95.0, "p99": 99.0, "pmax": 100.0}

#: The files of an output directory: the table, its plan, and what is made from them.
TABLE, PLAN = "samples.csv", "plan.json"
OUTPUTS = ("summary.json", "histogram.png", "sensitivity.png", "grid.png", "worst.rrd")
PLAN_FORMAT = "ffbench sweep plan 1"

#: At most this many samples in one sweep (grid points x draws, plus the one-at-a-time draws): each is a resolved
#: scenario held in memory and validated before any runs, so a larger sweep is refused before anything is built.
MAX_SAMPLES = 100_000

#: Scenario keys whose value names a file relative to the scenario file (a law, a feedforward function, an MJCF
#: model, a setpoint CSV): resolved to absolute paths when a sweep is planned, so that a sample finds its file
#: whatever it is named and wherever it runs; plan.json records each file's content hash for --resume.
PATH_KEYS = ("controller.law", "feedforward.function", "plant.model", "trajectory.path")


class SampleError(Exception):
    """A sample that could not be run for a reason other than bad input.

    An error inside ffbench or MuJoCo, or a worker process that died. The
    message is one line and names the sample; it pickles intact, so it
    crosses process-pool and Ray boundaries as itself.
    """

    def __init__(self, message: str) -> None:
        self.message = " ".join(str(message).split())
        super().__init__(self.message)

    def __reduce__(self):
        return (type(self), (self.message,))


@dataclass(frozen=True)
class Variation:
    """One varied source: ``key`` drawn uniformly within +-width or normally with std width."""

    key: str
    distribution: str  # "uniform" or "normal"
    width: float
    relative: bool

    def describe(self) -> str:
        width = f"{self.width * 100:g} %" if self.relative else f"{self.width:g}"
        return f"{self.key} {self.distribution} {'+-' if self.distribution == 'uniform' else 'std '}{width}"

    def sigma(self, nominal: float) -> float:
        """The standard deviation of the draws."""
        w = self.width * (abs(nominal) if self.relative else 1.0)
        return w if self.distribution == "normal" else w / math.sqrt(3.0)

    def draw(self, nominal: float, rng: np.random.Generator) -> float:
        w = self.width * (abs(nominal) if self.relative else 1.0)
        if self.distribution == "normal":
            return float(nominal + rng.normal(0.0, w))
        return float(nominal + rng.uniform(-w, w))


def parse_vary(text: str, source: str = "--vary") -> Variation:
    key, sep, spec = text.partition("=")
    key, spec = key.strip(), spec.strip()
    _check_key(key, source)
    if not sep or not spec:
        raise InputError(source, text, "expected KEY=WIDTH, e.g. plant.mass=5% or plant.mass=normal:2%")
    dist = "uniform"
    if ":" in spec:
        dist, spec = (part.strip() for part in spec.split(":", 1))
        if dist not in ("uniform", "normal"):
            raise InputError(source, key, f"unknown distribution {dist!r}: uniform or normal")
    relative = spec.endswith("%")
    try:
        width = float(spec[:-1] if relative else spec) / (100.0 if relative else 1.0)
    except ValueError:
        raise InputError(source, key, f"width {spec!r} is not a number") from None
    if not width >= 0 or not math.isfinite(width):
        raise InputError(source, key, f"width must be >= 0 and finite (got {spec!r})")
    kind = float if user_param(key) else schema_keys()[key].metadata["kind"]  # a law's parameter: its nominal must be a number (`plan`)
    if kind is not float:
        raise InputError(source, key, f"cannot be varied: it is {_KIND_NAMES.get(kind, kind.__name__)}, and Monte Carlo draws real numbers (give its values with --grid)")
    return Variation(key, dist, width, relative)


_KIND_NAMES = {bool: "a boolean", int: "an integer", str: "a string", dict: "a table"}


def parse_grid(text: str, source: str = "--grid") -> tuple[str, list[Any]]:
    """``KEY=V1,V2,...``: the key and its values, each checked as the scenario checks it."""
    key, sep, spec = text.partition("=")
    key = key.strip()
    _check_key(key, source)
    if not sep or not spec.strip():
        raise InputError(source, text, "expected KEY=V1,V2,..., e.g. controller.kp=20,40,80")
    return key, grid_values(key, [parse_override(f"{key}={v}")[1] for v in spec.split(",")], source)


def grid_values(key: str, values: Sequence[Any], source: str) -> list[Any]:
    """The values of a grid axis in the key's type (20 -> 20.0 for a real key), each checked like the scenario's."""
    if user_param(key):  # the user's law or function takes them as they are given (TOML's types)
        return list(values)
    f = schema_keys()[key]
    return [_coerce(source, key, v, f) for v in values]


def _check_key(key: str, source: str) -> None:
    known = list(schema_keys())
    if key not in known and not user_param(key):
        from ..scenario import _suggest

        raise InputError(source, key, "unknown key" + _suggest(key, known))
    if key.startswith("sweep."):
        raise InputError(source, key, "a setting of the sweep itself cannot be swept")


@dataclass(frozen=True)
class Sample:
    """One sample of a sweep: where it comes from and the resolved scenario it runs."""

    index: int
    group: str  # "combined" or "oat:<key>"
    settings: dict[str, Any]  # the grid and varied values of this sample
    scenario: dict[str, Any]  # the resolved scenario, plain data
    source: str = "<dict>"  # the scenario file the sweep was made from

    @property
    def label(self) -> str:
        """How messages name the sample: its file, index and settings."""
        shown = ", ".join(f"{k}={_show(v)}" for k, v in self.settings.items())
        return f"{self.source}: sample {self.index}" + (f" ({shown})" if shown else "")


def _show(value: Any) -> str:
    return f"{value:.6g}" if isinstance(value, float) else str(value)


def _set(data: dict, key: str, value: Any) -> None:
    section, name = key.split(".", 1)
    table = data.setdefault(section, {})
    if user_param(key):  # controller.params.NAME: NAME in the section's params table
        table["params"] = {**(table.get("params") or {}), name[len("params."):]: value}
    else:
        table[name] = value


def _get(data: dict, key: str) -> Any:
    section, name = key.split(".", 1)
    if user_param(key):
        return ((data.get(section) or {}).get("params") or {}).get(name[len("params."):])
    return data.get(section, {}).get(name)


def _absolute(key: str, value: Any, source: str) -> Any:
    """A path-valued key's value (`PATH_KEYS`) made absolute against the scenario file's folder; anything else as it is."""
    if not isinstance(value, str) or source in ("<dict>", "") or key not in PATH_KEYS:
        return value
    folder = Path(source).resolve().parent
    if key in ("controller.law", "feedforward.function"):
        where, sep, name = value.rpartition(":")
        if not sep or not where.endswith(".py") or Path(where).is_absolute():
            return value  # "module:Name", or already absolute
        return f"{folder / where}:{name}"
    if key == "plant.model":
        from ..plant import BUILTIN

        if value in BUILTIN or Path(value).is_absolute():
            return value
    elif Path(value).is_absolute():
        return value
    return str(folder / value)


def files_of(samples: Sequence[Sample]) -> list[Path]:
    """Every file the samples read when they run, once each: a law, a feedforward function and the user's own modules
    they import (`usercode.local_imports`), an MJCF model, a setpoint CSV."""
    from ..plant import BUILTIN, MODELS_DIR
    from ..sim.usercode import local_imports

    found: list[Path] = []
    asked: set[str] = set()  # the user's code already asked for its imports
    for s in samples:
        for key in PATH_KEYS:
            value = _get(s.scenario, key)
            if not isinstance(value, str):
                continue
            paths: list[Path] = []
            if key in ("controller.law", "feedforward.function"):
                where, sep, _ = value.rpartition(":")
                if not sep:
                    continue
                if where.endswith(".py"):
                    paths.append(Path(where))
                if value not in asked:
                    asked.add(value)
                    paths += local_imports(value, s.label, key)
            elif key == "plant.model" and value in BUILTIN:
                paths.append(MODELS_DIR / value / f"{value}.xml")
            else:
                paths.append(Path(value))
            found += [path for path in paths if path not in found]
    return found


def _content_hash(path: Path) -> str | None:
    try:
        return "sha256:" + hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError:
        return None


def count(grid: Sequence[tuple[str, Sequence[Any]]], vary: Sequence[Any], samples: int) -> int:
    """How many samples `build` makes, computed without building any."""
    points = math.prod(len(v) for _, v in grid) if grid else 1
    n = points * (samples if vary else 1)
    if len(vary) > 1 or (vary and grid):
        n += len(vary) * samples
    return n


def build(
    base: Scenario,
    nominal: dict[str, Any],
    grid: Sequence[tuple[str, list[Any]]],
    vary: Sequence[Variation],
    samples: int,
    seed: int,
    models: dict[str, dict[str, Any]] | None = None,
) -> list[Sample]:
    """Every sample of a sweep, in index order.

    Args:
        base: the resolved scenario.
        nominal: its plain data with every plant parameter filled in (the nominal design).
        grid: (key, values) for the cartesian product.
        vary: the varied sources.
        samples: Monte Carlo draws per grid point (and per source, one at a time).
        seed: the sweep's seed.
        models: for a grid over ``plant.model``, each model's own nominal (as `nominal`, its parameters its
            file's): a sample of that model starts from it, and its feedforward's design is that model's.
    """
    points = [dict(zip([k for k, _ in grid], combo)) for combo in itertools.product(*[v for _, v in grid])] or [{}]
    base_nominal = nominal
    draws = samples if vary else 1
    out: list[Sample] = []

    def make(group: str, point: dict, varied: Sequence[Variation]) -> None:
        index = len(out)
        rng = np.random.default_rng([seed, index])
        nominal = (models or {}).get(point.get("plant.model"), base_nominal)
        data = copy.deepcopy(nominal)
        data["name"] = f"{base.name}-{index}"
        settings: dict[str, Any] = {}
        for key, value in point.items():
            _set(data, key, value)
            settings[key] = value
        for v in varied:
            value = v.draw(float(_get(data, v.key)), rng)
            if v.key == "controller.delay":  # whole ticks
                rate = float(_get(data, "controller.rate"))
                value = max(0.0, round(value * rate) / rate)
            _set(data, v.key, value)  # a non-physical draw (a negative mass) is reported by validate(), not folded
            settings[v.key] = value
        # The feedforward keeps the nominal design: a model-based design sees the nominal plant.
        base_error = nominal["feedforward"].get("model_error", 0.0)
        e0 = (lambda n: base_error.get(n, 0.0)) if isinstance(base_error, dict) else (lambda n: base_error)
        compensation = {
            n: (1 + e0(n)) * nominal["plant"][n] / data["plant"][n] - 1
            for n in MODEL_PARAMETERS
            if nominal["plant"].get(n) is not None and data["plant"].get(n) != nominal["plant"][n]
            and isinstance(data["plant"][n], float) and data["plant"][n] > 0  # else validate() refuses the sample
        }
        if compensation:
            data["feedforward"]["model_error"] = {n: e0(n) for n in MODEL_PARAMETERS if nominal["plant"].get(n) is not None} | compensation
        if data.get("sensor", {}).get("noise"):
            data["sensor"]["seed"] = int(seed) * 1_000_003 + index
        out.append(Sample(index, group, settings, data, base.source))

    for point in points:
        for _ in range(draws):
            make("combined", point, vary)
    if len(vary) > 1 or (vary and grid):
        for v in vary:
            for _ in range(samples):
                make(f"oat:{v.key}", points[0], [v])
    return out


def build_plant(s: Scenario):
    """The plant of a scenario, of one joint or several (each is checked as its run would)."""
    from .. import plant as plant_mod

    if robot.actuator_count(s) > 1:
        return robot.build(s)
    return plant_mod.build(s)


def validate(samples: Sequence[Sample]) -> None:
    """Check every sample as its run would, before any runs: the scenario schema and the plant it builds.

    Raises:
        InputError: for the first bad sample, naming it and the value.
    """
    from ..scenario import from_dict
    from ..sim.usercode import load_object

    built: set = set()
    checked: dict = {}  # (key, value) of the files already loaded or found -> the object loaded
    bound: set = set()  # (key, value, parameter names) already bound to the law's or function's signature
    for sample in samples:
        s = from_dict(sample.scenario, source=sample.label, default_name=sample.scenario.get("name", "sample"))
        for key in ("controller.law", "feedforward.function", "trajectory.path"):  # as the sample's run will, before any runs
            value = _get(sample.scenario, key)
            if not isinstance(value, str):
                continue
            if (key, value) not in checked:
                if key == "trajectory.path" and not Path(value).is_file():
                    raise InputError(sample.label, key, f"no such file {value!r}")
                checked[key, value] = None if key == "trajectory.path" else load_object(value, sample.label, key)
            params = (sample.scenario.get(key.split(".")[0]) or {}).get("params") or {}
            if key != "trajectory.path" and (key, value, tuple(params)) not in bound:
                _bind(checked[key, value], key, value, params, sample.label)
                bound.add((key, value, tuple(params)))
        key = (dataclasses.astuple(s.plant), s.timestep, s.physics.integrator, s.physics.noslip_iterations, s.physics.noslip_tolerance, s.controller.measure)
        if key not in built:  # the plant the sample changes: applicable keys, a model MuJoCo compiles
            build_plant(s)
            built.add(key)


def _bind(target: Any, key: str, value: str, params: dict, label: str) -> None:
    """A sample's params (a grid over controller.params.NAME, say) checked against the signature that takes them, before
    any runs, as its run will (`usercode.refused`): a law's class (its constructor), a feedforward function (after its
    setpoint and plant arguments)."""
    from ..sim.usercode import refused

    law = key == "controller.law"
    if law and not isinstance(target, type):
        if params:  # as the run would refuse it (`ffbench.sim.runner`)
            raise InputError(label, "controller.params", f"{value} is not a class: it takes no parameters")
        return
    why = refused(target, params) if law else refused(target, params, None, None)
    if why is not None:
        raise InputError(label, key.split(".")[0] + ".params", f"{value} does not take these parameters: {why}")


def run_sample(sample: Sample) -> dict[str, Any]:
    """Run one sample (in any process): its row of the per-sample table."""
    from ..sim import runner
    from ..scenario import from_dict

    result = runner.run(from_dict(sample.scenario, source=sample.label, default_name=sample.scenario["name"]))
    if result.trace.interrupted_at is not None:
        # The loop stops a run at Ctrl-C / SIGTERM and keeps what ran: a cut sample is not a finished one,
        # and is never tabulated as one. The interrupt goes on (the sweep stops, the finished rows kept).
        raise KeyboardInterrupt(f"{sample.label}: interrupted at t = {result.trace.interrupted_at:g} s")
    row: dict[str, Any] = {"index": sample.index, "group": sample.group, **sample.settings,
                           "diverged": result.diverged, "diverged_at": result.diverged_at}
    for name in METRIC_NAMES + metrics_mod.joint_metric_names(result.trace.joints):
        row[name] = result.metrics.get(name)
    return row
