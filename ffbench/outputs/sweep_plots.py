"""The figures of a sweep: histogram.png, sensitivity.png, grid.png."""

from __future__ import annotations

import itertools
import math
import textwrap
from pathlib import Path
from typing import Any, Sequence

import matplotlib
import matplotlib.ticker
import numpy as np

matplotlib.use("Agg")  # files only: no display needed
import matplotlib.pyplot as plt  # noqa: E402

from .figures import _legend_outside, _write_png


def _sweep_unit(base: Any, metric: str) -> str:
    """A sweep metric's unit: a joint's (rad, m; N m, N) from the robot's model for a per-joint one."""
    from ..results.metrics import joint_of, unit

    joint = joint_of(metric)
    if joint is not None:
        from ..plant import robot

        r = robot.build(base)
        u = dict(zip(r.joints, r.units)).get(joint, "m")
        return ("N m" if u == "rad" else "N") if metric.startswith("max_abs_force") else u
    return unit(metric, None, base.plant.rotary)


def _grid_match(row: dict, point: dict) -> bool:
    return all(row.get(k) == (float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else v) for k, v in point.items())


def _positions(values: Sequence[Any]) -> tuple[list[float], bool]:
    """x positions of a grid axis' values: the values themselves when they are numbers, else 0, 1, 2, ..."""
    numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)
    return ([float(v) for v in values] if numeric else list(range(len(values)))), numeric


#: Line styles of the [expect] bounds and measured values of each sweep percentile.
_PERCENTILE_STYLES = {"p50": "-", "p95": "--", "p99": "-.", "pmax": ":"}


