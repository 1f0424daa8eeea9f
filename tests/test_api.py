"""The Python API as the README shows it."""

import numpy as np
import pytest

import ffbench
from reference import SCENARIOS


def test_readme_example():
    # --- the README's example, verbatim ---
    scenario = ffbench.load("notes-friction-full-ff", ["controller.kp=80"])
    result = ffbench.run(scenario)
    assert not result.diverged
    assert result.metrics["max_abs_error"] < 1e-4
    # ---
    assert np.max(np.abs(result.trace["error"])) == result.metrics["max_abs_error"]


def test_build_from_dict_and_feedforward_is_what_reduces_the_error():
    base = {
        "duration": 4.5,
        "plant": {"mass": 1.0, "viscous": 1.0, "coulomb": 0.5},
        "trajectory": {"order": 2, "distance": 0.25, "max_velocity": 0.25 / 1.2, "max_acceleration": 0.25 / 0.72,
                       "start": 0.2, "back_and_forth": True, "pause": 0.3},
    }
    pd = ffbench.run(ffbench.from_dict(base))
    ff = ffbench.run(ffbench.from_dict({**base, "feedforward": {"kfa": 1.0, "kfv": 1.0, "kfc": 0.5}}))
    # Feedforward is open loop: it changes the error, not the loop. The course notes' ratio is about 70x.
    assert pd.metrics["max_abs_error"] / ff.metrics["max_abs_error"] > 70
    over = ffbench.run(ffbench.from_dict({**base, "feedforward": {"kfa": 1.3, "kfv": 1.0, "kfc": 0.5}}))
    tr = over.trace
    acc = (tr["phase"] == 1) & (tr["setpoint_acceleration"] > 0) & (tr["t"] > 0.5) & (tr["t"] < 0.8)
    # Over-tuned kfa reverses the sign of the error while accelerating.
    assert np.all(np.sign(tr["error"][acc]) == -1) and np.all(np.sign(pd.trace["error"][acc]) == 1)


def test_the_api_calls_return_results():
    """Every CLI command as a call (the README's API section), each checked against something independent."""
    s = ffbench.load("notes-friction-no-ff")
    result = ffbench.run(s)
    rows = ffbench.check(result)
    assert rows[0].metric == "diverged" and rows[0].passed
    poles = ffbench.modes(s)
    # PD on a 1 kg mass with viscous friction 1: the continuous poles solve s^2 + (kv + b) s + kp = 0.
    roots = np.roots([1.0, s.controller.kv + 1.0, s.controller.kp])
    got = sorted((m.s for m in poles.closed_loop), key=lambda z: z.imag)
    np.testing.assert_allclose(sorted(roots, key=lambda z: z.imag), got, rtol=1e-2)
    assert poles.stable and poles.max_abs_z < 1
    faster = s.with_overrides({"controller.kp": 80.0})
    assert faster.controller.kp == 80.0 and s.controller.kp == 40.0
    with pytest.raises(ffbench.InputError, match="controller.kp"):
        s.with_overrides(["controller.kp=-1"])
    study = ffbench.sweep(s.with_overrides({"duration": 2.0}), vary=["plant.mass=5%"], samples=4, workers=1)
    assert len(study.rows) == 4 and study.percentile("pmax_max_abs_error") == max(r["max_abs_error"] for r in study.rows)
    assert hasattr(result.plot(), "savefig")
