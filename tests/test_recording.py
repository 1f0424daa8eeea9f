"""Rerun recordings, read back from the saved file, against the trace they were made from."""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path
import signal
import socket
import subprocess
import sys
import time
import tomllib
import urllib.request

import numpy as np
import pytest

import ffbench
from ffbench.outputs.recording import PALETTE, SERIES, Recorder, RecordingError, record_learning
from ffbench.outputs.rrd_writer import TERM_GRACE
from ffbench.results.trace import Trace
from reference import SCENARIOS
from rrd import blueprint_contents, blueprint_views, entities, scalars, static_component, static_text, time_panel_timeline, timelines


def record(tmp_path, *names, overrides=()):
    scenarios = [ffbench.load(SCENARIOS / f"{n}.toml", overrides) for n in names]
    path = tmp_path / "r.rrd"
    rec = Recorder(scenarios, path=path)
    results = []
    for s in scenarios:
        ready = ffbench.prepare(s)  # as `ffbench run` streams it: what is zero by construction left out
        from ffbench.sim.runner import zero_columns

        res = ffbench.run(ready, on_chunk=rec.stream(s.name, zero_columns(ready)))
        rec.finish(res)
        results.append(res)
    rec.close()
    return path, results


@pytest.mark.parametrize("name", ["notes-friction-full-ff", "handbook-two-mass-k20-ff", "rotary-pd"])
def test_series_equal_the_trace(tmp_path, name):
    # A long enough run that it is streamed in several chunks (a rotary plant's chunks carry its geoms' poses too).
    path, (res,) = record(tmp_path, name, overrides=["duration=60" if name != "rotary-pd" else "duration=8"])
    got = scalars(path)
    tr = res.trace
    # Zero at every tick by construction (a feedforward part the design has none of; force_i without ki): not recorded.
    zero = {name for name in tr if name.startswith("ff_") and not np.any(tr[name])}
    if res.scenario.controller.ki == 0:
        zero.add("force_i")
    for s in SERIES:
        if s.column not in tr or s.column in zero:
            assert s.path not in got, f"{s.path} recorded but {s.column} is not in the trace or zero by construction"
            continue
        t, v = got[s.path]
        np.testing.assert_allclose(t, tr.t, atol=1e-9, rtol=0, err_msg=f"{s.path}: times")
        np.testing.assert_array_equal(v, tr[s.column], err_msg=f"{s.path}: values")
    for required in ["signals/error", "signals/position/measured", "signals/force/applied", "signals/force/fb/d"] + \
            (["signals/force/ff/coulomb"] if np.any(tr["ff_coulomb"]) else []):
        assert required in got


def test_world_documents_bound_and_blueprint(tmp_path):
    path, (res,) = record(tmp_path, "handbook-two-mass-k20-ff")
    ents = entities(path)
    assert {"world/mass_a", "world/mass_b", "world/spring", "world/setpoint", "world/rail", "scenario", "metrics"} <= ents
    # The resolved scenario round-trips as TOML; the metrics table names the max error.
    doc = tomllib.loads(static_text(path, "scenario"))
    assert doc["plant"]["coulomb"] == pytest.approx(2.943) and doc["controller"]["kp"] == 20.0
    assert f"{res.metrics['max_abs_error']:.4g}" in static_text(path, "metrics")
    bound = res.scenario.expect["max_abs_error"]
    t, v = scalars(path)["signals/error_bound/upper"]
    assert np.all(v == bound) and t[0] == 0.0 and t[-1] == pytest.approx(res.trace.t[-1])
    views = blueprint_views(path)
    classes = [v[0] for v in views]
    assert classes.count("3D") == 1 and classes.count("TimeSeries") >= 3
    assert ("3D", "scene", "/world") in views and ("TimeSeries", "error [m]", "/signals") in views


def test_several_scenarios_in_one_recording(tmp_path):
    names = ["notes-friction-no-ff", "notes-friction-kfc", "notes-friction-kfc-kfv", "notes-friction-full-ff"]
    path, results = record(tmp_path, *names)
    got = scalars(path)
    for name, res in zip(names, results):
        t, v = got[f"{name}/signals/error"]
        np.testing.assert_array_equal(v, res.trace["error"])
    views = blueprint_views(path)
    overlay = [v for v in views if v[1] == "error, all variants [m]"]
    assert len(overlay) == 1
    assert sum(1 for v in views if v[0] == "3D") == len(names)


