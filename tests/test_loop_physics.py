"""The loop against independent references: exact discretisations and closed forms."""

from __future__ import annotations


import numpy as np
import pytest

import ffbench
from reference import SCENARIOS, ruckig_profile, ruckig_sample, sampled_loop, sliding_mass, two_mass


def rigid(**sections):
    """A sliding-mass scenario dict with the given sections merged in."""
    raw = {"duration": 12.0, "plant": {"mass": 1.0, "viscous": 0.0, "coulomb": 0.0}}
    for key, value in sections.items():
        raw[key] = {**raw.get(key, {}), **value} if isinstance(value, dict) else value
    return ffbench.from_dict(raw)


@pytest.mark.parametrize(
    "kp, kv, rate, delay, kfa, kfv",
    [(40.0, 8.0, 1000.0, 0.0, 0.0, 0.0), (40.0, 2.0, 100.0, 0.02, 0.0, 0.0), (25.0, 4.0, 200.0, 0.01, 0.9, 0.4)],
)
def test_pd_error_matches_exact_discretisation(kp, kv, rate, delay, kfa, kfv):
    """Sliding mass with viscous friction, order-2 move, PD (+ feedforward) with delay vs the exact ZOH loop."""
    m, b = 1.5, 0.5
    s = rigid(
        plant={"mass": m, "viscous": b},
        trajectory={"order": 2, "distance": 1.0, "max_velocity": 0.2, "max_acceleration": 0.05, "start": 1.0},
        controller={"rate": rate, "kp": kp, "kv": kv, "delay": delay},
        feedforward={"kfa": kfa, "kfv": kfv},
    )
    res = ffbench.run(s)
    t = res.trace.t
    r, rv, ra = ruckig_sample(ruckig_profile(1.0, 0.2, 0.05), t, start=1.0)
    A, B = sliding_mass(m, b)
    X = sampled_loop(A, B, rate, r, rv, kfa * ra + kfv * rv, kp, kv, round(delay * rate))
    e_ref = r - X[:, 0]
    peak = np.max(np.abs(e_ref))
    dev = np.max(np.abs(res.trace["error"] - e_ref))
    # The default physics (RK4, steps of at most 1 ms) is converged: within 1e-5 of the peak error (measured: about 1e-11).
    assert dev < 1e-5 * peak, f"max deviation {dev:.3e} vs 1e-5 of peak error {peak:.3e}"


@pytest.mark.parametrize("measure", ["a", "b"])
def test_two_mass_matches_exact_discretisation(measure):
    """Two masses, spring-damper, viscous friction on A: MuJoCo's tendon spring vs the exact 4-state loop."""
    ma, mb, k, c, b = 1.0, 0.5, 15.0, 0.3, 0.4
    kp, kv = (20.0, 6.0) if measure == "a" else (2.0, 1.5)
    s = ffbench.from_dict(
        {
            "duration": 14.0,
            "plant": {"model": "two_mass", "mass_a": ma, "mass_b": mb, "stiffness": k, "damping": c, "viscous": b, "coulomb": 0.0},
            "trajectory": {"order": 2, "distance": 0.5, "max_velocity": 0.2, "max_acceleration": 0.1, "start": 0.5},
            "controller": {"rate": 500.0, "kp": kp, "kv": kv, "measure": measure},
        }
    )
    res = ffbench.run(s)
    t = res.trace.t
    r, rv, _ = ruckig_sample(ruckig_profile(0.5, 0.2, 0.1), t, start=0.5)
    A, B = two_mass(ma, mb, k, c, b)
    X = sampled_loop(A, B, 500.0, r, rv, np.zeros_like(r), kp, kv, 0, measured=0 if measure == "a" else 2)
    for col, idx in (("error_a", 0), ("error_b", 2)):
        e_ref = r - X[:, idx]
        peak = np.max(np.abs(e_ref))
        dev = np.max(np.abs(res.trace[col] - e_ref))
        assert dev < 1e-5 * peak, f"{col}: max deviation {dev:.3e} vs 1e-5 of peak {peak:.3e} (the default physics is converged)"


