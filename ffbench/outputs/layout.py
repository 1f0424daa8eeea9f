"""What a recording shows: the series and their colours, the blueprint, the documents, the 3D scene and the error bounds.

Read by both processes: the caller (`ffbench.outputs.recording`) and the writer
(`ffbench.outputs.rrd_writer`); it never imports rerun at module level.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Sequence

if TYPE_CHECKING:  # the calling process never imports rerun
    import rerun.blueprint as rrb

    from ..sim.runner import Result
    from ..scenario import Scenario
    from ..results.trace import Trace


TIMELINE = "sim_time"
WORLD_FPS = 50.0  # the 3D scene is sampled at this rate; the signals at the control rate


@dataclass(frozen=True)
class Series:
    """One trace column as a rerun scalar series."""

    column: str
    path: str
    label: str
    color: tuple[int, int, int]


SERIES: tuple[Series, ...] = (
    Series("setpoint", "signals/position/setpoint", "setpoint", (140, 140, 140)),
    Series("reference", "signals/position/reference", "feedback reference", (188, 189, 34)),
    Series("position", "signals/position/measured", "measured", (31, 119, 180)),
    Series("position_a", "signals/position/a", "mass A", (23, 190, 207)),
    Series("position_b", "signals/position/b", "mass B (load)", (255, 127, 14)),
    Series("setpoint_velocity", "signals/velocity/setpoint", "setpoint velocity", (140, 140, 140)),
    Series("velocity", "signals/velocity/measured", "measured velocity", (31, 119, 180)),
    Series("error", "signals/error", "error", (214, 39, 40)),
    Series("error_b", "signals/error_b", "error of B (load)", (255, 127, 14)),
    Series("force_feedback", "signals/force/feedback", "feedback", (148, 103, 189)),
    Series("force_feedforward", "signals/force/feedforward", "feedforward", (44, 160, 44)),
    Series("force", "signals/force/applied", "applied", (40, 40, 40)),
    Series("ff_acceleration", "signals/force/ff/acceleration", "ff acceleration", (23, 190, 207)),
    Series("ff_velocity", "signals/force/ff/velocity", "ff velocity", (188, 189, 34)),
    Series("ff_coulomb", "signals/force/ff/coulomb", "ff Coulomb", (140, 86, 75)),
    Series("ff_jerk", "signals/force/ff/jerk", "ff jerk", (247, 182, 210)),
    Series("ff_snap", "signals/force/ff/snap", "ff snap", (199, 199, 199)),
    Series("ff_inverse", "signals/force/ff/inverse", "ff sampled inverse", (31, 119, 180)),
    Series("ff_function", "signals/force/ff/function", "ff your function", (44, 160, 44)),
    Series("ff_learned", "signals/force/ff/learned", "ff learned (ILC)", (214, 39, 40)),
    Series("ff_disturbance", "signals/force/ff/disturbance", "ff measured disturbance", (140, 86, 75)),
    Series("force_disturbance", "signals/force/disturbance", "disturbance", (127, 127, 127)),
    Series("force_excitation", "signals/force/excitation", "excitation (ffbench frf)", (188, 189, 34)),
    Series("force_p", "signals/force/fb/p", "fb P", (227, 119, 194)),
    Series("force_i", "signals/force/fb/i", "fb I", (127, 127, 127)),
    Series("force_d", "signals/force/fb/d", "fb D", (255, 187, 120)),
)

#: The trace columns a recording reads (all that is sent to the writer), besides the user_<name> ones.
COLUMNS: tuple[str, ...] = ("t", *(s.column for s in SERIES))
USER_PREFIX = "user_"


TIP_SERIES: tuple[Series, ...] = (
    Series("tip_error", "signals/tip/error", "tool point error", (214, 39, 40)),
    *(Series(f"tip_{a}", f"signals/tip/{a}", f"tool point {a}", c) for a, c in zip("xyz", ((31, 119, 180), (44, 160, 44), (255, 127, 14)))),
    *(Series(f"tip_setpoint_{a}", f"signals/tip/setpoint_{a}", f"commanded {a}", (140, 140, 140)) for a in "xyz"),
)

#: The series each joint of a plant with several records (the parts of the forces and the feedback's reference are
#: a one-joint plant's: on the SCARA they would add a quarter to the encoding of every run).
JOINT_ROLES = frozenset({"setpoint", "position", "setpoint_velocity", "velocity", "error", "force_feedback", "force_feedforward", "force",
                         "force_disturbance", "force_excitation"})

#: How a joint's series of one role shade the joint's colour (+: towards white, -: towards black), so that a
#: joint's setpoint, feedback and feedforward stay told apart from its measured, error and applied lines.
_SHADES = {"setpoint": 0.55, "setpoint_velocity": 0.55, "force_feedback": -0.4, "force_feedforward": 0.35, "force_command": -0.2}


def _shade(color: tuple[int, int, int], amount: float) -> tuple[int, int, int]:
    target = 255 if amount > 0 else 0
    return tuple(int(round(c + abs(amount) * (target - c))) for c in color)


def series_of(chunk, joints: Sequence[str] = (), units: Sequence[str] = (), rotary: bool = False) -> list[Series]:
    """The series a stretch of trace has, each label naming its unit: those of `SERIES` for each joint (a plant with one
    joint is the N = 1 case: its paths ``signals/...``, a joint's of several ``signals/<joint>/...`` in the joint's
    colour), the tool point's, then a user's controller's signals (signals/user/<name>).

    Args:
        chunk: the columns (any mapping with ``in``).
        joints, units: the joints of a plant with several and their position units (empty: one joint).
        rotary: a plant with one joint that is a hinge (rad, N m).
    """
    from ..results.trace import column_unit, unit_of

    out = []
    for k, (j, u) in enumerate(zip(joints, units) if joints else [("", "rad" if rotary else "m")]):
        for s in SERIES:
            column = joint_column(s.column, j)
            if column not in chunk or (j and s.column not in JOINT_ROLES):
                continue
            if j:
                color = JOINT_PALETTE[k % len(JOINT_PALETTE)]
                out.append(Series(column, f"signals/{j}/{s.path[len('signals/'):]}", f"{j} {s.label} [{unit_of(s.column, u)}]",
                                  _shade(color, _SHADES[s.column]) if s.column in _SHADES else color))
            else:
                out.append(Series(column, s.path, f"{s.label} [{column_unit(column, rotary)}]", s.color))
    out += [Series(s.column, s.path, f"{s.label} [m]", s.color) for s in TIP_SERIES if s.column in chunk]
    return out + [Series(c, f"signals/user/{c[len(USER_PREFIX):]}", c[len(USER_PREFIX):], (100, 100, 100)) for c in chunk if c.startswith(USER_PREFIX)]


def joint_column(base: str, joint: str = "") -> str:
    """A trace column's name: `base` on a plant with one joint (the N = 1 case), ``<base>_<joint>`` for one of several."""
    return f"{base}_{joint}" if joint else base


