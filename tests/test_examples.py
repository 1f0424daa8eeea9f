"""The examples in examples/: they pass their own bounds, and each shows the physics it claims.

References: the sampled closed loops are built here from the plants' equations
(tests/reference.py: exact zero-order-hold discretisation), the notch against
scipy.signal's bilinear transform, the observer's estimate against its error
recursion, the job file against the closed-form moves it was written from.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import math
import subprocess
import sys

import numpy as np
import pytest

import ffbench
from reference import ROOT, two_mass, zoh

EXAMPLES = ROOT / "examples"


def example_module(name: str):
    spec = importlib.util.spec_from_file_location(f"example_{name}", EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def ffbench_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ffbench", *args], cwd=ROOT, capture_output=True, text=True, timeout=300)


def test_ffbench_check_examples_passes_and_lists_every_example():
    proc = ffbench_cli("check", "examples")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    names = {ffbench.load(f).name for f in EXAMPLES.glob("*.toml")}
    assert len(names) >= 5, names
    rows = [line.split() for line in proc.stdout.splitlines()]
    listed = {r[0] for r in rows if len(r) >= 3 and r[-1] == "pass"}
    assert names <= listed, f"not in the table: {names - listed}\n{proc.stdout}"
    assert f"{len(names)} passed, 0 failed" in proc.stdout, proc.stdout
    readme = (EXAMPLES / "README.md").read_text()
    for f in EXAMPLES.glob("*.toml"):
        assert f.name in readme, f"examples/README.md does not mention {f.name}"


# -- PID + notch ------------------------------------------------------------------------------------


def test_the_notch_is_the_prewarped_bilinear_transform_of_the_continuous_notch():
    from scipy import signal

    notch = example_module("pid_notch")
    f0, rate = 12.33, 1000.0
    w0 = 2 * math.pi * f0
    for width, depth in ((0.3, 0.0), (0.5, 0.1), (0.7, 1.0)):
        b, a = notch.notch_coefficients(f0, width, depth, rate)
        # scipy's bilinear maps s = 2 fs (z - 1)/(z + 1); prewarping at w0 is fs = w0 / (2 tan(w0 T / 2)).
        fs = w0 / (2 * math.tan(w0 / (2 * rate)))
        bs, as_ = signal.bilinear([1, 2 * depth * width * w0, w0**2], [1, 2 * width * w0, w0**2], fs=fs)
        np.testing.assert_allclose(b, bs / as_[0], rtol=1e-12, err_msg=f"width {width}, depth {depth}")
        np.testing.assert_allclose(a, as_ / as_[0], rtol=1e-12, err_msg=f"width {width}, depth {depth}")
        _, h = signal.freqz(b, a, worN=[0.0, f0, 400.0], fs=rate)
        np.testing.assert_allclose(np.abs(h), [1.0, depth, abs(h[2])], atol=1e-12, err_msg="gain 1 at DC, depth at f0")


def closed_loop_ring(b, a, kp=60.0, kv=8.0, ki=100.0, rate=1000.0):
    """Frequency [Hz] and damping of the sampled loop's mode near the 12.3 Hz resonance: plant (pid_plain.toml), PID on
    B's position and velocity, the biquad (b, a) on its output. State: xa, va, xb, vb, I_(k-1), and the biquad's two."""
    T = 1.0 / rate
    Phi, Gam = zoh(*two_mass(1.0, 0.5, 2000.0, 2.0, 0.0), T)
    U = np.zeros(7)  # u_k = -kp xb - kv vb + ki (I_(k-1) - T xb)   (r = 0)
    U[2], U[3], U[4] = -kp - ki * T, -kv, ki
    Y = b[0] * U
    Y[5] += 1.0  # y_k = b0 u_k + s1
    M = np.zeros((7, 7))
    M[:4, :4] = Phi
    M[:4] += np.outer(Gam[:, 0], Y)
    M[4, 4], M[4, 2] = 1.0, -T
    M[5] = b[1] * U - a[1] * Y
    M[5, 6] += 1.0
    M[6] = b[2] * U - a[2] * Y
    z = np.linalg.eigvals(M).astype(complex)
    s = np.log(z[np.abs(z) > 1e-9]) * rate  # (without the notch its two states are a pure delay: z = 0)
    s = s[(s.imag > 0) & (np.abs(np.abs(s) / (2 * math.pi) - 12.3) < 0.5)]
    s = s[np.argmin(-s.real / np.abs(s))]
    return abs(s) / (2 * math.pi), -s.real / abs(s)


def ring(trace, t0: float, t1: float, f: float = 12.3) -> float:
    """The amplitude of the load's ring in [t0, t1): its error minus its one-period moving average."""
    n = int(round(trace.rate / f))
    e = trace["error_b"]
    fast = e - np.convolve(e, np.ones(n) / n, mode="same")
    return float(np.max(np.abs(fast[(trace.t >= t0) & (trace.t < t1)])))


