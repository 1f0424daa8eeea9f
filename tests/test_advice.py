"""The advice ffbench gives: the over-compensation note of `run`, and the reliability verdict of `tune`.

References: the quasi-static error of a PD loop under a constant acceleration,
e = (m - kfa) a / kp (BACKGROUND.md section 1), and the true plant values of
the scenario (which the verdict itself never reads).
"""

from __future__ import annotations

import dataclasses
import re
import subprocess
import sys
import tomllib

import pytest

import ffbench
from ffbench.cli import summary
from reference import SCENARIOS

from ffbench.analysis import tuning as tune  # noqa: E402

SHIPPED = sorted(SCENARIOS.glob("*.toml"))


@pytest.mark.parametrize("path", SHIPPED, ids=[p.stem for p in SHIPPED])
def test_only_the_overtuned_scenario_is_flagged(path):
    result = ffbench.run(ffbench.load(path))
    oc = tune.overcompensation(result.trace, result.scenario)
    expected = path.stem == "notes-friction-overtuned"
    assert oc.flagged == expected, f"{path.stem}: {oc.reason}"
    assert ("over-compensated feedforward" in summary(result)) == expected


def _mass_on_a_long_move(kfa: float) -> ffbench.Scenario:
    """A frictionless 1 kg mass, PD kp 40 kv 8 (slowest pole -4 1/s: tau 0.25 s), accelerating for 1.5 s (6 tau)."""
    return ffbench.from_dict({
        "duration": 7.5,
        "plant": {"mass": 1.0, "viscous": 0.0, "coulomb": 0.0},
        "trajectory": {"order": 2, "distance": 0.5, "max_velocity": 0.5 / 3, "max_acceleration": 0.5 / 4.5, "back_and_forth": True,
                       "start": 0.2, "pause": 0.5},
        "controller": {"kp": 40.0, "kv": 8.0},
        "feedforward": {"kfa": kfa},
    }, name=f"mass-kfa-{kfa:g}")


@pytest.mark.parametrize("kfa, flagged", [(1.0, False), (1.05, False), (1.3, True), (0.0, False)])
def test_frictionless_mass_flagged_only_when_kfa_is_well_above_the_mass(kfa, flagged):
    s = _mass_on_a_long_move(kfa)
    oc = tune.overcompensation(ffbench.run(s).trace, s)
    assert oc.judged, oc.reason
    assert oc.flagged == flagged, oc.reason
    # Settled, the error is (m - kfa) a / kp: its opposite-sign share of m a / kp is (kfa - m) / m. The samples start
    # 2 tau into each stretch: what is left of the transient (envelope e^(-t / tau) of the step), averaged from 2 to 6 tau,
    # is (e^-2 - e^-6) / 4 = 3.3 % of the step, hence rel 0.04 (abs 1e-3 for the exact design, where the step is 0).
    assert oc.excess == pytest.approx((kfa - 1.0) / 1.0, rel=0.04, abs=1e-3), oc.reason


def test_a_loop_too_slow_to_settle_is_not_judged():
    s = _mass_on_a_long_move(1.3)
    s = s.replace(controller=dataclasses.replace(s.controller, kv=0.5))
    oc = tune.overcompensation(ffbench.run(s).trace, s)  # tau = 2 m / kv = 4 s: no stretch of 1.5 s settles
    assert not oc.judged and not oc.flagged, oc.reason


def _tune_cli(tmp_path, *args):
    return subprocess.run([sys.executable, "-m", "ffbench", "tune", *map(str, args)], capture_output=True, text=True, timeout=300, cwd=tmp_path)


def test_tune_refuses_gains_it_cannot_trust(tmp_path):
    """A 5 kg cart on the notes' move: the loop (tau = 2 m / kv = 1.25 s) is far too slow for its 0.6 s phases."""
    out = tmp_path / "tuned.toml"
    proc = _tune_cli(tmp_path, SCENARIOS / "notes-friction-no-ff.toml", "--set", "plant.mass=5", "--set", "plant.viscous=0",
                     "--set", "plant.coulomb=0", "--write", out)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "\nunreliable: " in proc.stdout and "loop too slow for the move's phases" in proc.stdout
    assert "to paste" not in proc.stdout and "reliable: the" not in proc.stdout
    assert not out.exists() and "nothing written" in proc.stdout
    # What it says to change works: the move it proposes, slowed down, tunes to the true mass.
    advice = next(line for line in proc.stdout.splitlines() if "slow the tuning move down" in line)
    sets = advice.split(": ", 2)[-1].split()
    again = _tune_cli(tmp_path, SCENARIOS / "notes-friction-no-ff.toml", "--set", "plant.mass=5", "--set", "plant.viscous=0",
                      "--set", "plant.coulomb=0", *sets, "--write", out)
    assert again.returncode == 0, again.stdout
    written = ffbench.load(out)
    assert written.feedforward.kfa == pytest.approx(5.0, rel=0.01)
    assert written.feedforward.kfv == 0 and written.feedforward.kfc == 0  # not determined by the move: 0, not noise
    raw = tomllib.loads(out.read_text())
    assert "expect" not in raw and raw["description"].startswith("Tuned from notes-friction-no-ff by ffbench tune")


def test_a_slow_loop_keeps_least_squares_and_flags_the_phase_procedure():
    """The 2.5 kg cart of the issue: tau = 0.625 s against 0.6 s phases."""
    t = tune.tune(ffbench.load(SCENARIOS / "notes-friction-no-ff.toml", ["plant.mass=2.5", "plant.viscous=0", "plant.coulomb=0"]))
    assert any("loop too slow" in p for p in t.phase.problems), t.phase.problems
    assert t.chosen is t.least_squares, t.least_squares.problems
    assert t.chosen.result["kfa"] == pytest.approx(2.5, rel=0.01)
    assert t.chosen.result["kfv"] == 0 and t.chosen.result["kfc"] == 0, t.chosen.shares


def test_unstable_loop_shows_no_gains(tmp_path):
    proc = _tune_cli(tmp_path, SCENARIOS / "handbook-delay-k7.toml")
    assert proc.returncode == 1
    table = proc.stdout.split("\n\n")[0].splitlines()
    kfa = next(line for line in table if line.startswith("kfa")).split()
    assert kfa[1:5] == ["-", "-", "-", "-"], kfa  # no zeros presented as gains
    assert "unstable" in proc.stdout and "to paste" not in proc.stdout


def test_failed_phase_procedure_shows_dashes(tmp_path):
    """A jerk-limited move whose acceleration never levels off: the phase procedure has no stretch to read."""
    # Peak acceleration sqrt(v j) = sqrt(0.208 * 0.5) = 0.32 m/s^2 < the limit, 0.347: reached and left at once.
    proc = _tune_cli(tmp_path, SCENARIOS / "notes-friction-no-ff.toml", "--set", "trajectory.order=3", "--set", "trajectory.max_jerk=0.5")
    lines = proc.stdout.splitlines()
    kfa = next(line for line in lines if line.startswith("kfa"))
    assert re.fullmatch(r"kfa\s+\S+\s+[+-]\S+ %\s+-\s+-\s+1", kfa), kfa  # least squares has a value, the phase procedure none
    assert any(line.split()[:3] == ["phase", "procedure", "failed:"] for line in lines), proc.stdout
    assert proc.returncode == 0 and "the least squares gains, to paste" in proc.stdout, proc.stdout


def test_runs_below_one_is_bad_input(tmp_path):
    proc = _tune_cli(tmp_path, SCENARIOS / "notes-friction-no-ff.toml", "--runs", "0")
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and "--runs" in proc.stderr, proc.stderr
