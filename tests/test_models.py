"""Models follow menagerie conventions and take their parameters from the scenario."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

import ffbench
from ffbench import plant
from reference import ROOT

MODELS = ["sliding_mass", "two_mass", "hinge", "two_inertia"]


@pytest.mark.parametrize("name", MODELS)
def test_every_element_is_named_and_scene_steps_without_warnings(name):
    for path in (ROOT / "models" / name / f"{name}.xml", ROOT / "models" / name / "scene.xml"):
        m = mujoco.MjModel.from_xml_path(str(path))
        for kind, count in (("body", m.nbody), ("joint", m.njnt), ("geom", m.ngeom), ("actuator", m.nu), ("tendon", m.ntendon)):
            for i in range(count):
                if kind == "body" and i == 0:
                    continue  # the world
                assert mujoco.mj_id2name(m, getattr(mujoco.mjtObj, f"mjOBJ_{kind.upper()}"), i), f"{path.name}: unnamed {kind} {i}"
        assert m.nkey >= 1 and mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_KEY, 0) == "home"
        d = mujoco.MjData(m)
        mujoco.mj_resetDataKeyframe(m, d, 0)
        d.ctrl[:] = 1.0
        mujoco.mj_step(m, d, nstep=2000)
        assert all(w.number == 0 for w in d.warning), f"{path.name}: MuJoCo warnings {[w.number for w in d.warning]}"
        assert np.all(np.isfinite(d.qpos))
    assert (ROOT / "models" / name / "README.md").is_file()


def test_actuators_are_named_after_their_joints():
    for name in MODELS:
        m = mujoco.MjModel.from_xml_path(str(ROOT / "models" / name / f"{name}.xml"))
        for i in range(m.nu):
            joint = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, m.actuator_trnid[i, 0])
            assert mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_ACTUATOR, i) == joint


def test_scenario_parameters_override_the_file_through_mjspec():
    s = ffbench.from_dict(
        {"duration": 1.0, "plant": {"model": "two_mass", "mass_a": 2.5, "mass_b": 0.7, "stiffness": 33.0, "damping": 0.9, "viscous": 1.1, "coulomb": 0.4},
         "physics": {"timestep": 2e-4, "integrator": "RK4"}}
    )
    p = plant.build(s)
    m = p.model
    assert m.body("mass_a").mass[0] == 2.5 and m.body("mass_b").mass[0] == 0.7
    assert m.tendon_stiffness[0] == 33.0 and m.tendon_damping[0] == 0.9
    assert m.dof_damping[p.qvel_a] == 1.1 and m.dof_frictionloss[p.qvel_a] == 0.4
    assert m.dof_damping[p.qvel_b] == 0.0 and m.dof_frictionloss[p.qvel_b] == 0.0
    assert m.opt.timestep == 2e-4 and m.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
    assert m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_AUTORESET


def test_unset_parameters_keep_the_file_values_and_are_reported():
    res = ffbench.run(ffbench.from_dict({"duration": 0.01, "plant": {"model": "two_mass"}}))
    pl = res.scenario.plant
    assert (pl.mass_a, pl.mass_b, pl.stiffness, pl.damping, pl.viscous, pl.coulomb) == (1.0, 0.5, 15.0, 0.3, 0.0, 0.0)


def test_a_model_given_by_path(tmp_path):
    xml = (ROOT / "models" / "sliding_mass" / "sliding_mass.xml").read_text().replace('mass="1"', 'mass="3"')
    (tmp_path / "heavy.xml").write_text(xml)
    (tmp_path / "s.toml").write_text('duration = 0.5\n[plant]\nmodel = "heavy.xml"\n')
    res = ffbench.run(ffbench.load(tmp_path / "s.toml"))
    assert res.scenario.plant.mass == 3.0
