"""Run a scenario: scenario -> plant + setpoint + controller -> loop -> trace -> metrics."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from . import feedforward, loop, metrics, plant as plant_mod, scenario as scenario_mod, setpoint as setpoint_mod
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
        return _json_safe(
            {
                "name": self.name,
                "scenario": self.scenario.to_dict(),
                "metrics": dict(self.metrics),
                "diverged": self.diverged,
                "diverged_at": self.diverged_at,
            }
        )


def _json_safe(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None if math.isnan(value) else ("inf" if value > 0 else "-inf")
    return value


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
    )


def run(s: Scenario) -> Result:
    """Simulate a validated scenario and measure it."""
    plant = plant_mod.build(s)
    sp = setpoint_mod.build(s)
    c = s.controller
    t = np.arange(s.n_ticks) / c.rate
    ref = sp.sample(t)
    ahead = sp.sample(t + s.feedforward.lookahead) if s.feedforward.lookahead else ref
    ff_parts = feedforward.static_terms(ahead, s.feedforward)
    ff = feedforward.total(ff_parts)

    data = loop.run(plant, gains_of(s), ref.position, c.kp * ref.position + c.kv * ref.velocity + ff)

    n = data.ticks
    e = ref.position[:n] - data.x
    cols: dict[str, np.ndarray] = {
        "t": t[:n],
        "setpoint": ref.position[:n],
        "setpoint_velocity": ref.velocity[:n],
        "setpoint_acceleration": ref.acceleration[:n],
        "setpoint_jerk": ref.jerk[:n],
        "setpoint_snap": np.broadcast_to(ref.snap, t.shape)[:n].astype(float),
        "position": data.x,
        "velocity": data.v,
        "error": e,
        "force_p": c.kp * e,
        "force_i": c.ki / c.rate * np.cumsum(e),
        "force_d": c.kv * (ref.velocity[:n] - data.v),
    }
    cols["force_feedback"] = cols["force_p"] + cols["force_i"] + cols["force_d"]
    cols.update({name: values[:n] for name, values in ff_parts.items()})
    cols["force_feedforward"] = ff[:n]
    cols["force_command"] = data.command
    cols["force"] = data.applied
    cols["phase"] = setpoint_mod.phases(ref)[:n].astype(float)
    if plant.two_mass:
        xa, xb = (data.y, data.x) if c.measure == "b" else (data.x, data.y)
        cols.update(position_a=xa, position_b=xb, error_a=ref.position[:n] - xa, error_b=ref.position[:n] - xb)

    diverged_at = None
    if data.diverged:
        diverged_at = float(t[min(n, len(t) - 1)])
    trace = Trace(cols, rate=c.rate, diverged_at=diverged_at)
    resolved = s.replace(plant=plant.params)
    return Result(scenario=resolved, trace=trace, metrics=metrics.compute(trace))


def load(path: str | Path, overrides: Sequence[str] = ()) -> Scenario:
    """Load a scenario file (see `ffbench.scenario.load`)."""
    return scenario_mod.load(path, overrides)


def from_dict(raw: Mapping[str, Any], name: str = "scenario") -> Scenario:
    """Build a scenario from a dict in the TOML layout."""
    return scenario_mod.from_dict(raw, source="<dict>", default_name=name)
