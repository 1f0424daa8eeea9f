"""Run a scenario: scenario -> plant + setpoint + controller -> loop -> trace -> metrics."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from . import loop
from ..results import metrics
from .. import plant as plant_mod, scenario as scenario_mod
from ..plan import shaper as shaper_mod
from ..plan import Plan, design_notes, per_channel, plant_parameters, read_only, safe_plan, shaped, squeezed  # noqa: F401 (shaped: public)
from ..errors import InputError
from ..files import json_safe
from ..scenario import Scenario
from ..results.trace import Trace


@dataclass(frozen=True)
class Result:
    """The outcome of one run.

    Attributes:
        scenario: the resolved scenario (plant parameters as the model has them).
        trace: the time series.
        metrics: metric name -> value (None where it does not apply).
        shaper: the shaper's impulses and the mode they were designed for (None without a shaper).
    """

    scenario: Scenario
    trace: Trace
    metrics: Mapping[str, float | None]
    shaper: shaper_mod.Impulses | None = None

    @property
    def name(self) -> str:
        return self.scenario.name

    @property
    def diverged(self) -> bool:
        return self.trace.diverged

    @property
    def diverged_at(self) -> float | None:
        return self.trace.diverged_at

    def plot(self):
        """A matplotlib figure of the run: position, error with its bounds, forces (as ``ffbench run --plot``)."""
        from ..outputs import plots

        return plots.figure([self])

    def to_json(self) -> dict[str, Any]:
        """The JSON layout of ``ffbench run --json``: non-finite numbers as "inf"/"-inf"/null."""
        return json_safe(
            {
                "name": self.name,
                "scenario": self.scenario.to_dict(),
                "metrics": dict(self.metrics),
                "diverged": self.diverged,
                "diverged_at": self.diverged_at,
                "shaper": None if self.shaper is None else self.shaper.to_json(),
            }
        )



def gains_of(s: Scenario, plant: plant_mod.Plant | None = None) -> loop.Gains:
    """The loop's gains of a scenario, one value per channel of `plant` (None: one channel)."""
    c = s.controller
    n = 1 if plant is None else plant.n
    return loop.Gains(
        kp=per_channel(s, plant, "controller.kp"),
        kv=per_channel(s, plant, "controller.kv"),
        ki=per_channel(s, plant, "controller.ki"),
        rate=c.rate,
        delay_ticks=tuple(int(round(d * c.rate)) for d in per_channel(s, plant, "controller.delay")),
        force_limit=per_channel(s, plant, "controller.force_limit"),
        steps_per_tick=s.steps_per_tick,
        divergence_limit=s.physics.divergence_limit,
        measure_b=(c.measure == "b",) * n,
        resolution=per_channel(s, plant, "sensor.resolution"),
        velocity_difference=(s.sensor.velocity == "difference",) * n,
    )


