"""Rotary plants (hinge joints): two_inertia and a single hinge, against closed forms and exact discretisations.

A rotary plant is the linear one with an angle for the position, a torque for
the force and the inertia about the axis for the mass; the references below
are the linear ones of tests/reference.py with those values.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import mujoco
import numpy as np
import pytest

import ffbench
from ffbench import cli, plant
from ffbench.analysis import tuning
from ffbench.plant import linear
from ffbench.outputs import plots
from ffbench.results.metrics import metric_unit
from ffbench.results.trace import column_unit, rotary_unit
from reference import ROOT, SCENARIOS, ruckig_profile, ruckig_sample, sampled_loop, sliding_mass, two_mass

JA, JB, K, C = 3.1e-3, 7.7e-3, 80.0, 4e-3


def rotary(**sections) -> ffbench.Scenario:
    raw = {"duration": 1.0, "plant": {"model": "two_inertia", "inertia_a": JA, "inertia_b": JB, "stiffness": K, "damping": C, "viscous": 0.0, "coulomb": 0.0}}
    for key, value in sections.items():
        raw[key] = {**raw.get(key, {}), **value} if isinstance(value, dict) else value
    return ffbench.from_dict(raw)


def joint_space_inertia(model: mujoco.MjModel, qpos=None) -> np.ndarray:
    d = mujoco.MjData(model)
    if qpos is not None:
        d.qpos[:] = qpos
    mujoco.mj_forward(model, d)
    M = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, d, M)
    return M


# An unbalanced hinge body with armature: setting inertia_a must still make the inertia about the axis the key.
OFFSET_MODEL = """
<mujoco>
  <option timestep="1e-3" integrator="RK4"/>
  <worldbody>
    <body name="a" pos="0 0 0.1">
      <inertial pos="0.01 0.02 0.03" quat="0.9 0.1 0.3 0.2" mass="2" diaginertia="1e-3 2e-3 2.5e-3"/>
      <joint name="hinge_a" type="hinge" axis="0 1 1" pos="0 0.01 0" armature="5e-4"/>
    </body>
    <body name="b" pos="0.3 0 0.1">
      <inertial pos="0 0 0.05" mass="1" diaginertia="1e-3 1e-3 1e-3"/>
      <joint name="hinge_b" type="hinge" axis="0 1 1"/>
    </body>
  </worldbody>
  <tendon><fixed name="shaft" stiffness="20"><joint joint="hinge_a" coef="-1"/><joint joint="hinge_b" coef="1"/></fixed></tendon>
  <actuator><motor name="hinge_a" joint="hinge_a"/></actuator>
