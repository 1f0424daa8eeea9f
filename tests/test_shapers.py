"""Command shapers against their published definitions and their defining properties.

Sources of the expected values (written out here, not taken from ffbench):
- zv, zvd: Singer & Seering, "Preshaping command inputs to reduce system vibration",
  ASME J. Dyn. Sys. Meas. Control 112 (1990).
- mzv: Klipper, klippy/extras/shaper_defs.py (get_mzv_shaper; the generalised form with
  n = 3, t = 0.75 solves to the same impulses), and RepRapFirmware, src/Movement/AxisShaper.cpp
  (which takes it from Klipper): 1 - 1/sqrt(2), (sqrt(2) - 1) K, (1 - 1/sqrt(2)) K^2 at 0, 3/8, 3/4
  of the damped period, K = exp(-0.75 zeta pi / sqrt(1 - zeta^2)).
- ei: Singhose, Seering & Singer, J. Mech. Design 116 (1994): undamped [(1+V)/4, (1-V)/2, (1+V)/4];
  damped, Singhose's curve fits as Klipper's get_ei_shaper evaluates them (Horner form).
- 2hump_ei, 3hump_ei: Singhose, Porter, Tuttle & Singer, "Vibration reduction using multi-hump
  input shapers", ASME J. Dyn. Sys. Meas. Control 119 (1997): undamped closed forms; damped,
  the coefficient tables of Klipper's get_2hump_ei_shaper / get_3hump_ei_shaper (times in
  undamped periods).
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
from scipy.optimize import brentq, minimize_scalar

import ffbench
from ffbench.plant import linear
from ffbench import plant
from ffbench.sim import runner
from ffbench.plan import shaper
from reference import SCENARIOS

SQ2 = math.sqrt(2.0)


def damped(f: float, zeta: float) -> tuple[float, float]:
    """(damped period Td [s], K = exp(-zeta pi / sqrt(1 - zeta^2)))."""
    root = math.sqrt(1 - zeta * zeta)
    return 1 / (f * root), math.exp(-zeta * math.pi / root)


def horner(coefs, x):
    """c0 + c1 x + c2 x^2 + c3 x^3 evaluated from the highest coefficient down (as Klipper does)."""
    out = 0.0
    for c in reversed(coefs):
        out = out * x + c
    return out


def normalised(a):
    a = np.asarray(a, dtype=float)
    return a / a.sum()


# -- the published definitions -----------------------------------------------------------------


@pytest.mark.parametrize("zeta", [0.0, 0.1, 0.3, 0.7])
def test_zv_zvd_mzv_are_the_published_closed_forms(zeta):
    f = 2.5
    td, K = damped(f, zeta)
    zv = shaper.impulses("zv", f, zeta)
    np.testing.assert_allclose(zv.amplitudes, [1 / (1 + K), K / (1 + K)], rtol=1e-14, err_msg="zv")
    np.testing.assert_allclose(zv.times, [0, td / 2], rtol=1e-14, err_msg="zv")
    zvd = shaper.impulses("zvd", f, zeta)
    np.testing.assert_allclose(zvd.amplitudes, np.array([1, 2 * K, K * K]) / (1 + K) ** 2, rtol=1e-14, err_msg="zvd")
    np.testing.assert_allclose(zvd.times, [0, td / 2, td], rtol=1e-14, err_msg="zvd")
    km = math.exp(-0.75 * zeta * math.pi / math.sqrt(1 - zeta * zeta))
    mzv = shaper.impulses("mzv", f, zeta)
    np.testing.assert_allclose(mzv.amplitudes, normalised([1 - 1 / SQ2, (SQ2 - 1) * km, (1 - 1 / SQ2) * km * km]), rtol=1e-14, err_msg="mzv")
    np.testing.assert_allclose(mzv.times, [0, 0.375 * td, 0.75 * td], rtol=1e-14, err_msg="mzv")


def test_mzv_undamped_in_numbers():
    """Klipper's MZV at zeta = 0: 0.2929, 0.4142, 0.2929 (its amplitudes already sum to 1) at 0, 3/8 T, 3/4 T."""
    mzv = shaper.impulses("mzv", 10.0, 0.0)
    np.testing.assert_allclose(mzv.amplitudes, [0.29289322, 0.41421356, 0.29289322], atol=1e-8)
    np.testing.assert_allclose(mzv.times, [0.0, 0.0375, 0.075], atol=1e-15)


