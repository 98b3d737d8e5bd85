"""Floor and free space of a scanned mesh, from its geometry: robust to floor slabs, holes and flipped faces.

Floor (``detect_floor``): the horizontal faces (|n_z| >= 0.9, either winding) are binned by height in 2 cm
bins; the candidates are the floor-labelled ones when the mesh has any, else all of them. The floor is the
lowest bin holding at least a fifth of the largest bin's area (and 0.25 m^2) that has open space above
it: rays cast upwards from its faces travel at least 0.3 m for most of them. The underside of a slab
fails that test (its rays hit the slab's top a few centimetres up), a stray low triangle fails the area
test, and the test needs no face orientation.

Free space (``flood_free_space``), from the floor up, on a voxel grid:

1. The surface is voxelised (points sampled on every triangle at a quarter voxel, any winding).
2. A cell is *supported* when a horizontal surface (floor, slab, furniture top) lies below it in its
   column; holes in those surfaces narrower than twice ``hole_close`` are filled by a grey opening of the
   lowest-surface map (which does not grow it past its outer edge). Outside the scanned rooms (past an
   open door, beyond a hole in a wall, above walls without a ceiling) nothing is below, so a flood that
   leaks out stops there.
3. Candidates: cells above the floor, not on the surface, supported. Their 6-connected components are
   kept when a robot fits on their floor: the band from the floor to ``robot_height`` is free over an
   area that, eroded by ``robot_radius``, is at least 1 m^2 and a twentieth of the largest one. That
   drops the insides of closed furniture, of walls and of the thin shells outside the walls.

No ray needs to hit a front face, so meshes with holes, mixed winding or no ceiling work.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

log = logging.getLogger(__name__)

HORIZONTAL_NZ = 0.9
FLOOR_BIN = 0.02  # m
OPEN_ABOVE = 0.3  # m
MIN_WALK_AREA = 1.0  # m^2: a free region whose walkable floor is smaller is the inside of furniture or walls


@dataclass(frozen=True)
class FloorEstimate:
    """The floor height (m), the horizontal area found there (m^2), and what it came from ('labels' or 'geometry')."""

    z: float
    area: float
    source: str


def horizontal_faces(face_normals: np.ndarray) -> np.ndarray:
    """(F,) bool: faces whose normal is within about 25 degrees of vertical, up or down."""
    return np.abs(face_normals[:, 2]) >= HORIZONTAL_NZ


def _open_above(raycast, points: np.ndarray) -> np.ndarray:
    """(N,) bool: a ray cast straight up from 1 cm above each point travels at least OPEN_ABOVE metres."""
    import open3d as o3d

    rays = np.zeros((len(points), 6), np.float32)
    rays[:, :3] = points + np.array([0.0, 0.0, 0.01])
    rays[:, 5] = 1.0
    t = raycast.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    return ~(t < OPEN_ABOVE)


def detect_floor(vertices: np.ndarray, triangles: np.ndarray, face_normals: np.ndarray, face_areas: np.ndarray,
                 floor_faces: np.ndarray | None = None, raycast=None, seed: int = 0) -> FloorEstimate:
    """The floor of a mesh (see the module docstring); floor_faces: (F,) bool of faces labelled floor, or None."""
    import open3d as o3d

    horizontal = horizontal_faces(face_normals)
    source = "geometry"
    if floor_faces is not None and (floor_faces & horizontal).any():
        candidates = floor_faces & horizontal
        source = "labels"
    else:
        candidates = horizontal
    z_all = vertices[triangles].astype(np.float64)[:, :, 2].mean(axis=1)
    if not candidates.any():
        z0 = float(vertices[:, 2].min())
        log.warning("the mesh has no horizontal faces; its floor is taken at its lowest point (%.3f m)", z0)
        return FloorEstimate(z0, 0.0, "lowest point")
    if raycast is None:
        raycast = o3d.t.geometry.RaycastingScene()
        raycast.add_triangles(o3d.core.Tensor(np.ascontiguousarray(vertices, np.float32)),
                              o3d.core.Tensor(np.ascontiguousarray(triangles, np.uint32)))
    idx = np.nonzero(candidates)[0]
    z = z_all[idx]
    bins = np.floor((z - z.min()) / FLOOR_BIN).astype(np.int64)
    area = np.bincount(bins, weights=face_areas[idx])
    min_area = max(0.2 * area.max(), min(0.25, 0.5 * area.max()))
    rng = np.random.default_rng(seed)
    centroids = vertices[triangles[idx]].astype(np.float64).mean(axis=1)
    for b in np.nonzero(area >= min_area)[0]:
        sel = np.nonzero(np.abs(bins - b) <= 1)[0]  # the bin and its neighbours: a floor 2 cm uneven is one floor
        weights = face_areas[idx[sel]]
        probe = sel[rng.choice(len(sel), size=min(256, len(sel)), replace=True, p=weights / weights.sum())]
        if _open_above(raycast, centroids[probe]).mean() >= 0.5:
            in_bin = bins[sel] == b
            zb = float(np.average(z[sel][in_bin], weights=weights[in_bin]))
            return FloorEstimate(zb, float(weights.sum()), source)
    b = int(np.argmax(area))
    zb = float(np.average(z[bins == b], weights=face_areas[idx][bins == b]))
    log.warning("no horizontal surface of the mesh has open space above it; the floor is taken at its largest one (%.3f m)", zb)
    return FloorEstimate(zb, float(area[b]), source)


def surface_points(vertices: np.ndarray, triangles: np.ndarray, spacing: float) -> np.ndarray:
    """(N, 3) float64 points on every triangle, no two neighbours farther apart than about `spacing`."""
    tri = vertices[triangles].astype(np.float64)
    edges = np.stack([np.linalg.norm(tri[:, 1] - tri[:, 0], axis=1), np.linalg.norm(tri[:, 2] - tri[:, 1], axis=1),
                      np.linalg.norm(tri[:, 0] - tri[:, 2], axis=1)], axis=1)
    steps = np.maximum(1, np.ceil(edges.max(axis=1) / spacing)).astype(np.int64)
    out = [tri.reshape(-1, 3)]
    for n in np.unique(steps):
        if n == 1:
            continue
        sel = tri[steps == n]
        i, j = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
        keep = (i + j) <= n
        u, v = (i[keep] / n), (j[keep] / n)  # (P,)
        pts = (sel[:, None, 0] + u[None, :, None] * (sel[:, None, 1] - sel[:, None, 0])
               + v[None, :, None] * (sel[:, None, 2] - sel[:, None, 0]))
        out.append(pts.reshape(-1, 3))
    return np.concatenate(out)


@dataclass(frozen=True)
class FreeSpace:
    """Free cells of a voxel grid: free[i, j, k] is the cell whose centre is origin + (i + 0.5, j + 0.5, k + 0.5) * voxel."""

    origin: np.ndarray
    voxel: float
    free: np.ndarray
    floor_z: float

    def lookup(self, origin, voxel: float, shape) -> np.ndarray:
        """Bool grid (shape) of another grid's cell centres: True where the centre lies in a free cell."""
        origin = np.asarray(origin, dtype=np.float64)
        out = np.ones(tuple(int(s) for s in shape), dtype=bool)
        index = []
        for k in range(3):
            c = origin[k] + (np.arange(out.shape[k]) + 0.5) * voxel
            i = np.floor((c - self.origin[k]) / self.voxel).astype(np.int64)
            ok = (i >= 0) & (i < self.free.shape[k])
            shape_k = [1, 1, 1]
            shape_k[k] = -1
            out &= ok.reshape(shape_k)
            index.append(np.clip(i, 0, self.free.shape[k] - 1))
        return out & self.free[np.ix_(*index)]


