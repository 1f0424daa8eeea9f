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

import itertools
import math
import textwrap
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import matplotlib
import matplotlib.ticker
import numpy as np

matplotlib.use("Agg")  # files only: no display needed
import matplotlib.pyplot as plt  # noqa: E402

from ..files import atomic_path  # noqa: E402
from ..results.metrics import unit as metric_unit_of  # noqa: E402
from ..plant import target_is_b  # noqa: E402
from .recording import JOINT_PALETTE, PALETTE, channels, joint_column  # noqa: E402  (no rerun: the recording's names and colours)
from ..sim.runner import Result  # noqa: E402
from ..results.trace import PHASES, rotary_unit  # noqa: E402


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


def _force_unit(unit: str) -> str:
    return "N m" if unit == "rad" else "N"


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


def save_learning(learning: Any, path: Path) -> None:
    """Write the figure of an ILC run (`ffbench.analysis.learning.Learning`) as a PNG, atomically.

    Top left: the rms and max error of each trial on a log axis (the best trial ringed). Top right: the
    measured ratio rms_j / rms_(j-1) per trial beside the model's prediction (and its worst case over the
    model-error range). Bottom left: the error of the first and of the best trial over time. Bottom right:
    the best trial's feedforward against the force the plant's exact sampled inverse needs (where known):
    where they differ is what the learning has not found, or what the basis misses.
    """
    from ..plant import is_rotary

    trials = learning.trials
    best = learning.best_trial
    rotary = is_rotary(learning.scenario)
    m_, n_ = (rotary_unit("m"), rotary_unit("N")) if rotary else ("m", "N")
    fig, ((top, rate), (bottom, force)) = plt.subplots(2, 2, figsize=(13, 7.5), constrained_layout=True)
    fig.suptitle(f"{learning.scenario.name}: iterative learning ({learning.settings.get('method')}), {learning.state} ({learning.reason})", fontsize=9, wrap=True)
    idx = [t.index for t in trials]
    finite = lambda xs: [x if math.isfinite(x) else np.nan for x in xs]  # noqa: E731
    top.semilogy(idx, finite([t.rms_error for t in trials]), "o-", color="tab:blue", label="rms error")
    top.semilogy(idx, finite([t.max_abs_error for t in trials]), "s--", color="tab:red", ms=4, label="max error")
    top.semilogy([best.index], [best.rms_error], "o", ms=12, mfc="none", mec="0.15", label=f"best: trial {best.index}")
    top.set_xlabel("trial")
    top.set_ylabel(f"error [{m_}]")
    top.set_xticks(idx)
    later = trials[1:]
    if later:
        rate.semilogy([t.index for t in later], finite([t.measured_ratio for t in later]), "o-", color="tab:blue", label="measured rms_j / rms_(j-1)")
        rate.semilogy([t.index for t in later], finite([t.predicted_ratio for t in later]), "x--", color="tab:green", ms=8, label="predicted on the model")
        rate.semilogy([t.index for t in later], finite([t.predicted_worst for t in later]), "+:", color="tab:orange", ms=8, label="predicted, worst over the model-error range")
    rate.axhline(1.0, color="0.4", lw=0.8)
    c = learning.contraction
    rate.set_title("contraction per trial" + (f" (bound {c['nominal']:.3g}, worst {c['worst']:.3g})" if c.get("nominal") is not None else ""), fontsize=9)
    rate.set_xlabel("trial")
    rate.set_ylabel("ratio")
    rate.set_xticks(idx)
    first = trials[0]
    shown = [first] + ([best] if best.index != first.index else [])
    for trial, color, what in zip(shown, ("tab:red", "tab:green"), ("", ", best")):
        # |error| on a log axis: the best trial's error is orders of magnitude below the first's.
        bottom.semilogy(trial.t[: len(trial.error)], np.maximum(np.abs(trial.error), 1e-16), color=color, lw=0.9,
                        label=f"trial {trial.index}{what} (rms {trial.rms_error:.3g} {m_})")
    low = min(float(np.percentile(np.abs(t.error[np.abs(t.error) > 0]), 5)) if np.any(np.abs(t.error) > 0) else 1e-16 for t in shown)
    bottom.set_ylim(bottom=max(low, 1e-16))
    bottom.set_xlabel("time [s]")
    bottom.set_ylabel(f"|error| [{m_}]")
    n = len(best.feedforward)
    force.plot(best.t[:n], best.feedforward, color="tab:green", lw=1.0, label=f"trial {best.index}: feedforward with the learned force")
    if learning.inverse_force is not None:
        force.plot(best.t[:n], learning.inverse_force[:n], "--", color="0.2", lw=0.9, label="the exact sampled inverse of the plant")
    force.set_xlabel("time [s]")
    force.set_ylabel(f"force [{n_}]")
    for ax in (top, rate, bottom, force):
        ax.grid(True, lw=0.4, alpha=0.6)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8, loc="best")
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=110, format="png")
    finally:
        plt.close(fig)


