"""The docs cannot drift: generated tables, the README's tour and the troubleshooting messages, checked.

- The reference tables in docs/ (scenario keys, metrics, trace columns, CLI options)
  must be exactly what `ffbench.doctables` generates from the schema today.
- The README's scenario file is docs/first-move.toml, and it is what it says it is:
  the shipped notes-friction-no-ff (and with the tour's feedforward, notes-friction-full-ff).
- The tour's commands print what the README shows.
- Every error message docs/troubleshooting.md shows is what that command prints.
- The site's navigation lists every page, and the README links only to pages that exist.
"""

from __future__ import annotations

import re
import shlex
import shutil

import numpy as np
import pytest

import ffbench
from ffbench import cli, doctables
from reference import ROOT

README = (ROOT / "README.md").read_text()
DOCS = ROOT / "docs"
PAGES = sorted(DOCS.glob("*.md"))


def _fenced(text: str, info: str) -> list[str]:
    """The fenced code blocks of a Markdown text with this info string, without their fences."""
    return [m.group(1) for m in re.finditer(rf"^```{info}\n(.*?)^```$", text, re.S | re.M)]


def _indented(text: str) -> list[list[str]]:
    """The indented (4-space) code blocks of a Markdown text, as lists of lines without the indent."""
    blocks, current = [], None
    for line in text.splitlines() + [""]:
        if line.startswith("    "):
            current = (current or []) + [line[4:]]
        elif line.strip() == "" and current is not None:
            current.append("")
        else:
            if current:
                blocks.append(current)
            current = None
    for block in blocks:
        while block and block[-1] == "":
            block.pop()
    return blocks


# -- generated tables ------------------------------------------------------------


def test_generated_tables_are_what_the_schema_gives():
    tables = doctables.generators()
    for page in PAGES:
        text = page.read_text()
        fresh = doctables.render(text, tables)
        assert fresh == text, f"{page.name}: a generated table differs from the schema; run python -m ffbench.doctables docs"


def test_every_table_is_on_a_page():
    used = [name for page in PAGES for name in doctables.blocks(page.read_text())]
    missing = sorted(set(doctables.generators()) - set(used))
    assert not missing, f"generated tables on no docs page: {missing}"
    assert len(used) == len(set(used)), f"a generated table on two pages: {sorted(n for n in used if used.count(n) > 1)}"


def test_a_changed_table_is_found(tmp_path):
    """The check sees a table that is not what the schema gives (a row lost, a meaning edited by hand)."""
    page = tmp_path / "docs" / "keys.md"
    page.parent.mkdir()
    good = doctables.render(doctables.BEGIN.format(name="keys.controller") + "\n" + doctables.END + "\n")
    assert "| `kp` | 40.0 | N/m |" in good
    page.write_text(good.replace("| `kp` | 40.0 |", "| `kp` | 50.0 |"))
    assert doctables.main([str(page.parent), "--check"]) == 1
    assert doctables.main([str(page.parent)]) == 0 and page.read_text() == good
    assert doctables.main([str(page.parent), "--check"]) == 0


def test_cli_tables_list_every_option():
    parser = cli.build_parser()
    commands = doctables._subcommands(parser)
    text = (DOCS / "cli.md").read_text()
    for name, (_, sub) in commands.items():
        for action in sub._actions:
            for flag in action.option_strings:
                if flag not in ("-h", "--help"):
                    assert re.search(rf"\| `[^`]*{re.escape(flag)}\b", text), f"ffbench {name} {flag} missing from docs/cli.md"


def test_index_is_the_readme():
    assert (DOCS / "index.md").read_text() == doctables.index_page(README), "docs/index.md is not the README; run python -m ffbench.doctables docs"


# -- the README ---------------------------------------------------------------------


def test_readme_is_a_front_door():
    lines = README.splitlines()
    assert len(lines) <= 300, f"README.md has {len(lines)} lines: the reference belongs in docs/"
    for link in re.findall(r"\]\((docs/[^)#]+)", README):
        assert (ROOT / link).is_file(), f"README links to {link}, which does not exist"
    linked = {link.split("#")[0] for link in re.findall(r"\]\(docs/([^)]+)\)", README)}
    for page in PAGES:
        if page.name != "index.md":
            assert page.name in linked, f"docs/{page.name} is not linked from the README"


def test_readme_highlights_are_shipped_scenarios():
    shipped = (DOCS / "shipped.md").read_text()
    names = re.findall(r"^\| `([\w-]+)` \|", README, re.M)
    assert len(names) >= 5, names
    for name in names:
        assert (ROOT / "scenarios" / f"{name}.toml").is_file(), f"the README's table names {name}, which is not shipped"
        assert f"`{name}`" in shipped, f"{name} is in the README's table but not in docs/shipped.md"


def test_readme_scenario_is_the_file():
    blocks = _fenced(README, "toml")
    assert blocks and blocks[0] == (DOCS / "first-move.toml").read_text(), "the README's scenario file is not docs/first-move.toml"
    assert 15 <= len([line for line in blocks[0].splitlines() if line.strip()]) <= 20


def test_first_move_is_the_shipped_tuning_move():
    """docs/first-move.toml leaves out keys at their defaults: the same trace as notes-friction-no-ff, bit for bit."""
    mine = ffbench.run(ffbench.load(str(DOCS / "first-move.toml")))
    shipped = ffbench.run(ffbench.load("notes-friction-no-ff"))
    for column in ("setpoint", "position", "force"):
        np.testing.assert_array_equal(mine.trace[column], shipped.trace[column], err_msg=column)
    # The tour's feedforward is notes-friction-full-ff's.
    command = next(line for block in _indented(README) for line in block if line.startswith("ffbench run docs/first-move.toml --set"))
    words = shlex.split(command)
    overrides = [words[i + 1] for i, w in enumerate(words) if w == "--set"]
    with_ff = ffbench.run(ffbench.load(str(DOCS / "first-move.toml"), overrides))
    assert with_ff.metrics == ffbench.run(ffbench.load("notes-friction-full-ff")).metrics, overrides


