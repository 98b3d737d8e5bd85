"""The planner's stages in the run: generate_tasks, cluster, plan_paths, wired to the store.

Like `pipeline.py` this knows nothing of Prefect. Each stage is cached by the store; the in-memory
planner state (the incremental frontier state, the ESDF) carries the key of the stage run it came
from, and is rebuilt exactly from the stored tables when a cache hit left it behind.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
import pyarrow as pa

from scanfleet.schema import empty_table, make_table
from scanfleet.stages import cluster as cluster_module
from scanfleet.stages import esdf as esdf_module
from scanfleet.stages import frontiers as frontiers_module
from scanfleet.stages import paths as paths_module
from scanfleet.stages import tasks as tasks_module
from scanfleet.stages.cluster import cluster_tasks
from scanfleet.stages.esdf import components_at, compute_esdf
from scanfleet.stages.frontiers import (frontier_state_from_tables, frontier_state_tables, frontiers_table, record_visits,
                                        update_frontiers)
from scanfleet.stages.paths import plan_paths
from scanfleet.stages.tasks import generate_tasks
from scanfleet.store import StageOutputs, code_version, run_stage, sha256_bytes, table_to_parquet_bytes

log = logging.getLogger(__name__)

VIEW_COLUMNS = ("x", "y", "z", "yaw", "pitch")


@dataclass
class PlannerState:
    """In-memory planner state and the keys of the stage runs it reflects ('' = none)."""

    frontiers: Any = None
    frontiers_key: str = ""
    esdf: Any = None
    esdf_key: str = ""


def table_hash(table: pa.Table | None) -> str:
    """Content hash of a table ('' for None)."""
    return "" if table is None else sha256_bytes(table_to_parquet_bytes(table))


def robots_table(viewpoints: np.ndarray, time_s: np.ndarray, path_length_m: np.ndarray) -> pa.Table:
    """Robot states (R, 5) with clocks and odometry -> a `robots` table."""
    v = np.asarray(viewpoints, float).reshape(-1, 5)
    return make_table("robots", {"robot": np.arange(len(v), dtype=np.int32), **{c: v[:, i] for i, c in enumerate(VIEW_COLUMNS)},
                                 "time_s": np.asarray(time_s, float), "path_length_m": np.asarray(path_length_m, float)})


def robot_states(table: pa.Table) -> np.ndarray:
    """A `robots` table -> (R, 5) viewpoints in robot order."""
    order = np.argsort(table["robot"].to_numpy())
    return np.stack([table[c].to_numpy()[order] for c in VIEW_COLUMNS], axis=1)


def _times(rows: list[tuple[str, int, float]]) -> pa.Table:
    return make_table("planning_times", {"name": [r[0] for r in rows], "robot": [r[1] for r in rows],
                                         "seconds": [float(r[2]) for r in rows]})


def _planning_config_json(ctx, *sections: str) -> str:
    cfg = ctx.config
    data = {s: cfg.section_json(s) for s in sections}
    data["floor_z"] = float(ctx.floor_z)
    return json.dumps(data, sort_keys=True)


def _ensure_esdf(ctx, maps, planner: PlannerState, iteration: int, maps_key: str, robots: pa.Table) -> None:
    from scanfleet.pipeline import ensure_maps

    key = ctx.store.outputs(iteration, "update_tsdf").hashes["occupancy_cells"] + table_hash(robots)
    if planner.esdf_key != key:
        ensure_maps(ctx, maps, iteration, maps_key)
        planning = ctx.config.planning(ctx.floor_z)
        planner.esdf = compute_esdf(maps.occupancy, planning.esdf, ctx.config.robot, robot_states(robots)[:, :2])
        planner.esdf_key = key


def _ensure_frontiers(ctx, planner: PlannerState, iteration: int, key: str) -> None:
    """Make planner.frontiers the state after generate_tasks of `iteration` (key), from the store if needed."""
    if planner.frontiers_key == key:
        return
    if iteration < 0 or not key:
        planner.frontiers, planner.frontiers_key = None, ""
        return
    out = ctx.store.outputs(iteration, "generate_tasks")
    planner.frontiers = frontier_state_from_tables(out.table("frontier_cells"), out.table("frontier_clusters"))
    planner.frontiers_key = key


def _recon_source(ctx) -> str | None:
    from scanfleet.variants import get_variant

    return get_variant(ctx.config.variant).recon_source


def generate_tasks_stage(ctx, iteration: int, fused: StageOutputs, maps, planner: PlannerState, robots: pa.Table,
                         previous_tours: pa.Table | None, previous_key: str, gaussians: StageOutputs | None = None,
                         segmented: StageOutputs | None = None) -> StageOutputs:
    """Frontiers (incremental), the ESDF, one exploration task per frontier cluster, and (V3-V6) reconstruction
    tasks from the surface uncertainty U_gs of H_occ, over the incomplete instances O_rec for the semantic source."""
    from scanfleet.pipeline import _timed, ensure_maps

    source = _recon_source(ctx)
    if source in ("semantic", "incompleteness") and segmented is None:
        source = None  # no segmentation in this run (a replay without the clip backend): exploration only
    if gaussians is None and source != "incompleteness":  # ACAMS reads the segmentation's surface, not U_gs
        source = None
    # the planner reads only the occupancy grid: key on its content, so a TSDF-only change keeps the plans
    inputs = {"occupancy": fused.hashes["occupancy_cells"], "robots": table_hash(robots), "previous": previous_key,
              "visited": table_hash(previous_tours), "recon_source": str(source),
              "uncertainty": gaussians.hashes["occupied_voxels"] if source in ("surface", "semantic") else "",
              "instances": segmented.hashes["segment_instances"] if source in ("semantic", "incompleteness") else ""}
    if source == "incompleteness":
        inputs["surface"] = segmented.hashes["surface_points"]
    config_json = _planning_config_json(ctx, "frontiers", "esdf", "tasks", "robot", "sensor", "recon_tasks",
                                        *_baseline_sections(ctx))

    def compute():
        import time

        ensure_maps(ctx, maps, iteration, fused.key)
        _ensure_frontiers(ctx, planner, iteration - 1, previous_key)
        planning = ctx.config.planning(ctx.floor_z)
        t0 = time.perf_counter()
        if planner.frontiers is not None and previous_tours is not None and previous_tours.num_rows:
            reached = previous_tours.filter(previous_tours["reached"])["task_id"].to_numpy()
            record_visits(planner.frontiers, reached[reached < ctx.config.recon_tasks.task_id_base])  # exploration ids
        _ensure_esdf(ctx, maps, planner, iteration, fused.key, robots)
        t1 = time.perf_counter()
        planner.frontiers = update_frontiers(maps.occupancy, planner.frontiers, planning.frontiers, floor_z=ctx.floor_z)
        t2 = time.perf_counter()
        if _variant(ctx).task_source == "surface_elements":  # MS3DSR: its viewpoints replace the frontier tasks
            exploration, extra = _surface_element_tasks(ctx, iteration, maps, planner, previous_key, previous_tours)
            not_method = t2 - t1  # the frontier update is not part of MS3DSR (its artifacts are kept for the loop)
        else:
            exploration, extra = generate_tasks(maps.occupancy, planner.frontiers, planner.esdf, planning.tasks,
                                                ctx.config.robot, ctx.config.sensor).tasks, {}
            not_method = 0.0
        t3 = time.perf_counter()
        tasks, pois = exploration, None
        if source is not None:
            from scanfleet.stages.recon_tasks import generate_reconstruction_tasks
            from scanfleet.stages.segment import point_instance_array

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
            if source == "incompleteness":  # ACAMS
                from scanfleet.stages.acams import incompleteness_tasks

                rec = incompleteness_tasks(S, point_instance, instances, maps.occupancy, planner.esdf, ctx.config.acams,
                                           ctx.config.recon_tasks, ctx.config.robot, ctx.config.sensor)
            else:
                rec = generate_reconstruction_tasks(source, S, U, instances, point_instance, maps.occupancy, planner.esdf,
                                                    ctx.config.recon_tasks, ctx.config.robot, ctx.config.sensor)
            pois = rec.pois
            if rec.tasks.num_rows:
                tasks = pa.concat_tables([exploration, rec.tasks.cast(exploration.schema)])
        t4 = time.perf_counter()
        cells, clusters = frontier_state_tables(planner.frontiers)
        times = _times([("T_task", -1, t4 - t0 - not_method), ("esdf", -1, t1 - t0), ("frontiers", -1, t2 - t1),
                        ("viewpoints", -1, t3 - t2), ("reconstruction_tasks", -1, t4 - t3)])
        tables = {"frontiers": frontiers_table(planner.frontiers), "tasks": tasks, "frontier_cells": cells,
                  "frontier_clusters": clusters, "planning_times": times}
        if pois is not None:
            tables["pois"] = pois
        tables.update(extra)
        return tables, None

    out = _timed(ctx, iteration, "generate_tasks", lambda: run_stage(
        ctx.store, iteration, "generate_tasks", config_json,
        code_version(frontiers_module, tasks_module, esdf_module, compute_esdf, _recon_module(), *_baseline_code(ctx)),
        inputs, compute))
    if not out.cache_hit:
        planner.frontiers_key = out.key
    return out


def cluster_stage(ctx, iteration: int, generated: StageOutputs, fused: StageOutputs, maps, planner: PlannerState,
                  robots: pa.Table) -> StageOutputs:
    """Share the tasks out between the robots (plain K-means, Hungarian matching; reachability from the ESDF)."""
    from scanfleet.pipeline import _timed

    inputs = {"tasks": generated.hashes["tasks"], "robots": table_hash(robots), "occupancy": fused.hashes["occupancy_cells"],
              "variant": ctx.config.variant}
    config_json = _planning_config_json(ctx, "cluster", "esdf", "paths", "robot", "modes", "improved_kmeans",
                                        *_baseline_sections(ctx))

    def compute():
        import time

        tasks = generated.table("tasks")
        states = robot_states(robots)
        _ensure_esdf(ctx, maps, planner, iteration, fused.key, robots)
        t0 = time.perf_counter()
        reachable = None
        if tasks.num_rows:
            snap = ctx.config.paths.snap_radius
            task_comp = components_at(planner.esdf, np.stack([tasks["x"].to_numpy(), tasks["y"].to_numpy()], axis=1), snap)
            robot_comp = components_at(planner.esdf, states[:, :2], snap)
            reachable = (task_comp[:, None] == robot_comp[None, :]) & (task_comp[:, None] > 0)
        from scanfleet.variants import get_variant

        variant = get_variant(ctx.config.variant)
        tables = {}
        if variant.clustering in ("acams", "ms3dsr"):  # a baseline's own assignment (scanfleet.stages.baselines)
            from scanfleet.stages.baselines import baseline_assignment

            out = baseline_assignment(variant.clustering, tasks, states, planner.esdf, ctx.config.acams, ctx.config.ms3dsr,
                                      ctx.config.paths, ctx.config.robot)
            assignment = out.assignment
            if out.modes is not None:
                tables["modes"] = out.modes
        elif not variant.mode_assignment and variant.clustering == "plain":
            assignment = cluster_tasks(tasks, states, ctx.config.cluster, reachable).assignment  # the baseline (V1-V4)
        else:
            from scanfleet.stages.improved_kmeans import cluster_by_mode
            from scanfleet.stages.modes import assign_modes

            modes = None
            if variant.mode_assignment:
                kind = np.asarray(tasks["kind"].to_pylist()) if tasks.num_rows else np.zeros(0, str)
                exp, rec = kind == "exploration", kind == "reconstruction"
                modes = assign_modes(tasks.filter(pa.array(exp)), tasks.filter(pa.array(rec)), states, ctx.config.modes,
                                     None if reachable is None else reachable[exp],
                                     None if reachable is None else reachable[rec]).modes
                tables["modes"] = modes
            assignment = cluster_by_mode(tasks, modes, states, ctx.config.improved_kmeans, variant.clustering, reachable,
                                         ctx.config.cluster).assignment
        tables.update({"assignment": assignment, "planning_times": _times([("T_colla", -1, time.perf_counter() - t0)])})
        return tables, None

    from scanfleet.stages import improved_kmeans as improved_kmeans_module
    from scanfleet.stages import modes as modes_module

    return _timed(ctx, iteration, "cluster", lambda: run_stage(
        ctx.store, iteration, "cluster", config_json,
        code_version(cluster_module, components_at, improved_kmeans_module, modes_module, *_baseline_code(ctx)), inputs,
        compute))


def plan_paths_stage(ctx, iteration: int, generated: StageOutputs, clustered: StageOutputs, fused: StageOutputs, maps,
                     planner: PlannerState, robots: pa.Table) -> StageOutputs:
    """Per robot an open ATSP tour over its tasks, the executed path (L_exec) and the views sampled along it."""
    from scanfleet.pipeline import _timed

    inputs = {"tasks": generated.hashes["tasks"], "assignment": clustered.hashes["assignment"], "robots": table_hash(robots),
              "occupancy": fused.hashes["occupancy_cells"]}
    config_json = _planning_config_json(ctx, "paths", "esdf", "robot", "bspline")

    def compute():
        states = robot_states(robots)
        _ensure_esdf(ctx, maps, planner, iteration, fused.key, robots)
        clocks = robots["time_s"].to_numpy()
        args = (planner.esdf, states, generated.table("tasks"), clustered.table("assignment"), ctx.config.paths, ctx.config.robot, clocks)
        if ctx.config.paths.trajectory_backend == "bspline":
            from scanfleet.stages.bspline import bspline_backend_registered

            with bspline_backend_registered(planner.esdf, ctx.config.bspline):
                plan = plan_paths(*args)
        else:
            plan = plan_paths(*args)
        new_robots = robots_table(plan.robot_states, clocks + plan.duration_s, robots["path_length_m"].to_numpy() + plan.path_length_m)
        times = _times([("T_sr", r, t) for r, t in enumerate(plan.timings["T_sr"])] + [("paths_shared", -1, plan.timings["graph_s"])])
        return {"tours": plan.tours, "trajectories": plan.trajectories, "next_views": plan.next_views, "robots": new_robots,
                "planning_times": times}, None

    from scanfleet.stages import bspline as bspline_module

    return _timed(ctx, iteration, "plan_paths", lambda: run_stage(
        ctx.store, iteration, "plan_paths", config_json, code_version(paths_module, bspline_module), inputs, compute))


def _recon_module():
    from scanfleet.stages import recon_tasks

    return recon_tasks


# -- the re-implemented baselines (ACAMS, MS3DSR): their config section and code join the keys of their runs only --

def _variant(ctx):
    from scanfleet.variants import get_variant

    return get_variant(ctx.config.variant)


def _baseline_sections(ctx) -> tuple[str, ...]:
    name = _variant(ctx).clustering
    return (name,) if name in ("acams", "ms3dsr") else ()


def _baseline_code(ctx) -> tuple:
    if not _baseline_sections(ctx):
        return ()
    from scanfleet.stages import acams, baselines, ms3dsr

    return (baselines, acams, ms3dsr)


def _surface_element_tasks(ctx, iteration: int, maps, planner: PlannerState, previous_key: str,
                           previous_tours: pa.Table | None) -> tuple[pa.Table, dict[str, pa.Table]]:
    """MS3DSR's tasks and its tables (surface elements, element visits carried on from the previous iteration)."""
    from scanfleet.stages.ms3dsr import surface_element_tasks, update_element_visits, visits_dict, visits_table

    cfg = ctx.config.ms3dsr
    visits: dict[int, int] = {}
    previous = ctx.store.outputs(iteration - 1, "generate_tasks") if iteration > 0 and previous_key else None
    if previous is not None and "surface_element_visits" in previous.hashes:
        visits = update_element_visits(visits_dict(previous.table("surface_element_visits")), previous.table("tasks"),
                                       previous_tours, cfg.task_id_base)
    out = surface_element_tasks(maps.occupancy, planner.esdf, cfg, ctx.config.frontiers, ctx.floor_z, ctx.config.robot,
                                ctx.config.sensor, visits)
    return out.tasks, {"surface_elements": out.elements, "surface_element_visits": visits_table(visits)}


def planning_time_rows(iteration: int, outputs: list[StageOutputs]) -> list[dict[str, Any]]:
    """Rows for timings.parquet under the paper's names (T_task, T_colla, T_sr summed over robots), as measured."""
    rows = []
    for out in outputs:
        times = out.table("planning_times").to_pydict()
        sums: dict[str, float] = {}
        for name, seconds in zip(times["name"], times["seconds"]):
            if name in ("T_task", "T_colla", "T_sr"):
                sums[name] = sums.get(name, 0.0) + seconds
        for name, seconds in sums.items():
            rows.append({"iteration": iteration, "stage": name, "wall_s": seconds, "cache_hit": out.cache_hit})
    return rows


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
