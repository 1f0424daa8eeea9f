"""The reference tables of the docs, generated from the schema so that the docs cannot drift.

Each table is derived from the one place that defines it: the scenario keys from the
dataclasses of `ffbench.scenario`, the metrics from `ffbench.results.metrics.METRICS` and
`JOINT_METRICS`, the trace columns from `ffbench.results.trace.COLUMNS`, `JOINT_COLUMNS` and
`TIP_COLUMNS`, and the command line from the argparse parser of `ffbench.cli`.

A docs page holds a table between two markers::

    <!-- generated: keys.plant (python -m ffbench.doctables docs) -->
    ...the table...
    <!-- end generated -->

`python -m ffbench.doctables docs` rewrites every such block in the Markdown files
under ``docs/``, and writes the site's home page ``docs/index.md`` from the README
beside ``docs/`` (its links made relative to ``docs/``); `--check` writes nothing and
only reports the pages that differ (exit 1), which is what the tests check.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import re
import sys
from pathlib import Path
from typing import Callable, Iterable, Sequence

BEGIN = "<!-- generated: {name} (python -m ffbench.doctables docs) -->"
END = "<!-- end generated -->"
_BLOCK = re.compile(r"<!-- generated: (?P<name>[\w.-]+) \(python -m ffbench\.doctables docs\) -->\n(?P<body>.*?)<!-- end generated -->", re.S)


def _cell(text: str) -> str:
    """Text safe inside a Markdown table cell: a literal | would split the cell, and outside a code span
    a <name> would be taken for an HTML tag (its < is escaped; >= stays as it is)."""
    parts = str(text).replace("|", "\\|").replace("\n", " ").split("`")
    return "`".join(p if i % 2 else re.sub(r"<(?=[A-Za-z/!])", "&lt;", p) for i, p in enumerate(parts))


def _table(header: Sequence[str], rows: Iterable[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for row in rows:
        lines.append("| " + " | ".join(_cell(c) for c in row) + " |")
    return "\n".join(lines) + "\n"


def _default(f: dataclasses.Field, section: str) -> str:
    """A key's default as the docs show it: a TOML value, or where it comes from."""
    value = f.default
    if value is None:
        return "file's value" if section == "plant" else "(see meaning)"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, float) and math.isinf(value):
        return "inf"
    return repr(value)


def key_table(section: str) -> str:
    """The keys of one scenario section (`[plant]`, ...) or array of tables (`[[disturbance]]`)."""
    from .scenario import LISTS, PER_JOINT, SECTIONS

    cls = SECTIONS.get(section) or LISTS[section]
    rows = []
    for f in dataclasses.fields(cls):
        doc = f.metadata["doc"]
        if f"{section}.{f.name}" in PER_JOINT:
            doc += " (list: one per joint)"
        rows.append((f"`{f.name}`", _default(f, section), f.metadata["unit"], doc))
    return _table(("key", "default", "unit", "meaning"), rows)


def top_level_table() -> str:
    """The top-level keys of a scenario file (not dataclass fields: `Scenario` resolves them)."""
    rows = [
        ("`name`", "the file's stem", "", "names output files and recording entities: letters, digits, `_`, `-`, `+`, `.` and inner spaces, at most 100 characters, not starting with `.`"),
        ("`description`", '""', "", "what the scenario shows (printed by `ffbench run` and `ffbench list`)"),
        ("`duration`", "(required)", "s", "simulated time"),
    ]
    from .scenario import TOP_LEVEL

    assert tuple(r[0].strip("`") for r in rows) == TOP_LEVEL, "doctables: the top-level keys changed"
    return _table(("key", "default", "unit", "meaning"), rows)


def metric_table() -> str:
    """Every metric (`[expect]`, `--json`), then the per-joint ones of a plant with several joints."""
    from .results.metrics import JOINT_METRICS, METRICS

    rows = [(f"`{name}`", unit, meaning) for name, (unit, meaning) in METRICS.items()]
    rows += [(f"`{name}_<joint>`", unit, f"several joints: {meaning}") for name, (unit, meaning) in JOINT_METRICS.items()]
    return _table(("metric", "unit", "meaning"), rows)


def column_table() -> str:
    """Every trace column of a one-joint plant and the tool point's, and a user's recorded signals."""
    from .results.trace import COLUMNS, TIP_COLUMNS, USER_PREFIX

    rows = [(f"`{name}`", unit, ("several joints: " if name in TIP_COLUMNS else "") + meaning) for name, (unit, meaning) in COLUMNS.items()]
    rows.append((f"`{USER_PREFIX}<name>`", "", "a signal your controller recorded with `info.record(name, value)` (NaN where it did not)"))
    return _table(("column", "unit", "meaning"), rows)


def joint_column_table() -> str:
    """The per-joint columns of a plant with several joints (`<column>_<joint>`)."""
    from .results.trace import JOINT_COLUMNS, unit_of

    return _table(("column", "unit", "meaning"), ((f"`{name}_<joint>`", f"{unit} or {unit_of(name, 'rad')}", meaning)
                                                   for name, (unit, meaning) in JOINT_COLUMNS.items()))