def _columns(ready: "Prepared", data: loop.LoopData, k0: int, k1: int, signals: Mapping[str, np.ndarray] = {},
             excitation: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """The trace columns of ticks k0 .. k1-1, elementwise from the loop's data (so any slice equals the whole's).

    One set of columns per channel: base names for one joint, ``<base>_<joint>`` for several.
    """
    s, plant, plan = ready.scenario, ready.plant, ready.plan
    c, ref, sl = s.controller, plan.ref, slice(k0, k1)
    gains = ready.gains
    several = plant.n > 1
    cols: dict[str, np.ndarray] = {"t": plan.t[sl]}
    for j in range(plant.n):
        nm = (lambda base: f"{base}_{plant.joints[j]}") if several else (lambda base: base)
        x, xm, v = data.x[sl, j], data.xm[sl, j], data.v[sl, j]
        r = ref.position[sl, j]
        ex = plan.reference[sl, j] - xm
        cols.update({
            nm("setpoint"): r,
            nm("setpoint_velocity"): ref.velocity[sl, j],
            nm("setpoint_acceleration"): ref.acceleration[sl, j],
            nm("setpoint_jerk"): ref.jerk[sl, j],
            nm("setpoint_snap"): np.broadcast_to(ref.snap, ref.position.shape)[sl, j].astype(float),
            nm("reference"): plan.reference[sl, j],
            nm("reference_velocity"): plan.reference_velocity[sl, j],
            nm("position"): x,
            nm("sensor_position"): xm,
            nm("velocity"): v,
            nm("error"): r - x,
        })
        if data.feedback is None:
            cols[nm("force_p")] = gains.kp[j] * ex
            cols[nm("force_i")] = gains.ki[j] / c.rate * data.integral[sl, j]
            cols[nm("force_d")] = gains.kv[j] * (plan.reference_velocity[sl, j] - v)
            cols[nm("force_feedback")] = cols[nm("force_p")] + cols[nm("force_i")] + cols[nm("force_d")]
        else:  # the user's law: its output is the feedback
            cols[nm("force_feedback")] = data.feedback[sl, j]
        cols.update({nm(part): values[sl, j] for part, values in plan.ff_parts.items()})
        cols[nm("force_feedforward")] = plan.ff[sl, j] if data.compensation is None else plan.ff[sl, j] - data.compensation[sl, j]
        if data.disturbance is not None:
            cols[nm("force_disturbance")] = data.disturbance[sl, j]
        if excitation is not None:
            cols[nm("force_excitation")] = excitation[sl, j]
        cols[nm("force_command")] = data.command[sl, j]
        cols[nm("force")] = data.applied[sl, j]
    for signal, values in signals.items():
        cols[f"user_{signal}"] = values[sl]
    cols["phase"] = plan.phase[sl]
    if plant.two_mass:
        x, y, r = data.x[sl, 0], data.y[sl, 0], ref.position[sl, 0]
        xa, xb = (y, x) if c.measure == "b" else (x, y)
        cols.update(position_a=xa, position_b=xb, error_a=r - xa, error_b=r - xb)
    if plan.tip_setpoint is not None:
        from ..plant import robot

        full = None if data.qpos is None else data.qpos[sl]
        tip = robot.tool_positions(plant.model, plant.home, plant.qpos, data.x[sl], plant.tool, full)
        want = plan.tip_setpoint[sl]
        for i, a in enumerate("xyz"):
            cols[f"tip_{a}"] = tip[:, i]
        for i, a in enumerate("xyz"):
            cols[f"tip_setpoint_{a}"] = want[:, i]
        cols["tip_error"] = np.linalg.norm(want - tip, axis=1)
    return cols


#: Called during a run with each new stretch of the trace, in order (for streaming).
OnChunk = Callable[[Trace], None]


@dataclass(frozen=True)
class Prepared:
    """A scenario ready to run: its plant compiled and everything open loop planned.

    Building it does all that can fail before the simulation (the model, the
    setpoint, the shapers, the feedforward design), so that several scenarios
    can be checked before any runs.

    Attributes:
        scenario: the scenario.
        plant: the compiled plant (N channels).
        plan: the setpoint, reference and feedforward at every tick.
        notes: warnings about the design (e.g. a load-side inverse on a setpoint without a finite snap).
        law: the user's controller (None: the built-in PD(+I)).
    """

    scenario: Scenario
    plant: plant_mod.Plant
    plan: Plan
    notes: tuple[str, ...] = ()
    law: Any = None

    @property
    def robot(self) -> plant_mod.Plant:
        return self.plant

    @property
    def gains(self) -> loop.Gains:
        return gains_of(self.scenario, self.plant)


#: A plant of several joints is prepared like any other.
PreparedJoints = Prepared


def _controller_of(s: Scenario, controller: Any) -> Any:
    """The user's law: the object given, or the scenario's controller.law built with its params (None: the built-in PD)."""
    from .usercode import UserCodeError, describe, load_object, refused

    if controller is None and s.controller.law is None:
        return None
    key = "controller.law"
    if controller is None:
        target = load_object(s.controller.law, s.source, key)
        params = dict(s.controller.params or {})
        if isinstance(target, type):
            why = refused(target, params)
            if why is not None:
                raise InputError(s.source, "controller.params", f"{s.controller.law} does not take these parameters: {why}")
            try:
                controller = target(**params)
            except (Exception, SystemExit) as exc:  # the parameters fit: what failed is the law's own code (kp = [1, 2] where it wants a number)
                raise UserCodeError(s.source, key, "constructing it", describe(exc), exc) from None
        elif params:
            raise InputError(s.source, "controller.params", f"{s.controller.law} is not a class: it takes no parameters")
        else:
            controller = target
        if not callable(controller):
            raise InputError(s.source, key, f"{s.controller.law} is {type(controller).__name__} {controller!r:.40}, not a law: give a class, "
                             "or a callable law(k, reading) -> force (see ffbench.protocols.Controller)")
    if not callable(controller):
        raise TypeError(f"controller: expected a callable law(k, reading) -> force (see ffbench.protocols.Controller), got {type(controller).__name__}")
    return controller


def _check_expect(s: Scenario, plant: plant_mod.Plant) -> None:
    """Every `[expect]` key names a metric this plant has."""
    applies = set(metrics.names(plant.joints if plant.n > 1 else (), plant.tool is not None, plant.two_mass))
    for key in s.expect:
        name = key.split("_", 1)[1] if key.split("_", 1)[0] in metrics.SWEEP_PREFIXES and not metrics.is_metric(key) else key
        if name in applies:
            continue
        joint = metrics.joint_of(name)
        if plant.n == 1 and joint is not None:
            raise InputError(s.source, f"expect.{key}", f"a metric of joint {joint!r}, but the plant has one joint: bound {name[: -len(joint) - 1]}")
        if plant.n > 1 and joint is not None and joint not in plant.joints:
            raise InputError(s.source, f"expect.{key}", f"no joint {joint!r} (the joints: {', '.join(plant.joints)})")
        if name in metrics.TIP_METRICS:
            raise InputError(s.source, f"expect.{key}", f"{name} is a tool point's: this model has no tool site" + (" (bound max_abs_error)" if plant.n == 1 else ""))
        if plant.n > 1:
            raise InputError(s.source, f"expect.{key}", f"{name} does not apply to a model with several joints (bound max_tip_error or a joint's metric, "
                             f"e.g. max_abs_error_{plant.joints[0]})")
        raise InputError(s.source, f"expect.{key}", f"{name} does not apply to this plant")


def prepare(s: Scenario, learned: np.ndarray | None = None, controller: Any = None, feedforward: Callable | None = None,
            setpoint: Any = None, on_chunk: Any = None) -> Prepared:
    """Compile the plant and plan the run (see `Prepared`); raises `InputError` for what cannot run.

    `controller`, `feedforward` and `setpoint` are the user's own (see
    `ffbench.protocols`); each replaces the scenario's.
    """
    from .usercode import load_object

    if not isinstance(s, Scenario):
        raise TypeError(f"expected an ffbench Scenario (ffbench.load(path) or ffbench.from_dict(data) makes one), got {type(s).__name__}")
    if setpoint is not None and not (hasattr(setpoint, "sample") and hasattr(setpoint, "end")):
        raise TypeError(f"setpoint: expected an object with .end [s] and .sample(t) -> Samples (see ffbench.plan.setpoint.Setpoint), got {type(setpoint).__name__}")
    if feedforward is not None and not callable(feedforward):
        raise TypeError(f"feedforward: expected a callable fn(setpoint, plant, **params) -> forces, got {type(feedforward).__name__}")
    if on_chunk is not None and not callable(on_chunk):
        raise TypeError(f"on_chunk: expected a callable, called with each new stretch of the trace, got {type(on_chunk).__name__}")
    plant = plant_mod.build(s)
    metrics.check_joint_names(plant.joints, s.source, plant_mod.model_path(s.plant.model, s.source))
    _check_expect(s, plant)
    if learned is not None:
        raw = np.asarray(learned) if not isinstance(learned, str) else np.asarray([learned])
        if raw.dtype.kind not in "iuf":
            raise InputError(s.source, "learned", f"expected {s.n_ticks} forces as numbers, got an array of {raw.dtype}")
        with np.errstate(over="ignore"):
            try:
                learned = raw.astype(float)
            except OverflowError:
                learned = np.full(raw.shape, np.inf)
        shapes = ((s.n_ticks,),) * (plant.n == 1) + ((s.n_ticks, plant.n),)
        if learned.shape not in shapes or not np.all(np.isfinite(learned)):
            raise InputError(s.source, "learned", f"expected {s.n_ticks} finite forces (one per control tick{'' if plant.n == 1 else ' and joint'}), "
                             f"got an array of shape {learned.shape}" + ("" if learned.shape not in shapes else " with non-finite values"))
    if feedforward is None and s.feedforward.mode == "function":
        feedforward = load_object(s.feedforward.function, s.source, "feedforward.function")
        if not callable(feedforward):
            raise InputError(s.source, "feedforward.function", f"{s.feedforward.function} is not callable")
    law = _controller_of(s, controller)
    ready = Prepared(s, plant, safe_plan(s, plant, learned, feedforward, setpoint), design_notes(s, plant))
    return dataclasses.replace(ready, law=law) if law is not None else ready


def _extras(ready: Prepared) -> tuple[loop.Extras | None, Any]:
    """The loop's extras for a prepared run (a law, disturbances), and the law's RunInfo."""
    from ..protocols import Reading, RunInfo
    from .usercode import UserCodeError, describe

    s, plan, dist, plant = ready.scenario, ready.plan, ready.plan.disturbance, ready.plant
    if ready.law is None and not dist.any:
        return None, None
    info = None
    if ready.law is not None:
        info = RunInfo(rate=s.controller.rate, delay_ticks=s.delay_ticks, plant=plant_parameters(plant),
                       kind=plant.kind, measure=s.controller.measure, setpoint=read_only(squeezed(plant, plan.ref)), n_ticks=s.n_ticks,
                       joints=plant.joints, units=plant.units)
        reset = getattr(ready.law, "reset", None)
        if reset is not None:
            try:
                reset(info)
            except (Exception, SystemExit) as exc:
                raise UserCodeError(s.source, "controller.law", "in reset(info), before the run", describe(exc), exc) from None
    return loop.Extras(law=ready.law, reading=Reading(), info=info, setpoint=plan.ref, reference_velocity=plan.reference_velocity,
                       force_a=dist.on_a, force_b=dist.on_b, ripples=dist.ripples), info


def zero_columns(ready: Prepared) -> tuple[str, ...]:
    """Trace columns that are zero at every tick of this run, known before it runs: the feedforward parts its
    design has none of, and the integral part without integral action (the recording leaves them out)."""
    plant, plan = ready.plant, ready.plan
    out = []
    for j in range(plant.n):
        nm = (lambda base: f"{base}_{plant.joints[j]}") if plant.n > 1 else (lambda base: base)
        out += [nm(part) for part, values in plan.ff_parts.items() if not np.any(values[:, j])]
        if ready.gains.ki[j] == 0 and ready.law is None:
            out.append(nm("force_i"))
    return tuple(out)


def run(s: Scenario | Prepared, on_chunk: OnChunk | None = None, learned: np.ndarray | None = None, *,
        controller: Any = None, feedforward: Callable | None = None, setpoint: Any = None, excitation: np.ndarray | None = None) -> Result:
    """Simulate a validated scenario and measure it.

    Args:
        s: the scenario (or one already prepared by `prepare`).
        on_chunk: if given, called during the run with consecutive pieces of
            the trace as they are simulated (about four times a second of wall
            time), and with the last piece at the end; the pieces together
            equal the result's trace, sample for sample.
        learned: an extra feedforward force at each tick [N] ((ticks,) for one joint, (ticks, N) for several).
        controller: your own feedback law (`ffbench.protocols.Controller`), instead of the PD(+I).
        feedforward: your own feedforward function (`ffbench.protocols.FeedforwardFunction`).
        setpoint: your own setpoint (`ffbench.plan.setpoint.Setpoint`), instead of [trajectory].
        excitation: a force added to the command at each tick before the delay line [N]
            ((ticks,) or (ticks, N); `ffbench.analysis.frequency`'s excitation; trace column ``force_excitation``).

    Raises:
        InputError: for a scenario that cannot run.
        UserCodeError: the user's law or feedforward function failed; ``.result``
            holds the run up to the tick where it did.
    """
    from .usercode import UserCodeError

    custom = learned is not None or controller is not None or feedforward is not None or setpoint is not None
    if on_chunk is not None and not callable(on_chunk):
        raise TypeError(f"on_chunk: expected a callable, called with each new stretch of the trace, got {type(on_chunk).__name__}")
    if isinstance(s, Prepared) and not custom:
        ready = s
    else:
        ready = prepare(s.scenario if isinstance(s, Prepared) else s, learned, controller, feedforward, setpoint, on_chunk)
    s, plant, plan = ready.scenario, ready.plant, ready.plan
    c, gains = s.controller, ready.gains
    if excitation is not None:
        excitation = np.asarray(excitation, dtype=float)
        shapes = ((s.n_ticks,),) * (plant.n == 1) + ((s.n_ticks, plant.n),)
        if excitation.shape not in shapes or not np.all(np.isfinite(excitation)):
            raise InputError(s.source, "excitation", f"expected {s.n_ticks} finite forces (one per control tick{'' if plant.n == 1 else ' and joint'}), "
                             f"got an array of shape {excitation.shape}")
        excitation = excitation.reshape(s.n_ticks, plant.n)
    extras, info = _extras(ready)
    trace_of = lambda cols, **kw: Trace(cols, rate=c.rate, joints=plant.joints if plant.n > 1 else (), units=plant.units if plant.n > 1 else (), **kw)  # noqa: E731
    signals_of = lambda: info._signals if info is not None and info._signals is not None else {}  # noqa: E731
    sent = 0

    def chunk(data: loop.LoopData, diverged_at: float | None = None) -> None:
        nonlocal sent
        if on_chunk is not None and data.ticks > sent:
            on_chunk(trace_of(_columns(ready, data, sent, data.ticks, signals_of(), excitation), diverged_at=diverged_at))
            sent = data.ticks

    with np.errstate(over="ignore", invalid="ignore"):  # a force that overflows is a divergence the loop reports
        open_loop = plan.ff if ready.law is not None else np.array(gains.kp) * plan.reference + np.array(gains.kv) * plan.reference_velocity + plan.ff
    noise = None
    levels = per_channel(s, plant, "sensor.noise")
    if any(levels):
        noise = np.zeros((s.n_ticks, plant.n))
        for j, level in enumerate(levels):  # joint j's noise from seed + j: the same as a one-joint run seeded so
            if level:
                noise[:, j] = np.random.default_rng(s.sensor.seed + j).normal(0.0, level, s.n_ticks)
    data = loop.run(plant, gains, plan.reference, open_loop, progress=chunk if on_chunk else None, noise=noise, extras=extras,
                    excitation=excitation, hold=plan.hold)
    at = float(plan.t[min(data.ticks, len(plan.t) - 1)])
    diverged_at = at if data.diverged else None
    chunk(data, diverged_at)
    trace = trace_of(_columns(ready, data, 0, data.ticks, signals_of(), excitation), diverged_at=diverged_at,
                     divergence=data.reason, interrupted_at=at if data.interrupted else None)
    measured = metrics.compute(trace, settle_band=s.analysis.settle_band)
    measured["shaper_duration"] = max((imp.duration for imp in plan.shapers if imp is not None), default=0.0)
    result = Result(scenario=s.replace(plant=plant.params), trace=trace, metrics=measured, shaper=plan.shaper)
    if data.failure is not None:
        problem, original = data.failure
        err = UserCodeError(s.source, "controller.law", f"tick {data.ticks} (t = {at:.6g} s)", problem, original)
        err.result = result
        raise err
    return result


def whole(result: Result) -> Result:
    """The result of a run that a study builds on (tune, learn, frf): a run cut by Ctrl-C or SIGTERM is no result, it is the interruption."""
    if result.trace.interrupted_at is not None:
        raise KeyboardInterrupt
    return result


def load(path: str | Path, overrides: Sequence[str] = ()) -> Scenario:
    """Load a scenario file, or a shipped scenario by name (see `ffbench.scenario.load`)."""
    from .. import resources

    if isinstance(path, str) and not Path(path).exists() and (shipped := resources.shipped_scenario(path)) is not None:
        path = shipped
    return scenario_mod.load(path, overrides)


def from_dict(raw: Mapping[str, Any], name: str = "scenario") -> Scenario:
    """Build a scenario from a dict in the TOML layout."""
    return scenario_mod.from_dict(raw, source="<dict>", default_name=name)


