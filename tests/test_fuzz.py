"""Generated input against the input contract (issue 10).

For every generated scenario dictionary and ``--set`` string:
- in process: ``ffbench.from_dict`` / ``ffbench.load`` raise `InputError` with a
  one-line message starting with its source, or give a `Scenario`; a short one
  runs to a `Result` whose metrics are finite, None or (settling time, or a
  diverged run) infinite, never NaN, consistent with ``diverged``, with a trace
  of every tick that is finite unless it diverged; or it raises `InputError`.
  Any other exception is a failure, and so is a MUJOCO_LOG.TXT left behind.
  Values that the schema accepts but at its far ends (1e-300, 1e300) must run
  or be refused the same way. ``Scenario.replace`` agrees with ``from_dict``;
  a Scenario's tables cannot be changed into an invalid state that runs; the
  Python API's wrong types raise InputError or a TypeError that says what was
  expected.
- through the CLI (a subprocess per example, in a sandbox folder): exit 0 or 2
  (1 is tolerated only without a traceback), on 2 exactly one line
  ``ffbench: error: ...`` and nothing run, no traceback ever, nothing written
  outside the working folder (its parent, HOME, TMPDIR), existing outputs
  byte-identical after a failure, valid outputs after a success, no
  MUJOCO_LOG.TXT, no temporary files left. Paths and ``--set`` text with line
  breaks (they come from a shell) keep the one line.

The references are the contract itself and the scenario's own arithmetic
(ticks = floor(duration * rate) + 1), never ffbench's earlier output.
Hypothesis is derandomised (the same examples in every CI run) and keeps no
example database (nothing is written into the source tree).
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import datetime
import json
import math
import operator
import os
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

import numpy as np
import pytest
import tomli_w

#: Hypothesis caches (constants, unicode data) go to a temporary folder, not into the source tree's .hypothesis/.
_HYPOTHESIS_HOME = tempfile.TemporaryDirectory(prefix="ffbench-hypothesis-")
os.environ.setdefault("HYPOTHESIS_STORAGE_DIRECTORY", _HYPOTHESIS_HOME.name)

from hypothesis import HealthCheck, Phase, example, given, note, settings, strategies as st  # noqa: E402

import ffbench  # noqa: E402
from ffbench import scenario as scenario_mod  # noqa: E402
from ffbench.errors import InputError  # noqa: E402
from ffbench.results.metrics import METRIC_NAMES, SWEEP_METRIC_NAMES  # noqa: E402
from ffbench.scenario import SECTIONS, TOP_LEVEL, schema_keys  # noqa: E402

KEYS = schema_keys()
KEY_NAMES = sorted(KEYS)
#: Arrays of tables (``[[disturbance]]``): key -> the dataclass of each entry (none in older schemas).
LISTS: dict[str, type] = getattr(scenario_mod, "LISTS", {})

#: A scenario is run in process only when it is this cheap (physics steps), so that the file stays inside CI time.
MAX_STEPS = 300_000

FAST = settings(max_examples=300, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much])
CLI = settings(max_examples=40, deadline=None, derandomize=True, database=None,
               phases=[Phase.explicit, Phase.generate],  # each example is a subprocess: no shrinking, the failing example is reported
               suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much])

# -- values --------------------------------------------------------------------------

EXTREME_FLOATS = [0.0, -0.0, -1.0, 1e-320, 5e-324, 1e-9, 1e308, -1e308, math.inf, -math.inf, math.nan]
HUGE_INTS = [0, -1, 2**31, 2**63, -(2**63), 10**30, 10**400]
ODD_STRINGS = ["", " ", "/", "..", "../..", "../x", "a/b", "/tmp/x", "x\0y", "line\nbreak", "cr\rx", "tab\tx", "esc\x1b[2J",
               "\u2028", "é", "名前", "🙂", "\u202eevil", "a" * 300, "runs", ".hidden", "-", "CON", "nul", "~", "$HOME", "*"]
junk_values = st.one_of(
    st.sampled_from(EXTREME_FLOATS),
    st.sampled_from(HUGE_INTS),
    st.booleans(),
    st.sampled_from(ODD_STRINGS),
    st.text(max_size=12),
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(),
    st.lists(st.one_of(st.integers(-3, 3), st.text(max_size=3)), max_size=3),
    st.dictionaries(st.text(max_size=6), st.integers(-2, 2), max_size=2),
    st.datetimes(min_value=datetime.datetime(1900, 1, 1), max_value=datetime.datetime(2100, 1, 1)),
)


def _choices(key: str) -> list | None:
    """The allowed values of a choice key (from its `_one_of` check), or None."""
    check = KEYS[key].metadata["check"]
    if check is not None and check.__qualname__.startswith("_one_of") and check.__closure__:
        return list(check.__closure__[0].cell_contents)
    return None


#: Values that keep a run short and plausible, for the keys where the generic ones would not.
GOOD_SPECIAL = {
    "plant.model": st.sampled_from(["sliding_mass", "two_mass"]),
    "physics.timestep": st.sampled_from([1e-3, 5e-4, 2.5e-4, 1e-4, 2e-3, 1e-2]),
    "physics.noslip_iterations": st.integers(0, 5),
    "physics.divergence_limit": st.sampled_from([1e-3, 0.1, 10.0, 1e3, 1e12]),
    "controller.rate": st.one_of(st.sampled_from([20.0, 50.0, 100.0, 250.0, 500.0, 1000.0]), st.floats(5.0, 1000.0)),
    "controller.delay": st.sampled_from([0.0, 0.01, 0.02, 0.1, 0.0015]),
    "controller.force_limit": st.one_of(st.just(math.inf), st.floats(1e-3, 1e3)),
    "trajectory.order": st.integers(0, 4),
    "trajectory.start": st.sampled_from([0.0, 0.1, 0.5]),
    "trajectory.pause": st.sampled_from([0.0, 0.1, 0.5]),
    "shaper.frequency": st.one_of(st.sampled_from([1e-3, 0.5, 1.0, 5.0]), st.floats(1e-3, 600.0)),
    "shaper.damping": st.sampled_from([0.0, 0.05, 0.2, 0.5, 0.99]),
    "shaper.tolerance": st.sampled_from([0.01, 0.05, 0.1, 0.5]),
    "sensor.noise": st.sampled_from([0.0, 1e-6, 1e-3]),
    "sensor.resolution": st.sampled_from([0.0, 1e-6, 1e-3, 1e-14]),
    "sensor.seed": st.integers(0, 2**70),
    "sweep.samples": st.integers(1, 10),
    "sweep.seed": st.integers(0, 10),
    "sweep.vary": st.dictionaries(st.sampled_from(["plant.mass", "plant.coulomb", "controller.kp", "plant.bogus"]),
                                  st.sampled_from(["5%", "normal:2%", 0.1, "x%", -1.0]), max_size=2),
    "sweep.grid": st.dictionaries(st.sampled_from(["controller.kp", "controller.kv", "trajectory.bogus"]),
                                  st.lists(st.floats(1.0, 100.0), min_size=1, max_size=3), max_size=2),
    "feedforward.model_error": st.one_of(st.sampled_from([0.0, 0.05, -0.1, 100.0, -0.999]),
                                         st.dictionaries(st.sampled_from(["mass", "mass_b", "stiffness", "bogus"]),
                                                         st.sampled_from([0.05, -0.5, 2.0]), max_size=2)),
    "feedforward.lookahead": st.sampled_from([0.0, 0.001, 0.1]),
    "feedforward.zpetc_margin": st.sampled_from([0.0, 0.01, 0.5]),
    "analysis.settle_band": st.sampled_from([1e-6, 1e-3, 1.0]),
}


def _list_choices(cls: type, name: str) -> list | None:
    f = {f.name: f for f in dataclasses.fields(cls)}[name]
    check = f.metadata.get("check")
    if check is not None and check.__qualname__.startswith("_one_of") and check.__closure__:
        return list(check.__closure__[0].cell_contents)
    return None


def good_value(key: str) -> st.SearchStrategy:
    if key in GOOD_SPECIAL:
        return GOOD_SPECIAL[key]
    choices = _choices(key)
    if choices:
        return st.sampled_from(choices)
    kind = KEYS[key].metadata["kind"]
    if kind is dict:
        return st.dictionaries(st.sampled_from(["a", "gain", "x"]), st.one_of(st.floats(-2, 2), st.integers(-2, 2)), max_size=2)
    if kind is list:
        return st.lists(st.dictionaries(st.sampled_from(["distance", "order", "max_velocity", "pause"]), st.floats(0.01, 1.0), max_size=3), max_size=2)
    if kind is bool:
        return st.booleans()
    if kind is int:
        return st.integers(0, 5)
    if kind is str:
        return st.text(max_size=8)
    return PLAUSIBLE_FLOAT


#: Floats a schema check accepts: mostly ordinary, one in ten at the far ends of what is valid (1e-300, 1e300).
PLAUSIBLE_FLOAT = st.integers(0, 9).flatmap(
    lambda i: st.sampled_from([1e-300, 1e-12, 1e12, 1e300]) if i == 0
    else st.one_of(st.sampled_from([0.0, 0.01, 0.1, 0.5, 1.0, 2.0, 8.0, 40.0]), st.floats(1e-3, 100.0)))


def value_for(key: str) -> st.SearchStrategy:
    """Mostly plausible values, sometimes anything."""
    return st.one_of(good_value(key), good_value(key), good_value(key), junk_values)


good_names = st.builds(lambda n: f"fz-{n:08x}", st.integers(0, 2**32 - 1))
expect_keys = st.one_of(st.sampled_from(list(METRIC_NAMES)), st.sampled_from(list(SWEEP_METRIC_NAMES)), st.sampled_from(["max_abs_eror", "p42_max_abs_error", ""]))
expect_values = st.one_of(st.sampled_from([0.0, 1e-3, 1.0, math.inf, 10**400, -1.0, math.nan]), junk_values)


@st.composite
def scenario_dicts(draw, toml_only: bool = True) -> dict:
    """A scenario in the TOML layout: every section and key may appear, valid or not.

    Half of the examples are made of plausible values only (so that they reach a run); the others
    carry one to three faults: a junk value, a missing or odd duration, an odd name, an unknown key,
    a section that is not a table, bad bounds, values TOML cannot hold.
    """
    faults = draw(st.sampled_from([0, 0, 0, 1, 1, 2, 3]))
    kinds = set(draw(st.lists(st.sampled_from(["value", "value", "value", "duration", "name", "key", "section", "expect", "list", "python"]),
                              min_size=faults, max_size=faults)))
    data: dict = {}
    if "duration" not in kinds:
        data["duration"] = draw(st.one_of(st.sampled_from([0.05, 0.2, 0.5, 1.0, 2.0]), st.floats(1e-2, 2.0)))
    elif draw(st.integers(0, 4)):
        data["duration"] = draw(st.one_of(st.sampled_from([0.0, -1.0, 1e-320, 1e-4, 1e308, math.inf, math.nan, 10**400, True]), junk_values))
    if "name" in kinds:
        data["name"] = draw(st.one_of(st.sampled_from(ODD_STRINGS), st.text(max_size=30), junk_values))
    elif draw(st.integers(0, 5)):
        data["name"] = draw(good_names)
    if draw(st.integers(0, 3)) == 0:
        data["description"] = draw(st.one_of(st.text(max_size=40), st.sampled_from(ODD_STRINGS)))
    keys = draw(st.lists(st.sampled_from(KEY_NAMES), unique=True, max_size=6))
    junk_keys = set(draw(st.lists(st.sampled_from(keys), max_size=2))) if "value" in kinds and keys else set()
    for key in keys:
        section, name = key.split(".")
        data.setdefault(section, {})[name] = draw(junk_values if key in junk_keys else good_value(key))
    for list_key, cls in LISTS.items():
        if "list" in kinds or draw(st.integers(0, 7)) == 0:
            fields = [f.name for f in dataclasses.fields(cls)]
            entries = []
            for _ in range(draw(st.integers(0, 2))):
                good = {k: draw(st.sampled_from(_list_choices(cls, k) or [0.0, 0.1, 1.0, 5.0]))
                        for k in draw(st.lists(st.sampled_from(fields), unique=True, max_size=4))}
                if "list" in kinds and good:
                    good[draw(st.sampled_from(sorted(good)))] = draw(junk_values)
                entries.append(good)
            data[list_key] = draw(junk_values) if "list" in kinds and draw(st.integers(0, 3)) == 0 else entries
    if "expect" in kinds:
        data["expect"] = draw(st.dictionaries(expect_keys, expect_values, min_size=1, max_size=3))
    elif draw(st.integers(0, 5)) == 0:
        data["expect"] = draw(st.dictionaries(st.sampled_from(list(METRIC_NAMES)), st.sampled_from([0.0, 1e-3, 1.0, math.inf]), max_size=2))
    if "key" in kinds:  # an unknown or odd key, at top level or in a section
        where = draw(st.sampled_from([None, *SECTIONS]))
        odd_key = draw(st.one_of(st.sampled_from(["kpp", "trajectry", "x\ny", "a\rb", "é", "", " ", "../x", "\0"]), st.text(max_size=8)))
        target = data if where is None else data.setdefault(where, {})
        target[odd_key] = draw(junk_values)
    if "section" in kinds:  # a section that is not a table
        data[draw(st.sampled_from([*SECTIONS, "expect"]))] = draw(junk_values)
    if "python" in kinds and not toml_only:  # values TOML cannot hold
        target_key = draw(st.sampled_from(["duration", "name", "description", *keys]))
        value = draw(st.sampled_from([None, (1, 2), object(), b"bytes", 1j, np.float64("nan"), np.int64(3), np.float32(0.5)]))
        if "." in target_key:
            section, name = target_key.split(".")
            if isinstance(data.get(section), dict):
                data[section][name] = value
        else:
            data[target_key] = value
    return data


# -- checks ----------------------------------------------------------------------------


def assert_one_line_input_error(exc: InputError, source: str) -> None:
    msg = str(exc)
    assert len(msg.splitlines()) == 1, f"InputError is not one line: {msg!r}"
    assert msg.startswith(source), f"InputError does not name its source {source!r}: {msg!r}"


def assert_result_consistent(s: ffbench.Scenario, result: ffbench.Result) -> None:
    """Metrics finite, None or (where meaningful) inf; never NaN; the trace as long as the run and finite unless diverged."""
    assert isinstance(result, ffbench.Result), type(result)
    n = len(result.trace)
    assert result.trace.interrupted_at is None
    for name, value in result.metrics.items():
        if value is None:
            continue
        assert isinstance(value, float), f"metric {name} is {type(value).__name__} {value!r}"
        assert not math.isnan(value), f"metric {name} is NaN (diverged={result.diverged}, {result.trace.divergence!r})"
        assert value >= 0, f"metric {name} = {value!r} < 0"
        if not result.diverged and name != "settling_time":
            assert math.isfinite(value), f"metric {name} = {value!r} in a run that did not diverge"
    if result.diverged:
        at = result.diverged_at
        assert isinstance(at, float) and 0 <= at <= s.duration + 1 / s.controller.rate, f"diverged_at {at!r}"
        assert result.trace.divergence, "a diverged run must say why"
        assert n <= s.n_ticks
    else:
        assert result.diverged_at is None
        assert n == s.n_ticks, f"{n} rows, expected floor(duration * rate) + 1 = {s.n_ticks}"
        for col in result.trace:
            values = np.asarray(result.trace[col])
            assert np.all(np.isfinite(values)), (f"column {col} has non-finite values in a run reported as not diverged "
                                                 f"(first at row {int(np.flatnonzero(~np.isfinite(values))[0])})")


@contextlib.contextmanager
def in_clean_folder():
    """Run in an empty folder and check that nothing (MUJOCO_LOG.TXT, temporary files) is left in it."""
    with tempfile.TemporaryDirectory(prefix="ffbench-fuzz-") as d, contextlib.chdir(d):
        yield Path(d)
        left = sorted(os.listdir(d))
        assert not left, f"files left in the working folder by an in-process run: {left}"


def cheap(s: ffbench.Scenario) -> bool:
    return s.n_ticks * s.steps_per_tick <= MAX_STEPS


def build_and_run(data) -> None:
    """The in-process contract for one input: InputError (one line) or a Scenario; a cheap one runs consistently or raises InputError."""
    try:
        s = ffbench.from_dict(data)
    except InputError as exc:
        assert_one_line_input_error(exc, "<dict>")
        return
    except TypeError as exc:
        # Allowed only for a value that is not of TOML's kind, and it must say what was expected.
        assert "expected" in str(exc) or "must be" in str(exc), f"unclear TypeError: {exc!r}"
        return
    assert isinstance(s, ffbench.Scenario)
    if not cheap(s):
        note(f"not run: {s.n_ticks} ticks x {s.steps_per_tick} steps")
        return
    try:
        result = ffbench.run(s)
    except InputError as exc:
        assert_one_line_input_error(exc, "<dict>")
        return
    assert_result_consistent(s, result)


# -- (a) in process -----------------------------------------------------------------------


@FAST
@given(data=scenario_dicts(toml_only=False))
@example(data={"duration": 0.5, "controller": {"rate": 1e-320}})
@example(data={"duration": 0.5, "physics": {"timestep": 1e-320}})
@example(data={"duration": 0.5, "physics": {"timestep": 5e-324}})
@example(data={"duration": 0.5, "expect": {"max_abs_error": 10**400}})
@example(data={"duration": 0.5, "plant": {"a\nb": 1.0}})
@example(data={"duration": 0.5, "x\ry": 1.0})
@example(data={"duration": 0.5, "trajectory": {"kind": "cosine", "frequency": 1e308}})
@example(data={"duration": 0.5, "trajectory": {"order": 4, "max_snap": 1e-320}})
@example(data={"duration": 0.5, "trajectory": {"kind": "cosine", "amplitude": 1e308}})
@example(data={"duration": 0.5, "plant": {"mass": 1e308}})
@example(data={"duration": 0.5, "controller": {"kp": 1e308}})
@example(data={"duration": 10**400})
@example(data={"duration": 0.5, "plant": {"mass": 1e308}, "shaper": {"kind": "zv"}})
@example(data={"duration": 0.5, "plant": {"model": "two_mass", "stiffness": 1e300}, "shaper": {"kind": "zv"}})
@example(data={"duration": 0.5, "plant": {"viscous": 1e300}, "feedforward": {"mode": "sampled"}})
def test_from_dict_and_run_keep_the_contract(data):
    with in_clean_folder():
        build_and_run(data)


EXTREME_VALID = [1e-300, 1e-12, 1.0, 1e12, 1e300]


@st.composite
def extreme_valid_dicts(draw) -> dict:
    """Every value valid by the schema, at the far ends: the numerics (linearisation, inverse, shaper design) must cope or refuse."""
    model = draw(st.sampled_from(["sliding_mass", "two_mass"]))
    params = ("mass", "viscous", "coulomb") if model == "sliding_mass" else ("mass_a", "mass_b", "viscous", "coulomb", "stiffness", "damping")
    plant = {"model": model, **{k: draw(st.sampled_from(EXTREME_VALID)) for k in draw(st.lists(st.sampled_from(params), unique=True, max_size=3))}}
    controller = {k: draw(st.sampled_from([0.0, *EXTREME_VALID])) for k in draw(st.lists(st.sampled_from(["kp", "kv", "ki"]), unique=True, max_size=2))}
    data = {"duration": 0.2, "name": "fz-extreme", "plant": plant, "controller": controller,
            "feedforward": {"mode": draw(st.sampled_from(["gains", "model", "sampled"]))},
            "trajectory": {"order": draw(st.integers(0, 4)), "distance": draw(st.sampled_from([1e-300, 0.1, 1e12]))}}
    kind = draw(st.sampled_from(["none", "zv", "ei"]))
    if kind != "none":
        data["shaper"] = {"kind": kind}
    return data


@FAST
@given(data=extreme_valid_dicts())
def test_valid_extremes_run_or_refuse(data):
    with in_clean_folder():
        build_and_run(data)


NOT_A_TABLE = [None, "duration", ["duration", 1.0], [("duration", 1.0)], 1.0, b"duration = 1"]


@pytest.mark.parametrize("raw", NOT_A_TABLE, ids=[repr(r)[:20] for r in NOT_A_TABLE])
def test_from_dict_refuses_what_is_not_a_table(raw):
    """Not a mapping: an InputError (or TypeError) saying a table was expected, not a message about its characters or items."""
    with pytest.raises((InputError, TypeError)) as info:
        ffbench.from_dict(raw)
    exc = info.value
    msg = exc.message if isinstance(exc, InputError) else str(exc)  # what is wrong, without the source "<dict>"
    assert len(str(exc).splitlines()) == 1
    assert "table" in msg or "mapping" in msg or "dict" in msg, f"the message does not say a table was expected: {str(exc)!r}"


replace_cases = st.sampled_from(KEY_NAMES + ["duration", "name", "description"]).flatmap(
    lambda key: st.tuples(st.just(key), st.one_of(value_for(key), junk_values) if "." in key else junk_values))


@FAST
@given(case=replace_cases)
@example(case=("duration", 10**400))
@example(case=("physics.timestep", 1e-320))
@example(case=("controller.rate", 1e-320))
@example(case=("controller.delay", 1e308))
def test_replace_agrees_with_from_dict(case):
    """A Scenario cannot be replaced into a state that from_dict refuses (and vice versa): the same value, the same verdict."""
    key, value = case
    base_raw = {"duration": 1.0, "name": "base"}
    base = ffbench.from_dict(base_raw)
    if "." in key:
        section, name = key.split(".")
        raw = {**base_raw, section: {name: value}}
        build = lambda: base.replace(**{section: dataclasses.replace(getattr(base, section), **{name: value})})  # noqa: E731
    else:
        raw = {**base_raw, key: value}
        build = lambda: base.replace(**{key: value})  # noqa: E731
    outcome = []
    for make in (lambda: ffbench.from_dict(raw), build):
        try:
            outcome.append(make())
        except InputError as exc:
            assert len(str(exc).splitlines()) == 1, repr(str(exc))
            outcome.append(InputError)
    by_dict, by_replace = outcome
    if by_dict is InputError or by_replace is InputError:
        assert by_dict is by_replace, f"from_dict gives {by_dict!r:.200}, replace gives {by_replace!r:.200}"
    else:
        assert by_dict == by_replace, f"from_dict and replace build different scenarios for {key} = {value!r}"


BASE_TOML = """name = "fz-base"
duration = 0.5
[trajectory]
distance = 0.1
max_acceleration = 1.0
"""

SET_VALUE_TEXTS = ["1", "-1", "0", "1e-320", "5e-324", "1e308", "1e309", "inf", "-inf", "nan", "+nan", "1" * 400, "0x10", "1_000",
                   "true", "false", '"x"', "'x'", "x", "", " ", "[1, 2]", "{a = 1}", "{mass = 0.1}", "1979-05-27", "07:32:00",
                   "two_mass", "RK4", "../x", "/etc/passwd", "a\nb", "1\nduration = 5", "1 # comment", '"\\u0000"', '"a\\nb"',
                   "=", "==1", "[", "{", '"unterminated', "1e-3", "2e-3", "100", "0.001", '"5%"', "{\"plant.mass\" = \"5%\"}", "10" + "0" * 400]
set_keys = st.one_of(st.sampled_from(KEY_NAMES + list(TOP_LEVEL)), st.sampled_from([f"expect.{m}" for m in ("max_abs_error", "p95_rms_error", "bogus")]),
                     st.sampled_from(["", " ", "controller.kpp", "plant", "plant.", ".mass", "expect.", "plant.mass.x", "x\ny", "a b", "name "]),
                     st.text(max_size=10))
set_strings = st.builds(lambda k, sep, v: k + sep + v, set_keys, st.sampled_from(["=", "=", " = ", "==", ""]),
                        st.one_of(st.sampled_from(SET_VALUE_TEXTS), st.text(max_size=12)))


def _single_toml_value(raw: str):
    """What a --set value means: one TOML value, or the bare text; None if the text is more than one value."""
    try:
        parsed = tomllib.loads(f"v = {raw.strip()}")
    except tomllib.TOMLDecodeError:
        return raw.strip()
    return parsed["v"] if set(parsed) == {"v"} else None


@FAST
@given(overrides=st.lists(set_strings, min_size=1, max_size=3))
@example(overrides=["controller.kp=1\nduration = 5"])
@example(overrides=["controller.k\np=1"])
@example(overrides=["sensor.seed=" + "9" * 5000])
@example(overrides=["physics.timestep=1e-320"])
@example(overrides=["expect.max_abs_error=" + "1" * 400])
def test_set_strings_keep_the_contract(tmp_path_factory, overrides):
    folder = tmp_path_factory.mktemp("set", numbered=True)
    path = folder / "base.toml"
    path.write_text(BASE_TOML)
    with in_clean_folder():
        try:
            s = ffbench.load(path, overrides)
        except InputError as exc:
            msg = str(exc)
            assert len(msg.splitlines()) == 1, f"InputError is not one line: {msg!r}"
            assert msg.startswith("--set") or msg.startswith(str(path)), f"InputError names neither --set nor the file: {msg!r}"
            return
        assert isinstance(s, ffbench.Scenario)
        for text in overrides:
            key, _, raw = text.partition("=")
            assert _single_toml_value(raw) is not None, (f"--set {text!r} was accepted, but its value is more than one TOML value "
                                                         "(the rest was silently dropped)")
        if cheap(s):
            try:
                result = ffbench.run(s)
            except InputError as exc:
                assert len(str(exc).splitlines()) == 1
                return
            assert_result_consistent(s, result)


# -- the Python API's types -----------------------------------------------------------------


def _short():
    return ffbench.from_dict({"duration": 0.1, "name": "fz-api"})


def _clear(exc: BaseException, *words: str) -> bool:
    msg = str(exc)
    return len(msg.splitlines()) == 1 and any(w in msg for w in words)


API_CASES = {
    "run(str path)": lambda: ffbench.run("scenarios/notes-pd-order2.toml"),
    "run(Path)": lambda: ffbench.run(Path("scenarios/notes-pd-order2.toml")),
    "run(dict)": lambda: ffbench.run({"duration": 0.1}),
    "run(None)": lambda: ffbench.run(None),
    "load(path, str overrides)": lambda: ffbench.load(Path(ffbench.__file__).parent.parent / "scenarios" / "notes-pd-order2.toml", "controller.kp=1"),
    "load(path, [int])": lambda: ffbench.load(Path(ffbench.__file__).parent.parent / "scenarios" / "notes-pd-order2.toml", [1]),
    "load(int)": lambda: ffbench.load(123),
    "load(NUL path)": lambda: ffbench.load("a\0b.toml"),
    "from_dict(name=int)": lambda: ffbench.from_dict({"duration": 0.1}, name=123),
    "learned too short": lambda: ffbench.run(_short(), learned=[0.0] * 5),
    "learned 2-D": lambda: ffbench.run(_short(), learned=[[0.0, 1.0]]),
    "learned huge ints": lambda: ffbench.run(_short(), learned=[10**400] * _short().n_ticks),
    "learned str": lambda: ffbench.run(_short(), learned="abc"),
    "learned complex": lambda: ffbench.run(_short(), learned=[1j] * _short().n_ticks),
    "learned nan": lambda: ffbench.run(_short(), learned=[math.nan] * _short().n_ticks),
    "replace duration nan": lambda: _short().replace(duration=math.nan),
    "replace duration huge int": lambda: _short().replace(duration=10**400),
    "replace expect negative": lambda: _short().replace(expect={"max_abs_error": -1.0}),
    "replace expect huge int": lambda: _short().replace(expect={"max_abs_error": 10**400}),
    "replace plant str": lambda: _short().replace(plant="two_mass"),
    "replace timestep tiny": lambda: _short().replace(physics=dataclasses.replace(_short().physics, timestep=1e-320)),
    "replace rate tiny": lambda: _short().replace(controller=dataclasses.replace(_short().controller, rate=1e-320)),
    "replace kp str": lambda: _short().replace(controller=dataclasses.replace(_short().controller, kp="40")),
    "replace name slash": lambda: _short().replace(name="../x"),
    "run on_chunk str": lambda: ffbench.run(_short(), on_chunk="not callable"),
}


@pytest.mark.parametrize("case", list(API_CASES))
def test_python_api_wrong_types_are_clear(case):
    """Wrong types raise InputError, or a TypeError saying what was expected: never an OverflowError/ValueError from inside."""
    with in_clean_folder():
        with pytest.raises((InputError, TypeError)) as info:
            API_CASES[case]()
    exc = info.value
    if isinstance(exc, TypeError) and not isinstance(exc, InputError):
        assert _clear(exc, "expected", "expects", "must be"), f"{case}: unclear TypeError: {exc}"
    else:
        assert len(str(exc).splitlines()) == 1, f"{case}: {exc!r}"


MUTABLE_TABLES = [
    pytest.param({"feedforward": {"mode": "model", "model_error": {"mass": 0.1}}}, lambda s: operator.setitem(s.feedforward.model_error, "mass", -5.0),
                 id="feedforward.model_error"),
    pytest.param({"expect": {"max_abs_error": 1.0}}, lambda s: operator.setitem(s.expect, "max_abs_error", -1.0), id="expect"),
    pytest.param({"expect": {"max_abs_error": 1.0}}, lambda s: operator.setitem(s.expect, "no_such_metric", 1.0), id="expect-unknown"),
]


@pytest.mark.parametrize("raw, mutate", MUTABLE_TABLES)
def test_a_scenario_cannot_be_mutated_into_an_invalid_state_that_runs(raw, mutate):
    """A frozen Scenario's tables: either they cannot be changed, or a run refuses the changed scenario before it simulates."""
    s = ffbench.from_dict({"duration": 0.2, "name": "fz-mutable", **raw})
    try:
        mutate(s)
    except TypeError:
        return  # immutable: nothing to run
    simulated = []
    with pytest.raises(InputError):
        ffbench.run(s, on_chunk=simulated.append)
    assert not simulated, "the invalid scenario was simulated before it was refused"


