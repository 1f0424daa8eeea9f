"""One engine for every plant: what it must keep and what it must give every plant.

The baseline table (tests/data/baseline_metrics.json) holds every shipped and
example scenario's metrics as measured before the one-joint and the
several-joint engines became one (how it was taken: tests/data/take_baseline.py).
It is a regression reference for the refactor, not a physics reference: the
physics of these numbers is checked against independent references elsewhere
(test_loop_physics, test_robot, test_flexible, ...).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

import ffbench
from ffbench import resources

ROOT = Path(__file__).resolve().parent.parent
BASELINE = json.loads((ROOT / "tests" / "data" / "baseline_metrics.json").read_text())


def _path(key: str) -> Path:
    return ROOT / "examples" / f"{key.split('/', 1)[1]}.toml" if key.startswith("examples/") else resources.SCENARIOS_DIR / f"{key}.toml"


@pytest.mark.parametrize("key", sorted(BASELINE))
def test_every_shipped_scenario_gives_the_metrics_it_gave_before(key):
    before = BASELINE[key]
    after = ffbench.run(ffbench.load(str(_path(key)))).metrics
    for metric, text in before.items():
        if text is None:
            continue
        want = float(text)
        got = after.get(metric)
        assert got is not None, f"{key}: {metric} was {want!r}, now missing"
        if math.isinf(want):
            assert got == want, f"{key}: {metric} was {want!r}, now {got!r}"
        else:
            assert got == pytest.approx(want, rel=1e-9, abs=1e-15), f"{key}: {metric} was {want!r}, now {got!r}"


# -- every feature on every plant: an XY stage is two sliding masses ------------------------------

XY = """<mujoco>
  <worldbody>
    <body name="x"><inertial pos="0 0 0" mass="3" diaginertia="1 1 1"/><joint name="x" type="slide" axis="1 0 0" damping="2"/>
      <body name="y"><inertial pos="0 0 0" mass="1" diaginertia="1 1 1"/><joint name="y" type="slide" axis="0 1 0" damping="0.5"/></body>
    </body>
  </worldbody>
  <actuator><motor joint="x"/><motor joint="y"/></actuator>
</mujoco>"""
#: The one-joint plant each joint of XY is: x carries both bodies (4 kg) against its damping, y its own.
AXES = ({"mass": 4.0, "viscous": 2.0, "coulomb": 0.0}, {"mass": 1.0, "viscous": 0.5, "coulomb": 0.0})


class PD:
    """The built-in PD written as a user's law: a float for one joint, an array of forces for several."""

    def __init__(self, kp, kv) -> None:
        self.kp, self.kv = np.asarray(kp, dtype=float), np.asarray(kv, dtype=float)

    def reset(self, info) -> None:
        self.joints = info.joints

    def __call__(self, k, rd):
        out = self.kp * (rd.reference - rd.position) + self.kv * (rd.reference_velocity - rd.velocity)
        return float(out) if out.ndim == 0 else out


def acceleration_ff(sp, plant, kfa):
    """A feedforward function: kfa times the setpoint's acceleration ((ticks,) for one joint, (ticks, joints) for several)."""
    return np.asarray(kfa) * sp.acceleration


class Column:
    """One joint of a setpoint of several, as a one-joint setpoint."""

    def __init__(self, sp, j: int) -> None:
        self.sp, self.j, self.end = sp, j, sp.end

    def sample(self, t):
        return self.sp.sample(t).joint(self.j)


def _xy(tmp_path: Path) -> dict:
    path = tmp_path / "xy.xml"
    path.write_text(XY)
    return {
        "name": "xy", "duration": 3.0, "plant": {"model": str(path)},
        "trajectory": {"order": 3, "target": [0.3, 0.1], "start": 0.2, "max_velocity": [0.2, 0.2], "max_acceleration": [0.5, 0.5], "max_jerk": [5.0, 5.0]},
        "controller": {"kp": [400.0, 100.0], "kv": [40.0, 10.0], "delay": [0.002, 0.001]},
        "feedforward": {"mode": "function", "function": "unused.py:f", "params": {"kfa": [4.0, 1.0]}},
        "shaper": {"kind": "zvd", "frequency": [2.0, 3.0], "damping": [0.1, 0.05]},
        "sensor": {"noise": [1e-6, 2e-6], "resolution": [1e-7, 1e-7], "velocity": "difference", "seed": 5},
        "disturbance": [{"kind": "step", "force": 0.5, "start": 1.0, "on": "x"},
                        {"kind": "sine", "force": 0.2, "frequency": 1.5, "on": "y"},
                        {"kind": "ripple", "force": 0.1, "pitch": 0.02, "on": "y", "measured": True}],
    }


