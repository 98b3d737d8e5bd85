"""The perception stages of a run, wired to the store: ingest, update_tsdf, update_gaussians, prune, segment.

Surface points S come from the TSDF (its marching-cubes vertices, as 0.05 m voxel centres) until
the 3DGS map's occupied voxels H_occ take over; the segmentation keys its instances by voxel, so S
may grow and change between iterations.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from scanfleet.evaluation.views import config_held_out_views
from scanfleet.frames import table_to_frames
from scanfleet.geometry import viewpoint_to_pose, world_to_camera
from scanfleet.metrics import Metric
from scanfleet.run.context import MapState, RunContext, ensure_maps, restore_maps, run_cached
from scanfleet.schema import make_table, table_metadata
from scanfleet.segment_metrics import gt_point_instances, instance_metrics, object_sizes
from scanfleet.stages.ingest import ingest
from scanfleet.stages.occupancy import update_occupancy
from scanfleet.stages.proposals import categories_from_instances_table, make_proposer, resolve_proposer
from scanfleet.stages.segment import SegmentState, point_instance_array, save_instance_topdown, segment_frames
from scanfleet.stages.tsdf import update_tsdf
from scanfleet.stages.vocabulary import load_vocabulary
from scanfleet.store import StageOutputs, sha256_bytes, table_to_parquet_bytes

log = logging.getLogger(__name__)

# The 3DGS modules (scanfleet.stages.gaussians) are imported inside the functions that use them: they import
# torch, which takes seconds, and a run without 3DGS (or a replay, the CLI's other commands) never needs it.


def ingest_stage(ctx: RunContext, iteration: int, viewpoints: pa.Table, first_frame_index: int) -> StageOutputs:
    """Render (or read) the requested views and store them as the frames table."""
    inputs = {"viewpoints": sha256_bytes(table_to_parquet_bytes(viewpoints)), "source": ctx.capture.identity(),
              "first_frame_index": str(first_frame_index)}

    def compute():
        table = ingest(ctx.capture.frames(iteration, viewpoints, first_frame_index), ctx.config.ingest)
        # downstream stages read the stored (PNG, millimetre) frames, so a resumed run sees the same data
        return {"viewpoints": viewpoints, "frames": table}, table_to_frames(table)

    return run_cached(ctx, iteration, "ingest", inputs, compute)


def update_tsdf_stage(ctx: RunContext, iteration: int, ingested: StageOutputs, maps: MapState, previous_key: str) -> StageOutputs:
    """Fuse the iteration's frames into the TSDF (ASH) and the occupancy grid; store a TSDF delta and the grid."""
    inputs = {"frames": ingested.hashes["frames"], "previous": previous_key}

    def compute():
        if maps.key != previous_key:
            restore_maps(ctx, maps, iteration - 1)
        frames = ingested.value if ingested.value is not None else table_to_frames(ingested.table("frames"))
        update_tsdf(maps.tsdf, frames)
        update_occupancy(maps.occupancy, frames)
        return {"tsdf_voxels": maps.tsdf.to_table(only_touched=True), "occupancy_cells": maps.occupancy.to_table()}, None

    out = run_cached(ctx, iteration, "update_tsdf", inputs, compute)
    if not out.cache_hit:
        maps.key = out.key
    return out


@dataclass
class SemanticState:
    """The segmentation state in memory, the key of the stage run it reflects, and the run's vocabulary/proposer."""

    state: SegmentState | None = None
    key: str = ""
    vocab: Any = None
    proposer: Any = None
    proposer_name: str = ""


def _scene_categories(ctx: RunContext) -> dict:
    return categories_from_instances_table(ctx.scene.instances_table()) if ctx.scene is not None else {}


def _proposer_name(ctx: RunContext) -> str:
    replay = ctx.config.capture.source == "replay"
    return resolve_proposer(ctx.config.segment, bool(_scene_categories(ctx)) and not replay, replay)


def segmentation_available(ctx: RunContext) -> bool:
    """The simulated detector needs the scene's instance ids (not on replays); the image proposers need an RGB frame only."""
    return _proposer_name(ctx) != "sim" or (ctx.scene is not None and ctx.config.capture.source != "replay")


