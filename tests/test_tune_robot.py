"""``ffbench tune`` on plants without a lumped model: each joint's gains fitted on its own basis.

References: on the XY stage (two independent slides, tests/test_engine.py) each axis is the one-joint
sliding mass it carries, so its tuned gains are the one-joint tune's, and near its true mass and
viscous friction from the MJCF (the x slide carries both bodies: 3 + 1 kg, damping 2; the y slide its
own 1 kg, damping 0.5). On the SCARA each joint moved alone sees the diagonal of the mass matrix at
the home pose (computed here with mj_fullM, independently of the fit) and its joint's damping and
frictionloss from models/scara/scara.xml.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tomllib
from pathlib import Path

import mujoco
import numpy as np
import pytest

import ffbench
from ffbench import resources
from ffbench.analysis import tuning
from ffbench.analysis.tuning_channels import ChannelsTuning

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_engine import AXES, XY  # noqa: E402

SCENARIOS = resources.SCENARIOS_DIR
# The move's start and the pause end off a control tick: a tick exactly on a move's start reads the first jerk on the one-joint
# profile but not on ruckig's several-joint one (its switching times differ by a rounding), so the phase there differs and one
# sample more or less enters the regression (measured: kfa 2.3e-8 relative apart).
MOVE = {"order": 3, "start": 1.5004, "back_and_forth": True, "pause": 0.3003, "max_velocity": 0.2, "max_acceleration": 0.5, "max_jerk": 5.0}
KP, KV = (400.0, 100.0), (40.0, 10.0)


def cli(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ffbench", *map(str, args)], capture_output=True, text=True, timeout=600, cwd=cwd)


@pytest.fixture(scope="module")
def xy(tmp_path_factory):
    path = tmp_path_factory.mktemp("xy") / "xy.xml"
    path.write_text(XY)
    raw = {"name": "xy", "duration": 5.0, "plant": {"model": str(path)}, "trajectory": {**MOVE, "target": [0.2, 0.2]},
           "controller": {"kp": list(KP), "kv": list(KV)}}
    return tuning.tune(ffbench.from_dict(raw))


def test_each_axis_of_an_xy_stage_tunes_as_the_one_joint_sliding_mass_it_is(xy):
    assert isinstance(xy, ChannelsTuning) and xy.joints == ("x", "y") and xy.reliable, [c.least_squares.problems for c in xy.channels]
    for j, c in enumerate(xy.channels):
        one = tuning.tune(ffbench.from_dict({"name": f"axis-{c.joint}", "duration": 5.0, "plant": {"model": "sliding_mass", **AXES[j]},
                                             "trajectory": {**MOVE, "distance": 0.2}, "controller": {"kp": KP[j], "kv": KV[j]}}))
        want, got = one.least_squares.gains, c.least_squares.gains
        assert one.experiment.n_ticks == xy.experiment.n_ticks, "the same tuning move, tick for tick"
        assert c.least_squares.runs == one.least_squares.runs, f"axis {c.joint}: {c.least_squares.runs} runs, the one-joint tune {one.least_squares.runs}"
        for name in tuning.GAINS:
            # The same run and the same regression; only the setpoint's rounding differs (ruckig's n-DoF profile against its 1-DoF one).
            assert got[name] == pytest.approx(want[name], rel=1e-9, abs=1e-9 * want["kfa"]), f"axis {c.joint}, {name}: {got[name]!r} against {want[name]!r}"
        assert c.least_squares.error_after == pytest.approx(one.error_after["least squares"], rel=1e-9)


def test_the_xy_stages_tuned_gains_are_its_axes_masses_and_damping(xy):
    """Closed form from the MJCF: x moves both bodies (3 + 1 kg) against damping 2 N s/m, y its own 1 kg against 0.5; no Coulomb friction."""
    for c, truth in zip(xy.channels, AXES):
        g = c.least_squares.gains
        assert g["kfa"] == pytest.approx(truth["mass"], rel=0.02), f"{c.joint}: kfa {g['kfa']:.5g} against {truth['mass']} kg"
        assert g["kfv"] == pytest.approx(truth["viscous"], rel=0.05), f"{c.joint}: kfv {g['kfv']:.5g} against {truth['viscous']} N s/m"
        # No Coulomb friction: its term is under 1 % of the force, so the result sets it to 0.
        assert "kfc" in c.least_squares.undetermined and c.least_squares.result["kfc"] == 0.0, c.least_squares.shares
        assert c.residual < 0.01, f"{c.joint}: two independent slides leave {c.residual:.2%} of the force to the fit"
        assert c.scenario_after < c.scenario_before / 10, f"{c.joint}: {c.scenario_before:.3g} -> {c.scenario_after:.3g}"
    assert not any(n.startswith("coupling") for n in xy.notes), xy.notes


@pytest.fixture(scope="module")
def scara_cli(tmp_path_factory):
    out = tmp_path_factory.mktemp("scara") / "tuned.toml"
    return cli("tune", SCENARIOS / "scara-pd.toml", "--write", out, "--json", out.with_suffix(".json")), out


def test_tune_on_the_scara_gives_each_joints_inertia_and_friction(scara_cli):
    proc, out = scara_cli
    assert proc.returncode == 0, proc.stdout + proc.stderr
    ff = tomllib.loads(out.read_text())["feedforward"]
    assert ff["mode"] == "gains" and ff["hold_compensation"] is True and len(ff["kfa"]) == 3
    # Independent reference: each joint moved alone (the others held at home) sees its diagonal entry of the mass matrix at home.
    s = ffbench.load(SCENARIOS / "scara-pd.toml")
    from ffbench import plant as plant_mod

    plant = plant_mod.build(s)
    data = mujoco.MjData(plant.model)
    data.qpos[:] = plant.home
    mujoco.mj_forward(plant.model, data)
    full = np.zeros((plant.model.nv, plant.model.nv))
    mujoco.mj_fullM(plant.model, data, full)
    for j, c in enumerate(plant.channels):
        inertia = full[c.dof_a, c.dof_a]
        assert ff["kfa"][j] == pytest.approx(inertia, rel=0.05), f"{c.name}: kfa {ff['kfa'][j]:.5g} against M_jj {inertia:.5g}"
        # MuJoCo's friction is soft near rest (a viscous slope below ~15 mm/s), so the fit trades some Coulomb level for viscous
        # friction; their sum at the joint's velocity limit is the model's (damping, frictionloss).
        vmax = s.trajectory.max_velocity[j]
        b, fc = plant.model.dof_damping[c.dof_a], plant.model.dof_frictionloss[c.dof_a]
        assert ff["kfv"][j] * vmax + ff["kfc"][j] == pytest.approx(b * vmax + fc, rel=0.1), f"{c.name}: friction at {vmax} {c.unit}/s"


def test_the_tuned_gains_lower_the_scaras_error_and_the_report_is_honest_about_coupling(scara_cli):
    proc, out = scara_cli
    before = ffbench.run(ffbench.load(SCENARIOS / "scara-pd.toml")).metrics
    after = ffbench.run(ffbench.load(out)).metrics
    # Measured: the tool point's max error 0.0123 -> 0.00331 m (3.7x); every joint's error lower.
    assert after["max_tip_error"] < before["max_tip_error"] / 3, (before["max_tip_error"], after["max_tip_error"])
    for j in ("shoulder", "elbow", "quill"):
        moving = lambda m: max(m[f"max_abs_error_{p}_{j}"] for p in ("accelerating", "constant_velocity", "decelerating"))  # noqa: E731
        assert moving(after) < moving(before), j
    # But the elbow's rms error rises (measured 0.00364 -> 0.00419 rad): the shoulder's feedforward drives it through the coupling. Said so.
    assert after["rms_error_elbow"] > before["rms_error_elbow"] and "the rms error rises for elbow" in proc.stdout, proc.stdout
    # Each joint alone gains 25-40x (shoulder, elbow), on the coupled move 1.3-1.9x: the report says why and what does better.
    assert "coupling: with the joints moving together the tuned gains do much less" in proc.stdout, proc.stdout
    assert "a per-joint basis cannot express what couples the joints" in proc.stdout
    assert 'the inverse-dynamics feedforward (feedforward.mode = "model"), which has the coupling' in proc.stdout
    assert "Traceback" not in proc.stderr


def test_tune_prints_a_per_joint_section_to_paste():
    proc = cli("tune", "scara-pd", "--runs", "3")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    section = proc.stdout.split("to paste into the scenario:\n", 1)[1]
    ff = tomllib.loads(section)["feedforward"]
    assert set(ff) == {"kfa", "kfv", "kfc", "hold_compensation"} and all(len(ff[k]) == 3 for k in ("kfa", "kfv", "kfc"))
    lines = [line for line in proc.stderr.splitlines() if line.startswith("tune: ")]
    assert lines[0].startswith("tune: shoulder alone, PD: max error ") and lines[0].endswith(" rad"), lines[0]
    assert any(line.startswith("tune: quill least squares run 1 (at most 3)") and line.endswith(" m") for line in lines), lines


@pytest.mark.parametrize("overrides, key", [
    (["trajectory.target=[1.5, -1.5]"], "trajectory.target"),
    (["trajectory.kind='cosine'", "trajectory.amplitude=[0.1, 0.1, 0.01]", "trajectory.frequency=1"], "trajectory.kind: ffbench tune on a plant of several joints"),
])
def test_bad_input_is_one_line_exit_2(overrides, key):
    args = [a for o in overrides for a in ("--set", o)]
    proc = cli("tune", "scara-pd", *args)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and key in lines[0] and "Traceback" not in proc.stderr, proc.stderr


def test_tune_json_keys_are_base_names_for_one_joint_and_base_joint_for_several(scara_cli):
    proc, out = scara_cli
    data = json.loads(out.with_suffix(".json").read_text())
    ff = tomllib.loads(out.read_text())["feedforward"]
    assert data["joints"] == ["shoulder", "elbow", "quill"] and data["reliable"] is True
    for j, joint in enumerate(data["joints"]):
        for name in ("kfa", "kfv", "kfc"):
            assert round(data[f"{name}_{joint}"], 6) == ff[name][j], (name, joint)
        assert data[f"scenario_error_tuned_{joint}"] < data[f"scenario_error_pd_{joint}"], joint
    assert data["max_tip_error_tuned"] < data["max_tip_error_pd"] / 3
    assert not any(k in data for k in ("kfa", "error_before")), "several joints: no one-joint names"
    one = cli("tune", "notes-friction-no-ff", "--runs", "2", "--json", out.with_name("one.json"))
    assert one.returncode in (0, 1), one.stderr
    data = json.loads(out.with_name("one.json").read_text())
    assert data["true_kfa"] == 1.0 and "error_before" in data and "kfa" in data["least_squares"]["gains"] and "kfa_a" not in data
