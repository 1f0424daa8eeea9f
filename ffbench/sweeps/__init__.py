"""Sweeps and error budgets (``ffbench sweep``): grids, Monte Carlo over tolerances, one-at-a-time sensitivity.

A sweep is a list of samples, each a resolved scenario (plain data, so that
any worker can run it: a process of a local pool or a Ray task). Sample i's
random draws come from ``numpy.random.default_rng([seed, i])``, so the results
depend neither on the executor nor on the number of workers or their order.

- Grid (``controller.kp=20,40,80``): the cartesian product of the values.
- Monte Carlo (``plant.mass=5%``): uniform within +-5 % of the nominal value
  by default, ``normal:2%`` for a normal distribution of that standard
  deviation, absolute widths without the %. Each grid point gets `samples`
  draws: the "combined" group.
- One at a time: each varied source alone, `samples` draws at the first grid
  point, the others nominal: the error budget's sensitivities, each source's
  share of the summed variance.

The plant varies; the feedforward keeps its nominal design (that is the
point of the study): for model-based feedforward the varied plant
parameters are compensated in `feedforward.model_error`, so the design sees
the nominal plant.

A diverged sample counts as infinitely bad in the percentiles and is listed,
never dropped.

Every sample is validated before the first one runs (`validate`: the
scenario schema and the plant the sample builds), so a drawn value that is
not physical (a negative gain) is reported with the sample and the value.
An error inside a worker comes back as one line naming the sample
(`InputError` for bad input, `SampleError` otherwise), from a process pool
or Ray alike; pool workers exit when the main process goes, however it goes.

The output directory (``--out DIR``) holds the plan (``plan.json``: the
resolved scenario, grid, vary, samples, seed and a hash of every sample) and
the table (``samples.csv``), which is a journal: each finished row is
appended whole or not at all. A resume continues only a table of the same
plan (else `InputError`, the table untouched) and drops a torn last row with
a warning; a new sweep leaves an existing table as it is until its own first
row replaces it.
"""

from __future__ import annotations

import contextlib
import copy
import csv
import dataclasses
import errno
import hashlib
import io
import itertools
import json
import math
import os
import shutil
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Sequence

import numpy as np

from ..errors import InputError
from ..results.checks import Check, within
from ..files import check_writable, json_safe, write_atomic
from ..results import metrics as metrics_mod
from ..plant import robot
from ..results.metrics import METRIC_NAMES
from ..scenario import MODEL_PARAMETERS, Scenario, _coerce, parse_override, schema_keys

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
    kind = schema_keys()[key].metadata["kind"]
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
    f = schema_keys()[key]
    return [_coerce(source, key, v, f) for v in values]


def _check_key(key: str, source: str) -> None:
    known = list(schema_keys())
    if key not in known:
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
    data.setdefault(section, {})[name] = value


def _get(data: dict, key: str) -> Any:
    section, name = key.split(".", 1)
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
    """Every file the samples read when they run (a law, a feedforward function, an MJCF model, a setpoint CSV), once each."""
    from ..plant import BUILTIN, MODELS_DIR

    found: list[Path] = []
    for s in samples:
        for key in PATH_KEYS:
            value = _get(s.scenario, key)
            if not isinstance(value, str):
                continue
            if key in ("controller.law", "feedforward.function"):
                where, sep, _ = value.rpartition(":")
                if not sep or not where.endswith(".py"):
                    continue  # an importable module: not a file of the plan
                path = Path(where)
            elif key == "plant.model" and value in BUILTIN:
                path = MODELS_DIR / value / f"{value}.xml"
            else:
                path = Path(value)
            if path not in found:
                found.append(path)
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
) -> list[Sample]:
    """Every sample of a sweep, in index order.

    Args:
        base: the resolved scenario.
        nominal: its plain data with every plant parameter filled in (the nominal design).
        grid: (key, values) for the cartesian product.
        vary: the varied sources.
        samples: Monte Carlo draws per grid point (and per source, one at a time).
        seed: the sweep's seed.
    """
    points = [dict(zip([k for k, _ in grid], combo)) for combo in itertools.product(*[v for _, v in grid])] or [{}]
    draws = samples if vary else 1
    out: list[Sample] = []

    def make(group: str, point: dict, varied: Sequence[Variation]) -> None:
        index = len(out)
        rng = np.random.default_rng([seed, index])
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

    built: set = set()
    for sample in samples:
        s = from_dict(sample.scenario, source=sample.label, default_name=sample.scenario.get("name", "sample"))
        key = (dataclasses.astuple(s.plant), s.timestep, s.physics.integrator, s.physics.noslip_iterations, s.physics.noslip_tolerance, s.controller.measure)
        if key not in built:  # the plant the sample changes: applicable keys, a model MuJoCo compiles
            build_plant(s)
            built.add(key)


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