def channels(trace: Trace, rotary: bool = False) -> list[tuple[str, str]]:
    """(joint, position unit: "m" or "rad") of each joint of a trace; ``[("", "m")]`` (or "rad") for a plant with one joint."""
    if trace.joints:
        return list(zip(trace.joints, trace.units))
    return [("", "rad" if rotary else "m")]


#: Colours of the joints of a plant with several (each joint its own, in plots and recordings alike).
JOINT_PALETTE = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (148, 103, 189), (140, 86, 75), (227, 119, 194), (188, 189, 34), (23, 190, 207))
#: Colours of the variants in the overlay plots of a multi-scenario recording.
PALETTE = ((214, 39, 40), (31, 119, 180), (44, 160, 44), (148, 103, 189), (255, 127, 14), (140, 86, 75), (227, 119, 194), (23, 190, 207), (188, 189, 34), (127, 127, 127))
BOUND_COLOR = (120, 120, 120)

# The 3D scene, in the models' geometry (models/*/ *.xml): box half sizes and where B is drawn.
_CART = (0.05, 0.04, 0.04)
_LOAD = (0.04, 0.035, 0.035)
_LOAD_OFFSET = 0.3  # mass_b body pos in models/two_mass/two_mass.xml
_HEIGHT = 0.05


def warn(message: str) -> None:
    print(f"ffbench: warning: {message}", file=sys.stderr, flush=True)


def prefix_of(name: str, several: bool) -> str:
    return f"{name}/" if several else ""


def _force_unit(unit: str) -> str:
    return "N m" if unit == "rad" else "N"


