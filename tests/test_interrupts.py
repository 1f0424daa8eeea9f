"""An interrupted run never passes (issue 18): CI gates under Ctrl-C, SIGTERM and a law that stops itself.

A CI timeout sends SIGTERM; Ctrl-C sends SIGINT to the process group. The loop stops a run at either
and keeps what ran (`Trace.interrupted_at`), which is right for `ffbench run`'s outputs, but a bound
that holds on part of a run says nothing about the whole:

- `ffbench check` says it was interrupted and exits 130 (Ctrl-C) / 143 (SIGTERM), nothing reported
  as passed; a law that raises KeyboardInterrupt is an interrupt (130); a law that calls sys.exit()
  is the law's failure (exit 1), never an exit 0 of the gate.
- the pytest plugin fails such a test (and stops the session, as Ctrl-C asks);
- a sweep never tabulates a cut sample as finished;
- `tune` and `learn` exit 130/143 and print no gains to paste;
- a metric that is not a number is never "ok" and never passes a bound.

Every signal here is a real one, sent to a real `ffbench` process.
"""

from __future__ import annotations

import dataclasses
import math
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import psutil
import pytest

import ffbench
from reference import ROOT, SCENARIOS

pytest_plugins = ["pytester"]

#: A PD step response of 12 s (0.3 s of wall time) and the same made 600 s long (about 15 s).
SHORT = (SCENARIOS / "notes-pd-order1.toml").read_text()
LAW = textwrap.dedent("""\
    import os
    import sys


    class Law:
        '''The built-in PD of notes-pd-order1 (kp 40, kv 2), written out; at tick `at` it does `what`.'''

        def __init__(self, at=500, what="none"):
            self.at, self.what = at, what

        def __call__(self, k, r):
            if k == self.at:
                if self.what == "exit":
                    sys.exit()
                if self.what == "exit0":
                    sys.exit(0)
                if self.what == "hard_exit0":
                    os._exit(0)
                if self.what == "interrupt":
                    raise KeyboardInterrupt
            return 40.0 * (r.setpoint - r.position) + 2.0 * (r.setpoint_velocity - r.velocity)
    """)


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONDONTWRITEBYTECODE": "1", "PYTHONPATH": str(ROOT)}


def _scenario(folder: Path, name: str, duration: float = 12.0, law: str | None = None) -> Path:
    text = SHORT.replace("duration = 12.0", f'name = "{name}"\nduration = {duration!r}')
    if law is not None:
        (folder / "law.py").write_text(LAW)
        text = text.replace("kv = 2.0 ", f'law = "law.py:Law"\nparams = {{ what = "{law}" }}\nkv = 2.0 ')
    path = folder / f"{name}.toml"
    path.write_text(text)
    return path


def _ffbench(cwd: Path, *args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ffbench", *map(str, args)], cwd=cwd, env=_env(), capture_output=True, text=True,
                          timeout=timeout)


class _Running:
    """An `ffbench` process whose stderr is read line by line as it comes (to signal it at a known point)."""

    def __init__(self, cwd: Path, *args: str) -> None:
        self.proc = subprocess.Popen([sys.executable, "-m", "ffbench", *map(str, args)], cwd=cwd, env=_env(), stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True, start_new_session=True)
        self.err: list[str] = []
        self._reader = threading.Thread(target=lambda: self.err.extend(iter(self.proc.stderr.readline, "")), daemon=True)
        self._reader.start()

    def wait_for(self, needle: str, timeout: float = 120.0) -> None:
        t0 = time.monotonic()
        while not any(needle in line for line in self.err):
            if self.proc.poll() is not None or time.monotonic() - t0 > timeout:
                self.proc.kill()
                pytest.fail(f"no line with {needle!r} before the signal (exit {self.proc.returncode}):\n{''.join(self.err)[-3000:]}")
            time.sleep(0.05)

    def wait_cpu(self, seconds: float, timeout: float = 120.0) -> None:
        """Until the process has spent `seconds` of CPU time (past its imports, inside its runs)."""
        t0 = time.monotonic()
        p = psutil.Process(self.proc.pid)
        while p.cpu_times().user < seconds:
            if self.proc.poll() is not None or time.monotonic() - t0 > timeout:
                self.proc.kill()
                pytest.fail(f"ended or stalled before the signal (exit {self.proc.returncode}):\n{''.join(self.err)[-3000:]}")
            time.sleep(0.05)

    def signal(self, signum: int, group: bool) -> tuple[int, str, str]:
        (os.killpg if group else os.kill)(self.proc.pid, signum)
        try:
            out = self.proc.stdout.read()
            self.proc.wait(timeout=60)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
        self._reader.join(timeout=10)
        return self.proc.returncode, out, "".join(self.err)


