"""The pytest plugin (ffbench.pytest_plugin), tested with pytest's own pytester.

The scenarios here are a 1 kg mass under a critically damped PD loop (kp 400 N/m,
kv 40 N s/m) on an acceleration-limited move of 1 m/s^2: its error while
accelerating rises without overshoot towards m a / kp = 2.5 mm (section 1 of the
background), so a bound of 2.5 mm holds and one of 1 mm does not.
"""

from __future__ import annotations

import re
import textwrap
from pathlib import Path

import pytest

import ffbench

pytest_plugins = ["pytester"]

PLUGIN = ("-p", "ffbench.pytest_plugin")
M_A_OVER_KP = 1.0 * 1.0 / 400.0  # m a / kp [m]


def scenario_text(name: str = "my-move", bound: float = M_A_OVER_KP, extra: str = "") -> str:
    """A scenario file; `extra` is appended to its [controller] section (or opens further sections)."""
    return (
        f'name = "{name}"\n'
        'description = "a critically damped PD loop on an acceleration-limited move"\n'
        "duration = 1.0\n\n"
        "[plant]\nmass = 1.0\n\n"
        "[trajectory]\norder = 2\ndistance = 0.1\nmax_velocity = 0.2\nmax_acceleration = 1.0\nstart = 0.1\n\n"
        "[controller]\nkp = 400.0\nkv = 40.0\n"
        f"{extra}\n"
        f"[expect]\nmax_abs_error = {bound!r}\n"
    )


def measured_error(pytester: pytest.Pytester, file: str) -> float:
    return ffbench.run(ffbench.load(pytester.path / file)).metrics["max_abs_error"]


@pytest.fixture(scope="module", autouse=True)
def _everything_imported() -> None:
    """Import what a plugin run imports, here first: pytester's in-process runs remove the modules first
    imported inside them, and numpy's C core cannot be imported twice in one process."""
    import ffbench.pytest_plugin  # noqa: F401

    tiny = ffbench.from_dict({"duration": 0.05, "sweep": {"vary": {"plant.mass": "5%"}, "samples": 2}, "expect": {"p95_max_abs_error": 1.0}})
    ffbench.check(ffbench.run(tiny), sweeps=True)


def test_a_passing_scenario_is_one_item_named_after_it(pytester: pytest.Pytester) -> None:
    pytester.makefile(".toml", my_move=scenario_text())
    # The bound holds for the physical reason given above, with the error near it (not trivially small).
    assert 0.8 * M_A_OVER_KP < measured_error(pytester, "my_move.toml") <= M_A_OVER_KP
    result = pytester.runpytest(*PLUGIN, "--ffbench", "-v")
    result.assert_outcomes(passed=1)
    result.stdout.fnmatch_lines(["*my_move.toml::my-move PASSED*"])


def test_a_failing_bound_shows_the_table_and_no_traceback(pytester: pytest.Pytester) -> None:
    pytester.makefile(".toml", tight=scenario_text("tight", bound=1e-3))
    value = f"{measured_error(pytester, 'tight.toml'):.4g}"
    result = pytester.runpytest(*PLUGIN, "--ffbench", "-rf")
    result.assert_outcomes(failed=1)
    result.stdout.re_match_lines([
        rf"^max_abs_error {re.escape(value)} > 0\.001$",  # the headline (also the short summary's message)
        r"^tight \(tight\.toml\):$",
        r"^metric +measured +bound +result$",
        r"^diverged +- +pass$",
        rf"^max_abs_error +{re.escape(value)} +0\.001 +FAIL$",
    ])
    result.stdout.fnmatch_lines([f"FAILED tight.toml::tight - max_abs_error {value} > 0.001"])
    out = result.stdout.str()
    for noise in ("Traceback", "runtest", "pytest_plugin.py", "BoundsFailed", "\nE   "):
        assert noise not in out, f"{noise!r} in the failure report:\n{out}"


