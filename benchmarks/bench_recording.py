"""What a rerun recording adds to the run time of a 60 s scenario (target: at most 10 %).

Times `ffbench.run` of a 60 s scenario (1 kHz control, 10 kHz physics) alone
and with a recording to an .rrd file (streamed in chunks during the run,
documents and bound at the end, file closed), as `ffbench run` does it.
Best of N of each, interleaved; prints the ratio.

    python benchmarks/bench_recording.py [--scenario NAME]... [--repeats 9]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import ffbench
from ffbench.recording import Recorder

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", action="append", help="a shipped scenario (repeatable; default: one per plant)")
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--repeats", type=int, default=9)
    args = ap.parse_args()
    for name in args.scenario or ["notes-friction-full-ff", "handbook-two-mass-k20-ff"]:
        measure(ffbench.load(SCENARIOS / f"{name}.toml", [f"duration={args.duration}"]), args)


def measure(s: ffbench.Scenario, args: argparse.Namespace) -> None:
    plain, recorded = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.repeats):
            t0 = time.perf_counter()
            ffbench.run(s)
            plain.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            rec = Recorder([s], path=Path(tmp) / f"r{i}.rrd")
            result = ffbench.run(s, on_chunk=rec.stream(s.name))
            rec.finish(result)
            rec.close()
            recorded.append(time.perf_counter() - t0)
        size = (Path(tmp) / "r0.rrd").stat().st_size / 1e6
    a, b = min(plain), min(recorded)
    print(f"scenario        {s.name}, {args.duration:g} s simulated, {s.n_ticks} ticks")
    print(f"run alone       {a:.3f} s")
    print(f"run + record    {b:.3f} s   ({size:.1f} MB .rrd)")
    print(f"ratio           {b / a:.3f}   (target <= 1.10)")


if __name__ == "__main__":
    main()