def decay_damping(trace, t0: float, t1: float, f: float) -> float:
    """The ring's damping ratio from the slope of its log amplitude, 0.25 s windows from t0 to t1."""
    starts = np.arange(t0, t1, 0.25)
    amps = [ring(trace, s, s + 0.25, f) for s in starts]
    slope = np.polyfit(starts + 0.125, np.log(amps), 1)[0]
    return -slope / (2 * math.pi * f)


def test_the_notch_damps_the_ring_that_plain_pid_leaves():
    notch = example_module("pid_notch")
    plain_s, notch_s = ffbench.load(EXAMPLES / "pid_plain.toml"), ffbench.load(EXAMPLES / "pid_notch.toml")
    p = notch_s.controller.params
    assert (p["kp"], p["kv"], p["ki"]) == (plain_s.controller.kp, plain_s.controller.kv, plain_s.controller.ki)
    # The resonance the notch sits on is the one `ffbench modes` reports for the plant.
    modes = ffbench.modes(plain_s)
    resonance = [m for m in modes.plant if not m.real][0]
    assert abs(resonance.frequency - p["frequency"]) < 0.01
    plain, notched = ffbench.run(plain_s), ffbench.run(notch_s)
    # The PID written in Python with the notch switched off (depth 1: N(s) = 1) is the built-in law, tick for tick.
    law = notch.PIDNotch(p["kp"], p["kv"], p["ki"], frequency=p["frequency"], width=p["width"], depth=1.0)
    same = ffbench.run(notch_s, controller=law)
    np.testing.assert_allclose(same.trace["position_b"], plain.trace["position_b"], rtol=0, atol=1e-12)
    # The sampled closed loops built here: plain PID leaves the mode 0.0041 of damping (as `ffbench modes` says);
    # the notch gives it 0.045, more than the plant's own 0.039.
    f_plain, z_plain = closed_loop_ring((1.0, 0.0, 0.0), (1.0, 0.0, 0.0))
    f_notch, z_notch = closed_loop_ring(*notch.notch_coefficients(p["frequency"], p["width"], p["depth"], 1000.0))
    assert abs(z_plain - modes.least_damped.damping) < 1e-4 and abs(f_plain - modes.least_damped.frequency) < 1e-3
    assert z_notch > 10 * z_plain, (z_plain, z_notch)
    # The simulated load rings down at those rates (measured 0.00406 and 0.0443: within 1 %) ...
    assert decay_damping(plain.trace, 1.0, 4.5, f_plain) == pytest.approx(z_plain, rel=0.05)
    assert decay_damping(notched.trace, 1.0, 2.5, f_notch) == pytest.approx(z_notch, rel=0.05)
    # ... so 1.3 s after the move (it ends at 0.7 s) the ring is 38x smaller with the notch, and it settles 7x sooner.
    ratio = ring(plain.trace, 2.0, 2.5) / ring(notched.trace, 2.0, 2.5)
    assert ratio > 30, ratio
    assert plain.metrics["settling_time"] > 7 * notched.metrics["settling_time"], (plain.metrics["settling_time"], notched.metrics["settling_time"])


# -- disturbance observer ---------------------------------------------------------------------------


