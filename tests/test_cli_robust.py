"""The command line under odd requests (issue 18): what cannot be made is refused before anything runs,
a failed run shows no "pass", and the messages say what really happens."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from reference import PLAIN_MOVE, ROOT, SCENARIOS


def ffbench(cwd: Path, *args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ffbench", *map(str, args)], cwd=cwd, capture_output=True, text=True, timeout=timeout,
                          env={**__import__("os").environ, "PYTHONPATH": str(ROOT)})


def one_line(proc: subprocess.CompletedProcess) -> str:
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    return lines[0]


def test_a_figure_of_one_joint_and_several_draws_both(tmp_path):
    """One engine, one figure: a robot and a one-joint plant in one overlay, one panel per quantity and unit (it was a traceback)."""
    proc = ffbench(tmp_path, "run", "scara-pd", "notes-pd-order1", "--plot", "mix.png", "--json", "m.json", "--no-rrd", "--set", "duration=1.5")
    assert proc.returncode == 0, proc.stderr
    assert [d["name"] for d in json.loads((tmp_path / "m.json").read_text())] == ["scara-pd", "notes-pd-order1"]
    assert (tmp_path / "mix.png").stat().st_size > 10_000
    import ffbench as api

    fig = api.plot([api.run(api.load(n, ["duration=1.5"])) for n in ("scara-pd", "notes-pd-order1")])
    labels = [ax.get_ylabel() for ax in fig.axes]
    assert "tool point error [m]" in labels and "angle [rad]" in labels and "error [m]" in labels, labels
    legend = " ".join(t.get_text() for ax in fig.axes if ax.get_legend() for t in ax.get_legend().get_texts())
    assert "scara-pd: shoulder error" in legend and "notes-pd-order1: error r - x" in legend, legend


LAW = textwrap.dedent("""\
    class Late:
        '''PD (kp 40, kv 2) that fails at t = 1.001 s (tick 1001).'''

        def __call__(self, k, r):
            if k == 1001:
                raise RuntimeError("my bug")
            return 40.0 * (r.setpoint - r.position) + 2.0 * (r.setpoint_velocity - r.velocity)
    """)


def test_a_run_whose_law_fails_shows_no_pass(tmp_path):
    (tmp_path / "late.py").write_text(LAW)
    text = (SCENARIOS / "notes-pd-order1.toml").read_text().replace("kv = 2.0 ", 'law = "late.py:Late"\nkv = 2.0 ')
    (tmp_path / "late.toml").write_text(text)
    proc = ffbench(tmp_path, "run", "late.toml", "--no-rrd")
    assert proc.returncode == 1, proc.stdout + proc.stderr
    # the run up to there is within the bound (the move starts at t = 1 s), but it is not checked: it did not finish
    assert "FAILED at tick 1001 (t = 1.001 s)" in proc.stdout, proc.stdout
    assert "pass" not in proc.stdout and "not checked" in proc.stdout, proc.stdout
    assert "late.toml: controller.law: tick 1001 (t = 1.001 s): raised RuntimeError: my bug" in proc.stderr


def test_a_diverged_run_shows_no_pass(tmp_path):
    """kp = 1e308 diverges at the move's first tick (t = 1.001 s: the force is 2e304 N): the metrics of the 1001 ticks at
    rest before are all zero, within every bound, yet the run failed. run's table says FAIL as check does, never pass."""
    text = (SCENARIOS / "notes-pd-order1.toml").read_text()
    (tmp_path / "d.toml").write_text(text)
    run = ffbench(tmp_path, "run", "d.toml", "--no-rrd", "--set", "controller.kp=1e308")
    check = ffbench(tmp_path, "check", "d.toml", "--set", "controller.kp=1e308")
    assert run.returncode == 0 and "DIVERGED at t = " in run.stdout, run.stdout + run.stderr
    assert "pass" not in run.stdout and "FAIL: diverged" in run.stdout, run.stdout
    assert check.returncode == 1 and "FAIL" in check.stdout, check.stdout


