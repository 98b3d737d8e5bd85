"""The 2D Euclidean signed distance field (ESDF) a ground robot plans on, from the occupancy grid.

A column (x, y) of the grid is an obstacle when any occupied cell lies between
`floor + obstacle_z_min` and `floor + robot_top`; it is unknown when its camera-height cell is
unknown (and it is no obstacle). With `unknown_as_obstacle` (the default) unknown columns count as
obstacles, so that paths and viewpoints stay in known free space. The distance is signed: positive
outside obstacles (metres from the cell centre to the nearest obstacle cell centre), negative inside.
Traversable cells have a distance of at least footprint radius + safety margin plus half a cell (the
obstacle cell's own half width); reachable cells are the traversable ones connected (8-neighbours)
to a robot.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from scanfleet.config import RobotConfig
from scanfleet.stages.occupancy import OccupancyGrid
from scanfleet.stages.planning_config import EsdfConfig

log = logging.getLogger(__name__)

_EIGHT = np.ones((3, 3), bool)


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
    free = cam_known & ~obstacle
    blocked = obstacle | unknown if cfg.unknown_as_obstacle else obstacle
    res = grid.resolution
    if blocked.all():
        distance = np.full(blocked.shape, -np.inf, np.float32)
    elif not blocked.any():
        distance = np.full(blocked.shape, np.inf, np.float32)
    else:
        outside = ndimage.distance_transform_edt(~blocked, sampling=res)
        inside = ndimage.distance_transform_edt(blocked, sampling=res)
        distance = (outside - inside).astype(np.float32)
    clearance = robot_cfg.footprint_radius + cfg.safety_margin
    traversable = distance >= clearance + 0.5 * res - 1e-6
    esdf = Esdf(origin=grid.origin[:2].copy(), resolution=res, camera_z=cfg.floor_z + robot_cfg.camera_height,
                obstacle=obstacle, unknown=unknown, free=free, distance=distance, clearance=clearance,
                traversable=traversable, reachable=traversable.copy())
    if robot_positions is not None:
        esdf.reachable = reachable_from(esdf, robot_positions)
    return esdf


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


def reachable_from(esdf: Esdf, positions: np.ndarray, snap_distance: float = 1.0) -> np.ndarray:
    """(nx, ny) bool: traversable cells 8-connected to any of the positions (N, 2+) (each snapped within snap_distance)."""
    labels, _ = ndimage.label(esdf.traversable, structure=_EIGHT)
    seeds = nearest_traversable(esdf, np.asarray(positions, float).reshape(len(positions), -1), snap_distance)
    ids = {int(labels[i, j]) for i, j in seeds if i >= 0 and labels[i, j] > 0}
    if not ids:
        log.warning("no robot is on or near a traversable cell; nothing is reachable")
        return np.zeros_like(esdf.traversable)
    return np.isin(labels, sorted(ids))
