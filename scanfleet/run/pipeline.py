"""One run: iterations of the declared stages (`scanfleet.run.dag.STAGES`) over a capture, state carried between them.

This module wires stage functions to the run store; it knows nothing of Prefect. A flow passes an
executor whose `submit(name, fn, *args)` runs a stage as a Prefect task (so independent stages
run concurrently: update_tsdf beside update_gaussians); tests and scripts use the inline executor.
Each iteration walks the declared stages in order; a stage whose condition does not hold this
iteration (3DGS off, no prune due, no segmentation, no planning) is skipped.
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
import open3d as o3d
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm.contrib.logging import logging_redirect_tqdm

from scanfleet import __version__
from scanfleet.activity import activity_metrics, robot_activity, save_activity_plot, stored_activity_inputs
from scanfleet.config import RunConfig, run_id_dict
from scanfleet.configure import stored_config
from scanfleet.errors import StoreError
from scanfleet.geometry import pose_to_viewpoint
from scanfleet.determinism import deterministic
from scanfleet.evaluation.geometry import geometry_against_scene
from scanfleet.evaluation.views import novel_view_metrics as held_out_metrics
from scanfleet.metrics import Metric, coverage, metrics_dict, metrics_table, reachable_free_space
from scanfleet.plots import save_occupancy_topdown, save_run_topdown
from scanfleet.run.captures import build_capture
from scanfleet.run.context import MapState, RunContext, new_maps, restore_maps
from scanfleet.run.control import STOP, RunProgress, RunStopped, stop_on_signals
from scanfleet.run.dag import STAGES
from scanfleet.run.perception import (GaussianState, SemanticState, gaussians_from_table, ingest_stage,
                                      prune_due, prune_stage, save_view_pairs, segment_stage, segmentation_available,
                                      segmentation_metrics, update_gaussians_stage, update_tsdf_stage)
from scanfleet.run.planning import (PLANNER_STAGES, PlannerState, assign_modes_stage, budget_views, cluster_stage,
                                    generate_tasks_stage, plan_paths_stage, planning_time_rows, repeats_taken_views,
                                    robot_states, robots_table, viewpoint_array)
from scanfleet.run.refinement import last_gaussians, refine_gaussians_stage
from scanfleet.stages.occupancy import OccupancyGrid
from scanfleet.stages.tsdf import mesh_to_tables
from scanfleet.store import RunStore, StageOutputs, atomic_write_bytes, table_to_parquet_bytes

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


def scene_label(scene: str) -> str:
    """A scene as a file or folder name: a built-in name as it is, a mesh path by its stem ('meshes/office.ply' ->
    'office'), as the loaded scene is named."""
    return Path(scene).stem if ("/" in scene or "." in scene) else scene


def default_run_id(config: RunConfig) -> str:
    """A run id that is the same for the same config: <scene>-<preset>-r<robots>-s<seed>-<config hash>."""
    digest = hashlib.sha256(json.dumps(run_id_dict(config), sort_keys=True).encode()).hexdigest()[:8]
    return f"{scene_label(config.scene)}-{config.preset}-r{config.robots}-s{config.seed}-{digest}"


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
    return stored_config(RunStore(out_dir, run_id).read_manifest()["config"])


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat()


@dataclass
class _RunState:
    """What a run carries from one iteration to the next, besides the maps and the stores' keys of them."""

    maps: MapState
    planner: PlannerState = field(default_factory=PlannerState)
    semantics: SemanticState = field(default_factory=SemanticState)
    gaussians: GaussianState = field(default_factory=GaussianState)
    segmenting: bool = False
    planning: bool = False
    autonomous: bool = False
    robots: pa.Table | None = None
    frame_index: int = 0
    tsdf_key: str = ""
    segment_key: str = ""
    generate_key: str = ""
    previous_tours: pa.Table | None = None
    previous_gaussians: StageOutputs | None = None
    previous_update: StageOutputs | None = None
    frames_at_last_prune: int = 0
    taken_views: np.ndarray = field(default_factory=lambda: np.zeros((0, 5)))
    """Every view taken so far, (n, 5) x, y, z, yaw, pitch: what the stall check compares the planned views with."""
    stalled_iterations: int = 0
    stop_reason: str = ""
    progress: RunProgress | None = None