@pytest.fixture
def clone(tmp_path, monkeypatch):
    """A folder laid out as the tour expects (docs/first-move.toml), as the working directory."""
    (tmp_path / "docs").mkdir()
    shutil.copy(DOCS / "first-move.toml", tmp_path / "docs")
    monkeypatch.chdir(tmp_path)
    return tmp_path


def _output_after(command: str) -> list[str]:
    """The README's indented output block that follows the block holding `command`."""
    blocks = _indented(README)
    i = next(i for i, b in enumerate(blocks) if command in b)
    return blocks[i + 1]


def _shows(shown: list[str], out: list[str]) -> bool:
    """Whether `out` holds the lines `shown` in order, contiguous except where `shown` has a "..." line."""
    segments, current = [], []
    for line in shown:
        if line == "...":
            segments.append(current)
            current = []
        else:
            current.append(line)
    segments.append(current)
    at = 0
    for segment in segments:
        starts = [i for i in range(at, len(out) - len(segment) + 1) if out[i:i + len(segment)] == segment]
        if not starts:
            return False
        at = starts[0] + len(segment)
    return True


def test_shows_reads_the_ellipsis():
    out = ["a", "b", "c", "d"]
    assert _shows(["a", "...", "c", "d"], out) and _shows(["b", "c"], out)
    assert not _shows(["a", "c"], out) and not _shows(["c", "...", "a"], out)


def test_tour_run_prints_what_the_readme_shows(clone, capsys):
    command = "ffbench run docs/first-move.toml --plot first-move.png"
    assert cli.main(shlex.split(command)[1:]) == 0
    out = capsys.readouterr().out.splitlines()
    shown = _output_after(command)
    assert len(shown) >= 8
    assert _shows(shown, out), "the README shows:\n" + "\n".join(shown) + "\nffbench prints:\n" + "\n".join(out)
    assert (clone / "first-move.png").is_file() and (clone / "runs" / "first-move.rrd").is_file()


def test_tour_check_passes_as_the_readme_shows(clone, capsys):
    script = _fenced(README, "sh")[0]
    assert script.startswith("cp docs/first-move.toml my-move.toml\ncat >> my-move.toml <<'EOF'\n"), script
    appended = script.split("<<'EOF'\n", 1)[1].split("\nEOF\n", 1)[0] + "\n"
    shutil.copy(clone / "docs" / "first-move.toml", clone / "my-move.toml")
    with open(clone / "my-move.toml", "a") as f:
        f.write(appended)
    command = script.rstrip("\n").splitlines()[-1]
    assert command == "ffbench check my-move.toml"
    assert cli.main(shlex.split(command)[1:]) == 0
    out = capsys.readouterr().out.splitlines()
    shown = next(b for b in _indented(README) if b and b[0].startswith("scenario  metric"))
    assert _shows([line.rstrip() for line in shown], [o.rstrip() for o in out]), "ffbench check prints:\n" + "\n".join(out)


# -- troubleshooting ------------------------------------------------------------------

TROUBLE = (DOCS / "troubleshooting.md").read_text()


def _cases() -> list[tuple[str, str]]:
    cases = []
    for block in _fenced(TROUBLE, "console"):
        lines = block.rstrip("\n").splitlines()
        assert lines[0].startswith("$ ffbench ") and len(lines) == 2, block
        cases.append((lines[0][2:], lines[1]))
    return cases


def test_troubleshooting_shows_the_common_errors():
    assert len(_cases()) >= 20


@pytest.mark.parametrize("command, message", _cases(), ids=[c for c, _ in _cases()])
def test_troubleshooting_message_is_what_ffbench_prints(command, message, clone, capsys):
    """Each command on the page, run in a folder with the tour's my-move.toml and the page's files, prints the page's line."""
    shutil.copy(clone / "docs" / "first-move.toml", clone / "my-move.toml")
    for block in _fenced(TROUBLE, "toml") + _fenced(TROUBLE, "python"):
        name = block.splitlines()[0].removeprefix("# ").strip()
        (clone / name).write_text(block)
    code = cli.main(shlex.split(command)[1:])
    err = capsys.readouterr().err.strip().splitlines()
    assert code in (1, 2), f"{command}: exit code {code}"
    pattern = ".*".join(re.escape(part) for part in message.split("..."))
    assert err and re.fullmatch(pattern, err[-1]), f"{command}\n  the page: {message}\n  ffbench:  {err[-1] if err else '(nothing)'}"


# -- the site ---------------------------------------------------------------------------


def test_site_navigation_lists_every_page():
    nav = re.findall(r"^\s+- [^:]+: (\S+\.md)$", (ROOT / "mkdocs.yml").read_text(), re.M)
    assert sorted(nav) == sorted(p.name for p in PAGES), nav
    assert nav[0] == "index.md"


def test_ci_builds_the_site_after_the_tests():
    ci = (ROOT / ".ci" / "run").read_text()
    tests, build = ci.find("pytest"), ci.find("mkdocs build --strict")
    assert 0 <= tests < build, ci
    assert "set -euo pipefail" in ci  # a failing test stops the script before the build, with its exit code
