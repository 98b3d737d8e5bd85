"""One run: iterations of cached stages over a frame source, map state carried between iterations.

This module wires stage functions to the run store; it knows nothing of Prefect. A flow passes an
executor whose `submit(name, fn, *args)` runs a stage as a Prefect task (so independent stages
run concurrently); tests and scripts use the inline executor.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import logging
import platform
import time
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any, Callable, Protocol

import numpy as np
import pyarrow as pa

from scanfleet import __version__
from scanfleet.config import RunConfig, config_from_dict
from scanfleet.errors import InputError, StoreError
from scanfleet.frames import frames_to_table, table_to_frames
from scanfleet.stages import ingest as ingest_module
from scanfleet.stages import occupancy as occupancy_module
from scanfleet.stages import tsdf as tsdf_module
from scanfleet.stages.ingest import ingest
from scanfleet.stages.occupancy import OccupancyGrid, update_occupancy
from scanfleet.stages.tsdf import TsdfMap, mesh_to_tables, update_tsdf
from scanfleet.perception import (GaussianState, SemanticState, prune_due, prune_stage, segment_stage, segmentation_available,
                                  update_gaussians_stage)
from scanfleet.planning import (PlannerState, budget_views, cluster_stage, generate_tasks_stage, plan_paths_stage,
                                planning_time_rows, robot_states, robots_table)
from scanfleet.store import RunStore, StageOutputs, code_version, run_stage, sha256_bytes, table_to_parquet_bytes

log = logging.getLogger(__name__)

DEPENDENCIES = ("numpy", "scipy", "pyarrow", "open3d-cpu", "open3d", "torch", "prefect", "rosbags", "pycolmap", "ortools")


class Executor(Protocol):
    """Runs a stage call, possibly concurrently; the result object has `.result()`."""

    def submit(self, name: str, fn: Callable, *args: Any) -> Any: ...


class _Done:
    def __init__(self, value: Any):
        self._value = value

    def result(self) -> Any:
        return self._value


class InlineExecutor:
    """Runs each stage immediately in the calling thread."""

    def submit(self, name: str, fn: Callable, *args: Any) -> _Done:
        return _Done(fn(*args))


def _versions() -> dict[str, str]:
    versions = {"python": platform.python_version(), "scanfleet": __version__}
    for name in DEPENDENCIES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
    return versions


def default_run_id(config: RunConfig) -> str:
    """A run id that is the same for the same config: <scene>-<preset>-r<robots>-s<seed>-<config hash>."""
    digest = hashlib.sha256(json.dumps(config.to_dict(), sort_keys=True).encode()).hexdigest()[:8]
    scene = Path(config.scene).stem if ("/" in config.scene or "." in config.scene) else config.scene
    return f"{scene}-{config.preset}-r{config.robots}-s{config.seed}-{digest}"


@dataclass
class MapState:
    """The maps in memory and the cache key of the update that produced them ('' = empty maps)."""

    tsdf: TsdfMap
    occupancy: OccupancyGrid
    key: str = ""


@dataclass
class RunContext:
    """Everything a run's stages share: config, store, capture (frame source, bounds, ground-truth scene or None)."""

    config: RunConfig
    store: RunStore
    capture: Any
    timings: list[dict[str, Any]] = field(default_factory=list)
    outputs: dict[str, StageOutputs] = field(default_factory=dict)  # this iteration's stage outputs, for an observer

    @property
    def scene(self):
        return self.capture.scene

    @property
    def floor_z(self) -> float:
        """World z of the floor: the scene's, else the configured one (replays without ground truth)."""
        return float(self.scene.floor_z) if self.scene is not None else float(self.config.esdf.floor_z)


@dataclass
class RunSummary:
    """What a finished run reports."""

    run_id: str
    run_dir: Path
    iterations: int
    views: int
    wall_s: float
    metrics: dict[str, float]
    stages_recomputed: int
    stages_cached: int


# -- stage wrappers: plain stage functions + the store --------------------------------------------


