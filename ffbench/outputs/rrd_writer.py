"""The writer process of a recording: the socket protocol, the rerun stream and its sinks, the process's exits.

The caller's side is `ffbench.outputs.recording`; this module runs in the
process it starts (`Writer`), which imports rerun. `record_learning` writes an
ILC recording in-process.
"""

from __future__ import annotations

import contextlib
import errno
import os
import pickle
import signal
import socket
import struct
import sys
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..files import atomic_path
from .layout import BOUND_COLOR, PALETTE, Series, TIMELINE, WORLD_FPS, _CART, _HEIGHT, _LOAD, _LOAD_OFFSET, blueprint, series_of, warn

if TYPE_CHECKING:  # the calling process never imports rerun
    import numpy as np
    import rerun as rr


_HEADER = struct.Struct("!Q")
#: Socket buffer asked for on both sides (the kernel may give less): a chunk of the trace (a few MB) then goes
#: into the kernel at once, without waiting for the writer to read it.
_BUFFER = 8 << 20


def _send_message(sock: socket.socket, message: Any) -> None:
    """A pickled message; numpy arrays go out of band, straight from their memory (no copy into the pickle)."""
    buffers: list[pickle.PickleBuffer] = []
    data = pickle.dumps(message, protocol=5, buffer_callback=buffers.append)
    raws = [b.raw() for b in buffers]
    sock.sendall(_HEADER.pack(len(data)) + _HEADER.pack(len(raws)) + b"".join(_HEADER.pack(r.nbytes) for r in raws) + data)
    for raw in raws:
        sock.sendall(raw)


def _receive_message(sock: socket.socket) -> Any:
    """The next message; EOFError when the other side has gone."""

    def exactly(n: int) -> bytearray:
        buf = bytearray(n)
        view, got = memoryview(buf), 0
        while got < n:
            k = sock.recv_into(view[got:])
            if not k:
                raise EOFError
            got += k
        return buf

    size = _HEADER.size
    head = exactly(2 * size)
    (n,), (count,) = _HEADER.unpack(head[:size]), _HEADER.unpack(head[size:])
    lengths = [_HEADER.unpack_from(exactly(size))[0] for _ in range(count)]
    data = exactly(n)
    return pickle.loads(data, buffers=[exactly(k) for k in lengths])


#: Seconds of silence from its caller after which a writer that got SIGTERM drops the recording and ends.
TERM_GRACE = 5.0
#: The signals the writer handles itself (blocked until its handlers are in place).
_WRITER_SIGNALS = {signal.SIGTERM, signal.SIGHUP}


def _time_column(t: np.ndarray) -> rr.TimeColumn:
    import numpy as np
    import rerun as rr

    # Integer nanoseconds: converted once, not by every send.
    return rr.TimeColumn(TIMELINE, duration=np.round(t * 1e9).astype("timedelta64[ns]"))


def reachable(url: str, timeout: float = 1.0) -> bool:
    """Whether something listens at a viewer URL's host and port."""
    from urllib.parse import urlparse

    parsed = urlparse(url)
    try:
        with socket.create_connection((parsed.hostname or "127.0.0.1", parsed.port or 9876), timeout=timeout):
            return True
    except OSError:
        return False


@dataclass
class _Run:
    prefix: str
    color: tuple[int, int, int] | None  # the variant's colour in a multi-scenario recording
    measure_b: bool
    load: bool  # the run is about the load B: B's error and position take the variant's colour
    rotary: bool = False  # a plant with one joint that is a hinge (rad, N m)
    two_mass: bool | None = None  # known from the first chunk
    shapes: list | None = None  # a robot's geoms (entity names under world/robot/)
    path: tuple | None = None  # a robot's commanded and actual tool points at the scene's frames


