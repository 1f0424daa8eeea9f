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
    if isinstance(exc, SystemExit):
        return str(LawExited(exc.code, _exit_call(exc)))
    text = " ".join(str(exc).split())
    return f"raised {type(exc).__name__}" + (f": {text}" if text else "")


def refused(fn: Any, params: dict[str, Any], *args: Any, partial: bool = False) -> str | None:
    """Why ``fn(*args, **params)`` does not fit fn's signature (a parameter it does not take, one left out unless
    `partial`), or None where it fits or the signature is unknown: a TypeError raised inside a call that fits is the
    user's code failing."""
    import inspect

    try:
        signature = inspect.signature(fn)
        (signature.bind_partial if partial else signature.bind)(*args, **params)
    except TypeError as exc:
        return " ".join(str(exc).split())
    except ValueError:  # no signature to read (a builtin)
        return None
    return None


#: The user's own modules that loading each user's file (or module) brought in: its key (`_key`) -> their files.
#: Recorded when it is loaded (Python imports a module once per process, so a later load sees nothing new).
_IMPORTED: dict[str, set[Path]] = {}


def _key(where: str, source: str) -> str:
    if not where.endswith(".py"):
        return where
    path = Path(where)
    if not path.is_absolute() and source not in ("<dict>", ""):
        path = Path(source).parent / path
    return str(path.resolve())


def _not_ours(path: Path) -> bool:
    """A file of an installed package, the standard library or ffbench itself: not the user's."""
    import sysconfig

    if {"site-packages", "dist-packages"} & set(path.parts):
        return True
    paths = sysconfig.get_paths()
    for top in {paths.get("stdlib"), paths.get("platstdlib"), str(Path(__file__).resolve().parents[1])} - {None}:
        if path.is_relative_to(Path(top).resolve()):
            return True
    return False


def _local_modules(module: Any, root: Path, new: list[Any]) -> set[Path]:
    """The files of the user's own modules among `new` (loaded while `module` was) and those `module`'s names come
    from (imported before: Python loads a module once): under `root`, not installed packages or the standard library."""
    found: set[Path] = set()
    own = getattr(module, "__file__", None)
    candidates = list(new)
    for value in list(vars(module).values()):  # `import helper`, `from helper import f` of a module loaded before
        if isinstance(value, type(sys)):
            candidates.append(value)
            continue
        try:
            name = getattr(value, "__module__", None)
        except Exception:  # noqa: BLE001 - the user's object, whatever its attributes do
            continue
        if isinstance(name, str) and name in sys.modules:
            candidates.append(sys.modules[name])
    for m in candidates:
        f = getattr(m, "__file__", None)
        if not isinstance(f, str) or f == own:
            continue
        path = Path(f).resolve()
        if path.is_file() and path.is_relative_to(root) and not _not_ours(path):
            found.add(path)
    return found


def local_imports(spec: str, source: str, key: str) -> list[Path]:
    """The user's own Python modules that the code named by `spec` imports (and, for ``"module:Name"``, that module's
    own file when it is the user's), found by loading it if it was not loaded yet: what a sweep's plan hashes.

    A module counts as the user's when its file lies in the folder tree of the user's file (for ``"pkg.mod:Name"``,
    of its top package) and not in an installed package or the standard library.
    """
    where = spec.rpartition(":")[0] if isinstance(spec, str) else ""
    k = _key(where, source)
    if k not in _IMPORTED:
        load_object(spec, source, key)
    return sorted(_IMPORTED.get(k, ()))


def load_object(spec: str, source: str, key: str) -> Any:
    """The object named by ``"path/to/file.py:Name"`` or ``"package.module:Name"``."""
    if not isinstance(spec, str) or spec.count(":") < 1:
        raise InputError(source, key, f"expected 'file.py:Name' or 'module:Name', got {spec!r}")
    where, _, name = spec.rpartition(":")
    if not where or not name.isidentifier():
        raise InputError(source, key, f"expected 'file.py:Name' or 'module:Name', got {spec!r}")
    before = set(sys.modules)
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
    own = getattr(module, "__file__", None)
    if isinstance(own, str):
        own_path = Path(own).resolve()
        up = 0 if where.endswith(".py") else where.count(".") + (own_path.stem == "__init__")  # "pkg.mod": pkg's folder
        root = own_path.parents[min(up, len(own_path.parents) - 1)]
        new = [m for m in (sys.modules.get(n) for n in set(sys.modules) - before) if m is not None]
        found = _local_modules(module, root, new)
        if not where.endswith(".py") and not _not_ours(own_path):
            found.add(own_path)  # "module:Name": the module itself is the user's file
        _IMPORTED.setdefault(_key(where, source), set()).update(found)
    try:
        return getattr(module, name)
    except AttributeError:
        raise InputError(source, key, f"{where!r} has no {name!r}") from None
