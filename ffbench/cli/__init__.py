"""The ``ffbench`` command line: a thin layer over the Python API.

Bad input ends with one line on stderr and exit code 2; ``check`` exits 1
when a bound fails.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

from .. import __version__, files, resources
from ..errors import InputError
from ..sim.usercode import UserCodeError

if TYPE_CHECKING:
    from ..results.checks import Check
from ..files import check_writable, json_safe, write_atomic
from ..results.metrics import unit as metric_unit_of
from ..scenario import Scenario, read_toml


def _lazy(name: str):
    """The module `name`, imported on first use (the standard library's LazyLoader recipe).

    The simulation's modules (MuJoCo, scipy) load only when a command needs
    them, so that the CLI starts fast and a recorder process can start first.
    """
    import importlib.util

    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.find_spec(name)
    loader = importlib.util.LazyLoader(spec.loader)
    spec.loader = loader
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    loader.exec_module(module)
    return module


runner = _lazy("ffbench.sim.runner")
SCENARIOS_DIR = resources.SCENARIOS_DIR


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line and exit code 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        raise InputError("ffbench " + (self.prog.split(" ", 1)[1] if " " in self.prog else ""), "", message)


# -- output helpers -----------------------------------------------------------------


def _fmt(value: float | None) -> str:
    if value is None:
        return "-"
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    return f"{value:.4g}"


def _table(rows: list[list[str]], header: list[str]) -> str:
    widths = [max(len(str(r[i])) for r in rows + [header]) for i in range(len(header))]
    line = lambda r: "  ".join(str(c).ljust(w) for c, w in zip(r, widths)).rstrip()  # noqa: E731
    return "\n".join([line(header), line(["-" * w for w in widths])] + [line(r) for r in rows])


def _units(s: Scenario, *units: str) -> list[str]:
    """Linear units as the scenario's plant has them: rad and N m for a rotary plant (hinge joints)."""
    from ..plant import is_rotary
    from ..results.trace import rotary_unit

    rotary = is_rotary(s)
    return [rotary_unit(u) if rotary else u for u in units]


#: Output flags whose paths are made absolute when the command line is parsed (a law that changes the working
#: folder must not move or lose them), and the text the user typed for each, for messages.
OUTPUT_FLAGS = ("json", "plot", "trace", "rrd", "write", "out")
_TYPED: dict[str, str] = {}


def _absolute(path: str | Path) -> Path:
    """`path` made absolute against the working folder now, remembered so that messages show it as typed."""
    text = str(path)
    full = os.path.abspath(text)
    _TYPED.setdefault(full, text)
    return Path(full)


def _absolute_outputs(args: argparse.Namespace) -> None:
    for flag in OUTPUT_FLAGS:
        value = getattr(args, flag, None)
        if isinstance(value, str) and value and "\0" not in value:
            setattr(args, flag, str(_absolute(value)))


def _shown(path: str | Path | None) -> str:
    """A path as the user typed it (or under a folder they typed, e.g. a --trace directory)."""
    text = str(path)
    if text in _TYPED:
        return _TYPED[text]
    for full, typed in _TYPED.items():
        if text.startswith(full + os.sep):
            return os.path.join(typed, text[len(full) + 1:])
    return text


def _as_typed(text: str) -> str:
    """A message with every output path the CLI made absolute written back as the user typed it."""
    for full in sorted(_TYPED, key=len, reverse=True):
        if full != _TYPED[full]:
            text = text.replace(full, _TYPED[full])
    return text


def _size(path: Path) -> str:
    try:
        n = Path(path).stat().st_size
    except OSError:
        return "size unknown"
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= scale:
            return f"{n / scale:.3g} {unit}"
    return f"{n} bytes"


def _not_the_input(flag: str, out: str | None, path: Path) -> None:
    """An output must not replace the scenario file it was made from (its comments and [expect] would be lost)."""
    if out and Path(out).resolve() == Path(path).resolve():
        raise InputError(flag, _shown(out), "is the scenario file being read: write the new scenario to another file")


def _g(value) -> str:
    """A key's value for a message: a number, or one per joint."""
    return "[" + ", ".join(f"{v:g}" for v in value) + "]" if isinstance(value, (tuple, list)) else f"{value:g}"


def _delays(s: Scenario) -> str:
    """The input delay in ticks: one number, or one per joint ([10, 2, 2])."""
    from ..scenario import joint_values

    ticks = [round(d * s.controller.rate) for d in joint_values(s.controller.delay)]
    return str(ticks[0]) if len(ticks) == 1 else "[" + ", ".join(map(str, ticks)) + "]"


def _nan_metrics(result: runner.Result) -> list[str]:
    return [name for name, value in result.metrics.items() if isinstance(value, float) and math.isnan(value)]


def summary(result: runner.Result, failed: bool = False) -> str:
    """A readable table of one run's metrics, with the bounds of ``[expect]`` (in rad and N m for a rotary plant).

    A run that did not reach its end (interrupted, or `failed`: the user's law failed) is judged
    against no bound: its bounds column shows "not checked", never "pass". A metric that is not a
    number is never "ok" and fails its bound.
    """
    s = result.scenario
    head = f"== {s.name}" + (f": {s.description}" if s.description else "")
    cut = result.trace.interrupted_at
    nan = _nan_metrics(result)
    if result.diverged:
        status = f"DIVERGED at t = {result.diverged_at:.4g} s" + (f" ({result.trace.divergence})" if result.trace.divergence else "")
    elif failed:
        status = "FAILED (your code, see below): the metrics are of the run up to there"
    elif cut is not None:
        status = f"INTERRUPTED at t = {cut:.4g} s: the metrics are of the run up to there"
    elif nan:
        status = f"NOT A NUMBER: {', '.join(nan)}"
    else:
        status = "ok"
    unfinished = failed or cut is not None
    info = (
        f"   plant {s.plant.model}, {s.duration:g} s, control {s.controller.rate:g} Hz "
        f"({s.steps_per_tick} physics step{'s' if s.steps_per_tick != 1 else ''} of {s.timestep:g} s, {s.physics.integrator}), "
        f"delay {_delays(s)} tick{'s' if _delays(s) != '1' else ''}: {status}"
        + (f"\n   joints: {', '.join(f'{j} [{u}]' for j, u in zip(result.trace.joints, result.trace.units))}" if result.trace.joints else "")
    )
    rows = []
    for name, value in result.metrics.items():
        if value is None:
            continue
        bound = s.expect.get(name)
        if bound is None:
            verdict = ""
        elif isinstance(value, float) and math.isnan(value):
            verdict = "FAIL: not a number"
        elif unfinished:
            verdict = "not checked"
        else:
            verdict = "pass" if value <= bound else "FAIL"
        rows.append([name, _fmt(value), metric_unit_of(name, result.trace, s.plant.rotary), _fmt(bound) if bound is not None else "", verdict])
    lines = [head, info, _table(rows, ["metric", "value", "unit", "bound", ""])]
    if result.metrics.get("max_abs_force_feedforward") and len(result.trace):
        from ..analysis.tuning import overcompensation

        oc = overcompensation(result.trace, s)
        if oc.flagged:
            lines.append("   note: over-compensated feedforward: while accelerating, the settled error opposes the acceleration "
                         f"({oc.excess:.0%} of m a / kp: the feedforward exceeds what the mass needs)")
    return "\n".join(lines)


# -- loading --------------------------------------------------------------------------


def _scenario_files(paths: Sequence[str]) -> list[Path]:
    """Scenario files from paths, directories, or the names of shipped scenarios (`ffbench run notes-pd-order2`)."""
    files: list[Path] = []
    for text in paths:
        if not text or "\0" in text:
            raise InputError(repr(text), "", "not a usable path")
        p = Path(text)
        if p.is_dir():
            found = sorted(p.glob("*.toml"))
            if not found:
                raise InputError(str(p), "", "no scenario files (*.toml) in this directory")
            files += found
        elif p.exists():
            files.append(p)
        elif (shipped := resources.shipped_scenario(text)) is not None:
            files.append(shipped)
            # Messages about it name the scenario, not where the package happens to be installed (site-packages/...).
            _TYPED.setdefault(str(shipped), f"{shipped.stem} (shipped scenario)")
        else:
            import difflib

            names = [f.stem for f in resources.shipped_scenarios()]
            close = difflib.get_close_matches(p.stem if p.suffix == ".toml" else text, names, n=3, cutoff=0.6)
            hint = f"; did you mean {' or '.join(repr(c) for c in close)}?" if close and "/" not in text else " (see ffbench list)"
            raise InputError(str(p), "", f"no such file or directory, and no shipped scenario of that name{hint}")
    return files


def _load_all(files: Sequence[Path], overrides: Sequence[str]) -> list[Scenario]:
    """Validate every scenario before anything runs or is written."""
    scenarios = [runner.load(f, overrides) for f in files]
    seen: dict[str, str] = {}
    for s in scenarios:
        if s.name in seen:
            raise InputError(s.source, "name", f"{s.name!r} is also the name of {seen[s.name]}; names must differ in one call")
        seen[s.name] = s.source
    return scenarios


# -- commands -------------------------------------------------------------------------


def default_rrd(scenarios: Sequence[Scenario]) -> Path:
    """runs/<name>.rrd, or runs/<a>+<b>+....rrd for several scenarios (shortened when long)."""
    names = [s.name for s in scenarios]
    stem = "+".join(names)
    if len(stem) > 100:
        stem = f"{names[0]}+{len(names) - 1}-more"
    return Path("runs") / f"{stem}.rrd"


def _wait_for_interrupt(url: str) -> None:
    print(f"serving the recording at {url} until Ctrl-C", flush=True)
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass


def _check_outputs(args: argparse.Namespace, paths: dict[str, Sequence[Path]]) -> None:
    """Every output path and network option, checked before anything runs: one line naming the flag."""
    for flag, targets in paths.items():
        for target in targets:
            try:
                check_writable(target)
            except OSError as exc:
                raise InputError(flag, _shown(exc.filename or target), f"cannot write there: {exc.strerror}") from None
    for flag in ("grpc_port", "web_port"):
        port = getattr(args, flag, None)
        if port is not None and not 1 <= port <= 65535:
            raise InputError("--" + flag.replace("_", "-"), str(port), "a TCP port is 1 to 65535")
    if getattr(args, "connect", None):
        from urllib.parse import urlparse

        url = urlparse(args.connect)
        try:
            port = url.port
        except ValueError:
            port = -1
        if url.scheme not in ("rerun+http", "rerun+https", "rerun", "http", "https") or not url.hostname or port == -1:
            raise InputError("--connect", args.connect, "expected a viewer URL like rerun+http://127.0.0.1:9876/proxy")


def _convergence(result, fine, tight) -> dict[str, dict[str, float]]:
    """Per metric: the value at a ten times finer physics step and with a tighter friction solver, and the changes."""
    out = {}
    for name, value in result.metrics.items():
        others = fine.metrics.get(name), tight.metrics.get(name)
        if value is None or None in others or not all(math.isfinite(v) for v in (value, *others)):
            continue
        row = {"value": value}
        for prefix, other in zip(("", "friction_"), others):
            change = abs(value - other)
            row |= {prefix + "fine" if not prefix else "friction": other, prefix + "change": change,
                    prefix + "relative": change / abs(other) if other else (0.0 if not change else math.inf)}
        out[name] = row
    return out


def _tighter_friction(s: Scenario) -> Scenario:
    """The scenario with ten times the noslip passes (at least 200) run to the end (tolerance 0): how far stiction is converged."""
    from ..scenario import MAX_NOSLIP

    passes = min(MAX_NOSLIP, max(200, 10 * s.physics.noslip_iterations))
    return s.replace(physics=dataclasses.replace(s.physics, noslip_iterations=passes, noslip_tolerance=0.0))


def _convergence_table(conv: dict[str, dict[str, float]], s: Scenario) -> str:
    rows = [[name, _fmt(c["value"]), _fmt(c["fine"]), _fmt(c["relative"]), _fmt(c["friction"]), _fmt(c["friction_relative"])]
            for name, c in conv.items()]
    worst = {key: max((c[key] for name, c in conv.items() if name.startswith("max_abs_error") and c["fine"]), default=0.0)
             for key in ("relative", "friction_relative")}
    head = (f"   numerical error: the same run with a physics step of {s.timestep / 10:g} s (ten times finer), and with "
            f"{_tighter_friction(s).physics.noslip_iterations} noslip passes to tolerance 0 (stiction converged); "
            f"max_abs_error* change by at most {worst['relative']:.2g} and {worst['friction_relative']:.2g} relative")
    return head + "\n" + _table(rows, ["metric", "value", "at step / 10", "relative", "friction solver", "relative"])


def cmd_run(args: argparse.Namespace) -> int:
    writer = None
    if not args.no_rrd or args.spawn or args.connect or args.serve:
        from ..outputs.recording import Writer  # first: its process imports rerun while this one loads and simulates

        writer = Writer.take()  # the one `ffbench._entry` started before this module loaded, if it did
    scenarios = _load_all(_scenario_files(args.scenarios), args.set)
    trace_paths: dict[str, Path] = {}
    if args.trace:
        target = Path(args.trace)
        if len(scenarios) == 1 and not target.is_dir():
            trace_paths[scenarios[0].name] = target
        else:
            if target.exists() and not target.is_dir():
                raise InputError("--trace", "", f"{_shown(target)} is a file; with several scenarios give a directory")
            trace_paths = {s.name: target / f"{s.name}.csv" for s in scenarios}
    rrd = None if args.no_rrd else Path(args.rrd) if args.rrd else _absolute(default_rrd(scenarios))
    if args.plot and Path(args.plot).suffix.lower() != ".png":
        raise InputError("--plot", _shown(args.plot), "the figure is written as PNG: give a path ending in .png")
    if args.json and Path(args.json).suffix.lower() in (".png", ".csv", ".rrd", ".toml"):
        raise InputError("--json", _shown(args.json), "the metrics are written as JSON: give a path that is not a .png, .csv, .rrd or .toml file")
    _check_outputs(args, {"--trace": list(trace_paths.values()), "--json": [Path(args.json)] if args.json else [],
                          "--plot": [Path(args.plot)] if args.plot else [], "--rrd": [rrd] if rrd is not None else []})
    # Everything that can fail (models, setpoints, shapers, designs) fails here, before anything runs or is written.
    from ..sim.usercode import guard_prepared

    prepared = [guard_prepared(runner.prepare(s)) for s in scenarios]
    fine = []
    if args.converge:
        fine = [(s.replace(physics=dataclasses.replace(s.physics, timestep=s.timestep / 10)), _tighter_friction(s)) for s in scenarios]

    # Every output is staged beside its target and all are renamed into place together at the end:
    # a run that fails halfway (a full disk, Ctrl-C before the end) leaves every existing output as it was.
    outputs = files.Outputs()
    recorder = None
    connect = args.connect
    from ..outputs.recording import reachable

    if connect and not reachable(connect):
        # Said here, where it is known whether a file is written at all (with --no-rrd and no other sink: nothing is recorded).
        also = ([f"recording to {_shown(rrd)} only"] if rrd is not None else []) + (["streaming to the spawned viewer"] if args.spawn else []) \
            + (["serving the web viewer"] if args.serve else [])
        print(f"ffbench: warning: no rerun viewer reachable at {connect}; "
              + (", ".join(also) if also else "with --no-rrd nothing is recorded (start the viewer first, or drop --no-rrd)"), file=sys.stderr, flush=True)
        connect = None
    if rrd is not None or args.spawn or connect or args.serve:
        from ..outputs.recording import Recorder  # rerun is imported only by the writer process

        recorder = Recorder(scenarios, path=outputs.stage(rrd) if rrd is not None else None, staged_for=rrd, spawn=args.spawn, connect=connect,
                            serve=args.serve, grpc_port=args.grpc_port, web_port=args.web_port, writer=writer)
        if recorder.web_url:
            print(f"web viewer: {recorder.web_url}", flush=True)
    results = []
    convergence: dict[str, dict] = {}
    notes: dict[str, tuple[str, ...]] = {}
    interrupted = False
    failed = None
    try:
        for i, (s, ready) in enumerate(zip(scenarios, prepared)):
            stream = recorder.stream(s.name, runner.zero_columns(ready)) if recorder else None
            show, clear = _simulated(f"run {s.name}") if s.n_ticks * s.steps_per_tick >= LONG_RUN_STEPS else (None, lambda: None)

            def on_chunk(chunk, stream=stream, show=show, total=s.duration) -> None:
                if stream is not None:
                    stream(chunk)
                show(float(chunk.t[-1]), total)

            try:
                result = runner.run(ready, on_chunk=on_chunk if show is not None else stream)
            except UserCodeError as exc:  # the user's law failed: keep the run up to there, report it as theirs
                if getattr(exc, "result", None) is None:
                    raise
                failed, result = exc, exc.result
            finally:
                clear()
            prepared[i] = None  # its plan is no longer needed
            if recorder:
                recorder.finish(result)
            results.append(result)
            print(summary(result, failed=failed is not None), flush=True)
            notes[s.name] = ready.notes
            for note in ready.notes:
                print(f"   note: {note}")
            interrupted = result.trace.interrupted_at is not None or failed is not None
            if failed is not None:
                print(f"   FAILED at {failed.where}: the outputs hold the run up to there", flush=True)
            elif interrupted:
                print(f"   INTERRUPTED at t = {result.trace.interrupted_at:.4g} s: the outputs hold the run up to there", flush=True)
            elif fine:
                convergence[s.name] = _convergence(result, *(runner.run(f) for f in fine[i]))
                print(_convergence_table(convergence[s.name], s))
            print()
            if s.name in trace_paths:
                outputs.write(trace_paths[s.name], result.trace.to_csv())
            if interrupted:
                break
    except BaseException:
        if recorder:
            recorder.close(complete=False)
        outputs.discard()
        raise
    try:
        _stage_run_outputs(args, outputs, results, failed, notes, convergence)
        if recorder:
            recorder.close()
        outputs.commit()
    except BaseException:
        if recorder:
            recorder.close(complete=False)
        outputs.discard()
        raise
    for name in trace_paths:
        if any(r.name == name for r in results):
            print(f"trace: {_shown(trace_paths[name])}")
    if args.json:
        print(f"metrics: {_shown(args.json)}")
    if args.plot:
        print(f"plot: {_shown(args.plot)}")
    if recorder:
        if rrd is not None:
            print(f"recording: {_shown(rrd)}, {_size(rrd)}   (open it with: rerun {_shown(rrd)})")
        if args.serve:
            _wait_for_interrupt(recorder.web_url)
            recorder.shutdown()
    if failed is not None:
        raise failed
    if interrupted:
        return 143 if _TERMINATED else 130
    return 0


def _stage_run_outputs(args, outputs, results, failed, notes, convergence) -> None:
    """The metrics JSON and the figure of `run`, staged (renamed into place with the others)."""
    if args.json:
        payload = []
        for r in results:
            data = r.to_json()
            data["diverged_reason"] = r.trace.divergence or None
            data["interrupted_at"] = r.trace.interrupted_at
            data["failure"] = str(failed) if failed is not None and r is results[-1] else None
            data["notes"] = list(notes.get(r.name, ()))
            if args.converge:
                data["convergence"] = json_safe(convergence.get(r.name))
            payload.append(data)
        outputs.write(Path(args.json), json.dumps(payload[0] if len(payload) == 1 else payload, indent=2) + "\n")
    if args.plot:
        from ..outputs import plots

        with outputs.writing(Path(args.plot)) as tmp:
            plots.save(results, tmp, staged_for=Path(args.plot))


def _verdict(r: "Check") -> str:
    if r.passed:
        return "pass"
    if r.not_a_number:
        return "FAIL: not a number"
    if r.metric == "interrupted":
        return "FAIL: the run did not finish"
    return "FAIL"


def check_table(rows: Sequence["Check"]) -> str:
    body = [
        [r.scenario, r.metric, _fmt(r.value), "" if r.bound is None else _fmt(r.bound), _verdict(r)]
        for r in rows
    ]
    return _table(body, ["scenario", "metric", "value", "bound", "result"])


def cmd_check(args: argparse.Namespace) -> int:
    from ..results.checks import check as check_result
    from ..sweeps import check_sweep

    from ..sim.usercode import guard_prepared

    scenarios = _load_all(_scenario_files(args.paths or [str(SCENARIOS_DIR)]), args.set)
    prepared = [guard_prepared(runner.prepare(s)) for s in scenarios]  # everything that can fail, before anything runs
    rows: list["Check"] = []
    for i, (s, ready) in enumerate(zip(scenarios, prepared)):
        start = time.monotonic()
        result = runner.run(ready)
        prepared[i] = None  # its plan is no longer needed
        cut = result.trace.interrupted_at
        if cut is not None or _SIGNALLED:
            # Ctrl-C, SIGTERM (a CI timeout) or a law that raised KeyboardInterrupt: the run stopped early, and
            # a bound that holds on part of a run says nothing about the whole. No verdict, nothing passed.
            at = f" at t = {cut:.4g} s of {s.duration:g} s" if cut is not None else ""
            print(f"INTERRUPTED: {s.name}{at}: its run did not finish; no verdict on any scenario "
                  f"({i} of {len(scenarios)} had finished)", flush=True)
            print(_interrupted_line("ffbench check did not finish"), file=sys.stderr)
            return _interrupt_code()
        result_rows = check_result(result) + check_sweep(s)
        if len(result_rows) == 1 and not args.quiet:
            print(f"note: {s.name} has no [expect] bounds", file=sys.stderr)
        rows += result_rows
        bad = sum(not r.passed for r in result_rows)
        print(f"[{i + 1}/{len(scenarios)}] {s.name}: " + (f"{bad} check{'s' if bad > 1 else ''} FAILED" if bad else "within its bounds")
              + f" ({time.monotonic() - start:.1f} s)", file=sys.stderr, flush=True)
    print(check_table(rows))
    failed = sorted({r.scenario for r in rows if not r.passed})
    print(f"\n{len(scenarios) - len(failed)} passed, {len(failed)} failed" + (f": {', '.join(failed)}" if failed else ""))
    return 1 if failed else 0


def cmd_modes(args: argparse.Namespace) -> int:
    from ..plant import linear
    from .. import plant as plant_mod

    (path,) = _scenario_files([args.scenario])
    s = runner.load(path, args.set)
    _json_path(args.json)
    _check_outputs(args, {"--json": [Path(args.json)] if args.json else []})
    plant = plant_mod.build(s)
    c = s.controller
    try:
        pm = linear.plant_modes(plant)
        cl = linear.closed_loop_modes(plant, s)
    except linear.NotLinearisable as exc:
        raise InputError(s.source, "plant", str(exc)) from None
    rho = max(abs(m.z) for m in cl)
    stable = rho <= 1 + 1e-9
    least = linear.least_damped_oscillatory(cl)
    def kind(m: linear.Mode) -> str:
        tc = m.time_constant
        if m.nyquist:
            return f"z < 0 (alternates every tick: Nyquist), time constant {tc:.4g} s"
        if not m.real:
            return "oscillatory"
        if tc == float("inf"):
            return "real, at s = 0 (does not decay)"
        return f"real, grows with time constant {-tc:.4g} s" if tc < 0 else f"real, time constant {tc:.4g} s"

    def f_and_damping(m: linear.Mode) -> list[str]:
        return ["-", "-"] if m.real else [f"{m.frequency:.4g}", f"{m.damping:.4g}"]

    if s.controller.law is not None:
        print(f"note: controller.law ({s.controller.law}) is your own law: the closed loop below is the built-in "
              f"[controller] gains' (kp {_g(s.controller.kp)}, kv {_g(s.controller.kv)}, ki {_g(s.controller.ki)}), not your law's", file=sys.stderr)
    print(f"== {s.name}: plant {s.plant.model}, friction removed (MuJoCo's linearisation of one physics step)")
    rows = [[kind(m), *f_and_damping(m), f"{m.s.real:.4g} {m.s.imag:+.4g}j"] for m in pm]
    print(_table(rows, ["mode", "f [Hz]", "damping", "pole s [1/s]"]))
    print(f"\nclosed loop, sampled at {c.rate:g} Hz, delay {_delays(s)} ticks, kp {_g(c.kp)}, kv {_g(c.kv)}, ki {_g(c.ki)}"
          + ("" if plant.n == 1 else f" (joints {', '.join(plant.joints)}; about the home pose, held against gravity)"))
    rows = [[f"{abs(m.z):.6g}", kind(m), *f_and_damping(m), "UNSTABLE" if abs(m.z) > 1 + 1e-9 else ""] for m in cl]
    print(_table(rows, ["|z|", "mode", "f [Hz]", "damping", ""]))
    verdict = "stable" if stable else "UNSTABLE"
    print(f"\n{verdict}: largest discrete pole magnitude {rho:.6g}")
    if least is not None:
        print(f"least damped oscillatory closed-loop mode (the shaper's default): {least.frequency:.6g} Hz, damping {least.damping:.6g}")
    if args.json:
        as_json = lambda ms: [{"frequency": m.frequency, "damping": m.damping, "s": [m.s.real, m.s.imag], "real": m.real, "time_constant": m.time_constant,  # noqa: E731
                               **({"z": [m.z.real, m.z.imag], "abs_z": abs(m.z), "nyquist": m.nyquist} if m.z is not None else {})} for m in ms]
        data = {"name": s.name, "plant_modes": as_json(pm), "closed_loop": as_json(cl), "max_abs_z": rho, "stable": stable,
                "least_damped": None if least is None else {"frequency": least.frequency, "damping": least.damping}}
        write_atomic(Path(args.json), json.dumps(json_safe(data), indent=2) + "\n")
        print(f"\nmodes: {_shown(args.json)}")
    return 0


def _tuning_section(gains: dict[str, float], undetermined: list[str], extra: dict[str, object]) -> str:
    """The [feedforward] section to paste: the gains, 0 with a comment for those the move does not determine."""
    lines = ["[feedforward]"]
    for k, v in gains.items():
        lines.append(f"{k} = {(v if isinstance(v, list) else round(v, 6))!r}" + ("   # not determined by the tuning move (its term is under 1 % of the force): 0" if k in undetermined else ""))
    for k, v in extra.items():
        lines.append(f"{k} = {str(v).lower() if isinstance(v, bool) else repr(v)}   # as in the tuning experiment")
    return "\n".join(lines)


def cmd_tune(args: argparse.Namespace) -> int:
    """Exit codes: 0 reliable gains, 1 no reliable gains (nothing to paste, nothing written), 2 bad input."""
    import tomli_w

    from ..analysis import tuning as tune_mod
    (path,) = _scenario_files([args.scenario])
    s = runner.load(path, args.set)
    if args.runs < 1:
        raise InputError("--runs", str(args.runs), "must be at least 1")
    if args.write and Path(args.write).suffix != ".toml":
        raise InputError("--write", _shown(args.write), "the tuned scenario is TOML: give a path ending in .toml")
    _not_the_input("--write", args.write, path)
    _json_path(args.json)
    _check_outputs(args, {"--write": [Path(args.write)] if args.write else [], "--json": [Path(args.json)] if args.json else []})  # before the first run
    from .. import plant as plant_mod

    # A plant of several joints says each joint's unit in its progress lines.
    m_ = f" {_units(s, 'm')[0]}" if plant_mod.build(s).lumped else ""
    t = _unless_interrupted(lambda: tune_mod.tune(s, max_runs=args.runs, progress=lambda line: print(f"tune: {line}{m_}", file=sys.stderr, flush=True)))
    if t is None:
        print(_interrupted_line("ffbench tune did not finish: no gains (a run cut short identifies nothing)"), file=sys.stderr)
        return _interrupt_code()
    from ..analysis.tuning_channels import ChannelsTuning

    if args.json:
        write_atomic(Path(args.json), json.dumps(json_safe(_tune_json(t)), indent=2) + "\n")
    if isinstance(t, ChannelsTuning):
        return _tune_channels_report(args, s, t)
    m_, ms_, mss_ = _units(s, "m", "m/s", "m/s^2")  # rad, rad/s, rad/s^2 on a rotary plant
    exp, e_ff = t.experiment.trajectory, t.experiment.feedforward
    how = "the scenario's own tuning move" if t.own_move else "built from the scenario's limits"
    print(f"== tuning {s.name}: forward and back {exp.distance:g} {m_}, order {exp.order}, v {exp.max_velocity:.3g} {ms_}, "
          f"a {exp.max_acceleration:.3g} {mss_} ({how}), PD kp {s.controller.kp:g} kv {s.controller.kv:g}, "
          f"{'ideal sensor' if s.sensor.ideal else f'sensor noise {s.sensor.noise:g} {m_}, resolution {s.sensor.resolution:g} {m_}'}")
    if t.timing is not None:
        print(f"   closed loop: slowest time constant {t.timing.time_constant:.3g} s; shortest stretch of constant acceleration "
              f"{t.shortest_stretch:.3g} s; feedforward looks ahead {e_ff.lookahead:g} s (the input delay) plus half a period (hold)")
    names = list(t.truth)
    rows = []
    for name in names:
        true = t.truth.get(name)
        row = [name]
        for m in t.methods:
            g = (m.gains or {}).get(name)
            row += [f"{g:.5g}" if g is not None else "-",
                    f"{100 * (g - true) / true:+.2f} %" if g is not None and true else "-"]
        row.append(f"{true:.5g}" if true is not None else "-")
        rows.append(row)
    print(_table(rows, ["gain", "least squares", "error", "phase procedure", "error", "true plant"]))
    print()
    print(f"max tracking error (sensor): PD alone {t.error_before:.3g} {m_}" + (" (over-compensated)" if t.overcompensated_before else "")
          if math.isfinite(t.error_before) else "max tracking error (sensor): not run")
    for m in t.methods:
        if m.failed:
            print(f"  {m.name:16s} failed: {m.failed}")
            continue
        err = m.error_after
        flag = " (OVER-COMPENSATED: the error opposes the acceleration)" if m.overcompensated_after else ""
        ratio = f"{t.error_before / err:.0f}x lower" if err else "no error left"
        print(f"  {m.name:16s} {err:.3g} {m_}, {ratio}, after {m.runs} runs{flag}")
    print("\nverdict:")
    for m in t.methods:
        if m.reliable:
            print(f"  {m.name:16s} reliable")
            continue
        reasons = ([f"failed: {m.failed}"] if m.failed else []) + [p for p in m.problems if p != m.failed]
        print(f"  {m.name:16s} unreliable: {reasons[0]}")
        for r in reasons[1:]:
            print(f"  {'':16s} and: {r}")
        for a in m.advice:
            print(f"  {'':16s} change: {a}")
    chosen = t.chosen
    if chosen is None:
        first = next(m for m in t.methods)
        reason = ([first.failed] if first.failed else []) + first.problems
        change = first.advice[0] if first.advice else "see the verdicts above"
        print(f"\nunreliable: {reason[0] if reason else 'no method gives gains to trust'}; {change}")
        if args.write:
            print(f"nothing written to {_shown(args.write)}: there are no gains to trust")
        return 1
    gains = chosen.result
    extra = {k: getattr(e_ff, k) for k in ("lookahead", "hold_compensation") if getattr(e_ff, k) != getattr(s.feedforward, k)}
    print(f"\nreliable: the {chosen.name} gains" + (f" ({', '.join(chosen.undetermined)} not determined by this move: 0)" if chosen.undetermined else ""))
    if args.write:
        data = s.to_dict()
        data["feedforward"] = {**data["feedforward"], "mode": "gains", **{k: round(v, 6) for k, v in gains.items()}, **extra}
        data["name"] = Path(args.write).stem
        from ..scenario import from_dict

        after = runner.run(from_dict(data, source=s.source, default_name=data["name"])).metrics.get("max_abs_error")
        own = f"; on this scenario's move the max error is {after:.3g} {m_}" if after is not None else ""
        data["description"] = (f"Tuned from {s.name} by ffbench tune ({chosen.name}, {chosen.runs} runs): on the tuning move the max error fell "
                               f"from {t.error_before:.3g} to {chosen.error_after:.3g} {m_} ({t.error_before / chosen.error_after:.0f}x){own}."
                               + (f" Not determined by the move (set to 0): {', '.join(chosen.undetermined)}." if chosen.undetermined else ""))
        data.pop("expect", None)  # the source's bounds are for its own feedforward; bounds for this one are measured, not assumed
        write_atomic(Path(args.write), tomli_w.dumps(data))
        print(f"tuned scenario: {_shown(args.write)}")
    else:
        print(f"the {chosen.name} gains, to paste into the scenario:\n" + _tuning_section(gains, chosen.undetermined, extra))
    return 0


def _tune_json(t) -> dict:
    """`ffbench tune --json`: base names for one joint (kfa, error_before, ...), ``<base>_<joint>`` for several."""
    from ..analysis import tuning as tune_mod
    from ..analysis.tuning_channels import ChannelsTuning

    if not isinstance(t, ChannelsTuning):
        chosen = t.chosen
        method = lambda m: {"gains": m.gains, "result": m.result if m.gains else None, "error_after": m.error_after, "runs": m.runs,  # noqa: E731
                            "reliable": m.reliable, "failed": m.failed, "problems": m.problems, "advice": m.advice}
        return {"name": t.scenario.name, "reliable": t.reliable, "method": chosen.name if chosen else None,
                **(chosen.result if chosen else {}), "error_before": t.error_before, "error_after": chosen.error_after if chosen else None,
                **{f"true_{k}": v for k, v in t.truth.items()}, "least_squares": method(t.least_squares), "phase_procedure": method(t.phase)}
    out: dict = {"name": t.scenario.name, "reliable": t.reliable, "method": "least squares", "joints": list(t.joints)}
    for c in t.channels:
        m, j = c.least_squares, c.joint
        out |= {f"{n}_{j}": v for n, v in (m.result or dict.fromkeys(tune_mod.GAINS)).items()}
        out |= {f"error_before_{j}": c.error_before, f"error_after_{j}": m.error_after, f"residual_{j}": c.residual, f"condition_{j}": m.condition,
                f"scenario_error_pd_{j}": c.scenario_before, f"scenario_error_tuned_{j}": c.scenario_after,
                f"scenario_error_inverse_dynamics_{j}": c.inverse_dynamics, f"reliable_{j}": c.reliable, f"problems_{j}": ([m.failed] if m.failed else []) + m.problems}
    for k, values in t.tip.items():
        out |= dict(zip((f"{k}_pd", f"{k}_tuned", f"{k}_inverse_dynamics"), values))
    return out | {"problems": t.problems, "notes": t.notes}


def _tune_channels_report(args: argparse.Namespace, s, t) -> int:
    """`cmd_tune` on a plant without a lumped model: each joint's gains, what they do, the verdict, the keys to paste."""
    import tomli_w

    from ..analysis import tuning as tune_mod
    from ..scenario import joint_values

    exp, e_ff = t.experiment.trajectory, t.experiment.feedforward
    targets = ", ".join(f"{c.joint} {x:g} {c.unit}" for c, x in zip(t.channels, joint_values(s.trajectory.target)))
    print(f"== tuning {s.name}: each joint alone to its target and back, the others held ({targets}), order {exp.order}, "
          f"at rest {exp.start:.3g} s before each move; PD{'+I' if any(joint_values(s.controller.ki)) else ''} as in the scenario; "
          "least squares on each joint's own setpoint (no true plant to score against)")
    g = lambda v: f"{v:.5g}" if v is not None else "-"  # noqa: E731
    rows = [[c.joint] + [g((c.least_squares.gains or {}).get(n)) for n in tune_mod.GAINS]
            + [f"{c.residual:.1%}" if c.residual is not None else "-", g(c.least_squares.condition), f"{c.error_before:.3g}", g(c.least_squares.error_after),
               g(c.scenario_before), g(c.scenario_after), g(c.inverse_dynamics), c.unit] for c in t.channels]
    print(_table(rows, ["joint", *tune_mod.GAINS, "residual", "condition", "alone: PD", "tuned", "scenario: PD", "tuned", "inverse dynamics", "unit"]))
    print("   (max |error| while moving: each joint alone on its tuning move; on the scenario's own move PD alone, with the tuned gains, "
          "and with the inverse-dynamics feedforward, feedforward.mode = \"model\")")
    for k, (before, after, *inverse) in t.tip.items():
        ratio = f"{before / after:.3g}x lower" if after < before else "not lower"
        print(f"   {k}: PD alone {before:.3g} m, tuned {after:.3g} m ({ratio})" + (f", inverse dynamics {inverse[0]:.3g} m" if inverse else ""))
    print("\nverdict:")
    for c in t.channels:
        m = c.least_squares
        if m.reliable:
            print(f"  {c.joint:16s} reliable")
            continue
        reasons = ([f"failed: {m.failed}"] if m.failed else []) + [p for p in m.problems if p != m.failed] + [p for p in t.problems]
        print(f"  {c.joint:16s} unreliable: {reasons[0]}")
        for r in reasons[1:]:
            print(f"  {'':16s} and: {r}")
        for a in m.advice + t.advice:
            print(f"  {'':16s} change: {a}")
    for note in t.notes:
        print(f"  note: {note}")
    if not t.reliable:
        first = next((c for c in t.channels if not c.reliable), None)
        why = (first.least_squares.failed or (first.least_squares.problems or ["see the verdicts above"])[0]) if first else t.problems[0]
        print(f"\nunreliable: {first.joint + ': ' if first else ''}{why}")
        if args.write:
            print(f"nothing written to {_shown(args.write)}: there are no gains to trust")
        return 1
    gains = {k: [round(v, 6) for v in vs] for k, vs in t.gains.items()}
    extra = ({"mode": "gains"} if s.feedforward.mode != "gains" else {}) | {
        k: getattr(e_ff, k) for k in ("lookahead", "hold_compensation") if getattr(e_ff, k) != getattr(s.feedforward, k)}
    print("\nreliable: each joint's least-squares gains (a per-joint basis: see the notes for what it misses)")
    if args.write:
        data = s.to_dict()
        data["feedforward"] = {k: v for k, v in data["feedforward"].items() if k not in ("mode", "target", "model_error")}
        data["feedforward"].update({"mode": "gains", **gains, **extra})
        data["name"] = Path(args.write).stem
        tips = t.tip.get("max_tip_error")
        data["description"] = (f"Tuned from {s.name} by ffbench tune (least squares per joint, each joint moved alone): on the scenario's move the max error "
                               "while moving under PD alone -> with these gains " + ", ".join(f"{c.joint} {c.scenario_before:.3g} -> {c.scenario_after:.3g} {c.unit}" for c in t.channels)
                               + (f", tool point {tips[0]:.3g} -> {tips[1]:.3g} m" if tips else "") + ".")
        data.pop("expect", None)  # the source's bounds are for its own feedforward
        write_atomic(Path(args.write), tomli_w.dumps(data))
        print(f"tuned scenario: {_shown(args.write)}")
    else:
        print("the least squares gains, one per joint (" + ", ".join(t.joints) + "), to paste into the scenario:\n" + _tuning_section(gains, [], extra))
    return 0


def cmd_learn(args: argparse.Namespace) -> int:
    """Exit codes: 0 converged, stalled or stopped, 1 diverged, 2 bad input."""
    import tomli_w

    from ..analysis import learning as learn_mod
    (path,) = _scenario_files([args.scenario])
    s = runner.load(path, args.set)
    if args.plot and Path(args.plot).suffix.lower() != ".png":
        raise InputError("--plot", _shown(args.plot), "the figure is written as PNG: give a path ending in .png")
    if args.write and Path(args.write).suffix != ".toml":
        raise InputError("--write", _shown(args.write), "the scenario is TOML: give a path ending in .toml")
    _not_the_input("--write", args.write, path)
    _json_path(args.json)
    rrd = None if args.no_rrd else Path(args.rrd) if args.rrd else _absolute(Path("runs") / f"{s.name}-learn.rrd")
    # Every output can be written, checked before the first trial (the trials take a while; a bad path after them loses them).
    _check_outputs(args, {"--json": [Path(args.json)] if args.json else [], "--plot": [Path(args.plot)] if args.plot else [],
                          "--rrd": [rrd] if rrd is not None else [], "--write": [Path(args.write)] if args.write else []})
    m_, n_ = _units(s, "m", "N")  # rad, N m on a rotary plant
    widths = (9, 15, 15, 11, 10, 20)
    row = lambda cells: "  ".join(str(c).ljust(w) for c, w in zip(cells, widths)).rstrip()  # noqa: E731
    ratio = lambda x: f"{x:.4g}" if math.isfinite(x) else "-"  # noqa: E731
    first: list = []

    designs: list = []

    def report(item) -> None:
        if isinstance(item, learn_mod.Identified):
            changed = ", ".join(f"{k} {item.old[k]:.4g} -> {item.new[k]:.4g}" if item.determined[k] else f"{k} {item.old[k]:.4g} (not determined: kept)"
                                for k in item.new)
            print(f"model re-identified from trial {item.trial} (ffbench fit: {item.fit_percent:.1f} % fit on the trial's last quarter, "
                  f"{item.seconds:.1f} s): {changed}")
            return
        if isinstance(item, learn_mod.Design):
            designs.append(item)
            st, c = item.settings, item.contraction
            how = {"lead": f"no model, L = gain times the error {args.lead} samples ahead", "lq": "L = P^-1 (ZPETC) + C with a Q filter",
                   "inverse": "the lifted inverse", "norm-optimal": "norm-optimal"}[st["method"]]
            weight = f", w = {st['weight']:.3g} ||J||^2 (||J|| = {st['norm_J']:.3g} {m_}/{n_})" if st["weight"] is not None else ""
            qf = f", Q cut-off {st['cutoff']:g} Hz" if st["cutoff"] else ""
            me = args.model_error if args.model_error is not None else s.feedforward.model_error
            if len(designs) > 1:
                print(f"redesigned on the identified model: {how}{weight}{qf}, tolerating each parameter's 95 % interval")
            else:
                print(f"== learning {s.name}: {how}{weight}{qf}, gain {args.gain:g}, model error {me}")
            where = "the lifted trial map's norm" if c["lifted"] else "sup over frequency of |Q (1 - L J)|"
            if c["nominal"] is not None:
                band = f"; the error halves per trial up to {c['halving_below_hz']:.3g} Hz" if c["halving_below_hz"] else ""
                print(f"predicted contraction per trial ({where}): {c['nominal']:.4g} on the model, {c['worst']:.4g} at worst over the "
                      f"model-error range: {'monotone, guaranteed' if c['guaranteed'] else 'NOT guaranteed'}{band}")
            if c["radius"] is not None:
                print(f"spectral radius of the lifted map of the learned force (the trial's ends included): {c['radius']:.4g}")
            if c["note"]:
                print(f"note: {c['note']}")
            if len(designs) > 1:
                return
            print(row(["trial", f"rms error [{m_}]", f"max error [{m_}]", "vs trial 0", "measured", "predicted (worst)"]))
            print(row(["-" * w for w in widths]))
            return
        first.append(item.rms_error) if not first else None
        rel = f"{item.rms_error / first[0]:.3g}" if first[0] and math.isfinite(item.rms_error) else "-"
        pred = f"{ratio(item.predicted_ratio)} ({ratio(item.predicted_worst)})" if math.isfinite(item.predicted_ratio) else "-"
        print(row([item.index, f"{item.rms_error:.4g}", f"{item.max_abs_error:.4g}", rel, ratio(item.measured_ratio), pred]), flush=True)

    result = _unless_interrupted(lambda: learn_mod.learn(s, trials=args.trials, gain=args.gain, lead=args.lead, cutoff=args.cutoff,
                                                          model_error=args.model_error, method=args.method, weight=args.weight, report=report))
    if result is None:
        print(_interrupted_line("ffbench learn did not finish: no gains, nothing written (a trial cut short learns nothing)"), file=sys.stderr)
        return _interrupt_code()
    best = result.best_trial
    state = "DIVERGED" if result.diverged else result.state
    print(f"\n{state}: {result.reason}")
    print(f"best trial {best.index}: rms error {result.trials[0].rms_error:.3g} -> {best.rms_error:.3g} {m_} ({result.improvement:.4g}x), "
          f"max error {result.trials[0].max_abs_error:.3g} -> {best.max_abs_error:.3g} {m_}")
    if result.gains:
        ahead = s.delay_ticks / s.controller.rate
        print(f"the best trial's feedforward fitted on the basis (rms residual {result.fit_rms:.3g} {n_}), "
              f"for a feedforward looking ahead {ahead:g} s (the input delay) plus half a period (hold):")
        print("  " + ", ".join(f"{k} = {v:.5g}" for k, v in result.gains.items()))
    else:
        why = (f"only a converged or stalled learn's force is fitted on the basis (this one {result.state})" if result.state not in ("converged", "stalled")
               else "the basis fit takes one channel's force; this plant has several")
        print(f"no gains fitted: {why}")
    if args.json:
        write_atomic(Path(args.json), json.dumps(result.to_json(), indent=2) + "\n")
        print(f"learning: {_shown(args.json)}")
    if args.plot:
        from ..outputs import plots

        plots.save_learning(result, Path(args.plot))
        print(f"plot: {_shown(args.plot)}")
    if rrd is not None:
        from ..outputs.recording import record_learning

        record_learning(result, rrd)
        print(f"recording: {_shown(rrd)}, {_size(rrd)}   (open it with: rerun {_shown(rrd)})")
    if args.write and result.gains:
        first_max = result.trials[0].max_abs_error
        data = s.to_dict()
        timing = {"lookahead": s.delay_ticks / s.controller.rate, "hold_compensation": True}
        timing = {k: v for k, v in timing.items() if getattr(s.feedforward, k) != v}
        data["feedforward"] = {**data["feedforward"], "mode": "gains", **{k: round(v, 6) for k, v in result.gains.items()}, **timing}
        data["name"] = Path(args.write).stem
        data["description"] = (f"Feedforward gains fitted by ffbench learn on trial {best.index} of {len(result.trials)} ({result.state}) of {s.name}: "
                               f"max error {first_max:.3g} -> {best.max_abs_error:.3g} {m_} with the learned force.")
        data.pop("expect", None)  # the source's bounds are for its own feedforward
        write_atomic(Path(args.write), tomli_w.dumps(data))
        print(f"scenario with the fitted gains: {_shown(args.write)}")
    elif args.write:
        print(f"--write: nothing written to {_shown(args.write)} (no gains fitted)")
    return 1 if result.diverged else 0

def cmd_sweep(args: argparse.Namespace) -> int:
    """Exit codes: 0 done, 1 an [expect] bound failed, 2 bad input, 3 a sample failed to run, 130/143 Ctrl-C/SIGTERM."""
    from .. import sweeps as sweep

    (path,) = _scenario_files([args.scenario])
    s = runner.load(path, args.set)
    if args.workers is not None and args.workers < 1:
        raise InputError("--workers", str(args.workers), "must be at least 1")
    if args.worst < 0:
        raise InputError("--worst", str(args.worst), "must be >= 0")
    if args.resume and not args.out:
        raise InputError("--resume", "", "needs --out DIR, where the finished samples are")
    p = sweep.plan(s, args.grid, args.vary, args.samples, args.seed)  # every sample validated before any runs
    if not p.grid and not p.vary:
        raise InputError(str(path), "sweep", "nothing to sweep: give --grid or --vary (or a [sweep] section)")
    out = Path(args.out) if args.out else None
    print(f"== sweep {s.name}: {len(p.samples)} samples ({', '.join(f'{k} over {len(v)} values' for k, v in p.grid) or 'no grid'}; "
          f"{', '.join(v.describe() for v in p.vary) or 'no Monte Carlo'}), "
          f"seed {p.seed}, executor {args.executor}", flush=True)

    def kept() -> str:
        table = out / sweep.TABLE if out else None
        if table is None or not table.exists():
            return ""
        return f"; {len(sweep.read_table(table))} finished samples kept in {_shown(table)} (continue with --resume)"

    try:
        rows = sweep.run_sweep(p.samples, out, args.executor, args.workers, args.address, args.resume,
                               progress=not args.no_progress, plan=p)
    except KeyboardInterrupt as exc:  # Ctrl-C, or SIGTERM (main() raises Terminated for it)
        term = isinstance(exc, Terminated) or _TERMINATED  # the loop may have turned SIGTERM's Terminated into a cut run
        print(f"ffbench: {'terminated' if term else 'interrupted'}{kept()}", file=sys.stderr)
        return 143 if term else 130
    except sweep.SampleError as exc:
        print(f"ffbench: error: {_as_typed(str(exc))}{kept()}", file=sys.stderr)
        return 3
    summary = sweep.summarise(rows, p.grid, p.vary, p.base)
    shown = [m for m in ("max_abs_error", "max_abs_error_b", "rms_error", "residual_vibration", "max_abs_force", "max_tip_error", "rms_tip_error", "final_tip_error")
             if m in summary.metrics]
    main = sweep.headline(rows, p.base)
    shown += [k.split("_", 1)[1] for k in sweep.bounds(s) if k.split("_", 1)[1] not in shown]
    table = [[m, *(_fmt(summary.metrics[m][q]) for q in sweep.PERCENTILES)] for m in shown if m in summary.metrics]
    print(_table(table, ["metric (combined)", "p50", "p95", "p99", "max"]))
    b = summary.budget.get(main)
    if b:
        print(f"\nerror budget of {main} (one source at a time):")
        print(_table([[k, _fmt(math.sqrt(v["variance"])), f"{100 * v['share']:.1f} %", str(v["rank"])] for k, v in sorted(b.items(), key=lambda kv: kv[1]["rank"])],
                     ["source", f"std [{_units(s, 'm')[0]}]", "share of variance", "rank"]))
    fo = sweep.first_order(p, rows)
    if fo is not None:
        summary.first_order = fo
        print(f"\nfirst-order propagation of the error motions to the tool point at the end pose q = {', '.join(f'{x:g}' for x in fo['pose'])} "
              "(handbook ch. 10: the Jacobian of the tool point per error motion, root-sum-square):")
        rows_fo = [[k, _fmt(m["sensitivity"]), _fmt(m["sigma"]), _fmt(m["contribution"])] for k, m in fo["motions"].items()]
        rows_fo.append(["root-sum-square", "", "", _fmt(fo["rss"])])
        if fo["monte_carlo_rms"] is not None:
            rows_fo.append(["Monte Carlo (exact geometry, rms)", "", "", _fmt(fo["monte_carlo_rms"])])
        print(_table(rows_fo, ["error motion", "|d tip/d e| [m/unit]", "sigma", "contribution [m]"]))
    if summary.grid:
        show = lambda v: f"{v:g}" if isinstance(v, float) else str(v)  # noqa: E731
        print("\ngrid:")
        print(_table([[", ".join(f"{k}={show(v)}" for k, v in g["point"].items()), *(_fmt(g[main][q]) if g[main] else "-" for q in ("p50", "p95", "pmax"))] for g in summary.grid],
                     ["point", f"p50 {main}", "p95", "max"]))
    if summary.diverged:
        print(f"\nDIVERGED: {len(summary.diverged)} samples: {', '.join(map(str, summary.diverged[:20]))}" + (" ..." if len(summary.diverged) > 20 else ""))
    failed = []
    for key, bound in sweep.bounds(s).items():
        value = sweep.measured(summary, key)
        passed = value is not None and value <= bound
        failed += [] if passed else [key]
        print(f"[expect] {key} = {_fmt(bound)}: measured {_fmt(value)} {'pass' if passed else 'FAIL'}")
    if out:
        written = sweep.write_outputs(out, rows, summary, p.base, p.grid, p.vary)
        if args.worst:
            from ..outputs.recording import Recorder
            from ..scenario import from_dict

            combined = [r for r in rows if r["group"] == "combined"]
            worst = sorted(combined, key=lambda r: -(math.inf if r["diverged"] else (r[main] or 0)))[: args.worst]
            by_index = {smp.index: smp for smp in p.samples}
            scen = [from_dict(by_index[r["index"]].scenario, source=by_index[r["index"]].label, default_name=f"sample-{r['index']}") for r in worst]
            rec = Recorder(scen, path=out / "worst.rrd")  # written atomically (files.atomic_path)
            try:
                for sc in scen:
                    rec.finish(runner.run(sc, on_chunk=rec.stream(sc.name)))
            except BaseException:
                rec.close(complete=False)
                raise
            rec.close()
            written.append(out / "worst.rrd")
        print("\nwritten: " + ", ".join(_shown(w) for w in written))
    if failed:
        print(f"\n{len(failed)} [expect] bound{'s' if len(failed) > 1 else ''} failed: {', '.join(failed)}")
    return 1 if failed else 0


def _band(text: str | None) -> tuple[float, float] | None:
    if text is None:
        return None
    parts = text.split(",")
    try:
        lo, hi = (float(p) for p in parts)
    except ValueError:
        raise InputError("--band", text, "expected LOW,HIGH in Hz, e.g. 0.5,200") from None
    return lo, hi


def _amplitudes(text: str) -> tuple[float, tuple[float, ...] | None]:
    """--amplitude A (every channel) or A1,A2,... (one per joint, in actuator order): the amplitude and the per-joint ones."""
    try:
        values = tuple(float(p) for p in text.split(","))
    except ValueError:
        raise InputError("--amplitude", text, "expected an RMS force, or one per joint separated by commas (e.g. 100,30,200)") from None
    return values[0], (values if len(values) > 1 else None)


def _frf_options(args: argparse.Namespace, defaults):
    """The measurement's options from the flags (unset ones: `defaults`, an `ffbench.analysis.frequency.Options`)."""
    pick = lambda name, field=None: getattr(args, name) if getattr(args, name) is not None else getattr(defaults, field or name)  # noqa: E731
    amplitude, amplitudes = _amplitudes(args.amplitude) if args.amplitude is not None else (defaults.amplitude, defaults.amplitudes)
    return dataclasses.replace(defaults, kind=pick("excitation", "kind"), band=_band(args.band) if args.band is not None else defaults.band,
                               amplitude=amplitude, amplitudes=amplitudes, period=pick("period"), periods=pick("periods"), realisations=pick("realisations"),
                               seed=pick("seed"), transient=pick("transient"), move=bool(args.move) or defaults.move)


def _figure_path(flag: str, value: str | None) -> None:
    if value and Path(value).suffix.lower() != ".png":
        raise InputError(flag, value, "the figure is written as PNG: give a path ending in .png")


def _json_path(value: str | None) -> None:
    if value and Path(value).suffix.lower() in (".png", ".csv", ".rrd", ".toml"):
        raise InputError("--json", value, "written as JSON: give a path that is not a .png, .csv, .rrd or .toml file")


def _interruptible(measure):
    """A measurement that Ctrl-C or SIGTERM stopped ends the command as interrupted (130) or terminated (143)."""
    try:
        out = measure()
    except KeyboardInterrupt:
        if _TERMINATED:
            raise Terminated() from None
        raise
    except Exception:
        if _SIGNALLED:  # what failed was computed from a run cut short by the signal
            raise (Terminated() if _TERMINATED else KeyboardInterrupt()) from None
        raise
    if _SIGNALLED:  # the loop stopped a run at the signal and kept what ran: the measurement is of part of it
        raise Terminated() if _TERMINATED else KeyboardInterrupt()
    return out


def _unless_interrupted(work):
    """`work()`, or None when Ctrl-C or SIGTERM arrived while it ran (its runs were cut short: nothing it computed holds)."""
    try:
        out = work()
    except Exception:
        if _SIGNALLED:
            return None
        raise
    return None if _SIGNALLED else out


#: A run of at least this many physics steps (100 s of the default sliding mass, about 4 s of wall time) shows its progress on a terminal.
LONG_RUN_STEPS = 100_000


def _simulated(what: str):
    """A progress line on a terminal's stderr for a measurement ("frf: 12 of 24 s simulated, 50 %"), and the function that clears it."""
    if not sys.stderr.isatty():
        return None, lambda: None

    def show(done: float, total: float) -> None:
        sys.stderr.write(f"\r{what}: {done:.3g} of {total:.3g} s simulated, {100 * done / max(total, 1e-12):.0f} %\x1b[K")
        sys.stderr.flush()

    return show, lambda: (sys.stderr.write("\r\x1b[K"), sys.stderr.flush())


def frf_summary(m, j: int | None = None, unit: str = "N") -> str:
    """The table of ``ffbench frf``: the margins (measured and model) and the plant's FRF at a few lines (of channel `j`'s loop, the others closed)."""
    import numpy as np

    from ..analysis.frequency import phase_deg

    s, ex, fr = m.scenario, m.excitation, m.frf
    o = ex.options
    c = s.controller
    one = lambda v: v if j is None or not isinstance(v, (list, tuple)) else v[j]  # noqa: E731
    what = "the closed loop" if j is None else f"joint {m.joint}'s loop, excited there, the others closed"
    lines = [f"== {s.name}: frequency responses of {what} ({s.plant.model}, {c.rate:g} Hz, delay {m.model.delay} ticks, "
             f"kp {one(c.kp):g}, kv {one(c.kv):g}, ki {one(c.ki):g})",
             f"   excitation {o.kind}, {o.amplitude:g} {unit} rms, {ex.band[0]:g}-{ex.band[1]:g} Hz, period {o.period:g} s ({len(fr.frequency_hz)} lines), "
             f"{o.periods} periods" + (f" x {o.realisations} realisations" if o.kind == "multisine" else "")
             + f", {ex.transient} discarded per realisation for the transient: {ex.duration:g} s simulated" + (" on the move" if o.move else " at rest"),
             f"   model: {m.model.source} with the delay" + ("" if m.model_margins is not None else " (plant only: your own law has no model)")]
    keys = (("gain_margin_db", "dB"), ("phase_margin_deg", "deg"), ("modulus_margin", ""), ("bandwidth_hz", "Hz"),
            ("phase_crossover_hz", "Hz"), ("modulus_frequency_hz", "Hz"))
    rows = []
    for key, unit in keys:
        a = getattr(m.margins, key)
        b = getattr(m.model_margins, key) if m.model_margins is not None else None
        diff = f"{100 * (a - b) / abs(b):+.3g} %" if a is not None and b else "-"
        rows.append([key, _fmt(a), _fmt(b), diff, unit])
    lines.append(_table(rows, ["margin", "measured" if m.linear else "measured*", "model", "difference", "unit"]))
    f = fr.frequency_hz
    mg = m.margins
    for c in m.caveats:
        lines.append(f"   * not linear ({c.cause}): {c.message}")
    if not m.linear:
        lines.append("   * the measured margins above are not the linear loop's")
    if mg.bandwidth_hz is None and m.model_margins is None:  # with a model, it says where |L| crosses 1 (below), or the caveats why it does not here
        lines.append(f"   note: |L| does not cross 1 inside the band ({f[0]:g}-{f[-1]:g} Hz): no bandwidth or phase margin measured; "
                     "widen --band (or lengthen --period for lower lines)")
    outside: dict[float, list[str]] = {}
    for key, what in (("bandwidth_hz", "bandwidth"), ("gain_crossover_hz", "phase margin"), ("phase_crossover_hz", "gain margin")):
        q = getattr(m.model_margins, key) if m.model_margins is not None else None
        if q is not None and not f[0] <= q <= f[-1]:
            outside.setdefault(q, []).append(what)
    for q, whats in outside.items():
        lines.append(f"   note: the model's {' and '.join(whats)} {'is' if len(whats) == 1 else 'are'} read at {q:.4g} Hz, outside the band "
                     f"({f[0]:g}-{f[-1]:g} Hz): the measured {'one is' if len(whats) == 1 else 'ones are'} another crossing's or none; "
                     + ("lengthen --period" if q < f[0] else "widen --band"))
    for q in sorted({q for q in (getattr(m.model_margins, k, None) for k in ("bandwidth_hz", "gain_crossover_hz")) if q is not None and f[0] <= q <= f[-1]}):
        if np.count_nonzero((f >= q / 1.5) & (f <= q * 1.5)) < 3:
            lines.append(f"   note: fewer than 3 lines within a factor 1.5 of the model's crossover ({q:.4g} Hz; lines {f[1] - f[0]:g} Hz apart): "
                         "the margins interpolated there are coarse; a longer --period resolves it")
    if mg.modulus_frequency_hz is not None and mg.modulus_frequency_hz in (f[0], f[-1]):
        lines.append(f"   note: |1 + L| is smallest at the band's edge ({mg.modulus_frequency_hz:g} Hz): the modulus margin may lie outside it")
    if m.model_margins is not None and mg.modulus_margin is not None and m.model_margins.modulus_frequency_hz is not None:
        q = m.model_margins.modulus_frequency_hz
        if f[0] < q < f[-1] and min(abs(f - q)) > 0 and m.model_margins.modulus_margin < 0.5 * mg.modulus_margin:
            lines.append(f"   note: the model's |1 + L| has a sharp minimum ({m.model_margins.modulus_margin:.3g} at {q:.4g} Hz) between the lines, "
                         f"{f[1] - f[0]:g} Hz apart: a longer --period resolves it")
    picks = sorted(set(int(i) for i in np.unique(np.searchsorted(f, np.geomspace(f[0], f[-1], 12)).clip(0, len(f) - 1))))
    P, Pm = fr.responses["plant"], fr.model["plant"]
    ph, phm = phase_deg(P), phase_deg(Pm)
    with np.errstate(divide="ignore"):
        db = lambda h: 20 * np.log10(np.abs(h))  # noqa: E731
        rows = [[f"{f[i]:.4g}", f"{fr.coherence[i]:.4f}", f"{db(P)[i]:.2f}", f"{db(Pm)[i]:.2f}", f"{ph[i]:.1f}", f"{phm[i]:.1f}",
                 f"{db(fr.responses['sensitivity'])[i]:.2f}", f"{db(fr.responses['open_loop'])[i]:.2f}"] for i in picks]
    lines.append("")
    lines.append(_table(rows, ["f [Hz]", "coherence", "|P| dB", "model", "P deg", "model", "|S| dB", "|L| dB"]))
    good = fr.coherence > 0.99
    if np.any(good):
        err_db = np.max(np.abs(db(P[good]) - db(Pm[good])))
        err_deg = np.max(np.abs(np.remainder(ph[good] - phm[good] + 180, 360) - 180))
        lines.append(f"\nplant against the model where the coherence exceeds 0.99 ({int(good.sum())} of {len(f)} lines): "
                     f"within {err_db:.3g} dB and {err_deg:.3g} deg")
    else:
        lines.append("\nthe coherence exceeds 0.99 at no line: the loop is not linear at this amplitude (friction?), or noise dominates")
    return "\n".join(lines)


def coupling_summary(ms) -> str:
    """The coupling of a plant of several channels: peak |P_ij| / |P_jj| per pair, measured and the model's."""
    cp = ms.coupling
    peak, model = cp.peak, cp.model_peak
    rows = [[a, b, f"{peak[i, j]:.3g}", f"{model[i, j]:.3g}", f"{float(cp.coherence[:, i, j].min()):.3g}"]
            for j, b in enumerate(cp.joints) for i, a in enumerate(cp.joints) if i != j]
    return ("== coupling: the plant matrix P = PS S^-1 from the N experiments (the open plant); peak over the lines of |P_ij| / |P_jj|, "
            "how far joint j's command moves joint i against its own\n" + _table(rows, ["joint i", "excited j", "measured", "model", "min coherence"])
            + ("" if ms.linear else "\n   * not linear on " + ", ".join(m.joint for m in ms.channels if not m.linear)
               + " (see its caveats): the measured coupling is not the linear plant's" + _suggested_amplitudes(ms)))


def _suggested_amplitudes(ms) -> str:
    """Every joint's amplitude for a measurement of several: the friction caveat's suggestion, else what was measured with."""
    picks = [next((c.suggested_amplitude for c in m.caveats if c.cause == "friction"), None) for m in ms.channels]
    if all(q is None for q in picks):
        return ""
    return "\n   * for the friction: --amplitude " + ",".join(f"{q if q is not None else m.excitation.options.amplitude:g}" for q, m in zip(picks, ms.channels))


def _per_joint_path(path: Path, joint: str) -> Path:
    return path.with_name(f"{path.stem}_{joint}{path.suffix}")


def cmd_frf(args: argparse.Namespace) -> int:
    from ..analysis import frequency
    from .. import plant as plant_mod

    (path,) = _scenario_files([args.scenario])
    s = runner.load(path, args.set)
    _figure_path("--plot", args.plot)
    _json_path(args.json)
    if args.trace and Path(args.trace).suffix.lower() != ".csv":
        raise InputError("--trace", _shown(args.trace), "the time series is CSV: give a path ending in .csv")
    plant = plant_mod.build(s)
    several = plant.n > 1
    traces = [Path(args.trace)] if args.trace and not several else [_per_joint_path(Path(args.trace), j) for j in plant.joints] if args.trace else []
    _check_outputs(args, {"--json": [Path(args.json)] if args.json else [], "--plot": [Path(args.plot)] if args.plot else [],
                          "--trace": traces, "--rrd": [Path(args.rrd)] if args.rrd else []})
    show, clear = _simulated("frf")
    try:
        ms = _interruptible(lambda: frequency.measure_all(s, _frf_options(args, frequency.Options()), show))
    finally:
        clear()
    for j, m in enumerate(ms.channels):
        print(("" if j == 0 else "\n") + frf_summary(m, j if several else None, "N" if not several else plant.force_unit(j)), flush=True)
    if several:
        print("\n" + coupling_summary(ms), flush=True)
    with files.Outputs() as outputs:
        if args.json:
            outputs.write(Path(args.json), json.dumps(ms.to_json(), indent=2) + "\n")
        for where, m in zip(traces, ms.channels):
            outputs.write(where, m.result.trace.to_csv())
        if args.plot:
            from ..outputs import plots

            with outputs.writing(Path(args.plot)) as tmp:
                plots.save_frf(ms.channels[0] if not several else ms, tmp, staged_for=Path(args.plot))
        if args.rrd:
            from ..outputs.recording import Recorder

            # one run per excited channel: named <scenario>-<joint> beside each other in one recording
            runs = [(m.scenario if not several else m.scenario.replace(name=f"{m.name}-{m.joint}"), m.result) for m in ms.channels]
            rec = Recorder([sc for sc, _ in runs], path=outputs.stage(Path(args.rrd)), staged_for=Path(args.rrd))
            try:
                for sc, result in runs:
                    rec.stream(sc.name)(result.trace)
                    rec.finish(result if not several else dataclasses.replace(result, scenario=sc))
            except BaseException:
                rec.close(complete=False)
                raise
            rec.close()
        outputs.commit()
    for flag, what in (("json", "frf"), ("plot", "plot"), ("trace", "trace"), ("rrd", "recording")):
        if getattr(args, flag):
            print(f"{what}: " + (", ".join(_shown(str(q)) for q in traces) if flag == "trace" and several else _shown(getattr(args, flag))))
    return 0


def plant_joints(s) -> tuple[str, ...]:
    from .. import plant as plant_mod

    return plant_mod.build(s).joints


def _selection_report(sel, title: str) -> None:
    """Print one channel's shaper selection: its mode, every kind's table, the model's mode, the caveats, the verdict."""
    md = sel.mode
    where = (f"fitted to the measured FRF of the load (peak at {md.peak_hz:.4g} Hz, {sel.measurement.excitation.duration:g} s measured)"
             if md.source == "frf" else "the linearised closed loop's least damped mode (ffbench modes)")
    print(f"== shaper selection for {title}: mode {md.frequency:.6g} Hz, damping {md.damping:.4g}, {where}")
    bands = sorted(next(c for c in sel.candidates if c.worst).worst) if any(c.worst for c in sel.candidates) else []
    rows = []
    for c in sel.candidates:
        if c.impulses is None:
            rows.append([c.kind, "-", "-", *["-" for _ in bands], f"not defined here: {c.note}"])
            continue
        below = c.worst[sel.band] <= sel.threshold
        verdict = "recommended" if c.kind == sel.recommended else ("below, longer" if below and sel.recommended else "below the threshold" if below else "above the threshold")
        rows.append([c.kind, f"{c.duration:.4g}", f"{100 * c.vibration:.3g} %", *[f"{100 * c.worst[b]:.3g} %" for b in bands], verdict])
    print(_table(rows, ["shaper", "duration [s]", "at the mode", *[f"worst +-{100 * b:g} %" for b in bands], ""]))
    chosen = sel.chosen
    if sel.model_mode is not None:
        print(f"\nthe model's least damped mode: {sel.model_mode.frequency:.6g} Hz, damping {sel.model_mode.damping:.4g} (ffbench modes)"
              + ("" if sel.on_model_mode is None else f"; {'the recommended shaper' if chosen else 'the shaper it would recommend'} leaves {100 * sel.on_model_mode:.3g} % there"))
    for c in sel.caveats:
        print(f"\n* not linear ({c.cause}): {c.message}" if c.cause != "mode" else f"\n* {c.message}")
    if sel.caveats:
        amplitude = next((f"--amplitude {c.suggested_amplitude:g}, or " for c in sel.caveats if c.cause == "friction"), "")
        print(f"\nno recommendation: the fitted mode is not the linear loop's (see *): try {amplitude}--from modes")
    elif chosen is None:
        print(f"\nnone keeps the vibration below {100 * sel.threshold:g} % over +-{100 * sel.band:g} % of frequency error: "
              "allow a larger threshold or a smaller --frequency-error")
    else:
        print(f"\nrecommended: {chosen.kind}, the shortest ({chosen.duration:.4g} s longer moves) keeping the vibration below "
              f"{100 * sel.threshold:g} % over +-{100 * sel.band:g} % of frequency error (worst {100 * chosen.worst[sel.band]:.3g} %)")


def cmd_shaper(args: argparse.Namespace) -> int:
    """Exit codes: 0 a shaper recommended, 1 none keeps below the threshold or the measurement is not linear (nothing written), 2 bad input."""
    import tomli_w

    from ..analysis import selection

    (path,) = _scenario_files([args.scenario])
    s = runner.load(path, args.set)
    _figure_path("--plot", args.plot)
    _json_path(args.json)
    if args.write and Path(args.write).suffix != ".toml":
        raise InputError("--write", _shown(args.write), "the scenario is TOML: give a path ending in .toml")
    _not_the_input("--write", args.write, path)
    _check_outputs(args, {"--json": [Path(args.json)] if args.json else [], "--plot": [Path(args.plot)] if args.plot else [],
                          "--write": [Path(args.write)] if args.write else []})
    selection.check_options(args.threshold, args.frequency_error)
    options = _frf_options(args, selection.SHAPER_MEASUREMENT)
    if args.source == "frf":
        from ..analysis import frequency

        frequency.check_options(options, s.controller.rate)
    show, clear = _simulated("shaper")
    try:
        sel = _interruptible(lambda: selection.shaper_selection(s, source=args.source, threshold=args.threshold, band=args.frequency_error,
                                                                options=options, progress=show))
    finally:
        clear()
    several = bool(sel.channels)
    for i, one in enumerate(sel.channels or (sel,)):
        if i:
            print()
        _selection_report(one, s.name if not several else f"{s.name}, joint {one.joint}")
    md, chosen = sel.mode, sel.chosen
    if several:
        print(f"\n== one shaper.kind for every joint: the least damped mode's, joint {sel.joint} ({md.frequency:.6g} Hz, damping {md.damping:.4g}): "
              + (chosen.kind if chosen is not None else "none") + "; each joint its own frequency and damping"
              + ("" if not sel.without else f"; no lightly damped mode on {', '.join(sel.without)} (its own closed-loop mode, the shaper's default)"))
    with files.Outputs() as outputs:
        if args.json:
            outputs.write(Path(args.json), json.dumps(sel.to_json(), indent=2) + "\n")
        if args.plot:
            from ..outputs import plots

            with outputs.writing(Path(args.plot)) as tmp:
                plots.save_selection(sel, tmp, staged_for=Path(args.plot))
        if args.write and chosen is not None:
            data = s.to_dict()
            data["shaper"] = {**data.get("shaper", {}), "kind": chosen.kind, "frequency": round(md.frequency, 9), "damping": round(md.damping, 9)}
            if several:  # each joint its own mode: the fitted one, else its channel's closed-loop mode (ffbench modes)
                joints = plant_joints(s)
                own = {c.joint: c.mode for c in sel.channels}
                modes = [own.get(joint) or selection.mode_from_modes(s, light=False, j=j) for j, joint in enumerate(joints)]
                if any(q is None for q in modes):
                    raise InputError("--write", _shown(args.write), "joint " + ", ".join(jt for jt, q in zip(joints, modes) if q is None)
                                     + " has no oscillatory mode to shape for: write the scenario's [shaper] by hand")
                data["shaper"].update(frequency=[round(q.frequency, 9) for q in modes], damping=[round(q.damping, 9) for q in modes])
            data["name"] = Path(args.write).stem
            data["description"] = (f"{chosen.kind} shaper chosen by ffbench shaper for {s.name}: mode {md.frequency:.6g} Hz, damping {md.damping:.4g} "
                                   f"(from {md.source}); {chosen.duration:.4g} s longer moves, at most {100 * chosen.worst[sel.band]:.3g} % "
                                   f"vibration over +-{100 * sel.band:g} % frequency error.")
            data.pop("expect", None)  # the source's bounds are for the unshaped move
            outputs.write(Path(args.write), tomli_w.dumps(data))
        outputs.commit()
    for flag, what in (("json", "selection"), ("plot", "plot")):
        if getattr(args, flag):
            print(f"{what}: {_shown(getattr(args, flag))}")
    if args.write:
        print(f"scenario with the {chosen.kind} shaper: {_shown(args.write)}" if chosen is not None else f"nothing written to {_shown(args.write)}: no shaper to recommend")
    return 0 if chosen is not None else 1


def _natural(path: Path) -> list:
    """Sort key: numbers in a name compare as numbers (k1, k3, k7; error5 before error10; off20 beside off-20)."""
    import re

    return [(0, int(part), "") if part.isdigit() else (1, 0, part.strip("-")) for part in re.split(r"(\d+)", path.stem)]


def cmd_list(args: argparse.Namespace) -> int:
    import shutil
    import textwrap

    files = sorted(_scenario_files([args.dir or str(SCENARIOS_DIR)]), key=_natural)
    width = shutil.get_terminal_size((100, 24)).columns
    name_w = max(len(f.stem) for f in files)
    print(f"scenarios in {files[0].parent}" + ("" if args.dir else " (shipped: run them by name, e.g. ffbench run " + files[0].stem + ")"))
    print()
    for f in files:
        raw = read_toml(f)
        text = " ".join(str(raw.get("description", "")).split())
        body = textwrap.wrap(text, max(30, width - name_w - 2)) or [""]
        print(f"{f.stem.ljust(name_w)}  {body[0]}")
        for line in body[1:]:
            print(" " * (name_w + 2) + line)
    return 0


# -- ffbench fit: a plant from a machine's log ---------------------------------------


def cmd_fit(args: argparse.Namespace) -> int:
    import tomli_w

    from ..analysis import fit as fit_mod
    from ..scenario import from_dict

    mjcf = args.plant not in fit_mod.PLANTS
    if mjcf and not args.plant.endswith(".xml"):
        raise InputError("--plant", args.plant, f"not a plant ffbench fits: one of {', '.join(fit_mod.PLANTS)}, or an MJCF file (.xml) with --param")
    if args.param and not mjcf:
        raise InputError("--param", args.param[0], f"is for an MJCF plant; {args.plant} fits its own parameters ({', '.join(fit_mod.PLANTS[args.plant][2])})")
    if mjcf and not Path(args.plant).is_file():
        raise InputError("--plant", args.plant, "no such MJCF file")
    if args.write and Path(args.write).suffix != ".toml":
        raise InputError("--write", _shown(args.write), "the fitted scenario is TOML: give a path ending in .toml")
    if args.plot:
        _figure_path("--plot", args.plot)
    _json_path(args.json)
    if args.max_delay < 0:
        raise InputError("--max-delay", str(args.max_delay), "must be >= 0 ticks")
    if not args.window > 0:
        raise InputError("--window", str(args.window), "must be > 0 s")
    joints = fit_mod.mjcf_joints(args.plant) if mjcf else ((), ())  # a model of several joints: force_<joint>, position_<joint>
    log = fit_mod.read_log(args.log, *joints)
    validate = fit_mod.read_log(args.validate, *joints) if args.validate else None
    if validate is not None and abs(validate.rate - log.rate) > 1e-6 * log.rate:
        raise InputError(args.validate, "t", f"sampled at {validate.rate:g} Hz, the fitted log at {log.rate:g} Hz")
    rrd = None if args.no_rrd else Path(args.rrd or Path("runs") / f"{Path(args.log).stem}-fit.rrd")
    model = Path(args.write).with_suffix(".xml") if mjcf and args.write else None  # the fitted MJCF, beside its scenario
    if model is not None and model.resolve() == Path(args.plant).resolve():
        raise InputError("--write", _shown(args.write), f"its fitted model {_shown(model)} would replace the MJCF being fitted: give the scenario another name")
    outputs = {"--write": [Path(args.write)] + ([model] if model else []) if args.write else [], "--json": [Path(args.json)] if args.json else [],
               "--plot": [Path(args.plot)] if args.plot else [], "--rrd": [rrd] if rrd else []}
    _check_outputs(args, outputs)
    result = fit_mod.fit(log, args.plant, validate=validate, max_delay=args.max_delay, window=args.window, params=args.param)
    unit = result.unit
    print(f"== fit of {args.plant} to {_shown(args.log)}: {log.n} ticks at {log.rate:g} Hz, {result.windows} windows of {args.window:g} s, "
          f"rms residual {result.rms:.3g} {unit}, {result.seconds:.1f} s")
    rows = []
    for name, p in result.parameters.items():
        rows.append([name, f"{p.value:.6g}", f"{p.low:.6g} .. {p.high:.6g}" if p.determined else "-",
                     "" if p.determined else "NOT DETERMINED by this log (interval wider than the value): more excitation"])
    print(_table(rows, ["parameter", "value", "95 % interval", ""]))
    print(f"\ndelay: {result.delay_ticks} ticks ({result.delay:.6g} s); output-error cost per candidate (ticks: cost):")
    print("  " + ", ".join(f"{k}: {c:.4g}" + (" <- least" if k == result.delay_ticks else "") for k, c in result.costs.items()))
    print(f"\nvalidation ({'on ' + _shown(args.validate) if args.validate else 'on the last quarter of the log, not used in the fit'}): "
          + "; ".join(f"{n} {o['fit_percent']:.2f} % fit, max error {o['max_error']:.3g} {o['unit']}" for n, o in result.outputs.items()))
    if args.json:
        write_atomic(Path(args.json), json.dumps(json_safe(result.to_json()), indent=2) + "\n")
        print(f"fit: {_shown(args.json)}")
    if args.plot:
        fit_mod.figure(result, Path(args.plot))
        print(f"figure: {_shown(args.plot)}")
    if rrd:
        fit_mod.record(result, rrd)
        print(f"recording: {_shown(rrd)}")
    if args.write:
        from .. import plant as plant_mod

        xml, fitted = fit_mod.fitted_mjcf(args.plant, args.param, result.values, log.rate) if model else (None, None)
        data = fit_mod.scenario_dict(result, log, Path(args.write).stem, args.plant if mjcf else args.log, model=(model.name, fitted) if model else None)
        from_dict(data, source=str(args.write), default_name=data["name"])  # what is written must load
        if model is not None:
            write_atomic(model, xml)
            print(f"fitted model: {_shown(model)} ({Path(args.plant).name} with the fitted values)")
        plant_mod.build(from_dict(data, source=str(args.write), default_name=data["name"]))  # and build
        write_atomic(Path(args.write), tomli_w.dumps(data))
        print(f"fitted scenario: {_shown(args.write)}" + ("" if "sweep" in data else
              "; no [sweep]: a sweep varies a lumped plant's keys, not an MJCF's attributes (the intervals are in --json)" if mjcf else ""))
    return 0


def cmd_experiment(args: argparse.Namespace) -> int:
    from ..analysis import experiment

    (path,) = _scenario_files([args.scenario])
    s = runner.load(path, args.set)
    if not args.duration > 0:
        raise InputError("--duration", str(args.duration), "must be > 0 s")
    if args.amplitude is not None and not args.amplitude > 0:
        raise InputError("--amplitude", str(args.amplitude), "must be > 0")
    _not_the_input("--out", args.out, path)
    _check_outputs(args, {"--out": [Path(args.out)]})
    t, sp, u, keys = experiment.plan(s, args.duration, args.amplitude, args.seed)
    write_atomic(Path(args.out), experiment.csv_text(t, sp, u, keys))
    print(f"identification experiment for {s.name}: {args.duration:g} s at {s.controller.rate:g} Hz, a move back and forth "
          f"({keys['move_period']} period) plus a multisine of {keys['excitation_rms']} rms over {keys['band']}: {_shown(args.out)}")
    log = "force_<joint> and position_<joint> for each joint" if "joints" in keys else "force, position (and position_b)"
    print(f"play the setpoint, add the excitation to the controller's force, and log t, {log}; then ffbench fit LOG.csv")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="ffbench", description="A MuJoCo physics testbench for feedforward motion control.")
    parser.add_argument("--version", action="version", version=f"ffbench {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    set_help = "override a scenario key, TOML value syntax (e.g. controller.kp=200); repeatable"

    p = sub.add_parser("run", help="run scenarios and print their metrics")
    p.add_argument("scenarios", nargs="+", metavar="SCENARIO", help="scenario files (.toml), directories, or names of shipped scenarios")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=set_help)
    p.add_argument("--traceback", action="store_true", help="when your own controller or feedforward fails, print its traceback too")
    p.add_argument("--converge", action="store_true", help="also run each scenario at a ten times finer physics step, and with a tighter friction solver, and report each metric's change (its numerical error)")
    p.add_argument("--json", metavar="PATH", help="write name, resolved scenario, metrics, divergence as JSON")
    p.add_argument("--trace", metavar="PATH", help="write the time series as CSV (a directory for several scenarios)")
    p.add_argument("--plot", metavar="PATH.png", help="write a figure: position, error with its bound, forces (several scenarios: overlaid)")
    rec = p.add_argument_group("rerun recording")
    rec.add_argument("--rrd", metavar="PATH", help="where to save the recording (default runs/<name>.rrd)")
    rec.add_argument("--no-rrd", action="store_true", help="do not save a recording")
    rec.add_argument("--spawn", action="store_true", help="open a rerun viewer and stream to it while simulating")
    rec.add_argument("--connect", metavar="URL", help="stream to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy")
    rec.add_argument("--serve", action="store_true", help="serve a web viewer (for a machine without a screen); prints its URL, serves until Ctrl-C")
    rec.add_argument("--grpc-port", type=int, default=9876, help="port of the gRPC server for --serve / --spawn (default 9876)")
    rec.add_argument("--web-port", type=int, default=9090, help="port of the web viewer for --serve (default 9090)")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("check", help="run scenarios and compare their metrics with [expect]; exit 1 on a failure")
    p.add_argument("paths", nargs="*", metavar="SCENARIO|DIR", help="default: the shipped scenarios/")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=set_help)
    p.add_argument("-q", "--quiet", action="store_true", help="no notes about scenarios without bounds")
    p.set_defaults(func=cmd_check)

    p = sub.add_parser("modes", help="natural frequencies of the plant and the poles of the sampled closed loop")
    p.add_argument("scenario", metavar="SCENARIO")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=set_help)
    p.add_argument("--json", metavar="PATH", help="write the modes and poles as JSON")
    p.set_defaults(func=cmd_modes)

    p = sub.add_parser("tune", help="identify the feedforward gains by the course notes' tuning experiment and score them")
    p.add_argument("scenario", metavar="SCENARIO")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=set_help)
    p.add_argument("--write", metavar="PATH.toml", help="write the scenario with the tuned gains, if reliable (default: print the [feedforward] section)")
    p.add_argument("--runs", type=int, default=10, help="at most this many runs per method (default 10; at least 1)")
    p.add_argument("--json", metavar="PATH", help="write the gains, errors and verdict as JSON (several joints: keys <base>_<joint>)")
    p.set_defaults(func=cmd_tune)

    p = sub.add_parser("learn", help="iterative learning control on the scenario's move; fits the learned force on the feedforward basis")
    p.add_argument("scenario", metavar="SCENARIO")
    p.add_argument("--trials", type=int, default=10, help="at most this many trials (default 10)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=set_help)
    p.add_argument("--method", choices=("norm-optimal", "inverse", "lq"), default="norm-optimal",
                   help="the learning operator, designed on the loop's exact lifted model: norm-optimal (default), inverse (the lifted inverse), "
                        "lq (L = P^-1 + C with a Q filter)")
    p.add_argument("--weight", type=float, metavar="W", help="norm-optimal's input weight over ||J||^2 (default 1e-06; raised where the model-error range needs it)")
    p.add_argument("--gain", type=float, default=1.0, help="learning gain alpha (default 1)")
    p.add_argument("--lead", type=int, metavar="SAMPLES", help="no model: L = gain times the error this many samples ahead (with the Q filter)")
    p.add_argument("--cutoff", type=float, metavar="HZ", help="Q filter cut-off (default: none for norm-optimal and inverse; a twentieth of the control rate for lq and --lead)")
    p.add_argument("--model-error", type=float, metavar="E", help="relative error of the model the learner is designed on, and the range it must tolerate "
                                                     "(default: the scenario's feedforward.model_error)")
    p.add_argument("--rrd", metavar="PATH", help="recording of the trials (default runs/<name>-learn.rrd)")
    p.add_argument("--no-rrd", action="store_true", help="do not record")
    p.add_argument("--json", metavar="PATH", help="write the settings, the predicted contraction, the trials' rms and max errors with the measured and "
                                                  "predicted ratio, the state, the best trial, the fitted gains and the fit's rms as JSON")
    p.add_argument("--plot", metavar="PATH.png", help="write a figure: the error per trial (log axis), the measured and predicted ratio per trial, "
                                                      "the first and the best trial's errors, the learned force against the plant's exact inverse")
    p.add_argument("--write", metavar="PATH.toml", help="write the scenario with the gains fitted on the best trial (a converged or stalled learn)")
    p.set_defaults(func=cmd_learn)

    p = sub.add_parser("sweep", help="grids and Monte Carlo over tolerances and gains: percentiles and an error budget")
    p.add_argument("scenario", metavar="SCENARIO")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=set_help)
    p.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2,...", help="a grid axis (the cartesian product of all); repeatable")
    p.add_argument("--vary", action="append", default=[], metavar="KEY=WIDTH", help="a Monte Carlo source: 5%% (uniform), normal:2%%, or absolute widths; repeatable")
    p.add_argument("--samples", type=int, help="Monte Carlo draws per grid point (default: [sweep] samples, 100)")
    p.add_argument("--seed", type=int, help="the sweep's seed (default: [sweep] seed, 0)")
    p.add_argument("--out", metavar="DIR", help="write samples.csv, summary.json, plots and worst.rrd here")
    p.add_argument("--workers", type=int, help="processes (default: all cores)")
    p.add_argument("--executor", choices=("local", "ray"), default="local", help="local process pool (default) or a Ray cluster")
    p.add_argument("--address", help="Ray: the cluster's address (default: start a local Ray)")
    p.add_argument("--resume", action="store_true", help="continue an interrupted sweep from the samples in --out")
    p.add_argument("--worst", type=int, default=3, help="record the traces of the N worst samples to DIR/worst.rrd (default 3; 0: none)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_sweep)

    def measurement_flags(p, defaults: str) -> None:
        g = p.add_argument_group(f"the measurement (defaults: {defaults})")
        g.add_argument("--excitation", choices=("multisine", "noise", "sweep"), help="periodic multisine with random phases (default), band-limited noise, or a periodic logarithmic sweep")
        g.add_argument("--band", metavar="LOW,HIGH", help="excited band [Hz], up to the Nyquist frequency (default 1 / period to a quarter of the control rate)")
        g.add_argument("--amplitude", metavar="RMS[,RMS...]", help="RMS of the excitation force [N, or N m for a rotary joint] (default 1); one per joint separated by commas on a plant of several")
        g.add_argument("--period", type=float, help="period of the excitation [s], a whole number of ticks: the lines are 1 / period apart")
        g.add_argument("--periods", type=int, help="measured periods per realisation, at least 2")
        g.add_argument("--realisations", type=int, help="multisine: sets of random phases, each after its own transient (the coherence sees nonlinearity across them)")
        g.add_argument("--seed", type=int, help="seed of the random phases or noise (default 0)")
        g.add_argument("--transient", type=int, metavar="PERIODS", help="periods discarded per realisation (default: until the slowest closed-loop pole decays to 1e-6)")
        g.add_argument("--move", action="store_true", help="measure on the scenario's move instead of at rest")

    p = sub.add_parser("frf", help="measure the loop's frequency responses (P, S, PS, T, L) and margins, beside the exact sampled model")
    p.add_argument("scenario", metavar="SCENARIO")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=set_help)
    measurement_flags(p, "multisine, 1 N rms, period 2 s, 4 periods x 2 realisations: 20 s for a fast loop")
    p.add_argument("--json", metavar="PATH", help="write frf.frequency_hz, each FRF's magnitude_db and phase_deg (and under frf.model), frf.coherence, margins, model_margins, linear and caveats")
    p.add_argument("--plot", metavar="PATH.png", help="write Bode diagrams (measured and model), the coherence and the Nyquist plot of L with the modulus-margin circle")
    p.add_argument("--trace", metavar="PATH.csv", help="write the measurement's time series as CSV (with force_excitation)")
    p.add_argument("--rrd", metavar="PATH", help="write a rerun recording of the measurement's run")
    p.set_defaults(func=cmd_frf)

    p = sub.add_parser("shaper", help="shaper selection (as Klipper's calibrate_shaper): the mode from the measured FRF, every shaper's duration and vibration")
    p.add_argument("scenario", metavar="SCENARIO")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=set_help)
    p.add_argument("--from", dest="source", choices=("frf", "modes"), default="frf", help="the mode: fitted to the measured FRF (default) or the linearised closed loop's least damped")
    p.add_argument("--threshold", type=float, default=0.05, help="vibration allowed, a fraction of an unshaped move's (default 0.05)")
    p.add_argument("--frequency-error", type=float, default=0.1, help="the recommended shaper keeps below the threshold over the mode's frequency +- this fraction (default 0.1)")
    measurement_flags(p, "multisine, 1 N rms, period 20 s, 2 periods, 1 realisation")
    p.add_argument("--json", metavar="PATH", help="write the mode, every kind's duration, vibrations and impulses, the recommendation, linear and caveats")
    p.add_argument("--plot", metavar="PATH.png", help="write the vibration of every kind against the mode's frequency")
    p.add_argument("--write", metavar="PATH.toml", help="write the scenario with the recommended shaper")
    p.set_defaults(func=cmd_shaper)

    p = sub.add_parser("fit", help="fit a plant to a machine's log (force and encoders): parameters with 95 % intervals, the delay, validation % fit")
    p.add_argument("log", metavar="LOG.csv", help="columns t, force, position, optionally position_b and setpoint; '# key = value' lines (rate, units, kp, kv)")
    p.add_argument("--plant", default="sliding_mass", help="sliding_mass (default), hinge, two_mass, two_inertia, or an MJCF file (with --param; several joints: log force_<joint>, position_<joint>)")
    p.add_argument("--param", action="append", default=[], metavar="ELEMENT.ATTRIBUTE", help="an MJCF's parameter to fit: BODY.mass, JOINT.damping, JOINT.frictionloss, JOINT.armature; repeatable")
    p.add_argument("--validate", metavar="LOG2.csv", help="validate on this log (default: the last quarter of LOG, left out of the fit)")
    p.add_argument("--max-delay", type=int, default=10, help="delay candidates 0 .. this many ticks (default 10)")
    p.add_argument("--window", type=float, default=0.2, help="shooting window [s] (default 0.2)")
    p.add_argument("--json", metavar="PATH", help="write parameters {name: {value, low, high, determined}}, delay {value, ticks, cost}, fit_percent, max_error")
    p.add_argument("--write", metavar="PATH.toml", help="write a scenario on the fitted plant whose [sweep] varies each parameter over its interval")
    p.add_argument("--plot", metavar="PATH.png", help="write a figure: measured and simulated positions, residuals")
    p.add_argument("--rrd", metavar="PATH", help="the recording of the validation (default runs/<log>-fit.rrd)")
    p.add_argument("--no-rrd", action="store_true", help="do not record")
    p.set_defaults(func=cmd_fit)

    p = sub.add_parser("experiment", help="write the identification experiment for ffbench fit: a move plus a multisine on the force, as a CSV to play")
    p.add_argument("scenario", metavar="SCENARIO")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=set_help)
    p.add_argument("--out", required=True, metavar="PLAN.csv", help="the plan: columns t, setpoint, excitation")
    p.add_argument("--duration", type=float, default=20.0, help="length of the experiment [s] (default 20)")
    p.add_argument("--amplitude", type=float, help="rms of the excitation force [N or N m] (default: twice the Coulomb level or mass times the move's acceleration)")
    p.add_argument("--seed", type=int, default=0, help="seed of the multisine's phases")
    p.set_defaults(func=cmd_experiment)

    p = sub.add_parser("list", help="list the shipped scenarios with their descriptions")
    p.add_argument("--dir", help="another directory of scenarios")
    p.set_defaults(func=cmd_list)
    return parser


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread so that every ``finally`` runs (temporary files removed, rows kept)."""


_TERMINATED = False
#: Ctrl-C or SIGTERM arrived during this command. The loop stops a run at the interrupt and keeps
#: what ran (`Trace.interrupted_at`); a command that runs several (tune, learn, check) reads this
#: to know that what it computed from them is not a finished result.
_SIGNALLED = False


def _on_sigterm(signum, frame) -> None:
    global _TERMINATED, _SIGNALLED
    _TERMINATED = _SIGNALLED = True
    raise Terminated()


def _on_sigint(signum, frame) -> None:
    global _SIGNALLED
    _SIGNALLED = True
    raise KeyboardInterrupt()


def _interrupt_code() -> int:
    """The exit code of an interrupted command: 143 for SIGTERM, 130 for Ctrl-C (or a law that raised KeyboardInterrupt)."""
    return 143 if _TERMINATED else 130


def _interrupted_line(what: str) -> str:
    return f"ffbench: {'terminated' if _TERMINATED else 'interrupted'}: {what}"


def main(argv: Sequence[str] | None = None) -> int:
    import signal

    from .. import files

    global _TERMINATED, _SIGNALLED
    _TERMINATED = _SIGNALLED = False
    previous = signal.signal(signal.SIGTERM, _on_sigterm)
    previous_int = signal.getsignal(signal.SIGINT)
    if previous_int is signal.default_int_handler:
        signal.signal(signal.SIGINT, _on_sigint)
    args = None
    try:
        args = build_parser().parse_args(argv)
        _TYPED.clear()
        _absolute_outputs(args)  # before any user code runs: a law that changes the working folder moves no output
        try:
            return args.func(args)
        except SystemExit as exc:  # only user code calls sys.exit() inside a command: its failure, never a pass
            code = "" if exc.code is None else repr(exc.code)
            print(f"ffbench: error: your code (controller.law, feedforward.function) called sys.exit({code}) while ffbench ran it: "
                  "the command did not finish", file=sys.stderr)
            return 1
    except InputError as exc:
        print(f"ffbench: error: {_as_typed(str(exc))}", file=sys.stderr)
        return 2
    except UserCodeError as exc:  # the user's own code failed: one line, theirs; the traceback if asked for
        if getattr(args, "traceback", False) and exc.original is not None:
            print(exc.formatted_traceback(), file=sys.stderr, end="")
        print(f"ffbench: error: {_as_typed(str(exc))}", file=sys.stderr)
        return 1
    except BrokenPipeError:  # output piped into e.g. `head`, which has what it wanted
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except OSError as exc:
        where = f"{_shown(exc.filename)}: " if exc.filename else ""
        print(f"ffbench: error: {where}cannot write: {exc.strerror or exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # last: a sweep's sample that could not run
        if type(exc).__name__ != "SampleError" or type(exc).__module__ != "ffbench.sweeps":
            raise
        print(f"ffbench: error: {_as_typed(str(exc))}", file=sys.stderr)  # a sweep's sample could not run (not bad input)
        return 3
    except KeyboardInterrupt as exc:
        term = isinstance(exc, Terminated) or _TERMINATED
        print("ffbench: terminated" if term else "ffbench: interrupted", file=sys.stderr)
        return 143 if term else 130
    finally:
        files.cleanup()
        signal.signal(signal.SIGTERM, previous)
        if previous_int is signal.default_int_handler:
            signal.signal(signal.SIGINT, previous_int)


if __name__ == "__main__":
    sys.exit(main())