class _Rerun:
    """The recording stream and its sinks; logs what `Recorder` hands over."""

    def __init__(self, tmp: str | None, spawn: bool, connect: str | None, serve: bool, grpc_port: int, web_port: int,
                 names: list[str], load: list[bool], runs: list[tuple], path: str | None = None, robots: list | None = None,
                 layouts: list | None = None) -> None:
        import rerun as rr

        self.serve, self.tmp = serve, tmp
        self.rec = rr.RecordingStream("ffbench", recording_id=str(uuid.uuid4()))
        self.runs = {name: _Run(*rest) for name, *rest in runs}
        sinks: list = []
        if tmp is not None:
            sinks.append(rr.FileSink(tmp))
        if connect:
            if reachable(connect):
                sinks.append(rr.GrpcSink(connect))
            else:
                warn(f"no rerun viewer reachable at {connect}; recording to the file only")
        if spawn:
            if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
                warn("--spawn: no display to open a viewer on (DISPLAY is not set); use --serve for a web viewer")
            else:
                url = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
                self.rec.spawn(port=grpc_port, connect=False)
                if reachable(url, timeout=2.0):
                    sinks.append(rr.GrpcSink(url))
                else:
                    warn("--spawn: the rerun viewer did not start; recording to the file only")
        if serve:
            sinks.append(rr.GrpcServerSink(port=grpc_port))
            grpc_url = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
            rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=grpc_url)
        self.enabled = bool(sinks)
        if self.enabled:
            self.rec.set_sinks(*sinks, default_blueprint=blueprint(names, load, robots or (), layouts or ()))

    def _start(self, run: _Run, name: str, chunk: dict, series: list[Series]) -> None:
        """Static parts, logged with the first chunk: series styles, the world's up axis, the rail and the boxes (or the tool points)."""
        import rerun as rr

        two = "position_b" in chunk
        run.two_mass = two
        p, rec = run.prefix, self.rec
        own = ("error_b", "force", "position_b") if run.load else ("error", "force", "position", "tip_error")
        for s in series:
            color = run.color if run.color and s.column in own else s.color
            label = f"{name}: {s.label}" if run.color else s.label
            rec.log(p + s.path, rr.SeriesLines(colors=[color], names=[label], widths=[1.5]), static=True)
        rec.log(p + "world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)  # MuJoCo's frame: z up
        if "_joints" in chunk:
            rec.log(p + "world/tool/commanded", rr.Points3D.from_fields(colors=[(140, 140, 140)], radii=[0.012]), static=True)
            rec.log(p + "world/tool/actual", rr.Points3D.from_fields(colors=[(214, 39, 40)], radii=[0.01]), static=True)
            run.path = ([], [])
        if "_shapes" in chunk:  # drawn from the model's geoms (`_geoms`)
            return
        rec.log(p + "world/rail", rr.Boxes3D(centers=[[0.5, 0, 0.005]], half_sizes=[[1.5, 0.01, 0.005]], colors=[(150, 150, 150)]), static=True)
        if two:
            rec.log(p + "world/mass_a", rr.Boxes3D.from_fields(half_sizes=[_CART], colors=[(51, 115, 204)], labels=["A"]), static=True)
            rec.log(p + "world/mass_b", rr.Boxes3D.from_fields(half_sizes=[_LOAD], colors=[(217, 115, 38)], labels=["B"]), static=True)
            rec.log(p + "world/spring", rr.LineStrips3D.from_fields(colors=[(90, 90, 90)], radii=[0.006]), static=True)
        else:
            rec.log(p + "world/mass", rr.Boxes3D.from_fields(half_sizes=[_CART], colors=[(51, 115, 204)]), static=True)
        rec.log(p + "world/setpoint", rr.Points3D.from_fields(colors=[(214, 39, 40)], radii=[0.015]), static=True)

    def chunk(self, name: str, rate: float, chunk: dict) -> None:
        """Log one stretch of a trace: every series (one joint's or several's: `series_of`), and the 3D scene at `WORLD_FPS`."""
        import numpy as np
        import rerun as rr

        if not self.enabled:
            return
        run = self.runs[name]
        joints = chunk.get("_joints", ())
        series = series_of(chunk, joints, chunk.get("_units", ()), run.rotary)
        if run.two_mass is None:
            self._start(run, name, chunk, series)
        p, rec = run.prefix, self.rec
        t = chunk["t"]
        times = _time_column(t)
        scalars = rr.Scalars.descriptor_scalars()
        for s in series:
            # The column rr.Scalars.columns(scalars=...) builds (one scalar per row), without its per-call overhead.
            column = rr.ComponentColumn(scalars, rr.components.ScalarBatch(chunk[s.column]))
            rec.send_columns(p + s.path, indexes=[times], columns=[column])
        if "_scene" in chunk:  # drawn from the model's geoms: a robot, or a rotary plant turning
            idx = self._geoms(run, chunk, "robot" if joints else "plant")
            if joints and len(idx) and "tip_x" in chunk:
                wt = _time_column(t[idx])
                actual = np.c_[chunk["tip_x"][idx], chunk["tip_y"][idx], chunk["tip_z"][idx]]
                wanted = np.c_[chunk["tip_setpoint_x"][idx], chunk["tip_setpoint_y"][idx], chunk["tip_setpoint_z"][idx]]
                rec.send_columns(p + "world/tool/actual", indexes=[wt], columns=rr.Points3D.columns(positions=actual))
                rec.send_columns(p + "world/tool/commanded", indexes=[wt], columns=rr.Points3D.columns(positions=wanted))
                run.path[0].append(wanted)
                run.path[1].append(actual)
            return
        # The scene: every `step`-th tick, on the same global grid whatever the chunking.
        step = max(1, round(rate / WORLD_FPS))
        first = t[0] * rate
        idx = np.flatnonzero((np.round(first) + np.arange(len(t))) % step == 0)
        if not len(idx):
            return
        wt = _time_column(t[idx])
        z = np.full(len(idx), _HEIGHT)
        zero = np.zeros(len(idx))
        if run.two_mass:
            xa, xb = chunk["position_a"][idx], chunk["position_b"][idx] + _LOAD_OFFSET
            rec.send_columns(p + "world/mass_a", indexes=[wt], columns=rr.Boxes3D.columns(centers=np.c_[xa, zero, z]))
            rec.send_columns(p + "world/mass_b", indexes=[wt], columns=rr.Boxes3D.columns(centers=np.c_[xb, zero, z]))
            strips = np.stack([np.c_[xa + _CART[0], zero, z], np.c_[xb - _LOAD[0], zero, z]], axis=1)
            # One (frames, 2, 3) array: rerun converts it at once (a list of strips goes strip by strip).
            rec.send_columns(p + "world/spring", indexes=[wt], columns=rr.LineStrips3D.columns(strips=strips).partition([1] * len(idx)))
        else:
            x = chunk["position"][idx]
            rec.send_columns(p + "world/mass", indexes=[wt], columns=rr.Boxes3D.columns(centers=np.c_[x, zero, z]))
        # The setpoint marker rides above the mass it is meant for.
        r = chunk["setpoint"][idx] + (_LOAD_OFFSET if run.measure_b else 0.0)
        rec.send_columns(p + "world/setpoint", indexes=[wt], columns=rr.Points3D.columns(positions=np.c_[r, zero, z + 0.07]))

    def _geoms(self, run: _Run, chunk: dict, group: str):
        """The plant's geoms under world/<group>/: their shapes with the first chunk, their poses at the scene's frames (the frames' ticks)."""
        import rerun as rr

        p, rec = run.prefix, self.rec
        if "_shapes" in chunk:
            for gname, kind, size, color in chunk["_shapes"]:
                path = p + f"world/{group}/{gname}"
                if kind == "box":
                    rec.log(path, rr.Boxes3D(half_sizes=[size], colors=[color]), static=True)
                elif kind == "cylinder":
                    rec.log(path, rr.Cylinders3D(lengths=[2 * size[1]], radii=[size[0]], colors=[color]), static=True)
                elif kind == "capsule":
                    rec.log(path, rr.Capsules3D(lengths=[2 * size[1]], radii=[size[0]], colors=[color]), static=True)
                else:
                    rec.log(path, rr.Ellipsoids3D(half_sizes=[[size[0]] * 3], colors=[color]), static=True)
            run.shapes = [g[0] for g in chunk["_shapes"]]
        scene = chunk["_scene"]
        idx = scene["idx"]
        if len(idx):
            wt = _time_column(chunk["t"][idx])
            for i, gname in enumerate(run.shapes):
                rec.send_columns(p + f"world/{group}/{gname}", indexes=[wt],
                                 columns=rr.Transform3D.columns(translation=scene["pos"][:, i], quaternion=scene["quat"][:, i]))
        return idx

    def finish(self, name: str, toml: str, markdown: str, bounds: list, ends: tuple[float, float] | None) -> None:
        """The documents, the tool point's paths, and the error bounds (`error_bounds`: path, bound, two-sided, metric)."""
        import numpy as np
        import rerun as rr

        if not self.enabled:
            return
        run = self.runs[name]
        if getattr(run, "path", None) and run.path[0]:  # the tool point's paths, whole
            self.rec.log(run.prefix + "world/tool/commanded_path", rr.LineStrips3D([np.concatenate(run.path[0])], colors=[(140, 140, 140)], radii=[0.003]), static=True)
            self.rec.log(run.prefix + "world/tool/actual_path", rr.LineStrips3D([np.concatenate(run.path[1])], colors=[(214, 39, 40)], radii=[0.002]), static=True)
        p, rec = run.prefix, self.rec
        rec.log(p + "scenario", rr.TextDocument(toml, media_type=rr.MediaType.TEXT), static=True)
        rec.log(p + "metrics", rr.TextDocument(markdown, media_type=rr.MediaType.MARKDOWN), static=True)
        if ends is None:
            return
        for entity, bound, two_sided, metric in bounds:
            for side, sign in (("upper", 1.0), ("lower", -1.0))[: 2 if two_sided else 1]:
                path = p + f"{entity}/{side}"
                color = run.color or BOUND_COLOR
                rec.log(path, rr.SeriesLines(colors=[color], names=[f"{name + ': ' if run.color else ''}{metric} bound {'+' if sign > 0 else '-'}{bound:.3g}"],
                                             widths=[1.0]), static=True)
                rec.send_columns(path, indexes=[_time_column(np.array(ends))], columns=rr.Scalars.columns(scalars=[sign * bound] * 2))

    def close(self) -> None:
        """Flush; the file's footer is written when the stream disconnects (kept open while serving)."""
        if self.enabled:
            self._flush()
            if not self.serve:
                self.rec.disconnect()

    def _flush(self, step: float = 0.5, patience: float = 3.0) -> None:
        """rerun's flush, while it makes progress: a file writer that died (a full disk) makes rerun's own wait
        endless (and its disconnect too), so a file that stops growing for `patience` seconds is an error."""
        waited, size = 0.0, -1
        while True:
            try:
                self.rec.flush(timeout_sec=step)
                return
            except RuntimeError:  # "Flush timed out"
                grown = self.tmp is not None and os.path.exists(self.tmp) and os.path.getsize(self.tmp) != size
                size = os.path.getsize(self.tmp) if self.tmp is not None and os.path.exists(self.tmp) else size
                waited = 0.0 if grown else waited + step
                if waited >= (patience if self.tmp is not None else 10 * patience):
                    raise OSError(0, "rerun stopped writing the recording (its writer failed)") from None  # errno: see _described

    def shutdown(self) -> None:
        if self.enabled:
            self.rec.disconnect()


class _Exit:
    """The writer's way out: the unfinished temporary file goes, then the process ends at once."""

    def __init__(self) -> None:
        self.tmp: str | None = None
        self.lock = threading.Lock()  # held while rerun opens the file, so that a removal cannot precede it

    def now(self, code: int, locked: bool = True) -> None:
        if locked:
            self.lock.acquire(timeout=10)
        if self.tmp is not None:
            with contextlib.suppress(OSError):
                os.unlink(self.tmp)
        with contextlib.suppress(Exception):
            sys.stderr.flush()
        os._exit(code)


def _parent_death_signal(parent: int) -> None:
    """Linux: SIGHUP to this process when its parent dies (prctl PR_SET_PDEATHSIG)."""
    if sys.platform.startswith("linux"):
        import ctypes

        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGHUP), 0, 0, 0)  # 1 = PR_SET_PDEATHSIG


