"""What a recording shows, read back from the saved file: a colour and a unit for every series, one view per
quantity and unit, the target body's bounds, the whole plant in the 3D view (issue 18)."""

from __future__ import annotations

import numpy as np
import pytest

from ffbench.plant import robot
from ffbench.outputs.recording import JOINT_ROLES, SERIES
from rrd import blueprint_contents, scalars, static_component, translations, view_properties
from test_recording import record

UNIT = {"rad": {"error": "rad", "position": "rad", "force": "N m"}, "m": {"error": "m", "position": "m", "force": "N"}}


@pytest.fixture(scope="module")
def scara(tmp_path_factory):
    return record(tmp_path_factory.mktemp("scara"), "scara-pd", overrides=["duration=1.2"])


def test_each_joint_its_colour_and_every_series_its_unit(scara):
    path, (res,) = scara
    tr = res.trace
    units = dict(zip(tr.joints, tr.units))
    colors = {}
    for j, u in units.items():
        for leaf, kind in (("error", "error"), ("position/measured", "position"), ("position/setpoint", "position"), ("force/applied", "force"),
                           ("force/feedback", "force")):
            (name,) = static_component(path, f"signals/{j}/{leaf}", "SeriesLines:names")
            assert name.startswith(j) and name.endswith(f"[{UNIT[u][kind]}]"), (j, leaf, name)
        colors[j] = static_component(path, f"signals/{j}/error", "SeriesLines:colors")[0]
        assert static_component(path, f"signals/{j}/force/applied", "SeriesLines:colors")[0] == colors[j], "a joint's lines share its colour"
        assert static_component(path, f"signals/{j}/position/setpoint", "SeriesLines:colors")[0] != colors[j], "its setpoint a shade of it"
    assert len(set(colors.values())) == len(units), f"a colour per joint: {colors}"
    (name,) = static_component(path, "signals/tip/error", "SeriesLines:names")
    assert name.endswith("[m]")
    # A joint records the roles of JOINT_ROLES only (the cost of a recording: see recording.JOINT_ROLES).
    roles = {s.path[len("signals/"):] for s in SERIES if s.column in JOINT_ROLES}
    for j in units:
        recorded = {e[len(f"signals/{j}/"):] for e in scalars(path) if e.startswith(f"signals/{j}/") and "error_bound" not in e}
        assert recorded and recorded <= roles, (j, sorted(recorded - roles))


def test_one_view_per_quantity_and_unit(scara):
    path, (res,) = scara
    tr = res.trace
    units = dict(zip(tr.joints, tr.units))
    contents = blueprint_contents(path)
    for u in ("rad", "m"):
        (errors,) = contents[f"joint errors [{u}]"]
        (forces,) = contents[f"joint {'torques' if u == 'rad' else 'forces'} [{UNIT[u]['force']}]"]
        (positions,) = contents[f"joint {'angles' if u == 'rad' else 'positions'} [{u}]"]
        for j, ju in units.items():
            assert (f"+ $origin/{j}/error" in errors) == (ju == u), (u, j, errors)
            assert (f"+ $origin/{j}/force/**" in forces) == (ju == u), (u, j, forces)
            assert (f"+ $origin/{j}/position/**" in positions) == (ju == u), (u, j, positions)
    views = view_properties(path)
    plots = [name for name in views if name not in ("scene", "metrics", "scenario")]
    assert all(name.endswith("]") and "[" in name for name in plots), f"every plot names its unit: {plots}"
    # The error axes span the joints' bounds (+15 %), centred on zero.
    (rad,) = views["joint errors [rad]"]
    bound = max(res.scenario.expect[f"max_abs_error_{j}"] for j, u in units.items() if u == "rad")
    np.testing.assert_allclose(rad["ScalarAxis:range"], [-1.15 * bound, 1.15 * bound], rtol=1e-12)
    (tip,) = views["tool point error [m]"]
    np.testing.assert_allclose(tip["ScalarAxis:range"], [0.0, 1.15 * res.scenario.expect["max_tip_error"]], rtol=1e-12)