</mujoco>
"""


def test_compiled_inertias_equal_the_keys(tmp_path):
    """mj_fullM of the compiled model is diag(inertia_a, inertia_b) at any angle: the keys, exactly, and reported back."""
    p = plant.build(rotary())
    assert p.kind == "two_inertia" and p.rotary and p.two_mass
    for q in (None, [0.7, -2.1]):
        M = joint_space_inertia(p.model, q)
        np.testing.assert_array_equal(M, np.diag([JA, JB]), err_msg=f"joint-space inertia at qpos {q}")
    np.testing.assert_array_equal(p.model.dof_M0, [JA, JB])
    assert (p.params.inertia_a, p.params.inertia_b) == (JA, JB)
    assert p.params.mass_a is None and p.params.mass_b is None

    # The file's values, unset keys: read back from the model (its <inertial> diaginertia).
    p0 = plant.build(ffbench.from_dict({"duration": 0.1, "plant": {"model": "two_inertia"}}))
    assert (p0.params.inertia_a, p0.params.inertia_b, p0.params.stiffness) == (2e-3, 6e-3, 50.0)

    # A model of the user's with the centre of mass off the axis, a tilted inertia and armature.
    path = tmp_path / "offset.xml"
    path.write_text(OFFSET_MODEL)
    raw = {"duration": 0.1, "plant": {"model": str(path)}}
    before = plant.build(ffbench.from_dict(raw))
    assert before.params.inertia_a == pytest.approx(joint_space_inertia(before.model)[0, 0], rel=1e-12)  # the file's, armature included
    raw["plant"]["inertia_a"] = 4.2e-3
    after = plant.build(ffbench.from_dict(raw))
    for q in (None, [1.3, 0.4]):
        assert joint_space_inertia(after.model, q)[0, 0] == pytest.approx(4.2e-3, rel=1e-12), q


def test_natural_frequency_is_the_free_free_mode(tmp_path):
    """Undamped, frictionless: f = sqrt(k (Ja + Jb) / (Ja Jb)) / (2 pi), from `ffbench modes --json` and linear.plant_modes."""
    f = math.sqrt(K * (JA + JB) / (JA * JB)) / (2 * math.pi)
    s = rotary(plant={"damping": 0.0}, physics={"timestep": 2.5e-4})
    osc = [m for m in linear.plant_modes(plant.build(s)) if m.oscillatory]
    assert len(osc) == 2
    for m in osc:
        # RK4's frequency error is (w h)^4 / 120 relative: 1.4e-8 at w h = 0.06.
        assert m.frequency == pytest.approx(f, rel=1e-6) and abs(m.damping) < 1e-6

    path = tmp_path / "rot.toml"
    path.write_text(f'duration = 1.0\n[plant]\nmodel = "two_inertia"\ninertia_a = {JA}\ninertia_b = {JB}\nstiffness = {K}\ndamping = 0.0\n'
                    'viscous = 0.0\ncoulomb = 0.0\n[physics]\ntimestep = 2.5e-4\n')
    out = tmp_path / "modes.json"
    proc = subprocess.run([sys.executable, "-m", "ffbench", "modes", str(path), "--json", str(out)], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    modes = [m for m in json.loads(out.read_text())["plant_modes"] if not m["real"]]
    assert [m["frequency"] for m in modes] == pytest.approx([f, f], rel=1e-6)
    # The shipped model: 29.06 Hz as its README says (damping from the shaft and the motor's viscous friction).
    s0 = ffbench.load(SCENARIOS / "rotary-pd.toml")
    (f0,) = {round(m.frequency, 2) for m in linear.plant_modes(plant.build(s0)) if m.oscillatory}
    assert f0 == round(math.sqrt(50.0 * 8e-3 / 1.2e-5) / (2 * math.pi), 2) == 29.06


@pytest.mark.parametrize("timestep, bound", [(5e-4, 1e-5), (2.5e-4, 1e-6), (None, 1e-6)])
@pytest.mark.parametrize("viscous", [0.0, 2e-3])
def test_pd_matches_the_exact_zoh_loop(timestep, bound, viscous):
    """PD on the motor, an order-2 move of 2 rad: both angles against the exactly discretised loop (Van Loan, reference.zoh).

    RK4 is fourth order: measured 1.4e-6 at 0.5 ms and 9e-8 at 0.25 ms (at the default 1 ms, 2.3e-5: the motor's
    65 Hz closed-loop mode is w h = 0.4), so the bounds hold with a margin of 7-10x.
    """
    kp, kv = 200.0, 1.0
    s = rotary(plant={"viscous": viscous}, physics={"timestep": timestep} if timestep else {}, controller={"kp": kp, "kv": kv},
               trajectory={"order": 2, "distance": 2.0, "max_velocity": 10.0, "max_acceleration": 200.0, "start": 0.1})
    if timestep is None:  # the default physics for two_inertia: steps of 0.25 ms, converged
        assert s.timestep == 2.5e-4
    res = ffbench.run(s)
    t = res.trace.t
    r, rv, _ = ruckig_sample(ruckig_profile(2.0, 10.0, 200.0), t, start=0.1)
    A, B = two_mass(JA, JB, K, C, viscous)  # the rotary plant: inertias for masses
    X = sampled_loop(A, B, s.controller.rate, r, rv, np.zeros_like(r), kp, kv)
    for col, idx in (("error_a", 0), ("error_b", 2)):
        e_ref = r - X[:, idx]
        peak = np.max(np.abs(e_ref))
        dev = np.max(np.abs(res.trace[col] - e_ref))
        assert dev < bound * peak, f"{col}: max deviation {dev:.3e} vs {bound:g} of the peak {peak:.3e}"


def test_single_hinge_is_a_rotary_inertia(tmp_path):
    """A model with one hinge `hinge`: kind rotary_inertia, its `inertia` key exact, a PD run equal to the exact sliding-mass loop with J for m."""
    path = tmp_path / "wheel.xml"
    path.write_text('<mujoco><option integrator="RK4"/><worldbody><body name="wheel"><inertial pos="0 0 0" mass="1" diaginertia="1 1 1"/>'
                    '<joint name="hinge" type="hinge" axis="0 0 1"/></body></worldbody><actuator><motor name="hinge" joint="hinge"/></actuator></mujoco>')
    J, b, kp, kv = 0.05, 0.02, 20.0, 1.5
    s = ffbench.from_dict({"duration": 2.0, "plant": {"model": str(path), "inertia": J, "viscous": b}, "controller": {"kp": kp, "kv": kv},
                           "trajectory": {"order": 2, "distance": 1.5, "max_velocity": 3.0, "max_acceleration": 20.0, "start": 0.1}})
    p = plant.build(s)
    assert p.kind == "rotary_inertia" and p.rotary and not p.two_mass and p.keys == ("inertia", "viscous", "coulomb")
    assert joint_space_inertia(p.model)[0, 0] == J
    res = ffbench.run(s)
    r, rv, _ = ruckig_sample(ruckig_profile(1.5, 3.0, 20.0), res.trace.t, start=0.1)
    X = sampled_loop(*sliding_mass(J, b), 1000.0, r, rv, np.zeros_like(r), kp, kv)
    e_ref = r - X[:, 0]
    assert np.max(np.abs(res.trace["error"] - e_ref)) < 1e-9 * np.max(np.abs(e_ref))
    assert res.scenario.plant.inertia == J and res.metrics["max_abs_error_b"] is None


def test_load_side_inverse_cuts_the_load_error():
    """rotary-inverse vs rotary-pd (same plant, PD and move): the load's max error falls by far more than 100x.

    Measured 339x (0.0764 rad -> 0.000226 rad). What is left is the Coulomb term's sign switches and the
    continuous design on a sampled loop; 100x is a third of the measured factor. The design's physics holds
    on its own: while the setpoint accelerates at its limit the shaft's twist is J_b a / k, which the
    inverse puts on the motor side (q_a* - r = J_b r'' / k when c r''' = 0).
    """
    pd = ffbench.run(ffbench.load(SCENARIOS / "rotary-pd.toml"))
    inv = ffbench.run(ffbench.load(SCENARIOS / "rotary-inverse.toml"))
    factor = pd.metrics["max_abs_error_b"] / inv.metrics["max_abs_error_b"]
    assert factor > 100, f"the load-side inverse cut the load's error only {factor:.1f}x"
    assert pd.metrics["residual_vibration"] / inv.metrics["residual_vibration"] > 100
    p = inv.scenario.plant
    tr = inv.trace
    plateau = np.abs(tr["setpoint_acceleration"]) == np.max(np.abs(tr["setpoint_acceleration"]))
    twist = (tr["position_a"] - tr["position_b"])[plateau]
    np.testing.assert_allclose(np.abs(twist), p.inertia_b * 200.0 / p.stiffness, rtol=2e-3, err_msg="shaft twist while accelerating at 200 rad/s^2")


def test_inertia_model_error_and_true_gains_use_the_inertias():
    """model_error = {inertia_b = 0.1} scales the design's rigid inertia to Ja + 1.1 Jb; the tuning's true gains are the inertias."""
    move = {"order": 4, "distance": 1.0, "max_velocity": 5.0, "max_acceleration": 50.0, "max_jerk": 2e3, "max_snap": 1e5, "start": 0.1}
    runs = [ffbench.run(rotary(trajectory=move, controller={"kp": 100.0, "kv": 1.0}, feedforward={"mode": "model", "target": "b", "model_error": e}))
            for e in (0.0, {"inertia_b": 0.1})]
    a = runs[0].trace["setpoint_acceleration"]
    for res, jb in zip(runs, (JB, 1.1 * JB)):
        np.testing.assert_allclose(res.trace["ff_acceleration"], (JA + jb) * a, rtol=1e-12, atol=1e-15)
    s = rotary()
    gains = tuning.true_gains(s, two_mass=True)
    assert gains["kfa"] == JA + JB and gains["kfs"] == pytest.approx(-JB**2 / K, rel=1e-12)


def test_units_are_rad_and_newton_metres():
    assert [rotary_unit(u) for u in ("m", "m/s^2", "N", "N s/m", "N/m", "N/(m s)", "kg", "s", "Hz", "")] == \
        ["rad", "rad/s^2", "N m", "N m s/rad", "N m/rad", "N m/(rad s)", "kg m^2", "s", "Hz", ""]
    assert (column_unit("error_b", True), column_unit("force", True), column_unit("setpoint_velocity", True), column_unit("t", True)) == ("rad", "N m", "rad/s", "s")
    assert (column_unit("error_b"), column_unit("force")) == ("m", "N")
    assert (metric_unit("max_abs_error_b", True), metric_unit("max_abs_force", True), metric_unit("p95_max_abs_error", True), metric_unit("settling_time", True)) == \
        ("rad", "N m", "rad", "s")
    res = ffbench.run(rotary(duration=0.3, controller={"kp": 100.0, "kv": 1.0}, trajectory={"distance": 0.5, "max_velocity": 5.0, "max_acceleration": 50.0}))
    fig = plots.figure([res])
    labels = [ax.get_ylabel() for ax in fig.axes]
    assert "angle [rad]" in labels and "torque [N m]" in labels, labels
    lines = {line.split()[0]: line.split() for line in cli.summary(res).splitlines()[2:]}
    assert lines["max_abs_error_b"][2] == "rad" and lines["max_abs_force"][2:4] == ["N", "m"]


def test_cli_summary_of_a_rotary_run_is_in_rad_and_newton_metres(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "ffbench", "run", "rotary-pd", "--no-rrd"], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    rows = {line.split()[0]: line for line in proc.stdout.splitlines() if line.strip()}
    assert rows["max_abs_error_b"].split()[2] == "rad", rows["max_abs_error_b"]
    assert rows["max_abs_force"].split()[2:4] == ["N", "m"], rows["max_abs_force"]
    assert rows["settling_time"].split()[2] == "s"
    assert " m " not in rows["max_abs_error"] + " "


@pytest.mark.parametrize("model, key, needle", [
    ("two_inertia", "mass", "plant.mass: does not apply to a two_inertia plant (its keys: inertia_a, inertia_b"),
    ("two_inertia", "mass_b", "plant.mass_b: does not apply to a two_inertia plant"),
    ("two_mass", "inertia_a", "plant.inertia_a: does not apply to a two_mass plant (its keys: mass_a, mass_b"),
    ("sliding_mass", "inertia", "plant.inertia: does not apply to a sliding_mass plant"),
])
def test_keys_of_another_kind_exit_2_with_one_line(tmp_path, model, key, needle):
    path = tmp_path / "bad.toml"
    path.write_text(f'duration = 0.1\n[plant]\nmodel = "{model}"\n{key} = 0.01\n')
    proc = subprocess.run([sys.executable, "-m", "ffbench", "run", str(path), "--no-rrd"], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert needle in lines[0] and "bad.toml" in lines[0], lines[0]


def test_a_slide_joint_named_like_a_hinge_is_refused(tmp_path):
    path = tmp_path / "wrong.xml"
    path.write_text('<mujoco><worldbody><body name="w"><inertial pos="0 0 0" mass="1" diaginertia="1 1 1"/><joint name="hinge" type="slide"/></body></worldbody>'
                    '<actuator><motor name="hinge" joint="hinge"/></actuator></mujoco>')
    with pytest.raises(ffbench.InputError, match="joint 'hinge' must be a hinge joint"):
        plant.build(ffbench.from_dict({"duration": 0.1, "plant": {"model": str(path)}}))


def test_the_models_readme_documents_two_inertia():
    text = (ROOT / "models" / "README.md").read_text()
    assert "[`two_inertia`](two_inertia/README.md)" in text and "`inertia_a`, `inertia_b`" in text
