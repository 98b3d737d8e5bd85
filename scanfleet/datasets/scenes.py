"""Scenes: seedable procedural multi-room interiors and user meshes, with instances and textures.

A scene is a triangle mesh in the world frame (right-handed, z up, metres; see
``scanfleet.geometry``) with, per face, an instance id (int32, >= 1; 0 means "no
instance") and a material id, a table of instances with ScanNet200 categories,
a deterministic albedo ``color_at(points, face_ids)`` and geometric helpers for
free space, start poses and surface sampling.

Procedural scenes (``load_scene("studio" | "apartment" | "house" | "tiny")``):

- Floor plan: a rectangular footprint split recursively (a binary treemap
  weighted by room kind) into axis-aligned rooms. Every split is an interior wall
  of ``WALL_THICKNESS`` centred on the split line with one doorway
  (``DOOR_WIDTH`` x ``DOOR_HEIGHT``), so the doors form a spanning tree and every
  room is reachable. Exterior walls are inward-facing quads on the footprint
  boundary. Floor and ceiling are one instance each per room.
- Furniture: ScanNet200 categories built from boxes and vertical cylinders,
  placed against walls or in room centres, never in front of a doorway; after
  placement a robot of radius ``ROBOT_RADIUS`` must reach every room (items are
  dropped until it can).
- Texture: a procedural albedo per material (plaster, wallpaper, wood planks,
  tiles, fabric, paint, brushed metal, ceramic, foliage, screen, art, rug)
  sampled on a world-aligned grid of ``texel_size`` metres. Faces are tessellated
  on that grid, so each triangle covers one texel and carries one albedo
  (``face_albedo``): the renderer looks colours up per triangle, and the
  exported PLY carries them as vertex colours.
- Hidden faces are left out: wall tops and ends are never built, and every
  triangle lying wholly inside one solid part or outside the building (floor under
  a wardrobe, wall behind a picture, a mattress's underside) is dropped. That cut
  the apartment's surface by a quarter, to about 2.5 % hidden area left (mostly
  where two parts together cover a face), so ``sample_surface_points`` samples
  what a camera can see and completion metrics are not biased by hidden surface.

User meshes: ``MeshScene.from_file(path, labels=None)`` (PLY/OBJ/GLB via Open3D),
see its docstring for the label side file.
"""

from __future__ import annotations

import csv
import logging
import math
import zlib
from dataclasses import dataclass, field
from enum import IntEnum
from functools import cached_property
from importlib import resources
from pathlib import Path

import numpy as np
import pyarrow as pa

from scanfleet.errors import InputError, ScanfleetError

log = logging.getLogger(__name__)

WALL_HEIGHT = 2.6  # m
WALL_THICKNESS = 0.1  # m
DOOR_WIDTH = 0.9  # m
DOOR_HEIGHT = 2.0  # m
ROBOT_RADIUS = 0.2  # m, ground robots
ROBOT_HEIGHT = 1.2  # m, the body a ground robot sweeps (camera at 1.0 m)
DEFAULT_TEXEL_SIZE = 0.04  # m, the texture grid and tessellation step
MIN_ROOM_SIDE = 2.0  # m, centre line to centre line
MESH_SUFFIXES = (".ply", ".obj", ".glb", ".gltf", ".off", ".stl")
LABELS_FILE = "scannet200_labels.tsv"


# ---------------------------------------------------------------------------------------------
# ScanNet200 labels
# ---------------------------------------------------------------------------------------------

def labels_path() -> Path:
    """Path of the ScanNet200 label table: ``shared/data`` beside or inside the repo, else the packaged copy."""
    repo_root = Path(__file__).resolve().parents[2]
    for candidate in (repo_root.parent / "shared" / "data" / LABELS_FILE, repo_root / "shared" / "data" / LABELS_FILE):
        if candidate.is_file():
            return candidate
    return Path(str(resources.files("scanfleet") / "data" / LABELS_FILE))


_LABELS: dict[str, int] | None = None


def scannet200_labels() -> dict[str, int]:
    """ScanNet200 label -> class_id, read once from ``labels_path()``."""
    global _LABELS
    if _LABELS is None:
        path = labels_path()
        if not path.is_file():
            raise InputError(f"ScanNet200 label table not found at {path}; reinstall scanfleet or restore shared/data/{LABELS_FILE}")
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f, delimiter="\t"))
        _LABELS = {row["label"].strip(): int(row["class_id"]) for row in rows}
    return _LABELS


def class_id_of(category: str) -> int:
    """ScanNet200 class_id of a label; raises InputError for a label outside ScanNet200."""
    labels = scannet200_labels()
    if category not in labels:
        raise InputError(f"'{category}' is not a ScanNet200 label (see {labels_path()})")
    return labels[category]


# ---------------------------------------------------------------------------------------------
# Materials and the procedural texture
# ---------------------------------------------------------------------------------------------

class Material(IntEnum):
    """Material ids stored per face; each has its own procedural pattern."""

    PLASTER = 0
    WALLPAPER = 1
    WOOD = 2
    TILE = 3
    FABRIC = 4
    PAINTED = 5
    METAL = 6
    CERAMIC = 7
    FOLIAGE = 8
    CEILING = 9
    SCREEN = 10
    ART = 11
    RUG = 12
    VERTEX_COLOR = 13  # user meshes: colour comes from the file


# Axes spanning the plane of a face whose normal is along axis k (horizontal first on walls).
_PLANE_AXES = {0: (1, 2), 1: (0, 2), 2: (0, 1)}


def _mix32(h: np.ndarray) -> np.ndarray:
    """lowbias32 integer hash of a uint32 array."""
    h = h ^ (h >> np.uint32(16))
    h = h * np.uint32(0x7FEB352D)
    h = h ^ (h >> np.uint32(15))
    h = h * np.uint32(0x846CA68B)
    return h ^ (h >> np.uint32(16))


def _hash01(seed: np.ndarray, *coords: np.ndarray) -> np.ndarray:
    """Deterministic hash of integer lattice coordinates to float32 in [0, 1)."""
    h = np.asarray(seed).astype(np.uint32)
    for c, prime in zip(coords, (0x8DA6B343, 0xD8163841, 0xCB1AB31F)):
        h = _mix32(h ^ (np.asarray(c).astype(np.int64).astype(np.uint32) * np.uint32(prime)))
    return (h >> np.uint32(8)).astype(np.float32) * np.float32(1.0 / (1 << 24))


def _value_noise(p: np.ndarray, scale: float, seed: np.ndarray) -> np.ndarray:
    """Smooth 3D value noise in [0, 1) of points (N, 3) at a lattice spacing of scale metres."""
    q = p / scale
    i = np.floor(q)
    f = q - i
    w = f * f * (3.0 - 2.0 * f)
    i = i.astype(np.int64)
    out = np.zeros(len(p), dtype=np.float64)
    for dx in (0, 1):
        wx = w[:, 0] if dx else 1.0 - w[:, 0]
        for dy in (0, 1):
            wy = w[:, 1] if dy else 1.0 - w[:, 1]
            for dz in (0, 1):
                wz = w[:, 2] if dz else 1.0 - w[:, 2]
                out += wx * wy * wz * _hash01(seed, i[:, 0] + dx, i[:, 1] + dy, i[:, 2] + dz)
    return out


def _fbm(p: np.ndarray, scale: float, seed: np.ndarray) -> np.ndarray:
    """Two octaves of value noise in [0, 1)."""
    return (2.0 * _value_noise(p, scale, seed) + _value_noise(p, scale * 0.45, seed + np.uint32(7919))) / 3.0


