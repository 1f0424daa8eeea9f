"""Sweeps: grids, Monte Carlo, budgets, executors (local pool and a real local Ray), resume."""

from __future__ import annotations

import itertools
import subprocess
import sys

import numpy as np
import pytest

import ffbench
from reference import SCENARIOS

from ffbench import sweeps as sweep  # noqa: E402

FAST = ["duration=2.0"]  # shortened runs: the sweep machinery, not the physics, is under test


def friction(*extra):
    return ffbench.load(SCENARIOS / "notes-friction-full-ff.toml", FAST + list(extra))


def test_grid_is_the_cartesian_product():
    p = sweep.plan(friction(), ["controller.kp=20,40,80", "feedforward.kfa=0.9,1.0,1.1"])
    assert len(p.samples) == 9
    got = [(s.settings["controller.kp"], s.settings["feedforward.kfa"]) for s in p.samples]
    assert got == list(itertools.product([20.0, 40.0, 80.0], [0.9, 1.0, 1.1]))
    assert [s.scenario["controller"]["kp"] for s in p.samples] == [k for k, _ in got]


def test_monte_carlo_is_reproducible_and_within_tolerance():
    args = (["plant.mass=5%", "plant.coulomb=normal:0.01"],)
    a = sweep.plan(friction(), (), *args, samples=50, seed=3)
    b = sweep.plan(friction(), (), *args, samples=50, seed=3)
    c = sweep.plan(friction(), (), *args, samples=50, seed=4)
    assert [s.settings for s in a.samples] == [s.settings for s in b.samples]
    assert [s.settings for s in a.samples] != [s.settings for s in c.samples]
    combined = [s for s in a.samples if s.group == "combined"]
    masses = np.array([s.settings["plant.mass"] for s in combined])
    assert np.all(np.abs(masses - 1.0) <= 0.05) and np.std(masses) > 0.02  # uniform on +-5 %: std 0.029
    # One at a time: each source alone, the other nominal.
    oat = [s for s in a.samples if s.group == "oat:plant.mass"]
    assert len(oat) == 50 and all(s.scenario["plant"]["coulomb"] == 0.5 for s in oat)


def test_the_feedforward_keeps_its_nominal_design():
    s = ffbench.load(SCENARIOS / "flex-order4-model.toml", FAST)
    p = sweep.plan(s, (), ["plant.mass_b=10%"], samples=5)
    for smp in p.samples:
        mb = smp.scenario["plant"]["mass_b"]
        designed = mb * (1 + smp.scenario["feedforward"]["model_error"]["mass_b"])
        assert designed == pytest.approx(0.5, rel=1e-12), "the model-based design sees the nominal load mass"


def rows_of(samples, **kw):
    return sweep.run_sweep(samples, None, progress=False, **kw)


@pytest.fixture(scope="module")
def small():
    return sweep.plan(friction(), ["controller.kp=30,60"], ["plant.mass=5%", "plant.viscous=10%"], samples=3, seed=1)


def test_same_results_with_1_and_2_workers(small):
    one = rows_of(small.samples, workers=1)
    two = rows_of(small.samples, workers=2)
    assert one == two
    assert [r["index"] for r in one] == list(range(len(small.samples)))


def test_same_results_on_ray(small):
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        on_ray = rows_of(small.samples, executor="ray")
    finally:
        ray.shutdown()
    assert on_ray == rows_of(small.samples, workers=1)


def test_percentiles_against_numpy(small, tmp_path):
    rows = sweep.run_sweep(small.samples, tmp_path, progress=False)
    table = sweep.read_table(tmp_path / "samples.csv")
    # The table round-trips every value exactly (floats are written with repr); absent settings read as None.
    for got, row in zip(table, rows, strict=True):
        assert got == {k: row.get(k) for k in got}
    summary = sweep.summarise(table, small.grid, small.vary)
    v = np.array([r["max_abs_error"] for r in table if r["group"] == "combined"])
    for name, q in sweep.PERCENTILES.items():
        assert summary.metrics["max_abs_error"][name] == pytest.approx(np.percentile(v, q), rel=1e-12)
    b = summary.budget["max_abs_error"]
    assert set(b) == {"plant.mass", "plant.viscous"} and sum(x["share"] for x in b.values()) == pytest.approx(1.0)