@pytest.mark.parametrize("V", [0.02, 0.05, 0.1])
@pytest.mark.parametrize("zeta", [0.0, 0.05, 0.2, 0.4])
def test_ei_is_the_published_definition(zeta, V):
    f = 1.7
    td, _ = damped(f, zeta)
    ei = shaper.impulses("ei", f, zeta, V)
    if zeta == 0:
        np.testing.assert_allclose(ei.amplitudes, [(1 + V) / 4, (1 - V) / 2, (1 + V) / 4], rtol=1e-14)
        np.testing.assert_allclose(ei.times, [0, td / 2, td], rtol=1e-14)
        return
    a1 = horner([0.24968 + 0.24961 * V, 0.80008 + 1.23328 * V, 0.49599 + 3.17316 * V], zeta)
    a3 = horner([0.25149 + 0.21474 * V, -0.83249 + 1.41498 * V, 0.85181 - 4.90094 * V], zeta)
    t2 = horner([0.4999, (0.46159 + 8.57843 * V) * V, (4.26169 - 108.644 * V) * V, (1.75601 + 336.989 * V) * V], zeta)
    np.testing.assert_allclose(ei.amplitudes, [a1, 1 - a1 - a3, a3], rtol=1e-12)
    np.testing.assert_allclose(ei.times, [0, t2 * td, td], rtol=1e-12)


# Klipper's tables, one row per impulse: (t0, t1, t2, t3) in undamped periods, (a0, a1, a2, a3).
TWO_HUMP = (
    [(0, 0, 0, 0), (0.49890, 0.16270, -0.54262, 6.16180), (0.99748, 0.18382, -1.58270, 8.17120), (1.49920, -0.09297, -0.28338, 1.85710)],
    [(0.16054, 0.76699, 2.26560, -1.22750), (0.33911, 0.45081, -2.58080, 1.73650), (0.34089, -0.61533, -0.68765, 0.42261), (0.15997, -0.60246, 1.00280, -0.93145)],
)
THREE_HUMP = (
    [(0, 0, 0, 0), (0.49974, 0.23834, 0.44559, 12.4720), (0.99849, 0.29808, -2.36460, 23.3990), (1.49870, 0.10306, -2.01390, 17.0320), (1.99960, -0.28231, 0.61536, 5.40450)],
    [(0.11275, 0.76632, 3.29160, -1.44380), (0.23698, 0.61164, -2.57850, 4.85220), (0.30008, -0.19062, -2.14560, 0.13744), (0.23775, -0.73297, 0.46885, -2.08650), (0.11244, -0.45439, 0.96382, -1.46000)],
)


def two_hump_undamped(V: float = 0.05):
    X = (V * V * (math.sqrt(1 - V * V) + 1)) ** (1 / 3)
    a1 = (3 * X * X + 2 * X + 3 * V * V) / (16 * X)
    return [a1, 0.5 - a1, 0.5 - a1, a1], [0, 0.5, 1, 1.5]


def three_hump_undamped(V: float = 0.05):
    a1 = (1 + 3 * V + 2 * math.sqrt(2 * V * (V + 1))) / 16
    a2 = (1 - V) / 4
    return [a1, a2, 1 - 2 * (a1 + a2), a2, a1], [0, 0.5, 1, 1.5, 2]


