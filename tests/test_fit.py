"""ffbench fit on logs from an independent simulator (tests/fitlogs.py: exact stick-slip stage, exact ZOH two-mass).

The truth is the simulator's parameters; the bounds are the issue's (#20): stage mass, viscous, Coulomb within
1 %, two-mass masses and stiffness within 1 %, viscous within 5 %, coupling damping within 20 %, the delay
exact, each fit within 120 s.
"""

from __future__ import annotations

import json
import time
import tomllib

import numpy as np
import pytest

import fitlogs
from ffbench.analysis import fit as fit_mod
from ffbench.cli import main

STAGE = {"mass": 2.0, "viscous": 5.0, "coulomb": 3.0}
STAGE_DELAY = 3


@pytest.fixture(scope="module")
def stage(tmp_path_factory):
    """The stage log fitted once through the CLI, with --json and --write."""
    d = tmp_path_factory.mktemp("stage")
    cols = fitlogs.stage_log(m=STAGE["mass"], b=STAGE["viscous"], fc=STAGE["coulomb"], delay=STAGE_DELAY, duration=12.0)
    log = fitlogs.write_log(d / "stage.csv", cols, {"rate": 1000, "units": "m"})
    t0 = time.perf_counter()
    code = main(["fit", str(log), "--json", str(d / "fit.json"), "--write", str(d / "fitted.toml"), "--plot", str(d / "fit.png"), "--rrd", str(d / "fit.rrd")])
    seconds = time.perf_counter() - t0
    assert code == 0
    return d, log, json.loads((d / "fit.json").read_text()), seconds


def test_stage_recovers_the_independent_truth(stage):
    d, log, out, seconds = stage
    for name, true in STAGE.items():
        p = out["parameters"][name]
        assert abs(p["value"] - true) <= 0.01 * true, f"{name}: fitted {p['value']:.6g}, true {true:g} (1 % bound)"
        assert p["determined"], f"{name} reported not determined"
        assert p["low"] <= true <= p["high"], f"{name}: the 95 % interval [{p['low']:.6g}, {p['high']:.6g}] misses the truth {true:g}"
    assert out["delay"]["ticks"] == STAGE_DELAY, f"delay {out['delay']['ticks']} ticks, true {STAGE_DELAY}"
    assert out["delay"]["value"] == pytest.approx(STAGE_DELAY / 1000, abs=1e-9)
    costs = {int(k): v for k, v in out["delay"]["cost"].items()}
    assert min(costs, key=costs.get) == STAGE_DELAY and len(costs) >= 3, f"cost per candidate: {costs}"
    assert out["fit_percent"] > 95, f"validation fit {out['fit_percent']:.2f} %"
    assert seconds < 120, f"the fit took {seconds:.0f} s"
    assert (d / "fit.png").stat().st_size > 0 and (d / "fit.rrd").stat().st_size > 0


def test_written_scenario_runs_and_replays_the_log(stage, capsys):
    """The written scenario loads and runs; the log's forces replayed into its plant give a % fit above 95 (the whole log)."""
    d, log, out, _ = stage
    from ffbench import plant as plant_mod
    from ffbench.sim import runner

    s = runner.load(d / "fitted.toml")
    for name in STAGE:
        assert getattr(s.plant, name) == pytest.approx(out["parameters"][name]["value"], rel=1e-12)
    assert s.controller.delay == pytest.approx(STAGE_DELAY / 1000)
    result = runner.run(s)
    assert np.isfinite(result.metrics["max_abs_error"]), result.metrics
    vary = tomllib.loads((d / "fitted.toml").read_text())["sweep"]["vary"]
    assert set(vary) == {f"plant.{k}" for k in STAGE}
    # the replay into the written scenario's own plant (plant.build of it: its values and its physics)
    class Written(fit_mod.Simulator):
        def model(self, theta):
            return plant_mod.build(s)

    values = {k: getattr(s.plant, k) for k in STAGE}
    meas, sim = fit_mod.replay("sliding_mass", values, fit_mod.read_log(log), round(s.controller.delay * s.controller.rate),
                               sim=Written("sliding_mass", s.controller.rate, False))
    pct = fit_mod.percent_fit(meas[:, 0], sim[:, 0])
    assert pct > 95, f"replay of the whole log into the fitted plant: {pct:.2f} % fit"
    assert main(["sweep", str(d / "fitted.toml"), "--samples", "2", "--workers", "1", "--no-progress"]) == 0