def _hsv_to_rgb(h: np.ndarray, s: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Vectorised HSV (all in [0, 1]) -> RGB (N, 3) in [0, 1]."""
    h6 = (h % 1.0) * 6.0
    k = np.stack([(5.0 + h6) % 6.0, (3.0 + h6) % 6.0, (1.0 + h6) % 6.0], axis=1)
    return v[:, None] - v[:, None] * s[:, None] * np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0)


def _pattern(material: int, p: np.ndarray, axis: np.ndarray, seed: np.ndarray, base: np.ndarray,
             orient: np.ndarray, texel: float) -> np.ndarray:
    """Albedo (N, 3) in [0, 1] of one material at texel-centre points p (N, 3) on faces with normal axis (N,)."""
    a = np.where(axis == 0, p[:, 1], p[:, 0])
    b = np.where(axis == 2, p[:, 1], p[:, 2])
    a, b = np.where(orient == 1, b, a), np.where(orient == 1, a, b)
    cell = np.floor(p / texel).astype(np.int64)
    white = _hash01(seed, cell[:, 0], cell[:, 1], cell[:, 2])
    m = Material(material)
    if m in (Material.PLASTER, Material.CEILING):
        amp = 0.16 if m is Material.PLASTER else 0.08
        f = 1.0 - amp + amp * _fbm(p, 0.7, seed) + 0.05 * (white - 0.5)
        return base * f[:, None]
    if m is Material.WALLPAPER:
        period = max(2, round(0.12 / texel)) * texel
        stripe = np.floor(a / period) % 2
        f = 0.88 + 0.1 * stripe + 0.08 * (_fbm(p, 0.25, seed) - 0.5) + 0.03 * (white - 0.5)
        return base * f[:, None]
    if m is Material.WOOD:
        plank_w = max(2, round(0.15 / texel)) * texel
        plank = np.floor(a / plank_w).astype(np.int64)
        board_len = 1.2
        board = np.floor((b + 1.7 * _hash01(seed, plank)) / board_len).astype(np.int64)
        tint = 0.78 + 0.34 * _hash01(seed + np.uint32(13), plank, board)
        grain = 0.9 + 0.1 * np.sin(2.0 * np.pi * (a / (plank_w * 0.5) + 2.5 * _fbm(p, 0.35, seed)))
        seam = np.where((a - plank * plank_w) < texel * 0.999, 0.82, 1.0) if plank_w >= 4 * texel else 1.0
        f = tint * grain * seam + 0.04 * (white - 0.5)
        return base * f[:, None]
    if m is Material.TILE:
        n = max(2, round(0.3 / texel))
        tile = n * texel
        ia, ib = np.floor(a / tile).astype(np.int64), np.floor(b / tile).astype(np.int64)
        la = np.floor(a / texel).astype(np.int64) - ia * n
        lb = np.floor(b / texel).astype(np.int64) - ib * n
        grout = ((la == 0) | (lb == 0)) if n >= 4 else np.zeros(len(p), dtype=bool)
        checker = 0.93 + 0.07 * ((ia + ib) % 2)
        f = checker * (0.9 + 0.12 * _hash01(seed, ia, ib)) + 0.03 * (white - 0.5)
        col = base * f[:, None]
        col[grout] = 0.62 * np.array([0.9, 0.88, 0.85])
        return col
    if m is Material.FABRIC:
        weave = 0.94 + 0.06 * (cell.sum(axis=1) % 2)
        f = (0.76 + 0.24 * _fbm(p, 0.18, seed)) * weave + 0.04 * (white - 0.5)
        return base * f[:, None]
    if m is Material.PAINTED:
        f = 0.9 + 0.1 * _fbm(p, 0.45, seed) + 0.05 * (white - 0.5)
        return base * f[:, None]
    if m is Material.METAL:
        streak = _hash01(seed, np.floor(b / texel).astype(np.int64))
        f = 0.82 + 0.12 * streak + 0.1 * _fbm(p, 0.6, seed)
        return base * f[:, None]
    if m is Material.CERAMIC:
        f = 0.92 + 0.08 * _fbm(p, 0.3, seed) + 0.02 * (white - 0.5)
        return base * f[:, None]
    if m is Material.FOLIAGE:
        f = (0.45 + 0.55 * white) * (0.7 + 0.3 * _fbm(p, 0.12, seed))
        return base * f[:, None]
    if m is Material.SCREEN:
        f = 0.7 + 0.6 * _fbm(p, 0.5, seed)
        return base * f[:, None]
    if m is Material.ART:
        hue = _hash01(seed) + 1.4 * _fbm(p, 0.14, seed)
        sat = 0.35 + 0.45 * _value_noise(p, 0.3, seed + np.uint32(3))
        val = 0.45 + 0.5 * _fbm(p, 0.09, seed + np.uint32(5))
        return _hsv_to_rgb(hue, sat, val)
    if m is Material.RUG:
        band = (np.floor(a / max(2, round(0.12 / texel)) / texel) % 3).astype(np.int64)
        palette = np.stack([base, base * 0.55, 1.0 - 0.6 * base], axis=1)  # (N, 3 bands, 3)
        col = palette[np.arange(len(p)), band]
        return col * (0.85 + 0.15 * _fbm(p, 0.2, seed))[:, None]
    raise ValueError(f"no pattern for material {material}")


# ---------------------------------------------------------------------------------------------
# Mesh building
# ---------------------------------------------------------------------------------------------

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


# ---------------------------------------------------------------------------------------------
# The scene
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class InstanceInfo:
    """One instance: id (>= 1), ScanNet200 category and class_id, room index (-1: none or several)."""

    instance_id: int
    category: str
    class_id: int
    room: int = -1


@dataclass(frozen=True)
class Room:
    """A room: centre-line rectangle (x0, y0, x1, y1) and the free floor inside its walls, metres."""

    index: int
    kind: str
    rect: tuple[float, float, float, float]
    interior: tuple[float, float, float, float]

    @property
    def area(self) -> float:
        """Free floor area inside the walls, m^2."""
        x0, y0, x1, y1 = self.interior
        return (x1 - x0) * (y1 - y0)

    @property
    def center(self) -> np.ndarray:
        """(x, y) centre of the interior, metres."""
        x0, y0, x1, y1 = self.interior
        return np.array([(x0 + x1) / 2, (y0 + y1) / 2])


@dataclass(frozen=True)
class Doorway:
    """A doorway: its opening footprint (x0, y0, x1, y1) through the wall, the rooms it joins, its height."""

    rect: tuple[float, float, float, float]
    rooms: tuple[int, int]
    height: float = DOOR_HEIGHT

    @property
    def center(self) -> np.ndarray:
        """(x, y) centre of the opening, metres."""
        x0, y0, x1, y1 = self.rect
        return np.array([(x0 + x1) / 2, (y0 + y1) / 2])


@dataclass(eq=False, repr=False)
class Scene:
    """A procedural scene; every scene kind (see MeshScene) gives the same interface.

    vertices (V, 3) float32 metres in the world frame; triangles (F, 3) int32, counter-clockwise
    seen from the front; face_instance (F,) int32 (0: no instance); face_material (F,) int16
    (``Material``). ``instances`` lists every instance id used in face_instance.
    """

    name: str
    vertices: np.ndarray
    triangles: np.ndarray
    face_instance: np.ndarray
    face_material: np.ndarray
    instances: list[InstanceInfo]
    rooms: list[Room] = field(default_factory=list)
    doorways: list[Doorway] = field(default_factory=list)
    seed: int = 0
    texel_size: float = DEFAULT_TEXEL_SIZE
    face_appearance: np.ndarray | None = None  # (F,) index into the appearance arrays
    appearance_color: np.ndarray | None = None  # (A, 3) float32 base albedo in [0, 1]
    appearance_material: np.ndarray | None = None  # (A,) int16
    appearance_seed: np.ndarray | None = None  # (A,) uint32
    appearance_orient: np.ndarray | None = None  # (A,) int8, pattern direction
    solid_boxes: np.ndarray | None = None  # (M, 6) x0 y0 z0 x1 y1 z1 of every solid part
    solid_cylinders: np.ndarray | None = None  # (K, 5) cx cy r z0 z1
    footprint: np.ndarray | None = None  # (2, 3) min/max corner of the building's inside

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(name={self.name!r}, seed={self.seed}, faces={self.n_faces}, "
                f"instances={len(self.instances)}, rooms={len(self.rooms)})")

    # -- basic geometry ------------------------------------------------------------------------
    @property
    def n_faces(self) -> int:
        """Number of triangles."""
        return int(len(self.triangles))

    @cached_property
    def bounds(self) -> np.ndarray:
        """(2, 3) min and max corner of the mesh, metres."""
        return np.stack([self.vertices.min(axis=0), self.vertices.max(axis=0)]).astype(np.float64)

    @cached_property
    def face_normals(self) -> np.ndarray:
        """(F, 3) float32 unit normals of the triangles (front side)."""
        v = self.vertices[self.triangles].astype(np.float64)
        n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        norm = np.linalg.norm(n, axis=1, keepdims=True)
        return (n / np.maximum(norm, 1e-20)).astype(np.float32)

    @cached_property
    def face_areas(self) -> np.ndarray:
        """(F,) float64 triangle areas, m^2."""
        v = self.vertices[self.triangles].astype(np.float64)
        return 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)

    @cached_property
    def face_axis(self) -> np.ndarray:
        """(F,) int8 dominant axis (0 x, 1 y, 2 z) of each face normal."""
        return np.argmax(np.abs(self.face_normals), axis=1).astype(np.int8)

    @cached_property
    def face_centroids(self) -> np.ndarray:
        """(F, 3) float64 triangle centroids, metres."""
        return self.vertices[self.triangles].astype(np.float64).mean(axis=1)

    @property
    def floor_z(self) -> float:
        """Height of the floor, metres."""
        return 0.0 if self.footprint is None else float(self.footprint[0, 2])

    @property
    def floor_area(self) -> float:
        """Free floor area (inside the walls, before furniture), m^2."""
        return float(sum(room.area for room in self.rooms))

    # -- appearance ----------------------------------------------------------------------------
    def color_at(self, points: np.ndarray, face_ids: np.ndarray) -> np.ndarray:
        """Albedo (N, 3) uint8 of surface points (N, 3) on faces (N,): the procedural texture at the point's texel centre."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        face_ids = np.asarray(face_ids, dtype=np.int64).reshape(-1)
        if len(points) != len(face_ids):
            raise InputError(f"color_at: {len(points)} points but {len(face_ids)} face ids")
        if len(points) and (face_ids.min() < 0 or face_ids.max() >= self.n_faces):
            raise InputError(f"color_at: face ids must lie in [0, {self.n_faces})")
        s = self.texel_size
        axis = self.face_axis[face_ids]
        spanning = ~self._face_in_one_texel[face_ids]
        points = points.copy()
        points[spanning] = self.face_centroids[face_ids[spanning]]  # faces over several texels take their centroid's
        snapped = (np.floor(points / s) + 0.5) * s  # the texel: a cube of the world grid
        app = self.face_appearance[face_ids]
        out = np.zeros((len(points), 3), dtype=np.float64)
        material = self.appearance_material[app]
        for m in np.unique(material):
            sel = material == m
            a = app[sel]
            out[sel] = _pattern(int(m), snapped[sel], axis[sel], self.appearance_seed[a],
                                self.appearance_color[a].astype(np.float64), self.appearance_orient[a], s)
        return np.clip(np.rint(out * 255.0), 0, 255).astype(np.uint8)

    @cached_property
    def _face_in_one_texel(self) -> np.ndarray:
        """(F,) bool: the face lies inside one texel of the grid (true of the tessellated boxes, not of cylinders)."""
        s = self.texel_size
        tri = self.vertices[self.triangles].astype(np.float64)
        c = tri.mean(axis=1, keepdims=True)
        cells = np.floor((tri + (c - tri) * 1e-3) / s)
        same = (cells == cells[:, :1]).all(axis=1)  # (F, 3) per axis
        return same.all(axis=1)

    @cached_property
    def face_albedo(self) -> np.ndarray:
        """(F, 3) uint8 albedo of every triangle (the texture at its centroid's texel)."""
        return self.color_at(self.face_centroids, np.arange(self.n_faces))

    @cached_property
    def vertex_colors(self) -> np.ndarray:
        """(V, 3) uint8 per-vertex colour: the mean albedo of the faces around each vertex."""
        acc = np.zeros((len(self.vertices), 3))
        count = np.bincount(self.triangles.ravel(), minlength=len(self.vertices)).astype(np.float64)
        albedo = self.face_albedo.astype(np.float64)
        for k in range(3):
            for c in range(3):
                acc[:, c] += np.bincount(self.triangles[:, k], weights=albedo[:, c], minlength=len(self.vertices))
        return np.clip(np.rint(acc / np.maximum(count, 1)[:, None]), 0, 255).astype(np.uint8)

    # -- instances -----------------------------------------------------------------------------
    def instances_table(self) -> pa.Table:
        """One row per instance: id, category, class_id, room, bbox min/max xyz (m), n_faces, area (m^2)."""
        ids = np.array([inst.instance_id for inst in self.instances], dtype=np.int32)
        n = len(ids)
        bbox_min, bbox_max = np.full((n, 3), np.nan), np.full((n, 3), np.nan)
        n_faces, area = np.zeros(n, dtype=np.int32), np.zeros(n)
        if n and self.n_faces:
            order = np.argsort(self.face_instance, kind="stable")
            sorted_inst = self.face_instance[order]
            tri_v = self.vertices[self.triangles[order]]
            groups, first = np.unique(sorted_inst, return_index=True)  # contiguous runs of one id each
            g_min = np.minimum.reduceat(tri_v.min(axis=1), first, axis=0)
            g_max = np.maximum.reduceat(tri_v.max(axis=1), first, axis=0)
            g_count = np.diff(np.append(first, len(order)))
            g_area = np.add.reduceat(self.face_areas[order], first)
            pos = np.clip(np.searchsorted(groups, ids), 0, len(groups) - 1)
            present = groups[pos] == ids
            bbox_min[present], bbox_max[present] = g_min[pos[present]], g_max[pos[present]]
            n_faces[present] = g_count[pos[present]]
            area[present] = g_area[pos[present]]
        columns = {
            "instance_id": pa.array(ids, pa.int32()),
            "category": pa.array([inst.category for inst in self.instances], pa.string()),
            "class_id": pa.array([inst.class_id for inst in self.instances], pa.int32()),
            "room": pa.array([inst.room for inst in self.instances], pa.int32()),
        }
        for k, axis in enumerate("xyz"):
            columns[f"bbox_min_{axis}"] = pa.array(bbox_min[:, k].astype(np.float32))
        for k, axis in enumerate("xyz"):
            columns[f"bbox_max_{axis}"] = pa.array(bbox_max[:, k].astype(np.float32))
        columns["n_faces"] = pa.array(n_faces, pa.int32())
        columns["area"] = pa.array(area.astype(np.float32))
        meta = {"scene": self.name, "units": "metres; area m^2", "frame": "world (z up)", "seed": str(self.seed)}
        return pa.table(columns).replace_schema_metadata(meta)

    def instance(self, instance_id: int) -> InstanceInfo:
        """The InstanceInfo of an id; raises InputError when absent."""
        for inst in self.instances:
            if inst.instance_id == instance_id:
                return inst
        raise InputError(f"scene '{self.name}' has no instance {instance_id}")

    # -- free space ----------------------------------------------------------------------------
    def free_space_mask(self, origin, voxel: float, shape) -> np.ndarray:
        """Bool grid (nx, ny, nz): cell centres origin + (i + 0.5) * voxel inside the building and outside every object."""
        if voxel <= 0:
            raise InputError(f"voxel must be positive, got {voxel}")
        return _free_from_solids(self.solid_boxes, self.solid_cylinders, self.footprint, origin, voxel, shape)

    def grid_for(self, voxel: float, margin: float = 0.0) -> tuple[np.ndarray, tuple[int, int, int]]:
        """(origin (3,), shape) of a grid of voxel metres covering the scene bounds plus margin."""
        lo, hi = self.bounds
        origin = lo - margin
        shape = tuple(int(v) for v in np.maximum(np.ceil((hi + margin - origin) / voxel - 1e-9), 1))
        return origin, shape

    def traversable_map(self, resolution: float = 0.05, robot_radius: float = ROBOT_RADIUS,
                        robot_height: float = ROBOT_HEIGHT) -> tuple[np.ndarray, np.ndarray]:
        """Bool map (nx, ny) of floor cells a ground robot of that radius can stand on, and its (x, y) origin (metres)."""
        origin, shape = self.grid_for(resolution)
        origin = origin.copy()
        origin[2] = self.floor_z + 0.05
        nz = max(1, int(math.ceil((robot_height - 0.05) / resolution)))
        free = self.free_space_mask(origin, resolution, (shape[0], shape[1], nz)).all(axis=2)
        return _erode(free, robot_radius / resolution), origin[:2].copy()

    def start_poses(self, n_robots: int, robot_radius: float = ROBOT_RADIUS) -> np.ndarray:
        """(n, 3) start poses (x, y, yaw) in reachable free space, spread by farthest-point sampling."""
        if n_robots < 0:
            raise InputError(f"n_robots must be >= 0, got {n_robots}")
        res = 0.05
        walk, origin = self.traversable_map(res, robot_radius)
        walk = _largest_component(walk)
        if not walk.any():
            raise ScanfleetError(f"scene '{self.name}' has no free floor for a robot of radius {robot_radius} m")
        from scipy.ndimage import distance_transform_edt

        clearance = distance_transform_edt(walk) * res
        cand = np.argwhere(walk & (clearance >= min(0.3, clearance.max())))
        xy = origin + (cand + 0.5) * res
        chosen = [int(np.argmax(clearance[cand[:, 0], cand[:, 1]]))]
        dist = np.linalg.norm(xy - xy[chosen[0]], axis=1)
        for _ in range(1, n_robots):
            chosen.append(int(np.argmax(dist)))
            dist = np.minimum(dist, np.linalg.norm(xy - xy[chosen[-1]], axis=1))
        poses = np.zeros((n_robots, 3))
        for r, k in enumerate(chosen[:n_robots]):
            target = self._room_center_at(xy[k])
            d = target - xy[k]
            poses[r] = (*xy[k], math.atan2(d[1], d[0]) if np.hypot(*d) > 0.3 else 0.0)
        return poses

    def _room_center_at(self, xy: np.ndarray) -> np.ndarray:
        """Centre of the room containing xy, else of the scene bounds."""
        for room in self.rooms:
            x0, y0, x1, y1 = room.interior
            if x0 <= xy[0] <= x1 and y0 <= xy[1] <= y1:
                return room.center
        return self.bounds[:, :2].mean(axis=0)

    # -- sampling and export -------------------------------------------------------------------
    def sample_surface_points(self, n: int, seed: int = 0, return_faces: bool = False):
        """(n, 3) float64 points uniform by area over the mesh (and (n,) face ids when return_faces)."""
        rng = np.random.default_rng(seed)
        areas = self.face_areas
        if n <= 0 or areas.sum() <= 0:
            pts, faces = np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
        else:
            faces = np.searchsorted(np.cumsum(areas), rng.random(n) * areas.sum(), side="right")
            faces = np.minimum(faces, self.n_faces - 1)
            u, v = rng.random(n), rng.random(n)
            flip = u + v > 1
            u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
            tri = self.vertices[self.triangles[faces]].astype(np.float64)
            pts = tri[:, 0] + u[:, None] * (tri[:, 1] - tri[:, 0]) + v[:, None] * (tri[:, 2] - tri[:, 0])
        return (pts, faces) if return_faces else pts

    def export_mesh(self, path, labels: bool = False) -> Path:
        """Write the mesh as PLY with per-vertex colour (uint8); with labels, also the side file ``<stem>.labels.parquet``."""
        import open3d as o3d

        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        mesh = o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(self.vertices.astype(np.float64)),
            o3d.utility.Vector3iVector(self.triangles.astype(np.int32)))
        mesh.vertex_colors = o3d.utility.Vector3dVector(self.vertex_colors.astype(np.float64) / 255.0)
        tmp = path.with_name(path.stem + ".tmp" + path.suffix)
        if not o3d.io.write_triangle_mesh(str(tmp), mesh, write_ascii=False, compressed=False,
                                          write_vertex_normals=False, print_progress=False):
            raise ScanfleetError(f"Open3D could not write {path}")
        tmp.replace(path)
        if labels:
            self.export_face_labels(label_sidecar(path))
        log.info("wrote %s: %d vertices, %d faces", path, len(self.vertices), self.n_faces)
        return path

    def export_face_labels(self, path) -> Path:
        """Write face_index, instance_id, category of every labelled face as Parquet or CSV (by suffix)."""
        path = Path(path)
        faces = np.nonzero(self.face_instance > 0)[0]
        lookup = {inst.instance_id: inst.category for inst in self.instances}
        inst = self.face_instance[faces]
        uniq, inverse = np.unique(inst, return_inverse=True)
        categories = np.array([lookup.get(int(i), "object") for i in uniq], dtype=object)[inverse]
        table = pa.table({"face_index": pa.array(faces.astype(np.int64)), "instance_id": pa.array(inst.astype(np.int32)),
                          "category": pa.array(categories.tolist(), pa.string())})
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.suffix == ".csv":
            import pyarrow.csv as pacsv

            pacsv.write_csv(table, path)
        else:
            import pyarrow.parquet as pq

            pq.write_table(table, path)
        return path


