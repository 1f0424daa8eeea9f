"""`ffbench tune`: the tuning experiment's report, TOML section and JSON, on one joint or per joint."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from ..errors import InputError
from ..files import json_safe, write_atomic

from .common import _load, _check_outputs, _interrupt_code, _interrupted_line, _json_path, _not_the_input, _scenario_files, _shown, _table, _units, _unless_interrupted, runner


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
