"""Readers for the labelled-mesh layouts researchers have: Replica, Habitat / HM3D-semantics, ScanNet, side files.

Each reader gives a ``LabelledMesh``: triangles in the file's own axes and units, per-face colours, and per face
the id of the object it belongs to (-1: none) with each object's class name as the file writes it. Axes,
scale and the mapping of names to ScanNet200 are applied by ``MeshScene.from_file``.

- ``replica``: ``mesh_semantic.ply`` (faces, often quads, with an ``object_id`` property; vertex colours) and
  ``info_semantic.json`` beside it (``objects``: id, class_id, class_name; ``classes``: id, name;
  or ``id_to_label``: class id per object id). z up, metres.
- ``habitat``: ``<name>.semantic.glb`` (faces coloured per object, by vertex colours or a texture) and
  ``<name>.semantic.txt`` (HM3D: a header line, then ``id,HEXCOLOUR,"name",region`` per object). y up (glTF).
- ``scannet``: ``<scene>_vh_clean_2.ply``, ``<scene>_vh_clean_2.0.010000.segs.json`` (``segIndices``: a segment
  per vertex) and ``<scene>.aggregation.json`` or ``<scene>_vh_clean.aggregation.json`` (``segGroups``:
  objectId, label, segments). A face takes the object of the majority of its vertices. z up, metres.
- ``sidefile``: any mesh Open3D reads, with ``<stem>.labels.parquet|csv`` (see ``MeshScene.from_file``).
"""

from __future__ import annotations

import json
import logging
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from scanfleet.errors import InputError

log = logging.getLogger(__name__)

LAYOUTS = ("auto", "replica", "habitat", "scannet", "sidefile")
SCANNET_SEGS_SUFFIX = ".0.010000.segs.json"


@dataclass
class LabelledMesh:
    """A mesh in its file's axes and units with per-face object ids (-1: none) and each object's class name."""

    vertices: np.ndarray  # (V, 3) float32
    triangles: np.ndarray  # (F, 3) int32
    face_colors: np.ndarray | None  # (F, 3) uint8
    face_object: np.ndarray  # (F,) int64, -1 where the face belongs to no object
    object_names: dict[int, str] = field(default_factory=dict)
    layout: str = "sidefile"
    files: list[Path] = field(default_factory=list)


def detect_layout(path: Path) -> tuple[str, list[Path]]:
    """The layout of a mesh file from the files beside it: (layout, the annotation files it will read)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".ply":
        segs = scannet_segs_path(path)
        if segs.is_file():
            agg = scannet_aggregation_path(path)
            if agg is None:
                raise InputError(f"{path} has a ScanNet segmentation {segs.name} but no aggregation file beside it "
                                 f"({_scannet_scene_id(path)}.aggregation.json or {_scannet_scene_id(path)}_vh_clean.aggregation.json)")
            return "scannet", [segs, agg]
        info = path.with_name("info_semantic.json")
        if info.is_file() and _ply_has_face_property(path, "object_id"):
            return "replica", [info]
    if suffix in (".glb", ".gltf"):
        txt = path.with_suffix(".txt")
        if txt.is_file():
            return "habitat", [txt]
    return "sidefile", []


def _scannet_scene_id(path: Path) -> str:
    name = path.name
    return re.sub(r"_vh_clean(_2)?\.ply$", "", name) if re.search(r"_vh_clean(_2)?\.ply$", name) else path.stem


def scannet_segs_path(path: Path) -> Path:
    """``<stem>.0.010000.segs.json`` beside a ScanNet mesh."""
    return path.with_name(path.stem + SCANNET_SEGS_SUFFIX)


def scannet_aggregation_path(path: Path) -> Path | None:
    """The aggregation file of a ScanNet mesh, or None."""
    scene_id = _scannet_scene_id(path)
    for name in (f"{scene_id}.aggregation.json", f"{scene_id}_vh_clean.aggregation.json"):
        candidate = path.with_name(name)
        if candidate.is_file():
            return candidate
    return None


def _ply_has_face_property(path: Path, name: str) -> bool:
    """Whether a PLY header declares a face property of that name (reads the header only)."""
    with open(path, "rb") as f:
        head = f.read(4096).split(b"end_header")[0].decode("ascii", "replace")
    in_face = False
    for line in head.splitlines():
        words = line.split()
        if words[:1] == ["element"]:
            in_face = len(words) > 1 and words[1] == "face"
        elif in_face and words[:1] == ["property"] and words[-1] == name:
            return True
    return False


def read_json(path: Path) -> dict:
    """A JSON annotation file, or InputError saying what is wrong with it."""
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"annotation file {path} cannot be read as JSON: {exc}") from None


def _read_ply(path: Path):
    from plyfile import PlyData

    try:
        return PlyData.read(str(path))
    except Exception as exc:  # noqa: BLE001 - plyfile raises several types for damaged files
        raise InputError(f"{path} cannot be read as PLY: {exc}") from None


def _ply_vertices(ply, path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    if "vertex" not in ply:
        raise InputError(f"{path} has no vertex element")
    v = ply["vertex"].data
    names = v.dtype.names
    vertices = np.stack([v["x"], v["y"], v["z"]], axis=1).astype(np.float32)
    colors = None
    if all(c in names for c in ("red", "green", "blue")):
        colors = np.stack([v["red"], v["green"], v["blue"]], axis=1)
        if colors.dtype.kind == "f":
            colors = np.clip(np.rint(colors * 255), 0, 255)
        colors = colors.astype(np.uint8)
    return vertices, colors


def _ply_faces(ply, path: Path) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """Fan-triangulated faces (F, 3), the polygon each triangle came from (F,), and the faces' scalar properties."""
    if "face" not in ply:
        raise InputError(f"{path} has no face element")
    f = ply["face"].data
    names = f.dtype.names
    key = next((n for n in ("vertex_indices", "vertex_index") if n in names), None)
    if key is None:
        raise InputError(f"{path}: the face element has no vertex_indices list")
    polys = f[key]
    props = {n: np.asarray(f[n]) for n in names if n != key and f[n].dtype != object}
    counts = np.fromiter((len(p) for p in polys), dtype=np.int64, count=len(polys))
    if len(polys) and (counts < 3).any():
        raise InputError(f"{path}: {int((counts < 3).sum())} faces have fewer than 3 vertices")
    tris, owner = [], []
    for n in np.unique(counts):
        sel = np.nonzero(counts == n)[0]
        block = np.stack([np.asarray(polys[i], dtype=np.int64) for i in sel]) if len(sel) else np.zeros((0, n), np.int64)
        for k in range(1, int(n) - 1):  # fan: (0, k, k + 1)
            tris.append(block[:, [0, k, k + 1]])
            owner.append(sel)
    triangles = np.concatenate(tris) if tris else np.zeros((0, 3), np.int64)
    owner = np.concatenate(owner) if owner else np.zeros(0, np.int64)
    order = np.argsort(owner, kind="stable")  # triangles in the order of their polygons
    return triangles[order].astype(np.int32), owner[order], props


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