def cli(*args, **kw):
    return subprocess.run([sys.executable, "-m", "ffbench", *map(str, args)], capture_output=True, text=True, timeout=300, **kw)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_cli_default_path_and_no_rrd(tmp_path):
    proc = cli("run", SCENARIOS / "notes-pd-order2.toml", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    path = tmp_path / "runs" / "notes-pd-order2.rrd"
    assert path.is_file() and f"rerun {os.path.join('runs', 'notes-pd-order2.rrd')}" in proc.stdout
    assert "signals/error" in scalars(path)
    proc = cli("run", SCENARIOS / "notes-pd-order1.toml", "--no-rrd", cwd=tmp_path)
    assert proc.returncode == 0 and not (tmp_path / "runs" / "notes-pd-order1.rrd").exists()


def test_unreachable_viewer_still_completes(tmp_path):
    url = f"rerun+http://127.0.0.1:{free_port()}/proxy"
    out, trace, rrd = tmp_path / "m.json", tmp_path / "t.csv", tmp_path / "x.rrd"
    t0 = time.monotonic()
    proc = cli("run", SCENARIOS / "notes-pd-order2.toml", "--connect", url, "--json", out, "--trace", trace, "--rrd", rrd, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    warnings = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(warnings) == 1 and "no rerun viewer reachable" in warnings[0]
    assert json.loads(out.read_text())["name"] == "notes-pd-order2"
    assert trace.read_text().startswith("t,")
    assert "signals/error" in scalars(rrd)
    assert time.monotonic() - t0 < 60


def test_spawn_without_display_warns_and_completes(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    proc = cli("run", SCENARIOS / "notes-pd-order2.toml", "--spawn", "--rrd", tmp_path / "s.rrd", cwd=tmp_path, env=env)
    assert proc.returncode == 0, proc.stderr
    assert "--spawn: no display" in proc.stderr
    assert (tmp_path / "s.rrd").is_file()


def test_serve_web_viewer(tmp_path):
    grpc, web = free_port(), free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "ffbench", "run", SCENARIOS / "notes-pd-order2.toml", "--serve", "--grpc-port", str(grpc),
         "--web-port", str(web), "--rrd", tmp_path / "s.rrd"],
        cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        lines = []
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            lines.append(line)
            if "until Ctrl-C" in line:
                break
        url = next(line.split("web viewer: ", 1)[1].strip() for line in lines if line.startswith("web viewer: "))
        assert url.startswith(f"http://localhost:{web}/") and f":{grpc}/proxy" in url
        page = urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=10).read().decode()
        assert "rerun" in page.lower()
        with socket.create_connection(("127.0.0.1", grpc), timeout=5):
            pass
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=60) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
    assert "signals/error" in scalars(tmp_path / "s.rrd")


def test_interrupted_run_keeps_the_old_recording(tmp_path):
    """An earlier recording at the same path is replaced only by a complete one."""
    path = tmp_path / "keep.rrd"
    path.write_bytes(b"old recording")
    s = ffbench.load(SCENARIOS / "notes-pd-order2.toml")
    rec = Recorder([s], path=path)

    def stop(chunk):
        rec.stream(s.name)(chunk)
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        ffbench.run(s.replace(duration=200.0), on_chunk=stop)
    rec.close(complete=False)
    assert path.read_bytes() == b"old recording"
    assert not list(tmp_path.glob(".keep.rrd.*"))


def test_compare_view_shows_the_load(tmp_path):
    """A variant whose target is B is compared by B's error and position, in its own colour."""
    names = ["handbook-two-mass-k20-model", "handbook-two-mass-k20-ff"]  # target b (model) / rigid-body gains on A
    path, results = record(tmp_path, *names)
    contents = blueprint_contents(path)
    (errors,) = contents["error, all variants [m]"]
    (positions,) = contents["position, all variants [m]"]
    assert errors == [f"+ /{names[0]}/signals/error_b", f"+ /{names[1]}/signals/error"]
    assert positions == [f"+ /{names[0]}/signals/position/b", f"+ /{names[1]}/signals/position/measured"]
    rgba = lambda c: (c[0] << 24) | (c[1] << 16) | (c[2] << 8) | 255  # noqa: E731
    assert static_component(path, f"{names[0]}/signals/error_b", "SeriesLines:colors") == [rgba(PALETTE[0])]
    assert static_component(path, f"{names[1]}/signals/error", "SeriesLines:colors") == [rgba(PALETTE[1])]
    got = scalars(path)
    np.testing.assert_array_equal(got[f"{names[0]}/signals/error_b"][1], results[0].trace["error_b"])


