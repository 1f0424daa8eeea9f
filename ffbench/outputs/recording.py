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
import math
import os
import pickle
import signal
import socket
import struct
import subprocess
import sys
import threading
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

from ..files import atomic_path, check_writable

if TYPE_CHECKING:  # the calling process never imports rerun
    import numpy as np
    import rerun as rr
    import rerun.blueprint as rrb

    from ..sim.runner import Result
    from ..scenario import Scenario
    from ..results.trace import Trace

TIMELINE = "sim_time"
WORLD_FPS = 50.0  # the 3D scene is sampled at this rate; the signals at the control rate


@dataclass(frozen=True)
class Series:
    """One trace column as a rerun scalar series."""

    column: str
    path: str
    label: str
    color: tuple[int, int, int]


SERIES: tuple[Series, ...] = (
    Series("setpoint", "signals/position/setpoint", "setpoint", (140, 140, 140)),
    Series("reference", "signals/position/reference", "feedback reference", (188, 189, 34)),
    Series("position", "signals/position/measured", "measured", (31, 119, 180)),
    Series("position_a", "signals/position/a", "mass A", (23, 190, 207)),
    Series("position_b", "signals/position/b", "mass B (load)", (255, 127, 14)),
    Series("setpoint_velocity", "signals/velocity/setpoint", "setpoint velocity", (140, 140, 140)),
    Series("velocity", "signals/velocity/measured", "measured velocity", (31, 119, 180)),
    Series("error", "signals/error", "error", (214, 39, 40)),
    Series("error_b", "signals/error_b", "error of B (load)", (255, 127, 14)),
    Series("force_feedback", "signals/force/feedback", "feedback", (148, 103, 189)),
    Series("force_feedforward", "signals/force/feedforward", "feedforward", (44, 160, 44)),
    Series("force", "signals/force/applied", "applied", (40, 40, 40)),
    Series("ff_acceleration", "signals/force/ff/acceleration", "ff acceleration", (23, 190, 207)),
    Series("ff_velocity", "signals/force/ff/velocity", "ff velocity", (188, 189, 34)),
    Series("ff_coulomb", "signals/force/ff/coulomb", "ff Coulomb", (140, 86, 75)),
    Series("ff_jerk", "signals/force/ff/jerk", "ff jerk", (247, 182, 210)),
    Series("ff_snap", "signals/force/ff/snap", "ff snap", (199, 199, 199)),
    Series("ff_inverse", "signals/force/ff/inverse", "ff sampled inverse", (31, 119, 180)),
    Series("ff_function", "signals/force/ff/function", "ff your function", (44, 160, 44)),
    Series("ff_learned", "signals/force/ff/learned", "ff learned (ILC)", (214, 39, 40)),
    Series("ff_disturbance", "signals/force/ff/disturbance", "ff measured disturbance", (140, 86, 75)),
    Series("force_disturbance", "signals/force/disturbance", "disturbance", (127, 127, 127)),
    Series("force_excitation", "signals/force/excitation", "excitation (ffbench frf)", (188, 189, 34)),
    Series("force_p", "signals/force/fb/p", "fb P", (227, 119, 194)),
    Series("force_i", "signals/force/fb/i", "fb I", (127, 127, 127)),
    Series("force_d", "signals/force/fb/d", "fb D", (255, 187, 120)),
)

#: The trace columns a recording reads (all that is sent to the writer), besides the user_<name> ones.
COLUMNS: tuple[str, ...] = ("t", *(s.column for s in SERIES))
USER_PREFIX = "user_"


TIP_SERIES: tuple[Series, ...] = (
    Series("tip_error", "signals/tip/error", "tool point error", (214, 39, 40)),
    *(Series(f"tip_{a}", f"signals/tip/{a}", f"tool point {a}", c) for a, c in zip("xyz", ((31, 119, 180), (44, 160, 44), (255, 127, 14)))),
    *(Series(f"tip_setpoint_{a}", f"signals/tip/setpoint_{a}", f"commanded {a}", (140, 140, 140)) for a in "xyz"),
)

#: The series each joint of a plant with several records (the parts of the forces and the feedback's reference are
#: a one-joint plant's: on the SCARA they would add a quarter to the encoding of every run).
JOINT_ROLES = frozenset({"setpoint", "position", "setpoint_velocity", "velocity", "error", "force_feedback", "force_feedforward", "force",
                         "force_disturbance", "force_excitation"})