def _face_colors_from_vertices(colors: np.ndarray | None, triangles: np.ndarray) -> np.ndarray | None:
    if colors is None:
        return None
    return np.clip(np.rint(colors[triangles].astype(np.float64).mean(axis=1)), 0, 255).astype(np.uint8)


def _majority(values: np.ndarray) -> np.ndarray:
    """(F, 3) -> (F,): the value two or three of a face's vertices share, else the first vertex's."""
    a, b, c = values[:, 0], values[:, 1], values[:, 2]
    return np.where((b == c) & (a != b), b, a)


def read_replica(path: Path, info_path: Path) -> LabelledMesh:
    """Replica's mesh_semantic.ply + info_semantic.json."""
    ply = _read_ply(path)
    vertices, vcolors = _ply_vertices(ply, path)
    triangles, owner, props = _ply_faces(ply, path)
    if "object_id" not in props:
        raise InputError(f"{path}: faces have no object_id property (Replica's mesh_semantic.ply has one)")
    face_object = props["object_id"].astype(np.int64)[owner]
    info = read_json(info_path)
    classes = {int(c["id"]): str(c["name"]) for c in info.get("classes", []) if "id" in c and "name" in c}
    names: dict[int, str] = {}
    for obj in info.get("objects", []):
        if "id" not in obj:
            continue
        name = obj.get("class_name")
        if name is None and "class_id" in obj:
            name = classes.get(int(obj["class_id"]))
        if name is not None:
            names[int(obj["id"])] = str(name)
    if not names and "id_to_label" in info:
        for oid, cid in enumerate(info["id_to_label"]):
            if int(cid) in classes:
                names[oid] = classes[int(cid)]
    if not names:
        raise InputError(f"{info_path} has no object classes: it needs 'objects' (id, class_name or class_id) with "
                         "'classes' (id, name), or 'id_to_label'")
    return LabelledMesh(vertices, triangles, _face_colors_from_vertices(vcolors, triangles), face_object, names,
                        "replica", [path, info_path])


def read_scannet(path: Path, segs_path: Path, aggregation_path: Path) -> LabelledMesh:
    """ScanNet's _vh_clean_2.ply + segs.json + aggregation.json."""
    ply = _read_ply(path)
    vertices, vcolors = _ply_vertices(ply, path)
    triangles, _, _ = _ply_faces(ply, path)
    segs = read_json(segs_path)
    seg_of_vertex = np.asarray(segs.get("segIndices", []), dtype=np.int64)
    if len(seg_of_vertex) != len(vertices):
        raise InputError(f"{segs_path} has {len(seg_of_vertex)} segIndices for {len(vertices)} vertices of {path}; "
                         "use the segs file made for this mesh (…_vh_clean_2.0.010000.segs.json)")
    agg = read_json(aggregation_path)
    groups = agg.get("segGroups")
    if not isinstance(groups, list):
        raise InputError(f"{aggregation_path} has no segGroups list")
    object_of_seg: dict[int, int] = {}
    names: dict[int, str] = {}
    for g in groups:
        oid = int(g.get("objectId", g.get("id", -1)))
        names[oid] = str(g.get("label", ""))
        for s in g.get("segments", []):
            object_of_seg[int(s)] = oid
    uniq, inverse = np.unique(seg_of_vertex, return_inverse=True)
    vertex_object = np.array([object_of_seg.get(int(s), -1) for s in uniq], dtype=np.int64)[inverse]
    face_object = _majority(vertex_object[triangles])
    return LabelledMesh(vertices, triangles, _face_colors_from_vertices(vcolors, triangles), face_object, names,
                        "scannet", [path, segs_path, aggregation_path])