def blueprint(names: Sequence[str], load: Sequence[bool] = (), robots: Sequence[Sequence[str]] = (), layouts: Sequence[dict] = ()) -> rrb.Blueprint:
    """The default layout: the 3D scene beside stacked plots, one plot per quantity and unit (each view's name says
    its unit); several scenarios add a compare tab.

    Args:
        names: the scenarios, in order.
        load: per scenario, whether it is about the load B (see `target_is_b`):
            its variant's error and position in the compare tab are B's.
        robots: per scenario, its joints when it has several (else empty).
        layouts: per scenario, `_layout`'s: its joints with their units, the 3D view's eye, the error views' ranges.
    """
    import rerun.blueprint as rrb

    joints_of = list(robots) + [()] * (len(names) - len(robots))
    lay = [dict(x) for x in layouts] + [{} for _ in range(len(names) - len(layouts))]
    for i, (lt, joints) in enumerate(zip(lay, joints_of)):
        lt.setdefault("channels", [(j, "m") for j in joints] or [("", "m")])
        lt.setdefault("eye", None)
        lt.setdefault("ranges", {})

    def axis(lt: dict, unit: str):
        """The error axis spans the bound (+15 %): the error's scale, not the view's guess of it."""
        bound = lt["ranges"].get(unit)
        return rrb.ScalarAxis(range=(0.0 if unit == "tip" else -bound, bound)) if bound else None

    def scene(p: str, lt: dict) -> rrb.Spatial3DView:
        eye = lt["eye"]
        controls = None if eye is None else rrb.EyeControls3D(position=eye[0], look_target=eye[1], eye_up=(0.0, 0.0, 1.0))
        return rrb.Spatial3DView(name="scene", origin=f"/{p}world", eye_controls=controls)

    def side(p: str, lt: dict) -> rrb.Container:
        return rrb.Vertical(
            scene(p, lt),
            rrb.Tabs(rrb.TextDocumentView(name="metrics", origin=f"/{p}metrics"),
                     rrb.TextDocumentView(name="scenario", origin=f"/{p}scenario")),
            row_shares=[2, 1])

    def single(p: str, title: str, lt: dict) -> rrb.Container:
        chans = lt["channels"]
        if chans[0][0]:  # several joints: a view per quantity and unit, the units side by side
            units = list(dict.fromkeys(u for _, u in chans))

            def row(make) -> rrb.Container:
                views = [make(u, [j for j, ju in chans if ju == u]) for u in units]
                return views[0] if len(views) == 1 else rrb.Horizontal(*views)

            plots = rrb.Vertical(
                rrb.TimeSeriesView(name="tool point error [m]", origin=f"/{p}signals/tip", contents=["+ $origin/error", "+ $origin/error_bound/**"],
                                   axis_y=axis(lt, "tip")),
                row(lambda u, js: rrb.TimeSeriesView(name=f"joint errors [{u}]", origin=f"/{p}signals", axis_y=axis(lt, u),
                                                     contents=[q for j in js for q in (f"+ $origin/{j}/error", f"+ $origin/{j}/error_bound/**")])),
                row(lambda u, js: rrb.TimeSeriesView(name=f"joint {'angles' if u == 'rad' else 'positions'} [{u}]", origin=f"/{p}signals",
                                                     contents=[f"+ $origin/{j}/position/**" for j in js])),
                row(lambda u, js: rrb.TimeSeriesView(name=f"joint {'torques' if u == 'rad' else 'forces'} [{_force_unit(u)}]", origin=f"/{p}signals",
                                                     contents=[f"+ $origin/{j}/force/**" for j in js])))
            return rrb.Horizontal(side(p, lt), plots, column_shares=[1, 2], name=title)
        u = chans[0][1]
        f = _force_unit(u)
        plots = rrb.Vertical(
            rrb.TimeSeriesView(name=f"{'angle' if u == 'rad' else 'position'} [{u}]", origin=f"/{p}signals/position"),
            rrb.TimeSeriesView(
                name=f"error [{u}]",
                origin=f"/{p}signals",
                contents=["+ $origin/error", "+ $origin/error_b", "+ $origin/error_bound/**"],
                axis_y=axis(lt, u),
            ),
            rrb.TimeSeriesView(
                name=f"{'torques' if u == 'rad' else 'forces'} [{f}]",
                origin=f"/{p}signals/force",
                contents=["+ $origin/feedback", "+ $origin/feedforward", "+ $origin/applied", "+ $origin/disturbance"],
            ),
            rrb.TimeSeriesView(name=f"{'torque' if u == 'rad' else 'force'} parts [{f}]", origin=f"/{p}signals/force",
                               contents=["+ $origin/ff/**", "+ $origin/fb/**"]),
        )
        return rrb.Horizontal(side(p, lt), plots, column_shares=[1, 2], name=title)

    if len(names) == 1:
        return rrb.Blueprint(single("", names[0], lay[0]), collapse_panels=True)
    on_b = list(load) + [False] * (len(names) - len(load))
    # The compare tab: one view per quantity and unit (a robot is compared by its tool point's error, in m).
    errors: dict[str, list[str]] = {}
    forces: dict[str, list[str]] = {}
    positions: dict[str, list[str]] = {}
    for n, b, lt in zip(names, on_b, lay):
        j, u = lt["channels"][0]
        if j:
            errors.setdefault("m", []).append(f"+ /{n}/signals/tip/error")
            continue
        errors.setdefault(u, []).append(f"+ /{n}/signals/{'error_b' if b else 'error'}")
        forces.setdefault(_force_unit(u), []).append(f"+ /{n}/signals/force/applied")
        positions.setdefault(u, []).append(f"+ /{n}/signals/position/{'b' if b else 'measured'}")
    views = [rrb.TimeSeriesView(name=f"error, all variants [{u}]", origin="/", contents=c) for u, c in errors.items()]
    views += [rrb.TimeSeriesView(name=f"applied {'torque' if f == 'N m' else 'force'}, all variants [{f}]", origin="/", contents=c) for f, c in forces.items()]
    views += [rrb.TimeSeriesView(name=f"{'angle' if u == 'rad' else 'position'}, all variants [{u}]", origin="/", contents=c) for u, c in positions.items()]
    overlay = rrb.Vertical(*views, name="compare")
    return rrb.Blueprint(rrb.Tabs(overlay, *(single(f"{n}/", n, lt) for n, lt in zip(names, lay))), collapse_panels=True)


