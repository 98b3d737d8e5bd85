"""Scene import: Replica, Habitat (y-up GLB) and ScanNet layouts, the ScanNet200 class mapping, the floor and the
flood-filled free space on meshes with a slab, holes and flipped faces, and `scanfleet scenes check`."""

from __future__ import annotations

import sys
import zlib
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from scene_layouts import base_scene, write_habitat_glb, write_replica, write_scannet  # noqa: E402

from scanfleet.datasets.scenes import MeshScene, scannet200_labels  # noqa: E402
from scanfleet.datasets.scenes.class_map import SYNONYMS, map_class_names, normalize_name  # noqa: E402
from scanfleet.errors import InputError  # noqa: E402


def fake_encoder(texts):
    """Unit vectors from a hash of the text; 'lounge seat' sits next to 'couch' (a stand-in for the sentence encoder)."""
    out = []
    for text in texts:
        key = "couch" if text == "lounge seat" else text
        v = np.random.default_rng(zlib.crc32(key.encode())).normal(size=32)
        if text == "lounge seat":
            v = v + 0.2 * np.random.default_rng(1).normal(size=32)
        out.append(v / np.linalg.norm(v))
    return np.array(out, np.float32)


@pytest.fixture(scope="module")
def tiny():
    return base_scene("tiny", 0.25)


@pytest.fixture(scope="module")
def intact_free_floor(tiny, tmp_path_factory):
    """Free floor map of the undamaged mesh (exported without labels), the reference for the damaged ones."""
    path = tiny.export_mesh(tmp_path_factory.mktemp("intact") / "tiny.ply")
    return MeshScene.from_file(path).free_floor()


def category_per_face(scene) -> np.ndarray:
    lookup = {i.instance_id: i.category for i in scene.instances}
    return np.array([lookup.get(int(i), "") for i in scene.face_instance], dtype=object)


# -- class names ----------------------------------------------------------------------------------

def test_class_mapping_rules():
    labels = scannet200_labels()
    assert not sorted(v for v in SYNONYMS.values() if v not in labels)  # every synonym lands on a ScanNet200 label
    m = map_class_names(["chair", "Chairs", "tv-stand", "sofa", "tv-screen", "indoor-plant", "lounge seat", "xyzzy gadget"],
                        threshold=0.75, encode=fake_encoder)
    assert (m["chair"].how, m["Chairs"].category, m["tv-stand"].category) == ("exact", "chair", "tv stand")
    assert (m["sofa"].category, m["sofa"].how, m["tv-screen"].category, m["indoor-plant"].category) == \
        ("couch", "synonym", "tv", "potted plant")
    assert (m["lounge seat"].category, m["lounge seat"].how) == ("couch", "similar") and m["lounge seat"].score >= 0.75
    gadget = m["xyzzy gadget"]
    assert (gadget.how, gadget.category, gadget.class_id) == ("unmapped", "xyzzy gadget", -1)  # kept as text
    assert normalize_name(" Wall_Cabinet ") == "wall cabinet"
    # without an encoder (a source alone; a run passes the vocabulary's) such names stay text, none is dropped
    alone = map_class_names(["sofa", "lounge seat"])
    assert (alone["sofa"].how, alone["lounge seat"].how, alone["lounge seat"].category) == ("synonym", "unmapped", "lounge seat")


# -- layouts --------------------------------------------------------------------------------------

def test_replica_layout_with_a_floor_slab(tiny, intact_free_floor, tmp_path):
    path = write_replica(tiny, tmp_path / "replica", slab=True)
    scene = MeshScene.from_file(path)
    assert scene.layout == "replica" and scene.up_axis == "z"
    # the slab's underside is 10 cm below the floor; the floor is found on top of the slab, not at the lowest vertex
    assert scene.bounds[0, 2] == pytest.approx(-0.1, abs=1e-6)
    assert abs(scene.floor_z) < 0.01 and scene.floor.source == "labels"
    # every object with its class (sofa -> couch etc.), plus the slab as one more floor object
    assert len(scene.instances) == len(tiny.instances) + 1
    n_tiny = len(tiny.triangles)
    np.testing.assert_array_equal(category_per_face(scene)[:n_tiny], category_per_face(tiny))
    assert {m.how for m in scene.class_matches.values()} <= {"exact", "synonym"}
    # free floor as on the undamaged mesh, and the robots have somewhere to start
    walk, _ = scene.free_floor()
    ref, _ = intact_free_floor
    assert walk.sum() == pytest.approx(ref.sum(), rel=0.02)  # the slab's bigger bounds shift the grid: compare areas
    starts = scene.start_poses(2)
    assert starts.shape == (2, 3)
    assert scene.instances_table().column("name").to_pylist()[-1] == "floor"


def test_plain_mesh_floor_from_geometry_with_slab_and_flipped_faces(tiny, tmp_path):
    """No labels at all: the floor is the lowest horizontal surface with open space above, whatever the winding."""
    import open3d as o3d

    lo, hi = tiny.bounds
    slab = o3d.geometry.TriangleMesh.create_box(hi[0] - lo[0] + 0.2, hi[1] - lo[1] + 0.2, 0.1)
    slab.translate((lo[0] - 0.1, lo[1] - 0.1, -0.1))
    v = np.concatenate([tiny.vertices, np.asarray(slab.vertices)])
    t = np.concatenate([tiny.triangles, np.asarray(slab.triangles) + len(tiny.vertices)])
    rng = np.random.default_rng(0)
    flip = rng.random(len(t)) < 0.5
    t[flip] = t[flip][:, [0, 2, 1]]
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v.astype(float)), o3d.utility.Vector3iVector(t))
    o3d.io.write_triangle_mesh(str(tmp_path / "plain.ply"), mesh)
    scene = MeshScene.from_file(tmp_path / "plain.ply")
    assert scene.instances == [] and scene.floor.source == "geometry"
    assert abs(scene.floor_z) < 0.01
    walk, _ = scene.traversable_map(0.05)
    assert walk.sum() * 0.0025 > 4.0