# -- frequency domain (ffbench frf, ffbench shaper) -------------------------------------------------


def _write_png(fig, path: Path, staged_for: Path | None) -> None:
    """`save`'s writing: atomically, or straight into a staged file whose errors name its target."""
    try:
        if staged_for is None:
            with atomic_path(path) as tmp:
                fig.savefig(tmp, dpi=110, format="png")
        else:
            try:
                fig.savefig(path, dpi=110, format="png")
            except OSError as exc:
                raise OSError(exc.errno, exc.strerror or str(exc), str(staged_for)) from None
    finally:
        plt.close(fig)


def frf_figure(m: Any):
    """Bode diagrams (measured and model overlaid, log frequency), the coherence, and the Nyquist plot of L.

    Left: the plant P (magnitude in dB, phase in degrees), the sensitivities S, T and PS, the coherence.
    Right: the open loop L (magnitude, phase) with its margins, and its Nyquist plot with the
    modulus-margin circle (centre -1, radius min |1 + L|).
    """
    from ..analysis.frequency import phase_deg

    fr = m.frf
    f = fr.frequency_hz
    db = lambda h: 20 * np.log10(np.maximum(np.abs(h), 1e-300))  # noqa: E731
    fig = plt.figure(figsize=(13, 11), constrained_layout=True)
    grid = fig.add_gridspec(4, 2)
    o = m.excitation.options
    fig.suptitle(f"{m.name}: frequency responses, {o.kind} of {o.amplitude:g} N rms over {m.excitation.band[0]:g}-{m.excitation.band[1]:g} Hz, "
                 f"{m.excitation.duration:g} s measured; model: {m.model.source}"
                 + ("" if not getattr(m, "caveats", ()) else "\nNOT LINEAR, the measured margins are not the loop's: "
                    + "; ".join(c.cause + (f" (--amplitude {c.suggested_amplitude:g})" if c.suggested_amplitude is not None else "") for c in m.caveats)),
                 fontsize=9, color="black" if not getattr(m, "caveats", ()) else "firebrick")
    p_mag = fig.add_subplot(grid[0, 0])
    p_ph = fig.add_subplot(grid[1, 0], sharex=p_mag)
    sens = fig.add_subplot(grid[2, 0], sharex=p_mag)
    coh = fig.add_subplot(grid[3, 0], sharex=p_mag)
    l_mag = fig.add_subplot(grid[0, 1], sharex=p_mag)
    l_ph = fig.add_subplot(grid[1, 1], sharex=p_mag)
    nyq = fig.add_subplot(grid[2:, 1])
    model = fr.model
    for ax_m, ax_p, name, label in ((p_mag, p_ph, "plant", "plant P"), (l_mag, l_ph, "open_loop", "open loop L")):
        ax_m.semilogx(f, db(fr.responses[name]), color="tab:blue", lw=1.2, label=f"{label}, measured")
        ax_p.semilogx(f, phase_deg(fr.responses[name]), color="tab:blue", lw=1.2, label="measured")
        if name in model:
            ax_m.semilogx(f, db(model[name]), color="0.15", ls="--", lw=0.9, label=f"{label}, model")
            ax_p.semilogx(f, phase_deg(model[name]), color="0.15", ls="--", lw=0.9, label="model")
        ax_m.set_ylabel("magnitude [dB]")
        ax_p.set_ylabel("phase [deg]")
    l_mag.axhline(0.0, color="0.5", lw=0.6)
    l_ph.axhline(-180.0, color="0.5", lw=0.6)
    mg = m.margins
    if mg.bandwidth_hz is not None:
        l_mag.axvline(mg.bandwidth_hz, color="tab:green", lw=0.8, ls=":", label=f"bandwidth {mg.bandwidth_hz:.4g} Hz, PM {mg.phase_margin_deg:.3g} deg")
    if mg.phase_crossover_hz is not None:
        l_ph.axvline(mg.phase_crossover_hz, color="tab:red", lw=0.8, ls=":", label=f"phase crossover {mg.phase_crossover_hz:.4g} Hz, GM {mg.gain_margin_db:.3g} dB")
    for name, color, label in (("sensitivity", "tab:red", "S"), ("complementary", "tab:green", "T"), ("process_sensitivity", "tab:purple", "PS")):
        sens.semilogx(f, db(fr.responses[name]), color=color, lw=1.1, label=f"{label}, measured")
        if name in model:
            sens.semilogx(f, db(model[name]), color=color, ls="--", lw=0.8, alpha=0.8, label=f"{label}, model")
    sens.set_ylabel("magnitude [dB]")
    coh.semilogx(f, fr.coherence, color="0.2", lw=1.0, label="coherence")
    coh.set_ylim(-0.02, 1.05)
    coh.set_ylabel("coherence")
    coh.set_xlabel("frequency [Hz]")
    l_ph.set_xlabel("frequency [Hz]")
    p_mag.set_title("plant P: from the actuator's command to the measured position", fontsize=8, loc="left")
    l_mag.set_title("open loop L: controller times plant, with its margins", fontsize=8, loc="left")
    sens.set_title("sensitivities S, T and PS", fontsize=8, loc="left")
    nyq.set_title("Nyquist plot of L", fontsize=8, loc="left")
    L = fr.responses["open_loop"]
    nyq.plot(L.real, L.imag, color="tab:blue", lw=1.1, label="L, measured")
    if "open_loop" in model:
        nyq.plot(model["open_loop"].real, model["open_loop"].imag, color="0.15", ls="--", lw=0.8, label="L, model")
    nyq.plot([-1], [0], "x", color="tab:red", ms=8, label="-1")
    if mg.modulus_margin is not None and math.isfinite(mg.modulus_margin):
        r = mg.modulus_margin
        th = np.linspace(0, 2 * math.pi, 200)
        nyq.plot(-1 + r * np.cos(th), r * np.sin(th), color="tab:red", lw=0.8, ls=":", label=f"modulus margin {r:.3g}")
    nyq.set_aspect("equal", adjustable="box")
    nyq.set_xlim(-3, 1.5)
    nyq.set_ylim(-2.5, 2.0)
    nyq.set_xlabel("Re L")
    nyq.set_ylabel("Im L")
    for ax in (p_mag, p_ph, sens, coh, l_mag, l_ph, nyq):
        ax.grid(True, lw=0.4, alpha=0.6)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7, loc="best")
    return fig


