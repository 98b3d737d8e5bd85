"""Small labelled meshes in the layouts researchers have (Replica, HM3D / Habitat, ScanNet), made from a procedural scene.

Used by tests/datasets/test_scene_import.py and by the smoke checks of issue 16 (``python tests/datasets/scene_layouts.py
OUT_DIR`` writes one mesh of each layout there).
"""

from __future__ import annotations

import json
import struct
import sys
from pathlib import Path

import numpy as np

from scanfleet.datasets.scenes import Scene, load_scene

# Replica-style class names for some ScanNet200 categories (others are written as they are)
REPLICA_NAMES = {"couch": "sofa", "tv": "tv-screen", "mat": "rug", "potted plant": "indoor-plant",
                 "kitchen cabinet": "wall-cabinet", "blanket": "comforter"}


def base_scene(name: str = "tiny", texel: float = 0.25) -> Scene:
    """A small procedural scene to derive the layouts from."""
    return load_scene(name, seed=0, texel_size=texel)


def _box_quads(lo, hi) -> tuple[np.ndarray, list[list[int]]]:
    """Vertices (8, 3) and the six outward quads of an axis-aligned box."""
    x0, y0, z0 = lo
    x1, y1, z1 = hi
    v = np.array([[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0],
                  [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]], dtype=np.float64)
    quads = [[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]]
    return v, quads


def damaged(scene: Scene, holes: bool = False, flip_fraction: float = 0.0, seed: int = 0):
    """(vertices, triangles, face_instance): the scene's mesh with holes cut (a 0.4 m hole in a wall, a 0.1 m hole in
    the floor) and a share of its faces flipped."""
    rng = np.random.default_rng(seed)
    v, t, inst = scene.vertices.astype(np.float64), scene.triangles.copy(), scene.face_instance.copy()
    keep = np.ones(len(t), bool)
    if holes:
        c = scene.face_centroids
        cat = {i.instance_id: i.category for i in scene.instances}
        is_wall = np.array([cat.get(int(i)) == "wall" for i in inst])
        is_floor = np.array([cat.get(int(i)) == "floor" for i in inst])
        lo, hi = scene.bounds
        # a hole in the exterior wall at y = lo_y, and one in the floor near the middle
        wall_hole = is_wall & (np.abs(c[:, 1] - lo[1]) < 0.01) & (np.abs(c[:, 0] - (lo[0] + 1.5)) < 0.2) & (np.abs(c[:, 2] - 1.2) < 0.2)
        mid = (lo + hi) / 2
        floor_hole = is_floor & (np.abs(c[:, 0] - mid[0]) < 0.13) & (np.abs(c[:, 1] - mid[1]) < 0.13)
        assert wall_hole.any() and floor_hole.any(), "the hole regions must cut faces"
        keep &= ~(wall_hole | floor_hole)
    t, inst = t[keep], inst[keep]
    if flip_fraction:
        flip = rng.random(len(t)) < flip_fraction
        t[flip] = t[flip][:, [0, 2, 1]]
    return v, t, inst


