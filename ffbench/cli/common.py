"""What every command shares: loading, output paths and checks, tables, the interrupt state."""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path
from typing import Sequence

from .. import resources
from ..errors import InputError
from ..files import check_writable
from ..results.metrics import unit as metric_unit_of
from ..scenario import Scenario


def _lazy(name: str):
    """The module `name`, imported on first use (the standard library's LazyLoader recipe).

    The simulation's modules (MuJoCo, scipy) load only when a command needs
    them, so that the CLI starts fast and a recorder process can start first.
    """
    import importlib.util

    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.find_spec(name)
    loader = importlib.util.LazyLoader(spec.loader)
    spec.loader = loader
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    loader.exec_module(module)
    return module


runner = _lazy("ffbench.sim.runner")


SCENARIOS_DIR = resources.SCENARIOS_DIR


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line and exit code 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        raise InputError("ffbench " + (self.prog.split(" ", 1)[1] if " " in self.prog else ""), "", message)


def _fmt(value: float | None) -> str:
    if value is None:
        return "-"
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    return f"{value:.4g}"


def _table(rows: list[list[str]], header: list[str]) -> str:
    widths = [max(len(str(r[i])) for r in rows + [header]) for i in range(len(header))]
    line = lambda r: "  ".join(str(c).ljust(w) for c, w in zip(r, widths)).rstrip()  # noqa: E731
    return "\n".join([line(header), line(["-" * w for w in widths])] + [line(r) for r in rows])


def _units(s: Scenario, *units: str) -> list[str]:
    """Linear units as the scenario's plant has them: rad and N m for a rotary plant (hinge joints)."""
    from ..plant import is_rotary
    from ..results.trace import rotary_unit

    rotary = is_rotary(s)
    return [rotary_unit(u) if rotary else u for u in units]


#: Output flags whose paths are made absolute when the command line is parsed (a law that changes the working
#: folder must not move or lose them), and the text the user typed for each, for messages.
OUTPUT_FLAGS = ("json", "plot", "trace", "rrd", "write", "out")


_TYPED: dict[str, str] = {}


def _absolute(path: str | Path) -> Path:
    """`path` made absolute against the working folder now, remembered so that messages show it as typed."""
    text = str(path)
    full = os.path.abspath(text)
    _TYPED.setdefault(full, text)
    return Path(full)


def _absolute_outputs(args: argparse.Namespace) -> None:
    for flag in OUTPUT_FLAGS:
        value = getattr(args, flag, None)
        if isinstance(value, str) and value and "\0" not in value:
            setattr(args, flag, str(_absolute(value)))


def _shown(path: str | Path | None) -> str:
    """A path as the user typed it (or under a folder they typed, e.g. a --trace directory)."""
    text = str(path)
    if text in _TYPED:
        return _TYPED[text]
    for full, typed in _TYPED.items():
        if text.startswith(full + os.sep):
            return os.path.join(typed, text[len(full) + 1:])
    return text


def _as_typed(text: str) -> str:
    """A message with every output path the CLI made absolute written back as the user typed it."""
    for full in sorted(_TYPED, key=len, reverse=True):
        if full != _TYPED[full]:
            text = text.replace(full, _TYPED[full])
    return text


def _size(path: Path) -> str:
    try:
        n = Path(path).stat().st_size
    except OSError:
        return "size unknown"
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= scale:
            return f"{n / scale:.3g} {unit}"
    return f"{n} bytes"


def _not_the_input(flag: str, out: str | None, path: Path) -> None:
    """An output must not replace the scenario file it was made from (its comments and [expect] would be lost)."""
    if out and Path(out).resolve() == Path(path).resolve():
        raise InputError(flag, _shown(out), "is the scenario file being read: write the new scenario to another file")


def _g(value) -> str:
    """A key's value for a message: a number, or one per joint."""
    return "[" + ", ".join(f"{v:g}" for v in value) + "]" if isinstance(value, (tuple, list)) else f"{value:g}"