#: How a joint's series of one role shade the joint's colour (+: towards white, -: towards black), so that a
#: joint's setpoint, feedback and feedforward stay told apart from its measured, error and applied lines.
_SHADES = {"setpoint": 0.55, "setpoint_velocity": 0.55, "force_feedback": -0.4, "force_feedforward": 0.35, "force_command": -0.2}


def _shade(color: tuple[int, int, int], amount: float) -> tuple[int, int, int]:
    target = 255 if amount > 0 else 0
    return tuple(int(round(c + abs(amount) * (target - c))) for c in color)


def series_of(chunk, joints: Sequence[str] = (), units: Sequence[str] = (), rotary: bool = False) -> list[Series]:
    """The series a stretch of trace has, each label naming its unit: those of `SERIES` for each joint (a plant with one
    joint is the N = 1 case: its paths ``signals/...``, a joint's of several ``signals/<joint>/...`` in the joint's
    colour), the tool point's, then a user's controller's signals (signals/user/<name>).

    Args:
        chunk: the columns (any mapping with ``in``).
        joints, units: the joints of a plant with several and their position units (empty: one joint).
        rotary: a plant with one joint that is a hinge (rad, N m).
    """
    from ..results.trace import column_unit, unit_of

    out = []
    for k, (j, u) in enumerate(zip(joints, units) if joints else [("", "rad" if rotary else "m")]):
        for s in SERIES:
            column = joint_column(s.column, j)
            if column not in chunk or (j and s.column not in JOINT_ROLES):
                continue
            if j:
                color = JOINT_PALETTE[k % len(JOINT_PALETTE)]
                out.append(Series(column, f"signals/{j}/{s.path[len('signals/'):]}", f"{j} {s.label} [{unit_of(s.column, u)}]",
                                  _shade(color, _SHADES[s.column]) if s.column in _SHADES else color))
            else:
                out.append(Series(column, s.path, f"{s.label} [{column_unit(column, rotary)}]", s.color))
    out += [Series(s.column, s.path, f"{s.label} [m]", s.color) for s in TIP_SERIES if s.column in chunk]
    return out + [Series(c, f"signals/user/{c[len(USER_PREFIX):]}", c[len(USER_PREFIX):], (100, 100, 100)) for c in chunk if c.startswith(USER_PREFIX)]


def joint_column(base: str, joint: str = "") -> str:
    """A trace column's name: `base` on a plant with one joint (the N = 1 case), ``<base>_<joint>`` for one of several."""
    return f"{base}_{joint}" if joint else base


def channels(trace: Trace, rotary: bool = False) -> list[tuple[str, str]]:
    """(joint, position unit: "m" or "rad") of each joint of a trace; ``[("", "m")]`` (or "rad") for a plant with one joint."""
    if trace.joints:
        return list(zip(trace.joints, trace.units))
    return [("", "rad" if rotary else "m")]


#: Colours of the joints of a plant with several (each joint its own, in plots and recordings alike).
JOINT_PALETTE = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (148, 103, 189), (140, 86, 75), (227, 119, 194), (188, 189, 34), (23, 190, 207))
#: Colours of the variants in the overlay plots of a multi-scenario recording.
PALETTE = ((214, 39, 40), (31, 119, 180), (44, 160, 44), (148, 103, 189), (255, 127, 14), (140, 86, 75), (227, 119, 194), (23, 190, 207), (188, 189, 34), (127, 127, 127))
BOUND_COLOR = (120, 120, 120)

# The 3D scene, in the models' geometry (models/*/ *.xml): box half sizes and where B is drawn.
_CART = (0.05, 0.04, 0.04)
_LOAD = (0.04, 0.035, 0.035)
_LOAD_OFFSET = 0.3  # mass_b body pos in models/two_mass/two_mass.xml
_HEIGHT = 0.05


def warn(message: str) -> None:
    print(f"ffbench: warning: {message}", file=sys.stderr, flush=True)


def prefix_of(name: str, several: bool) -> str:
    return f"{name}/" if several else ""


def _force_unit(unit: str) -> str:
    return "N m" if unit == "rad" else "N"


