"""Faults during a run (issue 10): signals, a full disk, concurrent runs on the same outputs.

- SIGINT (Ctrl-C: the whole process group) and SIGTERM (to the process, and to the group, as
  `timeout` or a service manager sends it) during a long `ffbench run`: it exits within 2 s
  with 130 / 143, no traceback; --json and --trace hold the run up to the interrupt (the JSON's
  interrupted_at, the CSV's last t, its metrics recomputed from the CSV); the --rrd path holds
  the previous recording or a complete one of the run up to the interrupt, never a part or
  nothing; no temporary file is left. A run with the smallest accepted physics step stops as fast.
- A full disk (a 64 KiB tmpfs; skipped with the reason where it cannot be mounted): a non-zero
  exit with one line that names the user's path (never a temporary name), no partial or
  temporary file, the files already there intact.
- Two runs at once on the same --plot/--json/--trace (and --rrd) paths: both exit 0, every file
  is complete and valid (PNG readable, strict JSON, CSV with every row, one run's rows only).

The references are the contract and the outputs' own arithmetic (rows = t * rate + 1,
force_p = kp (reference - sensor_position), max |error| of the CSV = the JSON's max_abs_error).
Sweep faults are tested with the sweeps (tests/test_sweep.py).
"""

from __future__ import annotations

import contextlib
import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from reference import ROOT

SCENARIO = "notes-friction-no-ff"  # PD only, 1 kHz: a shipped scenario, made long with --set duration=600
LONG = ["--set", "duration=600"]
OLD_RRD = b"a previous recording (not a real one, but precious)"
#: Seconds from the signal to the process's exit (outputs written, recorder closed).
EXIT_WITHIN = 2.0


def _env(sandbox: Path) -> dict[str, str]:
    home, tmp = sandbox / "home", sandbox / "tmp"
    home.mkdir(exist_ok=True)
    tmp.mkdir(exist_ok=True)
    return {**os.environ, "HOME": str(home), "TMPDIR": str(tmp), "PYTHONDONTWRITEBYTECODE": "1", "PYTHONPATH": str(ROOT)}


def _start(cwd: Path, *args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "ffbench", "run", *args], cwd=cwd, env=_env(cwd.parent), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)


