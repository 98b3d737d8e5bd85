"""Run metrics: geometry (accuracy, completion, recall), coverage, path length, as `metrics` tables."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import open3d as o3d
import pyarrow as pa
from scipy.spatial import cKDTree

from scanfleet.schema import make_table

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Metric:
    """One named value with its unit and a short description."""

    name: str
    value: float
    unit: str
    doc: str


def sample_mesh_points(mesh: o3d.geometry.TriangleMesh, n: int, seed: int) -> np.ndarray:
    """(n, 3) points sampled uniformly by area from a legacy mesh (empty array for an empty mesh)."""
    if len(mesh.triangles) == 0:
        return np.zeros((0, 3))
    vertices = np.asarray(mesh.vertices)
    tris = vertices[np.asarray(mesh.triangles)]
    areas = 0.5 * np.linalg.norm(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]), axis=1)
    if areas.sum() <= 0:
        return np.zeros((0, 3))
    rng = np.random.default_rng(seed)
    face = rng.choice(len(tris), size=n, p=areas / areas.sum())
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    t = tris[face]
    return t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])


def geometry_metrics(reconstructed: np.ndarray, ground_truth: np.ndarray, recall_threshold: float = 0.05) -> list[Metric]:
    """Accuracy and completion (mean nearest distances, cm) and recall (share of GT points within the threshold)."""
    n_rec, n_gt = len(reconstructed), len(ground_truth)
    if n_rec == 0 or n_gt == 0:
        log.warning("geometry metrics: %d reconstructed and %d ground-truth points; reporting NaN", n_rec, n_gt)
        nan = float("nan")
        acc = comp = nan
        recall = 0.0 if n_gt else nan
    else:
        d_rec_to_gt, _ = cKDTree(ground_truth).query(reconstructed, workers=-1)
        d_gt_to_rec, _ = cKDTree(reconstructed).query(ground_truth, workers=-1)
        acc = float(d_rec_to_gt.mean() * 100.0)
        comp = float(d_gt_to_rec.mean() * 100.0)
        recall = float((d_gt_to_rec < recall_threshold).mean())
    return [
        Metric("accuracy_cm", acc, "cm", f"mean distance from {n_rec} reconstructed-mesh samples to the ground truth"),
        Metric("completion_cm", comp, "cm", f"mean distance from {n_gt} ground-truth samples to the reconstruction"),
        Metric("recall", recall, "ratio", f"share of ground-truth samples within {recall_threshold * 100:.0f} cm of the reconstruction"),
    ]


def metrics_table(metrics: list[Metric]) -> pa.Table:
    """Metrics -> a `metrics` table."""
    return make_table("metrics", {
        "name": [m.name for m in metrics], "value": [float(m.value) for m in metrics],
        "unit": [m.unit for m in metrics], "doc": [m.doc for m in metrics]})


def metrics_dict(table: pa.Table) -> dict[str, float]:
    """A `metrics` table -> {name: value}."""
    return dict(zip(table["name"].to_pylist(), table["value"].to_pylist()))


class FreeSpaceOracle:
    """Point queries on a scene's ground-truth free space, from a fine grid (0.05 m) built once."""

    def __init__(self, scene, voxel: float = 0.05):
        self.origin, shape = scene.grid_for(voxel, margin=0.1)
        self.voxel = voxel
        self.free = scene.free_space_mask(self.origin, voxel, shape)

    def is_free(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) metres -> (N,) True where the point is in free space inside the building."""
        cells = np.floor((np.asarray(points) - self.origin) / self.voxel).astype(int)
        ok = np.all((cells >= 0) & (cells < np.array(self.free.shape)), axis=1)
        out = np.zeros(len(cells), bool)
        out[ok] = self.free[tuple(cells[ok].T)]
        return out


def reachable_free_space(scene, grid, starts: np.ndarray, camera_height: float) -> np.ndarray:
    """(nx, ny, nz) bool over an occupancy grid: ground-truth free cells in the camera band (camera height
    +- 0.5 m above the floor) that are 6-connected inside the band to a robot's start camera position."""
    from scipy import ndimage

    free = scene.free_space_mask(grid.origin, grid.resolution, grid.shape)
    z = grid.origin[2] + (np.arange(grid.shape[2]) + 0.5) * grid.resolution - scene.floor_z
    band = np.abs(z - camera_height) <= 0.5
    labels, _ = ndimage.label(free & band[None, None, :])
    seeds = grid.world_to_cell(np.asarray(starts)[:, :3])
    inside = grid.inside(seeds)
    ids = [labels[tuple(c)] for c in seeds[inside] if labels[tuple(c)] > 0]
    return np.isin(labels, ids) if ids else np.zeros(grid.shape, bool)


def coverage(grid, reachable: np.ndarray) -> float:
    """Share of the reachable free cells that the grid has observed (free or occupied)."""
    total = int(reachable.sum())
    return float((grid.observed & reachable).sum() / total) if total else float("nan")