def test_files_that_are_not_scenarios_with_bounds_are_not_collected(pytester: pytest.Pytester) -> None:
    pytester.makefile(".toml", pyproject='[project]\nname = "x"\n[tool.pytest.ini_options]\naddopts = ""\n')
    pytester.makefile(".toml", other='[expect]\nvalue = 3\n[server]\nport = 8080\n')  # an [expect] table, but no scenario
    pytester.makefile(".toml", unbounded=scenario_text().split("[expect]")[0])  # a scenario without [expect]
    pytester.makefile(".toml", broken='this is = = not TOML\n')  # not TOML, and no [expect]: not ours
    result = pytester.runpytest(*PLUGIN, "--ffbench", "--collect-only", "-q")
    assert result.ret == pytest.ExitCode.NO_TESTS_COLLECTED, result.stdout.str()
    assert "error" not in result.stdout.str().lower()


def test_a_scenario_that_fails_validation_is_a_collection_error_of_one_line(pytester: pytest.Pytester) -> None:
    pytester.makefile(".toml", bad=scenario_text("bad").replace("kp = 400.0", "kp = -400.0"))
    pytester.makefile(".toml", typo=scenario_text("typo").replace("kv = 40.0", "kvv = 40.0"))
    pytester.makefile(".toml", garbled=scenario_text("garbled").replace("duration = 1.0", "duration = = 1.0"))
    pytester.makefile(".toml", good=scenario_text("good"))
    result = pytester.runpytest(*PLUGIN, "--ffbench", "--continue-on-collection-errors")
    result.assert_outcomes(passed=1, errors=3)
    result.stdout.re_match_lines_random([
        r"^bad\.toml: controller\.kp: must be >= 0 \(got -400\.0\)$",
        r"^typo\.toml: controller\.kvv: unknown key \(did you mean 'kv'\?\)$",
        r"^garbled\.toml: invalid TOML: .*$",
    ])
    assert "Traceback" not in result.stdout.str()


def test_opt_in_nothing_is_collected_until_enabled(pytester: pytest.Pytester) -> None:
    pytester.makefile(".toml", my_move=scenario_text())
    pytester.makepyfile(test_plain="def test_plain():\n    assert True\n")
    for args in ((), PLUGIN):  # not loaded; loaded but not enabled
        result = pytester.runpytest(*args, "-v")
        result.assert_outcomes(passed=1)
        assert "my-move" not in result.stdout.str()
    result = pytester.runpytest(*PLUGIN, "--ffbench", "-v")
    result.assert_outcomes(passed=2)