class _Iteration:
    """One iteration's walk over the declared stages: each method is the stage of that name, skipped when its
    condition does not hold; outputs are futures of the executor, resolved when a later stage needs them."""

    def __init__(self, ctx: RunContext, executor: Executor, state: _RunState, iteration: int, viewpoints: pa.Table):
        self.ctx, self.executor, self.state, self.iteration, self.viewpoints = ctx, executor, state, iteration, viewpoints
        self._pending: dict[str, Any] = {}
        self._done: dict[str, StageOutputs | None] = {}

    def walk(self) -> None:
        """Run every declared stage of the iteration in order, then settle the outputs still running; a stop asked
        for (SIGTERM, Ctrl-C) is honoured at each stage boundary, once the stages running have finished."""
        for spec in STAGES:
            STOP.check(self.ctx.store.run_id, f"before {spec.name} of iteration {self.iteration}", self.settle)
            getattr(self, spec.name)()
        self.settle()

    def settle(self) -> None:
        """Wait for the stages still running."""
        for name in list(self._pending):
            self.get(name)

    def submit(self, name: str, fn: Callable, *args: Any) -> None:
        if self.state.progress is not None:
            self.state.progress.stage(self.iteration, name)
        self._pending[name] = self.executor.submit(name, fn, self.ctx, self.iteration, *args)

    def get(self, name: str) -> StageOutputs | None:
        """The outputs of this iteration's stage `name` (None when it did not run)."""
        if name in self._pending:
            self._done[name] = self._pending.pop(name).result()
        return self._done.get(name)

    # -- the stages, in the order of scanfleet.run.dag.STAGES ---------------------------------------

    def ingest(self) -> None:
        st = self.state
        self.submit("ingest", ingest_stage, self.viewpoints, st.frame_index)
        self.get("ingest")
        st.frame_index += self.viewpoints.num_rows

    def update_tsdf(self) -> None:
        self.submit("update_tsdf", update_tsdf_stage, self.get("ingest"), self.state.maps, self.state.tsdf_key)

    def update_gaussians(self) -> None:
        st = self.state
        config = self.ctx.config
        if not config.gaussians.enabled:
            return
        # beside update_tsdf, or after it when the update prunes inside against this iteration's TSDF surface
        surface = (self._fused(), st.maps) if config.prune.cadence == "frames" else ()
        self.submit("update_gaussians", update_gaussians_stage, self.get("ingest"), st.gaussians, st.previous_gaussians,
                    st.previous_update, *surface)

    def _fused(self) -> StageOutputs:
        fused = self.get("update_tsdf")
        self.state.tsdf_key = fused.key
        return fused

    def _updated(self) -> StageOutputs | None:
        updated = self.get("update_gaussians")
        if updated is not None:
            self.state.previous_update = updated
            if self.state.previous_gaussians is None or self.state.previous_gaussians.iteration < self.iteration:
                self.state.previous_gaussians = updated
        return updated

    def prune(self) -> None:
        st = self.state
        fused, updated = self._fused(), self._updated()
        if self.ctx.config.prune.cadence != "iteration":  # update_gaussians pruned already
            return
        if updated is None or not prune_due(st.frame_index, st.frames_at_last_prune, self.ctx.config.prune.every_frames):
            return
        self.submit("prune", prune_stage, updated, fused, st.maps, st.gaussians, st.frame_index)
        st.previous_gaussians, st.frames_at_last_prune = self.get("prune"), st.frame_index

    def segment(self) -> None:
        st = self.state
        if not st.segmenting:
            return
        self.submit("segment", segment_stage, self.get("ingest"), self._fused(), st.maps, st.semantics, st.segment_key,
                    self._updated())
        st.segment_key = self.get("segment").key

    def generate_tasks(self) -> None:
        st = self.state
        if not st.planning:
            return
        if not st.autonomous:  # a replay plans from where the robots really are
            st.robots = _recorded_robots(st.robots, self.viewpoints)
        self.submit("generate_tasks", generate_tasks_stage, self._fused(), st.maps, st.planner, st.robots, st.previous_tours,
                    st.generate_key, self._updated(), self.get("segment"))
        st.generate_key = self.get("generate_tasks").key

    def assign_modes(self) -> None:
        st = self.state
        if st.planning:
            self.submit("assign_modes", assign_modes_stage, self.get("generate_tasks"), self._fused(), st.maps, st.planner,
                        st.robots)

    def cluster(self) -> None:
        st = self.state
        if st.planning:
            self.submit("cluster", cluster_stage, self.get("generate_tasks"), self.get("assign_modes"), self._fused(), st.maps,
                        st.planner, st.robots)

    def plan_paths(self) -> None:
        st = self.state
        if not st.planning:
            return
        generated = self.get("generate_tasks")
        self.submit("plan_paths", plan_paths_stage, generated, self.get("cluster"), self._fused(), st.maps, st.planner, st.robots)
        planned = self.get("plan_paths")
        self.ctx.timings.extend(planning_time_rows(self.iteration, [self.get(name) for name in PLANNER_STAGES]))
        st.previous_tours = planned.table("tours")
        if not st.autonomous:
            return
        config = self.ctx.config
        st.robots = planned.table("robots")
        remaining = config.capture.view_budget - st.frame_index
        next_views = budget_views(planned.table("next_views"), remaining)
        st.taken_views = np.concatenate([st.taken_views, viewpoint_array(self.viewpoints)])
        repeats = repeats_taken_views(viewpoint_array(next_views), st.taken_views)
        st.stalled_iterations = st.stalled_iterations + 1 if repeats else 0
        stall_limit = config.capture.stall_iterations
        if generated.table("tasks").num_rows == 0:
            st.stop_reason = "no task left: exploration complete"
        elif remaining <= 0:
            st.stop_reason = f"view budget of {config.capture.view_budget} views spent"
        elif next_views.num_rows == 0:
            st.stop_reason = "the planner found no reachable task"
        elif stall_limit and st.stalled_iterations >= stall_limit:
            st.stop_reason = (f"no progress: {stall_limit} iterations in a row planned only views already taken (tasks "
                              "whose uncertainty does not fall; capture.stall_iterations)")
        else:
            self.ctx.capture.set_views(self.iteration + 1, next_views)