def metrics_markdown(result: Result) -> str:
    from ..results.metrics import unit

    s = result.scenario
    lines = [f"# {s.name}", "", s.description, "", "| metric | value | unit | bound |", "|---|---|---|---|"]
    for name, value in result.metrics.items():
        if value is not None:
            bound = s.expect.get(name)
            lines.append(f"| {name} | {value:.4g} | {unit(name, result.trace, s.plant.rotary)} | {'' if bound is None else f'{bound:.4g}'} |")
    if result.diverged:
        lines += ["", f"**Diverged at t = {result.diverged_at:.4g} s.**"]
    return "\n".join(lines)


def scenario_toml(s: Scenario) -> str:
    """The resolved scenario as TOML (unset optional keys are already left out)."""
    import tomli_w

    return tomli_w.dumps(s.to_dict())


@dataclass
class _Scene:
    """A plant drawn from its model's geoms, posed at the scene's frames from the trace's positions: a robot, or a rotary plant.

    Attributes:
        model, home: the compiled (true) model and its start pose.
        joints: (qpos address, trace column) of each joint the trace follows.
        shapes: the geoms drawn (`ffbench.plant.robot.shapes`).
        robot: the plant has several joints (its chunks carry every column and the joints' names).
    """

    model: Any
    home: Any
    joints: list
    shapes: list
    robot: bool
    units: tuple = ()  # each joint's position unit ("rad" or "m")
    started: bool = False
    recorded: frozenset | None = None  # a robot's columns that the recording logs (known from the first chunk)

    def message(self, chunk: Trace, zero: frozenset | Sequence[str] = ()) -> dict:
        """The chunk for the writer: the columns it records (not those zero by construction), and the geoms' poses
        at the scene's frames."""
        import numpy as np

        from ..plant.robot import geom_poses

        if self.robot:
            if self.recorded is None:  # every joint's columns of `SERIES`, the tool point's (what `series_of` logs)
                self.recorded = frozenset({"t", *(joint_column(b, j) for b in JOINT_ROLES for j in chunk.joints), *(s.column for s in TIP_SERIES)})
            out = {c: np.asarray(chunk[c]) for c in chunk if (c in self.recorded or c.startswith(USER_PREFIX)) and c not in zero}
            out["_joints"], out["_units"] = tuple(chunk.joints), tuple(chunk.units)
        else:
            out = {c: chunk[c] for c in chunk if (c in COLUMNS or c.startswith(USER_PREFIX)) and c not in zero}
        t, rate = chunk.t, chunk.rate
        step = max(1, round(rate / WORLD_FPS))
        idx = np.flatnonzero((np.round(t[0] * rate) + np.arange(len(t))) % step == 0) if len(t) else np.zeros(0, dtype=int)
        x = np.column_stack([chunk[c][idx] for _, c in self.joints]) if len(idx) else np.zeros((0, len(self.joints)))
        pos, quat = geom_poses(self.model, self.home, [a for a, _ in self.joints], x, [g[4] for g in self.shapes])
        out["_scene"] = {"idx": idx, "pos": pos, "quat": quat}
        if not self.started:
            out["_shapes"] = [g[:4] for g in self.shapes]
            self.started = True
        return out