def write_replica(scene: Scene, folder: Path, slab: bool = True, holes: bool = False, flip_fraction: float = 0.0) -> Path:
    """mesh_semantic.ply (triangles and, for the slab, quads; an object_id per face) + info_semantic.json."""
    from plyfile import PlyData, PlyElement

    folder.mkdir(parents=True, exist_ok=True)
    v, t, inst = damaged(scene, holes, flip_fraction)
    colors = np.tile(np.array([[180, 170, 160]], np.uint8), (len(v), 1))
    vc = scene.vertex_colors
    colors[: len(vc)] = vc
    faces = [list(map(int, tri)) for tri in t]
    object_of_face = [int(i) - 1 if i > 0 else -1 for i in inst]  # Replica's object ids start at 0
    objects = [{"id": i.instance_id - 1, "class_id": 0, "class_name": REPLICA_NAMES.get(i.category, i.category)}
               for i in scene.instances]
    if slab:  # a 10 cm concrete slab under the whole floor, as its own floor-labelled object, in quads
        lo, hi = scene.bounds
        sv, quads = _box_quads((lo[0] - 0.1, lo[1] - 0.1, lo[2] - 0.1), (hi[0] + 0.1, hi[1] + 0.1, lo[2] - 0.005))
        base = len(v)
        v = np.concatenate([v, sv])
        colors = np.concatenate([colors, np.full((8, 3), 120, np.uint8)])
        slab_id = max(o["id"] for o in objects) + 1
        faces += [[base + k for k in q] for q in quads]
        object_of_face += [slab_id] * len(quads)
        objects.append({"id": slab_id, "class_id": 0, "class_name": "floor"})
    classes = sorted({o["class_name"] for o in objects})
    class_id = {name: k + 1 for k, name in enumerate(classes)}
    for o in objects:
        o["class_id"] = class_id[o["class_name"]]
    vertex = np.array([tuple(p) + tuple(c) for p, c in zip(v.astype(np.float32), colors)],
                      dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    face = np.empty(len(faces), dtype=[("vertex_indices", "O"), ("object_id", "i4")])
    face["vertex_indices"] = [np.array(f, np.int32) for f in faces]
    face["object_id"] = object_of_face
    path = folder / "mesh_semantic.ply"
    PlyData([PlyElement.describe(vertex, "vertex"), PlyElement.describe(face, "face")]).write(str(path))
    info = {"classes": [{"id": class_id[n], "name": n} for n in classes],
            "objects": [{"id": o["id"], "class_id": o["class_id"], "class_name": o["class_name"]} for o in objects]}
    (folder / "info_semantic.json").write_text(json.dumps(info))
    return path


def write_habitat_glb(scene: Scene, folder: Path, name: str = "00800-TEST", holes: bool = False,
                      flip_fraction: float = 0.0) -> Path:
    """<name>.semantic.glb (y up, faces coloured per object by vertex colours) + <name>.semantic.txt (HM3D's format)."""
    folder.mkdir(parents=True, exist_ok=True)
    v, t, inst = damaged(scene, holes, flip_fraction)
    ids = sorted({int(i) for i in inst if i > 0})
    rng = np.random.default_rng(1)
    palette = {}
    while len(palette) < len(ids):
        c = tuple(int(x) for x in rng.integers(0, 256, 3))
        if c not in palette.values() and c != (0, 0, 0):
            palette[ids[len(palette)]] = c
    tri_v = v[t].reshape(-1, 3)  # one vertex per face corner, so each face has its object's colour
    y_up = np.stack([tri_v[:, 0], tri_v[:, 2], -tri_v[:, 1]], axis=1).astype(np.float32)  # z-up world -> glTF y up
    colors = np.array([palette.get(int(i), (0, 0, 0)) for i in inst], np.float32).repeat(3, axis=0) / 255.0
    index = np.arange(len(y_up), dtype=np.uint32)
    vb, cb, ib = y_up.tobytes(), colors.astype(np.float32).tobytes(), index.tobytes()
    gltf = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
            "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "COLOR_0": 2}, "indices": 1, "mode": 4}]}],
            "buffers": [{"byteLength": len(vb) + len(ib) + len(cb)}],
            "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": len(vb)},
                            {"buffer": 0, "byteOffset": len(vb), "byteLength": len(ib)},
                            {"buffer": 0, "byteOffset": len(vb) + len(ib), "byteLength": len(cb)}],
            "accessors": [{"bufferView": 0, "componentType": 5126, "count": len(y_up), "type": "VEC3",
                           "min": y_up.min(0).tolist(), "max": y_up.max(0).tolist()},
                          {"bufferView": 1, "componentType": 5125, "count": len(index), "type": "SCALAR"},
                          {"bufferView": 2, "componentType": 5126, "count": len(colors), "type": "VEC3"}]}
    js = json.dumps(gltf).encode()
    js += b" " * (-len(js) % 4)
    binary = vb + ib + cb
    binary += b"\0" * (-len(binary) % 4)
    path = folder / f"{name}.semantic.glb"
    with open(path, "wb") as f:
        f.write(struct.pack("<III", 0x46546C67, 2, 12 + 8 + len(js) + 8 + len(binary)))
        f.write(struct.pack("<II", len(js), 0x4E4F534A) + js)
        f.write(struct.pack("<II", len(binary), 0x004E4942) + binary)
    cat = {i.instance_id: i.category for i in scene.instances}
    lines = ["HM3D Semantic Annotations"]
    for i in ids:
        r, g, b = palette[i]
        lines.append(f'{i},{r:02X}{g:02X}{b:02X},"{cat[i]}",{0}')
    (folder / f"{name}.semantic.txt").write_text("\n".join(lines) + "\n")
    return path


def write_scannet(scene: Scene, folder: Path, scene_id: str = "scene0999_00", holes: bool = False,
                  flip_fraction: float = 0.0) -> Path:
    """<id>_vh_clean_2.ply + <id>_vh_clean_2.0.010000.segs.json + <id>.aggregation.json (segments per vertex)."""
    from plyfile import PlyData, PlyElement

    folder.mkdir(parents=True, exist_ok=True)
    v, t, inst = damaged(scene, holes, flip_fraction)
    vc = scene.vertex_colors
    # each vertex's object: that of a face using it (the procedural mesh shares no vertex between objects)
    vertex_inst = np.zeros(len(v), np.int64)
    vertex_inst[t.ravel()] = np.repeat(inst, 3)
    # segments: an object's vertices split by x into 0.5 m slabs, as ScanNet's over-segmentation splits surfaces
    seg = vertex_inst * 1000 + np.floor((v[:, 0] - v[:, 0].min()) / 0.5).astype(np.int64)
    vertex = np.array([tuple(p) + tuple(c) for p, c in zip(v.astype(np.float32), vc)],
                      dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    face = np.empty(len(t), dtype=[("vertex_indices", "O")])
    face["vertex_indices"] = [np.array(f, np.int32) for f in t]
    path = folder / f"{scene_id}_vh_clean_2.ply"
    PlyData([PlyElement.describe(vertex, "vertex"), PlyElement.describe(face, "face")], text=False).write(str(path))
    (folder / f"{scene_id}_vh_clean_2.0.010000.segs.json").write_text(
        json.dumps({"params": {"kThresh": "0.0001"}, "sceneId": scene_id, "segIndices": seg.tolist()}))
    cat = {i.instance_id: i.category for i in scene.instances}
    groups = []
    for k, i in enumerate(sorted({int(x) for x in inst if x > 0})):
        segs = sorted({int(s) for s in np.unique(seg[vertex_inst == i])})
        groups.append({"id": k, "objectId": k, "segments": segs, "label": cat[i]})
    (folder / f"{scene_id}.aggregation.json").write_text(json.dumps({"sceneId": scene_id, "segGroups": groups}))
    return path


if __name__ == "__main__":
    out = Path(sys.argv[1] if len(sys.argv) > 1 else "layouts")
    name = sys.argv[2] if len(sys.argv) > 2 else "studio"
    s = base_scene(name, 0.12)
    print(write_replica(s, out / "replica", slab=True))
    print(write_habitat_glb(s, out / "habitat"))
    print(write_replica(s, out / "holes", slab=False, holes=True, flip_fraction=0.3))
    print(write_scannet(s, out / "scannet"))
