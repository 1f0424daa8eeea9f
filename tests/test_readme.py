"""The README stays true: every key, metric, column and scenario it should document is there."""

from __future__ import annotations

import dataclasses

from ffbench.metrics import METRIC_NAMES
from ffbench.scenario import LISTS, SECTIONS
from ffbench.trace import COLUMNS
from reference import ROOT, SCENARIOS

README = (ROOT / "README.md").read_text()


def test_every_scenario_key_is_documented():
    for name, cls in LISTS.items():
        assert f"`[[{name}]]`" in README
        for f in dataclasses.fields(cls):
            assert f"| `{f.name}` |" in README, f"{name}.{f.name} missing from README"
    for section, cls in SECTIONS.items():
        assert f"`[{section}]`" in README
        for f in dataclasses.fields(cls):
            assert f"| `{f.name}` |" in README, f"{section}.{f.name} missing from README"


def test_every_metric_and_column_is_documented():
    for name in METRIC_NAMES:
        assert f"| `{name}` |" in README, name
    for name in COLUMNS:
        assert f"| `{name}` |" in README, name


def test_every_shipped_scenario_is_described():
    for f in SCENARIOS.glob("*.toml"):
        assert f"`{f.stem}`" in README, f"{f.stem} missing from the README's scenario table"


def test_readme_commands_and_ci_agree():
    assert "pip install -e '.[test]' && pytest" in README
    assert "pip install -e '.[test]' && pytest" in (ROOT / ".ci" / "run").read_text()
