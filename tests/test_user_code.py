"""The user's own controller, feedforward, setpoints and disturbances, checked against the built-in path and closed forms."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

import ffbench
from ffbench.scenario import Feedforward
from reference import SCENARIOS, ruckig_profile, sampled_loop, sliding_mass

COLUMNS = ("position", "velocity", "error", "force", "force_feedback", "force_feedforward", "force_command")


class PD:
    """The built-in law, written as a user's law (the README's protocol)."""

    def __init__(self, kp: float, kv: float, ki: float = 0.0) -> None:
        self.kp, self.kv, self.ki = kp, kv, ki

    def reset(self, info) -> None:
        self.dt, self.integral = 1.0 / info.rate, 0.0

    def __call__(self, k, r) -> float:
        e = r.reference - r.position
        self.integral += e
        return self.kp * e + self.kv * (r.reference_velocity - r.velocity) + self.ki * self.dt * self.integral


def max_difference(a, b, columns=COLUMNS) -> float:
    return max(float(np.max(np.abs(a.trace[c] - b.trace[c]))) for c in columns)


@pytest.mark.parametrize("name, overrides", [
    ("notes-friction-full-ff", ["controller.delay=0.003"]),
    ("notes-friction-pid", ["controller.delay=0.002"]),
    ("flex-order4-model", ["controller.delay=0.002"]),
    ("handbook-delay-k3-sampled", []),
])
def test_a_law_equal_to_the_builtin_pd_gives_the_builtin_trace(name, overrides):
    s = ffbench.load(SCENARIOS / f"{name}.toml", overrides)
    builtin = ffbench.run(s)
    c = s.controller
    mine = ffbench.run(s, controller=PD(c.kp, c.kv, c.ki))
    assert max_difference(builtin, mine) <= 1e-12, name
    assert "force_p" not in mine.trace, "a user's law has no P/I/D split"


def test_a_feedforward_function_equal_to_the_gains_gives_the_builtin_trace():
    s = ffbench.load(SCENARIOS / "notes-friction-full-ff.toml", ["controller.delay=0.003", "feedforward.lookahead=0.003"])
    builtin = ffbench.run(s)
    f = s.feedforward

    def rigid(setpoint, plant, scale=1.0):
        assert plant.mass == 1.0 and plant["viscous"] == 1.0
        return scale * (f.kfa * setpoint.acceleration + f.kfv * setpoint.velocity + f.kfc * np.sign(setpoint.velocity))

    mine = ffbench.run(s.replace(feedforward=Feedforward(lookahead=0.003)), feedforward=rigid)
    assert max_difference(builtin, mine) <= 1e-12
    np.testing.assert_allclose(mine.trace["ff_function"], builtin.trace["force_feedforward"], atol=1e-12)


def test_bad_feedforward_functions_are_clear_errors():
    s = ffbench.load(SCENARIOS / "notes-pd-order2.toml")
    for fn, needle in ((lambda sp, p: np.zeros(3), "expected one force per tick"),
                       (lambda sp, p: np.full(len(sp.t), np.nan), "must be finite"),
                       (lambda sp, p: 1 / 0, "raised ZeroDivisionError"),
                       # np.asarray drops a mask and gives the values under it: refused, naming the first masked tick
                       (lambda sp, p: np.ma.masked_greater(np.asarray(sp.acceleration), 0.01), r"masked array, masked at tick \d+")):
        with pytest.raises(ffbench.UserCodeError, match=needle):
            ffbench.run(s, feedforward=fn)


def _write_csv(path, t, columns):
    header = ",".join(["t", *columns])
    rows = np.column_stack([t, *columns.values()])
    np.savetxt(path, rows, delimiter=",", header=header, comments="", fmt="%.17g")


def test_a_csv_of_exact_samples_reproduces_the_builtin_move(tmp_path):
    s = ffbench.load(SCENARIOS / "notes-pd-order3.toml")
    builtin = ffbench.run(s)
    tr = builtin.trace
    _write_csv(tmp_path / "move.csv", tr.t, {n: tr[f"setpoint_{n}" if n != "position" else "setpoint"] for n in ("position", "velocity", "acceleration", "jerk")})
    mine = ffbench.run(s.with_overrides({"trajectory.kind": "file", "trajectory.path": str(tmp_path / "move.csv")}))
    assert max_difference(builtin, mine, COLUMNS + ("setpoint", "setpoint_velocity", "setpoint_acceleration", "setpoint_jerk")) == 0.0


def test_a_csv_of_positions_at_another_rate_is_a_smooth_interpolant(tmp_path):
    """Positions only, at 250 Hz, of the order-3 move: the quintic spline's derivatives follow ruckig's (within its O(h^(6-n)) error)."""
    traj = ruckig_profile(1.0, 0.2, 0.05, 0.05)
    t = np.arange(0, 12.0, 1 / 250)
    x = np.array([traj.at_time(min(max(ti - 0.5, 0.0), traj.duration))[0][0] for ti in t])
    _write_csv(tmp_path / "p.csv", t, {"position": x})
    s = ffbench.from_dict({"duration": 14.0, "trajectory": {"kind": "file", "path": str(tmp_path / "p.csv")}})
    res = ffbench.run(s)
    ticks = res.trace.t
    v_ref = np.array([traj.at_time(min(max(ti - 0.5, 0.0), traj.duration))[1][0] if 0.5 <= ti <= 0.5 + traj.duration else 0.0 for ti in ticks])
    assert np.max(np.abs(res.trace["setpoint_velocity"] - v_ref)) < 1e-3 * 0.2
    after = ticks > 12.0
    assert np.all(res.trace["setpoint"][after] == x[-1]) and np.all(res.trace["setpoint_velocity"][after] == 0), "holds the last value"


@pytest.mark.parametrize("text, needle", [
    ("t,position\n0,0\n1,1\n0.5,2\n", "t must increase"),
    ("t,position\n0,0\n1,nan\n", "NaN or infinite"),
    ("t,speed\n0,0\n1,1\n", "unknown column 'speed'"),
    ("t\n0\n1\n", "missing column 'position'"),
    ("t,position,acceleration\n0,0,0\n1,1,0\n", "without velocity"),
    # the line named is the file's line, comment and blank lines counted (it counted samples only)
    ("# job\n\nt,position\n# start\n0,0\n\n1,nan\n", "bad.csv: line 7: NaN or infinite"),
    ("# job\nt,position\n0,0\n# back\n1,1\n0.5,2\n", "(line 6)"),
    ("# job\nt,position\n0,0\n\n1,x\n", "bad.csv: line 5: not a number in '1,x'"),
    ("# job\nt,position\n0,0\n# back\n1\n", "bad.csv: line 5: 1 values for 2 columns"),
    ("t;position\n0;0\n1;1\n", "separated by commas"),
])
def test_bad_csv_setpoints_get_one_line(tmp_path, text, needle):
    (tmp_path / "bad.csv").write_text(text)
    (tmp_path / "s.toml").write_text('duration = 1.0\n[trajectory]\nkind = "file"\npath = "bad.csv"\n')
    proc = subprocess.run([sys.executable, "-m", "ffbench", "run", str(tmp_path / "s.toml"), "--no-rrd"], capture_output=True, text=True, cwd=tmp_path)
    assert proc.returncode == 2 and needle in proc.stderr and len(proc.stderr.strip().splitlines()) == 1, proc.stderr


def test_a_sequence_is_ruckigs_moves_one_after_the_other():
    moves = [{"distance": 0.5}, {"distance": -0.2, "max_velocity": 0.1, "pause": 1.0}, {"distance": 0.3, "order": 3}]
    s = ffbench.from_dict({"duration": 30.0, "trajectory": {"kind": "sequence", "start": 0.5, "pause": 0.25, "moves": moves}})
    res = ffbench.run(s)
    r = res.trace["setpoint"]
    durations = [ruckig_profile(0.5, 0.2, 0.05).duration, ruckig_profile(-0.2, 0.1, 0.05).duration, ruckig_profile(0.3, 0.2, 0.05, 0.05).duration]
    ends = np.cumsum([0.5 + durations[0], 0.25 + durations[1], 1.0 + durations[2]])
    for end, pos in zip(ends, (0.5, 0.3, 0.6)):
        k = int(round(end * 1000)) + 1
        assert abs(r[k] - pos) < 1e-12 and res.trace["setpoint_velocity"][k] == 0.0, (end, r[k], pos)
    assert abs(res.metrics["move_time"] - (ends[-1] - 0.5)) <= 1e-3


def test_a_measured_step_on_the_actuated_mass_is_cancelled():
    base = {"duration": 4.0, "plant": {"mass": 1.0}, "trajectory": {"order": 2, "distance": 0.1, "max_velocity": 0.2, "max_acceleration": 1.0},
            "feedforward": {"kfa": 1.0}}
    step = {"kind": "step", "force": 0.5, "start": 1.0}
    unmeasured = ffbench.run(ffbench.from_dict({**base, "disturbance": [step]}))
    measured = ffbench.run(ffbench.from_dict({**base, "disturbance": [{**step, "measured": True}]}))
    # Without compensation the step settles to F / kp = 0.5 / 40 = 0.0125 m (closed form, PD).
    assert unmeasured.metrics["final_error"] == pytest.approx(0.5 / 40, rel=1e-3)
    assert measured.metrics["max_abs_error"] * 100 <= unmeasured.metrics["max_abs_error"]
    tr = measured.trace
    assert np.all(tr["force_disturbance"][tr.t >= 1.0] == 0.5) and np.all(tr["force_disturbance"][tr.t < 1.0] == 0.0)


def test_a_disturbance_on_the_load_is_only_partly_cancelled():
    two = {"duration": 10.0, "plant": {"model": "two_mass"}, "feedforward": {"mode": "model"},
           "trajectory": {"order": 4, "distance": 0.1, "max_velocity": 0.2, "max_acceleration": 1.0, "max_jerk": 5, "max_snap": 50}}
    step = {"kind": "step", "force": 0.5, "start": 4.0, "on": "b"}
    unmeasured = ffbench.run(ffbench.from_dict({**two, "disturbance": [step]}))
    measured = ffbench.run(ffbench.from_dict({**two, "disturbance": [{**step, "measured": True}]}))
    k = 15.0
    # Unmeasured: A is pushed back by F / kp and the spring stretches by F / k (closed form, statics).
    assert unmeasured.metrics["final_error_b"] == pytest.approx(0.5 / 40 + 0.5 / k, rel=2e-2)
    # Measured: statics cancelled (the spring's static inverse), the transient remains.
    assert measured.metrics["final_error_b"] < 1e-3 * unmeasured.metrics["final_error_b"] * 10
    assert measured.metrics["max_abs_error_b"] > 0.1 * unmeasured.metrics["max_abs_error_b"], "B's transient cannot be cancelled by a force on A"


def test_ripple_is_position_dependent_and_a_sine_is_the_closed_form():
    base = {"duration": 3.0, "trajectory": {"order": 1, "distance": 0.2, "max_velocity": 0.1}}
    res = ffbench.run(ffbench.from_dict({**base, "disturbance": [{"kind": "ripple", "force": 0.2, "pitch": 0.01, "phase": 0.3}]}))
    tr = res.trace
    np.testing.assert_allclose(tr["force_disturbance"], 0.2 * np.sin(2 * math.pi * tr["position"] / 0.01 + 0.3), atol=1e-12)
    res = ffbench.run(ffbench.from_dict({**base, "disturbance": [{"kind": "sine", "force": 0.3, "frequency": 2.0, "start": 1.0}]}))
    t = res.trace.t
    np.testing.assert_allclose(res.trace["force_disturbance"], 0.3 * np.sin(2 * math.pi * 2.0 * (t - 1.0)) * (t >= 1.0), atol=1e-12)


class Observer:
    """A law that records its own signal."""

    def reset(self, info):
        self.info = info

    def __call__(self, k, r):
        self.info.record("seen", r.position * 2)
        return 40 * (r.reference - r.position) + 8 * (r.reference_velocity - r.velocity)


def test_a_law_records_its_own_signals_as_user_columns():
    res = ffbench.run(ffbench.load(SCENARIOS / "notes-pd-order2.toml"), controller=Observer())
    np.testing.assert_array_equal(res.trace["user_seen"], 2 * res.trace["sensor_position"])


class Fails:
    def __init__(self, at: int, value: object = None) -> None:
        self.at, self.value = at, value

    def __call__(self, k, r):
        if k == self.at:
            if self.value is None:
                raise RuntimeError("the observer diverged")
            return self.value
        return 0.0


@pytest.mark.parametrize("value, needle", [(None, "raised RuntimeError: the observer diverged"), (math.nan, "not a finite force"),
                                           (math.inf, "not a finite force"), ("1", "not a number"), ([1.0], "not a number")])
def test_a_failing_law_names_the_tick_and_keeps_the_trace(value, needle):
    s = ffbench.load(SCENARIOS / "notes-pd-order2.toml")
    with pytest.raises(ffbench.UserCodeError, match=needle) as info:
        ffbench.run(s, controller=Fails(1234, value))
    assert "tick 1234 (t = 1.234 s)" in str(info.value)
    assert len(info.value.result.trace) == 1234


def test_a_failing_law_from_the_cli_is_one_line_and_keeps_the_outputs(tmp_path):
    (tmp_path / "law.py").write_text("class Bad:\n    def __call__(self, k, r):\n        if k == 500:\n            raise ValueError('boom')\n        return 0.0\n")
    (tmp_path / "s.toml").write_text((SCENARIOS / "notes-pd-order2.toml").read_text().replace("[controller]", '[controller]\nlaw = "law.py:Bad"'))
    cmd = [sys.executable, "-m", "ffbench", "run", str(tmp_path / "s.toml"), "--json", "m.json", "--trace", "t.csv"]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert proc.stderr.strip().splitlines() == [f"ffbench: error: {tmp_path / 's.toml'}: controller.law: tick 500 (t = 0.5 s): raised ValueError: boom"]
    assert len((tmp_path / "t.csv").read_text().splitlines()) == 1 + 500
    assert "boom" in json.loads((tmp_path / "m.json").read_text())["failure"]
    assert (tmp_path / "runs" / "s.rrd").exists(), "the recording of the run up to there"
    proc = subprocess.run(cmd + ["--traceback"], capture_output=True, text=True, cwd=tmp_path)
    assert "Traceback" in proc.stderr and "raise ValueError('boom')" in proc.stderr


@pytest.mark.parametrize("change, needle", [
    ('law = "nope.py:X"', "no such file"),
    ('law = "law.py:Missing"', "has no 'Missing'"),
    ('law = "no_such_module_xyz:X"', "cannot import"),
    ('law = "law.py"', "expected 'file.py:Name'"),
    ('law = "law.py:Good"\nparams = {gain = 2}', "does not take these parameters"),
])
def test_bad_law_values_get_one_line_and_exit_2(tmp_path, change, needle):
    (tmp_path / "law.py").write_text("class Good:\n    def __call__(self, k, r):\n        return 0.0\n")
    (tmp_path / "s.toml").write_text((SCENARIOS / "notes-pd-order2.toml").read_text().replace("[controller]", "[controller]\n" + change))
    proc = subprocess.run([sys.executable, "-m", "ffbench", "run", str(tmp_path / "s.toml"), "--no-rrd"], capture_output=True, text=True, cwd=tmp_path)
    assert proc.returncode == 2 and needle in proc.stderr and len(proc.stderr.strip().splitlines()) == 1, proc.stderr


@pytest.mark.parametrize("section, code, setting, status, line", [
    # parameters the law's or the function's signature does not take: the scenario's error (exit 2)
    ("controller", "class Law:\n    def __init__(self, kp):\n        self.kp = float(kp)\n    def __call__(self, k, r):\n        return 0.0\n",
     "nosuch=1", 2, "controller.params: law.py:Law does not take these parameters: got an unexpected keyword argument 'nosuch'"),
    ("feedforward", "def f(sp, plant, gain):\n    return gain * sp.acceleration\n", "nosuch=1", 2,
     "feedforward.params: law.py:f does not take these parameters: got an unexpected keyword argument 'nosuch'"),
    ("feedforward", "def f(sp):\n    return sp.acceleration\n", None, 2,
     "feedforward.function: law.py:f must take (setpoint, plant, **params): too many positional arguments"),
    # parameters that fit, with a value the user's own code cannot use: that code failing (exit 1), not "does not take"
    ("controller", "class Law:\n    def __init__(self, kp):\n        self.kp = float(kp)\n    def __call__(self, k, r):\n        return 0.0\n",
     "kp=[1, 2]", 1, "controller.law: constructing it: raised TypeError: float() argument must be a string or a real number, not 'tuple'"),
    ("feedforward", "def f(sp, plant, gain):\n    return gain * sp.acceleration\n", "gain=nan", 1,
     "feedforward.function: before the run: returned nan at tick 0 (t = 0 s): forces must be finite"),
])
def test_a_laws_and_a_functions_parameters_are_told_from_their_code_failing(tmp_path, section, code, setting, status, line):
    """A TypeError raised inside the user's constructor is not "does not take these parameters" (it said so for kp = [1, 2]),
    and an unknown feedforward parameter is refused as a law's is (it was exit 1, "raised TypeError"); the value a
    function returned is printed as a number (it said np.float64(nan))."""
    (tmp_path / "law.py").write_text(code)
    use = 'law = "law.py:Law"\nparams = {kp = 1.0}' if section == "controller" else 'mode = "function"\nfunction = "law.py:f"' + ("\nparams = {gain = 1.0}" if "gain" in code else "")
    (tmp_path / "s.toml").write_text(f"duration = 0.2\n[{section}]\n{use}\n")
    extra = ["--set", f"{section}.params.{setting}"] if setting else []
    proc = subprocess.run([sys.executable, "-m", "ffbench", "run", "s.toml", "--no-rrd", *extra], capture_output=True, text=True, cwd=tmp_path)
    assert (proc.returncode, proc.stderr.strip().splitlines()) == (status, [f"ffbench: error: s.toml: {line}"]), proc.stderr


def test_bad_feedforward_function_values_get_one_line(tmp_path):
    for text, needle in (('mode = "function"', "needs feedforward.function"), ('mode = "function"\nfunction = "ff.py:nope"', "has no 'nope'"),
                         ('function = "ff.py:f"', 'mode must be "function"')):
        (tmp_path / "ff.py").write_text("def f(sp, plant):\n    return sp.acceleration\n")
        (tmp_path / "s.toml").write_text("duration = 1.0\n[feedforward]\n" + text + "\n")
        proc = subprocess.run([sys.executable, "-m", "ffbench", "run", str(tmp_path / "s.toml"), "--no-rrd"], capture_output=True, text=True, cwd=tmp_path)
        assert proc.returncode == 2 and needle in proc.stderr, proc.stderr


def test_a_setpoint_object_from_python():
    class Ramp:
        end = 2.0

        def sample(self, t):
            from ffbench.plan.setpoint import Samples

            t = np.asarray(t, dtype=float)
            p = np.clip(t - 1.0, 0.0, 1.0) * 0.1
            v = np.where((t >= 1.0) & (t < 2.0), 0.1, 0.0)
            z = np.zeros_like(t)
            return Samples(t, p, v, z, z, z)

    res = ffbench.run(ffbench.from_dict({"duration": 3.0, "plant": {"mass": 1.0, "viscous": 0.0, "coulomb": 0.0}}), setpoint=Ramp())
    # Reference: the PD loop (kp 40, kv 8) on the exactly discretised mass, driven by the same ramp.
    t = res.trace.t
    ramp = Ramp().sample(t)
    A, B = sliding_mass(1.0, 0.0)
    X = sampled_loop(A, B, 1000.0, ramp.position, ramp.velocity, np.zeros(len(t)), 40.0, 8.0)
    np.testing.assert_allclose(res.trace["position"], X[:, 0], atol=1e-12, err_msg="the user's setpoint drives the loop")
    with pytest.raises(TypeError, match="setpoint: expected an object with .end"):
        ffbench.run(ffbench.from_dict({"duration": 1.0}), setpoint=object())


def test_api_types_are_checked():
    s = ffbench.load(SCENARIOS / "notes-pd-order2.toml")
    with pytest.raises(TypeError, match="expected an ffbench Scenario"):
        ffbench.run(str(SCENARIOS / "notes-pd-order2.toml"))
    with pytest.raises(TypeError, match="list of 'KEY=VALUE' strings"):
        ffbench.load(SCENARIOS / "notes-pd-order2.toml", "controller.kp=1")
    with pytest.raises(ffbench.InputError, match="learned"):
        ffbench.run(s, learned=np.zeros(3))
    with pytest.raises(ffbench.InputError, match="noslip"):
        s.replace(physics=s.physics.__class__(noslip_iterations=2**200))
    with pytest.raises(ffbench.InputError, match="controller.kp"):
        s.with_overrides({"controller.kp": -1.0})


def test_user_signals_and_disturbances_are_in_the_recording(tmp_path):
    """signals/user/<name> and signals/force/disturbance, sample for sample equal to the trace (read back from the file)."""
    from rrd import scalars

    s = ffbench.load(SCENARIOS / "notes-pd-order2.toml", ["duration=2"])
    s = s.with_overrides(disturbance=[{"kind": "step", "force": 0.3, "start": 1.0}])
    result = ffbench.run(s, controller=Observer())
    path = ffbench.record([result], tmp_path / "r.rrd")
    got = scalars(path)
    np.testing.assert_array_equal(got["signals/user/seen"][1], result.trace["user_seen"])
    np.testing.assert_array_equal(got["signals/force/disturbance"][1], result.trace["force_disturbance"])
    np.testing.assert_allclose(got["signals/force/disturbance"][0], result.trace.t, atol=1e-9)


#: A PD law whose gains are its constructor's keyword arguments.
PD_LAW = """\
class PD:
    def __init__(self, kp=40.0, kv=8.0):
        self.kp, self.kv = kp, kv

    def __call__(self, k, r):
        return self.kp * (r.setpoint - r.position) + self.kv * (r.setpoint_velocity - r.velocity)
