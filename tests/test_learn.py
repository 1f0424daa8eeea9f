"""Iterative learning on the loop's exact lifted model: J against independent references, convergence by design."""

from __future__ import annotations

import math

import numpy as np
import pytest

import ffbench
from ffbench.analysis import learning as learn
from ffbench.analysis import learning_design
from ffbench.plant import linear
from ffbench.sim import runner
from ffbench.plan.inverse import model_parameters
from ffbench.plant import build
from reference import SCENARIOS, sampled_loop, sliding_mass, two_mass


def _exact_h(s, plant) -> np.ndarray:
    """The impulse response of the target mass to a feedforward impulse at tick 0, from tests/reference.py's ZOH loop."""
    p, c = plant.params, s.controller
    A, B = two_mass(p.mass_a, p.mass_b, p.stiffness, p.damping, p.viscous) if plant.two_mass else sliding_mass(p.mass, p.viscous)
    n = s.n_ticks
    ff = np.zeros(n)
    ff[0] = 1.0
    X = sampled_loop(A, B, c.rate, np.zeros(n), np.zeros(n), ff, c.kp, c.kv, s.delay_ticks, 2 if c.measure == "b" else 0)
    return X[:, 2 if learn.target_b(s, plant) else 0]


@pytest.mark.parametrize("name", ["notes-pd-order2", "handbook-delay-k3", "frf-pd-delay", "flex-order4-acc-ff"])
def test_lifted_J_is_the_sampled_loop(name):
    """J's column: the exact ZOH loop of tests/reference.py, and MuJoCo's own loop's response to one feedforward impulse."""
    s = ffbench.load(SCENARIOS / f"{name}.toml")
    plant = build(s)
    assert s.controller.ki == 0 and s.sensor.noise == 0 and s.plant.coulomb in (None, 0.0), "the reference is a frictionless PD loop"
    J = learn.lifted(s, plant, model_parameters(plant.params, 0.0))
    h = _exact_h(s, plant)
    np.testing.assert_allclose(J.h, h, rtol=0, atol=1e-12 * np.max(np.abs(h)), err_msg="J against the exact ZOH loop")
    assert np.all(J.h[: s.delay_ticks + 1] == 0), "the hold and the delay: no response before tick delay + 1"
    column = "position_b" if learn.target_b(s, plant) else "position"
    k0 = s.n_ticks // 4
    impulse = np.zeros(s.n_ticks)
    impulse[k0] = 1.0
    response = runner.run(s, learned=impulse).trace[column] - runner.run(s, learned=np.zeros(s.n_ticks)).trace[column]
    np.testing.assert_allclose(response[k0:], h[: s.n_ticks - k0], rtol=0, atol=1e-9 * np.max(np.abs(h)), err_msg="J against MuJoCo's loop")


def test_norm_optimal_update_is_the_lifted_formula():
    """The Riccati recursion gives Amann's update (J^T J + w I)^-1 J^T e, J built densely from the reference loop."""
    s = ffbench.load(SCENARIOS / "handbook-delay-k3-ff.toml")
    plant = build(s)
    h = _exact_h(s, plant)
    J = np.array([[h[i - k] if i >= k else 0.0 for k in range(len(h))] for i in range(len(h))])
    w = 1e-3 * np.linalg.norm(J, 2) ** 2
    e = np.sin(np.linspace(0, 7, len(h))) + 0.1 * np.cos(np.linspace(0, 50, len(h)))
    want = np.linalg.solve(J.T @ J + w * np.eye(len(h)), J.T @ e)
    got = learn.NormOptimal(learn.lifted(s, plant, model_parameters(plant.params, 0.0)), w)(e)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9 * np.max(np.abs(want)), err_msg="Riccati against the dense normal equations")


# The handbook's delay cases with and without feedforward (K = 7: an unstable loop, learned over its finite trial), two-mass plants.
FRICTIONLESS = ["notes-pd-order2", "notes-pd-order3", "flex-order4-acc-ff", "handbook-delay-k1", "handbook-delay-k1-ff", "handbook-delay-k3",
                "handbook-delay-k3-ff", "handbook-delay-k7", "handbook-delay-k7-ff", "shaping-none"]