@deterministic  # one BLAS thread: results independent of the machine's core count (scanfleet.determinism)
def run_reconstruction(config: RunConfig, out_dir: str | Path = "runs", run_id: str | None = None, resume: bool = False,
                       executor: Executor | None = None, progress: bool = True, capture=None, observer=None) -> RunSummary:
    """Run (or resume) a whole reconstruction: every iteration's stages, then the final mesh and metrics.

    `capture` defaults to the simulator capture the config describes; a replay passes its own. An `observer`
    (for example `scanfleet.viewer.RerunViewer`) gets `on_iteration(iteration, stage outputs, config)` after each iteration.
    """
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
    state = _RunState(new_maps(ctx), segmenting=segmentation_available(ctx),
                      planning=config.capture.source in ("planner", "replay"), autonomous=config.capture.source == "planner")
    if not state.segmenting:
        log.info("no segmentation: the simulated detector needs a scene's instance labels (segment.proposer='packaged' "
                 "segments RGB frames)")
    state.robots = initial_robots(ctx) if state.planning else None
    iteration = 0
    total, unit, done = progress_measure(config, capture)
    state.progress = RunProgress(store.run_id, total, unit, progress)
    try:
        with logging_redirect_tqdm(), stop_on_signals():
            while not state.stop_reason and (viewpoints := capture.views(iteration)) is not None and viewpoints.num_rows:
                iter_start = len(ctx.timings)
                _Iteration(ctx, executor, state, iteration, viewpoints).walk()
                store.write_timings(iteration, ctx.timings[iter_start:])
                if observer is not None:
                    observer.on_iteration(iteration, dict(ctx.outputs), config)
                ctx.outputs.clear()
                store.update_manifest(iterations_done=iteration + 1, views_done=state.frame_index)
                iteration += 1
                state.progress.advance_to(done(state.frame_index, viewpoints))
                STOP.check(store.run_id, f"after iteration {iteration - 1}")
    except RunStopped as stopped:
        store.update_manifest(status="stopped", stopped_at=_now(), stop_reason=stopped.message)
        raise
    finally:
        state.progress.close()
    stop_reason = state.stop_reason or "capture finished"
    store.drop_iterations_from(iteration)
    maps = state.maps
    if maps.key != state.tsdf_key:
        restore_maps(ctx, maps, iteration - 1)
    log.info("run %s stopped: %s", store.run_id, stop_reason)
    metrics = finalize_run(ctx, maps, state.frame_index, iteration)
    store.update_manifest(status="complete", finished_at=_now(), metrics=metrics, stop_reason=stop_reason)
    stage_rows = [t for t in ctx.timings if not t["stage"].startswith("T_")]  # T_task etc. are planning times
    recomputed = sum(not t["cache_hit"] for t in stage_rows)
    summary = RunSummary(store.run_id, store.run_dir, iteration, state.frame_index, time.perf_counter() - start,
                         metrics, recomputed, len(stage_rows) - recomputed)
    log.info("run %s: %d iterations, %d views, %.1fs; %d stages computed, %d from the cache", summary.run_id,
             summary.iterations, summary.views, summary.wall_s, summary.stages_recomputed, summary.stages_cached)
    return summary