def test_the_observer_estimate_converges_to_the_true_step():
    obs = example_module("disturbance_observer")
    s = ffbench.load(EXAMPLES / "disturbance_observer.toml")
    (step,) = s.disturbance
    r = ffbench.run(s)
    t, estimate = r.trace.t, r.trace["user_estimate"]
    true = np.where(t >= step.start, step.force, 0.0)
    assert np.max(np.abs(estimate[t < step.start])) < 1e-4, "no disturbance, no estimate (up to the 0.1 um encoder)"
    late = t >= step.start + 0.3
    assert np.max(np.abs(estimate[late] - true[late])) < 0.0025, "within 0.125 % of the step from 0.3 s after it (measured 0.0021 N)"
    assert abs(estimate[-1] - step.force) < 1e-5, estimate[-1]
    # With an exact model the estimation error follows (Phi - L C)^n from (0, 0, F) at the step's tick:
    # Phi here from the plant's equations (Van Loan), L the example's gain.
    m, b, rate = s.plant.mass, s.plant.viscous, s.controller.rate
    Phi, _ = zoh(np.array([[0, 1, 0], [0, -b / m, 1 / m], [0, 0, 0]], dtype=float), np.array([[0.0], [1 / m], [0.0]]), 1 / rate)
    _, _, L = obs.observer_matrices(m, b, rate, s.controller.params["bandwidth"])
    E = Phi - np.outer(L, [1.0, 0.0, 0.0])
    k0 = int(round(step.start * rate))
    err, predicted = np.array([0.0, 0.0, step.force]), []
    for _ in range(400):
        predicted.append(step.force - err[2])
        err = E @ err
    np.testing.assert_allclose(estimate[k0:k0 + 400], predicted, atol=5e-5, err_msg="the estimate against its error recursion (measured 1.6e-5 N: the encoder)")
    # Cancelling it: the same PD loop without the observer holds the step F / kp off (closed form); with it, 0.6 um.
    pd = s.replace(controller=dataclasses.replace(s.controller, law=None, params=None, kp=s.controller.params["kp"], kv=s.controller.params["kv"]),
                   feedforward=dataclasses.replace(s.feedforward, kfa=m, kfv=b))
    static = ffbench.run(pd).metrics["final_error"]
    assert static == pytest.approx(step.force / s.controller.params["kp"], rel=1e-3)
    assert r.metrics["final_error"] < 1e-6 < static / 1e4


# -- feedforward function ---------------------------------------------------------------------------


def test_the_feedforward_function_cancels_the_cogging_that_gains_cannot():
    s = ffbench.load(EXAMPLES / "cogging_ff.toml")
    p = s.feedforward.params
    gains = s.replace(feedforward=dataclasses.replace(s.feedforward, mode="gains", function=None, params=None, kfa=p["kfa"], kfv=p["kfv"], kfc=p["kfc"]))
    fn, gn = ffbench.run(s), ffbench.run(gains)
    ratio = gn.metrics["max_abs_error"] / fn.metrics["max_abs_error"]
    assert ratio > 30, ratio  # measured 32
    # Without the cogging and with a vanishing smoothing, the function is the gains mode, force for force.
    bare = s.replace(disturbance=(), feedforward=dataclasses.replace(s.feedforward, params={**p, "ripple": 0.0, "smoothing": 1e-12}))
    np.testing.assert_allclose(ffbench.run(bare).trace["force"], ffbench.run(gains.replace(disturbance=())).trace["force"], rtol=0, atol=1e-12)
    # The smoothed Coulomb term: the feedforward's largest step from one tick to the next is smaller than sign(v)'s.
    step_fn = np.max(np.abs(np.diff(fn.trace["force_feedforward"])))
    step_sign = np.max(np.abs(np.diff(gn.trace["force_feedforward"])))
    assert step_fn < 0.75 * step_sign, (step_fn, step_sign)  # measured 0.36 and 0.50 N


# -- CSV job ----------------------------------------------------------------------------------------


