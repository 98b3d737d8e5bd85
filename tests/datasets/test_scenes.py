"""Procedural scenes, mesh scenes and their helpers."""

from __future__ import annotations

import filecmp
import json
import struct
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from scanfleet.datasets.scenes import (
    SCENE_SPECS,
    MeshScene,
    Scene,
    box_room,
    label_sidecar,
    labels_path,
    list_scenes,
    load_scene,
    scannet200_labels,
)
from scanfleet.errors import InputError, ScanfleetError

COARSE = 0.25  # texel size (m) for tests that do not look at texture: a few thousand faces


@pytest.fixture(scope="module")
def studio() -> Scene:
    return load_scene("studio", seed=0, texel_size=0.08)


@pytest.mark.parametrize("name,area", [("studio", 40.0), ("apartment", 100.0), ("house", 180.0)])
def test_named_scene_size_instances_and_labels(name, area):
    scene = load_scene(name, seed=0, texel_size=COARSE)
    assert abs(scene.floor_area - area) <= 0.15 * area
    assert len(scene.rooms) == len(SCENE_SPECS[name].rooms)
    labels = scannet200_labels()
    table = scene.instances_table()
    categories = set(table.column("category").to_pylist())
    assert categories <= set(labels)
    assert len(categories - {"wall", "floor", "ceiling"}) >= 10
    assert table.num_rows >= 3 * len(scene.rooms) + 20
    for cat, cid in zip(table.column("category").to_pylist(), table.column("class_id").to_pylist()):
        assert labels[cat] == cid
    lo, hi = scene.bounds
    assert hi[2] == pytest.approx(2.6, abs=1e-5) and lo[2] == pytest.approx(0.0, abs=1e-6)


def test_list_scenes_and_unknown_name():
    assert {"studio", "apartment", "house"} <= set(list_scenes())
    with pytest.raises(ScanfleetError) as err:
        load_scene("castle")
    for name in ("studio", "apartment", "house"):
        assert name in str(err.value)


