"""The Arrow schema of every artifact, in one place; units and frames live in the field metadata.

Conventions are those of `scanfleet.geometry`: world z up, metres; OpenCV cameras; poses are
camera-to-world; time in int64 nanoseconds; images as PNG bytes (depth as 16-bit millimetres).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pyarrow as pa

from scanfleet.errors import StoreError

SCHEMA_VERSION = "1"


def _f(name: str, dtype: pa.DataType, unit: str = "", frame: str = "", doc: str = "", nullable: bool = False) -> pa.Field:
    meta = {k: v for k, v in (("unit", unit), ("frame", frame), ("doc", doc)) if v}
    return pa.field(name, dtype, nullable=nullable, metadata=meta or None)


def _pose_fields(frame: str = "world") -> list[pa.Field]:
    """Camera-to-world pose as translation + unit quaternion (w, x, y, z)."""
    return [
        _f("tx", pa.float64(), "m", frame, "camera position"),
        _f("ty", pa.float64(), "m", frame),
        _f("tz", pa.float64(), "m", frame),
        _f("qw", pa.float64(), "", f"camera-to-{frame}, OpenCV camera", "rotation quaternion w"),
        _f("qx", pa.float64()),
        _f("qy", pa.float64()),
        _f("qz", pa.float64()),
    ]


def _schema(fields: list[pa.Field], doc: str) -> pa.Schema:
    return pa.schema(fields, metadata={"doc": doc, "schema_version": SCHEMA_VERSION})


FRAMES = _schema(
    [
        _f("robot", pa.int32(), doc="robot index, 0-based"),
        _f("frame_index", pa.int32(), doc="index of the frame within the run"),
        _f("time_ns", pa.int64(), "ns", doc="capture time"),
        *_pose_fields(),
        _f("width", pa.int32(), "px"),
        _f("height", pa.int32(), "px"),
        _f("fx", pa.float64(), "px"),
        _f("fy", pa.float64(), "px"),
        _f("cx", pa.float64(), "px"),
        _f("cy", pa.float64(), "px"),
        _f("rgb_png", pa.binary(), doc="8-bit RGB PNG"),
        _f("depth_png", pa.binary(), "mm", doc="16-bit PNG of z-depth in millimetres, 0 = invalid"),
        _f("instance_png", pa.binary(), doc="simulator only: 16-bit PNG of instance ids, read only by the simulated detector", nullable=True),
    ],
    "RGB-D frames with camera-to-world poses and pinhole intrinsics",
)

VIEWPOINTS = _schema(
    [
        _f("robot", pa.int32()),
        _f("order", pa.int32(), doc="order of the view within the robot's batch"),
        _f("time_ns", pa.int64(), "ns"),
        _f("x", pa.float64(), "m", "world"),
        _f("y", pa.float64(), "m", "world"),
        _f("z", pa.float64(), "m", "world"),
        _f("yaw", pa.float64(), "rad", "world", "about world z from +x"),
        _f("pitch", pa.float64(), "rad", "world", "positive looks up"),
    ],
    "views requested from the frame source",
)

TSDF_VOXELS = _schema(
    [
        _f("ix", pa.int32(), "voxel", "world", "voxel index along x (position = index * voxel_size)"),
        _f("iy", pa.int32(), "voxel", "world"),
        _f("iz", pa.int32(), "voxel", "world"),
        _f("tsdf", pa.float32(), "truncation units", doc="signed distance divided by the truncation distance"),
        _f("weight", pa.float32()),
        _f("r", pa.uint8()),
        _f("g", pa.uint8()),
        _f("b", pa.uint8()),
    ],
    "TSDF voxels with positive weight (snapshot of the VoxelBlockGrid)",
)

OCCUPANCY_CELLS = _schema(
    [
        _f("i", pa.int32(), "cell", "grid", "index along x from the grid origin"),
        _f("j", pa.int32(), "cell", "grid"),
        _f("k", pa.int32(), "cell", "grid"),
        _f("log_odds", pa.float32()),
        _f("state", pa.int8(), doc="1 free, 2 occupied (unknown cells are not stored)"),
    ],
    "observed cells of the occupancy grid; grid origin, resolution and shape in the metadata",
)

MESH_VERTICES = _schema(
    [
        _f("x", pa.float32(), "m", "world"),
        _f("y", pa.float32(), "m", "world"),
        _f("z", pa.float32(), "m", "world"),
        _f("r", pa.uint8()),
        _f("g", pa.uint8()),
        _f("b", pa.uint8()),
    ],
    "vertices of the TSDF mesh",
)

MESH_TRIANGLES = _schema(
    [_f("v0", pa.int32()), _f("v1", pa.int32()), _f("v2", pa.int32())],
    "triangles of the TSDF mesh, as vertex indices",
)

TIMINGS = _schema(
    [
        _f("iteration", pa.int32()),
        _f("stage", pa.string()),
        _f("wall_s", pa.float64(), "s"),
        _f("cache_hit", pa.bool_()),
    ],
    "wall time of each stage of an iteration and whether it came from the cache",
)

METRICS = _schema(
    [
        _f("name", pa.string()),
        _f("value", pa.float64()),
        _f("unit", pa.string()),
        _f("doc", pa.string()),
    ],
    "run metrics in long form",
)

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
        _f("kind", pa.string(), doc="'exploration' or 'reconstruction'"),
        _f("x", pa.float64(), "m", "world", "viewpoint position"),
        _f("y", pa.float64(), "m", "world"),
        _f("z", pa.float64(), "m", "world"),
        _f("yaw", pa.float64(), "rad", "world", "about world z from +x"),
        _f("pitch", pa.float64(), "rad", "world", "positive looks up"),
        _f("gain", pa.float64(), doc="exploration: frontier cells the viewpoint sees; reconstruction: g(v) = sum sigma_k exp(-0.5 d_vk)"),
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

FRONTIER_CELLS = _schema(
    [
        _f("i", pa.int32(), "cell", "grid"),
        _f("j", pa.int32(), "cell", "grid"),
        _f("k", pa.int32(), "cell", "grid"),
        _f("frontier", pa.bool_(), doc="whether the cell is a frontier cell"),
        _f("label", pa.int64(), doc="frontier cluster id, -1 for none"),
        _f("member_index", pa.int32(), doc="position of the cell in its cluster's cell list, -1 for none"),
        _f("visits", pa.uint8(), doc="times a viewpoint of the cell's cluster was reached"),
    ],
    "planner state: every cell that is a frontier or was visited (grid geometry, next id, band in the metadata)",
)

FRONTIER_CLUSTERS = _schema(
    [
        _f("cluster_id", pa.int64()),
        _f("cx", pa.float64(), "m", "world", "cluster centre"),
        _f("cy", pa.float64(), "m", "world"),
        _f("cz", pa.float64(), "m", "world"),
        _f("has_viewpoint", pa.bool_()),
        _f("x", pa.float64(), "m", "world", "cached best viewpoint"),
        _f("y", pa.float64(), "m", "world"),
        _f("z", pa.float64(), "m", "world"),
        _f("yaw", pa.float64(), "rad", "world"),
        _f("pitch", pa.float64(), "rad", "world"),
        _f("gain", pa.float64(), "cells"),
        _f("candidates_key", pa.binary(), doc="which candidate viewpoints were valid when the viewpoint was chosen", nullable=True),
        _f("pending", pa.bool_(), doc="to be rebuilt at the next update (visited)"),
    ],
    "planner state: frontier clusters with their cached viewpoints",
)

ROBOTS = _schema(
    [
        _f("robot", pa.int32()),
        _f("x", pa.float64(), "m", "world", "camera position"),
        _f("y", pa.float64(), "m", "world"),
        _f("z", pa.float64(), "m", "world"),
        _f("yaw", pa.float64(), "rad", "world"),
        _f("pitch", pa.float64(), "rad", "world"),
        _f("time_s", pa.float64(), "s", doc="robot clock since the start of the run"),
        _f("path_length_m", pa.float64(), "m", doc="distance driven since the start of the run"),
    ],
    "state of each robot after the iteration's motion",
)

PLANNING_TIMES = _schema(
    [
        _f("name", pa.string(), doc="T_task, T_colla or T_sr (the paper's names) or a part of them"),
        _f("robot", pa.int32(), doc="robot for per-robot times (T_sr), -1 otherwise"),
        _f("seconds", pa.float64(), "s"),
    ],
    "planning times measured when the stage was computed",
)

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

SEGMENT_STATE_INSTANCES = _schema(
    [
        _f("instance_id", pa.int32()),
        _f("feature_sum", pa.list_(pa.float32()), doc="evidence-weighted sum of the fused proposal features"),
        _f("evidence", pa.float64(), doc="sum of the fusion weights"),
        _f("detections", pa.int32(), doc="number of 2D proposals fused"),
    ],
    "segmentation state: one row per instance (restores SegmentState with segment_instance_voxels)",
)

SEGMENT_KEYFRAMES = _schema(
    [
        _f("robot", pa.int32()),
        _f("frame_index", pa.int32()),
        _f("time_ns", pa.int64(), "ns"),
        _f("x", pa.float64(), "m", "world", "camera position"),
        _f("y", pa.float64(), "m", "world"),
        _f("z", pa.float64(), "m", "world"),
        _f("dx", pa.float64(), "", "world", "unit viewing direction (camera +z)"),
        _f("dy", pa.float64(), "", "world"),
        _f("dz", pa.float64(), "", "world"),
    ],
    "segmentation state: every frame segmented so far (keyframes; a later frame near one of them in position and "
    "viewing direction adds no view and is skipped)",
)

SEGMENT_REPORT = _schema(
    [
        _f("iteration", pa.int32()),
        _f("proposer", pa.string(), doc="the proposer that ran ('sim', 'packaged', 'clip')"),
        _f("frames", pa.int32(), doc="frames the iteration brought"),
        _f("keyframes", pa.int32(), doc="frames segmented (the others added no view)"),
        _f("proposals", pa.int32(), doc="2D proposals of the keyframes"),
        _f("propose_s", pa.float64(), "s", doc="wall time of the proposer over the keyframes (differs between runs)"),
        _f("seconds_per_keyframe", pa.float64(), "s", doc="propose_s / keyframes (0 without keyframes)"),
    ],
    "what the segment stage did in one iteration: frames, keyframes segmented, proposer time",
)

SURFACE_POINTS = _schema(
    [
        _f("x", pa.float32(), "m", "world"),
        _f("y", pa.float32(), "m", "world"),
        _f("z", pa.float32(), "m", "world"),
    ],
    "surface points S the segmentation fuses onto (0.05 m voxel centres)",
)

GAUSSIANS = _schema(
    [
        _f("x", pa.float32(), "m", "world", "mean"),
        _f("y", pa.float32(), "m", "world"),
        _f("z", pa.float32(), "m", "world"),
        _f("log_scale_0", pa.float32(), "log m"),
        _f("log_scale_1", pa.float32(), "log m"),
        _f("log_scale_2", pa.float32(), "log m"),
        _f("rot_w", pa.float32(), doc="rotation quaternion (unnormalised), w first"),
        _f("rot_x", pa.float32()),
        _f("rot_y", pa.float32()),
        _f("rot_z", pa.float32()),
        _f("opacity_logit", pa.float32()),
        _f("f_dc_0", pa.float32(), doc="degree-0 SH coefficient of red"),
        _f("f_dc_1", pa.float32()),
        _f("f_dc_2", pa.float32()),
        _f("f_rest", pa.list_(pa.float32()), doc="higher SH bands, channel-major (3 x (K-1)); empty for degree 0"),
    ],
    "the global 3DGS map's raw parameters (SH degree in the metadata)",
)

OCCUPIED_VOXELS = _schema(
    [
        _f("ix", pa.int32(), "voxel", "world", "voxel index (position = index * voxel_size)"),
        _f("iy", pa.int32(), "voxel", "world"),
        _f("iz", pa.int32(), "voxel", "world"),
        _f("x", pa.float64(), "m", "world", "mean observed surface point: S"),
        _f("y", pa.float64(), "m", "world"),
        _f("z", pa.float64(), "m", "world"),
        _f("uncertainty", pa.float64(), doc="mean projection loss L_proj = L_color + 0.5 L_depth: U_gs"),
        _f("count", pa.int64(), doc="observations averaged"),
        _f("sum_x", pa.float64(), "m", "world", "sums behind the means, for an exact resume"),
        _f("sum_y", pa.float64(), "m", "world"),
        _f("sum_z", pa.float64(), "m", "world"),
        _f("loss_sum", pa.float64()),
    ],
    "H_occ: hashed occupied voxels with the cached 3DGS loss (surface points S and uncertainty U_gs)",
)

TRAINING_LOG = _schema(
    [
        _f("kind", pa.string(), doc="seed, step, densify, prune or summary"),
        _f("step", pa.int32()),
        _f("frame_id", pa.int32()),
        _f("loss", pa.float64()),
        _f("color_l1", pa.float64()),
        _f("depth_l1", pa.float64(), "m"),
        _f("psnr", pa.float64(), "dB"),
        _f("n_gaussians", pa.int64()),
        _f("n_added", pa.int64()),
        _f("n_pruned", pa.int64()),
        _f("seconds", pa.float64(), "s"),
    ],
    "update_gaussians training log: one row per seeding, Adam step and opacity pruning",
)

PRUNE_LOG = _schema(
    [
        _f("frames_seen", pa.int64(), doc="frames in the map when the pass ran"),
        _f("surface_points", pa.int64(), doc="TSDF surface points in the KD-tree"),
        _f("n_before", pa.int64()),
        _f("n_pruned", pa.int64(), doc="Gaussians farther than prune.max_distance from the TSDF surface"),
        _f("n_after", pa.int64()),
    ],
    "one ASH-guided pruning pass",
)

POIS = _schema(
    [
        _f("instance_id", pa.int64(), doc="reconstruction instance of the POI; -1 for the surface source (no instances)"),
        _f("poi_index", pa.int32(), doc="order in which the POI was picked within its instance (0 = most uncertain)"),
        _f("x", pa.float64(), "m", "world", "POI position (a downsampled surface point)"),
        _f("y", pa.float64(), "m", "world"),
        _f("z", pa.float64(), "m", "world"),
        _f("uncertainty", pa.float64(), doc="surface uncertainty sigma of the POI (from U_gs)"),
        _f("task_id", pa.int64(), doc="reconstruction task made from the POI's best viewpoint; -1 when none"),
        _f("gain", pa.float64(), doc="g(v) of that viewpoint (sum of sigma_k exp(-0.5 d_vk)); 0 when none"),
        _f("n_candidates", pa.int32(), doc="candidate viewpoints of the POI in reachable free space"),
    ],
    "points of interest of the reconstruction tasks, one row per POI",
)

MODES = _schema(
    [
        _f("robot", pa.int32(), doc="robot index, 0-based"),
        _f("mode", pa.string(), doc="'exploration' or 'reconstruction'"),
        _f("n_exp_local", pa.int32(), "tasks", doc="exploration tasks within d_local of the robot (ACAMS: in its tour)"),
        _f("n_rec_local", pa.int32(), "tasks", doc="reconstruction tasks within d_local of the robot (ACAMS: in its tour)"),
        _f("score", pa.int32(), "tasks", doc="n_exp_local - n_rec_local"),
        _f("rank", pa.int32(), doc="position in the ranking, 0 = first to explore"),
    ],
    "mode of each robot for this iteration, with the counts that decided it",
)

SURFACE_ELEMENTS = _schema(
    [
        _f("element_id", pa.int64(), doc="lattice cell and normal sector of the element (stable while the grid is)"),
        _f("x", pa.float64(), "m", "world", "mean of the element's surface-frontier cell centres"),
        _f("y", pa.float64(), "m", "world"),
        _f("z", pa.float64(), "m", "world"),
        _f("nx", pa.float64(), "", "world", "unit surface normal, toward the observed free side"),
        _f("ny", pa.float64(), "", "world"),
        _f("nz", pa.float64(), "", "world"),
        _f("n_cells", pa.int32(), "cells", doc="surface-frontier cells of the element"),
        _f("n_candidates", pa.int32(), doc="candidate viewpoints along the normal in reachable free space"),
        _f("task_id", pa.int64(), doc="task made from the element's best viewpoint; -1 when none"),
    ],
    "MS3DSR surface elements: occupied cells next to the frontier of the known space, grouped, with a normal",
)

POI_VISITS = _schema(
    [
        _f("x", pa.float64(), "m", "world", "position of a POI whose reconstruction task a robot reached"),
        _f("y", pa.float64(), "m", "world"),
        _f("z", pa.float64(), "m", "world"),
        _f("uncertainty", pa.float64(), doc="the POI's surface uncertainty when its task was made"),
        _f("iteration", pa.int32(), doc="iteration whose plan reached the task"),
    ],
    "reconstruction planner state (recon_tasks.max_poi_visits): one row per POI visit, in the order made",
)

SURFACE_ELEMENT_VISITS = _schema(
    [
        _f("element_id", pa.int64()),
        _f("visits", pa.int32(), doc="times a robot reached a viewpoint of the element"),
    ],
    "MS3DSR planner state: how often each surface element's viewpoint was reached",
)

ROBOT_ACTIVITY = _schema(
    [
        _f("iteration", pa.int32()),
        _f("robot", pa.int32(), doc="robot index, 0-based"),
        _f("mode", pa.string(), doc="'exploration' or 'reconstruction' (assign_modes), 'pooled' when modes are off"),
        _f("exp_tasks_assigned", pa.int32(), "tasks", doc="exploration tasks the robot was given"),
        _f("rec_tasks_assigned", pa.int32(), "tasks", doc="reconstruction tasks the robot was given"),
        _f("exp_tasks_reached", pa.int32(), "tasks", doc="exploration tasks its executed path reached"),
        _f("rec_tasks_reached", pa.int32(), "tasks", doc="reconstruction tasks its executed path reached"),
        _f("rec_tasks_unreachable", pa.int32(), "tasks", doc="reconstruction tasks dropped from its tour as unreachable"),
        _f("rec_tasks_not_reached", pa.int32(), "tasks", doc="reconstruction tasks in its tour left for a later iteration (past L_exec)"),
        _f("rec_tasks_generated", pa.int32(), "tasks", doc="reconstruction tasks generated this iteration (whole fleet)"),
        _f("rec_tasks_unassigned", pa.int32(), "tasks", doc="of those, given to no robot (whole fleet)"),
        _f("idle", pa.bool_(), doc="no task given and no motion this iteration"),
        _f("duration_s", pa.float64(), "s", doc="time of this iteration's motion"),
        _f("moving_s", pa.float64(), "s", doc="time the robot's position changed"),
        _f("turning_s", pa.float64(), "s", doc="time it stood still while yaw or pitch turned"),
        _f("length_m", pa.float64(), "m", doc="distance driven"),
        _f("mean_speed", pa.float64(), "m/s", doc="length_m / duration_s (0 when still)"),
        _f("max_speed", pa.float64(), "m/s", doc="largest speed between consecutive trajectory rows"),
        _f("max_acceleration", pa.float64(), "m/s^2", doc="largest |dv/dt| between consecutive row intervals (divided differences)"),
        _f("views", pa.int32(), "views", doc="views planned along its trajectory (the run's view budget may keep fewer)"),
    ],
    "what each robot did in each iteration: mode, tasks taken and reached, time moving vs turning, speeds (final/robot_activity)",
)

ARTIFACTS: dict[str, pa.Schema] = {
    "frames": FRAMES,
    "viewpoints": VIEWPOINTS,
    "tsdf_voxels": TSDF_VOXELS,
    "occupancy_cells": OCCUPANCY_CELLS,
    "mesh_vertices": MESH_VERTICES,
    "mesh_triangles": MESH_TRIANGLES,
    "timings": TIMINGS,
    "metrics": METRICS,
    "frontiers": FRONTIERS,
    "tasks": TASKS,
    "assignment": ASSIGNMENT,
    "tours": TOURS,
    "trajectories": TRAJECTORIES,
    "frontier_cells": FRONTIER_CELLS,
    "frontier_clusters": FRONTIER_CLUSTERS,
    "robots": ROBOTS,
    "planning_times": PLANNING_TIMES,
    "segment_instances": SEGMENT_INSTANCES,
    "segment_instance_points": SEGMENT_INSTANCE_POINTS,
    "segment_rec_instances": SEGMENT_REC_INSTANCES,
    "segment_instance_voxels": SEGMENT_INSTANCE_VOXELS,
    "segment_state_instances": SEGMENT_STATE_INSTANCES,
    "segment_keyframes": SEGMENT_KEYFRAMES,
    "segment_report": SEGMENT_REPORT,
    "surface_points": SURFACE_POINTS,
    "gaussians": GAUSSIANS,
    "occupied_voxels": OCCUPIED_VOXELS,
    "training_log": TRAINING_LOG,
    "prune_log": PRUNE_LOG,
    "pois": POIS,
    "modes": MODES,
    "surface_elements": SURFACE_ELEMENTS,
    "surface_element_visits": SURFACE_ELEMENT_VISITS,
    "poi_visits": POI_VISITS,
    "robot_activity": ROBOT_ACTIVITY,
}


def make_table(artifact: str, columns: dict[str, Any], metadata: dict[str, str] | None = None) -> pa.Table:
    """Build a table of the named artifact from column arrays, cast to its schema, with extra metadata."""
    schema = ARTIFACTS[artifact]
    missing = [f.name for f in schema if f.name not in columns and not f.nullable]
    extra = sorted(set(columns) - set(schema.names))
    if missing or extra:
        raise StoreError(f"artifact {artifact!r}: missing columns {missing}, unexpected columns {extra}")
    length = None
    arrays = []
    for f in schema:
        values = columns.get(f.name)
        if values is None:
            if length is None:
                length = len(next(iter(v for v in columns.values() if v is not None)))
            arrays.append(pa.nulls(length, f.type))
            continue
        if isinstance(values, np.ndarray):
            arrays.append(pa.array(values.astype(f.type.to_pandas_dtype(), copy=False) if pa.types.is_primitive(f.type)
                                   else values.tolist(), type=f.type))
        else:
            arrays.append(pa.array(values, type=f.type))
        length = len(arrays[-1])
    meta = dict(schema.metadata or {})
    meta.update({k.encode(): v.encode() for k, v in (metadata or {}).items()})
    return pa.Table.from_arrays(arrays, schema=schema.with_metadata(meta))


def empty_table(artifact: str, metadata: dict[str, str] | None = None) -> pa.Table:
    """A zero-row table of the named artifact."""
    schema = ARTIFACTS[artifact]
    meta = dict(schema.metadata or {})
    meta.update({k.encode(): v.encode() for k, v in (metadata or {}).items()})
    return schema.empty_table().replace_schema_metadata(meta)


def table_metadata(table: pa.Table) -> dict[str, str]:
    """The table's schema metadata as a str dict."""
    return {k.decode(): v.decode() for k, v in (table.schema.metadata or {}).items()}