def blueprint(names: Sequence[str], load: Sequence[bool] = (), robots: Sequence[Sequence[str]] = (), layouts: Sequence[dict] = ()) -> rrb.Blueprint:
    """The default layout: the 3D scene beside stacked plots, one plot per quantity and unit (each view's name says
    its unit); several scenarios add a compare tab.

    Args:
        names: the scenarios, in order.
        load: per scenario, whether it is about the load B (see `target_is_b`):
            its variant's error and position in the compare tab are B's.
        robots: per scenario, its joints when it has several (else empty).
        layouts: per scenario, `_layout`'s: its joints with their units, the 3D view's eye, the error views' ranges.
    """
    import rerun.blueprint as rrb

    joints_of = list(robots) + [()] * (len(names) - len(robots))
    lay = [dict(x) for x in layouts] + [{} for _ in range(len(names) - len(layouts))]
    for i, (lt, joints) in enumerate(zip(lay, joints_of)):
        lt.setdefault("channels", [(j, "m") for j in joints] or [("", "m")])
        lt.setdefault("eye", None)
        lt.setdefault("ranges", {})

    def axis(lt: dict, unit: str):
        """The error axis spans the bound (+15 %): the error's scale, not the view's guess of it."""
        bound = lt["ranges"].get(unit)
        return rrb.ScalarAxis(range=(0.0 if unit == "tip" else -bound, bound)) if bound else None

    def scene(p: str, lt: dict) -> rrb.Spatial3DView:
        eye = lt["eye"]
        controls = None if eye is None else rrb.EyeControls3D(position=eye[0], look_target=eye[1], eye_up=(0.0, 0.0, 1.0))
        return rrb.Spatial3DView(name="scene", origin=f"/{p}world", eye_controls=controls)

    def side(p: str, lt: dict) -> rrb.Container:
        return rrb.Vertical(
            scene(p, lt),
            rrb.Tabs(rrb.TextDocumentView(name="metrics", origin=f"/{p}metrics"),
                     rrb.TextDocumentView(name="scenario", origin=f"/{p}scenario")),
            row_shares=[2, 1])

    def single(p: str, title: str, lt: dict) -> rrb.Container:
        chans = lt["channels"]
        if chans[0][0]:  # several joints: a view per quantity and unit, the units side by side
            units = list(dict.fromkeys(u for _, u in chans))

            def row(make) -> rrb.Container:
                views = [make(u, [j for j, ju in chans if ju == u]) for u in units]
                return views[0] if len(views) == 1 else rrb.Horizontal(*views)

            plots = rrb.Vertical(
                rrb.TimeSeriesView(name="tool point error [m]", origin=f"/{p}signals/tip", contents=["+ $origin/error", "+ $origin/error_bound/**"],
                                   axis_y=axis(lt, "tip")),
                row(lambda u, js: rrb.TimeSeriesView(name=f"joint errors [{u}]", origin=f"/{p}signals", axis_y=axis(lt, u),
                                                     contents=[q for j in js for q in (f"+ $origin/{j}/error", f"+ $origin/{j}/error_bound/**")])),
                row(lambda u, js: rrb.TimeSeriesView(name=f"joint {'angles' if u == 'rad' else 'positions'} [{u}]", origin=f"/{p}signals",
                                                     contents=[f"+ $origin/{j}/position/**" for j in js])),
                row(lambda u, js: rrb.TimeSeriesView(name=f"joint {'torques' if u == 'rad' else 'forces'} [{_force_unit(u)}]", origin=f"/{p}signals",
                                                     contents=[f"+ $origin/{j}/force/**" for j in js])))
            return rrb.Horizontal(side(p, lt), plots, column_shares=[1, 2], name=title)
        u = chans[0][1]
        f = _force_unit(u)
        plots = rrb.Vertical(
            rrb.TimeSeriesView(name=f"{'angle' if u == 'rad' else 'position'} [{u}]", origin=f"/{p}signals/position"),
            rrb.TimeSeriesView(
                name=f"error [{u}]",
                origin=f"/{p}signals",
                contents=["+ $origin/error", "+ $origin/error_b", "+ $origin/error_bound/**"],
                axis_y=axis(lt, u),
            ),
            rrb.TimeSeriesView(
                name=f"{'torques' if u == 'rad' else 'forces'} [{f}]",
                origin=f"/{p}signals/force",
                contents=["+ $origin/feedback", "+ $origin/feedforward", "+ $origin/applied", "+ $origin/disturbance"],
            ),
            rrb.TimeSeriesView(name=f"{'torque' if u == 'rad' else 'force'} parts [{f}]", origin=f"/{p}signals/force",
                               contents=["+ $origin/ff/**", "+ $origin/fb/**"]),
        )
        return rrb.Horizontal(side(p, lt), plots, column_shares=[1, 2], name=title)

    if len(names) == 1:
        return rrb.Blueprint(single("", names[0], lay[0]), collapse_panels=True)
    on_b = list(load) + [False] * (len(names) - len(load))
    # The compare tab: one view per quantity and unit (a robot is compared by its tool point's error, in m).
    errors: dict[str, list[str]] = {}
    forces: dict[str, list[str]] = {}
    positions: dict[str, list[str]] = {}
    for n, b, lt in zip(names, on_b, lay):
        j, u = lt["channels"][0]
        if j:
            errors.setdefault("m", []).append(f"+ /{n}/signals/tip/error")
            continue
        errors.setdefault(u, []).append(f"+ /{n}/signals/{'error_b' if b else 'error'}")
        forces.setdefault(_force_unit(u), []).append(f"+ /{n}/signals/force/applied")
        positions.setdefault(u, []).append(f"+ /{n}/signals/position/{'b' if b else 'measured'}")
    views = [rrb.TimeSeriesView(name=f"error, all variants [{u}]", origin="/", contents=c) for u, c in errors.items()]
    views += [rrb.TimeSeriesView(name=f"applied {'torque' if f == 'N m' else 'force'}, all variants [{f}]", origin="/", contents=c) for f, c in forces.items()]
    views += [rrb.TimeSeriesView(name=f"{'angle' if u == 'rad' else 'position'}, all variants [{u}]", origin="/", contents=c) for u, c in positions.items()]
    overlay = rrb.Vertical(*views, name="compare")
    return rrb.Blueprint(rrb.Tabs(overlay, *(single(f"{n}/", n, lt) for n, lt in zip(names, lay))), collapse_panels=True)


