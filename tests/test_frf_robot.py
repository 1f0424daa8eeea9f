"""``ffbench frf`` on plants of several channels: one experiment per channel, its loop with the others closed, the N x N plant matrix.

Checked on an XY stage (two sliding masses: each joint's FRF is the one-joint frf of its axis, the coupling nil) and on
the SCARA (frictionless: the measured loops against the loop composed here from MuJoCo's one-period matrices; with its
friction: a caveat per joint).
"""

from __future__ import annotations

import json
import math
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import brentq

import ffbench
from ffbench.analysis import frequency
from ffbench.plant import linear
from ffbench.sim import runner

from reference import SCENARIOS
from test_engine import AXES, XY

ROOT = Path(__file__).resolve().parent.parent
SCARA = SCENARIOS / "scara-pd.toml"
KP, KV, DELAY = [400.0, 100.0], [40.0, 10.0], [0.002, 0.001]


def cli(*args, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ffbench", *map(str, args)], capture_output=True, text=True, timeout=600, cwd=cwd)


def _xy(tmp_path: Path):
    path = tmp_path / "xy.xml"
    path.write_text(XY)
    return ffbench.from_dict({"name": "xy", "duration": 1.0, "plant": {"model": str(path)}, "trajectory": {"target": [0.1, 0.1]},
                              "controller": {"kp": KP, "kv": KV, "delay": DELAY}})


def test_each_joint_of_an_xy_stage_is_the_one_joint_frf_of_its_axis_and_nothing_couples(tmp_path):
    # The transient is given: by default it follows from the whole loop's slowest pole, here y's, where x alone's is faster.
    o = frequency.Options(period=1.0, periods=2, realisations=2, transient=2)
    ms = frequency.measure_all(_xy(tmp_path), o)
    assert ms.joints == ("x", "y") and [m.joint for m in ms.channels] == ["x", "y"]
    for j in range(2):
        one = ffbench.from_dict({"name": "axis", "duration": 1.0, "plant": {"model": "sliding_mass", **AXES[j]},
                                 "controller": {"kp": KP[j], "kv": KV[j], "delay": DELAY[j]}})
        single = frequency.measure(one, o)
        m = ms.channels[j]
        np.testing.assert_array_equal(m.frf.frequency_hz, single.frf.frequency_hz)
        for name in frequency.RESPONSES:
            a, b = m.frf.responses[name], single.frf.responses[name]
            assert np.max(np.abs(a - b)) <= 1e-9 * np.max(np.abs(b)), name
            # The model: MuJoCo's linearisation of the XY stage with the other loop closed, against the exact ZOH of the
            # one-joint plant (the physics is RK4, exact to rounding on a linear plant).
            a, b = m.frf.model[name], single.frf.model[name]
            assert np.max(np.abs(a - b)) <= 1e-9 * np.max(np.abs(b)), f"model {name}"
        np.testing.assert_allclose(m.frf.coherence, single.frf.coherence, rtol=1e-12, atol=1e-12)
        for key, value in single.margins.to_json().items():
            assert getattr(m.margins, key) == pytest.approx(value, rel=1e-9), key
            assert getattr(m.model_margins, key) == pytest.approx(getattr(single.model_margins, key), rel=1e-6), f"model {key}"
        # The plant matrix's diagonal is the one-joint plant too.
        P = ms.coupling.plant[:, j, j]
        assert np.max(np.abs(P - single.frf.responses["plant"])) <= 1e-9 * np.max(np.abs(single.frf.responses["plant"]))
    # x's excitation does not move y, nor y's x: the coupling is nil, measured and in the model.
    off = ~np.eye(2, dtype=bool)
    assert np.all(ms.coupling.peak[off] == 0.0) and np.all(ms.coupling.model_peak[off] <= 1e-12)
    assert np.all(ms.coupling.process_sensitivity[:, off] == 0.0)


def _frictionless_scara(tmp_path: Path):
    d = tmp_path / "scara"
    shutil.copytree(ROOT / "models" / "scara", d)
    xml = d / "scara.xml"
    text, n = re.subn(r'frictionloss="[^"]*"', 'frictionloss="0"', xml.read_text())
    assert n == 3
    xml.write_text(text)
    return runner.load(SCARA, [f"plant.model={xml}"])


def _decentralised_loops(s, f: np.ndarray) -> np.ndarray:
    """Each joint's loop L_j at lines f (columns), the others closed, composed here: L = K G from MuJoCo's one-period
    matrices, then the Schur complement L_jj - L_jr (I + L_rr)^-1 L_rj (the loop broken at input j)."""
    from ffbench import plant as plant_mod

    plant = plant_mod.build(s)
    phi, gam = linear.tick_matrices(plant, s.steps_per_tick)
    c, nv, N = s.controller, plant.model.nv, plant.n
    kp, kv, ki = (np.broadcast_to(np.asarray(getattr(c, k), dtype=float), (N,)) for k in ("kp", "kv", "ki"))
    delay = np.broadcast_to(np.round(np.asarray(c.delay, dtype=float) * c.rate), (N,))
    z = np.exp(2j * math.pi * f / c.rate)
    out = np.zeros((len(f), N), dtype=complex)
    for q, zq in enumerate(z):
        X = np.linalg.solve(zq * np.eye(len(phi)) - phi, gam[:, list(plant.actuators)])  # state response to each input
        pos, vel = X[list(plant.qpos), :], X[[nv + d for d in plant.dof], :]
        K = (kp + ki / c.rate / (1 - 1 / zq))[:, None]
        L = (K * pos + kv[:, None] * vel) * zq ** (-delay)[None, :]
        for j in range(N):
            r = [i for i in range(N) if i != j]
            out[q, j] = L[j, j] - L[j, r] @ np.linalg.solve(np.eye(N - 1) + L[np.ix_(r, r)], L[r, j])
    return out


def test_the_scaras_loops_against_the_loops_composed_from_mujocos_matrices(tmp_path):
    s = _frictionless_scara(tmp_path)
    ms = frequency.measure_all(s, frequency.Options(period=2.0, periods=2, realisations=2))
    f = ms.channels[0].frf.frequency_hz
    ref = _decentralised_loops(s, f)
    for j, m in enumerate(ms.channels):
        fr = m.frf
        assert m.linear, [c.message for c in m.caveats]
        np.testing.assert_allclose(fr.model["open_loop"], ref[:, j], rtol=1e-9)
        # Measured against the model within what the coherence allows (its H1 scatter), or 1e-5: the SCARA is not
        # linear (the measured 1 N m moves it off the pose it is linearised at; MuJoCo's finite differences).
        rel = np.abs(fr.responses["open_loop"] / ref[:, j] - 1)
        allowed = np.maximum(1e-5, 3 * np.sqrt((1 - fr.coherence) / fr.coherence))
        assert np.all(rel <= allowed), f"{m.joint}: {rel.max():.3g}"
        # The bandwidth and phase margin, solved on the loop composed here: the model's exactly, the measured between its lines.
        loop = lambda q, j=j: abs(_decentralised_loops(s, np.array([q]))[0, j]) - 1.0  # noqa: E731
        fc = brentq(loop, f[0], f[-1], xtol=1e-12)
        pm = math.degrees(np.angle(_decentralised_loops(s, np.array([fc]))[0, j])) + 180.0
        assert m.model_margins.bandwidth_hz == pytest.approx(fc, rel=1e-7)
        assert m.model_margins.phase_margin_deg == pytest.approx(pm, abs=1e-5)
        assert m.margins.bandwidth_hz == pytest.approx(fc, rel=2e-3)
        assert m.margins.phase_margin_deg == pytest.approx(pm, abs=0.1)
    # The plant matrix: the measured coupling of the arms against the model's (the quill stays apart).
    cp = ms.coupling
    np.testing.assert_allclose(cp.peak[:2, :2], cp.model_peak[:2, :2], rtol=1e-5)
    assert cp.model_peak[1, 0] > 1 and cp.peak[2, :2].max() < 1e-5 and cp.peak[:2, 2].max() < 1e-5


def test_the_scaras_friction_is_a_caveat_on_every_joint_with_its_own_level():
    ms = frequency.measure_all(ffbench.load(SCARA), frequency.Options(period=1.0, periods=2, realisations=2))
    assert not ms.linear
    for m, level, unit in zip(ms.channels, ("2 N m", "1 N m", "5 N"), ("N m", "N m", "N")):
        fr = next(c for c in m.caveats if c.cause == "friction")
        assert f"Coulomb friction of {level} against an excitation of 1 {unit} rms" in fr.message
        assert fr.suggested_amplitude > 1
    from ffbench.cli import _suggested_amplitudes

    picks = [next(c.suggested_amplitude for c in m.caveats if c.cause == "friction") for m in ms.channels]
    assert _suggested_amplitudes(ms).endswith("--amplitude " + ",".join(f"{q:g}" for q in picks))


def test_cli_on_the_scara_table_json_figure_traces_and_per_joint_amplitudes(tmp_path):
    proc = cli("frf", SCARA, "--period", "1", "--periods", "2", "--realisations", "1", "--amplitude", "100,30,200",
               "--json", tmp_path / "frf.json", "--plot", tmp_path / "frf.png", "--trace", tmp_path / "frf.csv", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    for joint in ("shoulder", "elbow", "quill"):
        assert f"joint {joint}'s loop, excited there, the others closed" in proc.stdout
        assert (tmp_path / f"frf_{joint}.csv").is_file()
    assert "== coupling" in proc.stdout
    data = json.loads((tmp_path / "frf.json").read_text())
    assert data["joints"] == ["shoulder", "elbow", "quill"]
    for joint, amplitude in zip(data["joints"], (100, 30, 200)):
        for key in ("frf", "margins", "model_margins", "linear", "caveats"):
            assert f"{key}_{joint}" in data, key
        assert data["excitation"][f"amplitude_{joint}"] == amplitude
        assert set(data[f"frf_{joint}"]) >= {"frequency_hz", "coherence", "plant", "open_loop", "model"}
    assert len(data["coupling"]["peak_ratio"]) == 6 and data["coupling"]["peak_ratio"]["elbow_from_shoulder"] > 1
    assert set(data["coupling"]["plant"]["elbow_from_shoulder"]) >= {"magnitude_db", "coherence", "model", "process_sensitivity", "sensitivity"}
    assert (tmp_path / "frf.png").stat().st_size > 10_000
    trace = np.genfromtxt(tmp_path / "frf_elbow.csv", delimiter=",", names=True)
    assert np.sqrt(np.mean(trace["force_excitation_elbow"] ** 2)) == pytest.approx(30, rel=1e-9)
    assert np.all(trace["force_excitation_shoulder"] == 0)


@pytest.mark.parametrize("flags, needle", [
    (["--amplitude", "1,2"], "2 amplitudes for 3 joints (shoulder, elbow, quill)"),
    (["--amplitude", "1,x,2"], "--amplitude: 1,x,2: expected an RMS force"),
    (["--amplitude", "1,-1,2"], "--amplitude: -1: the excitation's RMS force must be finite and > 0"),
])
def test_bad_flags_on_the_scara_one_line_exit_2(flags, needle, tmp_path):
    proc = cli("frf", SCARA, *flags, "--json", tmp_path / "x.json", cwd=tmp_path)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("ffbench: error:") and needle in lines[0], proc.stderr
    assert not list(tmp_path.iterdir())


# -- ffbench shaper on a robot: a mode per joint, one shaper.kind ------------------------------------------------------------


def test_shaper_on_the_scara_fits_each_joints_mode_and_writes_a_shaper_per_joint(tmp_path):
    s = _frictionless_scara(tmp_path)
    xml = s.plant.model
    out, write = tmp_path / "sel.json", tmp_path / "shaped.toml"
    proc = cli("shaper", SCARA, "--set", f"plant.model={xml}", "--set", "controller.kv=[20,6,60]", "--json", out, "--write", write, cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    data = json.loads(out.read_text())
    low = s.replace(controller=s.controller.__class__(**{**s.controller.__dict__, "kv": [20.0, 6.0, 60.0]}))
    from ffbench import plant as plant_mod

    plant = plant_mod.build(low)
    fitted = []
    for j, joint in enumerate(("shoulder", "elbow", "quill")):
        assert f"joint {joint}: mode" in proc.stdout.replace("scara-pd, joint", "joint")
        mode = data[f"mode_{joint}"]
        # The mode fitted to joint j's measured load response is the closed loop's least damped one its joint sees.
        seen = linear.least_damped_seen_at(plant, low, j)
        assert mode["frequency"] == pytest.approx(seen.frequency, rel=1e-6) and mode["damping"] == pytest.approx(seen.damping, abs=1e-6)
        assert data[f"recommended_{joint}"] == "zvd" and data[f"linear_{joint}"]
        fitted.append(mode)
    assert data["recommended"] == "zvd" and data["joint"] in ("shoulder", "elbow") and data["without"] == []
    assert "one shaper.kind for every joint" in proc.stdout
    shaped = ffbench.load(write)
    assert shaped.shaper.kind == "zvd"
    np.testing.assert_allclose(shaped.shaper.frequency, [m["frequency"] for m in fitted], rtol=1e-8)
    assert not ffbench.run(shaped).diverged


def test_shaper_on_the_scara_without_a_lightly_damped_mode_says_so_in_one_line(tmp_path):
    # Its PD loops damp every mode (damping above 0.6 on every joint, `ffbench modes`): nothing to shape.
    xml = _frictionless_scara(tmp_path).plant.model
    proc = cli("shaper", SCARA, "--set", f"plant.model={xml}", "--period", "2", cwd=tmp_path)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "no lightly damped oscillatory mode" in lines[0] and "shoulder, elbow, quill" in lines[0], proc.stderr


def test_shaper_on_the_scara_with_its_friction_recommends_nothing_and_says_why_per_joint(tmp_path):
    proc = cli("shaper", SCARA, "--set", "controller.kv=[20,6,60]", "--period", "4", cwd=tmp_path)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    for joint in ("shoulder", "elbow", "quill"):
        block = proc.stdout.split(f"joint {joint}: mode")[1].split("== ")[0]
        assert "* not linear (friction)" in block and "no recommendation" in block
    assert "one shaper.kind for every joint" in proc.stdout and ": none;" in proc.stdout


def test_the_recording_has_one_run_per_experiment_with_each_joints_excitation(tmp_path):
    from rrd import scalars

    rrd, trace = tmp_path / "frf.rrd", tmp_path / "frf.csv"
    proc = cli("frf", SCARA, "--period", "1", "--periods", "2", "--realisations", "1", "--rrd", rrd, "--trace", trace, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    got = scalars(rrd)
    for joint in ("shoulder", "elbow", "quill"):
        data = np.genfromtxt(tmp_path / f"frf_{joint}.csv", delimiter=",", names=True)
        t, v = got[f"scara-pd-{joint}/signals/{joint}/force/excitation"]
        np.testing.assert_array_equal(v, data[f"force_excitation_{joint}"])
        assert np.sqrt(np.mean(v**2)) == pytest.approx(1.0, rel=1e-9)
        assert np.all(got[f"scara-pd-{joint}/signals/{'quill' if joint != 'quill' else 'elbow'}/force/excitation"][1] == 0)
