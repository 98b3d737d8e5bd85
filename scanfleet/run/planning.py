"""One planning iteration: its steps, the chain of them (`plan_iteration`), and the run's cached planner stages.

The steps are plain functions of the config and the maps: the ESDF, the exploration tasks (frontiers or
MS3DSR's surface elements), the reconstruction tasks (`recon_tasks.source`), the robots' modes
(`modes.enabled`), the assignment (`cluster.method`) and the paths (`paths.trajectory_backend`).
`plan_iteration` chains them with the paper's timings T_task, T_colla and T_sr, for the bench scripts and
the tests; the run's stages (generate_tasks, assign_modes, cluster, plan_paths) call the same steps, each
cached by the store. Every difference between variants is a config field one of the steps reads.

The in-memory planner state (the incremental frontier state, the ESDF) carries the key of the stage run
it came from, and is rebuilt exactly from the stored tables when a cache hit left it behind.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import pyarrow as pa

from scanfleet.config import RunConfig
from scanfleet.geometry import wrap_angle
from scanfleet.run.context import MapState, RunContext, ensure_maps, run_cached, table_hash
from scanfleet.schema import empty_table, make_table
from scanfleet.errors import InputError
from scanfleet.stages.acams import acams_assignment, incompleteness_tasks
from scanfleet.stages.baselines import ASSIGNMENTS, BaselineAssignment
from scanfleet.stages.cluster import cluster_tasks
from scanfleet.stages.esdf import Esdf, components_at, compute_esdf
from scanfleet.stages.frontiers import (frontier_state_from_tables, frontier_state_tables, frontiers_table, record_visits,
                                        update_frontiers)
from scanfleet.stages.improved_kmeans import cluster_by_mode
from scanfleet.stages.modes import assign_modes
from scanfleet.stages.ms3dsr import ms3dsr_allocation, surface_element_tasks, update_element_visits, visits_dict, visits_table
from scanfleet.stages.occupancy import OccupancyGrid
from scanfleet.stages.paths import PathPlan, plan_paths
from scanfleet.stages.recon_tasks import POIS, generate_reconstruction_tasks
from scanfleet.stages.segment import point_instance_array
from scanfleet.stages.tasks import generate_tasks
from scanfleet.store import StageOutputs

log = logging.getLogger(__name__)

VIEW_COLUMNS = ("x", "y", "z", "yaw", "pitch")
PLANNER_STAGES = ("generate_tasks", "assign_modes", "cluster", "plan_paths")
"""The run's planner stages, in order (each writes planning_times)."""


# -- robot states ---------------------------------------------------------------------------------


def robots_table(viewpoints: np.ndarray, time_s: np.ndarray, path_length_m: np.ndarray) -> pa.Table:
    """Robot states (R, 5) with clocks and odometry -> a `robots` table."""
    v = np.asarray(viewpoints, float).reshape(-1, 5)
    return make_table("robots", {"robot": np.arange(len(v), dtype=np.int32), **{c: v[:, i] for i, c in enumerate(VIEW_COLUMNS)},
                                 "time_s": np.asarray(time_s, float), "path_length_m": np.asarray(path_length_m, float)})


def robot_states(table: pa.Table) -> np.ndarray:
    """A `robots` table -> (R, 5) viewpoints in robot order."""
    order = np.argsort(table["robot"].to_numpy())
    return np.stack([table[c].to_numpy()[order] for c in VIEW_COLUMNS], axis=1)


# -- the steps of one planning iteration (no store, no files) -------------------------------------


class SurfaceInputs(NamedTuple):
    """What the reconstruction tasks read: surface points S (M, 3) m, uncertainty U (M,) or None, instances, point_instance (M,)."""

    S: np.ndarray
    U: np.ndarray | None
    instances: pa.Table | None
    point_instance: np.ndarray | None