def ingest_stage(ctx: RunContext, iteration: int, viewpoints: pa.Table, first_frame_index: int) -> StageOutputs:
    """Render (or read) the requested views and store them as the frames table."""
    inputs = {"viewpoints": sha256_bytes(table_to_parquet_bytes(viewpoints)), "source": ctx.capture.identity(),
              "first_frame_index": str(first_frame_index)}

    def compute():
        table = ingest(ctx.capture.frames(iteration, viewpoints, first_frame_index), ctx.config.ingest)
        # downstream stages read the stored (PNG, millimetre) frames, so a resumed run sees the same data
        return {"viewpoints": viewpoints, "frames": table}, table_to_frames(table)

    return _timed(ctx, iteration, "ingest", lambda: run_stage(
        ctx.store, iteration, "ingest", ctx.config.section_json("ingest"),
        code_version(ingest_module, frames_to_table), inputs, compute))


def update_tsdf_stage(ctx: RunContext, iteration: int, ingested: StageOutputs, maps: MapState, previous_key: str) -> StageOutputs:
    """Fuse the iteration's frames into the TSDF (ASH) and the occupancy grid; store a TSDF delta and the grid."""
    cfg = ctx.config
    inputs = {"frames": ingested.hashes["frames"], "previous": previous_key}
    config_json = json.dumps({"tsdf": cfg.section_json("tsdf"), "occupancy": cfg.section_json("occupancy")}, sort_keys=True)

    def compute():
        if maps.key != previous_key:
            _restore_maps(ctx, maps, iteration - 1)
        frames = ingested.value if ingested.value is not None else table_to_frames(ingested.table("frames"))
        update_tsdf(maps.tsdf, frames)
        update_occupancy(maps.occupancy, frames)
        return {"tsdf_voxels": maps.tsdf.to_table(only_touched=True), "occupancy_cells": maps.occupancy.to_table()}, None

    out = _timed(ctx, iteration, "update_tsdf", lambda: run_stage(
        ctx.store, iteration, "update_tsdf", config_json, code_version(tsdf_module, occupancy_module), inputs, compute))
    if not out.cache_hit:
        maps.key = out.key
    return out


def _timed(ctx: RunContext, iteration: int, stage: str, fn: Callable[[], StageOutputs]) -> StageOutputs:
    start = time.perf_counter()
    out = fn()
    if ctx.config.limits.max_rss_mb:
        from scanfleet.limits import memory_guard

        memory_guard(ctx.config.limits.max_rss_mb, what=f"after iteration {iteration} {stage}")
    ctx.timings.append({"iteration": iteration, "stage": stage, "wall_s": time.perf_counter() - start, "cache_hit": out.cache_hit})
    ctx.outputs[stage] = out
    log.info("iter %d %-12s %s %.2fs", iteration, stage, "cached " if out.cache_hit else "computed", time.perf_counter() - start)
    return out


def ensure_maps(ctx: RunContext, maps: MapState, iteration: int, key: str) -> None:
    """Make the in-memory maps those after update_tsdf of `iteration` (cache key `key`), from the store if needed."""
    if maps.key != key:
        _restore_maps(ctx, maps, iteration)


def new_maps(ctx: RunContext) -> MapState:
    """Empty maps sized from the capture's bounds (the scene's box, or the recording's extent)."""
    lo, hi = ctx.capture.bounds
    return MapState(TsdfMap(ctx.config.tsdf, max_map_bytes=_map_cap(ctx)), OccupancyGrid.for_bounds(lo, hi, ctx.config.occupancy))


def _map_cap(ctx: RunContext) -> int | None:
    return int(ctx.config.limits.max_map_mb * 2**20) or None


