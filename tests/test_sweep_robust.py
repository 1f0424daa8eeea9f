"""Sweeps over files and sizes (issue 18): path-valued grid keys are the scenario file's neighbours, a sweep too
large to build is refused before anything is built, and --resume refuses a plan whose files changed."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

import ffbench
from ffbench import sweeps
from reference import ROOT, SCENARIOS

LAW = """class Law:
    '''PD, kp {kp} and kv 2, written out.'''

    def __call__(self, k, r):
        return {kp} * (r.setpoint - r.position) + 2.0 * (r.setpoint_velocity - r.velocity)
"""


@pytest.fixture
def study(tmp_path) -> Path:
    """A scenario in study/ with two laws in study/laws/ and a setpoint CSV in study/data/; run from elsewhere."""
    folder = tmp_path / "study"
    (folder / "laws").mkdir(parents=True)
    (folder / "data").mkdir()
    for name, kp in (("a", 40.0), ("b", 60.0)):
        (folder / "laws" / f"{name}.py").write_text(LAW.format(kp=kp))
    text = (SCENARIOS / "notes-pd-order1.toml").read_text().replace("duration = 12.0", 'name = "study"\nduration = 3.0')
    (folder / "study.toml").write_text(text)
    (tmp_path / "elsewhere").mkdir()
    return folder / "study.toml"


def ffbench_cli(cwd: Path, *args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ffbench", *map(str, args)], cwd=cwd, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})


def test_a_grid_over_laws_finds_them_beside_the_scenario_file(study):
    # The law's file is relative to the scenario's folder, as the scenario's own controller.law would be.
    s = ffbench.load(study)
    p = sweeps.plan(s, ["controller.law=laws/a.py:Law,laws/b.py:Law"])
    laws = [smp.scenario["controller"]["law"] for smp in p.samples]
    assert laws == [f"{study.parent.resolve() / 'laws' / n}.py:Law" for n in "ab"], laws
    rows = sweeps.run_sweep(p.samples, None, workers=1, progress=False)
    # law a is the built-in PD of the scenario (kp 40, kv 2): its row is the plain run's
    assert rows[0]["max_abs_error"] == ffbench.run(s).metrics["max_abs_error"]
    assert rows[1]["max_abs_error"] < rows[0]["max_abs_error"], "kp 60 follows the ramp more closely than kp 40"
    proc = ffbench_cli(study.parent.parent / "elsewhere", "sweep", study, "--grid", "controller.law=laws/a.py:Law,laws/b.py:Law",
                       "--workers", "1", "--worst", "0", "--no-progress")
    assert proc.returncode == 0, proc.stderr


def test_a_grid_over_setpoint_files_and_models_finds_them_beside_the_scenario_file(study):
    folder = study.parent
    t = [i / 100 for i in range(301)]
    for name, end in (("slow", 0.2), ("fast", 0.4)):
        rows = ["t,position"] + [f"{x:.2f},{end * min(1.0, x / 3.0) ** 2 * (3 - 2 * min(1.0, x / 3.0)):.12g}" for x in t]
        (folder / "data" / f"{name}.csv").write_text("\n".join(rows) + "\n")
    (folder / "data" / "mass.xml").write_text((ROOT / "models" / "sliding_mass" / "sliding_mass.xml").read_text())
    text = study.read_text()
    start, end = text.index("[trajectory]"), text.index("[controller]")
    (folder / "csv.toml").write_text(text[:start] + '[trajectory]\nkind = "file"\npath = "data/slow.csv"\n\n' + text[end:])
    s = ffbench.load(folder / "csv.toml")
    p = sweeps.plan(s, ["trajectory.path=data/slow.csv,data/fast.csv", "plant.model=data/mass.xml"])
    assert [smp.scenario["trajectory"]["path"] for smp in p.samples] == [str(folder.resolve() / "data" / f"{n}.csv") for n in ("slow", "fast")]
    rows = sweeps.run_sweep(p.samples, None, workers=1, progress=False)
    assert rows[1]["max_abs_error"] > rows[0]["max_abs_error"], "twice the distance in the same time: a larger error"


@pytest.mark.parametrize("feedforward", ["gains", "model"])
def test_a_grid_over_models_takes_each_models_own_mass(tmp_path, feedforward):
    # The plan resolved plant.mass from the base model (1 kg) and gave it to every model on the grid: heavy.xml's
    # 2 kg was never simulated. Each sample must be the plain run of its model (and a model-based feedforward
    # designed on that model's mass), to the last bit that a run's determinism gives.
    xml = (ROOT / "models" / "sliding_mass" / "sliding_mass.xml").read_text()
    assert xml.count('mass="1"') == 1
    (tmp_path / "light.xml").write_text(xml)
    (tmp_path / "heavy.xml").write_text(xml.replace('mass="1"', 'mass="2"'))
    (tmp_path / "m.toml").write_text(f'duration = 1.0\n[trajectory]\norder = 2\ndistance = 0.05\nmax_velocity = 0.2\n'
                                     f'max_acceleration = 1.0\nstart = 0.1\n[feedforward]\nmode = "{feedforward}"\n')
    s = ffbench.load(tmp_path / "m.toml")
    p = sweeps.plan(s, ["plant.model=light.xml,heavy.xml"])
    assert [smp.scenario["plant"]["mass"] for smp in p.samples] == [1.0, 2.0], "each sample's mass is its model file's"
    rows = sweeps.run_sweep(p.samples, None, workers=1, progress=False)
    for row, name in zip(rows, ("light.xml", "heavy.xml")):
        plain = ffbench.run(ffbench.load(tmp_path / "m.toml", [f"plant.model={name}"]))
        assert plain.scenario.plant.mass == (2.0 if name == "heavy.xml" else 1.0)
        assert row["max_abs_error"] == pytest.approx(plain.metrics["max_abs_error"], rel=0, abs=1e-12), name
    if feedforward == "gains":  # PD alone: twice the mass lags further behind
        assert rows[1]["max_abs_error"] > 1.2 * rows[0]["max_abs_error"], rows
    # A model that the scenario's explicit keys do not fit is refused in one line, naming the grid's value.
    with pytest.raises(ffbench.InputError, match=r"--grid: plant.model=two_mass: plant.mass: does not apply to a two_mass plant"):
        sweeps.plan(ffbench.load(tmp_path / "m.toml", ["plant.mass=3"]), ["plant.model=light.xml,two_mass"])


@pytest.mark.parametrize("args, needles", [
    (dict(samples=10 ** 12, vary=["plant.mass=5%"]), ["--samples", "1000000000000 draws per grid point", "at most 100,000"]),
    (dict(grid=["controller.kp=" + ",".join(str(i + 1) for i in range(1000)), "controller.kv=" + ",".join(str(i + 1) for i in range(1000))]),
     ["--grid", "1000 (controller.kp) x 1000 (controller.kv) makes 1,000,000 samples", "at most 100,000"]),
])
def test_a_sweep_too_large_to_build_is_refused_before_building(study, args, needles):
    s = ffbench.load(study)
    t0 = time.monotonic()
    with pytest.raises(ffbench.InputError) as info:
        sweeps.plan(s, args.get("grid", ()), args.get("vary", ()), args.get("samples"))
    assert time.monotonic() - t0 < 2.0, "refused before building any sample"
    assert all(n in str(info.value) for n in needles), str(info.value)
    with pytest.raises(ffbench.InputError):  # and from the Python API
        ffbench.sweep(s, grid=args.get("grid", ()), vary=args.get("vary", ()), samples=args.get("samples"))


def test_a_sweep_section_too_large_is_refused_naming_the_file_and_key(study):
    text = study.read_text() + '\n[sweep]\nsamples = 200000\nvary = {"plant.mass" = "5%"}\n'
    study.write_text(text)
    proc = ffbench_cli(study.parent, "sweep", study)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and f"{study}: sweep.samples: 200000 draws per grid point: at most 100,000" in lines[0], proc.stderr


@pytest.mark.parametrize("changed", ["law", "model"])
def test_resume_after_a_file_of_the_plan_changed_is_refused_naming_it(study, changed):
    folder = study.parent
    (folder / "data" / "mass.xml").write_text((ROOT / "models" / "sliding_mass" / "sliding_mass.xml").read_text())
    args = ["sweep", study, "--grid", "controller.law=laws/a.py:Law,laws/b.py:Law", "--set", "plant.model=data/mass.xml",
            "--workers", "1", "--worst", "0", "--no-progress", "--out", "out"]
    proc = ffbench_cli(folder, *args)
    assert proc.returncode == 0, proc.stderr
    assert ffbench_cli(folder, *args, "--resume").returncode == 0, "an unchanged plan resumes"
    table = (folder / "out" / "samples.csv").read_bytes()
    target = folder / "laws" / "b.py" if changed == "law" else folder / "data" / "mass.xml"
    target.write_text(target.read_text().replace("60.0", "61.0") if changed == "law" else target.read_text().replace('mass="1"', 'mass="1.5"') + "\n<!-- changed -->\n")
    proc = ffbench_cli(folder, *args, "--resume")
    assert proc.returncode == 2, proc.stderr
    line = proc.stderr.strip().splitlines()[-1]
    assert f"{target.resolve()} changed since the sweep started" in line and "Traceback" not in proc.stderr, proc.stderr
    assert (folder / "out" / "samples.csv").read_bytes() == table, "the table is left as it was"


HELPED = {  # a law and a feedforward function that import a module of the user's, beside them
    "lawh.py": "import os, sys\nsys.path.insert(0, os.path.dirname(__file__))\nimport gains_helper\n\n\nclass PDH:\n"
               "    def __call__(self, k, r):\n"
               "        return gains_helper.K * (40 * (r.setpoint - r.position) + 8 * (r.setpoint_velocity - r.velocity))\n",
    "ffh.py": "import os, sys\nimport numpy as np\nsys.path.insert(0, os.path.dirname(__file__))\nfrom gains_helper import K\n\n\n"
              "def ff(setpoint, plant):\n    return K * np.asarray(setpoint.acceleration)\n",
}


@pytest.mark.parametrize("code", [("controller.law", "lawh.py:PDH"), ("controller.law", "lawh:PDH"), ("feedforward.function", "ffh.py:ff")],
                         ids=["law-file", "law-module", "feedforward-function"])
def test_resume_after_a_module_the_users_code_imports_changed_is_refused_naming_it(tmp_path, code):
    # lawh.py imports gains_helper.py; gains_helper.py changed between the cut run and the resume: the samples would
    # mix two laws (K = 1 and K = 3), and only the files the scenario names were hashed.
    key, spec = code
    for name, text in HELPED.items():
        (tmp_path / name).write_text(text)
    helper = tmp_path / "gains_helper.py"
    helper.write_text("K = 1.0\n")
    extra = '[feedforward]\nmode = "function"\n' if key == "feedforward.function" else ""
    (tmp_path / "h.toml").write_text(f'duration = 1.0\n[trajectory]\ndistance = 0.05\nmax_acceleration = 1.0\n{extra}')
    args = ["sweep", "h.toml", "--set", f"{key}={spec}", "--vary", "plant.mass=5%", "--samples", "3",
            "--workers", "1", "--worst", "0", "--no-progress", "--out", "out"]
    proc = ffbench_cli(tmp_path, *args)
    assert proc.returncode == 0, proc.stderr
    import json

    files = json.loads((tmp_path / "out" / "plan.json").read_text())["files"]
    assert str(helper.resolve()) in files, f"the imported module is one of the plan's files: {files}"
    assert not any("site-packages" in f or "/numpy/" in f for f in files), files
    assert ffbench_cli(tmp_path, *args, "--resume").returncode == 0, "an unchanged plan resumes"
    table = (tmp_path / "out" / "samples.csv").read_bytes()
    helper.write_text("K = 3.0\n")
    proc = ffbench_cli(tmp_path, *args, "--resume")
    assert proc.returncode == 2, proc.stderr
    line, = proc.stderr.strip().splitlines()
    assert f"--resume: out: {helper.resolve()} changed since the sweep started" in line, line
    assert (tmp_path / "out" / "samples.csv").read_bytes() == table, "the table is left as it was"


def test_a_missing_file_on_the_grid_is_refused_before_any_sample_runs(study, tmp_path):
    # The second law's file does not exist: found while planning, not after sample 0 has run (and written its row).
    out = tmp_path / "out"
    proc = ffbench_cli(study.parent, "sweep", study, "--grid", "controller.law=laws/a.py:Law,laws/nope.py:Law",
                       "--workers", "1", "--no-progress", "--out", out)
    assert proc.returncode == 2, proc.stderr
    line, = proc.stderr.strip().splitlines()
    assert "sample 1" in line and "controller.law" in line and "nope.py" in line and "no such file" in line, line
    assert not (out / "samples.csv").exists(), "nothing ran"
    # a file that exists but lacks the name is refused the same way
    with pytest.raises(ffbench.InputError, match=r"sample 1 .*has no 'Lawx'"):
        sweeps.plan(ffbench.load(study), ["controller.law=laws/a.py:Law,laws/b.py:Lawx"])
    with pytest.raises(ffbench.InputError, match=r"sample 0 .*trajectory.path: no such file"):
        sweeps.plan(ffbench.load(study), ["trajectory.kind=file", "trajectory.path=data/none.csv"])


@pytest.mark.parametrize("args, needle", [
    (["--grid", "controller.kp=20,40", "--grid", "controller.kp=60"], "--grid: controller.kp: given twice"),
    (["--grid", "controller.kp=20,40,20.0"], "--grid: controller.kp: value 20 given twice"),
    (["--grid", "controller.law=laws/a.py:Law,./laws/a.py:Law"], "--grid: controller.law: value '"),
    (["--vary", "plant.mass=5%", "--vary", "plant.mass=1%"], "--vary: plant.mass: given twice"),
    (["--grid", "plant.mass=1,2", "--vary", "plant.mass=5%"], "--grid: plant.mass: is also varied"),
    (["--vary", "plant.mass=1e308"], "--vary: plant.mass: a width of 1e+308"),
    (["--grid", "controller.kp=20,40", "--address", "127.0.0.1:1"], "--address: 127.0.0.1:1: is the Ray cluster's address"),
])
def test_an_ambiguous_or_overflowing_sweep_is_refused_in_one_line(study, args, needle):
    # Given twice, the last value used to win silently; a key both on the grid and drawn was tabulated as "-";
    # a width of 1e308 overflowed numpy's uniform draw (a traceback).
    proc = ffbench_cli(study.parent, "sweep", study, *args, "--workers", "1", "--no-progress")
    assert proc.returncode == 2, proc.stderr
    line, = proc.stderr.strip().splitlines()
    assert needle in line, line


@pytest.mark.parametrize("address, needle", [
    ("127.0.0.1:1", "no Ray cluster reachable there"),
    ("http://127.0.0.1:1", "expected HOST:PORT"),
    ("ray://", "expected HOST:PORT"),
    ("host:notaport", "expected HOST:PORT"),
])
def test_a_ray_address_where_no_cluster_listens_is_refused_at_once(address, needle):
    # ray.init retries an address where nothing listens for minutes (a sweep seemed to hang): refused in seconds.
    from ffbench.sweeps.executors import check_address

    start = time.monotonic()
    with pytest.raises(ffbench.InputError, match=needle):
        check_address(address)
    assert time.monotonic() - start < 10
    check_address("auto")  # Ray's own names are Ray's to resolve
    check_address(None)


PARAM_LAW = """class Law:
    '''PD with kp a parameter and kv 2, written out.'''

    def __init__(self, kp=40.0):
        self.kp = kp

    def __call__(self, k, r):
        return self.kp * (r.setpoint - r.position) + 2.0 * (r.setpoint_velocity - r.velocity)
