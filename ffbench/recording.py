"""Rerun recordings: every run as scalar series, an animated 3D scene, documents and a default blueprint.

The recording reads only the trace (and the resolved scenario and metrics for
its documents). Signals go in columns (`send_columns`), chunk by chunk as the
run proceeds, so a live viewer can watch a long run while it runs.

Entity paths (under ``<name>/`` when one recording holds several scenarios):
``signals/...`` for the series in `SERIES`, ``signals/error_bound/upper`` and
``.../lower`` for the ``[expect]`` bound on ``max_abs_error``, ``world/...`` for
the 3D scene, ``scenario`` and ``metrics`` for the documents. Timeline:
``sim_time`` (a duration).
"""

from __future__ import annotations

import os
import socket
import sys
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence
from urllib.parse import urlparse

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
import tomli_w

from .metrics import METRICS
from .runner import Result
from .scenario import Scenario
from .trace import Trace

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
    Series("ff_learned", "signals/force/ff/learned", "ff learned (ILC)", (214, 39, 40)),
    Series("force_p", "signals/force/fb/p", "fb P", (227, 119, 194)),
    Series("force_i", "signals/force/fb/i", "fb I", (127, 127, 127)),
    Series("force_d", "signals/force/fb/d", "fb D", (255, 187, 120)),
)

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


def _time_column(t: np.ndarray) -> rr.TimeColumn:
    # Integer nanoseconds: converted once, not by every send.
    return rr.TimeColumn(TIMELINE, duration=np.round(t * 1e9).astype("timedelta64[ns]"))


def _reachable(url: str, timeout: float = 1.0) -> bool:
    parsed = urlparse(url)
    try:
        with socket.create_connection((parsed.hostname or "127.0.0.1", parsed.port or 9876), timeout=timeout):
            return True
    except OSError:
        return False


def prefix_of(name: str, several: bool) -> str:
    return f"{name}/" if several else ""


def blueprint(names: Sequence[str]) -> rrb.Blueprint:
    """The default layout: the 3D scene beside stacked plots; several scenarios add an overlay tab."""

    def single(p: str, title: str) -> rrb.Container:
        plots = rrb.Vertical(
            rrb.TimeSeriesView(name="position", origin=f"/{p}signals/position"),
            rrb.TimeSeriesView(
                name="error",
                origin=f"/{p}signals",
                contents=["+ $origin/error", "+ $origin/error_b", "+ $origin/error_bound/**"],
            ),
            rrb.TimeSeriesView(
                name="forces",
                origin=f"/{p}signals/force",
                contents=["+ $origin/feedback", "+ $origin/feedforward", "+ $origin/applied"],
            ),
            rrb.TimeSeriesView(name="force parts", origin=f"/{p}signals/force", contents=["+ $origin/ff/**", "+ $origin/fb/**"]),
        )
        side = rrb.Vertical(
            rrb.Spatial3DView(name="scene", origin=f"/{p}world"),
            rrb.Tabs(
                rrb.TextDocumentView(name="metrics", origin=f"/{p}metrics"),
                rrb.TextDocumentView(name="scenario", origin=f"/{p}scenario"),
            ),
            row_shares=[2, 1],
        )
        return rrb.Horizontal(side, plots, column_shares=[1, 2], name=title)

    if len(names) == 1:
        return rrb.Blueprint(single("", names[0]), collapse_panels=True)
    overlay = rrb.Vertical(
        rrb.TimeSeriesView(name="error, all variants", origin="/", contents=[f"+ /{n}/signals/error" for n in names]),
        rrb.TimeSeriesView(name="applied force, all variants", origin="/", contents=[f"+ /{n}/signals/force/applied" for n in names]),
        rrb.TimeSeriesView(name="position, all variants", origin="/", contents=[f"+ /{n}/signals/position/measured" for n in names]),
        name="compare",
    )
    return rrb.Blueprint(rrb.Tabs(overlay, *(single(f"{n}/", n) for n in names)), collapse_panels=True)


def metrics_markdown(result: Result) -> str:
    s = result.scenario
    lines = [f"# {s.name}", "", s.description, "", "| metric | value | unit | bound |", "|---|---|---|---|"]
    for name, value in result.metrics.items():
        if value is not None:
            bound = s.expect.get(name)
            lines.append(f"| {name} | {value:.4g} | {METRICS[name][0]} | {'' if bound is None else f'{bound:.4g}'} |")
    if result.diverged:
        lines += ["", f"**Diverged at t = {result.diverged_at:.4g} s.**"]
    return "\n".join(lines)


def scenario_toml(s: Scenario) -> str:
    """The resolved scenario as TOML (unset optional keys are already left out)."""
    return tomli_w.dumps(s.to_dict())


@dataclass
class _Run:
    prefix: str
    color: tuple[int, int, int] | None  # the variant's colour in a multi-scenario recording
    measure_b: bool
    two_mass: bool | None = None  # known from the first chunk


