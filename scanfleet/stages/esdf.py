"""The 2D Euclidean signed distance field (ESDF) a ground robot plans on, from the occupancy grid.

A column (x, y) of the grid is an obstacle when any occupied cell lies between
`floor + obstacle_z_min` and `floor + robot_top`; it is unknown when it is no obstacle and its
camera-height cell is unknown, or none of its cells up to `floor + low_check_height` was ever
observed (low furniture is only seen from a distance by a camera at 1 m; near a robot this check
is waived, see `low_check_free_radius`). With `unknown_as_obstacle` (the default) unknown columns count as
obstacles, so that paths and viewpoints stay in known free space. The distance is signed: positive
outside obstacles (metres from the cell centre to the nearest obstacle cell centre), negative inside.
Traversable cells have a distance of at least footprint radius + safety margin plus half a cell (the
obstacle cell's own half width); reachable cells are the traversable ones 4-connected to a robot
(4-connected components are exactly those of the 8-connected path graph that forbids corner cutting).
Unknown columns within footprint + margin + one cell of a robot count as free (a robot stands in
free space), so a robot that has seen little around itself can still leave its spot.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from scanfleet.config import RobotConfig
from scanfleet.stages.occupancy import OccupancyGrid
from scanfleet.config import EsdfConfig

log = logging.getLogger(__name__)



@dataclass
class Esdf:
    """2D maps (nx, ny) over the grid's xy cells; origin (2,) is the corner of cell (0, 0), metres."""

    origin: np.ndarray
    resolution: float
    camera_z: float
    obstacle: np.ndarray
    unknown: np.ndarray
    free: np.ndarray
    distance: np.ndarray
    clearance: float
    traversable: np.ndarray
    reachable: np.ndarray
    component: np.ndarray | None = None  # (nx, ny) int32 label of each traversable cell's 4-connected component (the grid graph forbids corner cutting, so these are its components), 0 elsewhere

    @property
    def shape(self) -> tuple[int, int]:
        """(nx, ny) cells."""
        return self.obstacle.shape  # type: ignore[return-value]

    def world_to_cell(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2+) metres -> (N, 2) int cell indices (may lie outside the map)."""
        xy = np.asarray(xy, float).reshape(-1, np.shape(xy)[-1])[:, :2]
        return np.floor((xy - self.origin) / self.resolution).astype(np.int64)

    def cell_centers(self, cells: np.ndarray) -> np.ndarray:
        """(N, 2) cell indices -> (N, 2) metres of the cell centres."""
        return self.origin + (np.asarray(cells, float) + 0.5) * self.resolution

    def inside(self, cells: np.ndarray) -> np.ndarray:
        """(N,) bool: which (N, 2) cell indices lie inside the map."""
        cells = np.asarray(cells)
        return np.all((cells >= 0) & (cells < np.array(self.shape)), axis=1)

    def lookup(self, layer: np.ndarray, xy: np.ndarray, outside=False) -> np.ndarray:
        """Values of a 2D layer (nx, ny) at (N, 2+) world points (nearest cell); `outside` off the map."""
        cells = self.world_to_cell(xy)
        ok = self.inside(cells)
        out = np.full(len(cells), outside, dtype=layer.dtype)
        out[ok] = layer[cells[ok, 0], cells[ok, 1]]
        return out

    def segment_traversable(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """(N,) bool: whether the straight segments a (N, 2+) -> b (N, 2+) stay on traversable cells."""
        return segments_on(self.traversable, self.origin, self.resolution, a, b)


def segments_on(mask: np.ndarray, origin: np.ndarray, resolution: float, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N,) bool: whether segments a -> b (N, 2+ metres) only cross True cells of the 2D mask (sampled every 1/3 cell)."""
    a = np.asarray(a, float).reshape(-1, np.shape(a)[-1])[:, :2]
    b = np.asarray(b, float).reshape(-1, np.shape(b)[-1])[:, :2]
    if not len(a):
        return np.zeros(0, bool)
    length = np.linalg.norm(b - a, axis=1)
    n = np.maximum(np.ceil(length / (resolution / 3.0)).astype(int), 1)
    n_max = int(n.max())
    t = np.arange(n_max + 1) / n_max
    # per segment, sample at its own resolution by scaling t; cap at 1
    ts = np.minimum(t[None, :] * (n_max / n)[:, None], 1.0)
    pts = a[:, None, :] + ts[..., None] * (b - a)[:, None, :]
    cells = np.floor((pts - origin) / resolution).astype(np.int64)
    nx, ny = mask.shape
    inside = (cells[..., 0] >= 0) & (cells[..., 0] < nx) & (cells[..., 1] >= 0) & (cells[..., 1] < ny)
    ok = np.zeros(cells.shape[:2], bool)
    ok[inside] = mask[cells[..., 0][inside], cells[..., 1][inside]]
    return ok.all(axis=1)