@pytest.mark.parametrize("b", [0.0, 0.6])
def test_constant_acceleration_error_settles_to_ma_over_kp(b):
    """m e'' + (kv+b) e' + kp e = m a + b a t: the error tends to (m a + b v(t))/kp - (kv+b) b a/kp^2."""
    m, kp, kv, a = 2.0, 40.0, 12.0, 0.05
    s = rigid(
        duration=12.0,
        plant={"mass": m, "viscous": b},
        # A long acceleration phase: the velocity limit is reached only after 20 s.
        trajectory={"order": 2, "distance": 100.0, "max_velocity": 1.0, "max_acceleration": a, "start": 0.0},
        controller={"kp": kp, "kv": kv},
    )
    res = ffbench.run(s)
    t, e = res.trace.t, res.trace["error"]
    late = t > 10.0  # 10 s is ~30 time constants of the error dynamics
    expected = (m * a + b * a * t[late]) / kp - (kv + b) * b * a / kp**2
    np.testing.assert_allclose(e[late], expected, rtol=0.01, err_msg="error during constant acceleration")
    if b == 0.0:
        assert abs(e[-1] - m * a / kp) < 0.01 * m * a / kp


def constant_force(force: float, m: float, b: float, fc: float, duration: float = 4.0):
    """Open loop: kp = kv = 0 and a Coulomb feedforward of `force` while the ramp setpoint moves."""
    return ffbench.run(
        rigid(
            duration=duration,
            plant={"mass": m, "viscous": b, "coulomb": fc},
            trajectory={"order": 1, "distance": 1e3, "max_velocity": 1.0},
            controller={"kp": 0.0, "kv": 0.0},
            feedforward={"kfc": force},
        )
    )


def test_terminal_velocity_is_force_over_viscous():
    """v(t) = F/b (1 - exp(-b t / m)), tending to F/b."""
    F, m, b = 2.0, 1.0, 4.0
    res = constant_force(F, m, b, 0.0)
    t, v = res.trace.t, res.trace["velocity"]
    np.testing.assert_allclose(v, F / b * (1 - np.exp(-b * t / m)), atol=1e-4 * F / b, err_msg="velocity under constant force")
    assert abs(v[-1] - F / b) < 1e-4 * F / b


def test_stiction_holds_below_coulomb_level():
    """A force at 90 % of the friction level does not move the mass: creep below 1e-6 m/s."""
    res = constant_force(0.9 * 0.5, 1.0, 0.0, 0.5, duration=10.0)
    assert np.max(np.abs(res.trace["velocity"])) < 1e-6
    assert res.metrics["travel"] < 1e-6 * 10.0


def test_breakaway_above_coulomb_level():
    """Above the level the mass accelerates at (F - Fc)/m.

    Checked on the velocity (a t) and the second difference of the position,
    which semi-implicit Euler gets exactly for a constant force (its position
    carries a first-order offset of a t dt / 2).
    """
    F, fc, m = 1.3, 0.5, 2.0
    a = (F - fc) / m
    res = constant_force(F, m, 0.0, fc)
    t, x, v = res.trace.t, res.trace["position"], res.trace["velocity"]
    np.testing.assert_allclose(v, a * t, rtol=1e-9, atol=1e-12, err_msg="velocity after breakaway")
    dt = t[1] - t[0]
    np.testing.assert_allclose(np.diff(x, 2) / dt**2, a, rtol=1e-6, err_msg="acceleration after breakaway")


def test_delay_line_shifts_by_exactly_n_ticks():
    n = 7
    base = dict(
        duration=3.0,
        plant={"mass": 1.0, "viscous": 0.3},
        trajectory={"order": 3, "distance": 0.2, "max_velocity": 0.5, "max_acceleration": 1.0, "max_jerk": 10.0, "start": 0.1},
    )
    # Pure feedforward (open loop): the delayed run is the undelayed one, n ticks later, bit for bit.
    open0 = ffbench.run(rigid(**base, controller={"kp": 0.0, "kv": 0.0, "delay": 0.0}, feedforward={"kfa": 1.0}))
    openn = ffbench.run(rigid(**base, controller={"kp": 0.0, "kv": 0.0, "delay": n / 1000}, feedforward={"kfa": 1.0}))
    assert np.array_equal(openn.trace["position"][n:], open0.trace["position"][:-n])
    assert np.all(openn.trace["position"][:n] == 0.0)
    # With feedback: the applied force is the command of n ticks before, zeros first.
    fb = ffbench.run(rigid(**base, controller={"kp": 40.0, "kv": 8.0, "delay": n / 1000}))
    assert np.array_equal(fb.trace["force"][n:], fb.trace["force_command"][:-n])
    assert np.all(fb.trace["force"][:n] == 0.0)