def flood_free_space(vertices: np.ndarray, triangles: np.ndarray, floor_z: float, voxel: float = 0.05,
                     robot_radius: float = 0.2, robot_height: float = 1.2, hole_close: float = 0.15) -> FreeSpace:
    """Free space from the floor up (module docstring): the grid covers the mesh from half a voxel under the floor."""
    from scipy import ndimage

    # the margin is wider than the hole-closing disk, so the opening cannot fill the space around the building
    margin = hole_close + 3 * voxel
    lo = vertices.min(axis=0).astype(np.float64) - margin
    hi = vertices.max(axis=0).astype(np.float64) + margin
    lo[2] = floor_z - 0.5 * voxel  # the floor lies mid-cell in the bottom layer
    hi[2] = max(hi[2] - margin, floor_z + robot_height + voxel)
    shape = tuple(int(s) for s in np.maximum(np.ceil((hi - lo) / voxel), 1))
    surface = _voxelize(vertices, triangles, lo, voxel, shape)
    # support: the lowest horizontal surface of each column (-1: under the grid, as a slab's underside; nz: none)
    tri = vertices[triangles].astype(np.float64)
    normal_z = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    flat = np.abs(normal_z[:, 2]) >= HORIZONTAL_NZ * np.maximum(norm, 1e-20)
    lowest = _lowest_layer(vertices, triangles[flat], lo, voxel, shape)
    # a grey opening (min then max filter) fills holes narrower than 2 * hole_close with the height around them,
    # without growing the supported area past its outer edge
    r = max(1, int(round(hole_close / voxel)))
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
    disk = (xx * xx + yy * yy) <= r * r
    lowest = ndimage.grey_opening(lowest, footprint=disk, mode="constant", cval=shape[2])
    supported = np.arange(shape[2])[None, None, :] > lowest[:, :, None]
    candidate = supported & ~surface
    candidate[:, :, 0] = False  # the floor's own layer
    labels, n = ndimage.label(candidate)
    if n == 0:
        return FreeSpace(lo, voxel, candidate, floor_z)
    k1 = max(2, int(math.ceil(robot_height / voxel)))
    band = labels[:, :, 1:k1]
    column_label = np.where((band > 0).all(axis=2) & (band == band[:, :, :1]).all(axis=2), band[:, :, 0], 0)
    clearance = ndimage.distance_transform_edt(np.pad(column_label > 0, 1))[1:-1, 1:-1] * voxel
    walk = column_label * (clearance > robot_radius)
    walk_area = np.bincount(walk.ravel(), minlength=n + 1).astype(np.float64) * voxel * voxel
    walk_area[0] = 0
    keep_labels = np.nonzero(walk_area >= max(MIN_WALK_AREA, walk_area.max() / 20.0))[0]
    free = np.isin(labels, keep_labels) if len(keep_labels) else np.zeros(shape, bool)
    log.debug("free space: %d of %d components kept, %.1f m^2 walkable", len(keep_labels), n, walk_area[keep_labels].sum())
    return FreeSpace(lo, voxel, free, floor_z)


