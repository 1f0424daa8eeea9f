"""The analysis commands: modes, tune, learn, frf, shaper."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from pathlib import Path

from .. import files
from ..errors import InputError
from ..files import json_safe, write_atomic

from .common import _absolute, _check_outputs, _delays, _load, _figure_path, _fmt, _g, _interrupt_code, _interrupted_line, _interruptible, _json_path, _not_the_input, _scenario_files, _shown, _simulated, _size, _table, _units, _unless_interrupted, runner


def cmd_modes(args: argparse.Namespace) -> int:
    from ..plant import linear
    from .. import plant as plant_mod

    (path,) = _scenario_files([args.scenario])
    s = _load(path, args.set)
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
    s = _load(path, args.set)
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
    s = _load(path, args.set)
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
    s = _load(path, args.set)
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