def read_habitat_semantic_txt(path: Path) -> dict[str, tuple[int, str]]:
    """HM3D's <name>.semantic.txt: {'RRGGBB' (upper case): (object id, class name)}."""
    out: dict[str, tuple[int, str]] = {}
    try:
        lines = Path(path).read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path} cannot be read: {exc}") from None
    pattern = re.compile(r'^\s*(\d+)\s*,\s*([0-9A-Fa-f]{6})\s*,\s*"?([^",]*)"?\s*(?:,.*)?$')
    for lineno, line in enumerate(lines, 1):
        if not line.strip() or (lineno == 1 and not line.strip()[0].isdigit()):
            continue  # the header line ("HM3D Semantic Annotations")
        m = pattern.match(line)
        if m is None:
            raise InputError(f"{path}:{lineno}: expected 'id,RRGGBB,\"name\",region', got {line!r}")
        out[m.group(2).upper()] = (int(m.group(1)), m.group(3).strip())
    if not out:
        raise InputError(f"{path} lists no objects")
    return out


def read_habitat(path: Path, txt_path: Path) -> LabelledMesh:
    """HM3D-semantics: <name>.semantic.glb with faces coloured per object, and <name>.semantic.txt."""
    import open3d as o3d

    mesh = o3d.io.read_triangle_mesh(str(path), enable_post_processing=False, print_progress=False)
    vertices = np.asarray(mesh.vertices, dtype=np.float32)
    triangles = np.asarray(mesh.triangles, dtype=np.int32)
    if len(triangles) == 0:
        raise InputError(f"{path} has no triangles")
    table = read_habitat_semantic_txt(txt_path)
    if mesh.has_vertex_colors() and len(mesh.vertex_colors) == len(vertices):
        vc = np.clip(np.rint(np.asarray(mesh.vertex_colors) * 255), 0, 255).astype(np.int64)
        code = (vc[:, 0] << 16) | (vc[:, 1] << 8) | vc[:, 2]
        face_code = _majority(code[triangles])
    else:
        fc = _mesh_face_colors(mesh, vertices, triangles)
        if fc is None:
            raise InputError(f"{path} has neither vertex colours nor a texture: a semantic GLB colours each object's "
                             "faces with the colour its .semantic.txt lists")
        fc = fc.astype(np.int64)
        face_code = (fc[:, 0] << 16) | (fc[:, 1] << 8) | fc[:, 2]
    lookup = {int(hexcode, 16): oid for hexcode, (oid, _) in table.items()}
    codes, inverse = np.unique(face_code, return_inverse=True)
    face_object = np.array([lookup.get(int(c), -1) for c in codes], dtype=np.int64)[inverse]
    names = {oid: name for oid, name in table.values()}
    unmatched = int((face_object < 0).sum())
    if unmatched:
        log.info("%s: %d of %d faces have a colour that %s does not list (no object)", path.name, unmatched,
                 len(triangles), txt_path.name)
    colors = ((face_code[:, None] >> np.array([16, 8, 0])) & 255).astype(np.uint8)
    return LabelledMesh(vertices, triangles, colors, face_object, names, "habitat", [path, txt_path])


def read_layout(path: Path, layout: str = "auto") -> LabelledMesh | None:
    """The LabelledMesh of a Replica, Habitat or ScanNet mesh; None for a mesh whose labels come from a side file."""
    path = Path(path)
    if layout not in LAYOUTS:
        raise InputError(f"unknown mesh layout {layout!r}; use one of {', '.join(LAYOUTS)}")
    found, files = detect_layout(path)
    if layout == "auto":
        layout = found
    elif layout != "sidefile" and layout != found:
        need = {"replica": "info_semantic.json beside a PLY whose faces have object_id",
                "habitat": "<name>.txt beside the .glb (HM3D's <name>.semantic.txt)",
                "scannet": f"<stem>{SCANNET_SEGS_SUFFIX} and <scene>.aggregation.json beside the PLY"}[layout]
        raise InputError(f"{path} is not in the {layout} layout: it needs {need}")
    if layout == "replica":
        return read_replica(path, files[0])
    if layout == "habitat":
        return read_habitat(path, files[0])
    if layout == "scannet":
        return read_scannet(path, files[0], files[1])
    return None