def voxel_centres(points: np.ndarray, voxel: float) -> np.ndarray:
    """(N, 3) points -> (M, 3) float32 centres of the distinct voxels they fall in, sorted (deterministic)."""
    if not len(points):
        return np.zeros((0, 3), np.float32)
    cells = np.unique(np.floor(np.asarray(points) / voxel).astype(np.int64), axis=0)
    return ((cells + 0.5) * voxel).astype(np.float32)


def tsdf_surface_points(maps: MapState, voxel: float) -> np.ndarray:
    """Surface points S from the TSDF: its zero-crossings as voxel centres."""
    return voxel_centres(maps.tsdf.surface_points(), voxel)


def _ensure_semantics(ctx: RunContext, sem: SemanticState) -> None:
    if sem.vocab is None:
        sem.vocab = load_vocabulary()
        sem.proposer_name = _proposer_name(ctx)
        cfg = replace(ctx.config.segment, proposer=sem.proposer_name)
        sem.proposer = make_proposer(cfg, sem.vocab, _scene_categories(ctx) if sem.proposer_name == "sim" else None)


def segment_stage(ctx: RunContext, iteration: int, ingested: StageOutputs, fused: StageOutputs, maps: MapState, sem: SemanticState,
                  previous_key: str, gaussians: StageOutputs | None = None) -> StageOutputs:
    """Project each frame's 2D proposals onto S, match or start 3D instances, fuse, merge; objectness and O_rec.

    S is the 3DGS map's occupied voxels H_occ when the Gaussian stages run (`gaussians`), else the TSDF surface.
    """
    cfg = ctx.config.segment
    inputs = {"frames": ingested.hashes["frames"], "previous": previous_key,
              "surface": gaussians.hashes["occupied_voxels"] if gaussians is not None else fused.key}

    def compute():
        _ensure_semantics(ctx, sem)
        if sem.key != previous_key:
            if previous_key and iteration > 0:
                prev = ctx.store.outputs(iteration - 1, "segment")
                sem.state = SegmentState.from_tables(prev.table("segment_state_instances"), prev.table("segment_instance_voxels"),
                                                     prev.table("segment_keyframes") if "segment_keyframes" in prev.hashes else None)
            else:
                sem.state = None
        if gaussians is not None:
            voxels = gaussians.table("occupied_voxels")
            surface, source = np.stack([voxels[c].to_numpy() for c in ("x", "y", "z")], axis=1).astype(np.float32), "h_occ"
        else:
            ensure_maps(ctx, maps, iteration, fused.key)
            surface, source = tsdf_surface_points(maps, cfg.voxel_size), "tsdf"
        frames = ingested.value if ingested.value is not None else table_to_frames(ingested.table("frames"))
        sem.state, tables = segment_frames(sem.state, surface, frames, sem.proposer, sem.vocab, cfg, iteration, sem.proposer_name)
        tables["surface_points"] = make_table("surface_points", {"x": surface[:, 0], "y": surface[:, 1], "z": surface[:, 2]},
                                              {"source": source, "voxel_size": repr(cfg.voxel_size)})
        return tables, None

    out = run_cached(ctx, iteration, "segment", inputs, compute)
    if not out.cache_hit:
        sem.key = out.key
    return out


def segmentation_metrics(ctx: RunContext, last_iteration: int) -> list:
    """Instance recall/precision at IoU 0.5 (objects > 0.3 m) and label accuracy against the scene's ground truth;
    draws final/instances_topdown.png."""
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


# -- 3DGS: update_gaussians, prune ------------------------------------------------------------------


@dataclass
class GaussianState:
    """The global 3DGS map, its H_occ cache, the keyframe pool and the key of the stage run they reflect."""

    gmap: Any = None
    cache: Any = None
    keyframes: list = None  # every frame so far (the pool older keyframes are sampled from)
    key: str = ""
    frames_seen: int = 0
    frames_at_last_prune: int = 0

    def __post_init__(self) -> None:
        self.keyframes = [] if self.keyframes is None else self.keyframes