def test_learning_recording_opens_on_its_panels(tmp_path):
    """The max error per trial is a static bar chart (shown whatever the timeline); the rest is on sim_time."""
    from ffbench.analysis.learning import learn

    r = learn(ffbench.load(SCENARIOS / "notes-friction-no-ff.toml"), trials=3)
    path = tmp_path / "l.rrd"
    record_learning(r, path)
    assert time_panel_timeline(path) == "sim_time"
    views = blueprint_views(path)
    assert ("BarChart", "max error per trial [m]", "/learn/max_abs_error_by_trial") in views
    (bars,) = static_component(path, "learn/max_abs_error_by_trial", "BarChart:values")
    np.testing.assert_array_equal(bars["buffer"], [t.max_abs_error for t in r.trials])
    (abscissa,) = static_component(path, "learn/max_abs_error_by_trial", "BarChart:abscissa")
    assert list(abscissa["buffer"]) == [t.index for t in r.trials]
    # Every time-series view shows data on the timeline the recording opens on.
    for name in ("error, every trial", "learned force, every trial"):
        (queries,) = blueprint_contents(path)[name]
        for q in queries:
            assert timelines(path, q.removeprefix("+ /")) == {"sim_time"}, q
    got = scalars(path)
    np.testing.assert_array_equal(got["learn/trial_01/error"][1], r.trials[1].error)
    assert timelines(path, "learn/max_abs_error") == {"trial"}  # the README's series, kept
    assert not list(tmp_path.glob(".l.*"))


# -- the writer process: atomic files, every way out --------------------------------------


