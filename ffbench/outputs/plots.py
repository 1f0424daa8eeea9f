"""Static figures (matplotlib): what a scenario is about, with every bound of its ``[expect]``.

One figure for every plant: one joint is the N = 1 case of several (its columns are ``<base>``, a
joint's of several ``<base>_<joint>``: `ffbench.outputs.recording.joint_column`). Stacked panels on one time
axis, one panel per quantity and unit (joints in rad and joints in m never share an axis): the tool
point's error (several joints with a tool site), positions (the setpoint, the masses; for a scenario
about the load B, B first), the error of the mass the scenario is about (B's, not A's designed lead,
when the target is B), the other mass's error (a two-body run's B in an overlay, or A's when one of
its metrics is bounded), and the forces (with a disturbance when the run has one). When the setpoint
comes to rest, a last panel shows on a log scale what is left after the move: the load's residual
vibration. Several scenarios: the same panels with one colour per variant (the colours of the rerun
recording), each variant with its own (shaped) setpoint, e.g. the course notes' tuning figure ("no
feedforward vs Kfc vs Kfc+Kfv vs all three"); several joints: one colour per joint, or in an
overlay the variant's colour with one line style per joint.

Every bounded metric of a run is drawn, as a line where it applies (gid
``bound:<metric>``, in an overlay ``bound:<name>:<metric>``); sweep
percentiles (``p95_...``) are not a run's and are drawn by ``ffbench sweep`` (`sweep_figures`).
Legends sit outside the plots, so they never cover the data.
"""

from __future__ import annotations

import math
import textwrap
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import matplotlib
import numpy as np

matplotlib.use("Agg")  # files only: no display needed
import matplotlib.pyplot as plt  # noqa: E402

from ..results.metrics import unit as metric_unit_of  # noqa: E402
from ..plant import target_is_b  # noqa: E402
from .layout import JOINT_PALETTE, PALETTE, _force_unit, channels, joint_column  # noqa: E402  (no rerun: the recording's names and colours)
from ..sim.runner import Result  # noqa: E402
from ..results.trace import PHASES  # noqa: E402
from .analysis_plots import frf_figure, save_frf, save_learning, save_selection  # noqa: F401  (re-exported: the names users import from here)
from .figures import _write_png
from .sweep_plots import grid_figure, histogram_figure, sensitivity_figure, sweep_figures  # noqa: F401  (re-exported: the names users import from here)


#: Where each run metric's [expect] bound is drawn: the trace column (or panel) it bounds (one joint's names).
_ERROR_METRICS = {
    "max_abs_error": "error", "rms_error": "error", "final_error": "error",
    **{f"max_abs_error_{p}": "error" for p in PHASES},
    "max_abs_error_a": "error_a", "max_abs_error_b": "error_b", "rms_error_b": "error_b", "final_error_b": "error_b",
}
#: The per-joint error metrics of a plant with several joints (``<metric>_<joint>`` bounds ``error_<joint>``).
_JOINT_ERROR_METRICS = {"max_abs_error": "error", "rms_error": "error", "final_error": "error"}
_TIP_METRICS = {"max_tip_error": "tip_error", "rms_tip_error": "tip_error", "final_tip_error": "tip_error"}
_FORCE_METRICS = {"max_abs_force": "force", "max_abs_force_feedback": "force_feedback", "max_abs_force_feedforward": "force_feedforward"}
_POSITION_METRICS = ("overshoot", "travel", "move_time", "shaper_duration")
_AFTER_METRICS = ("residual_vibration", "settling_time")
#: The force columns of a run drawn alone: (base, colour of one joint, line style with several, label).
_FORCES = (("force_feedback", "tab:purple", "--", "feedback"), ("force_feedforward", "tab:green", ":", "feedforward"),
           ("force", "0.15", "-", "applied"))
_DISTURBANCE = ("force_disturbance", "tab:brown", "disturbance")
_JOINT_STYLES = ("-", "-.", (0, (3, 1, 1, 1, 1, 1)), (0, (6, 2)))  # joints in an overlay; bounds keep "--" and ":"
_FLOOR = 1e-12  # m: the log panel's floor (a load held by friction has exactly zero vibration)


def _rgb(color: tuple[int, int, int]) -> tuple[float, float, float]:
    return tuple(c / 255 for c in color)


