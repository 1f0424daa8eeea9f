"""ffbench frf and shaper under friction: a measurement that knows when it is not the linear loop's.

References: the exact zero-order-hold loops built here from the plant's equations (tests/reference.py), not
from ffbench's model code; the statistical linearisation of Coulomb friction (Booton 1954, Caughey 1963:
Fc sign(v) ~ b v with b = sqrt(2 / pi) Fc / sigma_v for a Gaussian velocity).
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
from scipy.optimize import brentq

import ffbench
from reference import SCENARIOS, sliding_mass, zoh

COULOMB = SCENARIOS / "frf-pd-delay-coulomb.toml"  # kp 4000, kv 80, 1 kHz, 2 ticks of delay, 1 kg, 2 N of Coulomb friction
NOTES = SCENARIOS / "notes-friction-no-ff.toml"  # kp 40, kv 8, 1 kHz, no delay, 1 kg, 1 N s/m, 0.5 N of Coulomb friction
BANDWIDTH_TOLERANCE = 0.05  # at the suggested amplitude the measured bandwidth is the linear loop's within 5 %


def cli(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ffbench", *map(str, args)], capture_output=True, text=True, timeout=300)


def exact_open_loop(f, kp: float, kv: float, viscous: float, delay: int, rate: float = 1000.0) -> np.ndarray:
    """[kp kv] (zI - Phi)^-1 Gamma z^-delay of the sampled PD loop on m = 1 with `viscous`, at the plant input."""
    Phi, Gam = zoh(*sliding_mass(1.0, viscous), 1.0 / rate)
    z = np.exp(2j * np.pi * np.atleast_1d(f) / rate)
    return np.array([np.array([kp, kv]) @ np.linalg.solve(zk * np.eye(2) - Phi, Gam[:, 0]) for zk in z]) * z ** (-delay)


def exact_bandwidth(kp, kv, viscous, delay) -> float:
    """The first |L| = 1 of the exact loop (|L| falls through 1 once below 100 Hz on these loops)."""
    return brentq(lambda f: abs(exact_open_loop(f, kp, kv, viscous, delay)[0]) - 1.0, 0.01, 100.0, xtol=1e-10)


LOOPS = {COULOMB: (4000.0, 80.0, 0.0, 2, 2.0), NOTES: (40.0, 8.0, 1.0, 0, 1.0)}  # kp, kv, viscous, delay ticks, small amplitude


@pytest.mark.parametrize("path", list(LOOPS), ids=lambda p: p.stem)
def test_a_small_excitation_gets_the_friction_caveat_and_the_suggested_one_measures_the_linear_loop(path):
    kp, kv, viscous, delay, small = LOOPS[path]
    s = ffbench.load(path)
    low = ffbench.frf(s, amplitude=small)
    causes = {c.cause: c for c in low.caveats}
    assert not low.linear and "friction" in causes, [c.message for c in low.caveats]
    suggested = causes["friction"].suggested_amplitude
    assert suggested is not None and suggested > small and f"--amplitude {suggested:g}" in causes["friction"].message
    if path == NOTES:  # the figure says it too
        from ffbench.outputs import plots

        fig = plots.frf_figure(low)
        assert "NOT LINEAR" in fig._suptitle.get_text() and f"--amplitude {suggested:g}" in fig._suptitle.get_text()
        plots.plt.close(fig)
    high = ffbench.frf(s, amplitude=suggested)
    assert high.linear, [c.message for c in high.caveats]
    exact = exact_bandwidth(kp, kv, viscous, delay)
    assert abs(high.margins.bandwidth_hz / exact - 1) < BANDWIDTH_TOLERANCE, (high.margins.bandwidth_hz, exact)
    # At the small amplitude the measured bandwidth is far from the loop's (or missing): what the caveat is for.
    assert low.margins.bandwidth_hz is None or abs(low.margins.bandwidth_hz / exact - 1) > 0.5


def test_the_equivalent_damping_explains_the_measured_open_loop_between_stick_slip_and_linear():
    # notes-friction-no-ff at 20 N rms: the mass slips most of the time, and the friction looks like extra viscous
    # damping. The damping that brings the exact loop closest to the measurement is of the predicted size, a little
    # below it (the velocity of 500 lines is not quite Gaussian; measured here: 0.75 of it), so the suggested
    # amplitude, which rests on the prediction, errs on the safe side; with it the deviation mostly goes.
    from ffbench.analysis import frequency

    m = ffbench.frf(ffbench.load(NOTES), amplitude=20.0)
    f = m.frf.frequency_hz
    b = frequency.equivalent_damping(m.model, frequency.controller_of(m.scenario), f, 20.0, 0.5)
    near = (f > 1.445 / 1.5) & (f < 1.445 * 1.5)
    L = m.frf.responses["open_loop"][near]
    err = lambda viscous: float(np.median(np.abs(L / exact_open_loop(f[near], 40.0, 8.0, viscous, 0) - 1)))  # noqa: E731
    grid = np.linspace(0.0, 3.0 * b, 61)
    best = grid[int(np.argmin([err(1.0 + q) for q in grid]))]
    assert 0.5 * b <= best <= b, (best, b)
    assert err(1.0 + best) < 0.2 * err(1.0), (err(1.0 + best), err(1.0))
    # The Gaussian gain of sign(v) the linearisation rests on, by quadrature: E[|v|] / E[v^2] = sqrt(2 / pi) / sigma.
    v = np.linspace(-8, 8, 200001)
    pdf = np.exp(-v * v / 2) / math.sqrt(2 * math.pi)
    assert abs(np.trapezoid(np.abs(v) * pdf, v) / np.trapezoid(v * v * pdf, v) - frequency.GAUSSIAN_SIGN) < 1e-9


def test_frictionless_loops_get_no_caveat():
    assert ffbench.frf(ffbench.load(SCENARIOS / "frf-pd-delay.toml")).caveats == ()
    assert ffbench.frf(ffbench.load(COULOMB), amplitude=100.0).caveats == ()


def test_saturation_is_named_and_the_suggested_amplitude_clears_it():
    s = ffbench.load(SCENARIOS / "frf-pd-delay.toml", ["controller.force_limit=20"])
    m = ffbench.frf(s, amplitude=10.0)
    sat = [c for c in m.caveats if c.cause == "saturation"]
    assert sat and sat[0].value > 0 and sat[0].suggested_amplitude < 10.0, [c.message for c in m.caveats]
    assert ffbench.frf(s, amplitude=sat[0].suggested_amplitude).caveats == ()
    # Friction that needs more than the limit allows: both are named, and that no amplitude will do.
    m = ffbench.frf(ffbench.load(COULOMB, ["controller.force_limit=5"]), amplitude=2.0)
    causes = {c.cause: c for c in m.caveats}
    assert {"friction", "saturation"} <= set(causes) and causes["saturation"].suggested_amplitude < causes["friction"].suggested_amplitude
    assert "no amplitude measures the linear loop here" in causes["saturation"].message


def test_cli_prints_the_caveat_and_json_has_the_verdict(tmp_path):
    out = tmp_path / "frf.json"
    proc = cli("frf", "frf-pd-delay-coulomb", "--amplitude", 2, "--json", out)
    assert proc.returncode == 0, proc.stderr
    assert "measured*" in proc.stdout and "* not linear (friction): Coulomb friction of 2 N against an excitation of 2 N rms" in proc.stdout
    assert "the measured margins above are not the linear loop's" in proc.stdout
    data = json.loads(out.read_text())
    assert data["linear"] is False
    friction = next(c for c in data["caveats"] if c["cause"] == "friction")
    assert friction["suggested_amplitude"] > 2 and friction["frequency_hz"] > 0
    # The advice to widen the band is gone where the model crosses inside it: the band was never the cause.
    proc = cli("frf", "notes-friction-no-ff")
    assert "widen --band" not in proc.stdout and "* not linear (friction)" in proc.stdout


def test_shaper_refuses_to_recommend_from_a_stick_slip_fit(tmp_path):
    out, written = tmp_path / "sel.json", tmp_path / "shaped.toml"
    proc = cli("shaper", "notes-friction-no-ff", "--json", out, "--write", written)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "no recommendation" in proc.stdout and not written.exists()
    data = json.loads(out.read_text())
    assert data["recommended"] is None and data["linear"] is False
    causes = {c["cause"] for c in data["caveats"]}
    assert {"friction", "mode"} <= causes, causes
    # The model's least damped mode (0.71 by ffbench modes) is named against the fitted one.
    mode = next(c for c in data["caveats"] if c["cause"] == "mode")
    assert "0.711" in mode["message"]
    # At the suggested amplitude the FRF is linear, and a sharp peak fitted to the friction's residue is still refused.
    sel = ffbench.shaper_selection(ffbench.load(NOTES), amplitude=85.0)
    assert sel.recommended is None and [c.cause for c in sel.caveats] == ["mode"], [c.message for c in sel.caveats]


def test_notes_name_the_lines_not_the_band_when_the_model_reads_a_margin_where_there_are_none():
    from ffbench.cli import frf_summary

    # handbook-delay-k3: 10 Hz loop, crossover 0.27 Hz, below the first line (1 / 2 s): a longer period, not a wider band.
    text = frf_summary(ffbench.frf(ffbench.load(SCENARIOS / "handbook-delay-k3.toml")))
    assert "outside the band (0.5-2.5 Hz)" in text and "lengthen --period" in text and "widen --band" not in text, text
    # frf-pd-delay with lines 10 Hz apart: two lines near its 14.5 Hz crossover; with the default 0.5 Hz, many.
    assert "fewer than 3 lines within a factor 1.5" in frf_summary(ffbench.frf(ffbench.load(SCENARIOS / "frf-pd-delay.toml"), period=0.1))
    assert "fewer than 3 lines" not in frf_summary(ffbench.frf(ffbench.load(SCENARIOS / "frf-pd-delay.toml"), periods=2, realisations=1))