def test_each_joint_and_the_tool_point_has_its_bound(scara):
    path, (res,) = scara
    got = scalars(path)
    expect = res.scenario.expect
    for j in res.trace.joints:
        if f"max_abs_error_{j}" in expect:
            for side, sign in (("upper", 1), ("lower", -1)):
                t, v = got[f"signals/{j}/error_bound/{side}"]
                assert np.all(v == sign * expect[f"max_abs_error_{j}"]) and t[-1] == pytest.approx(res.trace.t[-1]), (j, side)
    t, v = got["signals/tip/error_bound/upper"]
    assert np.all(v == expect["max_tip_error"])
    assert "signals/tip/error_bound/lower" not in got, "a distance has no lower bound"
    assert "signals/error_bound/upper" not in got


def test_the_3d_view_holds_the_whole_robot(scara):
    path, (res,) = scara
    (scene,) = view_properties(path)["scene"]
    eye, target = np.array(scene["EyeControls3D:position"]), np.array(scene["EyeControls3D:look_target"])
    assert scene["EyeControls3D:eye_up"] == [0.0, 0.0, 1.0]
    r = robot.build(res.scenario)
    axis = (target - eye) / np.linalg.norm(target - eye)
    worst = 0.0
    for name, _, _, _, g in robot.shapes(r.model):
        _, centres = translations(path, f"world/robot/{name}")
        assert len(centres) > 10
        # The geom's bounding sphere, at every recorded frame: the angle off the view's axis of its far edge.
        d = centres - eye
        dist = np.linalg.norm(d, axis=1)
        off = np.degrees(np.arccos(np.clip(d @ axis / dist, -1, 1)) + np.arcsin(np.minimum(1.0, r.model.geom_rbound[g] / dist)))
        worst = max(worst, float(off.max()))
    assert worst < 22.0, f"a geom reaches {worst:.1f} deg off the view's axis (the viewer shows about 25 deg either side)"
    assert worst > 5.0, "the robot fills the view, not a speck of it"


def test_the_bound_drawn_is_the_target_bodys(tmp_path):
    path, (res,) = record(tmp_path, "handbook-two-mass-k20-model")
    s = res.scenario
    assert s.controller.measure == "a" and s.feedforward.target == "b" and s.expect["max_abs_error"] != s.expect["max_abs_error_b"]
    got = scalars(path)
    t, v = got["signals/error_bound/upper"]
    assert np.all(v == s.expect["max_abs_error_b"]), "B's bound, the body the scenario is about"
    (error_view,) = view_properties(path)["error [m]"]
    np.testing.assert_allclose(error_view["ScalarAxis:range"], [-1.15 * s.expect["max_abs_error_b"], 1.15 * s.expect["max_abs_error_b"]])
    (name,) = static_component(path, "signals/error_bound/upper", "SeriesLines:names")
    assert "max_abs_error_b" in name


def test_a_rotary_run_names_rad_and_newton_metres(tmp_path):
    path, (res,) = record(tmp_path, "rotary-pd", overrides=["duration=0.4"])
    views = view_properties(path)
    assert {"angle [rad]", "error [rad]", "torques [N m]", "torque parts [N m]"} <= set(views), sorted(views)
    for entity, unit in (("signals/error", "rad"), ("signals/error_b", "rad"), ("signals/force/applied", "N m"), ("signals/position/b", "rad")):
        (name,) = static_component(path, entity, "SeriesLines:names")
        assert name.endswith(f"[{unit}]"), (entity, name)
    (scene,) = views["scene"]
    assert "EyeControls3D:position" in scene


def test_compare_tab_one_view_per_unit(tmp_path):
    path, _ = record(tmp_path, "rotary-pd", "shaping-none", overrides=["duration=0.4"])
    contents = blueprint_contents(path)
    assert contents["error, all variants [rad]"] == [["+ /rotary-pd/signals/error"]]
    assert contents["error, all variants [m]"] == [["+ /shaping-none/signals/error"]]
    assert contents["applied torque, all variants [N m]"] == [["+ /rotary-pd/signals/force/applied"]]
    assert contents["applied force, all variants [N]"] == [["+ /shaping-none/signals/force/applied"]]