def _wait_running(proc: subprocess.Popen, folder: Path, timeout: float = 60.0) -> None:
    """Until the recording's temporary file exists in `folder` (the run is set up and streaming), then 1.5 s more."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"ffbench ended before the signal (exit {proc.returncode}):\n{out[-2000:]}\n{err[-3000:]}")
        if any(p.name.startswith(".") and p.suffix == ".rrd" for p in folder.iterdir()):
            time.sleep(1.5)
            return
        time.sleep(0.05)
    proc.kill()
    pytest.fail("the run did not start within a minute")


def _hidden(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob(".*"))


def _read_csv(path: Path) -> tuple[list[str], np.ndarray]:
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    header = rows[0]
    assert all(len(r) == len(header) for r in rows[1:]), f"{path.name}: rows of different lengths (a partial or spliced file)"
    return header, np.array(rows[1:], dtype=float)


def _strict_json(path: Path):
    return json.loads(path.read_text(), parse_constant=lambda c: pytest.fail(f"{path.name} holds the non-JSON literal {c}"))


def _recording_ok(path: Path) -> tuple[bool, float | None]:
    """(a readable, complete recording, the last sim_time of signals/error) of a saved .rrd."""
    sys.path.insert(0, str(ROOT / "tests"))
    from rrd import scalars

    try:
        series = scalars(path)
    except Exception as exc:  # noqa: BLE001 - any failure to read is "not a complete recording"
        return False, repr(exc)
    t, _ = series.get("signals/error", (np.array([]), None))
    return True, float(t[-1]) if len(t) else None


# -- signals ----------------------------------------------------------------------------------

SIGNALS = [
    pytest.param(signal.SIGINT, True, 130, id="SIGINT-group (Ctrl-C)"),
    pytest.param(signal.SIGINT, False, 130, id="SIGINT-process"),
    pytest.param(signal.SIGTERM, False, 143, id="SIGTERM-process (kill PID)"),
    pytest.param(signal.SIGTERM, True, 143, id="SIGTERM-group (timeout, service stop)"),
]


@pytest.mark.parametrize("signum, group, code", SIGNALS)
def test_signal_during_a_run_keeps_the_run_so_far(tmp_path, signum, group, code):
    cwd = tmp_path / "work"
    cwd.mkdir()
    (cwd / "rec.rrd").write_bytes(OLD_RRD)
    proc = _start(cwd, SCENARIO, *LONG, "--json", "out.json", "--trace", "out.csv", "--rrd", "rec.rrd")
    _wait_running(proc, cwd)
    sent = time.monotonic()
    (os.killpg if group else os.kill)(proc.pid, signum)
    try:
        out, err = proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        pytest.fail(f"still running 30 s after {signum.name}")
    took = time.monotonic() - sent
    with contextlib.suppress(ProcessLookupError):  # a writer process left behind is a finding, not for the next test
        os.killpg(proc.pid, signal.SIGKILL)
    assert "Traceback" not in err, err[-3000:]
    assert proc.returncode == code, f"exit {proc.returncode}, expected {code} after {signum.name}:\n{err[-2000:]}"
    assert took <= EXIT_WITHIN, f"exited {took:.2f} s after {signum.name} (at most {EXIT_WITHIN} s)"
    data = _strict_json(cwd / "out.json")
    at = data["interrupted_at"]
    assert isinstance(at, float) and 0 < at < 600, f"interrupted_at = {at!r}"
    header, rows = _read_csv(cwd / "out.csv")
    t = rows[:, header.index("t")]
    rate = float(data["scenario"]["controller"]["rate"])
    np.testing.assert_allclose(t, np.arange(len(t)) / rate, rtol=0, atol=1e-9, err_msg="t is not k / rate for every row")
    assert t[-1] < at <= t[-1] + 1.5 / rate, f"the trace ends at t = {t[-1]} but interrupted_at = {at}"
    err_col = rows[:, header.index("error")]
    assert data["metrics"]["max_abs_error"] == pytest.approx(float(np.max(np.abs(err_col))), rel=1e-12), \
        "the JSON's metrics are not those of the trace up to the interrupt"
    # The recording: the previous one, or a complete one of the run up to the interrupt; never a part, never gone.
    rrd = cwd / "rec.rrd"
    assert rrd.exists(), "the recording at --rrd is gone"
    if rrd.read_bytes() != OLD_RRD:
        ok, last = _recording_ok(rrd)
        assert ok, f"rec.rrd was replaced by an unreadable recording: {last}"
        assert last is not None and abs(last - t[-1]) <= 1.5 / rate, f"the recording ends at {last}, the trace at {t[-1]}"
    assert not _hidden(cwd), f"temporary files left: {_hidden(cwd)}"
    assert not os.listdir(tmp_path / "tmp"), f"left in TMPDIR: {os.listdir(tmp_path / 'tmp')}"
    assert not (cwd / "MUJOCO_LOG.TXT").exists()


def test_sigint_stops_a_run_with_the_smallest_physics_step(tmp_path):
    """10,000 physics steps per control tick (the most accepted): Ctrl-C still ends it within the bound."""
    cwd = tmp_path / "work"
    cwd.mkdir()
    proc = _start(cwd, SCENARIO, *LONG, "--set", "physics.timestep=1e-7", "--json", "out.json", "--trace", "out.csv", "--rrd", "rec.rrd")
    _wait_running(proc, cwd)
    sent = time.monotonic()
    os.killpg(proc.pid, signal.SIGINT)
    out, err = proc.communicate(timeout=30)
    took = time.monotonic() - sent
    assert "Traceback" not in err, err[-3000:]
    assert proc.returncode == 130, err[-2000:]
    assert took <= EXIT_WITHIN, f"exited {took:.2f} s after SIGINT"
    data = _strict_json(cwd / "out.json")
    assert "10000 physics steps" in out, "the scenario did not run with the smallest step"
    header, rows = _read_csv(cwd / "out.csv")
    assert data["interrupted_at"] is not None and len(rows) >= 1
    assert not _hidden(cwd)


def test_the_smallest_physics_step_is_the_limit():
    """The step used above is the smallest the loop accepts: one more step per tick is refused with one line."""
    import ffbench

    s = ffbench.load(ROOT / "scenarios" / f"{SCENARIO}.toml", ["physics.timestep=1e-7"])
    assert s.steps_per_tick == 10_000
    with pytest.raises(ffbench.InputError) as info:
        ffbench.load(ROOT / "scenarios" / f"{SCENARIO}.toml", ["physics.timestep=5e-8"])
    assert len(str(info.value).splitlines()) == 1 and "physics.timestep" in str(info.value)


def test_a_killed_run_leaves_no_process_behind(tmp_path):
    """SIGKILL (nothing can unwind): the recording's writer process must not outlive the run (it watches its parent)."""
    cwd = tmp_path / "work"
    cwd.mkdir()
    proc = _start(cwd, SCENARIO, *LONG, "--rrd", "rec.rrd")
    _wait_running(proc, cwd)
    os.kill(proc.pid, signal.SIGKILL)
    proc.communicate(timeout=30)
    deadline = time.monotonic() + 5.0
    alive = True
    while alive and time.monotonic() < deadline:
        try:
            os.killpg(proc.pid, 0)  # anyone left in the run's process group?
            time.sleep(0.1)
        except ProcessLookupError:
            alive = False
    if alive:
        os.killpg(proc.pid, signal.SIGKILL)
    assert not alive, "a process of the killed run (the recording writer) was still running 5 s later"


