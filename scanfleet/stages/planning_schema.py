"""Arrow schemas of the planner's artifacts, in the style of `scanfleet.schema` (to be merged there).

Artifacts: frontiers (one row per frontier cell), tasks, assignment, tours, trajectories; the next
views use the `viewpoints` schema of `scanfleet.schema`. Conventions are those of `scanfleet.geometry`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pyarrow as pa

from scanfleet.errors import StoreError
from scanfleet.schema import ARTIFACTS, _f, _schema  # the shared field helpers, so the metadata looks the same

FRONTIERS = _schema(
    [
        _f("cluster", pa.int64(), doc="frontier cluster id (stable while the cluster is unchanged)"),
        _f("i", pa.int32(), "cell", "grid", "cell index along x from the occupancy grid origin"),
        _f("j", pa.int32(), "cell", "grid"),
        _f("k", pa.int32(), "cell", "grid"),
        _f("x", pa.float32(), "m", "world", "cell centre"),
        _f("y", pa.float32(), "m", "world"),
        _f("z", pa.float32(), "m", "world"),
    ],
    "frontier cells (known-free cells next to unknown cells) with their cluster",
)

TASKS = _schema(
    [
        _f("task_id", pa.int64(), doc="task id; for exploration tasks the id of the frontier cluster"),
        _f("kind", pa.string(), doc="'exploration' (reconstruction tasks come later)"),
        _f("x", pa.float64(), "m", "world", "viewpoint position"),
        _f("y", pa.float64(), "m", "world"),
        _f("z", pa.float64(), "m", "world"),
        _f("yaw", pa.float64(), "rad", "world", "about world z from +x"),
        _f("pitch", pa.float64(), "rad", "world", "positive looks up"),
        _f("gain", pa.float64(), "cells", doc="frontier cells the viewpoint sees (frustum and ray cast)"),
        _f("frontier_cluster", pa.int64(), doc="frontier cluster the task observes"),
        _f("n_cells", pa.int32(), "cells", doc="size of that frontier cluster"),
    ],
    "tasks: viewpoints to visit, one per frontier cluster",
)

ASSIGNMENT = _schema(
    [
        _f("task_id", pa.int64()),
        _f("robot", pa.int32(), doc="robot index, 0-based"),
        _f("cluster", pa.int32(), doc="K-means cluster of the task (matched to the robot)"),
    ],
    "which robot does each task",
)

TOURS = _schema(
    [
        _f("robot", pa.int32()),
        _f("order", pa.int32(), doc="position in the robot's tour, 0 = first task; -1 for a dropped task"),
        _f("task_id", pa.int64()),
        _f("cost_s", pa.float64(), "s", doc="t_lb of the leg from the previous node (robot or task); NaN when dropped"),
        _f("length_m", pa.float64(), "m", doc="path length of that leg (A* on the grid, straight when free); NaN when dropped"),
        _f("status", pa.string(), doc="'planned' or 'unreachable' (dropped, with a warning)"),
        _f("reached", pa.bool_(), doc="whether the executed path of this iteration reaches the task"),
    ],
    "per robot the order of its tasks (open ATSP from the robot's pose)",
)

TRAJECTORIES = _schema(
    [
        _f("robot", pa.int32()),
        _f("t_s", pa.float64(), "s", doc="time since the start of this iteration's motion"),
        _f("x", pa.float64(), "m", "world"),
        _f("y", pa.float64(), "m", "world"),
        _f("z", pa.float64(), "m", "world"),
        _f("yaw", pa.float64(), "rad", "world", "about world z from +x"),
        _f("pitch", pa.float64(), "rad", "world", "positive looks up"),
    ],
    "executed trajectory of each robot in this iteration, sampled in time",
)

PLANNING_ARTIFACTS: dict[str, pa.Schema] = {
    "frontiers": FRONTIERS,
    "tasks": TASKS,
    "assignment": ASSIGNMENT,
    "tours": TOURS,
    "trajectories": TRAJECTORIES,
}


def _schema_of(artifact: str) -> pa.Schema:
    if artifact in PLANNING_ARTIFACTS:
        return PLANNING_ARTIFACTS[artifact]
    if artifact in ARTIFACTS:
        return ARTIFACTS[artifact]
    raise StoreError(f"unknown artifact {artifact!r}; planner artifacts are {sorted(PLANNING_ARTIFACTS)}")


def make_planning_table(artifact: str, columns: dict[str, Any], metadata: dict[str, str] | None = None) -> pa.Table:
    """Build a table of a planner artifact (or one of `scanfleet.schema`) from column arrays, cast to its schema."""
    schema = _schema_of(artifact)
    missing = [f.name for f in schema if f.name not in columns and not f.nullable]
    extra = sorted(set(columns) - set(schema.names))
    if missing or extra:
        raise StoreError(f"artifact {artifact!r}: missing columns {missing}, unexpected columns {extra}")
    arrays = []
    for f in schema:
        arrays.append(pa.array(columns[f.name], type=f.type))  # numpy arrays are cast (safely) to the field type
    meta = dict(schema.metadata or {})
    meta.update({k.encode(): v.encode() for k, v in (metadata or {}).items()})
    return pa.Table.from_arrays(arrays, schema=schema.with_metadata(meta))


def empty_planning_table(artifact: str, metadata: dict[str, str] | None = None) -> pa.Table:
    """A zero-row table of a planner artifact (or one of `scanfleet.schema`)."""
    schema = _schema_of(artifact)
    meta = dict(schema.metadata or {})
    meta.update({k.encode(): v.encode() for k, v in (metadata or {}).items()})
    return schema.empty_table().replace_schema_metadata(meta)
