"""The 3D occupancy grid: log-odds per cell, free space carved along each ray, hits marked occupied.

Written by hand (vectorised NumPy) because Open3D has no probabilistic occupancy map and OctoMap
has no maintained Python wheel; the update is the usual one (each cell gets at most one miss or
hit per frame, log-odds clamped), so that a cell seen free many times needs several hits to flip.
"""

from __future__ import annotations

import logging

import numpy as np
import pyarrow as pa

from scanfleet.config import OccupancyConfig
from scanfleet.errors import StoreError
from scanfleet.frames import Frame
from scanfleet.geometry import backproject
from scanfleet.schema import empty_table, make_table, table_metadata

log = logging.getLogger(__name__)

UNKNOWN, FREE, OCCUPIED = 0, 1, 2


class OccupancyGrid:
    """A dense grid over a fixed box: origin (3,) metres of the corner of cell (0, 0, 0), shape (nx, ny, nz)."""

    def __init__(self, origin: np.ndarray, shape: tuple[int, int, int], cfg: OccupancyConfig):
        self.cfg = cfg
        self.resolution = cfg.resolution
        self.origin = np.asarray(origin, dtype=np.float64)
        self.shape = tuple(int(s) for s in shape)
        self.log_odds = np.zeros(self.shape, np.float32)
        self.observed = np.zeros(self.shape, bool)
        self.changed_box: tuple[np.ndarray, np.ndarray] | None = None  # cell index box of the last update

    @classmethod
    def for_bounds(cls, bounds_min: np.ndarray, bounds_max: np.ndarray, cfg: OccupancyConfig) -> "OccupancyGrid":
        """A grid covering the box [bounds_min, bounds_max] (metres) plus the configured margin."""
        lo = np.asarray(bounds_min, float) - cfg.margin
        hi = np.asarray(bounds_max, float) + cfg.margin
        shape = np.maximum(np.ceil((hi - lo) / cfg.resolution).astype(int), 1)
        return cls(lo, tuple(shape), cfg)

    # -- queries --------------------------------------------------------------------------------

    def states(self) -> np.ndarray:
        """(nx, ny, nz) int8: 0 unknown, 1 free, 2 occupied."""
        out = np.zeros(self.shape, np.int8)
        out[self.observed] = FREE
        out[self.observed & (self.log_odds > self.cfg.occupied_threshold)] = OCCUPIED
        return out

    def world_to_cell(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) metres -> (N, 3) int cell indices (may lie outside the grid)."""
        return np.floor((np.asarray(points) - self.origin) / self.resolution).astype(np.int64)

    def cell_centers(self, cells: np.ndarray) -> np.ndarray:
        """(N, 3) cell indices -> (N, 3) metres of the cell centres."""
        return self.origin + (np.asarray(cells) + 0.5) * self.resolution

    def inside(self, cells: np.ndarray) -> np.ndarray:
        """(N,) bool: which cell indices lie inside the grid."""
        return np.all((cells >= 0) & (cells < np.array(self.shape)), axis=1)

    def counts(self) -> dict[str, int]:
        """Numbers of unknown, free and occupied cells."""
        s = self.states()
        return {"unknown": int((s == UNKNOWN).sum()), "free": int((s == FREE).sum()), "occupied": int((s == OCCUPIED).sum())}

    # -- updates --------------------------------------------------------------------------------

    def integrate(self, frame: Frame) -> None:
        """Carve free cells along each (strided) ray of the frame and mark its returns occupied."""
        cfg = self.cfg
        stride = cfg.ray_stride or auto_ray_stride(frame.intrinsics.fx, self.resolution)
        origin = frame.pose[:3, 3]
        hits, _ = backproject(frame.depth, frame.intrinsics, frame.pose, stride)
        if not len(hits):
            log.warning("frame %d of robot %d has no valid depth; the occupancy grid is unchanged", frame.frame_index, frame.robot)
            return
        hit_cells = self.world_to_cell(hits)
        inside_hits = self.inside(hit_cells)
        origin_inside = bool(self.inside(self.world_to_cell(origin[None]))[0])
        if origin_inside:  # the grid is a box: rays between points inside it stay inside, no per-sample check
            hits, hit_cells = hits[inside_hits], hit_cells[inside_hits]
        hit_flat = np.unique(self._flat(hit_cells[self.inside(hit_cells)] if not origin_inside else hit_cells))
        # a scratch mask over the grid instead of np.unique: linear in the samples, no sort
        scratch = np.zeros(self.log_odds.size, bool)
        samples = self._ray_cells(origin, hits)
        scratch[self._flat(samples) if origin_inside else self._flat_inside(samples)] = True
        scratch[hit_flat] = False
        miss_flat = np.flatnonzero(scratch)
        lo = self.log_odds.reshape(-1)
        obs = self.observed.reshape(-1)
        lo[miss_flat] = np.maximum(lo[miss_flat] + cfg.log_odds_miss, cfg.log_odds_min)
        lo[hit_flat] = np.minimum(lo[hit_flat] + cfg.log_odds_hit, cfg.log_odds_max)
        obs[miss_flat] = True
        obs[hit_flat] = True
        touched = np.concatenate([hit_flat, miss_flat])
        if len(touched):
            idx = np.stack(np.unravel_index(touched, self.shape), axis=1)
            box = (idx.min(axis=0), idx.max(axis=0))
            if self.changed_box is None:
                self.changed_box = box
            else:
                self.changed_box = (np.minimum(self.changed_box[0], box[0]), np.maximum(self.changed_box[1], box[1]))

    def _ray_cells(self, origin: np.ndarray, ends: np.ndarray) -> np.ndarray:
        """Cells passed by rays origin -> end, sampled every half cell, stopping one half cell before a return."""
        step = 0.5 * self.resolution
        vec = (ends - origin).astype(np.float32)
        length = np.linalg.norm(vec, axis=1)
        stop = length - step  # leave the hit cell to the hit update
        n_max = int(np.ceil(max(stop.max(initial=0.0), 0.0) / step)) + 1
        # in cell units relative to the grid origin, so a sample's cell is a floor
        start_cells = ((origin - self.origin) / self.resolution).astype(np.float32)
        unit = vec / np.maximum(length, 1e-9)[:, None] / np.float32(self.resolution)
        cells = []
        for first in range(0, n_max, 32):  # chunks of steps keep memory bounded (rays x steps)
            t = (np.arange(first, min(first + 32, n_max)) * step).astype(np.float32)
            valid = t[None, :] < stop[:, None]
            if not valid.any():
                break
            ray, k = np.nonzero(valid)
            cells.append(np.floor(start_cells + unit[ray] * t[k, None]).astype(np.int32))
        return np.concatenate(cells) if cells else np.zeros((0, 3), np.int32)

    def _flat(self, cells: np.ndarray) -> np.ndarray:
        """Flat indices of cells known to lie inside the grid."""
        nx, ny, nz = self.shape
        c = cells.astype(np.int64, copy=False)
        return (c[:, 0] * ny + c[:, 1]) * nz + c[:, 2]

    def _flat_inside(self, cells: np.ndarray) -> np.ndarray:
        cells = cells[self.inside(cells)]
        return np.ravel_multi_index(cells.T, self.shape) if len(cells) else np.zeros(0, np.int64)

    def _flat_unique(self, cells: np.ndarray) -> np.ndarray:
        return np.unique(self._flat_inside(cells))

    # -- snapshots ------------------------------------------------------------------------------

    def to_table(self) -> pa.Table:
        """Snapshot of the observed cells (schema `occupancy_cells`), grid geometry in the metadata."""
        meta = {"origin": ",".join(repr(float(v)) for v in self.origin), "resolution": repr(float(self.resolution)),
                "shape": ",".join(str(s) for s in self.shape), "unit": "m", "frame": "world",
                "changed_box": "" if self.changed_box is None else
                ",".join(str(int(v)) for v in np.concatenate(self.changed_box))}
        flat = np.flatnonzero(self.observed.reshape(-1))
        if not len(flat):
            return empty_table("occupancy_cells", meta)
        i, j, k = np.unravel_index(flat, self.shape)
        lo = self.log_odds.reshape(-1)[flat]
        state = np.where(lo > self.cfg.occupied_threshold, OCCUPIED, FREE).astype(np.int8)
        return make_table("occupancy_cells", {"i": i.astype(np.int32), "j": j.astype(np.int32), "k": k.astype(np.int32),
                                              "log_odds": lo.astype(np.float32), "state": state}, meta)

    @classmethod
    def from_table(cls, table: pa.Table, cfg: OccupancyConfig) -> "OccupancyGrid":
        """Restore a grid from an `occupancy_cells` snapshot."""
        meta = table_metadata(table)
        try:
            origin = np.array([float(v) for v in meta["origin"].split(",")])
            shape = tuple(int(v) for v in meta["shape"].split(","))
            resolution = float(meta["resolution"])
        except (KeyError, ValueError):
            raise StoreError("occupancy snapshot lacks its grid metadata (origin, shape, resolution)") from None
        if abs(resolution - cfg.resolution) > 1e-9:
            raise StoreError(f"occupancy snapshot has resolution {resolution} but the config asks for {cfg.resolution}")
        grid = cls(origin, shape, cfg)
        if meta.get("changed_box"):
            box = np.array([int(v) for v in meta["changed_box"].split(",")])
            grid.changed_box = (box[:3], box[3:])
        if table.num_rows:
            flat = np.ravel_multi_index((table["i"].to_numpy(), table["j"].to_numpy(), table["k"].to_numpy()), shape)
            grid.log_odds.reshape(-1)[flat] = table["log_odds"].to_numpy()
            grid.observed.reshape(-1)[flat] = True
        return grid


def auto_ray_stride(fx: float, resolution: float, distance: float = 3.0) -> int:
    """Pixel stride at which neighbouring rays are about one cell apart at `distance` metres (at least 1);
    farther cells that a frame's rays skip are filled by the neighbouring frames."""
    return max(1, int(fx * resolution / distance))


def update_occupancy(grid: OccupancyGrid, frames: list[Frame]) -> OccupancyGrid:
    """Integrate frames into the grid in place and return it; `grid.changed_box` holds the updated box."""
    grid.changed_box = None
    for frame in frames:
        grid.integrate(frame)
    return grid