@dataclass
class _Subject:
    """What one result's figure is about: which mass, which error columns, where its bounds go."""

    res: Result
    color: Any
    name: str  # "" for a single scenario, else the variant's name (legend prefix)
    load: bool  # about the load B (see `ffbench.outputs.recording.target_is_b`)
    main: list[str]  # error columns of the error panel (one joint)
    other: list[str]  # error columns of the other mass's panel (one joint)
    rest: tuple[int, int] | None  # first moving tick and first tick of the final rest
    after: bool = False  # with a panel of what is left after the move (two masses, or a residual metric bounded)
    channels: list[tuple[str, str]] = field(default_factory=list)  # (joint, position unit); [("", unit)] for one joint

    @property
    def several(self) -> bool:
        return bool(self.channels[0][0])

    def joint_color(self, k: int):
        """A joint's colour: its own alone, the variant's in an overlay (the joint then has its line style)."""
        return self.color if self.name else _rgb(JOINT_PALETTE[k % len(JOINT_PALETTE)])

    def joint_style(self, k: int) -> str:
        return _JOINT_STYLES[k % len(_JOINT_STYLES)] if self.name else "-"

    def color_of(self, column: str):
        """The colour of a column's line and of its bounds: the variant's in an overlay, the signal's otherwise."""
        if self.name:
            return self.color
        for k, (j, _) in enumerate(self.channels):
            if j and column.endswith(f"_{j}"):
                return self.joint_color(k)
        if column in ("error", "error_a", "error_b"):
            on_b = column == "error_b" or (column == "error" and self.res.scenario.controller.measure == "b")
            return "tab:orange" if on_b else ("tab:cyan" if self.load else "tab:red")  # B's, A's beside B's, the subject's
        if column == "tip_error":
            return "tab:red"
        return {c: color for c, color, _, _ in _FORCES}.get(column, self.color)

    def column(self, kind: str) -> str:
        """A canonical error column ("error", "error_a", "error_b") as it is in the trace: the fed-back one is "error"."""
        b = self.res.scenario.controller.measure == "b"
        if (kind == "error_b" and b) or (kind == "error_a" and not b):
            return "error"
        return kind

    def label(self, column: str) -> str:
        two = "error_b" in self.res.trace
        b = self.res.scenario.controller.measure == "b"
        if not two:
            text = "error r - x"
        elif column == "error_b" or (column == "error" and b):
            text = "error of B (load) r - x_b"
        else:
            text = "error of A r - x_a" + (" (leads B by design)" if self.load else "")
        return f"{self.name}: {text}" if self.name else text

    def bounded(self, metrics) -> list[tuple[str, float]]:
        s = self.res.scenario
        return [(m, s.expect[m]) for m in metrics if m in s.expect and self.res.metrics.get(m) is not None]

    def error_metrics(self, joint: str) -> dict[str, str]:
        """Error metric -> the column it bounds, for one joint of the plant ("" for a plant with one)."""
        if not joint:
            return {m: self.column(c) for m, c in _ERROR_METRICS.items()}
        return {joint_column(m, joint): joint_column(c, joint) for m, c in _JOINT_ERROR_METRICS.items()}

    def force_metrics(self, joint: str) -> dict[str, str]:
        return dict(_FORCE_METRICS) if not joint else {joint_column("max_abs_force", joint): joint_column("force", joint)}


def _subject(res: Result, color, name: str) -> _Subject:
    """The figure's view of one result; `name` is set in an overlay, whose error panel holds one error per variant."""
    tr = res.trace
    chans = channels(tr, res.scenario.plant.rotary)
    rest = _rest_window(tr["phase"]) if len(tr) and "phase" in tr else None
    if tr.joints:
        return _Subject(res, color, name, False, [], [], rest, False, chans)
    two = "error_b" in tr
    load = two and target_is_b(res.scenario, two_mass=True)
    sub = _Subject(res, color, name, load, [], [], rest, channels=chans)
    sub.main = [sub.column("error_b")] if load else ["error"] + (["error_b"] if two and res.scenario.controller.measure == "a" and not name else [])
    needed = [c for m, c in sub.error_metrics("").items() if m in dict(sub.bounded(_ERROR_METRICS))]
    if two and name:  # in an overlay, every two-body run's other body, bounded or not
        needed.append(sub.column("error_a") if load else "error_b")
    sub.other = [c for c in dict.fromkeys(needed) if c not in sub.main]
    sub.after = rest is not None and (two or bool(sub.bounded(_AFTER_METRICS)))
    return sub