@dataclass
class Recorder:
    """A rerun recording of one or several runs, to a file and/or a live viewer.

    Use `stream(name)` as the ``on_chunk`` of `ffbench.run`, then `finish(result)`;
    `close()` at the end writes the file (atomically: an existing file is
    replaced only by a complete recording).
    """

    scenarios: Sequence[Scenario]
    path: Path | None = None
    spawn: bool = False
    connect: str | None = None
    serve: bool = False
    grpc_port: int = 9876
    web_port: int = 9090
    rec: rr.RecordingStream = field(init=False)
    live: bool = field(init=False, default=False)
    web_url: str | None = field(init=False, default=None)
    _tmp: Path | None = field(init=False, default=None)
    _runs: dict[str, _Run] = field(init=False, default_factory=dict)

    def __post_init__(self) -> None:
        self.rec = rr.RecordingStream("ffbench", recording_id=str(uuid.uuid4()))
        sinks: list = []
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
            sinks.append(rr.FileSink(str(self._tmp)))
        if self.connect:
            if _reachable(self.connect):
                sinks.append(rr.GrpcSink(self.connect))
                self.live = True
            else:
                warn(f"no rerun viewer reachable at {self.connect}; recording to the file only")
        if self.spawn:
            if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
                warn("--spawn: no display to open a viewer on (DISPLAY is not set); use --serve for a web viewer")
            else:
                url = f"rerun+http://127.0.0.1:{self.grpc_port}/proxy"
                self.rec.spawn(port=self.grpc_port, connect=False)
                if _reachable(url, timeout=2.0):
                    sinks.append(rr.GrpcSink(url))
                    self.live = True
                else:
                    warn("--spawn: the rerun viewer did not start; recording to the file only")
        if self.serve:
            sinks.append(rr.GrpcServerSink(port=self.grpc_port))
            grpc_url = f"rerun+http://127.0.0.1:{self.grpc_port}/proxy"
            rr.serve_web_viewer(web_port=self.web_port, open_browser=False, connect_to=grpc_url)
            self.web_url = f"http://localhost:{self.web_port}/?url={grpc_url}"
            self.live = True
        self.enabled = bool(sinks)
        names = [s.name for s in self.scenarios]
        for i, s in enumerate(self.scenarios):
            several = len(names) > 1
            self._runs[s.name] = _Run(prefix_of(s.name, several), PALETTE[i % len(PALETTE)] if several else None, s.controller.measure == "b")
        if self.enabled:
            self.rec.set_sinks(*sinks, default_blueprint=blueprint(names))

    # -- per run ----------------------------------------------------------------------

    def _start(self, run: _Run, name: str, chunk: Trace) -> None:
        """Static parts, logged with the first chunk: series styles, the rail, the boxes."""
        two = "position_b" in chunk
        run.two_mass = two
        p, rec = run.prefix, self.rec
        for s in SERIES:
            if s.column in chunk:
                color = run.color if run.color and s.column in ("error", "force", "position") else s.color
                label = f"{name}: {s.label}" if run.color else s.label
                rec.log(p + s.path, rr.SeriesLines(colors=[color], names=[label], widths=[1.5]), static=True)
        rec.log(p + "world/rail", rr.Boxes3D(centers=[[0.5, 0, 0.005]], half_sizes=[[1.5, 0.01, 0.005]], colors=[(150, 150, 150)]), static=True)
        if two:
            rec.log(p + "world/mass_a", rr.Boxes3D.from_fields(half_sizes=[_CART], colors=[(51, 115, 204)], labels=["A"]), static=True)
            rec.log(p + "world/mass_b", rr.Boxes3D.from_fields(half_sizes=[_LOAD], colors=[(217, 115, 38)], labels=["B"]), static=True)
            rec.log(p + "world/spring", rr.LineStrips3D.from_fields(colors=[(90, 90, 90)], radii=[0.006]), static=True)
        else:
            rec.log(p + "world/mass", rr.Boxes3D.from_fields(half_sizes=[_CART], colors=[(51, 115, 204)]), static=True)
        rec.log(p + "world/setpoint", rr.Points3D.from_fields(colors=[(214, 39, 40)], radii=[0.015]), static=True)

    def stream(self, name: str):
        """The ``on_chunk`` callback of `ffbench.run` for the scenario `name`."""

        def on_chunk(chunk: Trace) -> None:
            if self.enabled:
                self.send(name, chunk)

        return on_chunk

    def send(self, name: str, chunk: Trace) -> None:
        """Log one stretch of a trace: every series, and the 3D scene at `WORLD_FPS`."""
        run = self._runs[name]
        if run.two_mass is None:
            self._start(run, name, chunk)
        p, rec = run.prefix, self.rec
        times = _time_column(chunk.t)
        for s in SERIES:
            if s.column in chunk:
                rec.send_columns(p + s.path, indexes=[times], columns=rr.Scalars.columns(scalars=chunk[s.column]))
        # The scene: every `step`-th tick, on the same global grid whatever the chunking.
        step = max(1, round(chunk.rate / WORLD_FPS))
        first = chunk.t[0] * chunk.rate
        idx = np.flatnonzero((np.round(first) + np.arange(len(chunk))) % step == 0)
        if not len(idx):
            return
        wt = _time_column(chunk.t[idx])
        z = np.full(len(idx), _HEIGHT)
        zero = np.zeros(len(idx))
        if run.two_mass:
            xa, xb = chunk["position_a"][idx], chunk["position_b"][idx] + _LOAD_OFFSET
            rec.send_columns(p + "world/mass_a", indexes=[wt], columns=rr.Boxes3D.columns(centers=np.c_[xa, zero, z]))
            rec.send_columns(p + "world/mass_b", indexes=[wt], columns=rr.Boxes3D.columns(centers=np.c_[xb, zero, z]))
            strips = np.stack([np.c_[xa + _CART[0], zero, z], np.c_[xb - _LOAD[0], zero, z]], axis=1)
            rec.send_columns(p + "world/spring", indexes=[wt], columns=rr.LineStrips3D.columns(strips=list(strips)).partition([1] * len(idx)))
        else:
            x = chunk["position"][idx]
            rec.send_columns(p + "world/mass", indexes=[wt], columns=rr.Boxes3D.columns(centers=np.c_[x, zero, z]))
        # The setpoint marker rides above the mass it is meant for.
        r = chunk["setpoint"][idx] + (_LOAD_OFFSET if run.measure_b else 0.0)
        rec.send_columns(p + "world/setpoint", indexes=[wt], columns=rr.Points3D.columns(positions=np.c_[r, zero, z + 0.07]))

    def finish(self, result: Result) -> None:
        """The documents of a finished run and its error bound."""
        if not self.enabled:
            return
        run, rec = self._runs[result.name], self.rec
        p = run.prefix
        rec.log(p + "scenario", rr.TextDocument(scenario_toml(result.scenario), media_type=rr.MediaType.TEXT), static=True)
        rec.log(p + "metrics", rr.TextDocument(metrics_markdown(result), media_type=rr.MediaType.MARKDOWN), static=True)
        bound = result.scenario.expect.get("max_abs_error")
        if bound is not None and len(result.trace):
            ends = result.trace.t[[0, -1]]
            for side, sign in (("upper", 1.0), ("lower", -1.0)):
                path = p + f"signals/error_bound/{side}"
                rec.log(path, rr.SeriesLines(colors=[BOUND_COLOR], names=[f"bound {'+' if sign > 0 else '-'}{bound:.3g}"], widths=[1.0]), static=True)
                rec.send_columns(path, indexes=[_time_column(ends)], columns=rr.Scalars.columns(scalars=[sign * bound] * 2))

    def close(self, complete: bool = True) -> None:
        """Flush and close; move the file into place if the recording is complete, else drop it."""
        if self.enabled:
            self.rec.flush()
            if not self.serve:
                self.rec.disconnect()
        if self._tmp is not None:
            if complete and self._tmp.exists():
                os.replace(self._tmp, self.path)
            else:
                self._tmp.unlink(missing_ok=True)

    def shutdown(self) -> None:
        """Stop serving (after `close`)."""
        if self.enabled and self.serve:
            self.rec.disconnect()


