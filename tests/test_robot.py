"""Plants with several joints: the SCARA of the handbook's Fig. 10.8 and a user's own XY stage.

References independent of ffbench's robot code: the SCARA's rigid-body dynamics
in closed form (the two-link planar arm with a vertical quill), its tool point
by plain trigonometry, MuJoCo's own site positions and stepping, and a
one-joint sliding mass for a decoupled stage.
"""

from __future__ import annotations

import math
import subprocess
import sys

import mujoco
import numpy as np
import pytest

import ffbench
from ffbench.plant import robot as robot_mod
from ffbench.plan.setpoint import JointMove, joint_space
from reference import ROOT, SCENARIOS

from rrd import entities, scalars

SCARA = ROOT / "models" / "scara" / "scara.xml"
JOINTS = ("shoulder", "elbow", "quill")


def scara(name: str, *overrides: str):
    return ffbench.load(SCENARIOS / f"{name}.toml", list(overrides))


def cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "ffbench", *map(str, args)], capture_output=True, text=True, cwd=cwd)


# -- setpoints ------------------------------------------------------------------------


@pytest.mark.parametrize("order", [1, 2, 3, 4])
def test_joint_motions_are_synchronised_and_within_their_limits(order):
    a = lambda *x: np.array(x, dtype=float)  # noqa: E731
    limits = dict(max_velocity=a(3, 4, 0.5), max_acceleration=a(10, 15, 2), max_jerk=a(100, 150, 20), max_snap=a(2000, 3000, 400))
    there = JointMove(order, a(0, 0, 0), a(1.5, -0.4, -0.1), **limits)
    back = JointMove(order, a(1.5, -0.4, -0.1), a(0, 0, 0), **limits)
    sp = joint_space([there, back], 0.5, [0.3, 0.0])
    t = np.arange(0, sp.end + 0.5, 1e-4)
    s = sp.sample(t)
    moving = np.abs(s.velocity) > 1e-12
    for j in range(3):  # every joint starts and ends each move on the same tick as the others
        assert np.array_equal(moving[:, j], moving[:, 0]), f"joint {j} moves at other times"
    assert np.allclose(s.position[-1], 0.0, atol=1e-12)
    at_target = np.flatnonzero(np.all(np.abs(s.position - [1.5, -0.4, -0.1]) < 1e-12, axis=1))
    assert len(at_target), "the move reaches its target"
    names = ("velocity", "acceleration", "jerk", "snap")[: order]
    for name, lim in zip(names, ("max_velocity", "max_acceleration", "max_jerk", "max_snap")):
        assert np.all(np.max(np.abs(getattr(s, name)), axis=0) <= limits[lim] * (1 + 1e-9)), name
    # The slowest joint (the shoulder, 1.5 rad) sets the time: it reaches its velocity limit; the others do not need to.
    assert np.max(np.abs(s.velocity[:, 0])) == pytest.approx(3.0) or order >= 2


def test_joint_setpoint_is_ruckigs_own_multi_dof_profile():
    from ruckig import InputParameter, Result, Ruckig, Trajectory

    s = scara("scara-pd")
    ready = ffbench.prepare(s)
    inp = InputParameter(3)
    inp.current_position, inp.target_position = [0, 0, 0], [1.5, -1.5, -0.1]
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = [3, 4, 0.5], [10, 15, 2], [100, 150, 20]
    traj = Trajectory(3)
    assert Ruckig(3).calculate(inp, traj) == Result.Working
    t = ready.plan.t
    inside = (t >= 0.2) & (t <= 0.2 + traj.duration)
    want = np.array([traj.at_time(x - 0.2)[0] for x in t[inside]])
    assert np.max(np.abs(ready.plan.ref.position[inside] - want)) < 1e-12


# -- physics ----------------------------------------------------------------------------


