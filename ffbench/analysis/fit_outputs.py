"""What a fit writes: the fitted MJCF, the fitted scenario, the figure and the recording."""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np

from ..errors import InputError
from .fit_log import Log, PLANTS, _slope
from .fit_sim import MjcfSimulator

if TYPE_CHECKING:
    from .fit import Fit


def fitted_mjcf(path: str | Path, params: Sequence[str], values: dict[str, float], rate: float):
    """The MJCF with the fitted values (MjSpec.to_xml; its mesh and texture folders made absolute, so that it loads
    from anywhere) and the fitted plant as the fit simulated it."""
    sim = MjcfSimulator(path, params, rate)
    theta = np.array([values[k] for k in sim.keys])
    spec = sim.spec(theta)
    here = Path(path).resolve().parent
    spec.meshdir, spec.texturedir = (str(here / d) for d in (spec.meshdir, spec.texturedir))
    return spec.to_xml(), sim.model(theta)


def _move_limits(y: np.ndarray, rate: float) -> tuple[float, float, float]:
    """A move as large and fast as an encoder's: its range, its 95th-percentile speed and an acceleration to reach it."""
    k = np.arange(10, len(y) - 10)
    vmax = float(max(np.percentile(np.abs(_slope(y, k, rate)), 95), 1e-6))
    return float(np.ptp(y)), vmax, float(max(4 * vmax, 1e-6) * 2)


def scenario_dict(result: Fit, log: Log, name: str, source: str, model: tuple | None = None) -> dict:
    """A scenario on the fitted plant, ready to run: the log's rate and delay, feedforward from the fitted
    parameters (looking ahead by the delay), a move as large and fast as the log's, and for a lumped plant a
    [sweep] that varies each parameter uniformly over its 95 % interval (determined parameters only).

    model: for an MJCF, the fitted model's file name (beside the scenario) and plant (`fitted_mjcf`); its feedforward
    is the fitted model's inverse dynamics and its gains come from the mass matrix at the start pose.
    """
    v = result.values
    rate = result.rate
    def key(k: str) -> float | None:
        try:
            return float(log.keys[k]) if k in log.keys else None
        except ValueError:
            raise InputError(log.path, k, f"not a number: {log.keys[k]!r}") from None
    # PD at a fiftieth of the rate (at most 20 Hz), slower where the delay (plus the hold's half tick) would take
    # more than 35 deg of phase at the crossover (about 1.5 wn at damping 0.7)
    wn = min(2 * math.pi * min(rate / 50, 20.0), 0.4 / (result.delay + 0.5 / rate))
    undetermined = [kk for kk, p in result.parameters.items() if not p.determined]
    if model is None:
        # the moving mass (inertia): the whole of a two-body plant's
        mass = np.array([v.get("mass") or v.get("inertia") or v.get("mass_a", 0.0) + v.get("mass_b", 0.0) or v.get("inertia_a", 0.0) + v.get("inertia_b", 0.0)])
        ys = [log.position]
        plant = {"model": PLANTS[result.kind][1], **{kk: float(x) for kk, x in v.items()}}
        ff = {"mode": "gains", "kfa": float(mass[0]), "kfv": float(v.get("viscous", 0.0)), "kfc": float(v.get("coulomb", 0.0))}
    else:
        import mujoco

        file, built = model
        m, d = built.model, mujoco.MjData(built.model)
        d.qpos[:] = built.home
        mujoco.mj_forward(m, d)
        full = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, full)
        # the inertia each joint sees with the others free, 1 / (M^-1)_jj (below M_jj on a coupled arm): gains
        # designed on M_jj would put a joint's crossover higher than designed (3x on a two-link arm), past the delay's margin
        mass = 1.0 / np.diag(np.linalg.inv(full))[[c.dof_a for c in built.channels]]
        ys = [log.channel(c).position for c in range(len(log.driven))] if log.joints else [log.position]
        plant = {"model": file}
        ff = {"mode": "model", "hold_compensation": True}
        start = np.array([built.home[c.qpos_a] for c in built.channels])
    gains = [key("kp"), key("kv")]
    kp = gains[0] if gains[0] is not None else mass * wn**2
    kv = gains[1] if gains[1] is not None else 2 * 0.7 * mass * wn
    limits = np.array([_move_limits(y, rate) for y in ys])  # (channels, 3): distance, vmax, amax
    duration = round(0.2 + 2 * float(np.max(limits[:, 0] / limits[:, 1] + limits[:, 1] / limits[:, 2])) + 1.0, 3)
    one = len(ys) == 1
    if not one:  # several joints move to target positions, from the start pose
        limits[:, 0] += start
    joint = (lambda a: float(np.asarray(a).ravel()[0])) if one else (lambda a: [float(x) for x in np.broadcast_to(a, (len(ys),))])
    half = {kk: (p.high - p.value) for kk, p in result.parameters.items() if p.determined and p.high > p.value} if model is None else {}
    what = result.kind if model is None else Path(source).name
    return {
        "name": name,
        "description": (f"Fitted by ffbench fit to {Path(log.path).name} ({what}, delay {result.delay_ticks} ticks): validated at "
                        f"{result.fit_percent:.1f} % fit, max error {result.max_error:.3g} on the log's validation part (not this scenario's run)." + (f" Not determined by the log: {', '.join(undetermined)}." if undetermined else "")),
        "duration": duration,
        "plant": plant,
        "physics": {"friction": "stiff"},  # the friction model the fit identified with
        "trajectory": {"kind": "point_to_point", "order": 3, ("distance" if one else "target"): joint(limits[:, 0]), "max_velocity": joint(limits[:, 1]),
                       "max_acceleration": joint(limits[:, 2]), "max_jerk": joint(limits[:, 2] * 20), "start": 0.2, "back_and_forth": True, "pause": 0.3},
        "controller": {"rate": rate, "kp": joint(kp), "kv": joint(kv), "delay": result.delay},
        "feedforward": {**ff, "lookahead": result.delay},
        **({"sweep": {"samples": 20, "seed": 0, "vary": {f"plant.{kk}": float(h) for kk, h in half.items()}}} if half else {}),
    }


