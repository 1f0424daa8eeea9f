"""The Python API and the scenario's validation under wrong input (issue 18): one clear error, never a raw one."""

from __future__ import annotations

import subprocess
import sys
import time

import pytest

import ffbench
from reference import PLAIN_MOVE, SCENARIOS


@pytest.fixture(scope="module")
def s():
    return ffbench.load("notes-pd-order1")


@pytest.mark.parametrize("call, needle", [
    (lambda s: ffbench.frf(s, amplitude="1"), "ffbench.frf: amplitude must be a number (float), got str '1'"),
    (lambda s: ffbench.frf(s, periods=2.5), "ffbench.frf: periods must be a whole number (int), got float 2.5"),
    (lambda s: ffbench.frf(s, band="1,10"), "ffbench.frf: band must be (low, high) in Hz"),
    (lambda s: ffbench.tune(s, max_runs="3"), "ffbench.tune: max_runs must be a whole number (int), got str '3'"),
    (lambda s: ffbench.learn(s, trials="3"), "ffbench.learn: trials must be a whole number (int), got str '3'"),
    (lambda s: ffbench.learn(s, trials=2, gain="1"), "ffbench.learn: gain must be a number (float), got str '1'"),
    (lambda s: ffbench.sweep(s, vary=["plant.mass=5%"], samples="10"), "ffbench.sweep: samples must be a whole number (int), got str '10'"),
    (lambda s: ffbench.sweep(s, vary=["plant.mass=5%"], samples=2, workers="2"), "ffbench.sweep: workers must be a whole number (int)"),
    (lambda s: ffbench.sweep(s, vary=3), "vary is a list of 'KEY=...' strings, e.g. ['plant.mass=5%'], got 3"),  # was 'int' object is not iterable
    (lambda s: ffbench.sweep(s, vary={"plant.mass": "5%"}), "vary is a list of 'KEY=...' strings"),  # was read as its key alone, '--vary: plant.mass'
    (lambda s: ffbench.sweep(s, grid=None), "grid is a list of 'KEY=...' strings"),
    (lambda s: ffbench.shaper_selection(s, threshold="0.1"), "ffbench.shaper_selection: threshold must be a number (float), got str '0.1'"),
    (lambda s: ffbench.plot([]), "ffbench.plot expects a Result (ffbench.run(scenario) makes one) or a list of them, got an empty list"),
    (lambda s: ffbench.plot("notes-pd-order1"), "ffbench.plot expects a Result (ffbench.run(scenario) makes one) or a list of them, got str"),
    (lambda s: ffbench.plot([s]), "or a list of them, got Scenario"),
])
def test_wrong_python_types_are_a_clear_type_error(s, call, needle):
    t0 = time.monotonic()
    with pytest.raises(TypeError) as info:
        call(s)
    assert needle in str(info.value), str(info.value)
    assert time.monotonic() - t0 < 5.0, "refused before any run"


def _plan(*args):
    from ffbench.analysis.experiment import plan

    return plan(*args)


@pytest.mark.parametrize("call, needle", [
    (lambda s: ffbench.tune(s, max_runs=0), "ffbench.tune: max_runs: must be at least 1 (got 0)"),
    (lambda s: ffbench.learn(s, trials=0), "ffbench.learn: trials: must be at least 1 (got 0)"),
    (lambda s: ffbench.sweep(s, vary=["plant.mass=5%"], samples=10 ** 12), "at most 100,000 samples in one sweep"),
    (lambda s: ffbench.sweep(s, vary=["plant.mass=5%"], samples=2, executor="dask"), "ffbench.sweep: executor: 'local' or 'ray', got 'dask'"),
    # a float whose tick count overflows (OverflowError from round), or forces beyond the largest double (a nan/inf plan)
    (lambda s: ffbench.frf(s, period=1e308), "ffbench.frf: period: 1e+308: with 4 periods x 2 realisations (and the transient) the measurement is more ticks than"),
    (lambda s: ffbench.frf(s, amplitude=1e308), "ffbench.frf: amplitude: 1e+308: too large: the excitation's forces are not finite"),
    (lambda s: ffbench.learn(s, trials=2, model_error=1e308), "ffbench.learn: model_error: 1e+308: must be a relative error in (-1, 100]"),
    (lambda s: ffbench.learn(s, trials=2, weight=1e308), "ffbench.learn: weight: 1e+308: must be in 1e-16 .. 1000"),
    # the API names its keywords, not the CLI's flags (the checks are shared)
    (lambda s: ffbench.frf(s, amplitude=float("nan")), "ffbench.frf: amplitude: nan: the excitation's RMS force must be finite and > 0"),
    (lambda s: ffbench.learn(s, trials=2, method="x"), "ffbench.learn: method: x: must be one of norm-optimal, inverse, lq"),
    (lambda s: ffbench.learn(s, trials=2, gain=float("nan")), "ffbench.learn: gain: nan: must be a finite number > 0"),
    (lambda s: ffbench.shaper_selection(s, threshold=2.0), "ffbench.shaper_selection: threshold: 2: the vibration allowed is a fraction"),
    (lambda s: _plan(s, 1e308), "--duration: 1e+308: too long"),
    (lambda s: _plan(s, 20.0, 1e308), "--amplitude: 1e+308: too large: the excitation's forces are not finite"),
    (lambda s: _plan(s, 20.0, None, -1), "--seed: -1: must be a whole number >= 0"),
])
def test_bad_values_are_one_input_error(s, call, needle):
    t0 = time.monotonic()
    with pytest.raises(ffbench.InputError) as info:
        call(s)
    assert needle in str(info.value) and "\n" not in str(info.value), str(info.value)
    assert time.monotonic() - t0 < 5.0, "refused before any run (and before building 10**12 samples)"


