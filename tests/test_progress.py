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