def test_a_diverging_sample_is_reported_not_lost():
    s = ffbench.load(SCENARIOS / "handbook-delay-k1.toml", ["duration=60"])
    p = sweep.plan(s, ["controller.kp=1,50"])
    rows = rows_of(p.samples, workers=1)
    assert len(rows) == 2 and rows[1]["diverged"] and not rows[0]["diverged"]
    summary = sweep.summarise(rows, p.grid, p.vary)
    assert summary.diverged == [1]
    assert summary.metrics["max_abs_error"]["pmax"] == float("inf")


def test_resume_gives_the_same_table(small, tmp_path):
    import shutil

    whole = tmp_path / "whole"
    sweep.run_sweep(small.samples, whole, progress=False, plan=small)
    part = tmp_path / "part"
    shutil.copytree(whole, part)
    lines = (part / "samples.csv").read_bytes().splitlines(keepends=True)
    (part / "samples.csv").write_bytes(b"".join([lines[0], *lines[:0:-3]]))  # as if interrupted: some rows, out of order
    resumed = sweep.run_sweep(small.samples, part, resume=True, progress=False, workers=2, plan=small)
    assert (part / "samples.csv").read_bytes() == (whole / "samples.csv").read_bytes()
    assert resumed == sweep.read_table(whole / "samples.csv")


def test_plan_file_and_typed_columns(small, tmp_path):
    import json

    sweep.run_sweep(small.samples, tmp_path, progress=False, plan=small)
    stored = json.loads((tmp_path / "plan.json").read_text())
    assert stored["samples"] == 3 and stored["seed"] == 1 and stored["count"] == len(small.samples) == 2 * 3 + 2 * 3
    assert stored["grid"] == [["controller.kp", [30.0, 60.0]]]
    assert [v["key"] for v in stored["vary"]] == ["plant.mass", "plant.viscous"]
    assert stored["scenario"]["plant"] == {"model": "sliding_mass", "mass": 1.0, "viscous": 1.0, "coulomb": 0.5}
    assert stored["hash"] == sweep.plan_record(small.samples)["hash"], "the hash is of the samples alone"
    other = sweep.plan(friction(), ["controller.kp=30,60"], ["plant.mass=5%", "plant.viscous=10%"], samples=3, seed=2)
    assert sweep.plan_record(other.samples)["hash"] != stored["hash"]
    # Grid values take the key's type: 30 -> 30.0 for a real-valued gain.
    assert all(type(s.settings["controller.kp"]) is float for s in small.samples)


def test_cli_sweep_outputs(tmp_path):
    out = tmp_path / "out"
    proc = subprocess.run(
        [sys.executable, "-m", "ffbench", "sweep", SCENARIOS / "notes-friction-full-ff.toml", "--set", "duration=2.0",
         "--vary", "plant.mass=5%", "--vary", "plant.coulomb=10%", "--samples", "4", "--out", out, "--worst", "2"],
        capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert "error budget of max_abs_error" in proc.stdout and "plant.coulomb" in proc.stdout
    for name in ("samples.csv", "plan.json", "summary.json", "histogram.png", "sensitivity.png", "worst.rrd"):
        assert (out / name).exists(), name
    from rrd import entities

    assert any(e.endswith("signals/error") for e in entities(out / "worst.rrd"))
    bad = subprocess.run([sys.executable, "-m", "ffbench", "sweep", SCENARIOS / "notes-friction-full-ff.toml", "--vary", "plant.mas=5%"], capture_output=True, text=True)
    assert bad.returncode == 2 and "did you mean 'plant.mass'" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