def _restore_maps(ctx: RunContext, maps: MapState, last_iteration: int) -> None:
    """Rebuild the in-memory maps from the stored snapshots of iterations 0..last_iteration."""
    fresh = new_maps(ctx)
    deltas = []
    for it in range(last_iteration + 1):
        out = ctx.store.outputs(it, "update_tsdf")
        if out is None:
            raise StoreError(f"cannot restore the maps: iteration {it} has no completed update_tsdf; resume the run")
        deltas.append(out.table("tsdf_voxels"))
    maps.tsdf = TsdfMap.from_tables(deltas, ctx.config.tsdf, max_map_bytes=_map_cap(ctx)) if deltas else fresh.tsdf
    if last_iteration >= 0:
        last = ctx.store.outputs(last_iteration, "update_tsdf")
        maps.occupancy = OccupancyGrid.from_table(last.table("occupancy_cells"), ctx.config.occupancy)
        maps.key = last.key
    else:
        maps.occupancy, maps.key = fresh.occupancy, ""
    log.info("restored the maps from %d stored iterations", last_iteration + 1)


# -- the run --------------------------------------------------------------------------------------


def open_run(config: RunConfig, out_dir: str | Path, run_id: str | None = None, resume: bool = False) -> RunStore:
    """Create the run folder and manifest, or reopen it for resuming (discarding incomplete stages)."""
    run_id = run_id or default_run_id(config)
    store = RunStore(out_dir, run_id)
    if store.exists():
        manifest = store.read_manifest()
        if manifest.get("config") != config.to_dict() and not resume:
            raise StoreError(f"run {run_id} already exists with another config; pass --resume {run_id} to continue it "
                             f"or choose another --run-id")
        removed = store.discard_incomplete()
        if removed:
            log.warning("discarded %d incomplete stage outputs of run %s; they will be recomputed", len(removed), run_id)
        problems = store.verify()
        for problem in problems:
            log.warning("%s; recomputing that stage", problem)
            stage_dir = Path(problem.split(" ")[0]).parent
            store.invalidate(int(stage_dir.parent.name[5:]), stage_dir.name)
        store.update_manifest(status="running", resumed_at=_now())
    else:
        if resume:
            raise StoreError(f"cannot resume {run_id}: no run at {store.run_dir}")
        store.write_manifest({"run_id": run_id, "created_at": _now(), "status": "running", "seed": config.seed,
                              "config": config.to_dict(), "versions": _versions()})
    return store


def resume_config(out_dir: str | Path, run_id: str) -> RunConfig:
    """The config saved in a run's manifest."""
    return config_from_dict(RunStore(out_dir, run_id).read_manifest()["config"])


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat()


def scripted_capture(config: RunConfig):
    """The simulator capture of a run: a sweep of the scene's rooms or a trajectory file, batched per iteration."""
    from scanfleet.captures import ScriptedCapture
    from scanfleet.datasets.scenes import load_scene
    from scanfleet.datasets.simulator import SimulatorSource, sweep_trajectory
    from scanfleet.datasets.trajectory import load_trajectory

    cap = config.capture
    trajectory = load_trajectory(cap.trajectory, n_robots=config.robots) if cap.source == "trajectory" else None
    scene = load_scene(config.scene, seed=config.seed, mesh_options=config.scene_import)
    if trajectory is None:
        trajectory = sweep_trajectory(scene, config.robots, cap, config.robot)
    if len(trajectory) == 0:
        raise InputError("the capture has no views")
    batches = trajectory.iteration_batches(cap.views_per_iteration, cap.view_budget)
    return ScriptedCapture(SimulatorSource(scene, config.sensor, config.seed), batches, scene.bounds, scene)


def planner_capture(config: RunConfig):
    """The autonomous capture: robots start at the scene's start poses (validated) and follow the planner."""
    from scanfleet.captures import PlannerCapture
    from scanfleet.datasets.scenes import load_scene
    from scanfleet.datasets.simulator import SimulatorSource
    from scanfleet.metrics import FreeSpaceOracle
    from scanfleet.stages.robots import start_viewpoints, validate_start_poses

    scene = load_scene(config.scene, seed=config.seed, mesh_options=config.scene_import)
    starts = start_viewpoints(scene.start_poses(config.robots, config.robot.footprint_radius), config.robot, scene.floor_z)
    lo, hi = scene.bounds
    validate_start_poses(starts, lo, hi, config.robot, FreeSpaceOracle(scene).is_free, scene.floor_z)
    return PlannerCapture(SimulatorSource(scene, config.sensor, config.seed), scene, starts, config.capture.initial_spin_views)