def test_deterministic_under_seed():
    a = load_scene("studio", seed=3, texel_size=0.1)
    b = load_scene("studio", seed=3, texel_size=0.1)
    c = load_scene("studio", seed=4, texel_size=0.1)
    for field in ("vertices", "triangles", "face_instance", "face_material", "face_albedo"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    assert a.instances == b.instances
    assert a.instances_table().equals(b.instances_table())
    assert a.n_faces != c.n_faces or not np.array_equal(a.vertices, c.vertices)


def test_face_arrays_and_instances_table(studio):
    F = studio.n_faces
    assert studio.vertices.dtype == np.float32 and studio.vertices.shape[1] == 3
    assert studio.triangles.dtype == np.int32 and studio.triangles.shape == (F, 3)
    assert studio.face_instance.dtype == np.int32 and studio.face_instance.shape == (F,)
    assert studio.face_material.shape == (F,)
    assert studio.face_instance.min() >= 1  # every procedural face belongs to an instance
    table = studio.instances_table()
    assert table.schema.field("instance_id").type == pa.int32()
    ids = table.column("instance_id").to_numpy()
    assert len(np.unique(ids)) == len(ids) and ids.min() >= 1
    assert set(np.unique(studio.face_instance)) == set(ids)
    assert table.column("n_faces").to_numpy().sum() == F
    lo, hi = studio.bounds
    for k, axis in enumerate("xyz"):
        assert (table.column(f"bbox_min_{axis}").to_numpy() >= lo[k] - 1e-5).all()
        assert (table.column(f"bbox_max_{axis}").to_numpy() <= hi[k] + 1e-5).all()
    # a bbox really bounds its faces
    inst = int(ids[len(ids) // 2])
    row = ids.tolist().index(inst)
    pts = studio.vertices[studio.triangles[studio.face_instance == inst]].reshape(-1, 3)
    assert pts.min(axis=0) == pytest.approx([table.column(f"bbox_min_{a}")[row].as_py() for a in "xyz"], abs=1e-5)


def test_texture_varies_and_is_deterministic(studio):
    albedo = studio.face_albedo
    for category in ("wall", "floor", "couch", "bed"):
        ids = [i.instance_id for i in studio.instances if i.category == category]
        assert ids, category
        colours = albedo[np.isin(studio.face_instance, ids)].astype(float)
        assert colours.std(axis=0).max() > 3.0, category
        assert len(np.unique(colours, axis=0)) > 20, category
    pts, faces = studio.sample_surface_points(500, seed=1, return_faces=True)
    np.testing.assert_array_equal(studio.color_at(pts, faces), studio.color_at(pts, faces))
    # the texture is sampled per texel: a face's albedo is the texture anywhere on it
    np.testing.assert_array_equal(studio.color_at(pts, faces), albedo[faces])
    assert studio.color_at(pts, faces).dtype == np.uint8


def test_rooms_doorways_and_reachability(studio):
    walk, origin = studio.traversable_map(0.05)
    from scipy.ndimage import label

    lab, _ = label(walk)
    main = np.argmax(np.bincount(lab.ravel())[1:]) + 1
    for room in studio.rooms:
        x0, y0, x1, y1 = room.interior
        i0, i1 = int((x0 - origin[0]) / 0.05), int((x1 - origin[0]) / 0.05)
        j0, j1 = int((y0 - origin[1]) / 0.05), int((y1 - origin[1]) / 0.05)
        assert (lab[i0:i1, j0:j1] == main).sum() * 0.0025 > 0.25 * room.area, room.kind
    assert len(studio.doorways) == len(studio.rooms) - 1
    for door in studio.doorways:
        x0, y0, x1, y1 = door.rect
        assert max(x1 - x0, y1 - y0) == pytest.approx(0.9)


def test_free_space_mask(studio):
    voxel = 0.1
    origin, shape = studio.grid_for(voxel, margin=0.3)
    free = studio.free_space_mask(origin, voxel, shape)
    assert free.shape == shape and free.dtype == bool
    centres = [origin + (np.arange(n) + 0.5) * voxel for n, origin in zip(shape, origin)]
    xs, ys, zs = centres
    assert not free[xs < 0].any() and not free[:, :, zs > 2.6].any()  # outside the building
    # inside the bed's mattress is not free; 2.2 m above a room centre is
    bed = next(i for i in studio.instances if i.category == "bed")
    row = studio.instances_table().column("instance_id").to_pylist().index(bed.instance_id)
    t = studio.instances_table()
    lo = np.array([t.column(f"bbox_min_{a}")[row].as_py() for a in "xyz"])
    hi = np.array([t.column(f"bbox_max_{a}")[row].as_py() for a in "xyz"])
    probe = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, 0.15])
    idx = tuple(np.floor((probe - origin) / voxel).astype(int))
    assert not free[idx]
    c = studio.rooms[0].center
    idx = tuple(np.floor((np.array([c[0], c[1], 2.2]) - origin) / voxel).astype(int))
    assert free[idx]
    assert 0.3 < free.mean() < 0.9


def test_start_poses_are_spread_and_free(studio):
    poses = studio.start_poses(4)
    assert poses.shape == (4, 3)
    walk, origin = studio.traversable_map(0.05)
    for x, y, yaw in poses:
        assert walk[int((x - origin[0]) / 0.05), int((y - origin[1]) / 0.05)]
        assert -np.pi <= yaw <= np.pi
    d = np.linalg.norm(poses[:, None, :2] - poses[None, :, :2], axis=2)
    assert d[np.triu_indices(4, 1)].min() > 1.0
    np.testing.assert_array_equal(poses, studio.start_poses(4))


def test_start_poses_together_stand_side_by_side_on_free_floor(studio):
    """'together': a fleet leaving one base, each robot at least TOGETHER_SPACING from the others and near the first."""
    from scanfleet.datasets.scenes.scene import TOGETHER_SPACING

    spread, together = studio.start_poses(4), studio.start_poses(4, layout="together")
    np.testing.assert_array_equal(together[0], spread[0])  # both start from the widest open spot
    walk, origin = studio.traversable_map(0.05)
    for x, y, _ in together:
        assert walk[int((x - origin[0]) / 0.05), int((y - origin[1]) / 0.05)]
    d = np.linalg.norm(together[:, None, :2] - together[None, :, :2], axis=2)
    assert d[np.triu_indices(4, 1)].min() >= TOGETHER_SPACING - 1e-9
    assert d[0].max() <= 2.5  # next to the first robot, not across the scene
    spread_d = np.linalg.norm(spread[:, None, :2] - spread[None, :, :2], axis=2)
    assert d.max() < spread_d.max()
    with pytest.raises(InputError, match="start layout"):
        studio.start_poses(2, layout="circle")
    with pytest.raises(ScanfleetError, match="start spots"):
        box_room(2.0, 2.0).start_poses(12, layout="together")


def test_sample_surface_points_uniform_by_area(studio):
    pts, faces = studio.sample_surface_points(20000, seed=0, return_faces=True)
    assert pts.shape == (20000, 3)
    floor_ids = [i.instance_id for i in studio.instances if i.category == "floor"]
    on_floor = np.isin(studio.face_instance[faces], floor_ids).mean()
    expected = studio.face_areas[np.isin(studio.face_instance, floor_ids)].sum() / studio.face_areas.sum()
    assert on_floor == pytest.approx(expected, abs=0.015)
    np.testing.assert_array_equal(pts, studio.sample_surface_points(20000, seed=0))


def test_labels_table_shipped_with_package():
    packaged = Path(__file__).resolve().parents[2] / "scanfleet" / "data" / "scannet200_labels.tsv"
    assert packaged.is_file()
    assert filecmp.cmp(packaged, labels_path(), shallow=False)
    assert scannet200_labels()["chair"] == 2


def test_box_room():
    room = box_room(4.0, 3.0, texel_size=0.2)
    assert [i.category for i in room.instances] == ["wall"] * 4 + ["floor", "ceiling"]
    assert room.floor_area == pytest.approx(12.0)
    assert room.face_areas.sum() == pytest.approx(2 * 12.0 + 2.6 * 14.0)


# -- mesh scenes --------------------------------------------------------------------------------

def test_mesh_round_trip(tmp_path, studio):
    path = studio.export_mesh(tmp_path / "studio.ply", labels=True)
    assert label_sidecar(path).is_file()
    loaded = load_scene(path)
    assert isinstance(loaded, MeshScene)
    np.testing.assert_allclose(loaded.vertices, studio.vertices, atol=1e-6)
    np.testing.assert_array_equal(loaded.triangles, studio.triangles)
    np.testing.assert_array_equal(loaded.face_instance, studio.face_instance)
    assert loaded.instances_table().select(["instance_id", "category", "class_id", "n_faces"]).equals(
        studio.instances_table().select(["instance_id", "category", "class_id", "n_faces"]))
    floor_ids = [i.instance_id for i in studio.instances if i.category == "floor"]
    assert loaded.floor_area == pytest.approx(studio.face_areas[np.isin(studio.face_instance, floor_ids)].sum())
    # per-vertex colours survive (the face colour is the mean of its vertices)
    err = np.abs(loaded.face_albedo.astype(int) - studio.face_albedo.astype(int)).mean()
    assert err < 12
    assert loaded.start_poses(2).shape == (2, 3)
    # a CSV side file with class ids instead of categories
    t = pa.table({"face_index": [0, 1, 2], "instance_id": [7, 7, 9], "class_id": [2, 2, 4]})
    import pyarrow.csv as pacsv

    pacsv.write_csv(t, tmp_path / "labels.csv")
    other = MeshScene.from_file(path, labels=tmp_path / "labels.csv")
    assert [(i.instance_id, i.category) for i in other.instances] == [(7, "chair"), (9, "table")]
    assert (other.face_instance[3:] == 0).all()


def test_mesh_free_space_matches_procedural(tmp_path):
    room = box_room(3.0, 2.5, texel_size=0.5)
    mesh = MeshScene.from_file(room.export_mesh(tmp_path / "room.ply"))
    origin, shape = room.grid_for(0.25, margin=0.25)
    np.testing.assert_array_equal(mesh.free_space_mask(origin, 0.25, shape), room.free_space_mask(origin, 0.25, shape))


def test_mesh_errors(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        load_scene(tmp_path / "missing.ply")
    empty = tmp_path / "empty.ply"
    empty.write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\n"
                     "element face 0\nproperty list uchar int vertex_indices\nend_header\n")
    with pytest.raises(InputError, match="no triangles"):
        load_scene(empty)
    room = box_room(2.0, 2.0, texel_size=1.0)
    path = room.export_mesh(tmp_path / "room.ply")
    bad = tmp_path / "bad.csv"
    bad.write_text("face,inst\n0,1\n")
    with pytest.raises(InputError, match="face_index"):
        MeshScene.from_file(path, labels=bad)
    # a category outside ScanNet200 is kept as open-vocabulary text (tests/datasets/test_scene_import.py)
    bad.write_text("face_index,instance_id,class_id\n0,1,9999\n")
    with pytest.raises(InputError, match="ScanNet200"):
        MeshScene.from_file(path, labels=bad)
    bad.write_text(f"face_index,instance_id,category\n{room.n_faces},1,chair\n")
    with pytest.raises(InputError, match="face_index must lie"):
        MeshScene.from_file(path, labels=bad)
    bad.write_text("face_index,instance_id,category\n0,1,chair\n1,1,table\n")
    with pytest.raises(InputError, match="two categories"):
        MeshScene.from_file(path, labels=bad)
    (tmp_path / "mesh.xyz").write_text("0 0 0\n")
    with pytest.raises(InputError, match="unsupported"):
        MeshScene.from_file(tmp_path / "mesh.xyz")


def _write_glb(path: Path, vertices, triangles) -> None:
    """A minimal binary glTF 2.0 file with one triangle mesh (Open3D 0.20's own GLB writer emits unreadable files)."""
    v, t = np.asarray(vertices, np.float32), np.asarray(triangles, np.uint32)
    vb, tb = v.tobytes(), t.tobytes()
    gltf = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
            "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1, "mode": 4}]}],
            "buffers": [{"byteLength": len(vb) + len(tb)}],
            "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": len(vb), "target": 34962},
                            {"buffer": 0, "byteOffset": len(vb), "byteLength": len(tb), "target": 34963}],
            "accessors": [{"bufferView": 0, "componentType": 5126, "count": len(v), "type": "VEC3",
                           "min": v.min(0).tolist(), "max": v.max(0).tolist()},
                          {"bufferView": 1, "componentType": 5125, "count": t.size, "type": "SCALAR"}]}
    js = json.dumps(gltf).encode()
    js += b" " * (-len(js) % 4)
    binary = vb + tb + b"\0" * (-(len(vb) + len(tb)) % 4)
    with open(path, "wb") as f:
        f.write(struct.pack("<III", 0x46546C67, 2, 12 + 8 + len(js) + 8 + len(binary)))
        f.write(struct.pack("<II", len(js), 0x4E4F534A) + js)
        f.write(struct.pack("<II", len(binary), 0x004E4942) + binary)


