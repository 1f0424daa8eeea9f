"""No output replaces an input (issue 18: "no input changed"), and CSV setpoints as spreadsheets write them.

Found by fuzzing: `learn --rrd s.toml`, `frf --rrd s.toml` and `run --trace s.toml` overwrote the
scenario file; `--trace` onto the setpoint CSV and `--rrd`/`--json` onto the law's file overwrote those.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import ffbench
from reference import ROOT

SCENARIO = """duration = 1.0
[plant]
mass = 1.0
viscous = 1.0
[trajectory]
kind = "file"
path = "p.csv"
[controller]
kp = 40.0
kv = 8.0
law = "law.py:L"
"""
LAW = """class L:
    def reset(self, info):
        pass

    def __call__(self, k, r):
        return 40.0 * (r.reference - r.position) + 8.0 * (r.reference_velocity - r.velocity)
"""
CSV = "t,position\n0,0\n0.5,0.05\n1,0.1\n"


def ffbench_cli(cwd: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ffbench", *args], cwd=cwd, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})


def digest(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir()) if p.is_file()}


@pytest.mark.parametrize("command, flag, target, what", [
    (["run", "--no-rrd"], "--trace", "s.toml", "the scenario file being read"),
    (["run", "--no-rrd"], "--trace", "p.csv", "trajectory.path"),
    (["run"], "--rrd", "law.py", "controller.law"),
    (["run", "--no-rrd"], "--json", "law.py", "controller.law"),
    (["learn", "--trials", "1"], "--rrd", "s.toml", "the scenario file being read"),
    (["frf", "--periods", "2", "--realisations", "1"], "--rrd", "s.toml", "the scenario file being read"),
    (["frf", "--periods", "2", "--realisations", "1"], "--trace", "p.csv", "trajectory.path"),
])
def test_an_output_onto_an_input_is_refused_before_running(tmp_path, command, flag, target, what):
    for name, text in (("s.toml", SCENARIO), ("law.py", LAW), ("p.csv", CSV)):
        (tmp_path / name).write_text(text)
    before = digest(tmp_path)
    proc = ffbench_cli(tmp_path, command[0], "s.toml", *command[1:], flag, target)
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == 2 and len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert flag in lines[0] and target in lines[0] and what in lines[0], lines[0]
    assert digest(tmp_path) == before  # nothing written, nothing replaced
    assert not (tmp_path / "runs").exists()


SCENE = """<mujoco model="scene">
  <include file="parts/body.xml"/>
  <worldbody><light pos="0 0 3"/></worldbody>
</mujoco>
"""
BODY = """<mujoco model="body">
  <worldbody>
    <body name="carriage"><joint name="slide" type="slide" axis="1 0 0"/><geom type="box" size="0.1 0.1 0.1" mass="2"/></body>
  </worldbody>
  <actuator><motor name="drive" joint="slide"/></actuator>