def build_capture(config: RunConfig):
    """The capture a config describes: the planner (autonomous), the simulator (sweep or trajectory) or a replay."""
    if config.capture.source == "planner":
        return planner_capture(config)
    if config.capture.source != "replay":
        return scripted_capture(config)
    from scanfleet.captures import bag_replay_capture
    from scanfleet.datasets.scenes import load_scene

    rp = config.replay
    if not rp.paths:
        raise InputError("capture.source='replay' needs replay.paths (scanfleet replay PATH ...)")
    scene = load_scene(config.scene, seed=config.seed, mesh_options=config.scene_import) if config.scene else None
    capture, _, _ = bag_replay_capture(list(rp.paths), rp.frames_per_iteration or None, rp.iteration_seconds or None,
                                       rp.robots_from_namespaces, scene, rp.bag_config(), rp.estimate_start_transforms,
                                       (rp.icp_min_fitness, rp.icp_max_rmse_m, rp.icp_min_overlap), rp.image_width_limit,
                                       (rp.keyframe_translation_m, rp.keyframe_rotation_deg), rp.background_read)
    return capture


def run_reconstruction(config: RunConfig, out_dir: str | Path = "runs", run_id: str | None = None, resume: bool = False,
                       executor: Executor | None = None, progress: bool = True, capture=None, observer=None) -> RunSummary:
    """Run (or resume) a whole reconstruction: every iteration's stages, then the final mesh and metrics.

    `capture` defaults to the simulator capture the config describes; a replay passes its own. An `observer`
    (for example `scanfleet.viewer.RerunViewer`) gets `on_iteration(iteration, stage outputs, config)` after each iteration.
    """
    from tqdm.auto import tqdm
    from tqdm.contrib.logging import logging_redirect_tqdm

    executor = executor or InlineExecutor()
    start = time.perf_counter()
    config.validate()
    capture = capture or build_capture(config)
    store = open_run(config, out_dir, run_id, resume)
    ctx = RunContext(config, store, capture)
    if hasattr(capture, "record"):  # a replay: the start transforms chosen, in the manifest and a picture
        capture.record(store)
    if ctx.scene is not None:
        _write_scene_tables(ctx)
    maps = new_maps(ctx)
    planner = PlannerState()
    semantics = SemanticState()
    segmenting = segmentation_available(ctx)
    if not segmenting:
        log.info("no segmentation: the simulated detector needs a scene and segment.proposer='clip' needs weights")
    previous_segment_key = ""
    gaussians_on = config.gaussians.enabled
    gaussian_state = GaussianState()
    previous_gaussians, previous_update, frames_at_last_prune = None, None, 0
    plan = config.capture.source in ("planner", "replay")
    autonomous = config.capture.source == "planner"
    robots = _initial_robots(ctx) if plan else None
    previous_key, previous_gen_key, previous_tours = "", "", None
    frame_index = 0
    iteration = 0
    stop_reason = "capture finished"
    bar = tqdm(desc=f"run {store.run_id}", unit="iter", disable=not progress)
    with logging_redirect_tqdm():
        while (viewpoints := capture.views(iteration)) is not None and viewpoints.num_rows:
            iter_start = len(ctx.timings)
            ingested = executor.submit("ingest", ingest_stage, ctx, iteration, viewpoints, frame_index).result()
            fusing = executor.submit("update_tsdf", update_tsdf_stage, ctx, iteration, ingested, maps, previous_key)
            training = (executor.submit("update_gaussians", update_gaussians_stage, ctx, iteration, ingested, gaussian_state,
                                        previous_gaussians, previous_update) if gaussians_on else None)  # beside update_tsdf
            fused = fusing.result()
            previous_key = fused.key
            frame_index += viewpoints.num_rows
            updated = training.result() if training is not None else None
            if updated is not None:
                previous_gaussians = previous_update = updated
                if prune_due(frame_index, frames_at_last_prune, config.prune.every_frames):
                    pruned = executor.submit("prune", prune_stage, ctx, iteration, updated, fused, maps, gaussian_state,
                                             frame_index).result()
                    previous_gaussians, frames_at_last_prune = pruned, frame_index
            if segmenting:
                segmented = executor.submit("segment", segment_stage, ctx, iteration, ingested, fused, maps, semantics,
                                            previous_segment_key, updated).result()
                previous_segment_key = segmented.key
            if plan:
                if not autonomous:  # a replay plans from where the robots really are
                    robots = _recorded_robots(robots, viewpoints)
                generated = executor.submit("generate_tasks", generate_tasks_stage, ctx, iteration, fused, maps, planner,
                                            robots, previous_tours, previous_gen_key, updated,
                                            segmented if segmenting else None).result()
                previous_gen_key = generated.key
                clustered = executor.submit("cluster", cluster_stage, ctx, iteration, generated, fused, maps, planner, robots).result()
                planned = executor.submit("plan_paths", plan_paths_stage, ctx, iteration, generated, clustered, fused, maps,
                                          planner, robots).result()
                ctx.timings.extend(planning_time_rows(iteration, [generated, clustered, planned]))
                previous_tours = planned.table("tours")
                if autonomous:
                    robots = planned.table("robots")
                    remaining = config.capture.view_budget - frame_index
                    next_views = budget_views(planned.table("next_views"), remaining)
                    if generated.table("tasks").num_rows == 0:
                        stop_reason = "no task left: exploration complete"
                    elif remaining <= 0:
                        stop_reason = f"view budget of {config.capture.view_budget} views spent"
                    elif next_views.num_rows == 0:
                        stop_reason = "the planner found no reachable task"
                    else:
                        capture.set_views(iteration + 1, next_views)
            store.write_timings(iteration, ctx.timings[iter_start:])
            if observer is not None:
                observer.on_iteration(iteration, dict(ctx.outputs), config)
            ctx.outputs.clear()
            store.update_manifest(iterations_done=iteration + 1, views_done=frame_index)
            iteration += 1
            bar.update(1)
    bar.close()
    store.drop_iterations_from(iteration)
    if maps.key != previous_key:
        _restore_maps(ctx, maps, iteration - 1)
    log.info("run %s stopped: %s", store.run_id, stop_reason)
    metrics = finalize_run(ctx, maps, frame_index, iteration)
    store.update_manifest(status="complete", finished_at=_now(), metrics=metrics, stop_reason=stop_reason)
    stage_rows = [t for t in ctx.timings if not t["stage"].startswith("T_")]  # T_task etc. are planning times
    recomputed = sum(not t["cache_hit"] for t in stage_rows)
    summary = RunSummary(store.run_id, store.run_dir, iteration, frame_index, time.perf_counter() - start,
                         metrics, recomputed, len(stage_rows) - recomputed)
    log.info("run %s: %d iterations, %d views, %.1fs; %d stages computed, %d from the cache", summary.run_id,
             summary.iterations, summary.views, summary.wall_s, summary.stages_recomputed, summary.stages_cached)
    return summary