def _erode(free: np.ndarray, radius_cells: float) -> np.ndarray:
    """Cells of a 2D bool map farther than radius_cells from every blocked cell (and the map border)."""
    from scipy.ndimage import distance_transform_edt

    padded = np.pad(free, 1, constant_values=False)
    return distance_transform_edt(padded)[1:-1, 1:-1] > radius_cells


def _largest_component(mask: np.ndarray) -> np.ndarray:
    """The largest 4-connected component of a 2D bool map."""
    from scipy.ndimage import label

    lab, n = label(mask)
    if n == 0:
        return mask
    sizes = np.bincount(lab.ravel())
    sizes[0] = 0
    return lab == np.argmax(sizes)


def label_sidecar(mesh_path) -> Path:
    """The default label side file of a mesh: ``<stem>.labels.parquet`` beside it."""
    mesh_path = Path(mesh_path)
    return mesh_path.with_name(mesh_path.stem + ".labels.parquet")


# ---------------------------------------------------------------------------------------------
# User meshes
# ---------------------------------------------------------------------------------------------

@dataclass(eq=False, repr=False)
class MeshScene(Scene):
    """A user's mesh as a scene; build it with ``MeshScene.from_file``.

    Colour comes from the file: per-vertex colours (mean of the three per face) or a texture
    (sampled at each face's centroid UV); a mesh with neither gets a plaster pattern per face.
    ``color_at`` returns the face's albedo (constant per face). Free space is decided by ray
    casting from each cell centre along the six axis directions: a cell is free when every ray
    hits a surface from its front side (needs consistently oriented normals: surfaces face the
    free space, as in a mesh that ``Scene.export_mesh`` wrote).
    """

    face_colors: np.ndarray | None = None  # (F, 3) uint8
    path: Path | None = None

    @classmethod
    def from_file(cls, path, labels=None, name: str | None = None) -> "MeshScene":
        """Load a PLY/OBJ/GLB mesh; labels: a CSV/Parquet side file, None to use ``<stem>.labels.parquet|csv`` if present.

        The label side file has one row per labelled face: ``face_index`` (int, the triangle's
        index in the order Open3D reads the file), ``instance_id`` (int >= 1) and ``category``
        (a ScanNet200 label, see ``scannet200_labels()``) or ``class_id`` (ScanNet200 id).
        Faces it does not list get instance 0; each instance must have one category.
        """
        import open3d as o3d

        path = Path(path)
        if not path.is_file():
            raise InputError(f"mesh file {path} does not exist; pass a PLY/OBJ/GLB path or one of {list_scenes()}")
        if path.suffix.lower() not in MESH_SUFFIXES:
            raise InputError(f"mesh file {path} has an unsupported type; use one of {', '.join(MESH_SUFFIXES)}")
        mesh = o3d.io.read_triangle_mesh(str(path), enable_post_processing=False, print_progress=False)
        vertices = np.asarray(mesh.vertices, dtype=np.float32)
        triangles = np.asarray(mesh.triangles, dtype=np.int32)
        if len(vertices) == 0 or len(triangles) == 0:
            raise InputError(f"mesh file {path} has no triangles ({len(vertices)} vertices, {len(triangles)} triangles); "
                             "export a triangle mesh (PLY/OBJ/GLB) with faces")
        if not np.isfinite(vertices).all():
            raise InputError(f"mesh file {path} has non-finite vertex coordinates")
        if triangles.min() < 0 or triangles.max() >= len(vertices):
            raise InputError(f"mesh file {path} has triangles indexing missing vertices")
        face_colors = _mesh_face_colors(mesh, vertices, triangles)
        n_faces = len(triangles)
        if labels is None:
            for candidate in (label_sidecar(path), path.with_name(path.stem + ".labels.csv")):
                if candidate.is_file():
                    labels = candidate
                    break
        if labels is not None:
            face_instance, instances = _read_face_labels(Path(labels), n_faces)
        else:
            face_instance, instances = np.zeros(n_faces, dtype=np.int32), []
        lo, hi = vertices.min(axis=0).astype(np.float64), vertices.max(axis=0).astype(np.float64)
        material = np.full(n_faces, Material.VERTEX_COLOR if face_colors is not None else Material.PLASTER, dtype=np.int16)
        scene = cls(name=name or path.stem, vertices=vertices, triangles=triangles, face_instance=face_instance,
                    face_material=material, instances=instances, footprint=np.stack([lo, hi]),
                    face_colors=face_colors, path=path)
        log.info("loaded mesh scene %s: %d faces, %d instances", path, n_faces, len(instances))
        return scene

    @property
    def floor_area(self) -> float:
        """Area of the faces labelled floor (the floor you can see), else the x-y extent of the bounds, m^2."""
        floor_ids = [i.instance_id for i in self.instances if i.category == "floor"]
        if floor_ids:
            return float(self.face_areas[np.isin(self.face_instance, floor_ids)].sum())
        lo, hi = self.bounds
        return float((hi[0] - lo[0]) * (hi[1] - lo[1]))

    def color_at(self, points: np.ndarray, face_ids: np.ndarray) -> np.ndarray:
        """Albedo (N, 3) uint8 of points (N, 3) on faces (N,): the face's colour from the file."""
        face_ids = np.asarray(face_ids, dtype=np.int64).reshape(-1)
        if len(face_ids) and (face_ids.min() < 0 or face_ids.max() >= self.n_faces):
            raise InputError(f"color_at: face ids must lie in [0, {self.n_faces})")
        if self.face_colors is not None:
            return self.face_colors[face_ids]
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        s = DEFAULT_TEXEL_SIZE
        n = len(p)
        col = _pattern(Material.PLASTER, (np.floor(p / s) + 0.5) * s, self.face_axis[face_ids],
                       np.full(n, 1, np.uint32), np.full((n, 3), 0.8), np.zeros(n, np.int8), s)
        return np.clip(np.rint(col * 255), 0, 255).astype(np.uint8)

    def free_space_mask(self, origin, voxel: float, shape) -> np.ndarray:
        """Bool grid (nx, ny, nz): cells whose six axis rays all hit a front face (enclosed and outside objects)."""
        import open3d as o3d

        if voxel <= 0:
            raise InputError(f"voxel must be positive, got {voxel}")
        origin = np.asarray(origin, dtype=np.float64)
        shape = tuple(int(s) for s in shape)
        rc = o3d.t.geometry.RaycastingScene()
        rc.add_triangles(o3d.core.Tensor(self.vertices), o3d.core.Tensor(self.triangles.astype(np.uint32)))
        grids = np.meshgrid(*[origin[k] + (np.arange(shape[k]) + 0.5) * voxel for k in range(3)], indexing="ij")
        centres = np.stack([g.ravel() for g in grids], axis=1).astype(np.float32)
        dirs = np.concatenate([np.eye(3), -np.eye(3)]).astype(np.float32)
        free = np.ones(len(centres), dtype=bool)
        chunk = 500_000
        for s in range(0, len(centres), chunk):
            c = centres[s:s + chunk]
            rays = np.concatenate([np.repeat(c[:, None], 6, axis=1), np.broadcast_to(dirs, (len(c), 6, 3))], axis=2)
            hit = rc.cast_rays(o3d.core.Tensor(np.ascontiguousarray(rays.reshape(-1, 6))))
            t = hit["t_hit"].numpy().reshape(-1, 6)
            n = hit["primitive_normals"].numpy().reshape(-1, 6, 3)
            front = (n * dirs[None]).sum(axis=2) < 0
            free[s:s + chunk] = (np.isfinite(t) & front).all(axis=1)
        return free.reshape(shape)


