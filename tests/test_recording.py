"""Rerun recordings, read back from the saved file, against the trace they were made from."""

from __future__ import annotations

import json
import os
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
from ffbench.recording import SERIES, Recorder
from reference import SCENARIOS
from rrd import blueprint_views, entities, scalars, static_text


def record(tmp_path, *names, overrides=()):
    scenarios = [ffbench.load(SCENARIOS / f"{n}.toml", overrides) for n in names]
    path = tmp_path / "r.rrd"
    rec = Recorder(scenarios, path=path)
    results = []
    for s in scenarios:
        res = ffbench.run(s, on_chunk=rec.stream(s.name))
        rec.finish(res)
        results.append(res)
    rec.close()
    return path, results


@pytest.mark.parametrize("name", ["notes-friction-full-ff", "handbook-two-mass-k20-ff"])
def test_series_equal_the_trace(tmp_path, name):
    # A long enough run that it is streamed in several chunks.
    path, (res,) = record(tmp_path, name, overrides=["duration=60"])
    got = scalars(path)
    tr = res.trace
    for s in SERIES:
        if s.column not in tr:
            assert s.path not in got, f"{s.path} recorded but {s.column} is not in the trace"
            continue
        t, v = got[s.path]
        np.testing.assert_allclose(t, tr.t, atol=1e-9, rtol=0, err_msg=f"{s.path}: times")
        np.testing.assert_array_equal(v, tr[s.column], err_msg=f"{s.path}: values")
    for required in ["signals/error", "signals/position/measured", "signals/force/applied", "signals/force/ff/coulomb", "signals/force/fb/d"]:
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
    assert ("3D", "scene", "/world") in views and ("TimeSeries", "error", "/signals") in views


def test_several_scenarios_in_one_recording(tmp_path):
    names = ["notes-friction-no-ff", "notes-friction-kfc", "notes-friction-kfc-kfv", "notes-friction-full-ff"]
    path, results = record(tmp_path, *names)
    got = scalars(path)
    for name, res in zip(names, results):
        t, v = got[f"{name}/signals/error"]
        np.testing.assert_array_equal(v, res.trace["error"])
    views = blueprint_views(path)
    overlay = [v for v in views if v[1] == "error, all variants"]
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


def test_plot(tmp_path):
    from ffbench import plots

    res = ffbench.run(ffbench.load(SCENARIOS / "notes-friction-full-ff.toml"))
    fig = plots.figure([res])
    pos, err, force = fig.axes
    lines = {ln.get_label(): ln for ln in err.get_lines()}
    np.testing.assert_array_equal(lines["error r - x"].get_ydata(), res.trace["error"])
    bound = res.scenario.expect["max_abs_error"]
    assert any(np.allclose(ln.get_ydata(), bound) for ln in err.get_lines())
    proc = cli("run", SCENARIOS / "notes-friction-no-ff.toml", SCENARIOS / "notes-friction-full-ff.toml", "--no-rrd", "--plot", tmp_path / "f.png")
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "f.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    proc = cli("run", SCENARIOS / "notes-friction-no-ff.toml", "--no-rrd", "--plot", tmp_path / "f.jpg")
    assert proc.returncode == 2 and "--plot" in proc.stderr
