"""A pytest plugin: scenario files with ``[expect]`` bounds as test items, one per scenario.

Opt-in. Installing ffbench registers the plugin (entry point group
``pytest11``), but it collects nothing until it is enabled, in either way:

- ``pytest --ffbench``: every ``*.toml`` file pytest visits that is a scenario
  with ``[expect]`` bounds becomes a test (``pytest --ffbench scenarios/``);
- ``ffbench_scenarios = scenarios other/one.toml`` in the ``[pytest]`` (or
  ``[tool.pytest.ini_options]``) section: files and folders of scenarios,
  relative to the ini file. A plain ``pytest`` then also collects them; with
  explicit arguments (``pytest tests/test_x.py``) only what the arguments name.

Where the plugin is not installed as an entry point, or plugin autoloading is
off, load it with ``-p ffbench.pytest_plugin`` (or ``pytest_plugins =
["ffbench.pytest_plugin"]`` in a ``conftest.py``) and enable it as above.

Each item runs its scenario (``ffbench.run``), checks the bounds and, for
``p95_...`` bounds, runs the scenario's ``[sweep]`` (``ffbench.check``), and
fails with the table of measured values against bounds. A file that is not a scenario (``pyproject.toml``, any TOML
without ``[expect]``) is not collected; a scenario that fails validation is a
collection error with its one-line ``InputError``. Items carry the marker
``ffbench`` (``pytest -m "not ffbench"`` skips them).
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any, Iterable

import pytest

#: A TOML file that may hold a scenario's bounds: an [expect] table, or expect = {...} / expect.key = ....
_EXPECT = re.compile(r"^[ \t]*(\[[ \t]*expect[ \t]*\]|expect[ \t]*[.=])", re.MULTILINE)

#: Top-level keys that make a TOML file with [expect] a scenario (it is then validated, and errors are reported).
_SCENARIO_KEYS = ("name", "description", "duration", "plant", "physics", "trajectory", "controller", "feedforward",
                  "shaper", "sensor", "analysis", "sweep", "disturbance")


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("ffbench", "ffbench scenarios as tests")
    group.addoption("--ffbench", action="store_true", default=False,
                    help="collect ffbench scenario files (*.toml with [expect] bounds) as tests, one per scenario")
    parser.addini("ffbench_scenarios", type="paths", default=[],
                  help="ffbench scenario files or folders to collect as tests (enables the ffbench plugin)")


def _configured(config: pytest.Config) -> list[Path]:
    return [Path(p) for p in config.getini("ffbench_scenarios")]


def _enabled(config: pytest.Config) -> bool:
    return bool(config.getoption("ffbench", False)) or bool(_configured(config))


def pytest_configure(config: pytest.Config) -> None:
    if not _enabled(config):
        return
    config.addinivalue_line("markers", "ffbench: an ffbench scenario file checked against its [expect] bounds")
    paths = _configured(config)
    source = getattr(config, "args_source", None)
    if paths and source is not None and source != pytest.Config.ArgsSource.ARGS:
        # A plain `pytest`: collect the configured scenarios too (pytest merges overlapping paths).
        config.args = [*config.args, *(str(p) for p in paths if str(p) not in config.args)]


def _under(path: Path, roots: Iterable[Path]) -> bool:
    return any(path == root or root in path.parents for root in roots)


def pytest_collect_file(file_path: Path, parent: pytest.Collector) -> pytest.Collector | None:
    config = parent.config
    if file_path.suffix != ".toml" or not _enabled(config):
        return None
    named = parent.session.isinitpath(file_path) or _under(file_path, _configured(config))
    if not (named or config.getoption("ffbench", False)):
        return None  # only the configured paths without --ffbench
    try:
        text = file_path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError):
        text = None
    if text is None:
        return ScenarioFile.from_parent(parent, path=file_path) if named else None  # named: report why it cannot be read
    if not _EXPECT.search(text):
        return None  # no bounds: nothing to test (and pyproject.toml and the like are not scenarios)
    return ScenarioFile.from_parent(parent, path=file_path)


def _shown(path: Path) -> str:
    """A path as the user would type it: relative to the working folder where that is shorter."""
    try:
        rel = os.path.relpath(path)
    except ValueError:  # another drive
        return str(path)
    return rel if len(rel) < len(str(path)) else str(path)


def _one_line(exc: BaseException, path: Path) -> str:
    """An InputError's (or UserCodeError's) line, naming the file as the user would."""
    from .errors import InputError
    from .sim.usercode import UserCodeError

    if isinstance(exc, InputError) and exc.source == str(path):
        return ": ".join(part for part in (_shown(path), exc.key, exc.message) if part)
    if isinstance(exc, UserCodeError) and exc.source == str(path):
        return f"{_shown(path)}: {exc.key}: {exc.where}: {exc.problem}"
    return str(exc)


class ScenarioFile(pytest.File):
    """A TOML file: one item if it is a scenario with [expect] bounds, none if it is not a scenario."""

    def collect(self) -> Iterable[pytest.Item]:
        from .scenario import load, read_toml

        raw = read_toml(self.path)  # InputError: cannot read, invalid TOML
        if "expect" not in raw or not any(key in raw for key in _SCENARIO_KEYS):
            return []  # not a scenario (some other file's [expect] table)
        scenario = load(self.path)  # InputError: the first thing wrong, one line
        if not scenario.expect:
            return []
        return [ScenarioItem.from_parent(self, name=scenario.name, scenario=scenario)]

    def repr_failure(self, excinfo: pytest.ExceptionInfo[BaseException]) -> Any:  # type: ignore[override]
        from .errors import InputError

        if isinstance(excinfo.value, InputError):
            return _one_line(excinfo.value, self.path)
        return super().repr_failure(excinfo)


class Interrupted(Exception):
    """A scenario's run stopped before its end (Ctrl-C, or the user's law raised KeyboardInterrupt): a failure, never a pass."""


class BoundsFailed(Exception):
    """A scenario's measured values against its bounds, at least one of them failed."""

    def __init__(self, rows: list, diverged: str = "") -> None:
        self.rows, self.diverged = rows, diverged
        super().__init__(f"{sum(not r.passed for r in rows)} of {len(rows)} checks failed")