def test_two_mass_recovers_the_independent_truth(tmp_path):
    truth = {"mass_a": 1.0, "mass_b": 0.5, "stiffness": 400.0, "damping": 0.8, "viscous": 2.0}
    cols = fitlogs.two_mass_log(ma=1.0, mb=0.5, k=400.0, c=0.8, b=2.0, delay=2, duration=12.0)
    log = fit_mod.read_log(fitlogs.write_log(tmp_path / "two.csv", cols, {"rate": 1000}))
    t0 = time.perf_counter()
    r = fit_mod.fit(log, "two_mass")
    seconds = time.perf_counter() - t0
    print(f"two_mass: {r.values}, delay {r.delay_ticks}, costs {r.costs}, fit {r.outputs}, {seconds:.0f} s",
          {k: (p.low, p.high) for k, p in r.parameters.items()})
    bounds = {"mass_a": 0.01, "mass_b": 0.01, "stiffness": 0.01, "viscous": 0.05, "damping": 0.2}
    for name, true in truth.items():
        v = r.parameters[name].value
        assert abs(v - true) <= bounds[name] * true, f"{name}: fitted {v:.6g}, true {true:g} ({bounds[name]:.0%} bound)"
    assert r.delay_ticks == 2, f"delay {r.delay_ticks}, costs {r.costs}"
    # the simulator has no Coulomb friction: the fit must not present a level as known
    c = r.parameters["coulomb"]
    assert not c.determined and c.low <= 0.0, f"coulomb (truth 0) reported as {c}"
    assert seconds < 120, f"the fit took {seconds:.0f} s"


def _log(path, rows, header="t,force,position", keys=("# rate = 1000",)):
    path.write_text("\n".join([*keys, header, *(",".join(str(v) for v in r) for r in rows)]) + "\n")
    return path