def obstacle_layers(grid: OccupancyGrid, cfg: EsdfConfig, camera_height: float) -> tuple[slice, int]:
    """The grid's z-layers whose cell centres lie in the obstacle band, and the layer holding the camera height."""
    res, z0 = grid.resolution, grid.origin[2]
    nz = grid.shape[2]
    centres = z0 + (np.arange(nz) + 0.5) * res - cfg.floor_z
    layers = np.flatnonzero((centres >= cfg.obstacle_z_min - 1e-9) & (centres <= cfg.robot_top + 1e-9))
    k_cam = int(np.clip(np.floor((cfg.floor_z + camera_height - z0) / res + 1e-6), 0, nz - 1))
    if not len(layers):
        return slice(k_cam, k_cam + 1), k_cam
    return slice(int(layers[0]), int(layers[-1]) + 1), k_cam


def compute_esdf(
    grid: OccupancyGrid,
    cfg: EsdfConfig,
    robot_cfg: RobotConfig,
    robot_positions: np.ndarray | None = None,
) -> Esdf:
    """The 2D ESDF, traversable and reachable maps of the grid; robot_positions (R, 2+) seed reachability (m)."""
    band, k_cam = obstacle_layers(grid, cfg, robot_cfg.camera_height)
    occupied_band = grid.observed[:, :, band] & (grid.log_odds[:, :, band] > grid.cfg.occupied_threshold)
    obstacle = occupied_band.any(axis=2)
    cam_known = grid.observed[:, :, k_cam]
    unknown = ~cam_known & ~obstacle
    res = grid.resolution
    clearance = robot_cfg.footprint_radius + cfg.safety_margin
    low_unseen = np.zeros_like(unknown)
    if cfg.low_check_height > cfg.obstacle_z_min:
        z = grid.origin[2] + (np.arange(grid.shape[2]) + 0.5) * res - cfg.floor_z
        low = np.flatnonzero((z >= cfg.obstacle_z_min - 1e-9) & (z <= cfg.low_check_height + 1e-9))
        if len(low):
            low_unseen = ~grid.observed[:, :, low[0]:low[-1] + 1].any(axis=2) & ~obstacle & ~unknown
    if robot_positions is not None and cfg.robots_clear_unknown and len(robot_positions):
        xy = np.asarray(robot_positions, float)[:, :2]
        unknown &= ~_discs(grid.origin[:2], res, unknown.shape, xy, clearance + res)
        low_unseen &= ~_discs(grid.origin[:2], res, unknown.shape, xy, cfg.low_check_free_radius)
    unknown |= low_unseen
    free = cam_known & ~obstacle
    blocked = obstacle | unknown if cfg.unknown_as_obstacle else obstacle
    if blocked.all():
        distance = np.full(blocked.shape, -np.inf, np.float32)
    elif not blocked.any():
        distance = np.full(blocked.shape, np.inf, np.float32)
    else:
        outside = ndimage.distance_transform_edt(~blocked, sampling=res)
        inside = ndimage.distance_transform_edt(blocked, sampling=res)
        distance = (outside - inside).astype(np.float32)
    traversable = distance >= clearance + 0.5 * res - 1e-6
    esdf = Esdf(origin=grid.origin[:2].copy(), resolution=res, camera_z=cfg.floor_z + robot_cfg.camera_height,
                obstacle=obstacle, unknown=unknown, free=free, distance=distance, clearance=clearance,
                traversable=traversable, reachable=traversable.copy(),
                component=ndimage.label(traversable)[0].astype(np.int32))
    if robot_positions is not None:
        esdf.reachable = reachable_from(esdf, robot_positions)
    return esdf


