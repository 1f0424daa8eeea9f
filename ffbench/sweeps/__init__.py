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
import dataclasses
import json
import math
import os
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

from ..errors import InputError, check_seed
from ..results.checks import Check, within
from ..files import check_writable, write_atomic
from ..plant import robot
from ..scenario import Scenario
from .executors import execute
from .journal import _append, _line, _resume, columns, write_table
from .journal import plan_record, read_journal, read_table  # noqa: F401  (re-exported: the names users import from here)
from .samples import MAX_SAMPLES, OUTPUTS, PATH_KEYS, PLAN, Variation, _absolute, _check_key, _get, _set, build, count, grid_values, parse_grid, parse_vary, validate
from .samples import PERCENTILES, Sample, SampleError, TABLE, run_sample  # noqa: F401  (re-exported: the names users import from here)
from .statistics import Summary
from .statistics import _values, first_order, headline, percentiles, summarise  # noqa: F401  (re-exported: the names users import from here)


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
    src = base.source
    grid: dict[str, list[Any]] = {}
    for key, values in (base.sweep.grid or {}).items():
        where = f"{src}: sweep.grid"
        _check_key(key, where)
        if not isinstance(values, (list, tuple)) or not values:
            raise InputError(src, f"sweep.grid.{key}", f"expected a non-empty list of values, got {values!r}")
        grid[key] = grid_values(key, values, where)
    grid_given: set[str] = set()
    for text in grid_args:
        key, values = parse_grid(text)
        if key in grid_given:
            raise InputError("--grid", key, "given twice: give all its values in one --grid KEY=V1,V2,...")
        grid_given.add(key)
        grid[key] = values  # the command line's values replace the scenario's [sweep.grid] ones
    for key in grid:
        if key in PATH_KEYS:  # a sample's file is the scenario file's neighbour, not its label's
            grid[key] = [_absolute(key, v, src) for v in grid[key]]
        seen: list[Any] = []
        for value in grid[key]:  # two identical grid points would be run and counted twice
            if any(value == other and type(value) is type(other) for other in seen):
                where = "--grid" if key in grid_given else f"{src}: sweep.grid"
                raise InputError(where, key, f"value {value:g} given twice: give each value once" if isinstance(value, float) else f"value {value!r} given twice: give each value once")
            seen.append(value)
    vary: dict[str, Variation] = {}
    for key, spec in (base.sweep.vary or {}).items():
        vary[key] = parse_vary(f"{key}={spec}", source=f"{src}: sweep.vary")
    vary_given: set[str] = set()
    for text in vary_args:
        v = parse_vary(text)
        if v.key in vary_given:
            raise InputError("--vary", v.key, "given twice: give it one width")
        vary_given.add(v.key)
        vary[v.key] = v
    for key in vary:
        if key in grid:
            where = "--grid" if key in grid_given else "--vary" if key in vary_given else f"{src}: sweep"
            raise InputError(where, key, "is also varied (--vary or sweep.vary): a key is either on the grid or drawn, not both")
    draws = samples if samples is not None else base.sweep.samples
    if isinstance(draws, bool) or not isinstance(draws, int) or draws < 1:
        raise InputError("--samples", str(draws), "must be a whole number, at least 1")
    seed = base.sweep.seed if seed is None else seed
    check_seed("--seed", seed)
    if draws > MAX_SAMPLES:
        raise InputError("--samples" if samples is not None else src, "" if samples is not None else "sweep.samples",
                         f"{draws} draws per grid point: at most {MAX_SAMPLES:,} samples in one sweep")
    total = count(list(grid.items()), list(vary.values()), draws)
    if total > MAX_SAMPLES:
        sizes = " x ".join(f"{len(v)} ({k})" for k, v in grid.items())
        what = (f"the grid {sizes}" if grid else "") + (f"{' with ' if grid else ''}{draws} draws per point" if vary else "")
        raise InputError("--grid" if grid_args else src, "" if grid_args else ("sweep.grid" if grid else "sweep.samples"),
                         f"{what} makes {total:,} samples: at most {MAX_SAMPLES:,} in one sweep")
    resolved, nominal = _nominal(base)
    # A grid over models: each model's sample starts from that model's own parameters (the file's mass, not the
    # base model's), the scenario's explicit [plant] keys applied to each; its feedforward's design is that model's.
    models: dict[str, dict[str, Any]] = {}
    for value in grid.get("plant.model", ()):
        try:
            models[value] = _nominal(base.replace(plant=dataclasses.replace(base.plant, model=value)))[1]
        except InputError as exc:
            where = "--grid" if "plant.model" in grid_given else f"{src}: sweep.grid"
            raise InputError(where, f"plant.model={value}", f"{exc.key}: {exc.message}" if exc.key not in ("", "plant.model") else exc.message) from None
    for start in [nominal] if not models else models.values():
        for key in vary:
            value = _get(start, key)
            if value is None:
                raise InputError(src, key, "has no nominal value to vary")
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise InputError(src, key, f"cannot be varied: its nominal value is {value!r}, not a number")
            v = vary[key]
            half = v.width * (abs(value) if v.relative else 1.0)
            if not math.isfinite(abs(value) + 2 * half):
                raise InputError("--vary" if key in vary_given else f"{src}: sweep.vary", key,
                                 f"a width of {v.width:g}{' (relative)' if v.relative else ''} around {value:g} reaches beyond the largest number a draw can be")
    g = list(grid.items())
    vs = list(vary.values())
    made = build(resolved, nominal, g, vs, draws, seed, models)
    validate(made)
    return Plan(resolved, g, vs, made, seed, draws, nominal)


def _nominal(s: Scenario) -> tuple[Scenario, dict[str, Any]]:
    """A scenario with its plant's parameters filled in from its model, and that as plain data with absolute paths.

    The plain data is where a sample starts (`build`): a worker may run it from any folder.
    """
    from .. import plant as plant_mod

    src = s.source
    robotic = robot.actuator_count(s) > 1
    resolved = s if robotic else s.replace(plant=plant_mod.build(s).params)
    nominal = resolved.to_dict()
    if robotic:  # a robot: its error motions are nominally zero
        for k in robot.ERROR_MOTIONS:
            nominal["plant"].setdefault(k, 0.0)
    model = nominal["plant"]["model"]
    if model not in plant_mod.BUILTIN:  # a path relative to the scenario file: a worker may run elsewhere
        nominal["plant"]["model"] = str(plant_mod.model_path(model, src).resolve())
    for key in PATH_KEYS:  # the law, the feedforward function, the setpoint's CSV: likewise
        value = _get(nominal, key)
        if value is not None:
            _set(nominal, key, _absolute(key, value, src))
    return resolved, nominal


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
