"""Writing outputs: every file ffbench writes goes through here.

- Atomic: a reader sees the old file or the new, never a part. The new
  content goes to a temporary file with a unique name beside the target,
  which replaces the target only when it is complete.
- Clean: the temporary file is removed on every exit path (an error, Ctrl-C,
  SIGTERM, which the CLI turns into an exception); `cleanup()` removes any
  left by a path that could not unwind.
- Honest: the file gets the mode the user's umask gives a new file (not
  mkstemp's 0600), and a write error names the user's path, never the
  temporary one.
- JSON-safe numbers: `json_safe`.
"""

from __future__ import annotations

import contextlib
import errno
import math
import os
import tempfile
from pathlib import Path
from typing import Any, Iterator

#: Temporary files being written now (removed by `cleanup` if their writer could not unwind).
_PENDING: set[Path] = set()


def _umask_mode() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def _user_error(exc: OSError, path: Path) -> OSError:
    """The same error, naming the user's path."""
    err = OSError(exc.errno, exc.strerror or str(exc), str(path))
    return err


def check_writable(path: Path, what: str = "") -> None:
    """Raise an OSError naming `path` now if it cannot be written (a directory, a folder that cannot be made or written).

    It makes the folder (as writing would) and creates and removes a
    temporary file in it: the one test that holds for root too.
    """
    path = Path(path)
    if path.is_dir():
        raise OSError(errno.EISDIR, "is a directory" + (f" ({what})" if what else ""), str(path))
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".probe")
        os.close(fd)
        os.unlink(name)
    except OSError as exc:
        raise _user_error(exc, path) from None


def _temporary_beside(path: Path) -> Path:
    """A new, unique, pending temporary file beside `path`, keeping its suffix; errors name `path`."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.is_dir():
            raise OSError(errno.EISDIR, "is a directory", str(path))
        fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}")
        os.close(fd)
    except OSError as exc:
        raise _user_error(exc, path) from None
    tmp = Path(name)
    _PENDING.add(tmp)
    return tmp


@contextlib.contextmanager
def atomic_path(path: Path | str) -> Iterator[Path]:
    """A unique temporary path beside `path` to write to; it replaces `path` if the block succeeds.

    For writers that want a file name (matplotlib, rerun). The temporary file
    keeps the target's suffix (so a writer that picks its format from it
    still does).
    """
    path = Path(path)
    tmp = _temporary_beside(path)
    try:
        yield tmp
        os.chmod(tmp, _umask_mode())
        os.replace(tmp, path)
    except OSError as exc:
        raise _user_error(exc, path) from None
    finally:
        _PENDING.discard(tmp)
        with contextlib.suppress(OSError):
            tmp.unlink()


def write_atomic(path: Path | str, content: str | bytes) -> None:
    """Write a text (or bytes) file so that a reader sees the old content or the new, never a part."""
    with atomic_path(path) as tmp:
        if isinstance(content, bytes):
            tmp.write_bytes(content)
        else:
            with open(tmp, "w", encoding="utf-8", newline="") as fh:
                fh.write(content)


class Outputs:
    """The outputs of one command, replaced together or not at all.

    Each is written to a unique temporary file beside its target as soon as it
    is ready (`write`, or `stage` for writers that want a file name);
    `commit` renames them all into place at the end. Until then every existing
    output is untouched, so a command that fails halfway (a full disk, a bad
    path, Ctrl-C before the end) leaves all of them as they were. Used as a
    context manager, it discards what it staged if the block raises.
    """

    def __init__(self) -> None:
        self._staged: list[tuple[Path, Path]] = []

    def stage(self, path: Path | str) -> Path:
        """A temporary file beside `path` (keeping its suffix) that becomes `path` at `commit`."""
        path = Path(path)
        tmp = _temporary_beside(path)
        self._staged.append((tmp, path))
        return tmp

    @contextlib.contextmanager
    def writing(self, path: Path | str) -> Iterator[Path]:
        """`stage`, for a writer that takes a file name: its errors name `path`, not the temporary file."""
        tmp = self.stage(path)
        try:
            yield tmp
        except OSError as exc:
            raise _user_error(exc, Path(path)) from None

    def write(self, path: Path | str, content: str | bytes) -> None:
        """Stage a text (or bytes) file."""
        tmp = self.stage(path)
        try:
            if isinstance(content, bytes):
                tmp.write_bytes(content)
            else:
                with open(tmp, "w", encoding="utf-8", newline="") as fh:
                    fh.write(content)
        except OSError as exc:
            raise _user_error(exc, Path(path)) from None

    def commit(self) -> None:
        """Rename every staged file into place (same folder: no copy, no space needed)."""
        mode = _umask_mode()
        try:
            for tmp, path in self._staged:
                os.chmod(tmp, mode)
            for tmp, path in self._staged:
                os.replace(tmp, path)
                _PENDING.discard(tmp)
        except OSError as exc:
            raise _user_error(exc, path) from None
        finally:
            self.discard()

    def discard(self) -> None:
        """Remove what was staged and not committed."""
        for tmp, _ in self._staged:
            _PENDING.discard(tmp)
            with contextlib.suppress(OSError):
                tmp.unlink()
        self._staged.clear()

    def __enter__(self) -> "Outputs":
        return self

    def __exit__(self, *exc) -> None:
        self.discard()


def cleanup() -> None:
    """Remove every temporary file still pending (for exit paths that cannot unwind)."""
    for tmp in list(_PENDING):
        with contextlib.suppress(OSError):
            tmp.unlink()
        _PENDING.discard(tmp)


def json_safe(value: Any) -> Any:
    """Plain data for JSON: infinities as "inf"/"-inf", NaN as null (JSON has neither)."""
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None if math.isnan(value) else ("inf" if value > 0 else "-inf")
    return value
