"""Building scene meshes from boxes and cylinders tessellated on the texel grid, with the solids behind them.

Also the two geometric tests on those solids: which faces no camera in free space can see, and which
grid cells are free.
"""

from __future__ import annotations

import math

import numpy as np

from scanfleet.datasets.scenes.textures import _PLANE_AXES


def _breaks(lo: float, hi: float, step: float) -> np.ndarray:
    """lo, the multiples of step strictly inside (lo, hi), hi."""
    eps = 1e-6
    k0, k1 = math.floor(lo / step + eps) + 1, math.ceil(hi / step - eps) - 1
    inner = np.arange(k0, k1 + 1, dtype=np.float64) * step
    inner = inner[(inner > lo + eps) & (inner < hi - eps)]
    return np.concatenate([[lo], inner, [hi]])


class _MeshBuilder:
    """Accumulates tessellated faces with per-face instance and appearance, and the solids behind them."""

    def __init__(self, texel: float):
        self.texel = texel
        self.vertices: list[np.ndarray] = []
        self.triangles: list[np.ndarray] = []
        self.face_instance: list[np.ndarray] = []
        self.face_appearance: list[np.ndarray] = []
        self.boxes: list[tuple] = []  # (x0, y0, z0, x1, y1, z1)
        self.cylinders: list[tuple] = []  # (cx, cy, r, z0, z1)
        self.n_vertices = 0

    def _add(self, v: np.ndarray, t: np.ndarray, instance: int, appearance: int) -> None:
        self.vertices.append(v)
        self.triangles.append(t + self.n_vertices)
        self.face_instance.append(np.full(len(t), instance, dtype=np.int32))
        self.face_appearance.append(np.full(len(t), appearance, dtype=np.int32))
        self.n_vertices += len(v)

    def rect(self, axis: int, c: float, sign: int, a0: float, a1: float, b0: float, b1: float,
             instance: int, appearance: int) -> None:
        """An axis-aligned rectangle at coordinate c on axis, facing sign, tessellated on the texel grid."""
        if a1 - a0 < 1e-6 or b1 - b0 < 1e-6:
            return
        av, bv = _breaks(a0, a1, self.texel), _breaks(b0, b1, self.texel)
        A, B = np.meshgrid(av, bv, indexing="ij")
        i, j = _PLANE_AXES[axis]
        v = np.empty((A.size, 3))
        v[:, axis], v[:, i], v[:, j] = c, A.ravel(), B.ravel()
        idx = np.arange(A.size).reshape(A.shape)
        p00, p10, p11, p01 = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
        natural = -1 if axis == 1 else 1  # the sign of e_i x e_j
        if sign == natural:
            t = np.concatenate([np.stack([p00, p10, p11], 1), np.stack([p00, p11, p01], 1)])
        else:
            t = np.concatenate([np.stack([p00, p11, p10], 1), np.stack([p00, p01, p11], 1)])
        self._add(v, t, instance, appearance)

    def box(self, lo, hi, instance: int, appearance: int, skip: tuple[str, ...] = (), solid: bool = True) -> None:
        """An axis-aligned box (outward faces); skip names faces to leave out ('-x', '+z', ...); bottoms on the floor are skipped."""
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        if lo[2] < 1e-6 and "-z" not in skip:
            skip = (*skip, "-z")
        for axis in range(3):
            i, j = _PLANE_AXES[axis]
            for sign, c in ((-1, lo[axis]), (1, hi[axis])):
                if ("-" if sign < 0 else "+") + "xyz"[axis] in skip:
                    continue
                self.rect(axis, c, sign, lo[i], hi[i], lo[j], hi[j], instance, appearance)
        if solid:
            self.boxes.append((*lo, *hi))

    def cylinder(self, cx: float, cy: float, r: float, z0: float, z1: float, instance: int, appearance: int,
                 top: bool = True, bottom: bool = False) -> None:
        """A vertical cylinder: side facets subdivided on the z texel grid, optional caps."""
        n = int(np.clip(math.ceil(2 * math.pi * r / (1.5 * self.texel)), 10, 32))
        theta = np.arange(n + 1) * (2 * math.pi / n)
        ring = np.stack([cx + r * np.cos(theta), cy + r * np.sin(theta)], axis=1)  # (n+1, 2), closed
        zs = _breaks(z0, z1, self.texel)
        nz = len(zs)
        v = np.empty(((n + 1) * nz, 3))
        v[:, :2] = np.repeat(ring, nz, axis=0)
        v[:, 2] = np.tile(zs, n + 1)
        idx = np.arange(len(v)).reshape(n + 1, nz)
        b0, b1, t1, t0 = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
        self._add(v, np.concatenate([np.stack([b0, b1, t1], 1), np.stack([b0, t1, t0], 1)]), instance, appearance)
        for z, on, up in ((z1, top, True), (z0, bottom, False)):
            if not on:
                continue
            cv = np.concatenate([[[cx, cy, z]], np.column_stack([ring[:-1], np.full(n, z)])])
            k = np.arange(n)
            t = np.stack([np.zeros(n, int), 1 + k, 1 + (k + 1) % n], 1)
            self._add(cv, t if up else t[:, [0, 2, 1]], instance, appearance)
        self.cylinders.append((cx, cy, r, z0, z1))

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """vertices (V, 3) float32, triangles (F, 3) int32, face instance (F,), face appearance (F,)."""
        return (np.concatenate(self.vertices).astype(np.float32), np.concatenate(self.triangles).astype(np.int32),
                np.concatenate(self.face_instance), np.concatenate(self.face_appearance))


