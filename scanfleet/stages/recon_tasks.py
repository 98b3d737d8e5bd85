"""Reconstruction tasks: the paper's semantic-guided Algorithm 1, and the surface-uncertainty variant (V3).

Semantic source (`reconstruction_tasks`): the reconstruction instances O_rec are the instances with
C_min <= objectness <= C_max. For each, in increasing instance id:

1. its surface points S_i and uncertainties U_i (from U_gs through `point_instance`), in the order of S;
2. downsampling by N_down: every N_down-th of those points, starting with the first (Open3D's
   `uniform_down_sample`; deterministic for a given S), giving S^d_i, U^d_i;
3. POIs: the most uncertain point of S^d_i, then repeatedly the most uncertain remaining point at least
   d_POI (3D) from every POI picked so far, until none is left (ties: the earlier point); only points
   with uncertainty above `min_uncertainty` qualify, so an instance with no uncertain point has no POI;
   over all instances at most `max_pois` POIs are kept per iteration, the most uncertain; with
   `max_poi_visits` > 0 (not in the paper) a point within `poi_visit_radius` of that many POIs whose viewpoints
   robots reached in earlier iterations no longer qualifies (`poi_eligible`);
4. candidate viewpoints per POI: rings of `radii` around it in the plane at camera height, every
   `angle_step_deg`, each looking at the POI (yaw) and pitched toward it (clipped to the camera's limits,
   plus `pitch_offsets_deg`); a candidate is kept when its cell is reachable on the ESDF (known free,
   clearance >= footprint radius + margin, connected to a robot) and its camera cell is known free;
5. gain g(v) = sum over the visible points k of S^d_i of sigma_k exp(-0.5 d_vk) (d_vk the distance in
   metres from the camera to the point); visible = inside the camera frustum (the sensor's fields of view,
   depth from min_range to max_range) and no occupied cell on the ray from the camera (the point's own
   cell and its neighbours excepted, `scanfleet.stages.tasks.occluded`); sums over more than
   `max_gain_points` points use every k-th point and are scaled by k;
6. the best candidate of each POI becomes a task (kind 'reconstruction', frontier_cluster -1, id
   task_id_base + k in POI order, gain = g(v), n_cells = the number of visible points).

Surface source (`surface_tasks`, variant V3, after AIISRFE): the same on all of S and U_gs without
instances: S is downsampled by N_down, POIs are picked over all of it, and a POI's gain counts the
downsampled points within `surface_radius` of it.

All POIs of an iteration are scored together by the batched branch and bound of the exploration tasks:
a candidate's frustum-only sum bounds its gain from above (occlusion only removes points), so the
candidates of a POI are ray cast in decreasing order of that bound until the best exact gain reaches the
next bound; the result equals scoring every candidate (up to ties). The frustum test runs in float32
on one batched matrix product; the winner's gain is recomputed in float64 over its visible points.
"""

from __future__ import annotations

import logging
import time
from typing import NamedTuple

import numpy as np
import pyarrow as pa
from scipy.spatial import cKDTree

from scanfleet.config import RobotConfig, SensorConfig
from scanfleet.errors import InputError
from scanfleet.schema import POIS, empty_table, make_table
from scanfleet.stages.esdf import Esdf
from scanfleet.config import ReconTaskConfig
from scanfleet.stages.occupancy import OccupancyGrid
from scanfleet.stages.tasks import occluded

log = logging.getLogger(__name__)




class ReconTaskOutput(NamedTuple):
    """Reconstruction tasks (schema `tasks`), POIs (schema `POIS`) and timings (seconds and counts)."""

    tasks: pa.Table
    pois: pa.Table
    timings: dict[str, float]


# ---------------------------------------------------------------------------------------------
# Building blocks
# ---------------------------------------------------------------------------------------------

def reconstruction_instance_ids(instances: pa.Table, c_min: float, c_max: float) -> np.ndarray:
    """Sorted int64 ids of O_rec: the instances with c_min <= objectness <= c_max (NaN objectness is left out)."""
    if instances is None or instances.num_rows == 0:
        return np.zeros(0, np.int64)
    for column in ("instance_id", "objectness"):
        if column not in instances.column_names:
            raise InputError(f"the instances table needs a column {column!r}; it has {instances.column_names}")
    ids = np.asarray(instances["instance_id"].to_numpy(zero_copy_only=False), np.int64)
    c1 = np.asarray(instances["objectness"].to_numpy(zero_copy_only=False), np.float64)
    keep = (c1 >= c_min) & (c1 <= c_max)
    return np.unique(ids[keep])


