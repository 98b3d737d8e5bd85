"""The Scene: a triangle mesh in the world frame with per-face instances and materials, its rooms and doorways,
albedo, instance table, free space, start poses, surface sampling and export."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
import pyarrow as pa

from scanfleet.datasets.scenes.mesh_building import _free_from_solids
from scanfleet.datasets.scenes.textures import _pattern
from scanfleet.config import START_LAYOUTS
from scanfleet.errors import InputError, ScanfleetError

log = logging.getLogger(__name__)

WALL_HEIGHT = 2.6  # m
WALL_THICKNESS = 0.1  # m
DOOR_WIDTH = 0.9  # m
DOOR_HEIGHT = 2.0  # m
ROBOT_RADIUS = 0.2  # m, ground robots
ROBOT_HEIGHT = 1.2  # m, the body a ground robot sweeps (camera at 1.0 m)
TOGETHER_SPACING = 1.0  # m between start spots of capture.start_layout "together": room to turn and spin in place
DEFAULT_TEXEL_SIZE = 0.04  # m, the texture grid and tessellation step
MIN_ROOM_SIDE = 2.0  # m, centre line to centre line


@dataclass(frozen=True)
class InstanceInfo:
    """One instance: id (>= 1), ScanNet200 category and class_id, room index (-1: none or several).

    For an imported mesh, name is the class name as the file wrote it; a name with no ScanNet200 label
    keeps that text as its category, with class_id -1 (see ``class_map``)."""

    instance_id: int
    category: str
    class_id: int
    room: int = -1
    name: str = ""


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

    def start_poses(self, n_robots: int, robot_radius: float = ROBOT_RADIUS, layout: str = "spread") -> np.ndarray:
        """(n, 3) start poses (x, y, yaw) in reachable free space: 'spread' by farthest-point sampling from the widest
        open spot, or 'together' at that spot and the nearest spots TOGETHER_SPACING m apart, facing outwards."""
        if n_robots < 0:
            raise InputError(f"n_robots must be >= 0, got {n_robots}")
        if layout not in START_LAYOUTS:
            raise InputError(f"start layout must be one of {', '.join(START_LAYOUTS)}, not {layout!r}")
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
        if layout == "together":
            return self._together_poses(xy, chosen[0], dist, n_robots, robot_radius)
        for _ in range(1, n_robots):
            chosen.append(int(np.argmax(dist)))
            dist = np.minimum(dist, np.linalg.norm(xy - xy[chosen[-1]], axis=1))
        return np.array([(*xy[k], _heading(self._room_center_at(xy[k]) - xy[k])) for k in chosen[:n_robots]]).reshape(-1, 3)

    def _together_poses(self, xy: np.ndarray, anchor: int, dist: np.ndarray, n_robots: int, robot_radius: float) -> np.ndarray:
        """Robots side by side: the anchor spot, then greedily the nearest candidate spots at least TOGETHER_SPACING m
        (and two footprints) from every robot placed; each faces away from the anchor (the anchor robot: its room's centre)."""
        spacing = max(TOGETHER_SPACING, 2.0 * robot_radius + 0.1)
        chosen, order = [anchor], np.argsort(dist, kind="stable")
        for k in order:
            if len(chosen) >= n_robots:
                break
            if np.min(np.linalg.norm(xy[chosen] - xy[k], axis=1)) >= spacing:
                chosen.append(int(k))
        if len(chosen) < n_robots:
            raise ScanfleetError(f"scene '{self.name}': only {len(chosen)} start spots {spacing:.2f} m apart fit on its "
                                 f"floor for {n_robots} robots; use capture.start_layout=spread or fewer robots")
        return np.array([(*xy[k], _heading(xy[k] - xy[anchor] if r else self._room_center_at(xy[k]) - xy[k]))
                         for r, k in enumerate(chosen[:n_robots])]).reshape(-1, 3)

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


def _heading(direction: np.ndarray) -> float:
    """Yaw (rad) along a 2D direction; 0 when it is shorter than 0.3 m (no clear way to face)."""
    return math.atan2(direction[1], direction[0]) if np.hypot(*direction) > 0.3 else 0.0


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
