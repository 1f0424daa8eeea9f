"""A tour of ffbench's Python API, notebook style: run it, or read it cell by cell.

    python examples/api_tour.py [OUT_DIR]      (figures and the recording go to OUT_DIR, default runs/)

Each "# %%" cell is one step; a Jupyter or VS Code notebook runs them as cells.
"""

# %% Imports. The examples' own Python files (pid_notch.py, ...) sit beside this one.
from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np

import ffbench

HERE = Path(__file__).resolve().parent
OUT = Path(sys.argv[1]) if len(sys.argv) > 1 else Path("runs")
sys.path.insert(0, str(HERE))

from cogging_ff import feedforward as cogging_feedforward  # noqa: E402
from pid_notch import PID, PIDNotch  # noqa: E402

# %% A scenario from a file: ffbench.load validates it (a bad key is an ffbench.InputError, one line).
plain = ffbench.load(HERE / "pid_plain.toml")
print(plain.name, "-", plain.description)

# %% A scenario from a dict, in the TOML layout: the course notes' mass with friction, forward and back.
notes = ffbench.from_dict(
    {
        "name": "tour-notes",
        "duration": 4.5,
        "plant": {"mass": 1.0, "viscous": 1.0, "coulomb": 0.5},
        "trajectory": {"order": 2, "distance": 0.25, "max_velocity": 0.25 / 1.2, "max_acceleration": 0.25 / 0.72,
                       "start": 0.2, "back_and_forth": True, "pause": 0.3},
        "controller": {"kp": 40.0, "kv": 8.0},
        "expect": {"max_abs_error": 1e-4},
    }
)

# %% Run it: a Result with .metrics (a dict) and .trace (time series by column name).
pd_only = ffbench.run(notes)
print(f"PD alone: max error {pd_only.metrics['max_abs_error']:.3g} m")

# %% scenario.replace makes a validated copy with some fields changed; sections are frozen dataclasses.
with_ff = notes.replace(feedforward=dataclasses.replace(notes.feedforward, kfa=1.0, kfv=1.0, kfc=0.5))
result = ffbench.run(with_ff)
trace = result.trace
print(f"with feedforward: max error {result.metrics['max_abs_error']:.3g} m "
      f"({pd_only.metrics['max_abs_error'] / result.metrics['max_abs_error']:.0f}x smaller)")
worst = int(np.argmax(np.abs(trace["error"])))
print(f"  worst at t = {trace.t[worst]:.3f} s, while {('at rest', 'accelerating', 'at constant velocity', 'decelerating')[int(trace['phase'][worst])]}; "
      f"{len(trace)} ticks, columns {', '.join(list(trace.columns)[:6])}, ...")

# %% Your own feedback law: any object with reset(info) and __call__(k, reading) -> force (ffbench.protocols.Controller).
# The same plain PID written in Python reproduces the built-in law; with a notch at the 12.33 Hz resonance it damps the ring
# (its run without plain PID's [expect] bounds, which are not its own).
mine = ffbench.run(plain, controller=PID(kp=60.0, kv=8.0, ki=100.0))
built_in = ffbench.run(plain)
print(f"PID written in Python vs the built-in: largest difference in the load's position "
      f"{np.max(np.abs(mine.trace['position_b'] - built_in.trace['position_b'])):.2g} m")
notched = ffbench.run(plain.replace(name="pid-plus-notch", expect={}), controller=PIDNotch(kp=60.0, kv=8.0, ki=100.0, frequency=12.33, width=0.3))
print(f"settling into 0.1 mm: plain PID {built_in.metrics['settling_time']:.2f} s, PID + notch {notched.metrics['settling_time']:.2f} s")

# %% Your own feedforward function: called once with the whole setpoint, it returns one force per tick.
def rigid_body(setpoint, plant):
    return plant.mass * setpoint.acceleration + plant.viscous * setpoint.velocity + plant.coulomb * np.sign(setpoint.velocity)


print(f"feedforward from the plant's parameters: max error {ffbench.run(notes, feedforward=rigid_body).metrics['max_abs_error']:.3g} m")
smooth = ffbench.run(notes, feedforward=lambda sp, plant: cogging_feedforward(sp, plant, kfa=1.0, kfv=1.0, kfc=0.5, smoothing=5e-4))
print(f"the same with the Coulomb term smoothed (tanh over 0.5 mm/s): max error {smooth.metrics['max_abs_error']:.3g} m")


# %% Your own setpoint: anything with .end [s] and .sample(t) -> ffbench.plan.setpoint.Samples (position and 4 derivatives).
@dataclasses.dataclass(frozen=True)
class Wave:
    """r(t) = amplitude (1 - cos(2 pi frequency t)): starts at rest, never comes to rest."""

    amplitude: float = 0.05  # m
    frequency: float = 0.5  # Hz
    end: float = float("inf")

    def sample(self, t):
        from ffbench.plan.setpoint import Samples

        w = 2 * np.pi * self.frequency
        s, c = np.sin(w * t), np.cos(w * t)
        a = self.amplitude
        return Samples(t, a * (1 - c), a * w * s, a * w**2 * c, -a * w**3 * s, -a * w**4 * c)


wave = ffbench.run(with_ff, setpoint=Wave())
print(f"a 0.5 Hz wave with the same feedforward: rms error {wave.metrics['rms_error']:.3g} m")

# %% ---------------------------------------------------------------------------------------------
# More of the API: checks, modes, tuning, learning, sweeps, figures and recordings (ffbench.api).
# -------------------------------------------------------------------------------------------------

# %% Check the [expect] bounds (what `ffbench check` and the pytest plugin do): one row per bound.
def fmt(x):
    return "-" if x is None else f"{x:.4g}"


for row in ffbench.check(result):
    print(f"  {row.metric:15} {fmt(row.value):>10}  bound {fmt(row.bound):>8}  {'pass' if row.passed else 'FAIL'}")

# %% The plant's modes and the sampled closed loop's poles (what `ffbench modes` prints).
poles = ffbench.modes(plain)
resonance = max(m.frequency for m in poles.plant if not m.real)
print(f"plant resonance {resonance:.4g} Hz; closed loop {'stable' if poles.stable else 'UNSTABLE'}, "
      f"least damped mode {poles.least_damped.frequency:.4g} Hz with damping {poles.least_damped.damping:.2g}")

# %% The course notes' tuning experiment: identified gains against the plant's true values.
tuning = ffbench.tune(notes)
gains = tuning.least_squares.gains or {}
print("tuned (least squares): " + ", ".join(f"{k} {v:.4g} (true {tuning.truth.get(k, float('nan')):.4g})" for k, v in gains.items()))

# %% Iterative learning control: the error falls trial by trial.
learning = ffbench.learn(notes, trials=4)
print("learning, max error per trial: " + ", ".join(f"{t.max_abs_error:.2g}" for t in learning.trials))

# %% A small Monte Carlo study: the mass 5 % off, 8 samples (sweeps run in a process pool; workers=1 here).
study = ffbench.sweep(with_ff, vary=["plant.mass=5%"], samples=8, seed=1, workers=1)
print(f"sweep: p95 of the max error {study.percentile('p95_max_abs_error'):.3g} m over {study.summary.samples} samples")

# %% Figures (matplotlib) and a rerun recording of several results.
figure = result.plot()
ffbench.plot([built_in, notched], OUT / "api_tour.png")
ffbench.record([built_in, notched], OUT / "api_tour.rrd")
print(f"wrote {OUT / 'api_tour.png'} and {OUT / 'api_tour.rrd'} (open it with: rerun {OUT / 'api_tour.rrd'})")
