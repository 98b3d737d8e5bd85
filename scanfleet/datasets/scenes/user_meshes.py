"""A user's mesh (PLY/OBJ/GLB) as a Scene: labels from its layout (Replica, Habitat, ScanNet) or a side file,
the floor and free space from its geometry."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa

from scanfleet.datasets.scenes.class_map import DEFAULT_SIMILARITY, ClassMatch, is_no_class, map_class_names
from scanfleet.datasets.scenes.floor_plans import list_scenes
from scanfleet.datasets.scenes.free_space import FloorEstimate, FreeSpace, detect_floor, flood_free_space
from scanfleet.datasets.scenes.labels import scannet200_labels
from scanfleet.datasets.scenes.layouts import LabelledMesh, _mesh_face_colors, read_layout
from scanfleet.datasets.scenes.scene import (
    DEFAULT_TEXEL_SIZE,
    ROBOT_HEIGHT,
    ROBOT_RADIUS,
    InstanceInfo,
    Scene,
    label_sidecar,
)
from scanfleet.datasets.scenes.textures import Material, _pattern
from scanfleet.errors import InputError

log = logging.getLogger(__name__)

MESH_SUFFIXES = (".ply", ".obj", ".glb", ".gltf", ".off", ".stl")


UP_AXES = ("auto", "z", "y")
# glTF's +Y up -> scanfleet's +Z up: (x, y, z) -> (x, -z, y), a rotation of +90 degrees about x (winding kept)
Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
FREE_SPACE_VOXEL = 0.05  # m, the finest grid the free space is computed on


@dataclass(eq=False, repr=False)
class MeshScene(Scene):
    """A user's mesh as a scene; build it with ``MeshScene.from_file``.

    Colour comes from the file: per-vertex colours (mean of the three per face) or a texture
    (sampled at each face's centroid UV); a mesh with neither gets a plaster pattern per face.
    ``color_at`` returns the face's albedo (constant per face). The floor height and the free space
    come from the geometry (``scanfleet.datasets.scenes.free_space``): the floor is the lowest
    horizontal surface with open space above it (floor-labelled faces first), so a slab under the
    floor does not count; free space is flood-filled from the floor up on a 5 cm grid and stops
    where nothing lies below, so holes, flipped faces and missing ceilings do not break it.
    """

    face_colors: np.ndarray | None = None  # (F, 3) uint8
    path: Path | None = None
    layout: str = "sidefile"
    up_axis: str = "z"
    scale: float = 1.0
    floor: FloorEstimate | None = None
    class_matches: dict[str, ClassMatch] = field(default_factory=dict)
    _free_cache: dict = field(default_factory=dict)

    @classmethod
    def from_file(cls, path, labels=None, name: str | None = None, up_axis: str = "auto", scale: float = 1.0,
                  layout: str = "auto", similarity: float = DEFAULT_SIMILARITY, encode=None) -> "MeshScene":
        """Load a mesh (PLY/OBJ/GLB...) with its labels, in one of the layouts of ``layouts`` (found from the files beside it).

        up_axis: 'z', 'y' (Habitat, glTF) or 'auto' (y for .glb/.gltf, whose standard is y up; z otherwise);
        scale: metres per file unit (0.001 for millimetres); layout: auto, replica, habitat, scannet or sidefile;
        similarity: the cosine at which a class name takes its nearest ScanNet200 label (``class_map``).

        labels: a CSV/Parquet side file, None to use ``<stem>.labels.parquet|csv`` if present. It has one
        row per labelled face: ``face_index`` (int, the triangle's index in the order Open3D reads the
        file), ``instance_id`` (int >= 1) and ``category`` (a class name, mapped to ScanNet200 like the
        other layouts' names) or ``class_id`` (ScanNet200 id). Faces it does not list get instance 0;
        each instance must have one category.
        """
        import open3d as o3d

        path = Path(path)
        if not path.is_file():
            raise InputError(f"mesh file {path} does not exist; pass a PLY/OBJ/GLB path or one of {list_scenes()}")
        if path.suffix.lower() not in MESH_SUFFIXES:
            raise InputError(f"mesh file {path} has an unsupported type; use one of {', '.join(MESH_SUFFIXES)}")
        if up_axis not in UP_AXES:
            raise InputError(f"up_axis must be one of {', '.join(UP_AXES)}, not {up_axis!r}")
        if not (np.isfinite(scale) and scale > 0):
            raise InputError(f"scale must be a positive number of metres per file unit, not {scale!r}")
        labelled = read_layout(path, "auto" if labels is None else "sidefile") if layout == "auto" else read_layout(path, layout)
        if labelled is not None:
            vertices, triangles, face_colors = labelled.vertices, labelled.triangles, labelled.face_colors
        else:
            mesh = o3d.io.read_triangle_mesh(str(path), enable_post_processing=False, print_progress=False)
            vertices = np.asarray(mesh.vertices, dtype=np.float32)
            triangles = np.asarray(mesh.triangles, dtype=np.int32)
            face_colors = _mesh_face_colors(mesh, vertices, triangles) if len(triangles) else None
        if len(vertices) == 0 or len(triangles) == 0:
            raise InputError(f"mesh file {path} has no triangles ({len(vertices)} vertices, {len(triangles)} triangles); "
                             "export a triangle mesh (PLY/OBJ/GLB) with faces")
        if not np.isfinite(vertices).all():
            raise InputError(f"mesh file {path} has non-finite vertex coordinates")
        if triangles.min() < 0 or triangles.max() >= len(vertices):
            raise InputError(f"mesh file {path} has triangles indexing missing vertices")
        axis = up_axis if up_axis != "auto" else ("y" if path.suffix.lower() in (".glb", ".gltf") else "z")
        if axis == "y":
            vertices = vertices.astype(np.float64) @ Y_UP_TO_Z_UP.T
        vertices = (np.asarray(vertices, np.float64) * float(scale)).astype(np.float32)
        n_faces = len(triangles)
        if labelled is not None:
            face_instance, instances, matches = _instances_from_objects(labelled, similarity, encode)
        else:
            if labels is None:
                for candidate in (label_sidecar(path), path.with_name(path.stem + ".labels.csv")):
                    if candidate.is_file():
                        labels = candidate
                        break
            if labels is not None:
                face_instance, instances, matches = _read_face_labels(Path(labels), n_faces, similarity, encode)
            else:
                face_instance, instances, matches = np.zeros(n_faces, dtype=np.int32), [], {}
        material = np.full(n_faces, Material.VERTEX_COLOR if face_colors is not None else Material.PLASTER, dtype=np.int16)
        scene = cls(name=name or _scene_name(path), vertices=vertices, triangles=triangles, face_instance=face_instance,
                    face_material=material, instances=instances, face_colors=face_colors, path=path,
                    layout=labelled.layout if labelled is not None else "sidefile", up_axis=axis, scale=float(scale),
                    class_matches=matches)
        floor_ids = [i.instance_id for i in instances if i.category == "floor"]
        floor_faces = np.isin(face_instance, floor_ids) if floor_ids else None
        scene.floor = detect_floor(vertices, triangles, scene.face_normals, scene.face_areas, floor_faces)
        lo, hi = vertices.min(axis=0).astype(np.float64), vertices.max(axis=0).astype(np.float64)
        lo[2] = scene.floor.z
        scene.footprint = np.stack([lo, hi])
        log.info("loaded mesh scene %s (%s layout, %s up, scale %g): %d faces, %d instances, floor at %.3f m (%s)", path,
                 scene.layout, axis, scale, n_faces, len(instances), scene.floor.z, scene.floor.source)
        return scene

    @property
    def floor_area(self) -> float:
        """Area of the faces labelled floor (the floor you can see), else the free floor area (see free_floor), m^2."""
        floor_ids = [i.instance_id for i in self.instances if i.category == "floor"]
        if floor_ids:
            return float(self.face_areas[np.isin(self.face_instance, floor_ids)].sum())
        walk, _ = self.free_floor()
        return float(walk.sum() * FREE_SPACE_VOXEL ** 2)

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

    def instances_table(self) -> pa.Table:
        """The Scene's instances table plus ``name``: each instance's class name as the file wrote it."""
        table = super().instances_table()
        return table.append_column("name", pa.array([inst.name or inst.category for inst in self.instances], pa.string()))

    def free_space(self, voxel: float = FREE_SPACE_VOXEL) -> FreeSpace:
        """The flood-filled free space on a grid of `voxel` metres (computed once per voxel size)."""
        key = round(float(voxel), 6)
        if key not in self._free_cache:
            self._free_cache[key] = flood_free_space(self.vertices, self.triangles, self.floor_z, voxel,
                                                     ROBOT_RADIUS, ROBOT_HEIGHT)
        return self._free_cache[key]

    def free_space_mask(self, origin, voxel: float, shape) -> np.ndarray:
        """Bool grid (nx, ny, nz): cell centres origin + (i + 0.5) * voxel in the free space reachable above the floor."""
        if voxel <= 0:
            raise InputError(f"voxel must be positive, got {voxel}")
        return self.free_space(min(FREE_SPACE_VOXEL, float(voxel))).lookup(origin, float(voxel), shape)

    def free_floor(self, resolution: float = FREE_SPACE_VOXEL) -> tuple[np.ndarray, np.ndarray]:
        """Bool map (nx, ny) of floor cells free from the floor to robot height (no clearance), and its (x, y) origin."""
        return self.traversable_map(resolution, robot_radius=0.0)


def _read_face_labels(path: Path, n_faces: int, similarity: float = DEFAULT_SIMILARITY,
                      encode=None) -> tuple[np.ndarray, list[InstanceInfo], dict[str, ClassMatch]]:
    """Per-face instance ids (F,) int32, the instances and the class mapping, from a label side file."""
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
    matches = map_class_names(category_of.values(), similarity, encode)
    face_instance = np.zeros(n_faces, dtype=np.int32)
    face_instance[faces] = inst
    instances = [InstanceInfo(i, matches[c].category, matches[c].class_id, name=c) for i, c in sorted(category_of.items())]
    return face_instance, instances, matches


def _instances_from_objects(mesh: LabelledMesh, similarity: float, encode) -> tuple[np.ndarray, list[InstanceInfo], dict[str, ClassMatch]]:
    """Per-face instance ids (object id + 1), the instances and the class mapping of a layout's objects."""
    present = np.unique(mesh.face_object[mesh.face_object >= 0])
    named = {int(o): mesh.object_names[int(o)] for o in present
             if int(o) in mesh.object_names and not is_no_class(mesh.object_names[int(o)])}
    nameless = [int(o) for o in present if int(o) not in mesh.object_names]
    if nameless:
        log.warning("%d object id(s) on the mesh's faces have no class in the annotation files (their faces get no "
                    "instance): %s", len(nameless), nameless[:10])
    matches = map_class_names(named.values(), similarity, encode)
    keep = np.isin(mesh.face_object, list(named)) if named else np.zeros(len(mesh.face_object), bool)
    face_instance = np.where(keep, mesh.face_object + 1, 0).astype(np.int32)
    instances = [InstanceInfo(o + 1, matches[n].category, matches[n].class_id, name=n) for o, n in sorted(named.items())]
    return face_instance, instances, matches


def _scene_name(path: Path) -> str:
    """A scene name from a mesh path: 'mesh_semantic', 'scene0000_00', '00800-TEEsavR23oF'."""
    name = path.name
    for suffix in ("_vh_clean_2.ply", ".semantic.glb", ".semantic.gltf"):
        if name.endswith(suffix):
            return name[: -len(suffix)]
    return path.stem
