"""The run commands: run, check, list, sweep."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

from .. import files
from ..errors import InputError
from ..sim.usercode import UserCodeError
if TYPE_CHECKING:
    from ..results.checks import Check
from ..files import json_safe
from ..scenario import Scenario, read_toml

from .common import LONG_RUN_STEPS, SCENARIOS_DIR, SIGNAL, Terminated, _absolute, _as_typed, _check_outputs, _fmt, _interrupt_code, _interrupted_line, _load, _load_all, _scenario_files, _shown, _simulated, _size, _table, _units, runner, summary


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
        return 143 if SIGNAL.terminated else 130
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
        if cut is not None or SIGNAL.signalled:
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


def cmd_sweep(args: argparse.Namespace) -> int:
    """Exit codes: 0 done, 1 an [expect] bound failed, 2 bad input, 3 a sample failed to run, 130/143 Ctrl-C/SIGTERM."""
    from .. import sweeps as sweep

    (path,) = _scenario_files([args.scenario])
    s = _load(path, args.set)
    if args.workers is not None and args.workers < 1:
        raise InputError("--workers", str(args.workers), "must be at least 1")
    if args.worst < 0:
        raise InputError("--worst", str(args.worst), "must be >= 0")
    if args.resume and not args.out:
        raise InputError("--resume", "", "needs --out DIR, where the finished samples are")
    if args.out and Path(args.out).exists() and not Path(args.out).is_dir():
        raise InputError("--out", _shown(args.out), "is a file, not a folder: the sweep writes its samples into a folder (a new or an existing one)")
    if args.address is not None and args.executor != "ray":
        raise InputError("--address", args.address, "is the Ray cluster's address: give it with --executor ray")
    if args.executor == "ray":
        from ..sweeps.executors import check_address

        check_address(args.address)  # before planning: ray.init retries a dead address for minutes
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
        term = isinstance(exc, Terminated) or SIGNAL.terminated  # the loop may have turned SIGTERM's Terminated into a cut run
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
