"""The package installs the way users install it: a wheel into a fresh virtual environment.

The wheel must carry the models and the scenarios (package data): a shipped
scenario runs by name from a folder outside the repository, `list` finds
them, and the outputs get the mode the umask gives (not 0600).
"""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
import tomllib
import zipfile

import pytest

from reference import ROOT



@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """A fresh venv with the project's wheel (and its dependencies) installed; returns its bin folder."""
    tmp = tmp_path_factory.mktemp("wheel")
    dist = tmp / "dist"
    build = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(dist), str(ROOT)],
                           capture_output=True, text=True, timeout=600)
    assert build.returncode == 0, build.stderr[-2000:]
    (wheel,) = dist.glob("ffbench-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert "ffbench/models/sliding_mass/sliding_mass.xml" in names and "ffbench/models/two_mass/two_mass.xml" in names
    assert "ffbench/scenarios/notes-pd-order2.toml" in names
    venv = tmp / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
    pip = subprocess.run([str(venv / "bin" / "python"), "-m", "pip", "install", "-q", "--no-compile", str(wheel)],
                         capture_output=True, text=True, timeout=900)
    assert pip.returncode == 0, pip.stderr[-2000:]
    return venv / "bin"


def test_wheel_runs_a_shipped_scenario_by_name_outside_the_repository(installed, tmp_path):
    work = tmp_path / "elsewhere"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH",)}
    run = subprocess.run([str(installed / "ffbench"), "run", "notes-pd-order2", "--json", "out.json"],
                         cwd=work, capture_output=True, text=True, timeout=300, env=env, umask=0o022)
    assert run.returncode == 0, run.stderr
    data = json.loads((work / "out.json").read_text())
    # The setpoint's constant-acceleration phase: the PD error settles to m a / kp = 1.25e-3 (BACKGROUND, section 1).
    assert 1.25e-3 < data["metrics"]["max_abs_error"] < 3e-3
    assert (work / "runs" / "notes-pd-order2.rrd").stat().st_size > 10_000, "the default recording"
    for f in (work / "out.json", work / "runs" / "notes-pd-order2.rrd"):
        assert stat.S_IMODE(f.stat().st_mode) == 0o644, f"{f.name} has mode {oct(f.stat().st_mode)}: the umask gives 0644"
    assert not [p for p in work.rglob(".*")], "no temporary files left"
    # The package runs from site-packages, not from this checkout.
    where = subprocess.run([str(installed / "python"), "-c", "import ffbench; print(ffbench.__file__)"],
                           cwd=work, capture_output=True, text=True, env=env)
    assert str(ROOT) not in where.stdout and "site-packages" in where.stdout


def test_wheel_lists_the_shipped_scenarios_and_knows_its_version(installed, tmp_path):
    listing = subprocess.run([str(installed / "ffbench"), "list"], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert listing.returncode == 0, listing.stderr
    shipped = sorted(p.stem for p in (ROOT / "scenarios").glob("*.toml"))
    for name in shipped:
        assert name in listing.stdout, f"{name} missing from ffbench list of the installed package"
    version = subprocess.run([str(installed / "ffbench"), "--version"], capture_output=True, text=True, timeout=60)
    expected = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    assert version.stdout.strip() == f"ffbench {expected}"
