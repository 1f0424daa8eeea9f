"""Setpoints: against ruckig's own sampling, their limits, and their derivatives."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ffbench.plan import setpoint
from ffbench.scenario import Trajectory
from ffbench.results.trace import PHASES
from reference import ruckig_profile, ruckig_sample

T = np.linspace(0.0, 20.0, 20001)


def move(**kw) -> setpoint.Piecewise:
    return setpoint.point_to_point(Trajectory(**kw))


@pytest.mark.parametrize("order, jerk", [(2, math.inf), (3, 0.05), (3, 0.5)])
def test_matches_ruckig_at_time(order, jerk):
    sp = move(order=order, distance=-1.3, max_velocity=0.2, max_acceleration=0.05, max_jerk=0.5 if jerk == math.inf else jerk, start=1.5)
    s = sp.sample(T)
    p, v, a = ruckig_sample(ruckig_profile(-1.3, 0.2, 0.05, jerk), T, start=1.5)
    np.testing.assert_allclose(s.position, p, atol=1e-12, err_msg="position vs ruckig")
    np.testing.assert_allclose(s.velocity, v, atol=1e-12, err_msg="velocity vs ruckig")
    # Away from the instants where an order-2 acceleration jumps, accelerations agree too.
    np.testing.assert_allclose(s.acceleration, a, atol=1e-12 if order == 3 else 0.06, err_msg="acceleration vs ruckig")


@pytest.mark.parametrize("order", [1, 2, 3, 4])
@pytest.mark.parametrize("distance", [1.0, -0.4])
def test_limits_and_end_state(order, distance):
    lim = dict(max_velocity=0.2, max_acceleration=0.05, max_jerk=0.04, max_snap=0.03)
    sp = move(order=order, distance=distance, start=1.0, **lim)
    s = sp.sample(T)
    tol = 1 + 1e-9
    assert np.max(np.abs(s.velocity)) <= lim["max_velocity"] * tol
    if order >= 2:
        assert np.max(np.abs(s.acceleration)) <= lim["max_acceleration"] * tol
    if order >= 3:
        assert np.max(np.abs(s.jerk)) <= lim["max_jerk"] * tol
    if order >= 4:
        assert np.max(np.abs(s.snap)) <= lim["max_snap"] * tol
    assert np.all(s.position[T < 1.0] == 0.0)
    assert s.position[-1] == pytest.approx(distance, abs=1e-12)
    assert s.velocity[-1] == 0.0 and s.acceleration[-1] == 0.0
    assert np.all(np.sign(s.velocity[s.velocity != 0]) == np.sign(distance))


@pytest.mark.parametrize(
    "order, limits",
    [(1, {}), (2, {}), (3, {}), (4, {}), (4, dict(max_velocity=0.5, max_acceleration=0.5, max_jerk=2.0, max_snap=10.0, start=0.5))],
)
def test_derivatives_are_consistent(order, limits):
    """Position is the integral of velocity, velocity of acceleration, ..., jerk of snap."""
    kw = dict(max_velocity=0.2, max_acceleration=0.05, max_jerk=0.04, max_snap=0.1, start=1.0) | limits
    s = move(order=order, distance=1.0, **kw).sample(T)
    dt = T[1] - T[0]
    pairs = [("position", "velocity"), ("velocity", "acceleration"), ("acceleration", "jerk"), ("jerk", "snap")][: order]
    for f, df in pairs:
        integral = np.concatenate([[0.0], np.cumsum((getattr(s, df)[1:] + getattr(s, df)[:-1]) / 2 * dt)])
        scale = np.max(np.abs(getattr(s, f))) or 1.0
        tol = 1e-3 * scale
        if df == "snap":
            # The snap jumps between grid points: the trapezoidal rule is off by up to jump * dt / 2 there.
            tol += dt * np.max(np.abs(s.snap))
        assert np.max(np.abs(getattr(s, f) - getattr(s, f)[0] - integral)) < tol, f"{f} vs integral of {df}"


def test_order4_is_the_moving_average_of_order3():
    """Snap-limited = the jerk-limited move averaged over T = max_jerk / max_snap (numerical reference)."""
    kw = dict(distance=1.0, max_velocity=0.5, max_acceleration=0.5, max_jerk=2.0, start=0.5)
    base = move(order=3, **kw).sample(T)
    s4 = move(order=4, max_snap=10.0, **kw)
    dt = T[1] - T[0]
    W = round(0.2 / dt)
    # The average over [t - T, t] by the trapezoidal rule.
    cum = np.concatenate([[0.0], np.cumsum((base.position[1:] + base.position[:-1]) / 2 * dt)])
    avg = (cum[W:] - cum[:-W]) / 0.2
    np.testing.assert_allclose(s4.sample(T[W:]).position, avg, atol=1e-7)
    assert s4.end == pytest.approx(move(order=3, **kw).end + 0.2)


def test_step_and_back_and_forth():
    s = move(order=0, distance=0.7, start=2.0).sample(T)
    assert np.all(s.position[T < 2.0] == 0.0) and np.all(s.position[T >= 2.0] == 0.7)
    sp = move(order=2, distance=0.5, max_velocity=0.25, max_acceleration=0.5, start=1.0, back_and_forth=True, pause=0.7)
    s = sp.sample(T)
    one = ruckig_profile(0.5, 0.25, 0.5).duration
    t_back = 1.0 + one + 0.7
    at_target = (T >= 1.0 + one) & (T <= t_back)
    assert np.allclose(s.position[at_target], 0.5) and np.all(s.velocity[at_target] == 0.0)
    assert sp.end == pytest.approx(t_back + one)
    assert s.position[-1] == pytest.approx(0.0, abs=1e-12)
    assert np.min(s.velocity) == pytest.approx(-0.25)


def test_cosine_derivatives():
    sp = setpoint.Cosine(amplitude=0.8, frequency=0.3, start=1.0)
    s = sp.sample(T)
    w = 2 * math.pi * 0.3
    assert np.all(s.position[T < 1.0] == 0.0)
    on = T >= 1.0
    np.testing.assert_allclose(s.position[on], 0.8 * (1 - np.cos(w * (T[on] - 1.0))), atol=1e-12)
    for f, df in [("position", "velocity"), ("velocity", "acceleration"), ("acceleration", "jerk"), ("jerk", "snap")]:
        x = getattr(s, f)[on]
        numeric = np.gradient(x, T[1] - T[0])
        np.testing.assert_allclose(numeric[1:-1], getattr(s, df)[on][1:-1], atol=1e-4 * 0.8 * w ** (1 + ["position", "velocity", "acceleration", "jerk"].index(f)))


def test_phases_of_an_order2_move():
    """Trapezoidal velocity: accelerating 4 s, cruising 1 s, decelerating 4 s, at rest around."""
    sp = move(order=2, distance=1.0, max_velocity=0.2, max_acceleration=0.05, start=1.0)
    ph = setpoint.phases(sp.sample(T))
    name = {i: p for i, p in enumerate(PHASES)}
    expect = np.select([T < 1.0, T < 5.0, T < 6.0, T < 10.0], ["at_rest", "accelerating", "constant_velocity", "decelerating"], "at_rest")
    got = np.array([name[int(i)] for i in ph])
    inner = np.all(np.abs(T[:, None] - np.array([1.0, 5.0, 6.0, 10.0])[None, :]) > 1e-6, axis=1)
    assert np.array_equal(got[inner], expect[inner])


@pytest.mark.parametrize("order", [2, 3, 4])
def test_move_time_is_ruckigs_duration(order):
    """move_time counts the first tick of a jerk- or snap-limited move (only its jerk or snap is non-zero there).

    Reference: ruckig's own duration of the order-2/3 profile; order 4 adds the
    moving-average window max_jerk / max_snap.
    """
    import ffbench

    tr = {"order": order, "distance": 1.0, "max_velocity": 0.2, "max_acceleration": 0.05, "max_jerk": 0.05, "max_snap": 0.1, "start": 0.5}
    s = ffbench.from_dict({"duration": 15.0, "trajectory": tr, "controller": {"rate": 1000.0}})
    expected = ruckig_profile(1.0, 0.2, 0.05, 0.05 if order >= 3 else math.inf).duration + (0.05 / 0.1 if order == 4 else 0.0)
    got = ffbench.run(s).metrics["move_time"]
    assert abs(got - expected) <= 0.5e-3 + 1e-12, f"move_time {got} vs ruckig {expected} (order {order})"


@pytest.mark.parametrize("derivatives", [2, 3, 4])
def test_the_csv_hermite_interpolant_is_scipys_from_derivatives(derivatives):
    """`setpoint.hermite` builds all intervals at once; scipy's BPoly.from_derivatives (one interval at a time) is the reference."""
    from scipy.interpolate import BPoly

    from ffbench.plan.setpoint import hermite

    rng = np.random.default_rng(derivatives)
    t = np.cumsum(rng.uniform(0.5, 1.5, 300)) * 1e-3
    y = rng.normal(size=(300, derivatives))
    ref, ours = BPoly.from_derivatives(t, y), hermite(t, y)
    np.testing.assert_array_equal(ours.c, ref.c)
    np.testing.assert_array_equal(ours.x, ref.x)
