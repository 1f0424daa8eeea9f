"""Reading a saved rerun recording back (rerun.chunk.RrdReader), for the tests."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np
from rerun.chunk import RrdReader


def scalars(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Entity path (without the leading /) -> (sim_time in seconds, values), sorted by time."""
    parts: dict[str, list] = defaultdict(list)
    for chunk in RrdReader(str(path)).stream():
        if chunk.is_static or "sim_time" not in chunk.timeline_names:
            continue
        rb = chunk.to_record_batch()
        if "Scalars:scalars" not in rb.schema.names:
            continue
        t = rb.column("sim_time").cast("int64").to_numpy() / 1e9
        v = np.array([row[0] for row in rb.column("Scalars:scalars").to_pylist()])
        parts[chunk.entity_path.lstrip("/")].append((t, v))
    out = {}
    for name, pieces in parts.items():
        t = np.concatenate([p[0] for p in pieces])
        v = np.concatenate([p[1] for p in pieces])
        order = np.argsort(t, kind="stable")
        out[name] = (t[order], v[order])
    return out


def entities(path: Path) -> set[str]:
    return {c.entity_path.lstrip("/") for c in RrdReader(str(path)).stream()}


def static_text(path: Path, entity: str) -> str:
    for chunk in RrdReader(str(path)).stream():
        if chunk.entity_path.lstrip("/") == entity and chunk.is_static:
            rb = chunk.to_record_batch()
            return rb.column("TextDocument:text").to_pylist()[0][0]
    raise KeyError(entity)


def blueprint_views(path: Path) -> list[tuple[str, str, str]]:
    """(class, name, origin) of every view in the recording's default blueprint."""
    reader = RrdReader(str(path))
    (bp,) = reader.blueprints()
    views = []
    for chunk in reader.stream(store=bp):
        rb = chunk.to_record_batch()
        if "ViewBlueprint:class_identifier" in rb.schema.names:
            col = lambda n: rb.column(n).to_pylist()[0][0]  # noqa: E731
            views.append((col("ViewBlueprint:class_identifier"), col("ViewBlueprint:display_name"), col("ViewBlueprint:space_origin")))
    return views


def blueprint_contents(path: Path) -> dict[str, list[list[str]]]:
    """View name -> the content queries of every view of that name in the default blueprint."""
    reader = RrdReader(str(path))
    (bp,) = reader.blueprints()
    names, queries = {}, {}
    for chunk in reader.stream(store=bp):
        rb = chunk.to_record_batch()
        entity = chunk.entity_path
        if "ViewBlueprint:display_name" in rb.schema.names:
            names[entity] = rb.column("ViewBlueprint:display_name").to_pylist()[0][0]
        if "ViewContents:query" in rb.schema.names:
            queries[entity.rsplit("/", 1)[0]] = rb.column("ViewContents:query").to_pylist()[0]
    out: dict[str, list[list[str]]] = defaultdict(list)
    for entity, name in names.items():
        out[name].append(queries.get(entity, []))
    return dict(out)


def time_panel_timeline(path: Path) -> str | None:
    """The timeline the default blueprint opens the time panel on (None: the viewer's choice)."""
    reader = RrdReader(str(path))
    (bp,) = reader.blueprints()
    for chunk in reader.stream(store=bp):
        rb = chunk.to_record_batch()
        if "TimePanelBlueprint:timeline" in rb.schema.names:
            return rb.column("TimePanelBlueprint:timeline").to_pylist()[0][0]
    return None


def static_component(path: Path, entity: str, component: str):
    """The value of a static component (e.g. "BarChart:values", "SeriesLines:colors") of an entity."""
    for chunk in RrdReader(str(path)).stream():
        if chunk.entity_path.lstrip("/") == entity and chunk.is_static:
            rb = chunk.to_record_batch()
            if component in rb.schema.names:
                return rb.column(component).to_pylist()[0]
    raise KeyError(f"{entity}: {component}")


def timelines(path: Path, entity: str) -> set[str]:
    """The timelines an entity's temporal data is on."""
    return {name for chunk in RrdReader(str(path)).stream() if chunk.entity_path.lstrip("/") == entity and not chunk.is_static
            for name in chunk.timeline_names}


def transforms(path: Path, entity: str) -> tuple[np.ndarray, np.ndarray]:
    """(sim_time in seconds, quaternions x y z w) of an entity's time-varying Transform3D, sorted by time."""
    ts, qs = [], []
    for chunk in RrdReader(str(path)).stream():
        if chunk.entity_path.lstrip("/") != entity or chunk.is_static or "sim_time" not in chunk.timeline_names:
            continue
        rb = chunk.to_record_batch()
        if "Transform3D:quaternion" not in rb.schema.names:
            continue
        ts.append(rb.column("sim_time").cast("int64").to_numpy() / 1e9)
        qs.append(np.array([row[0] for row in rb.column("Transform3D:quaternion").to_pylist()], dtype=float))
    t, q = np.concatenate(ts), np.concatenate(qs)
    order = np.argsort(t, kind="stable")
    return t[order], q[order]


def view_properties(path: Path) -> dict[str, list[dict[str, object]]]:
    """View name -> for every view of that name in the default blueprint, its properties (e.g. "ScalarAxis:range",
    "EyeControls3D:position"), gathered from the view's property entities."""
    reader = RrdReader(str(path))
    (bp,) = reader.blueprints()
    names: dict[str, str] = {}
    props: dict[str, dict[str, object]] = defaultdict(dict)
    for chunk in reader.stream(store=bp):
        rb = chunk.to_record_batch()
        entity = chunk.entity_path
        if "ViewBlueprint:display_name" in rb.schema.names:
            names[entity] = rb.column("ViewBlueprint:display_name").to_pylist()[0][0]
        elif entity.startswith("/view/") and entity.count("/") == 3:
            for n in rb.schema.names:
                if ":" in n and not n.startswith(("log_", "rerun.")):
                    value = rb.column(n).to_pylist()[0]
                    props[entity.rsplit("/", 1)[0]][n] = value[0] if isinstance(value, list) and len(value) == 1 else value
    out: dict[str, list[dict[str, object]]] = defaultdict(list)
    for entity, name in names.items():
        out[name].append(props.get(entity, {}))
    return dict(out)


def translations(path: Path, entity: str) -> tuple[np.ndarray, np.ndarray]:
    """(sim_time in seconds, translations x y z) of an entity's time-varying Transform3D, sorted by time."""
    ts, ps = [], []
    for chunk in RrdReader(str(path)).stream():
        if chunk.entity_path.lstrip("/") != entity or chunk.is_static or "sim_time" not in chunk.timeline_names:
            continue
        rb = chunk.to_record_batch()
        if "Transform3D:translation" not in rb.schema.names:
            continue
        ts.append(rb.column("sim_time").cast("int64").to_numpy() / 1e9)
        ps.append(np.array([row[0] for row in rb.column("Transform3D:translation").to_pylist()], dtype=float))
    t, p = np.concatenate(ts), np.concatenate(ps)
    order = np.argsort(t, kind="stable")
    return t[order], p[order]
