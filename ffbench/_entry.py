"""The `ffbench` command (and ``python -m ffbench``): `ffbench.cli.main`, after starting the recording's writer.

``ffbench run`` records by default, and the writer process spends about half
a second importing rerun: started here, before the CLI's own modules (numpy,
the scenario layer) load, it gets that much of a head start on the
simulation it runs beside. Whether the command line records is guessed from
its words; `ffbench.cli.cmd_run` takes the writer if it needs one (and starts
one itself if the guess said no), and an unused writer ends at exit, so a
wrong guess costs only time.
"""

from __future__ import annotations

import sys
from typing import Sequence


def records(argv: Sequence[str]) -> bool:
    """Whether `argv` (without the program's name) looks like an ``ffbench run`` that records."""
    if not argv or argv[0] != "run":
        return False
    flags = [a.split("=", 1)[0] for a in argv[1:] if a.startswith("--")]
    if any(f in ("-h", "--help") for f in argv[1:]) or any(len(f) > 3 and "--help".startswith(f) for f in flags):
        return False
    live = any(len(f) > 3 and any(name.startswith(f) for name in ("--spawn", "--connect", "--serve")) for f in flags)
    # argparse takes any unambiguous prefix of an option (--no-r for --no-rrd).
    return live or not any(len(f) > len("--no-") and "--no-rrd".startswith(f) for f in flags)


def main(argv: Sequence[str] | None = None) -> int:
    if records(sys.argv[1:] if argv is None else argv):
        from .outputs.recording import Writer

        Writer.start_early()
    from .cli import main as cli_main

    return cli_main(argv)
