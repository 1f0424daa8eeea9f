"""What the default recording adds to `ffbench run`, as the user sees it (target: at most 1.10x).

Times whole `ffbench run SCENARIO --set duration=D` processes from a fresh
temporary folder: with the default recording (to runs/<name>.rrd, rerun
imported, the file written and closed) against the same with `--no-rrd`.
A and B alternate (A B, B A, A B, ...) after one warm-up of each, so that a
drift of the machine's speed hits both; the figure is the median of the
pairwise ratios A / B (and the medians of the wall times beside it). The
CPU time of each process with its children (the recording's writer process)
is shown too: the recording's own cost, which runs beside the simulation.

    python benchmarks/bench_recording.py [--scenario NAME]... [--duration S]... [--repeats 9]
"""

from __future__ import annotations

import argparse
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"
TARGET = 1.10


def command() -> list[str]:
    """`ffbench` as installed beside this Python (the console script), else `python -m ffbench`."""
    script = Path(sys.executable).parent / "ffbench"
    if script.is_file():
        return [str(script)]
    found = shutil.which("ffbench")
    return [found] if found else [sys.executable, "-m", "ffbench"]


def wall(cmd: list[str], cwd: str, cpu: list[float] | None = None) -> float:
    """Wall seconds of one whole process; its CPU seconds (with its children) appended to `cpu`."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    elapsed = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}): {proc.stderr.strip()}")
    if cpu is not None:
        cpu.append(after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime)
    return elapsed


def measure(name: str, duration: float, repeats: int) -> float:
    base = [*command(), "run", str(SCENARIOS / f"{name}.toml"), "--set", f"duration={duration:g}"]
    recorded, plain = base, [*base, "--no-rrd"]
    with tempfile.TemporaryDirectory() as cwd:
        wall(recorded, cwd), wall(plain, cwd)  # warm-up: file caches, compiled bytecode
        a, b, cpu_a, cpu_b = [], [], [], []
        for i in range(repeats):
            if i % 2:
                b.append(wall(plain, cwd, cpu_b))
                a.append(wall(recorded, cwd, cpu_a))
            else:
                a.append(wall(recorded, cwd, cpu_a))
                b.append(wall(plain, cwd, cpu_b))
        size = sum(f.stat().st_size for f in Path(cwd, "runs").glob("*.rrd")) / 1e6
    ratio = statistics.median(x / y for x, y in zip(a, b))
    print(f"{name:26s} {duration:5g} s  recorded {statistics.median(a):6.3f} s  --no-rrd {statistics.median(b):6.3f} s  "
          f"ratio {ratio:.3f} (pairs {min(x / y for x, y in zip(a, b)):.3f}-{max(x / y for x, y in zip(a, b)):.3f})  "
          f"cpu {statistics.median(cpu_a):.2f} / {statistics.median(cpu_b):.2f} s  {size:5.1f} MB .rrd", flush=True)
    return ratio


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", action="append", help="a shipped scenario (repeatable; default: one per plant)")
    ap.add_argument("--duration", action="append", type=float, help="simulated seconds (repeatable; default 60 and 300)")
    ap.add_argument("--repeats", type=int, default=9, help="pairs of runs per case (default 9)")
    args = ap.parse_args()
    print(f"whole `ffbench run` processes, median of {args.repeats} interleaved pairs; ratio = recorded / --no-rrd (target <= {TARGET:.2f})")
    worst = max(measure(name, d, args.repeats)
                for name in args.scenario or ["notes-friction-full-ff", "handbook-two-mass-k20-ff"]
                for d in args.duration or [60.0, 300.0])
    print(f"worst ratio {worst:.3f}: {'within' if worst <= TARGET else 'ABOVE'} the target")


if __name__ == "__main__":
    main()