SIGNALS = [
    pytest.param(signal.SIGTERM, False, 143, id="SIGTERM (CI timeout)"),
    pytest.param(signal.SIGINT, True, 130, id="SIGINT-group (Ctrl-C)"),
]


# -- ffbench check --------------------------------------------------------------------------------


@pytest.mark.parametrize("signum, group, code", SIGNALS)
def test_a_signal_during_check_is_no_pass(tmp_path, signum, group, code):
    first = _scenario(tmp_path, "short-one")
    long = _scenario(tmp_path, "long-one", duration=600.0)
    run = _Running(tmp_path, "check", first, long)
    run.wait_for("short-one")  # the first scenario is checked; the long one is running
    time.sleep(1.0)
    rc, out, err = run.signal(signum, group)
    assert rc == code, (out, err)
    assert "pass" not in out and "passed" not in out, f"an interrupted check reports a pass:\n{out}"
    assert "INTERRUPTED: long-one at t = " in out and "no verdict" in out, out
    assert ("terminated" if code == 143 else "interrupted") in err and "Traceback" not in err, err


def test_a_law_that_raises_keyboard_interrupt_is_an_interrupt_not_a_pass(tmp_path):
    path = _scenario(tmp_path, "stops-itself", law="interrupt")
    proc = _ffbench(tmp_path, "check", path)
    assert proc.returncode == 130, (proc.stdout, proc.stderr)
    assert "passed" not in proc.stdout and "pass " not in proc.stdout, proc.stdout
    assert "INTERRUPTED: stops-itself at t = 0.5 s of 12 s" in proc.stdout, proc.stdout


@pytest.mark.parametrize("what, call", [("exit", "sys.exit()"), ("exit0", "sys.exit(0)"), ("hard_exit0", "os._exit(0)")])
def test_a_law_that_calls_sys_exit_fails_check_and_run(tmp_path, what, call):
    path = _scenario(tmp_path, "exits", law=what)
    for command in (("check", path), ("run", path, "--no-rrd")):
        proc = _ffbench(tmp_path, *command)
        assert proc.returncode == 1, (command, proc.stdout, proc.stderr)
        assert "passed" not in proc.stdout, proc.stdout
        assert f"exits.toml: controller.law: tick 500 (t = 0.5 s): called {call}" in proc.stderr, proc.stderr
        assert "Traceback" not in proc.stderr


EXITS_BEFORE_THE_RUN = textwrap.dedent("""\
    import os
    import sys


    def ff(at, plant, how="exit"):
        sys.exit(3) if how == "exit" else os._exit(0)


    class Law:
        def __init__(self):
            sys.exit()
    """)


