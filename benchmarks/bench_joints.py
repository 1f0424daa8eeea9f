"""Three joints in the loop: throughput against raw MuJoCo stepping of the same model.

Runs the SCARA's inverse-dynamics scenario (three joints: shoulder, elbow,
quill) for a long stretch through the whole pipeline (robot build, ruckig's
multi-DoF setpoint, inverse-dynamics feedforward, the per-joint loop, the
trace with the tool point's forward kinematics, metrics) and, in the same
process, raw `mj_step(nstep=N)` on the same compiled model for the same
number of physics steps. Two settings:

- the loop-overhead setting of bench_loop.py: 10 physics steps per 1 ms tick;
- the default physics (RK4, one step per 1 ms tick), where the loop's own
  work per tick (three joints' feedback, and per tick the inverse dynamics
  and the tool point's kinematics, twice) weighs most.

Raw stepping is timed two ways: `mj_step(nstep=N)` from rest with zero force
(the literal baseline; the quill then falls freely, which is cheaper
physics), and `mujoco.rollout` replaying the very forces the loop applied,
one control per physics step, in C (the same physics, no Python between).
Prints the ratio of the loop's throughput to each (target >= 0.80), medians
of N interleaved repeats.

    python benchmarks/bench_joints.py [--duration 60] [--repeats 5]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import mujoco
import numpy as np
from mujoco import rollout

import ffbench
from ffbench.plant import robot

SCENARIO = Path(__file__).resolve().parent.parent / "scenarios" / "scara-inverse-dynamics.toml"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    # The move there and back, then at rest; the whole run is what a user runs.
    settings = {"10 steps/tick": [f"duration={args.duration}", "physics.timestep=1e-4", "trajectory.back_and_forth=true"],
                "default (1 step/tick)": [f"duration={args.duration}", "trajectory.back_and_forth=true"]}
    for label, overrides in settings.items():
        s = ffbench.load(SCENARIO, overrides)
        steps = s.n_ticks * s.steps_per_tick
        model = robot.build(s).model
        result = ffbench.run(s)
        assert not result.diverged and len(result.trace) == s.n_ticks
        tr = result.trace
        forces = np.column_stack([tr[f"force_{j}"] for j in tr.joints])
        controls = np.repeat(forces, s.steps_per_tick, axis=0)[None, :, :]
        data = mujoco.MjData(model)
        data.qpos[:] = robot.build(s).home
        spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        initial = np.empty(mujoco.mj_stateSize(model, spec))
        mujoco.mj_getState(model, data, initial, spec)
        full, raw, replay = [], [], []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            ffbench.run(s)
            full.append(time.perf_counter() - t0)
            data = mujoco.MjData(model)
            t0 = time.perf_counter()
            mujoco.mj_step(model, data, steps)
            raw.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            rollout.rollout(model, mujoco.MjData(model), initial[None, :], controls)
            replay.append(time.perf_counter() - t0)
        f, r, p = (float(np.median(x)) for x in (full, raw, replay))
        print(f"{label}: {steps:,} physics steps of {s.timestep:g} s ({s.n_ticks:,} ticks, 3 joints): whole run {f:.3f} s; "
              f"raw mj_step {r:.3f} s ({r / steps * 1e6:.2f} us/step), rollout of the same forces {p:.3f} s ({p / steps * 1e6:.2f} us/step): "
              f"loop throughput {r / f:.3f} of raw mj_step, {p / f:.3f} of the rollout (target >= 0.80)", flush=True)


if __name__ == "__main__":
    main()
