"""`ffbench modes`: the closed loop's modes, linearised by MuJoCo."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ..errors import InputError
from ..files import json_safe, write_atomic

from .common import _load, _check_outputs, _delays, _g, _json_path, _scenario_files, _shown, _table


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