@pytest.mark.parametrize("args, needle", [
    (["--json", "a.json", "--json", "b.json"], "--json: given 2 times"),
    (["--trace=a.csv", "--trace", "b.csv"], "--trace: given 2 times"),
    (["--rrd", "x.rrd"], "--rrd: x.rrd: given with --no-rrd"),
    (["--spawn", "--connect", "rerun+http://127.0.0.1:9/proxy"], "--connect: rerun+http://127.0.0.1:9/proxy: given with --spawn"),
    (["--set", "controller.kp=10", "--set", "controller.kp = 20"], "--set: controller.kp: set 2 times"),  # the last won, silently
    (["--set", "controller.params.g=1", "--set", "controller.params.g=2"], "--set: controller.params.g: set 2 times"),
])
def test_a_flag_of_one_value_given_twice_is_refused(tmp_path, args, needle):
    """argparse lets the last of a repeated flag win silently (found by fuzzing: --json a.json --json b.json wrote only
    b.json); --no-rrd with --rrd recorded nothing without a word. --set, which collects, may repeat, each key once."""
    proc = ffbench(tmp_path, "run", "notes-pd-order1", "--no-rrd", *args)
    assert proc.returncode == 2 and needle in one_line(proc), proc.stderr
    assert not list(tmp_path.iterdir()), "nothing written"
    proc = ffbench(tmp_path, "run", "notes-pd-order1", "--no-rrd", "--set", "duration=0.5", "--set", "controller.kp=10", "--json", "m.json")
    assert proc.returncode == 0 and json.loads((tmp_path / "m.json").read_text())["scenario"]["controller"]["kp"] == 10.0, proc.stderr


@pytest.mark.parametrize("args, needle", [
    (["--set", "duration=1e308"], "duration: 1e+308 s at 1000 Hz is more control ticks than a computer holds"),  # it said "about inf GB"
    (["--set", "disturbance=[{on='a'}]"], "--set: disturbance: [[disturbance]] is a list of tables: write them in the scenario file"),
    (["--set", "disturbance.kind='step'"], "[[disturbance]] is a list of tables"),
])
def test_messages_say_what_is_wrong(tmp_path, args, needle):
    """Found by fuzzing: messages that said "about inf GB" or "unknown key" for a table the user may only write in the file."""
    proc = ffbench(tmp_path, "run", "notes-pd-order1", "--no-rrd", *args)
    assert proc.returncode == 2 and needle in one_line(proc), proc.stderr


def test_a_disturbance_on_no_joint_lists_the_joints_it_may_be_on(tmp_path):
    """One joint: it said '"a" or one of slide'; now the names, once each, as a list."""
    text = (SCENARIOS / "notes-pd-order1.toml").read_text() + '\n[[disturbance]]\nkind = "step"\nforce = 1.0\non = "x"\n'
    (tmp_path / "d.toml").write_text(text)
    line = one_line(ffbench(tmp_path, "run", "d.toml", "--no-rrd"))
    assert "disturbance[0].on: 'x' is not a joint of this plant: \"a\" or \"slide\"" in line, line
    text = (SCENARIOS / "shaping-none.toml").read_text() + '\n[[disturbance]]\nkind = "step"\nforce = 1.0\non = "x"\n'
    (tmp_path / "d2.toml").write_text(text)
    line = one_line(ffbench(tmp_path, "run", "d2.toml", "--no-rrd"))
    assert "'x' is not a joint of this plant: \"a\", \"b\", \"slide_a\" or \"slide_b\"" in line, line


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_connect_to_no_viewer_says_what_is_recorded(tmp_path):
    url = f"rerun+http://127.0.0.1:{_closed_port()}/proxy"
    proc = ffbench(tmp_path, "run", "notes-pd-order1", "--set", "duration=2", "--connect", url, "--no-rrd")
    assert proc.returncode == 0, proc.stderr
    assert "file only" not in proc.stderr and "with --no-rrd nothing is recorded" in proc.stderr, proc.stderr
    assert "recording:" not in proc.stdout and not (tmp_path / "runs").exists()
    proc = ffbench(tmp_path, "run", "notes-pd-order1", "--set", "duration=2", "--connect", url, "--rrd", "r.rrd")
    assert proc.returncode == 0, proc.stderr
    assert "recording to r.rrd only" in proc.stderr and (tmp_path / "r.rrd").stat().st_size > 0, proc.stderr


CHDIR_LAW = textwrap.dedent("""\
    import os


    class Wanders:
        '''PD (kp 40, kv 2) that moves the process to another folder at its first tick.'''

        def __init__(self, to):
            self.to = to

        def __call__(self, k, r):
            if k == 0:
                os.chdir(self.to)
            return 40.0 * (r.setpoint - r.position) + 2.0 * (r.setpoint_velocity - r.velocity)
    """)


