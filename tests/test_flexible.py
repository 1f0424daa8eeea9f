"""Flexible plant, delay and sampling: model inverses, ZPETC, shapers and modes against closed forms."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
from scipy import signal

import ffbench
from ffbench.plan import inverse, setpoint, shaper
from ffbench.plant import linear
from ffbench import plant
from ffbench.results.metrics import compute
from ffbench.results.trace import Trace
from reference import SCENARIOS, sliding_mass, two_mass, zoh


def metrics(name: str, *overrides: str) -> dict:
    return ffbench.run(ffbench.load(SCENARIOS / f"{name}.toml", list(overrides))).metrics


# -- the continuous inverse ------------------------------------------------------------------


def test_model_inverse_equals_the_closed_form_for_an_undamped_spring():
    """c = 0: F = (mA + mB) r'' + (mA mB / k) r'''' and xA* = r + mB r'' / k (BACKGROUND.md section 3)."""
    ma, mb, k = 1.2, 0.4, 20.0
    s = ffbench.from_dict(
        {
            "duration": 6.0,
            "plant": {"model": "two_mass", "mass_a": ma, "mass_b": mb, "stiffness": k, "damping": 0.0, "viscous": 0.0, "coulomb": 0.0},
            "trajectory": {"order": 4, "distance": 0.5, "max_velocity": 0.5, "max_acceleration": 1.0, "max_jerk": 4.0, "max_snap": 40.0, "start": 0.3},
            "feedforward": {"mode": "model", "target": "b"},
        }
    )
    tr = ffbench.run(s).trace
    a, snap = tr["setpoint_acceleration"], tr["setpoint_snap"]
    np.testing.assert_allclose(tr["force_feedforward"], (ma + mb) * a + ma * mb / k * snap, atol=1e-9, err_msg="force")
    np.testing.assert_allclose(tr["reference"], tr["setpoint"] + mb * a / k, atol=1e-12, err_msg="motor-side reference")
    # The same feedforward from hand-set gains.
    gains = s.replace(feedforward=s.feedforward.__class__(kfa=ma + mb, kfs=ma * mb / k))
    np.testing.assert_allclose(ffbench.run(gains).trace["force_feedforward"], tr["force_feedforward"], atol=1e-9)


def test_load_side_inverse_cuts_the_load_error_100x():
    acc = metrics("flex-order4-acc-ff")["max_abs_error_b"]
    model = metrics("flex-order4-model")["max_abs_error_b"]
    assert acc / model > 100, f"acceleration feedforward {acc:.3g}, full inverse {model:.3g}"


def test_model_error_scales_the_design_parameters():
    true = plant.build(ffbench.from_dict({"duration": 1.0, "plant": {"model": "two_mass"}})).params
    p = inverse.model_parameters(true, 0.1)
    assert p["mass_a"] == pytest.approx(1.1) and p["stiffness"] == pytest.approx(16.5)
    p = inverse.model_parameters(true, {"mass_b": -0.2})
    assert p["mass_b"] == pytest.approx(0.4) and p["mass_a"] == 1.0
    errors = [metrics(f"handbook-two-mass-k20-model-error{e}")["rms_error_b"] for e in (5, 10, 15, 20)]
    assert errors == sorted(errors), f"the load's error grows with the model error: {errors}"


# -- the sampled inverse and ZPETC ------------------------------------------------------------


def test_sampled_inverse_on_the_handbook_delay_case_is_100x_better():
    cont = metrics("handbook-delay-k1-ff")["max_abs_error"]
    samp = metrics("handbook-delay-k1-sampled")["max_abs_error"]
    assert 0.1 < cont < 0.25, f"continuous inverse with look-ahead: {cont:.3g} (the handbook: roughly 0.18)"
    assert cont / samp > 100, f"continuous {cont:.3g}, sampled {samp:.3g}"
    assert metrics("handbook-delay-k1-hold")["max_abs_error"] < cont


def test_exact_sampled_inverse_tracks_the_exact_model_at_every_tick():
    """Without unacceptable zeros, the exact ZOH model driven by the designed force sits on the setpoint.

    With kp = 0 the applied force is the feedforward alone (no feedback reacting to MuJoCo's own
    integration error, which is what makes the real loop differ by about 1e-4).
    """
    s = ffbench.load(SCENARIOS / "handbook-delay-k3-sampled.toml", ["controller.kp=0"])
    tr = ffbench.run(s).trace
    np.testing.assert_allclose(tr["position"], tr["setpoint"], atol=2e-4, err_msg="MuJoCo, open loop")
    Phi, Gam = zoh(*sliding_mass(1.0, 0.5), 0.1)
    x, X = np.zeros(2), []
    for f in tr["force"]:
        X.append(x[0])
        x = Phi @ x + Gam[:, 0] * f
    np.testing.assert_allclose(np.array(X), tr["setpoint"], atol=1e-10, err_msg="the exact model's position at the ticks")


def test_zpetc_is_zero_phase_with_the_closed_form_gain():
    """y / r = Bu(z) Bu(1/z) / Bu(1)^2 for the two-mass load (sampling zero at about -3.8): real, DC gain 1."""
    A, B = two_mass(1.0, 0.5, 15.0, 0.3, 0.0)
    T = 0.01
    C = np.array([[0, 0, 1.0, 0]])
    Phi, Gam, *_ = signal.cont2discrete((A, B, C, np.zeros((1, 1))), T, method="zoh")
    num, den = signal.ss2tf(Phi, Gam, C, np.zeros((1, 1)))
    z = inverse.zpetc_design(num[0], den, 0, 0.01)
    assert len(z.unacceptable) == 1 and z.unacceptable[0].real < -3
    assert z.preview == z.d + 1
    n = 4000
    w = 2 * math.pi * 0.7 * T  # rad per sample
    k = np.arange(n + z.preview)
    r = np.sin(w * k) * (1 - np.exp(-k / 200.0)) ** 4  # a smooth start from rest
    u = z.feedforward(r)
    _, y, _ = signal.dlsim((Phi, Gam, C, np.zeros((1, 1)), T), u)
    y = y[:, 0]
    bu_at_w = np.sum(z.bu * np.exp(-1j * w * np.arange(len(z.bu))))  # Bu(z^-1) at z = e^{jw}
    gain = abs(bu_at_w) ** 2 / np.sum(z.bu) ** 2
    late = slice(3000, n)
    np.testing.assert_allclose(y[late], gain * r[late], atol=2e-6, err_msg="zero phase, gain |Bu|^2 / Bu(1)^2")


# -- shapers ------------------------------------------------------------------------------------


# The shapers' definitions and defining properties: tests/test_shapers.py.


def test_residual_vibration_formula_against_a_simulated_oscillator():
    """The shaper's vibration formula vs a damped oscillator hit by the impulses (scipy).

    After the last impulse both responses are e^(-zeta w t) (a sin(wd t) + b cos(wd t)); the
    ratio of their amplitudes hypot(a, b) is the residual vibration, by Singer & Seering's
    definition relative to one unit impulse at the time of the last impulse.
    """
    f, zeta = 1.3, 0.05
    w = 2 * math.pi * f
    wd = w * math.sqrt(1 - zeta**2)
    imp = shaper.impulses("zv", f * 1.15, zeta)  # deliberately off, so something remains
    t = np.linspace(0, 20, 200001)
    _, h = signal.impulse(signal.lti([w**2], [1, 2 * zeta * w, w**2]), T=t)
    y = sum(a * np.interp(t - ti, t, h, left=0.0) for a, ti in zip(imp.amplitudes, imp.times))
    after = t > imp.times[-1] + 0.5
    basis = np.column_stack([np.exp(-zeta * w * t[after]) * np.sin(wd * t[after]), np.exp(-zeta * w * t[after]) * np.cos(wd * t[after])])
    amplitude = lambda x: math.hypot(*np.linalg.lstsq(basis, x[after], rcond=None)[0])  # noqa: E731
    single = np.interp(t - imp.times[-1], t, h, left=0.0)
    assert amplitude(y) / amplitude(single) == pytest.approx(shaper.residual_vibration(imp, f, zeta), rel=1e-3)


def test_shaping_the_two_mass_load():
    none = metrics("shaping-none")["residual_vibration"]
    zv = metrics("shaping-zv")["residual_vibration"]
    assert none / zv > 20, f"ZV at the default frequency: {none:.3g} -> {zv:.3g}"
    for off in ("off20", "off-20"):
        zv_off = metrics(f"shaping-zv-{off}")["residual_vibration"]
        assert zv_off > 0.15 * none, f"ZV {off}: {zv_off:.3g} of {none:.3g}"
        for robust in ("zvd", "ei"):
            v = metrics(f"shaping-{robust}-{off}")["residual_vibration"]
            assert v < 0.5 * zv_off, f"{robust} {off}: {v:.3g} vs ZV {zv_off:.3g}"
    # Tuned to the free-free plant mode instead of the closed loop's, ZV loses most of its effect.
    assert metrics("shaping-zv-plant-mode")["residual_vibration"] > 0.15 * none
    # On the MuJoCo plant, at the closed loop's mode: ei and 3hump_ei leave their 5 % by design (their hump is at the
    # mode), the zero-vibration shapers far less. 3hump_ei keeps within about 5 % over +-48 % of frequency error, ei
    # over +-20 %: tuned 20 % low (the mode 1.25 times the design), ei leaves more than 5.5 %, 3hump_ei less.
    for kind in ("ei", "3hump-ei"):
        assert 0.045 < metrics(f"shaping-{kind}")["residual_vibration"] / none < 0.055, kind
    for kind in ("zv", "zvd", "mzv", "2hump-ei"):
        assert metrics(f"shaping-{kind}")["residual_vibration"] < 0.002 * none, kind
    for off in ("0.685889", "1.028834"):  # -20 %, +20 %
        three = metrics("shaping-3hump-ei", f"shaper.frequency={off}", "shaper.damping=0.061041")["residual_vibration"]
        assert three < 0.055 * none, f"3hump_ei at {off} Hz: {three:.3g} of {none:.3g}"
    assert metrics("shaping-ei-off-20")["residual_vibration"] > 0.055 * none


def test_shaped_setpoint_is_the_convolution():
    base = setpoint.point_to_point(ffbench.scenario.Trajectory(order=2, distance=0.5, max_velocity=0.5, max_acceleration=2.0, start=0.5))
    imp = shaper.impulses("zvd", 0.8, 0.05)
    sh = shaper.Shaped(base, imp)
    t = np.linspace(0, 6, 6001)
    expect = sum(a * base.sample(t - ti).velocity for a, ti in zip(imp.amplitudes, imp.times))
    np.testing.assert_allclose(sh.sample(t).velocity, expect, atol=1e-15)
    assert sh.end == pytest.approx(base.end + imp.times[-1])


# -- modes -------------------------------------------------------------------------------------


def test_plant_modes_from_mujoco_match_the_closed_form():
    s = ffbench.load(SCENARIOS / "handbook-two-mass-k20.toml")
    modes = linear.plant_modes(plant.build(s))
    osc = [m for m in modes if m.oscillatory]
    ma, mb, k, c = 1.0, 0.5, 15.0, 0.3
    wn = math.sqrt(k * (ma + mb) / (ma * mb))
    assert osc[0].frequency == pytest.approx(wn / (2 * math.pi), rel=1e-3)
    assert osc[0].damping == pytest.approx(c / (2 * math.sqrt(k * ma * mb / (ma + mb))), rel=1e-2)


@pytest.mark.parametrize("K, radius", [(1, None), (3, None), (7, 1.02)])
def test_closed_loop_poles_of_the_handbook_delay_case(K, radius):
    s = ffbench.load(SCENARIOS / f"handbook-delay-k{K}.toml")
    cl = linear.closed_loop_modes(plant.build(s), s)
    rho = max(abs(m.z) for m in cl)
    # Independent: the exact ZOH loop with one tick of delay.
    Phi, Gam = zoh(*sliding_mass(1.0, 0.5), 0.1)
    M = np.zeros((3, 3))
    M[:2, :2], M[:2, 2], M[2, 0] = Phi, Gam[:, 0], -K
    assert rho == pytest.approx(max(abs(np.linalg.eigvals(M))), abs=2e-3)
    assert (rho > 1) == (radius is not None)
    if radius:
        assert rho == pytest.approx(radius, abs=0.01)


def test_closed_loop_with_integral_and_pd_matches_exact_discretisation():
    s = ffbench.from_dict({"duration": 1.0, "plant": {"mass": 2.0, "viscous": 0.3}, "controller": {"rate": 200.0, "kp": 300.0, "kv": 20.0, "ki": 500.0, "delay": 0.01}})
    cl = sorted(abs(m.z) for m in linear.closed_loop_modes(plant.build(s), s))
    Phi, Gam = zoh(*sliding_mass(2.0, 0.3), 1 / 200.0)
    kidt = 500.0 / 200.0
    # State (x, v, u1, u2, I): u_k = -(kp + kidt) x - kv v + kidt I_(k-1); applied u_(k-2).
    M = np.zeros((5, 5))
    M[:2, :2], M[:2, 3] = Phi, Gam[:, 0]
    M[2, 0], M[2, 1], M[2, 4] = -(300.0 + kidt), -20.0, kidt
    M[3, 2] = 1.0
    M[4, 0], M[4, 4] = -1.0, 1.0
    np.testing.assert_allclose(cl, sorted(abs(np.linalg.eigvals(M))), atol=1e-3)


def test_modes_cli():
    proc = subprocess.run([sys.executable, "-m", "ffbench", "modes", SCENARIOS / "handbook-delay-k7.toml"], capture_output=True, text=True)
    assert proc.returncode == 0 and "UNSTABLE: largest discrete pole magnitude 1.02" in proc.stdout
    proc = subprocess.run([sys.executable, "-m", "ffbench", "modes", SCENARIOS / "handbook-delay-k7.toml", "--set", "controller.kp=3"], capture_output=True, text=True)
    assert proc.returncode == 0 and "\nstable: largest discrete pole magnitude 0.99" in proc.stdout


def test_a_real_plant_pole_is_reported_as_real_with_its_time_constant():
    """A sliding mass with viscous friction: m x'' + b x' = F has poles 0 and -b/m, time constant m/b."""
    m, b = 2.0, 0.5
    s = ffbench.from_dict({"duration": 1.0, "plant": {"model": "sliding_mass", "mass": m, "viscous": b, "coulomb": 0.0}})
    rigid, friction = linear.plant_modes(plant.build(s))
    assert rigid.real and rigid.s == 0 and rigid.time_constant == math.inf
    assert friction.real and not friction.oscillatory and not friction.nyquist
    assert friction.s.real == pytest.approx(-b / m, rel=1e-6) and friction.time_constant == pytest.approx(m / b, rel=1e-6)


def test_a_negative_real_pole_of_the_sampled_loop_is_at_the_nyquist_frequency():
    """Mass 1 without friction, kp = 0, kv = 15 at 10 Hz.

    The exact ZOH loop is [[1, T - kv T^2 / 2], [0, 1 - kv T]]: poles 1 and 1 - kv T = -0.5, which
    alternates in sign every tick (5 Hz, the Nyquist frequency) and halves per tick: time constant
    T / ln 2, damping ratio ln 2 / |ln 2 - i pi|.
    """
    rate, kv = 10.0, 15.0
    s = ffbench.from_dict({"duration": 1.0, "plant": {"model": "sliding_mass", "mass": 1.0, "viscous": 0.0, "coulomb": 0.0},
                           "controller": {"rate": rate, "kp": 0.0, "kv": kv}})
    cl = linear.closed_loop_modes(plant.build(s), s)
    (nyq,) = [md for md in cl if md.nyquist]
    assert nyq.z.real == pytest.approx(1 - kv / rate, abs=1e-9)
    assert nyq.frequency == rate / 2 and not nyq.real
    assert nyq.time_constant == pytest.approx(1 / (rate * math.log(2)), rel=1e-9)
    assert nyq.damping == pytest.approx(math.log(2) / math.hypot(math.log(2), math.pi), rel=1e-9)
    (one,) = [md for md in cl if not md.nyquist]
    assert one.real and one.z == pytest.approx(1.0, abs=1e-9) and one.time_constant == math.inf
    assert linear.least_damped_oscillatory(cl) is None, "a Nyquist pole is no mode to shape for"


def test_modes_cli_reports_real_and_nyquist_poles(tmp_path):
    """handbook-delay-k7: plant mass 1, viscous 0.5 (time constant 2 s); at 10 Hz the loop has a pole z < 0."""
    out = tmp_path / "modes.json"
    proc = subprocess.run([sys.executable, "-m", "ffbench", "modes", SCENARIOS / "handbook-delay-k7.toml", "--json", out], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert "real, time constant 2 s" in proc.stdout and "real, at s = 0" in proc.stdout and "damping 1" not in proc.stdout
    (row,) = [line for line in proc.stdout.splitlines() if "Nyquist" in line]
    assert row.split()[-2:] == ["5", f"{math.log(1 / 0.0322542) / math.hypot(math.log(0.0322542), math.pi):.4g}"], row
    data = json.loads(out.read_text())
    real = data["plant_modes"][1]
    assert real["real"] is True and real["time_constant"] == pytest.approx(2.0, rel=1e-6) and real["s"][0] == pytest.approx(-0.5, rel=1e-6)
    assert set(real) >= {"frequency", "damping", "s", "real", "time_constant"}
    (nyq,) = [m for m in data["closed_loop"] if m["nyquist"]]
    assert nyq["frequency"] == 5.0 and nyq["real"] is False and set(nyq) >= {"z", "abs_z", "damping", "s", "time_constant"}


# -- vibration metrics on a hand-made trace ----------------------------------------------------


def test_vibration_metrics_definitions():
    t = np.arange(0, 10, 0.01)
    phase = np.where((t >= 1) & (t < 3), 1.0, 0.0)
    sp = np.clip((t - 1) / 2, 0, 1)
    x = sp.copy()
    after = t >= 3
    x[after] = 1 + 0.01 * np.exp(-(t[after] - 3)) * np.cos(2 * math.pi * (t[after] - 3))
    n = len(t)
    cols = {name: np.zeros(n) for name in ("setpoint_velocity", "velocity", "force_feedback", "force_feedforward", "force")}
    tr = Trace({"t": t, "setpoint": sp, "position": x, "error": sp - x, "phase": phase, **cols}, rate=100.0)
    m = compute(tr, settle_band=1e-3)
    assert m["move_time"] == pytest.approx(2.0, abs=0.011)
    assert m["residual_vibration"] == pytest.approx(np.ptp(x[after]))
    # |x - 1| <= 0.01 e^-(t-3) |cos| stays below 1e-3 after the last crossing before t = 3 + ln(10).
    last = t[after][np.abs(x[after] - 1) > 1e-3][-1]
    assert m["settling_time"] == pytest.approx(last + 0.01 - 3.0, abs=1e-9)


def test_bad_feedforward_combinations_are_input_errors():
    with pytest.raises(ffbench.InputError, match="feedforward.kfa: set, but mode = 'model'"):
        ffbench.from_dict({"duration": 1.0, "feedforward": {"mode": "model", "kfa": 1.0}})
    with pytest.raises(ffbench.InputError, match="feedforward.lookahead"):
        ffbench.from_dict({"duration": 1.0, "feedforward": {"mode": "sampled", "lookahead": 0.1}})
    with pytest.raises(ffbench.InputError, match="did you mean 'stiffness'"):
        ffbench.from_dict({"duration": 1.0, "feedforward": {"mode": "model", "model_error": {"stifness": 0.1}}})