@pytest.mark.parametrize("kind, undamped, table", [("2hump_ei", two_hump_undamped, TWO_HUMP), ("3hump_ei", three_hump_undamped, THREE_HUMP)])
@pytest.mark.parametrize("zeta", [0.0, 0.02, 0.1, 0.2])
def test_multi_hump_ei_is_the_published_definition(kind, undamped, table, zeta):
    f = 3.0
    imp = shaper.impulses(kind, f, zeta)
    if zeta == 0:
        a, t = undamped()
        np.testing.assert_allclose(imp.amplitudes, a, rtol=1e-14)
        np.testing.assert_allclose(imp.times, np.array(t) / f, rtol=1e-14)
        return
    times, amps = table
    np.testing.assert_allclose(imp.amplitudes, normalised([horner(c, zeta) for c in amps]), rtol=1e-12)
    np.testing.assert_allclose(imp.times, [horner(c, zeta) / f for c in times], rtol=1e-12, atol=1e-15)
    # The fits approach the exact undamped solution as zeta -> 0, to within their accuracy.
    a0, _ = undamped()
    np.testing.assert_allclose(shaper.impulses(kind, f, 1e-9).amplitudes, a0, atol=1.5e-3)


def test_every_shaper_is_positive_increasing_and_records_its_mode():
    for kind in shaper.KINDS:
        for zeta in np.linspace(0, min(shaper.MAX_DAMPING[kind], 0.9), 10):
            imp = shaper.impulses(kind, 0.9, float(zeta))
            assert imp.amplitudes.sum() == pytest.approx(1.0, abs=1e-12), (kind, zeta)
            assert np.all(imp.amplitudes > 0) and imp.times[0] == 0 and np.all(np.diff(imp.times) > 0), (kind, zeta)
            assert (imp.kind, imp.frequency, imp.damping) == (kind, 0.9, float(zeta))


# -- the defining properties ---------------------------------------------------------------------


@pytest.mark.parametrize("kind, zeta", [(k, z) for k in ("zv", "zvd", "mzv", "2hump_ei") for z in (0.0, 0.05, 0.2, 0.3, 0.5, 0.9) if z <= shaper.MAX_DAMPING[k]])
def test_zero_residual_vibration_at_the_design_mode(kind, zeta):
    f = 1.3
    v = shaper.residual_vibration(shaper.impulses(kind, f, zeta), f, zeta)
    # Exact for the closed forms; 2hump_ei's damped curve fits leave up to 0.15 % (module docstring).
    assert v < (1.5e-3 if kind == "2hump_ei" and zeta > 0 else 1e-12), f"{kind} zeta={zeta}: {v}"


def slope(kind: str, zeta: float, h: float = 1e-5) -> float:
    """d(residual vibration)/d(frequency ratio) just above the design frequency."""
    imp = shaper.impulses(kind, 1.0, zeta)
    return (shaper.residual_vibration(imp, 1 + h, zeta) - shaper.residual_vibration(imp, 1.0, zeta)) / h


@pytest.mark.parametrize("zeta", [0.0, 0.1, 0.3])
def test_zvd_is_flat_at_the_design_mode_and_zv_is_not(zeta):
    """ZVD adds dV/domega = 0 to ZV's V = 0 (undamped, ZV's slope is pi/2)."""
    assert abs(slope("zvd", zeta)) < 1e-4
    assert slope("zv", zeta) > 0.5
    if zeta == 0:
        assert slope("zv", 0.0) == pytest.approx(math.pi / 2, rel=1e-4)


def test_mzv_second_zero_at_five_thirds():
    """Klipper's MZV places the shaper's zeros at f and (1 + 1/tau) f, tau = 1.5 for n = 3, t = 0.75."""
    imp = shaper.impulses("mzv", 1.0, 0.0)
    assert shaper.residual_vibration(imp, 5 / 3, 0.0) < 1e-12


@pytest.mark.parametrize("V", [0.01, 0.05, 0.2, 0.5])
def test_ei_leaves_its_tolerance_at_its_peak_undamped(V):
    imp = shaper.impulses("ei", 1.0, 0.0, V)
    assert shaper.residual_vibration(imp, 1.0, 0.0) == pytest.approx(V, abs=1e-12)
    peak = minimize_scalar(lambda r: -shaper.residual_vibration(imp, r, 0.0), bounds=(0.85, 1.15), method="bounded", options={"xatol": 1e-10})
    assert peak.x == pytest.approx(1.0, abs=1e-6) and -peak.fun == pytest.approx(V, abs=1e-10)


