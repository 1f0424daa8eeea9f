"""Rerun recordings: every run as scalar series, an animated 3D scene, documents and a default blueprint.

The recording reads only the trace (and the resolved scenario and metrics for
its documents). It is written by a separate process (`Writer`), which imports
rerun and encodes while the caller simulates: the caller only hands it the
trace's columns, chunk by chunk as the run proceeds, over a socket. Signals
go to rerun in columns (`send_columns`), so a live viewer can watch a long
run while it runs.

Entity paths (under ``<name>/`` when one recording holds several scenarios):
``signals/...`` for the series in `SERIES` (one joint is the N = 1 case: a plant
with several joints has them under ``signals/<joint>/...``, `series_of`),
``signals/error_bound/upper`` and ``.../lower`` for the ``[expect]`` bound of the
body the scenario is about (``signals/<joint>/error_bound/...`` and
``signals/tip/error_bound/upper`` on several joints: `error_bounds`), ``world/...``
for the 3D scene, ``scenario`` and ``metrics`` for the documents. Timeline:
``sim_time`` (a duration). Every series' name says its unit, each joint has its
own colour, and the blueprint has one plot per quantity and unit, named with it.

The file is written atomically (`ffbench.files.atomic_path`): the writer
fills a unique temporary file beside the target, which replaces the target
only once the recording is complete. The temporary file is removed on every
other way out: an error, Ctrl-C, SIGTERM (of either process), or the death of
the calling process (the writer watches its socket and, on Linux, asks for a
signal when its parent dies).
"""

from __future__ import annotations

import atexit
import contextlib
import errno
import os
import signal
import socket
import subprocess
import sys
import threading
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

from ..files import atomic_path, check_writable
from .layout import COLUMNS, USER_PREFIX, _layout, _scene_of, error_bounds, metrics_markdown, prefix_of, scenario_toml
from .layout import JOINT_PALETTE, JOINT_ROLES, PALETTE, SERIES, channels, joint_column  # noqa: F401  (re-exported: the names users import from here)
from .rrd_writer import _BUFFER, _WRITER_SIGNALS, _receive_message, _send_message
from .rrd_writer import reachable, record_learning  # noqa: F401  (re-exported: the names users import from here)

if TYPE_CHECKING:  # the calling process never imports rerun
    from ..sim.runner import Result
    from ..scenario import Scenario
    from ..results.trace import Trace


class RecordingError(OSError):
    """The recording could not be written (reported by the writer process); names the recording's path."""


#: Writers and recorders still open, stopped and dropped when the interpreter exits.
_LIVE: set = set()


# The cyclic garbage collector is off while the writer imports (rerun's ~500 modules: 7% of their import time);
# `_writer_main` turns it on again once rerun is in.
_BOOT = ("import gc; gc.disable(); import sys; sys.path.insert(0, sys.argv[1]); from ffbench.outputs.rrd_writer import _writer_main; "
         "_writer_main(*map(int, sys.argv[2:]))")