def _mesh_face_colors(mesh, vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray | None:
    """(F, 3) uint8 face colours from an Open3D legacy mesh's vertex colours or texture, or None."""
    if mesh.has_vertex_colors() and len(mesh.vertex_colors) == len(vertices):
        vc = np.asarray(mesh.vertex_colors, dtype=np.float64)
        return np.clip(np.rint(vc[triangles].mean(axis=1) * 255), 0, 255).astype(np.uint8)
    if mesh.has_triangle_uvs() and mesh.has_textures() and len(mesh.triangle_uvs) == 3 * len(triangles):
        uv = np.asarray(mesh.triangle_uvs, dtype=np.float64).reshape(-1, 3, 2).mean(axis=1)
        ids = np.asarray(mesh.triangle_material_ids) if mesh.has_triangle_material_ids() else np.zeros(len(triangles), int)
        out = np.full((len(triangles), 3), 200, dtype=np.uint8)
        for k, tex in enumerate(mesh.textures):
            img = np.asarray(tex)
            if img.size == 0:
                continue
            sel = ids == k
            h, w = img.shape[:2]
            px = np.clip((uv[sel, 0] % 1.0 * w).astype(int), 0, w - 1)
            py = np.clip(((1.0 - uv[sel, 1] % 1.0) * h).astype(int), 0, h - 1)
            col = img[py, px]
            col = col[:, :3] if col.ndim == 2 else np.repeat(col[:, None], 3, axis=1)
            out[sel] = (col * 255 if col.dtype.kind == "f" else col).astype(np.uint8)
        return out
    return None


def _read_face_labels(path: Path, n_faces: int) -> tuple[np.ndarray, list[InstanceInfo]]:
    """Per-face instance ids (F,) int32 and the instances, from a label side file."""
    if not path.is_file():
        raise InputError(f"label file {path} does not exist")
    try:
        if path.suffix.lower() == ".csv":
            import pyarrow.csv as pacsv

            table = pacsv.read_csv(path)
        elif path.suffix.lower() in (".parquet", ".pq"):
            import pyarrow.parquet as pq

            table = pq.read_table(path)
        else:
            raise InputError(f"label file {path}: use .csv or .parquet")
    except pa.ArrowInvalid as exc:
        raise InputError(f"label file {path} cannot be read: {exc}") from exc
    cols = set(table.column_names)
    missing = {"face_index", "instance_id"} - cols
    if missing or not ({"category", "class_id"} & cols):
        raise InputError(f"label file {path} needs columns face_index, instance_id and category (or class_id); "
                         f"it has {sorted(cols)}")
    faces = np.asarray(table["face_index"].to_numpy(zero_copy_only=False), dtype=np.int64)
    inst = np.asarray(table["instance_id"].to_numpy(zero_copy_only=False), dtype=np.int64)
    if len(faces) and (faces.min() < 0 or faces.max() >= n_faces):
        raise InputError(f"label file {path}: face_index must lie in [0, {n_faces}), the mesh's triangle count")
    if len(inst) and inst.min() < 1:
        raise InputError(f"label file {path}: instance_id must be >= 1 (0 means no instance)")
    labels = scannet200_labels()
    by_id = {v: k for k, v in labels.items()}
    if "category" in cols:
        cats = [str(c) for c in table["category"].to_pylist()]
        bad = sorted({c for c in cats if c not in labels})
        if bad:
            raise InputError(f"label file {path}: categories {bad[:5]} are not ScanNet200 labels")
    else:
        ids = [int(c) for c in table["class_id"].to_pylist()]
        bad = sorted({c for c in ids if c not in by_id})
        if bad:
            raise InputError(f"label file {path}: class ids {bad[:5]} are not ScanNet200 ids")
        cats = [by_id[c] for c in ids]
    category_of: dict[int, str] = {}
    for i, c in zip(inst.tolist(), cats):
        if category_of.setdefault(i, c) != c:
            raise InputError(f"label file {path}: instance {i} has two categories ({category_of[i]}, {c})")
    face_instance = np.zeros(n_faces, dtype=np.int32)
    face_instance[faces] = inst
    instances = [InstanceInfo(i, c, labels[c]) for i, c in sorted(category_of.items())]
    return face_instance, instances


# ---------------------------------------------------------------------------------------------
# Procedural generation: floor plan
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class SceneSpec:
    """A named procedural scene: target floor area (m^2) and its rooms, largest first by weight."""

    name: str
    area: float
    rooms: tuple[str, ...]
    description: str
    size: tuple[float, float] | None = None  # exact footprint (x, y) in metres; None: drawn from the seed
    furnished: bool = True


_ROOM_WEIGHT = {"studio": 3.0, "living": 1.6, "kitchen": 1.0, "dining": 0.9, "bedroom": 1.05, "office": 0.8,
                "bathroom": 0.5}

SCENE_SPECS: dict[str, SceneSpec] = {
    "tiny": SceneSpec("tiny", 16.0, ("bedroom", "office"), "two small rooms, ~16 m^2, for smoke tests"),
    "studio": SceneSpec("studio", 40.0, ("studio", "kitchen", "bathroom"), "studio flat, ~40 m^2, 3 rooms"),
    "apartment": SceneSpec("apartment", 100.0, ("living", "kitchen", "bedroom", "bedroom", "office", "bathroom"),
                           "apartment, ~100 m^2, 6 rooms"),
    "house": SceneSpec("house", 180.0, ("living", "kitchen", "dining", "bedroom", "bedroom", "bedroom", "office",
                                        "bathroom", "bathroom"), "house, ~180 m^2, 9 rooms"),
}


def list_scenes() -> list[str]:
    """Names of the built-in procedural scenes."""
    return list(SCENE_SPECS)


@dataclass
class _Plan:
    width: float
    depth: float
    rooms: list[Room]
    walls: list[tuple]  # (axis, c, lo, hi, door_lo, door_hi): wall along the other axis at axis-coordinate c
    doorways: list[Doorway]


def _partition(rect, kinds, weights, rng, splits) -> list[tuple[str, tuple]]:
    """Binary treemap: split rect along its longer side between two weight-balanced groups of rooms."""
    if len(kinds) == 1:
        return [(kinds[0], rect)]
    x0, y0, x1, y1 = rect
    cum = np.cumsum(weights)
    total = cum[-1]
    gaps = np.abs(cum[:-1] - total / 2)
    best = np.argsort(gaps)[: 2 if len(kinds) > 3 else 1]
    k = int(best[rng.integers(len(best))]) + 1
    frac = cum[k - 1] / total
    if (x1 - x0) >= (y1 - y0):
        c = x0 + frac * (x1 - x0)
        first, second, split = (x0, y0, c, y1), (c, y0, x1, y1), (0, c, y0, y1)
    else:
        c = y0 + frac * (y1 - y0)
        first, second, split = (x0, y0, x1, c), (x0, c, x1, y1), (1, c, x0, x1)
    left = _partition(first, kinds[:k], weights[:k], rng, splits)
    right = _partition(second, kinds[k:], weights[k:], rng, splits)
    splits.append((split, len(left), len(right)))
    return left + right


def _make_plan(spec: SceneSpec, rng: np.random.Generator) -> _Plan:
    """Footprint, rooms, interior walls and one doorway per wall; the footprint grows so the floor inside the walls
    has the spec's area; retries until rooms are usable."""
    for _attempt in range(500):
        attempt_seed = int(rng.integers(2**62))
        plan = _plan_attempt(spec, spec.area, np.random.default_rng(attempt_seed))
        if plan is None:
            continue
        if spec.size is None:  # the same draws on a footprint scaled to make up for the walls
            floor = sum(room.area for room in plan.rooms)
            plan = _plan_attempt(spec, spec.area * spec.area / floor, np.random.default_rng(attempt_seed)) or plan
        return plan
    raise ScanfleetError(f"could not lay out scene '{spec.name}' (area {spec.area} m^2, {len(spec.rooms)} rooms); "
                         "give it more area or fewer rooms")


def _plan_attempt(spec: SceneSpec, footprint_area: float, rng: np.random.Generator) -> _Plan | None:
    """One try at a floor plan of a footprint of that area; None when a room or a doorway does not fit."""
    t = WALL_THICKNESS
    margin = t / 2 + 0.2
    if spec.size is not None:
        width, depth = (float(v) for v in spec.size)
    else:
        aspect = rng.uniform(1.15, 1.6)
        width = math.sqrt(footprint_area * aspect)
        depth = footprint_area / width
    order = rng.permutation(len(spec.rooms))
    kinds = [spec.rooms[i] for i in order]
    weights = np.array([_ROOM_WEIGHT[k] * rng.uniform(0.85, 1.15) for k in kinds])
    splits: list = []
    leaves = _partition((0.0, 0.0, width, depth), kinds, weights, rng, splits)
    rects = [r for _, r in leaves]
    ok = len(rects) == 1 or all(min(r[2] - r[0], r[3] - r[1]) >= MIN_ROOM_SIDE and
             max(r[2] - r[0], r[3] - r[1]) / min(r[2] - r[0], r[3] - r[1]) <= 3.0 for r in rects)
    if not ok:
        return None
    walls, doorways = [], []
    for (axis, c, lo, hi), _nl, _nr in splits:
        other = 1 - axis
        side_a = [i for i, r in enumerate(rects) if abs(r[2 + axis] - c) < 1e-9 and r[other] < hi - 1e-9 and r[2 + other] > lo + 1e-9]
        side_b = [i for i, r in enumerate(rects) if abs(r[axis] - c) < 1e-9 and r[other] < hi - 1e-9 and r[2 + other] > lo + 1e-9]
        options = []
        for i in side_a:
            for j in side_b:
                o0 = max(rects[i][other], rects[j][other], lo) + margin
                o1 = min(rects[i][2 + other], rects[j][2 + other], hi) - margin
                if o1 - o0 >= DOOR_WIDTH:
                    options.append((i, j, o0, o1))
        if not options:
            return None
        i, j, o0, o1 = options[rng.integers(len(options))]
        centre = rng.uniform(o0 + DOOR_WIDTH / 2, o1 - DOOR_WIDTH / 2)
        d0, d1 = centre - DOOR_WIDTH / 2, centre + DOOR_WIDTH / 2
        wall_lo = lo + (t / 2 if lo > 1e-9 else 0.0)
        wall_hi = hi - (t / 2 if hi < (width, depth)[other] - 1e-9 else 0.0)
        walls.append((axis, c, wall_lo, wall_hi, d0, d1))
        door = [0.0] * 4
        door[axis], door[2 + axis] = c - t / 2, c + t / 2
        door[other], door[2 + other] = d0, d1
        doorways.append(Doorway(tuple(door), (i, j)))
    rooms = []
    for idx, (kind, r) in enumerate(leaves):
        full = (width, depth)
        interior = (r[0] + (t / 2 if r[0] > 1e-9 else 0.0), r[1] + (t / 2 if r[1] > 1e-9 else 0.0),
                    r[2] - (t / 2 if r[2] < full[0] - 1e-9 else 0.0), r[3] - (t / 2 if r[3] < full[1] - 1e-9 else 0.0))
        rooms.append(Room(idx, kind, tuple(float(v) for v in r), tuple(float(v) for v in interior)))
    return _Plan(width, depth, rooms, walls, doorways)


# ---------------------------------------------------------------------------------------------
# Procedural generation: furniture
# ---------------------------------------------------------------------------------------------

_PALETTE = {
    "wall": [(0.92, 0.9, 0.84), (0.85, 0.88, 0.9), (0.88, 0.84, 0.78), (0.8, 0.86, 0.8), (0.93, 0.93, 0.93),
             (0.9, 0.8, 0.75), (0.78, 0.82, 0.88)],
    "wood_floor": [(0.62, 0.44, 0.27), (0.5, 0.34, 0.2), (0.72, 0.58, 0.4), (0.42, 0.3, 0.22)],
    "tile": [(0.86, 0.86, 0.84), (0.8, 0.76, 0.68), (0.75, 0.8, 0.84), (0.6, 0.62, 0.64)],
    "ceiling": [(0.95, 0.95, 0.93)],
    "fabric": [(0.32, 0.36, 0.52), (0.55, 0.22, 0.2), (0.45, 0.45, 0.44), (0.62, 0.56, 0.45), (0.25, 0.42, 0.36),
               (0.7, 0.6, 0.3)],
    "linen": [(0.92, 0.92, 0.9), (0.85, 0.88, 0.95), (0.95, 0.9, 0.82)],
    "wood": [(0.6, 0.44, 0.3), (0.4, 0.27, 0.17), (0.76, 0.62, 0.45), (0.55, 0.38, 0.26)],
    "paint": [(0.9, 0.9, 0.88), (0.6, 0.63, 0.66), (0.2, 0.25, 0.36), (0.36, 0.46, 0.36), (0.7, 0.5, 0.35),
              (0.85, 0.82, 0.7)],
    "metal": [(0.72, 0.74, 0.77), (0.55, 0.56, 0.58)],
    "dark_metal": [(0.22, 0.22, 0.24), (0.3, 0.3, 0.32)],
    "ceramic": [(0.95, 0.95, 0.94)],
    "foliage": [(0.22, 0.48, 0.16), (0.3, 0.52, 0.2), (0.18, 0.4, 0.22)],
    "screen": [(0.07, 0.08, 0.1)],
    "art": [(1.0, 1.0, 1.0)],
    "rug": [(0.6, 0.2, 0.18), (0.2, 0.3, 0.55), (0.65, 0.55, 0.3), (0.3, 0.45, 0.35)],
    "pot": [(0.7, 0.38, 0.25), (0.85, 0.85, 0.82), (0.3, 0.3, 0.32)],
    "glass": [(0.55, 0.7, 0.8)],
}


class _Ctx:
    """Random source and appearance registry shared by the furniture builders."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.colors: list[tuple] = []
        self.materials: list[int] = []
        self.seeds: list[int] = []
        self.orients: list[int] = []

    def app(self, material: Material, palette: str, orient: int | None = None) -> int:
        """Register an appearance: a material and a jittered base colour from a palette."""
        options = _PALETTE[palette]
        base = np.array(options[self.rng.integers(len(options))]) * self.rng.uniform(0.92, 1.08, 3)
        self.colors.append(tuple(np.clip(base, 0, 1)))
        self.materials.append(int(material))
        self.seeds.append(int(self.rng.integers(1, 2**31)))
        self.orients.append(int(self.rng.integers(2)) if orient is None else orient)
        return len(self.colors) - 1

    def u(self, lo: float, hi: float) -> float:
        """A uniform draw."""
        return float(self.rng.uniform(lo, hi))


@dataclass
class _Item:
    """A furniture instance in local coordinates: x along the wall, y away from it (y = 0 at the wall), z up."""

    category: str
    parts: list[tuple]  # ("box", lo, hi, app) | ("cyl", cx, cy, r, z0, z1, app)
    children: list["_Item"] = field(default_factory=list)
    flat: bool = False  # lies on the floor (rugs): robots drive over it, other items may stand on it

    def bbox(self) -> np.ndarray:
        """(2, 3) bounds of the parts of this item and its children."""
        lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
        for part in self.parts:
            if part[0] == "box":
                lo, hi = np.minimum(lo, part[1]), np.maximum(hi, part[2])
            else:
                _, cx, cy, r, z0, z1, _ = part
                lo, hi = np.minimum(lo, (cx - r, cy - r, z0)), np.maximum(hi, (cx + r, cy + r, z1))
        for child in self.children:
            b = child.bbox()
            lo, hi = np.minimum(lo, b[0]), np.maximum(hi, b[1])
        return np.stack([lo, hi])

    def transformed(self, quarter_turns: int, offset) -> "_Item":
        """The item rotated by quarter_turns * 90 degrees about z, then moved by offset (x, y)."""
        c, s = [(1, 0), (0, 1), (-1, 0), (0, -1)][quarter_turns % 4]
        R = np.array([[c, -s], [s, c]], dtype=float)
        off = np.asarray(offset, dtype=float)
        parts = []
        for part in self.parts:
            if part[0] == "box":
                _, lo, hi, app = part
                corners = np.array([[lo[0], lo[1]], [hi[0], hi[1]]]) @ R.T + off
                nlo = np.array([*corners.min(0), lo[2]])
                nhi = np.array([*corners.max(0), hi[2]])
                parts.append(("box", nlo, nhi, app))
            else:
                _, cx, cy, r, z0, z1, app = part
                p = R @ np.array([cx, cy]) + off
                parts.append(("cyl", float(p[0]), float(p[1]), r, z0, z1, app))
        return _Item(self.category, parts, [ch.transformed(quarter_turns, offset) for ch in self.children], self.flat)

    def lifted(self, dz: float) -> "_Item":
        """The item moved up by dz metres."""
        parts = []
        for part in self.parts:
            if part[0] == "box":
                parts.append(("box", part[1] + (0, 0, dz), part[2] + (0, 0, dz), part[3]))
            else:
                parts.append((*part[:4], part[4] + dz, part[5] + dz, part[6]))
        return _Item(self.category, parts, [ch.lifted(dz) for ch in self.children], self.flat)


def _B(x0, x1, y0, y1, z0, z1, app) -> tuple:
    return ("box", np.array([x0, y0, z0], float), np.array([x1, y1, z1], float), app)


def _C(cx, cy, r, z0, z1, app) -> tuple:
    return ("cyl", float(cx), float(cy), float(r), float(z0), float(z1), app)


def _legs(w, y0, y1, z1, leg, app) -> list[tuple]:
    """Four square legs under a top spanning x in [-w/2, w/2], y in [y0, y1]."""
    h = w / 2
    return [_B(x, x + leg, y, y + leg, 0.0, z1, app) for x in (-h, h - leg) for y in (y0, y1 - leg)]


def _table_lamp(ctx: _Ctx, x: float, y: float, z: float) -> _Item:
    shade = ctx.app(Material.FABRIC, "linen")
    metal = ctx.app(Material.METAL, "metal")
    return _Item("lamp", [_C(x, y, 0.08, z, z + 0.02, metal), _C(x, y, 0.012, z + 0.02, z + 0.3, metal),
                          _C(x, y, 0.12, z + 0.28, z + 0.48, shade)])


def _couch(ctx: _Ctx) -> _Item:
    w, d = ctx.u(1.8, 2.3), ctx.u(0.85, 0.95)
    cloth = ctx.app(Material.FABRIC, "fabric")
    arm = 0.18
    parts = [_B(-w / 2, w / 2, 0.0, 0.2, 0.0, 0.85, cloth),
             _B(-w / 2 + arm, w / 2 - arm, 0.2, d, 0.0, 0.4, cloth),
             _B(-w / 2, -w / 2 + arm, 0.2, d, 0.0, 0.62, cloth),
             _B(w / 2 - arm, w / 2, 0.2, d, 0.0, 0.62, cloth)]
    n = 3 if w > 2.0 else 2
    cw = (w - 2 * arm) / n
    cushion_app = ctx.app(Material.FABRIC, "fabric")
    cushions = [_Item("cushion", [_B(-w / 2 + arm + k * cw + 0.01, -w / 2 + arm + (k + 1) * cw - 0.01, 0.22, d - 0.02,
                                     0.4, 0.52, cushion_app)]) for k in range(n)]
    pillow = ctx.app(Material.FABRIC, "fabric")
    cushions.append(_Item("pillow", [_B(-w / 2 + arm + 0.05, -w / 2 + arm + 0.45, 0.2, 0.32, 0.52, 0.85, pillow)]))
    return _Item("couch", parts, cushions)


def _coffee_table(ctx: _Ctx, y0: float) -> _Item:
    w, d = ctx.u(0.9, 1.2), ctx.u(0.5, 0.6)
    wood = ctx.app(Material.WOOD, "wood")
    return _Item("coffee table", [_B(-w / 2, w / 2, y0, y0 + d, 0.38, 0.42, wood), *_legs(w, y0, y0 + d, 0.38, 0.05, wood)])


def _armchair(ctx: _Ctx) -> _Item:
    w = d = ctx.u(0.8, 0.9)
    cloth = ctx.app(Material.FABRIC, "fabric")
    return _Item("armchair", [_B(-w / 2, w / 2, 0.0, 0.18, 0.0, 0.9, cloth), _B(-w / 2 + 0.15, w / 2 - 0.15, 0.18, d, 0.0, 0.45, cloth),
                              _B(-w / 2, -w / 2 + 0.15, 0.18, d, 0.0, 0.62, cloth), _B(w / 2 - 0.15, w / 2, 0.18, d, 0.0, 0.62, cloth)])


def _tv_stand(ctx: _Ctx) -> _Item:
    w, d = ctx.u(1.2, 1.6), 0.4
    body = ctx.app(Material.PAINTED, "paint")
    screen = ctx.app(Material.SCREEN, "screen")
    frame = ctx.app(Material.METAL, "dark_metal")
    tw = min(w - 0.1, ctx.u(0.95, 1.25))
    tv = _Item("tv", [_B(-0.15, 0.15, 0.1, 0.3, 0.5, 0.52, frame), _B(-0.03, 0.03, 0.15, 0.19, 0.52, 0.6, frame),
                      _B(-tw / 2, tw / 2, 0.14, 0.2, 0.6, 0.6 + tw * 0.57, screen)])
    return _Item("tv stand", [_B(-w / 2, w / 2, 0.0, d, 0.0, 0.5, body)], [tv])


def _bookshelf(ctx: _Ctx) -> _Item:
    w, d, h = ctx.u(0.8, 1.0), 0.32, ctx.u(1.7, 2.0)
    wood = ctx.app(Material.WOOD, "wood")
    b = 0.025
    parts = [_B(-w / 2, -w / 2 + b, 0, d, 0, h, wood), _B(w / 2 - b, w / 2, 0, d, 0, h, wood),
             _B(-w / 2 + b, w / 2 - b, 0, 0.015, 0, h, wood)]
    n_shelves = 5
    levels = np.linspace(0.0, h - b, n_shelves)
    for z in levels:
        parts.append(_B(-w / 2 + b, w / 2 - b, 0.015, d, z, z + b, wood))
    books = []
    for lo, hi in zip(levels[:-1], levels[1:]):
        x = -w / 2 + b + 0.01
        while True:
            bw, bh = ctx.u(0.025, 0.06), ctx.u(0.6, 0.9) * (hi - lo - b)
            if x + bw > w / 2 - b - 0.02 or ctx.u(0, 1) < 0.06:
                break
            books.append(_Item("book", [_B(x, x + bw, 0.03, ctx.u(0.2, 0.28), lo + b, lo + b + bh, ctx.app(Material.PAINTED, "paint"))]))
            x += bw + (0.004 if ctx.u(0, 1) < 0.85 else ctx.u(0.05, 0.15))
    return _Item("bookshelf", parts, books)


def _plant(ctx: _Ctx) -> _Item:
    r = ctx.u(0.13, 0.2)
    pot = ctx.app(Material.CERAMIC, "pot")
    leaf = ctx.app(Material.FOLIAGE, "foliage")
    ph = ctx.u(0.3, 0.4)
    parts = [_C(0.0, r + 0.02, r, 0.0, ph, pot), _C(0.0, r + 0.02, 0.015, ph, ph + 0.4, leaf)]
    for k in range(int(ctx.rng.integers(3, 6))):
        dx, dy = ctx.u(-0.6, 0.6) * r, ctx.u(-0.6, 0.6) * r
        z = ph + 0.15 + k * ctx.u(0.1, 0.2)
        s = ctx.u(0.6, 1.1) * r
        parts.append(_B(dx - s, dx + s, r + 0.02 + dy - s, r + 0.02 + dy + s, z, z + ctx.u(0.12, 0.25), leaf))
    return _Item("potted plant", parts)


def _floor_lamp(ctx: _Ctx) -> _Item:
    metal = ctx.app(Material.METAL, "metal")
    shade = ctx.app(Material.FABRIC, "linen")
    return _Item("lamp", [_C(0, 0.22, 0.15, 0.0, 0.03, metal), _C(0, 0.22, 0.015, 0.03, 1.45, metal),
                          _C(0, 0.22, 0.2, 1.3, 1.62, shade)])


def _picture(ctx: _Ctx) -> _Item:
    w, h = ctx.u(0.5, 1.1), ctx.u(0.4, 0.75)
    zc = ctx.u(1.45, 1.65)
    frame = ctx.app(Material.WOOD, "wood")
    art = ctx.app(Material.ART, "art")
    return _Item("picture", [_B(-w / 2, w / 2, 0.0, 0.02, zc - h / 2, zc + h / 2, frame),
                             _B(-w / 2 + 0.03, w / 2 - 0.03, 0.02, 0.03, zc - h / 2 + 0.03, zc + h / 2 - 0.03, art)])


def _window(ctx: _Ctx) -> _Item:
    w = ctx.u(1.0, 1.6)
    frame = ctx.app(Material.PAINTED, "paint")
    glass = ctx.app(Material.METAL, "glass")
    z0, z1, b = 0.9, 2.15, 0.05
    return _Item("window", [_B(-w / 2, w / 2, 0.0, 0.01, z0, z1, glass),
                            _B(-w / 2, -w / 2 + b, 0.0, 0.04, z0, z1, frame), _B(w / 2 - b, w / 2, 0.0, 0.04, z0, z1, frame),
                            _B(-w / 2 + b, w / 2 - b, 0.0, 0.04, z0, z0 + b, frame), _B(-w / 2 + b, w / 2 - b, 0.0, 0.04, z1 - b, z1, frame),
                            _B(-0.02, 0.02, 0.01, 0.04, z0 + b, z1 - b, frame)])


def _rug(ctx: _Ctx) -> _Item:
    w, d = ctx.u(1.4, 2.2), ctx.u(1.0, 1.6)
    return _Item("mat", [_B(-w / 2, w / 2, -d / 2, d / 2, 0.0, 0.01, ctx.app(Material.RUG, "rug"))], flat=True)


def _bed(ctx: _Ctx) -> _Item:
    w = ctx.u(1.4, 1.7) if ctx.u(0, 1) < 0.7 else ctx.u(0.9, 1.05)
    length = 2.05
    wood = ctx.app(Material.WOOD, "wood")
    linen = ctx.app(Material.FABRIC, "linen")
    parts = [_B(-w / 2, w / 2, 0.0, 0.07, 0.0, 1.0, wood), _B(-w / 2, w / 2, 0.07, length, 0.0, 0.3, wood),
             _B(-w / 2 + 0.02, w / 2 - 0.02, 0.08, length - 0.02, 0.3, 0.52, linen)]
    blanket = _Item("blanket", [_B(-w / 2 + 0.01, w / 2 - 0.01, 0.75, length - 0.01, 0.52, 0.56, ctx.app(Material.FABRIC, "fabric"))])
    pw = 0.5 if w > 1.2 else w - 0.2
    xs = (-w / 4, w / 4) if w > 1.2 else (0.0,)
    pillows = [_Item("pillow", [_B(x - pw / 2, x + pw / 2, 0.12, 0.45, 0.52, 0.64, ctx.app(Material.FABRIC, "linen"))]) for x in xs]
    return _Item("bed", parts, [blanket, *pillows])


def _nightstand(ctx: _Ctx) -> _Item:
    body = ctx.app(Material.PAINTED, "paint")
    w = ctx.u(0.4, 0.5)
    lamp = _table_lamp(ctx, 0.0, 0.2, 0.55) if ctx.u(0, 1) < 0.8 else None
    return _Item("nightstand", [_B(-w / 2, w / 2, 0.0, 0.4, 0.0, 0.55, body)], [lamp] if lamp else [])


def _wardrobe(ctx: _Ctx) -> _Item:
    w, d, h = ctx.u(1.0, 1.5), 0.6, ctx.u(1.9, 2.2)
    body = ctx.app(Material.PAINTED, "paint")
    metal = ctx.app(Material.METAL, "metal")
    return _Item("wardrobe", [_B(-w / 2, w / 2, 0.0, d, 0.0, h, body), _B(-0.06, -0.03, d, d + 0.02, 0.9, 1.2, metal),
                              _B(0.03, 0.06, d, d + 0.02, 0.9, 1.2, metal)])


def _dresser(ctx: _Ctx) -> _Item:
    w, d = ctx.u(0.9, 1.3), 0.5
    body = ctx.app(Material.WOOD, "wood")
    parts = [_B(-w / 2, w / 2, 0.0, d, 0.0, 0.8, body)]
    for z in (0.2, 0.45, 0.68):
        parts.append(_B(-0.1, 0.1, d, d + 0.02, z, z + 0.03, body))
    return _Item("dresser", parts)


def _desk(ctx: _Ctx) -> _Item:
    w, d = ctx.u(1.1, 1.5), ctx.u(0.6, 0.75)
    wood = ctx.app(Material.WOOD, "wood")
    panel = ctx.app(Material.PAINTED, "paint")
    screen = ctx.app(Material.SCREEN, "screen")
    dark = ctx.app(Material.METAL, "dark_metal")
    top = 0.75
    parts = [_B(-w / 2, w / 2, 0.0, d, top - 0.03, top, wood), _B(-w / 2, -w / 2 + 0.03, 0.0, d, 0.0, top - 0.03, panel),
             _B(w / 2 - 0.03, w / 2, 0.0, d, 0.0, top - 0.03, panel), _B(-w / 2 + 0.03, w / 2 - 0.03, 0.02, 0.05, 0.3, top - 0.03, panel)]
    sw = ctx.u(0.5, 0.65)
    monitor = _Item("monitor", [_B(-0.12, 0.12, 0.08, 0.24, top, top + 0.02, dark), _B(-0.02, 0.02, 0.1, 0.14, top + 0.02, top + 0.15, dark),
                                _B(-sw / 2, sw / 2, 0.14, 0.17, top + 0.12, top + 0.12 + sw * 0.58, screen)])
    keyboard = _Item("keyboard", [_B(-0.22, 0.22, d - 0.3, d - 0.15, top, top + 0.025, dark)])
    children = [monitor, keyboard]
    if ctx.u(0, 1) < 0.7:
        children.append(_table_lamp(ctx, w / 2 - 0.15, 0.15, top))
    chair = _office_chair(ctx).transformed(2, (0.0, 2 * d + 0.05))  # faces the desk
    children.append(chair)
    return _Item("desk", parts, children)


def _office_chair(ctx: _Ctx) -> _Item:
    fabric = ctx.app(Material.FABRIC, "fabric")
    dark = ctx.app(Material.METAL, "dark_metal")
    y = 0.3
    return _Item("office chair", [_C(0.0, y, 0.28, 0.0, 0.06, dark), _C(0.0, y, 0.03, 0.06, 0.44, dark),
                                  _B(-0.24, 0.24, y - 0.24, y + 0.24, 0.44, 0.52, fabric),
                                  _B(-0.22, 0.22, y - 0.3, y - 0.25, 0.58, 1.05, fabric),
                                  _B(-0.03, 0.03, y - 0.28, y - 0.22, 0.44, 0.58, dark)])


def _chair(ctx: _Ctx, app: int | None = None) -> _Item:
    app = ctx.app(Material.WOOD, "wood") if app is None else app
    s = 0.44
    return _Item("chair", [_B(-s / 2, s / 2, 0.0, s, 0.43, 0.47, app), *_legs(s, 0.0, s, 0.43, 0.04, app),
                           _B(-s / 2, s / 2, 0.0, 0.04, 0.47, 0.92, app)])


def _dining_table(ctx: _Ctx) -> _Item:
    w, d = ctx.u(1.3, 1.7), ctx.u(0.8, 0.9)
    wood = ctx.app(Material.WOOD, "wood")
    chair_app = ctx.app(Material.WOOD, "wood")
    table = _Item("dining table", [_B(-w / 2, w / 2, -d / 2, d / 2, 0.72, 0.76, wood), *[
        _B(x, x + 0.06, y, y + 0.06, 0.0, 0.72, wood) for x in (-w / 2 + 0.04, w / 2 - 0.1) for y in (-d / 2 + 0.04, d / 2 - 0.1)]])
    xs = (-w / 4, w / 4) if w > 1.1 else (0.0,)
    for x in xs:
        table.children.append(_chair(ctx, chair_app).transformed(0, (x, d / 2 - 0.1)))  # back away from the table, +y side
        table.children.append(_chair(ctx, chair_app).transformed(2, (x, -d / 2 + 0.1)))
    return table


def _kitchen_run(ctx: _Ctx, length: float) -> _Item:
    """Base cabinets (one instance per unit) with a counter, a sink, a stove, a microwave and upper cabinets."""
    unit = 0.6
    n = max(2, int(length // unit))
    w = n * unit
    body = ctx.app(Material.PAINTED, "paint")
    counter_app = ctx.app(Material.TILE if ctx.u(0, 1) < 0.3 else Material.WOOD, "wood")
    metal = ctx.app(Material.METAL, "metal")
    dark = ctx.app(Material.METAL, "dark_metal")
    children = []
    stove_k = int(ctx.rng.integers(n))
    sink_k = (stove_k + max(1, n // 2)) % n
    for k in range(n):
        x0 = -w / 2 + k * unit
        if k == stove_k:
            stove = [_B(x0, x0 + unit, 0.0, 0.6, 0.0, 0.9, dark)]
            stove += [_C(x0 + unit / 2 + dx, 0.3 + dy, 0.08, 0.9, 0.915, metal) for dx in (-0.14, 0.14) for dy in (-0.12, 0.12)]
            children.append(_Item("stove", stove))
        else:
            children.append(_Item("kitchen cabinet", [_B(x0, x0 + unit, 0.0, 0.58, 0.0, 0.86, body),
                                                      _B(x0 + unit / 2 - 0.1, x0 + unit / 2 + 0.1, 0.58, 0.6, 0.75, 0.78, metal)]))
    counter_parts = []
    for k in range(n):  # the counter runs over every unit but the stove
        if k != stove_k:
            x0 = -w / 2 + k * unit
            counter_parts.append(_B(x0, x0 + unit, 0.0, 0.62, 0.86, 0.9, counter_app))
    children.append(_Item("kitchen counter", counter_parts))
    sx = -w / 2 + sink_k * unit + unit / 2
    children.append(_Item("sink", [_B(sx - 0.24, sx + 0.24, 0.12, 0.5, 0.9, 0.93, metal), _C(sx, 0.07, 0.015, 0.9, 1.15, metal),
                                   _B(sx - 0.015, sx + 0.015, 0.07, 0.22, 1.12, 1.15, metal)]))
    free = [k for k in range(n) if k not in (stove_k, sink_k)]
    if free:
        mx = -w / 2 + free[0] * unit + unit / 2
        children.append(_Item("microwave", [_B(mx - 0.25, mx + 0.25, 0.05, 0.4, 0.9, 1.18, dark)]))
    upper = ctx.app(Material.PAINTED, "paint")
    for k in range(n):
        x0 = -w / 2 + k * unit
        children.append(_Item("cabinet", [_B(x0 + 0.005, x0 + unit - 0.005, 0.0, 0.35, 1.5, 2.2, upper)]))
    return _Item("kitchen cabinet", [], children)


def _refrigerator(ctx: _Ctx) -> _Item:
    body = ctx.app(Material.METAL if ctx.u(0, 1) < 0.5 else Material.PAINTED, "metal")
    handle = ctx.app(Material.METAL, "dark_metal")
    return _Item("refrigerator", [_B(-0.35, 0.35, 0.0, 0.7, 0.0, 1.85, body), _B(0.25, 0.28, 0.7, 0.73, 0.9, 1.6, handle)])


def _trash_can(ctx: _Ctx) -> _Item:
    return _Item("trash can", [_C(0.0, 0.16, 0.14, 0.0, ctx.u(0.3, 0.45), ctx.app(Material.METAL, "metal"))])


def _toilet(ctx: _Ctx) -> _Item:
    c = ctx.app(Material.CERAMIC, "ceramic")
    return _Item("toilet", [_B(-0.2, 0.2, 0.0, 0.18, 0.38, 0.8, c), _B(-0.12, 0.12, 0.05, 0.45, 0.0, 0.36, c),
                            _C(0.0, 0.45, 0.2, 0.0, 0.38, c), _B(-0.18, 0.18, 0.18, 0.3, 0.36, 0.4, c)])


def _vanity(ctx: _Ctx) -> _Item:
    w = ctx.u(0.6, 0.9)
    body = ctx.app(Material.PAINTED, "paint")
    c = ctx.app(Material.CERAMIC, "ceramic")
    metal = ctx.app(Material.METAL, "metal")
    sink = _Item("sink", [_B(-0.25, 0.25, 0.05, 0.45, 0.82, 0.88, c), _C(0.0, 0.05, 0.015, 0.88, 1.05, metal)])
    mirror = _Item("mirror", [_B(-min(w, 0.7) / 2, min(w, 0.7) / 2, 0.0, 0.02, 1.15, 1.95, ctx.app(Material.METAL, "glass"))])
    return _Item("bathroom vanity", [_B(-w / 2, w / 2, 0.0, 0.46, 0.0, 0.82, body)], [sink, mirror])


def _bathtub(ctx: _Ctx) -> _Item:
    length, d, h, t = 1.7, 0.75, 0.55, 0.07
    c = ctx.app(Material.CERAMIC, "ceramic")
    L = length / 2
    return _Item("bathtub", [_B(-L, L, 0.0, d, 0.0, 0.12, c), _B(-L, L, 0.0, t, 0.12, h, c), _B(-L, L, d - t, d, 0.12, h, c),
                             _B(-L, -L + t, t, d - t, 0.12, h, c), _B(L - t, L, t, d - t, 0.12, h, c)])


def _towel(ctx: _Ctx) -> _Item:
    w = ctx.u(0.3, 0.5)
    return _Item("towel", [_B(-w / 2, w / 2, 0.0, 0.04, 0.9, 1.5, ctx.app(Material.FABRIC, "fabric"))])


def _file_cabinet(ctx: _Ctx) -> _Item:
    return _Item("file cabinet", [_B(-0.22, 0.22, 0.0, 0.6, 0.0, 0.72, ctx.app(Material.METAL, "metal"))])


def _cabinet(ctx: _Ctx) -> _Item:
    w = ctx.u(0.8, 1.2)
    return _Item("cabinet", [_B(-w / 2, w / 2, 0.0, 0.45, 0.0, ctx.u(0.8, 1.0), ctx.app(Material.WOOD, "wood"))])


def _ceiling_light(ctx: _Ctx) -> _Item:
    return _Item("ceiling light", [_C(0.0, 0.0, 0.22, WALL_HEIGHT - 0.07, WALL_HEIGHT, ctx.app(Material.CERAMIC, "ceramic"))])


# Room programs: (builder, placement, required). Placement: "wall", "centre", "window" (exterior wall), "corner".
_PROGRAMS: dict[str, list[tuple[str, str]]] = {
    "living": [("couch", "wall"), ("tv_stand", "wall"), ("rug", "centre"), ("armchair", "wall"), ("bookshelf", "wall"),
               ("plant", "corner"), ("floor_lamp", "corner"), ("window", "window"), ("picture", "wall"),
               ("picture", "wall"), ("plant", "corner")],
    "kitchen": [("kitchen_run", "wall"), ("refrigerator", "wall"), ("dining_table", "centre"), ("trash_can", "wall"),
                ("window", "window"), ("picture", "wall"), ("plant", "corner")],
    "dining": [("dining_table", "centre"), ("cabinet", "wall"), ("plant", "corner"), ("window", "window"),
               ("picture", "wall"), ("picture", "wall"), ("floor_lamp", "corner")],
    "bedroom": [("bed", "wall"), ("wardrobe", "wall"), ("dresser", "wall"), ("plant", "corner"), ("window", "window"),
                ("picture", "wall"), ("trash_can", "corner")],
    "office": [("desk", "wall"), ("bookshelf", "wall"), ("file_cabinet", "wall"), ("bookshelf", "wall"),
               ("plant", "corner"), ("window", "window"), ("picture", "wall"), ("trash_can", "corner")],
    "bathroom": [("vanity", "wall"), ("toilet", "wall"), ("bathtub", "wall"), ("towel", "wall"), ("trash_can", "corner")],
    "studio": [("bed", "wall"), ("couch", "wall"), ("desk", "wall"), ("wardrobe", "wall"), ("tv_stand", "wall"),
               ("rug", "centre"), ("plant", "corner"), ("bookshelf", "wall"), ("window", "window"), ("picture", "wall"),
               ("picture", "wall"), ("floor_lamp", "corner")],
}

# Extra items for larger rooms: one per FILLER_AREA m^2 beyond the first 10 m^2, drawn in turn.
FILLER_AREA = 4.0
_FILLERS: dict[str, list[tuple[str, str]]] = {
    "living": [("armchair", "wall"), ("cabinet", "wall"), ("plant", "corner"), ("bookshelf", "wall"), ("chair", "wall")],
    "kitchen": [("cabinet", "wall"), ("chair", "wall"), ("plant", "corner"), ("trash_can", "corner")],
    "dining": [("cabinet", "wall"), ("chair", "wall"), ("bookshelf", "wall"), ("plant", "corner"), ("armchair", "wall")],
    "bedroom": [("rug", "centre"), ("chair", "wall"), ("bookshelf", "wall"), ("plant", "corner"), ("cabinet", "wall")],
    "office": [("cabinet", "wall"), ("chair", "wall"), ("file_cabinet", "wall"), ("plant", "corner")],
    "bathroom": [("cabinet", "wall"), ("towel", "wall"), ("plant", "corner")],
    "studio": [("armchair", "wall"), ("chair", "wall"), ("plant", "corner"), ("cabinet", "wall")],
}

_BUILDERS = {
    "couch": lambda ctx: _with_front(_couch(ctx), _coffee_table(ctx, 1.35) if ctx.u(0, 1) < 0.85 else None),
    "tv_stand": _tv_stand, "armchair": _armchair, "bookshelf": _bookshelf, "plant": _plant, "floor_lamp": _floor_lamp,
    "picture": _picture, "window": _window, "rug": _rug, "wardrobe": _wardrobe, "dresser": _dresser, "desk": _desk,
    "dining_table": _dining_table, "refrigerator": _refrigerator, "trash_can": _trash_can, "toilet": _toilet,
    "vanity": _vanity, "bathtub": _bathtub, "towel": _towel, "file_cabinet": _file_cabinet, "cabinet": _cabinet,
    "chair": _chair,
}


def _with_front(item: _Item, front: _Item | None) -> _Item:
    if front is not None:
        item.children.append(front)
    return item


def _bed_with_nightstands(ctx: _Ctx) -> _Item:
    bed = _bed(ctx)
    half = bed.bbox()[1][0]
    for side in (-1, 1):
        if ctx.u(0, 1) < 0.75:
            bed.children.append(_nightstand(ctx).transformed(0, (side * (half + 0.3), 0.0)))
    return bed


_BUILDERS["bed"] = _bed_with_nightstands


@dataclass
class _Placed:
    item: _Item  # world coordinates
    room: int
    box: np.ndarray  # (2, 3)
    flat: bool


class _RoomLayout:
    """Places items in one room without overlaps, keeping doorways clear."""

    def __init__(self, room: Room, plan: _Plan, ctx: _Ctx, placed: list[_Placed]):
        self.room, self.plan, self.ctx, self.placed = room, plan, ctx, placed
        x0, y0, x1, y1 = room.interior
        self.keepouts = []
        for door in plan.doorways:
            if room.index in door.rooms:
                dx0, dy0, dx1, dy1 = door.rect
                if dx1 - dx0 < dy1 - dy0:  # wall along y: the door opens in x
                    self.keepouts.append(np.array([[dx0 - 1.0, dy0 - 0.25, 0.0], [dx1 + 1.0, dy1 + 0.25, DOOR_HEIGHT + 0.05]]))
                else:
                    self.keepouts.append(np.array([[dx0 - 0.25, dy0 - 1.0, 0.0], [dx1 + 0.25, dy1 + 1.0, DOOR_HEIGHT + 0.05]]))
        W, D = plan.width, plan.depth
        # (quarter turns, wall point function, along-wall range, exterior?) for the four sides
        self.sides = [
            (0, lambda s: (s, y0), (x0, x1), y0 <= 1e-9),  # south wall, items face +y
            (1, lambda s: (x1, s), (y0, y1), x1 >= W - 1e-9),  # east wall, face -x
            (2, lambda s: (s, y1), (x0, x1), y1 >= D - 1e-9),  # north wall, face -y
            (3, lambda s: (x0, s), (y0, y1), x0 <= 1e-9),  # west wall, face +x
        ]

    def _fits(self, box: np.ndarray, flat: bool, clearance: float = 0.0) -> bool:
        x0, y0, x1, y1 = self.room.interior
        eps = 1e-6
        if box[0, 0] < x0 + clearance - eps or box[0, 1] < y0 + clearance - eps or box[1, 0] > x1 - clearance + eps or box[1, 1] > y1 - clearance + eps:
            return False
        if box[1, 2] > WALL_HEIGHT + eps:
            return False
        grown = box + np.array([[-clearance, -clearance, 0.0], [clearance, clearance, 0.0]])
        for k in self.keepouts:
            if not flat and _overlap(grown, k):
                return False
        for other in self.placed:
            if other.flat != flat and (flat or other.flat):
                continue  # rugs and furniture may overlap
            if _overlap(grown, other.box, margin=0.02):
                return False
        return True

    def place(self, name: str, mode: str) -> _Placed | None:
        """Try to place one item of the program; None when nothing fits."""
        ctx = self.ctx
        if name == "kitchen_run":
            return self._place_kitchen_run()
        for _attempt in range(25):
            item = _BUILDERS[name](ctx)
            local = item.bbox()
            if mode == "centre":
                q = int(ctx.rng.integers(4))
                c = self.room.center + ctx.rng.uniform(-0.15, 0.15, 2) * (np.array(self.room.interior[2:]) - self.room.interior[:2])
                wb = item.transformed(q, (0, 0)).bbox()
                world = item.transformed(q, c - (wb[0, :2] + wb[1, :2]) / 2)
                clearance = 0.0 if item.flat else 0.6
                if self._fits(world.bbox(), item.flat, clearance):
                    return self._commit(world, item.flat)
                continue
            sides = [s for s in self.sides if s[3]] if mode == "window" else self.sides
            if not sides:
                return None
            q, point, (lo, hi), _ = sides[int(ctx.rng.integers(len(sides)))]
            half = (local[1, 0] - local[0, 0]) / 2
            xc = (local[1, 0] + local[0, 0]) / 2
            if hi - lo < 2 * half + 0.04:
                continue
            if mode == "corner":
                s = lo + half + 0.02 if ctx.u(0, 1) < 0.5 else hi - half - 0.02
            else:
                s = ctx.u(lo + half + 0.02, hi - half - 0.02)
            direction = [1, 1, -1, -1][q]  # local +x along the wall maps to +x, +y, -x, -y
            wx, wy = point(s - direction * xc)
            world = item.transformed(q, (wx, wy))
            if self._fits(world.bbox(), item.flat):
                return self._commit(world, item.flat)
        return None

    def _place_kitchen_run(self) -> _Placed | None:
        ctx = self.ctx
        for _attempt in range(25):
            q, point, (lo, hi), _ = self.sides[int(ctx.rng.integers(4))]
            length = min(hi - lo - 0.1, ctx.u(1.8, 3.6))
            if length < 1.2:
                continue
            item = _kitchen_run(ctx, length)
            half = (item.bbox()[1, 0] - item.bbox()[0, 0]) / 2
            s = ctx.u(lo + half + 0.02, max(lo + half + 0.02, hi - half - 0.02))
            world = item.transformed(q, point(s))
            if self._fits(world.bbox(), False):
                return self._commit(world, False)
        return None

    def _commit(self, world: _Item, flat: bool) -> _Placed:
        placed = _Placed(world, self.room.index, world.bbox(), flat)
        self.placed.append(placed)
        return placed


def _overlap(a: np.ndarray, b: np.ndarray, margin: float = 0.0) -> bool:
    """Whether two (2, 3) boxes overlap by more than margin on every axis."""
    return bool(np.all(a[0] < b[1] - margin) and np.all(b[0] < a[1] - margin))


def _item_solids(item: _Item) -> tuple[list, list]:
    """Boxes (x0 y0 z0 x1 y1 z1) and cylinders (cx cy r z0 z1) of an item and its children."""
    boxes, cyls = [], []
    for part in item.parts:
        if part[0] == "box":
            boxes.append((*part[1], *part[2]))
        else:
            cyls.append(part[1:6])
    for child in item.children:
        b, c = _item_solids(child)
        boxes += b
        cyls += c
    return boxes, cyls


def _structure_boxes(plan: _Plan) -> list[tuple]:
    """Solid boxes of exterior and interior walls (interior walls split around their doorways)."""
    t, H = WALL_THICKNESS, WALL_HEIGHT
    W, D = plan.width, plan.depth
    boxes = [(-t, -t, 0, W + t, 0, H), (-t, D, 0, W + t, D + t, H), (-t, 0, 0, 0, D, H), (W, 0, 0, W + t, D, H)]
    for axis, c, lo, hi, d0, d1 in plan.walls:
        for a0, a1, z0 in ((lo, d0, 0.0), (d1, hi, 0.0), (d0, d1, DOOR_HEIGHT)):
            if axis == 0:
                boxes.append((c - t / 2, a0, z0, c + t / 2, a1, H))
            else:
                boxes.append((a0, c - t / 2, z0, a1, c + t / 2, H))
    return boxes


def _unreachable_rooms(plan: _Plan, boxes: list, cyls: list, res: float = 0.05) -> list[int]:
    """Rooms a robot of ROBOT_RADIUS cannot reach from the largest free region (or with little free floor)."""
    from scipy.ndimage import label

    nx, ny = int(math.ceil(plan.width / res)), int(math.ceil(plan.depth / res))
    nz = int(math.ceil((ROBOT_HEIGHT - 0.05) / res))
    interior = np.array([[0, 0, 0], [plan.width, plan.depth, WALL_HEIGHT]], dtype=float)
    origin = np.array([0.0, 0.0, 0.05])
    free = _free_from_solids(np.array(boxes).reshape(-1, 6), np.array(cyls).reshape(-1, 5), interior, origin, res,
                             (nx, ny, nz)).all(axis=2)
    walk = _erode(free, ROBOT_RADIUS / res)
    lab, n = label(walk)
    if n == 0:
        return [r.index for r in plan.rooms]
    sizes = np.bincount(lab.ravel())
    sizes[0] = 0
    main = lab == np.argmax(sizes)
    bad = []
    for room in plan.rooms:
        x0, y0, x1, y1 = room.interior
        sl = (slice(int(x0 / res), int(math.ceil(x1 / res))), slice(int(y0 / res), int(math.ceil(y1 / res))))
        reach = main[sl].sum() * res * res
        if reach < max(0.25 * room.area, 1.0):
            bad.append(room.index)
    for door in plan.doorways:
        cx, cy = door.center
        if not main[min(nx - 1, int(cx / res)), min(ny - 1, int(cy / res))]:
            bad.extend(door.rooms)
    return sorted(set(bad))


def _furnish(plan: _Plan, ctx: _Ctx) -> list[_Placed]:
    """Place every room's program, then drop items until every room is reachable."""
    placed: list[_Placed] = []
    for room in plan.rooms:
        layout = _RoomLayout(room, plan, ctx, placed)
        for name, mode in _PROGRAMS[room.kind]:
            layout.place(name, mode)
        fillers = _FILLERS[room.kind]
        for k in range(max(0, int((room.area - 10.0) / FILLER_AREA))):
            layout.place(*fillers[k % len(fillers)])
    structure = _structure_boxes(plan)
    for _round in range(200):
        boxes, cyls = list(structure), []
        for p in placed:
            b, c = _item_solids(p.item)
            boxes += b
            cyls += c
        bad = _unreachable_rooms(plan, boxes, cyls)
        if not bad:
            break
        # drop the last placed floor-standing item of an unreachable room (or beside its doors)
        victims = [k for k, p in enumerate(placed) if p.room in bad and not p.flat and p.box[0, 2] < ROBOT_HEIGHT]
        if not victims:
            raise ScanfleetError(f"scene layout leaves rooms {bad} unreachable even when empty; try another seed")
        log.debug("dropping %s from room %d to keep it reachable", placed[victims[-1]].item.category, placed[victims[-1]].room)
        placed.pop(victims[-1])
    for room in plan.rooms:  # ceiling lights never block the floor
        light = _ceiling_light(ctx).transformed(0, tuple(room.center))
        placed.append(_Placed(light, room.index, light.bbox(), False))
    return placed


# ---------------------------------------------------------------------------------------------
# Procedural generation: assembling the mesh
# ---------------------------------------------------------------------------------------------

def generate_scene(spec: SceneSpec, seed: int = 0, texel_size: float = DEFAULT_TEXEL_SIZE) -> Scene:
    """Generate a procedural scene from a SceneSpec; deterministic in (spec, seed, texel_size)."""
    if texel_size <= 0:
        raise InputError(f"texel_size must be positive, got {texel_size}")
    rng = np.random.default_rng([int(seed), zlib.crc32(spec.name.encode())])
    plan = _make_plan(spec, rng)
    ctx = _Ctx(rng)
    placed = _furnish(plan, ctx) if spec.furnished else []

    builder = _MeshBuilder(texel_size)
    instances: list[InstanceInfo] = []

    def new_instance(category: str, room: int) -> int:
        instances.append(InstanceInfo(len(instances) + 1, category, class_id_of(category), room))
        return len(instances)

    t, H = WALL_THICKNESS, WALL_HEIGHT
    W, D = plan.width, plan.depth
    # exterior walls: inward-facing quads on the footprint boundary, solid boxes outside it
    wall_app = ctx.app(Material.PLASTER, "wall")
    for axis, c, sign, (a0, a1) in ((1, 0.0, 1, (0, W)), (1, D, -1, (0, W)), (0, 0.0, 1, (0, D)), (0, W, -1, (0, D))):
        builder.rect(axis, c, sign, a0, a1, 0.0, H, new_instance("wall", -1), wall_app)
    for box in _structure_boxes(plan)[:4]:
        builder.boxes.append(box)
    # interior walls: both sides, door jambs and soffit; tops, bottoms and ends are hidden
    for axis, c, lo, hi, d0, d1 in plan.walls:
        inst = new_instance("wall", -1)
        app = ctx.app(Material.WALLPAPER if ctx.u(0, 1) < 0.3 else Material.PLASTER, "wall")
        other = 1 - axis
        for sign in (-1, 1):
            cc = c + sign * t / 2
            for a0, a1, z0 in ((lo, d0, 0.0), (d1, hi, 0.0), (d0, d1, DOOR_HEIGHT)):
                builder.rect(axis, cc, sign, a0, a1, z0, H, inst, app)
        # jambs: planes across the wall at the opening's ends d0 (facing +) and d1 (facing -)
        for cj, sj in ((d0, 1), (d1, -1)):
            builder.rect(other, cj, sj, c - t / 2, c + t / 2, 0.0, DOOR_HEIGHT, inst, app)
        if axis == 0:
            builder.rect(2, DOOR_HEIGHT, -1, c - t / 2, c + t / 2, d0, d1, inst, app)
        else:
            builder.rect(2, DOOR_HEIGHT, -1, d0, d1, c - t / 2, c + t / 2, inst, app)
    builder.boxes.extend(_structure_boxes(plan)[4:])
    # floors and ceilings per room; doorway thresholds join the first room's floor
    floor_ids = {}
    for room in plan.rooms:
        x0, y0, x1, y1 = room.interior
        wet = room.kind in ("bathroom", "kitchen")
        floor_app = ctx.app(Material.TILE, "tile") if wet else ctx.app(Material.WOOD, "wood_floor")
        floor_ids[room.index] = (new_instance("floor", room.index), floor_app)
        builder.rect(2, 0.0, 1, x0, x1, y0, y1, *floor_ids[room.index])
        builder.rect(2, H, -1, x0, x1, y0, y1, new_instance("ceiling", room.index), ctx.app(Material.CEILING, "ceiling"))
    for door in plan.doorways:
        x0, y0, x1, y1 = door.rect
        builder.rect(2, 0.0, 1, x0, x1, y0, y1, *floor_ids[door.rooms[0]])
    # furniture
    for p in placed:
        _emit_item(builder, p.item, p.room, new_instance)

    vertices, triangles, face_instance, face_appearance = builder.arrays()
    boxes = np.array(builder.boxes, dtype=np.float64).reshape(-1, 6)
    cylinders = np.array(builder.cylinders, dtype=np.float64).reshape(-1, 5)
    footprint = np.array([[0.0, 0.0, 0.0], [W, D, H]])
    # drop faces nobody can see (under beds, behind pictures, between stacked parts): they would count
    # against completion in the metrics and cost ray-casting time
    keep = ~_hidden_faces(vertices, triangles, boxes, cylinders, footprint)
    triangles, face_instance, face_appearance = triangles[keep], face_instance[keep], face_appearance[keep]
    used = np.unique(triangles)
    remap = np.zeros(len(vertices), dtype=np.int32)
    remap[used] = np.arange(len(used), dtype=np.int32)
    vertices, triangles = vertices[used], remap[triangles]
    present = set(np.unique(face_instance).tolist())
    instances = [inst for inst in instances if inst.instance_id in present]
    appearance_material = np.array(ctx.materials, dtype=np.int16)
    scene = Scene(
        name=spec.name, vertices=vertices, triangles=triangles, face_instance=face_instance,
        face_material=appearance_material[face_appearance], instances=instances, rooms=plan.rooms,
        doorways=plan.doorways, seed=int(seed), texel_size=float(texel_size), face_appearance=face_appearance,
        appearance_color=np.array(ctx.colors, dtype=np.float32), appearance_material=appearance_material,
        appearance_seed=np.array(ctx.seeds, dtype=np.uint32), appearance_orient=np.array(ctx.orients, dtype=np.int8),
        solid_boxes=boxes, solid_cylinders=cylinders, footprint=footprint,
    )
    log.info("scene %s (seed %d): %.1f m^2, %d rooms, %d instances, %d faces", spec.name, seed, scene.floor_area,
             len(plan.rooms), len(instances), scene.n_faces)
    return scene


def _emit_item(builder: _MeshBuilder, item: _Item, room: int, new_instance) -> None:
    """Add an item's parts as one instance, then its children as their own instances."""
    if item.parts:
        inst = new_instance(item.category, room)
        for part in item.parts:
            if part[0] == "box":
                builder.box(part[1], part[2], inst, part[3])
            else:
                _, cx, cy, r, z0, z1, app = part
                builder.cylinder(cx, cy, r, z0, z1, inst, app, top=True, bottom=z0 > 1e-6)
    for child in item.children:
        _emit_item(builder, child, room, new_instance)


def box_room(width: float = 4.0, depth: float = 3.0, texel_size: float = DEFAULT_TEXEL_SIZE, seed: int = 0) -> Scene:
    """An empty single room [0, width] x [0, depth] x [0, WALL_HEIGHT] (metres): walls, floor and ceiling only."""
    if min(width, depth) <= 0:
        raise InputError(f"box_room needs a positive size, got {width} x {depth}")
    spec = SceneSpec("box_room", width * depth, ("living",), "an empty room", size=(width, depth), furnished=False)
    return generate_scene(spec, seed=seed, texel_size=texel_size)


def load_scene(name_or_path, seed: int = 0, texel_size: float = DEFAULT_TEXEL_SIZE) -> Scene:
    """A built-in scene by name (``list_scenes()``) or a user's mesh by path (PLY/OBJ/GLB, see MeshScene)."""
    if isinstance(name_or_path, Scene):
        return name_or_path
    key = str(name_or_path)
    if key in SCENE_SPECS:
        return generate_scene(SCENE_SPECS[key], seed=seed, texel_size=texel_size)
    path = Path(key)
    if path.suffix.lower() in MESH_SUFFIXES or path.exists():
        return MeshScene.from_file(path)
    raise InputError(f"unknown scene '{key}': use one of {', '.join(list_scenes())} or a path to a "
                     f"{'/'.join(s.lstrip('.').upper() for s in MESH_SUFFIXES[:3])} mesh")
