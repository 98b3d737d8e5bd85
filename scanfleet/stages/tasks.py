"""Task generation, exploration part: one viewpoint per frontier cluster (after FUEL / AIISRFE).

For each cluster, candidate viewpoints lie on circles around its centre (radii 1.5-2.5 m, 15 degree
steps) at camera height. A candidate is valid when its cell is reachable on the ESDF (known free,
clearance >= footprint radius + margin from obstacles and from unknown space, connected to a robot).
Each valid candidate looks at the cluster centre (yaw) with pitch 0, or with the pitch among the
allowed steps that sees most (`use_pitch`, variant V2). Its gain is the number of the cluster's
frontier cells inside the camera frustum (depth >= min_range, distance <= gain_range) whose ray from
the camera crosses no occupied cell, counted on at most `max_gain_cells` evenly subsampled cells and
scaled to the cluster's size. All clusters are scored in one batched branch and bound (the
frustum-only count bounds the gain, so most candidates need no ray cast). The best candidate becomes the cluster's task when its gain is at
least `min_gain`. The result is cached on the cluster and reused while the cluster is unchanged and
the same candidates are valid.
"""

from __future__ import annotations

import logging
import time
from typing import NamedTuple

import numpy as np
import pyarrow as pa

from scanfleet.config import RobotConfig, SensorConfig
from scanfleet.stages.esdf import Esdf
from scanfleet.stages.frontiers import FrontierCluster, FrontierState, frontiers_table
from scanfleet.stages.occupancy import OccupancyGrid
from scanfleet.config import ExplorationTaskConfig
from scanfleet.schema import empty_table, make_table

log = logging.getLogger(__name__)


class TaskOutput(NamedTuple):
    """Tasks (schema `tasks`), frontier cells (schema `frontiers`) and timings (seconds, counts)."""

    tasks: pa.Table
    frontiers: pa.Table
    timings: dict[str, float]


def candidate_offsets(cfg: ExplorationTaskConfig) -> np.ndarray:
    """(C, 2) xy offsets (m) of the candidate viewpoints around a cluster centre."""
    angles = np.radians(np.arange(0.0, 360.0 - 1e-9, cfg.angle_step_deg))
    return np.concatenate([r * np.stack([np.cos(angles), np.sin(angles)], axis=1) for r in cfg.radii])


def pitch_options(cfg: ExplorationTaskConfig, robot_cfg: RobotConfig) -> np.ndarray:
    """Pitch values (rad) tried per candidate: [0] for V1, the allowed steps (and 0) when use_pitch."""
    if not cfg.use_pitch:
        return np.zeros(1)
    steps = np.arange(robot_cfg.pitch_min_deg, robot_cfg.pitch_max_deg + 1e-9, cfg.pitch_step_deg)
    return np.radians(np.unique(np.concatenate([steps, [0.0]])))


def candidate_viewpoints(centre: np.ndarray, esdf: Esdf, cfg: ExplorationTaskConfig) -> tuple[np.ndarray, np.ndarray]:
    """Candidate positions (C, 3) m around centre (3,) at camera height, and (C,) bool: valid (reachable)."""
    xy = np.asarray(centre, float)[:2] + candidate_offsets(cfg)
    pos = np.concatenate([xy, np.full((len(xy), 1), esdf.camera_z)], axis=1)
    return pos, esdf.lookup(esdf.reachable, xy, outside=False)


def occluded(starts: np.ndarray, ends: np.ndarray, occupied_flat: np.ndarray, grid: OccupancyGrid, step_cells: float) -> np.ndarray:
    """(K,) bool: whether the ray start -> end (K, 3 m) crosses an occupied cell before the end cell's neighbourhood.

    Samples every step_cells cells from one step after the start to one cell before the end; samples
    outside the grid are clipped to its border cells (the grid's margin is never occupied).
    """
    if not len(starts):
        return np.zeros(0, bool)
    res = grid.resolution
    a = ((starts - grid.origin) / res).astype(np.float32)  # in cell units
    d = ((ends - starts) / res).astype(np.float32)
    length = np.sqrt((d * d).sum(axis=1))  # cells
    stop = length - 1.0  # the end cell and its face neighbours are not tested
    n_max = int(np.ceil(max(float(stop.max()), 0.0) / step_cells))
    if n_max <= 0:
        return np.zeros(len(starts), bool)
    t = (np.arange(1, n_max + 1, dtype=np.float32) * step_cells)[None, :]  # (1, S) cells along the ray
    u = d / np.maximum(length, 1e-6)[:, None]
    nx, ny, nz = grid.shape
    ix = np.clip((a[:, :1] + u[:, :1] * t).astype(np.int32), 0, nx - 1)  # truncation = floor for cells >= 0
    iy = np.clip((a[:, 1:2] + u[:, 1:2] * t).astype(np.int32), 0, ny - 1)
    iz = np.clip((a[:, 2:3] + u[:, 2:3] * t).astype(np.int32), 0, nz - 1)
    flat = (ix * ny + iy) * nz + iz
    hit = occupied_flat[flat] & (t < stop[:, None])
    return hit.any(axis=1)


