"""Feedforward tuning and iterative learning, scored against the true plant."""

from __future__ import annotations

import json
import subprocess
import sys
import tomllib

import numpy as np
import pytest

import ffbench
from reference import SCENARIOS
from rrd import entities, scalars

# The modules behind the API calls ffbench.tune and ffbench.learn.
from ffbench import tuning as tune  # noqa: E402
from ffbench import learning as learn  # noqa: E402

NOISY = ["sensor.noise=1e-6", "sensor.resolution=1e-6", 'sensor.velocity="difference"', "sensor.seed=7"]


@pytest.fixture(scope="module")
def tuned():
    return tune.tune(ffbench.load(SCENARIOS / "notes-friction-no-ff.toml"))


@pytest.fixture(scope="module")
def tuned_noisy():
    return tune.tune(ffbench.load(SCENARIOS / "notes-friction-no-ff.toml", NOISY))


def rel(a, b):
    return abs(a - b) / abs(b)


def test_noise_free_identification_within_2_percent(tuned):
    assert tuned.truth == {"kfa": 1.0, "kfv": 1.0, "kfc": 0.5}
    for method in (tuned.least_squares, tuned.phase):
        assert method.reliable, f"{method.name}: {method.failed} {method.problems}"
        for name, true in tuned.truth.items():
            assert rel(method.gains[name], true) < 0.02, f"{method.name} {name}: {method.gains[name]:.4g} vs {true}"
    # The two methods agree with each other.
    for name in tuned.truth:
        assert rel(tuned.least_squares.gains[name], tuned.phase.gains[name]) < 0.02
    assert tuned.chosen is not None and tuned.chosen.result == tuned.chosen.gains  # every gain determined by this move


def test_noisy_encoder_identification_within_10_percent(tuned_noisy):
    for method in (tuned_noisy.least_squares, tuned_noisy.phase):
        assert method.gains is not None, method.failed
        for name, true in tuned_noisy.truth.items():
            assert rel(method.gains[name], true) < 0.10, f"{method.name} {name}: {method.gains[name]:.4g} vs {true}"


def test_tuned_gains_cut_the_error_50x_here_and_on_another_move(tuned):
    assert tuned.error_before / tuned.error_after["least squares"] > 50
    assert tuned.error_before / tuned.error_after["phase procedure"] > 50
    other = ffbench.load(SCENARIOS / "notes-friction-other-move.toml")
    pd = ffbench.run(tune.with_gains(other, {})).metrics["max_abs_error"]
    ff = ffbench.run(tune.with_gains(other, tuned.least_squares.gains)).metrics["max_abs_error"]
    assert pd / ff > 50, f"on another move: PD {pd:.3g}, tuned {ff:.3g}"


def test_overcompensation_is_flagged():
    def flagged(name):
        r = ffbench.run(ffbench.load(SCENARIOS / f"{name}.toml"))
        return tune.overcompensated(r.trace, r.scenario)

    assert flagged("notes-friction-overtuned")
    assert not flagged("notes-friction-no-ff")
    assert not flagged("notes-friction-kfc-kfv")


def test_experiment_thirds_and_integral_off():
    warnings = []
    s = ffbench.load(SCENARIOS / "notes-pd-order2.toml", ["controller.ki=5"])
    exp = tune.experiment(s, warn=warnings.append)
    assert exp.controller.ki == 0 and warnings and "integral action" in warnings[0]
    ff = exp.feedforward
    assert exp.trajectory.back_and_forth and ff.mode == "gains" and (ff.kfa, ff.kfv, ff.kfc, ff.kfj, ff.kfs) == (0, 0, 0, 0, 0)
    assert ff.lookahead == 0 and ff.hold_compensation  # no input delay to look ahead by; the hold's half period
    ph = ffbench.run(exp).trace["phase"]
    counts = [np.sum(ph == code) for code in (1, 2, 3)]
    assert max(counts) / min(counts) < 1.1, f"ticks accelerating, constant, decelerating: {counts}"


