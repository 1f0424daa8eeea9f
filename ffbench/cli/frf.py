"""`ffbench frf` and `ffbench shaper`: measured frequency responses, margins and caveats, and the shaper selection."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

from .. import files
from ..errors import InputError

from .common import _load, _check_outputs, _figure_path, _fmt, _interruptible, _json_path, _not_the_input, _scenario_files, _shown, _simulated, _table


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
