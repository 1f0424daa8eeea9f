"""ffbench frf: measured frequency responses and margins against the exact discrete model and python-control.

The references are built here from the plant's equations (tests/reference.py's
exact zero-order-hold discretisation), not from ffbench's own model code.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import textwrap

import numpy as np
import pytest

import ffbench
from reference import SCENARIOS, sliding_mass, two_mass, zoh

DEMO = SCENARIOS / "frf-pd-delay.toml"
COULOMB = SCENARIOS / "frf-pd-delay-coulomb.toml"
KP, KV, RATE, DELAY = 4000.0, 80.0, 1000.0, 2  # the demo's loop (frf-pd-delay.toml)


def cli(*args, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ffbench", *map(str, args)], capture_output=True, text=True, timeout=300, cwd=cwd)


def exact_plant(f: np.ndarray, A: np.ndarray, B: np.ndarray, row: np.ndarray, delay: int, rate: float = RATE) -> np.ndarray:
    """row (zI - Phi)^-1 Gamma z^-delay at z = e^(j 2 pi f / rate), Phi and Gamma the exact ZOH of (A, B)."""
    Phi, Gam = zoh(A, B, 1.0 / rate)
    z = np.exp(2j * np.pi * f / rate)
    return np.array([row @ np.linalg.solve(zk * np.eye(len(Phi)) - Phi, Gam[:, 0]) for zk in z]) * z ** (-delay)


def exact_open_loop(f: np.ndarray, delay: int = DELAY) -> np.ndarray:
    """The PD's loop gain at the plant input, L = [kp kv] (zI - Phi)^-1 Gamma z^-delay (the velocity is the joint's)."""
    A, B = sliding_mass(1.0, 0.0)
    return exact_plant(f, A, B, np.array([KP, KV]), delay)


def wrapped(deg: np.ndarray) -> np.ndarray:
    return np.remainder(deg + 180.0, 360.0) - 180.0


@pytest.fixture(scope="module")
def demo():
    return ffbench.frf(ffbench.load(DEMO))


def test_measured_plant_within_half_a_db_and_3_degrees_of_the_exact_sampled_plant(demo):
    fr = demo.frf
    f = fr.frequency_hz
    assert demo.excitation.duration == pytest.approx(20.0), "the default measurement is 20 s simulated"
    A, B = sliding_mass(1.0, 0.0)
    exact = exact_plant(f, A, B, np.array([1.0, 0.0]), DELAY)
    ratio = fr.responses["plant"] / exact
    band = (f >= 0.5) & (f <= 100) & (fr.coherence > 0.99)
    assert band.sum() == ((f >= 0.5) & (f <= 100)).sum() > 150, "a frictionless loop is linear: coherence 1 on every line"
    db, deg = 20 * np.log10(np.abs(ratio[band])), np.degrees(np.angle(ratio[band]))
    assert np.max(np.abs(db)) < 0.5 and np.max(np.abs(deg)) < 3.0, (np.max(np.abs(db)), np.max(np.abs(deg)))
    # Noise-free, linear, periodic and leak-free: in fact the sampled plant to rounding.
    np.testing.assert_allclose(ratio, 1.0, atol=1e-8, err_msg="measured plant vs exact ZOH with the delay")
    # And the model beside it, built by ffbench, is that exact plant too.
    np.testing.assert_allclose(fr.model["plant"] / exact, 1.0, atol=1e-10, err_msg="ffbench's model vs the exact ZOH")


def test_sensitivities_and_open_loop_against_the_exact_loop(demo):
    fr = demo.frf
    f = fr.frequency_hz
    L = exact_open_loop(f)
    S = 1.0 / (1.0 + L)
    A, B = sliding_mass(1.0, 0.0)
    P = exact_plant(f, A, B, np.array([1.0, 0.0]), DELAY)
    for name, ref in (("sensitivity", S), ("complementary", L * S), ("process_sensitivity", P * S), ("open_loop", L)):
        np.testing.assert_allclose(fr.responses[name] / ref, 1.0, atol=1e-7, err_msg=f"measured {name} vs exact")
        np.testing.assert_allclose(fr.model[name] / ref, 1.0, atol=1e-9, err_msg=f"model {name} vs exact")


def _python_control_margins(delay: int = DELAY):
    control = pytest.importorskip("control")
    A, B = sliding_mass(1.0, 0.0)
    Phi, Gam = zoh(A, B, 1.0 / RATE)
    dt = 1.0 / RATE
    L = control.ss(Phi, Gam, np.array([[KP, KV]]), 0.0, dt) * control.tf([1.0], [1.0] + [0.0] * delay, dt)
    return control, L


def test_margins_agree_with_python_control_on_the_exact_discrete_open_loop(demo):
    control, L = _python_control_margins()
    gm, pm, wcg, wcp = control.margin(L)  # the default method (polynomial roots on the unit circle)
    gm_f, pm_f, sm_f, wcg_f, wcp_f, _ = control.stability_margins(L, method="frd")  # the same margins, read off the response
    ref = {"gain_margin_db": 20 * math.log10(gm), "phase_margin_deg": pm, "bandwidth_hz": wcp / (2 * math.pi),
           "phase_crossover_hz": wcg / (2 * math.pi), "modulus_margin": sm_f}
    exact = demo.model_margins
    measured = demo.margins
    # python-control's polynomial solution of |L| = 1 is a little off here (badly conditioned numerator): at its
    # crossover the exact |L| is 1.0013, at ours 1 to rounding; its frd method agrees with ours to 1e-6 below.
    assert abs(exact_open_loop(np.array([wcp / (2 * math.pi)]))[0]) == pytest.approx(1.0013, abs=2e-4)
    assert abs(exact_open_loop(np.array([exact.bandwidth_hz]))[0]) == pytest.approx(1.0, abs=1e-9)
    for key, value in ref.items():
        assert getattr(exact, key) == pytest.approx(value, rel=2e-3), key
        assert getattr(measured, key) == pytest.approx(value, rel=0.02), f"measured {key} within 2 % of python-control's"
    frd = {"gain_margin_db": 20 * math.log10(gm_f), "phase_margin_deg": pm_f, "modulus_margin": sm_f, "bandwidth_hz": wcp_f / (2 * math.pi),
           "phase_crossover_hz": wcg_f / (2 * math.pi)}
    for key, value in frd.items():
        assert getattr(exact, key) == pytest.approx(value, rel=1e-6), f"model {key} vs python-control (frd)"
        assert getattr(measured, key) == pytest.approx(value, rel=2e-3), f"measured {key} vs python-control (frd)"
    # The numbers the demo scenario's description states.
    assert (round(measured.bandwidth_hz, 1), round(measured.phase_margin_deg), round(measured.gain_margin_db)) == (14.5, 48, 17)


def test_a_delay_shifts_the_phase_by_exactly_360_f_d_over_rate():
    opts = dict(period=1.0, periods=2, realisations=1, band=(1.0, 200.0))
    base = ffbench.frf(ffbench.load(DEMO, ["controller.delay=0.0"]), **opts)
    for ticks in (2, 5):
        late = ffbench.frf(ffbench.load(DEMO, [f"controller.delay={ticks / RATE}"]), **opts)
        f = late.frf.frequency_hz
        np.testing.assert_array_equal(f, base.frf.frequency_hz)
        shift = np.degrees(np.angle(late.frf.responses["plant"] / base.frf.responses["plant"]))
        np.testing.assert_allclose(wrapped(shift - (-360.0 * f * ticks / RATE)), 0.0, atol=1e-6,
                                   err_msg=f"{ticks} ticks of delay: the plant's phase shifts by -360 f d / rate")
        np.testing.assert_allclose(np.abs(late.frf.responses["plant"] / base.frf.responses["plant"]), 1.0, atol=1e-9)


def test_coherence_drops_with_coulomb_friction_at_small_amplitude():
    s = ffbench.load(COULOMB)
    small, large = ffbench.frf(s, amplitude=2.0), ffbench.frf(s, amplitude=50.0)
    clean = ffbench.frf(ffbench.load(DEMO), amplitude=2.0)
    f = small.frf.frequency_hz
    band = (f >= 0.5) & (f <= 100)
    med = lambda m: float(np.median(m.frf.coherence[band]))  # noqa: E731
    assert med(clean) > 1 - 1e-9, "no friction: linear, coherence 1"
    assert med(small) < 0.95, f"2 N rms against 2 N of friction: median coherence {med(small):.3f}"
    assert med(large) > 0.99 and med(large) > med(small)
    # The amplitude dependence: the plant measured at 2 N is far below the linear model; at 50 N close to it.
    dev = lambda m: float(np.median(np.abs(20 * np.log10(np.abs(m.frf.responses["plant"][band] / m.frf.model["plant"][band])))))  # noqa: E731
    assert dev(small) > 3.0 and dev(large) < 0.5, (dev(small), dev(large))
    assert small.margins.bandwidth_hz < 0.5 * large.margins.bandwidth_hz


def test_two_mass_plant_from_mujocos_linearisation_matches_the_exact_plant():
    s = ffbench.load(SCENARIOS / "shaping-none.toml")  # two_mass, collocated PD on A, no delay
    m = ffbench.frf(s, period=20.0, periods=2, realisations=1, band=(0.05, 50.0))
    f = m.frf.frequency_hz
    p = s.plant
    A, B = two_mass(p.mass_a, p.mass_b, p.stiffness, p.damping, p.viscous)
    exact_a = exact_plant(f, A, B, np.array([1.0, 0, 0, 0]), 0)
    exact_b = exact_plant(f, A, B, np.array([0, 0, 1.0, 0]), 0)
    assert m.model.source == "MuJoCo linearisation"
    np.testing.assert_allclose(m.frf.model["plant"] / exact_a, 1.0, atol=1e-5, err_msg="MuJoCo's linearisation vs the exact two-mass plant")
    np.testing.assert_allclose(m.frf.responses["plant"] / exact_a, 1.0, atol=1e-5, err_msg="measured two-mass plant vs exact")
    # The load's process sensitivity: B's response to the excitation, exact P_B S.
    L = exact_plant(f, A, B, np.array([400.0, 40.0, 0, 0]), 0)
    np.testing.assert_allclose(m.frf.load / (exact_b / (1 + L)), 1.0, atol=1e-5)


def test_the_excitation_enters_a_users_law_loop_the_same_way(tmp_path):
    (tmp_path / "law.py").write_text(textwrap.dedent("""
        class PD:
            def __init__(self, kp, kv):
                self.kp, self.kv = kp, kv
            def __call__(self, k, r):
                return self.kp * (r.reference - r.position) + self.kv * (r.reference_velocity - r.velocity)
    """))
    text = DEMO.read_text().replace("[controller]", '[controller]\nlaw = "law.py:PD"\nparams = { kp = 4000.0, kv = 80.0 }')
    (tmp_path / "mine.toml").write_text(text)
    opts = dict(period=1.0, periods=2, realisations=1, band=(1.0, 200.0), transient=1)
    mine = ffbench.frf(ffbench.load(tmp_path / "mine.toml"), **opts)
    built_in = ffbench.frf(ffbench.load(DEMO), **opts)
    np.testing.assert_allclose(mine.frf.responses["plant"], built_in.frf.responses["plant"], rtol=1e-9)
    np.testing.assert_allclose(mine.frf.responses["open_loop"], built_in.frf.responses["open_loop"], rtol=1e-9)
    assert mine.model_margins is None and "open_loop" not in mine.frf.model, "a user's law has no model"
    assert mine.margins.phase_margin_deg == pytest.approx(built_in.margins.phase_margin_deg, rel=1e-9)


@pytest.mark.parametrize("kind", ["noise", "sweep"])
def test_noise_and_sweep_excitations_measure_the_same_plant(kind):
    m = ffbench.frf(ffbench.load(DEMO), kind=kind, amplitude=5.0)
    f = m.frf.frequency_hz
    A, B = sliding_mass(1.0, 0.0)
    exact = exact_plant(f, A, B, np.array([1.0, 0.0]), DELAY)
    band = (f >= 1.0) & (f <= 100) & (m.frf.coherence > 0.99)
    assert band.sum() > 50
    ratio = m.frf.responses["plant"][band] / exact[band]
    assert np.max(np.abs(20 * np.log10(np.abs(ratio)))) < 0.5 and np.max(np.abs(np.degrees(np.angle(ratio)))) < 3.0
    assert m.margins.phase_margin_deg == pytest.approx(m.model_margins.phase_margin_deg, rel=0.02)


def test_cli_table_json_plot_and_trace(tmp_path):
    out, png, trace = tmp_path / "frf.json", tmp_path / "frf.png", tmp_path / "frf.csv"
    proc = cli("frf", DEMO, "--json", out, "--plot", png, "--trace", trace)
    assert proc.returncode == 0, proc.stderr
    assert "phase_margin_deg" in proc.stdout and "bandwidth_hz" in proc.stdout and "coherence" in proc.stdout
    data = json.loads(out.read_text())
    frf = data["frf"]
    n = len(frf["frequency_hz"])
    assert n == 500 and len(frf["coherence"]) == n
    for name in ("plant", "sensitivity", "process_sensitivity", "complementary", "open_loop"):
        for part in (frf[name], frf["model"][name]):
            assert len(part["magnitude_db"]) == n and len(part["phase_deg"]) == n, name
    assert frf["plant"]["phase_deg"][0] == pytest.approx(-180.0, abs=1.0), "a double integrator's phase starts at -180, not +180"
    for key in ("gain_margin_db", "phase_margin_deg", "modulus_margin", "bandwidth_hz"):
        assert data["margins"][key] == pytest.approx(data["model_margins"][key], rel=1e-3), key
    assert png.stat().st_size > 20_000
    header = trace.read_text().splitlines()[0].split(",")
    assert "force_excitation" in header and "force_command" in header
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")], "no temporary files left"


@pytest.mark.parametrize("flags, needle", [
    (["--band", "1,600"], "beyond the Nyquist frequency"),
    (["--amplitude", "0"], "--amplitude"),
    (["--periods", "1"], "too few periods"),
    (["--period", "0.0005"], "whole number of control ticks"),
    (["--band", "abc"], "LOW,HIGH"),
    (["--band", "0.01,0.02"], "no line of the period"),
    (["--excitation", "chirp"], "invalid choice"),
    (["--plot", "x.pdf"], "PNG"),
    (["--seed", "-1"], "--seed: -1: must be a whole number >= 0"),
    (["--period", "1e9"], "more than half of what is available"),
    (["--realisations", "1000000000"], "1000000000 realisations"),
    (["--period", "0.004"], "--period: 0.004: too short"),
])
def test_bad_options_get_one_line_and_exit_2(flags, needle, tmp_path):
    proc = cli("frf", DEMO, *flags, cwd=tmp_path)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("ffbench: error:") and needle in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr and not list(tmp_path.iterdir())


def test_the_recording_has_the_excitation(tmp_path):
    from rrd import scalars

    rrd = tmp_path / "frf.rrd"
    trace = tmp_path / "frf.csv"
    proc = cli("frf", DEMO, "--period", "1", "--periods", "2", "--realisations", "1", "--rrd", rrd, "--trace", trace)
    assert proc.returncode == 0, proc.stderr
    got = scalars(rrd)
    t, v = got["signals/force/excitation"]
    data = np.genfromtxt(trace, delimiter=",", names=True)
    np.testing.assert_array_equal(v, data["force_excitation"])
    np.testing.assert_allclose(t, data["t"], atol=1e-9)
    # The excitation enters the command before the delay line: force_command = feedback + excitation at rest,
    # and the applied force is that command DELAY ticks later.
    np.testing.assert_allclose(data["force_command"], data["force_feedback"] + data["force_excitation"], atol=1e-12)
    np.testing.assert_array_equal(data["force"][DELAY:], data["force_command"][:-DELAY])


def test_progress_reports_the_simulated_time_up_to_the_whole_measurement():
    from ffbench.analysis import frequency

    seen = []
    m = frequency.measure(ffbench.load(DEMO), frequency.Options(period=0.5, periods=2, realisations=1), lambda done, total: seen.append((done, total)))
    assert seen and all(b >= a for (a, _), (b, _) in zip(seen, seen[1:])), "simulated time only grows"
    assert seen[-1] == (pytest.approx(m.scenario.duration, abs=1e-9), pytest.approx(m.scenario.duration)), seen[-1]
