"""Metrics: scalar figures of a trace, the numbers ``[expect]`` bounds.

Every metric is non-negative, so an ``[expect]`` entry is always an upper
bound. A metric that does not apply (a phase that never occurs, the B mass of
a sliding mass) is None.
"""

from __future__ import annotations

import math
import re

import numpy as np

from .trace import PHASES, Trace, rotary_unit

_PHASE_METRICS = tuple(f"max_abs_error_{phase}" for phase in PHASES)

#: Metric name -> (unit, meaning); the unit is a linear plant's (a rotary plant's: `metric_unit`).
METRICS: dict[str, tuple[str, str]] = {
    "max_abs_error": ("m", "maximum abs(r - x) of the fed-back mass over the run"),
    "rms_error": ("m", "root mean square of r - x over the run"),
    "final_error": ("m", "abs(r - x) at the last tick"),
    "overshoot": ("m", "largest excursion of x beyond the setpoint's final value, in the direction of the last move, after it (None for a path that never rests)"),
    "travel": ("m", "largest abs(x - x(0)): how far the fed-back mass moved (0 when friction holds it)"),
    "max_abs_force": ("N", "maximum abs(applied force)"),
    "max_abs_force_feedback": ("N", "maximum abs(feedback force)"),
    "max_abs_force_feedforward": ("N", "maximum abs(feedforward force)"),
    "max_abs_error_a": ("m", "two_mass: maximum abs(r - x_a)"),
    "max_abs_error_b": ("m", "two_mass: maximum abs(r - x_b) (the load)"),
    "rms_error_b": ("m", "two_mass: root mean square of r - x_b"),
    "final_error_b": ("m", "two_mass: abs(r - x_b) at the last tick"),
    "residual_vibration": ("m", "peak-to-peak of the load's position (B for two_mass) from the end of the setpoint's motion to the end of the run"),
    "settling_time": ("s", "time from the end of the setpoint's motion until the load stays within analysis.settle_band of the setpoint (inf: not within the run)"),
    "move_time": ("s", "from the start to the end of the setpoint's motion"),
    "shaper_duration": ("s", "the shaper's move-time penalty: the time of its last impulse (0 without a shaper)"),
    **{name: ("m", f"maximum abs(r - x) while the setpoint is {name[len('max_abs_error_'):].replace('_', ' ')}")
       for name in _PHASE_METRICS},
}
#: Metrics of the tool point of a plant with several joints.
TIP_METRICS: dict[str, tuple[str, str]] = {
    "max_tip_error": ("m", "several joints: maximum distance between the commanded and the actual tool point"),
    "rms_tip_error": ("m", "several joints: root mean square of that distance"),
    "final_tip_error": ("m", "several joints: that distance at the last tick"),
}
METRICS.update(TIP_METRICS)
METRIC_NAMES = tuple(METRICS)

#: The metrics of one channel: a plant of one joint has them under these names, one of several joints as
#: ``<name>_<joint>`` (e.g. ``max_abs_error_elbow``, ``overshoot_elbow``), in the joint's units.
JOINT_METRICS: dict[str, tuple[str, str]] = {
    name: (("m or rad" if unit == "m" else "N or N m" if unit == "N" else unit), meaning)
    for name, (unit, meaning) in METRICS.items()
    if name not in TIP_METRICS and name not in ("max_abs_error_a", "max_abs_error_b", "rms_error_b", "final_error_b", "move_time", "shaper_duration")
}
#: Longest names first, so that max_abs_error_accelerating_elbow is the accelerating phase's metric of the joint elbow.
_JOINT_METRIC = re.compile(rf"({'|'.join(sorted(JOINT_METRICS, key=len, reverse=True))})_([A-Za-z][A-Za-z0-9_]*)")