def test_a_law_that_changes_the_working_folder_moves_no_output(tmp_path):
    work, away = tmp_path / "work", tmp_path / "away"
    work.mkdir()
    away.mkdir()
    (work / "wander.py").write_text(CHDIR_LAW)
    text = (SCENARIOS / "notes-pd-order1.toml").read_text().replace("duration = 12.0", "duration = 2.0")
    text = text.replace("kv = 2.0 ", f'law = "wander.py:Wanders"\nparams = {{ to = "{away}" }}\nkv = 2.0 ')
    (work / "w.toml").write_text(text)
    proc = ffbench(work, "run", "w.toml", "--json", "m.json", "--trace", "t.csv", "--plot", "p.png", "--rrd", "r.rrd")
    assert proc.returncode == 0, proc.stderr
    for name in ("m.json", "t.csv", "p.png", "r.rrd"):
        assert (work / name).stat().st_size > 0, name
    assert sorted(p.name for p in away.iterdir()) == [], "nothing written where the law went"
    assert "metrics: m.json" in proc.stdout and "recording: r.rrd, " in proc.stdout, "paths shown as typed"
    size = (work / "r.rrd").stat().st_size
    assert f"recording: r.rrd, {size / 1e6:.3g} MB" in proc.stdout or f"recording: r.rrd, {size / 1e3:.3g} kB" in proc.stdout, proc.stdout


@pytest.mark.parametrize("command, flag", [
    (["learn", "notes-friction-no-ff", "--no-rrd"], "--json"),
    (["learn", "notes-friction-no-ff", "--no-rrd"], "--plot"),
    (["learn", "notes-friction-no-ff", "--no-rrd"], "--write"),
    (["learn", "notes-friction-no-ff"], "--rrd"),
    (["tune", "notes-friction-no-ff"], "--write"),
    (["modes", "notes-friction-no-ff"], "--json"),
])
def test_learn_tune_modes_check_their_outputs_before_the_first_trial(tmp_path, command, flag):
    (tmp_path / "file").write_text("a file, not a folder")
    ext = {"--json": "json", "--plot": "png", "--write": "toml", "--rrd": "rrd"}[flag]
    proc = ffbench(tmp_path, *command, flag, f"file/out.{ext}", timeout=60)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert one_line(proc).startswith(f"ffbench: error: {flag}: file/out.{ext}: cannot write there"), proc.stderr
    assert "==" not in proc.stdout, "refused before the first trial"


def test_modes_json_says_where_it_wrote(tmp_path):
    proc = ffbench(tmp_path, "modes", "notes-pd-order1", "--json", "modes.json")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.rstrip().endswith("modes: modes.json") and json.loads((tmp_path / "modes.json").read_text())["stable"] is True


def test_messages_about_a_shipped_scenario_name_it_not_its_install_path(tmp_path):
    proc = ffbench(tmp_path, "run", "notes-pd-order1", "--set", "plant.mass=-1", "--no-rrd")
    assert proc.returncode == 2
    assert one_line(proc) == "ffbench: error: notes-pd-order1 (shipped scenario): plant.mass: must be > 0 (got -1.0)"


def test_a_misspelt_scenario_name_gets_a_suggestion(tmp_path):
    proc = ffbench(tmp_path, "run", "notes-pd-ordr1", "--no-rrd")
    assert proc.returncode == 2
    assert "no shipped scenario of that name; did you mean 'notes-pd-order1'" in one_line(proc)


def test_one_physics_step_is_singular(tmp_path):
    proc = ffbench(tmp_path, "run", "notes-pd-order1", "--set", "duration=1", "--no-rrd")
    assert proc.returncode == 0, proc.stderr
    assert "(1 physics step of 0.001 s, RK4), delay 0 ticks: ok" in proc.stdout and "1 physics steps" not in proc.stdout


def test_list_orders_numbers_as_numbers(tmp_path):
    proc = ffbench(tmp_path, "list")
    names = [line.split()[0] for line in proc.stdout.splitlines()[2:] if line and not line.startswith(" ")]
    assert names.index("handbook-delay-k1-sampled-error5") < names.index("handbook-delay-k1-sampled-error10")
    assert names.index("handbook-two-mass-k1") < names.index("handbook-two-mass-k20")
    assert sorted(names) == sorted(p.stem for p in SCENARIOS.glob("*.toml")), "every shipped scenario, once"




