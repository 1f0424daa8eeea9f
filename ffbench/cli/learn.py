"""`ffbench learn`: iterative learning control, its table of trials, outputs and figure."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from ..errors import InputError
from ..files import write_atomic

from .common import _load, _absolute, _check_outputs, _interrupt_code, _interrupted_line, _json_path, _not_the_input, _scenario_files, _shown, _size, _units, _unless_interrupted


def cmd_learn(args: argparse.Namespace) -> int:
    """Exit codes: 0 converged, stalled or stopped, 1 diverged, 2 bad input."""
    import tomli_w

    from ..analysis import learning as learn_mod
    (path,) = _scenario_files([args.scenario])
    s = _load(path, args.set)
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
            if not item.used:
                print(f"model kept: re-identified from trial {item.trial}, the fit replays the trial's last quarter with {item.fit_percent:.3g} % fit "
                      f"against the model's {item.old_fit_percent:.3g} % ({item.seconds:.1f} s): {changed}")
                return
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
        print(f"no gains fitted: {result.unfitted}")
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
