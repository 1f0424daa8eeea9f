"""Your machine: experiment (what to play) and fit (a plant from its log)."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from ..errors import InputError, check_seed, check_span
from ..files import json_safe, write_atomic

from .common import _check_outputs, _figure_path, _load, _reads, _json_path, _not_the_input, _scenario_files, _shown, _table


def cmd_fit(args: argparse.Namespace) -> int:
    import tomli_w

    from ..analysis import fit as fit_mod
    from ..scenario import from_dict

    mjcf = args.plant not in fit_mod.PLANTS
    if mjcf and not args.plant.endswith(".xml"):
        raise InputError("--plant", args.plant, f"not a plant ffbench fits: one of {', '.join(fit_mod.PLANTS)}, or an MJCF file (.xml) with --param")
    if args.param and not mjcf:
        raise InputError("--param", args.param[0], f"is for an MJCF plant; {args.plant} fits its own parameters ({', '.join(fit_mod.PLANTS[args.plant][2])})")
    twice = next((p for i, p in enumerate(args.param or []) if p in args.param[:i]), None)
    if twice is not None:
        raise InputError("--param", twice, "given twice: fit each parameter once")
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
    for path, what in ((args.log, "the log being fitted"), (args.validate, "the validation log"), (args.plant if mjcf else None, "the MJCF being fitted")):
        if path:
            _reads(path, what)
    log = fit_mod.read_log(args.log, *joints)
    validate = fit_mod.read_log(args.validate, *joints) if args.validate else None
    for read in (log, validate):
        if read is not None and (unknown := fit_mod.unknown_keys(read)):
            print(f"note: {_shown(read.path)}: {'key' if len(unknown) == 1 else 'keys'} {', '.join(unknown)} ignored: the fit reads "
                  f"{', '.join(fit_mod.LOG_KEYS[:4])} (a typo?)", file=sys.stderr)
    if validate is not None and abs(validate.rate - log.rate) > 1e-6 * log.rate:
        raise InputError(args.validate, "t", f"sampled at {validate.rate:g} Hz, the fitted log at {log.rate:g} Hz")
    rrd = None if args.no_rrd else Path(args.rrd or Path("runs") / f"{Path(args.log).stem}-fit.rrd")
    model = Path(args.write).with_suffix(".xml") if mjcf and args.write else None  # the fitted MJCF, beside its scenario
    if model is not None and model.resolve() == Path(args.plant).resolve():
        raise InputError("--write", _shown(args.write), f"its fitted model {_shown(model)} would replace the MJCF being fitted: give the scenario another name")
    outputs = {"--write": [Path(args.write)] + ([model] if model else []) if args.write else [], "--json": [Path(args.json)] if args.json else [],
               "--plot": [Path(args.plot)] if args.plot else [], "--rrd": [rrd] if rrd else []}
    _check_outputs(args, outputs)
    result = fit_mod.fit(log, args.plant, validate=validate, max_delay=args.max_delay, window=args.window, params=args.param,
                         progress=lambda line: print(f"fit: {line}", file=sys.stderr, flush=True))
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
    s = _load(path, args.set)
    check_span("--duration", args.duration, s.controller.rate, "the experiment")
    if args.amplitude is not None and not (math.isfinite(args.amplitude) and args.amplitude > 0):
        raise InputError("--amplitude", str(args.amplitude), "must be finite and > 0")
    check_seed("--seed", args.seed)
    if Path(args.out).suffix.lower() != ".csv":  # --out ../README.md replaced the README with the plan
        raise InputError("--out", _shown(args.out), "the plan is CSV: give a path ending in .csv")
    _not_the_input("--out", args.out, path)
    _check_outputs(args, {"--out": [Path(args.out)]})
    t, sp, u, keys = experiment.plan(s, args.duration, args.amplitude, args.seed)
    write_atomic(Path(args.out), experiment.csv_text(t, sp, u, keys))
    print(f"identification experiment for {s.name}: {args.duration:g} s at {s.controller.rate:g} Hz, a move back and forth "
          f"({keys['move_period']} period) plus a multisine of {keys['excitation_rms']} rms over {keys['band']}: {_shown(args.out)}")
    log = "force_<joint> and position_<joint> for each joint" if "joints" in keys else "force, position (and position_b)"
    print(f"play the setpoint, add the excitation to the controller's force, and log t, {log}; then ffbench fit LOG.csv")
    return 0