def _initial_robots(ctx: RunContext) -> pa.Table:
    """Robot states before the first iteration: the start viewpoints, or the first recorded pose of each robot."""
    from scanfleet.geometry import pose_to_viewpoint

    capture = ctx.capture
    spin = None
    if hasattr(capture, "start_viewpoints"):
        starts, spin = capture.start_viewpoints, capture.views(0)
    else:
        first: dict[int, np.ndarray] = {}
        for group in capture.groups:
            for f in group:
                first.setdefault(f.robot, pose_to_viewpoint(f.pose))
        starts = np.stack([first[r] for r in sorted(first)])
    n = len(starts)
    robots = robots_table(starts, np.zeros(n), np.zeros(n))
    if spin is not None and spin.num_rows:
        # the planner starts where the start spin ended: its last yaw, its clock (views stay in time order)
        robots = _recorded_robots(robots, spin)
    return robots


def _recorded_robots(robots: pa.Table, views: pa.Table) -> pa.Table:
    """Robot states after a replayed iteration: each robot's last recorded view (odometry accumulated)."""
    states = robot_states(robots)
    time_s = robots["time_s"].to_numpy().copy()
    length = robots["path_length_m"].to_numpy().copy()
    for r, x, y, z, yaw, pitch, t in zip(*(views[c].to_numpy() for c in ("robot", "x", "y", "z", "yaw", "pitch", "time_ns"))):
        if r < len(states):
            length[r] += float(np.hypot(x - states[r, 0], y - states[r, 1]))
            states[r] = (x, y, z, yaw, pitch)
            time_s[r] = t * 1e-9
    return robots_table(states, time_s, length)


