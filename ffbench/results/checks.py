"""Checks: a result's metrics against its scenario's ``[expect]`` bounds."""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..sim.runner import Result


@dataclass(frozen=True)
class Check:
    """One bound of one scenario.

    Attributes:
        scenario: the scenario's name.
        metric: the bounded metric ("diverged" for the divergence check).
        value: the measured value (None where the metric does not apply).
        bound: the upper bound (None for the divergence check).
        passed: value <= bound, and the run did not diverge (never for a value that is not a
            number, nor for a run that was interrupted before its end).
    """

    scenario: str
    metric: str
    value: float | None
    bound: float | None
    passed: bool

    @property
    def not_a_number(self) -> bool:
        """The measured value is NaN: the check fails, and says so."""
        return isinstance(self.value, float) and math.isnan(self.value)


def within(value: float | None, bound: float) -> bool:
    """A measured value within its upper bound: a number (not None, not NaN) that is at most the bound."""
    return value is not None and not (isinstance(value, float) and math.isnan(value)) and value <= bound


def check(result: Result) -> list[Check]:
    """Every ``[expect]`` bound of the result's scenario, plus "did not diverge" (and, for a run that
    Ctrl-C, SIGTERM or the user's law stopped before its end, "interrupted", which fails: a part of a
    run passes nothing)."""
    name = result.name
    rows = [Check(name, "diverged", result.diverged_at, None, not result.diverged)]
    cut = result.trace.interrupted_at
    if cut is not None:
        rows.append(Check(name, "interrupted", cut, None, False))
    for metric, bound in result.scenario.expect.items():
        if metric.split("_", 1)[0] in ("p50", "p95", "p99", "pmax"):
            continue  # a sweep's percentile: ffbench.sweeps.check_sweep
        value = result.metrics.get(metric)
        rows.append(Check(name, metric, value, bound, not result.diverged and cut is None and within(value, bound)))
    return rows