def _described(exc: BaseException, tmp: str | None, path: str | None) -> tuple[int, str]:
    """(errno or 0, one line) for an error of the writer, naming the user's path rather than the temporary one."""
    if isinstance(exc, OSError) and exc.strerror:
        text, code = exc.strerror, exc.errno or 0
    else:
        text, code = f"{type(exc).__name__}: {exc}", 0
    text = " ".join(text.split())
    if tmp and path:
        text = text.replace(tmp, path)
    where = Path(path or tmp or ".").parent
    with contextlib.suppress(OSError):
        import shutil

        free = shutil.disk_usage(where).free
        if free < 1 << 20 and not code:  # rerun's file writer says only that it stopped
            code, text = errno.ENOSPC, f"No space left on device ({free} bytes free; {text})"
    return code, f"the recording failed: {text}"


def _writer_main(fd: int, parent: int, watch_parent: int) -> None:
    """The writer process: read messages from the caller, log them to rerun, report the end."""
    import queue

    exit_ = _Exit()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the caller's: it says what to do with the recording
    signal.signal(signal.SIGHUP, lambda *_: exit_.now(128 + signal.SIGHUP, locked=False))  # the caller died
    heard = [time.monotonic()]  # when the caller last sent a message
    grace: list[threading.Thread] = []

    def wait_for_silence() -> None:
        while (quiet := time.monotonic() - heard[0]) < TERM_GRACE:
            time.sleep(TERM_GRACE - quiet)
        exit_.now(128 + signal.SIGTERM)

    def terminated(*_) -> None:
        # The caller, stopped too, closes or drops the recording at once; one still running (only the writer
        # was signalled) keeps its recording while it keeps sending. A caller silent for TERM_GRACE loses it.
        if not grace:
            grace.append(threading.Thread(target=wait_for_silence, daemon=True))
            grace[0].start()

    signal.signal(signal.SIGTERM, terminated)
    if hasattr(signal, "pthread_sigmask"):
        signal.pthread_sigmask(signal.SIG_UNBLOCK, _WRITER_SIGNALS)
    if watch_parent:
        _parent_death_signal(parent)
    if os.getppid() != parent:  # the caller died before the signal was asked for
        exit_.now(0)
    os.set_inheritable(fd, False)  # not into a spawned viewer
    sock = socket.socket(fileno=fd)
    with contextlib.suppress(OSError):
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _BUFFER)
    # The reader below gets the GIL within half a millisecond of data arriving, not the default 5 ms:
    # the caller never waits long for its socket to drain while this process encodes.
    sys.setswitchinterval(0.0005)
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    path: list[str | None] = [None]

    def read() -> None:
        # Reads as fast as the caller sends (it never waits for the encoding) and
        # ends the process at once when the caller aborts or goes.
        while True:
            try:
                message = _receive_message(sock)
            except Exception:  # noqa: BLE001  (the caller went, or cut a message short)
                exit_.now(0)
            heard[0] = time.monotonic()
            if message[0] == "abort":
                exit_.now(0)
            if message[0] == "open":
                exit_.tmp, path[0] = message[1]["tmp"], message[1].get("path")
            inbox.put(message)

    import numpy  # noqa: F401  (before the reader unpickles arrays: one thread imports it, not two at once)

    threading.Thread(target=read, daemon=True).start()
    try:
        import rerun  # noqa: F401  (the expensive part, while the caller simulates)

        import gc

        gc.freeze()  # what the imports made stays out of later collections
        gc.enable()

        out = None
        while True:
            kind, *body = inbox.get()
            if kind == "open":
                with exit_.lock:
                    out = _Rerun(**body[0])
            elif kind == "chunk":
                out.chunk(*body)
            elif kind == "finish":
                out.finish(*body)
            elif kind == "close":
                out.close()
                exit_.tmp = None  # complete: the caller moves it into place
                _send_message(sock, ("closed",))
                if not out.serve:
                    break
            elif kind == "shutdown":
                out.shutdown()
                break
    except BaseException as exc:  # noqa: BLE001  (reported to the caller as one line)
        with contextlib.suppress(OSError):
            _send_message(sock, ("error", *_described(exc, exit_.tmp, path[0])))
        exit_.now(1)
    exit_.now(0, locked=False)


