"""Ray-casting renderer: analytic depth, instances, normals, shading, noise."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from scanfleet.datasets.renderer import DepthNoise, Renderer, default_intrinsics
from scanfleet.datasets.scenes import MeshScene, box_room, load_scene
from scanfleet.errors import InputError
from scanfleet.geometry import Intrinsics, backproject, pixel_rays, viewpoint_to_pose

INTR = default_intrinsics(160, 120)


@pytest.fixture(scope="module")
def room():
    return box_room(4.0, 3.0, texel_size=0.1)


@pytest.fixture(scope="module")
def room_renderer(room):
    return Renderer(room)


@pytest.fixture(scope="module")
def apartment_renderer():
    return Renderer(load_scene("apartment", seed=0, texel_size=0.2))


def test_default_sensor():
    intr = default_intrinsics(640, 480)
    assert np.degrees(2 * np.arctan(intr.width / 2 / intr.fx)) == pytest.approx(90.0)
    assert np.degrees(2 * np.arctan(intr.height / 2 / intr.fy)) == pytest.approx(60.0)


def test_camera_facing_wall_gives_its_distance_everywhere(room, room_renderer):
    # camera 1.5 m from the y = 0 wall, looking at it: the 90 x 60 degree view sees only that wall
    view = room_renderer.render(viewpoint_to_pose(2.0, 1.5, 1.0, -np.pi / 2, 0.0), INTR)
    assert view.depth.shape == (120, 160) and view.depth.dtype == np.float32
    np.testing.assert_allclose(view.depth, 1.5, atol=1e-4)
    wall = room.instances[0]
    assert wall.category == "wall"
    assert (view.instance == wall.instance_id).all() and view.instance.dtype == np.int32
    np.testing.assert_allclose(view.normals, np.broadcast_to([0.0, 1.0, 0.0], view.normals.shape), atol=1e-6)
    # back-projecting the depth lands on the wall plane y = 0
    pts, _ = backproject(view.depth, INTR, view.pose_c2w)
    np.testing.assert_allclose(pts[:, 1], 0.0, atol=1e-4)
    assert view.rgb.shape == (120, 160, 3) and view.rgb.dtype == np.uint8
    assert view.rgb.reshape(-1, 3).std(axis=0).max() > 2.0  # textured, not flat


def test_floor_depth_is_analytic(room, room_renderer):
    pose = viewpoint_to_pose(2.0, 1.5, 1.0, 0.3, -0.6)
    view = room_renderer.render(pose, INTR)
    floor = next(i.instance_id for i in room.instances if i.category == "floor")
    mask = view.instance == floor
    assert mask.mean() > 0.2
    d_world = pixel_rays(INTR) @ pose[:3, :3].T  # unit camera z, so t = z-depth
    expected = -1.0 / d_world[..., 2]  # the floor z = 0 is 1.0 m below the camera
    np.testing.assert_allclose(view.depth[mask], expected[mask], atol=1e-4)
    np.testing.assert_allclose(view.normals[mask], np.broadcast_to([0, 0, 1.0], (mask.sum(), 3)), atol=1e-6)


def test_range_limits(room_renderer):
    pose = viewpoint_to_pose(0.5, 1.5, 1.0, 0.0, 0.0)  # looking along +x at the wall 3.5 m away
    view = room_renderer.render(pose, INTR)
    assert view.depth.max() == pytest.approx(3.5, abs=1e-4) and view.depth.min() >= 0.1
    near = room_renderer.render(pose, INTR, max_range=3.0, min_range=1.0)
    far = view.depth > 3.0
    assert far.mean() > 0.3
    assert (near.depth[far] == 0).all() and (near.instance > 0).all()  # out of range: no depth, still seen
    assert (near.depth[view.depth < 1.0] == 0).all()
    keep = (view.depth >= 1.0) & (view.depth <= 3.0)
    np.testing.assert_array_equal(near.depth[keep], view.depth[keep])
    outside = room_renderer.render(viewpoint_to_pose(-1.0, 1.5, 1.0, np.pi, 0.0), INTR)
    assert (outside.depth == 0).all() and (outside.instance == 0).all() and (outside.rgb == 0).all()
    assert (outside.normals == 0).all()
    with pytest.raises(InputError):
        room_renderer.render(pose, INTR, min_range=2.0, max_range=1.0)
    with pytest.raises(InputError):
        room_renderer.render(np.full((4, 4), np.nan), INTR)


def test_instance_ids_match_hit_objects(apartment_renderer):
    scene = apartment_renderer.scene
    table = scene.instances_table()
    ids = table.column("instance_id").to_numpy()
    lo = np.stack([table.column(f"bbox_min_{a}").to_numpy() for a in "xyz"], axis=1)
    hi = np.stack([table.column(f"bbox_max_{a}").to_numpy() for a in "xyz"], axis=1)
    seen = set()
    for x, y, yaw in scene.start_poses(3):
        view = apartment_renderer.render(viewpoint_to_pose(x, y, 1.0, yaw, -0.2), INTR, max_range=100.0)
        pts, flat = backproject(view.depth, INTR, view.pose_c2w)
        inst = view.instance.reshape(-1)[flat]
        assert (inst > 0).all()
        row = np.searchsorted(ids, inst)
        inside = ((pts >= lo[row] - 0.01) & (pts <= hi[row] + 0.01)).all(axis=1)
        assert inside.all()
        seen |= set(inst.tolist())
    assert len(seen) > 15


def test_normals_face_the_camera(apartment_renderer):
    scene = apartment_renderer.scene
    for x, y, yaw in scene.start_poses(3):
        pose = viewpoint_to_pose(x, y, 1.0, yaw, -0.3)
        view = apartment_renderer.render(pose, INTR)
        dirs = pixel_rays(INTR) @ pose[:3, :3].T
        hit = view.instance > 0
        assert ((view.normals * dirs).sum(axis=-1)[hit] < 0).all()
        np.testing.assert_allclose(np.linalg.norm(view.normals[hit], axis=-1), 1.0, atol=1e-5)


def test_two_sided_flips_back_faces(tmp_path, room):
    # a mesh whose triangles all face away from the inside: two-sided rendering flips the normals
    path = room.export_mesh(tmp_path / "room.ply")
    mesh = MeshScene.from_file(path)
    mesh.triangles = np.ascontiguousarray(mesh.triangles[:, ::-1])
    mesh.__dict__.pop("face_normals", None)
    pose = viewpoint_to_pose(2.0, 1.5, 1.0, -np.pi / 2, 0.0)
    view = Renderer(mesh).render(pose, INTR)
    np.testing.assert_allclose(view.normals[..., 1], 1.0, atol=1e-6)
    np.testing.assert_allclose(view.depth, 1.5, atol=1e-4)
    ref = Renderer(room).render(pose, INTR)
    assert np.abs(view.rgb.astype(int) - ref.rgb.astype(int)).mean() < 12


def test_deterministic_and_batched(apartment_renderer):
    scene = apartment_renderer.scene
    poses = np.stack([viewpoint_to_pose(x, y, 1.0, yaw, 0.0) for x, y, yaw in scene.start_poses(2)])
    batch = apartment_renderer.render_batch(poses, INTR)
    again = Renderer(scene)
    for pose, view in zip(poses, batch):
        single = again.render(pose, INTR)
        for field in ("rgb", "depth", "normals", "instance"):
            np.testing.assert_array_equal(getattr(view, field), getattr(single, field))
    assert not np.array_equal(batch[0].rgb, batch[1].rgb)


def test_shading_is_lambertian_per_face(room, room_renderer):
    # the same albedo lit from the fixed lights: walls facing different ways differ in brightness
    views = [room_renderer.render(viewpoint_to_pose(2.0, 1.5, 1.0, yaw, 0.0), INTR) for yaw in (-np.pi / 2, np.pi / 2)]
    means = [v.rgb.astype(float).mean() for v in views]
    assert abs(means[0] - means[1]) > 2.0
    face = room_renderer.cast(room_renderer.rays(views[0].pose_c2w[None], INTR))["primitive_ids"]
    albedo = room.face_albedo[face[0]].astype(float)
    ratio = views[0].rgb.astype(float).sum(-1) / np.maximum(albedo.sum(-1), 1)
    assert ratio.std() < 0.01  # one shade for the whole (flat) wall


def test_depth_noise_is_seeded_and_kinect_like(room_renderer):
    pose = viewpoint_to_pose(2.0, 1.5, 1.0, -np.pi / 2, 0.0)
    intr = default_intrinsics(320, 240)
    a = room_renderer.render(pose, intr, noise=True, noise_seed=1)
    b = room_renderer.render(pose, intr, noise=True, noise_seed=1)
    c = room_renderer.render(pose, intr, noise=True, noise_seed=2)
    np.testing.assert_array_equal(a.depth, b.depth)
    assert not np.array_equal(a.depth, c.depth)
    np.testing.assert_array_equal(a.rgb, c.rgb)  # noise touches depth only
    valid = a.depth[a.depth > 0]
    np.testing.assert_allclose(valid * 1000, np.round(valid * 1000), atol=1e-3)  # 1 mm steps
    sigma = DepthNoise().sigma(1.5)
    assert valid.std() == pytest.approx(sigma, rel=0.25)
    assert abs(valid.mean() - 1.5) < 3e-4
    # the same pose without a seed is still reproducible
    d1 = room_renderer.render(pose, intr, noise=True).depth
    np.testing.assert_array_equal(d1, room_renderer.render(pose, intr, noise=True).depth)


def test_depth_noise_drops_edges():
    depth = np.full((40, 40), 2.0, dtype=np.float32)
    depth[:, 20:] = 3.0  # a step
    noisy = DepthNoise(seed=0, edge_dropout=1.0).apply(depth, np.random.default_rng(0), 0.1, 5.0)
    assert (noisy[:, 19:21] == 0).all()
    assert (noisy[:, :18] > 0).all() and (noisy[:, 22:] > 0).all()


def test_bench_renderer_runs():
    path = Path(__file__).resolve().parents[2] / "bench" / "bench_renderer.py"
    spec = importlib.util.spec_from_file_location("bench_renderer", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    result = bench.bench_renderer("tiny", width=64, height=48, n_views=2, repeats=1)
    assert result["ours_rays_per_s"] > 0 and result["bare_rays_per_s"] > 0 and result["ratio"] > 0


def test_custom_intrinsics_principal_point(room_renderer):
    intr = Intrinsics(100, 80, 60.0, 60.0, 40.0, 30.0)  # off-centre principal point
    view = room_renderer.render(viewpoint_to_pose(2.0, 1.0, 1.0, -np.pi / 2, 0.0), intr)
    np.testing.assert_allclose(view.depth, 1.0, atol=1e-4)
    pts, _ = backproject(view.depth, intr, view.pose_c2w)
    np.testing.assert_allclose(pts[:, 1], 0.0, atol=1e-4)


def test_building_is_closed_after_hidden_faces_are_dropped(apartment_renderer):
    # rays from free space in every direction always hit a surface, and almost always its front
    scene = apartment_renderer.scene
    origin, shape = scene.grid_for(0.1)
    cells = np.argwhere(scene.free_space_mask(origin, 0.1, shape))
    rng = np.random.default_rng(0)
    pts = origin + (cells[rng.integers(len(cells), size=4000)] + 0.5) * 0.1
    pts = np.repeat(pts, 25, axis=0)
    dirs = rng.normal(size=pts.shape)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    hit = apartment_renderer.cast(np.concatenate([pts, dirs], axis=1))
    assert np.isfinite(hit["t_hit"]).all()
    assert ((hit["primitive_normals"] * dirs).sum(axis=1) > 0).mean() < 0.005