def _scene_of(s: Scenario) -> _Scene | None:
    """The geometry scene of a scenario with several joints or a rotary plant (None: the sliding boxes of the linear plants)."""
    from .. import plant as plant_mod
    from ..plant import robot

    if s.plant.model in ("sliding_mass", "two_mass"):
        return None
    if robot.actuator_count(s) > 1:
        r = robot.build(s)
        return _Scene(r.model, r.home, [(a, f"position_{j}") for a, j in zip(r.qpos, r.joints)], robot.shapes(r.model), True, tuple(r.units))
    p = plant_mod.build(s)
    if not p.rotary:
        return None
    joints = [(p.qpos_a, "position_a"), (p.qpos_b, "position_b")] if p.two_mass else [(p.qpos_a, "position")]
    return _Scene(p.model, p.model.qpos0, joints, robot.shapes(p.model), False, ("rad",))


def error_bounds(result: Result) -> list[tuple[str, float, bool, str]]:
    """The ``[expect]`` bounds a recording draws on its error plots, as (entity path, bound, two-sided, metric).

    On a plant with one joint, the bound of the body the scenario is about (`target_is_b`) on ``signals/error_bound``:
    max_abs_error_b where the target is the load B (max_abs_error with feedback on B too, which is B's), else
    max_abs_error; none when only the other body's error is bounded. On several joints, each joint's
    max_abs_error_<joint> on ``signals/<joint>/error_bound`` and max_tip_error (a distance: upper only) on
    ``signals/tip/error_bound``.
    """
    s, tr = result.scenario, result.trace
    out = []
    if tr.joints:
        for j in tr.joints:
            if f"max_abs_error_{j}" in s.expect:
                out.append((f"signals/{j}/error_bound", float(s.expect[f"max_abs_error_{j}"]), True, f"max_abs_error_{j}"))
        if "max_tip_error" in s.expect and "tip_error" in tr:
            out.append(("signals/tip/error_bound", float(s.expect["max_tip_error"]), False, "max_tip_error"))
        return out
    from ..plant import target_is_b

    metric = _target_metric(s, "error_b" in tr and target_is_b(s, two_mass=True))
    return [] if metric is None else [("signals/error_bound", float(s.expect[metric]), True, metric)]


def _target_metric(s: Scenario, on_b: bool) -> str | None:
    """The bounded max error of the body a one-joint scenario is about (None: only the other body's is bounded)."""
    candidates = ("max_abs_error_b", "max_abs_error") if s.controller.measure == "b" else ("max_abs_error_b",) if on_b else ("max_abs_error",)
    return next((m for m in candidates if m in s.expect), None)


def _eye(scene: _Scene | None) -> tuple[list[float], list[float]] | None:
    """Where the 3D view looks from and at, so that the whole plant is in view at every pose: a sphere about the
    base's vertical axis that holds every drawn geom at the start pose (its joints turn about it), seen from 3 radii."""
    if scene is None or not scene.shapes:
        return None
    import mujoco
    import numpy as np

    m = scene.model
    d = mujoco.MjData(m)
    d.qpos[:] = scene.home
    mujoco.mj_forward(m, d)
    ids = [g[4] for g in scene.shapes]
    pos, r = d.geom_xpos[ids], m.geom_rbound[ids]
    axis = m.body_pos[1] if m.nbody > 1 else np.zeros(3)
    centre = np.array([axis[0], axis[1], 0.5 * (float(np.min(pos[:, 2] - r)) + float(np.max(pos[:, 2] + r)))])
    radius = 1.1 * float(np.max(np.linalg.norm(pos - centre, axis=1) + r))
    direction = np.array([1.0, -1.3, 0.8]) / np.linalg.norm([1.0, -1.3, 0.8])
    return [float(x) for x in centre + 3.0 * radius * direction], [float(x) for x in centre]


def _layout(s: Scenario, scene: _Scene | None, load: bool) -> dict:
    """What the blueprint needs of a scenario: its joints and their units, the 3D view's eye, its error views' ranges."""
    if scene is not None and scene.robot:
        chans = [(c[len("position_"):], u) for (_, c), u in zip(scene.joints, scene.units)]
    else:
        chans = [("", "rad" if scene is not None else "m")]
    ranges: dict[str, float] = {}
    for j, u in chans:
        metric = f"max_abs_error_{j}" if j else _target_metric(s, load)
        bound = s.expect.get(metric) if metric is not None else None
        if bound is not None and math.isfinite(bound) and bound > 0:
            ranges[u] = max(ranges.get(u, 0.0), 1.15 * float(bound))
    tip = s.expect.get("max_tip_error") if chans[0][0] else None
    if tip is not None and math.isfinite(tip) and tip > 0:
        ranges["tip"] = 1.15 * float(tip)
    return {"channels": chans, "eye": _eye(scene), "ranges": ranges}
