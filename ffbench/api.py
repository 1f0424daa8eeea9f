"""The Python API: everything the command line does, as calls that return result objects.

    import ffbench
    s = ffbench.load("notes-friction-no-ff")          # a file, or a shipped scenario's name
    result = ffbench.run(s)                          # a Result: .metrics, .trace, .plot()
    rows = ffbench.check(result)                     # [expect] bounds: a list of Check
    poles = ffbench.modes(s)                         # plant and closed-loop poles
    tuning = ffbench.tune(s)                         # the notes' tuning experiment, scored
    learning = ffbench.learn(s, trials=10)           # iterative learning control
    study = ffbench.sweep(s, vary=["plant.mass=5%"], samples=50)
    ffbench.record([result], "runs/mine.rrd")        # a rerun recording of results
    fr = ffbench.frf(s, amplitude=2.0)               # measured FRFs and margins beside the exact model
    choice = ffbench.shaper_selection(s)             # the mode to cancel and every shaper scored

Nothing here prints; the CLI (`ffbench.cli`) is a layer that formats these.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from collections.abc import Iterable, Mapping
from typing import Any, Sequence

import numpy as np

from .errors import InputError
from .scenario import Scenario


def _scenario(s: Any, what: str) -> Scenario:
    if isinstance(s, Scenario):
        return s
    raise TypeError(f"ffbench.{what} expects a Scenario (ffbench.load(path) makes one), got {type(s).__name__}")


def _whole(call: str, name: str, value: Any, minimum: int | None = None, optional: bool = False) -> None:
    """A whole-number argument of the API: a TypeError that names it for another type, an InputError below `minimum`."""
    if value is None and optional:
        return
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"ffbench.{call}: {name} must be a whole number (int), got {type(value).__name__} {value!r:.40}")
    if minimum is not None and value < minimum:
        raise InputError(f"ffbench.{call}", name, f"must be at least {minimum} (got {value})")


def _real(call: str, name: str, value: Any, optional: bool = False) -> None:
    """A real-number argument of the API: a TypeError that names it for another type (range checks are the callee's)."""
    if value is None and optional:
        return
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise TypeError(f"ffbench.{call}: {name} must be a number (float), got {type(value).__name__} {value!r:.40}")


#: The CLI flags whose API keyword is not the flag's name (`_keywords`).
_FLAG_KEYWORDS = {"--excitation": "kind", "--from": "source"}
_MEASUREMENT = ("kind", "band", "amplitude", "amplitudes", "period", "periods", "realisations", "seed", "transient", "move")


@contextmanager
def _keywords(call: str, names: Sequence[str]):
    """The checks are the CLI's, so their `InputError` names a flag ("--amplitude"): name the call's keyword instead."""
    try:
        yield
    except InputError as exc:
        for part in ("source", "key"):
            flag = getattr(exc, part)
            name = _FLAG_KEYWORDS.get(flag, flag[2:].replace("-", "_"))
            if flag.startswith("--") and name in names:
                source, key = (f"ffbench.{call}", name) if part == "source" else (exc.source, name)
                value = exc.key if part == "source" else ""
                raise InputError(source, key, f"{value}: {exc.message}" if value else exc.message) from None
        raise


def _measurement_options(call: str, options: dict[str, Any]) -> None:
    """The types of `ffbench.analysis.frequency.Options` given as keywords (their ranges: `frequency.check_options`)."""
    for name, value in options.items():
        if name in ("amplitude", "period"):
            _real(call, name, value)
        elif name in ("periods", "realisations", "seed"):
            _whole(call, name, value)
        elif name == "transient":
            _whole(call, name, value, optional=True)
        elif name == "kind" and not isinstance(value, str):
            raise TypeError(f"ffbench.{call}: kind must be a string (multisine, noise or sweep), got {type(value).__name__} {value!r:.40}")
        elif name == "amplitudes" and value is not None:
            if isinstance(value, (str, bytes)) or not hasattr(value, "__len__"):
                raise TypeError(f"ffbench.{call}: amplitudes must be one RMS per joint, got {type(value).__name__} {value!r:.40}")
            for v in value:
                _real(call, name, v)
            options[name] = tuple(float(v) for v in value)
        elif name == "move" and not isinstance(value, bool):
            raise TypeError(f"ffbench.{call}: move must be True or False, got {type(value).__name__} {value!r:.40}")
        elif name == "band" and value is not None:
            if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != 2:
                raise TypeError(f"ffbench.{call}: band must be (low, high) in Hz, got {type(value).__name__} {value!r:.40}")
            for v in value:
                _real(call, "band", v)


def check(result_or_scenario: Any, sweeps: bool = True) -> list:
    """Every `[expect]` bound of a run, plus "did not diverge": a list of `ffbench.results.checks.Check`.

    Args:
        result_or_scenario: a `Result`, or a `Scenario` (then it is run first).
        sweeps: also run the scenario's `[sweep]` for its percentile bounds (p95_... ).
    """
    from .results import checks as check_mod
    from .sim import runner

    result = result_or_scenario
    if isinstance(result, Scenario):
        result = runner.run(result)
    if not isinstance(result, runner.Result):
        raise TypeError(f"ffbench.check expects a Result or a Scenario, got {type(result).__name__}")
    rows = check_mod.check(result)
    if sweeps:
        from . import sweeps as sweep_mod

        rows += sweep_mod.check_sweep(result.scenario)
    return rows


@dataclass(frozen=True)
class Modes:
    """The poles of a scenario's plant and of its sampled closed loop (`ffbench modes`).

    Attributes:
        scenario: the scenario.
        plant: the plant's poles (friction removed), `ffbench.plant.linear.Mode`.
        closed_loop: the sampled closed loop's poles, largest |z| first.
        max_abs_z: the largest discrete pole magnitude.
        stable: every closed-loop pole inside the unit circle.
        least_damped: the least damped oscillatory closed-loop mode (the shaper's default), or None.
    """

    scenario: Scenario
    plant: list
    closed_loop: list
    max_abs_z: float
    stable: bool
    least_damped: Any


def modes(s: Scenario) -> Modes:
    """The plant's natural frequencies and the closed loop's poles (MuJoCo's linearisation)."""
    from .plant import linear
    from . import plant as plant_mod

    s = _scenario(s, "modes")
    p = plant_mod.build(s)
    try:
        cl = linear.closed_loop_modes(p, s)
        plant_poles = linear.plant_modes(p)
    except linear.NotLinearisable as exc:
        raise InputError(s.source, "plant", str(exc)) from None
    rho = max(abs(m.z) for m in cl)
    return Modes(s, plant_poles, cl, rho, rho <= 1 + 1e-9, linear.least_damped_oscillatory(cl))


def tune(s: Scenario, max_runs: int = 10):
    """The course notes' tuning experiment on the scenario's loop: `ffbench.analysis.tuning.Tuning` (gains, scores, verdict);
    on a plant without a lumped model, each joint's fit: `ffbench.analysis.tuning_channels.ChannelsTuning`."""
    from .analysis import tuning

    s = _scenario(s, "tune")
    _whole("tune", "max_runs", max_runs, 1)
    return tuning.tune(s, max_runs=max_runs)


def learn(s: Scenario, trials: int = 10, **options: Any):
    """Iterative learning control on the scenario's move: `ffbench.analysis.learning.Learning` (options as `ffbench.analysis.learning.learn`)."""
    from .analysis import learning

    s = _scenario(s, "learn")
    _whole("learn", "trials", trials, 1)
    for name in ("gain", "cutoff", "model_error", "weight"):
        if name in options:
            _real("learn", name, options[name], optional=name != "gain")
    if "lead" in options:
        _whole("learn", "lead", options["lead"], optional=True)
    with _keywords("learn", ("trials", "gain", "lead", "cutoff", "model_error", "method", "weight")):
        return learning.learn(s, trials=trials, **options)


@dataclass(frozen=True)
class Study:
    """The outcome of a sweep (`ffbench sweep`).

    Attributes:
        plan: the sweep's definition and samples (`ffbench.sweeps.Plan`).
        rows: one row per sample (its settings and metrics), in index order.
        summary: percentiles per metric, the error budget, the grid (`ffbench.sweeps.Summary`).
    """

    plan: Any
    rows: list = field(repr=False)
    summary: Any

    def percentile(self, key: str) -> float | None:
        """A percentile of a metric, by the `[expect]` name: ``"p95_max_abs_error"``."""
        from . import sweeps

        return sweeps.measured(self.summary, key)


def sweep(s: Scenario, grid: Sequence[str] = (), vary: Sequence[str] = (), samples: int | None = None, seed: int | None = None,
          executor: str = "local", workers: int | None = None, address: str | None = None, out: str | Path | None = None) -> Study:
    """Grids and Monte Carlo over tolerances and gains (the scenario's [sweep], then `grid`/`vary` on top).

    Args:
        grid: ``"controller.kp=20,40,80"`` strings, as ``--grid``.
        vary: ``"plant.mass=5%"`` strings, as ``--vary``.
        samples, seed: Monte Carlo draws per grid point, the sweep's seed.
        executor: "local" (a process pool) or "ray".
        out: a folder for samples.csv (None: in memory only).
    """
    from . import sweeps as sweep_mod

    s = _scenario(s, "sweep")
    _whole("sweep", "samples", samples, 1, optional=True)
    _whole("sweep", "seed", seed, 0, optional=True)
    _whole("sweep", "workers", workers, 1, optional=True)
    if executor not in ("local", "ray"):
        raise InputError("ffbench.sweep", "executor", f"'local' or 'ray', got {executor!r:.40}")
    lists = {}
    for name, value, example in (("grid", grid, "['controller.kp=20,40']"), ("vary", vary, "['plant.mass=5%']")):
        # a number is not iterable, and a dict iterates over its keys alone (vary={'plant.mass': '5%'} was read as 'plant.mass')
        lists[name] = list(value) if isinstance(value, Iterable) and not isinstance(value, (str, bytes, Mapping)) else None
        if lists[name] is None or not all(isinstance(v, str) for v in lists[name]):
            raise TypeError(f"{name} is a list of 'KEY=...' strings, e.g. {example}, got {value!r:.80}")
    grid, vary = lists["grid"], lists["vary"]
    p = sweep_mod.plan(s, grid, vary, samples, seed)
    if not p.grid and not p.vary:
        raise InputError(s.source, "sweep", "nothing to sweep: give grid or vary (or a [sweep] section)")
    rows = sweep_mod.run_sweep(p.samples, Path(out) if out is not None else None, executor, workers, address, progress=False, plan=p)
    return Study(p, rows, sweep_mod.summarise(rows, p.grid, p.vary, p.base))


def record(results: Sequence[Any], path: str | Path) -> Path:
    """Write a rerun recording of one or more results (as `ffbench run` records them) to `path`."""
    from .sim import runner
    from .outputs.recording import Recorder

    if isinstance(results, runner.Result):
        results = [results]
    try:
        results = list(results)
    except TypeError:
        raise TypeError(f"ffbench.record expects a Result or a list of them, got {type(results).__name__}") from None
    if not results or not all(isinstance(r, runner.Result) for r in results):
        raise TypeError("ffbench.record expects a Result or a list of them")
    names = [r.name for r in results]
    if len(set(names)) != len(names):
        raise InputError("ffbench.record", "name", f"results must have different names to share a recording, got {names}")
    path = Path(path)
    rec = Recorder([r.scenario for r in results], path=path)
    try:
        for r in results:
            zero = [c for c in r.trace if (c.startswith("ff_") or c == "force_i") and not np.any(r.trace[c])]  # as `ffbench run` leaves them out
            rec.stream(r.name, zero)(r.trace)
            rec.finish(r)
    except BaseException:
        rec.close(complete=False)
        raise
    rec.close()
    return path


def plot(results: Sequence[Any], path: str | Path | None = None):
    """A matplotlib figure of one result, or an overlay of several (and a PNG at `path` if given)."""
    from .outputs import plots
    from .sim import runner

    if isinstance(results, runner.Result):
        results = [results]
    results = list(results) if isinstance(results, (list, tuple)) else [results]
    if not results or not all(isinstance(r, runner.Result) for r in results):
        bad = next((r for r in results if not isinstance(r, runner.Result)), None)
        raise TypeError("ffbench.plot expects a Result (ffbench.run(scenario) makes one) or a list of them, got "
                        + ("an empty list" if not results else type(bad).__name__))
    if path is not None:
        plots.save(results, Path(path))
    return plots.figure(results)



def frf(s: Scenario, **options: Any):
    """Measure the scenario's loop in the frequency domain (`ffbench frf`): `ffbench.analysis.frequency.Measurement`
    for one joint, `ffbench.analysis.frequency.Measurements` (one per joint in ``.channels``, and ``.coupling``) for several.

    Options as `ffbench.analysis.frequency.Options`: kind ("multisine", "noise", "sweep"), band (low, high) [Hz],
    amplitude (RMS) [N], amplitudes (one per joint), period [s], periods, realisations, seed, transient (periods), move.
    """
    from .analysis import frequency

    s = _scenario(s, "frf")
    _measurement_options("frf", options)
    try:
        opts = frequency.Options(**options)
    except TypeError as exc:
        raise TypeError(f"ffbench.frf: {exc}; the options are those of ffbench.analysis.frequency.Options") from None
    with _keywords("frf", _MEASUREMENT):
        return frequency.measure(s, opts)


def shaper_selection(s: Scenario, source: str = "frf", threshold: float = 0.05, frequency_error: float = 0.1, **options: Any):
    """Shaper selection (`ffbench shaper`): `ffbench.analysis.selection.Selection` (the mode, every kind scored, the recommendation).

    Args:
        source: "frf" (the mode fitted to the measured FRF) or "modes" (the linearised closed loop's).
        threshold: the vibration allowed, a fraction of an unshaped move's.
        frequency_error: the recommendation keeps below the threshold over the mode's frequency +- this fraction.
        options: the measurement's (`ffbench.analysis.frequency.Options`), over `ffbench.analysis.selection.SHAPER_MEASUREMENT`.
    """
    import dataclasses

    from .analysis import selection

    s = _scenario(s, "shaper_selection")
    _real("shaper_selection", "threshold", threshold)
    _real("shaper_selection", "frequency_error", frequency_error)
    if not isinstance(source, str):
        raise TypeError(f"ffbench.shaper_selection: source must be 'frf' or 'modes', got {type(source).__name__} {source!r:.40}")
    _measurement_options("shaper_selection", options)
    try:
        opts = dataclasses.replace(selection.SHAPER_MEASUREMENT, **options)
    except TypeError as exc:
        raise TypeError(f"ffbench.shaper_selection: {exc}; the options are those of ffbench.analysis.frequency.Options") from None
    with _keywords("shaper_selection", _MEASUREMENT + ("source", "threshold", "frequency_error")):
        return selection.shaper_selection(s, source=source, threshold=threshold, band=frequency_error, options=opts)
