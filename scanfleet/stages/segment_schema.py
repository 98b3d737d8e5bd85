"""Arrow schemas of the segmentation artifacts, in the style of `scanfleet.schema` (units and frames in field metadata).

`SEGMENT_ARTIFACTS` is meant to be merged into `scanfleet.schema.ARTIFACTS` by the schema's owner;
until then `make_segment_table` builds and checks these tables the same way `make_table` does.
Instance points are keyed both by the index of the point in this iteration's surface points S and
by its voxel on the `segment.voxel_size` grid (S changes between iterations; voxels do not).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pyarrow as pa

from scanfleet.errors import StoreError

SEGMENT_SCHEMA_VERSION = "1"


def _f(name: str, dtype: pa.DataType, unit: str = "", frame: str = "", doc: str = "", nullable: bool = False) -> pa.Field:
    meta = {k: v for k, v in (("unit", unit), ("frame", frame), ("doc", doc)) if v}
    return pa.field(name, dtype, nullable=nullable, metadata=meta or None)


def _schema(fields: list[pa.Field], doc: str) -> pa.Schema:
    return pa.schema(fields, metadata={"doc": doc, "schema_version": SEGMENT_SCHEMA_VERSION})


SEGMENT_INSTANCES = _schema(
    [
        _f("iteration", pa.int32(), doc="iteration of the run that produced this table"),
        _f("instance_id", pa.int32(), doc="3D instance id, stable across iterations (merged instances keep the older id)"),
        _f("label", pa.string(), doc="arg max vocabulary label L_i"),
        _f("class_id", pa.int32(), doc="class id of the label in the vocabulary file"),
        _f("objectness", pa.float32(), "probability", doc="C^1_i: max of softmax(softmax_scale * cosine to the vocabulary)"),
        _f("point_count", pa.int32(), "points", doc="surface points of this iteration owned by the instance"),
        _f("voxel_count", pa.int32(), "voxels", doc="voxels the instance owns"),
        _f("detections", pa.int32(), doc="2D proposals fused into the instance"),
        _f("evidence", pa.float32(), "pixels", doc="sum of the fused proposals' weights (projected pixels x score)"),
        _f("top_labels", pa.list_(pa.string()), doc="the top_k labels, best first"),
        _f("top_scores", pa.list_(pa.float32()), "probability", doc="softmax scores of top_labels"),
        _f("cx", pa.float32(), "m", "world", "centroid of the owned points"),
        _f("cy", pa.float32(), "m", "world"),
        _f("cz", pa.float32(), "m", "world"),
        _f("size_x", pa.float32(), "m", "world", "axis-aligned extent of the owned points"),
        _f("size_y", pa.float32(), "m", "world"),
        _f("size_z", pa.float32(), "m", "world"),
        _f("feature", pa.list_(pa.float32()), doc="fused unit feature f^3D_i in the vocabulary's embedding space"),
    ],
    "3D instances of the online open-vocabulary segmentation, with labels and objectness",
)

SEGMENT_INSTANCE_POINTS = _schema(
    [
        _f("point_index", pa.int32(), doc="row of the point in this iteration's surface points S"),
        _f("x", pa.float32(), "m", "world"),
        _f("y", pa.float32(), "m", "world"),
        _f("z", pa.float32(), "m", "world"),
        _f("ix", pa.int32(), "voxel", "world", "voxel index along x (position = (index + 0.5) * voxel_size)"),
        _f("iy", pa.int32(), "voxel", "world"),
        _f("iz", pa.int32(), "voxel", "world"),
        _f("instance_id", pa.int32(), doc="owning instance (the one with the most detection votes in the voxel)"),
    ],
    "surface points S_O owned by a 3D instance (points of no instance are left out)",
)

SEGMENT_REC_INSTANCES = _schema(
    [
        _f("instance_id", pa.int32()),
        _f("label", pa.string()),
        _f("objectness", pa.float32(), "probability"),
        _f("point_count", pa.int32(), "points", doc="their points are the instance's rows in segment_instance_points"),
    ],
    "reconstruction instances O_rec: instances with c_min <= objectness <= c_max",
)

SEGMENT_INSTANCE_VOXELS = _schema(
    [
        _f("instance_id", pa.int32()),
        _f("ix", pa.int32(), "voxel", "world", "voxel index along x (position = (index + 0.5) * voxel_size)"),
        _f("iy", pa.int32(), "voxel", "world"),
        _f("iz", pa.int32(), "voxel", "world"),
        _f("votes", pa.float32(), "detections", doc="detections of the instance that covered the voxel"),
    ],
    "the segmentation state: every voxel of every instance with its votes (restores SegmentState with the instances table)",
)

SEGMENT_ARTIFACTS: dict[str, pa.Schema] = {
    "segment_instances": SEGMENT_INSTANCES,
    "segment_instance_points": SEGMENT_INSTANCE_POINTS,
    "segment_rec_instances": SEGMENT_REC_INSTANCES,
    "segment_instance_voxels": SEGMENT_INSTANCE_VOXELS,
}


def make_segment_table(artifact: str, columns: dict[str, Any], metadata: dict[str, str] | None = None) -> pa.Table:
    """Build a table of the named segmentation artifact from column arrays, cast to its schema, with extra metadata."""
    schema = SEGMENT_ARTIFACTS[artifact]
    missing = [f.name for f in schema if f.name not in columns]
    extra = sorted(set(columns) - set(schema.names))
    if missing or extra:
        raise StoreError(f"artifact {artifact!r}: missing columns {missing}, unexpected columns {extra}")
    arrays = []
    for f in schema:
        values = columns[f.name]
        if isinstance(values, np.ndarray) and pa.types.is_primitive(f.type):
            arrays.append(pa.array(values.astype(f.type.to_pandas_dtype(), copy=False), type=f.type))
        else:
            arrays.append(pa.array(values if not isinstance(values, np.ndarray) else values.tolist(), type=f.type))
    lengths = {len(a) for a in arrays}
    if len(lengths) > 1:
        raise StoreError(f"artifact {artifact!r}: columns of different lengths {sorted(lengths)}")
    meta = dict(schema.metadata or {})
    meta.update({k.encode(): v.encode() for k, v in (metadata or {}).items()})
    return pa.Table.from_arrays(arrays, schema=schema.with_metadata(meta))
