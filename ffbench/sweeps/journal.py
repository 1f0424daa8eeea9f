"""The sweep's table on disk: its columns, the journal written row by row, reading it back, and resuming a sweep."""

from __future__ import annotations

import contextlib
import csv
import errno
import hashlib
import io
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterable, Sequence

from ..errors import InputError
from ..files import json_safe, write_atomic
from ..results import metrics as metrics_mod
from ..plant import robot
from ..results.metrics import METRIC_NAMES
from ..scenario import schema_keys
from .samples import PLAN, PLAN_FORMAT, Sample, TABLE, Variation, _content_hash, files_of

if TYPE_CHECKING:
    from . import Plan


def columns(samples: Sequence[Sample]) -> list[str]:
    keys: list[str] = []
    for s in samples:
        for k in s.settings:
            if k not in keys:
                keys.append(k)
    joints: tuple[str, ...] = ()
    if samples and isinstance(samples[0].scenario, dict):  # a robot's rows add its joints' metrics
        from ..scenario import from_dict

        first = samples[0]
        try:
            joints = robot.joint_names(from_dict(first.scenario, source=first.label, default_name=first.scenario.get("name", "sample")))
        except InputError:  # validation reports it, naming the sample
            joints = ()
    return ["index", "group", *keys, "diverged", "diverged_at", *METRIC_NAMES, *metrics_mod.joint_metric_names(joints)]


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, dict):  # a model_error table
        return json.dumps(json_safe(value), sort_keys=True)
    return str(value)


def _line(header: Sequence[str], row: dict[str, Any]) -> bytes:
    buf = io.StringIO()
    csv.writer(buf).writerow([_cell(row.get(k)) for k in header])
    return buf.getvalue().encode("utf-8")


def _kinds() -> dict[str, type]:
    return {k: f.metadata["kind"] for k, f in schema_keys().items()}


def _parse(column: str, text: str, kinds: dict[str, type]) -> Any:
    """A cell read back as the value it was written from (ValueError if it cannot be)."""
    if text == "":
        return None
    if column == "index":
        return int(text)
    if column == "group":
        return text
    kind = bool if column == "diverged" else kinds.get(column)
    if kind is bool:
        return {"True": True, "False": False}[text] if text in ("True", "False") else _bad(text)
    if kind is int:
        return int(text)
    if kind is str:
        return text
    if text.startswith("{"):
        return json.loads(text)
    if kind is float:
        return float(text)
    if text.lstrip("-").isdigit():  # metrics, as written: a float always has a '.', an 'e', 'inf' or 'nan'
        return int(text)
    try:
        return float(text)
    except ValueError:
        return text


def _bad(text: str):
    raise ValueError(f"{text!r} is not True or False")


@dataclass
class Journal:
    """What a per-sample table holds: its header, its whole rows, and whether a torn last row was left out."""

    header: list[str]
    rows: list[dict[str, Any]]
    torn: bool


def read_journal(path: Path) -> Journal:
    """The table, with a torn last row (a kill or a full disk mid-write) left out and flagged.

    Raises:
        InputError: a table that is not one ffbench wrote (a bad row before the last).
    """
    path = Path(path)
    data = path.read_bytes()
    cut = data.rfind(b"\n") + 1
    torn = cut < len(data)  # every row ffbench writes ends with a newline
    try:
        lines = list(csv.reader(io.StringIO(data[:cut].decode("utf-8"), newline="")))
    except (UnicodeDecodeError, csv.Error) as exc:
        raise InputError(str(path), "", f"not a table written by ffbench sweep ({exc})") from None
    if not lines:
        return Journal([], [], torn)
    header, kinds, rows = lines[0], _kinds(), []
    for n, fields in enumerate(lines[1:], start=2):
        last = n == len(lines)
        try:
            if len(fields) != len(header):
                raise ValueError(f"{len(fields)} fields, the header has {len(header)}")
            rows.append({k: _parse(k, v, kinds) for k, v in zip(header, fields)})
        except (ValueError, KeyError) as exc:
            if last and not torn and len(fields) < len(header):
                torn = True  # cut short at a quoted line break: still the torn tail
                break
            raise InputError(str(path), f"row {n}", f"{exc}: not a table written by ffbench sweep") from None
    return Journal(header, rows, torn)


def read_table(path: Path) -> list[dict[str, Any]]:
    """Rows of a per-sample CSV, values parsed back in their types (the scenario schema's for settings); a torn last row is left out."""
    return read_journal(path).rows


def write_table(path: Path, header: Sequence[str], rows: Iterable[dict[str, Any]]) -> None:
    buf = io.BytesIO()
    buf.write(_line(header, dict(zip(header, header))))
    for r in rows:
        buf.write(_line(header, r))
    write_atomic(path, buf.getvalue())


def _append(fd: int, data: bytes, path: Path) -> None:
    """Append one row whole or not at all: what a failed write (a full disk) or an interrupt left is cut off again."""
    end = os.lseek(fd, 0, os.SEEK_END)
    view = memoryview(data)
    try:
        while view:  # a short write is followed by another, which writes the rest or raises the reason
            n = os.write(fd, view)
            if n == 0:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            view = view[n:]
    except BaseException as exc:
        with contextlib.suppress(OSError):
            os.ftruncate(fd, end)
        if isinstance(exc, OSError):
            raise OSError(exc.errno, exc.strerror or str(exc), str(path)) from None
        raise


# -- the plan ----------------------------------------------------------------------------------