def test_an_xy_stage_with_every_feature_on_is_two_one_joint_runs(tmp_path):
    """Shaper, sensor (noise, quantisation, velocity by difference), disturbances (step, sine, measured ripple), a law
    and a feedforward function, all per joint: each joint of the XY stage equals the one-joint sliding mass it is."""
    raw = _xy(tmp_path)
    xy = ffbench.from_dict(raw)
    kp, kv = raw["controller"]["kp"], raw["controller"]["kv"]
    r = ffbench.run(xy, controller=PD(kp, kv), feedforward=acceleration_ff)
    tr = r.trace
    assert tr.joints == ("x", "y") and not r.diverged
    assert r.scenario.sensor.seed == 5
    from ffbench.plan.setpoint import JointMove, joint_space

    tr_ = raw["trajectory"]
    base = joint_space([JointMove(3, np.zeros(2), np.array(tr_["target"]), np.array(tr_["max_velocity"]), np.array(tr_["max_acceleration"]),
                                  np.array(tr_["max_jerk"]), np.full(2, np.inf))], tr_["start"], [0.0])
    for j, name in enumerate("xy"):
        one = {
            "name": name, "duration": 3.0, "plant": {"model": "sliding_mass", **AXES[j]},
            "controller": {"kp": kp[j], "kv": kv[j], "delay": raw["controller"]["delay"][j]},
            "feedforward": {"mode": "function", "function": "unused.py:f", "params": {"kfa": raw["feedforward"]["params"]["kfa"][j]}},
            "shaper": {"kind": "zvd", "frequency": raw["shaper"]["frequency"][j], "damping": raw["shaper"]["damping"][j]},
            "sensor": {"noise": raw["sensor"]["noise"][j], "resolution": 1e-7, "velocity": "difference", "seed": 5 + j},
            "disturbance": [{**d, "on": "a"} for d in raw["disturbance"] if d["on"] == name],
        }
        single = ffbench.run(ffbench.from_dict(one), controller=PD(kp[j], kv[j]), feedforward=acceleration_ff, setpoint=Column(base, j))
        for column in ("setpoint", "position", "sensor_position", "force_feedback", "force_feedforward", "force_disturbance", "force"):
            a, b = tr[f"{column}_{name}"], single.trace[column]
            peak = max(1e-12, float(np.max(np.abs(b))))
            assert np.max(np.abs(a - b)) <= 1e-9 * peak, f"joint {name}, {column}: {np.max(np.abs(a - b)):.3g} against a peak of {peak:.3g}"
        for metric in ("max_abs_error", "overshoot", "settling_time", "max_abs_error_accelerating"):
            assert r.metrics[f"{metric}_{name}"] == pytest.approx(single.metrics[metric], rel=1e-6, abs=1e-12), f"{metric}_{name}"
    # The shaper stretched each joint's move by its own impulses' span; the longest is the run's.
    from ffbench.plan import shaper

    assert r.metrics["shaper_duration"] == pytest.approx(max(shaper.impulses("zvd", f, z).duration for f, z in ((2.0, 0.1), (3.0, 0.05))), rel=1e-12)


# -- the SCARA: the features of one joint, on three ----------------------------------------------


def _scara(name: str, *overrides: str):
    return ffbench.load(resources.SCENARIOS_DIR / f"{name}.toml", list(overrides))


def test_the_builtin_pd_written_as_a_law_is_the_builtin_loop_on_the_scara():
    # scara-decentralised's quill integrates; the law here is a PD: compare without ki.
    s0 = _scara("scara-decentralised", "controller.ki=[0, 0, 0]")
    builtin, law = ffbench.run(s0), ffbench.run(s0, controller=PD(s0.controller.kp, s0.controller.kv))
    for j in ("shoulder", "elbow", "quill"):
        a, b = builtin.trace[f"position_{j}"], law.trace[f"position_{j}"]
        assert np.max(np.abs(a - b)) <= 1e-12 * max(1.0, float(np.max(np.abs(a)))), j
        assert np.max(np.abs(builtin.trace[f"force_{j}"] - law.trace[f"force_{j}"])) <= 1e-9, j
    assert law.metrics["max_tip_error"] == pytest.approx(builtin.metrics["max_tip_error"], rel=1e-9)