def _closed_form(q, v, a, model):
    """The SCARA's joint forces: the planar two-link arm with a vertical quill, from the bodies' masses and inertias."""
    body = lambda name: model.body(name)  # noqa: E731
    m1, m2, m3 = (float(body(n).mass[0]) for n in ("arm1", "arm2", "quill"))
    c1, c2 = float(body("arm1").ipos[0]), float(body("arm2").ipos[0])
    I1, I2, I3 = (float(body(n).inertia[2]) for n in ("arm1", "arm2", "quill"))
    l1, l2 = 0.5, 0.4
    arm = model.dof_armature
    q2 = q[:, 1]
    cos, sin = np.cos(q2), np.sin(q2)
    M11 = I1 + m1 * c1**2 + I2 + m2 * (l1**2 + c2**2 + 2 * l1 * c2 * cos) + I3 + m3 * (l1**2 + l2**2 + 2 * l1 * l2 * cos) + arm[0]
    M12 = I2 + m2 * (c2**2 + l1 * c2 * cos) + I3 + m3 * (l2**2 + l1 * l2 * cos)
    M22 = I2 + m2 * c2**2 + I3 + m3 * l2**2 + arm[1]
    h = (m2 * l1 * c2 + m3 * l1 * l2) * sin
    tau = np.empty_like(q)
    tau[:, 0] = M11 * a[:, 0] + M12 * a[:, 1] - h * (2 * v[:, 0] * v[:, 1] + v[:, 1] ** 2)
    tau[:, 1] = M12 * a[:, 0] + M22 * a[:, 1] + h * v[:, 0] ** 2
    tau[:, 2] = (m3 + arm[2]) * a[:, 2] + m3 * 9.81
    tau += model.dof_damping * v + model.dof_frictionloss * np.sign(v)
    return tau


@pytest.mark.parametrize("error", [0.0, 0.2])
def test_inverse_dynamics_feedforward_is_the_closed_form_rigid_body_dynamics(error):
    s = scara("scara-inverse-dynamics", "feedforward.hold_compensation=false", f"feedforward.model_error={error}")
    ready = ffbench.prepare(s)
    ref = ready.plan.ref
    model = mujoco.MjModel.from_xml_path(str(SCARA))
    for name in ("arm1", "arm2", "quill"):  # the design's masses and inertias, 1 + error, and its joints' rotor inertias
        model.body(name).mass[0] *= 1 + error
        model.body(name).inertia[:] *= 1 + error
    model.dof_armature[:] *= 1 + error
    want = _closed_form(ref.position, ref.velocity, ref.acceleration, model)
    scale = np.max(np.abs(want), axis=0)
    assert np.all(np.max(np.abs(ready.plan.ff - want), axis=0) <= 1e-9 * scale)
    # And the trace's feedforward is that force, joint by joint.
    r = ffbench.run(ready)
    for j, name in enumerate(JOINTS):
        assert np.array_equal(r.trace[f"force_feedforward_{name}"], ready.plan.ff[:, j])


def test_the_loop_applies_the_forces_it_reports_and_the_tip_is_mujocos_site():
    s = scara("scara-delay", "duration=0.8")
    r = ffbench.run(s)
    tr = r.trace
    # Replayed in plain MuJoCo, tick by tick, the trace's applied forces give the trace's positions, exactly.
    model = mujoco.MjModel.from_xml_path(str(SCARA))
    model.opt.timestep = s.timestep
    data = mujoco.MjData(model)
    forces = np.column_stack([tr[f"force_{j}"] for j in JOINTS])
    positions = np.column_stack([tr[f"position_{j}"] for j in JOINTS])
    site = model.site("tool").id
    for k in range(len(tr)):
        assert np.array_equal(data.qpos, positions[k]), f"tick {k}"
        mujoco.mj_kinematics(model, data)
        assert np.array_equal(data.site_xpos[site], [tr["tip_x"][k], tr["tip_y"][k], tr["tip_z"][k]])
        data.ctrl[:] = forces[k]
        mujoco.mj_step(model, data, s.steps_per_tick)
    # Each joint's delay line: the force applied at tick k was computed at tick k - 2 (2 ms at 1 kHz),
    # and before the run the robot was held by tick 0's command.
    for j in JOINTS:
        assert np.array_equal(tr[f"force_{j}"][2:], tr[f"force_command_{j}"][:-2])
        assert tr[f"force_{j}"][0] == tr[f"force_{j}"][1] == tr[f"force_command_{j}"][0]
    # The commanded tool point: plain trigonometry of the setpoint (the column's base at 1 m, the arm 60 mm lower,
    # the tool 300 mm below the second arm).
    q = np.column_stack([tr[f"setpoint_{j}"] for j in JOINTS])
    x = 0.5 * np.cos(q[:, 0]) + 0.4 * np.cos(q[:, 0] + q[:, 1])
    y = 0.5 * np.sin(q[:, 0]) + 0.4 * np.sin(q[:, 0] + q[:, 1])
    z = 1.0 - 0.06 - 0.3 + q[:, 2]
    assert np.max(np.abs(np.c_[x, y, z] - np.c_[tr["tip_setpoint_x"], tr["tip_setpoint_y"], tr["tip_setpoint_z"]])) < 1e-12
    d = np.linalg.norm(np.c_[x, y, z] - np.c_[tr["tip_x"], tr["tip_y"], tr["tip_z"]], axis=1)
    assert np.allclose(tr["tip_error"], d, rtol=0, atol=1e-12)
    assert r.metrics["max_tip_error"] == pytest.approx(np.max(d), abs=1e-12)


