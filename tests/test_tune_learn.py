"""Feedforward tuning and iterative learning, scored against the true plant."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import tomllib
import warnings

import numpy as np
import pytest

import ffbench
from reference import SCENARIOS
from rrd import entities, scalars

# The modules behind the API calls ffbench.tune and ffbench.learn.
from ffbench.analysis import tuning as tune  # noqa: E402
from ffbench.analysis import learning as learn  # noqa: E402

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
    assert r.state in ("converged", "stalled"), r.reason
    norms = [t.rms_error for t in r.trials]
    assert all(b < a for a, b in zip(norms, norms[1:])), f"error norms: {norms}"
    assert r.trials[0].max_abs_error / r.trials[-1].max_abs_error > 100
    # What it learned is the plant: the fit on the basis is close to the true gains.
    for name, true in {"kfa": 1.0, "kfv": 1.0, "kfc": 0.5}.items():
        assert rel(r.gains[name], true) < 0.1, f"{name}: {r.gains[name]:.4g}"


@pytest.mark.parametrize("model_error", [0.2, -0.2])
def test_ilc_with_coulomb_friction_and_20_percent_model_error(model_error):
    """Issue 19's bar with Coulomb friction and a 20 % model error: never diverged, the best trial at most 1e-2 of the first (rms)."""
    r = learn.learn(ffbench.load(SCENARIOS / "notes-friction-no-ff.toml"), trials=10, model_error=model_error)
    assert not r.diverged and r.best_trial.rms_error <= 1e-2 * r.trials[0].rms_error, r.reason
    assert r.improvement == r.trials[0].rms_error / r.best_trial.rms_error, "the improvement is by the norm the best trial is chosen by"


def test_ilc_on_a_two_mass_plant_with_friction_and_model_error_does_not_diverge():
    """handbook-two-mass-k20-model-error20: the model is 20 % off and its loop's resonance flips phase over that range, so no
    weight makes the trial map contract; a trial that makes the error worse sends the learner back to the best one."""
    r = learn.learn(ffbench.load(SCENARIOS / "handbook-two-mass-k20-model-error20.toml"), trials=4)
    assert not r.contraction["guaranteed"] and "not predicted to contract" in r.contraction["note"], r.contraction
    assert not r.diverged, r.reason
    assert r.best_trial.rms_error < r.trials[0].rms_error


def test_lq_learner_with_its_q_filter_contracts():
    """The frequency-domain learner: the Q filter without end padding leaves the lifted map of the learned force a
    spectral radius below 1 (odd padding gave 1.8-2.1 on notes-pd-order2); it stalls at its cut-off, and says so."""
    r = learn.learn(ffbench.load(SCENARIOS / "handbook-delay-k3-ff.toml"), trials=10, method="lq")
    assert r.contraction["radius"] < 1, r.contraction
    assert r.state == "stalled" and "cut-off" in r.floor, (r.state, r.reason)
    assert r.best_trial.rms_error < 0.1 * r.trials[0].rms_error


def test_ilc_divergence_is_reported(tmp_path):
    """A model-free learner with too high a gain: its error norm grows trial after trial; no gains to paste."""
    proc = subprocess.run(
        [sys.executable, "-m", "ffbench", "learn", SCENARIOS / "notes-friction-no-ff.toml", "--lead", "20", "--gain", "40", "--no-rrd"],
        capture_output=True, text=True, timeout=300, cwd=tmp_path,
    )
    assert proc.returncode == 1 and "DIVERGED" in proc.stdout
    assert "no gains fitted" in proc.stdout and "kfa =" not in proc.stdout


def test_a_learn_whose_last_trial_diverged_does_not_say_it_was_improving():
    """Two trials at a gain whose update overflows: trial 1 is not finite. The learn is diverged (it said "stopped:
    the 2 trials ran out while the error was still improving"), and trial 0 stays the best."""
    s = ffbench.load(SCENARIOS / "notes-friction-no-ff.toml").with_overrides({"duration": 2.0})
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = learn.learn(s, trials=2, gain=1e308)
    assert not math.isfinite(r.trials[1].rms_error), "the premise: the overflowing update diverges the run"
    assert (r.state, r.best) == ("diverged", 0) and "improving" not in r.reason and "trial 1" in r.reason, r.reason