"""


def test_set_reaches_a_laws_params(tmp_path):
    """--set controller.params.kp=400 sets one keyword argument of the user's law (it was "unknown key"): the PD law with
    kp 400 is the built-in PD with kp 400, and the other params stay as the file has them."""
    (tmp_path / "law.py").write_text(PD_LAW)
    base = 'duration = 1.0\n[trajectory]\ndistance = 0.05\nmax_velocity = 0.2\nmax_acceleration = 1.0\nstart = 0.1\n'
    (tmp_path / "law.toml").write_text(base + '[controller]\nlaw = "law.py:PD"\nparams = {kv = 20.0}\n')
    (tmp_path / "pd.toml").write_text(base + "[controller]\nkp = 400.0\nkv = 20.0\n")
    s = ffbench.load(tmp_path / "law.toml", ["controller.params.kp=400"])
    assert s.controller.params == {"kv": 20.0, "kp": 400.0}
    own, builtin = ffbench.run(s), ffbench.run(ffbench.load(tmp_path / "pd.toml"))
    assert np.max(np.abs(own.trace["position"] - builtin.trace["position"])) <= 1e-12, "the law with its params set is the built-in PD"
    with pytest.raises(ffbench.InputError, match="controller.params: only with controller.law"):
        ffbench.load(tmp_path / "pd.toml", ["controller.params.kp=1"])


def test_a_file_set_on_a_shipped_scenario_is_the_users(tmp_path, monkeypatch):
    """--set controller.law=law.py:PD on a shipped scenario looked for law.py in the installed package's scenarios
    folder; it is the user's, in the working folder (no shipped scenario reads a file)."""
    (tmp_path / "law.py").write_text(PD_LAW)
    monkeypatch.chdir(tmp_path)
    builtin = ffbench.load("notes-pd-order1")
    c = builtin.controller
    s = ffbench.load("notes-pd-order1", ["controller.law=law.py:PD", f"controller.params.kp={c.kp!r}", f"controller.params.kv={c.kv!r}"])
    assert s.controller.law == f"{tmp_path / 'law.py'}:PD", s.controller.law
    a, b = ffbench.run(s).trace["position"], ffbench.run(builtin).trace["position"]
    assert np.max(np.abs(a - b)) <= 1e-12
    with pytest.raises(ffbench.InputError, match=f"no such file '{tmp_path / 'missing.py'}'"):
        ffbench.run(ffbench.load("notes-pd-order1", ["controller.law=missing.py:PD"]))