class Writer:
    """The process that writes a recording: it imports rerun and encodes while the caller simulates.

    Start it as early as possible (the ``ffbench`` command does so before its
    CLI loads: `start_early`, `take`), then hand it to `Recorder`. It ends when the recording is closed or dropped,
    and when the calling process ends or dies. It runs in a session of its own,
    so that Ctrl-C and a signal to the caller's process group (``timeout``,
    ``kill -- -PGID``) go to the caller alone, which then closes or drops the
    recording. A SIGTERM sent to the writer itself (a service stop signals
    every process, the caller with it) lets the caller close it: the writer
    goes on while the caller keeps sending, and drops the recording and ends
    once the caller has been silent for `TERM_GRACE` seconds.
    """

    def __init__(self) -> None:
        ours, theirs = socket.socketpair()
        with contextlib.suppress(OSError):
            ours.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, _BUFFER)
        main = threading.current_thread() is threading.main_thread()  # a parent-death signal follows the creating thread
        root = str(Path(__file__).resolve().parent.parent)
        # Started with SIGTERM and SIGHUP blocked (a signal mask survives exec): one that comes while it starts
        # waits for its handlers instead of killing it before it can clean up.
        masked = hasattr(signal, "pthread_sigmask")
        previous = signal.pthread_sigmask(signal.SIG_BLOCK, _WRITER_SIGNALS) if masked else None
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-c", _BOOT, root, str(theirs.fileno()), str(os.getpid()), str(int(main))],
                pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, start_new_session=True,
                # rerun's own (Rust) log lines would add to ffbench's one line; its errors come back as exceptions.
                # The writer does no linear algebra: numpy's OpenBLAS threads (one per core, spinning at start)
                # would only take CPU from the simulation beside it.
                env={**os.environ, "RUST_LOG": os.environ.get("RUST_LOG", "off"),
                     "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS", "1")},
            )
        finally:
            if masked:
                signal.pthread_sigmask(signal.SIG_SETMASK, previous)
            theirs.close()
        self._sock = ours
        self.gone = False  # the process can no longer be reached
        self.used = False
        _LIVE.add(self)

    #: The writer `start_early` started, until `take` hands it over.
    _early: Writer | None = None

    @classmethod
    def start_early(cls) -> None:
        """Start the writer a command is about to need, before the command's own modules load (`ffbench._entry`).

        An unused one ends when the interpreter exits, like any writer.
        """
        if cls._early is None:
            cls._early = cls()

    @classmethod
    def take(cls) -> Writer:
        """The writer `start_early` started (once), else a new one.

        One that has died since is taken all the same: its recording fails as one whose writer dies later does.
        """
        early, cls._early = cls._early, None
        return early if early is not None else cls()

    def send(self, message: Any) -> None:
        if self.gone:
            return
        try:
            _send_message(self._sock, message)
        except OSError:  # it ended (an error it reports, or a signal): see `receive`
            self.gone = True
        except BaseException:  # Ctrl-C or SIGTERM within a message: the stream is cut; closing it ends the writer
            self.gone = True
            raise

    def receive(self) -> Any:
        """The writer's next message, or ("error", ...) saying why there is none."""
        try:
            return _receive_message(self._sock)
        except (EOFError, OSError):
            code = self._proc.wait()
            how = f"was killed by signal {-code}" if code < 0 else f"ended with exit code {code}"
            return ("error", 0, f"the recording process {how} before the recording was complete")

    def release(self) -> None:
        """Close the connection without waiting: the process has finished and is ending (it is reaped at exit)."""
        self.gone = True
        with contextlib.suppress(OSError):
            self._sock.close()

    def stop(self, timeout: float = 10.0, ending: bool = False) -> None:
        """Close the connection and wait for the process to end (killing it after `timeout` seconds).

        Args:
            ending: the process is ending of itself (told to shut down): let it
                finish before closing the connection, whose end would stop it at once.
        """
        _LIVE.discard(self)
        if ending:
            with contextlib.suppress(subprocess.TimeoutExpired):
                self._proc.wait(timeout)
        self.gone = True
        with contextlib.suppress(OSError):
            self._sock.close()
        try:
            self._proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()