def metrics_markdown(result: Result) -> str:
    from ..results.metrics import unit

    s = result.scenario
    lines = [f"# {s.name}", "", s.description, "", "| metric | value | unit | bound |", "|---|---|---|---|"]
    for name, value in result.metrics.items():
        if value is not None:
            bound = s.expect.get(name)
            lines.append(f"| {name} | {value:.4g} | {unit(name, result.trace, s.plant.rotary)} | {'' if bound is None else f'{bound:.4g}'} |")
    if result.diverged:
        lines += ["", f"**Diverged at t = {result.diverged_at:.4g} s.**"]
    return "\n".join(lines)


def scenario_toml(s: Scenario) -> str:
    """The resolved scenario as TOML (unset optional keys are already left out)."""
    import tomli_w

    return tomli_w.dumps(s.to_dict())


class RecordingError(OSError):
    """The recording could not be written (reported by the writer process); names the recording's path."""


# -- the caller's side ------------------------------------------------------------------

_HEADER = struct.Struct("!Q")
#: Socket buffer asked for on both sides (the kernel may give less): a chunk of the trace (a few MB) then goes
#: into the kernel at once, without waiting for the writer to read it.
_BUFFER = 8 << 20
#: Writers and recorders still open, stopped and dropped when the interpreter exits.
_LIVE: set = set()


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


#: Seconds a writer that got SIGTERM still waits for its caller to close the recording.
TERM_GRACE = 5.0
#: The signals the writer handles itself (blocked until its handlers are in place).
_WRITER_SIGNALS = {signal.SIGTERM, signal.SIGHUP}

# The cyclic garbage collector is off while the writer imports (rerun's ~500 modules: 7% of their import time);
# `_writer_main` turns it on again once rerun is in.
_BOOT = ("import gc; gc.disable(); import sys; sys.path.insert(0, sys.argv[1]); from ffbench.outputs.recording import _writer_main; "
         "_writer_main(*map(int, sys.argv[2:]))")


