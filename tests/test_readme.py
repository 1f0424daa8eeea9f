"""The docs stay true: every key, metric, column and scenario they should document is there.

The reference moved from the README to docs/ (issue 18): the scenario keys are in
docs/scenarios.md, the metrics and trace columns in docs/outputs.md, the shipped
scenarios in docs/shipped.md. The README keeps the set-up commands that CI runs.
"""

from __future__ import annotations

import dataclasses

from ffbench.results.metrics import JOINT_METRICS, METRIC_NAMES
from ffbench.scenario import LISTS, SECTIONS, TOP_LEVEL
from ffbench.results.trace import COLUMNS, JOINT_COLUMNS
from reference import ROOT, SCENARIOS

README = (ROOT / "README.md").read_text()
DOCS = ROOT / "docs"
KEYS = (DOCS / "scenarios.md").read_text()
OUTPUTS = (DOCS / "outputs.md").read_text()
SHIPPED = (DOCS / "shipped.md").read_text()


def test_every_scenario_key_is_documented():
    for name in TOP_LEVEL:
        assert f"| `{name}` |" in KEYS, f"top-level key {name} missing from docs/scenarios.md"
    for name, cls in LISTS.items():
        assert f"`[[{name}]]`" in KEYS
        for f in dataclasses.fields(cls):
            assert f"| `{f.name}` |" in KEYS, f"{name}.{f.name} missing from docs/scenarios.md"
    for section, cls in SECTIONS.items():
        assert f"`[{section}]`" in KEYS
        for f in dataclasses.fields(cls):
            assert f"| `{f.name}` |" in KEYS, f"{section}.{f.name} missing from docs/scenarios.md"


def test_every_metric_and_column_is_documented():
    for name in METRIC_NAMES:
        assert f"| `{name}` |" in OUTPUTS, f"metric {name} missing from docs/outputs.md"
    for name in JOINT_METRICS:
        assert f"| `{name}_<joint>` |" in OUTPUTS, f"per-joint metric {name} missing from docs/outputs.md"
    for name in COLUMNS:
        assert f"| `{name}` |" in OUTPUTS, f"column {name} missing from docs/outputs.md"
    for name in JOINT_COLUMNS:
        assert f"| `{name}_<joint>` |" in OUTPUTS, f"per-joint column {name} missing from docs/outputs.md"


def test_every_shipped_scenario_is_described():
    for f in SCENARIOS.glob("*.toml"):
        assert f"`{f.stem}`" in SHIPPED, f"{f.stem} missing from docs/shipped.md's scenario table"


def test_readme_commands_and_ci_agree():
    assert "pip install -e '.[test]' && pytest" in README
    assert "pip install -e '.[test]' && pytest" in (ROOT / ".ci" / "run").read_text()