def capability_table() -> str:
    """What needs a lumped plant (`ffbench.plant.CAPABILITIES`): the table every refusal's reason comes from."""
    from .plant import CAPABILITIES

    return _table(("needs a lumped plant", "why"), ((f"`{name}`", why) for name, why in CAPABILITIES.items()))


def _subcommands(parser: argparse.ArgumentParser) -> dict[str, tuple[str, argparse.ArgumentParser]]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            helps = {a.dest: (a.help or "").replace("%%", "%") for a in action._choices_actions}  # as argparse prints it
            return {name: (helps.get(name, ""), p) for name, p in action.choices.items()}
    return {}


def _usage_of(action: argparse.Action) -> str:
    if not action.option_strings:
        metavar = action.metavar or action.dest
        return f"{metavar}..." if action.nargs in ("+", "*") else str(metavar)
    flag = ", ".join(action.option_strings)
    if action.nargs == 0:
        return flag
    metavar = action.metavar or (("{" + ",".join(action.choices) + "}") if action.choices else action.dest.upper())
    return f"{flag} {metavar}"


def _help_of(action: argparse.Action) -> str:
    text = action.help or ""
    try:
        text = text % {"default": action.default, "prog": "ffbench", "dest": action.dest}
    except (KeyError, TypeError, ValueError):
        pass
    if action.choices and not action.option_strings:
        text += " (" + ", ".join(map(str, action.choices)) + ")"
    return text


def command_table() -> str:
    """The commands of `ffbench` and what each does."""
    from .cli import build_parser

    return _table(("command", "what it does"), ((f"`ffbench {name}`", help_) for name, (help_, _) in _subcommands(build_parser()).items()))


def options_table(command: str) -> str:
    """The arguments and options of one `ffbench` command, as its argparse parser defines them."""
    from .cli import build_parser

    _, parser = _subcommands(build_parser())[command]
    rows = []
    for action in parser._actions:
        if isinstance(action, argparse._HelpAction):
            continue
        default = action.default
        shown = "" if default in (None, False, [], argparse.SUPPRESS) or action.nargs == 0 else repr(default) if isinstance(default, str) else str(default)
        rows.append((f"`{_usage_of(action)}`", shown, _help_of(action)))
    return _table(("argument", "default", "meaning"), rows)


def generators() -> dict[str, Callable[[], str]]:
    """Every table a docs page may hold, by the name its marker gives."""
    from .cli import build_parser
    from .scenario import LISTS, SECTIONS

    out: dict[str, Callable[[], str]] = {"keys.top": top_level_table}
    for section in (*SECTIONS, *LISTS):
        out[f"keys.{section}"] = (lambda s=section: key_table(s))
    out["metrics"] = metric_table
    out["columns"] = column_table
    out["columns.joint"] = joint_column_table
    out["capabilities"] = capability_table
    out["cli.commands"] = command_table
    for name in _subcommands(build_parser()):
        out[f"cli.{name}"] = (lambda n=name: options_table(n))
    return out


def render(text: str, tables: dict[str, Callable[[], str]] | None = None) -> str:
    """The page with every generated block replaced by what its generator gives now.

    Raises:
        KeyError: a marker names a table that no generator makes.
    """
    tables = generators() if tables is None else tables

    def replace(match: re.Match) -> str:
        name = match.group("name")
        if name not in tables:
            raise KeyError(f"no generated table {name!r}; one of {', '.join(tables)}")
        return BEGIN.format(name=name) + "\n" + tables[name]() + END

    return _BLOCK.sub(replace, text)


def blocks(text: str) -> list[str]:
    """The names of the generated blocks in a page, in order."""
    return [m.group("name") for m in _BLOCK.finditer(text)]


INDEX_NOTE = "<!-- generated from README.md by python -m ffbench.doctables docs: edit the README -->\n"


def index_page(readme: str) -> str:
    """The site's home page: the README, its links into docs/ made relative to docs/."""
    return INDEX_NOTE + re.sub(r"\]\(docs/", "](", readme)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m ffbench.doctables", description="rewrite the generated tables in the docs' Markdown pages")
    parser.add_argument("docs", nargs="?", default="docs", help="the docs folder (default: docs)")
    parser.add_argument("--check", action="store_true", help="write nothing; exit 1 if a page differs from what the generators give")
    args = parser.parse_args(argv)
    tables = generators()
    docs = Path(args.docs)
    readme = docs.resolve().parent / "README.md"
    index = docs / "index.md"
    stale = []
    pages = sorted(set(docs.rglob("*.md")) | ({index} if readme.is_file() else set()))
    for page in pages:
        text = page.read_text() if page.is_file() else ""
        new = index_page(readme.read_text()) if page == index and readme.is_file() else render(text, tables)
        if new != text:
            stale.append(page)
            if not args.check:
                page.write_text(new)
    for page in stale:
        print(f"{page}: {'differs from the schema' if args.check else 'rewritten'}")
    return 1 if stale and args.check else 0


if __name__ == "__main__":
    sys.exit(main())