def _discs(origin: np.ndarray, res: float, shape: tuple[int, int], centres: np.ndarray, radius: float) -> np.ndarray:
    """(nx, ny) bool: cells whose centres lie within radius (m) of any of the centres (N, 2)."""
    out = np.zeros(shape, bool)
    r = int(np.ceil(radius / res)) + 1
    for cx, cy in centres:
        i, j = int(np.floor((cx - origin[0]) / res)), int(np.floor((cy - origin[1]) / res))
        i0, i1, j0, j1 = max(i - r, 0), min(i + r + 1, shape[0]), max(j - r, 0), min(j + r + 1, shape[1])
        if i0 >= i1 or j0 >= j1:
            continue
        xs = origin[0] + (np.arange(i0, i1) + 0.5) * res - cx
        ys = origin[1] + (np.arange(j0, j1) + 0.5) * res - cy
        out[i0:i1, j0:j1] |= xs[:, None] ** 2 + ys[None, :] ** 2 <= radius ** 2
    return out


def nearest_traversable(esdf: Esdf, xy: np.ndarray, max_distance: float, mask: np.ndarray | None = None) -> np.ndarray:
    """(N, 2) cells: each point's own cell when on the mask (default traversable), else the nearest mask cell within max_distance, else -1."""
    mask = esdf.traversable if mask is None else mask
    cells = esdf.world_to_cell(xy)
    cells = np.clip(cells, 0, np.array(esdf.shape) - 1)
    out = cells.copy()
    on = mask[cells[:, 0], cells[:, 1]]
    if on.all():
        return out
    if not mask.any():
        out[~on] = -1
        return out
    _, idx = ndimage.distance_transform_edt(~mask, return_indices=True)
    for n in np.flatnonzero(~on):
        i, j = cells[n]
        near = np.array([idx[0, i, j], idx[1, i, j]])
        if np.hypot(*(near - cells[n])) * esdf.resolution <= max_distance + 1e-9:
            out[n] = near
        else:
            out[n] = -1
    return out


def components_at(esdf: Esdf, positions: np.ndarray, snap_distance: float = 1.0) -> np.ndarray:
    """(N,) traversable-component label at each position (N, 2+) after snapping within snap_distance; 0 = none."""
    labels = esdf.component if esdf.component is not None else ndimage.label(esdf.traversable)[0]
    positions = np.asarray(positions, float)
    if not len(positions):
        return np.zeros(0, np.int32)
    cells = nearest_traversable(esdf, positions.reshape(len(positions), -1), snap_distance)
    out = np.zeros(len(cells), np.int32)
    ok = cells[:, 0] >= 0
    out[ok] = labels[cells[ok, 0], cells[ok, 1]]
    return out


def reachable_from(esdf: Esdf, positions: np.ndarray, snap_distance: float = 1.0) -> np.ndarray:
    """(nx, ny) bool: traversable cells 4-connected to any of the positions (N, 2+) (each snapped within snap_distance)."""
    labels = esdf.component if esdf.component is not None else ndimage.label(esdf.traversable)[0]
    ids = sorted({int(i) for i in components_at(esdf, positions, snap_distance) if i > 0})
    if not ids:
        log.warning("no robot is on or near a traversable cell; nothing is reachable")
        return np.zeros_like(esdf.traversable)
    return np.isin(labels, ids)