def _rest_window(phase: np.ndarray) -> tuple[int, int] | None:
    """First moving tick and the first tick of the final rest (as the metrics define them), or None."""
    moving = np.flatnonzero(phase != 0)
    if not len(moving) or moving[-1] + 1 >= len(phase):
        return None
    return int(moving[0]), int(moving[-1]) + 1


def _load_position(tr) -> np.ndarray:
    return tr["position_b"] if "position_b" in tr else tr["position"]


def _bound_label(sub: _Subject, metric: str, bound: float) -> str:
    text = f"{metric} ≤ {bound:.3g} {metric_unit_of(metric, sub.res.trace, sub.res.scenario.plant.rotary)}"
    return f"{sub.name}: {text}" if sub.name else text


def _gid(sub: _Subject, metric: str) -> str:
    return f"bound:{sub.name}:{metric}" if sub.name else f"bound:{metric}"


def _band(ax, sub: _Subject, metric: str, bound: float, x: np.ndarray, mask: np.ndarray | None = None, ls="--", color=None,
          signed: bool = True) -> None:
    """A +-bound over x (only where mask holds), as one line (the two sides split by a gap); +bound only for a distance."""
    y = np.full(len(x), float(bound))
    if mask is not None:
        y[~mask] = np.nan
    xs, ys = (np.r_[x, np.nan, x], np.r_[y, np.nan, -y]) if signed else (x, y)
    ax.plot(xs, ys, color=sub.color if color is None else color, lw=0.9, ls=ls, alpha=0.9,
            label=_bound_label(sub, metric, bound), gid=_gid(sub, metric))


def _vline(ax, sub: _Subject, metric: str, bound: float, at: float) -> None:
    ax.axvline(at, color=sub.color, lw=0.9, ls="-.", label=_bound_label(sub, metric, bound), gid=_gid(sub, metric))