class Recorder:
    """A rerun recording of one or several runs, to a file and/or a live viewer.

    Use `stream(name)` as the ``on_chunk`` of `ffbench.run`, then `finish(result)`;
    `close()` at the end waits for the writer and moves the file into place
    (atomically: an existing file is replaced only by a complete recording).
    `close(complete=False)` drops it.

    Args:
        scenarios: the scenarios, in the order they run.
        path: the .rrd file, or None for a live viewer only.
        spawn: open a rerun viewer and stream to it.
        connect: the URL of a running viewer to stream to.
        serve: serve the recording (gRPC) and a web viewer until `shutdown`.
        grpc_port, web_port: the ports of `serve` and `spawn`.
        writer: a `Writer` started earlier (default: one is started now).
        staged_for: set when `path` is a temporary file the caller staged for this
            target (`ffbench.files.Outputs.stage`): the recording is written straight
            into it and the caller renames it; errors name the target. The writer
            still removes it if the recording is dropped or the caller dies.
    """

    def __init__(
        self,
        scenarios: Sequence[Scenario],
        path: Path | str | None = None,
        spawn: bool = False,
        connect: str | None = None,
        serve: bool = False,
        grpc_port: int = 9876,
        web_port: int = 9090,
        writer: Writer | None = None,
        staged_for: Path | str | None = None,
    ) -> None:
        self.scenarios = list(scenarios)
        self.path = None if path is None else Path(path)
        self._staged = staged_for is not None and self.path is not None
        self._shown = Path(staged_for) if staged_for is not None else self.path  # the path messages name
        self.serve = serve
        grpc_url = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
        self.web_url = f"http://localhost:{web_port}/?url={grpc_url}" if serve else None
        self._file = None  # the atomic_path context of the file
        self._closed = False
        names = [s.name for s in self.scenarios]
        several = len(names) > 1
        self._scenes = {s.name: _scene_of(s) for s in self.scenarios}
        self._zero: dict[str, frozenset] = {}
        robots = [tuple(c[len("position_"):] for _, c in sc.joints) if sc is not None and sc.robot else () for sc in self._scenes.values()]
        from ..plant import target_is_b  # not at the top: the writer process loads this module, and not MuJoCo

        load = [False if robots[i] else target_is_b(s) for i, s in enumerate(self.scenarios)]
        rotary = [sc is not None and not sc.robot for sc in self._scenes.values()]
        layouts = [_layout(s, self._scenes[s.name], b) for s, b in zip(self.scenarios, load)]
        runs = [(s.name, prefix_of(s.name, several), PALETTE[i % len(PALETTE)] if several else None, s.controller.measure == "b", b, r)
                for i, (s, b, r) in enumerate(zip(self.scenarios, load, rotary))]
        try:
            tmp = None
            if self._staged:
                tmp = str(self.path)
            elif self.path is not None:
                check_writable(self.path)
                self._file = atomic_path(self.path)
                tmp = str(self._file.__enter__())
            if writer is None or writer.used:
                writer = Writer()
            writer.used = True
            self._writer = writer
            writer.send(("open", dict(tmp=tmp, path=None if self._shown is None else str(self._shown), spawn=spawn, connect=connect,
                                      serve=serve, grpc_port=grpc_port, web_port=web_port, names=names, load=load, runs=runs, robots=robots,
                                      layouts=layouts)))
        except BaseException:
            self._release(False)
            if writer is not None:
                writer.stop()
            raise
        _LIVE.add(self)

    def stream(self, name: str, zero: Sequence[str] = ()):
        """The ``on_chunk`` callback of `ffbench.run` for the scenario `name`.

        Args:
            zero: columns known before the run to be zero at every tick (`ffbench.sim.runner.zero_columns`):
                they are not recorded.
        """
        self._zero[name] = frozenset(zero)

        def on_chunk(chunk: Trace) -> None:
            self.send(name, chunk)

        return on_chunk

    def send(self, name: str, chunk: Trace) -> None:
        """Hand one stretch of a trace to the writer (its columns, copied into the message)."""
        scene = self._scenes.get(name)
        zero = self._zero.get(name, ())
        if scene is not None:
            self._writer.send(("chunk", name, chunk.rate, scene.message(chunk, zero)))
            return
        self._writer.send(("chunk", name, chunk.rate, {c: chunk[c] for c in chunk if (c in COLUMNS or c.startswith(USER_PREFIX)) and c not in zero}))

    def finish(self, result: Result) -> None:
        """The documents of a finished run and the bounds of its errors (`error_bounds`)."""
        ends = (float(result.trace.t[0]), float(result.trace.t[-1])) if len(result.trace) else None
        self._writer.send(("finish", result.name, scenario_toml(result.scenario), metrics_markdown(result), error_bounds(result), ends))

    def _release(self, complete: bool) -> None:
        """Move the file into place (complete) or remove the temporary file."""
        if self._staged and not complete:
            with contextlib.suppress(OSError):
                self.path.unlink()
        f, self._file = self._file, None
        if f is None:
            return
        if complete:
            f.__exit__(None, None, None)
        else:  # atomic_path removes its temporary file when its block fails
            f.__exit__(_Dropped, _Dropped(), None)

    def close(self, complete: bool = True) -> None:
        """Wait for the writer to finish; move the file into place if the recording is complete, else drop it.

        Raises:
            RecordingError: the writer could not write the recording (the file is then dropped).
        """
        if self._closed:
            return
        self._closed = True
        _LIVE.discard(self)
        if not complete:
            self._writer.send(("abort",))
            self._writer.stop()
            self._release(False)
            return
        self._writer.send(("close",))
        try:
            reply = self._writer.receive()
        except BaseException:  # Ctrl-C while waiting: the recording is not complete
            self._writer.stop()
            self._release(False)
            raise
        if reply[0] != "closed":
            self._writer.stop()
            self._release(False)
            _, code, message = reply
            raise RecordingError(code or errno.EIO, message, None if self._shown is None else str(self._shown))
        if not self.serve:
            self._writer.release()  # the file is complete: no need to wait for the process to end
        self._release(True)

    def shutdown(self) -> None:
        """Stop serving (after `close`)."""
        if self.serve:
            self._writer.send(("shutdown",))
            self._writer.stop(ending=True)


class _Dropped(Exception):
    """The recording is incomplete: its temporary file goes."""


@atexit.register
def _at_exit() -> None:
    for item in list(_LIVE):
        if isinstance(item, Recorder):
            item.close(complete=False)
    for item in list(_LIVE):
        item.stop(timeout=5.0)
