"""Run metrics: exact surface distances (accuracy, completion, precision, recall), coverage, as `metrics` tables."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
import open3d as o3d
import pyarrow as pa
from scipy.spatial import cKDTree

from scanfleet.errors import InputError
from scanfleet.schema import make_table

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Metric:
    """One named value with its unit and a short description."""

    name: str
    value: float
    unit: str
    doc: str


def triangle_areas(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(F,) float64 areas (m^2) of triangles (F, 3) indexing vertices (V, 3)."""
    if len(triangles) == 0:
        return np.zeros(0)
    tris = np.asarray(vertices, dtype=np.float64)[np.asarray(triangles)]
    return 0.5 * np.linalg.norm(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]), axis=1)


def sample_triangles(vertices: np.ndarray, triangles: np.ndarray, n: int, seed: int) -> np.ndarray:
    """(n, 3) float64 points uniform by area over triangles (F, 3) of vertices (V, 3); empty for no area."""
    areas = triangle_areas(vertices, triangles)
    if n <= 0 or areas.sum() <= 0:
        return np.zeros((0, 3))
    rng = np.random.default_rng(seed)
    face = np.minimum(np.searchsorted(np.cumsum(areas), rng.random(n) * areas.sum(), side="right"), len(areas) - 1)
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    t = np.asarray(vertices, dtype=np.float64)[np.asarray(triangles)[face]]
    return t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])


def sample_mesh_points(mesh: o3d.geometry.TriangleMesh, n: int, seed: int) -> np.ndarray:
    """(n, 3) points sampled uniformly by area from a legacy mesh (empty array for an empty mesh)."""
    return sample_triangles(np.asarray(mesh.vertices), np.asarray(mesh.triangles), n, seed)


def samples_for_density(area_m2: float, samples_per_m2: float, max_samples: int = 5_000_000) -> int:
    """How many samples a surface of area_m2 gets at samples_per_m2 (at least 1 for a positive area, at most max_samples)."""
    if area_m2 <= 0:
        return 0
    return int(min(max_samples, max(1, math.ceil(area_m2 * samples_per_m2))))


