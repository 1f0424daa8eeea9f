"""Progress of the commands that take more than a couple of seconds, as the user sees it (stderr, while running)."""

from __future__ import annotations

import re
import subprocess
import sys


def test_tune_prints_a_line_per_run_as_it_goes(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "ffbench", "tune", "notes-friction-no-ff"], cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.startswith("tune: ")]
    assert lines[0].startswith("tune: PD alone: max error ") and lines[0].endswith(" m")
    for method in ("least squares", "phase procedure"):
        runs = [line for line in lines if line.startswith(f"tune: {method} run ")]
        numbers = [int(re.search(r" run (\d+) ", line).group(1)) for line in runs]
        assert numbers == list(range(1, len(numbers) + 1))
        # The summary's run count is the progress lines' count (the same runs, not an estimate).
        assert re.search(rf"{method}\s+\S+ m, \S+ lower, after {len(numbers)} runs", proc.stdout), proc.stdout
    # The PD-alone line and the first run of each method (all gains zero) measure the same error.
    first = lambda text: float(re.search(r"max error (\S+) m", text).group(1))  # noqa: E731
    assert first(lines[0]) == first(next(line for line in lines if "least squares run 1 " in line))


def _on_a_terminal(args, cwd):
    """Run ffbench with its stderr on a pseudo-terminal (as in a shell): (exit code, stdout, what the terminal got)."""
    import os

    master, slave = os.openpty()
    proc = subprocess.Popen([sys.executable, "-m", "ffbench", *args], stdout=subprocess.PIPE, stderr=slave, cwd=cwd)
    os.close(slave)
    out = proc.stdout.read().decode()
    proc.wait(timeout=600)
    seen = b""
    try:
        while chunk := os.read(master, 65536):
            seen += chunk
    except OSError:  # the terminal closed with the process
        pass
    os.close(master)
    return proc.returncode, out, seen.decode()


def test_a_long_run_shows_its_progress_on_a_terminal_only(tmp_path):
    args = ["run", "notes-pd-order2", "--set", "duration=120", "--no-rrd", "--json", "m.json"]
    code, out, terminal = _on_a_terminal(args, tmp_path)
    assert code == 0, terminal
    shown = re.findall(r"run notes-pd-order2: (\S+) of 120 s simulated, (\d+) %", terminal)
    assert len(shown) >= 2 and float(shown[-1][0]) == 120 and shown[-1][1] == "100", terminal[-300:]
    assert [float(a) for a, _ in shown] == sorted(float(a) for a, _ in shown), "simulated time only grows"
    assert terminal.rstrip().endswith("\x1b[K"), "the line is cleared before the summary"
    piped = subprocess.run([sys.executable, "-m", "ffbench", *args[:-2], "--json", "p.json"], cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert piped.returncode == 0 and "simulated" not in piped.stderr, "no progress into a log or a pipe"
    assert piped.stdout.replace("p.json", "m.json") == out, "the output is the same either way"
    short = _on_a_terminal(["run", "notes-pd-order2", "--no-rrd"], tmp_path)
    assert "simulated" not in short[2], "a run of a few seconds shows none"