@pytest.fixture(scope="module")
def flags_folder(tmp_path_factory):
    """The fuzz report's m.toml and a short stage log (tests/fitlogs.py) to fit."""
    import fitlogs

    d = tmp_path_factory.mktemp("flags")
    (d / "m.toml").write_text(PLAIN_MOVE)
    fitlogs.write_log(d / "log.csv", fitlogs.stage_log(duration=2.0), {"rate": 1000, "units": "m"})
    return d


@pytest.mark.parametrize("args, flag, words", [
    (["frf", "m.toml", "--period", "1e308"], "--period", "1e+308: with 4 periods x 2 realisations (and the transient) the measurement is more ticks than"),
    (["shaper", "m.toml", "--period", "1e308"], "--period", "1e+308: with 2 periods"),
    (["frf", "m.toml", "--transient", "100000000000"], "--transient", "100000000000: with 4 periods x 2 realisations (and the transient) the measurement is 4e+14 ticks"),
    (["frf", "m.toml", "--amplitude", "1e308"], "--amplitude", "1e+308: too large: the excitation's forces are not finite"),
    (["shaper", "m.toml", "--amplitude", "1e308"], "--amplitude", "1e+308: too large: the excitation's forces are not finite"),
    (["experiment", "m.toml", "--out", "e.csv", "--duration", "1e308"], "--duration", "1e+308: too long: the experiment at 1000 Hz"),
    (["experiment", "m.toml", "--out", "e.csv", "--duration", "inf"], "--duration", "inf: too long"),
    (["experiment", "m.toml", "--out", "e.csv", "--duration", "1e9"], "--duration", "1e+09: too long: the experiment at 1000 Hz is 1e+12 control ticks"),
    (["experiment", "m.toml", "--out", "e.csv", "--seed", "-1"], "--seed", "-1: must be a whole number >= 0"),
    (["experiment", "m.toml", "--out", "e.csv", "--amplitude", "1e308"], "--amplitude", "1e+308: too large: the excitation's forces are not finite"),
    (["experiment", "m.toml", "--out", "e.csv", "--amplitude", "inf"], "--amplitude", "inf: must be finite and > 0"),
    (["experiment", "m.toml", "--out", "e.csv", "--duration", "1e-9"], "--duration", "1e-09: must be at least 2 s: one period of the multisine"),  # a one-row plan
    (["experiment", "m.toml", "--out", "e.csv", "--amplitude", "1e11"], "--amplitude", "1e+11: too large: the excitation's peak force"),  # past MuJoCo's 1e10
    (["experiment", "m.toml", "--out", "README.md"], "--out", "README.md: the plan is CSV: give a path ending in .csv"),  # it replaced the file
    (["fit", "log.csv", "--no-rrd", "--window", "1e308"], "--window", "1e+308: must be > 0 s and at most the log's length, 2 s"),
    (["fit", "log.csv", "--no-rrd", "--window", "1e-9"], "--window", "1e-09: must be at least 20 ticks (0.02 s at 1000 Hz)"),  # raised to 20 silently
    (["fit", "log.csv", "--no-rrd", "--max-delay", "100000"], "log.csv", "t: too short: 2000 ticks (2 s); the fit needs at least 8 windows"),
    (["learn", "m.toml", "--no-rrd", "--trials", "2", "--model-error", "1e308"], "--model-error", "1e+308: must be a relative error in (-1, 100]"),
    (["learn", "m.toml", "--no-rrd", "--trials", "2", "--weight", "1e308"], "--weight", "1e+308: must be in 1e-16 .. 1000"),
    (["learn", "m.toml", "--no-rrd", "--trials", "2", "--weight", "1e-300"], "--weight", "1e-300: must be in 1e-16 .. 1000"),
    (["sweep", "m.toml", "--vary", "plant.mass=5%", "--out", "m.toml"], "--out", "m.toml: is a file, not a folder"),
])
def test_huge_or_misread_flags_are_one_line_naming_the_flag(flags_folder, args, flag, words):
    """Fuzz findings: tracebacks (OverflowError for a tick count of 1e308 s, numpy's ValueError for a negative seed), a CSV of
    nan/inf forces written with exit 0, learning that ran for 91 s on a model error of 1e308, messages that blamed the wrong flag."""
    before = sorted(p.name for p in flags_folder.iterdir())
    proc = ffbench(flags_folder, *args, timeout=60)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    line = one_line(proc)
    assert line.startswith(f"ffbench: error: {flag}: {words}"), line
    assert proc.stderr.endswith("\n"), repr(proc.stderr)
    assert sorted(p.name for p in flags_folder.iterdir()) == before, "nothing written"