@pytest.mark.parametrize("key, table, call", [
    ("feedforward.function", '[feedforward]\nmode = "function"\nfunction = "user.py:ff"\n', "sys.exit(3)"),
    ("feedforward.function", '[feedforward]\nmode = "function"\nfunction = "user.py:ff"\nparams = { how = "hard" }\n', "os._exit(0)"),
    ("controller.law", '[controller]\nlaw = "user.py:Law"\n', "sys.exit()"),
])
def test_user_code_that_calls_sys_exit_before_the_run_names_its_file_and_key(tmp_path, key, table, call):
    """sys.exit() in a feedforward function (called once, before the run) or a law's constructor: the scenario's file,
    the key and the call in one line, exit 1, as for a law that exits during the run."""
    (tmp_path / "user.py").write_text(EXITS_BEFORE_THE_RUN)
    path = tmp_path / "exits.toml"
    path.write_text("duration = 1.0\n[trajectory]\norder = 2\ndistance = 0.05\nmax_velocity = 0.2\nmax_acceleration = 1.0\n"
                    "[expect]\nmax_abs_error = 1.0\n" + table)
    for command in (("check", path), ("run", path, "--no-rrd")):
        proc = _ffbench(tmp_path, *command)
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode == 1 and len(lines) == 1, (command, proc.stdout, proc.stderr)
        assert lines[0].startswith(f"ffbench: error: {path}: {key}: ") and lines[0].endswith(f"called {call}"), lines[0]
        assert "passed" not in proc.stdout, proc.stdout


def test_a_law_that_calls_sys_exit_in_the_python_api_is_reported_as_its_failure(tmp_path):
    from ffbench.sim.usercode import guard_prepared

    path = _scenario(tmp_path, "exits", law="exit")
    with pytest.raises(ffbench.UserCodeError, match=r"tick 500 \(t = 0\.5 s\): called sys\.exit\(\)") as info:
        ffbench.run(guard_prepared(ffbench.prepare(ffbench.load(path))))
    assert info.value.result.trace.t[-1] == pytest.approx(0.499, abs=1e-12), "the run up to the law's failure is kept"


def test_check_prints_a_line_per_scenario_as_it_finishes(tmp_path):
    paths = [_scenario(tmp_path, "one"), _scenario(tmp_path, "two")]
    proc = _ffbench(tmp_path, "check", *paths)
    assert proc.returncode == 0, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.startswith("[")]
    assert len(lines) == 2 and lines[0].startswith("[1/2] one: within its bounds (") and lines[1].startswith("[2/2] two: "), proc.stderr
    assert "2 passed, 0 failed" in proc.stdout


# -- the pytest plugin --------------------------------------------------------------------------------


def test_the_plugin_fails_a_test_whose_law_interrupts_the_run(pytester: pytest.Pytester) -> None:
    _scenario(pytester.path, "stops-itself", law="interrupt")
    result = pytester.runpytest_subprocess("-p", "ffbench.pytest_plugin", "--ffbench")
    result.assert_outcomes(failed=1)
    result.stdout.fnmatch_lines(["*stops-itself*interrupted at t = 0.5 s of 12 s: the run did not finish*"])


def test_the_plugin_fails_a_test_whose_law_calls_sys_exit(pytester: pytest.Pytester) -> None:
    _scenario(pytester.path, "exits", law="exit")
    result = pytester.runpytest_subprocess("-p", "ffbench.pytest_plugin", "--ffbench")
    result.assert_outcomes(failed=1)
    result.stdout.fnmatch_lines(["*exits.toml: controller.law: tick 500 (t = 0.5 s): called sys.exit()*"])


def test_ctrl_c_during_a_plugin_test_is_no_pass(tmp_path):
    _scenario(tmp_path, "long-one", duration=600.0)
    proc = subprocess.Popen([sys.executable, "-m", "pytest", "-p", "ffbench.pytest_plugin", "--ffbench", "-p", "no:cacheprovider", "long-one.toml"],
                            cwd=tmp_path, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    p = psutil.Process(proc.pid)
    t0 = time.monotonic()
    while p.cpu_times().user < 4.0 and proc.poll() is None and time.monotonic() - t0 < 120:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGINT)
    out = proc.communicate(timeout=60)[0]
    assert proc.returncode != 0, out
    assert " passed" not in out and "1 failed" in out, out
    assert "interrupted at t = " in out, out