def test_built_move_is_slowed_until_the_loop_settles_in_each_phase():
    """notes-pd-order2: kv 2 on 1 kg, tau = 2 m / kv = 1 s; the move from its limits has 3.2 s phases, order 2."""
    s = ffbench.load(SCENARIOS / "notes-pd-order2.toml")
    exp = tune.experiment(s)
    timing = tune.loop_timing(exp)
    assert timing.time_constant == pytest.approx(2 * 1.0 / 2.0, rel=0.01)  # the sampled loop's slowest pole: -kv / (2 m)
    stretches = tune._setpoint_stretches(exp)
    assert min(stretches.values()) >= tune.SETTLED_TIME_CONSTANTS * timing.time_constant
    # Slowing keeps the thirds (a time scaling of the whole profile).
    ph = ffbench.run(exp).trace["phase"]
    counts = [np.sum(ph == code) for code in (1, 2, 3)]
    assert max(counts) / min(counts) < 1.1, counts


def test_delay_looked_ahead_in_the_experiment():
    """The handbook's 10 Hz loop with 0.1 s of input delay: the gains are identified where the force acts."""
    t = tune.tune(ffbench.load(SCENARIOS / "handbook-delay-k1.toml"))
    assert t.experiment.feedforward.lookahead == pytest.approx(0.1)
    assert t.chosen is not None, [m.problems for m in t.methods]
    for name in ("kfa", "kfv"):
        assert rel(t.chosen.result[name], t.truth[name]) < 0.01, f"{name}: {t.chosen.result[name]:.4g} vs {t.truth[name]}"


def test_tune_cli_writes_a_scenario(tmp_path):
    out = tmp_path / "tuned.toml"
    proc = subprocess.run([sys.executable, "-m", "ffbench", "tune", SCENARIOS / "notes-friction-no-ff.toml", "--write", out], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "least squares" in proc.stdout and "true plant" in proc.stdout and "\nreliable: " in proc.stdout
    s = ffbench.load(out)
    assert s.feedforward.kfa == pytest.approx(1.0, rel=0.02)
    assert ffbench.run(s).metrics["max_abs_error"] < 0.025 / 50
    raw = tomllib.loads(out.read_text())
    assert "expect" not in raw, "an empty [expect] section"
    assert raw["description"].startswith("Tuned from notes-friction-no-ff by ffbench tune"), raw["description"]


def test_ilc_converges_100x_within_10_trials_monotonically():
    s = ffbench.load(SCENARIOS / "notes-friction-no-ff.toml")
    r = learn.learn(s, trials=10)
    assert not r.diverged
    norms = [t.rms_error for t in r.trials]
    assert all(b < a for a, b in zip(norms, norms[1:])), f"error norms: {norms}"
    assert r.trials[0].max_abs_error / r.trials[-1].max_abs_error > 100
    # What it learned is the plant: the fit on the basis is close to the true gains.
    for name, true in {"kfa": 1.0, "kfv": 1.0, "kfc": 0.5}.items():
        assert rel(r.gains[name], true) < 0.1, f"{name}: {r.gains[name]:.4g}"


@pytest.mark.parametrize("model_error", [0.2, -0.2])
def test_ilc_still_converges_with_20_percent_model_error(model_error):
    r = learn.learn(ffbench.load(SCENARIOS / "notes-friction-no-ff.toml"), trials=10, model_error=model_error)
    assert not r.diverged and r.improvement > 100


def test_ilc_that_fell_then_wobbles_has_not_diverged():
    """The handbook's delay loop with look-ahead: the error norm falls 65x, then rises 15 % and falls again."""
    r = learn.learn(ffbench.load(SCENARIOS / "handbook-delay-k1-ff.toml"), trials=10)
    norms = [t.rms_error for t in r.trials]
    assert any(b > a for a, b in zip(norms, norms[1:])), f"not the case meant: {norms}"
    assert not r.diverged, r.reason
    assert r.best == int(np.argmin(norms)) and r.improvement == r.trials[0].max_abs_error / r.trials[r.best].max_abs_error
    # The fit uses the best trial: its gains are the plant's (with the 0.1 s look-ahead and hold it is fitted for).
    for name, true in {"kfa": 1.0, "kfv": 0.5}.items():
        assert rel(r.gains[name], true) < 0.05, f"{name}: {r.gains[name]:.4g}"


def test_ilc_whose_error_grows_trial_after_trial_diverges():
    """notes-pd-order2: after its best the error norm grows about 1.7x per trial (run on, it passes trial 0's by trial 24)."""
    r = learn.learn(ffbench.load(SCENARIOS / "notes-pd-order2.toml"), trials=10)
    assert r.diverged, r.reason
    norms = [t.rms_error for t in r.trials]
    growth = [b / a for a, b in zip(norms[-learn.RISING_TRIALS - 1 :], norms[-learn.RISING_TRIALS:])]
    assert all(g > 1.2 for g in growth), growth
    assert r.best < len(r.trials) - 1 and r.gains["kfa"] == pytest.approx(1.0, rel=0.01)


def test_ilc_divergence_is_reported(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "ffbench", "learn", SCENARIOS / "notes-friction-no-ff.toml", "--lead", "20", "--gain", "40", "--no-rrd"],
        capture_output=True, text=True, timeout=300, cwd=tmp_path,
    )
    assert proc.returncode == 1 and "DIVERGED" in proc.stdout