def test_the_shipped_job_csv_is_what_make_job_csv_writes(tmp_path):
    out = tmp_path / "job.csv"
    proc = subprocess.run([sys.executable, str(EXAMPLES / "make_job_csv.py"), str(out)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert out.read_text() == (EXAMPLES / "job.csv").read_text()


def test_the_csv_setpoint_passes_through_the_files_samples_and_follows_the_job():
    job = example_module("make_job_csv")
    s = ffbench.load(EXAMPLES / "csv_job.toml")
    rows = [line.split(",") for line in (EXAMPLES / "job.csv").read_text().splitlines() if line and not line.startswith(("#", "t"))]
    t_file, x_file = np.array([[float(a), float(b)] for a, b in rows]).T
    r = ffbench.run(s)
    tr = r.trace
    # 250 Hz samples, 1 kHz ticks: every fourth tick is a sample time, where the setpoint is the file's position.
    ticks = np.round(t_file * s.controller.rate).astype(int)
    assert np.allclose(tr.t[ticks], t_file, atol=1e-12, rtol=0)
    np.testing.assert_allclose(tr["setpoint"][ticks], x_file, rtol=0, atol=1e-12, err_msg="the setpoint at the file's sample times")
    # Between the samples the quintic spline stays on the job it was sampled from (measured 1.8e-9 m, 1.8e-6 m/s).
    np.testing.assert_allclose(tr["setpoint"], job.profile(tr.t), rtol=0, atol=5e-9)
    h = 1e-6
    velocity = (job.profile(tr.t + h) - job.profile(tr.t - h)) / (2 * h)
    np.testing.assert_allclose(tr["setpoint_velocity"], velocity, rtol=0, atol=1e-5)
    # Feedforward on those derivatives: the error falls over 1000-fold from PD alone (measured 66 mm to 34 um).
    pd = ffbench.run(s.replace(feedforward=dataclasses.replace(s.feedforward, kfa=0.0, kfv=0.0, kfc=0.0)))
    assert pd.metrics["max_abs_error"] > 1000 * r.metrics["max_abs_error"], (pd.metrics["max_abs_error"], r.metrics["max_abs_error"])


def test_the_coulomb_feedforward_rests_while_the_job_dwells():
    job = example_module("make_job_csv")
    tr = ffbench.run(ffbench.load(EXAMPLES / "csv_job.toml")).trace
    begin = job.START
    for _, duration, dwell in job.MOVES:
        begin += duration
        inside = (tr.t > begin + 0.01) & (tr.t < begin + dwell - 0.01)
        assert np.all(tr["ff_coulomb"][inside] == 0.0), f"the dwell from {begin:g} s: ff_coulomb takes {np.unique(tr['ff_coulomb'][inside])}"
        begin += dwell


# -- the API tour -----------------------------------------------------------------------------------


def test_the_api_tour_runs(tmp_path):
    proc = subprocess.run([sys.executable, str(EXAMPLES / "api_tour.py"), str(tmp_path)], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert (tmp_path / "api_tour.png").stat().st_size > 0 and (tmp_path / "api_tour.rrd").stat().st_size > 0
    assert "largest difference in the load's position" in proc.stdout


def test_a_plan_played_on_ffbenchs_own_stage_is_fitted_back_to_the_scenarios_plant(tmp_path):
    """docs/fit.md's three commands for a user with no machine: experiment, play_plan.py, fit. The fit must give the
    scenario's own plant back (notes-friction-no-ff: mass 1, viscous 1, Coulomb 0.5, no delay) to 0.1 %."""
    import json

    truth = {"mass": 1.0, "viscous": 1.0, "coulomb": 0.5}
    assert {k: getattr(ffbench.load("notes-friction-no-ff").plant, k) for k in truth} == truth
    plan, log = tmp_path / "plan.csv", tmp_path / "log.csv"
    assert ffbench_cli("experiment", "notes-friction-no-ff", "--out", str(plan)).returncode == 0
    played = subprocess.run([sys.executable, str(EXAMPLES / "play_plan.py"), "notes-friction-no-ff", str(plan), str(log)],
                            capture_output=True, text=True, timeout=300)
    assert played.returncode == 0, played.stderr
    proc = ffbench_cli("fit", str(log), "--plant", "sliding_mass", "--json", str(tmp_path / "fit.json"), "--no-rrd")
    assert proc.returncode == 0, proc.stderr
    out = json.loads((tmp_path / "fit.json").read_text())
    for name, true in truth.items():
        assert out["parameters"][name]["value"] == pytest.approx(true, rel=1e-3), (name, out["parameters"][name])
        assert out["parameters"][name]["determined"], (name, out["parameters"][name])  # (a noise-free log: intervals of 1e-6)
    assert out["delay"]["ticks"] == 0 and out["fit_percent"] > 99.9, (out["delay"], out["fit_percent"])