def _write_scene_tables(ctx: RunContext) -> None:
    from scanfleet.store import atomic_write_bytes

    path = ctx.store.run_dir / "scene" / "instances.parquet"
    if not path.is_file():
        atomic_write_bytes(path, table_to_parquet_bytes(ctx.scene.instances_table()))


def finalize_run(ctx: RunContext, maps: MapState, views: int, iterations: int) -> dict[str, float]:
    """Extract the TSDF mesh, compute the metrics (geometry against the ground truth, coverage, planning), draw the maps."""
    import open3d as o3d

    from scanfleet.metrics import Metric, geometry_metrics, metrics_dict, metrics_table, sample_mesh_points
    from scanfleet.plots import save_occupancy_topdown, save_run_topdown

    cfg = ctx.config
    mesh = maps.tsdf.extract_mesh()
    vertices, triangles = mesh_to_tables(mesh)
    ctx.store.write_final_table("mesh_vertices", vertices)
    ctx.store.write_final_table("mesh_triangles", triangles)
    ctx.store.final_dir.mkdir(parents=True, exist_ok=True)
    o3d.io.write_triangle_mesh(str(ctx.store.final_dir / "tsdf_mesh.ply"), mesh)
    ctx.store.write_final_table("occupancy_cells", maps.occupancy.to_table())
    metrics = []
    if ctx.scene is not None:  # a replay without a ground-truth scene has no geometry metrics
        rec_points = sample_mesh_points(mesh, cfg.metrics.n_samples, cfg.seed)
        gt_points = ctx.scene.sample_surface_points(cfg.metrics.n_samples, seed=cfg.seed)
        metrics += geometry_metrics(rec_points, gt_points, cfg.metrics.recall_threshold)
    counts = maps.occupancy.counts()
    metrics += [
        Metric("views", views, "count", "views captured over all robots"),
        Metric("iterations", iterations, "count", "iterations of the loop"),
        Metric("tsdf_mesh_triangles", len(mesh.triangles), "count", "triangles of the TSDF mesh"),
        Metric("occupancy_free_cells", counts["free"], "count", "free cells of the occupancy grid"),
        Metric("occupancy_occupied_cells", counts["occupied"], "count", "occupied cells of the occupancy grid"),
    ]
    metrics += _planning_metrics(ctx, iterations)
    if iterations:
        from scanfleet.perception import segmentation_metrics

        metrics += segmentation_metrics(ctx, iterations - 1)
        metrics += _gaussian_products(ctx, iterations - 1)
    if ctx.scene is not None and cfg.capture.source in ("planner", "sweep", "trajectory"):
        metrics += _coverage_over_time(ctx, iterations)
    table = metrics_table(metrics)
    ctx.store.write_final_table("metrics", table)
    save_occupancy_topdown(maps.occupancy, ctx.store.final_dir / "occupancy_topdown.png", camera_height=cfg.robot.camera_height)
    save_run_topdown(ctx.store, iterations, maps.occupancy, ctx.store.final_dir / "topdown.png",
                     floor_z=ctx.floor_z, camera_height=cfg.robot.camera_height, title=f"{ctx.store.run_id}")
    return metrics_dict(table)


