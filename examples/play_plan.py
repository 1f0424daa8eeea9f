"""Play an `ffbench experiment` plan on ffbench's own plant and write the log `ffbench fit` reads: a machine to try
the fit on before you have one (docs/fit.md).

    ffbench experiment notes-friction-no-ff --out plan.csv
    python examples/play_plan.py notes-friction-no-ff plan.csv log.csv
    ffbench fit log.csv --plant sliding_mass --json fit.json --plot fit.png

The plant is the scenario's, with the friction model the fit identifies with (`physics.friction = "stiff"`: a log
made with the default soft friction is fitted with a few per cent of bias in viscous and Coulomb). The log holds
what a machine's controller would log: the commanded force (excitation included, before the delay) and the
encoder, at every control tick.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np

import ffbench


def play(scenario: str, plan: Path, log: Path) -> ffbench.Result:
    lines = plan.read_text().splitlines()
    keys = dict(line[1:].split("=", 1) for line in lines if line.startswith("#") and "=" in line)
    keys = {k.strip(): v.strip() for k, v in keys.items()}
    if "rate" not in keys or "joints" in keys:
        sys.exit(f"{plan}: not a one-joint plan written by ffbench experiment")
    t, setpoint, excitation = np.loadtxt(plan, delimiter=",", comments="#", skiprows=len(keys) + 1, unpack=True)
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "setpoint.csv"
        np.savetxt(path, np.column_stack([t, setpoint]), delimiter=",", header="t,position", comments="", fmt="%.17g")
        period = float(np.median(np.diff(t)))
        s = ffbench.load(scenario).with_overrides({"duration": float(t[-1]) + period},
                                                  trajectory={"kind": "file", "path": str(path)}, physics={"friction": "stiff"})
        if abs(s.controller.rate * period - 1) > 1e-6:
            sys.exit(f"{plan}: planned at {1 / period:g} Hz, but {scenario} runs at {s.controller.rate:g} Hz")
        result = ffbench.run(s, excitation=np.pad(excitation, (0, max(0, s.n_ticks - len(excitation))))[: s.n_ticks])
    tr = result.trace
    header = f"# rate = {s.controller.rate:g}\n# units = {keys['units']}\nt,force,position"
    np.savetxt(log, np.column_stack([tr["t"], tr["force_command"], tr["sensor_position"]]), delimiter=",", header=header,
               comments="", fmt="%.12g")
    return result


if __name__ == "__main__":
    if len(sys.argv) != 4:
        sys.exit("usage: python examples/play_plan.py SCENARIO PLAN.csv LOG.csv")
    r = play(sys.argv[1], Path(sys.argv[2]), Path(sys.argv[3]))
    print(f"played {sys.argv[2]} on {sys.argv[1]}'s plant ({len(r.trace.t)} ticks): {sys.argv[3]}")