# -- a full disk ---------------------------------------------------------------------------------


@pytest.fixture
def full_disk(tmp_path):
    """A 64 KiB tmpfs (a disk that fills up), unmounted afterwards; skipped where it cannot be mounted."""
    disk = tmp_path / "disk"
    disk.mkdir()
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(disk)], capture_output=True, text=True)
    if proc.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here (needs root and CAP_SYS_ADMIN): {proc.stderr.strip() or proc.returncode}")
    try:
        yield disk
    finally:
        if subprocess.run(["umount", str(disk)], capture_output=True).returncode != 0:
            subprocess.run(["umount", "-l", str(disk)], capture_output=True)


def _fill(disk: Path, leave: int = 0) -> None:
    """Fill the disk, leaving about `leave` bytes."""
    fd = os.open(disk / "filler", os.O_WRONLY | os.O_CREAT, 0o644)
    try:
        with contextlib.suppress(OSError):
            while True:
                os.write(fd, b"x" * 1024)
    finally:
        os.close(fd)
    if leave:
        size = (disk / "filler").stat().st_size
        os.truncate(disk / "filler", max(0, size - leave))


SHORT = """name = "fz-disk"
duration = 1.0
"""
OUTPUTS = {"json": "out.json", "trace": "out.csv", "rrd": "rec.rrd", "plot": "fig.png"}
PRECIOUS = {"out.json": b'{"old": 1}\n', "out.csv": b"t\n0\n", "rec.rrd": b"old", "fig.png": b"old png"}

DISK_CASES = [
    pytest.param(["trace"], 0, id="trace"),
    pytest.param(["rrd"], 0, id="rrd"),
    pytest.param(["plot"], 0, id="plot"),
    pytest.param(["json"], 512, id="json-nearly-full"),
    pytest.param(["json", "trace", "rrd"], 0, id="json+trace+rrd"),
]