def frf_channels_figure(ms: Any):
    """``ffbench frf`` on a plant of several channels (`ffbench.analysis.frequency.Measurements`): each channel's Bode
    diagrams in its own colour (measured solid, model dashed), its loop's margins, the coherences, and the coupling.

    Left: each channel's plant P_jj as its loop sees it (the others closed), magnitude and phase, and the coherence.
    Right: each channel's open loop L_j with its bandwidth, its phase, and |P_ij| / |P_jj| of the plant matrix.
    """
    from ..analysis.frequency import phase_deg

    db = lambda h: 20 * np.log10(np.maximum(np.abs(h), 1e-300))  # noqa: E731
    fig = plt.figure(figsize=(13, 11), constrained_layout=True)
    grid = fig.add_gridspec(3, 2)
    ex = ms.excitation
    bad = [m.joint for m in ms.channels if m.caveats]
    fig.suptitle(f"{ms.name}: frequency responses per joint, {ex.options.kind} over {ex.band[0]:g}-{ex.band[1]:g} Hz, one experiment per joint "
                 f"({sum(m.excitation.duration for m in ms.channels):g} s measured); model: {ms.channels[0].model.source}"
                 + ("" if not bad else f"\nNOT LINEAR on {', '.join(bad)}: the measured margins there are not the loop's (see the caveats)"),
                 fontsize=9, color="firebrick" if bad else "black")
    p_mag, l_mag = fig.add_subplot(grid[0, 0]), fig.add_subplot(grid[0, 1])
    p_ph = fig.add_subplot(grid[1, 0], sharex=p_mag)
    l_ph = fig.add_subplot(grid[1, 1], sharex=p_mag)
    coh = fig.add_subplot(grid[2, 0], sharex=p_mag)
    cpl = fig.add_subplot(grid[2, 1], sharex=p_mag)
    for j, m in enumerate(ms.channels):
        fr, color = m.frf, f"C{j}"
        f = fr.frequency_hz
        for ax_m, ax_p, name in ((p_mag, p_ph, "plant"), (l_mag, l_ph, "open_loop")):
            ax_m.semilogx(f, db(fr.responses[name]), color=color, lw=1.1, label=f"{m.joint}, measured")
            ax_p.semilogx(f, phase_deg(fr.responses[name]), color=color, lw=1.1)
            if name in fr.model:
                ax_m.semilogx(f, db(fr.model[name]), color=color, ls="--", lw=0.8, label=f"{m.joint}, model")
                ax_p.semilogx(f, phase_deg(fr.model[name]), color=color, ls="--", lw=0.8)
        if m.margins.bandwidth_hz is not None:
            pm = m.margins.phase_margin_deg
            l_mag.axvline(m.margins.bandwidth_hz, color=color, lw=0.8, ls=":",
                          label=f"{m.joint}: bandwidth {m.margins.bandwidth_hz:.4g} Hz" + ("" if pm is None else f", PM {pm:.3g} deg"))
        coh.semilogx(f, fr.coherence, color=color, lw=1.0, label=m.joint)
    cp = ms.coupling
    with np.errstate(divide="ignore", invalid="ignore"):
        for j, b in enumerate(cp.joints):
            for i, a in enumerate(cp.joints):
                if i != j and np.any(np.abs(cp.plant[:, i, j]) > 0):
                    ratio = np.abs(cp.plant[:, i, j]) / np.abs(cp.plant[:, j, j])
                    cpl.semilogx(cp.frequency_hz, db(ratio), color=f"C{j}", lw=1.0, ls=("-", "-.", ":")[i % 3], label=f"{a} from {b}")
                if i != j and np.any(np.abs(cp.model_plant[:, i, j]) > 0):
                    model = np.abs(cp.model_plant[:, i, j]) / np.abs(cp.model_plant[:, j, j])
                    cpl.semilogx(cp.frequency_hz, db(model), color=f"C{j}", lw=0.7, ls="--", alpha=0.7, label=f"{a} from {b}, model")
    l_mag.axhline(0.0, color="0.5", lw=0.6)
    l_ph.axhline(-180.0, color="0.5", lw=0.6)
    for ax in (p_mag, l_mag, cpl):
        ax.set_ylabel("magnitude [dB]")
    for ax in (p_ph, l_ph):
        ax.set_ylabel("phase [deg]")
    coh.set_ylim(-0.02, 1.05)
    coh.set_ylabel("coherence")
    for ax in (coh, cpl):
        ax.set_xlabel("frequency [Hz]")
    p_mag.set_title("plant P_jj: joint j's command to its measured position (the other loops closed)", fontsize=8, loc="left")
    l_mag.set_title("open loop L_j: the loop broken at joint j's command, the others closed", fontsize=8, loc="left")
    coh.set_title("coherence of each joint's own experiment", fontsize=8, loc="left")
    cpl.set_title("coupling |P_ij| / |P_jj| of the plant matrix P = PS S^-1 (colour: the excited joint j)", fontsize=8, loc="left")
    for ax in (p_mag, p_ph, l_mag, l_ph, coh, cpl):
        ax.grid(True, which="both", lw=0.3, alpha=0.6)
        _legend_outside(ax)
    return fig