</mujoco>
"""


@pytest.mark.parametrize("command", [["run", "--no-rrd"], ["modes"]])
def test_a_file_the_model_includes_is_an_input_too(tmp_path, command):
    """An MJCF pulled in by <include> (here from a subfolder) is read by the run as much as the model named in plant.model:
    --json onto it was written over it (found by fuzzing)."""
    (tmp_path / "parts").mkdir()
    (tmp_path / "scene.xml").write_text(SCENE)
    (tmp_path / "parts" / "body.xml").write_text(BODY)
    (tmp_path / "s.toml").write_text('duration = 0.5\n[plant]\nmodel = "scene.xml"\n[trajectory]\ndistance = 0.01\n')
    assert ffbench.run(ffbench.load(tmp_path / "s.toml")).scenario.plant.mass == pytest.approx(2.0)  # the included body is the plant
    before = digest(tmp_path / "parts")
    proc = ffbench_cli(tmp_path, command[0], "s.toml", *command[1:], "--json", "parts/body.xml")
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == 2 and len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert "--json" in lines[0] and "scene.xml includes" in lines[0], lines[0]
    assert digest(tmp_path / "parts") == before


@pytest.mark.parametrize("flag, target", [("--trace", "laws.py"), ("--json", "other.py"), ("--json", "model.xml")])
def test_code_and_models_are_never_outputs(tmp_path, flag, target):
    """A .py file (code) or an .xml file (a model) that the run does not read is not written over either: the user's
    other laws and models sit in the same folder (found by fuzzing: --trace laws.py replaced a law file)."""
    (tmp_path / "s.toml").write_text(SCENARIO.replace('law = "law.py:L"\n', ""))
    (tmp_path / "p.csv").write_text(CSV)
    (tmp_path / target).write_text("# mine\n")
    before = digest(tmp_path)
    proc = ffbench_cli(tmp_path, "run", "s.toml", "--no-rrd", flag, target)
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == 2 and len(lines) == 1 and flag in lines[0] and target in lines[0], proc.stderr
    assert digest(tmp_path) == before


def test_a_fitted_log_is_not_replaced_by_the_fit_outputs(tmp_path):
    log = tmp_path / "log.csv"
    t = np.arange(0, 2, 1e-3)
    log.write_text("t,force,position\n" + "\n".join(f"{a:.3f},{np.sin(7 * a):.6f},{0.01 * np.sin(3 * a):.6f}" for a in t) + "\n")
    before = digest(tmp_path)
    proc = ffbench_cli(tmp_path, "fit", "log.csv", "--plant", "sliding_mass", "--rrd", "log.csv")
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == 2 and len(lines) == 1 and "the log being fitted" in lines[0], proc.stderr
    assert digest(tmp_path) == before


def test_a_csv_with_a_byte_order_mark_reads_as_without(tmp_path):
    """Spreadsheets write UTF-8 with a byte-order mark; the first column is still 't'."""
    t = np.arange(1001) / 1000.0  # the control ticks' own times
    x = 0.05 * (1 - np.cos(np.pi * t))
    body = "t,position\n" + "\n".join(f"{a!r},{b!r}" for a, b in zip(t.tolist(), x.tolist())) + "\n"
    runs = []
    for name, prefix in (("plain", ""), ("bom", "\ufeff")):
        (tmp_path / f"{name}.csv").write_text(prefix + body, encoding="utf-8")
        (tmp_path / f"{name}.toml").write_text(SCENARIO.replace("p.csv", f"{name}.csv").replace('law = "law.py:L"\n', ""))
        runs.append(ffbench.run(ffbench.load(tmp_path / f"{name}.toml")))
    # the samples sit on the ticks, so the setpoint is the CSV's own positions (independent of the interpolant)
    assert np.array_equal(runs[0].trace["setpoint"], x) and np.array_equal(runs[1].trace["setpoint"], x)
    assert np.array_equal(runs[0].trace["position"], runs[1].trace["position"])


def test_a_csv_whose_times_cannot_be_interpolated_names_the_file(tmp_path):
    (tmp_path / "p.csv").write_text("t,position\n0,0\n1e300,0.1\n")
    (tmp_path / "s.toml").write_text(SCENARIO.replace('law = "law.py:L"\n', ""))
    with pytest.raises(ffbench.InputError) as info:
        ffbench.run(ffbench.load(tmp_path / "s.toml"))
    message = str(info.value)
    assert "trajectory.path" in message and "p.csv" in message and "cannot be interpolated" in message, message


def test_a_scenario_and_a_log_with_a_byte_order_mark_read_as_without(tmp_path):
    """Windows editors save UTF-8 with a byte-order mark; tomllib took it for a key ("invalid TOML" at line 1)."""
    from reference import SCENARIOS

    text = (SCENARIOS / "notes-pd-order1.toml").read_text()
    plain, marked = tmp_path / "plain.toml", tmp_path / "marked.toml"
    plain.write_text(text)
    marked.write_text(text, encoding="utf-8-sig")
    assert marked.read_bytes()[:3] == b"\xef\xbb\xbf"
    assert ffbench.load(marked).to_dict() == ffbench.load(plain).to_dict() | {"name": ffbench.load(marked).name}
    proc = ffbench_cli(tmp_path, "check", str(marked))
    assert proc.returncode == 0, proc.stderr
    # a machine's log for fit: its first comment line is a key, not text before the header
    from ffbench.analysis import fit as fit_mod

    rows = ["# rate = 1000", "t,force,position"] + [f"{k / 1000:g},{k % 7 - 3:g},{k * 1e-4:g}" for k in range(400)]
    (tmp_path / "log.csv").write_text("\n".join(rows) + "\n")
    (tmp_path / "log-bom.csv").write_text("\n".join(rows) + "\n", encoding="utf-8-sig")
    a, b = fit_mod.read_log(tmp_path / "log.csv"), fit_mod.read_log(tmp_path / "log-bom.csv")
    assert a.keys == b.keys and np.array_equal(a.force, b.force) and np.array_equal(a.position, b.position)