def test_glb_and_obj_meshes(tmp_path):
    import open3d as o3d

    room = box_room(3.0, 2.0, texel_size=1.0)
    # glTF is y up: the file holds (x, z, -y), and the reader turns it back to z up
    _write_glb(tmp_path / "room.glb", room.vertices[:, [0, 2, 1]] * np.array([1.0, 1.0, -1.0], np.float32), room.triangles)
    room.export_face_labels(tmp_path / "room.labels.parquet")  # picked up as the side file
    glb = load_scene(tmp_path / "room.glb")
    # same faces in the same order (the reader may renumber vertices)
    np.testing.assert_array_equal(glb.vertices[glb.triangles], room.vertices[room.triangles])
    np.testing.assert_array_equal(glb.face_instance, room.face_instance)
    assert glb.face_colors is None and glb.face_albedo.shape == (room.n_faces, 3)  # a plaster pattern stands in
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(room.vertices.astype(float)),
                                     o3d.utility.Vector3iVector(room.triangles))
    o3d.io.write_triangle_mesh(str(tmp_path / "plain.obj"), mesh)
    obj = load_scene(tmp_path / "plain.obj")
    assert obj.n_faces == room.n_faces and obj.instances == []  # no side file: no instances
    assert (obj.face_instance == 0).all()
    np.testing.assert_allclose(obj.face_areas.sum(), room.face_areas.sum(), rtol=1e-6)
