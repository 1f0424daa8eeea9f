"""ffbench shaper: the mode found in the measured FRF, every shaper scored, and a recommendation that works in a run."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

import ffbench
from ffbench.analysis import selection
from ffbench.plan import shaper
from reference import SCENARIOS, two_mass, zoh

UNSHAPED = SCENARIOS / "shaping-none.toml"  # the shipped shaping scenario without a shaper


def cli(*args, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ffbench", *map(str, args)], capture_output=True, text=True, timeout=300, cwd=cwd)


def exact_least_damped_mode(s) -> tuple[float, float]:
    """The least damped oscillatory pole of the exact sampled PD loop on the two-mass plant (state feedback on A)."""
    p, c = s.plant, s.controller
    A, B = two_mass(p.mass_a, p.mass_b, p.stiffness, p.damping, p.viscous)
    Phi, Gam = zoh(A, B, 1.0 / c.rate)
    K = np.array([[c.kp, c.kv, 0.0, 0.0]])
    poles = np.log(np.linalg.eigvals(Phi - Gam @ K).astype(complex)) * c.rate
    osc = [q for q in poles if q.imag > 1e-6]
    q = min(osc, key=lambda q: -q.real / abs(q))
    return abs(q) / (2 * math.pi), -q.real / abs(q)


@pytest.fixture(scope="module")
def chosen():
    return ffbench.shaper_selection(ffbench.load(UNSHAPED))


def test_the_mode_fitted_to_the_measured_frf_is_the_exact_closed_loop_mode(chosen):
    f, zeta = exact_least_damped_mode(ffbench.load(UNSHAPED))
    assert (f, zeta) == (pytest.approx(0.857372, rel=1e-5), pytest.approx(0.0610383, rel=1e-4)), "the shaping scenarios' comment: 0.857 Hz"
    assert chosen.mode.source == "frf" and chosen.caveats == (), "a frictionless loop: linear, the fit agrees with the model"
    assert chosen.model_mode.frequency == pytest.approx(f, rel=1e-6) and chosen.on_model_mode < chosen.threshold
    assert chosen.mode.frequency == pytest.approx(f, rel=1e-4) and chosen.mode.damping == pytest.approx(zeta, rel=1e-3)
    from_modes = ffbench.shaper_selection(ffbench.load(UNSHAPED), source="modes").mode
    assert from_modes.frequency == pytest.approx(f, rel=1e-6) and from_modes.damping == pytest.approx(zeta, rel=1e-5)


def test_the_recommendation_on_the_shipped_shaping_scenario_runs_below_the_threshold(chosen, tmp_path):
    assert chosen.recommended is not None
    s = ffbench.load(UNSHAPED)
    unshaped = ffbench.run(s).metrics["residual_vibration"]
    c = chosen.chosen
    shaped = ffbench.run(ffbench.load(UNSHAPED, [f'shaper.kind="{c.kind}"', f"shaper.frequency={chosen.mode.frequency}",
                                                f"shaper.damping={chosen.mode.damping}"]))
    ratio = shaped.metrics["residual_vibration"] / unshaped
    assert ratio < chosen.threshold, f"{c.kind}: residual vibration {ratio:.2%} of the unshaped run's"
    assert shaped.metrics["shaper_duration"] == pytest.approx(c.duration, abs=1e-12)
    # It is the shortest kind that keeps within the threshold over the band; the shorter ones do not.
    for other in chosen.candidates:
        if other.impulses is not None and other.duration < c.duration - 1e-12:
            assert other.worst[chosen.band] > chosen.threshold, other.kind
    # --write gives the same scenario, and its run the same vibration.
    out = tmp_path / "chosen.toml"
    proc = cli("shaper", UNSHAPED, "--write", out, "--json", tmp_path / "sel.json", "--plot", tmp_path / "sel.png")
    assert proc.returncode == 0, proc.stderr
    assert f"recommended: {c.kind}" in proc.stdout
    again = ffbench.run(ffbench.load(out))
    assert again.metrics["residual_vibration"] / unshaped < chosen.threshold
    assert again.scenario.shaper.kind == c.kind and "expect" not in out.read_text()
    data = json.loads((tmp_path / "sel.json").read_text())
    assert data["recommended"] == c.kind and {k["kind"] for k in data["kinds"]} == set(shaper.KINDS)
    zvd = next(k for k in data["kinds"] if k["kind"] == "zvd")
    assert len(zvd["impulses"]["times"]) == 3 and sum(zvd["impulses"]["amplitudes"]) == pytest.approx(1.0)
    assert (tmp_path / "sel.png").stat().st_size > 20_000


def test_scores_against_the_closed_forms_of_undamped_shapers():
    # Undamped: zv leaves |cos(pi r / 2)| of the vibration at r = f / f0, zvd cos^2(pi r / 2) (Singer and Seering).
    sel = selection.select(selection.Mode(2.0, 0.0, "test"), threshold=0.05, band=0.1)
    by = {c.kind: c for c in sel.candidates}
    edge = abs(math.cos(math.pi / 2 * 0.9))
    assert by["zv"].worst[0.1] == pytest.approx(edge, rel=1e-9) and by["zvd"].worst[0.1] == pytest.approx(edge**2, rel=1e-9)
    assert by["zv"].duration == pytest.approx(0.25) and by["zvd"].duration == pytest.approx(0.5) and by["mzv"].duration == pytest.approx(0.375)
    assert by["ei"].worst[0.1] == pytest.approx(0.05, rel=1e-9), "ei leaves its tolerance at the mode, its hump"
    assert sel.recommended == "zvd"  # zv (15.6 %) and mzv fail at +-10 %; zvd and ei last as long, zvd vibrates less
    assert selection.select(selection.Mode(2.0, 0.0, "test"), threshold=0.2, band=0.1).recommended == "zv"


def test_a_mode_beyond_the_fits_leaves_those_kinds_out():
    sel = selection.select(selection.Mode(2.0, 0.35, "test"), threshold=0.05, band=0.1)
    by = {c.kind: c for c in sel.candidates}
    assert by["3hump_ei"].impulses is None and "damping" in by["3hump_ei"].note
    assert by["zvd"].impulses is not None


@pytest.mark.parametrize("flags, needle", [
    (["--threshold", "0"], "--threshold"),
    (["--threshold", "1.5"], "--threshold"),
    (["--frequency-error", "-0.1"], "--frequency-error"),
    (["--band", "0.1,501"], "beyond the Nyquist frequency"),
    (["--periods", "1"], "too few periods"),
    (["--amplitude", "0"], "--amplitude"),
    (["--write", "x.txt"], ".toml"),
    (["--from", "guess"], "invalid choice"),
])
def test_bad_options_get_one_line_and_exit_2(flags, needle, tmp_path):
    proc = cli("shaper", UNSHAPED, *flags, cwd=tmp_path)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("ffbench: error:") and needle in lines[0], proc.stderr
    assert not list(tmp_path.iterdir())


def test_write_never_replaces_the_scenario_it_reads(tmp_path):
    import shutil

    mine = tmp_path / "mine.toml"
    shutil.copy(SCENARIOS / "shaping-none.toml", mine)
    before = mine.read_bytes()
    proc = subprocess.run([sys.executable, "-m", "ffbench", "shaper", str(mine), "--from", "modes", "--write", str(mine)], capture_output=True, text=True)
    assert proc.returncode == 2 and "is the scenario file being read" in proc.stderr and mine.read_bytes() == before


def test_a_well_damped_loop_has_nothing_to_shape_by_either_source():
    # frf-pd-delay's least damped closed-loop mode has damping 0.61: it barely rings, and no shaper is recommended for it.
    proc = subprocess.run([sys.executable, "-m", "ffbench", "shaper", "frf-pd-delay", "--from", "modes"], capture_output=True, text=True)
    assert proc.returncode == 2 and "no lightly damped oscillatory mode (damping ratio below 0.4)" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