def _hidden_faces(vertices: np.ndarray, triangles: np.ndarray, boxes: np.ndarray, cylinders: np.ndarray,
                  interior: np.ndarray, offset: float = 0.005) -> np.ndarray:
    """(F,) bool: faces whose front side lies wholly inside one solid (box (M, 6) or cylinder (K, 5)) or outside the
    interior box (2, 3). Tested on the three corners and the centroid, pulled 0.1% towards the centroid and moved
    offset metres along the normal; solids are convex, so such a face cannot be seen from free space."""
    tri = vertices[triangles].astype(np.float64)  # (F, 3, 3)
    centroid = tri.mean(axis=1)
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-20)
    samples = np.concatenate([tri + (centroid[:, None] - tri) * 1e-3, centroid[:, None]], axis=1)
    samples += offset * normal[:, None, :]  # (F, 4, 3)
    hidden = np.zeros(len(tri), dtype=bool)
    for k in range(3):  # outside the building: all samples beyond the same face of the interior box
        hidden |= (samples[:, :, k] < interior[0][k]).all(axis=1) | (samples[:, :, k] > interior[1][k]).all(axis=1)
    # bucket the offset centroids (inside any solid that hides the face) in 0.5 m cells
    eps, cell = 1e-6, 0.5
    probe = samples[:, 3]
    grid_lo = probe.min(axis=0) if len(probe) else np.zeros(3)
    key3 = np.floor((probe - grid_lo) / cell).astype(np.int64)
    dims = key3.max(axis=0) + 1 if len(probe) else np.ones(3, dtype=np.int64)
    key = (key3[:, 0] * dims[1] + key3[:, 1]) * dims[2] + key3[:, 2]
    order = np.argsort(key, kind="stable")
    sorted_key = key[order]

    def candidates(lo, hi) -> np.ndarray:
        """Faces whose offset centroid lies in a cell that the box [lo, hi] touches."""
        i0 = np.clip(np.floor((np.asarray(lo) - eps - grid_lo) / cell).astype(np.int64), 0, dims - 1)
        i1 = np.clip(np.floor((np.asarray(hi) + eps - grid_lo) / cell).astype(np.int64), 0, dims - 1)
        xy = np.stack(np.meshgrid(np.arange(i0[0], i1[0] + 1), np.arange(i0[1], i1[1] + 1), indexing="ij"), -1).reshape(-1, 2)
        base = (xy[:, 0] * dims[1] + xy[:, 1]) * dims[2]
        starts = np.searchsorted(sorted_key, base + i0[2], side="left")
        ends = np.searchsorted(sorted_key, base + i1[2], side="right")
        return np.concatenate([order[a:b] for a, b in zip(starts, ends)]) if len(starts) else order[:0]

    for x0, y0, z0, x1, y1, z1 in boxes:
        idx = candidates((x0, y0, z0), (x1, y1, z1))
        p = samples[idx]
        inside = ((p[..., 0] >= x0 - eps) & (p[..., 0] <= x1 + eps) & (p[..., 1] >= y0 - eps) & (p[..., 1] <= y1 + eps)
                  & (p[..., 2] >= z0 - eps) & (p[..., 2] <= z1 + eps)).all(axis=1)
        hidden[idx[inside]] = True
    for cx, cy, r, z0, z1 in cylinders:
        idx = candidates((cx - r, cy - r, z0), (cx + r, cy + r, z1))
        p = samples[idx]
        # the mesh is a polygon inscribed in the circle: test against its inner radius
        n_seg = 10
        r_in = r * math.cos(math.pi / n_seg) if r > 0 else 0.0
        inside = (((p[..., 0] - cx) ** 2 + (p[..., 1] - cy) ** 2 <= r_in * r_in) & (p[..., 2] >= z0 - eps)
                  & (p[..., 2] <= z1 + eps)).all(axis=1)
        hidden[idx[inside]] = True
    return hidden


def _free_from_solids(boxes: np.ndarray, cylinders: np.ndarray, interior: np.ndarray,
                      origin: np.ndarray, voxel: float, shape: tuple[int, int, int]) -> np.ndarray:
    """Bool grid (shape): cell centres inside the interior box (2, 3) and outside every box (M, 6) and cylinder (K, 5)."""
    origin = np.asarray(origin, dtype=np.float64)
    shape = tuple(int(s) for s in shape)
    axes = [origin[k] + (np.arange(shape[k]) + 0.5) * voxel for k in range(3)]

    def index_range(lo: float, hi: float, k: int) -> slice:
        # cells whose centre c satisfies lo < c < hi
        i0 = max(0, math.floor((lo - origin[k]) / voxel - 0.5) + 1)
        i1 = min(shape[k], math.ceil((hi - origin[k]) / voxel - 0.5))
        return slice(i0, max(i0, i1))

    free = np.zeros(shape, dtype=bool)
    free[tuple(index_range(interior[0][k] - 1e-9, interior[1][k] + 1e-9, k) for k in range(3))] = True
    for x0, y0, z0, x1, y1, z1 in boxes:
        free[index_range(x0, x1, 0), index_range(y0, y1, 1), index_range(z0, z1, 2)] = False
    for cx, cy, r, z0, z1 in cylinders:
        sx, sy, sz = index_range(cx - r, cx + r, 0), index_range(cy - r, cy + r, 1), index_range(z0, z1, 2)
        dx, dy = axes[0][sx] - cx, axes[1][sy] - cy
        inside = (dx[:, None] ** 2 + dy[None, :] ** 2) < r * r
        block = free[sx, sy, sz]
        block[inside] = False
        free[sx, sy, sz] = block
    return free