def _error_bounds(ax, sub: _Subject, columns: list[str], metrics: dict[str, str], signed: bool = True) -> None:
    """The bounds of `metrics` (metric -> column) on the columns drawn in `ax`."""
    tr, t = sub.res.trace, sub.res.trace.t
    for metric, bound in sub.bounded(metrics):
        column = metrics[metric]
        if column not in columns:
            continue
        color = sub.color_of(column)
        if metric.startswith("max_abs_error_") and metric[len("max_abs_error_"):] in PHASES:
            _band(ax, sub, metric, bound, t, tr["phase"] == PHASES.index(metric[len("max_abs_error_"):]), color=color)
        elif metric.startswith("rms_"):
            _band(ax, sub, metric, bound, t[[0, -1]], ls=":", color=color, signed=signed)
        elif metric.startswith("final_"):
            k = max(2, len(t) // 20)
            _band(ax, sub, metric, bound, t[-k:][[0, -1]], color=color, signed=signed)
        else:
            _band(ax, sub, metric, bound, t[[0, -1]], color=color, signed=signed)


def _position_bounds(ax, sub: _Subject) -> None:
    tr = sub.res.trace
    t = tr.t
    for metric, bound in sub.bounded(_POSITION_METRICS):
        if metric == "travel":
            x = tr["position"]
            ax.plot(np.r_[t[[0, -1]], np.nan, t[[0, -1]]], np.r_[[x[0] + bound] * 2, np.nan, [x[0] - bound] * 2], color=sub.color,
                    lw=0.9, ls="--", label=_bound_label(sub, metric, bound), gid=_gid(sub, metric))
        elif metric == "overshoot":
            r = tr["setpoint"]
            changes = np.flatnonzero(np.diff(r))
            last = changes[-1] + 1
            limit = r[-1] + np.sign(r[last] - r[last - 1]) * bound
            ax.plot(t[[last, -1]], [limit, limit], color=sub.color, lw=0.9, ls="--", label=_bound_label(sub, metric, bound), gid=_gid(sub, metric))
        elif sub.rest is not None:
            first, end = sub.rest
            if metric == "move_time":  # the move must end before this
                _vline(ax, sub, metric, bound, t[first] + bound)
            else:  # shaper_duration: the shaped move ends its measured penalty after the unshaped one would
                _vline(ax, sub, metric, bound, t[end] - sub.res.metrics["shaper_duration"] + bound)
        elif metric == "shaper_duration" and np.any(tr["phase"] != 0):  # a path that never rests: the last impulse's time
            _vline(ax, sub, metric, bound, t[np.flatnonzero(tr["phase"] != 0)[0]] + bound)


def _after(ax, sub: _Subject, single: bool, band_drawn: bool) -> tuple[float, float]:
    """What is left after the move, on a log scale: the load's peak-to-peak from each time on (its value at the
    move's end is residual_vibration) and its distance from the setpoint (settling_time's).

    Returns:
        the peak-to-peak at the move's end and the largest value drawn (for the axis limits).
    """
    tr = sub.res.trace
    _, end = sub.rest
    t = tr.t[end:]
    x = _load_position(tr)[end:]
    top = np.maximum.accumulate(x[::-1])[::-1]
    bottom = np.minimum.accumulate(x[::-1])[::-1]
    who = "B (load)" if "position_b" in tr else "the mass"
    prefix = f"{sub.name}: " if sub.name else ""
    ax.semilogy(t, np.maximum(top - bottom, _FLOOR), color=sub.color, lw=1.6, label=f"{prefix}peak-to-peak of {who} from t on")
    ax.semilogy(t, np.maximum(np.abs(tr["setpoint"][end:] - x), _FLOOR), color=sub.color, lw=0.7, alpha=0.45,
                label=f"|r - x| of {who}" if single else "_nolegend_")
    high = max(float(np.max(np.abs(tr["setpoint"][end:] - x))), float(top[0] - bottom[0]))
    for metric, bound in sub.bounded(_AFTER_METRICS):
        if metric == "residual_vibration":
            ax.plot(t[[0, -1]], [bound, bound], color=sub.color, lw=0.9, ls="--", label=_bound_label(sub, metric, bound), gid=_gid(sub, metric))
            high = max(high, bound)
        elif math.isfinite(bound):
            band = sub.res.scenario.analysis.settle_band
            if not band_drawn:
                ax.plot(t[[0, -1]], [band, band], color="0.45", lw=0.8, ls=":", label=f"settle band {band:.3g} {sub.channels[0][1]}")
            high = max(high, band)
            _vline(ax, sub, metric, bound, t[0] + bound)
    return float(top[0] - bottom[0]), high


class _Panels:
    """The figure's panels, one per quantity and unit, in a fixed order, made once the results say which exist."""

    ORDER = ("tip", "position", "error", "other", "force", "after")

    def __init__(self, subjects: Sequence[_Subject]) -> None:
        keys: list[tuple[str, str]] = []
        units = list(dict.fromkeys(u for s in subjects for _, u in s.channels))
        if any("tip_error" in s.res.trace for s in subjects):
            keys.append(("tip", "m"))
        keys += [("position", u) for u in units] + [("error", u) for u in units]
        keys += [("other", u) for u in units if any(s.other and s.channels[0][1] == u for s in subjects)]
        keys += [("force", u) for u in units]
        keys += [("after", u) for u in units if any(s.after and s.channels[0][1] == u for s in subjects)]
        self.keys = keys
        self.fig = plt.figure(figsize=(11, 2.2 * len(keys) + 0.8), layout="constrained")
        self.axes: dict[tuple[str, str], Any] = {}
        first = None
        for i, key in enumerate(keys):
            ax = self.fig.add_subplot(len(keys), 1, i + 1, sharex=None if key[0] == "after" else first)
            first = first if first is not None or key[0] == "after" else ax
            self.axes[key] = ax

    def __getitem__(self, key: tuple[str, str]):
        return self.axes[key]


def _draw_one_joint(p: _Panels, sub: _Subject, subjects: Sequence[_Subject], drawn: list) -> None:
    """Positions, errors and forces of a run of a plant with one joint."""
    tr, single = sub.res.trace, not sub.name
    t, u = tr.t, sub.channels[0][1]
    pos, err, force = p[("position", u)], p[("error", u)], p[("force", u)]
    shaped = sub.res.scenario.shaper.kind != "none"
    # Each variant's own (possibly shaped) setpoint; one grey line when they are all the same.
    if not any(len(d) == len(tr) and np.array_equal(d, tr["setpoint"]) for d in drawn):
        drawn.append(tr["setpoint"])
        same = all(len(o.res.trace) == len(tr) and "setpoint" in o.res.trace and np.array_equal(o.res.trace["setpoint"], tr["setpoint"]) for o in subjects)
        label = "setpoint" + (f" ({sub.res.scenario.shaper.kind} shaped)" if shaped and (single or same) else "")
        if single or same:
            pos.plot(t, tr["setpoint"], color="0.6", lw=2.2, label=label)
        else:
            pos.plot(t, tr["setpoint"], color=sub.color, lw=1.0, ls="--",
                     label=f"{sub.name}: setpoint" + (f" ({sub.res.scenario.shaper.kind} shaped)" if shaped else ""))
    body_a, body_b = ("inertia A (motor)", "inertia B (load)") if sub.res.scenario.plant.rotary else ("mass A", "mass B (load)")
    if single:
        if "position_b" in tr:
            pos.plot(t, tr["position_a"], color="tab:cyan", lw=0.9 if sub.load else 1.3, alpha=0.7 if sub.load else 1.0, label=body_a)
            pos.plot(t, tr["position_b"], color="tab:orange", lw=1.5, label=body_b)
        else:
            pos.plot(t, tr["position"], color="tab:blue", label="measured")
        for column in sub.main:
            err.plot(t, tr[column], color=sub.color_of(column), lw=1.2, label=sub.label(column))
        for column, color, _, label in _FORCES:
            force.plot(t, tr[column], color=color, label=label, lw=1.2)
        if _DISTURBANCE[0] in tr:
            force.plot(t, tr[_DISTURBANCE[0]], color=_DISTURBANCE[1], lw=1.1, label=_DISTURBANCE[2], gid="signal:force_disturbance")
    else:
        who = sub.load and "position_b" in tr
        pos.plot(t, tr["position_b"] if who else tr["position"], color=sub.color, lw=1.3,
                 label=f"{sub.name}" + (f": {body_b}" if who else (f": {body_a}" if "position_b" in tr else "")))
        for column in sub.main:
            err.plot(t, tr[column], color=sub.color, lw=1.2, label=sub.label(column))
        force.plot(t, tr["force"], color=sub.color, lw=1.2, label=f"{sub.name}: applied")
        if _DISTURBANCE[0] in tr:
            force.plot(t, tr[_DISTURBANCE[0]], color=sub.color, lw=0.9, ls=":", label=f"{sub.name}: disturbance", gid=f"signal:{sub.name}:force_disturbance")
    for column in sub.other:
        p[("other", u)].plot(t, tr[column], color=sub.color_of(column), lw=1.1, label=sub.label(column))
    _position_bounds(pos, sub)
    _error_bounds(err, sub, sub.main, sub.error_metrics(""))
    if sub.other:
        _error_bounds(p[("other", u)], sub, sub.other, sub.error_metrics(""))
    _error_bounds(force, sub, ["force", "force_feedback", "force_feedforward"], sub.force_metrics(""))


def _draw_joints(p: _Panels, sub: _Subject, subjects: Sequence[_Subject], drawn: set) -> None:
    """Positions, errors and forces of each joint of a run of a plant with several, on the panels of the joint's unit."""
    tr, single = sub.res.trace, not sub.name
    t = tr.t
    prefix = "" if single else f"{sub.name}: "
    for k, (j, u) in enumerate(sub.channels):
        color, ls = sub.joint_color(k), sub.joint_style(k)
        pos, err, force = p[("position", u)], p[("error", u)], p[("force", u)]
        setpoint = tr[joint_column("setpoint", j)]
        same = all(o.res.trace.joints == tr.joints and len(o.res.trace) == len(tr)
                   and np.array_equal(o.res.trace[joint_column("setpoint", j)], setpoint) for o in subjects)
        if single or not same:
            pos.plot(t, setpoint, color=color, lw=2.4, alpha=0.35, ls=ls, label=f"{prefix}{j} setpoint")
        elif j not in drawn:
            drawn.add(j)
            pos.plot(t, setpoint, color="0.6", lw=2.2, ls=_JOINT_STYLES[k % len(_JOINT_STYLES)], label=f"{j} setpoint")
        pos.plot(t, tr[joint_column("position", j)], color=color, lw=1.2, ls=ls, label=f"{prefix}{j}")
        err.plot(t, tr[joint_column("error", j)], color=color, lw=1.2, ls=ls, label=f"{prefix}{j} error")
        if single:
            for base, _, style, label in _FORCES:
                force.plot(t, tr[joint_column(base, j)], color=color, lw=1.3 if base == "force" else 0.9, ls=style, label=f"{j} {label}")
        else:
            force.plot(t, tr[joint_column("force", j)], color=color, lw=1.2, ls=ls, label=f"{prefix}{j} applied")
        _error_bounds(err, sub, [joint_column("error", j)], sub.error_metrics(j))
        _error_bounds(force, sub, [joint_column("force", j)], sub.force_metrics(j))
    if sub.channels:
        _position_bounds(p[("position", sub.channels[0][1])], sub)


def figure(results: Sequence[Result]):
    """A matplotlib figure of one result, or an overlay of several (see the module's docstring)."""
    single = len(results) == 1
    if single:
        subjects = [_subject(results[0], "0.3", "")]
    else:
        subjects = [_subject(r, _rgb(PALETTE[i % len(PALETTE)]), r.name) for i, r in enumerate(results)]
    p = _Panels(subjects)
    fig = p.fig
    if single:
        res = results[0]
        text = f"{res.name}: {res.scenario.description}" if res.scenario.description else res.name
    else:
        text = "; ".join(r.name for r in results)
    fig.suptitle(textwrap.fill(text, 150), fontsize=9)

    drawn: list[np.ndarray] = []
    joints_drawn: set[str] = set()
    residuals: dict[str, list[float]] = {}
    highs: dict[str, list[float]] = {}
    for sub in subjects:
        tr = sub.res.trace
        if not len(tr):
            continue
        if "tip_error" in tr:
            tip = p[("tip", "m")]
            tip.plot(tr.t, tr["tip_error"], color=sub.color_of("tip_error"), lw=1.2, label=f"{sub.name}: tool point error" if sub.name else "tool point error")
            _error_bounds(tip, sub, ["tip_error"], _TIP_METRICS, signed=False)
        if sub.several:
            _draw_joints(p, sub, subjects, joints_drawn)
        else:
            _draw_one_joint(p, sub, subjects, drawn)
        if sub.after:
            u = sub.channels[0][1]
            band_drawn = any(ln.get_label().startswith("settle band") for ln in p[("after", u)].get_lines())
            residual, high = _after(p[("after", u)], sub, single, band_drawn)
            residuals.setdefault(u, []).append(residual)
            highs.setdefault(u, []).append(high)

    for (kind, u), ax in p.axes.items():
        quantity = "angle" if u == "rad" else "position"
        if kind == "tip":
            ax.set_ylabel(f"tool point error [{u}]")
        elif kind == "position":
            ax.set_ylabel(f"{quantity} [{u}]")
        elif kind == "error":
            on = [s for s in subjects if any(cu == u for _, cu in s.channels)]
            ax.set_ylabel(f"error of B (load) [{u}]" if on and all(s.load for s in on) else f"error [{u}]")
        elif kind == "other":
            ax.set_ylabel(f"error, other mass [{u}]")
            ax.set_title("the other body's error: B's (the load) where the run is about A, A's where it is about B", fontsize=8, loc="left")
        elif kind == "force":
            ax.set_ylabel(f"{'torque' if u == 'rad' else 'force'} [{_force_unit(u)}]")
        else:  # after
            # Three decades below the smallest residual vibration: its decay, not the end of the window (where it is 0).
            positive = [r for r in residuals.get(u, []) if r > 0]
            low = max(_FLOOR, min(positive) / 1e3) if positive else _FLOOR / 10
            ax.set_ylim(low, max(max(highs.get(u, [low])) * 3, low * 100))
            ax.set_ylabel(f"after the move [{u}]")
            ax.set_xlabel("time [s]")
            ax.set_title("after the move: residual vibration of the load (log scale)", fontsize=8, loc="left")
    timed = [key for key in p.keys if key[0] != "after"]
    for key in timed[:-1]:
        p[key].tick_params(labelbottom=False)  # they share the last time panel's axis
    p[timed[-1]].set_xlabel("time [s]")
    for ax in p.axes.values():
        ax.grid(True, lw=0.4, alpha=0.6)
        if ax.get_legend_handles_labels()[0]:
            # Outside the plot, on its right: a legend never covers the data.
            ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.005, 1.0), borderaxespad=0.0, frameon=False)
    return fig


def save(results: Sequence[Result], path: Path, staged_for: Path | None = None) -> None:
    """Write the figure as a PNG, atomically (a unique temporary file, renamed when complete).

    Args:
        staged_for: set when `path` is already a temporary file staged for this target
            (`ffbench.files.Outputs.stage`): the figure is written straight into it, and
            an error names the target.
    """
    _write_png(figure(results), path, staged_for)