def record_learning(result, path: Path) -> None:
    """A recording of an ILC run: each trial's error and learned force, the max and rms error per trial, the
    measured and predicted contraction per trial (``learn/measured_ratio``, ``learn/predicted_ratio``,
    ``learn/predicted_worst``), and the best trial's feedforward beside the plant's exact sampled inverse
    (``learn/force/best_feedforward``, ``learn/force/inverse_force``, where known).

    The max error per trial is a bar chart (``learn/max_abs_error_by_trial``,
    static: shown whatever the timeline) and a series on the ``trial``
    timeline (``learn/max_abs_error``); the trials' signals are on ``sim_time``,
    the timeline the recording opens on.
    """
    import numpy as np
    import rerun as rr
    import rerun.blueprint as rrb

    n = len(result.trials)
    bp = rrb.Blueprint(
        rrb.Horizontal(
            rrb.BarChartView(name="max error per trial [m]", origin="/learn/max_abs_error_by_trial"),
            rrb.Vertical(
                rrb.TimeSeriesView(name="error, every trial", origin="/learn", contents=[f"+ /learn/trial_{i:02d}/error" for i in range(n)]),
                rrb.TimeSeriesView(name="learned force, every trial", origin="/learn", contents=[f"+ /learn/trial_{i:02d}/ff_learned" for i in range(n)]),
                rrb.TimeSeriesView(name="best feedforward and the plant's inverse", origin="/learn/force"),
            ),
            column_shares=[1, 2],
        ),
        rrb.TimePanel(state="collapsed", timeline=TIMELINE),
        collapse_panels=True,
    )
    with atomic_path(path) as tmp:
        rec = rr.RecordingStream("ffbench", recording_id=str(uuid.uuid4()))
        rec.set_sinks(rr.FileSink(str(tmp)), default_blueprint=bp)
        for t in result.trials:
            color = PALETTE[t.index % len(PALETTE)]
            times = _time_column(t.t)
            for name, values in (("error", t.error), ("ff_learned", t.learned[: len(t.t)])):
                entity = f"learn/trial_{t.index:02d}/{name}"
                rec.log(entity, rr.SeriesLines(colors=[color], names=[f"trial {t.index} {name}"]), static=True)
                rec.send_columns(entity, indexes=[times], columns=rr.Scalars.columns(scalars=values))
        errors = np.array([t.max_abs_error for t in result.trials])
        rec.log("learn/max_abs_error_by_trial", rr.BarChart(errors, abscissa=np.array([t.index for t in result.trials], dtype=float),
                                                           color=(214, 39, 40)), static=True)
        per_trial = {"max_abs_error": errors, "rms_error": [t.rms_error for t in result.trials],
                     "measured_ratio": [t.measured_ratio for t in result.trials], "predicted_ratio": [t.predicted_ratio for t in result.trials],
                     "predicted_worst": [t.predicted_worst for t in result.trials]}
        for i, (name, values) in enumerate(per_trial.items()):
            values = np.array(values, dtype=float)
            keep = np.isfinite(values)
            rec.log(f"learn/{name}", rr.SeriesLines(colors=[PALETTE[i % len(PALETTE)]], names=[name.replace("_", " ")]), static=True)
            rec.send_columns(f"learn/{name}", indexes=[rr.TimeColumn("trial", sequence=np.array([t.index for t in result.trials])[keep])],
                             columns=rr.Scalars.columns(scalars=values[keep]))
        best = result.best_trial
        forces = {"best_feedforward": best.feedforward, "inverse_force": result.inverse_force}
        for name, values in forces.items():
            if values is not None:
                rec.log(f"learn/force/{name}", rr.SeriesLines(names=[name.replace("_", " ")]), static=True)
                rec.send_columns(f"learn/force/{name}", indexes=[_time_column(best.t[: len(values)])], columns=rr.Scalars.columns(scalars=values[: len(best.t)]))
        rec.flush()
        rec.disconnect()
