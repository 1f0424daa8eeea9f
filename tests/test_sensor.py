"""The position sensor: noise, quantisation and velocity by difference."""

from __future__ import annotations

import numpy as np
import pytest

import ffbench
from reference import SCENARIOS


def run(*overrides):
    return ffbench.run(ffbench.load(SCENARIOS / "notes-friction-full-ff.toml", list(overrides))).trace


def test_noise_statistics_and_seed():
    a = run("sensor.noise=1e-5", "sensor.seed=3")
    b = run("sensor.noise=1e-5", "sensor.seed=3")
    c = run("sensor.noise=1e-5", "sensor.seed=4")
    d = a["sensor_position"] - a["position"]
    assert np.std(d) == pytest.approx(1e-5, rel=0.05) and abs(np.mean(d)) < 1e-6
    assert np.array_equal(a["sensor_position"], b["sensor_position"]), "the same seed gives the same noise"
    assert not np.array_equal(a["sensor_position"], c["sensor_position"])
    # The feedback acts on the reading: force_p is kp (reference - reading).
    np.testing.assert_allclose(a["force_p"], 40.0 * (a["reference"] - a["sensor_position"]), atol=1e-12)


def test_quantisation():
    q = 1e-4
    tr = run(f"sensor.resolution={q}")
    steps = tr["sensor_position"] / q
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-6, err_msg="readings are whole steps")
    assert np.max(np.abs(tr["sensor_position"] - tr["position"])) <= q / 2 * (1 + 1e-9)


def test_velocity_by_difference():
    tr = run("sensor.velocity=\"difference\"", "sensor.resolution=1e-6")
    np.testing.assert_allclose(tr["velocity"][1:], np.diff(tr["sensor_position"]) * 1000.0, rtol=1e-9, atol=1e-12)
    assert tr["velocity"][0] == 0.0


def test_ideal_sensor_by_default():
    tr = run()
    assert np.array_equal(tr["sensor_position"], tr["position"])