@pytest.mark.parametrize("zeta", [0.05, 0.1, 0.2, 0.3, 0.4])
def test_damped_ei_leaves_about_its_tolerance(zeta):
    v = shaper.residual_vibration(shaper.impulses("ei", 1.0, zeta), 1.0, zeta)
    # The curve fits' accuracy (module docstring): 4.6-5.1 % at V = 5 % up to zeta = 0.4.
    assert 0.045 < v < 0.052, f"zeta={zeta}: {v}"


def hump(imp: shaper.Impulses, lo: float, hi: float, zeta: float = 0.0) -> tuple[float, float]:
    """(frequency ratio, height) of the largest residual vibration between lo and hi."""
    res = minimize_scalar(lambda r: -shaper.residual_vibration(imp, r, zeta), bounds=(lo, hi), method="bounded", options={"xatol": 1e-10})
    return res.x, -res.fun


def test_hump_heights_of_the_multi_hump_shapers_undamped():
    V = shaper.HUMP_TOLERANCE
    two = shaper.impulses("2hump_ei", 1.0, 0.0)
    assert shaper.residual_vibration(two, 1.0, 0.0) < 1e-12, "2hump_ei: zero at the design frequency"
    for lo, hi in ((0.7, 1.0), (1.0, 1.3)):
        assert hump(two, lo, hi)[1] == pytest.approx(V, abs=1e-9), f"2hump_ei hump in ({lo}, {hi})"
    three = shaper.impulses("3hump_ei", 1.0, 0.0)
    r, h = hump(three, 0.9, 1.1)
    assert r == pytest.approx(1.0, abs=1e-5) and h == pytest.approx(V, abs=1e-12), "3hump_ei: the middle hump, at the design frequency"
    for lo, hi in ((0.55, 0.83), (1.17, 1.45)):
        assert hump(three, lo, hi)[1] == pytest.approx(V, abs=1e-9), f"3hump_ei hump in ({lo}, {hi})"


@pytest.mark.parametrize("kind, zetas, band", [("2hump_ei", (0.05, 0.1, 0.2, 0.3), (0.048, 0.052)), ("3hump_ei", (0.05,), (0.049, 0.052)), ("3hump_ei", (0.1, 0.2), (0.040, 0.057))])
def test_hump_heights_of_the_damped_fits(kind, zetas, band):
    """The damped fits keep their humps near 5 % (their accuracy, as the module docstring states it)."""
    for zeta in zetas:
        imp = shaper.impulses(kind, 1.0, zeta)
        r = np.linspace(0.4, 1.6, 6001)
        v = np.array([shaper.residual_vibration(imp, x, zeta) for x in r])
        peaks = [v[k] for k in range(1, len(v) - 1) if v[k] > v[k - 1] and v[k] >= v[k + 1]]
        assert len(peaks) == (2 if kind == "2hump_ei" else 3), (kind, zeta, peaks)
        assert all(band[0] < p < band[1] for p in peaks), (kind, zeta, peaks)


def robustness_closed_form(kind: str, r: np.ndarray) -> np.ndarray:
    """Undamped |sum A_i exp(i 2 pi r t_i / T)| of each published shaper, symmetric ones folded into cosines."""
    V = 0.05
    if kind == "zv":
        return np.abs(np.cos(np.pi * r / 2))
    if kind == "zvd":
        return np.cos(np.pi * r / 2) ** 2
    if kind == "mzv":
        return np.abs(SQ2 - 1 + (2 - SQ2) * np.cos(0.75 * np.pi * r))
    if kind == "ei":
        return np.abs((1 - V) / 2 + (1 + V) / 2 * np.cos(np.pi * r))
    if kind == "2hump_ei":
        (a1, a2, _, _), _ = two_hump_undamped(V)
        return np.abs(2 * a1 * np.cos(1.5 * np.pi * r) + 2 * a2 * np.cos(0.5 * np.pi * r))
    (a1, a2, a3, _, _), _ = three_hump_undamped(V)
    return np.abs(a3 + 2 * a2 * np.cos(np.pi * r) + 2 * a1 * np.cos(2 * np.pi * r))