def _delays(s: Scenario) -> str:
    """The input delay in ticks: one number, or one per joint ([10, 2, 2])."""
    from ..scenario import joint_values

    ticks = [round(d * s.controller.rate) for d in joint_values(s.controller.delay)]
    return str(ticks[0]) if len(ticks) == 1 else "[" + ", ".join(map(str, ticks)) + "]"


def _nan_metrics(result: runner.Result) -> list[str]:
    return [name for name, value in result.metrics.items() if isinstance(value, float) and math.isnan(value)]


def summary(result: runner.Result, failed: bool = False) -> str:
    """A readable table of one run's metrics, with the bounds of ``[expect]`` (in rad and N m for a rotary plant).

    A run that did not reach its end (interrupted, or `failed`: the user's law failed) is judged
    against no bound: its bounds column shows "not checked", never "pass". A run that diverged fails its
    bounds (as `ffbench check` judges it). A metric that is not a number is never "ok" and fails its bound.
    """
    s = result.scenario
    head = f"== {s.name}" + (f": {s.description}" if s.description else "")
    cut = result.trace.interrupted_at
    nan = _nan_metrics(result)
    if result.diverged:
        status = f"DIVERGED at t = {result.diverged_at:.4g} s" + (f" ({result.trace.divergence})" if result.trace.divergence else "")
    elif failed:
        status = "FAILED (your code, see below): the metrics are of the run up to there"
    elif cut is not None:
        status = f"INTERRUPTED at t = {cut:.4g} s: the metrics are of the run up to there"
    elif nan:
        status = f"NOT A NUMBER: {', '.join(nan)}"
    else:
        status = "ok"
    unfinished = failed or cut is not None
    info = (
        f"   plant {s.plant.model}, {s.duration:g} s, control {s.controller.rate:g} Hz "
        f"({s.steps_per_tick} physics step{'s' if s.steps_per_tick != 1 else ''} of {s.timestep:g} s, {s.physics.integrator}), "
        f"delay {_delays(s)} tick{'s' if _delays(s) != '1' else ''}: {status}"
        + (f"\n   joints: {', '.join(f'{j} [{u}]' for j, u in zip(result.trace.joints, result.trace.units))}" if result.trace.joints else "")
    )
    rows = []
    for name, value in result.metrics.items():
        if value is None:
            continue
        bound = s.expect.get(name)
        if bound is None:
            verdict = ""
        elif isinstance(value, float) and math.isnan(value):
            verdict = "FAIL: not a number"
        elif unfinished:
            verdict = "not checked"
        elif result.diverged:  # as ffbench check judges it: a run that diverged fails its bounds, whatever it measured before
            verdict = "FAIL: diverged"
        else:
            verdict = "pass" if value <= bound else "FAIL"
        rows.append([name, _fmt(value), metric_unit_of(name, result.trace, s.plant.rotary), _fmt(bound) if bound is not None else "", verdict])
    judged = any(row[4] for row in rows)  # the result column, where a bound judged something
    lines = [head, info, _table([row if judged else row[:4] for row in rows], ["metric", "value", "unit", "bound"] + ["result"] * judged)]
    if result.metrics.get("max_abs_force_feedforward") and len(result.trace):
        from ..analysis.tuning import overcompensation

        oc = overcompensation(result.trace, s)
        if oc.flagged:
            lines.append("   note: over-compensated feedforward: while accelerating, the settled error opposes the acceleration "
                         f"({oc.excess:.0%} of m a / kp: the feedforward exceeds what the mass needs)")
    return "\n".join(lines)


def _scenario_files(paths: Sequence[str]) -> list[Path]:
    """Scenario files from paths, directories, or the names of shipped scenarios (`ffbench run notes-pd-order2`)."""
    files: list[Path] = []
    for text in paths:
        if not text or "\0" in text:
            raise InputError(repr(text), "", "not a usable path")
        p = Path(text)
        if p.is_dir():
            found = sorted(p.glob("*.toml"))
            if not found:
                raise InputError(str(p), "", "no scenario files (*.toml) in this directory")
            files += found
        elif p.exists():
            files.append(p)
        elif (shipped := resources.shipped_scenario(text)) is not None:
            files.append(shipped)
            # Messages about it name the scenario, not where the package happens to be installed (site-packages/...).
            _TYPED.setdefault(str(shipped), f"{shipped.stem} (shipped scenario)")
        else:
            import difflib

            names = [f.stem for f in resources.shipped_scenarios()]
            close = difflib.get_close_matches(p.stem if p.suffix == ".toml" else text, names, n=3, cutoff=0.6)
            hint = f"; did you mean {' or '.join(repr(c) for c in close)}?" if close and "/" not in text else " (see ffbench list)"
            raise InputError(str(p), "", f"no such file or directory, and no shipped scenario of that name{hint}")
    return files


