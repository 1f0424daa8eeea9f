"""The command line: outputs, exit codes, and one clear line for every kind of bad input."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
import tempfile

import pytest

from reference import SCENARIOS

GOOD = """
duration = 2.0
[plant]
mass = 1.0
[trajectory]
order = 2
distance = 0.1
max_velocity = 0.2
max_acceleration = 1.0
[controller]
kp = 40.0
kv = 8.0
"""


def ffbench(*args: str) -> subprocess.CompletedProcess:
    """The CLI, run in a fresh temporary directory (its default recording goes to runs/ there)."""
    with tempfile.TemporaryDirectory() as cwd:
        return subprocess.run([sys.executable, "-m", "ffbench", *map(str, args)], cwd=cwd, capture_output=True, text=True, timeout=300)


def write(tmp_path, name: str, text: str):
    path = tmp_path / name
    path.write_text(text)
    return path


BAD = [
    # (file text, extra args, what the one line must say)
    ("duration = 2.0\n[plant\nmass = 1", [], ["invalid TOML", "line 2"]),
    (GOOD + '[[disturbance]]\nkind = "ripple"\nforce = 1.0\npitch = 1e-300\n', [], ["disturbance[0].pitch", "below 1e-09"]),
    # tomllib recurses per level: 2000 nested arrays were a RecursionError traceback
    (GOOD + "x = " + "[" * 2000 + "]" * 2000 + "\n", [], ["invalid TOML", "nested too deeply"]),
    (GOOD, ["--set", "controller.kp=" + "[" * 3000 + "]" * 3000], ["--set", "controller.kp", "nested too deeply"]),
    (GOOD.replace("kp = 40.0", "kpp = 40.0"), [], ["controller.kpp", "unknown key", "did you mean 'kp'"]),
    (GOOD.replace("duration = 2.0", ""), [], ["duration", "missing required key"]),
    (GOOD.replace("kp = 40.0", 'kp = "high"'), [], ["controller.kp", "expected float", "'high'"]),
    (GOOD.replace("mass = 1.0", "mass = -1.0"), [], ["plant.mass", "must be > 0", "-1.0"]),
    (GOOD + "rate = 0.0\n", [], ["controller.rate", "must be > 0"]),
    (GOOD + "rate = 3000.0\n", ["--set", "physics.timestep=1e-4"], ["controller.rate", "not a whole number of physics steps"]),
    (GOOD + "delay = 0.0015\n", [], ["controller.delay", "not a whole number of control ticks"]),
    (GOOD.replace("mass = 1.0", 'model = "three_mass"'), [], ["plant.model", "unknown model 'three_mass'"]),
    (GOOD.replace("mass = 1.0", "mass_b = 1.0"), [], ["plant.mass_b", "does not apply to a sliding_mass"]),
    (GOOD + "[expect]\nmax_abs_eror = 1.0\n", [], ["expect.max_abs_eror", "unknown metric", "max_abs_error"]),
    (GOOD + "[trajectry]\norder = 1\n", [], ["trajectry", "unknown key", "did you mean 'trajectory'"]),
    (GOOD.replace("order = 2", "order = 7"), [], ["trajectory.order", "must be one of"]),
    (GOOD, ["--set", "controller.kpp=1"], ["--set", "controller.kpp", "did you mean 'controller.kp'"]),
    (GOOD, ["--set", "controller.kp=abc"], ["controller.kp", "expected float", "'abc'"]),
    (GOOD, ["--set", "nonsense"], ["--set", "expected KEY=VALUE"]),
    (GOOD, ["--bogus-flag"], ["unrecognized arguments: --bogus-flag"]),
    # Values with no physical upper bound, refused before running with the limit in the message.
    (GOOD.replace("duration = 2.0", "duration = 1e6"), [], ["duration", "GB of memory"]),
    (GOOD + "delay = 1e9\n", [], ["controller.delay", "longer than the run"]),
    (GOOD, ["--set", "physics.timestep=1e-300"], ["physics.timestep", "more than 10,000 is not sensible"]),
    (GOOD, ["--set", "physics.timestep=1e-12"], ["physics.timestep", "more than 10,000 is not sensible"]),
    (GOOD, ["--set", "physics.noslip_iterations=9223372036854775807"], ["physics.noslip_iterations", "0 .. 1000"]),
    (GOOD, ["--set", "sensor.resolution=1e-320"], ["sensor.resolution", "below what a double resolves"]),
    (GOOD, ["--set", "sensor.noise=1e300"], ["sensor.noise", "divergence_limit"]),
    (GOOD, ["--set", "feedforward.model_error=1e308"], ["feedforward.model_error", "(-1, 100]"]),
    (GOOD, ["--set", "controller.kp=1e400"], ["controller.kp", "must be finite"]),
    (GOOD.replace("max_acceleration = 1.0", "max_acceleration = 1e-300"), [], ["trajectory", "ruckig cannot plan this move"]),
    (GOOD.replace("distance = 0.1", "distance = 1e300"), [], ["trajectory", "ruckig cannot plan this move"]),
    # A name is a name: it never chooses a folder.
    ('name = "../../evil"\n' + GOOD, [], ["name", "not a usable name"]),
    ('name = "/tmp/evil"\n' + GOOD, [], ["name", "not a usable name"]),
    ('name = "two\\nlines"\n' + GOOD, [], ["name", "not a usable name"]),
    ('name = ""\n' + GOOD, [], ["name", "not a usable name"]),
    ('name = "' + "x" * 5000 + '"\n' + GOOD, [], ["name", "at most 100"]),
    # Options out of range.
    (GOOD, ["--serve", "--grpc-port", "70000"], ["--grpc-port", "1 to 65535"]),
    (GOOD, ["--connect", "not a url"], ["--connect", "expected a viewer URL"]),
    (GOOD, ["--connect", "rerun+http://127.0.0.1:99999/proxy"], ["--connect", "expected a viewer URL"]),
    (GOOD, ["--rrd", "/proc/no/such/dir/x.rrd"], ["--rrd", "cannot write there"]),
]


@pytest.mark.parametrize("text, extra, needles", BAD, ids=[n[0] for _, _, n in BAD])
def test_bad_input_is_one_line_and_exit_2(tmp_path, text, extra, needles):
    path = write(tmp_path, "bad.toml", text)
    out = tmp_path / "out.json"
    out.write_text("precious")
    proc = ffbench("run", path, "--json", out, *extra)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, f"expected one line, got:\n{proc.stderr}"
    assert "Traceback" not in proc.stderr
    for needle in needles:
        assert needle in lines[0], f"{needle!r} not in {lines[0]!r}"
    if not extra:
        assert str(path) in lines[0] or "bad.toml" in lines[0], "the message names the file"
    assert out.read_text() == "precious", "an existing output was touched"


def test_missing_file_and_several_scenarios_validated_before_running(tmp_path):
    proc = ffbench("run", tmp_path / "nope.toml")
    assert proc.returncode == 2 and "nope.toml: no such file" in proc.stderr
    good = write(tmp_path, "good.toml", GOOD)
    bad = write(tmp_path, "bad.toml", GOOD.replace("kp = 40.0", "kp = -4.0"))
    out = tmp_path / "m.json"
    proc = ffbench("run", good, bad, "--json", out)
    assert proc.returncode == 2 and "bad.toml: controller.kp: must be >= 0" in proc.stderr
    assert "== good" not in proc.stdout, "nothing runs before every scenario is valid"
    assert not out.exists()


def test_run_writes_json_and_trace(tmp_path):
    out, trace = tmp_path / "m.json", tmp_path / "t.csv"
    proc = ffbench("run", SCENARIOS / "notes-friction-full-ff.toml", "--json", out, "--trace", trace, "--set", "controller.kp=80")
    assert proc.returncode == 0, proc.stderr
    assert "max_abs_error" in proc.stdout and "notes-friction-full-ff" in proc.stdout
    data = json.loads(out.read_text())
    assert set(data) >= {"name", "scenario", "metrics", "diverged", "diverged_at"}
    assert data["name"] == "notes-friction-full-ff" and data["diverged"] is False and data["diverged_at"] is None
    assert data["scenario"]["controller"]["kp"] == 80.0
    assert data["scenario"]["controller"]["force_limit"] == "inf"
    for name in ["max_abs_error", "rms_error", "max_abs_force", "final_error", "max_abs_error_accelerating",
                 "max_abs_error_constant_velocity", "max_abs_error_decelerating", "max_abs_error_at_rest"]:
        assert isinstance(data["metrics"][name], float), name
    with open(trace) as fh:
        rows = list(csv.reader(fh))
    header = rows[0]
    for col in ["t", "setpoint", "position", "velocity", "error", "force_feedback", "force_feedforward", "force"]:
        assert col in header, col
    assert len(rows) - 1 == 4501
    errors = [abs(float(r[header.index("error")])) for r in rows[1:]]
    assert max(errors) == pytest.approx(data["metrics"]["max_abs_error"], rel=1e-12)


def test_several_scenarios_json_list_and_two_mass_columns(tmp_path):
    out, traces = tmp_path / "m.json", tmp_path / "traces"
    proc = ffbench("run", SCENARIOS / "handbook-two-mass-k1.toml", SCENARIOS / "notes-pd-order2.toml", "--json", out, "--trace", traces)
    assert proc.returncode == 0, proc.stderr
    data = json.loads(out.read_text())
    assert [d["name"] for d in data] == ["handbook-two-mass-k1", "notes-pd-order2"]
    assert data[0]["metrics"]["max_abs_error_b"] is not None and data[1]["metrics"]["max_abs_error_b"] is None
    assert data[0]["scenario"]["plant"]["coulomb"] == pytest.approx(2.943)
    header = (traces / "handbook-two-mass-k1.csv").read_text().splitlines()[0].split(",")
    assert {"position_a", "position_b"} <= set(header)


def test_every_shipped_scenario_passes_check():
    proc = ffbench("check", "-q")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    n = len(list(SCENARIOS.glob("*.toml")))
    assert f"{n} passed, 0 failed" in proc.stdout


def test_check_fails_with_exit_1_on_a_broken_bound():
    proc = ffbench("check", SCENARIOS / "notes-pd-order2.toml", "--set", "expect.max_abs_error=1e-6")
    assert proc.returncode == 1
    assert "FAIL" in proc.stdout and "0 passed, 1 failed: notes-pd-order2" in proc.stdout


def test_check_fails_on_divergence(tmp_path):
    path = write(tmp_path, "unstable.toml", GOOD.replace("kp = 40.0", "kp = 1e6\ndelay = 0.005").replace("duration = 2.0", "duration = 5.0"))
    proc = ffbench("check", path)
    assert proc.returncode == 1
    assert "diverged" in proc.stdout and "FAIL" in proc.stdout


def test_list_shows_shipped_scenarios():
    proc = ffbench("list")
    assert proc.returncode == 0
    for f in SCENARIOS.glob("*.toml"):
        assert f.stem in proc.stdout


def test_a_shipped_scenario_runs_by_name_from_any_folder():
    proc = ffbench("run", "notes-pd-order2", "--no-rrd")
    assert proc.returncode == 0, proc.stderr
    assert "== notes-pd-order2" in proc.stdout
    proc = ffbench("run", "no-such-scenario")
    assert proc.returncode == 2 and "no shipped scenario of that name" in proc.stderr


def test_a_stem_that_is_not_a_name_becomes_a_safe_one(tmp_path):
    path = write(tmp_path, "my run (1).toml", GOOD)
    proc = subprocess.run([sys.executable, "-m", "ffbench", "run", str(path)], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "runs" / "my run _1_.rrd").exists()
    assert {p.parent for p in tmp_path.rglob("*.rrd")} == {tmp_path / "runs"}


def test_several_scenarios_fail_at_plant_or_setpoint_time_before_any_runs(tmp_path):
    good = write(tmp_path, "good.toml", GOOD)
    bad_model = write(tmp_path, "bad_model.toml", GOOD.replace("mass = 1.0", 'model = "broken.xml"'))
    (tmp_path / "broken.xml").write_text("<mujoco><worldbody><body><joint name='slide' type='slide'/><geom size='.1'/></body></worldbody></mujoco>")
    bad_move = write(tmp_path, "bad_move.toml", GOOD.replace("max_acceleration = 1.0", "max_acceleration = 1e-300"))
    for bad, needle in ((bad_model, "no actuator"), (bad_move, "ruckig cannot plan")):
        out = tmp_path / "m.json"
        proc = ffbench("run", good, bad, "--json", out)
        assert proc.returncode == 2 and needle in proc.stderr, proc.stderr
        assert "== good" not in proc.stdout, "nothing runs before every scenario can"
        assert not out.exists()


@pytest.mark.parametrize("change, needle", [
    ('gear="2"', "gear 2"),
    ('ctrllimited="true" ctrlrange="-1 1"', "ctrlrange/forcerange"),
    ('forcelimited="true" forcerange="-1 1"', "ctrlrange/forcerange"),
])
def test_actuators_whose_force_is_not_the_command_are_refused(tmp_path, change, needle):
    from reference import ROOT

    xml = (ROOT / "models" / "sliding_mass" / "sliding_mass.xml").read_text()
    tag = '<motor name="slide" class="sliding_mass" joint="slide"/>'
    assert tag in xml
    (tmp_path / "m.xml").write_text(xml.replace(tag, tag[:-2] + " " + change + "/>"))
    path = write(tmp_path, "s.toml", GOOD.replace("mass = 1.0", 'model = "m.xml"'))
    proc = ffbench("run", path, "--no-rrd")
    assert proc.returncode == 2 and needle in proc.stderr and len(proc.stderr.strip().splitlines()) == 1, proc.stderr


def test_position_actuator_and_two_actuators_are_refused(tmp_path):
    from reference import ROOT

    xml = (ROOT / "models" / "sliding_mass" / "sliding_mass.xml").read_text()
    tag = '<motor name="slide" class="sliding_mass" joint="slide"/>'
    for replacement, needle in (('<position name="slide" joint="slide" kp="10"/>', "not a plain force actuator"),
                                # Two actuators make a model of several joints, but not on one joint.
                                (tag + '<motor name="extra" joint="slide"/>', "two actuators drive joint 'slide'")):
        (tmp_path / "m.xml").write_text(xml.replace(tag, replacement))
        path = write(tmp_path, "s.toml", GOOD.replace("mass = 1.0", 'model = "m.xml"'))
        proc = ffbench("run", path, "--no-rrd")
        assert proc.returncode == 2 and needle in proc.stderr, proc.stderr


def test_a_force_mujoco_would_zero_is_a_divergence_not_a_result(tmp_path):
    """MuJoCo zeroes a control beyond 1e10 and warns "simulation is unstable": that run must not pass."""
    out = tmp_path / "m.json"
    for override in ("feedforward.kfa=1e308", "controller.kp=1e11"):
        proc = subprocess.run([sys.executable, "-m", "ffbench", "run", str(SCENARIOS / "notes-pd-order2.toml"), "--no-rrd", "--json", str(out),
                               "--set", override], cwd=tmp_path, capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr
        data = json.loads(out.read_text())
        assert data["diverged"] is True and data["diverged_reason"], (override, data["diverged_reason"])
        assert data["metrics"]["max_abs_force"] is None or data["metrics"]["max_abs_force"] < 1e10, "no force MuJoCo never applied"
        assert not (tmp_path / "MUJOCO_LOG.TXT").exists(), "MuJoCo's warnings come to ffbench, not to a log file in the user's folder"
        check = subprocess.run([sys.executable, "-m", "ffbench", "check", str(SCENARIOS / "notes-pd-order2.toml"), "--set", override],
                               cwd=tmp_path, capture_output=True, text=True, timeout=300)
        assert check.returncode == 1 and "diverged" in check.stdout


def test_converge_reports_each_metrics_change_at_a_finer_step(tmp_path):
    out = tmp_path / "m.json"
    proc = ffbench("run", SCENARIOS / "notes-friction-full-ff.toml", "--no-rrd", "--converge", "--json", out)
    assert proc.returncode == 0, proc.stderr
    assert "numerical error" in proc.stdout
    conv = json.loads(out.read_text())["convergence"]["max_abs_error"]
    assert conv["change"] == pytest.approx(abs(conv["value"] - conv["fine"]))
    # Independent check: the same scenario at a ten times finer step, run directly.
    import ffbench as fb

    fine = fb.run(fb.load(SCENARIOS / "notes-friction-full-ff.toml", ["physics.timestep=1e-4"])).metrics["max_abs_error"]
    assert conv["fine"] == pytest.approx(fine, rel=1e-12)
    assert conv["relative"] < 1e-3, "the default step is converged on the friction case"


def test_converge_also_tightens_the_friction_solver_and_finds_creep(tmp_path):
    """On the SCARA (coupled joints with Coulomb friction) `--converge` reruns with 200 noslip passes to tolerance 0:
    at the default solver the shoulder's error at rest does not move; with MuJoCo's own noslip settings (3 passes to
    1e-6) the shoulder creeps and `--converge` shows it."""
    import ffbench as fb

    name = "scara-inverse-dynamics"
    tight = fb.run(fb.load(name, ["physics.noslip_iterations=200", "physics.noslip_tolerance=0"])).metrics["final_error_shoulder"]
    changes = []
    for extra in ([], ["--set", "physics.noslip_iterations=3", "--set", "physics.noslip_tolerance=1e-6"]):
        out = tmp_path / f"m{len(extra)}.json"
        proc = ffbench("run", name, "--no-rrd", "--converge", "--json", out, *extra)
        assert proc.returncode in (0, 1), proc.stderr
        assert "noslip passes to tolerance 0" in proc.stdout
        conv = json.loads(out.read_text())["convergence"]["final_error_shoulder"]
        assert conv["friction"] == pytest.approx(tight, rel=1e-12), "the tighter solver's run, run directly"
        changes.append(conv["friction_relative"])
    assert changes[0] < 1e-3, f"stiction is converged at the default friction solver: {changes[0]:.3g}"
    assert changes[1] > 10 * changes[0], f"MuJoCo's default noslip settings let the SCARA creep: {changes}"


def test_version():
    proc = ffbench("--version")
    assert proc.returncode == 0 and proc.stdout.startswith("ffbench ")


def test_every_commands_help_prints():
    """`ffbench --help` and each command's: argparse formats every help string with %, so a bare '%' in one
    (as '95 % intervals' was) breaks all of them with a TypeError."""
    from ffbench.cli import build_parser
    from ffbench.doctables import _subcommands

    for command in ["", *_subcommands(build_parser())]:
        proc = subprocess.run([sys.executable, "-m", "ffbench", *([command] if command else []), "--help"], capture_output=True, text=True, timeout=60)
        assert proc.returncode == 0 and proc.stdout.startswith("usage: ffbench") and not proc.stderr, (command, proc.stderr[-300:])