from .cli.common import _fmt  # noqa: E402  (the CLI's number format, so the table reads the same)


def table(rows: list) -> str:
    """The checks as a table: metric, measured, bound, pass/FAIL."""
    body = [[r.metric, _fmt(r.value), "" if r.bound is None else _fmt(r.bound),
             "pass" if r.passed else "FAIL: not a number" if r.not_a_number else "FAIL"] for r in rows]
    header = ["metric", "measured", "bound", "result"]
    widths = [max(len(row[i]) for row in body + [header]) for i in range(len(header))]

    def line(row: list[str]) -> str:
        return "  ".join(cell.ljust(w) if i == 0 else cell.rjust(w) if i < 3 else cell for i, (cell, w) in enumerate(zip(row, widths))).rstrip()

    return "\n".join([line(header), line(["-" * w for w in widths])] + [line(row) for row in body])


def _headline(rows: list) -> str:
    """The failed checks in one line (pytest's short summary shows the first line of the failure)."""
    parts = []
    for r in rows:
        if r.passed:
            continue
        if r.metric == "diverged":
            parts.append("diverged" + (f" at t = {r.value:.4g} s" if r.value is not None else ""))
        elif r.metric == "interrupted":
            parts.append(f"interrupted at t = {r.value:.4g} s")
        elif r.not_a_number:
            parts.append(f"{r.metric} is not a number (NaN)")
        elif r.value is None:
            parts.append(f"{r.metric} not measured")
        else:
            parts.append(f"{r.metric} {_fmt(r.value)} > {_fmt(r.bound)}")
    return "; ".join(parts)


class ScenarioItem(pytest.Item):
    """One scenario: run it and check its [expect] bounds."""

    def __init__(self, *, scenario: Any, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.scenario = scenario
        self.add_marker("ffbench")

    def runtest(self) -> None:
        import ffbench
        from .sim.usercode import guard_prepared

        result = ffbench.run(guard_prepared(ffbench.prepare(self.scenario)))
        cut = result.trace.interrupted_at
        if cut is not None:
            # Ctrl-C (or the law's own KeyboardInterrupt) stopped the run; the loop kept what ran. A bound that
            # holds on part of a run says nothing: the test fails, and the session stops as Ctrl-C asks.
            self.session.shouldstop = f"ffbench: the run of {self.scenario.name} was interrupted"
            raise Interrupted(f"interrupted at t = {cut:.4g} s of {self.scenario.duration:g} s: the run did not finish, its bounds are not checked")
        rows = ffbench.check(result, sweeps=True)  # the bounds, "did not diverge", and the [sweep] percentiles
        for r in rows:
            if r.metric != "diverged":
                self.user_properties.append((r.metric, r.value))
        if not all(r.passed for r in rows):
            reason = ""
            if result.diverged:
                reason = f"the run diverged at t = {result.diverged_at:.4g} s" + (f": {result.trace.divergence}" if result.trace.divergence else "")
            raise BoundsFailed(rows, reason)

    def repr_failure(self, excinfo: pytest.ExceptionInfo[BaseException], style: Any = None) -> Any:
        from .errors import InputError
        from .sim.usercode import UserCodeError

        exc = excinfo.value
        if isinstance(exc, BoundsFailed):
            lines = [_headline(exc.rows), ""]
            if exc.diverged:
                lines += [exc.diverged, ""]
            return "\n".join(lines + [f"{self.scenario.name} ({_shown(self.path)}):", table(exc.rows)])
        if isinstance(exc, InputError):
            return _one_line(exc, self.path)
        if isinstance(exc, Interrupted):
            return f"{self.scenario.name} ({_shown(self.path)}): {exc}"
        if isinstance(exc, UserCodeError):
            text = _one_line(exc, self.path)
            if self.config.getoption("tbstyle", "auto") in ("auto", "long") and exc.original is not None:
                text += "\n\n" + exc.formatted_traceback().rstrip()
            return text
        return super().repr_failure(excinfo, style)

    def reportinfo(self) -> tuple[Path, int | None, str]:
        return self.path, None, f"ffbench scenario {self.name}"