# Every file this command reads (the scenario, its model, law, feedforward function and setpoint CSV, a log),
# resolved, and what it is: no output may replace one of them.
_INPUTS: dict[Path, str] = {}


def _reads(path: str | Path, what: str) -> None:
    _INPUTS.setdefault(Path(path).resolve(), what)
    if Path(path).suffix.lower() == ".xml":
        for part in _model_files(Path(path)):
            _INPUTS.setdefault(part.resolve(), f"a file {Path(path).name} includes ({what})")


def _model_files(path: Path) -> list[Path]:
    """The files an MJCF pulls in: its <include>s (relative to the main model's folder, as MuJoCo reads them, nested ones
    too) and every asset a `file` attribute names (meshes, textures, height fields: in the compiler's meshdir,
    texturedir or assetdir where it sets one). Unreadable XML: none (MuJoCo reports that when it loads the model)."""
    import xml.etree.ElementTree as ET

    root_dir, out, todo, seen = path.parent, [], [path], set()
    while todo:
        f = todo.pop()
        if f in seen:
            continue
        seen.add(f)
        try:
            tree = ET.parse(f).getroot()
        except (OSError, ET.ParseError):
            continue
        dirs = {}
        for c in tree.iter("compiler"):
            dirs.update({k: c.get(k) for k in ("meshdir", "texturedir", "assetdir") if c.get(k)})
        for el in tree.iter():
            name = el.get("file")
            if not name:
                continue
            if el.tag == "include":
                todo.append(root_dir / name)
                out.append(root_dir / name)
            else:
                sub = dirs.get("texturedir" if el.tag in ("texture", "skin") else "meshdir", dirs.get("assetdir", ""))
                out.append(root_dir / sub / name)
    return out


def _load(path: Path, overrides: Sequence[str]) -> Scenario:
    """`runner.load`, with the scenario file and every file it names remembered as inputs."""
    s = runner.load(path, overrides)
    _reads(path, "the scenario file being read")
    folder = Path(path).parent
    for key, value in (("plant.model", s.plant.model), ("controller.law", s.controller.law),
                       ("feedforward.function", s.feedforward.function), ("trajectory.path", s.trajectory.path)):
        if isinstance(value, str) and key in ("controller.law", "feedforward.function"):
            value = value.rpartition(":")[0] if value.rpartition(":")[0].endswith(".py") else None
        if isinstance(value, str) and value and (key != "plant.model" or value.endswith(".xml")):
            _reads(folder / value, f"the file {s.source} reads as {key}")
    return s


def _load_all(files: Sequence[Path], overrides: Sequence[str]) -> list[Scenario]:
    """Validate every scenario before anything runs or is written."""
    scenarios = [_load(f, overrides) for f in files]
    seen: dict[str, str] = {}
    for s in scenarios:
        if s.name in seen:
            raise InputError(s.source, "name", f"{s.name!r} is also the name of {seen[s.name]}; names must differ in one call")
        seen[s.name] = s.source
    return scenarios