def gaussians_table(gmap) -> pa.Table:
    """A GaussianMap -> the `gaussians` table (raw parameters)."""
    a = gmap.to_numpy()
    cols = {"x": a["means"][:, 0], "y": a["means"][:, 1], "z": a["means"][:, 2]}
    cols.update({f"log_scale_{i}": a["log_scales"][:, i] for i in range(3)})
    cols.update({f"rot_{c}": a["quats"][:, i] for i, c in enumerate("wxyz")})
    cols["opacity_logit"] = a["opacity_logits"].reshape(-1)
    cols.update({f"f_dc_{i}": a["sh_dc"][:, i] for i in range(3)})
    cols["f_rest"] = pa.FixedSizeListArray.from_arrays(pa.array(a["sh_rest"].reshape(-1), pa.float32()), a["sh_rest"].shape[1]).cast(
        pa.list_(pa.float32())) if a["sh_rest"].shape[1] else [[] for _ in range(len(a["means"]))]
    return make_table("gaussians", cols, {"sh_degree": str(gmap.sh_degree)})


def gaussians_from_table(table: pa.Table):
    """The `gaussians` table -> a GaussianMap."""
    from scanfleet.stages.gaussians import GaussianMap

    sh_degree = int(table_metadata(table).get("sh_degree", 0))
    col = lambda *names: np.stack([table[n].to_numpy() for n in names], axis=1).astype(np.float32)  # noqa: E731
    n = table.num_rows
    rest = np.array(table["f_rest"].combine_chunks().flatten().to_numpy(), np.float32).reshape(n, -1) if n else np.zeros((0, 0), np.float32)
    return GaussianMap.from_numpy({"means": col("x", "y", "z"), "log_scales": col("log_scale_0", "log_scale_1", "log_scale_2"),
                                   "quats": col("rot_w", "rot_x", "rot_y", "rot_z"),
                                   "opacity_logits": table["opacity_logit"].to_numpy().astype(np.float32),
                                   "sh_dc": col("f_dc_0", "f_dc_1", "f_dc_2"), "sh_rest": rest}, sh_degree)


def occupied_voxels_table(cache) -> pa.Table:
    """H_occ -> the `occupied_voxels` table (means for readers, sums for an exact resume)."""
    ijk = cache.voxel_coordinates()
    s, u = cache.surface_points(), cache.uncertainty()
    return make_table("occupied_voxels", {
        "ix": ijk[:, 0].astype(np.int32), "iy": ijk[:, 1].astype(np.int32), "iz": ijk[:, 2].astype(np.int32),
        "x": s[:, 0], "y": s[:, 1], "z": s[:, 2], "uncertainty": u, "count": cache.count,
        "sum_x": cache.point_sum[:, 0], "sum_y": cache.point_sum[:, 1], "sum_z": cache.point_sum[:, 2], "loss_sum": cache.loss_sum},
        {"voxel_size": repr(cache.voxel_size)})


def occupied_voxels_from_table(table: pa.Table, voxel_size: float):
    """The `occupied_voxels` table -> H_occ, exactly."""
    from scanfleet.stages.gaussians.uncertainty import OccupiedVoxelCache, pack_voxel_keys

    cache = OccupiedVoxelCache(voxel_size)
    ijk = np.stack([table[c].to_numpy() for c in ("ix", "iy", "iz")], axis=1).astype(np.int64)
    keys = pack_voxel_keys(ijk)
    order = np.argsort(keys, kind="stable")
    cache.keys = keys[order]
    cache.point_sum = np.stack([table[c].to_numpy() for c in ("sum_x", "sum_y", "sum_z")], axis=1)[order]
    cache.loss_sum = table["loss_sum"].to_numpy()[order]
    cache.count = table["count"].to_numpy().astype(np.int64)[order]
    return cache


def _training_log_table(rows: list[dict]) -> pa.Table:
    from scanfleet.stages.gaussians.update import LOG_COLUMNS

    return make_table("training_log", {c: [r[c] for r in rows] for c in LOG_COLUMNS})


