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
"""

from __future__ import annotations

import copy
import csv
import io
import itertools
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from .errors import InputError
from .files import json_safe, write_atomic
from .metrics import METRIC_NAMES
from .scenario import MODEL_PARAMETERS, Scenario, parse_override, schema_keys

PERCENTILES = {"p50": 50.0, "p95": 95.0, "p99": 99.0, "pmax": 100.0}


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
    return Variation(key, dist, width, relative)


def parse_grid(text: str, source: str = "--grid") -> tuple[str, list[Any]]:
    key, sep, spec = text.partition("=")
    key = key.strip()
    _check_key(key, source)
    if not sep or not spec.strip():
        raise InputError(source, text, "expected KEY=V1,V2,..., e.g. controller.kp=20,40,80")
    values = [parse_override(f"{key}={v}")[1] for v in spec.split(",")]
    return key, values


def _check_key(key: str, source: str) -> None:
    known = list(schema_keys())
    if key not in known:
        from .scenario import _suggest

        raise InputError(source, key, "unknown key" + _suggest(key, known))


@dataclass(frozen=True)
class Sample:
    """One sample of a sweep: where it comes from and the resolved scenario it runs."""

    index: int
    group: str  # "combined" or "oat:<key>"
    settings: dict[str, Any]  # the grid and varied values of this sample
    scenario: dict[str, Any]  # the resolved scenario, plain data


def _set(data: dict, key: str, value: Any) -> None:
    section, name = key.split(".", 1)
    data.setdefault(section, {})[name] = value


def _get(data: dict, key: str) -> Any:
    section, name = key.split(".", 1)
    return data.get(section, {}).get(name)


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
            if v.key.startswith("plant.") and value <= 0 and v.key.split(".", 1)[1] in MODEL_PARAMETERS:
                value = abs(value) or 1e-12
            _set(data, v.key, value)
            settings[v.key] = value
        # The feedforward keeps the nominal design: a model-based design sees the nominal plant.
        base_error = nominal["feedforward"].get("model_error", 0.0)
        e0 = (lambda n: base_error.get(n, 0.0)) if isinstance(base_error, dict) else (lambda n: base_error)
        compensation = {
            n: (1 + e0(n)) * nominal["plant"][n] / data["plant"][n] - 1
            for n in MODEL_PARAMETERS
            if nominal["plant"].get(n) is not None and data["plant"].get(n) != nominal["plant"][n]
        }
        if compensation:
            data["feedforward"]["model_error"] = {n: e0(n) for n in MODEL_PARAMETERS if nominal["plant"].get(n) is not None} | compensation
        if data.get("sensor", {}).get("noise"):
            data["sensor"]["seed"] = int(seed) * 1_000_003 + index
        out.append(Sample(index, group, settings, data))

    for point in points:
        for _ in range(draws):
            make("combined", point, vary)
    if len(vary) > 1 or (vary and grid):
        for v in vary:
            for _ in range(samples):
                make(f"oat:{v.key}", points[0], [v])
    return out


def run_sample(sample: Sample) -> dict[str, Any]:
    """Run one sample (in any process): its row of the per-sample table."""
    from . import runner
    from .scenario import from_dict

    result = runner.run(from_dict(sample.scenario, source=f"sample {sample.index}", default_name=sample.scenario["name"]))
    row: dict[str, Any] = {"index": sample.index, "group": sample.group, **sample.settings,
                           "diverged": result.diverged, "diverged_at": result.diverged_at}
    for name in METRIC_NAMES:
        row[name] = result.metrics.get(name)
    return row


# -- executors ------------------------------------------------------------------------------


Progress = Callable[[int, int], None]


def _local(samples: Sequence[Sample], workers: int) -> Iterable[dict[str, Any]]:
    if workers <= 1:
        for s in samples:
            yield run_sample(s)
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("fork")) as pool:
        futures = [pool.submit(run_sample, s) for s in samples]
        try:
            for f in as_completed(futures):
                yield f.result()
        except BaseException:
            for f in futures:
                f.cancel()
            raise


def _ray(samples: Sequence[Sample], address: str | None, workers: int | None) -> Iterable[dict[str, Any]]:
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
        remote = ray.remote(num_cpus=1)(run_sample)
        pending = [remote.remote(s) for s in samples]
        try:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                for ref in done:
                    yield ray.get(ref)
        except BaseException:
            for ref in pending:
                ray.cancel(ref, force=True)
            raise
    finally:
        if started:
            ray.shutdown()


def execute(samples: Sequence[Sample], executor: str = "local", workers: int | None = None, address: str | None = None) -> Iterable[dict[str, Any]]:
    """The rows of the samples, in completion order."""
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
    return ["index", "group", *keys, "diverged", "diverged_at", *METRIC_NAMES]


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(value)
    return str(value)


def read_table(path: Path) -> list[dict[str, Any]]:
    """Rows of a per-sample CSV, values parsed back (floats, bools, empty as None)."""
    rows = []
    with open(path, newline="") as fh:
        for raw in csv.DictReader(fh):
            row: dict[str, Any] = {}
            for k, v in raw.items():
                if k == "group":
                    row[k] = v
                elif k == "index":
                    row[k] = int(v)
                elif k == "diverged":
                    row[k] = v == "True"
                elif v == "":
                    row[k] = None
                elif v.lstrip("-").isdigit():
                    row[k] = int(v)  # as written: a float is always written with a '.', 'e' or 'inf'
                else:
                    try:
                        row[k] = float(v)
                    except ValueError:
                        row[k] = v
            rows.append(row)
    return rows


def write_table(path: Path, header: Sequence[str], rows: Iterable[dict[str, Any]]) -> None:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(header)
    for r in rows:
        w.writerow([_cell(r.get(k)) for k in header])
    write_atomic(path, buf.getvalue())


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

    def to_json(self) -> dict[str, Any]:
        return json_safe({"samples": self.samples, "diverged": self.diverged, "metrics": self.metrics, "budget": self.budget, "grid": self.grid})


def summarise(rows: Sequence[dict], grid: Sequence[tuple[str, list[Any]]], vary: Sequence[Variation]) -> Summary:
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
    if grid:
        keys = [k for k, _ in grid]
        for combo in itertools.product(*[v for _, v in grid]):
            point = dict(zip(keys, combo))
            members = [r for r in combined if all(r.get(k) == (float(v) if isinstance(v, (int, float)) else v) for k, v in point.items())]
            per_point.append({"point": point, "max_abs_error": percentiles(members, "max_abs_error")})
    return Summary(len(rows), sorted(r["index"] for r in rows if r.get("diverged")), metrics, budgets, per_point)


class ProgressBar:
    """samples done, rate and time left, on stderr, at most a few times a second."""

    def __init__(self, total: int, done: int = 0, stream=sys.stderr) -> None:
        self.total, self.done, self.start, self.last, self.stream = total, done, time.monotonic(), 0.0, stream
        self.first = done

    def step(self) -> None:
        self.done += 1
        now = time.monotonic()
        tty = self.stream.isatty()
        if self.done < self.total and (now - self.last < 0.25 if tty else self.done % max(1, self.total // 10)):
            return
        self.last = now
        rate = (self.done - self.first) / max(now - self.start, 1e-9)
        left = (self.total - self.done) / rate if rate > 0 else math.inf
        width = 30
        filled = int(width * self.done / max(self.total, 1))
        line = f"sweep [{'#' * filled}{'.' * (width - filled)}] {self.done}/{self.total} samples, {rate:.1f}/s, {left:.0f} s left"
        self.stream.write(f"\r{line} " if tty else line + "\n")
        if tty and self.done >= self.total:
            self.stream.write("\n")
        self.stream.flush()


def run_sweep(
    samples: Sequence[Sample],
    out: Path | None,
    executor: str = "local",
    workers: int | None = None,
    address: str | None = None,
    resume: bool = False,
    progress: bool = True,
) -> list[dict[str, Any]]:
    """Run the samples (those not already in `out` with `resume`); rows sorted by index.

    Rows are appended to ``out/samples.csv`` as they complete, so an interrupted
    sweep keeps what it finished; at the end the table is rewritten in index order.
    """
    header = columns(samples)
    done: dict[int, dict] = {}
    table = out / "samples.csv" if out else None
    if table is not None:
        out.mkdir(parents=True, exist_ok=True)
        if resume and table.exists():
            done = {r["index"]: r for r in read_table(table)}
        elif table.exists() and not resume:
            table.unlink()
    todo = [s for s in samples if s.index not in done]
    bar = ProgressBar(len(samples), len(done)) if progress else None
    rows = dict(done)
    fh = None
    if table is not None:
        new = not table.exists()
        fh = open(table, "a", newline="")
        writer = csv.writer(fh)
        if new:
            writer.writerow(header)
            fh.flush()
    try:
        for row in execute(todo, executor, workers, address):
            rows[row["index"]] = row
            if fh is not None:
                writer.writerow([_cell(row.get(k)) for k in header])
                fh.flush()
            if bar:
                bar.step()
    finally:
        if fh is not None:
            fh.close()
    ordered = [rows[i] for i in sorted(rows)]
    if table is not None:
        write_table(table, header, ordered)
    return ordered


def write_outputs(out: Path, rows: Sequence[dict], summary: Summary, base: Scenario, grid, vary) -> list[Path]:
    """summary.json and the plots."""
    written = [out / "samples.csv"]
    path = out / "summary.json"
    write_atomic(path, json.dumps(summary.to_json(), indent=2) + "\n")
    written.append(path)
    written += _plots(out, rows, summary, base, grid)
    return written


def _plots(out: Path, rows, summary: Summary, base: Scenario, grid) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    combined = [r for r in rows if r["group"] == "combined"]
    vals = _values(combined, "max_abs_error")
    finite = vals[np.isfinite(vals)]
    if len(finite):
        fig, ax = plt.subplots(figsize=(7, 4), constrained_layout=True)
        ax.hist(finite, bins=min(40, max(5, len(finite) // 5)), color="tab:blue", alpha=0.8)
        for key, style in (("max_abs_error", "--"), ("p95_max_abs_error", ":")):
            if key in base.expect:
                ax.axvline(base.expect[key], color="tab:red", ls=style, label=f"[expect] {key} {base.expect[key]:.3g}")
        p = summary.metrics.get("max_abs_error", {})
        if p:
            ax.axvline(p["p95"], color="0.3", lw=1, label=f"p95 {p['p95']:.3g}")
        ax.set_xlabel("max abs error [m]")
        ax.set_ylabel("samples")
        ax.set_title(f"{base.name}: {len(vals)} samples" + (f", {len(vals) - len(finite)} diverged" if len(vals) > len(finite) else ""), fontsize=9)
        ax.legend(fontsize=8)
        fig.savefig(out / "histogram.png", dpi=110)
        plt.close(fig)
        written.append(out / "histogram.png")
    b = summary.budget.get("max_abs_error")
    if b:
        fig, ax = plt.subplots(figsize=(7, 0.5 + 0.45 * len(b)), constrained_layout=True)
        keys = sorted(b, key=lambda k: b[k]["share"])
        ax.barh(keys, [100 * b[k]["share"] for k in keys], color="tab:orange")
        ax.set_xlabel("share of the variance of max abs error [%]")
        fig.savefig(out / "sensitivity.png", dpi=110)
        plt.close(fig)
        written.append(out / "sensitivity.png")
    if grid:
        key, values = grid[0]
        xs = [float(v) for v in values] if all(isinstance(v, (int, float)) for v in values) else list(range(len(values)))
        fig, ax = plt.subplots(figsize=(7, 4), constrained_layout=True)
        for q in ("p50", "p95", "pmax"):
            ys = []
            for v in values:
                members = [r for r in combined if r.get(key) == (float(v) if isinstance(v, (int, float)) else v)]
                p = percentiles(members, "max_abs_error")
                ys.append(p[q] if p else math.nan)
            ax.plot(xs, ys, marker="o", label=q)
        ax.set_xlabel(key)
        ax.set_ylabel("max abs error [m]")
        ax.set_yscale("log")
        ax.legend(fontsize=8)
        fig.savefig(out / "grid.png", dpi=110)
        plt.close(fig)
        written.append(out / "grid.png")
    return written


@dataclass
class Plan:
    """A sweep ready to run: its definition and its samples."""

    base: Scenario
    grid: list[tuple[str, list[Any]]]
    vary: list[Variation]
    samples: list[Sample]
    seed: int
    draws: int


def plan(base: Scenario, grid_args: Sequence[str] = (), vary_args: Sequence[str] = (), samples: int | None = None, seed: int | None = None) -> Plan:
    """The sweep of a scenario: its [sweep] section, then the command line's --grid and --vary on top."""
    from . import plant as plant_mod

    src = base.source
    grid: dict[str, list[Any]] = {}
    for key, values in (base.sweep.grid or {}).items():
        if not isinstance(values, list) or not values:
            raise InputError(src, f"sweep.grid.{key}", f"expected a non-empty list of values, got {values!r}")
        grid[key] = values
    for text in grid_args:
        key, values = parse_grid(text)
        grid[key] = values
    vary: dict[str, Variation] = {}
    for key, spec in (base.sweep.vary or {}).items():
        vary[key] = parse_vary(f"{key}={spec}", source=f"{src}: sweep.vary")
    for text in vary_args:
        v = parse_vary(text)
        vary[v.key] = v
    draws = samples if samples is not None else base.sweep.samples
    if draws < 1:
        raise InputError("--samples", str(draws), "must be at least 1")
    seed = base.sweep.seed if seed is None else seed
    resolved = base.replace(plant=plant_mod.build(base).params)
    nominal = resolved.to_dict()
    for key in list(grid) + list(vary):
        if _get(nominal, key) is None:
            raise InputError(src, key, "has no nominal value to vary")
    g = list(grid.items())
    vs = list(vary.values())
    return Plan(resolved, g, vs, build(resolved, nominal, g, vs, draws, seed), seed, draws)


def bounds(s: Scenario) -> dict[str, float]:
    """The [expect] bounds on sweep percentiles."""
    return {k: v for k, v in s.expect.items() if k.split("_", 1)[0] in PERCENTILES}


def measured(summary: Summary, key: str) -> float | None:
    prefix, metric = key.split("_", 1)
    p = summary.metrics.get(metric)
    return None if p is None else p[prefix]