def test_a_feedforward_function_equal_to_the_gains_gives_the_scaras_trace():
    s = _scara("scara-decentralised")
    kfa, kfv, kfc = (np.array(getattr(s.feedforward, k)) for k in ("kfa", "kfv", "kfc"))
    builtin = ffbench.run(s)

    def gains(sp, plant):
        assert sp.acceleration.shape == (s.n_ticks, 3) and not sp.acceleration.flags.writeable
        return kfa * sp.acceleration + kfv * sp.velocity + kfc * np.sign(sp.velocity)

    own = ffbench.run(s.with_overrides({"feedforward.kfa": 0.0, "feedforward.kfv": 0.0, "feedforward.kfc": 0.0}), feedforward=gains)
    for j in ("shoulder", "elbow", "quill"):
        assert np.array_equal(builtin.trace[f"position_{j}"], own.trace[f"position_{j}"]), j


def test_scara_with_shaper_sensor_and_a_measured_disturbance():
    """Per-joint shaper, sensor and a disturbance on the elbow: each does to its joint what it does to one joint."""
    base = ["trajectory.order=2"]
    plain = ffbench.run(_scara("scara-inverse-dynamics", *base))
    shaped = ffbench.run(_scara("scara-inverse-dynamics", *base, "shaper.kind='zv'", "shaper.frequency=[4.3, 4.3, 3.1]", "shaper.damping=[0.64, 0.64, 0.93]"))
    from ffbench.plan import shaper

    zv = [shaper.impulses("zv", f, z) for f, z in ((4.3, 0.64), (4.3, 0.64), (3.1, 0.93))]
    assert shaped.metrics["shaper_duration"] == pytest.approx(max(i.duration for i in zv), rel=1e-12)
    # Each joint's setpoint is its own unshaped setpoint convolved with its own impulses (ticks that hit an impulse's time exactly).
    t = plain.trace.t
    for j, name in enumerate(("shoulder", "elbow", "quill")):
        want = sum(a * np.interp(t - ti, t, plain.trace[f"setpoint_{name}"], left=plain.trace[f"setpoint_{name}"][0]) for a, ti in zip(zv[j].amplitudes, zv[j].times))
        got = shaped.trace[f"setpoint_{name}"]
        assert np.max(np.abs(got - want)) < 2e-3 * np.ptp(got), name  # interpolated between ticks: a loose but telling check
    # A sensor on the quill: its reading is quantised to the resolution, and the noise differs per joint (seed + j).
    noisy = ffbench.run(_scara("scara-inverse-dynamics", "sensor.noise=[1e-5, 1e-5, 1e-6]", "sensor.resolution=[0, 0, 1e-6]", "sensor.seed=3"))
    q = noisy.trace["sensor_position_quill"]
    assert np.allclose(q / 1e-6, np.round(q / 1e-6), atol=1e-6)
    n_sh = noisy.trace["sensor_position_shoulder"] - noisy.trace["position_shoulder"]
    n_el = noisy.trace["sensor_position_elbow"] - noisy.trace["position_elbow"]
    assert np.std(n_sh) == pytest.approx(1e-5, rel=0.05) and np.std(n_el) == pytest.approx(1e-5, rel=0.05)
    # (reading - position) is the noise up to the rounding of adding it to a position of about 1 rad
    assert np.allclose(n_sh, np.random.default_rng(3).normal(0.0, 1e-5, len(n_sh)), rtol=0, atol=1e-15)
    assert np.allclose(n_el, np.random.default_rng(4).normal(0.0, 1e-5, len(n_el)), rtol=0, atol=1e-15)
    # A 2 N m step on the elbow at 1.5 s: unmeasured it moves the elbow; measured, the feedforward cancels it.
    step = {"kind": "step", "force": 2.0, "start": 1.5, "on": "elbow"}
    hit = ffbench.run(_scara("scara-inverse-dynamics").with_overrides(disturbance=[step]))
    cancelled = ffbench.run(_scara("scara-inverse-dynamics").with_overrides(disturbance=[{**step, "measured": True}]))
    after = hit.trace.t > 1.5
    nominal = ffbench.run(_scara("scara-inverse-dynamics"))
    assert np.array_equal(hit.trace["force_disturbance_elbow"][after], np.full(int(after.sum()), 2.0))
    # The step pushes the elbow (a vertical axis: no gravity) against its PD until kp e + the friction that holds it at rest
    # (the joint's frictionloss, Coulomb level Fc) balance the step: e = (F - Fc) / kp.
    kp = _scara("scara-inverse-dynamics").controller.kp[1]
    from ffbench import plant

    fc = float(plant.build(_scara("scara-inverse-dynamics")).coulomb[1])
    assert 0 < fc < 2.0
    assert hit.metrics["final_error_elbow"] == pytest.approx((2.0 - fc) / kp, rel=0.02)
    assert np.max(np.abs(cancelled.trace["position_elbow"] - nominal.trace["position_elbow"])) < 1e-9