def _restore_gaussians(ctx: RunContext, gs: GaussianState, iteration: int, key: str, include_last_prune: bool = True) -> None:
    """Make gs the state after the Gaussian stages of `iteration` (key), from the store (without that
    iteration's prune when include_last_prune is False: the prune stage itself restores this way)."""
    gs.keyframes = []
    gs.frames_seen = 0
    gs.frames_at_last_prune = 0
    gs.gmap, gs.cache = None, None
    for it in range(iteration + 1):
        ingested = ctx.store.outputs(it, "ingest")
        gs.keyframes += table_to_frames(ingested.table("frames"))
        prune = ctx.store.outputs(it, "prune") if (include_last_prune or it < iteration) else None
        if prune is not None:
            gs.frames_at_last_prune = int(prune.table("prune_log")["frames_seen"][0].as_py())
    gs.frames_seen = len(gs.keyframes)
    if iteration >= 0:
        updated = ctx.store.outputs(iteration, "update_gaussians")
        pruned = ctx.store.outputs(iteration, "prune") if include_last_prune else None
        gs.gmap = gaussians_from_table((pruned or updated).table("gaussians"))
        gs.cache = occupied_voxels_from_table(updated.table("occupied_voxels"), ctx.config.uncertainty.voxel_size)
    gs.key = key


def update_gaussians_stage(ctx: RunContext, iteration: int, ingested: StageOutputs, gs: GaussianState, previous: StageOutputs | None,
                           previous_update: StageOutputs | None, fused: StageOutputs | None = None,
                           maps: MapState | None = None) -> StageOutputs:
    """Seed and optimise the global 3DGS map on the new frames (and older keyframes); cache the loss in H_occ.

    `previous` is the last stage that wrote the map (prune or update_gaussians), `previous_update` the last
    update_gaussians (H_occ); the cache key uses their content, so an unchanged map after a pruning pass
    that removed nothing new keeps the later updates. With prune.cadence 'frames' the update also prunes every
    prune.every_frames frames against this iteration's TSDF surface (`fused`, `maps`: update_tsdf's outputs and maps).
    """
    import torch

    from scanfleet.stages.gaussians.uncertainty import update_surface_uncertainty
    from scanfleet.stages.gaussians.update import update_gaussians, update_gaussians_pruning_every

    cfg = ctx.config
    pruning_inside = cfg.prune.cadence == "frames"
    if pruning_inside and (fused is None or maps is None):
        raise ValueError("update_gaussians with prune.cadence 'frames' needs this iteration's update_tsdf outputs and maps")
    previous_key = previous.key if previous is not None else ""
    inputs = {"frames": ingested.hashes["frames"],
              "gaussians": previous.hashes["gaussians"] if previous is not None else "",
              "occupied_voxels": previous_update.hashes["occupied_voxels"] if previous_update is not None else ""}
    if pruning_inside:
        inputs["tsdf"] = fused.key

    def compute():
        torch.set_num_threads(cfg.gaussians.threads)
        if gs.key != previous_key:
            _restore_gaussians(ctx, gs, iteration - 1, previous_key)
        frames = ingested.value if ingested.value is not None else table_to_frames(ingested.table("frames"))
        if pruning_inside:
            ensure_maps(ctx, maps, iteration, fused.key)
            gs.gmap, rows, _ = update_gaussians_pruning_every(gs.gmap, frames, gs.keyframes, cfg.gaussians,
                                                              maps.tsdf.surface_points(), cfg.prune, gs.frames_seen)
        else:
            gs.gmap, rows = update_gaussians(gs.gmap, frames, gs.keyframes, cfg.gaussians)
        gs.cache, _, _ = update_surface_uncertainty(gs.gmap, frames, gs.cache, cfg.uncertainty)
        gs.keyframes += list(frames)
        gs.frames_seen += len(frames)
        return {"gaussians": gaussians_table(gs.gmap), "occupied_voxels": occupied_voxels_table(gs.cache),
                "training_log": _training_log_table(rows)}, None

    out = run_cached(ctx, iteration, "update_gaussians", inputs, compute)
    if not out.cache_hit:
        gs.key = out.key
    return out