def reconstruction_source(config: RunConfig, uncertainty: bool, segmentation: bool) -> str | None:
    """The reconstruction task source that can run: recon_tasks.source, or None when what it reads is missing.

    'surface' and 'semantic' read the 3DGS surface uncertainty U_gs (`uncertainty`); 'semantic' and
    'incompleteness' the segmentation's instances (`segmentation`).
    """
    source = config.recon_tasks.source
    if source == "none":
        return None
    if source in ("semantic", "incompleteness") and not segmentation:
        return None  # no segmentation in this run (a replay without the clip backend): exploration only
    if source in ("surface", "semantic") and not uncertainty:  # ACAMS reads the segmentation's surface, not U_gs
        return None
    return source


def planning_esdf(config: RunConfig, floor_z: float, grid: OccupancyGrid, states: np.ndarray) -> Esdf:
    """The ESDF of the occupancy grid for robots at states (R, 5) (their cells count as known free)."""
    return compute_esdf(grid, config.planning(floor_z).esdf, config.robot, np.asarray(states, float).reshape(-1, 5)[:, :2])


def tsdf_surface(tsdf) -> tuple[np.ndarray, np.ndarray]:
    """The TSDF mesh's vertices (V, 3) m and unit vertex normals (V, 3) (MS3DSR's surface)."""
    mesh = tsdf.extract_mesh()
    if not len(mesh.vertices):
        return np.zeros((0, 3)), np.zeros((0, 3))
    if not mesh.has_vertex_normals():
        mesh.compute_vertex_normals()
    return np.asarray(mesh.vertices, float), np.asarray(mesh.vertex_normals, float)


def uses_tsdf_surface(config: RunConfig) -> bool:
    """MS3DSR with its surface frontier from the TSDF (generate_tasks then reads the TSDF too)."""
    return config.tasks.source == "surface_elements" and config.ms3dsr.surface == "tsdf"