def downsample_indices(indices: np.ndarray, n_down: int) -> np.ndarray:
    """Every n_down-th entry of indices (K,), starting with the first (uniform downsampling in the given order)."""
    return np.asarray(indices)[:: max(1, int(n_down))]


def select_pois(points: np.ndarray, sigma: np.ndarray, d_poi: float, min_uncertainty: float = 0.0,
                max_pois: int = 0, eligible: np.ndarray | None = None) -> np.ndarray:
    """Indices (k,) into points (P, 3) m of the POIs in the order picked: greedy by decreasing sigma (P,), >= d_poi apart.

    Only points with sigma > min_uncertainty qualify, and only those `eligible` (P,) bool marks when given; ties go
    to the earlier point; max_pois > 0 stops early.
    """
    points = np.asarray(points, float).reshape(-1, 3)
    sigma = np.asarray(sigma, float).reshape(-1)
    order = np.argsort(-sigma, kind="stable")
    qualifies = sigma[order] > min_uncertainty
    if eligible is not None:
        qualifies &= np.asarray(eligible, bool).reshape(-1)[order]
    order = order[qualifies]
    if not len(order):
        return np.zeros(0, np.int64)
    cand = points[order]
    alive = np.ones(len(order), bool)
    chosen: list[int] = []
    d2 = d_poi * d_poi
    pos = 0
    while True:
        ahead = np.flatnonzero(alive[pos:])
        if not len(ahead):
            break
        pos += int(ahead[0])
        chosen.append(int(order[pos]))
        if max_pois and len(chosen) >= max_pois:
            break
        diff = cand[pos:] - cand[pos]
        alive[pos:] &= np.einsum("ij,ij->i", diff, diff) >= d2
        pos += 1
        if pos >= len(order):
            break
    return np.array(chosen, np.int64)


def poi_eligible(points: np.ndarray, visited: np.ndarray | None, radius: float, max_visits: int) -> np.ndarray | None:
    """(P,) bool: points (P, 3) m with fewer than max_visits visited POIs (K, 3) m within radius m; None when no limit.

    A POI is visited when a robot reached its task's viewpoint. Points around POIs that max_visits views did not
    make less uncertain stop drawing robots there, as frontiers do after frontiers.max_visits.
    """
    if not max_visits or visited is None or not len(visited) or not len(points):
        return None
    tree = cKDTree(np.asarray(visited, float).reshape(-1, 3))
    counts = tree.query_ball_point(np.asarray(points, float).reshape(-1, 3), radius, return_length=True)
    return np.asarray(counts) < max_visits


def candidate_viewpoints(poi: np.ndarray, esdf: Esdf, grid: OccupancyGrid, cfg: ReconTaskConfig,
                         robot_cfg: RobotConfig) -> np.ndarray:
    """(C, 5) candidate viewpoints (x, y, z, yaw, pitch) around a POI (3,) m, in reachable known free space, aimed at it."""
    return candidate_viewpoints_batch(np.asarray(poi, float).reshape(1, 3), esdf, grid, cfg, robot_cfg)[0]


def viewpoint_positions_free(xy: np.ndarray, esdf: Esdf, grid: OccupancyGrid) -> np.ndarray:
    """(N,) bool: whether a camera at xy (N, 2) m and camera height stands on a reachable ESDF cell in a known free grid cell."""
    xy = np.asarray(xy, float).reshape(-1, 2)
    ok = esdf.lookup(esdf.reachable, xy, outside=False)
    cells = grid.world_to_cell(np.concatenate([xy, np.full((len(xy), 1), esdf.camera_z)], axis=1))
    ok &= grid.inside(cells)
    if ok.any():
        c = cells[ok]
        free = grid.observed[c[:, 0], c[:, 1], c[:, 2]] & ~(grid.log_odds[c[:, 0], c[:, 1], c[:, 2]] > grid.cfg.occupied_threshold)
        ok[np.flatnonzero(ok)[~free]] = False
    return ok