def test_force_limit_clips_applied_force():
    s = rigid(trajectory={"order": 0, "start": 0.5}, controller={"force_limit": 3.0})
    res = ffbench.run(s)
    assert res.metrics["max_abs_force"] == pytest.approx(3.0)
    assert np.max(np.abs(res.trace["force_command"])) > 30.0
    np.testing.assert_array_equal(res.trace["force"], np.clip(res.trace["force_command"], -3, 3))


def test_force_components_add_up():
    s = ffbench.load(SCENARIOS / "notes-friction-pid.toml", ["feedforward.kfa=1.0", "feedforward.kfc=0.5", "controller.delay=0.003"])
    tr = ffbench.run(s).trace
    parts = tr["force_p"] + tr["force_i"] + tr["force_d"]
    np.testing.assert_allclose(tr["force_feedback"], parts, atol=1e-12)
    np.testing.assert_allclose(tr["force_command"], tr["force_feedback"] + tr["force_feedforward"], atol=1e-9)
    np.testing.assert_allclose(tr["force_feedforward"], tr["ff_acceleration"] + tr["ff_velocity"] + tr["ff_coulomb"], atol=1e-12)
    # The integral part is ki times the running sum of e/rate.
    np.testing.assert_allclose(tr["force_i"], 100.0 * np.cumsum(tr["error"]) / 1000.0, rtol=1e-12)


def test_orders_0_to_3_give_strictly_decreasing_error():
    errors = [ffbench.run(ffbench.load(SCENARIOS / f"notes-pd-order{o}.toml")).metrics["max_abs_error"] for o in range(4)]
    assert all(a > b for a, b in zip(errors, errors[1:])), f"max errors by order: {errors}"


def test_same_scenario_twice_gives_identical_trace():
    s = ffbench.load(SCENARIOS / "handbook-two-mass-k20-ff.toml")
    a, b = ffbench.run(s).trace, ffbench.run(s).trace
    assert list(a) == list(b)
    for name in a:
        assert np.array_equal(a[name], b[name]), name


def test_divergence_is_reported_not_reset():
    """A loop with a huge gain and delay blows up: it stops, reports when, and the trace ends there."""
    s = rigid(
        duration=30.0,
        plant={"viscous": 0.5},
        trajectory={"kind": "cosine"},
        controller={"rate": 10.0, "kp": 50.0, "kv": 0.0, "delay": 0.1},
    )
    res = ffbench.run(s)
    assert res.diverged
    assert 0 < res.diverged_at < 30.0
    assert len(res.trace) < s.n_ticks
    assert res.trace.t[-1] < res.diverged_at
    assert np.all(np.isfinite(res.trace["position"]))
    # Growth, not a reset: the last recorded positions are near the divergence limit.
    assert np.max(np.abs(res.trace["position"])) > 1.0