def test_learn_json_and_plot(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "ffbench", "learn", SCENARIOS / "notes-friction-no-ff.toml", "--trials", "3", "--no-rrd",
         "--json", tmp_path / "out" / "l.json", "--plot", tmp_path / "out" / "l.png"],
        capture_output=True, text=True, timeout=300, cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr
    data = json.loads((tmp_path / "out" / "l.json").read_text())
    assert data["state"] == "stopped" and data["best_trial"] == 2 and len(data["trials"]) == 3
    assert set(data["trials"][0]) == {"index", "rms_error", "max_abs_error"}
    assert data["trials"][2]["max_abs_error"] < data["trials"][0]["max_abs_error"] / 10
    assert set(data["gains"]) == {"kfa", "kfv", "kfc"} and data["fit_rms"] >= 0
    assert data["settings"]["cutoff"] == 50.0 and data["scenario"]["name"] == "notes-friction-no-ff"
    assert (tmp_path / "out" / "l.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["l.json", "l.png"]  # no temporary files left


@pytest.mark.parametrize("flag, value", [("--cutoff", "0"), ("--cutoff", "500"), ("--cutoff", "-3"), ("--model-error", "-1"),
                                         ("--gain", "0"), ("--gain", "nan"), ("--gain", "inf"), ("--trials", "0")])
def test_learn_bad_values_are_one_line_exit_2(tmp_path, flag, value):
    proc = subprocess.run([sys.executable, "-m", "ffbench", "learn", SCENARIOS / "notes-pd-order2.toml", "--no-rrd", flag, value],
                          capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and flag in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr


def test_learning_recording(tmp_path):
    s = ffbench.load(SCENARIOS / "notes-friction-no-ff.toml")
    r = learn.learn(s, trials=3)
    from ffbench.recording import record_learning

    path = tmp_path / "l.rrd"
    record_learning(r, path)
    ents = entities(path)
    assert {"learn/trial_00/error", "learn/trial_02/ff_learned", "learn/max_abs_error"} <= ents
    got = scalars(path)
    np.testing.assert_array_equal(got["learn/trial_01/error"][1], r.trials[1].error)


def test_run_reports_overcompensation(tmp_path):
    run = lambda name: subprocess.run([sys.executable, "-m", "ffbench", "run", SCENARIOS / f"{name}.toml", "--no-rrd"], capture_output=True, text=True, cwd=tmp_path)  # noqa: E731
    assert "over-compensated feedforward" in run("notes-friction-overtuned").stdout
    assert "over-compensated" not in run("notes-friction-full-ff").stdout