def test_load_takes_none_or_any_iterable_for_no_overrides():
    path = SCENARIOS / "notes-pd-order1.toml"
    assert ffbench.load(path, None) == ffbench.load(path)
    assert ffbench.load(path, (o for o in ["controller.kp=50"])).controller.kp == 50.0
    with pytest.raises(TypeError, match="overrides must be a list of 'KEY=VALUE' strings"):
        ffbench.load(path, 3)


SEQUENCE = """
duration = 4.0
[trajectory]
kind = "sequence"
order = 2
max_velocity = 0.5
max_acceleration = 2.0
{extra}
[[trajectory.moves]]
distance = 0.2
{move}
[controller]
kp = 40.0
kv = 8.0
"""

DISTURBED = """
duration = 1.0
[controller]
rate = 1000.0
kp = 40.0
kv = 8.0
[[disturbance]]
{entry}
"""


@pytest.mark.parametrize("text, key, words", [
    (SEQUENCE.format(extra="back_and_forth = true", move=""), "trajectory.back_and_forth", 'not used with kind = "sequence"'),
    (DISTURBED.format(entry='kind = "noise"\nforce = -0.5'), "disturbance[0].force", "-0.5: a noise's force is its standard deviation, >= 0"),
    (DISTURBED.format(entry='kind = "sine"\nforce = 1.0\nfrequency = 1e9'), "disturbance[0].frequency",
     "1e+09 Hz is above the Nyquist frequency of the control rate, controller.rate / 2 = 500 Hz"),
])
def test_scenario_values_that_would_be_ignored_or_alias_are_refused(tmp_path, text, key, words):
    path = tmp_path / "odd.toml"
    path.write_text(text)
    with pytest.raises(ffbench.InputError) as info:
        ffbench.load(path)
    assert str(info.value) == f"{path}: {key}: {words}" or (str(info.value).startswith(f"{path}: {key}: {words}")), str(info.value)
    proc = subprocess.run([sys.executable, "-m", "ffbench", "run", str(path), "--no-rrd"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and f"{key}: " in proc.stderr, proc.stderr


def test_a_sine_at_the_nyquist_frequency_and_a_zero_noise_still_run(tmp_path):
    path = tmp_path / "edge.toml"
    path.write_text(DISTURBED.format(entry='kind = "sine"\nforce = 0.1\nfrequency = 500.0') + '\n[[disturbance]]\nkind = "noise"\nforce = 0.0\n')
    assert ffbench.run(ffbench.load(path)).trace.interrupted_at is None


def test_record_of_something_that_is_not_results_says_what_it_expects(tmp_path):
    """ffbench.record(3, path) raised a bare "'int' object is not iterable"."""
    import ffbench

    with pytest.raises(TypeError, match="ffbench.record expects a Result or a list of them, got int"):
        ffbench.record(3, tmp_path / "r.rrd")
    assert not (tmp_path / "r.rrd").exists()




def test_tune_judges_a_plant_whose_mass_is_the_model_files(tmp_path):
    """No [plant] section (the fuzz report's m.toml): the over-compensation check divided by a mass of 0 (ZeroDivisionError).
    It must judge with the model file's mass, as if the scenario had written it."""
    import dataclasses

    from ffbench.analysis.tuning import overcompensation, with_gains
    from ffbench.plant import build

    path = tmp_path / "m.toml"
    path.write_text(PLAIN_MOVE)
    s = ffbench.load(path)
    assert s.plant.mass is None
    t = ffbench.tune(s, max_runs=2)
    assert t.error_before > 0 and set(t.error_after) == {"least squares", "phase procedure"}
    exp, mass = t.experiment, build(s).params.mass
    assert exp.plant.mass is None
    written = exp.replace(plant=dataclasses.replace(exp.plant, mass=mass))
    for gains in ({"kfa": 0.0, "kfv": 0.0, "kfc": 0.0}, {"kfa": 2 * mass, "kfv": 0.0, "kfc": 0.0}):
        tr = ffbench.run(with_gains(exp, gains)).trace
        left, given = overcompensation(tr, exp), overcompensation(tr, written)
        assert left.judged and left == given, (left, given)
    assert left.flagged, "a feedforward of twice the mass is over-compensated"