class Surface:
    """A surface to measure against: triangles (exact point-to-triangle distances through Open3D's
    RaycastingScene, float32 inside) or, for a point-cloud reconstruction, its points (nearest-point distances)."""

    def __init__(self, vertices: np.ndarray, triangles: np.ndarray | None = None):
        self.vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
        self.triangles = None if triangles is None else np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
        self._index = None

    @classmethod
    def of(cls, geometry) -> "Surface":
        """A Surface from a legacy Open3D TriangleMesh or PointCloud, an (N, 3) point array, or a Surface."""
        if isinstance(geometry, Surface):
            return geometry
        if isinstance(geometry, o3d.geometry.TriangleMesh):
            if len(geometry.triangles) == 0 and len(geometry.vertices):
                return cls(np.asarray(geometry.vertices))  # a mesh file with points only
            return cls(np.asarray(geometry.vertices), np.asarray(geometry.triangles))
        if isinstance(geometry, o3d.geometry.PointCloud):
            return cls(np.asarray(geometry.points))
        points = np.asarray(geometry, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3:
            raise InputError(f"a surface is a triangle mesh, a point cloud or an (N, 3) array, not shape {points.shape}")
        return cls(points)

    @property
    def is_mesh(self) -> bool:
        """True when the surface has triangles."""
        return self.triangles is not None

    @property
    def area_m2(self) -> float:
        """Total triangle area in m^2 (0 for a point cloud)."""
        return float(triangle_areas(self.vertices, self.triangles).sum()) if self.is_mesh else 0.0

    @property
    def empty(self) -> bool:
        """No triangle with area (mesh) or no point (cloud)."""
        return self.area_m2 <= 0 if self.is_mesh else len(self.vertices) == 0

    def samples(self, samples_per_m2: float, seed: int, max_samples: int = 5_000_000) -> np.ndarray:
        """(n, 3) points on the surface: by area at samples_per_m2 for a mesh; a cloud's own points (a seeded subset
        of max_samples when larger)."""
        if self.is_mesh:
            return sample_triangles(self.vertices, self.triangles, samples_for_density(self.area_m2, samples_per_m2,
                                                                                         max_samples), seed)
        if len(self.vertices) > max_samples:
            keep = np.random.default_rng(seed).choice(len(self.vertices), max_samples, replace=False)
            return self.vertices[np.sort(keep)]
        return self.vertices

    def distance(self, points: np.ndarray) -> np.ndarray:
        """(N,) float64 metres from each point (N, 3) to the surface (inf when the surface is empty)."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if self.empty:
            return np.full(len(points), np.inf)
        if len(points) == 0:
            return np.zeros(0)
        if self.is_mesh:
            if self._index is None:
                # centre the coordinates so that float32 keeps sub-micrometre steps in a scene far from the origin
                self._offset = self.vertices.mean(axis=0)
                self._index = o3d.t.geometry.RaycastingScene()
                self._index.add_triangles(o3d.core.Tensor((self.vertices - self._offset).astype(np.float32)),
                                          o3d.core.Tensor(self.triangles.astype(np.uint32)))
            query = o3d.core.Tensor((points - self._offset).astype(np.float32))
            return self._index.compute_distance(query).numpy().astype(np.float64)
        if self._index is None:
            self._index = cKDTree(self.vertices)
        return self._index.query(points, workers=-1)[0]


def surface_metrics(reconstruction, ground_truth, samples_per_m2: float, recall_threshold: float = 0.05, seed: int = 0,
                    suffix: str = "", what: str = "ground truth") -> list[Metric]:
    """Accuracy, completion (mean and median, cm), precision and recall (share within recall_threshold metres).

    reconstruction and ground_truth: Surface.of inputs (a triangle mesh, a point cloud or (N, 3) points).
    Accuracy: distances from samples of the reconstruction (a cloud: its points) to the ground truth's triangles;
    completion and recall: from ground-truth samples (samples_per_m2 by area) to the reconstruction's triangles
    (a cloud: its nearest point). `suffix` goes before the unit (accuracy_observable_cm, recall_observable); the
    density is reported (samples_per_m2) only without a suffix.
    """
    rec, gt = Surface.of(reconstruction), Surface.of(ground_truth)
    if not gt.is_mesh:
        raise InputError("the ground truth must be a triangle mesh (exact distances need its triangles)")
    rec_points = rec.samples(samples_per_m2, seed)
    gt_points = gt.samples(samples_per_m2, seed + 1)
    n_rec, n_gt = len(rec_points), len(gt_points)
    nan = float("nan")
    if n_rec == 0 or n_gt == 0:
        log.warning("surface metrics%s: %d reconstruction and %d ground-truth samples; reporting NaN", suffix, n_rec, n_gt)
        acc = acc_med = comp = comp_med = precision = nan
        recall = 0.0 if n_gt else nan
    else:
        to_gt = gt.distance(rec_points)
        to_rec = rec.distance(gt_points)
        acc, acc_med = float(to_gt.mean() * 100), float(np.median(to_gt) * 100)
        comp, comp_med = float(to_rec.mean() * 100), float(np.median(to_rec) * 100)
        precision = float((to_gt < recall_threshold).mean())
        recall = float((to_rec < recall_threshold).mean())
    cm = f"{recall_threshold * 100:g} cm"
    rec_what = f"{n_rec} samples of the reconstruction" if rec.is_mesh else f"{n_rec} reconstructed points"
    rec_surface = "the reconstruction's triangles" if rec.is_mesh else "the nearest reconstructed point"
    return [
        Metric(f"accuracy{suffix}_cm", acc, "cm", f"mean distance from {rec_what} to the {what}'s triangles"),
        Metric(f"accuracy_median{suffix}_cm", acc_med, "cm", "median of the same distances"),
        Metric(f"completion{suffix}_cm", comp, "cm", f"mean distance from {n_gt} samples of the {what} to {rec_surface}"),
        Metric(f"completion_median{suffix}_cm", comp_med, "cm", "median of the same distances"),
        Metric(f"precision{suffix}", precision, "ratio", f"share of the reconstruction samples within {cm} of the {what}"),
        Metric(f"recall{suffix}", recall, "ratio", f"share of the {what} samples within {cm} of {rec_surface}"),
        Metric(f"gt_area{suffix}_m2", gt.area_m2, "m^2", f"area of the {what} mesh"),
    ] + ([] if suffix else [Metric("samples_per_m2", float(samples_per_m2), "1/m^2", "sampling density of the surfaces")])


def geometry_metrics(reconstructed: np.ndarray, ground_truth: np.ndarray, recall_threshold: float = 0.05) -> list[Metric]:
    """Nearest-sample accuracy and completion (cm) and recall between two point sets; kept for point sets without
    triangles on either side. Its accuracy has a floor of about the sample spacing: prefer `surface_metrics`."""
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