def test_habitat_glb_is_y_up(tiny, tmp_path):
    path = write_habitat_glb(tiny, tmp_path / "hm3d", name="00800-TEST")
    scene = MeshScene.from_file(path)  # auto: glTF is y up
    assert (scene.layout, scene.up_axis, scene.name) == ("habitat", "y", "00800-TEST")
    np.testing.assert_allclose(scene.vertices[scene.triangles], tiny.vertices[tiny.triangles], atol=1e-5)
    np.testing.assert_array_equal(category_per_face(scene), category_per_face(tiny))
    assert abs(scene.floor_z) < 0.01
    # read as z up it lies on its side: its height is the room's depth and no floor-labelled face is horizontal
    sideways = MeshScene.from_file(path, up_axis="z")
    assert sideways.bounds[1, 2] - sideways.bounds[0, 2] == pytest.approx(tiny.bounds[1, 1] - tiny.bounds[0, 1], abs=1e-4)
    assert sideways.floor.source == "geometry"


def test_scannet_layout(tiny, tmp_path):
    path = write_scannet(tiny, tmp_path / "scans", scene_id="scene0999_00")
    scene = MeshScene.from_file(path)
    assert (scene.layout, scene.name) == ("scannet", "scene0999_00")
    np.testing.assert_array_equal(category_per_face(scene), category_per_face(tiny))
    assert len(scene.instances) == len(tiny.instances)
    (tmp_path / "scans" / "scene0999_00.aggregation.json").unlink()
    with pytest.raises(InputError, match="aggregation"):
        MeshScene.from_file(path)


def test_holes_and_flipped_faces_keep_the_free_space(tiny, intact_free_floor, tmp_path):
    path = write_replica(tiny, tmp_path / "holes", slab=False, holes=True, flip_fraction=0.3)
    scene = MeshScene.from_file(path)
    walk, origin = scene.free_floor()
    ref, _ = intact_free_floor
    assert walk.shape == ref.shape
    assert ref[walk].mean() > 0.95 and walk[ref].mean() > 0.98  # nothing lost; the few cells gained are behind the wall hole
    # the flood does not leak out of the building through the hole in the wall
    lo, hi = tiny.bounds
    xy = origin + (np.argwhere(walk) + 0.5) * 0.05
    assert (xy[:, 0] > lo[0]).all() and (xy[:, 1] > lo[1]).all() and (xy[:, 0] < hi[0]).all() and (xy[:, 1] < hi[1]).all()
    # free space in the camera band agrees with the procedural scene's solids
    origin3, shape = tiny.grid_for(0.1)
    band = slice(8, 12)
    mine = scene.free_space_mask(origin3, 0.1, shape)[:, :, band]
    truth = tiny.free_space_mask(origin3, 0.1, shape)[:, :, band]
    assert (mine == truth).mean() > 0.93


def test_scale_axis_and_layout_errors(tiny, tmp_path):
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(tiny.vertices.astype(float) * 1000.0),
                                     o3d.utility.Vector3iVector(tiny.triangles))
    o3d.io.write_triangle_mesh(str(tmp_path / "mm.ply"), mesh)
    scene = MeshScene.from_file(tmp_path / "mm.ply", scale=0.001)
    np.testing.assert_allclose(scene.vertices, tiny.vertices, atol=1e-4)
    with pytest.raises(InputError, match="up_axis"):
        MeshScene.from_file(tmp_path / "mm.ply", up_axis="x")
    with pytest.raises(InputError, match="scale"):
        MeshScene.from_file(tmp_path / "mm.ply", scale=0.0)
    with pytest.raises(InputError, match="replica layout"):
        MeshScene.from_file(tmp_path / "mm.ply", layout="replica")


def test_side_file_names_are_mapped_or_kept(tiny, tmp_path):
    path = tiny.export_mesh(tmp_path / "room.ply")
    (tmp_path / "labels.csv").write_text("face_index,instance_id,category\n0,1,sofa\n1,2,xyzzy gadget\n2,2,xyzzy gadget\n")
    scene = MeshScene.from_file(path, labels=tmp_path / "labels.csv", encode=fake_encoder)
    assert [(i.instance_id, i.category, i.class_id, i.name) for i in scene.instances] == \
        [(1, "couch", scannet200_labels()["couch"], "sofa"), (2, "xyzzy gadget", -1, "xyzzy gadget")]
    # the simulated detector is given only the instances its vocabulary knows
    from scanfleet.stages.proposals import categories_from_instances_table

    assert categories_from_instances_table(scene.instances_table()) == {1: "couch"}


def test_scenes_check_cli(tiny, tmp_path):
    from typer.testing import CliRunner

    from scanfleet.cli import app

    path = write_replica(tiny, tmp_path / "replica", slab=True)
    picture = tmp_path / "check.png"
    result = CliRunner().invoke(app, ["scenes", "check", str(path), "--picture", str(picture)])
    assert result.exit_code == 0, result.output
    text = result.output
    assert "floor        z = -0.005 m" in text or "floor        z = 0.000 m" in text
    assert "rooms        2" in text and "reachable" in text and "replica layout" in text
    assert "  2  nightstand" in text or "nightstand" in text
    assert picture.is_file() and picture.stat().st_size > 10_000
    bad = CliRunner().invoke(app, ["scenes", "check", str(path), "--up-axis", "x"])
    assert bad.exit_code == 2 and "--up-axis" in bad.output