@pytest.mark.parametrize("name", FRICTIONLESS)
def test_frictionless_loops_converge_monotonically(name):
    """Issue 19's bar: converged, each trial at most 1.05x the one before (until 1e-7 of the first), the last at most 1e-3 of
    the first within 10 trials; the model's predicted ratio per trial is the one MuJoCo's loop measures."""
    r = learn.learn(ffbench.load(SCENARIOS / f"{name}.toml"), trials=10)
    norms = [t.rms_error for t in r.trials]
    first = norms[0]
    assert r.state == "converged", (r.state, r.reason, norms)
    for a, b in zip(norms, norms[1:]):
        assert b <= 1.05 * a or a <= 1e-7 * first, f"not monotone: {norms}"
    assert norms[-1] <= 1e-3 * first, norms
    for t in r.trials[1:]:
        if t.rms_error > 1e-6 * first:  # above the loop's integration error, the linear model is the physics
            assert t.predicted_ratio == pytest.approx(t.measured_ratio, rel=1e-3), (t.index, t.predicted_ratio, t.measured_ratio)
    assert r.contraction["guaranteed"] and r.contraction["worst"] <= 1.0 + 1e-9, r.contraction
    assert r.identified is None, "a model that guarantees contraction is kept"
    if name == "shaping-none":  # A's force holds the spring's ringing pull: see test_gains_only_where_the_basis_carries_the_learned_force
        assert not r.gains and "unexplained" in r.unfitted, r.unfitted
    else:
        assert r.gains, "a converged learn's force is fitted on the basis"


def test_a_wrong_model_is_reidentified_from_the_first_trial():
    """handbook-two-mass-k20-model-error20 (Coulomb friction, every model parameter 20 % high): over that range the loop's
    resonance flips phase and no weight makes the trial map contract, so the model is re-identified from trial 0 by
    ffbench fit (the commanded force and both encoders). The old parameters are the plant's times 1.2, the new ones near
    the plant's (the scenario's [plant], independent of the fit) with the truth inside each determined parameter's 95 %
    interval; learning on it: never diverged, the best trial at most 1e-2 of the first within 10 trials (issue 19's bar;
    on the 20 % model it was 0.371)."""
    s = ffbench.load(SCENARIOS / "handbook-two-mass-k20-model-error20.toml")
    r = learn.learn(s, trials=10)
    found = r.identified
    assert found is not None and found.trial == 0, "the wrong model is re-identified from trial 0"
    assert not found.contraction["guaranteed"] and found.contraction["worst"] > 1, found.contraction
    truth = {k: getattr(s.plant, k) for k in found.new}
    for k, v in found.new.items():
        assert found.old[k] == pytest.approx(1.2 * truth[k], rel=1e-12), (k, found.old[k])
        if found.determined[k]:
            assert abs(v - truth[k]) <= 0.1 * truth[k], (k, v, truth[k])
            assert abs(v - truth[k]) <= found.tolerance[k] * v, f"{k}: the truth {truth[k]} outside the 95 % interval {v} +- {found.tolerance[k]:.3g}"
        else:
            assert v == found.old[k], f"{k}: a parameter the trial does not determine keeps the model's value"
    assert all(found.determined[k] for k in ("mass_a", "mass_b", "stiffness")), found.determined
    assert found.used and found.fit_percent > found.old_fit_percent, (found.fit_percent, found.old_fit_percent)
    assert not r.diverged, r.reason
    assert r.best_trial.rms_error <= 1e-2 * r.trials[0].rms_error, [t.rms_error for t in r.trials]
    data = r.to_json()["identified"]
    assert data["trial"] == 0 and data["new"] == pytest.approx(found.new) and data["old"] == pytest.approx(found.old)