def test_the_xy_stages_closed_loop_modes_are_its_two_axes_modes(tmp_path):
    """The N-channel closed loop (per-joint delay lines and integrals) of two uncoupled axes: its poles are both axes' poles."""
    raw = _xy(tmp_path)
    raw = {k: v for k, v in raw.items() if k in ("name", "duration", "plant", "trajectory", "controller")}
    raw["controller"] = {**raw["controller"], "ki": [50.0, 0.0]}
    xy = ffbench.modes(ffbench.from_dict(raw))
    singles = []
    for j in range(2):
        one = {"duration": 3.0, "plant": {"model": "sliding_mass", **AXES[j]},
               "controller": {"kp": raw["controller"]["kp"][j], "kv": raw["controller"]["kv"][j], "ki": raw["controller"]["ki"][j],
                              "delay": raw["controller"]["delay"][j]}}
        singles += [m.z for m in ffbench.modes(ffbench.from_dict(one)).closed_loop]
    got = np.sort_complex(np.array([m.z for m in xy.closed_loop]))
    want = np.sort_complex(np.array(singles))
    assert len(got) == len(want) == (2 + 2 + 1) + (2 + 1)  # x: position and velocity, 2 ticks of delay, its integral; y: 2, 1 tick
    assert np.max(np.abs(got - want)) < 1e-8, np.max(np.abs(got - want))



# -- what the one engine refuses, and what it checks on every plant ---------------------------------


def _model(tmp_path: Path, xml: str, **keys) -> ffbench.Scenario:
    path = tmp_path / "m.xml"
    path.write_text(xml)
    return ffbench.from_dict({"duration": 1.0, "plant": {"model": str(path)}, **keys})


def test_a_joints_actuatorfrcrange_is_refused_not_ignored(tmp_path):
    xml = XY.replace('damping="0.5"/>', 'damping="0.5" actuatorfrcrange="-0.5 0.5"/>')
    with pytest.raises(ffbench.InputError, match=r"joint 'y' limits the actuator force to \[-0.5, 0.5\].*controller.force_limit"):
        ffbench.prepare(_model(tmp_path, xml, trajectory={"order": 1, "target": [0.1, 0.1], "max_velocity": [1.0, 1.0]}))


@pytest.mark.parametrize("names, clash", [(("x", "feedback_x"), "force_feedback_x"), (("x", "accelerating_x"), "max_abs_error_accelerating_x"),
                                          (("b", "c"), "position_b")])
def test_joint_names_whose_columns_or_metrics_would_clash_are_refused(tmp_path, names, clash):
    xml = XY.replace('joint name="x"', f'joint name="{names[0]}"').replace('joint="x"', f'joint="{names[0]}"')
    xml = xml.replace('joint name="y"', f'joint name="{names[1]}"').replace('joint="y"', f'joint="{names[1]}"')
    with pytest.raises(ffbench.InputError, match=rf"would name its (trace column|metric) '{clash}'"):
        ffbench.prepare(_model(tmp_path, xml, trajectory={"order": 1, "target": [0.1, 0.1], "max_velocity": [1.0, 1.0]}))


def test_a_passive_body_flying_away_is_a_divergence(tmp_path):
    """A free body that no actuator drives is checked too (every 256 ticks): 1 km away is no result to report."""
    rock = '<body name="rock" pos="0 0 1"><freejoint/><geom size="0.1" mass="1"/></body></worldbody>'
    xml = XY.replace("</worldbody>", rock).replace("<mujoco>", '<mujoco><option gravity="{g} 0 0"/>')
    move = {"order": 1, "target": [0.1, 0.1], "max_velocity": [1.0, 1.0]}
    assert not ffbench.run(_model(tmp_path, xml.format(g=0), duration=2.0, trajectory=move)).diverged
    r = ffbench.run(_model(tmp_path, xml.format(g=1000), duration=2.0, trajectory=move))
    assert r.diverged and "a joint that no actuator drives left +-1000" in r.trace.divergence
    # x = g t^2 / 2 reaches 1000 m at t = 1.414 s; the check runs every 0.256 s
    assert 1.414 <= r.diverged_at <= 1.414 + 0.257