@pytest.mark.parametrize("on_disk, leave", DISK_CASES)
def test_full_disk_is_one_line_naming_the_users_path(tmp_path, full_disk, on_disk, leave):
    cwd = tmp_path / "work"
    cwd.mkdir()
    (cwd / "s.toml").write_text(SHORT)
    for name, content in PRECIOUS.items():  # existing outputs, on the disk and in the working folder
        (full_disk / name).write_bytes(content)
        (cwd / name).write_bytes(content)
    if leave:
        _fill(full_disk, leave)
    args = ["s.toml"]
    for what, name in OUTPUTS.items():
        where = full_disk if what in on_disk else cwd
        args += [f"--{what}", str(where / name)]
    before = {p.name: p.read_bytes() for p in full_disk.iterdir()}
    proc = subprocess.run([sys.executable, "-m", "ffbench", "run", *args], cwd=cwd, env=_env(tmp_path), capture_output=True, text=True, timeout=120)
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    assert proc.returncode != 0, f"a full disk went unreported:\n{proc.stdout[-1000:]}"
    lines = proc.stderr.splitlines()
    assert len(lines) == 1, f"expected one line on stderr, got {len(lines)}:\n{proc.stderr}"
    line = lines[0]
    assert line.startswith("ffbench: error:"), line
    targets = [str(full_disk / OUTPUTS[w]) for w in on_disk]
    assert any(t in line for t in targets), f"the line names none of the user's paths {targets}: {line}"
    assert ".tmp" not in line, f"the line names a temporary file: {line}"
    after = {p.name: p.read_bytes() for p in full_disk.iterdir()}
    assert not _hidden(full_disk), f"temporary files left on the disk: {_hidden(full_disk)}"
    assert set(after) == set(before), f"files appeared or vanished on the disk: {sorted(set(after) ^ set(before))}"
    for name, content in before.items():
        assert after[name] == content, f"{name} on the full disk was changed by a failed run"
    for name, content in PRECIOUS.items():
        assert (cwd / name).read_bytes() == content, f"{name} in the working folder was changed by a run that failed"
    assert not _hidden(cwd), f"temporary files left in the working folder: {_hidden(cwd)}"


# -- concurrent runs on the same outputs ------------------------------------------------------------------

CONCURRENT = """name = "fz-same"
duration = 3.0
[trajectory]
order = 3
distance = 0.2
max_velocity = 0.2
max_acceleration = 1.0
max_jerk = 10.0
"""


@pytest.mark.parametrize("record", [False, True], ids=["no-rrd", "rrd"])
def test_concurrent_runs_on_the_same_outputs_are_never_spliced(tmp_path, record):
    cwd = tmp_path / "work"
    cwd.mkdir()
    (cwd / "s.toml").write_text(CONCURRENT)
    gains = (40.0, 45.0, 50.0)
    outs = ["--plot", "same.png", "--json", "same.json", "--trace", "same.csv", *(["--rrd", "same.rrd"] if record else ["--no-rrd"])]
    procs = [_start(cwd, "s.toml", "--set", f"controller.kp={kp}", *outs) for kp in gains]
    results = [p.communicate(timeout=300) for p in procs]
    for p, (out, err) in zip(procs, results):
        assert "Traceback" not in err, err[-3000:]
        assert p.returncode == 0, f"exit {p.returncode}:\n{err[-2000:]}"
    # Each file whole, and wholly one run's.
    data = _strict_json(cwd / "same.json")
    assert data["scenario"]["controller"]["kp"] in gains and data["diverged"] is False
    header, rows = _read_csv(cwd / "same.csv")
    assert len(rows) == 3001, f"same.csv has {len(rows)} rows, a whole run has 3001"
    np.testing.assert_allclose(rows[:, header.index("t")], np.arange(3001) / 1000.0, rtol=0, atol=1e-12)
    ex = rows[:, header.index("reference")] - rows[:, header.index("sensor_position")]
    moving = np.abs(ex) > 1e-6
    kp_rows = rows[moving, header.index("force_p")] / ex[moving]
    kps = {round(k, 6) for k in kp_rows}
    assert len(kps) == 1 and kps.pop() in gains, f"same.csv holds rows of several runs (kp {sorted(set(np.round(kp_rows, 6)))[:5]})"
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.image

    img = matplotlib.image.imread(cwd / "same.png")
    assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100
    if record:
        ok, last = _recording_ok(cwd / "same.rrd")
        assert ok, f"same.rrd is not a readable recording: {last}"
        assert last == pytest.approx(3.0), f"same.rrd ends at {last}, a whole run at 3.0"
    assert not _hidden(cwd), f"temporary files left: {_hidden(cwd)}"
