"""Sweeps under faults: bad samples, another plan on resume, torn rows, failed writes, signals, dead parents and workers.

Real processes throughout (``python -m ffbench sweep``), real signals, a real
file-size limit for the failed write, real Ray; short runs (2 s simulated),
since the machinery, not the physics, is under test. The reference for a
resumed or interrupted sweep is the same plan run uninterrupted in this
process; the reference for a drawn value is numpy's generator used directly.
"""

from __future__ import annotations

import contextlib
import json
import os
import resource
import shutil
import signal
import subprocess
import sys
import time
from typing import Iterator

import numpy as np
import psutil
import pytest

import ffbench
from ffbench.errors import InputError
from reference import SCENARIOS

from ffbench import sweeps as sweep  # noqa: E402

PD = SCENARIOS / "notes-pd-order2.toml"
FAST = ["--set", "duration=2", "--worst", "0", "--no-progress"]
#: The plan the interruption tests share: 80 samples of about 20 ms each.
N = 80
LONG = [PD, *FAST, "--vary", "plant.mass=5%", "--samples", N, "--workers", "2"]


def ffbench_sweep(*args, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ffbench", "sweep", *map(str, args)], capture_output=True, text=True, timeout=180, **kw)


@contextlib.contextmanager
def started(*args) -> Iterator[tuple[subprocess.Popen, list[psutil.Process]]]:
    """A sweep in its own process group, and a list for its workers: whatever is left of them is killed at the end."""
    proc = subprocess.Popen([sys.executable, "-m", "ffbench", "sweep", *map(str, args)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    workers: list[psutil.Process] = []
    try:
        yield proc, workers
    finally:
        for p in workers:
            if alive(p):
                p.kill()
        if proc.poll() is None:
            proc.kill()
        proc.communicate()


def rows_in(table) -> int:
    return max(0, table.read_bytes().count(b"\n") - 1) if table.exists() else 0


def wait_rows(table, n: int, proc: subprocess.Popen, timeout: float = 60) -> None:
    deadline = time.monotonic() + timeout
    while rows_in(table) < n:
        assert proc.poll() is None, f"the sweep ended before {n} rows: {proc.communicate()}"
        assert time.monotonic() < deadline, f"fewer than {n} rows after {timeout} s"
        time.sleep(0.02)


def alive(p: psutil.Process) -> bool:
    try:
        return p.is_running() and p.status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False


def one_line(proc: subprocess.CompletedProcess | tuple) -> str:
    err = (proc.stderr if isinstance(proc, subprocess.CompletedProcess) else proc[1]).strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The LONG plan, run uninterrupted in this process: the table every interrupted sweep must end with."""
    out = tmp_path_factory.mktemp("reference")
    p = sweep.plan(ffbench.load(PD, ["duration=2"]), (), ["plant.mass=5%"], samples=N)
    sweep.run_sweep(p.samples, out, workers=2, progress=False, plan=p)
    return out


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """A finished 4-sample sweep made by the CLI: its arguments and its directory."""
    out = tmp_path_factory.mktemp("small") / "out"
    args = [PD, *FAST, "--vary", "plant.mass=5%", "--samples", "4", "--out", out]
    proc = ffbench_sweep(*args)
    assert proc.returncode == 0, proc.stderr
    return args, out


def snapshot(out) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(out.iterdir())}


# -- another plan on resume ---------------------------------------------------------------------


def test_resume_with_another_plan_is_refused_and_leaves_the_directory_as_it_was(small, tmp_path):
    args, out = small
    before = snapshot(out)
    assert {"samples.csv", "plan.json"} <= set(before)
    def replaced(flag: str, value: str) -> list:  # the plan's flag with another value (a flag given twice is refused)
        return [value if i and args[i - 1] == flag else a for i, a in enumerate(args)] if flag in args else [*args, flag, value]

    changes = {  # what differs: as the message must name it; the command line that differs so
        "seed 0 in plan.json, 1 now": replaced("--seed", "1"),
        "samples 4 in plan.json, 5 now": replaced("--samples", "5"),
        "scenario controller.kp 40.0 in plan.json, 50.0 now": [*args, "--set", "controller.kp=50"],
        "scenario duration 2.0 in plan.json, 3.0 now": ["duration=3" if a == "duration=2" else a for a in args],
        # the same key's --vary in place of the plan's (given twice, a key is refused)
        "vary plant.mass uniform +-5 % in plan.json, normal std 5 % now": ["plant.mass=normal:5%" if a == "plant.mass=5%" else a for a in args],
        "grid controller.kv (none) in plan.json, [2.0, 4.0] now": [*args, "--grid", "controller.kv=2,4"],
    }
    for what, extra in changes.items():
        proc = ffbench_sweep(*extra, "--resume")
        err = one_line(proc)
        assert proc.returncode == 2 and f"--resume: {out}: made with another plan" in err and what in err, err
        assert snapshot(out) == before, f"{extra}: the directory changed"
    # The same plan resumes: nothing to run, the table as it was.
    assert ffbench_sweep(*args, "--resume").returncode == 0
    assert (out / "samples.csv").read_bytes() == before["samples.csv"]
    # A table without its plan cannot be told apart: refused.
    bare = tmp_path / "bare"
    shutil.copytree(out, bare)
    (bare / "plan.json").unlink()
    proc = ffbench_sweep(*args[:-1], bare, "--resume")
    assert proc.returncode == 2 and "no plan.json" in one_line(proc)
    assert (bare / "samples.csv").read_bytes() == before["samples.csv"]
    # Without --resume the sweep starts over, plan and table both new.
    proc = ffbench_sweep(*args[:-1], bare, "--seed", "1")
    assert proc.returncode == 0, proc.stderr
    assert json.loads((bare / "plan.json").read_text())["seed"] == 1
    assert (bare / "samples.csv").read_bytes() != before["samples.csv"]


# -- samples validated before any runs ----------------------------------------------------------


def first_negative(nominal: float, relative_std: float, n: int) -> tuple[int, int, float]:
    """(seed, index, value) of the first sample whose normal draw is negative: numpy's generator used directly."""
    for seed in range(1000):
        for i in range(n):
            value = nominal + np.random.default_rng([seed, i]).normal(0.0, relative_std * nominal)
            if value < 0:
                return seed, i, value
    raise AssertionError("no negative draw")


def test_a_drawn_negative_gain_is_refused_before_any_sample_runs(small):
    args, out = small
    before = snapshot(out)
    kp = ffbench.load(PD).controller.kp
    seed, index, value = first_negative(kp, 0.5, 40)
    # A new sweep (not --resume) into the directory; one source, so sample i's first draw is its gain.
    proc = ffbench_sweep(PD, *FAST, "--vary", "controller.kp=normal:50%", "--samples", "40", "--seed", seed, "--out", out)
    err = one_line(proc)
    assert proc.returncode == 2 and f"sample {index} (controller.kp=" in err and f"controller.kp: must be >= 0 (got {value!r})" in err, err
    assert "== sweep" not in proc.stdout, "refused before the sweep started"
    assert snapshot(out) == before, "the existing table and plan are untouched"


def test_a_drawn_negative_mass_is_refused_not_folded():
    seed, index, value = first_negative(1.0, 0.6, 40)
    with pytest.raises(InputError) as exc:
        sweep.plan(ffbench.load(PD, ["duration=2"]), (), ["plant.mass=normal:60%"], samples=40, seed=seed)
    assert f"sample {index} " in str(exc.value) and exc.value.key == "plant.mass" and repr(value) in str(exc.value)


@pytest.mark.parametrize("extra, words", [
    (["--grid", "controller.kp=20,-5"], ["--grid: controller.kp: must be >= 0 (got -5.0)"]),
    (["--grid", "controller.kp=20,abc"], ["--grid: controller.kp: expected float, got str 'abc'"]),
    (["--vary", "trajectory.order=5%"], ["trajectory.order: cannot be varied: it is an integer"]),
    (["--vary", "feedforward.hold_compensation=5%"], ["feedforward.hold_compensation: cannot be varied: it is a boolean"]),
    (["--vary", "plant.model=5%"], ["plant.model: cannot be varied: it is a string"]),
    (["--grid", "plant.mass_b=1,2"], ["sample 0 (plant.mass_b=1)", "does not apply to a sliding_mass plant"]),
])
def test_bad_grid_and_vary_values_are_one_line_and_write_nothing(extra, words, tmp_path):
    out = tmp_path / "out"
    proc = ffbench_sweep(PD, *FAST, *extra, "--out", out)
    err = one_line(proc)
    assert proc.returncode == 2 and all(w in err for w in words), err
    assert not out.exists()


def test_a_boolean_grid_value_reads_back_as_a_boolean(tmp_path):
    p = sweep.plan(ffbench.load(SCENARIOS / "notes-friction-full-ff.toml", ["duration=2"]), ["feedforward.hold_compensation=true,false"])
    rows = sweep.run_sweep(p.samples, tmp_path, workers=1, progress=False, plan=p)
    table = sweep.read_table(tmp_path / "samples.csv")
    assert [r["feedforward.hold_compensation"] for r in table] == [True, False]
    assert all(type(r["feedforward.hold_compensation"]) is bool for r in table)
    assert table == rows
    assert table[0]["max_abs_error"] != table[1]["max_abs_error"], "the two settings ran as two different scenarios"
    summary = sweep.summarise(table, p.grid, p.vary)
    assert [g["point"] for g in summary.grid] == [{"feedforward.hold_compensation": True}, {"feedforward.hold_compensation": False}]
    assert all(g["max_abs_error"] is not None for g in summary.grid), "each grid point finds its row"
    before = (tmp_path / "samples.csv").read_bytes()
    assert sweep.run_sweep(p.samples, tmp_path, resume=True, progress=False, plan=p) == rows
    assert (tmp_path / "samples.csv").read_bytes() == before


# -- rows whole or not at all ---------------------------------------------------------------------


def test_a_torn_last_row_is_dropped_with_a_warning_and_resume_completes(reference, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(reference, out)
    lines = (out / "samples.csv").read_bytes().splitlines(keepends=True)
    (out / "samples.csv").write_bytes(b"".join(lines[:61]) + lines[61][: len(lines[61]) // 2])  # 60 rows, then half of one
    proc = ffbench_sweep(*LONG, "--out", out, "--resume")
    assert proc.returncode == 0, proc.stderr
    assert "warning" in proc.stderr and "samples.csv: the last row was cut short" in proc.stderr
    assert (out / "samples.csv").read_bytes() == (reference / "samples.csv").read_bytes()


def test_a_write_that_fails_mid_row_leaves_whole_rows(reference, tmp_path):
    """A file-size limit makes a real short write, then EFBIG, as a full disk makes one, then ENOSPC."""
    out = tmp_path / "out"
    limit = 4096  # plan.json (about 1.8 kB) fits; the table reaches it after about 14 rows
    proc = ffbench_sweep(*LONG, "--out", out, preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit)))
    err = one_line(proc)
    assert proc.returncode == 2 and f"{out / 'samples.csv'}: cannot write" in err, err
    data = (out / "samples.csv").read_bytes()
    assert data.endswith(b"\n") and len(data) <= limit
    kept = sweep.read_journal(out / "samples.csv")
    ref = sweep.read_table(reference / "samples.csv")
    assert not kept.torn and 5 <= len(kept.rows) < N
    assert all(r == ref[r["index"]] for r in kept.rows), "every row kept is whole and right"
    assert ffbench_sweep(*LONG, "--out", out, "--resume").returncode == 0
    assert (out / "samples.csv").read_bytes() == (reference / "samples.csv").read_bytes()


# -- signals and dead processes ---------------------------------------------------------------------


@pytest.mark.parametrize("sig, code", [pytest.param(signal.SIGINT, 130, id="SIGINT"), pytest.param(signal.SIGTERM, 143, id="SIGTERM")])
def test_an_interrupt_keeps_the_finished_rows_and_resume_completes(sig, code, reference, tmp_path):
    out = tmp_path / "out"
    with started(*LONG, "--out", out) as (proc, workers):
        wait_rows(out / "samples.csv", 5, proc)
        workers += psutil.Process(proc.pid).children(recursive=True)
        if sig == signal.SIGINT:
            os.killpg(proc.pid, sig)  # Ctrl-C at a terminal: the whole process group
        else:
            proc.send_signal(sig)  # kill PID
        err = proc.communicate(timeout=60)[1]
    assert proc.returncode == code, err
    assert "finished samples kept" in err and "--resume" in err and "Traceback" not in err, err
    kept = sweep.read_table(out / "samples.csv")
    ref = sweep.read_table(reference / "samples.csv")
    assert 5 <= len(kept) < N and all(r == ref[r["index"]] for r in kept)
    assert not any(alive(w) for w in workers), "the workers went with the sweep"
    assert sorted(p.name for p in out.iterdir()) == ["plan.json", "samples.csv"], "no temporary files left"
    proc = ffbench_sweep(*LONG, "--out", out, "--resume")
    assert proc.returncode == 0, proc.stderr
    assert (out / "samples.csv").read_bytes() == (reference / "samples.csv").read_bytes()


def test_workers_exit_when_the_main_process_is_killed(reference, tmp_path):
    out = tmp_path / "out"
    with started(*LONG, "--out", out) as (proc, workers):
        wait_rows(out / "samples.csv", 3, proc)
        workers += psutil.Process(proc.pid).children(recursive=True)
        assert len(workers) == 2
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)  # not communicate(): orphaned workers would hold its pipes open
        deadline = time.monotonic() + 5
        while any(alive(w) for w in workers) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not any(alive(w) for w in workers), "pool workers outlived their killed parent"
    # The rows it finished are whole: the resume completes the reference table.
    proc = ffbench_sweep(*LONG, "--out", out, "--resume")
    assert proc.returncode == 0, proc.stderr
    assert (out / "samples.csv").read_bytes() == (reference / "samples.csv").read_bytes()


def test_a_worker_that_dies_is_one_line_and_exit_3(tmp_path):
    out = tmp_path / "out"
    with started(*LONG, "--out", out) as (proc, workers):
        wait_rows(out / "samples.csv", 3, proc)
        workers += psutil.Process(proc.pid).children(recursive=True)
        workers[0].kill()
        err = one_line(proc.communicate(timeout=60))
    assert proc.returncode == 3 and "a worker process died" in err and "finished samples kept" in err, err
    assert not any(alive(w) for w in workers)


# -- errors inside workers, exit codes --------------------------------------------------------------


def test_an_error_in_a_worker_is_one_line_naming_the_sample(tmp_path):
    # kv 40 makes the PD loop overdamped (damping ratio 40 / (2 sqrt(40 * 1)) = 3.2): no mode for the shaper's default.
    proc = ffbench_sweep(PD, *FAST, "--set", "shaper.kind=zv", "--grid", "controller.kv=8,40", "--workers", "2", "--out", tmp_path / "out")
    err = one_line(proc)
    assert proc.returncode == 2 and "sample 1 (controller.kv=40): shaper.frequency: the closed loop has no oscillatory mode" in err, err


def test_a_failed_sample_is_named_once(tmp_path):
    # The user's error already named the sample (its source is the sample's label): the message said it twice,
    # "m.toml: sample 0 (...): UserCodeError: m.toml: sample 0 (...): controller.law: ...".
    (tmp_path / "quits.py").write_text("import sys\n\nclass Law:\n    def __call__(self, k, r):\n        if k > 5:\n            sys.exit(0)\n        return 0.0\n")
    (tmp_path / "m.toml").write_text('duration = 1.0\n[controller]\nlaw = "quits.py:Law"\n')
    proc = ffbench_sweep("m.toml", "--grid", "controller.kp=20,40", "--workers", "1", "--worst", "0", "--no-progress", cwd=tmp_path)
    err = one_line(proc)
    assert proc.returncode == 3, err
    assert err.count("sample 0") == 1 and err.count("m.toml") == 1, err
    assert "m.toml: sample 0 (controller.kp=20): UserCodeError: controller.law: tick 6 (t = 0.006 s):" in err, err


def test_errors_cross_the_process_pool_and_ray_intact():
    ray = pytest.importorskip("ray")
    p = sweep.plan(ffbench.load(PD, ["duration=2", "shaper.kind=zv"]), ["controller.kv=8,40"])
    broken = sweep.Sample(0, "combined", {}, None, "made-up.toml")  # not a scenario at all: a TypeError in the worker
    expected = "made-up.toml: sample 0: TypeError: 'NoneType' object is not subscriptable"

    def check(**kw):
        with pytest.raises(InputError) as exc:
            sweep.run_sweep(p.samples, None, progress=False, **kw)
        assert type(exc.value) is InputError and exc.value.key == "shaper.frequency" and "sample 1 (controller.kv=40)" in exc.value.source
        with pytest.raises(sweep.SampleError) as exc:
            sweep.run_sweep([broken, *p.samples[:1]], None, progress=False, **kw)
        assert type(exc.value) is sweep.SampleError and str(exc.value) == expected

    check(workers=2)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        check(executor="ray")
    finally:
        ray.shutdown()


def test_a_failed_percentile_bound_exits_1(tmp_path):
    args = [PD, *FAST, "--vary", "plant.mass=5%", "--samples", "4", "--out", tmp_path / "out"]
    passed = ffbench_sweep(*args, "--set", "expect.p95_max_abs_error=1")
    assert passed.returncode == 0 and "[expect] p95_max_abs_error = 1: measured" in passed.stdout and "pass" in passed.stdout
    failed = ffbench_sweep(*args, "--set", "expect.p95_max_abs_error=1e-9")
    assert failed.returncode == 1, failed.stderr
    assert "p95_max_abs_error = 1e-09: measured" in failed.stdout and "FAIL" in failed.stdout
    assert (tmp_path / "out" / "summary.json").exists(), "the outputs are written all the same"
