"""Run a scenario: scenario -> plant + setpoint + controller -> loop -> trace -> metrics."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from . import feedforward, inverse, linear, loop, metrics, plant as plant_mod, scenario as scenario_mod, setpoint as setpoint_mod, shaper as shaper_mod
from .errors import InputError
from .files import json_safe
from .scenario import Scenario
from .trace import Trace


@dataclass(frozen=True)
class Result:
    """The outcome of one run.

    Attributes:
        scenario: the resolved scenario (plant parameters as the model has them).
        trace: the time series.
        metrics: metric name -> value (None where it does not apply).
    """

    scenario: Scenario
    trace: Trace
    metrics: Mapping[str, float | None]

    @property
    def name(self) -> str:
        return self.scenario.name

    @property
    def diverged(self) -> bool:
        return self.trace.diverged

    @property
    def diverged_at(self) -> float | None:
        return self.trace.diverged_at

    def to_json(self) -> dict[str, Any]:
        """The JSON layout of ``ffbench run --json``: non-finite numbers as "inf"/"-inf"/null."""
        return json_safe(
            {
                "name": self.name,
                "scenario": self.scenario.to_dict(),
                "metrics": dict(self.metrics),
                "diverged": self.diverged,
                "diverged_at": self.diverged_at,
            }
        )


def gains_of(s: Scenario) -> loop.Gains:
    c = s.controller
    return loop.Gains(
        kp=c.kp,
        kv=c.kv,
        ki=c.ki,
        rate=c.rate,
        delay_ticks=s.delay_ticks,
        force_limit=c.force_limit,
        steps_per_tick=s.steps_per_tick,
        divergence_limit=s.physics.divergence_limit,
        measure_b=c.measure == "b",
        resolution=s.sensor.resolution,
        velocity_difference=s.sensor.velocity == "difference",
    )


@dataclass(frozen=True)
class _Plan:
    """Everything open loop, computed for the whole run before it starts."""

    t: np.ndarray
    ref: setpoint_mod.Samples  # the setpoint (after the shaper)
    reference: np.ndarray  # what the feedback compares the measured mass with
    reference_velocity: np.ndarray
    ff_parts: dict[str, np.ndarray]
    ff: np.ndarray
    phase: np.ndarray
    shaper: shaper_mod.Impulses | None


def shaped(s: Scenario, plant: plant_mod.Plant, sp: setpoint_mod.Setpoint) -> tuple[setpoint_mod.Setpoint, shaper_mod.Impulses | None]:
    """The setpoint after the scenario's shaper; frequency and damping default to the closed loop's least damped mode."""
    sh = s.shaper
    if sh.kind == "none":
        return sp, None
    frequency, damping = sh.frequency, sh.damping
    if frequency is None or damping is None:
        mode = linear.least_damped_oscillatory(linear.closed_loop_modes(plant, s))
        if mode is None:
            raise InputError(s.source, "shaper.frequency", "the closed loop has no oscillatory mode to shape for: give frequency and damping")
        frequency = mode.frequency if frequency is None else frequency
        damping = mode.damping if damping is None else damping
    if not 0 <= damping < 1:
        what = "the closed loop is unstable (negative damping): give frequency and damping" if damping < 0 else "must be < 1 for a shaper"
        raise InputError(s.source, "shaper.damping", f"{what} (got {damping:g})")
    imp = shaper_mod.impulses(sh.kind, frequency, damping, sh.tolerance)
    return shaper_mod.Shaped(sp, imp), imp


def _plan(s: Scenario, plant: plant_mod.Plant, learned: np.ndarray | None = None) -> _Plan:
    sp, imp = shaped(s, plant, setpoint_mod.build(s))
    t = np.arange(s.n_ticks) / s.controller.rate
    ref = sp.sample(t)
    ff = s.feedforward
    ahead = ff.lookahead + (0.5 / s.controller.rate if ff.hold_compensation else 0.0)
    if ff.mode == "gains":
        design = inverse.Design(feedforward.static_terms(sp.sample(t + ahead) if ahead else ref, ff), ref.position, ref.velocity)
    elif ff.mode == "model":
        design = inverse.continuous(s, plant.params, plant.two_mass, sp, t, ahead)
    else:
        design, _ = inverse.sampled(s, plant.params, plant.two_mass, sp, t)
    if learned is not None:
        design.parts["ff_learned"] = np.asarray(learned, dtype=float)[: len(t)]
    parts = feedforward.complete(design.parts, len(t))
    return _Plan(t, ref, design.reference, design.reference_velocity, parts, feedforward.total(parts),
                 setpoint_mod.phases(ref).astype(float), imp)


def _columns(s: Scenario, two_mass: bool, plan: _Plan, data: loop.LoopData, k0: int, k1: int) -> dict[str, np.ndarray]:
    """The trace columns of ticks k0 .. k1-1, elementwise from the loop's data (so any slice equals the whole's)."""
    c, ref, sl = s.controller, plan.ref, slice(k0, k1)
    x, xm, v = data.x[sl], data.xm[sl], data.v[sl]
    r = ref.position[sl]
    ex = plan.reference[sl] - xm
    cols: dict[str, np.ndarray] = {
        "t": plan.t[sl],
        "setpoint": r,
        "setpoint_velocity": ref.velocity[sl],
        "setpoint_acceleration": ref.acceleration[sl],
        "setpoint_jerk": ref.jerk[sl],
        "setpoint_snap": np.broadcast_to(ref.snap, plan.t.shape)[sl].astype(float),
        "reference": plan.reference[sl],
        "reference_velocity": plan.reference_velocity[sl],
        "position": x,
        "sensor_position": xm,
        "velocity": v,
        "error": r - x,
        "force_p": c.kp * ex,
        "force_i": c.ki / c.rate * data.integral[sl],
        "force_d": c.kv * (plan.reference_velocity[sl] - v),
    }
    cols["force_feedback"] = cols["force_p"] + cols["force_i"] + cols["force_d"]
    cols.update({name: values[sl] for name, values in plan.ff_parts.items()})
    cols["force_feedforward"] = plan.ff[sl]
    cols["force_command"] = data.command[sl]
    cols["force"] = data.applied[sl]
    cols["phase"] = plan.phase[sl]
    if two_mass:
        xa, xb = (data.y[sl], x) if c.measure == "b" else (x, data.y[sl])
        cols.update(position_a=xa, position_b=xb, error_a=r - xa, error_b=r - xb)
    return cols


#: Called during a run with each new stretch of the trace, in order (for streaming).
OnChunk = Callable[[Trace], None]


def run(s: Scenario, on_chunk: OnChunk | None = None, learned: np.ndarray | None = None) -> Result:
    """Simulate a validated scenario and measure it.

    Args:
        s: the scenario.
        on_chunk: if given, called during the run with consecutive pieces of
            the trace as they are simulated (about four times a second of wall
            time), and with the last piece at the end; the pieces together
            equal the result's trace, sample for sample.
        learned: an extra feedforward force at each tick [N] (iterative learning control).
    """
    plant = plant_mod.build(s)
    c = s.controller
    plan = _plan(s, plant, learned)
    sent = 0

    def chunk(data: loop.LoopData, diverged_at: float | None = None) -> None:
        nonlocal sent
        if on_chunk is not None and data.ticks > sent:
            on_chunk(Trace(_columns(s, plant.two_mass, plan, data, sent, data.ticks), rate=c.rate, diverged_at=diverged_at))
            sent = data.ticks

    open_loop = c.kp * plan.reference + c.kv * plan.reference_velocity + plan.ff
    noise = None
    if s.sensor.noise:
        noise = np.random.default_rng(s.sensor.seed).normal(0.0, s.sensor.noise, s.n_ticks)
    data = loop.run(plant, gains_of(s), plan.reference, open_loop, progress=chunk if on_chunk else None, noise=noise)
    diverged_at = float(plan.t[min(data.ticks, len(plan.t) - 1)]) if data.diverged else None
    chunk(data, diverged_at)
    trace = Trace(_columns(s, plant.two_mass, plan, data, 0, data.ticks), rate=c.rate, diverged_at=diverged_at)
    measured = metrics.compute(trace, settle_band=s.analysis.settle_band)
    measured["shaper_duration"] = plan.shaper.duration if plan.shaper else 0.0
    return Result(scenario=s.replace(plant=plant.params), trace=trace, metrics=measured)


def load(path: str | Path, overrides: Sequence[str] = ()) -> Scenario:
    """Load a scenario file (see `ffbench.scenario.load`)."""
    return scenario_mod.load(path, overrides)


def from_dict(raw: Mapping[str, Any], name: str = "scenario") -> Scenario:
    """Build a scenario from a dict in the TOML layout."""
    return scenario_mod.from_dict(raw, source="<dict>", default_name=name)