# -- sweeps, tune, learn ---------------------------------------------------------------------------


def test_sigterm_during_a_sweep_in_one_process_tabulates_no_cut_sample(tmp_path):
    path = _scenario(tmp_path, "swept", duration=100.0)
    out = tmp_path / "out"
    run = _Running(tmp_path, "sweep", path, "--grid", "controller.kp=38,39,40,41,42", "--workers", "1", "--worst", "0", "--out", out,
                   "--no-progress")
    t0 = time.monotonic()
    table = out / "samples.csv"
    while not (table.exists() and len(table.read_text().splitlines()) >= 2):  # the first sample finished
        if run.proc.poll() is not None or time.monotonic() - t0 > 120:
            pytest.fail("".join(run.err))
        time.sleep(0.05)
    time.sleep(1.0)  # inside the second sample
    rc, stdout, err = run.signal(signal.SIGTERM, False)
    assert rc == 143, (stdout, err)
    from ffbench import sweeps

    rows = sweeps.read_table(table)
    assert 1 <= len(rows) < 5, rows
    assert "finished samples kept" in err and f"{len(rows)} finished samples" in err, err
    # every row kept is a whole run: its metrics are those of the full 100 s run of that sample
    for r in rows:
        s = ffbench.load(path, [f"controller.kp={r['controller.kp']!r}"])
        assert r["max_abs_error"] == ffbench.run(s).metrics["max_abs_error"]


def test_sigterm_during_tune_exits_143_with_no_gains(tmp_path):
    run = _Running(tmp_path, "tune", "notes-friction-no-ff", "--set", "trajectory.pause=100", "--set", "duration=200", "--runs", "3")
    run.wait_cpu(4.0)
    rc, out, err = run.signal(signal.SIGTERM, False)
    assert rc == 143, (out, err)
    assert "[feedforward]" not in out and "to paste" not in out and "reliable" not in out, out
    assert "terminated" in err and "Traceback" not in err, err


@pytest.mark.parametrize("signum, group, code", SIGNALS)
def test_a_signal_during_learn_exits_with_no_gains_and_nothing_written(tmp_path, signum, group, code):
    run = _Running(tmp_path, "learn", "notes-friction-no-ff", "--set", "duration=100", "--trials", "3", "--json", "l.json",
                   "--write", "fitted.toml", "--no-rrd")
    run.wait_cpu(4.0)
    rc, out, err = run.signal(signum, group)
    assert rc == code, (out, err)
    assert "kfa =" not in out and "fitted" not in out, out
    assert not (tmp_path / "l.json").exists() and not (tmp_path / "fitted.toml").exists()
    assert "Traceback" not in err, err


# -- not a number --------------------------------------------------------------------------------


def test_a_metric_that_is_not_a_number_fails_its_bound_and_is_not_ok(tmp_path):
    from ffbench.results import checks
    from ffbench import cli, pytest_plugin

    result = ffbench.run(ffbench.load(_scenario(tmp_path, "nan-metric")))
    assert all(r.passed for r in checks.check(result)), "the run itself is within its bound"
    nan = dataclasses.replace(result, metrics={**result.metrics, "max_abs_error": math.nan})
    rows = checks.check(nan)
    bad = [r for r in rows if r.metric == "max_abs_error"]
    assert len(bad) == 1 and not bad[0].passed and bad[0].not_a_number
    assert "FAIL: not a number" in cli.check_table(rows)
    text = cli.summary(nan)
    assert ": ok" not in text and "NOT A NUMBER: max_abs_error" in text and " pass" not in text, text
    assert "max_abs_error is not a number" in pytest_plugin._headline(rows)
    assert not checks.within(math.nan, 1.0) and checks.within(1.0, 1.0) and not checks.within(None, 1.0)