def writers_of(pid: int) -> list[int]:
    """The recording writer processes started by process `pid` (their command line names it)."""
    found = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                argv = (d / "cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            if any(b"_writer_main" in a for a in argv) and str(pid).encode() in argv:
                found.append(int(d.name))
    return found


def wait_for(condition, timeout=60.0, what=""):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def temporaries(folder: Path, stem: str) -> list[Path]:
    return list(folder.glob(f".{stem}.*"))


def long_run(tmp_path, rrd: Path, duration=600, **kw):
    return subprocess.Popen([sys.executable, "-m", "ffbench", "run", SCENARIOS / "notes-friction-full-ff.toml", "--set", f"duration={duration}",
                             "--rrd", rrd], cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def readable_or_old(path: Path, old: bytes) -> None:
    """The recording at `path` is the old file, or a complete one (with its footer) holding the run."""
    if path.read_bytes() == old:
        return
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # "no footer" would be a truncated file
        assert "signals/error" in scalars(path)


@pytest.mark.skipif(not Path("/proc/self/cmdline").exists(), reason="finds the writer through /proc")
def test_writer_ends_with_the_command(tmp_path):
    proc = subprocess.Popen([sys.executable, "-m", "ffbench", "run", SCENARIOS / "notes-pd-order2.toml"], cwd=tmp_path,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    wait_for(lambda: writers_of(proc.pid) or proc.poll() is not None, what="the writer")
    assert proc.wait(timeout=120) == 0, proc.stderr.read()
    assert not writers_of(proc.pid)
    assert "signals/error" in scalars(tmp_path / "runs" / "notes-pd-order2.rrd")


@pytest.mark.skipif(not Path("/proc/self/cmdline").exists(), reason="finds the writer through /proc")
@pytest.mark.parametrize("how", ["SIGTERM", "SIGTERM to the group", "SIGINT to the group", "SIGKILL"])
def test_stopped_run_keeps_the_recording_whole(tmp_path, how):
    """However the command is stopped, the old recording is kept or replaced by a whole one, no temporary file
    stays, and the writer ends (on SIGKILL of its parent, by itself)."""
    rrd = tmp_path / "keep.rrd"
    rrd.write_bytes(b"old recording")
    proc = long_run(tmp_path, rrd, start_new_session=True)
    try:
        wait_for(lambda: temporaries(tmp_path, "keep") and writers_of(proc.pid), what="the recording to start")
        (writer,) = writers_of(proc.pid)
        time.sleep(0.5)  # into the simulation
        if how == "SIGTERM":
            proc.send_signal(signal.SIGTERM)
        elif how == "SIGKILL":
            proc.kill()
        else:  # Ctrl-C in a terminal, `timeout`: the whole process group
            os.killpg(proc.pid, signal.SIGTERM if how.startswith("SIGTERM") else signal.SIGINT)
        code = proc.wait(timeout=120)
        assert code == {"SIGKILL": -9, "SIGINT to the group": 130}.get(how, 143), proc.stderr.read()
        wait_for(lambda: not Path(f"/proc/{writer}").exists() or b"zombie" in Path(f"/proc/{writer}/status").read_bytes().lower(),
                 timeout=30, what="the writer to end")
    finally:
        if proc.poll() is None:
            proc.kill()
    assert not temporaries(tmp_path, "keep")
    readable_or_old(rrd, b"old recording")


@pytest.mark.skipif(not Path("/proc/self/cmdline").exists(), reason="finds the writer through /proc")
def test_writer_killed_is_one_line_and_keeps_the_old_file(tmp_path):
    rrd = tmp_path / "keep.rrd"
    rrd.write_bytes(b"old recording")
    proc = long_run(tmp_path, rrd, duration=300)
    try:
        wait_for(lambda: writers_of(proc.pid), what="the writer")
        (writer,) = writers_of(proc.pid)
        os.kill(writer, signal.SIGKILL)
        out, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    lines = [line for line in err.splitlines() if line.strip()]
    assert proc.returncode == 2 and len(lines) == 1, err
    assert str(rrd) in lines[0] and "killed by signal 9" in lines[0]
    assert "== notes-friction-full-ff" in out  # the run itself completed and reported
    assert rrd.read_bytes() == b"old recording" and not temporaries(tmp_path, "keep")


@pytest.mark.skipif(not Path("/proc/self/cmdline").exists(), reason="finds the writer through /proc")
def test_writer_given_sigterm_lets_the_run_close_the_recording(tmp_path):
    """A service stop signals every process: the writer still completes the recording its caller, still sending,
    closes (here well after the writer's `TERM_GRACE`: the grace counts from the caller's last message)."""
    rrd = tmp_path / "keep.rrd"
    proc = long_run(tmp_path, rrd, duration=3 * 60)
    try:
        wait_for(lambda: temporaries(tmp_path, "keep") and writers_of(proc.pid), what="the recording to start")
        (writer,) = writers_of(proc.pid)
        os.kill(writer, signal.SIGTERM)
        out, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        t, _ = scalars(rrd)["signals/error"]
    assert t[-1] == pytest.approx(3 * 60.0, abs=1e-3) and not temporaries(tmp_path, "keep")


@pytest.mark.skipif(not Path("/proc/self/cmdline").exists(), reason="finds the writer through /proc")
def test_writer_given_sigterm_drops_the_recording_of_a_caller_gone_silent(tmp_path):
    """A caller that sends nothing for `TERM_GRACE` seconds after the writer's SIGTERM loses the recording: the writer
    removes its temporary file and ends, and the caller, going on, says so in one line and keeps the old file."""
    rrd = tmp_path / "keep.rrd"
    rrd.write_bytes(b"old recording")
    proc = long_run(tmp_path, rrd, duration=60)
    try:
        wait_for(lambda: temporaries(tmp_path, "keep") and writers_of(proc.pid), what="the recording to start")
        (writer,) = writers_of(proc.pid)
        proc.send_signal(signal.SIGSTOP)  # silent, as a caller hung in its own code would be
        os.kill(writer, signal.SIGTERM)
        wait_for(lambda: not Path(f"/proc/{writer}").exists() or b"zombie" in Path(f"/proc/{writer}/status").read_bytes().lower(),
                 timeout=TERM_GRACE + 30, what="the writer to end")
        assert not temporaries(tmp_path, "keep")
        proc.send_signal(signal.SIGCONT)
        out, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    lines = [line for line in err.splitlines() if line.strip()]
    assert proc.returncode == 2 and len(lines) == 1, err
    assert str(rrd) in lines[0] and "exit code 143" in lines[0]
    assert rrd.read_bytes() == b"old recording" and not temporaries(tmp_path, "keep")


def test_writer_error_comes_back_as_one_line(tmp_path):
    path = tmp_path / "keep.rrd"
    path.write_bytes(b"old recording")
    s = ffbench.load(SCENARIOS / "notes-pd-order2.toml")
    rec = Recorder([s], path=path)
    rec.send(s.name, Trace({"t": np.arange(3) / 1000.0}, rate=1000.0))  # no positions: the writer fails on it
    with pytest.raises(RecordingError) as info:
        rec.close()
    message = str(info.value)
    assert "\n" not in message and "the recording failed: KeyError" in message and str(path) in message
    assert path.read_bytes() == b"old recording" and not temporaries(tmp_path, "keep")


@pytest.mark.parametrize("bad", ["a folder", "under a file"])
def test_bad_rrd_path_is_refused_before_running(tmp_path, bad):
    target = tmp_path / "d" if bad == "a folder" else tmp_path / "f" / "x.rrd"
    if bad == "a folder":
        target.mkdir()
    else:
        (tmp_path / "f").write_text("a file")
    proc = cli("run", SCENARIOS / "notes-pd-order2.toml", "--rrd", target, cwd=tmp_path)
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert str(target if bad == "a folder" else tmp_path / "f") in lines[0] or str(target) in lines[0]
    assert "==" not in proc.stdout  # nothing ran
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["d"] if bad == "a folder" else ["f"])