def test_a_fit_that_explains_the_trial_worse_is_not_used():
    """handbook-two-mass-k1 (gain 1, no damping: a loop unstable on the linear model, held by Coulomb friction): its
    model is the plant's own (model error 0), yet the design cannot guarantee contraction, so the learner re-identifies
    from trial 0. The fit cannot follow that trial (mass_a came out 5e-8 kg, 2e7 times too light), so the learner keeps
    the model it has, the true plant's, and designs on it; a learned force that hardly helped gives no gains to paste."""
    s = ffbench.load(SCENARIOS / "handbook-two-mass-k1.toml")
    plant = build(s)
    r = learn.learn(s, trials=2)
    found = r.identified
    assert found is not None and not found.used, found
    assert found.old == pytest.approx({k: getattr(s.plant, k) for k in found.old}, rel=1e-12), "the model kept is the plant's own"
    assert not found.fit_percent >= learning_design.IDENTIFY_MIN_FIT or found.fit_percent <= found.old_fit_percent, found
    true_norm = learn.lifted(s, plant, model_parameters(plant.params, 0.0)).norm()
    assert r.settings["norm_J"] == pytest.approx(true_norm, rel=1e-9), "the design is the true plant's, not the fit's"
    assert not r.diverged
    assert r.improvement < learn.FIT_IMPROVEMENT and not r.gains and "hardly helped" in r.unfitted, (r.improvement, r.gains)
    assert r.to_json()["identified"]["used"] is False and r.to_json()["unfitted"] == r.unfitted


@pytest.mark.parametrize("percent", [10, pytest.param(5, marks=pytest.mark.xfail(strict=True, reason=(
    "issue 19's bar unmet on the 5 % case (measured 0.0167): the floor is the move's start on a plant with Coulomb friction, "
    "see docs/tuning.md; the exact model reaches 0.0116")))])
def test_a_small_model_error_learns_to_a_hundredth(percent):
    """handbook-two-mass-k20-model-error10 and -5 (Coulomb friction, every model parameter 10 % or 5 % high): never diverged,
    the best trial at most 1e-2 of the first in 10 trials (issue 19's bar; measured 0.0084 and 0.0167)."""
    s = ffbench.load(SCENARIOS / f"handbook-two-mass-k20-model-error{percent}.toml")
    r = learn.learn(s, trials=10)
    assert not r.diverged, r.reason
    assert r.best_trial.rms_error <= 1e-2 * r.trials[0].rms_error, [t.rms_error / r.trials[0].rms_error for t in r.trials]


def _stable(s) -> bool:
    return max(abs(md.z) for md in linear.closed_loop_modes(build(s), s)) < 1.0


LUMPED = sorted(p.stem for p in SCENARIOS.glob("*.toml") if build(ffbench.load(p)).lumped)


@pytest.mark.parametrize("name", LUMPED)
def test_no_shipped_scenario_diverges(name):
    """Every shipped lumped scenario learns without diverging where its feedback loop is stable (three trials each)."""
    s = ffbench.load(SCENARIOS / f"{name}.toml")
    if not _stable(s):
        pytest.skip("the feedback loop is unstable")
    r = learn.learn(s, trials=3)
    assert not r.diverged, r.reason
    assert r.trials[-1].rms_error <= r.trials[0].rms_error * (1 + learn.SETTLED_CHANGE) or r.best == 0, [t.rms_error for t in r.trials]
    assert math.isfinite(r.improvement) and r.improvement >= 1


