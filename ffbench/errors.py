"""The one error type for bad input: it names where, which key and what is wrong."""

from __future__ import annotations


class InputError(Exception):
    """Bad input (scenario file, CLI flag, model).

    Its message is one line, ``<source>: <key>: <what is wrong>``; the CLI prints
    it and exits with code 2. It pickles intact, so it crosses process-pool
    and Ray boundaries as itself.

    Args:
        source: the file (or ``--set``, or the CLI flag) the bad value came from.
        key: the dotted scenario key, or "" when the whole source is at fault.
        message: what is wrong, with the offending value.
    """

    def __init__(self, source: str, key: str, message: str) -> None:
        # One line, whatever the parts hold: every line break and control whitespace becomes a space.
        self.source, self.key, self.message = (" ".join(str(part).split()) for part in (source, key, message))
        super().__init__(": ".join(part for part in (self.source, self.key, self.message) if part))

    def __reduce__(self):
        return (type(self), (self.source, self.key, self.message))