@pytest.mark.parametrize("kind", shaper.KINDS)
def test_robustness_curve_against_frequency_error(kind):
    """The vibration left on a mode at r times the design frequency, undamped, against the closed form."""
    f = 0.8
    imp = shaper.impulses(kind, f, 0.0)
    r = np.linspace(0.3, 1.7, 141)
    got = np.array([shaper.residual_vibration(imp, x * f, 0.0) for x in r])
    np.testing.assert_allclose(got, robustness_closed_form(kind, r), atol=1e-12, err_msg=kind)


def insensitivity(kind: str, V: float = 0.05) -> float:
    """Width (in frequency ratio) of the band around the design frequency where at most V remains, undamped.

    The humps that touch V (ei, 2hump_ei, 3hump_ei) count as inside: the threshold is V + 1e-9.
    """
    imp = shaper.impulses(kind, 1.0, 0.0)
    g = lambda r: shaper.residual_vibration(imp, r, 0.0) - V - 1e-9  # noqa: E731

    def edge(step: float) -> float:
        r = 1.0
        while g(r + step) <= 0:
            r += step
        return brentq(g, r, r + step, xtol=1e-13)

    return edge(1e-3) - edge(-1e-3)


def test_insensitivity_grows_with_the_duration():
    """5 % insensitivity, closed forms: zv 2 (1 - 2 acos(0.05)/pi), zvd 2 (1 - 2 acos(sqrt 0.05)/pi), ei 2 (1 - acos((3V-1)/(1+V))/pi)."""
    V = 0.05
    closed = {
        "zv": 2 * (1 - 2 * math.acos(V) / math.pi),
        "zvd": 2 * (1 - 2 * math.acos(math.sqrt(V)) / math.pi),
        "ei": 2 * (1 - math.acos((3 * V - 1) / (1 + V)) / math.pi),
        "mzv": 4 / (3 * math.pi) * (math.acos((-V - (SQ2 - 1)) / (2 - SQ2)) - math.acos((V - (SQ2 - 1)) / (2 - SQ2))),
    }
    widths = {kind: insensitivity(kind) for kind in shaper.KINDS}
    for kind, w in closed.items():
        assert widths[kind] == pytest.approx(w, abs=1e-6), kind
    by_duration = ("zv", "mzv", "zvd", "ei", "2hump_ei", "3hump_ei")
    assert [shaper.impulses(k, 1.0, 0.0).duration for k in by_duration] == pytest.approx([0.5, 0.75, 1.0, 1.0, 1.5, 2.0])
    assert [widths[k] for k in by_duration] == sorted(widths.values()), widths
    # Singhose et al. 1997: the hump shapers widen the band to about 0.72 and 0.96 (measured here 0.7245, 0.9639).
    assert widths["2hump_ei"] == pytest.approx(0.7245, abs=1e-3) and widths["3hump_ei"] == pytest.approx(0.9639, abs=1e-3), widths


# -- refused input ---------------------------------------------------------------------------------


def shaped_scenario(**shaper_keys) -> ffbench.Scenario:
    return ffbench.from_dict({"duration": 1.0, "plant": {"model": "sliding_mass", "mass": 1.0, "viscous": 0.0, "coulomb": 0.0},
                              "controller": {"rate": 100.0}, "shaper": {"kind": "zv", **shaper_keys}})


@pytest.mark.parametrize("key, value, words", [
    ("tolerance", 1.0, "must be in (0, 1)"), ("tolerance", 1.5, "must be in (0, 1)"), ("tolerance", 0.0, "must be in (0, 1)"),
    ("frequency", 1e-4, "must be >= 0.001 Hz"), ("frequency", -3.0, "must be >= 0.001 Hz"), ("frequency", math.inf, "must be finite"),
    ("damping", 1.0, "must be < 1"), ("damping", -0.1, "must be >= 0"),
])
def test_absurd_shaper_keys_are_input_errors(key, value, words):
    with pytest.raises(ffbench.InputError, match=f"shaper.{key}: {words}".replace("(", r"\(").replace(")", r"\)")):
        shaped_scenario(**{key: value})


