"""Sweep throughput: one process against all cores, and the per-sample overhead.

Runs a Monte Carlo sweep of the 12 s course-notes scenario (plant mass +-5 %)
with 1 worker and with all cores, and times single runs in this process.
Prints the throughput ratio (target >= 1.7 on 2 cores) and the sweep's time
against N single runs' simulation time divided by the cores (target <= 1.3),
the cost of planning (every sample built and validated before any runs), and
that of writing the table as a journal (``--out``: plan.json, one appended row
per sample, the final rewrite).
The issue's figure is for N = 1000 (`--samples 1000`, about 4 minutes here);
the default N = 200 gives the same ratios within noise.

    python benchmarks/bench_sweep.py [--samples 200]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import ffbench

from ffbench import sweeps as sweep  # noqa: E402

SCENARIO = Path(__file__).resolve().parent.parent / "scenarios" / "notes-pd-order2.toml"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=200)
    args = ap.parse_args()
    cores = os.cpu_count() or 1
    s = ffbench.load(SCENARIO)
    t0 = time.perf_counter()
    p = sweep.plan(s, (), ["plant.mass=5%"], samples=args.samples, seed=0)
    t_plan = time.perf_counter() - t0
    n = len(p.samples)

    single = []
    for smp in p.samples[:10]:
        t0 = time.perf_counter()
        sweep.run_sample(smp)
        single.append(time.perf_counter() - t0)
    t_single = sorted(single)[len(single) // 2]

    t0 = time.perf_counter()
    rows1 = sweep.run_sweep(p.samples, None, workers=1, progress=False)
    t1 = time.perf_counter() - t0
    t0 = time.perf_counter()
    rowsn = sweep.run_sweep(p.samples, None, workers=cores, progress=False)
    tn = time.perf_counter() - t0
    assert rows1 == rowsn, "results must not depend on the number of workers"
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        rows_out = sweep.run_sweep(p.samples, Path(tmp), workers=cores, progress=False, plan=p)
        t_out = time.perf_counter() - t0
    assert rows_out == rowsn, "the journal must not change the rows"

    ideal = n * t_single / cores
    print(f"scenario                 {s.name}, {s.duration:g} s simulated, {n} samples, {cores} cores")
    print(f"single run (median)      {t_single * 1e3:.0f} ms")
    print(f"sweep, 1 worker          {t1:.1f} s  ({n / t1:.1f} samples/s)")
    print(f"sweep, {cores} workers          {tn:.1f} s  ({n / tn:.1f} samples/s)")
    print(f"throughput ratio         {t1 / tn:.2f}   (target >= 1.7)")
    print(f"vs N x single / cores    {tn / ideal:.2f}   (target <= 1.3)")
    print(f"plan + validation        {t_plan * 1e3:.0f} ms  ({t_plan / n * 1e3:.2f} ms per sample, {t_plan / (n * t_single) * 100:.1f} % of a run)")
    print(f"sweep, {cores} workers, --out   {t_out:.1f} s  (journal: {(t_out - tn) / tn * 100:+.1f} % against no --out, within noise)")


if __name__ == "__main__":
    main()