def figure(result: Fit, path: Path) -> None:
    """Measured against simulated positions over the validation part, and the residuals."""
    from ..outputs import plots  # noqa: F401  (the Agg backend)
    import matplotlib.pyplot as plt

    from ..files import atomic_path

    t, meas, sim, names = result.validation
    units = list(dict.fromkeys(result.outputs[n].get("unit", result.unit) for n in names))  # one pair of axes per unit
    fig, grid = plt.subplots(2, len(units), sharex=True, figsize=(9 if len(units) == 1 else 6 * len(units), 6), squeeze=False)
    for j, name in enumerate(names):
        unit = result.outputs[name].get("unit", result.unit)
        top, bottom = grid[:, units.index(unit)]
        line = top.plot(t, meas[:, j], label=f"{name} measured")[0]
        top.plot(t, sim[:, j], "--", color=line.get_color(), alpha=0.8, label=f"{name} simulated (fitted plant)")
        bottom.plot(t, meas[:, j] - sim[:, j], color=line.get_color(), label=f"{name}: {result.outputs[name]['fit_percent']:.1f} % fit")
    for c, unit in enumerate(units):
        grid[0, c].set_ylabel(f"position [{unit}]")
        grid[1, c].set_ylabel(f"measured - simulated [{unit}]")
        grid[1, c].set_xlabel("t [s]")
    for a in grid.ravel():
        a.legend(loc="best", fontsize=8)
        a.grid(True, alpha=0.3)
    fig.suptitle(f"validation of the fitted {Path(result.kind).name}: {result.fit_percent:.1f} % fit (the worst encoder's), delay {result.delay_ticks} ticks")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


def record(result: Fit, path: Path) -> None:
    """A rerun recording of the validation: measured and simulated positions and their difference."""
    import uuid

    import rerun as rr
    import rerun.blueprint as rrb

    from ..files import atomic_path

    t, meas, sim, names = result.validation
    bp = rrb.Blueprint(rrb.Vertical(rrb.TimeSeriesView(name="position: measured and simulated", origin="/fit/position"),
                                    rrb.TimeSeriesView(name="measured - simulated", origin="/fit/residual")), collapse_panels=True)
    with atomic_path(path) as tmp:
        rec = rr.RecordingStream("ffbench", recording_id=str(uuid.uuid4()))
        rec.set_sinks(rr.FileSink(str(tmp)), default_blueprint=bp)
        times = rr.TimeColumn("sim_time", duration=np.asarray(t, dtype=float) - float(t[0]))
        for j, name in enumerate(names):
            for what, values in (("measured", meas[:, j]), ("simulated", sim[:, j])):
                rec.send_columns(f"fit/position/{name}_{what}", indexes=[times], columns=rr.Scalars.columns(scalars=values))
            rec.send_columns(f"fit/residual/{name}", indexes=[times], columns=rr.Scalars.columns(scalars=meas[:, j] - sim[:, j]))
        rec.flush()
        rec.disconnect()
