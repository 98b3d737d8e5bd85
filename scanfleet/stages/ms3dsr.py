"""MS3DSR, re-implemented: Hardouin et al. 2023, *A Multirobot System for 3-D Surface Reconstruction With
Centralized and Distributed Architectures* (IEEE T-RO). No public code exists; this follows the paper's
centralized architecture at the level of detail our loop has.

Taken from the paper:

- surface-element-driven viewpoint generation: the surface frontier is the part of the reconstructed surface
  that borders unexplored space; it is grouped into surface elements, each with a position and a normal, and
  each element gets a viewpoint on its normal at viewing distance, looking back at it, in free space
  (`surface_elements`, `element_viewpoints`); a viewpoint's gain is the number of surface-frontier cells it sees
  (frustum and occlusion), and elements whose viewpoint was reached `ms3dsr.max_visits` times without the
  frontier clearing are given up (`update_element_visits`, the paper's handling of unobservable frontiers);
- the multi-agent next-best-view routing with TSP-greedy allocation: robots greedily take their next best
  viewpoint by the utility g exp(-lambda c) (gain g, travel time c from the robot's last viewpoint so far), the
  best (robot, viewpoint) pair first, one at a time, with the gains of the viewpoints that overlap a taken one
  discounted (they would see much the same surface), until each robot has `ms3dsr.max_viewpoints_per_robot`;
  then each robot's viewpoints are ordered by a TSP (`scanfleet.stages.paths.plan_paths`, as for every variant).

Our simplifications:

- the surface, as in MS3DSR, is the TSDF's (`ms3dsr.surface = "tsdf"`, the default): the vertices of its
  marching-cubes mesh with their normals, averaged per `ms3dsr.surface_sample` voxel and turned toward the known
  free side; a surface-frontier point is one whose occupancy cell lies within one cell (26-neighbourhood) of a 3D
  frontier cell (known free with an unknown face neighbour): the reconstructed surface where it meets the
  unexplored. `ms3dsr.surface = "occupancy"` keeps the earlier stand-in: occupied 0.1 m cells next to a frontier
  cell, normals the mean direction to their free 26-neighbours. Elements are the points of one
  `ms3dsr.element_size` lattice cell and one of `ms3dsr.normal_sectors` sectors of the horizontal normal, so an
  element keeps its id (`element_id`) while the surface there is the same;
- ground robots: the camera stays at its height, so the viewpoint lies on the horizontal part of the normal
  (distances `ms3dsr.view_distances`, and the normal turned by `ms3dsr.view_angle_offsets_deg` when the point on
  it is not in reachable free space; the candidate seeing most wins), pitched toward the element within the
  camera's limits; elements whose normal is near vertical (floors, ceilings, table tops) are left out, and only
  elements in the frontier height band are used;
- synchronous replanning every L_exec metres, like V1-V6; the overlap between viewpoints is judged by distance
  and heading (`ms3dsr.overlap_radius`, 60 degrees) instead of by their shared visible surface.
"""

from __future__ import annotations

import logging
import math
import time
from typing import NamedTuple

import numpy as np
import pyarrow as pa
from scipy import ndimage
from scipy.spatial import cKDTree

from scanfleet.config import FrontierConfig, Ms3dsrConfig, PathConfig, ReconTaskConfig, RobotConfig, SensorConfig
from scanfleet.geometry import wrap_angle
from scanfleet.schema import empty_table, make_table
from scanfleet.stages.baselines import BaselineAssignment, assignment_table, robot_task_costs
from scanfleet.stages.esdf import Esdf
from scanfleet.stages.frontiers import frontier_band, frontier_flags
from scanfleet.stages.occupancy import OccupancyGrid
from scanfleet.stages.recon_tasks import best_viewpoints, viewpoint_positions_free

log = logging.getLogger(__name__)

_OFFSETS26 = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1) if (i, j, k) != (0, 0, 0)])
OVERLAP_YAW = math.radians(60.0)


class SurfaceElements(NamedTuple):
    """Elements: ids (E,), positions (E, 3) m, unit normals (E, 3), cell counts (E,); and every surface-frontier
    cell centre (M, 3) m of the band (the targets of the gains)."""

    element_id: np.ndarray
    position: np.ndarray
    normal: np.ndarray
    n_cells: np.ndarray
    frontier_points: np.ndarray


class Ms3dsrTasks(NamedTuple):
    """Tasks (schema `tasks`), surface elements (schema `surface_elements`) and timings (seconds, counts)."""

    tasks: pa.Table
    elements: pa.Table
    timings: dict[str, float]