def candidate_viewpoints_batch(pois: np.ndarray, esdf: Esdf, grid: OccupancyGrid, cfg: ReconTaskConfig,
                               robot_cfg: RobotConfig) -> list[np.ndarray]:
    """Per POI of pois (J, 3) m its (C_j, 5) candidate viewpoints (see candidate_viewpoints), all POIs at once."""
    pois = np.asarray(pois, float).reshape(-1, 3)
    if not len(pois):
        return []
    angles = np.radians(np.arange(0.0, 360.0 - 1e-9, cfg.angle_step_deg))
    ring = np.concatenate([r * np.stack([np.cos(angles), np.sin(angles)], axis=1) for r in cfg.radii])  # (Q, 2)
    xy = pois[:, None, :2] + ring[None]  # (J, Q, 2)
    ok = viewpoint_positions_free(xy.reshape(-1, 2), esdf, grid).reshape(xy.shape[:2])
    z = esdf.camera_z
    d = pois[:, None, :2] - xy
    horizontal = np.hypot(d[..., 0], d[..., 1])
    yaw = np.arctan2(d[..., 1], d[..., 0])
    lo, hi = np.radians(robot_cfg.pitch_min_deg), np.radians(robot_cfg.pitch_max_deg)
    aim = np.arctan2(pois[:, None, 2] - z, horizontal) if cfg.aim_pitch else np.zeros(xy.shape[:2])
    offsets = np.radians(np.asarray(cfg.pitch_offsets_deg, float))
    out = []
    for j in range(len(pois)):
        q = np.flatnonzero(ok[j])
        if not len(q):
            out.append(np.zeros((0, 5)))
            continue
        rows = []
        for off in offsets:
            pitch = np.clip(aim[j, q] + off, lo, hi)
            rows.append(np.stack([xy[j, q, 0], xy[j, q, 1], np.full(len(q), z), yaw[j, q], pitch], axis=1))
        cand = np.concatenate(rows)
        if len(offsets) > 1:  # different offsets can clip to the same pitch: keep each viewpoint once
            _, first = np.unique(np.round(cand, 9), axis=0, return_index=True)
            cand = cand[np.sort(first)]
        out.append(cand)
    return out