def save_frf(m: Any, path: Path, staged_for: Path | None = None) -> None:
    """Write `frf_figure` (`frf_channels_figure` for a measurement of several channels) as a PNG (as `save`)."""
    _write_png(frf_channels_figure(m) if hasattr(m, "channels") else frf_figure(m), path, staged_for)


def selection_figure(sel: Any):
    """The residual vibration of every shaper kind against the mode's frequency, with the threshold and the band."""
    from ..analysis.selection import vibration_curve

    md = sel.mode
    ratio = np.linspace(0.5, 1.5, 501)
    fig, ax = plt.subplots(figsize=(9, 5.5), constrained_layout=True)
    for i, c in enumerate(sel.candidates):
        if c.impulses is None:
            continue
        v = vibration_curve(c.impulses, md.frequency * ratio, md.damping)
        chosen = c.kind == sel.recommended
        ax.plot(md.frequency * ratio, 100 * v, lw=2.2 if chosen else 1.0, color=f"C{i}",
                label=f"{c.kind}: {c.duration:.3g} s" + (" (recommended)" if chosen else ""))
    ax.axhline(100 * sel.threshold, color="0.2", ls="--", lw=0.8, label=f"threshold {100 * sel.threshold:g} %")
    ax.axvspan(md.frequency * (1 - sel.band), md.frequency * (1 + sel.band), color="0.85", alpha=0.6, label=f"+-{100 * sel.band:g} % frequency error")
    ax.axvline(md.frequency, color="0.3", lw=0.6)
    ax.set_ylim(0, 100)
    ax.set_xlabel("mode frequency [Hz]")
    ax.set_ylabel("residual vibration [% of unshaped]")
    ax.set_title(f"shapers for the mode at {md.frequency:.4g} Hz, damping {md.damping:.3g} (from {md.source})", fontsize=9)
    ax.grid(True, lw=0.4, alpha=0.6)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.005, 1.0), frameon=False)
    return fig


def save_selection(sel: Any, path: Path, staged_for: Path | None = None) -> None:
    """Write `selection_figure` as a PNG (as `save`)."""
    _write_png(selection_figure(sel), path, staged_for)


# -- sweeps (ffbench sweep: histogram.png, sensitivity.png, grid.png) ----------------------------------


def _legend_outside(ax, **kw) -> None:
    """The axes' legend on their right, outside the plot: it never covers the data."""
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, frameon=False, **kw)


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