def test_learn_json_and_plot(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "ffbench", "learn", SCENARIOS / "notes-friction-no-ff.toml", "--trials", "3", "--no-rrd",
         "--json", tmp_path / "out" / "l.json", "--plot", tmp_path / "out" / "l.png"],
        capture_output=True, text=True, timeout=300, cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr
    assert "predicted contraction per trial" in proc.stdout.split("\ntrial ")[0], "the prediction comes before the first trial"
    data = json.loads((tmp_path / "out" / "l.json").read_text())
    assert data["state"] == "stopped" and data["best_trial"] == 2 and len(data["trials"]) == 3
    assert {"index", "rms_error", "max_abs_error", "measured_ratio", "predicted_ratio", "predicted_worst", "rms_channels"} == set(data["trials"][0])
    assert data["trials"][1]["rms_channels"] == [data["trials"][1]["rms_error"]], "one joint: its channel's rms is the norm"
    assert data["trials"][2]["max_abs_error"] < data["trials"][0]["max_abs_error"] / 10
    ratio = data["trials"][2]["rms_error"] / data["trials"][1]["rms_error"]
    assert data["trials"][2]["measured_ratio"] == pytest.approx(ratio, rel=1e-12)
    assert data["gains"] == {}, "a stopped learn prints no gains"
    assert data["settings"]["method"] == "norm-optimal" and data["settings"]["weight"] == learn.WEIGHT and data["settings"]["cutoff"] is None
    assert data["contraction"]["guaranteed"] and data["scenario"]["name"] == "notes-friction-no-ff"
    assert (tmp_path / "out" / "l.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["l.json", "l.png"]  # no temporary files left


@pytest.mark.parametrize("flag, value", [("--cutoff", "0"), ("--cutoff", "500"), ("--cutoff", "-3"), ("--model-error", "-1"),
                                         ("--gain", "0"), ("--gain", "nan"), ("--gain", "inf"), ("--trials", "0"), ("--weight", "0"),
                                         ("--weight", "nan"), ("--method", "ilc"),
                                         ("--cutoff", "1e-300"),  # scipy's filter design raised LinAlgError: a traceback
                                         ("--lead", "1000000")])  # beyond the trial: accepted, and the floor blamed on friction
def test_learn_bad_values_are_one_line_exit_2(tmp_path, flag, value):
    proc = subprocess.run([sys.executable, "-m", "ffbench", "learn", SCENARIOS / "notes-pd-order2.toml", "--no-rrd", flag, value],
                          capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and flag in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr


def test_learning_recording(tmp_path):
    s = ffbench.load(SCENARIOS / "notes-friction-no-ff.toml")
    r = learn.learn(s, trials=3)
    from ffbench.outputs.recording import record_learning

    path = tmp_path / "l.rrd"
    record_learning(r, path)
    ents = entities(path)
    assert {"learn/trial_00/error", "learn/trial_02/ff_learned", "learn/max_abs_error", "learn/rms_error", "learn/measured_ratio",
            "learn/predicted_ratio", "learn/force/best_feedforward", "learn/force/inverse_force"} <= ents
    got = scalars(path)
    np.testing.assert_array_equal(got["learn/trial_01/error"][1], r.trials[1].error)
    np.testing.assert_array_equal(got["learn/force/best_feedforward"][1], r.best_trial.feedforward)


def test_run_reports_overcompensation(tmp_path):
    run = lambda name: subprocess.run([sys.executable, "-m", "ffbench", "run", SCENARIOS / f"{name}.toml", "--no-rrd"], capture_output=True, text=True, cwd=tmp_path)  # noqa: E731
    assert "over-compensated feedforward" in run("notes-friction-overtuned").stdout
    assert "over-compensated" not in run("notes-friction-full-ff").stdout