def _near_frontier(grid: OccupancyGrid, k_range: tuple[int, int] | None) -> np.ndarray:
    """(nx, ny, nz) bool: cells within one cell (26-neighbourhood) of a 3D frontier cell, in the z-layer range."""
    frontier = frontier_flags(grid, np.zeros(3, np.int64), np.array(grid.shape) - 1, 6)
    near = ndimage.binary_dilation(frontier, structure=np.ones((3, 3, 3), bool))
    if k_range is not None:
        near[:, :, :max(k_range[0], 0)] = False
        near[:, :, k_range[1] + 1:] = False
    return near


def surface_frontier_cells(grid: OccupancyGrid, k_range: tuple[int, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Surface-frontier cells (M, 3) (occupied, within one cell of a 3D frontier cell) in the inclusive z-layer range,
    and their unit normals (M, 3) toward their free neighbours (zero when they have none)."""
    occupied = grid.observed & (grid.log_odds > grid.cfg.occupied_threshold)
    cells = np.argwhere(occupied & _near_frontier(grid, k_range))
    free = np.pad(grid.observed & ~occupied, 1, constant_values=False)
    normals = np.zeros((len(cells), 3))
    for o in _OFFSETS26:
        n = cells + 1 + o
        normals += free[n[:, 0], n[:, 1], n[:, 2]][:, None] * (o / np.linalg.norm(o))
    norm = np.linalg.norm(normals, axis=1)
    normals[norm > 0] /= norm[norm > 0, None]
    return cells, normals


def tsdf_surface_frontier(grid: OccupancyGrid, vertices: np.ndarray, normals: np.ndarray, sample: float,
                          k_range: tuple[int, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Surface-frontier points of the TSDF surface: its vertices (V, 3) m with unit normals (V, 3), averaged per
    `sample`-metre voxel, kept where their occupancy cell lies within one cell of a 3D frontier cell (in the z-layer
    range); normals turned toward the known free side. Returns points (M, 3) and unit normals (M, 3)."""
    vertices, normals = np.asarray(vertices, float).reshape(-1, 3), np.asarray(normals, float).reshape(-1, 3)
    if not len(vertices):
        return np.zeros((0, 3)), np.zeros((0, 3))
    near_frontier = _near_frontier(grid, k_range)
    cells = grid.world_to_cell(vertices)
    inside = grid.inside(cells)
    keep = np.zeros(len(vertices), bool)
    keep[inside] = near_frontier[cells[inside, 0], cells[inside, 1], cells[inside, 2]]
    if not keep.any():
        return np.zeros((0, 3)), np.zeros((0, 3))
    v, n = vertices[keep], normals[keep]
    _, inverse, counts = np.unique(np.floor(v / sample).astype(np.int64), axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    points = np.stack([np.bincount(inverse, weights=v[:, i]) for i in range(3)], axis=1) / counts[:, None]
    mean_n = np.stack([np.bincount(inverse, weights=n[:, i]) for i in range(3)], axis=1)
    length = np.linalg.norm(mean_n, axis=1)
    ok = length > 1e-9
    points, mean_n = points[ok], mean_n[ok] / length[ok, None]
    # the marching-cubes normals' sign is not guaranteed: point them at the side the grid knows as free (the share
    # of known free cells in a 3 x 3 x 3 window 1.5 cells out on either side; ties keep the sign)
    free = (grid.observed & ~(grid.log_odds > grid.cfg.occupied_threshold)).astype(np.float32)
    free_share = ndimage.uniform_filter(free, size=3, mode="constant")

    def share_at(p):
        c = grid.world_to_cell(p)
        out = np.zeros(len(c))
        i = grid.inside(c)
        out[i] = free_share[c[i, 0], c[i, 1], c[i, 2]]
        return out

    step = 1.5 * grid.resolution
    flip = share_at(points - step * mean_n) > share_at(points + step * mean_n)
    mean_n[flip] *= -1.0
    return points, mean_n


def surface_elements(grid: OccupancyGrid, cfg: Ms3dsrConfig, k_range: tuple[int, int] | None = None,
                     visits: dict[int, int] | None = None,
                     surface: tuple[np.ndarray, np.ndarray] | None = None) -> SurfaceElements:
    """Group the surface-frontier points into elements (see the module docs); elements visited max_visits times are
    dropped, and at most max_elements are kept, the largest first (ties: the lower id). `surface`: the TSDF's
    surface-frontier points and normals (tsdf_surface_frontier); None takes the occupancy grid's cells."""
    if surface is None:
        cells, normals = surface_frontier_cells(grid, k_range)
        points = grid.cell_centers(cells)
    else:
        points, normals = surface
    horizontal = np.linalg.norm(normals[:, :2], axis=1)
    tilt = np.arctan2(np.abs(normals[:, 2]), horizontal)
    keep = (horizontal > 1e-9) & (tilt <= math.radians(cfg.max_normal_tilt_deg))
    c, n = points[keep], normals[keep]
    empty = SurfaceElements(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, np.int64), points)
    if not len(c):
        return empty
    heading = np.mod(np.arctan2(n[:, 1], n[:, 0]), 2.0 * math.pi)
    sector = np.minimum((heading / (2.0 * math.pi / cfg.normal_sectors)).astype(np.int64), cfg.normal_sectors - 1)
    lattice = np.floor((c - grid.origin) / cfg.element_size).astype(np.int64)
    dims = np.ceil(np.array(grid.shape) * grid.resolution / cfg.element_size).astype(np.int64) + 1
    key = ((lattice[:, 0] * dims[1] + lattice[:, 1]) * dims[2] + lattice[:, 2]) * cfg.normal_sectors + sector
    ids, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    position = np.stack([np.bincount(inverse, weights=c[:, i]) for i in range(3)], axis=1) / counts[:, None]
    normal = np.stack([np.bincount(inverse, weights=n[:, i]) for i in range(3)], axis=1)
    length = np.linalg.norm(normal, axis=1)
    ok = (counts >= cfg.min_element_cells) & (np.linalg.norm(normal[:, :2], axis=1) > 1e-9)
    if visits and cfg.max_visits:
        ok &= np.array([visits.get(int(i), 0) < cfg.max_visits for i in ids], bool)
    order = np.flatnonzero(ok)
    order = order[np.lexsort((ids[order], -counts[order]))][:cfg.max_elements]
    order = np.sort(order)
    if not len(order):
        return empty
    return SurfaceElements(ids[order], position[order], normal[order] / length[order, None], counts[order].astype(np.int64),
                           points)


def element_candidates(elements: SurfaceElements, esdf: Esdf, grid: OccupancyGrid, cfg: Ms3dsrConfig,
                       robot_cfg: RobotConfig) -> list[np.ndarray]:
    """Per element its candidate viewpoints (C_e, 5): on its horizontal normal (turned by the angle offsets) at the
    view distances, at camera height, in reachable known free space, looking at the element (pitch within limits)."""
    E = len(elements.element_id)
    if not E:
        return []
    heading = np.arctan2(elements.normal[:, 1], elements.normal[:, 0])
    dist = np.asarray(cfg.view_distances, float)
    offsets = np.radians(np.asarray(cfg.view_angle_offsets_deg, float))
    d_grid, a_grid = np.meshgrid(dist, offsets, indexing="ij")
    d_flat, a_flat = d_grid.ravel(), a_grid.ravel()
    angle = heading[:, None] + a_flat[None, :]  # (E, K)
    xy = elements.position[:, None, :2] + d_flat[None, :, None] * np.stack([np.cos(angle), np.sin(angle)], axis=2)
    ok = viewpoint_positions_free(xy.reshape(-1, 2), esdf, grid).reshape(xy.shape[:2])
    z = esdf.camera_z
    to_element = elements.position[:, None, :2] - xy
    yaw = np.arctan2(to_element[..., 1], to_element[..., 0])
    pitch = np.clip(np.arctan2(elements.position[:, None, 2] - z, np.linalg.norm(to_element, axis=2)),
                    math.radians(robot_cfg.pitch_min_deg), math.radians(robot_cfg.pitch_max_deg))
    out = []
    for e in range(E):
        q = np.flatnonzero(ok[e])
        out.append(np.stack([xy[e, q, 0], xy[e, q, 1], np.full(len(q), z), yaw[e, q], pitch[e, q]], axis=1))
    return out


def surface_element_tasks(grid: OccupancyGrid, esdf: Esdf, cfg: Ms3dsrConfig, frontier_cfg: FrontierConfig, floor_z: float,
                          robot_cfg: RobotConfig, sensor: SensorConfig, visits: dict[int, int] | None = None,
                          tsdf_surface: tuple[np.ndarray, np.ndarray] | None = None) -> Ms3dsrTasks:
    """MS3DSR's tasks: one viewpoint per surface element, the candidate seeing most surface-frontier points near it.

    Tasks have kind 'exploration', ids ms3dsr.task_id_base + k, frontier_cluster = the element id, gain and n_cells
    the number of surface-frontier points seen (within gain_radius of the element); `visits` maps element ids to the
    times their viewpoint was reached. `tsdf_surface`: the TSDF mesh's vertices (V, 3) and vertex normals (V, 3),
    used when ms3dsr.surface is 'tsdf' (else, or when None, the occupancy grid's occupied cells).
    """
    t0 = time.perf_counter()
    k_range = frontier_band(grid, frontier_cfg, floor_z)
    surface = None
    if cfg.surface == "tsdf" and tsdf_surface is None:
        log.info("MS3DSR: no TSDF surface given; the surface frontier comes from the occupancy grid")
    if cfg.surface == "tsdf" and tsdf_surface is not None:
        surface = tsdf_surface_frontier(grid, tsdf_surface[0], tsdf_surface[1], cfg.surface_sample, k_range)
    elements = surface_elements(grid, cfg, k_range, visits, surface)
    t1 = time.perf_counter()
    candidates = element_candidates(elements, esdf, grid, cfg, robot_cfg)
    best: list = []
    n_rays = 0
    if len(candidates):
        tree = cKDTree(elements.frontier_points)
        near = tree.query_ball_point(elements.position, cfg.gain_radius)
        targets = [elements.frontier_points[np.sort(np.asarray(nb, np.int64))] for nb in near]
        gain_cfg = ReconTaskConfig(gain_decay=0.0, max_gain_points=cfg.max_gain_points, ray_step_cells=cfg.ray_step_cells,
                                   min_gain=max(cfg.min_gain - 1e-9, 0.0))
        best, n_rays = best_viewpoints(candidates, targets, [np.ones(len(t)) for t in targets], grid, sensor, gain_cfg)
    t2 = time.perf_counter()
    rows = []
    task_of_element = np.full(len(elements.element_id), -1, np.int64)
    for e, (vp, gain, n_visible) in enumerate(best):
        if vp is None or gain < cfg.min_gain:
            continue
        task_of_element[e] = cfg.task_id_base + len(rows)
        rows.append((task_of_element[e], vp, gain, n_visible, int(elements.element_id[e])))
    if rows:
        vps = np.stack([r[1] for r in rows])
        tasks = make_table("tasks", {
            "task_id": np.array([r[0] for r in rows], np.int64), "kind": ["exploration"] * len(rows),
            "x": vps[:, 0], "y": vps[:, 1], "z": vps[:, 2], "yaw": vps[:, 3], "pitch": vps[:, 4],
            "gain": np.array([r[2] for r in rows], float), "frontier_cluster": np.array([r[4] for r in rows], np.int64),
            "n_cells": np.array([r[3] for r in rows], np.int32)})
    else:
        tasks = empty_table("tasks")
    if len(elements.element_id):
        table = make_table("surface_elements", {
            "element_id": elements.element_id, "x": elements.position[:, 0], "y": elements.position[:, 1],
            "z": elements.position[:, 2], "nx": elements.normal[:, 0], "ny": elements.normal[:, 1], "nz": elements.normal[:, 2],
            "n_cells": elements.n_cells.astype(np.int32), "n_candidates": np.array([len(c) for c in candidates], np.int32),
            "task_id": task_of_element})
    else:
        table = empty_table("surface_elements")
    timings = {"elements_s": t1 - t0, "viewpoints_s": t2 - t1, "n_surface_frontier_cells": float(len(elements.frontier_points)),
               "n_elements": float(len(elements.element_id)), "n_rays": float(n_rays), "n_tasks": float(tasks.num_rows)}
    log.debug("MS3DSR: %d surface-frontier cells, %d elements, %d tasks in %.0f ms", len(elements.frontier_points),
              len(elements.element_id), tasks.num_rows, 1e3 * (t2 - t0))
    return Ms3dsrTasks(tasks, table, timings)


# ---------------------------------------------------------------------------------------------
# Visits of the elements' viewpoints (planner state carried between iterations)
# ---------------------------------------------------------------------------------------------

def visits_dict(table: pa.Table | None) -> dict[int, int]:
    """A `surface_element_visits` table as {element_id: visits}."""
    if table is None or table.num_rows == 0:
        return {}
    return dict(zip(table["element_id"].to_pylist(), table["visits"].to_pylist()))


def update_element_visits(visits: dict[int, int], tasks: pa.Table | None, tours: pa.Table | None,
                          task_id_base: int) -> dict[int, int]:
    """visits plus one for the element of each MS3DSR task (id >= task_id_base) of `tasks` that `tours` marks reached."""
    out = dict(visits)
    if tasks is None or tours is None or not tasks.num_rows or not tours.num_rows:
        return out
    element_of = dict(zip(tasks["task_id"].to_pylist(), tasks["frontier_cluster"].to_pylist()))
    reached = tours.filter(tours["reached"])["task_id"].to_pylist()
    for task_id in reached:
        if task_id >= task_id_base and task_id in element_of:
            element = int(element_of[task_id])
            out[element] = out.get(element, 0) + 1
    return out


def visits_table(visits: dict[int, int]) -> pa.Table:
    """{element_id: visits} as a `surface_element_visits` table (sorted by element id)."""
    if not visits:
        return empty_table("surface_element_visits")
    ids = np.array(sorted(visits), np.int64)
    return make_table("surface_element_visits", {"element_id": ids, "visits": np.array([visits[i] for i in ids], np.int32)})


# ---------------------------------------------------------------------------------------------
# TSP-greedy allocation
# ---------------------------------------------------------------------------------------------

def greedy_allocation(C: np.ndarray, gains: np.ndarray, viewpoints: np.ndarray, n_robots: int,
                      cfg: Ms3dsrConfig) -> tuple[np.ndarray, list[list[int]]]:
    """Robot of each viewpoint (N,) (-1: not taken this iteration) and each robot's viewpoints in the order taken.

    C (R + N, R + N) s travel times (node r < R robot r, R + i viewpoint i), gains (N,), viewpoints (N, 5). At each
    step the pair (robot r, viewpoint v) with the largest g_v exp(-lambda C[last_r, v]) is taken, last_r being the
    robot's last viewpoint (its position at first); then the gains of the viewpoints within overlap_radius and 60
    degrees of yaw of v lose overlap_discount of their value. Stops when every robot has max_viewpoints_per_robot
    viewpoints or no positive utility is left (unreachable viewpoints have none).
    """
    R = n_robots
    g = np.asarray(gains, float).copy()
    vp = np.asarray(viewpoints, float).reshape(-1, 5)
    N = len(g)
    robot_of = np.full(N, -1, np.int64)
    taken: list[list[int]] = [[] for _ in range(R)]
    last = np.arange(R)
    free = np.ones(N, bool)
    while True:
        active = np.array([len(t) < cfg.max_viewpoints_per_robot for t in taken])
        if not active.any() or not free.any():
            break
        cost = C[last][:, R:]  # (R, N)
        utility = np.where(np.isfinite(cost), g[None, :] * np.exp(-cfg.cost_weight * np.where(np.isfinite(cost), cost, 0.0)), -np.inf)
        utility[~active] = -np.inf
        utility[:, ~free] = -np.inf
        flat = int(np.argmax(utility))
        r, v = divmod(flat, N)
        if not utility[r, v] > 0:
            break
        robot_of[v] = r
        taken[r].append(v)
        last[r] = R + v
        free[v] = False
        overlap = (np.linalg.norm(vp[:, :2] - vp[v, :2], axis=1) <= cfg.overlap_radius) \
            & (np.abs(wrap_angle(vp[:, 3] - vp[v, 3])) <= OVERLAP_YAW) & free
        g[overlap] *= 1.0 - cfg.overlap_discount
    return robot_of, taken


def ms3dsr_allocation(tasks: pa.Table, robot_states: np.ndarray, esdf: Esdf, cfg: Ms3dsrConfig, paths_cfg: PathConfig,
                      robot_cfg: RobotConfig) -> BaselineAssignment:
    """MS3DSR's allocation of the viewpoint tasks to robots at robot_states (R, 5): the assignment table and timings."""
    states = np.asarray(robot_states, float).reshape(-1, 5)
    if tasks.num_rows == 0:
        return BaselineAssignment(assignment_table(np.zeros(0), np.zeros(0)), None, {"n_allocated": 0.0})
    t0 = time.perf_counter()
    C = robot_task_costs(esdf, states, tasks, paths_cfg, robot_cfg).time_s
    t1 = time.perf_counter()
    vps = np.stack([tasks[c].to_numpy() for c in ("x", "y", "z", "yaw", "pitch")], axis=1)
    robot_of, _ = greedy_allocation(C, tasks["gain"].to_numpy(), vps, len(states), cfg)
    t2 = time.perf_counter()
    return BaselineAssignment(assignment_table(tasks["task_id"].to_numpy(), robot_of), None,
                              {"costs_s": t1 - t0, "allocation_s": t2 - t1, "n_allocated": float((robot_of >= 0).sum())})