def test_the_entry_point_loads_it_without_enabling_it(pytester: pytest.Pytester, monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    # An installed distribution with the entry point the pyproject declares (group pytest11).
    dist = tmp_path / "site" / "ffbench_entry_point-0.dist-info"
    dist.mkdir(parents=True)
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: ffbench-entry-point\nVersion: 0\n")
    (dist / "entry_points.txt").write_text("[pytest11]\nffbench.pytest_plugin = ffbench.pytest_plugin\n")
    monkeypatch.setenv("PYTHONPATH", str(dist.parent))
    monkeypatch.delenv("PYTEST_DISABLE_PLUGIN_AUTOLOAD", raising=False)
    pytester.makefile(".toml", my_move=scenario_text())
    pytester.makepyfile(test_plain="def test_plain():\n    assert True\n")
    plain = pytester.runpytest_subprocess("-p", "no:cacheprovider", "-v")
    plain.assert_outcomes(passed=1)  # installed: the collection is the same as without ffbench
    assert "my-move" not in plain.stdout.str()
    enabled = pytester.runpytest_subprocess("-p", "no:cacheprovider", "--ffbench", "-v")  # the flag exists: it was auto-loaded
    enabled.assert_outcomes(passed=2)
    both = pytester.runpytest_subprocess("-p", "no:cacheprovider", *PLUGIN, "--ffbench")  # -p as well: no double registration
    both.assert_outcomes(passed=2)


def test_ini_paths_enable_it_for_a_plain_pytest(pytester: pytest.Pytester) -> None:
    pytester.makeini("[pytest]\ntestpaths = tests\nffbench_scenarios = scenarios\n")
    (pytester.path / "tests").mkdir()
    (pytester.path / "tests" / "test_unit.py").write_text("def test_unit():\n    assert True\n")
    (pytester.path / "scenarios").mkdir()
    (pytester.path / "scenarios" / "my_move.toml").write_text(scenario_text())
    (pytester.path / "tests" / "data.toml").write_text(scenario_text("elsewhere"))  # not under ffbench_scenarios
    result = pytester.runpytest(*PLUGIN, "-v")
    result.assert_outcomes(passed=2)
    result.stdout.fnmatch_lines_random(["*tests/test_unit.py::test_unit PASSED*", "*scenarios/my_move.toml::my-move PASSED*"])
    assert "elsewhere" not in result.stdout.str()
    only = pytester.runpytest(*PLUGIN, "tests/test_unit.py", "-v")  # explicit arguments: only what they name
    only.assert_outcomes(passed=1)
    named = pytester.runpytest(*PLUGIN, "tests/data.toml", "-v")  # a scenario named on the command line is collected
    named.assert_outcomes(passed=1)


def test_the_marker_selects_them(pytester: pytest.Pytester) -> None:
    pytester.makefile(".toml", my_move=scenario_text())
    pytester.makepyfile(test_plain="def test_plain():\n    assert True\n")
    result = pytester.runpytest(*PLUGIN, "--ffbench", "-m", "not ffbench", "--strict-markers")
    result.assert_outcomes(passed=1, deselected=1)


def test_a_diverged_run_fails_and_says_when(pytester: pytest.Pytester) -> None:
    # Proportional gain 1e6 N/m on 1 kg at 100 Hz: k T^2 / m = 100, far beyond the sampled loop's limit of 4
    # (the sampled PD loop's pole moves outside the unit circle): the run must diverge.
    text = scenario_text("unstable").replace("kp = 400.0\nkv = 40.0", "rate = 100.0\nkp = 1e6\nkv = 0.0")
    pytester.makefile(".toml", unstable=text)
    result = pytester.runpytest(*PLUGIN, "--ffbench")
    result.assert_outcomes(failed=1)
    result.stdout.re_match_lines([r"^diverged at t = [0-9.]+ s", r"^the run diverged at t = [0-9.]+ s", r"^diverged +[0-9.]+ +FAIL$"])


def test_a_users_law_that_raises_is_reported_as_theirs(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(my_law=textwrap.dedent("""\
        class Law:
            def reset(self, info):
                pass

            def __call__(self, k, reading):
                if k == 3:
                    raise ZeroDivisionError("my own bug")
                return 0.0
        """))
    pytester.makefile(".toml", lawful=scenario_text("lawful", extra='law = "my_law.py:Law"\n'))
    result = pytester.runpytest(*PLUGIN, "--ffbench")
    result.assert_outcomes(failed=1)
    result.stdout.re_match_lines([r"^lawful\.toml: controller\.law: tick 3 \(t = 0\.003 s\): raised ZeroDivisionError: my own bug$"])
    result.stdout.fnmatch_lines(["*my_law.py*, line 7, in __call__*"])  # the user's traceback, for their bug


def test_sweep_percentile_bounds_are_checked(pytester: pytest.Pytester) -> None:
    # The mass varies by +-20 %: the error while accelerating scales with m a / kp, so p95 of the max error
    # exceeds the nominal run's (0.8 to 1 times 2.5 mm) and stays below 1.2 times m a / kp.
    extra = '[sweep]\nvary = {"plant.mass" = "20%"}\nsamples = 6\n'
    text = scenario_text("swept", extra=extra).replace("[expect]\n", f"[expect]\np95_max_abs_error = {1.2 * M_A_OVER_KP!r}\n")
    pytester.makefile(".toml", swept=text)
    assert pytester.runpytest(*PLUGIN, "--ffbench").ret == pytest.ExitCode.OK
    failing = text.replace(f"p95_max_abs_error = {1.2 * M_A_OVER_KP!r}", f"p95_max_abs_error = {M_A_OVER_KP * 0.8!r}")
    pytester.makefile(".toml", swept=failing)
    result = pytester.runpytest(*PLUGIN, "--ffbench")
    result.assert_outcomes(failed=1)
    result.stdout.re_match_lines([r"^p95_max_abs_error +[0-9.e-]+ +0\.002 +FAIL$"])
