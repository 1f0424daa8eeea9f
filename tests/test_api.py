"""The Python API as the README shows it."""

import numpy as np

import ffbench
from reference import SCENARIOS


def test_readme_example():
    # --- the README's example, verbatim ---
    scenario = ffbench.load(SCENARIOS / "notes-friction-full-ff.toml", ["controller.kp=80"])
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