def test_a_start_pose_outside_a_joints_range_is_refused(tmp_path):
    xml = XY.replace('axis="0 1 0"', 'axis="0 1 0" limited="true" range="0.2 0.5"')
    with pytest.raises(ffbench.InputError, match=r"the start pose puts joint y at 0 m, outside its range \[0.2, 0.5\]"):
        ffbench.prepare(_model(tmp_path, xml, trajectory={"order": 1, "target": [0.1, 0.3], "max_velocity": [1.0, 1.0]}))


@pytest.mark.parametrize("law", ["math:pi", "numpy:pi"])
def test_a_law_that_is_not_callable_is_one_line(tmp_path, law):
    s = ffbench.from_dict({"duration": 0.1, "controller": {"law": law}})
    with pytest.raises(ffbench.InputError, match=r"controller.law: .* is float .*not a law"):
        ffbench.prepare(s)


@pytest.mark.parametrize("exc", [SystemExit(3), GeneratorExit()])
def test_a_law_that_raises_a_base_exception_is_the_laws_failure(exc):
    def law(k, rd):
        if k == 100:
            raise exc
        return 0.0

    with pytest.raises(ffbench.UserCodeError, match=r"tick 100") as info:
        ffbench.run(ffbench.load("notes-pd-order2"), controller=law)
    assert len(info.value.result.trace) == 100


def test_a_law_interrupted_by_ctrl_c_is_an_interrupted_run():
    def law(k, rd):
        if k == 100:
            raise KeyboardInterrupt
        return 0.0

    r = ffbench.run(ffbench.load("notes-pd-order2"), controller=law)
    assert r.trace.interrupted_at == pytest.approx(0.1) and len(r.trace) == 100


@pytest.mark.parametrize("kind", ["cosine", "file"])
def test_an_xy_stage_follows_a_cosine_or_a_csv_per_joint_as_two_one_joint_runs(tmp_path, kind):
    """The cosine path (amplitude and frequency per joint) and a CSV with position_<joint> columns, on the XY stage."""
    path = tmp_path / "xy.xml"
    path.write_text(XY)
    t = np.linspace(0.0, 2.0, 201)
    paths = {"x": 0.2 * (1 - np.cos(math.pi * t / 2.0)), "y": 0.05 * np.sin(math.pi * t / 2.0) ** 2}
    if kind == "cosine":
        trajectory = {"kind": "cosine", "amplitude": [0.2, 0.05], "frequency": [0.5, 0.8], "start": 0.1}
    else:
        np.savetxt(tmp_path / "job.csv", np.column_stack([t, paths["x"], paths["y"]]), delimiter=",", header="t,position_x,position_y", comments="", fmt="%.17g")
        trajectory = {"kind": "file", "path": str(tmp_path / "job.csv")}
    control = {"kp": [400.0, 100.0], "kv": [40.0, 10.0]}
    r = ffbench.run(ffbench.from_dict({"duration": 2.5, "plant": {"model": str(path)}, "trajectory": trajectory, "controller": control,
                                       "feedforward": {"kfa": [4.0, 1.0]}}))
    for j, name in enumerate("xy"):
        if kind == "cosine":
            one_tr = {"kind": "cosine", "amplitude": trajectory["amplitude"][j], "frequency": trajectory["frequency"][j], "start": 0.1}
        else:
            np.savetxt(tmp_path / f"{name}.csv", np.column_stack([t, paths[name]]), delimiter=",", header="t,position", comments="", fmt="%.17g")
            one_tr = {"kind": "file", "path": str(tmp_path / f"{name}.csv")}
        one = ffbench.run(ffbench.from_dict({"duration": 2.5, "plant": {"model": "sliding_mass", **AXES[j]}, "trajectory": one_tr,
                                             "controller": {"kp": control["kp"][j], "kv": control["kv"][j]},
                                             "feedforward": {"kfa": [4.0, 1.0][j]}}))
        assert np.array_equal(r.trace[f"setpoint_{name}"], one.trace["setpoint"]), name
        peak = float(np.max(np.abs(one.trace["position"])))
        assert np.max(np.abs(r.trace[f"position_{name}"] - one.trace["position"])) <= 1e-9 * peak, name


def test_a_robot_laws_bad_force_names_its_joint():
    """A law returning NaN for the elbow: the failure names the elbow (it said "joint 1") and the value as a number
    (it said np.float64(nan))."""

    def bad(k, r):
        return [0.0, np.float64("nan") if k == 5 else 0.0, 0.0]

    with pytest.raises(ffbench.UserCodeError) as info:
        ffbench.run(_scara("scara-pd", "duration=0.1"), controller=bad)
    message = str(info.value)
    assert "(joint elbow)" in message and "returned nan" in message and "np.float64" not in message, message
