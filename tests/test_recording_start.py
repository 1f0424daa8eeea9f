"""How the recording's writer process is started: early (before the CLI loads), handed over once, and ended when unused."""

from __future__ import annotations

import os
import subprocess
import sys
import time
import tomllib

import numpy as np
import pytest

import ffbench
from ffbench._entry import records
from ffbench.outputs.recording import Recorder, Writer
from reference import SCENARIOS
from rrd import scalars

ROOT = SCENARIOS.parent


@pytest.mark.parametrize("argv, expected", [
    (["run", "notes-pd-order2"], True),
    (["run", "a.toml", "b.toml", "--set", "duration=60", "--rrd", "x.rrd"], True),
    (["run", "notes-pd-order2", "--no-rrd"], False),
    (["run", "notes-pd-order2", "--no-r"], False),  # argparse takes an unambiguous prefix
    (["run", "notes-pd-order2", "--no-rrd", "--serve"], True),  # a live viewer is recorded to
    (["run", "notes-pd-order2", "--no-rrd", "--connect=rerun+http://127.0.0.1:9876/proxy"], True),
    (["run", "--help"], False),
    (["run", "notes-pd-order2", "-h"], False),
    (["check", "notes-pd-order2"], False),
    (["sweep", "notes-pd-order2"], False),
    ([], False),
])
def test_which_command_lines_start_a_writer_early(argv, expected):
    assert records(argv) is expected


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as f:  # a zombie (not yet reaped) has ended too
        return f.read().rsplit(")", 1)[1].split()[0] != "Z"


def test_the_early_writer_is_taken_once_and_records(tmp_path):
    Writer.start_early()
    early = Writer._early
    assert early is not None and _alive(early._proc.pid)
    Writer.start_early()  # a second call keeps the first
    assert Writer._early is early
    taken = Writer.take()
    assert taken is early and Writer._early is None
    s = ffbench.load(SCENARIOS / "notes-pd-order2.toml")
    rec = Recorder([s], path=tmp_path / "r.rrd", writer=taken)
    res = ffbench.run(s, on_chunk=rec.stream(s.name))
    rec.finish(res)
    rec.close()
    t, v = scalars(tmp_path / "r.rrd")["signals/error"]
    np.testing.assert_array_equal(v, res.trace["error"])
    np.testing.assert_allclose(t, res.trace.t, atol=1e-9, rtol=0)
    fresh = Writer.take()  # nothing early left: a new process
    try:
        assert fresh is not early and fresh._proc.pid != early._proc.pid
    finally:
        fresh.stop()


def test_an_unused_early_writer_ends_with_the_process(tmp_path):
    # `ffbench run --no-r...` guessed wrong would leave one unused; so does any early start that is not taken.
    code = "from ffbench.outputs.recording import Writer; Writer.start_early(); print(Writer._early._proc.pid, flush=True)"
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    pid = int(proc.stdout)
    deadline = time.monotonic() + 10
    while _alive(pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _alive(pid), "the unused writer outlived its caller"
    assert not list(tmp_path.iterdir())


def _environ(pid: int) -> dict[str, str]:
    deadline = time.monotonic() + 10  # once it has exec'd (before, /proc shows the caller's environment)
    while b"_writer_main" not in open(f"/proc/{pid}/cmdline", "rb").read() and time.monotonic() < deadline:
        time.sleep(0.01)
    with open(f"/proc/{pid}/environ", "rb") as f:
        return dict(item.split("=", 1) for item in f.read().decode().split("\0") if "=" in item)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_the_writer_gets_one_openblas_thread_unless_the_user_set_it(monkeypatch):
    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    w = Writer()
    try:
        assert _environ(w._proc.pid)["OPENBLAS_NUM_THREADS"] == "1"
    finally:
        w.stop()
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "3")
    w = Writer()
    try:
        assert _environ(w._proc.pid)["OPENBLAS_NUM_THREADS"] == "3"
    finally:
        w.stop()


def test_import_ffbench_does_not_read_the_package_metadata_until_asked():
    code = "import sys, ffbench; before = 'importlib.metadata' in sys.modules; print(before, ffbench.__version__)"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    before, version = proc.stdout.split()
    assert before == "False"
    assert version == tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]


def test_python_m_ffbench_starts_the_writer_before_the_cli_loads(tmp_path):
    # The writer's process exists before ffbench.cli is imported: watch for it from a sitecustomize-free hook.
    hook = tmp_path / "hook.py"
    hook.write_text(
        "import sys, runpy\n"
        "import ffbench.outputs.recording as r\n"
        "seen = []\n"
        "orig = r.Writer.start_early.__func__\n"
        "def spy(cls):\n"
        "    seen.append('ffbench.cli' in sys.modules)\n"
        "    orig(cls)\n"
        "r.Writer.start_early = classmethod(spy)\n"
        "sys.argv = ['ffbench', 'run', 'notes-pd-order2']\n"
        "try:\n"
        "    runpy.run_module('ffbench', run_name='__main__')\n"
        "except SystemExit as e:\n"
        "    print('early', seen, 'exit', e.code, file=sys.stderr)\n"
    )
    proc = subprocess.run([sys.executable, str(hook)], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert "early [False] exit 0" in proc.stderr, proc.stderr
    assert (tmp_path / "runs" / "notes-pd-order2.rrd").stat().st_size > 0