@pytest.mark.parametrize("keys, where, words", [
    ({"frequency": 50.5, "damping": 0.0}, "shaper.frequency", "above the Nyquist frequency of the control rate, controller.rate / 2 = 50 Hz"),
    ({"kind": "3hump_ei", "frequency": 2.0, "damping": 0.25}, "shaper.damping", "above 0.2, the damping up to which the 3hump_ei curve fits hold"),
    ({"kind": "ei", "frequency": 2.0, "damping": 0.1, "tolerance": 0.2}, "shaper.tolerance", "the damped ei curve fits hold up to 0.1"),
])
def test_shapers_that_cannot_be_built_are_refused_before_the_run(keys, where, words):
    s = shaped_scenario(**keys)
    with pytest.raises(ffbench.InputError, match=f"{where}: .*{words}") as info:
        runner.shaped(s, plant.build(s), ffbench.plan.setpoint.build(s))
    assert "\n" not in str(info.value)


def test_frequency_at_the_nyquist_limit_and_undamped_ei_with_a_large_tolerance_are_accepted():
    for keys in ({"frequency": 50.0, "damping": 0.0}, {"kind": "ei", "frequency": 2.0, "damping": 0.0, "tolerance": 0.5}):
        s = shaped_scenario(**keys)
        _, imp = runner.shaped(s, plant.build(s), ffbench.plan.setpoint.build(s))
        assert imp.frequency == keys["frequency"]


def test_cli_refuses_a_bad_shaper_in_one_line():
    proc = subprocess.run([sys.executable, "-m", "ffbench", "run", SCENARIOS / "shaping-ei.toml", "--set", "shaper.tolerance=1.5", "--no-rrd"],
                          capture_output=True, text=True)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip().count("\n") == 0 and "shaper.tolerance: must be in (0, 1)" in proc.stderr and "Traceback" not in proc.stderr


# -- the impulses in the JSON of a run ---------------------------------------------------------------


def run_json(tmp_path, scenario: str, *overrides: str) -> dict:
    out = tmp_path / "run.json"
    args = [sys.executable, "-m", "ffbench", "run", SCENARIOS / f"{scenario}.toml", "--json", out, "--no-rrd"]
    for o in overrides:
        args += ["--set", o]
    proc = subprocess.run(args, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    return json.loads(out.read_text())  # one scenario: one object


def test_run_json_reports_the_impulses(tmp_path):
    f, zeta = 1.028834, 0.061041
    data = run_json(tmp_path, "shaping-zv-off20")
    td, K = damped(f, zeta)
    sh = data["shaper"]
    assert sh["kind"] == "zv" and sh["frequency"] == f and sh["damping"] == zeta
    np.testing.assert_allclose(sh["amplitudes"], [1 / (1 + K), K / (1 + K)], rtol=1e-12)
    np.testing.assert_allclose(sh["times"], [0, td / 2], rtol=1e-12)
    assert data["metrics"]["shaper_duration"] == pytest.approx(td / 2, rel=1e-12)


def test_run_json_shaper_at_the_default_mode_and_none(tmp_path):
    data = run_json(tmp_path, "shaping-mzv")
    s = ffbench.load(SCENARIOS / "shaping-mzv.toml")
    mode = linear.least_damped_oscillatory(linear.closed_loop_modes(plant.build(s), s))
    sh = data["shaper"]
    assert sh["kind"] == "mzv" and sh["frequency"] == pytest.approx(mode.frequency, rel=1e-12) and sh["damping"] == pytest.approx(mode.damping, rel=1e-12)
    assert sh["times"][-1] == pytest.approx(0.75 / (mode.frequency * math.sqrt(1 - mode.damping**2)), rel=1e-12)
    assert run_json(tmp_path, "shaping-none")["shaper"] is None