def test_a_users_xy_stage_is_two_sliding_masses():
    """Two slides in series (y rides on x): perpendicular axes do not couple, so each joint is a sliding mass of its own."""
    xml = """<mujoco><option timestep="1e-3" integrator="RK4"/>
      <worldbody><body name="x"><inertial pos="0 0 0" mass="3" diaginertia="1 1 1"/><joint name="x" type="slide" axis="1 0 0" damping="2"/>
        <body name="y"><inertial pos="0 0 0" mass="1" diaginertia="1 1 1"/><joint name="y" type="slide" axis="0 1 0" damping="0.5"/></body>
      </body></worldbody>
      <actuator><motor joint="x"/><motor joint="y"/></actuator></mujoco>"""
    common = {"duration": 3.0, "trajectory": {"order": 3, "max_velocity": [0.2, 0.2], "max_acceleration": [0.5, 0.5], "max_jerk": [5.0, 5.0],
                                              "target": [0.3, 0.1], "start": 0.2},
              "controller": {"kp": [400.0, 100.0], "kv": [40.0, 10.0]}, "feedforward": {"kfa": [3.5, 1.0]}}
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "xy.xml"
        path.write_text(xml)
        r = ffbench.run(ffbench.from_dict({**common, "plant": {"model": str(path)}}))
    assert r.trace.joints == ("x", "y") and r.trace.units == ("m", "m")
    assert "tip_error" not in r.trace and r.metrics["max_tip_error"] is None
    for j, (mass, b) in enumerate(((4.0, 2.0), (1.0, 0.5))):
        name = "xy"[j]
        sp = r.trace[f"setpoint_{name}"]
        # The same joint as a one-joint sliding mass, on the same setpoint (a CSV of it would interpolate: compare the loop).
        one = ffbench.from_dict({"duration": 3.0, "plant": {"mass": mass, "viscous": b},
                                 "controller": {"kp": common["controller"]["kp"][j], "kv": common["controller"]["kv"][j]},
                                 "feedforward": {"kfa": common["feedforward"]["kfa"][j]}})
        ready = ffbench.prepare(one)
        from ffbench.sim import loop, runner

        ref = r.trace
        reference = np.asarray(sp)
        open_loop = one.controller.kp * reference + one.controller.kv * ref[f"setpoint_velocity_{name}"] + one.feedforward.kfa * ref[f"setpoint_acceleration_{name}"]
        data = loop.run(ready.plant, runner.gains_of(one), reference, open_loop)
        assert np.max(np.abs(data.x[:, 0] - r.trace[f"position_{name}"])) < 1e-12 * max(1.0, np.max(np.abs(data.x)))


# -- the handbook's targets ---------------------------------------------------------------------


def test_inverse_dynamics_beats_pd_100x_and_decentralised_10x():
    tip = {name: ffbench.run(scara(name)).metrics["max_tip_error"] for name in ("scara-pd", "scara-decentralised", "scara-inverse-dynamics")}
    assert tip["scara-pd"] / tip["scara-inverse-dynamics"] >= 100
    assert tip["scara-decentralised"] / tip["scara-inverse-dynamics"] >= 10
    # The move of the issue: both arms about 1.5 rad in about 1 s.
    r = ffbench.run(scara("scara-inverse-dynamics"))
    assert 0.8 <= r.metrics["move_time"] <= 1.2
    assert abs(r.trace["setpoint_shoulder"][-1]) == pytest.approx(1.5) and abs(r.trace["setpoint_elbow"][-1]) == pytest.approx(1.5)