def _camera_axes(yaw: np.ndarray, pitch: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World directions (C, 3) of the camera's x (right), y (down) and z (forward) axes for yaws (C,) at one pitch."""
    cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    forward = np.stack([cy * cp, sy * cp, np.full_like(yaw, sp)], axis=1)
    right = np.stack([sy, -cy, np.zeros_like(yaw)], axis=1)
    down = np.cross(forward, right)
    return right, down, forward


def evaluate_clusters(clusters: list[FrontierCluster], candidates: list[np.ndarray], grid: OccupancyGrid,
                      occupied_flat: np.ndarray, cfg: ExplorationTaskConfig, sensor: SensorConfig, pitches: np.ndarray,
                      batch: int = 6) -> list[tuple[np.ndarray | None, float]]:
    """Best viewpoint (5,) and gain (cells) of each cluster among its candidate positions (C_k, 3); (None, 0) if none.

    All clusters are evaluated together. Branch and bound: a candidate's frustum-only count bounds
    its gain from above, so each cluster's candidates are ray cast in decreasing order of that bound,
    `batch` per round, until its best exact gain reaches the next bound; the result equals
    evaluating every candidate (up to ties).
    """
    n = len(clusters)
    results: list[tuple[np.ndarray | None, float]] = [(None, 0.0)] * n
    if not n:
        return results
    m_max = cfg.max_gain_cells
    c_max = max(1, max(len(c) for c in candidates))
    targets = np.zeros((n, m_max, 3))
    t_ok = np.zeros((n, m_max), bool)
    cands = np.zeros((n, c_max, 3))
    c_ok = np.zeros((n, c_max), bool)
    scale = np.ones(n)
    centres = np.zeros((n, 3))
    for k, (cluster, cand) in enumerate(zip(clusters, candidates)):
        cells = cluster.cells
        if len(cells) > m_max:
            cells = cells[np.linspace(0, len(cells) - 1, m_max).round().astype(int)]
        targets[k, :len(cells)] = grid.cell_centers(cells)
        t_ok[k, :len(cells)] = True
        scale[k] = cluster.size / len(cells)
        cands[k, :len(cand)] = cand
        c_ok[k, :len(cand)] = True
        centres[k] = cluster.centre
    yaw = np.arctan2(centres[:, None, 1] - cands[..., 1], centres[:, None, 0] - cands[..., 0])  # (K, C)
    vec = targets[:, None, :, :] - cands[:, :, None, :]  # (K, C, M, 3)
    valid = (np.einsum("kcmi,kcmi->kcm", vec, vec) <= cfg.gain_range ** 2) & t_ok[:, None, :] & c_ok[:, :, None]
    tan_h = np.tan(np.radians(sensor.hfov_deg) / 2.0)
    tan_v = np.tan(np.radians(sensor.vfov_deg) / 2.0)
    in_view = np.zeros((len(pitches), *valid.shape), bool)
    for p, pitch in enumerate(pitches):
        right, down, forward = _camera_axes(yaw.reshape(-1), float(pitch))
        shape = (*yaw.shape, 3)
        zc = np.einsum("kcmi,kci->kcm", vec, forward.reshape(shape))
        xc = np.einsum("kcmi,kci->kcm", vec, right.reshape(shape))
        yc = np.einsum("kcmi,kci->kcm", vec, down.reshape(shape))
        in_view[p] = (zc >= sensor.min_range) & (np.abs(xc) <= tan_h * zc) & (np.abs(yc) <= tan_v * zc) & valid
    bound = in_view.sum(axis=3).max(axis=0)  # (K, C)
    order = np.argsort(-bound, axis=1, kind="stable")
    best_gain = np.full(n, -1.0)
    best_p = np.full(n, -1)
    best_c = np.full(n, -1)
    active = np.ones(n, bool)
    rows = np.arange(n)
    for start in range(0, c_max, batch):
        group = order[:, start:start + batch]  # (K, g)
        head = bound[rows, group[:, 0]]
        active &= (head > best_gain) & (head > 0)
        if not active.any():
            break
        ks = np.flatnonzero(active)
        grp = group[ks]  # (A, g)
        iv = in_view[:, ks[:, None], grp]  # (P, A, g, M)
        test = iv.any(axis=0)
        ai, gi, mi = np.nonzero(test)
        visible = np.zeros(test.shape, bool)
        if len(ai):
            blocked = occluded(cands[ks[ai], grp[ai, gi]], targets[ks[ai], mi], occupied_flat, grid, cfg.ray_step_cells)
            visible[ai[~blocked], gi[~blocked], mi[~blocked]] = True
        gains = (iv & visible[None]).sum(axis=3)  # (P, A, g)
        flat = gains.transpose(1, 0, 2).reshape(len(ks), -1)
        arg = flat.argmax(axis=1)
        g_best = flat[np.arange(len(ks)), arg]
        better = g_best > best_gain[ks]
        upd = ks[better]
        best_gain[upd] = g_best[better]
        best_p[upd] = arg[better] // grp.shape[1]
        best_c[upd] = grp[better, arg[better] % grp.shape[1]]
    for k in range(n):
        gain = best_gain[k] * scale[k]
        if best_c[k] < 0 or gain < max(cfg.min_gain, 1e-9):
            continue
        c = best_c[k]
        results[k] = (np.array([*cands[k, c], yaw[k, c], pitches[best_p[k]]]), float(gain))
    return results


def evaluate_cluster(cluster: FrontierCluster, candidates: np.ndarray, grid: OccupancyGrid, occupied_flat: np.ndarray,
                     cfg: ExplorationTaskConfig, sensor: SensorConfig, pitches: np.ndarray) -> tuple[np.ndarray | None, float]:
    """Best viewpoint (5,) among candidate positions (C, 3) for one cluster and its gain (cells), or (None, 0)."""
    return evaluate_clusters([cluster], [np.asarray(candidates, float).reshape(-1, 3)], grid, occupied_flat, cfg, sensor, pitches)[0]


def generate_tasks(grid: OccupancyGrid, frontiers: FrontierState, esdf: Esdf, cfg: ExplorationTaskConfig,
                   robot_cfg: RobotConfig, sensor: SensorConfig) -> TaskOutput:
    """Exploration tasks (one per frontier cluster with a useful viewpoint) and the frontier cells, with timings.

    Each cluster's best viewpoint is cached on it (the FrontierState is updated in place) and
    reused while the cluster and its set of valid candidates are unchanged.
    """
    t0 = time.perf_counter()
    occupied_flat = (grid.observed & (grid.log_odds > grid.cfg.occupied_threshold)).reshape(-1)
    pitches = pitch_options(cfg, robot_cfg)
    reused = 0
    rows = []
    todo, todo_candidates = [], []
    for cid in sorted(frontiers.clusters):
        cluster = frontiers.clusters[cid]
        positions, valid = candidate_viewpoints(cluster.centre, esdf, cfg)
        key = np.packbits(valid).tobytes()
        if cluster.candidates_key != key:
            cluster.candidates_key = key
            todo.append(cluster)
            todo_candidates.append(positions[valid])
        else:
            reused += 1
    for cluster, (viewpoint, gain) in zip(todo, evaluate_clusters(todo, todo_candidates, grid, occupied_flat, cfg, sensor, pitches)):
        cluster.viewpoint, cluster.gain = viewpoint, gain
    evaluated = len(todo)
    for cid in sorted(frontiers.clusters):
        cluster = frontiers.clusters[cid]
        if cluster.viewpoint is not None:
            rows.append((cid, cluster.viewpoint, cluster.gain, cluster.size))
    if rows:
        vp = np.stack([r[1] for r in rows])
        ids = np.array([r[0] for r in rows], np.int64)
        tasks = make_table("tasks", {
            "task_id": ids, "kind": ["exploration"] * len(rows),
            "x": vp[:, 0], "y": vp[:, 1], "z": vp[:, 2], "yaw": vp[:, 3], "pitch": vp[:, 4],
            "gain": np.array([r[2] for r in rows]), "frontier_cluster": ids,
            "n_cells": np.array([r[3] for r in rows], np.int32)})
    else:
        tasks = empty_table("tasks")
    t1 = time.perf_counter()
    table = frontiers_table(frontiers)
    timings = {"viewpoints_s": t1 - t0, "frontier_table_s": time.perf_counter() - t1,
               "clusters_evaluated": float(evaluated), "clusters_reused": float(reused)}
    log.debug("tasks: %d from %d clusters (%d evaluated, %d reused) in %.1f ms", tasks.num_rows,
              len(frontiers.clusters), evaluated, reused, 1e3 * (t1 - t0))
    return TaskOutput(tasks, table, timings)
