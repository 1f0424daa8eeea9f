"""ffbench learn on plants without a lumped model: each channel learns on its own lifted model from MuJoCo's linearisation."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

import ffbench
from ffbench.analysis import learning as learn
from reference import SCENARIOS
from test_engine import AXES, XY  # the XY stage and the one-joint sliding mass each of its axes is


def test_an_xy_stage_learns_as_its_two_one_joint_axes(tmp_path):
    """The XY stage (an MJCF, its J per channel from MuJoCo's linearisation) against each axis as the lumped sliding mass it is
    (J from the exact ZOH model of its parameters, an independent path): every trial's rms per axis equal to 1e-9 relative
    (measured 5e-12), the same number of trials and state."""
    (tmp_path / "xy.xml").write_text(XY)
    amplitude, kp, kv, delay = [0.3, 0.1], [400.0, 100.0], [40.0, 10.0], [0.002, 0.001]
    xy = ffbench.from_dict({"name": "xy", "duration": 3.0, "plant": {"model": str(tmp_path / "xy.xml")},
                            "trajectory": {"kind": "cosine", "amplitude": amplitude, "frequency": [0.5, 0.5]},
                            "controller": {"kp": kp, "kv": kv, "delay": delay}})
    r = learn.learn(xy, trials=10)
    assert r.state == "converged" and not r.contraction["guaranteed"] and len(r.contraction["channels"]) == 2, (r.state, r.contraction)
    for j in range(2):
        one = ffbench.from_dict({"name": "xy"[j], "duration": 3.0, "plant": {"model": "sliding_mass", **AXES[j]},
                                 "trajectory": {"kind": "cosine", "amplitude": amplitude[j], "frequency": 0.5},
                                 "controller": {"kp": kp[j], "kv": kv[j], "delay": delay[j]}})
        q = learn.learn(one, trials=10)
        assert len(q.trials) == len(r.trials) and q.state == r.state
        got = np.array([t.rms_channels[j] for t in r.trials])
        want = np.array([t.rms_error for t in q.trials])
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=0, err_msg=f"axis {'xy'[j]}")
    both = np.array([t.rms_channels for t in r.trials])
    np.testing.assert_allclose([t.rms_error for t in r.trials], np.sqrt(np.mean(both**2, axis=1)), rtol=1e-12, err_msg="the norm: every channel's rms")


def test_scara_learns_per_joint_without_diverging(tmp_path):
    """scara-pd (three joints, gravity on the quill, the arms coupled through their inertia, which changes along the move):
    never diverged, each trial below the one before, the rms error 1881x smaller in 10 trials (asserted: 1000x), each
    joint's at least 100x (measured 2900x, 1500x, 250x); the contraction is not guaranteed (coupling), and said so."""
    out = tmp_path / "scara.json"
    proc = subprocess.run([sys.executable, "-m", "ffbench", "learn", SCENARIOS / "scara-pd.toml", "--no-rrd", "--json", out],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    data = json.loads(out.read_text())
    norms = [t["rms_error"] for t in data["trials"]]
    assert data["state"] != "diverged" and len(norms) == 10, data["reason"]
    assert all(b < a for a, b in zip(norms, norms[1:])), norms
    assert norms[0] / min(norms) > 1000 and data["improvement"] == pytest.approx(norms[0] / min(norms)), norms
    first, best = data["trials"][0]["rms_channels"], data["trials"][data["best_trial"]]["rms_channels"]
    assert len(first) == 3 and all(a / b > 100 for a, b in zip(first, best)), (first, best)
    assert not data["contraction"]["guaranteed"] and "coupling" in data["contraction"]["note"], data["contraction"]
    assert "NOT guaranteed" in proc.stdout and "coupling" in proc.stdout
    assert data["gains"] == {} and "one channel's force" in proc.stdout


def test_lq_needs_a_lumped_plant():
    proc = subprocess.run([sys.executable, "-m", "ffbench", "learn", SCENARIOS / "scara-pd.toml", "--no-rrd", "--method", "lq"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "--method: lq" in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr


def test_an_unstable_linearisation_is_named_as_the_floor():
    """scara-delay's linearisation (without the joints' friction) has an unstable mode, so ||J|| over the trial is astronomical,
    the weight with it, and the learner stalls: the floor named is that mode (its |z| the largest of the sampled closed loop's
    poles, `linear.closed_loop_modes`), not the finite horizon."""
    from ffbench.plant import build, linear

    s = ffbench.load(SCENARIOS / "scara-delay.toml")
    top = linear.closed_loop_modes(build(s), s)[0]
    assert abs(top.z) > 1, "the premise: the linearised loop is unstable"
    r = learn.learn(s, trials=3)
    assert r.state == "stalled" and not r.diverged, r.reason
    assert "unstable loop" in r.floor and f"|z| = {abs(top.z):.4g}" in r.floor and "finite horizon" not in r.floor, r.floor


def test_the_learn_figure_names_each_line_once_on_several_joints(tmp_path, monkeypatch):
    """The learn figure of a plant of two joints draws each trial's error and force once per joint (two lines of one colour)
    and names each in the legend once."""
    from ffbench.outputs import plots

    (tmp_path / "xy.xml").write_text(XY)
    xy = ffbench.from_dict({"name": "xy", "duration": 1.0, "plant": {"model": str(tmp_path / "xy.xml")},
                            "trajectory": {"kind": "cosine", "amplitude": [0.3, 0.1], "frequency": [1.0, 1.0]},
                            "controller": {"kp": [400.0, 100.0], "kv": [40.0, 10.0]}})
    r = learn.learn(xy, trials=2)
    figures = []
    monkeypatch.setattr(plots.plt, "close", figures.append)
    plots.save_learning(r, tmp_path / "learn.png")
    (fig,) = figures
    bottom = fig.axes[2]
    assert len(bottom.get_lines()) == 2 * 2, "the first and the best trial's error, each on both joints"
    for ax in fig.axes:
        labels = [t.get_text() for t in ax.get_legend().get_texts()] if ax.get_legend() else []
        assert len(labels) == len(set(labels)), labels
    assert len(bottom.get_legend().get_texts()) == 2, "one entry per trial shown"
