"""A user's mesh (PLY/OBJ/GLB) as a Scene, with per-face labels from a side file."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from scanfleet.datasets.scenes.floor_plans import list_scenes
from scanfleet.datasets.scenes.labels import scannet200_labels
from scanfleet.datasets.scenes.scene import DEFAULT_TEXEL_SIZE, InstanceInfo, Scene, label_sidecar
from scanfleet.datasets.scenes.textures import Material, _pattern
from scanfleet.errors import InputError

log = logging.getLogger(__name__)

MESH_SUFFIXES = (".ply", ".obj", ".glb", ".gltf", ".off", ".stl")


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