def test_a_delay_made_up_by_lookahead_leaves_the_inverse_dynamics_result():
    # With the whole feedforward shifted by the delay and the robot held before the run, the feedforward reaches the
    # plant when it would without the delay (exactly: its command leads by the delay's 2 ticks); what is left differs
    # only in the feedback, which now acts 2 ms late on the residual: the tip error stays at the same few 1e-7 m
    # (measured 9.1e-7 against 4.3e-7), while without the look-ahead it is 2.4e-3 m.
    plain = ffbench.run(scara("scara-inverse-dynamics"))
    delayed = ffbench.run(scara("scara-delay"))
    n = 2
    for j in plain.trace.joints:
        ff, ff_delayed = plain.trace[f"force_feedforward_{j}"], delayed.trace[f"force_feedforward_{j}"]
        assert np.max(np.abs(ff_delayed[:-n] - ff[n:])) <= 1e-12 * np.max(np.abs(ff)), j
    tip, tip_delayed = plain.metrics["max_tip_error"], delayed.metrics["max_tip_error"]
    assert tip_delayed < 3 * tip
    late = ffbench.run(scara("scara-delay", "feedforward.lookahead=0", "feedforward.hold_compensation=false")).metrics["max_tip_error"]
    assert late > 1000 * tip


# -- the error budget --------------------------------------------------------------------------


def test_error_motions_move_the_tool_point_by_their_lever_arms():
    s = scara("scara-pd")
    q = np.array([0.7, -1.1, -0.05])
    jac = robot_mod.error_motion_jacobian(s, q)
    reach = abs(0.5 + 0.4 * np.exp(1j * q[1]))  # shoulder axis to the tool point, in the plane
    quill = 0.3 - q[2]  # the quill's pivot to the tool point
    expected = {"eps_z1": reach, "eps_z2": 0.4, "eps_x3": quill, "eps_y3": quill, "delta_z3": 1.0, "delta_l1": 1.0, "delta_l2": 1.0}
    for key, lever in expected.items():
        assert np.linalg.norm(jac[key]) == pytest.approx(lever, rel=1e-6), key
    # Directions: a turn of the shoulder moves the tip perpendicular to its reach; the quill's axial error is vertical.
    tip = robot_mod.tool_point(s, q)
    assert abs(np.dot(jac["eps_z1"][:2], tip[:2])) < 1e-6
    assert np.allclose(jac["delta_z3"], [0, 0, 1], atol=1e-6)


def test_first_order_budget_agrees_with_the_exact_monte_carlo_for_small_errors():
    s = scara("scara-pd")
    rng = np.random.default_rng(3)
    widths = {"eps_z1": 2e-5, "eps_z2": 2e-5, "eps_x3": 5e-5, "eps_y3": 5e-5, "delta_z3": 1e-5, "delta_l1": 1e-5, "delta_l2": 1e-5}
    sigmas = {k: w / math.sqrt(3) for k, w in widths.items()}
    draws = [{k: rng.uniform(-w, w) for k, w in widths.items()} for _ in range(400)]
    small = robot_mod.first_order(s, sigmas, draws)
    # The Monte Carlo's rms estimates the root-sum-square (its sampling error: about 1/sqrt(2 n) = 3.5 %).
    assert small["monte_carlo_rms"] == pytest.approx(small["rss"], rel=0.08)
    # Large tilts (0.2 rad): the geometry is no longer linear, and first order says so by disagreeing.
    big = {"eps_x3": 0.2 / math.sqrt(3), "eps_y3": 0.2 / math.sqrt(3)}
    bdraws = [{k: rng.uniform(-0.2, 0.2) for k in big} for _ in range(400)]
    large = robot_mod.first_order(s, big, bdraws)
    same = robot_mod.first_order(s, {k: 2e-5 / math.sqrt(3) for k in big}, [{k: v * 1e-4 for k, v in d.items()} for d in bdraws])
    assert abs(same["monte_carlo_rms"] / same["rss"] - 1) < abs(large["monte_carlo_rms"] / large["rss"] - 1)