def names(joints: tuple[str, ...] = (), tool: bool = False, two_body: bool = False) -> tuple[str, ...]:
    """The metrics a plant has: one joint's (`joints` empty), or each joint's with its suffix; the tool point's; the load's."""
    out = list(JOINT_METRICS) if not joints else list(joint_metric_names(joints))
    if two_body and not joints:
        out += ["max_abs_error_a", "max_abs_error_b", "rms_error_b", "final_error_b"]
    if tool:
        out += list(TIP_METRICS)
    return tuple(out) + ("move_time", "shaper_duration")


def joint_metric_names(joints) -> tuple[str, ...]:
    """The per-joint metric names of these joints."""
    return tuple(f"{m}_{j}" for j in joints for m in JOINT_METRICS)


def joint_of(name: str) -> str | None:
    """The joint a per-joint metric name is of (None: not one)."""
    if name in METRICS:
        return None
    match = _JOINT_METRIC.fullmatch(name)
    return match.group(2) if match else None


def is_metric(name: str) -> bool:
    """A metric name (a fixed one, or per joint) that `[expect]` can bound."""
    return name in METRICS or joint_of(name) is not None


def is_sweep_metric(name: str) -> bool:
    prefix, _, rest = name.partition("_")
    return prefix in SWEEP_PREFIXES and is_metric(rest)


def metric_unit(name: str, rotary: bool = False) -> str:
    """The unit of a metric, or of a sweep percentile of one (p95_max_abs_error): rad and N m for a rotary plant."""
    base = name.split("_", 1)[1] if name not in METRICS and name.split("_", 1)[0] in SWEEP_PREFIXES else name
    unit = METRICS[base][0]
    return rotary_unit(unit) if rotary else unit

#: Percentiles of a sweep that `[expect]` can bound: p50_max_abs_error, p95_..., p99_..., pmax_... (the worst).
SWEEP_PREFIXES = ("p50", "p95", "p99", "pmax")
SWEEP_METRIC_NAMES = tuple(f"{p}_{m}" for p in SWEEP_PREFIXES for m in METRIC_NAMES)


def _max_abs(x: np.ndarray) -> float | None:
    return float(np.max(np.abs(x))) if len(x) else None


def _rms(x: np.ndarray) -> float | None:
    return float(np.sqrt(np.mean(np.square(x)))) if len(x) else None


def _final(x: np.ndarray) -> float | None:
    return float(abs(x[-1])) if len(x) else None


def _overshoot(r: np.ndarray, x: np.ndarray) -> float | None:
    changes = np.flatnonzero(np.diff(r))
    if not len(changes) or changes[-1] + 2 >= len(r):
        return None
    last = changes[-1] + 1
    direction = np.sign(r[last] - r[last - 1])
    return float(max(0.0, np.max(direction * (x[last:] - r[last:]))))


def _motion_window(phase: np.ndarray) -> tuple[int, int] | None:
    """First moving tick and the first tick of the final rest, or None if the setpoint never comes to rest."""
    moving = np.flatnonzero(phase != 0)
    if not len(moving) or moving[-1] + 1 >= len(phase):
        return None
    return int(moving[0]), int(moving[-1]) + 1


def _vibration(t: np.ndarray, phase: np.ndarray, setpoint: np.ndarray, load: np.ndarray, settle_band: float) -> dict[str, float | None]:
    window = _motion_window(phase) if len(t) else None
    if window is None:
        return {"residual_vibration": None, "settling_time": None, "move_time": None}
    first, end = window
    after = load[end:]
    outside = np.flatnonzero(np.abs(setpoint[end:] - after) > settle_band)
    if not len(outside):
        settle = 0.0
    elif outside[-1] + 1 < len(after):
        settle = float(t[end + outside[-1] + 1] - t[end])
    else:
        settle = math.inf
    return {
        "residual_vibration": float(np.ptp(after)),
        "settling_time": settle,
        "move_time": float(t[end] - t[first]),
    }