@pytest.mark.parametrize("case, needle", [
    ("missing", "position: missing column"),
    ("nan", "force: NaN"),
    ("monotone", "t: not increasing"),
    ("irregular", "t: irregular"),
    ("short", "too short"),
    ("still", "never changes"),
    ("rate", "rate: 500 Hz"),
    ("rad", "units: the log is in rad, but the plant moves in m"),
    ("furlong", "units: 'furlong' is not a unit"),
    ("pairs", "units: names the joint 'a', which the plant does not have (it has one"),
    ("kp", "kp: not a number: 'fast'"),
    ("kv", "kv: -3: the written scenario's gain must be a finite number > 0"),
    ("huge", "force: 1e+300 at sample 6 (t = 0.005 s): beyond MuJoCo's limit"),  # it fitted a mass of 1e298 kg, with numpy's warnings
    ("text", "line 8: not a number in '0.005,x,0.0'"),  # the file's line, the rate line counted (it said line 7)
    ("ragged", "line 9: 2 values for 3 columns"),  # the file's line, the comment and blank line counted (it said line 7)
])
def test_bad_logs_one_line_exit_2(tmp_path, capsys, case, needle):
    t = np.arange(2000) / 1000.0
    rows = [[ti, np.sin(50 * ti), 1e-3 * np.sin(ti)] for ti in t]
    header, keys = "t,force,position", ("# rate = 1000",)
    if case == "missing":
        header, rows = "t,force,pos", rows
    elif case == "nan":
        rows[5][1] = float("nan")
    elif case == "monotone":
        rows[7][0] = rows[6][0]
    elif case == "irregular":
        rows[9][0] += 0.0004
    elif case == "short":
        rows = rows[:300]
    elif case == "still":
        rows = [[r[0], r[1], 0.0] for r in rows]
    elif case == "rate":
        keys = ("# rate = 500",)
    elif case in ("rad", "furlong", "pairs"):
        keys += ("# units = " + {"rad": "rad", "furlong": "furlong", "pairs": "a m, b m"}[case],)
    elif case in ("kp", "kv"):
        keys += ("# kp = fast",) if case == "kp" else ("# kv = -3",)
    elif case == "huge":
        rows[5][1] = 1e300
    elif case == "text":
        rows[5] = [0.005, "x", 0.0]
    elif case == "ragged":
        rows[4:5] = [["# a comment"], [""], [0.004, 1.0]]
    path = _log(tmp_path / f"{case}.csv", rows, header, keys)
    assert main(["fit", str(path), "--no-rrd"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(path) in err and needle in err, err


def test_experiment_plan_covers_the_band_and_both_directions(tmp_path, capsys):
    """The plan's excitation has its power inside the band it states, up past the loop's bandwidth; the move goes both ways."""
    out = tmp_path / "plan.csv"
    assert main(["experiment", "flex-order4-model", "--out", str(out), "--duration", "8"]) == 0
    text = out.read_text()
    keys = dict(line[1:].split("=", 1) for line in text.splitlines() if line.startswith("#"))
    keys = {k.strip(): v.strip() for k, v in keys.items()}
    lo, hi = (float(x) for x in keys["band"].split(" Hz")[0].split(".."))
    data = np.loadtxt(out, delimiter=",", comments="#", skiprows=6)
    t, sp, u = data[:, 0], data[:, 1], data[:, 2]
    assert np.allclose(np.diff(t), 1 / float(keys["rate"]))
    assert np.sqrt(np.mean(u**2)) == pytest.approx(float(keys["excitation_rms"]), rel=1e-6)
    spectrum = np.abs(np.fft.rfft(u[: 8000])) ** 2
    f = np.fft.rfftfreq(8000, 1 / float(keys["rate"]))
    inside = spectrum[(f >= lo - 1e-9) & (f <= hi + 1e-9)].sum() / spectrum.sum()
    assert inside > 0.999, f"{inside:.4f} of the power inside {lo}..{hi} Hz"
    # flex-order4-model: ma 1, mb 0.5, k 15, kp 200. Its resonance sqrt(k (ma + mb) / (ma mb)) / 2 pi and five
    # times the loop's bandwidth sqrt(kp / (ma + mb)) / 2 pi lie inside the band.
    resonance, loop = np.sqrt(15 * 1.5 / 0.5) / (2 * np.pi), np.sqrt(200 / 1.5) / (2 * np.pi)
    assert lo <= resonance <= hi and hi >= 5 * loop, (lo, hi, resonance, loop)
    v = np.diff(sp)
    assert v.max() > 0 and v.min() < 0, "the move goes one way only"


def test_mjcf_params_recover_the_stage(tmp_path, capsys):
    """An MJCF with --param (body mass, joint damping and frictionloss via MjSpec) on the independent stage log."""
    from ffbench.resources import MODELS_DIR

    cols = fitlogs.stage_log(m=STAGE["mass"], b=STAGE["viscous"], fc=STAGE["coulomb"], delay=STAGE_DELAY, duration=8.0, seed=3)
    log = fitlogs.write_log(tmp_path / "stage.csv", cols, {"rate": 1000})
    xml = MODELS_DIR / "sliding_mass" / "sliding_mass.xml"
    args = ["fit", str(log), "--plant", str(xml), "--param", "carriage.mass", "--param", "slide.damping", "--param", "slide.frictionloss",
            "--max-delay", "6", "--json", str(tmp_path / "fit.json"), "--no-rrd"]
    assert main(args) == 0
    out = json.loads((tmp_path / "fit.json").read_text())
    for name, true in (("carriage.mass", STAGE["mass"]), ("slide.damping", STAGE["viscous"]), ("slide.frictionloss", STAGE["coulomb"])):
        v = out["parameters"][name]["value"]
        assert abs(v - true) <= 0.01 * true, f"{name}: fitted {v:.6g}, true {true:g} (1 % bound)"
    assert out["delay"]["ticks"] == STAGE_DELAY
    assert main(["fit", str(log), "--plant", str(xml), "--param", "carriage.inertia", "--no-rrd"]) == 2
    assert "carriage.inertia" in capsys.readouterr().err


def test_hinge_recovers_the_independent_truth_in_rad(tmp_path):
    """--plant hinge: a rotary inertia (the built-in `hinge` model). The independent log is the stage's exact
    stick-slip simulation with the inertia for the mass (the same equations in rad, N m, kg m^2), scaled by 1/100."""
    truth = {"inertia": 0.02, "viscous": 0.05, "coulomb": 0.03}
    cols = fitlogs.stage_log(m=truth["inertia"], b=truth["viscous"], fc=truth["coulomb"], delay=2, duration=12.0, rms=0.06)
    log = fitlogs.write_log(tmp_path / "hinge.csv", cols, {"rate": 1000, "units": "rad"})
    code = main(["fit", str(log), "--plant", "hinge", "--json", str(tmp_path / "fit.json"), "--write", str(tmp_path / "fitted.toml"), "--no-rrd"])
    assert code == 0
    out = json.loads((tmp_path / "fit.json").read_text())
    for name, true in truth.items():
        p = out["parameters"][name]
        assert abs(p["value"] - true) <= 0.01 * true, f"{name}: fitted {p['value']:.6g}, true {true:g} (1 % bound)"
        assert p["low"] <= true <= p["high"], f"{name}: the 95 % interval [{p['low']:.6g}, {p['high']:.6g}] misses the truth {true:g}"
    assert out["delay"]["ticks"] == 2
    from ffbench import plant as plant_mod
    from ffbench.sim import runner

    s = runner.load(tmp_path / "fitted.toml")
    built = plant_mod.build(s)
    assert s.plant.model == "hinge" and built.rotary and built.units == ("rad",), "the written scenario is on the rotary plant"
    for key, value in out["parameters"].items():
        assert getattr(s.plant, key) == pytest.approx(value["value"]), f"the written plant's {key} is the fitted one"
    assert not runner.run(s).diverged


def test_the_experiment_played_on_ffbenchs_own_plant_is_fitted_back(tmp_path):
    """The whole loop of #20 inside ffbench: `experiment` plans the move and the multisine, ffbench's own MuJoCo stage
    (PD at 1 kHz, 3 ticks of delay, a 1 um encoder, exact Coulomb friction) plays it, its trace is the log, and
    `fit` recovers the stage's parameters and delay."""
    from ffbench.analysis import experiment
    from ffbench.sim import runner

    raw = {"duration": 12.0, "plant": {"model": "sliding_mass", **STAGE}, "physics": {"friction": "stiff"},
           "trajectory": {"distance": 0.1, "max_velocity": 0.2, "max_acceleration": 2.0},
           "controller": {"rate": 1000.0, "kp": 2 * (2 * np.pi * 8) ** 2, "kv": 2 * 0.7 * 2 * (2 * np.pi * 8) * 2, "delay": 0.003},
           "sensor": {"resolution": 1e-6}}
    s = runner.from_dict(raw)
    t, setpoint, excitation, _ = experiment.plan(s, duration=12.0)
    path = tmp_path / "setpoint.csv"
    path.write_text("t,position\n" + "\n".join(f"{a:.9g},{b:.12g}" for a, b in zip(t, setpoint)) + "\n")
    played = runner.from_dict({**raw, "trajectory": {"kind": "file", "path": str(path)}})
    r = runner.run(played, excitation=excitation[: played.n_ticks])
    assert not r.diverged
    tr = r.trace
    log = fitlogs.write_log(tmp_path / "log.csv", {"t": tr["t"], "force": tr["force_command"], "position": tr["sensor_position"]},
                            {"rate": 1000, "units": "m"})
    assert main(["fit", str(log), "--json", str(tmp_path / "fit.json"), "--no-rrd"]) == 0
    out = json.loads((tmp_path / "fit.json").read_text())
    for name, true in STAGE.items():
        p = out["parameters"][name]
        assert abs(p["value"] - true) <= 0.01 * true, f"{name}: fitted {p['value']:.6g}, true {true:g} (1 % bound)"
    assert out["delay"]["ticks"] == 3
    assert out["fit_percent"] > 95


@pytest.mark.parametrize("model, extra, unit", [("hinge", {"inertia": 0.02}, "rad"), ("two_inertia", {}, "rad"), ("sliding_mass", {}, "m")])
def test_the_experiment_plan_names_the_plants_unit(model, extra, unit):
    """The plan's `units` key comes from the plant's joints (a hinge is rad, as fit reads it back)."""
    from ffbench.analysis import experiment
    from ffbench.sim import runner

    s = runner.from_dict({"duration": 2.0, "plant": {"model": model, **extra}, "trajectory": {"distance": 0.1, "max_velocity": 0.2, "max_acceleration": 2.0}})
    assert experiment.plan(s, 4.0)[3]["units"] == unit


ARM_TRUTH = {"link1.mass": 1.2, "link2.mass": 0.6, "shoulder.damping": 0.05, "elbow.damping": 0.03}


def test_an_arm_of_two_joints_is_fitted_from_its_log(tmp_path, capsys):
    """A log of several joints (force_<joint>, position_<joint>): the planar two-link arm of tests/fitlogs.py, simulated
    independently (its Lagrange equations, RK4), fitted from an MJCF that starts 17-60 % off: both link masses and
    both joints' damping within 1 % and inside their intervals, the delay exact, each encoder above 95 % fit; --write
    gives the fitted MJCF beside a scenario that runs it with inverse-dynamics feedforward."""
    log = fitlogs.write_log(tmp_path / "arm.csv", fitlogs.arm_log(**{"m1": 1.2, "m2": 0.6, "b1": 0.05, "b2": 0.03, "delay": 2}), {"rate": 1000})
    xml = tmp_path / "arm.xml"
    xml.write_text(fitlogs.arm_mjcf(1.0, 0.5, 0.02, 0.02))
    params = [a for k in ARM_TRUTH for a in ("--param", k)]
    out_dir = tmp_path / "out"
    t0 = time.perf_counter()
    code = main(["fit", str(log), "--plant", str(xml), *params, "--max-delay", "5", "--json", str(tmp_path / "fit.json"),
                 "--write", str(out_dir / "fitted.toml"), "--plot", str(tmp_path / "fit.png"), "--no-rrd"])
    seconds = time.perf_counter() - t0
    assert code == 0
    out = json.loads((tmp_path / "fit.json").read_text())
    for name, true in ARM_TRUTH.items():
        p = out["parameters"][name]
        assert abs(p["value"] - true) <= 0.01 * true, f"{name}: fitted {p['value']:.6g}, true {true:g} (1 % bound)"
        assert p["low"] <= true <= p["high"], f"{name}: the 95 % interval [{p['low']:.6g}, {p['high']:.6g}] misses the truth {true:g}"
    assert out["delay"]["ticks"] == 2
    assert set(out["outputs"]) == {"position_shoulder", "position_elbow"}
    assert all(o["fit_percent"] > 95 and o["unit"] == "rad" for o in out["outputs"].values()), out["outputs"]
    assert seconds < 120, f"the fit took {seconds:.0f} s"
    # the written scenario: the fitted MJCF beside it, with the fitted values, and it runs
    from ffbench import plant as plant_mod
    from ffbench.sim import runner

    s = runner.load(out_dir / "fitted.toml")
    built = plant_mod.build(s)
    assert built.joints == ("shoulder", "elbow") and s.feedforward.mode == "model"
    m = built.model
    assert m.body("link1").mass[0] == pytest.approx(out["parameters"]["link1.mass"]["value"])
    assert m.dof_damping[m.joint("elbow").dofadr[0]] == pytest.approx(out["parameters"]["elbow.damping"]["value"])
    assert not runner.run(s).diverged
    assert "no [sweep]" in capsys.readouterr().out
    # a log without one joint's column: one line naming it
    cols = fitlogs.arm_log(duration=2.0)
    del cols["position_elbow"]
    bad = fitlogs.write_log(tmp_path / "bad.csv", cols, {"rate": 1000})
    assert main(["fit", str(bad), "--plant", str(xml), *params, "--no-rrd"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "position_elbow: missing column" in err, err


def test_the_experiment_of_an_arm_played_by_ffbench_is_fitted_back(tmp_path):
    """#20 for several joints inside ffbench: `experiment` plans a move and an uncorrelated multisine per joint,
    ffbench's own engine plays them on the two-link arm's MJCF (PD per joint, 2 ticks of delay, 1 urad encoders),
    its trace is the log (force_<joint>, position_<joint>), and `fit` from an MJCF 17-60 % off recovers both
    link masses and both joints' damping within 1 % and the delay exactly."""
    from ffbench.analysis import experiment
    from ffbench.sim import runner

    truth = tmp_path / "arm.xml"
    truth.write_text(fitlogs.arm_mjcf(1.2, 0.6, 0.05, 0.03))
    wn = 2 * np.pi * 5.0
    inertia = np.array([0.15, 0.02])
    raw = {"duration": 10.0, "plant": {"model": str(truth)}, "physics": {"friction": "stiff"},
           "trajectory": {"target": [0.8, -0.6], "max_velocity": [1.0, 1.0], "max_acceleration": [4.0, 4.0], "max_jerk": [40.0, 40.0]},
           "controller": {"rate": 1000.0, "kp": list(inertia * wn**2), "kv": list(2 * 0.7 * inertia * wn), "delay": 0.002},
           "sensor": {"resolution": 1e-6}}
    s = runner.from_dict(raw)
    t, setpoint, excitation, keys = experiment.plan(s, duration=10.0)
    assert setpoint.shape == excitation.shape == (len(t), 2) and keys["joints"] == "shoulder, elbow"
    assert abs(np.corrcoef(excitation.T)[0, 1]) < 0.1, "the joints' excitations must be uncorrelated to separate their responses"
    path = tmp_path / "setpoint.csv"
    path.write_text("t,position_shoulder,position_elbow\n" + "\n".join(f"{a:.9g},{b:.12g},{c:.12g}" for a, (b, c) in zip(t, setpoint)) + "\n")
    played = runner.from_dict({**raw, "trajectory": {"kind": "file", "path": str(path)}})
    r = runner.run(played, excitation=excitation[: played.n_ticks])
    assert not r.diverged
    tr = r.trace
    cols = {"t": tr["t"], **{f"force_{j}": tr[f"force_command_{j}"] for j in ("shoulder", "elbow")},
            **{f"position_{j}": tr[f"sensor_position_{j}"] for j in ("shoulder", "elbow")}}
    log = fitlogs.write_log(tmp_path / "log.csv", cols, {"rate": 1000})
    start = tmp_path / "start.xml"
    start.write_text(fitlogs.arm_mjcf(1.0, 0.5, 0.02, 0.02))
    params = [a for k in ARM_TRUTH for a in ("--param", k)]
    assert main(["fit", str(log), "--plant", str(start), *params, "--max-delay", "5", "--json", str(tmp_path / "fit.json"), "--no-rrd"]) == 0
    out = json.loads((tmp_path / "fit.json").read_text())
    for name, true in ARM_TRUTH.items():
        p = out["parameters"][name]
        assert abs(p["value"] - true) <= 0.01 * true, f"{name}: fitted {p['value']:.6g}, true {true:g} (1 % bound)"
    assert out["delay"]["ticks"] == 2
    assert out["fit_percent"] > 95


def test_mujocos_warnings_during_a_fit_stay_out_of_the_users_folder(tmp_path, monkeypatch, capfd):
    """The optimiser tries parameters that make the trial plant unstable (a two-mass fit of a one-mass log raised 11 "Nan,
    Inf or huge value in QACC" warnings on stderr, and MuJoCo wrote MUJOCO_LOG.TXT into the working folder). A fit
    collects MuJoCo's warnings: here one raised by MuJoCo's own step of a plant pushed with 1e300 N, while the fit runs."""
    import mujoco

    model = mujoco.MjModel.from_xml_string('<mujoco><worldbody><body><joint type="slide"/><geom size="0.1" mass="1"/></body></worldbody></mujoco>')
    data = mujoco.MjData(model)

    def progress(_text: str) -> None:
        data.qfrc_applied[:] = 1e300
        mujoco.mj_step(model, data)  # MuJoCo warns: Nan, Inf or huge value in QACC

    monkeypatch.chdir(tmp_path)
    cols = fitlogs.stage_log(m=STAGE["mass"], b=STAGE["viscous"], fc=STAGE["coulomb"], delay=STAGE_DELAY, duration=4.0)
    log = fit_mod.read_log(fitlogs.write_log(tmp_path / "stage.csv", cols, {"rate": 1000, "units": "m"}))
    fit_mod.fit(log, "sliding_mass", progress=progress)
    assert data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number > 0, "the step did warn"
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists() and "QACC" not in capfd.readouterr().err


def test_a_parameter_given_twice_is_refused(tmp_path, capsys):
    """fit --param carriage.mass twice was fitted as two parameters of one value (found by fuzzing)."""
    cols = fitlogs.stage_log(m=STAGE["mass"], b=STAGE["viscous"], fc=STAGE["coulomb"], delay=STAGE_DELAY, duration=2.0)
    log = fitlogs.write_log(tmp_path / "stage.csv", cols, {"rate": 1000, "units": "m"})
    from ffbench import resources

    mjcf = str(resources.MODELS_DIR / "sliding_mass.xml")
    code = main(["fit", str(log), "--plant", mjcf, "--param", "carriage.mass", "--param", "carriage.mass", "--no-rrd"])
    err = capsys.readouterr().err
    assert code == 2 and "--param: carriage.mass: given twice" in err and len(err.strip().splitlines()) == 1, err


def test_a_key_the_fit_does_not_read_is_named_in_a_note(tmp_path, capsys):
    """`# kP = 40` (a typo of kp) would be ignored without a word; an experiment plan's own keys pass quietly."""
    cols = fitlogs.stage_log(m=STAGE["mass"], b=STAGE["viscous"], fc=STAGE["coulomb"], delay=STAGE_DELAY, duration=3.0)
    log = fitlogs.write_log(tmp_path / "stage.csv", cols, {"rate": 1000, "units": "m", "kP": 40, "band": "0.5 .. 50 Hz", "machine": "X1"})
    assert main(["fit", str(log), "--no-rrd", "--max-delay", "4"]) == 0
    err = capsys.readouterr().err.splitlines()
    notes = [line for line in err if line.strip() and not line.startswith("fit: ")]
    assert len(notes) == 1 and notes[0].startswith(f"note: {log}: keys kP, machine ignored: the fit reads rate, units, kp, kv"), notes
    # and the fit says what it does while it takes its time: the delays it tries, then the final fit at the true delay
    progress = [line for line in err if line.startswith("fit: ")]
    assert progress[0].startswith("fit: ") and "delay candidates 0..4 ticks" in progress[0], progress
    assert any(line.startswith(f"fit: delay {STAGE_DELAY} ticks: cost ") for line in progress) and progress[-1].startswith(f"fit: the final fit: delay {STAGE_DELAY} ticks"), progress


def test_a_robots_units_are_checked_per_joint(tmp_path, capsys):
    """The units key as `ffbench experiment` writes it for several joints ("joint unit, ..."), checked against each joint."""
    cols = fitlogs.arm_log(**{"m1": 1.2, "m2": 0.6, "b1": 0.05, "b2": 0.03, "delay": 2}, duration=3.0)
    log = fitlogs.write_log(tmp_path / "arm.csv", cols, {"rate": 1000, "units": "shoulder rad, elbow m"})
    xml = tmp_path / "arm.xml"
    xml.write_text(fitlogs.arm_mjcf(1.0, 0.5, 0.02, 0.02))
    assert main(["fit", str(log), "--plant", str(xml), "--param", "link1.mass", "--no-rrd"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"ffbench: error: {log}: units: the log is in m, but the joint elbow moves in rad: fitted so, a mass would be an inertia " \
                  "(or the reverse); fit a plant in m", err
