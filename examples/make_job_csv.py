"""Write job.csv: the setpoint of a multi-move job, sampled at 250 Hz (t and position only).

    python examples/make_job_csv.py [OUT.csv]

The job is a program of rest-to-rest moves with dwell times between them, as
a motion controller's job file would give it: positions at its own rate
(250 Hz, a quarter of the 1 kHz control rate), no derivatives. Each move is
the polynomial of degree 7 with zero velocity, acceleration and jerk at both
ends (the minimum-snap rest-to-rest move),

    x(t) = x0 + D (35 s^4 - 84 s^5 + 70 s^6 - 20 s^7),   s = t / T,

so the whole job is continuous up to its jerk and only its snap jumps.
ffbench's kind = "file" trajectory interpolates the samples with a quintic
spline (see ffbench.plan.setpoint.Sampled). `profile` is the exact job, for the
tests to compare against.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from ffbench.files import write_atomic

#: Samples per second of the job file [Hz].
RATE = 250.0
#: Rest before the first move [s].
START = 0.2
#: The program: (target position [m], move time [s], dwell after the move [s]); times are whole samples.
MOVES = (
    (0.10, 0.40, 0.20),
    (0.25, 0.52, 0.32),
    (0.05, 0.60, 0.20),
    (0.00, 0.32, 0.40),
)


def _shape(s: np.ndarray) -> np.ndarray:
    return s**4 * (35 + s * (-84 + s * (70 - 20 * s)))


def profile(t: np.ndarray) -> np.ndarray:
    """The job's exact position at times `t` [s] -> [m]."""
    t = np.asarray(t, dtype=float)
    x = np.zeros_like(t)
    begin, here = START, 0.0
    for target, duration, dwell in MOVES:
        s = np.clip((t - begin) / duration, 0.0, 1.0)
        x += (target - here) * _shape(s)
        begin, here = begin + duration + dwell, target
    return x


def end() -> float:
    """The time of the job's last sample [s]."""
    return START + sum(duration + dwell for _, duration, dwell in MOVES)


def samples() -> tuple[np.ndarray, np.ndarray]:
    """The job's sample times [s] and positions [m]."""
    t = np.arange(round(end() * RATE) + 1) / RATE
    return t, profile(t)


def write(path: Path) -> None:
    t, x = samples()
    lines = ["# multi-move job: written by make_job_csv.py (250 Hz, rest-to-rest degree-7 moves with dwells)", "t,position"]
    lines += [f"{ti:.6f},{xi:.12g}" for ti, xi in zip(t, x)]
    write_atomic(path, "\n".join(lines) + "\n")


if __name__ == "__main__":
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).with_name("job.csv")
    write(out)
    print(f"wrote {out}: {len(samples()[0])} samples over {end():g} s")