def _channel(trace: Trace, col, settle_band: float) -> dict[str, float | None]:
    """The metrics of one channel, its columns read through `col(base)`."""
    e = trace[col("error")]
    position = trace[col("position")]
    out: dict[str, float | None] = {
        "max_abs_error": _max_abs(e),
        "rms_error": _rms(e),
        "final_error": _final(e),
        "overshoot": _overshoot(trace[col("setpoint")], position),
        "travel": _max_abs(position - position[0]) if len(trace) else None,
        "max_abs_force": _max_abs(trace[col("force")]),
        "max_abs_force_feedback": _max_abs(trace[col("force_feedback")]),
        "max_abs_force_feedforward": _max_abs(trace[col("force_feedforward")]),
    }
    two = "error_b" in trace
    out["max_abs_error_a"] = _max_abs(trace["error_a"]) if two else None
    out["max_abs_error_b"] = _max_abs(trace["error_b"]) if two else None
    out["rms_error_b"] = _rms(trace["error_b"]) if two else None
    out["final_error_b"] = _final(trace["error_b"]) if two else None
    load = trace["position_b"] if two else position
    out.update(_vibration(trace.t, trace["phase"], trace[col("setpoint")], load, settle_band))
    out["shaper_duration"] = None  # the runner's, from the scenario (here for the order of the metrics)
    phase = trace["phase"]
    for code, name in enumerate(_PHASE_METRICS):
        out[name] = _max_abs(e[phase == code])
    return out


def compute(trace: Trace, settle_band: float = 1e-3) -> dict[str, float | None]:
    """All metrics of a trace (see `METRICS`): a plant of one joint's under their names; of several joints, each joint's
    with its suffix (`JOINT_METRICS`), the tool point's and the move's timing, the one-joint names None (the joints' units differ).
    `shaper_duration` is the runner's, from the scenario."""
    if not trace.joints:
        out = _channel(trace, lambda base: base, settle_band)
    else:
        out = {name: None for name in METRIC_NAMES}
        for j in trace.joints:
            each = _channel(trace, lambda base: f"{base}_{j}", settle_band)
            out.update({f"{m}_{j}": each[m] for m in JOINT_METRICS})
        window = _motion_window(trace["phase"]) if len(trace) else None
        if window is not None:
            out["move_time"] = float(trace.t[window[1]] - trace.t[window[0]])
    out["shaper_duration"] = None
    for name in TIP_METRICS:
        out[name] = None
    if "tip_error" in trace:
        d = trace["tip_error"]
        out["max_tip_error"] = _max_abs(d)
        out["rms_tip_error"] = _rms(d)
        out["final_tip_error"] = _final(d)
    return out


def unit(name: str, trace: Trace | None = None, rotary: bool = False) -> str:
    """A metric's unit: for a per-joint metric the joint's (rad, m; N m, N) from the trace, else `metric_unit`'s."""
    joint = joint_of(name)
    if joint is None:
        return metric_unit(name, rotary) if name in METRICS or name.split("_", 1)[0] in SWEEP_PREFIXES else ""
    u = dict(zip(trace.joints, trace.units)).get(joint, "m") if trace is not None else "m"
    return metric_unit(name[: -len(joint) - 1], u == "rad")


def check_joint_names(joints: tuple[str, ...], src: str, path) -> None:
    """The joints' trace columns and metrics (``<base>_<joint>``) name one thing each: no joint makes another's name or a fixed one
    (checked where a run is prepared: `ffbench.sim.runner.prepare`)."""
    from ..errors import InputError
    from .trace import CHANNEL_COLUMNS, COLUMNS

    if len(joints) < 2:
        return
    for bases, fixed, what in ((CHANNEL_COLUMNS, COLUMNS, "trace column"), (JOINT_METRICS, METRICS, "metric")):
        seen: dict[str, str] = {}
        for joint in joints:
            for base in bases:
                name = f"{base}_{joint}"
                other = seen.get(name) or (name if name in fixed else None)
                if other is not None:
                    by = f"joint {seen[name]!r}'s" if name in seen else "the plant's"
                    raise InputError(src, "plant.model", f"{path}: joint {joint!r} would name its {what} {name!r} like {by} {what}: rename the joint")
                seen[name] = joint