# -- (b) through the CLI ------------------------------------------------------------------------

GOOD_TOML = """name = "fz-good"
duration = 0.2
[trajectory]
distance = 0.1
max_acceleration = 1.0
"""
OLD_JSON = b'{"old": "precious output"}\n'
OLD_CSV = b"t,old\n0,1\n"
OLD_RRD = b"not really a recording, but precious"


def _listing(folder: Path) -> set[str]:
    return {str(p.relative_to(folder)) for p in folder.rglob("*")}


@st.composite
def cli_cases(draw):
    data = draw(scenario_dicts(toml_only=True))
    sets = draw(st.lists(set_strings, max_size=2)) if draw(st.integers(0, 3)) == 0 else []
    two = draw(st.integers(0, 4)) == 0
    record = draw(st.integers(0, 5)) == 0
    return data, sets, two, record


def _run_cli(sandbox: Path, data: dict, sets: list[str], two: bool, record: bool) -> tuple[subprocess.CompletedProcess, Path]:
    cwd, home, tmp = sandbox / "work", sandbox / "home", sandbox / "tmp"
    for d in (cwd, home, tmp, cwd / "runs"):
        d.mkdir()
    (cwd / "gen.toml").write_text(tomli_w.dumps(data), encoding="utf-8")
    (cwd / "good.toml").write_text(GOOD_TOML)
    (cwd / "out.json").write_bytes(OLD_JSON)
    (cwd / "out.csv").write_bytes(OLD_CSV)
    (cwd / "runs" / "keep.rrd").write_bytes(OLD_RRD)
    args = ["run", *(["good.toml"] if two else []), "gen.toml", "--json", "out.json", "--trace", "traces" if two else "out.csv"]
    args += [] if record else ["--no-rrd"]
    for text in sets:
        args += ["--set", text]
    env = {**os.environ, "HOME": str(home), "TMPDIR": str(tmp), "PYTHONDONTWRITEBYTECODE": "1"}
    proc = subprocess.run([sys.executable, "-m", "ffbench", *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=120)
    return proc, cwd


def check_cli(data: dict, sets: list[str], two: bool, record: bool) -> None:
    root = Path(tempfile.mkdtemp(prefix="ffbench-fuzz-cli-"))
    try:
        before_tmp = set(os.listdir(tempfile.gettempdir()))
        proc, cwd = _run_cli(root, data, sets, two, record)
        note(f"exit {proc.returncode}\nstdout:\n{proc.stdout[-2000:]}\nstderr:\n{proc.stderr[-3000:]}")
        assert "Traceback" not in proc.stderr, f"traceback:\n{proc.stderr[-3000:]}"
        assert proc.returncode in (0, 1, 2), f"exit code {proc.returncode}"
        lines = proc.stderr.splitlines()
        if proc.returncode == 2:
            assert len(lines) == 1, f"exit 2 needs exactly one line on stderr, got {len(lines)}: {proc.stderr!r}"
            assert lines[0].startswith("ffbench: error:"), lines[0]
            assert "== " not in proc.stdout, f"a scenario ran before the input was refused:\n{proc.stdout[:500]}"
        # Nothing outside the working folder: the sandbox holds only work/, home/ (empty), tmp/ (empty).
        assert sorted(os.listdir(root)) == ["home", "tmp", "work"], f"written beside the working folder: {sorted(os.listdir(root))}"
        assert not os.listdir(root / "home"), f"written into HOME: {_listing(root / 'home')}"
        assert not os.listdir(root / "tmp"), f"left in TMPDIR: {_listing(root / 'tmp')}"
        name = data.get("name")
        if isinstance(name, str) and len(name) >= 6:
            strays = [e for e in set(os.listdir(tempfile.gettempdir())) - before_tmp if name in e]
            assert not strays, f"written to {tempfile.gettempdir()} with the scenario's name: {strays}"
        assert not (cwd / "MUJOCO_LOG.TXT").exists(), "MUJOCO_LOG.TXT left in the working folder"
        hidden = [str(p.relative_to(cwd)) for p in cwd.rglob(".*")]
        assert not hidden, f"temporary files left: {hidden}"
        assert (cwd / "runs" / "keep.rrd").read_bytes() == OLD_RRD, "an unrelated file in runs/ was touched"
        allowed = {"gen.toml", "good.toml", "out.json", "out.csv", "runs", "runs/keep.rrd", "traces"}
        allowed |= {f"traces/{n}.csv" for n in ("fz-good", "gen", str(name))}
        if record:
            allowed |= {str(p.relative_to(cwd)) for p in (cwd / "runs").glob("*.rrd")}
        extra = _listing(cwd) - allowed
        assert not extra, f"unexpected files in the working folder: {sorted(extra)}"
        if proc.returncode != 0:
            assert (cwd / "out.json").read_bytes() == OLD_JSON, "a failed run changed the existing out.json"
            assert (cwd / "out.csv").read_bytes() == OLD_CSV, "a failed run changed the existing out.csv"
            return
        # Success: valid, complete outputs (strict JSON: no NaN/Infinity literals).
        text = (cwd / "out.json").read_text()
        payload = json.loads(text, parse_constant=lambda c: pytest.fail(f"out.json holds the non-JSON literal {c}"))
        results = payload if isinstance(payload, list) else [payload]
        assert len(results) == (2 if two else 1)
        for res in results:
            sc = res["scenario"]
            trace = cwd / "traces" / f"{res['name']}.csv" if two else cwd / "out.csv"
            with open(trace, newline="") as fh:
                rows = list(csv.reader(fh))
            header, body = rows[0], rows[1:]
            rate, duration = float(sc["controller"]["rate"]), float(sc["duration"])
            ticks = int(math.floor(duration * rate + 1e-9)) + 1
            if res["diverged"]:
                assert res["diverged_reason"], "a diverged run must say why"
                assert len(body) <= ticks
            else:
                assert len(body) == ticks, f"{trace.name}: {len(body)} rows, expected floor(duration * rate) + 1 = {ticks}"
            assert "t" in header and all(len(r) == len(header) for r in body)
            for key, value in res["metrics"].items():
                assert value is None or isinstance(value, (int, float)) or value == "inf", f"metric {key} = {value!r}"
            if record:
                assert (cwd / "runs").glob("*.rrd")
    finally:
        import shutil

        shutil.rmtree(root, ignore_errors=True)


@CLI
@given(case=cli_cases())
@example(case=({"duration": 0.5, "controller": {"rate": 1e-320}}, [], False, False))
@example(case=({"duration": 0.5, "plant": {"a\nb": 1.0}}, [], False, False))
@example(case=({"duration": 0.5, "expect": {"max_abs_error": 10**400}}, [], False, False))
@example(case=({"duration": 0.5, "name": "fz-nan", "trajectory": {"kind": "cosine", "frequency": 1e308}}, [], False, False))
@example(case=({"duration": 0.5, "name": "fz-ok"}, ["controller.kp=1\nduration = 5"], True, False))
@example(case=({"duration": 0.5, "name": "fz-rec"}, [], False, True))
@example(case=({"duration": 0.5, "name": "fz-mjlog", "plant": {"mass": 1e308}, "shaper": {"kind": "zv"}}, [], False, False))
def test_cli_keeps_the_contract(case):
    check_cli(*case)


ODD_PATHS = [
    # (scenario file name or None for GOOD_TOML in good.toml, its text, extra arguments)
    pytest.param("bad\nname.toml", "duration = -1.0\n", [], id="newline in the scenario's file name"),
    pytest.param("bad\rname.toml", "duration = -1.0\n", [], id="CR in the scenario's file name"),
    pytest.param(None, None, ["no\nsuch.toml"], id="newline in a missing file's name"),
    pytest.param(None, None, ["--plot", "fig\n.txt"], id="newline in --plot"),
    pytest.param(None, None, ["--json", "file\n/out.json"], id="newline in --json under a file"),
    pytest.param(None, None, ["--set", "controller.k\np=1"], id="newline in a --set key"),
    pytest.param(None, None, ["--set", "controller.kp=1\n[plant]\nmass = 2"], id="more than one value in --set"),
]


@pytest.mark.parametrize("file_name, text, extra", ODD_PATHS)
def test_cli_odd_paths_and_sets_are_one_line(tmp_path, file_name, text, extra):
    """Paths and --set text come from the user's shell: a line break in them must not break the one line (or be half-used)."""
    cwd = tmp_path / "work"
    cwd.mkdir()
    (cwd / "good.toml").write_text(GOOD_TOML)
    (cwd / "file\n").write_text("a file, not a folder")
    (cwd / "out.json").write_bytes(OLD_JSON)
    args = ["run", "--no-rrd", "--json", "out.json"]
    if file_name is not None:
        (cwd / file_name).write_text(text)
        args.append(file_name)
    elif not (extra and extra[0].endswith(".toml")):
        args.append("good.toml")
    args += extra
    proc = subprocess.run([sys.executable, "-m", "ffbench", *args], cwd=cwd, env={**os.environ, "HOME": str(tmp_path)},
                          capture_output=True, text=True, timeout=120)
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    assert proc.returncode == 2, f"exit {proc.returncode}: bad input accepted?\n{proc.stdout[-1500:]}\n{proc.stderr[-1500:]}"
    lines = proc.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("ffbench: error:"), f"not one line: {proc.stderr!r}"
    assert (cwd / "out.json").read_bytes() == OLD_JSON