def _canonical(value: Any) -> str:
    return json.dumps(json_safe(value), sort_keys=True, separators=(",", ":"), allow_nan=False)


#: Scenario keys that do not change a sample's row: left out of the plan's hash.
_NOT_IN_ROWS = ("name", "description", "expect", "sweep")


def plan_record(samples: Sequence[Sample], plan: "Plan | None" = None) -> dict[str, Any]:
    """What plan.json holds: a hash of every sample, and the plan's definition to tell what differs."""
    digest = hashlib.sha256()
    for s in samples:
        scenario = {k: v for k, v in s.scenario.items() if k not in _NOT_IN_ROWS}
        digest.update(_canonical([s.index, s.group, s.settings, scenario]).encode())
        digest.update(b"\n")
    record: dict[str, Any] = {"format": PLAN_FORMAT, "hash": f"sha256:{digest.hexdigest()}", "count": len(samples)}
    # The content of every file the samples read: a resume after the MJCF or the law changed would mix two plants.
    record["files"] = {str(path): _content_hash(path) for path in files_of(samples)}
    if plan is not None:
        record.update(plan.describe())
    return json.loads(_canonical(record))  # as it reads back from the file


def _flat(data: Any, prefix: str = "") -> dict[str, Any]:
    if not isinstance(data, dict):
        return {}
    out = {}
    for k, v in data.items():
        if not prefix and k in _NOT_IN_ROWS:
            continue
        if isinstance(v, dict) and not prefix:
            out.update(_flat(v, f"{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _differences(stored: dict[str, Any], now: dict[str, Any]) -> list[str]:
    """What differs between two plan records, for the user."""
    out = []

    def differ(what: str, a: Any, b: Any) -> None:
        if a != b:
            out.append(f"{what} {'(none)' if a is None else a} in plan.json, {'(none)' if b is None else b} now")

    for key in ("samples", "seed"):
        differ(key, stored.get(key), now.get(key))
    for section, key_of in (("grid", lambda e: e[0]), ("vary", lambda e: e["key"])):
        a = {key_of(e): e for e in stored.get(section) or []}
        b = {key_of(e): e for e in now.get(section) or []}
        for k in list(a) + [k for k in b if k not in a]:
            show = (lambda e: e and e[1]) if section == "grid" else (lambda e: e and Variation(**e).describe().split(" ", 1)[1])
            differ(f"{section} {k}", show(a.get(k)), show(b.get(k)))
    a, b = _flat(stored.get("scenario")), _flat(now.get("scenario"))
    for k in list(a) + [k for k in b if k not in a]:
        differ(f"scenario {k}", a.get(k), b.get(k))
    return out


def _resume(out: Path, samples: Sequence[Sample], header: Sequence[str], record: dict[str, Any], warn: Callable[[str], None]) -> dict[int, dict]:
    """The finished rows of an existing table of the same plan; refuses (InputError) a table of another."""
    table, planfile = out / TABLE, out / PLAN
    refuse = "the table is left as it is: run without --resume to start over, or give another --out"
    if not planfile.exists():
        raise InputError("--resume", str(out), f"has {TABLE} but no {PLAN}, so which plan made it is unknown; {refuse}")
    try:
        stored = json.loads(planfile.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(str(planfile), "", f"cannot read the plan ({exc}); {refuse}") from None
    if not isinstance(stored, dict) or stored.get("format") != PLAN_FORMAT:
        raise InputError(str(planfile), "", f"not a plan written by ffbench sweep; {refuse}")
    for path, digest in (stored.get("files") or {}).items() if isinstance(stored.get("files"), dict) else ():
        now = (record.get("files") or {}).get(path, _content_hash(Path(path)))
        if now != digest:
            what = "is gone" if now is None else "changed since the sweep started (its content is not the one plan.json records)"
            raise InputError("--resume", str(out), f"{path} {what}: the finished samples ran with the old one; {refuse}")
    if stored.get("hash") != record["hash"]:
        diffs = _differences(stored, record) or ["its samples differ from this sweep's" + (" (made by another version of ffbench?)" if "scenario" in stored and "scenario" in record else "")]
        more = f"; and {len(diffs) - 4} more" if len(diffs) > 4 else ""
        raise InputError("--resume", str(out), f"made with another plan: {'; '.join(diffs[:4])}{more}; {refuse}")
    journal = read_journal(table)
    if journal.header and journal.header != list(header):
        raise InputError("--resume", str(table), f"its columns are not this sweep's (made by another version of ffbench?); {refuse}")
    by_index = {s.index: s for s in samples}
    done: dict[int, dict] = {}
    for row in journal.rows:
        i = row["index"]
        s = by_index.get(i)
        if s is None:
            problem = "is not a sample of this plan"
        elif i in done:
            problem = "appears twice"
        elif row["group"] != s.group:
            problem = f"is in group {row['group']!r}, the plan's {s.group!r}"
        else:
            problem = next((f"has {k} = {row.get(k)!r}, the plan's {v!r}" for k, v in s.settings.items() if row.get(k) != v), None)
        if problem:
            raise InputError(str(table), f"sample {i}", f"{problem}: the table was changed since it was written; {refuse}")
        done[i] = row
    if journal.torn:
        warn(f"{table}: the last row was cut short (a kill or a full disk while it was written): it is dropped, and its sample runs again")
    if journal.torn or not journal.header:
        write_table(table, header, journal.rows)
    return done
