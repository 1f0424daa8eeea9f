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



def check_seed(flag: str, seed) -> None:
    """A random seed: a whole number >= 0 (numpy refuses a negative one with a traceback)."""
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise InputError(flag, str(seed), "must be a whole number >= 0")


def check_span(flag: str, seconds: float, rate: float, what: str = "the run") -> None:
    """A length of time given by a flag [s]: > 0, and its ticks at `rate` [Hz] within half the memory.

    A time of 1e308 s is finite, but its tick count is not (`round` overflows) and no machine holds it.
    """
    from .scenario import BYTES_PER_TICK, _available_memory

    if not (isinstance(seconds, (int, float)) and seconds > 0):  # nan fails too
        raise InputError(flag, f"{seconds:g}" if isinstance(seconds, float) else str(seconds), "must be > 0 s")
    ticks = seconds * rate
    need, available = ticks * BYTES_PER_TICK, _available_memory()
    if need == float("inf"):
        raise InputError(flag, f"{seconds:g}", f"too long: {what} at {rate:g} Hz is more control ticks than a number holds")
    if need > 0.5 * available:
        raise InputError(flag, f"{seconds:g}", f"too long: {what} at {rate:g} Hz is {ticks:.3g} control ticks, "
                         f"about {need / 1e9:.3g} GB of memory: more than half of the {available / 1e9:.3g} GB available")