def histogram_figure(rows: Sequence[dict], summary: Any, base: Any):
    """The combined samples' distribution of the sweep's metric (`ffbench.sweeps.headline`), in its unit, with every [expect]
    bound on a percentile of that metric and the measured percentile beside it (None: no finite sample)."""
    from ..sweeps import _values, headline

    combined = [r for r in rows if r["group"] == "combined"]
    main = headline(combined, base)
    unit = _sweep_unit(base, main)
    vals = _values(combined, main)
    finite = vals[np.isfinite(vals)]
    if not len(finite):
        return None
    fig, ax = plt.subplots(figsize=(8.5, 4), layout="constrained")
    ax.hist(finite, bins=min(40, max(5, len(finite) // 5)), color="tab:blue", alpha=0.8, label=f"{main} of each sample")
    measured = summary.metrics.get(main) or {}
    shown = [q for q in _PERCENTILE_STYLES if f"{q}_{main}" in base.expect] or (["p95"] if measured else [])
    for q in shown:
        key = f"{q}_{main}"
        if key in base.expect:
            ax.axvline(base.expect[key], color="tab:red", ls=_PERCENTILE_STYLES[q], lw=1.4, gid=f"bound:{key}",
                       label=f"[expect] {key} ≤ {base.expect[key]:.3g} {unit}")
        if q in measured and math.isfinite(measured[q]):
            ax.axvline(measured[q], color="0.25", ls=_PERCENTILE_STYLES[q], lw=1.0, gid=f"measured:{key}", label=f"measured {q} {measured[q]:.3g} {unit}")
    ax.set_xlabel(f"{main} [{unit}]")
    ax.set_ylabel("samples")
    ax.yaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
    diverged = len(vals) - len(finite)
    ax.set_title(textwrap.fill(f"{base.name}: {main} of {len(vals)} Monte Carlo samples" + (f", {diverged} diverged (not drawn)" if diverged else ""), 90), fontsize=9)
    ax.grid(True, lw=0.4, alpha=0.6)
    _legend_outside(ax)
    return fig


def sensitivity_figure(summary: Any, base: Any, metric: str):
    """Each source's share of the variance of the sweep's metric, one source at a time (None: no budget)."""
    b = summary.budget.get(metric)
    if not b:
        return None
    fig, ax = plt.subplots(figsize=(8.5, 1.1 + 0.45 * len(b)), layout="constrained")
    keys = sorted(b, key=lambda k: b[k]["share"])
    ax.barh(keys, [100 * b[k]["share"] for k in keys], color="tab:orange")
    ax.set_xlabel(f"share of the variance of {metric} [%]")
    ax.set_title(textwrap.fill(f"{base.name}: what {metric} [{_sweep_unit(base, metric)}] depends on (each source varied alone)", 90), fontsize=9)
    ax.grid(True, axis="x", lw=0.4, alpha=0.6)
    return fig


def grid_figure(rows: Sequence[dict], base: Any, grid: Sequence[tuple[str, list[Any]]]):
    """The sweep's metric at every grid point (None: no grid).

    The first key is the x axis; the second, if any, gives one colour per value (a line each); a third and
    further keys give one panel per combination of their values. Each line is the median over the point's
    Monte Carlo draws (solid, with markers), its worst sample dashed beside it when the point has several.
    Every [expect] bound on a percentile of the metric is drawn across all panels.
    """
    from ..sweeps import headline, percentiles

    if not grid:
        return None
    combined = [r for r in rows if r["group"] == "combined"]
    main = headline(combined, base)
    unit = _sweep_unit(base, main)
    (xkey, xvalues), rest = grid[0], list(grid[1:])
    ckey, cvalues = rest[0] if rest else (None, [None])
    facets = [dict(zip([k for k, _ in rest[1:]], combo)) for combo in itertools.product(*[v for _, v in rest[1:]])]
    xs, numeric = _positions(xvalues)
    cols = min(3, len(facets))
    nrows = math.ceil(len(facets) / cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(5.2 * cols + 2.6, 3.4 * nrows + 0.8), layout="constrained", sharey=True, squeeze=False)
    draws = 0
    positive = []
    for ax, facet in zip(axes.flat, facets):
        for i, cv in enumerate(cvalues):
            color = f"C{i % 10}"
            p50, worst = [], []
            for xv in xvalues:
                point = {xkey: xv, **({ckey: cv} if ckey is not None else {}), **facet}
                members = [r for r in combined if _grid_match(r, point)]
                draws = max(draws, len(members))
                p = percentiles(members, main)
                p50.append(p["p50"] if p else math.nan)
                worst.append(p["pmax"] if p else math.nan)
            positive += [v for v in p50 + worst if math.isfinite(v) and v > 0]
            what = f"{ckey} = {_show(cv)}" if ckey is not None else main
            ax.plot(xs, p50, marker="o", color=color, lw=1.4, label=what + (" (median)" if draws > 1 else ""), gid=f"grid:{_show(cv)}")
            if draws > 1:
                ax.plot(xs, worst, marker=".", color=color, lw=0.9, ls="--", label=what + " (worst)", gid=f"grid-worst:{_show(cv)}")
        for q, style in _PERCENTILE_STYLES.items():
            key = f"{q}_{main}"
            if key in base.expect:
                ax.axhline(base.expect[key], color="tab:red", ls=style, lw=1.0, gid=f"bound:{key}", label=f"[expect] {key} ≤ {base.expect[key]:.3g} {unit}")
        if facet:
            ax.set_title(", ".join(f"{k} = {_show(v)}" for k, v in facet.items()), fontsize=8)
        ax.set_xlabel(xkey)
        if not numeric:
            ax.set_xticks(xs, [_show(v) for v in xvalues])
        ax.grid(True, lw=0.4, alpha=0.6)
    for ax in axes.flat[len(facets):]:
        ax.set_visible(False)
    for ax in axes[:, 0]:
        ax.set_ylabel(f"{main} [{unit}]")
    if positive and max(positive) / min(positive) > 30:
        axes.flat[0].set_yscale("log")  # shared: every panel
    keys = " x ".join(k for k, _ in grid)
    how = f"median of {draws} draws per point (dashed: the worst)" if draws > 1 else "one run per point"
    fig.suptitle(textwrap.fill(f"{base.name}: {main} over the grid {keys}; {how}", 120), fontsize=9)
    _legend_outside(axes.flat[min(cols, len(facets)) - 1])
    return fig


def _show(value: Any) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def sweep_figures(out: Path, rows: Sequence[dict], summary: Any, base: Any, grid: Sequence[tuple[str, list[Any]]]) -> list[Path]:
    """Write a sweep's figures into `out` (each atomically): histogram.png, sensitivity.png, grid.png, those that apply.

    Returns:
        the files written.
    """
    from ..sweeps import headline

    combined = [r for r in rows if r["group"] == "combined"]
    figures = (("histogram.png", lambda: histogram_figure(rows, summary, base)),
               ("sensitivity.png", lambda: sensitivity_figure(summary, base, headline(combined, base))),
               ("grid.png", lambda: grid_figure(rows, base, grid)))
    written = []
    for name, make in figures:
        fig = make()
        if fig is not None:
            _write_png(fig, out / name, None)
            written.append(out / name)
    return written