def test_handbook_k7_grows_and_k1_k3_settle():
    """With 1 tick of delay at 10 Hz, K = 7 is unstable: the exact loop's largest pole is about 1.02."""
    from reference import zoh

    A, B = sliding_mass(1.0, 0.5)
    Phi, Gam = zoh(A, B, 0.1)
    # Augmented state (x, v, u_prev): x+ = Phi x + Gam u_prev; u = -K x.
    for K, unstable in ((1.0, False), (3.0, False), (7.0, True)):
        M = np.zeros((3, 3))
        M[:2, :2], M[:2, 2] = Phi, Gam[:, 0]
        M[2, 0] = -K
        rho = max(abs(np.linalg.eigvals(M)))
        assert (rho > 1) == unstable, f"K={K}: spectral radius {rho}"
        if unstable:
            assert rho == pytest.approx(1.02, abs=0.01)
        res = ffbench.run(ffbench.load(SCENARIOS / f"handbook-delay-k{int(K)}.toml", ["duration=60"]))
        e, t = np.abs(res.trace["error"]), res.trace.t
        late, early = e[t > t[-1] - 10].max(), e[(t > 10) & (t < 20)].max()
        assert (late > 5 * early) == unstable, f"K={K}: error {early:.3g} at 10-20 s, {late:.3g} in the last 10 s"
        assert res.diverged == unstable, f"K={K}: diverged {res.diverged} (at {res.diverged_at})"


def test_loop_equals_open_loop_rollout_of_its_applied_forces():
    """Zero-order hold: replaying the recorded forces, one per physics step, in mujoco.rollout gives the same positions."""
    import mujoco
    from mujoco import rollout

    from ffbench import plant

    s = ffbench.load(SCENARIOS / "handbook-two-mass-k20-ff.toml", ["duration=3", "controller.delay=0.004"])
    res = ffbench.run(s)
    model = plant.build(s).model
    data = mujoco.MjData(model)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    initial = np.empty(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, data, initial, spec)
    controls = np.repeat(res.trace["force"], s.steps_per_tick)[None, :, None]
    states, _ = rollout.rollout(model, data, initial[None], controls)
    at_ticks = states[0, s.steps_per_tick - 1 :: s.steps_per_tick, 1:3]  # qpos of A and B after each period
    np.testing.assert_array_equal(at_ticks[:-1, 0], res.trace["position_a"][1:])
    np.testing.assert_array_equal(at_ticks[:-1, 1], res.trace["position_b"][1:])


def test_the_handbook_sampled_inverse_is_exact_under_the_default_physics():
    """The sampled inverse fed to the converged loop: the 1.4e-4 m of "error" under implicitfast was integration error."""
    for k in (1, 3, 7):
        res = ffbench.run(ffbench.load(SCENARIOS / f"handbook-delay-k{k}-sampled.toml"))
        assert res.metrics["max_abs_error"] < 1e-9, (k, res.metrics["max_abs_error"])


def _shipped_plants_with_friction():
    from ffbench import plant as plant_mod, resources

    seen, out = set(), []
    for path in resources.shipped_scenarios():
        s = ffbench.load(str(path))
        p = plant_mod.build(s)
        key = (s.plant, s.timestep)
        if key in seen or not any(p.model.dof_frictionloss[c.dof_a] > 0 for c in p.channels):
            continue
        seen.add(key)
        out.append(pytest.param(s, id=path.stem))
    return out


@pytest.mark.parametrize("s", _shipped_plants_with_friction())
def test_stiction_holds_on_every_shipped_plant(s):
    """Every shipped plant with Coulomb friction, at rest, each joint pushed at half its friction level
    (alternating in sign, so coupled joints push against each other) and gravity held: no joint
    creeps faster than 1e-9 per second (m/s or rad/s) over 2 s of the scenario's own physics."""
    import mujoco

    from ffbench import plant as plant_mod

    p = plant_mod.build(s)
    m, d = p.model, mujoco.MjData(p.model)
    d.qpos[:] = p.home
    mujoco.mj_forward(m, d)
    for j, c in enumerate(p.channels):
        push = 0.5 * m.dof_frictionloss[c.dof_a] * (1 if j % 2 == 0 else -1)
        d.ctrl[c.actuator] = (d.qfrc_bias[c.dof_a] + push) / m.actuator_gear[c.actuator, 0]
    steps = round(2.0 / m.opt.timestep)
    mujoco.mj_step(m, d, steps)
    moved = np.abs(d.qpos - p.home)
    for c in p.channels:
        for q in {c.qpos_a, c.qpos_b}:
            assert moved[q] / 2.0 < 1e-9, f"{s.name}: qpos[{q}] crept {moved[q] / 2.0:.3g} per second at rest below its friction level"