def test_the_reidentified_model_is_printed_and_written(tmp_path):
    """ffbench learn says when it re-identified the model and what changed (old -> new), and --json has it under "identified"."""
    import json
    import subprocess
    import sys

    out = tmp_path / "l.json"
    proc = subprocess.run([sys.executable, "-m", "ffbench", "learn", SCENARIOS / "handbook-two-mass-k20-model-error20.toml", "--trials", "2",
                           "--no-rrd", "--json", out], capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr
    data = json.loads(out.read_text())["identified"]
    line = next(x for x in proc.stdout.splitlines() if x.startswith("model re-identified from trial 0"))
    assert f"mass_a 1.2 -> {data['new']['mass_a']:.4g}" in line and "stiffness 18 ->" in line, line
    assert "redesigned on the identified model" in proc.stdout
    assert data["old"]["stiffness"] == pytest.approx(18.0) and data["determined"]["stiffness"], data


def _basis_share(s, t: np.ndarray, force: np.ndarray) -> tuple[np.ndarray, float]:
    """Least squares of `force` on [acceleration, velocity, sign(velocity)] of the setpoint where it moves, where the
    force acts (after the delay, mid-hold): the gains and the rms residual over the force's rms, computed here."""
    from ffbench.plan import setpoint

    sp = setpoint.build(s).sample(t + (s.delay_ticks + 0.5) / s.controller.rate)
    moving = np.abs(sp.velocity) > 1e-9
    A = np.column_stack([sp.acceleration[moving], sp.velocity[moving], np.sign(sp.velocity[moving])])
    theta, *_ = np.linalg.lstsq(A, force[moving], rcond=None)
    return theta, float(np.linalg.norm(force[moving] - A @ theta) / np.linalg.norm(force[moving]))


def test_gains_only_where_the_basis_carries_the_learned_force():
    """shaping-none: a two-mass plant (no friction) whose A tracks an acceleration-limited move. The force that makes A
    follow holds the spring's force too, which rings with B and is no function of the setpoint's derivatives: fitted on
    the basis here, directly on that force (B's response computed with scipy), it leaves over a quarter of the force
    unexplained and puts the spring's pull into viscous and Coulomb gains of a plant that has no friction (measured
    0.36 and kfv 1.5, kfc -0.61). So the learn converges but gives no gains. On notes-friction-no-ff (a sliding mass
    with viscous and Coulomb friction) the basis carries the force, and the gains are the plant's within 10 %."""
    from scipy import signal

    from ffbench.plan import setpoint

    s = ffbench.load(SCENARIOS / "shaping-none.toml")
    r = learn.learn(s, trials=10)
    assert r.state == "converged", r.reason
    # The force A needs to follow r exactly: m_a r'' plus the spring and damper's pull, B driven by r (m_b x_b'' = k (r - x_b) + c (r' - x_b')).
    p, t = s.plant, r.trials[0].t
    sp = setpoint.build(s).sample(t)
    b_of_r = signal.lti([p.damping, p.stiffness], [p.mass_b, p.damping, p.stiffness])
    _, xb, _ = signal.lsim(b_of_r, sp.position, t)
    _, vb, _ = signal.lsim(signal.lti([p.damping, p.stiffness, 0.0], [p.mass_b, p.damping, p.stiffness]), sp.position, t)
    need = p.mass_a * sp.acceleration + p.stiffness * (sp.position - xb) + p.damping * (sp.velocity - vb)
    theta, share = _basis_share(s, t - (s.delay_ticks + 0.5) / s.controller.rate, need)
    assert share > learn.BASIS_SHARE and abs(theta[1]) > 0.5 and abs(theta[2]) > 0.1, (share, theta)  # friction the plant has not
    assert not r.gains and "unexplained" in r.unfitted and r.to_json()["gains"] == {}, r.unfitted
    s = ffbench.load(SCENARIOS / "notes-friction-no-ff.toml")
    r = learn.learn(s, trials=10)
    assert r.gains, r.unfitted
    theta, share = _basis_share(s, r.best_trial.t, r.best_trial.feedforward)
    assert share < learn.BASIS_SHARE and theta == pytest.approx([r.gains[k] for k in ("kfa", "kfv", "kfc")], rel=1e-9)
    truth = {"kfa": s.plant.mass, "kfv": s.plant.viscous, "kfc": s.plant.coulomb}
    assert r.gains == pytest.approx(truth, rel=0.1), (r.gains, truth)


def test_no_gains_from_a_move_that_does_not_tell_them_apart():
    """notes-pd-order2 cut at 3 s: the move only accelerates (a = 0.05 m/s^2, v > 0 throughout), so kfa a and kfc sign(v)
    are one column up to scale and the learned force (m a = 0.05 N) fits kfa = 0.0025, kfc = 0.05 as well as kfa = 1: it
    printed those gains. None now, naming the two; the whole move separates them and finds the mass (1 kg)."""
    s = ffbench.load(SCENARIOS / "notes-pd-order2.toml")
    cut = learn.learn(s.with_overrides({"duration": 3.0}), trials=2, model_error=0.9)
    assert cut.state == "converged" and cut.gains == {} and "kfa, kfc apart" in cut.unfitted, (cut.state, cut.gains, cut.unfitted)
    whole = learn.learn(s, trials=3, model_error=0.9)
    assert whole.gains["kfa"] == pytest.approx(1.0, rel=2e-3) and abs(whole.gains["kfc"]) < 1e-9, whole.gains