def _gaussian_products(ctx: RunContext, last_iteration: int) -> list:
    """The final 3DGS map as a standard PLY, its novel-view PSNR/SSIM and a few rendered test views."""
    from scanfleet.perception import gaussians_from_table, novel_view_metrics, save_view_pairs
    from scanfleet.stages.gaussians.ply import write_gaussian_ply

    last = ctx.store.outputs(last_iteration, "prune") or ctx.store.outputs(last_iteration, "update_gaussians")
    if last is None:
        return []
    gmap = gaussians_from_table(last.table("gaussians"))
    write_gaussian_ply(ctx.store.final_dir / "gaussians.ply", gmap)
    if ctx.scene is None or not hasattr(ctx.capture, "source") or not hasattr(ctx.capture.source, "renderer"):
        return []
    metrics, pairs = novel_view_metrics(ctx, gmap)
    save_view_pairs(pairs, ctx.store.final_dir / "test_views")
    return metrics


def _planning_metrics(ctx: RunContext, iterations: int) -> list:
    """T_GP (total planning time) and path lengths per robot and in total, from the stored planner outputs."""
    from scanfleet.metrics import Metric

    t_gp, found, last_robots = 0.0, False, None
    for it in range(iterations):
        for stage in ("generate_tasks", "cluster", "plan_paths"):
            out = ctx.store.outputs(it, stage)
            if out is None:
                continue
            found = True
            times = out.table("planning_times").to_pydict()
            t_gp += sum(sec for name, sec in zip(times["name"], times["seconds"]) if name in ("T_task", "T_colla", "T_sr"))
            if stage == "plan_paths":
                last_robots = out.table("robots")
    if not found:
        return []
    metrics = [Metric("T_GP_s", t_gp, "s", "total planning time: T_task + T_colla + T_sr over all iterations")]
    if last_robots is not None and ctx.config.capture.source == "planner":
        lengths = last_robots["path_length_m"].to_numpy()
        metrics.append(Metric("path_length_m", float(lengths.sum()), "m", "path length of all robots (P.L.)"))
        metrics += [Metric(f"path_length_robot{r}_m", float(v), "m", f"path length of robot {r}") for r, v in enumerate(lengths)]
    return metrics


def _coverage_over_time(ctx: RunContext, iterations: int) -> list:
    """Coverage of the reachable free space after each iteration (final/coverage.parquet) and at the end."""
    from scanfleet.metrics import Metric, coverage, reachable_free_space

    starts = getattr(ctx.capture, "start_viewpoints", None)
    if starts is None:
        first = ctx.store.outputs(0, "ingest")
        views = first.table("viewpoints")
        starts = np.stack([views[c].to_numpy() for c in ("x", "y", "z", "yaw", "pitch")], axis=1)
    reachable = None
    rows = {"iteration": [], "views": [], "coverage": []}
    views_so_far = 0
    for it in range(iterations):
        fused = ctx.store.outputs(it, "update_tsdf")
        grid = OccupancyGrid.from_table(fused.table("occupancy_cells"), ctx.config.occupancy)
        if reachable is None:
            reachable = reachable_free_space(ctx.scene, grid, starts, ctx.config.robot.camera_height)
        views_so_far += ctx.store.outputs(it, "ingest").table("viewpoints").num_rows
        rows["iteration"].append(it)
        rows["views"].append(views_so_far)
        rows["coverage"].append(coverage(grid, reachable))
    ctx.store.write_final_table("coverage", pa.table({"iteration": pa.array(rows["iteration"], pa.int32()),
                                                      "views": pa.array(rows["views"], pa.int32()),
                                                      "coverage": pa.array(rows["coverage"], pa.float64())}))
    return [Metric("coverage", rows["coverage"][-1] if rows["coverage"] else float("nan"), "ratio",
                   "share of the reachable free space (camera band) observed at the end")]
