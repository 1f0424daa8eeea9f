"""The cost of a frequency-response measurement (ffbench frf) against a plain run of the same length.

The measurement: the default, 20 s simulated of the frf demo loop (frf-pd-delay: a sliding mass, PD at
1 kHz, 2 ms delay; a multisine, 4 periods of 2 s x 2 realisations with one transient period each),
estimated on 500 lines with the model beside it and the margins of both. The baseline: `ffbench.run`
of the same scenario for the same 20 s at rest (plant build, plan, loop, trace, metrics). Both in one
process, medians of N interleaved repeats; then the whole command, `ffbench frf` in a fresh process
(interpreter, imports and all), as a user meets it.

    python benchmarks/bench_frf.py [--repeats 5]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

import ffbench
from ffbench.analysis import frequency

SCENARIO = Path(__file__).resolve().parent.parent / "scenarios" / "frf-pd-delay.toml"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()

    s = ffbench.load(SCENARIO)
    m = ffbench.frf(s)  # warm up (imports, scipy)
    duration = m.excitation.duration
    plain = ffbench.load(SCENARIO, [f"duration={(m.excitation.ticks - 1) / s.controller.rate!r}", "trajectory.distance=0"])
    assert len(ffbench.run(plain).trace) == m.excitation.ticks
    runs, measures = [], []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        ffbench.run(plain)
        runs.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        ffbench.frf(s)
        measures.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "ffbench", "frf", str(SCENARIO)], capture_output=True, text=True)
    command = time.perf_counter() - t0
    assert proc.returncode == 0, proc.stderr
    t_run, t_frf = float(np.median(runs)), float(np.median(measures))
    print(f"measurement          {duration:g} s simulated, {m.excitation.ticks} ticks, {len(m.frf.frequency_hz)} lines ({m.excitation.options.kind})")
    print(f"plain ffbench.run    {t_run:.3f} s  (the same {duration:g} s at rest, no excitation)")
    print(f"ffbench.frf          {t_frf:.3f} s  = {t_frf / t_run:.2f} x the plain run (estimation, model FRFs, margins: {t_frf - t_run:.3f} s)")
    print(f"ffbench frf command  {command:.3f} s  (a fresh process: interpreter and imports included)")


if __name__ == "__main__":
    main()