def record_learning(result, path: Path) -> None:
    """A recording of an ILC run: each trial's error and learned force, and the max error per trial."""
    rec = rr.RecordingStream("ffbench", recording_id=str(uuid.uuid4()))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    n = len(result.trials)
    bp = rrb.Blueprint(
        rrb.Horizontal(
            rrb.TimeSeriesView(name="max error per trial", origin="/learn/max_abs_error"),
            rrb.Vertical(
                rrb.TimeSeriesView(name="error, every trial", origin="/learn", contents=[f"+ /learn/trial_{i:02d}/error" for i in range(n)]),
                rrb.TimeSeriesView(name="learned force, every trial", origin="/learn", contents=[f"+ /learn/trial_{i:02d}/ff_learned" for i in range(n)]),
            ),
            column_shares=[1, 2],
        ),
        collapse_panels=True,
    )
    rec.set_sinks(rr.FileSink(str(tmp)), default_blueprint=bp)
    for t in result.trials:
        color = PALETTE[t.index % len(PALETTE)]
        times = _time_column(t.t)
        for name, values in (("error", t.error), ("ff_learned", t.learned[: len(t.t)])):
            entity = f"learn/trial_{t.index:02d}/{name}"
            rec.log(entity, rr.SeriesLines(colors=[color], names=[f"trial {t.index} {name}"]), static=True)
            rec.send_columns(entity, indexes=[times], columns=rr.Scalars.columns(scalars=values))
    rec.log("learn/max_abs_error", rr.SeriesLines(colors=[(214, 39, 40)], names=["max error"]), static=True)
    rec.send_columns(
        "learn/max_abs_error",
        indexes=[rr.TimeColumn("trial", sequence=[t.index for t in result.trials])],
        columns=rr.Scalars.columns(scalars=[t.max_abs_error for t in result.trials]),
    )
    rec.flush()
    rec.disconnect()
    os.replace(tmp, path)