def test_sweep_prints_the_first_order_budget_beside_the_monte_carlo(tmp_path):
    proc = cli("sweep", SCENARIOS / "scara-budget.toml", "--samples", "6", "--out", tmp_path / "out", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "error budget of max_tip_error" in proc.stdout
    assert "first-order propagation of the error motions" in proc.stdout and "root-sum-square" in proc.stdout
    import json

    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert set(summary["first_order"]["motions"]) == set(robot_mod.ERROR_MOTIONS)
    assert summary["metrics"]["max_tip_error"]["p50"] > 0


# -- outputs and bad input -------------------------------------------------------------------


def test_recording_draws_the_robot_and_its_joints(tmp_path):
    path = tmp_path / "r.rrd"
    proc = cli("run", SCENARIOS / "scara-inverse-dynamics.toml", "--rrd", path, "--set", "duration=1", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    found = entities(path)
    for j in JOINTS:
        for leaf in ("error", "position/setpoint", "position/measured", "force/applied", "force/feedforward"):
            assert f"signals/{j}/{leaf}" in found, (j, leaf)
    for geom in ("arm1", "arm2", "quill", "column"):
        assert f"world/robot/{geom}" in found
    assert {"world/tool/actual", "world/tool/commanded", "world/tool/actual_path", "world/tool/commanded_path", "signals/tip/error"} <= found
    t, e = scalars(path)["signals/tip/error"]
    r = ffbench.run(scara("scara-inverse-dynamics", "duration=1"))
    assert np.array_equal(e, r.trace["tip_error"])


def test_summary_and_json_carry_joint_units(tmp_path):
    proc = cli("run", SCENARIOS / "scara-pd.toml", "--no-rrd", "--json", tmp_path / "m.json", "--plot", tmp_path / "p.png", "--trace", tmp_path / "t.csv")
    assert proc.returncode == 0, proc.stderr
    rows = {line.split()[0]: line.split() for line in proc.stdout.splitlines() if line.split()}
    assert rows["max_abs_error_shoulder"][2] == "rad" and rows["max_abs_error_quill"][2] == "m"
    assert rows["max_abs_force_elbow"][2:4] == ["N", "m"] and rows["max_abs_force_quill"][2] == "N"
    assert "joints: shoulder [rad], elbow [rad], quill [m]" in proc.stdout
    header = (tmp_path / "t.csv").read_text().splitlines()[0].split(",")
    assert {"setpoint_velocity_elbow", "error_elbow", "force_elbow", "tip_x", "tip_setpoint_z", "tip_error"} <= set(header)
    assert (tmp_path / "p.png").stat().st_size > 10_000


@pytest.mark.parametrize("override, needle", [
    ("controller.kp=[1, 2]", "controller.kp: 2 values for 3 joints (shoulder, elbow, quill)"),
    ("controller.kv=40", "controller.kv: one value for joints of mixed units (shoulder [rad], elbow [rad], quill [m])"),
    ("trajectory.target=1.0", "trajectory.target: expected 3 joint positions"),
    ("trajectory.max_velocity=[1, 2, 'x']", "trajectory.max_velocity[2]: expected float"),
    ("expect.max_abs_error_wrist=1", "expect.max_abs_error_wrist: no joint 'wrist'"),
    ("plant.mass=2", "plant.mass: does not apply to a model with several joints"),
    ("feedforward.model_error={arm3 = 0.1}", "no body 'arm3'"),
    ("shaper.kind='zv'", "shaper.frequency: the closed loop has no oscillatory mode that moves joint shoulder most to shape for"),
    ("controller.kp=[[1, 2], 3, 4]", "controller.kp[0]: expected a number (one per joint), got list"),
    ("plant.eps_z1=1e300", "plant.eps_z1: must be within +-1"),
    ("trajectory.distance=2", "trajectory.distance: is for one joint"),
    ("expect.max_abs_error=1", "expect.max_abs_error: max_abs_error does not apply to a model with several joints"),
    ("expect.p95_settling_time=1", "expect.p95_settling_time: settling_time does not apply"),
])
def test_bad_lists_get_one_line_and_exit_2(override, needle):
    proc = cli("run", SCENARIOS / "scara-inverse-dynamics.toml", "--no-rrd", "--set", override)
    assert proc.returncode == 2 and needle in proc.stderr and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert "Traceback" not in proc.stderr


def test_a_robot_move_needs_only_what_it_uses(tmp_path):
    """The SCARA (two hinges and a slide) with a CSV setpoint and nothing else, and a move with only its target: both were
    refused with "trajectory.max_velocity: one value for joints of mixed units", a key the user never wrote. A CSV uses
    no limit; a left-out limit is its default in each joint's unit (0.2 rad/s, 0.2 m/s); one the user writes for mixed
    units is still refused, and left-out gains are named as left out."""
    t = np.arange(1501) / 1000.0
    q = np.column_stack([0.3 * (1 - np.cos(np.pi * t / 1.5)), -0.3 * (1 - np.cos(np.pi * t / 1.5)), -0.02 * (1 - np.cos(np.pi * t / 1.5))])
    (tmp_path / "sp.csv").write_text("t,position_shoulder,position_elbow,position_quill\n"
                                     + "\n".join(",".join(repr(v) for v in (a, *row)) for a, row in zip(t.tolist(), q.tolist())) + "\n")
    gains = "[controller]\nkp = [4000.0, 1500.0, 20000.0]\nkv = [200.0, 60.0, 600.0]\nki = [0.0, 0.0, 200000.0]\n"
    (tmp_path / "file.toml").write_text('duration = 1.5\n[plant]\nmodel = "scara"\n[trajectory]\nkind = "file"\npath = "sp.csv"\n' + gains)
    r = ffbench.run(ffbench.load(tmp_path / "file.toml"))
    assert not r.diverged
    for j, name in enumerate(("shoulder", "elbow", "quill")):
        assert np.array_equal(r.trace[f"setpoint_{name}"], q[:, j]), name  # the samples sit on the ticks: the CSV's own values
    (tmp_path / "target.toml").write_text('duration = 8\n[plant]\nmodel = "scara"\n[trajectory]\ntarget = [0.5, -0.5, -0.05]\n' + gains)
    tr = ffbench.run(ffbench.load(tmp_path / "target.toml")).trace
    for name, goal in zip(("shoulder", "elbow", "quill"), (0.5, -0.5, -0.05)):
        assert np.max(np.abs(tr[f"setpoint_velocity_{name}"])) <= 0.2 * (1 + 1e-9), name  # the default limit, in the joint's unit
        assert tr[f"setpoint_{name}"][-1] == pytest.approx(goal, abs=1e-12), name
    proc = cli("run", tmp_path / "target.toml", "--no-rrd", "--set", "trajectory.max_velocity=0.5")
    assert proc.returncode == 2 and "trajectory.max_velocity: one value for joints of mixed units" in proc.stderr, proc.stderr
    # gains have no default across units: left out, the message says so (it said "one value", a value the user never wrote)
    (tmp_path / "bare.toml").write_text('duration = 1.5\n[plant]\nmodel = "scara"\n[trajectory]\nkind = "file"\npath = "sp.csv"\n')
    proc = cli("run", tmp_path / "bare.toml", "--no-rrd")
    assert proc.returncode == 2 and "controller.kp: not given, and its default (40) cannot serve joints of mixed units" in proc.stderr, proc.stderr


def test_the_sampled_inverse_needs_a_lumped_plant():
    proc = cli("run", SCENARIOS / "scara-pd.toml", "--no-rrd", "--set", "feedforward.mode='sampled'")
    assert proc.returncode == 2 and 'feedforward.mode: feedforward.mode = "sampled" needs a lumped plant' in proc.stderr, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


def test_one_joint_plants_refuse_lists_and_joint_commands_refuse_robots():
    proc = cli("run", "notes-pd-order2", "--no-rrd", "--set", "controller.kp=[1, 2]")
    assert proc.returncode == 2 and "controller.kp: 2 values, but the plant has one joint" in proc.stderr
    # frf, tune and learn work on any plant (tests/test_frf_robot.py, test_tune_robot.py, test_learn_robot.py)
    # A list of one is the scalar.
    s = ffbench.load(SCENARIOS / "notes-pd-order2.toml", ["controller.kp=[40]"])
    assert s.controller.kp == 40.0


def test_a_program_of_joint_space_moves_rests_at_each_target():
    s = ffbench.from_dict({
        "duration": 4.0, "plant": {"model": "scara"},
        "trajectory": {"kind": "sequence", "order": 3, "start": 0.2, "pause": 0.3, "max_velocity": [3.0, 4.0, 0.5],
                       "max_acceleration": [10.0, 15.0, 2.0], "max_jerk": [100.0, 150.0, 20.0],
                       "moves": [{"target": [1.0, -1.0, -0.05]},
                                 {"target": [0.5, -1.5, -0.1], "order": 4, "max_snap": [2000.0, 3000.0, 400.0]},
                                 {"target": [0.0, 0.0, 0.0], "order": 2}]},
        "controller": {"kp": [4000.0, 1500.0, 20000.0], "kv": [200.0, 60.0, 600.0]}})
    ready = ffbench.prepare(s)
    ref = ready.plan.ref
    moving = np.any(np.abs(ref.velocity) > 1e-12, axis=1)
    starts = np.flatnonzero(np.diff(moving.astype(int)) == 1) + 1
    ends = np.flatnonzero(np.diff(moving.astype(int)) == -1) + 1
    assert len(starts) == len(ends) == 3
    for end, target in zip(ends, ([1.0, -1.0, -0.05], [0.5, -1.5, -0.1], [0.0, 0.0, 0.0])):
        assert np.allclose(ref.position[end], target, atol=1e-12)
    for j in range(3):  # each joint moves exactly when the others do
        assert np.array_equal(np.abs(ref.velocity[:, j]) > 1e-12, moving) or np.allclose(ref.velocity[:, j], 0)
    # The pauses: 0.3 s at rest after each move (the first two), to the tick.
    assert np.allclose((starts[1:] - ends[:-1]) / s.controller.rate, 0.3, atol=1.5e-3)
    proc = cli("run", SCENARIOS / "scara-pd.toml", "--no-rrd", "--set", "trajectory.kind='sequence'", "--set", "trajectory.moves=[{distance = 1.0}]")
    assert proc.returncode == 2 and 'with kind = "sequence" each [[trajectory.moves]] gives its own target' in proc.stderr
    bad = s.with_overrides({"trajectory.moves": [{"target": [1.0, 0.0, 0.0]}, {"distance": 1.0}]})
    with pytest.raises(ffbench.InputError, match=r"trajectory.moves\[1\]: several joints: each move needs a target"):
        ffbench.prepare(bad)
    short = s.with_overrides({"trajectory.moves": [{"target": [1.0, 0.0]}]})
    with pytest.raises(ffbench.InputError, match=r"trajectory.moves\[0\].target: 2 values for 3 joints"):
        ffbench.prepare(short)


@pytest.mark.parametrize("name, entity, column, axis", [
    ("scara-inverse-dynamics", "world/robot/arm1", "position_shoulder", 2),
    ("rotary-pd", "world/plant/load", "position_b", 0),
])
def test_the_3d_scene_turns_the_geoms_by_the_traces_angles(tmp_path, name, entity, column, axis):
    from rrd import transforms

    path = tmp_path / "r.rrd"
    proc = cli("run", name, "--rrd", path, "--set", "duration=1", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    t, q = transforms(path, entity)
    assert len(t) == 51  # 50 frames per simulated second, t = 0 .. 1
    r = ffbench.run(ffbench.load(name, ["duration=1"]))
    angle = np.interp(t, r.trace.t, r.trace[column])
    # Relative to the first frame (the geom has a fixed turn of its own), each frame is a turn about the joint's axis
    # by the joint's change of angle: q(t) conj(q(0)), in x y z w.
    x0, y0, z0, w0 = -q[0, 0], -q[0, 1], -q[0, 2], q[0, 3]
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    rel = np.column_stack([w * x0 + x * w0 + y * z0 - z * y0, w * y0 - x * z0 + y * w0 + z * x0,
                           w * z0 + x * y0 - y * x0 + z * w0, w * w0 - x * x0 - y * y0 - z * z0])
    assert np.allclose(np.delete(rel[:, :3], axis, axis=1), 0, atol=1e-7)
    turned = np.unwrap(2 * np.arctan2(rel[:, axis], rel[:, 3]))
    assert np.allclose(turned, angle - angle[0], atol=1e-7)
    assert np.ptp(angle) > 0.5  # the joint really turned


def test_model_error_scales_masses_that_come_from_geoms(tmp_path):
    """A user's arm whose masses come from its geoms (no <inertial>): without gravity, damping or friction the inverse
    dynamics is linear in the masses and inertias, so 50 % model error is 1.5 times the feedforward, and per body too."""
    xml = """<mujoco><option gravity="0 0 0"/>
      <worldbody><body name="a"><joint name="j1" type="hinge" axis="0 0 1" armature="0.01"/><geom type="capsule" fromto="0 0 0 0.4 0 0" size="0.03"/>
        <body name="b" pos="0.4 0 0"><joint name="j2" type="hinge" axis="0 0 1"/><geom type="capsule" fromto="0 0 0 0.3 0 0" size="0.02"/></body>
      </body></worldbody>
      <actuator><motor joint="j1"/><motor joint="j2"/></actuator></mujoco>"""
    (tmp_path / "arm.xml").write_text(xml)
    base = {"duration": 1.5, "plant": {"model": str(tmp_path / "arm.xml")},
            "trajectory": {"order": 2, "target": [1.0, -0.5], "max_velocity": [2.0, 2.0], "max_acceleration": [8.0, 8.0]},
            "controller": {"kp": [100.0, 50.0], "kv": [10.0, 5.0]}, "feedforward": {"mode": "model"}}
    ff = lambda error: ffbench.prepare(ffbench.from_dict({**base, "feedforward": {"mode": "model", "model_error": error}})).plan.ff  # noqa: E731
    nominal = ff(0.0)
    assert np.max(np.abs(nominal)) > 0.1
    assert np.allclose(ff(0.5), 1.5 * nominal, rtol=1e-12, atol=1e-12)
    # Per body: only b heavier changes the elbow's force and the shoulder's (the coupling), not by the same factor.
    only_b = ff({"b": 0.5})
    assert not np.allclose(only_b, nominal) and not np.allclose(only_b, 1.5 * nominal)


def test_nothing_acts_before_the_delay_but_the_holding_force():
    # The move starts at t = 0: during each joint's dead time only what held it at rest acts (the quill's weight;
    # nothing on the vertical rotary axes), as the one-joint loop applies zeros before its delay.
    s = scara("scara-delay", "trajectory.start=0", "controller.delay=[0.01, 0.002, 0.002]", "duration=0.5")
    tr = ffbench.run(s).trace
    assert np.all(tr["force_shoulder"][:10] == 0.0) and tr["force_command_shoulder"][1] != 0.0
    assert np.array_equal(tr["force_shoulder"][10:], tr["force_command_shoulder"][:-10])
    weight = (2.0) * 9.81  # the quill's mass under gravity (its rotor inertia does not weigh)
    assert np.allclose(tr["force_quill"][:2], weight, rtol=1e-12)


def test_an_overflowing_feedforward_is_one_line():
    proc = cli("run", SCENARIOS / "scara-pd.toml", "--no-rrd", "--set", "feedforward.kfa=[1e308, 1e308, 1e308]", "--set", "controller.kp=[1, 1, 1]")
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert "feedforward: not finite at t = " in proc.stderr


def test_a_target_beyond_a_joints_range_is_refused(tmp_path):
    xml = """<mujoco><compiler angle="radian"/><option gravity="0 0 0"/>
      <worldbody><body name="a"><inertial pos="0.2 0 0" mass="1" diaginertia="0.01 0.01 0.01"/><joint name="j1" type="hinge" axis="0 0 1"/>
        <body name="b" pos="0.4 0 0"><inertial pos="0.15 0 0" mass="0.5" diaginertia="0.01 0.01 0.01"/>
          <joint name="j2" type="hinge" axis="0 0 1" limited="true" range="-0.3 0.3"/></body>
      </body></worldbody>
      <actuator><motor joint="j1"/><motor joint="j2"/></actuator></mujoco>"""
    (tmp_path / "lim.xml").write_text(xml)
    raw = {"duration": 1.0, "plant": {"model": str(tmp_path / "lim.xml")},
           "trajectory": {"target": [1.0, -0.5], "max_velocity": [2.0, 2.0], "max_acceleration": [8.0, 8.0]},
           "controller": {"kp": [100.0, 50.0], "kv": [10.0, 5.0]}}
    with pytest.raises(ffbench.InputError, match=r"trajectory.target\[1\]: -0.5 rad is beyond joint j2's range \[-0.3, 0.3\]"):
        ffbench.prepare(ffbench.from_dict(raw))
    raw["trajectory"]["target"] = [1.0, -0.2]
    assert not ffbench.run(ffbench.from_dict(raw)).diverged
