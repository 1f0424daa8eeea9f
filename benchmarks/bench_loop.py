"""Loop throughput against raw MuJoCo stepping, a user's law, the default physics, and resident memory.

Runs a long scenario (300 s simulated, 1 kHz control, 10 kHz physics with
implicitfast: 3 million physics steps, the loop-overhead setting) through the
whole pipeline (plant build, setpoint, feedforward, controller loop, trace,
metrics) and, in the same process, two raw baselines on the same compiled
model:

- raw `mj_step(nstep=N)` from rest with zero force: the literal baseline.
  MuJoCo's step costs depend on the state (here: at rest 1.79 us, moving 1.83
  us, held by friction 1.97 us), so this one is the cheapest physics, not the
  same physics.
- `mujoco.rollout` replaying the very forces the loop applied, one control
  value per physics step, in C: the same physics, with no Python in between.

Prints the throughput ratio against each (target >= 0.85) and the peak
resident memory of the full run (target < 200 MB). Then:

- a user's law: the same PD written as a Python controller
  (`ffbench.protocols.Controller`), one Python call per tick; its marginal
  throughput against raw `mj_step` (target >= 0.70);
- the default physics (RK4, one step per 1 ms control period): the same
  300 s run, how much faster than the loop-overhead setting above.

Medians of N interleaved repeats.

    python benchmarks/bench_loop.py [--duration 300] [--repeats 3]
"""

from __future__ import annotations

import argparse
import resource
import time
from pathlib import Path

import mujoco
import numpy as np
from mujoco import rollout

import ffbench
from ffbench import plant as plant_mod

SCENARIO = Path(__file__).resolve().parent.parent / "scenarios" / "notes-friction-full-ff.toml"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=300.0)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()

    # The tuning move, repeated: forward and back for the whole run.
    s = ffbench.load(SCENARIO, [f"duration={args.duration}", 'physics.integrator="implicitfast"', "physics.timestep=1e-4"])
    default = ffbench.load(SCENARIO, [f"duration={args.duration}"])
    law = PD(s.controller.kp, s.controller.kv)
    steps = (s.n_ticks) * s.steps_per_tick
    model = plant_mod.build(s).model
    data = mujoco.MjData(model)

    result = ffbench.run(s)
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # peak so far: the full run
    assert not result.diverged and len(result.trace) == s.n_ticks

    controls = np.repeat(result.trace["force"], s.steps_per_tick)[None, :, None]
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    initial = np.empty(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, data, initial, spec)

    full, raw, replay, user, fast = [], [], [], [], []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        ffbench.run(s)
        full.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        mine = ffbench.run(s, controller=law)
        user.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        ffbench.run(default)
        fast.append(time.perf_counter() - t0)
        mujoco.mj_resetData(model, data)
        t0 = time.perf_counter()
        mujoco.mj_step(model, data, nstep=steps)
        raw.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        states, _ = rollout.rollout(model, data, initial[None], controls)
        replay.append(time.perf_counter() - t0)

    # The replay is the same physics: its positions at the ticks are the loop's.
    qpos_col = 1  # full-physics state: time, qpos, qvel, ...
    replayed = np.concatenate([[0.0], states[0, s.steps_per_tick - 1 :: s.steps_per_tick, qpos_col]])[: s.n_ticks]
    same = np.max(np.abs(replayed - result.trace["position"]))

    assert np.max(np.abs(mine.trace["position"] - result.trace["position"])) < 1e-12, "the law is the built-in PD"
    med = lambda xs: float(np.median(xs))  # noqa: E731
    t_full, t_raw, t_replay, t_user, t_fast = med(full), med(raw), med(replay), med(user), med(fast)
    print(f"scenario              {s.name}, {args.duration:g} s simulated, {s.n_ticks} ticks, {steps} physics steps (implicitfast, 1e-4 s)")
    print(f"raw mj_step at rest   {t_raw:.3f} s  ({steps / t_raw / 1e3:.0f} k steps/s)")
    print(f"rollout, same forces  {t_replay:.3f} s  ({steps / t_replay / 1e3:.0f} k steps/s); positions differ by {same:.1e} m")
    print(f"full ffbench.run      {t_full:.3f} s  ({steps / t_full / 1e3:.0f} k steps/s)")
    print(f"ratio vs raw mj_step  {t_raw / t_full:.3f}   (target >= 0.85)")
    print(f"ratio vs rollout      {t_replay / t_full:.3f}   (target >= 0.85)")
    print(f"peak resident         {rss_mb:.0f} MB   (target < 200 MB)")
    print(f"user's PD law         {t_user:.3f} s; ratio vs raw mj_step {t_raw / t_user:.3f}   (target >= 0.70)")
    print(f"default physics       {t_fast:.3f} s (RK4, {default.steps_per_tick} step of {default.timestep:g} s per tick): "
          f"{t_full / t_fast:.2f}x faster than implicitfast at 1e-4 s")


class PD:
    """The built-in PD as a user's law: one Python call per tick."""

    def __init__(self, kp: float, kv: float) -> None:
        self.kp, self.kv = kp, kv

    def __call__(self, k, r) -> float:
        return self.kp * (r.reference - r.position) + self.kv * (r.reference_velocity - r.velocity)


if __name__ == "__main__":
    main()