"""


def test_a_grid_and_a_draw_over_a_laws_parameter(study):
    """--grid controller.params.kp: each sample is the run of a law with that kp written in its file (laws/a.py, b.py);
    --vary draws it around the scenario's [controller.params] value."""
    (study.parent / "laws" / "param.py").write_text(PARAM_LAW)
    s = ffbench.load(study, ['controller.law="laws/param.py:Law"', "controller.params.kp=40.0"])
    p = sweeps.plan(s, ["controller.params.kp=40,60"])
    assert [smp.scenario["controller"]["params"] for smp in p.samples] == [{"kp": 40}, {"kp": 60}]
    rows = sweeps.run_sweep(p.samples, None, workers=1, progress=False)
    for row, name in zip(rows, "ab"):
        written = ffbench.run(ffbench.load(study, [f'controller.law="laws/{name}.py:Law"']))
        assert row["max_abs_error"] == written.metrics["max_abs_error"], (row["controller.params.kp"], name)
    drawn = sweeps.plan(s, (), ["controller.params.kp=10%"], samples=5)
    kps = [smp.settings["controller.params.kp"] for smp in drawn.samples]
    assert len(set(kps)) == 5 and all(36.0 <= kp <= 44.0 for kp in kps), kps
    assert all(smp.scenario["controller"]["params"] == {"kp": kp} for smp, kp in zip(drawn.samples, kps))


@pytest.mark.parametrize("args, needle", [
    (dict(grid=["controller.params.kq=40,60"]), "sample 0 (controller.params.kq=40): controller.params: "),
    (dict(vary=["controller.params.kd=5%"]), "controller.params.kd: has no nominal value to vary"),
])
def test_a_parameter_the_law_does_not_take_is_refused_before_any_sample_runs(study, args, needle):
    (study.parent / "laws" / "param.py").write_text(PARAM_LAW)
    s = ffbench.load(study, ['controller.law="laws/param.py:Law"', "controller.params.kp=40.0"])
    with pytest.raises(ffbench.InputError) as info:
        sweeps.plan(s, args.get("grid", ()), args.get("vary", ()))
    assert needle in str(info.value) and "\n" not in str(info.value), str(info.value)
    if "kq" in needle:
        assert "does not take these parameters: got an unexpected keyword argument 'kq'" in str(info.value)
