"""Perception stages beyond the TSDF, wired to the store: open-vocabulary 3D segmentation.

Surface points S come from the TSDF (its marching-cubes vertices, as 0.05 m voxel centres) until
the 3DGS map's occupied voxels H_occ take over; the segmentation keys its instances by voxel, so S
may grow and change between iterations.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
import pyarrow as pa

from scanfleet.schema import make_table
from scanfleet.stages import proposals as proposals_module
from scanfleet.stages import segment as segment_module
from scanfleet.stages.proposals import categories_from_instances_table, make_proposer, propose_frames
from scanfleet.stages.segment import SegmentState, segment
from scanfleet.store import StageOutputs, code_version, run_stage

log = logging.getLogger(__name__)


@dataclass
class SemanticState:
    """The segmentation state in memory, the key of the stage run it reflects, and the run's vocabulary/proposer."""

    state: SegmentState | None = None
    key: str = ""
    vocab: Any = None
    proposer: Any = None


def segmentation_available(ctx) -> bool:
    """The simulated detector needs the scene's instance ids; a real recording needs the clip backend's weights."""
    cfg = ctx.config.segment
    return cfg.proposer == "clip" or (ctx.scene is not None and ctx.config.capture.source != "replay")


def voxel_centres(points: np.ndarray, voxel: float) -> np.ndarray:
    """(N, 3) points -> (M, 3) float32 centres of the distinct voxels they fall in, sorted (deterministic)."""
    if not len(points):
        return np.zeros((0, 3), np.float32)
    cells = np.unique(np.floor(np.asarray(points) / voxel).astype(np.int64), axis=0)
    return ((cells + 0.5) * voxel).astype(np.float32)


def tsdf_surface_points(maps, voxel: float) -> np.ndarray:
    """Surface points S from the TSDF: its zero-crossings as voxel centres."""
    return voxel_centres(maps.tsdf.surface_points(), voxel)


def _ensure_semantics(ctx, sem: SemanticState) -> None:
    if sem.vocab is None:
        from scanfleet.stages.vocabulary import load_vocabulary

        sem.vocab = load_vocabulary()
        category_of = categories_from_instances_table(ctx.scene.instances_table()) if ctx.scene is not None else None
        sem.proposer = make_proposer(ctx.config.segment, sem.vocab, category_of)


def segment_stage(ctx, iteration: int, ingested: StageOutputs, fused: StageOutputs, maps, sem: SemanticState,
                  previous_key: str) -> StageOutputs:
    """Project each frame's 2D proposals onto S, match or start 3D instances, fuse, merge; objectness and O_rec."""
    from scanfleet.frames import table_to_frames
    from scanfleet.pipeline import _timed, ensure_maps

    cfg = ctx.config.segment
    inputs = {"frames": ingested.hashes["frames"], "tsdf": fused.key, "previous": previous_key}

    def compute():
        _ensure_semantics(ctx, sem)
        ensure_maps(ctx, maps, iteration, fused.key)
        if sem.key != previous_key:
            if previous_key and iteration > 0:
                prev = ctx.store.outputs(iteration - 1, "segment")
                sem.state = SegmentState.from_tables(prev.table("segment_state_instances"), prev.table("segment_instance_voxels"))
            else:
                sem.state = None
        surface = tsdf_surface_points(maps, cfg.voxel_size)
        frames = ingested.value if ingested.value is not None else table_to_frames(ingested.table("frames"))
        proposals = propose_frames(sem.proposer, frames)
        sem.state, tables = segment(sem.state, surface, frames, proposals, sem.vocab, cfg, iteration)
        tables["surface_points"] = make_table("surface_points", {"x": surface[:, 0], "y": surface[:, 1], "z": surface[:, 2]},
                                              {"source": "tsdf", "voxel_size": repr(cfg.voxel_size)})
        return tables, None

    out = _timed(ctx, iteration, "segment", lambda: run_stage(
        ctx.store, iteration, "segment", ctx.config.section_json("segment"),
        code_version(segment_module, proposals_module, tsdf_surface_points), inputs, compute))
    if not out.cache_hit:
        sem.key = out.key
    return out


def segmentation_metrics(ctx, last_iteration: int) -> list:
    """Instance recall/precision at IoU 0.5 (objects > 0.3 m) and label accuracy against the scene's ground truth;
    draws final/instances_topdown.png."""
    from scanfleet.metrics import Metric
    from scanfleet.segment_metrics import gt_point_instances, instance_metrics, object_sizes
    from scanfleet.stages.segment import point_instance_array, save_instance_topdown

    out = ctx.store.outputs(last_iteration, "segment")
    if out is None:
        return []
    surface = out.table("surface_points")
    points = np.stack([surface[c].to_numpy() for c in ("x", "y", "z")], axis=1)
    instances = out.table("segment_instances")
    predicted = point_instance_array(out.table("segment_instance_points"), len(points))
    save_instance_topdown(ctx.store.final_dir / "instances_topdown.png", points, predicted, instances, ctx.config.segment)
    if ctx.scene is None:
        return []
    scene = ctx.scene
    gt = gt_point_instances(points, scene.vertices, scene.triangles, scene.face_instance)
    gt_table = scene.instances_table()
    gt_labels = dict(zip(gt_table["instance_id"].to_pylist(), gt_table["category"].to_pylist()))
    pred_labels = dict(zip(instances["instance_id"].to_pylist(), instances["label"].to_pylist()))
    m = instance_metrics(predicted, gt, pred_labels, gt_labels, object_sizes(gt_table))
    rec = out.table("segment_rec_instances")
    return [
        Metric("instance_recall", m.recall, "ratio", f"ground-truth objects > 0.3 m matched at IoU {m.iou_threshold} on S ({m.gt_objects} objects)"),
        Metric("instance_precision", m.precision, "ratio", "predicted object instances matching a ground-truth object at IoU 0.5"),
        Metric("label_accuracy", m.label_accuracy, "ratio", "matched objects whose label is the ground-truth category"),
        Metric("instances", instances.num_rows, "count", "3D instances at the end"),
        Metric("reconstruction_instances", rec.num_rows, "count", "instances with C_min <= objectness <= C_max (O_rec)"),
    ]