# -- executors ------------------------------------------------------------------------------


Progress = Callable[[int, int], None]


def _work(sample: Sample) -> tuple[bool, Any]:
    """Run a sample in a worker: (True, its row), or (False, the error as one line naming it).

    The error is returned, not raised, so that nothing but our own picklable
    types ever crosses the process or Ray boundary.
    """
    try:
        return True, run_sample(sample)
    except InputError as exc:
        if not exc.source.startswith(sample.label):
            exc = InputError(f"{sample.label}: {exc.source}" if exc.source else sample.label, exc.key, exc.message)
        return False, exc
    except Exception as exc:  # noqa: BLE001 - any failure is the sample's, reported as one line
        text = str(exc).strip()
        return False, SampleError(f"{sample.label}: {type(exc).__name__}" + (f": {text.splitlines()[0]}" if text else ""))


def _unwrap(result: tuple[bool, Any]) -> dict[str, Any]:
    ok, value = result
    if not ok:
        raise value
    return value


#: prctl(2) option: the signal a process gets when its parent dies (Linux).
PR_SET_PDEATHSIG = 1


def _worker_init(parent: int) -> None:
    """In each pool worker: exit when the main process goes; leave Ctrl-C and SIGTERM to it."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole process group: the main process handles it
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # not the CLI's handler, inherited through fork
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            import ctypes

            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
    if os.getppid() != parent:  # the main process died before prctl
        os._exit(1)
    # Elsewhere (and if prctl failed): notice the parent's death within half a second.
    threading.Thread(target=_watch_parent, args=(parent,), name="ffbench-parent-watch", daemon=True).start()


def _watch_parent(parent: int) -> None:
    while True:
        time.sleep(0.5)
        if os.getppid() != parent:
            os._exit(1)


def _stop(pool) -> None:
    """Stop a process pool now: its workers are killed (a running sample is lost either way), pending work dropped."""
    for proc in list((getattr(pool, "_processes", None) or {}).values()):
        with contextlib.suppress(Exception):
            proc.kill()
    pool.shutdown(wait=True, cancel_futures=True)


def _local(samples: Sequence[Sample], workers: int) -> Iterator[dict[str, Any]]:
    if workers <= 1 or len(samples) <= 1:
        for s in samples:
            yield _unwrap(_work(s))
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    pool = ProcessPoolExecutor(max_workers=min(workers, len(samples)), mp_context=mp.get_context("fork"),
                               initializer=_worker_init, initargs=(os.getpid(),))
    try:
        futures = [pool.submit(_work, s) for s in samples]
        for f in as_completed(futures):
            yield _unwrap(f.result())
    except BrokenProcessPool:
        _stop(pool)
        raise SampleError("a worker process died while running a sample (killed, or out of memory?)") from None
    except BaseException:  # an error, Ctrl-C, SIGTERM, or the consumer closing the generator
        _stop(pool)
        raise
    pool.shutdown(wait=True)


def _ray(samples: Sequence[Sample], address: str | None, workers: int | None) -> Iterator[dict[str, Any]]:
    try:
        import ray
    except ImportError:
        raise InputError("--executor", "ray", "Ray is not installed: pip install 'ffbench[ray]'") from None
    started = False
    if not ray.is_initialized():
        kwargs = {"address": address} if address else {"num_cpus": workers or os.cpu_count(), "include_dashboard": False}
        ray.init(log_to_driver=False, **kwargs)
        started = True
    try:
        remote = ray.remote(num_cpus=1)(_work)
        pending = [remote.remote(s) for s in samples]
        try:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                for ref in done:
                    try:
                        result = ray.get(ref)
                    except ray.exceptions.RayError as exc:  # the task never returned: a worker or node died
                        first = (str(exc).strip().splitlines() or [""])[0]
                        raise SampleError(f"Ray: {type(exc).__name__}" + (f": {first}" if first else "")) from None
                    yield _unwrap(result)
        except BaseException:
            for ref in pending:
                with contextlib.suppress(Exception):
                    ray.cancel(ref, force=True)
            raise
    finally:
        if started:
            ray.shutdown()


def execute(samples: Sequence[Sample], executor: str = "local", workers: int | None = None, address: str | None = None) -> Iterator[dict[str, Any]]:
    """The rows of the samples, in completion order.

    Raises (while iterating):
        InputError: a sample's bad input, naming the sample.
        SampleError: a sample that failed otherwise, or a worker that died.
    """
    if executor == "ray":
        return _ray(samples, address, workers)
    return _local(samples, workers or os.cpu_count() or 1)


# -- the table --------------------------------------------------------------------------------


def columns(samples: Sequence[Sample]) -> list[str]:
    keys: list[str] = []
    for s in samples:
        for k in s.settings:
            if k not in keys:
                keys.append(k)
    joints: tuple[str, ...] = ()
    if samples and isinstance(samples[0].scenario, dict):  # a robot's rows add its joints' metrics
        from ..scenario import from_dict

        first = samples[0]
        try:
            joints = robot.joint_names(from_dict(first.scenario, source=first.label, default_name=first.scenario.get("name", "sample")))
        except InputError:  # validation reports it, naming the sample
            joints = ()
    return ["index", "group", *keys, "diverged", "diverged_at", *METRIC_NAMES, *metrics_mod.joint_metric_names(joints)]


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, dict):  # a model_error table
        return json.dumps(json_safe(value), sort_keys=True)
    return str(value)


def _line(header: Sequence[str], row: dict[str, Any]) -> bytes:
    buf = io.StringIO()
    csv.writer(buf).writerow([_cell(row.get(k)) for k in header])
    return buf.getvalue().encode("utf-8")


def _kinds() -> dict[str, type]:
    return {k: f.metadata["kind"] for k, f in schema_keys().items()}


def _parse(column: str, text: str, kinds: dict[str, type]) -> Any:
    """A cell read back as the value it was written from (ValueError if it cannot be)."""
    if text == "":
        return None
    if column == "index":
        return int(text)
    if column == "group":
        return text
    kind = bool if column == "diverged" else kinds.get(column)
    if kind is bool:
        return {"True": True, "False": False}[text] if text in ("True", "False") else _bad(text)
    if kind is int:
        return int(text)
    if kind is str:
        return text
    if text.startswith("{"):
        return json.loads(text)
    if kind is float:
        return float(text)
    if text.lstrip("-").isdigit():  # metrics, as written: a float always has a '.', an 'e', 'inf' or 'nan'
        return int(text)
    try:
        return float(text)
    except ValueError:
        return text


def _bad(text: str):
    raise ValueError(f"{text!r} is not True or False")


@dataclass
class Journal:
    """What a per-sample table holds: its header, its whole rows, and whether a torn last row was left out."""

    header: list[str]
    rows: list[dict[str, Any]]
    torn: bool


def read_journal(path: Path) -> Journal:
    """The table, with a torn last row (a kill or a full disk mid-write) left out and flagged.

    Raises:
        InputError: a table that is not one ffbench wrote (a bad row before the last).
    """
    path = Path(path)
    data = path.read_bytes()
    cut = data.rfind(b"\n") + 1
    torn = cut < len(data)  # every row ffbench writes ends with a newline
    try:
        lines = list(csv.reader(io.StringIO(data[:cut].decode("utf-8"), newline="")))
    except (UnicodeDecodeError, csv.Error) as exc:
        raise InputError(str(path), "", f"not a table written by ffbench sweep ({exc})") from None
    if not lines:
        return Journal([], [], torn)
    header, kinds, rows = lines[0], _kinds(), []
    for n, fields in enumerate(lines[1:], start=2):
        last = n == len(lines)
        try:
            if len(fields) != len(header):
                raise ValueError(f"{len(fields)} fields, the header has {len(header)}")
            rows.append({k: _parse(k, v, kinds) for k, v in zip(header, fields)})
        except (ValueError, KeyError) as exc:
            if last and not torn and len(fields) < len(header):
                torn = True  # cut short at a quoted line break: still the torn tail
                break
            raise InputError(str(path), f"row {n}", f"{exc}: not a table written by ffbench sweep") from None
    return Journal(header, rows, torn)


def read_table(path: Path) -> list[dict[str, Any]]:
    """Rows of a per-sample CSV, values parsed back in their types (the scenario schema's for settings); a torn last row is left out."""
    return read_journal(path).rows


def write_table(path: Path, header: Sequence[str], rows: Iterable[dict[str, Any]]) -> None:
    buf = io.BytesIO()
    buf.write(_line(header, dict(zip(header, header))))
    for r in rows:
        buf.write(_line(header, r))
    write_atomic(path, buf.getvalue())


def _append(fd: int, data: bytes, path: Path) -> None:
    """Append one row whole or not at all: what a failed write (a full disk) or an interrupt left is cut off again."""
    end = os.lseek(fd, 0, os.SEEK_END)
    view = memoryview(data)
    try:
        while view:  # a short write is followed by another, which writes the rest or raises the reason
            n = os.write(fd, view)
            if n == 0:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            view = view[n:]
    except BaseException as exc:
        with contextlib.suppress(OSError):
            os.ftruncate(fd, end)
        if isinstance(exc, OSError):
            raise OSError(exc.errno, exc.strerror or str(exc), str(path)) from None
        raise


# -- the plan ----------------------------------------------------------------------------------


def _canonical(value: Any) -> str:
    return json.dumps(json_safe(value), sort_keys=True, separators=(",", ":"), allow_nan=False)


#: Scenario keys that do not change a sample's row: left out of the plan's hash.
_NOT_IN_ROWS = ("name", "description", "expect", "sweep")


def plan_record(samples: Sequence[Sample], plan: "Plan | None" = None) -> dict[str, Any]:
    """What plan.json holds: a hash of every sample, and the plan's definition to tell what differs."""
    digest = hashlib.sha256()
    for s in samples:
        scenario = {k: v for k, v in s.scenario.items() if k not in _NOT_IN_ROWS}
        digest.update(_canonical([s.index, s.group, s.settings, scenario]).encode())
        digest.update(b"\n")
    record: dict[str, Any] = {"format": PLAN_FORMAT, "hash": f"sha256:{digest.hexdigest()}", "count": len(samples)}
    # The content of every file the samples read: a resume after the MJCF or the law changed would mix two plants.
    record["files"] = {str(path): _content_hash(path) for path in files_of(samples)}
    if plan is not None:
        record.update(plan.describe())
    return json.loads(_canonical(record))  # as it reads back from the file


def _flat(data: Any, prefix: str = "") -> dict[str, Any]:
    if not isinstance(data, dict):
        return {}
    out = {}
    for k, v in data.items():
        if not prefix and k in _NOT_IN_ROWS:
            continue
        if isinstance(v, dict) and not prefix:
            out.update(_flat(v, f"{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _differences(stored: dict[str, Any], now: dict[str, Any]) -> list[str]:
    """What differs between two plan records, for the user."""
    out = []

    def differ(what: str, a: Any, b: Any) -> None:
        if a != b:
            out.append(f"{what} {'(none)' if a is None else a} in plan.json, {'(none)' if b is None else b} now")

    for key in ("samples", "seed"):
        differ(key, stored.get(key), now.get(key))
    for section, key_of in (("grid", lambda e: e[0]), ("vary", lambda e: e["key"])):
        a = {key_of(e): e for e in stored.get(section) or []}
        b = {key_of(e): e for e in now.get(section) or []}
        for k in list(a) + [k for k in b if k not in a]:
            show = (lambda e: e and e[1]) if section == "grid" else (lambda e: e and Variation(**e).describe().split(" ", 1)[1])
            differ(f"{section} {k}", show(a.get(k)), show(b.get(k)))
    a, b = _flat(stored.get("scenario")), _flat(now.get("scenario"))
    for k in list(a) + [k for k in b if k not in a]:
        differ(f"scenario {k}", a.get(k), b.get(k))
    return out


def _resume(out: Path, samples: Sequence[Sample], header: Sequence[str], record: dict[str, Any], warn: Callable[[str], None]) -> dict[int, dict]:
    """The finished rows of an existing table of the same plan; refuses (InputError) a table of another."""
    table, planfile = out / TABLE, out / PLAN
    refuse = "the table is left as it is: run without --resume to start over, or give another --out"
    if not planfile.exists():
        raise InputError("--resume", str(out), f"has {TABLE} but no {PLAN}, so which plan made it is unknown; {refuse}")
    try:
        stored = json.loads(planfile.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(str(planfile), "", f"cannot read the plan ({exc}); {refuse}") from None
    if not isinstance(stored, dict) or stored.get("format") != PLAN_FORMAT:
        raise InputError(str(planfile), "", f"not a plan written by ffbench sweep; {refuse}")
    for path, digest in (stored.get("files") or {}).items() if isinstance(stored.get("files"), dict) else ():
        now = (record.get("files") or {}).get(path, _content_hash(Path(path)))
        if now != digest:
            what = "is gone" if now is None else "changed since the sweep started (its content is not the one plan.json records)"
            raise InputError("--resume", str(out), f"{path} {what}: the finished samples ran with the old one; {refuse}")
    if stored.get("hash") != record["hash"]:
        diffs = _differences(stored, record) or ["its samples differ from this sweep's" + (" (made by another version of ffbench?)" if "scenario" in stored and "scenario" in record else "")]
        more = f"; and {len(diffs) - 4} more" if len(diffs) > 4 else ""
        raise InputError("--resume", str(out), f"made with another plan: {'; '.join(diffs[:4])}{more}; {refuse}")
    journal = read_journal(table)
    if journal.header and journal.header != list(header):
        raise InputError("--resume", str(table), f"its columns are not this sweep's (made by another version of ffbench?); {refuse}")
    by_index = {s.index: s for s in samples}
    done: dict[int, dict] = {}
    for row in journal.rows:
        i = row["index"]
        s = by_index.get(i)
        if s is None:
            problem = "is not a sample of this plan"
        elif i in done:
            problem = "appears twice"
        elif row["group"] != s.group:
            problem = f"is in group {row['group']!r}, the plan's {s.group!r}"
        else:
            problem = next((f"has {k} = {row.get(k)!r}, the plan's {v!r}" for k, v in s.settings.items() if row.get(k) != v), None)
        if problem:
            raise InputError(str(table), f"sample {i}", f"{problem}: the table was changed since it was written; {refuse}")
        done[i] = row
    if journal.torn:
        warn(f"{table}: the last row was cut short (a kill or a full disk while it was written): it is dropped, and its sample runs again")
    if journal.torn or not journal.header:
        write_table(table, header, journal.rows)
    return done


# -- statistics ----------------------------------------------------------------------------


def _values(rows: Sequence[dict], metric: str) -> np.ndarray:
    vals = []
    for r in rows:
        v = r.get(metric)
        if r.get("diverged"):
            vals.append(math.inf)  # a diverged sample is the worst, not missing
        elif v is not None:
            vals.append(float(v))
    return np.array(vals, dtype=float)


def percentiles(rows: Sequence[dict], metric: str) -> dict[str, float] | None:
    """p50, p95, p99 and the maximum (pmax) of a metric; diverged samples count as +inf."""
    v = _values(rows, metric)
    if not len(v):
        return None
    out = {}
    for name, q in PERCENTILES.items():
        with np.errstate(invalid="ignore"):
            p = float(np.percentile(v, q))
        out[name] = math.inf if math.isnan(p) else p  # interpolating towards an infinite sample
    return out


def headline(rows: Sequence[dict], base: Scenario | None = None) -> str:
    """The metric a sweep is judged by: the tool point's max error for a plant with several joints (without a tool
    site, its first joint's); the load's (max_abs_error_b) where the scenario `base` is about the load B
    (`ffbench.plant.target_is_b`); else max_abs_error."""
    from ..plant import target_is_b

    if any(r.get("max_tip_error") is not None for r in rows):
        return "max_tip_error"
    if rows and all(r.get("max_abs_error") is None for r in rows):
        joint = next((k for k in rows[0] if k.startswith("max_abs_error_") and metrics_mod.joint_of(k)), None)
        if joint is not None:
            return joint
    if base is not None and any(r.get("max_abs_error_b") is not None for r in rows) and target_is_b(base, two_mass=True):
        return "max_abs_error_b"
    return "max_abs_error"


def budget(rows: Sequence[dict], vary: Sequence[Variation], metric: str) -> dict[str, dict[str, float]] | None:
    """One-at-a-time variances of a metric per source, their shares and ranks."""
    var = {}
    for v in vary:
        vals = _values([r for r in rows if r["group"] == f"oat:{v.key}"], metric)
        vals = vals[np.isfinite(vals)]
        if len(vals) > 1:
            var[v.key] = float(np.var(vals, ddof=1))
    total = sum(var.values())
    if not var or total == 0:
        return None
    ranked = sorted(var, key=lambda k: -var[k])
    return {k: {"variance": var[k], "share": var[k] / total, "rank": ranked.index(k) + 1} for k in var}


@dataclass
class Summary:
    samples: int
    diverged: list[int]
    metrics: dict[str, dict[str, float]]
    budget: dict[str, dict[str, dict[str, float]]]
    grid: list[dict[str, Any]]
    first_order: dict[str, Any] | None = None  # a robot's error motions: see `first_order`

    def to_json(self) -> dict[str, Any]:
        out = {"samples": self.samples, "diverged": self.diverged, "metrics": self.metrics, "budget": self.budget, "grid": self.grid}
        if self.first_order is not None:
            out["first_order"] = self.first_order
        return json_safe(out)


def first_order(p: "Plan", rows: Sequence[dict]) -> dict[str, Any] | None:
    """For a robot whose sweep varies error motions: their first-order budget at the end pose beside the exact Monte Carlo
    of the same static tool-point error, over the combined samples' drawn values (None if nothing applies)."""
    keys = [v for v in p.vary if v.key.startswith("plant.") and v.key.split(".", 1)[1] in robot.ERROR_MOTIONS]
    if not keys or robot.actuator_count(p.base) <= 1 or robot.build(p.base).tool is None:
        return None
    sigmas = {v.key.split(".", 1)[1]: v.sigma(float(_get(p.nominal, v.key) or 0.0)) for v in keys}
    by_index = {smp.index: smp for smp in p.samples}
    drawn = [{k: by_index[r["index"]].settings.get(f"plant.{k}", 0.0) for k in sigmas} for r in rows if r["group"] == "combined"]
    return robot.first_order(p.base, sigmas, drawn)


def summarise(rows: Sequence[dict], grid: Sequence[tuple[str, list[Any]]], vary: Sequence[Variation], base: Scenario | None = None) -> Summary:
    combined = [r for r in rows if r["group"] == "combined"]
    metrics = {}
    budgets = {}
    for m in METRIC_NAMES:
        p = percentiles(combined, m)
        if p is not None:
            metrics[m] = p
            b = budget(rows, vary, m)
            if b:
                budgets[m] = b
    per_point = []
    main = headline(combined, base)
    if grid:
        keys = [k for k, _ in grid]
        for combo in itertools.product(*[v for _, v in grid]):
            point = dict(zip(keys, combo))
            members = [r for r in combined if all(r.get(k) == (float(v) if isinstance(v, (int, float)) else v) for k, v in point.items())]
            per_point.append({"point": point, "metric": main, main: percentiles(members, main)})
    return Summary(len(rows), sorted(r["index"] for r in rows if r.get("diverged")), metrics, budgets, per_point)


def _duration(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    seconds = round(seconds)
    if seconds < 60:
        return f"{seconds} s"
    if seconds < 3600:
        return f"{seconds // 60} min {seconds % 60:02d} s"
    return f"{seconds // 3600} h {seconds // 60 % 60:02d} min"


class ProgressBar:
    """Samples done, rate and time left, on stderr: a bar redrawn a few times a second on a terminal,
    a line per tenth of the sweep in a log (a file or a pipe)."""

    def __init__(self, total: int, done: int = 0, stream=None) -> None:
        self.stream = sys.stderr if stream is None else stream
        self.total, self.done, self.first = total, done, done
        self.start, self.last = time.monotonic(), 0.0
        self.tty = self.stream.isatty()
        self.open = False  # a bar drawn on the terminal without its newline yet

    def step(self) -> None:
        self.done += 1
        now = time.monotonic()
        if self.done < self.total and (now - self.last < 0.25 if self.tty else self.done % max(1, self.total // 10)):
            return
        self.last = now
        rate = (self.done - self.first) / max(now - self.start, 1e-9)
        left = (self.total - self.done) / rate if rate > 0 else math.inf
        text = f" {self.done}/{self.total} samples, {rate:.1f}/s, {_duration(left)} left"
        if self.tty:
            columns = shutil.get_terminal_size((80, 24)).columns
            width = max(10, min(30, columns - len(text) - 10))
            filled = int(width * self.done / max(self.total, 1))
            self.stream.write(f"\rsweep [{'#' * filled}{'.' * (width - filled)}]{text}"[: columns] + "\x1b[K")
            self.open = True
            if self.done >= self.total:
                self.close()
        else:
            self.stream.write(f"sweep:{text}\n")
        self.stream.flush()

    def close(self) -> None:
        """End the bar's line, so that what follows (a message, an error) starts on its own."""
        if self.open:
            self.stream.write("\n")
            self.stream.flush()
            self.open = False


def _warn(text: str) -> None:
    print(f"ffbench: warning: {text}", file=sys.stderr, flush=True)


def run_sweep(
    samples: Sequence[Sample],
    out: Path | None,
    executor: str = "local",
    workers: int | None = None,
    address: str | None = None,
    resume: bool = False,
    progress: bool = True,
    plan: "Plan | None" = None,
    warn: Callable[[str], None] = _warn,
) -> list[dict[str, Any]]:
    """Run the samples (those not already in `out` with `resume`); rows sorted by index.

    With `out`, rows are appended to ``out/samples.csv`` as they complete, each
    whole or not at all, so an interrupted sweep keeps what it finished; at the
    end the table is rewritten in index order. ``out/plan.json`` records the
    plan (`plan_record`, with `plan`'s definition when given), and `resume`
    continues only a table of the same plan. Without `resume`, existing
    outputs are left as they are until the first row of this sweep replaces
    them.

    Raises:
        InputError: a resume of another plan's table (which is left untouched), a sample's bad input.
        SampleError: a sample that failed otherwise.
        OSError: `out` cannot be written (naming the path).
    """
    header = columns(samples)
    rows: dict[int, dict] = {}
    table = planfile = None
    record: dict[str, Any] = {}
    fresh = True
    if out is not None:
        out = Path(out)
        table, planfile = out / TABLE, out / PLAN
        for path in (table, planfile):
            check_writable(path)
        record = plan_record(samples, plan)
        if resume and table.exists():
            rows.update(_resume(out, samples, header, record, warn))
            fresh = False
    todo = [s for s in samples if s.index not in rows]
    bar = ProgressBar(len(samples), len(rows)) if progress else None
    results = execute(todo, executor, workers, address)
    fd = None
    try:
        for row in results:
            row = {k: row.get(k) for k in header}  # every column, as a row read back from the table has
            rows[row["index"]] = row
            if table is not None:
                line = _line(header, row)
                if fd is None and fresh:
                    _start(out, header, line, record)  # the first row: now the new table replaces the old
                    fd = os.open(table, os.O_WRONLY | os.O_APPEND)
                else:
                    if fd is None:
                        fd = os.open(table, os.O_WRONLY | os.O_APPEND)
                    _append(fd, line, table)
            if bar:
                bar.step()
    finally:
        results.close()  # a pool stops (its workers killed) when the sweep stops early
        if fd is not None:
            os.close(fd)
        if bar:
            bar.close()
    ordered = [rows[i] for i in sorted(rows)]
    if table is not None:
        if fresh and fd is None:  # nothing ran: there is no table to replace yet
            _start(out, header, b"", record)
        write_table(table, header, ordered)
    return ordered


def _start(out: Path, header: Sequence[str], first: bytes, record: dict[str, Any]) -> None:
    """Replace an output directory's table by a new one (its header and first row) and its plan."""
    # The old plan goes first: no moment pairs it with the new table.
    for name in (PLAN, *OUTPUTS):  # and what was made from the old table
        with contextlib.suppress(FileNotFoundError):
            (out / name).unlink()
    write_atomic(out / TABLE, _line(header, dict(zip(header, header))) + first)
    write_atomic(out / PLAN, json.dumps(record, indent=1) + "\n")


def write_outputs(out: Path, rows: Sequence[dict], summary: Summary, base: Scenario, grid, vary) -> list[Path]:
    """summary.json and the plots."""
    written = [out / TABLE, out / PLAN]
    path = out / "summary.json"
    write_atomic(path, json.dumps(summary.to_json(), indent=2) + "\n")
    written.append(path)
    written += _plots(out, rows, summary, base, grid)
    return written


def _plots(out: Path, rows, summary: Summary, base: Scenario, grid) -> list[Path]:
    from ..outputs import plots  # matplotlib is imported only when a sweep draws its figures

    return plots.sweep_figures(out, rows, summary, base, grid)


@dataclass
class Plan:
    """A sweep ready to run: its definition and its samples (every one validated).

    Attributes:
        base: the resolved scenario (plant parameters filled in from the model).
        grid: (key, values) of each grid axis.
        vary: the Monte Carlo sources.
        samples: every sample, in index order.
        seed: the sweep's seed.
        draws: Monte Carlo draws per grid point (and per source, one at a time).
        nominal: `base` as plain data, as the samples start from it.
    """

    base: Scenario
    grid: list[tuple[str, list[Any]]]
    vary: list[Variation]
    samples: list[Sample]
    seed: int
    draws: int
    nominal: dict[str, Any] = field(default_factory=dict)

    def describe(self) -> dict[str, Any]:
        """The plan's definition, as plan.json records it."""
        return {"scenario": self.nominal, "grid": [[k, v] for k, v in self.grid],
                "vary": [dataclasses.asdict(v) for v in self.vary], "samples": self.draws, "seed": self.seed}


def plan(base: Scenario, grid_args: Sequence[str] = (), vary_args: Sequence[str] = (), samples: int | None = None, seed: int | None = None) -> Plan:
    """The sweep of a scenario: its [sweep] section, then the command line's --grid and --vary on top.

    Every sample is built and validated here, before any runs.

    Raises:
        InputError: a bad grid value or Monte Carlo source, or a sample that is not a valid scenario
            (a drawn negative gain: named with its sample and value).
    """
    from .. import plant as plant_mod

    src = base.source
    grid: dict[str, list[Any]] = {}
    for key, values in (base.sweep.grid or {}).items():
        where = f"{src}: sweep.grid"
        _check_key(key, where)
        if not isinstance(values, (list, tuple)) or not values:
            raise InputError(src, f"sweep.grid.{key}", f"expected a non-empty list of values, got {values!r}")
        grid[key] = grid_values(key, values, where)
    for text in grid_args:
        key, values = parse_grid(text)
        grid[key] = values
    for key in grid:
        if key in PATH_KEYS:  # a sample's file is the scenario file's neighbour, not its label's
            grid[key] = [_absolute(key, v, src) for v in grid[key]]
    vary: dict[str, Variation] = {}
    for key, spec in (base.sweep.vary or {}).items():
        vary[key] = parse_vary(f"{key}={spec}", source=f"{src}: sweep.vary")
    for text in vary_args:
        v = parse_vary(text)
        vary[v.key] = v
    draws = samples if samples is not None else base.sweep.samples
    if isinstance(draws, bool) or not isinstance(draws, int) or draws < 1:
        raise InputError("--samples", str(draws), "must be a whole number, at least 1")
    seed = base.sweep.seed if seed is None else seed
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise InputError("--seed", str(seed), "must be a whole number >= 0")
    if draws > MAX_SAMPLES:
        raise InputError("--samples" if samples is not None else src, "" if samples is not None else "sweep.samples",
                         f"{draws} draws per grid point: at most {MAX_SAMPLES:,} samples in one sweep")
    total = count(list(grid.items()), list(vary.values()), draws)
    if total > MAX_SAMPLES:
        sizes = " x ".join(f"{len(v)} ({k})" for k, v in grid.items())
        what = (f"the grid {sizes}" if grid else "") + (f"{' with ' if grid else ''}{draws} draws per point" if vary else "")
        raise InputError("--grid" if grid_args else src, "" if grid_args else ("sweep.grid" if grid else "sweep.samples"),
                         f"{what} makes {total:,} samples: at most {MAX_SAMPLES:,} in one sweep")
    resolved = base if robot.actuator_count(base) > 1 else base.replace(plant=plant_mod.build(base).params)
    nominal = resolved.to_dict()
    if resolved is base and robot.actuator_count(base) > 1:  # a robot: its error motions are nominally zero
        for k in robot.ERROR_MOTIONS:
            nominal["plant"].setdefault(k, 0.0)
    model = nominal["plant"]["model"]
    if model not in plant_mod.BUILTIN:  # a path relative to the scenario file: a worker may run elsewhere
        nominal["plant"]["model"] = str(plant_mod.model_path(model, src).resolve())
    for key in PATH_KEYS:  # the law, the feedforward function, the setpoint's CSV: likewise
        value = _get(nominal, key)
        if value is not None:
            _set(nominal, key, _absolute(key, value, src))
    for key in vary:
        value = _get(nominal, key)
        if value is None:
            raise InputError(src, key, "has no nominal value to vary")
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise InputError(src, key, f"cannot be varied: its nominal value is {value!r}, not a number")
    g = list(grid.items())
    vs = list(vary.values())
    made = build(resolved, nominal, g, vs, draws, seed)
    validate(made)
    return Plan(resolved, g, vs, made, seed, draws, nominal)


def bounds(s: Scenario) -> dict[str, float]:
    """The [expect] bounds on sweep percentiles."""
    return {k: v for k, v in s.expect.items() if k.split("_", 1)[0] in PERCENTILES}


def measured(summary: Summary, key: str) -> float | None:
    prefix, metric = key.split("_", 1)
    p = summary.metrics.get(metric)
    return None if p is None else p[prefix]


def check_sweep(s: Scenario, workers: int | None = None) -> list[Check]:
    """The [expect] bounds on sweep percentiles (p95_max_abs_error, ...): runs the scenario's [sweep].

    Every sample is validated before any runs (`plan`); a sample's bad input is an `InputError`
    naming it, any other failure a `SampleError` (one line).
    """
    wanted = bounds(s)
    if not wanted:
        return []
    p = plan(s)
    rows = run_sweep(p.samples, None, workers=workers, progress=False)
    summary = summarise(rows, p.grid, p.vary, p.base)
    out = []
    for key, bound in wanted.items():
        value = measured(summary, key)
        out.append(Check(s.name, key, value, bound, within(value, bound)))
    return out