def exploration_tasks(config: RunConfig, floor_z: float, grid: OccupancyGrid, frontier_state, esdf: Esdf,
                      element_visits: dict[int, int] | None = None,
                      surface: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[pa.Table, dict[str, pa.Table]]:
    """The exploration tasks of `tasks.source` and the extra tables it keeps (MS3DSR: surface elements and their
    visits; `surface`: the TSDF's vertices and normals, see tsdf_surface)."""
    if config.tasks.source == "surface_elements":  # MS3DSR: its viewpoints replace the frontier tasks
        visits = dict(element_visits or {})
        out = surface_element_tasks(grid, esdf, config.ms3dsr, config.frontiers, floor_z, config.robot, config.sensor, visits,
                                    surface)
        return out.tasks, {"surface_elements": out.elements, "surface_element_visits": visits_table(visits)}
    return generate_tasks(grid, frontier_state, esdf, config.planning(floor_z).tasks, config.robot, config.sensor).tasks, {}


def reconstruction_tasks(config: RunConfig, source: str | None, surface: SurfaceInputs | None, grid: OccupancyGrid,
                         esdf: Esdf, poi_visits: pa.Table | None = None) -> tuple[pa.Table, pa.Table]:
    """Reconstruction tasks and their POIs from the surface inputs for `source` (empty tables when None).

    `poi_visits` (schema `poi_visits`) are the POIs reached so far, read when recon_tasks.max_poi_visits is on."""
    if source is None or surface is None:
        return empty_table("tasks"), POIS.empty_table()
    if source == "incompleteness":  # ACAMS
        if surface.point_instance is None:
            return empty_table("tasks"), POIS.empty_table()
        out = incompleteness_tasks(surface.S, surface.point_instance, surface.instances, grid, esdf, config.acams,
                                   config.recon_tasks, config.robot, config.sensor)
    else:
        visited = poi_visit_positions(poi_visits) if config.recon_tasks.max_poi_visits else None
        out = generate_reconstruction_tasks(source, surface.S, surface.U, surface.instances, surface.point_instance, grid, esdf,
                                            config.recon_tasks, config.robot, config.sensor, visited)
    return out.tasks, out.pois


def poi_visit_positions(poi_visits: pa.Table | None) -> np.ndarray:
    """(K, 3) m positions of the POI visits of a `poi_visits` table (none: (0, 3))."""
    if poi_visits is None or not poi_visits.num_rows:
        return np.zeros((0, 3))
    return np.stack([poi_visits[c].to_numpy() for c in ("x", "y", "z")], axis=1).astype(float)


def record_poi_visits(poi_visits: pa.Table | None, pois: pa.Table | None, reached_task_ids, iteration: int) -> pa.Table:
    """poi_visits plus one row for each POI of `pois` whose task is among reached_task_ids (that plan's iteration)."""
    base = poi_visits if poi_visits is not None else empty_table("poi_visits")
    reached = np.asarray(reached_task_ids, np.int64).reshape(-1)
    if pois is None or not pois.num_rows or not len(reached):
        return base
    hit = pois.filter(pa.array(np.isin(pois["task_id"].to_numpy(), reached)))
    if not hit.num_rows:
        return base
    new = make_table("poi_visits", {"x": hit["x"], "y": hit["y"], "z": hit["z"], "uncertainty": hit["uncertainty"],
                                    "iteration": np.full(hit.num_rows, iteration, np.int32)})
    return pa.concat_tables([base, new])


def merge_tasks(exploration: pa.Table, reconstruction: pa.Table) -> pa.Table:
    """Exploration tasks followed by the reconstruction tasks (one table, the exploration schema)."""
    if not reconstruction.num_rows:
        return exploration
    return pa.concat_tables([exploration, reconstruction.cast(exploration.schema)])


def reachability(config: RunConfig, esdf: Esdf, tasks: pa.Table, states: np.ndarray) -> np.ndarray | None:
    """(N, R) bool: task n lies in the free-space component of robot r (None without tasks)."""
    if not tasks.num_rows:
        return None
    snap = config.paths.snap_radius
    task_comp = components_at(esdf, np.stack([tasks["x"].to_numpy(), tasks["y"].to_numpy()], axis=1), snap)
    robot_comp = components_at(esdf, np.asarray(states, float)[:, :2], snap)
    return (task_comp[:, None] == robot_comp[None, :]) & (task_comp[:, None] > 0)


def robot_modes(config: RunConfig, tasks: pa.Table, states: np.ndarray, reachable: np.ndarray | None) -> pa.Table:
    """The modes table of robots at states (R, 5) when modes.enabled, else an empty one."""
    if not config.modes.enabled:
        return empty_table("modes")
    kind = np.asarray(tasks["kind"].to_pylist()) if tasks.num_rows else np.zeros(0, str)
    exp, rec = kind == "exploration", kind == "reconstruction"
    return assign_modes(tasks.filter(pa.array(exp)), tasks.filter(pa.array(rec)), states, config.modes,
                        None if reachable is None else reachable[exp], None if reachable is None else reachable[rec]).modes


def baseline_assignment(method: str, tasks: pa.Table, robot_states: np.ndarray, esdf: Esdf, config: RunConfig) -> BaselineAssignment:
    """The task assignment of a baseline ('acams' or 'ms3dsr') for robots at robot_states (R, 5); T_colla in timings."""
    t0 = time.perf_counter()
    states = np.asarray(robot_states, float)
    if states.size == 0:
        raise InputError("a baseline assignment needs at least one robot; got zero robot states")
    states = states.reshape(-1, 5)
    if method == "acams":
        out = acams_assignment(tasks, states, esdf, config.acams, config.paths, config.robot)
    elif method == "ms3dsr":
        out = ms3dsr_allocation(tasks, states, esdf, config.ms3dsr, config.paths, config.robot)
    else:
        raise InputError(f"unknown baseline assignment {method!r}; use one of {ASSIGNMENTS}")
    out.timings["T_colla"] = time.perf_counter() - t0
    return out


def assign_tasks(config: RunConfig, tasks: pa.Table, modes: pa.Table | None, states: np.ndarray, esdf: Esdf,
                 reachable: np.ndarray | None) -> tuple[pa.Table, pa.Table | None]:
    """The assignment of `cluster.method` (per mode when modes.enabled), and a baseline's own modes (ACAMS) or None."""
    method = config.cluster.method
    if method in ASSIGNMENTS:  # a baseline's own assignment (scanfleet.stages.baselines)
        out = baseline_assignment(method, tasks, states, esdf, config)
        return out.assignment, out.modes
    if not config.modes.enabled and method == "plain":
        return cluster_tasks(tasks, states, config.cluster, reachable).assignment, None  # the baseline (V1-V4)
    kmeans = "plain" if method == "plain" else ("dong" if config.improved_kmeans.capacity_model == "dong" else "improved")
    pool_modes = modes if config.modes.enabled else None
    return cluster_by_mode(tasks, pool_modes, states, config.improved_kmeans, kmeans, reachable, config.cluster).assignment, None


def robot_paths(config: RunConfig, esdf: Esdf, states: np.ndarray, tasks: pa.Table, assignment: pa.Table,
                start_time_s=0.0) -> PathPlan:
    """Tours, trajectories (backend paths.trajectory_backend) and next views of robots at states (R, 5)."""
    return plan_paths(esdf, states, tasks, assignment, config.paths, config.robot, start_time_s, config.bspline)


class IterationPlan(NamedTuple):
    """Everything one planning iteration makes; timings holds T_task, T_colla (s), T_sr (s per robot) and their parts."""

    frontier_state: object
    esdf: Esdf
    tasks: pa.Table
    frontiers: pa.Table
    pois: pa.Table
    modes: pa.Table | None
    assignment: pa.Table
    paths: PathPlan
    timings: dict
    poi_visits: pa.Table | None = None  # the POI visits after this plan (recon_tasks.max_poi_visits on; else None)


def plan_iteration(config: RunConfig, grid: OccupancyGrid, frontier_state, states: np.ndarray, floor_z: float | None = None,
                   surface: SurfaceInputs | None = None, start_time_s=0.0,
                   tsdf_vertices: tuple[np.ndarray, np.ndarray] | None = None,
                   poi_visits: pa.Table | None = None, iteration: int = 0) -> IterationPlan:
    """ESDF, frontiers, exploration and reconstruction tasks, modes, assignment and paths of robots (R, 5), as `config` says.

    `floor_z` defaults to esdf.floor_z; `surface` feeds the reconstruction tasks (None: exploration only);
    `tsdf_vertices` (see tsdf_surface) is MS3DSR's surface (None: it falls back to the occupancy cells). T_task covers
    the ESDF, frontiers, exploration viewpoints and reconstruction tasks; T_colla the reachability, modes and
    assignment; T_sr each robot's tour and trajectory (the shared grid graph is `paths_shared_s`). The visits of the
    exploration tasks reached are recorded in the frontier state (so frontiers no view clears stop drawing robots);
    with recon_tasks.max_poi_visits on, pass the previous plan's `poi_visits` to carry the POI visits on (the visits
    of this plan are recorded with `iteration`).
    """
    floor_z = float(config.esdf.floor_z if floor_z is None else floor_z)
    states = np.asarray(states, float).reshape(-1, 5)
    t0 = time.perf_counter()
    esdf = planning_esdf(config, floor_z, grid, states)
    t1 = time.perf_counter()
    frontier_state = update_frontiers(grid, frontier_state, config.planning(floor_z).frontiers, floor_z=floor_z)
    t2 = time.perf_counter()
    exploration, _ = exploration_tasks(config, floor_z, grid, frontier_state, esdf, surface=tsdf_vertices)
    t3 = time.perf_counter()
    has_instances = surface is not None and surface.point_instance is not None
    source = reconstruction_source(config, surface is not None and surface.U is not None, has_instances)
    reconstruction, pois = reconstruction_tasks(config, source, surface, grid, esdf, poi_visits)
    tasks = merge_tasks(exploration, reconstruction)
    t4 = time.perf_counter()
    reachable = reachability(config, esdf, tasks, states)
    modes = robot_modes(config, tasks, states, reachable)
    t5 = time.perf_counter()
    assignment, baseline_modes = assign_tasks(config, tasks, modes, states, esdf, reachable)
    t6 = time.perf_counter()
    plan = robot_paths(config, esdf, states, tasks, assignment, start_time_s)
    base = config.recon_tasks.task_id_base
    record_visits(frontier_state, [t for t in plan.tasks_reached if t < base])  # exploration ids are cluster ids
    visits_after = None
    if config.recon_tasks.max_poi_visits and source in ("semantic", "surface"):
        visits_after = record_poi_visits(poi_visits, pois, plan.tasks_reached, iteration)
    timings = {"T_task": t4 - t0, "T_colla": t6 - t4, "T_sr": list(plan.timings["T_sr"]),
               "paths_shared_s": plan.timings["graph_s"], "esdf_s": t1 - t0, "frontiers_s": t2 - t1,
               "viewpoints_s": t3 - t2, "recon_tasks_s": t4 - t3, "modes_s": t5 - t4, "cluster_s": t6 - t5,
               "n_tasks": float(tasks.num_rows), "n_clusters": float(len(frontier_state.clusters)),
               "n_exploration_tasks": float(exploration.num_rows), "n_reconstruction_tasks": float(reconstruction.num_rows)}
    modes_out = baseline_modes if baseline_modes is not None else (modes if config.modes.enabled else None)
    return IterationPlan(frontier_state, esdf, tasks, frontiers_table(frontier_state), pois, modes_out, assignment, plan, timings,
                         visits_after)


# -- the run's planner stages, cached by the store ------------------------------------------------


@dataclass
class PlannerState:
    """In-memory planner state and the keys of the stage runs it reflects ('' = none)."""

    frontiers: Any = None
    frontiers_key: str = ""
    esdf: Any = None
    esdf_key: str = ""


def _times(rows: list[tuple[str, int, float]]) -> pa.Table:
    return make_table("planning_times", {"name": [r[0] for r in rows], "robot": [r[1] for r in rows],
                                         "seconds": [float(r[2]) for r in rows]})


def _ensure_esdf(ctx: RunContext, maps: MapState, planner: PlannerState, iteration: int, maps_key: str, robots: pa.Table) -> None:
    key = ctx.store.outputs(iteration, "update_tsdf").hashes["occupancy_cells"] + table_hash(robots)
    if planner.esdf_key != key:
        ensure_maps(ctx, maps, iteration, maps_key)
        planner.esdf = planning_esdf(ctx.config, ctx.floor_z, maps.occupancy, robot_states(robots))
        planner.esdf_key = key


def _ensure_frontiers(ctx: RunContext, planner: PlannerState, iteration: int, key: str) -> None:
    """Make planner.frontiers the state after generate_tasks of `iteration` (key), from the store if needed."""
    if planner.frontiers_key == key:
        return
    if iteration < 0 or not key:
        planner.frontiers, planner.frontiers_key = None, ""
        return
    out = ctx.store.outputs(iteration, "generate_tasks")
    planner.frontiers = frontier_state_from_tables(out.table("frontier_cells"), out.table("frontier_clusters"))
    planner.frontiers_key = key


def _surface_inputs(source: str | None, gaussians: StageOutputs | None, segmented: StageOutputs | None) -> SurfaceInputs | None:
    """The reconstruction tasks' inputs from the stored stage outputs: S and U_gs of H_occ, or the segmentation's surface."""
    if source is None:
        return None
    if source == "incompleteness":  # S of the segmentation (H_occ's voxels with 3DGS on, else the TSDF's surface)
        voxels, U = segmented.table("surface_points"), None
    else:
        voxels = gaussians.table("occupied_voxels")
        U = voxels["uncertainty"].to_numpy().astype(np.float32)
    S = np.stack([voxels[c].to_numpy() for c in ("x", "y", "z")], axis=1).astype(np.float32)
    instances = point_instance = None
    if source in ("semantic", "incompleteness"):
        instances = segmented.table("segment_instances")
        point_instance = point_instance_array(segmented.table("segment_instance_points"), len(S)).astype(np.int64)
        point_instance[point_instance == 0] = -1
    return SurfaceInputs(S, U, instances, point_instance)


def _poi_visits(ctx: RunContext, iteration: int, previous_key: str, previous_tours: pa.Table | None) -> pa.Table:
    """The POI visits carried on from the previous iteration's generate_tasks (its visits, its POIs) and tours."""
    previous = ctx.store.outputs(iteration - 1, "generate_tasks") if iteration > 0 and previous_key else None
    if previous is None:
        return empty_table("poi_visits")
    visits = previous.table("poi_visits") if "poi_visits" in previous.hashes else None
    pois = previous.table("pois") if "pois" in previous.hashes else None
    reached = (previous_tours.filter(previous_tours["reached"])["task_id"].to_numpy()
               if previous_tours is not None and previous_tours.num_rows else [])
    return record_poi_visits(visits, pois, reached, iteration - 1)


def _element_visits(ctx: RunContext, iteration: int, previous_key: str, previous_tours: pa.Table | None) -> dict[int, int]:
    """MS3DSR's element visits carried on from the previous iteration's generate_tasks and tours."""
    previous = ctx.store.outputs(iteration - 1, "generate_tasks") if iteration > 0 and previous_key else None
    if previous is None or "surface_element_visits" not in previous.hashes:
        return {}
    return update_element_visits(visits_dict(previous.table("surface_element_visits")), previous.table("tasks"),
                                 previous_tours, ctx.config.ms3dsr.task_id_base)


def generate_tasks_stage(ctx: RunContext, iteration: int, fused: StageOutputs, maps: MapState, planner: PlannerState,
                         robots: pa.Table, previous_tours: pa.Table | None, previous_key: str,
                         gaussians: StageOutputs | None = None, segmented: StageOutputs | None = None) -> StageOutputs:
    """Frontiers (incremental), the ESDF, the exploration tasks of tasks.source, and the reconstruction tasks of
    recon_tasks.source (U_gs of H_occ; the incomplete instances O_rec for the semantic and incompleteness sources)."""
    source = reconstruction_source(ctx.config, gaussians is not None, segmented is not None)
    # the planner reads only the occupancy grid: key on its content, so a TSDF-only change keeps the plans
    inputs = {"occupancy": fused.hashes["occupancy_cells"], "robots": table_hash(robots), "previous": previous_key,
              "visited": table_hash(previous_tours), "recon_source": str(source),
              "uncertainty": gaussians.hashes["occupied_voxels"] if source in ("surface", "semantic") else "",
              "instances": segmented.hashes["segment_instances"] if source in ("semantic", "incompleteness") else ""}
    if source == "incompleteness":
        inputs["surface"] = segmented.hashes["surface_points"]
    if uses_tsdf_surface(ctx.config):
        inputs["tsdf"] = fused.hashes["tsdf_voxels"]

    def compute():
        cfg = ctx.config
        ensure_maps(ctx, maps, iteration, fused.key)
        _ensure_frontiers(ctx, planner, iteration - 1, previous_key)
        t0 = time.perf_counter()
        if planner.frontiers is not None and previous_tours is not None and previous_tours.num_rows:
            reached = previous_tours.filter(previous_tours["reached"])["task_id"].to_numpy()
            record_visits(planner.frontiers, reached[reached < cfg.recon_tasks.task_id_base])  # exploration ids
        _ensure_esdf(ctx, maps, planner, iteration, fused.key, robots)
        t1 = time.perf_counter()
        planner.frontiers = update_frontiers(maps.occupancy, planner.frontiers, cfg.planning(ctx.floor_z).frontiers,
                                             floor_z=ctx.floor_z)
        t2 = time.perf_counter()
        visits = _element_visits(ctx, iteration, previous_key, previous_tours) if cfg.tasks.source == "surface_elements" else None
        surface = tsdf_surface(maps.tsdf) if uses_tsdf_surface(cfg) else None
        exploration, extra = exploration_tasks(cfg, ctx.floor_z, maps.occupancy, planner.frontiers, planner.esdf, visits,
                                               surface)
        # the frontier update is not part of MS3DSR (its artifacts are kept for the loop)
        not_method = t2 - t1 if cfg.tasks.source == "surface_elements" else 0.0
        # POI visits are planner state like the frontier visits; kept only when the limit is on (old stores lack them)
        poi_visits = (_poi_visits(ctx, iteration, previous_key, previous_tours)
                      if cfg.recon_tasks.max_poi_visits and source in ("semantic", "surface") else None)
        t3 = time.perf_counter()
        reconstruction, pois = reconstruction_tasks(cfg, source, _surface_inputs(source, gaussians, segmented), maps.occupancy,
                                                    planner.esdf, poi_visits)
        tasks = merge_tasks(exploration, reconstruction)
        t4 = time.perf_counter()
        cells, clusters = frontier_state_tables(planner.frontiers)
        times = _times([("T_task", -1, t4 - t0 - not_method), ("esdf", -1, t1 - t0), ("frontiers", -1, t2 - t1),
                        ("viewpoints", -1, t3 - t2), ("reconstruction_tasks", -1, t4 - t3)])
        tables = {"frontiers": frontiers_table(planner.frontiers), "tasks": tasks, "frontier_cells": cells,
                  "frontier_clusters": clusters, "planning_times": times}
        if source is not None:
            tables["pois"] = pois
        if poi_visits is not None:
            tables["poi_visits"] = poi_visits
        tables.update(extra)
        return tables, None

    out = run_cached(ctx, iteration, "generate_tasks", inputs, compute)
    if not out.cache_hit:
        planner.frontiers_key = out.key
    return out


def assign_modes_stage(ctx: RunContext, iteration: int, generated: StageOutputs, fused: StageOutputs, maps: MapState,
                       planner: PlannerState, robots: pa.Table) -> StageOutputs:
    """Each robot's mode, exploration or reconstruction, from the task shares and local task counts (empty when off)."""
    inputs = {"tasks": generated.hashes["tasks"], "robots": table_hash(robots), "occupancy": fused.hashes["occupancy_cells"]}

    def compute():
        tasks = generated.table("tasks")
        states = robot_states(robots)
        t0 = time.perf_counter()
        modes = empty_table("modes")
        if ctx.config.modes.enabled:
            _ensure_esdf(ctx, maps, planner, iteration, fused.key, robots)
            t0 = time.perf_counter()
            modes = robot_modes(ctx.config, tasks, states, reachability(ctx.config, planner.esdf, tasks, states))
        return {"modes": modes, "planning_times": _times([("T_colla", -1, time.perf_counter() - t0)])}, None

    return run_cached(ctx, iteration, "assign_modes", inputs, compute)


def cluster_stage(ctx: RunContext, iteration: int, generated: StageOutputs, moded: StageOutputs, fused: StageOutputs,
                  maps: MapState, planner: PlannerState, robots: pa.Table) -> StageOutputs:
    """Share the tasks out between the robots by cluster.method (per mode when modes.enabled; reachability from the ESDF)."""
    inputs = {"tasks": generated.hashes["tasks"], "modes": moded.hashes["modes"], "robots": table_hash(robots),
              "occupancy": fused.hashes["occupancy_cells"]}

    def compute():
        tasks = generated.table("tasks")
        states = robot_states(robots)
        _ensure_esdf(ctx, maps, planner, iteration, fused.key, robots)
        t0 = time.perf_counter()
        reachable = reachability(ctx.config, planner.esdf, tasks, states)
        assignment, baseline_modes = assign_tasks(ctx.config, tasks, moded.table("modes"), states, planner.esdf, reachable)
        tables = {"modes": baseline_modes} if baseline_modes is not None else {}
        tables.update({"assignment": assignment, "planning_times": _times([("T_colla", -1, time.perf_counter() - t0)])})
        return tables, None

    return run_cached(ctx, iteration, "cluster", inputs, compute)


def plan_paths_stage(ctx: RunContext,
                     iteration: int, generated: StageOutputs, clustered: StageOutputs, fused: StageOutputs, maps: MapState,
                     planner: PlannerState, robots: pa.Table) -> StageOutputs:
    """Per robot an open ATSP tour over its tasks, the executed path (L_exec) and the views sampled along it."""
    inputs = {"tasks": generated.hashes["tasks"], "assignment": clustered.hashes["assignment"], "robots": table_hash(robots),
              "occupancy": fused.hashes["occupancy_cells"]}

    def compute():
        states = robot_states(robots)
        _ensure_esdf(ctx, maps, planner, iteration, fused.key, robots)
        clocks = robots["time_s"].to_numpy()
        plan = robot_paths(ctx.config, planner.esdf, states, generated.table("tasks"), clustered.table("assignment"), clocks)
        new_robots = robots_table(plan.robot_states, clocks + plan.duration_s, robots["path_length_m"].to_numpy() + plan.path_length_m)
        times = _times([("T_sr", r, t) for r, t in enumerate(plan.timings["T_sr"])] + [("paths_shared", -1, plan.timings["graph_s"])])
        return {"tours": plan.tours, "trajectories": plan.trajectories, "next_views": plan.next_views, "robots": new_robots,
                "planning_times": times}, None

    return run_cached(ctx, iteration, "plan_paths", inputs, compute)


def planning_time_rows(iteration: int, outputs: list[StageOutputs]) -> list[dict[str, Any]]:
    """Rows for timings.parquet under the paper's names (T_task, T_colla, T_sr summed over robots and stages), as measured."""
    sums: dict[str, float] = {}
    hits: dict[str, bool] = {}
    for out in outputs:
        times = out.table("planning_times").to_pydict()
        for name, seconds in zip(times["name"], times["seconds"]):
            if name in ("T_task", "T_colla", "T_sr"):
                sums[name] = sums.get(name, 0.0) + seconds
                hits[name] = hits.get(name, True) and out.cache_hit
    return [{"iteration": iteration, "stage": name, "wall_s": seconds, "cache_hit": hits[name]} for name, seconds in sums.items()]


STALL_POSITION_M = 0.05
"""A planned view within this distance of a view already taken (and within STALL_ANGLE_DEG of its yaw and pitch) adds
no new image: the renderer (or the robot) would give the same frame again."""
STALL_ANGLE_DEG = 5.0


def viewpoint_array(views: pa.Table) -> np.ndarray:
    """(n, 5) x, y, z (m), yaw, pitch (rad) of a viewpoints table."""
    return np.stack([views[c].to_numpy().astype(float) for c in ("x", "y", "z", "yaw", "pitch")], axis=1) \
        if views.num_rows else np.zeros((0, 5))


def repeats_taken_views(planned: np.ndarray, taken: np.ndarray, position_m: float = STALL_POSITION_M,
                        angle_deg: float = STALL_ANGLE_DEG) -> bool:
    """Whether every planned view ((n, 5), as `viewpoint_array`) lies within position_m and angle_deg (yaw, wrapped, and
    pitch) of some view already taken ((m, 5)); False when nothing is planned or nothing was taken."""
    if len(planned) == 0 or len(taken) == 0:
        return False
    near = np.linalg.norm(planned[:, None, :3] - taken[None, :, :3], axis=2) <= position_m
    yaw = np.abs(wrap_angle(planned[:, None, 3] - taken[None, :, 3]))
    pitch = np.abs(planned[:, None, 4] - taken[None, :, 4])
    same = near & (yaw <= np.radians(angle_deg)) & (pitch <= np.radians(angle_deg))
    return bool(same.any(axis=1).all())


def budget_views(views: pa.Table, remaining: int) -> pa.Table:
    """The first `remaining` views, taken round-robin over robots in each robot's order."""
    if views.num_rows <= remaining:
        return views
    if remaining <= 0:
        return empty_table("viewpoints")
    robot = views["robot"].to_numpy()
    order = views["order"].to_numpy()
    rank = np.lexsort((robot, order))  # by order, then robot: round robin
    keep = np.sort(rank[:remaining])
    return views.take(pa.array(keep))