def _check_outputs(args: argparse.Namespace, paths: dict[str, Sequence[Path]]) -> None:
    """Every output path and network option, checked before anything runs: one line naming the flag."""
    for flag, targets in paths.items():
        for target in targets:
            what = _INPUTS.get(Path(target).resolve())
            if what is not None:
                raise InputError(flag, _shown(target), f"is {what}: write to another path")
            suffix = Path(target).suffix.lower()
            if suffix == ".py" or (suffix == ".xml" and flag != "--write"):  # code and models are never these outputs, read by this run or not
                raise InputError(flag, _shown(target), f"a {suffix} file is {'code' if suffix == '.py' else 'a model'}, never this output: write to another path")
            try:
                check_writable(target)
            except OSError as exc:
                raise InputError(flag, _shown(exc.filename or target), f"cannot write there: {exc.strerror}") from None
    for flag in ("grpc_port", "web_port"):
        port = getattr(args, flag, None)
        if port is not None and not 1 <= port <= 65535:
            raise InputError("--" + flag.replace("_", "-"), str(port), "a TCP port is 1 to 65535")
    if getattr(args, "connect", None):
        from urllib.parse import urlparse

        url = urlparse(args.connect)
        try:
            port = url.port
        except ValueError:
            port = -1
        if url.scheme not in ("rerun+http", "rerun+https", "rerun", "http", "https") or not url.hostname or port == -1:
            raise InputError("--connect", args.connect, "expected a viewer URL like rerun+http://127.0.0.1:9876/proxy")


def _figure_path(flag: str, value: str | None) -> None:
    if value and Path(value).suffix.lower() != ".png":
        raise InputError(flag, value, "the figure is written as PNG: give a path ending in .png")


def _json_path(value: str | None) -> None:
    if value and Path(value).suffix.lower() in (".png", ".csv", ".rrd", ".toml"):
        raise InputError("--json", value, "written as JSON: give a path that is not a .png, .csv, .rrd or .toml file")


def _interruptible(measure):
    """A measurement that Ctrl-C or SIGTERM stopped ends the command as interrupted (130) or terminated (143)."""
    try:
        out = measure()
    except KeyboardInterrupt:
        if SIGNAL.terminated:
            raise Terminated() from None
        raise
    except Exception:
        if SIGNAL.signalled:  # what failed was computed from a run cut short by the signal
            raise (Terminated() if SIGNAL.terminated else KeyboardInterrupt()) from None
        raise
    if SIGNAL.signalled:  # the loop stopped a run at the signal and kept what ran: the measurement is of part of it
        raise Terminated() if SIGNAL.terminated else KeyboardInterrupt()
    return out


def _unless_interrupted(work):
    """`work()`, or None when Ctrl-C or SIGTERM arrived while it ran (its runs were cut short: nothing it computed holds)."""
    try:
        out = work()
    except Exception:
        if SIGNAL.signalled:
            return None
        raise
    return None if SIGNAL.signalled else out


#: A run of at least this many physics steps (100 s of the default sliding mass, about 4 s of wall time) shows its progress on a terminal.
LONG_RUN_STEPS = 100_000


def _simulated(what: str):
    """A progress line on a terminal's stderr for a measurement ("frf: 12 of 24 s simulated, 50 %"), and the function that clears it."""
    if not sys.stderr.isatty():
        return None, lambda: None

    def show(done: float, total: float) -> None:
        sys.stderr.write(f"\r{what}: {done:.3g} of {total:.3g} s simulated, {100 * done / max(total, 1e-12):.0f} %\x1b[K")
        sys.stderr.flush()

    return show, lambda: (sys.stderr.write("\r\x1b[K"), sys.stderr.flush())


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread so that every ``finally`` runs (temporary files removed, rows kept)."""


class _Signals:
    """What arrived during this command: `terminated` (SIGTERM), `signalled` (Ctrl-C or SIGTERM). The loop stops
    a run at the interrupt and keeps what ran (`Trace.interrupted_at`); a command that runs several (tune,
    learn, check) reads `signalled` to know that what it computed from them is not a finished result."""

    terminated = False
    signalled = False


SIGNAL = _Signals()


def _on_sigterm(signum, frame) -> None:
    SIGNAL.terminated = SIGNAL.signalled = True
    raise Terminated()


def _on_sigint(signum, frame) -> None:
    SIGNAL.signalled = True
    raise KeyboardInterrupt()


def _interrupt_code() -> int:
    """The exit code of an interrupted command: 143 for SIGTERM, 130 for Ctrl-C (or a law that raised KeyboardInterrupt)."""
    return 143 if SIGNAL.terminated else 130


def _interrupted_line(what: str) -> str:
    return f"ffbench: {'terminated' if SIGNAL.terminated else 'interrupted'}: {what}"
