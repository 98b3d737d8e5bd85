import numpy as np

from scanfleet import geometry as g


def test_viewpoint_pose_round_trip_and_axes():
    pose = g.viewpoint_to_pose(1, 2, 1.0, 0.3, -0.2)
    assert np.allclose(g.pose_to_viewpoint(pose), [1, 2, 1.0, 0.3, -0.2])
    forward = g.viewpoint_to_pose(0, 0, 0, 0, 0)[:3, 2]
    down = g.viewpoint_to_pose(0, 0, 0, 0, 0)[:3, 1]
    assert np.allclose(forward, [1, 0, 0]) and np.allclose(down, [0, 0, -1])
    assert np.isclose(np.linalg.det(pose[:3, :3]), 1.0)


def test_quaternion_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        q = q if q[0] >= 0 else -q
        assert np.allclose(g.matrix_to_quat(g.quat_to_matrix(q)), q, atol=1e-9)


def test_colmap_and_opengl_round_trips():
    pose = g.viewpoint_to_pose(1, -2, 1.2, 2.0, 0.4)
    q, t = g.colmap_from_c2w(pose)
    assert np.allclose(g.c2w_from_colmap(q, t), pose)
    gl = g.opencv_to_opengl_c2w(pose)
    assert np.allclose(g.opengl_to_opencv_c2w(gl), pose)
    # an OpenGL camera looks down its -z axis
    assert np.allclose(-gl[:3, 2], pose[:3, 2])


def test_backproject_plane():
    intr = g.Intrinsics.from_fov(40, 20, 90, 60)
    depth = np.full((20, 40), 2.0, np.float32)
    depth[0, 0] = 0
    pts, flat = g.backproject(depth, intr, g.viewpoint_to_pose(0, 0, 1, 0, 0))
    assert len(pts) == 799 and np.allclose(pts[:, 0], 2.0)
    assert 0 not in flat
