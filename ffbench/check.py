"""Checks: a result's metrics against its scenario's ``[expect]`` bounds."""

from __future__ import annotations

from dataclasses import dataclass

from .runner import Result


@dataclass(frozen=True)
class Check:
    """One bound of one scenario.

    Attributes:
        scenario: the scenario's name.
        metric: the bounded metric ("diverged" for the divergence check).
        value: the measured value (None where the metric does not apply).
        bound: the upper bound (None for the divergence check).
        passed: value <= bound, and the run did not diverge.
    """

    scenario: str
    metric: str
    value: float | None
    bound: float | None
    passed: bool


def check(result: Result) -> list[Check]:
    """Every ``[expect]`` bound of the result's scenario, plus "did not diverge"."""
    name = result.name
    rows = [Check(name, "diverged", result.diverged_at, None, not result.diverged)]
    for metric, bound in result.scenario.expect.items():
        value = result.metrics.get(metric)
        rows.append(Check(name, metric, value, bound, value is not None and not result.diverged and value <= bound))
    return rows
