"""Loading the user's code named in a scenario: ``"file.py:Name"`` (relative to the scenario) or ``"module:Name"``.

Errors in finding or importing it are `InputError` (one line, the key that
named it); errors while it runs inside the loop are `UserCodeError`, which
names the tick and the time and keeps the original exception for
``--traceback``.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
import traceback
from pathlib import Path
from typing import Any

from ..errors import InputError


class UserCodeError(Exception):
    """The user's code failed while ffbench ran it.

    Attributes:
        key: the scenario key that named the code (``controller.law``, ``feedforward.function``).
        where: when it failed ("tick 1234 (t = 1.234 s)" or "before the run").
        problem: what went wrong, one line.
        original: the exception it raised, if any (for ``--traceback``).
    """

    def __init__(self, source: str, key: str, where: str, problem: str, original: BaseException | None = None) -> None:
        self.source, self.key, self.where, self.problem, self.original = source, key, where, problem, original
        super().__init__(f"{source}: {key}: {where}: {problem}")

    def __reduce__(self):
        return (type(self), (self.source, self.key, self.where, self.problem, None))

    def formatted_traceback(self) -> str:
        if self.original is None:
            return ""
        return "".join(traceback.format_exception(self.original))


class HardExit(SystemExit):
    """``os._exit(code)`` called while a command ran (see ``ffbench.cli``): a `SystemExit` that says so."""


def _exit_call(exc: SystemExit) -> str:
    return "os._exit" if isinstance(exc, HardExit) else "sys.exit"


class LawExited(Exception):
    """The user's code called ``sys.exit()`` (raised `SystemExit`) while ffbench ran it.

    It is an `Exception`, so the loop reports it as the user's failure at that
    tick (the trace up to there kept) instead of ending the whole process with
    exit code 0, as a bare `SystemExit` would: a CI gate must not pass on it.
    """

    def __init__(self, code: object = None, call: str = "sys.exit") -> None:
        self.code = code
        super().__init__(f"called {call}()" if code is None else f"called {call}({code!r})")


class _Guarded:
    """A user's law with its `SystemExit` turned into `LawExited` (see `guarded`)."""

    __slots__ = ("law", "reset")

    def __init__(self, law: Any) -> None:
        self.law = law
        reset = getattr(law, "reset", None)
        if reset is not None:
            def guarded_reset(info: Any) -> None:
                try:
                    reset(info)
                except SystemExit as exc:
                    raise LawExited(exc.code, _exit_call(exc)) from exc

            self.reset = guarded_reset

    def __call__(self, k: int, reading: Any) -> Any:
        try:
            return self.law(k, reading)
        except SystemExit as exc:
            raise LawExited(exc.code, _exit_call(exc)) from exc


def guarded(law: Any) -> Any:
    """The law, such that a ``sys.exit()`` inside it (or its ``reset``) is the law's failure, not ffbench's exit."""
    if law is None or isinstance(law, _Guarded):
        return law
    return _Guarded(law)


def guard_prepared(ready: Any) -> Any:
    """A prepared run (`ffbench.sim.runner.Prepared`) whose user's law is `guarded`; anything else as it is."""
    import dataclasses

    law = getattr(ready, "law", None)
    if law is None or isinstance(law, _Guarded) or not dataclasses.is_dataclass(ready):
        return ready
    return dataclasses.replace(ready, law=guarded(law))


def describe(exc: BaseException) -> str:
    """An exception as one line: its type and message."""
    if isinstance(exc, LawExited):
        return str(exc)
    text = " ".join(str(exc).split())
    return f"raised {type(exc).__name__}" + (f": {text}" if text else "")


def load_object(spec: str, source: str, key: str) -> Any:
    """The object named by ``"path/to/file.py:Name"`` or ``"package.module:Name"``."""
    if not isinstance(spec, str) or spec.count(":") < 1:
        raise InputError(source, key, f"expected 'file.py:Name' or 'module:Name', got {spec!r}")
    where, _, name = spec.rpartition(":")
    if not where or not name.isidentifier():
        raise InputError(source, key, f"expected 'file.py:Name' or 'module:Name', got {spec!r}")
    try:
        if where.endswith(".py"):
            path = Path(where)
            if not path.is_absolute() and source not in ("<dict>", ""):
                path = Path(source).parent / path
            if not path.is_file():
                raise InputError(source, key, f"no such file {str(path)!r}")
            module_name = f"ffbench_user_{abs(hash(str(path.resolve())))}"
            spec_ = importlib.util.spec_from_file_location(module_name, path)
            if spec_ is None or spec_.loader is None:
                raise InputError(source, key, f"cannot load {str(path)!r} as Python")
            module = importlib.util.module_from_spec(spec_)
            sys.modules[module_name] = module
            spec_.loader.exec_module(module)
        else:
            module = importlib.import_module(where)
    except InputError:
        raise
    except ModuleNotFoundError as exc:
        raise InputError(source, key, f"cannot import {where!r}: {describe(exc)}") from None
    except BaseException as exc:  # the user's module raised while being imported
        if isinstance(exc, KeyboardInterrupt):
            raise
        raise InputError(source, key, f"importing {where!r} {describe(exc)}") from None
    try:
        return getattr(module, name)
    except AttributeError:
        raise InputError(source, key, f"{where!r} has no {name!r}") from None