def prune_due(gs_frames_seen: int, frames_at_last_prune: int, every: int) -> bool:
    """The paper prunes every 30 frames: due once that many frames arrived since the last pass."""
    return gs_frames_seen - frames_at_last_prune >= every


def prune_stage(ctx: RunContext, iteration: int, updated: StageOutputs, fused: StageOutputs, maps: MapState, gs: GaussianState,
                frames_seen: int) -> StageOutputs:
    """ASH-guided pruning: TSDF surface points into a KD-tree, Gaussians farther than 0.05 m from it removed."""
    from scanfleet.stages.gaussians.prune import prune_far_from_surface

    cfg = ctx.config
    inputs = {"gaussians": updated.hashes["gaussians"], "tsdf": fused.key, "frames_seen": str(frames_seen)}

    def compute():
        ensure_maps(ctx, maps, iteration, fused.key)
        if gs.key != updated.key:
            _restore_gaussians(ctx, gs, iteration, updated.key, include_last_prune=False)
        surface = maps.tsdf.surface_points()
        before = len(gs.gmap)
        gs.gmap, n_pruned = prune_far_from_surface(gs.gmap, surface, cfg.prune)
        table = make_table("prune_log", {"frames_seen": [frames_seen], "surface_points": [len(surface)], "n_before": [before],
                                         "n_pruned": [n_pruned], "n_after": [len(gs.gmap)]})
        return {"gaussians": gaussians_table(gs.gmap), "prune_log": table}, None

    out = run_cached(ctx, iteration, "prune", inputs, compute)
    if not out.cache_hit:
        gs.key = out.key
    gs.frames_at_last_prune = frames_seen
    return out


def held_out_truth(scene, config, renderer=None) -> tuple[np.ndarray, list[np.ndarray]]:
    """The run's held-out test views (n, 5) and the simulator's RGB images of them ((H, W, 3) float in [0, 1])."""
    from scanfleet.datasets.renderer import Renderer

    views = config_held_out_views(scene, config)
    renderer = renderer or Renderer(scene)
    intr = config.sensor.intrinsics()
    truths = [renderer.render(viewpoint_to_pose(*vp), intr, max_range=config.sensor.max_range,
                              min_range=config.sensor.min_range).rgb.astype(np.float32) / 255 for vp in views]
    return views, truths


def render_quality(gmap, views: np.ndarray, truths: list[np.ndarray], config) -> tuple[list[float], list[float], list]:
    """PSNR (dB) and SSIM of the map rendered at each view (n, 5) against its truth image; also the (rendered, truth) pairs."""
    import torch

    from scanfleet.stages.gaussians.quality import psnr, ssim

    intr = config.sensor.intrinsics()
    psnrs, ssims, pairs = [], [], []
    torch.set_num_threads(config.gaussians.threads)
    for vp, truth in zip(views, truths):
        with torch.no_grad():
            rgb, _, _, _ = gmap.render(torch.as_tensor(world_to_camera(viewpoint_to_pose(*vp)), dtype=torch.float32),
                                       torch.as_tensor(intr.matrix, dtype=torch.float32), intr.width, intr.height,
                                       backend=config.gaussians.backend, near=config.gaussians.near, far=config.gaussians.far)
        image = rgb.clamp(0, 1).cpu().numpy()
        psnrs.append(psnr(image, truth))
        ssims.append(ssim(image, truth))
        pairs.append((image, truth))
    return psnrs, ssims, pairs


def save_view_pairs(pairs: list, folder, limit: int = 4) -> None:
    """Write rendered | ground-truth PNGs of the first few test views."""
    from PIL import Image

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for i, (image, truth) in enumerate(pairs[:limit]):
        both = np.concatenate([image, truth], axis=1)
        Image.fromarray((np.clip(both, 0, 1) * 255).round().astype(np.uint8)).save(folder / f"test_view_{i:02d}.png")
