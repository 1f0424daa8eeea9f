"""Static figures (matplotlib): setpoint and position, error with its bound, force components.

One scenario: three stacked panels. Several: their errors and applied forces
overlaid, the course notes' tuning figure ("no feedforward vs Kfc vs Kfc+Kfv
vs all three").
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import matplotlib

matplotlib.use("Agg")  # files only: no display needed
import matplotlib.pyplot as plt  # noqa: E402

from .runner import Result  # noqa: E402


def _bound(ax, result: Result, color: str = "0.5") -> None:
    bound = result.scenario.expect.get("max_abs_error")
    if bound is not None:
        for sign in (1, -1):
            ax.axhline(sign * bound, color=color, lw=0.8, ls="--", label=f"bound ±{bound:.3g} m" if sign > 0 else None)


def figure(results: Sequence[Result]):
    """A matplotlib figure of one result, or an overlay of several."""
    fig, axes = plt.subplots(3, 1, figsize=(9, 8.5), sharex=True, constrained_layout=True)
    pos, err, force = axes
    if len(results) == 1:
        (res,) = results
        tr = res.trace
        fig.suptitle(f"{res.name}: {res.scenario.description}" if res.scenario.description else res.name, fontsize=9, wrap=True)
        pos.plot(tr.t, tr["setpoint"], color="0.55", lw=2, label="setpoint")
        if "position_b" in tr:
            pos.plot(tr.t, tr["position_a"], color="tab:cyan", label="mass A")
            pos.plot(tr.t, tr["position_b"], color="tab:orange", label="mass B (load)")
        else:
            pos.plot(tr.t, tr["position"], color="tab:blue", label="measured")
        err.plot(tr.t, tr["error"], color="tab:red", label="error r - x")
        if "error_b" in tr:
            err.plot(tr.t, tr["error_b"], color="tab:orange", label="error of B")
        _bound(err, res)
        for col, color, label in (
            ("force_feedback", "tab:purple", "feedback"),
            ("force_feedforward", "tab:green", "feedforward"),
            ("force", "0.15", "applied"),
        ):
            force.plot(tr.t, tr[col], color=color, label=label, lw=1.2)
    else:
        fig.suptitle("; ".join(r.name for r in results), fontsize=9, wrap=True)
        for i, res in enumerate(results):
            tr, color = res.trace, f"C{i % 10}"
            if i == 0:
                pos.plot(tr.t, tr["setpoint"], color="0.55", lw=2, label="setpoint")
            pos.plot(tr.t, tr["position"], color=color, label=res.name)
            err.plot(tr.t, tr["error"], color=color, label=res.name)
            force.plot(tr.t, tr["force"], color=color, label=res.name, lw=1.2)
    pos.set_ylabel("position [m]")
    err.set_ylabel("error [m]")
    force.set_ylabel("force [N]")
    force.set_xlabel("time [s]")
    for ax in axes:
        ax.grid(True, lw=0.4, alpha=0.6)
        ax.legend(fontsize=8, loc="best")
    return fig


def save(results: Sequence[Result], path: Path) -> None:
    """Write the figure as a PNG (atomically)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    fig = figure(results)
    try:
        fig.savefig(tmp, dpi=110)
        tmp.replace(path)
    finally:
        plt.close(fig)
        tmp.unlink(missing_ok=True)
