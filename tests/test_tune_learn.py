"""Feedforward tuning and iterative learning, scored against the true plant."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

import ffbench
from ffbench import learn, tune
from reference import SCENARIOS
from rrd import entities, scalars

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
        for name, true in tuned.truth.items():
            assert rel(method.gains[name], true) < 0.02, f"{method.name} {name}: {method.gains[name]:.4g} vs {true}"
    # The two methods agree with each other.
    for name in tuned.truth:
        assert rel(tuned.least_squares.gains[name], tuned.phase.gains[name]) < 0.02


def test_noisy_encoder_identification_within_10_percent(tuned_noisy):
    for method in (tuned_noisy.least_squares, tuned_noisy.phase):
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
    run = lambda name: ffbench.run(ffbench.load(SCENARIOS / f"{name}.toml")).trace  # noqa: E731
    assert tune.overcompensated(run("notes-friction-overtuned"))
    assert not tune.overcompensated(run("notes-friction-no-ff"))
    assert not tune.overcompensated(run("notes-friction-kfc-kfv"))


def test_experiment_thirds_and_integral_off():
    warnings = []
    s = ffbench.load(SCENARIOS / "notes-pd-order2.toml", ["controller.ki=5"])
    exp = tune.experiment(s, warn=warnings.append)
    assert exp.controller.ki == 0 and warnings and "integral action" in warnings[0]
    assert exp.trajectory.back_and_forth and exp.feedforward == ffbench.scenario.Feedforward()
    ph = ffbench.run(exp).trace["phase"]
    counts = [np.sum(ph == code) for code in (1, 2, 3)]
    assert max(counts) / min(counts) < 1.1, f"ticks accelerating, constant, decelerating: {counts}"


def test_tune_cli_writes_a_scenario(tmp_path):
    out = tmp_path / "tuned.toml"
    proc = subprocess.run([sys.executable, "-m", "ffbench", "tune", SCENARIOS / "notes-friction-no-ff.toml", "--write", out], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "least squares" in proc.stdout and "true plant" in proc.stdout
    s = ffbench.load(out)
    assert s.feedforward.kfa == pytest.approx(1.0, rel=0.02)
    assert ffbench.run(s).metrics["max_abs_error"] < 0.025 / 50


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


def test_ilc_divergence_is_reported(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "ffbench", "learn", SCENARIOS / "notes-friction-no-ff.toml", "--lead", "20", "--gain", "40", "--no-rrd"],
        capture_output=True, text=True, timeout=300, cwd=tmp_path,
    )
    assert proc.returncode == 1 and "DIVERGED" in proc.stdout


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
