"""Where the shipped models and scenarios are: inside the installed package, or in a source tree.

A wheel (or `pip install .`) carries them as package data, `ffbench/models`
and `ffbench/scenarios` (pyproject.toml maps the top-level `models/` and
`scenarios/`, their source, there). A source checkout, editable or not
installed, has them beside the package.
"""

from __future__ import annotations

from pathlib import Path

_PACKAGE = Path(__file__).resolve().parent


def _shipped(name: str) -> Path:
    inside = _PACKAGE / name
    return inside if inside.is_dir() else _PACKAGE.parent / name


MODELS_DIR = _shipped("models")
SCENARIOS_DIR = _shipped("scenarios")


def shipped_scenarios() -> list[Path]:
    """The shipped scenario files, by name."""
    return sorted(SCENARIOS_DIR.glob("*.toml"))


def shipped_scenario(name: str) -> Path | None:
    """The shipped scenario called `name` (with or without .toml), or None."""
    stem = name[:-5] if name.endswith(".toml") else name
    if not stem or "/" in stem or "\\" in stem or stem.startswith("."):
        return None
    path = SCENARIOS_DIR / f"{stem}.toml"
    return path if path.is_file() else None