class Writer:
    """The process that writes a recording: it imports rerun and encodes while the caller simulates.

    Start it as early as possible (the ``ffbench`` command does so before its
    CLI loads: `start_early`, `take`), then hand it to `Recorder`. It ends when the recording is closed or dropped,
    and when the calling process ends or dies. It runs in a session of its own,
    so that Ctrl-C and a signal to the caller's process group (``timeout``,
    ``kill -- -PGID``) go to the caller alone, which then closes or drops the
    recording. A SIGTERM sent to the writer itself (a service stop signals
    every process) gives the caller `TERM_GRACE` seconds to close it, then the
    writer drops it and ends.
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


@dataclass
class _Scene:
    """A plant drawn from its model's geoms, posed at the scene's frames from the trace's positions: a robot, or a rotary plant.

    Attributes:
        model, home: the compiled (true) model and its start pose.
        joints: (qpos address, trace column) of each joint the trace follows.
        shapes: the geoms drawn (`ffbench.plant.robot.shapes`).
        robot: the plant has several joints (its chunks carry every column and the joints' names).
    """

    model: Any
    home: Any
    joints: list
    shapes: list
    robot: bool
    units: tuple = ()  # each joint's position unit ("rad" or "m")
    started: bool = False
    recorded: frozenset | None = None  # a robot's columns that the recording logs (known from the first chunk)

    def message(self, chunk: Trace, zero: frozenset | Sequence[str] = ()) -> dict:
        """The chunk for the writer: the columns it records (not those zero by construction), and the geoms' poses
        at the scene's frames."""
        import numpy as np

        from ..plant.robot import geom_poses

        if self.robot:
            if self.recorded is None:  # every joint's columns of `SERIES`, the tool point's (what `series_of` logs)
                self.recorded = frozenset({"t", *(joint_column(b, j) for b in JOINT_ROLES for j in chunk.joints), *(s.column for s in TIP_SERIES)})
            out = {c: np.asarray(chunk[c]) for c in chunk if (c in self.recorded or c.startswith(USER_PREFIX)) and c not in zero}
            out["_joints"], out["_units"] = tuple(chunk.joints), tuple(chunk.units)
        else:
            out = {c: chunk[c] for c in chunk if (c in COLUMNS or c.startswith(USER_PREFIX)) and c not in zero}
        t, rate = chunk.t, chunk.rate
        step = max(1, round(rate / WORLD_FPS))
        idx = np.flatnonzero((np.round(t[0] * rate) + np.arange(len(t))) % step == 0) if len(t) else np.zeros(0, dtype=int)
        x = np.column_stack([chunk[c][idx] for _, c in self.joints]) if len(idx) else np.zeros((0, len(self.joints)))
        pos, quat = geom_poses(self.model, self.home, [a for a, _ in self.joints], x, [g[4] for g in self.shapes])
        out["_scene"] = {"idx": idx, "pos": pos, "quat": quat}
        if not self.started:
            out["_shapes"] = [g[:4] for g in self.shapes]
            self.started = True
        return out


def _scene_of(s: Scenario) -> _Scene | None:
    """The geometry scene of a scenario with several joints or a rotary plant (None: the sliding boxes of the linear plants)."""
    from .. import plant as plant_mod
    from ..plant import robot

    if s.plant.model in ("sliding_mass", "two_mass"):
        return None
    if robot.actuator_count(s) > 1:
        r = robot.build(s)
        return _Scene(r.model, r.home, [(a, f"position_{j}") for a, j in zip(r.qpos, r.joints)], robot.shapes(r.model), True, tuple(r.units))
    p = plant_mod.build(s)
    if not p.rotary:
        return None
    joints = [(p.qpos_a, "position_a"), (p.qpos_b, "position_b")] if p.two_mass else [(p.qpos_a, "position")]
    return _Scene(p.model, p.model.qpos0, joints, robot.shapes(p.model), False, ("rad",))


def error_bounds(result: Result) -> list[tuple[str, float, bool, str]]:
    """The ``[expect]`` bounds a recording draws on its error plots, as (entity path, bound, two-sided, metric).

    On a plant with one joint, the bound of the body the scenario is about (`target_is_b`) on ``signals/error_bound``:
    max_abs_error_b where the target is the load B (max_abs_error with feedback on B too, which is B's), else
    max_abs_error; none when only the other body's error is bounded. On several joints, each joint's
    max_abs_error_<joint> on ``signals/<joint>/error_bound`` and max_tip_error (a distance: upper only) on
    ``signals/tip/error_bound``.
    """
    s, tr = result.scenario, result.trace
    out = []
    if tr.joints:
        for j in tr.joints:
            if f"max_abs_error_{j}" in s.expect:
                out.append((f"signals/{j}/error_bound", float(s.expect[f"max_abs_error_{j}"]), True, f"max_abs_error_{j}"))
        if "max_tip_error" in s.expect and "tip_error" in tr:
            out.append(("signals/tip/error_bound", float(s.expect["max_tip_error"]), False, "max_tip_error"))
        return out
    from ..plant import target_is_b

    metric = _target_metric(s, "error_b" in tr and target_is_b(s, two_mass=True))
    return [] if metric is None else [("signals/error_bound", float(s.expect[metric]), True, metric)]


def _target_metric(s: Scenario, on_b: bool) -> str | None:
    """The bounded max error of the body a one-joint scenario is about (None: only the other body's is bounded)."""
    candidates = ("max_abs_error_b", "max_abs_error") if s.controller.measure == "b" else ("max_abs_error_b",) if on_b else ("max_abs_error",)
    return next((m for m in candidates if m in s.expect), None)


def _eye(scene: _Scene | None) -> tuple[list[float], list[float]] | None:
    """Where the 3D view looks from and at, so that the whole plant is in view at every pose: a sphere about the
    base's vertical axis that holds every drawn geom at the start pose (its joints turn about it), seen from 3 radii."""
    if scene is None or not scene.shapes:
        return None
    import mujoco
    import numpy as np

    m = scene.model
    d = mujoco.MjData(m)
    d.qpos[:] = scene.home
    mujoco.mj_forward(m, d)
    ids = [g[4] for g in scene.shapes]
    pos, r = d.geom_xpos[ids], m.geom_rbound[ids]
    axis = m.body_pos[1] if m.nbody > 1 else np.zeros(3)
    centre = np.array([axis[0], axis[1], 0.5 * (float(np.min(pos[:, 2] - r)) + float(np.max(pos[:, 2] + r)))])
    radius = 1.1 * float(np.max(np.linalg.norm(pos - centre, axis=1) + r))
    direction = np.array([1.0, -1.3, 0.8]) / np.linalg.norm([1.0, -1.3, 0.8])
    return [float(x) for x in centre + 3.0 * radius * direction], [float(x) for x in centre]


def _layout(s: Scenario, scene: _Scene | None, load: bool) -> dict:
    """What the blueprint needs of a scenario: its joints and their units, the 3D view's eye, its error views' ranges."""
    if scene is not None and scene.robot:
        chans = [(c[len("position_"):], u) for (_, c), u in zip(scene.joints, scene.units)]
    else:
        chans = [("", "rad" if scene is not None else "m")]
    ranges: dict[str, float] = {}
    for j, u in chans:
        metric = f"max_abs_error_{j}" if j else _target_metric(s, load)
        bound = s.expect.get(metric) if metric is not None else None
        if bound is not None and math.isfinite(bound) and bound > 0:
            ranges[u] = max(ranges.get(u, 0.0), 1.15 * float(bound))
    tip = s.expect.get("max_tip_error") if chans[0][0] else None
    if tip is not None and math.isfinite(tip) and tip > 0:
        ranges["tip"] = 1.15 * float(tip)
    return {"channels": chans, "eye": _eye(scene), "ranges": ranges}


class _Dropped(Exception):
    """The recording is incomplete: its temporary file goes."""


@atexit.register
def _at_exit() -> None:
    for item in list(_LIVE):
        if isinstance(item, Recorder):
            item.close(complete=False)
    for item in list(_LIVE):
        item.stop(timeout=5.0)


# -- the writer's side (runs in the writer process) --------------------------------------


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
    grace: list[threading.Timer] = []

    def terminated(*_) -> None:  # the caller, stopped too, may still close the recording: give it time
        if not grace:
            grace.append(threading.Timer(TERM_GRACE, exit_.now, args=(128 + signal.SIGTERM,)))
            grace[0].daemon = True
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