def _voxelize(vertices: np.ndarray, triangles: np.ndarray, lo: np.ndarray, voxel: float, shape) -> np.ndarray:
    """Bool grid (shape): cells that a triangle passes through (points sampled at a quarter voxel)."""
    surface = np.zeros(shape, dtype=bool)
    if len(triangles):
        cells = np.floor((surface_points(vertices, triangles, voxel * 0.25) - lo) / voxel).astype(np.int64)
        c = cells[np.all((cells >= 0) & (cells < np.array(shape)), axis=1)]
        surface[c[:, 0], c[:, 1], c[:, 2]] = True
    return surface


def _lowest_layer(vertices: np.ndarray, triangles: np.ndarray, lo: np.ndarray, voxel: float, shape) -> np.ndarray:
    """(nx, ny) int64: the lowest layer a triangle passes through in each column; -1 below the grid, nz for none."""
    lowest = np.full(shape[:2], shape[2], np.int64)
    if len(triangles):
        cells = np.floor((surface_points(vertices, triangles, voxel * 0.25) - lo) / voxel).astype(np.int64)
        c = cells[np.all((cells[:, :2] >= 0) & (cells[:, :2] < np.array(shape[:2])) & (cells[:, 2:] < shape[2]), axis=1)]
        np.minimum.at(lowest, (c[:, 0], c[:, 1]), np.maximum(c[:, 2], -1))
    return lowest


def rooms_from_free_space(space: FreeSpace, floor: np.ndarray, floor_origin: np.ndarray, resolution: float,
                          height: float = 2.2, min_area: float = 1.0) -> np.ndarray:
    """(nx, ny) int room index (-1: none) of a free-floor map (origin (2,), resolution m): the rooms are the connected
    regions of the free space `height` metres above the floor, where doorways (2.0 m high) are closed by the wall
    above them and little furniture reaches; each floor cell goes to the region above it, else the nearest one.
    An archway without a wall above it joins the two rooms."""
    from scipy import ndimage

    k = int(np.clip(np.floor((space.floor_z + height - space.origin[2]) / space.voxel), 0, space.free.shape[2] - 1))
    regions, n = ndimage.label(space.free[:, :, k])
    out = np.full(floor.shape, -1, np.int64)
    if n == 0 or not floor.any():
        return out
    sizes = np.bincount(regions.ravel(), minlength=n + 1) * space.voxel ** 2
    sizes[0] = 0
    big = np.nonzero(sizes >= min_area)[0]
    if len(big) == 0:
        return out
    remap = np.full(n + 1, -1, np.int64)
    remap[big] = np.arange(len(big))
    region_index = remap[regions]
    _, (ii, jj) = ndimage.distance_transform_edt(region_index < 0, return_indices=True)
    nearest = region_index[ii, jj]
    cells = np.argwhere(floor)
    centres = floor_origin + (cells + 0.5) * resolution
    idx = np.floor((centres - space.origin[:2]) / space.voxel).astype(np.int64)
    idx = np.clip(idx, 0, np.array(space.free.shape[:2]) - 1)
    out[cells[:, 0], cells[:, 1]] = nearest[idx[:, 0], idx[:, 1]]
    return out
