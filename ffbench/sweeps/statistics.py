"""Statistics of a sweep's rows: percentiles, the headline, the error budget, the first-order budget."""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np

from ..files import json_safe
from ..results import metrics as metrics_mod
from ..plant import robot
from ..results.metrics import METRIC_NAMES
from ..scenario import Scenario
from .samples import PERCENTILES, Variation, _get

if TYPE_CHECKING:
    from . import Plan


def _values(rows: Sequence[dict], metric: str) -> np.ndarray:
    vals = []
    for r in rows:
        v = r.get(metric)
        if r.get("diverged"):
            vals.append(math.inf)  # a diverged sample is the worst, not missing
        elif v is not None:
            vals.append(float(v))
    return np.array(vals, dtype=float)


def percentiles(rows: Sequence[dict], metric: str) -> dict[str, float] | None:
    """p50, p95, p99 and the maximum (pmax) of a metric; diverged samples count as +inf."""
    v = _values(rows, metric)
    if not len(v):
        return None
    out = {}
    for name, q in PERCENTILES.items():
        with np.errstate(invalid="ignore"):
            p = float(np.percentile(v, q))
        out[name] = math.inf if math.isnan(p) else p  # interpolating towards an infinite sample
    return out


def headline(rows: Sequence[dict], base: Scenario | None = None) -> str:
    """The metric a sweep is judged by: the tool point's max error for a plant with several joints (without a tool
    site, its first joint's); the load's (max_abs_error_b) where the scenario `base` is about the load B
    (`ffbench.plant.target_is_b`); else max_abs_error."""
    from ..plant import target_is_b

    if any(r.get("max_tip_error") is not None for r in rows):
        return "max_tip_error"
    if rows and all(r.get("max_abs_error") is None for r in rows):
        joint = next((k for k in rows[0] if k.startswith("max_abs_error_") and metrics_mod.joint_of(k)), None)
        if joint is not None:
            return joint
    if base is not None and any(r.get("max_abs_error_b") is not None for r in rows) and target_is_b(base, two_mass=True):
        return "max_abs_error_b"
    return "max_abs_error"


def budget(rows: Sequence[dict], vary: Sequence[Variation], metric: str) -> dict[str, dict[str, float]] | None:
    """One-at-a-time variances of a metric per source, their shares and ranks."""
    var = {}
    for v in vary:
        vals = _values([r for r in rows if r["group"] == f"oat:{v.key}"], metric)
        vals = vals[np.isfinite(vals)]
        if len(vals) > 1:
            var[v.key] = float(np.var(vals, ddof=1))
    total = sum(var.values())
    if not var or total == 0:
        return None
    ranked = sorted(var, key=lambda k: -var[k])
    return {k: {"variance": var[k], "share": var[k] / total, "rank": ranked.index(k) + 1} for k in var}


@dataclass
class Summary:
    samples: int
    diverged: list[int]
    metrics: dict[str, dict[str, float]]
    budget: dict[str, dict[str, dict[str, float]]]
    grid: list[dict[str, Any]]
    first_order: dict[str, Any] | None = None  # a robot's error motions: see `first_order`

    def to_json(self) -> dict[str, Any]:
        out = {"samples": self.samples, "diverged": self.diverged, "metrics": self.metrics, "budget": self.budget, "grid": self.grid}
        if self.first_order is not None:
            out["first_order"] = self.first_order
        return json_safe(out)


def first_order(p: "Plan", rows: Sequence[dict]) -> dict[str, Any] | None:
    """For a robot whose sweep varies error motions: their first-order budget at the end pose beside the exact Monte Carlo
    of the same static tool-point error, over the combined samples' drawn values (None if nothing applies)."""
    keys = [v for v in p.vary if v.key.startswith("plant.") and v.key.split(".", 1)[1] in robot.ERROR_MOTIONS]
    if not keys or robot.actuator_count(p.base) <= 1 or robot.build(p.base).tool is None:
        return None
    sigmas = {v.key.split(".", 1)[1]: v.sigma(float(_get(p.nominal, v.key) or 0.0)) for v in keys}
    by_index = {smp.index: smp for smp in p.samples}
    drawn = [{k: by_index[r["index"]].settings.get(f"plant.{k}", 0.0) for k in sigmas} for r in rows if r["group"] == "combined"]
    return robot.first_order(p.base, sigmas, drawn)


def summarise(rows: Sequence[dict], grid: Sequence[tuple[str, list[Any]]], vary: Sequence[Variation], base: Scenario | None = None) -> Summary:
    combined = [r for r in rows if r["group"] == "combined"]
    metrics = {}
    budgets = {}
    for m in METRIC_NAMES:
        p = percentiles(combined, m)
        if p is not None:
            metrics[m] = p
            b = budget(rows, vary, m)
            if b:
                budgets[m] = b
    per_point = []
    main = headline(combined, base)
    if grid:
        keys = [k for k, _ in grid]
        for combo in itertools.product(*[v for _, v in grid]):
            point = dict(zip(keys, combo))
            members = [r for r in combined if all(r.get(k) == (float(v) if isinstance(v, (int, float)) else v) for k, v in point.items())]
            per_point.append({"point": point, "metric": main, main: percentiles(members, main)})
    return Summary(len(rows), sorted(r["index"] for r in rows if r.get("diverged")), metrics, budgets, per_point)