def _camera_axes(yaw: np.ndarray, pitch: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World directions (..., 3) of the camera's right, down and forward axes for yaws and pitches (...) (OpenCV camera)."""
    cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    forward = np.stack([cy * cp, sy * cp, sp], axis=-1)
    right = np.stack([sy, -cy, np.zeros_like(yaw)], axis=-1)
    down = np.cross(forward, right)
    return right, down, forward


def frustum_weights(viewpoints: np.ndarray, points: np.ndarray, sigma: np.ndarray, sensor: SensorConfig,
                    decay: float) -> tuple[np.ndarray, np.ndarray]:
    """For viewpoints (..., C, 5) and points (..., P, 3): in-frustum mask (..., C, P) and sigma * exp(-decay d) (..., C, P).

    Camera coordinates come from one batched matrix product (axes . p - axes . c) in float32; in view means
    depth in [min_range, max_range] and inside both half fields of view, with sigma > 0.
    """
    viewpoints = np.asarray(viewpoints, float)
    points = np.asarray(points, float)
    right, down, forward = _camera_axes(viewpoints[..., 3], viewpoints[..., 4])
    centre = viewpoints[..., :3]
    axes = np.concatenate([forward, right, down], axis=-2)  # (..., 3C, 3)
    n_c = viewpoints.shape[-2]
    pts_t = np.swapaxes(points, -1, -2).astype(np.float32)  # (..., 3, P)
    proj = np.matmul(axes.astype(np.float32), pts_t)  # (..., 3C, P)
    offset = np.einsum("...ci,...ci->...c", axes, np.concatenate([centre, centre, centre], axis=-2)).astype(np.float32)
    cam = proj - offset[..., None]
    zc, xc, yc = cam[..., :n_c, :], cam[..., n_c:2 * n_c, :], cam[..., 2 * n_c:, :]
    tan_h = np.float32(np.tan(np.radians(sensor.hfov_deg) / 2.0))
    tan_v = np.float32(np.tan(np.radians(sensor.vfov_deg) / 2.0))
    in_view = ((zc >= sensor.min_range) & (zc <= sensor.max_range) & (np.abs(xc) <= tan_h * zc)
               & (np.abs(yc) <= tan_v * zc) & (sigma[..., None, :] > 0))
    dist = np.sqrt(zc * zc + xc * xc + yc * yc)  # the camera axes are orthonormal
    weight = np.where(in_view, sigma[..., None, :].astype(np.float32) * np.exp(np.float32(-decay) * dist), np.float32(0.0))
    return in_view, weight.astype(np.float64)


def occupied_mask(grid: OccupancyGrid) -> np.ndarray:
    """Flat (nx * ny * nz,) bool of the grid's occupied cells (for `occluded`)."""
    return (grid.observed & (grid.log_odds > grid.cfg.occupied_threshold)).reshape(-1)


def occluded_chunked(starts: np.ndarray, ends: np.ndarray, occupied_flat: np.ndarray, grid: OccupancyGrid,
                     step_cells: float, chunk: int = 4096) -> np.ndarray:
    """`scanfleet.stages.tasks.occluded` for (K, 3) rays, sorted by length into chunks (bounded memory, little padding)."""
    out = np.zeros(len(starts), bool)
    if not len(starts):
        return out
    order = np.argsort(np.einsum("ij,ij->i", ends - starts, ends - starts), kind="stable")
    for a in range(0, len(order), chunk):
        idx = order[a:a + chunk]
        out[idx] = occluded(starts[idx], ends[idx], occupied_flat, grid, step_cells)
    return out


def exact_weights(viewpoints: np.ndarray, points: np.ndarray, sigma: np.ndarray, decay: float) -> np.ndarray:
    """sigma_k exp(-decay d_vk) in float64 for viewpoints (C, 5) and points (P, 3) m: (C, P)."""
    d = np.linalg.norm(points[None, :, :] - viewpoints[:, None, :3], axis=2)
    return sigma[None, :] * np.exp(-decay * d)


def viewpoint_gains(viewpoints: np.ndarray, points: np.ndarray, sigma: np.ndarray, grid: OccupancyGrid,
                    sensor: SensorConfig, cfg: ReconTaskConfig) -> tuple[np.ndarray, np.ndarray]:
    """Exact g(v) (C,) and visible point counts (C,) of viewpoints (C, 5) over points (P, 3) m with uncertainties (P,)."""
    viewpoints = np.asarray(viewpoints, float).reshape(-1, 5)
    points = np.asarray(points, float).reshape(-1, 3)
    sigma = np.asarray(sigma, float).reshape(-1)
    if not len(viewpoints) or not len(points):
        return np.zeros(len(viewpoints)), np.zeros(len(viewpoints), np.int64)
    in_view, _ = frustum_weights(viewpoints, points, sigma, sensor, cfg.gain_decay)
    ci, pi = np.nonzero(in_view)
    blocked = occluded_chunked(viewpoints[ci, :3], points[pi], occupied_mask(grid), grid, cfg.ray_step_cells)
    visible = np.zeros_like(in_view)
    visible[ci[~blocked], pi[~blocked]] = True
    weight = exact_weights(viewpoints, points, sigma, cfg.gain_decay)
    return np.where(visible, weight, 0.0).sum(axis=1), visible.sum(axis=1)


def best_viewpoints(candidates: list[np.ndarray], targets: list[np.ndarray], sigmas: list[np.ndarray], grid: OccupancyGrid,
                    sensor: SensorConfig, cfg: ReconTaskConfig, batch: int = 2) -> tuple[list[tuple[np.ndarray | None, float, int]], int]:
    """Per POI j the best of its candidates (C_j, 5) over its target points (P_j, 3) with sigmas (P_j,): (viewpoint, gain, n_visible).

    Batched branch and bound over all POIs (see the module docs); (None, 0, 0) when a POI has no candidate or
    no positive gain. Also returns the number of rays cast. Target sets above max_gain_points are subsampled
    (every k-th point, gain scaled by k). The gain reported is recomputed in float64 over the winner's visible points.
    """
    n = len(candidates)
    results: list[tuple[np.ndarray | None, float, int]] = [(None, 0.0, 0)] * n
    if not n:
        return results, 0
    m_max = cfg.max_gain_points
    scale = np.ones(n)
    tgts, sigs = [], []
    for j in range(n):
        t, s = np.asarray(targets[j], float).reshape(-1, 3), np.asarray(sigmas[j], float).reshape(-1)
        if len(t) > m_max:
            k = int(np.ceil(len(t) / m_max))
            scale[j] = len(t) / len(t[::k])
            t, s = t[::k], s[::k]
        tgts.append(t)
        sigs.append(s)
    p_max = max(1, max(len(t) for t in tgts))
    pts = np.zeros((n, p_max, 3))
    sig = np.zeros((n, p_max))  # padding has sigma 0: never in view
    for j in range(n):
        pts[j, :len(tgts[j])] = tgts[j]
        sig[j, :len(sigs[j])] = sigs[j]
    counts = np.array([len(c) for c in candidates])
    if not counts.sum():
        return results, 0
    cands = np.concatenate([np.asarray(c, float).reshape(-1, 5) for c in candidates])  # (T, 5) all candidates
    group = np.repeat(np.arange(n), counts)  # (T,) POI of each candidate
    in_view, weight = frustum_weights(cands[:, None, :], pts[group], sig[group], sensor, cfg.gain_decay)
    in_view, weight = in_view[:, 0], weight[:, 0]  # (T, P)
    bound = weight.sum(axis=1)  # (T,) frustum-only gain: an upper bound of the exact gain
    order = np.lexsort((-bound, group))  # by POI, then decreasing bound
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    rank = np.empty(len(order), np.int64)
    rank[order] = np.arange(len(order)) - first[group[order]]
    best_gain = np.full(n, -1.0)
    best_c = np.full(n, -1)
    best_visible = np.zeros((n, p_max), bool)
    occupied_flat = occupied_mask(grid)
    n_rays = 0
    head_of = np.full((n, int(counts.max())), -1)
    head_of[group, rank] = np.arange(len(group))  # candidate index by (POI, rank)
    for start in range(0, int(counts.max()), batch):
        heads = head_of[:, start]
        live = (heads >= 0)
        live[live] = (bound[heads[live]] > best_gain[live]) & (bound[heads[live]] > 0)
        if not live.any():
            break
        sel = head_of[live, start:start + batch].reshape(-1)
        sel = sel[sel >= 0]
        ci, pi = np.nonzero(in_view[sel])
        n_rays += len(ci)
        blocked = occluded_chunked(cands[sel[ci], :3], pts[group[sel[ci]], pi], occupied_flat, grid, cfg.ray_step_cells)
        visible = np.zeros((len(sel), p_max), bool)
        visible[ci[~blocked], pi[~blocked]] = True
        gains = np.where(visible, weight[sel], 0.0).sum(axis=1)
        g = group[sel]
        rows = np.lexsort((-gains, g))  # per POI its best row of this round first
        top = rows[np.concatenate([[True], g[rows][1:] != g[rows][:-1]])]
        better = gains[top] > best_gain[g[top]]
        top = top[better]
        best_gain[g[top]] = gains[top]
        best_c[g[top]] = sel[top]
        best_visible[g[top]] = visible[top]
    for j in range(n):
        if best_c[j] < 0:
            continue
        vp = cands[best_c[j]]
        vis = best_visible[j]
        exact = float(exact_weights(vp[None], pts[j, vis], sig[j, vis], cfg.gain_decay).sum()) * scale[j]  # float64
        if exact <= max(cfg.min_gain, 0.0):
            continue
        results[j] = (vp.copy(), exact, int(round(vis.sum() * scale[j])))
    return results, n_rays


# ---------------------------------------------------------------------------------------------
# The two task sources
# ---------------------------------------------------------------------------------------------

def _check_surface(S: np.ndarray, U: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    S = np.asarray(S, np.float64)
    U = np.asarray(U, np.float64).reshape(-1)
    if S.size == 0:
        S = S.reshape(0, 3)
    if S.ndim != 2 or S.shape[1] != 3:
        raise InputError(f"surface points S must be an (M, 3) array, not shape {S.shape}")
    if len(U) != len(S):
        raise InputError(f"surface uncertainty U has {len(U)} values for {len(S)} surface points")
    if len(U) and (not np.all(np.isfinite(U)) or U.min() < 0):
        raise InputError("surface uncertainty U must be finite and non-negative")
    return S, U


def _pois_table(rows: list[tuple]) -> pa.Table:
    if not rows:
        return POIS.empty_table()
    cols = list(zip(*rows))
    return pa.Table.from_arrays([pa.array(c, type=f.type) for c, f in zip(cols, POIS)], schema=POIS)


def _score_and_build(pois: list[dict], grid: OccupancyGrid, esdf: Esdf, cfg: ReconTaskConfig, robot_cfg: RobotConfig,
                     sensor: SensorConfig, timings: dict[str, float]) -> ReconTaskOutput:
    """Candidates, best viewpoints and the tasks/POIs tables of POIs [{instance_id, poi_index, xyz, sigma, targets, target_sigma}]."""
    if cfg.max_pois and len(pois) > cfg.max_pois:
        keep = sorted(np.argsort([-p["sigma"] for p in pois], kind="stable")[:cfg.max_pois].tolist())
        log.info("recon tasks: %d POIs, keeping the %d most uncertain (recon_tasks.max_pois)", len(pois), cfg.max_pois)
        pois = [pois[k] for k in keep]
    t0 = time.perf_counter()
    candidates = candidate_viewpoints_batch(np.array([p["xyz"] for p in pois]).reshape(-1, 3), esdf, grid, cfg, robot_cfg)
    t1 = time.perf_counter()
    best, n_rays = best_viewpoints(candidates, [p["targets"] for p in pois], [p["target_sigma"] for p in pois],
                                   grid, sensor, cfg)
    t2 = time.perf_counter()
    task_rows, poi_rows = [], []
    for p, cand, (vp, gain, n_vis) in zip(pois, candidates, best):
        task_id = -1
        if vp is not None:
            task_id = cfg.task_id_base + len(task_rows)
            task_rows.append((task_id, vp, gain, n_vis))
        poi_rows.append((p["instance_id"], p["poi_index"], *map(float, p["xyz"]), float(p["sigma"]), task_id,
                         gain if vp is not None else 0.0, len(cand)))
    if task_rows:
        vps = np.stack([r[1] for r in task_rows])
        ids = np.array([r[0] for r in task_rows], np.int64)
        tasks = make_table("tasks", {
            "task_id": ids, "kind": ["reconstruction"] * len(ids), "x": vps[:, 0], "y": vps[:, 1], "z": vps[:, 2],
            "yaw": vps[:, 3], "pitch": vps[:, 4], "gain": np.array([r[2] for r in task_rows]),
            "frontier_cluster": np.full(len(ids), -1, np.int64), "n_cells": np.array([r[3] for r in task_rows], np.int32)})
    else:
        tasks = empty_table("tasks")
    timings.update({"candidates_s": t1 - t0, "gain_s": t2 - t1, "n_pois": float(len(pois)),
                    "n_candidates": float(sum(len(c) for c in candidates)), "n_rays": float(n_rays),
                    "n_tasks": float(tasks.num_rows)})
    return ReconTaskOutput(tasks, _pois_table(poi_rows), timings)


def reconstruction_tasks(S: np.ndarray, U: np.ndarray, instances: pa.Table, point_instance: np.ndarray, grid: OccupancyGrid,
                         esdf: Esdf, cfg: ReconTaskConfig, robot_cfg: RobotConfig, sensor_cfg: SensorConfig,
                         visited_pois: np.ndarray | None = None) -> ReconTaskOutput:
    """Semantic-guided reconstruction tasks (Algorithm 1) from surface points S (M, 3) m, uncertainty U (M,), instances and point_instance (M,).

    `instances` has instance_id, objectness (and label); `point_instance` holds the instance id of each
    surface point (-1: none); `visited_pois` (K, 3) m are the POIs reached so far (cfg.max_poi_visits). Returns
    (tasks, pois, timings); empty tables when nothing qualifies.
    """
    t0 = time.perf_counter()
    S, U = _check_surface(S, U)
    point_instance = np.asarray(point_instance, np.int64).reshape(-1)
    if len(point_instance) != len(S):
        raise InputError(f"point_instance has {len(point_instance)} entries for {len(S)} surface points")
    rec_ids = reconstruction_instance_ids(instances, cfg.c_min, cfg.c_max)
    timings: dict[str, float] = {"n_instances": float(len(rec_ids))}
    pois: list[dict] = []
    if len(rec_ids) and len(S):
        mask = np.isin(point_instance, rec_ids)
        idx = np.flatnonzero(mask)
        owners = point_instance[idx]
        order = np.argsort(owners, kind="stable")  # group by instance, keeping the order of S inside each
        idx, owners = idx[order], owners[order]
        groups, first = np.unique(owners, return_index=True)
        bounds = np.append(first, len(idx))
        for g, iid in enumerate(groups):
            members = downsample_indices(idx[bounds[g]:bounds[g + 1]], cfg.n_down)
            pts, sig = S[members], U[members]
            eligible = poi_eligible(pts, visited_pois, cfg.poi_visit_radius, cfg.max_poi_visits)
            chosen = select_pois(pts, sig, cfg.d_poi, cfg.min_uncertainty, cfg.max_pois_per_instance, eligible)
            if not len(chosen):
                log.debug("instance %d: no point with uncertainty above %.3g, no reconstruction task", iid, cfg.min_uncertainty)
            for k, c in enumerate(chosen):
                pois.append({"instance_id": int(iid), "poi_index": k, "xyz": pts[c], "sigma": float(sig[c]),
                             "targets": pts, "target_sigma": sig})
    timings["select_s"] = time.perf_counter() - t0
    out = _score_and_build(pois, grid, esdf, cfg, robot_cfg, sensor_cfg, timings)
    out.timings["recon_tasks_s"] = time.perf_counter() - t0
    log.debug("recon tasks (semantic): %d instances, %d POIs, %d tasks in %.1f ms", len(rec_ids), len(pois),
              out.tasks.num_rows, 1e3 * out.timings["recon_tasks_s"])
    return out


def surface_tasks(S: np.ndarray, U: np.ndarray, grid: OccupancyGrid, esdf: Esdf, cfg: ReconTaskConfig,
                  robot_cfg: RobotConfig, sensor_cfg: SensorConfig, visited_pois: np.ndarray | None = None) -> ReconTaskOutput:
    """Surface-uncertainty reconstruction tasks (variant V3): POIs over all of S (M, 3) m and U_gs (M,), no instances.

    `visited_pois` (K, 3) m as for `reconstruction_tasks`."""
    t0 = time.perf_counter()
    S, U = _check_surface(S, U)
    members = downsample_indices(np.arange(len(S)), cfg.n_down)
    pts, sig = S[members], U[members]
    limit = cfg.max_pois  # the global cap already applies while picking: the most uncertain POIs come first
    eligible = poi_eligible(pts, visited_pois, cfg.poi_visit_radius, cfg.max_poi_visits)
    chosen = select_pois(pts, sig, cfg.d_poi, cfg.min_uncertainty, limit, eligible)
    pois: list[dict] = []
    if len(chosen):
        tree = cKDTree(pts)
        near = tree.query_ball_point(pts[chosen], cfg.surface_radius)
        for k, (c, nb) in enumerate(zip(chosen, near)):
            nb = np.sort(np.asarray(nb, np.int64))
            pois.append({"instance_id": -1, "poi_index": k, "xyz": pts[c], "sigma": float(sig[c]),
                         "targets": pts[nb], "target_sigma": sig[nb]})
    timings: dict[str, float] = {"n_instances": 0.0, "select_s": time.perf_counter() - t0}
    out = _score_and_build(pois, grid, esdf, cfg, robot_cfg, sensor_cfg, timings)
    out.timings["recon_tasks_s"] = time.perf_counter() - t0
    log.debug("recon tasks (surface): %d POIs, %d tasks in %.1f ms", len(pois), out.tasks.num_rows,
              1e3 * out.timings["recon_tasks_s"])
    return out


def generate_reconstruction_tasks(source: str | None, S: np.ndarray, U: np.ndarray, instances: pa.Table | None,
                                  point_instance: np.ndarray | None, grid: OccupancyGrid, esdf: Esdf, cfg: ReconTaskConfig,
                                  robot_cfg: RobotConfig, sensor_cfg: SensorConfig,
                                  visited_pois: np.ndarray | None = None) -> ReconTaskOutput:
    """Dispatch on the variant's task source: None (no reconstruction tasks), 'surface' or 'semantic'."""
    if source is None:
        return ReconTaskOutput(empty_table("tasks"), POIS.empty_table(), {"recon_tasks_s": 0.0, "n_tasks": 0.0})
    if source == "surface":
        return surface_tasks(S, U, grid, esdf, cfg, robot_cfg, sensor_cfg, visited_pois)
    if source == "semantic":
        if instances is None or point_instance is None:
            raise InputError("semantic reconstruction tasks need the instances table and point_instance")
        return reconstruction_tasks(S, U, instances, point_instance, grid, esdf, cfg, robot_cfg, sensor_cfg, visited_pois)
    raise InputError(f"unknown reconstruction task source {source!r}; use None, 'surface' or 'semantic'")