def progress_measure(config: RunConfig, capture) -> tuple[float | None, str, Callable[[int, pa.Table], float]]:
    """What the progress bar counts: (total, unit, done(views so far, last iteration's views)). Views out of the
    budget for an autonomous run, out of the capture's views for a scripted one, seconds of recording for a replay."""
    if config.capture.source == "planner":
        return float(config.capture.view_budget), "views", lambda views, _: float(views)
    if hasattr(capture, "batches"):
        return float(sum(b.num_rows for b in capture.batches)), "views", lambda views, _: float(views)
    span = getattr(capture, "time_span_ns", None)
    if span is None:
        return None, "frames", lambda views, _: float(views)
    t0, t1 = span
    return max((t1 - t0) / 1e9, 1e-9), "s", lambda _, last: float((int(np.max(last["time_ns"].to_numpy())) - t0) / 1e9)


def initial_robots(ctx: RunContext) -> pa.Table:
    """Robot states before the first iteration: the start viewpoints, or the first recorded pose of each robot."""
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
    path = ctx.store.run_dir / "scene" / "instances.parquet"
    if not path.is_file():
        atomic_write_bytes(path, table_to_parquet_bytes(ctx.scene.instances_table()))


def finalize_run(ctx: RunContext, maps: MapState, views: int, iterations: int) -> dict[str, float]:
    """Extract the TSDF mesh, compute the metrics (geometry against the ground truth, coverage, planning), draw the maps."""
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
        metrics += geometry_against_scene(mesh, ctx.scene, cfg)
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
        metrics += segmentation_metrics(ctx, iterations - 1)
        metrics += _gaussian_products(ctx, iterations - 1)
    if ctx.scene is not None and cfg.capture.source in ("planner", "sweep", "trajectory"):
        metrics += _coverage_over_time(ctx, iterations)
    metrics += _robot_activity(ctx, iterations)  # after the coverage, which its picture shows
    table = metrics_table(metrics)
    ctx.store.write_final_table("metrics", table)
    save_occupancy_topdown(maps.occupancy, ctx.store.final_dir / "occupancy_topdown.png", camera_height=cfg.robot.camera_height)
    save_run_topdown(ctx.store, iterations, maps.occupancy, ctx.store.final_dir / "topdown.png",
                     floor_z=ctx.floor_z, camera_height=cfg.robot.camera_height, title=f"{ctx.store.run_id}")
    return metrics_dict(table)


def _gaussian_products(ctx: RunContext, last_iteration: int) -> list:
    """The final 3DGS map (the online one after the final refinement) as a standard PLY, its novel-view PSNR/SSIM
    (and the online map's PSNR beside) and a few rendered test views."""
    from scanfleet.stages.gaussians.ply import write_gaussian_ply  # imports torch: only runs with a 3DGS map need it

    online = last_gaussians(ctx, last_iteration)
    if online is None:
        return []
    refined = refine_gaussians_stage(ctx, last_iteration, online) if ctx.config.refine.steps > 0 else None
    gmap = gaussians_from_table((refined or online).table("gaussians"))
    write_gaussian_ply(ctx.store.final_dir / "gaussians.ply", gmap)
    if ctx.scene is None or not hasattr(ctx.capture, "source") or not hasattr(ctx.capture.source, "renderer"):
        return []
    online_map = gaussians_from_table(online.table("gaussians")) if refined is not None else None
    metrics, pairs = held_out_metrics(gmap, ctx.scene, ctx.config, ctx.capture.source.renderer, online=online_map)
    save_view_pairs(pairs, ctx.store.final_dir / "test_views")
    return metrics


def _planning_metrics(ctx: RunContext, iterations: int) -> list:
    """T_GP (total planning time) and path lengths per robot and in total, from the stored planner outputs."""
    t_gp, found, last_robots = 0.0, False, None
    for it in range(iterations):
        for stage in PLANNER_STAGES:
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


def _robot_activity(ctx: RunContext, iterations: int) -> list:
    """final/robot_activity.parquet and .png (what each robot did per iteration) and its speed metrics; planner runs only."""
    if ctx.config.capture.source != "planner" or not iterations:
        return []
    activity = robot_activity(stored_activity_inputs(ctx.store.outputs, range(iterations)), ctx.config.robots)
    ctx.store.write_final_table("robot_activity", activity)
    coverage_path = ctx.store.final_dir / "coverage.parquet"
    coverage_table = pq.read_table(coverage_path) if coverage_path.is_file() else None
    save_activity_plot(activity, ctx.store.final_dir / "robot_activity.png", coverage_table, title=ctx.store.run_id)
    return activity_metrics(activity)


def _coverage_over_time(ctx: RunContext, iterations: int) -> list:
    """Coverage of the reachable free space after each iteration (final/coverage.parquet) and at the end."""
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
