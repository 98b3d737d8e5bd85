"""ROS bag replay: round trips through ROS1 / ROS2 sqlite3 / ROS2 mcap, encodings, extrinsics, distortion, damage."""

from __future__ import annotations

import os
import sqlite3
from pathlib import Path

import numpy as np
import pytest

from scanfleet.datasets.bag_config import BagConfig, Extrinsic, RobotBagConfig
from scanfleet.datasets.bag_writer import BagWriter, write_bag
from scanfleet.datasets.bags import (
    BagFrameSource,
    CameraModel,
    Undistorter,
    discover_namespaces,
    StartTransformError,
    check_start_estimates,
    estimate_start_transforms,
    group_frames,
    undistort_normalized,
)
from scanfleet.errors import InputError
from scanfleet.frames import Frame
from scanfleet.geometry import Intrinsics, pixel_rays, pose_from_translation_quat, viewpoint_to_pose

ROOM_LO = np.array([-3.0, -2.5, 0.0])
ROOM_HI = np.array([3.0, 2.5, 2.6])
INTR = Intrinsics.from_fov(64, 48, 90.0, 70.0)


def render_room(pose: np.ndarray, intr: Intrinsics, rays: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast the inside of a textured box room: (rgb uint8, z-depth float32 metres) for unit-z camera rays."""
    rays = pixel_rays(intr) if rays is None else rays
    dirs = rays @ pose[:3, :3].T
    origin = pose[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_axis = np.where(dirs > 0, (ROOM_HI - origin) / dirs, (ROOM_LO - origin) / dirs)
    t_axis = np.where(np.isfinite(t_axis) & (t_axis > 0), t_axis, np.inf)
    t = t_axis.min(axis=-1)
    hit = origin + dirs * t[..., None]
    checker = (np.floor(hit * 3.0).astype(int).sum(axis=-1) % 2).astype(np.float64)
    rgb = np.stack([60 + 150 * checker + 20 * np.sin(hit[..., 0] * 2),
                    40 + 100 * np.cos(hit[..., 1] * 1.5) ** 2 + 60 * checker,
                    30 + 60 * hit[..., 2]], axis=-1)
    return np.clip(rgb, 0, 255).astype(np.uint8), t.astype(np.float32)


def make_frames(robots=(0, 1), per_robot: int = 4, intr: Intrinsics = INTR, dt_ns: int = 100_000_000) -> list[Frame]:
    """Synthetic frames of robots walking through the room with known poses."""
    frames = []
    for r in robots:
        for i in range(per_robot):
            pose = viewpoint_to_pose(-1.0 + 0.3 * i, -0.5 + 0.8 * r, 1.0 + 0.05 * i, 0.4 * i + 1.5 * r, -0.1 + 0.05 * i)
            rgb, depth = render_room(pose, intr)
            frames.append(Frame(robot=r, time_ns=1_700_000_000_000_000_000 + i * dt_ns + r * 3_000_000,
                                pose=pose, intrinsics=intr, rgb=rgb, depth=depth))
    return sorted(frames, key=lambda f: (f.time_ns, f.robot))


@pytest.fixture(scope="module")
def frames() -> list[Frame]:
    return make_frames()


def _assert_same_frames(read: list[Frame], expected: list[Frame], depth_atol: float = 0.0006, exact_rgb: bool = True) -> None:
    assert [(f.robot, f.time_ns) for f in read] == [(f.robot, f.time_ns) for f in expected]
    for a, b in zip(read, expected):
        assert np.allclose(a.pose, b.pose, atol=1e-9), (a.pose, b.pose)
        assert np.allclose([a.intrinsics.fx, a.intrinsics.fy, a.intrinsics.cx, a.intrinsics.cy],
                           [b.intrinsics.fx, b.intrinsics.fy, b.intrinsics.cx, b.intrinsics.cy], atol=1e-9)
        assert (a.intrinsics.width, a.intrinsics.height) == (b.intrinsics.width, b.intrinsics.height)
        if exact_rgb:
            assert np.array_equal(a.rgb, b.rgb)
        assert np.abs(a.depth - b.depth).max() <= depth_atol
    assert [f.frame_index for f in read] == list(range(len(read)))


@pytest.mark.parametrize("fmt", ["ros1", "ros2-sqlite3", "ros2-mcap"])
def test_round_trip_two_robots_in_namespaces(tmp_path, frames, fmt):
    path = write_bag(frames, tmp_path / ("run.bag" if fmt == "ros1" else "run"), fmt)
    source = BagFrameSource(path, robots_from_namespaces=True)
    assert source.robots == [0, 1]
    read = source.frames()
    _assert_same_frames(read, frames)
    assert source.report.total_frames == len(frames) and not source.report.skipped and not source.report.faults


def test_round_trip_with_200hz_odometry_and_start_transforms(tmp_path, frames):
    starts = {0: Extrinsic((1.0, -2.0, 0.1), (np.cos(0.3), 0, 0, np.sin(0.3))), 1: Extrinsic((-0.5, 0.7, 0.0), (np.cos(-1.0), 0, 0, np.sin(-1.0)))}
    config = BagConfig(robots=tuple(RobotBagConfig(robot=r, namespace=f"/tb{r}", start=s) for r, s in starts.items()),
                       t265_to_camera=Extrinsic((0.05, -0.02, 0.1), (0.5, -0.5, 0.5, -0.5)))
    path = write_bag(frames, tmp_path / "run.bag", "ros1", config=config, odometry_rate_hz=200.0)
    read = BagFrameSource(path, config).frames()
    _assert_same_frames(read, frames)
    # without the start transforms the poses are in each robot's odometry frame
    plain = BagConfig(t265_to_camera=config.t265_to_camera, robots_from_namespaces=True)
    odom = BagFrameSource(path, plain).frames()
    for a, b in zip(odom, frames):
        assert np.allclose(starts[a.robot].matrix() @ a.pose, b.pose, atol=1e-9)


def test_several_bag_paths_one_robot_each(tmp_path, frames):
    paths = []
    for r in (0, 1):
        paths.append(write_bag([f for f in frames if f.robot == r], tmp_path / f"tb{r}.bag", "ros1"))
    source = BagFrameSource(paths)
    assert source.robots == [0, 1]
    _assert_same_frames(source.frames(), frames)


def test_depth_16uc1_and_32fc1_agree(tmp_path, frames):
    mm = BagFrameSource(write_bag(frames, tmp_path / "mm.bag", depth_encoding="16UC1"), robots_from_namespaces=True).frames()
    m = BagFrameSource(write_bag(frames, tmp_path / "m", "ros2-mcap", depth_encoding="32FC1"), robots_from_namespaces=True).frames()
    for a, b, f in zip(mm, m, frames):
        assert np.abs(a.depth - b.depth).max() <= 0.0005 + 1e-6  # 1 mm quantisation, rounded
        assert np.array_equal(b.depth, f.depth)  # 32FC1 is exact


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "png", "jpeg"])
def test_color_encodings_match_bgra8(tmp_path, frames, encoding):
    ref = BagFrameSource(write_bag(frames, tmp_path / "bgra.bag", color_encoding="bgra8"), robots_from_namespaces=True).frames()
    other = BagFrameSource(write_bag(frames, tmp_path / "other.bag", color_encoding=encoding), robots_from_namespaces=True).frames()
    for a, b in zip(ref, other):
        if encoding == "jpeg":
            assert np.abs(a.rgb.astype(int) - b.rgb).mean() < 6
        else:
            assert np.array_equal(a.rgb, b.rgb)


def test_t265_extrinsic_is_applied_the_right_way_round(tmp_path):
    # T265 yawed +90 deg about world z at (1, 2, 0); camera 0.1 m ahead of the T265 along its x (forward) axis.
    yaw90 = pose_from_translation_quat(np.array([1.0, 2.0, 0.0]), np.array([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)]))
    ext = Extrinsic((0.1, 0.0, 0.0), (0.5, -0.5, 0.5, -0.5))
    config = BagConfig(t265_to_camera=ext)
    frame = make_frames(robots=(0,), per_robot=1)[0]
    with BagWriter(tmp_path / "x.bag", config=config, namespaces={0: ""}) as w:
        w.write_t265_odometry(0, frame.time_ns, yaw90)
        w.write_frame(frame, odometry=False)
    (read,) = BagFrameSource(tmp_path / "x.bag", config).frames()
    # pose_camera = pose_t265 @ T_t265_camera: the offset turns with the T265, so the camera is at (1, 2.1, 0)
    assert np.allclose(read.pose[:3, 3], [1.0, 2.1, 0.0], atol=1e-9)
    # and the camera looks along the T265's forward axis (world +y), image x to world +x, image y down (world -z)
    assert np.allclose(read.pose[:3, :3], [[1, 0, 0], [0, 0, 1], [0, -1, 0]], atol=1e-9)
    assert np.allclose(read.pose, yaw90 @ ext.matrix(), atol=1e-12)
    assert not np.allclose(read.pose, ext.matrix() @ yaw90, atol=1e-3)


def test_poses_are_slerped_between_odometry_samples(tmp_path):
    frame = make_frames(robots=(0,), per_robot=1)[0]
    t = frame.time_ns
    a = pose_from_translation_quat(np.array([0.0, 0, 0]), np.array([1.0, 0, 0, 0]))
    b = pose_from_translation_quat(np.array([1.0, 0, 0]), np.array([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)]))
    config = BagConfig(t265_to_camera=Extrinsic(), pose_tolerance_s=0.1)
    with BagWriter(tmp_path / "s.bag", config=config, namespaces={0: ""}) as w:
        w.write_t265_odometry(0, t - 50_000_000, a)
        w.write_frame(frame, odometry=False)
        w.write_t265_odometry(0, t + 50_000_000, b)
    (read,) = BagFrameSource(tmp_path / "s.bag", config).frames()
    expected = pose_from_translation_quat(np.array([0.5, 0, 0]), np.array([np.cos(np.pi / 8), 0, 0, np.sin(np.pi / 8)]))
    assert np.allclose(read.pose, expected, atol=1e-9)


def test_frames_in_odometry_gaps_are_dropped_and_counted(tmp_path):
    frames = make_frames(robots=(0,), per_robot=10)
    t0 = frames[0].time_ns
    with BagWriter(tmp_path / "gap.bag", namespaces={0: ""}) as w:
        for k in range(0, 100):  # 100 Hz odometry over the first 0.9 s, with a hole from 0.25 s to 0.55 s
            t = t0 + k * 10_000_000
            if t > frames[-1].time_ns - 150_000_000 or 250_000_000 < t - t0 < 550_000_000:
                continue
            w.write_camera_pose(0, t, frames[min(int((t - t0) // 100_000_000), 9)].pose)
        for f in frames:
            w.write_frame(f, odometry=False)
    source = BagFrameSource(tmp_path / "gap.bag")
    read = source.frames()
    kept = [int((f.time_ns - t0) // 100_000_000) for f in read]
    assert kept == [0, 1, 2, 6, 7, 8]
    assert source.report.skipped["pose_gap"] == 3 and source.report.skipped["no_pose"] == 1
    assert any("gap" in w for w in source.report.warnings)


def test_zero_distortion_is_identity_and_nonzero_undistorts(tmp_path):
    intr = Intrinsics.from_fov(128, 96, 90.0, 70.0)
    k = np.array([intr.fx, 0, intr.cx - 0.5, 0, intr.fy, intr.cy - 0.5, 0, 0, 1.0])
    p = np.array([k[0], 0, k[2], 0, 0, k[4], k[5], 0, 0, 0, 1, 0])
    zero = CameraModel(128, 96, tuple(k), (0.0,) * 5, "plumb_bob", tuple(np.eye(3).ravel()), tuple(p))
    img = np.random.default_rng(0).integers(0, 255, (96, 128, 3), dtype=np.uint8)
    depth = np.random.default_rng(1).uniform(0.5, 4, (96, 128)).astype(np.float32)
    und = Undistorter(zero)
    assert np.array_equal(und.color(img), img) and np.array_equal(und.depth(depth), depth)

    # A distorted camera: render each distorted pixel along its true (undistorted) ray.
    coeffs = (-0.25, 0.06, 0.002, -0.001, 0.0)
    pose = viewpoint_to_pose(0.5, 0.2, 1.2, 0.7, -0.1)
    vv, uu = np.mgrid[0:96, 0:128].astype(np.float64)
    x, y = undistort_normalized((uu - k[2]) / k[0], (vv - k[5]) / k[4], coeffs)
    rays = np.stack([x, y, np.ones_like(x)], axis=-1)
    rgb_d, depth_d = render_room(pose, intr, rays)
    rgb_ideal, depth_ideal = render_room(pose, intr)
    frame = Frame(0, 1_000_000_000, pose, intr, rgb_d, depth_d)
    with BagWriter(tmp_path / "dist.bag", namespaces={0: ""}, depth_encoding="32FC1") as w:
        w.write_camera_pose(0, frame.time_ns, pose)
        w.write_camera_info(0, frame.time_ns, intr, coeffs, "plumb_bob")
        w.write_color(0, frame.time_ns, rgb_d)
        w.write_depth(0, frame.time_ns, depth_d)
    source = BagFrameSource(tmp_path / "dist.bag")
    (read,) = source.frames()
    assert any("distortion" in w for w in source.report.warnings)
    inner = (slice(12, -12), slice(12, -12))
    err_before = np.abs(rgb_d[inner].astype(float) - rgb_ideal[inner]).mean()
    err_after = np.abs(read.rgb[inner].astype(float) - rgb_ideal[inner]).mean()
    assert err_after < 0.4 * err_before, (err_before, err_after)
    depth_err = np.abs(read.depth[inner] - depth_ideal[inner])
    assert np.median(depth_err) < 0.02 and np.median(depth_err) < 0.3 * np.median(np.abs(depth_d[inner] - depth_ideal[inner]))
    # depth is resampled by nearest neighbour: every value is one of the input values
    assert np.isin(read.depth[read.depth > 0], depth_d).all()
    # with undistort off, the image passes through unchanged
    (raw,) = BagFrameSource(tmp_path / "dist.bag", BagConfig(undistort=False)).frames()
    assert np.array_equal(raw.rgb, rgb_d)


def _truncate(path: Path, fraction: float) -> Path:
    target = path if path.is_file() else next(p for p in path.iterdir() if p.suffix in (".db3", ".mcap"))
    os.truncate(target, int(target.stat().st_size * fraction))
    return path


@pytest.mark.parametrize("fmt", ["ros1", "ros2-sqlite3", "ros2-mcap"])
def test_truncated_bag_keeps_frames_before_the_fault(tmp_path, frames, fmt):
    path = write_bag(frames, tmp_path / ("t.bag" if fmt == "ros1" else "t"), fmt)
    full = BagFrameSource(path, robots_from_namespaces=True).frames()
    _truncate(path, 0.6)
    source = BagFrameSource(path, robots_from_namespaces=True)
    read = source.frames()
    assert 0 < len(read) < len(full)
    assert source.report.faults and any("reindex" in w for w in source.report.warnings)
    by_key = {(f.robot, f.time_ns): f for f in full}
    for f in read:
        ref = by_key[(f.robot, f.time_ns)]
        assert np.array_equal(f.rgb, ref.rgb) and np.array_equal(f.depth, ref.depth) and np.allclose(f.pose, ref.pose)


def test_unindexed_ros1_bag_and_ros2_folder_without_metadata_are_read(tmp_path, frames):
    bag = write_bag(frames, tmp_path / "a.bag")
    data = bag.read_bytes()
    active = tmp_path / "b.bag.active"  # what a killed `rosbag record` leaves: index_pos 0 in the header
    pos = data.index(b"index_pos=") + len(b"index_pos=")
    active.write_bytes(data[:pos] + bytes(8) + data[pos + 8 :])
    assert len(BagFrameSource(active, robots_from_namespaces=True).frames()) == len(frames)
    folder = write_bag(frames, tmp_path / "r2", "ros2-sqlite3")
    (folder / "metadata.yaml").unlink()
    assert len(BagFrameSource(folder, robots_from_namespaces=True).frames()) == len(frames)


def test_garbage_file_is_a_clear_error(tmp_path):
    bad = tmp_path / "bad.bag"
    bad.write_bytes(os.urandom(5000))
    with pytest.raises(InputError, match="cannot read bag"):
        BagFrameSource(bad)
    with pytest.raises(InputError, match="does not exist"):
        BagFrameSource(tmp_path / "missing.bag")


def test_missing_topic_is_a_clear_error(tmp_path, frames):
    with BagWriter(tmp_path / "nodepth.bag", namespaces={0: ""}) as w:
        for f in frames[:2]:
            w.write_camera_pose(0, f.time_ns, f.pose)
            w.write_camera_info(0, f.time_ns, f.intrinsics)
            w.write_color(0, f.time_ns, f.rgb)
    with pytest.raises(InputError, match=r"no depth topic /depth_to_rgb/image_raw.*topics are"):
        BagFrameSource(tmp_path / "nodepth.bag")
    path = write_bag(frames, tmp_path / "ns.bag")
    with pytest.raises(InputError, match="robots_from_namespaces"):
        BagFrameSource(path)  # namespaced robots read as one root robot


def test_unknown_encoding_is_counted_and_all_unknown_is_an_error(tmp_path, frames):
    f0 = [f for f in frames if f.robot == 0]
    with BagWriter(tmp_path / "enc.bag", namespaces={0: ""}) as w:
        for i, f in enumerate(f0):
            w.write_camera_pose(0, f.time_ns, f.pose)
            w.write_camera_info(0, f.time_ns, f.intrinsics)
            if i % 2:
                w.write_image(0, f.time_ns, "color", np.zeros((48, 64, 2), np.uint8), "yuv422")
            else:
                w.write_color(0, f.time_ns, f.rgb)
            w.write_depth(0, f.time_ns, f.depth)
    source = BagFrameSource(tmp_path / "enc.bag")
    assert len(source.frames()) == 2 and source.report.skipped["unknown_color_encoding"] == 2
    assert any("yuv422" in w for w in source.report.warnings)
    with BagWriter(tmp_path / "enc2.bag", namespaces={0: ""}) as w:
        for f in f0:
            w.write_camera_pose(0, f.time_ns, f.pose)
            w.write_camera_info(0, f.time_ns, f.intrinsics)
            w.write_color(0, f.time_ns, f.rgb)
            w.write_image(0, f.time_ns, "depth", f.depth.astype(np.float64), "64FC1")
    with pytest.raises(InputError, match="unknown_depth_encoding"):
        BagFrameSource(tmp_path / "enc2.bag").frames()


def test_colour_without_depth_in_tolerance_is_counted(tmp_path, frames):
    f0 = [f for f in frames if f.robot == 0]
    with BagWriter(tmp_path / "late.bag", namespaces={0: ""}) as w:
        for i, f in enumerate(f0):
            if i != 1:
                w.write_frame(f)
        f = f0[1]
        w.write_camera_pose(0, f.time_ns, f.pose)
        w.write_color(0, f.time_ns, f.rgb)
        w.write_depth(0, f.time_ns + 30_000_000, f.depth)  # 30 ms late: beyond the 10 ms tolerance
    source = BagFrameSource(tmp_path / "late.bag")
    assert len(source.frames()) == 3
    assert source.report.skipped["no_depth"] == 1 and source.report.skipped["depth_without_color"] == 1


def test_bag_without_message_definitions_uses_default_typestore(tmp_path, frames):
    path = write_bag(frames, tmp_path / "nodefs", "ros2-sqlite3")
    db = next(path.glob("*.db3"))
    with sqlite3.connect(db) as con:
        con.execute("DELETE FROM message_definitions")
    _assert_same_frames(BagFrameSource(path, robots_from_namespaces=True).frames(), frames)


def test_grouping_by_time_and_by_count(tmp_path, frames):
    source = BagFrameSource(write_bag(frames, tmp_path / "g.bag"), robots_from_namespaces=True)
    by_count = list(source.grouped(frames_per_iteration=3))
    assert [len(g) for g in by_count] == [3, 3, 2]
    by_time = list(source.grouped(iteration_seconds=0.2))
    assert [len(g) for g in by_time] == [4, 4]
    flat = [f for g in by_time for f in g]
    assert [f.time_ns for f in flat] == sorted(f.time_ns for f in flat)
    with pytest.raises(InputError):
        list(group_frames(frames))


def test_namespace_discovery():
    topics = ["/tb0/rgb/image_raw", "/tb0/camera/odom/sample", "/tb1/rgb/image_raw/compressed", "/rosout"]
    assert discover_namespaces(topics) == ["/tb0", "/tb1"]
    assert discover_namespaces(["/rgb/image_raw"]) == [""]


def test_estimate_start_transforms_recovers_an_offset(tmp_path):
    intr = Intrinsics.from_fov(96, 72, 90.0, 70.0)
    frames = []
    for r in (0, 1):  # both robots look into the same corner of the room from nearby places
        for i in range(3):
            pose = viewpoint_to_pose(-0.5 + 0.3 * i + 0.2 * r, -0.3 * r, 1.0, 0.5 + 0.3 * i - 0.2 * r, -0.2)
            rgb, depth = render_room(pose, intr)
            frames.append(Frame(r, 1_000_000_000 + i * 100_000_000 + r * 1_000_000, pose, intr, rgb, depth))
    frames.sort(key=lambda f: (f.time_ns, f.robot))
    true_start = pose_from_translation_quat(np.array([0.15, -0.1, 0.0]), np.array([np.cos(0.05), 0, 0, np.sin(0.05)]))
    write_cfg = BagConfig(robots=(RobotBagConfig(0, "/tb0"), RobotBagConfig(1, "/tb1", start=Extrinsic.from_matrix(true_start))))
    path = write_bag(frames, tmp_path / "icp.bag", config=write_cfg)
    source = BagFrameSource(path, robots_from_namespaces=True)  # start transforms unknown: identity
    est = estimate_start_transforms(source, frames_per_robot=3, voxel_size=0.05, max_correspondence_m=0.3, stride=1)
    assert est[0].reference and np.allclose(est[0].transform, np.eye(4))
    assert np.abs(est[1].transform[:3, 3] - true_start[:3, 3]).max() < 0.01
    assert np.abs(est[1].transform[:3, :3] - true_start[:3, :3]).max() < 0.01
    assert est[1].fitness > 0.8 and est[1].plane_rmse < 0.01 and est[1].inlier_rmse < 0.06
    assert est[1].overlap > 0.8 and est[1].trustworthy(0.6, 0.03, 0.4) == []  # passes the checks a replay applies
    check_start_estimates(est, 0.6, 0.03, 0.4)
    fixed = source.with_start_transforms({r: e.transform for r, e in est.items()}).frames()
    for a, b in zip(fixed, frames):
        assert np.abs(a.pose[:3, 3] - b.pose[:3, 3]).max() < 0.05
    # against a given map (the room's surface points), the first robot is registered too
    room = np.concatenate([np.stack(np.meshgrid(np.linspace(-3, 3, 60), np.linspace(-2.5, 2.5, 50), [z], indexing="ij"), -1).reshape(-1, 3) for z in (0.0, 2.6)]
                          + [np.stack(np.meshgrid([x], np.linspace(-2.5, 2.5, 50), np.linspace(0, 2.6, 26), indexing="ij"), -1).reshape(-1, 3) for x in (-3.0, 3.0)]
                          + [np.stack(np.meshgrid(np.linspace(-3, 3, 60), [y], np.linspace(0, 2.6, 26), indexing="ij"), -1).reshape(-1, 3) for y in (-2.5, 2.5)])
    est_map = estimate_start_transforms(source, reference_points=room, frames_per_robot=3, max_correspondence_m=0.3, stride=1)
    assert not est_map[0].reference and np.abs(est_map[1].transform[:3, 3] - true_start[:3, 3]).max() < 0.03


def test_a_poor_icp_start_stops_with_what_to_pass_instead(tmp_path):
    """Robot 1 started 45 degrees turned and 1.5 m away, looking at the other end of the room: ICP from identity
    cannot place it, and says so."""
    intr = Intrinsics.from_fov(96, 72, 90.0, 70.0)
    frames = []
    for r in (0, 1):
        for i in range(3):
            pose = viewpoint_to_pose(-0.5 + 0.3 * i + 0.2 * r, -0.3 * r, 1.0, 0.5 + 0.3 * i + np.pi * r, -0.2)
            rgb, depth = render_room(pose, intr)
            frames.append(Frame(r, 1_000_000_000 + i * 100_000_000 + r * 1_000_000, pose, intr, rgb, depth))
    frames.sort(key=lambda f: (f.time_ns, f.robot))
    true_start = pose_from_translation_quat(np.array([1.5, -0.8, 0.0]), np.array([np.cos(np.pi / 8), 0, 0, np.sin(np.pi / 8)]))
    write_cfg = BagConfig(robots=(RobotBagConfig(0, "/tb0"), RobotBagConfig(1, "/tb1", start=Extrinsic.from_matrix(true_start))))
    path = write_bag(frames, tmp_path / "far.bag", config=write_cfg)
    source = BagFrameSource(path, robots_from_namespaces=True)
    est = estimate_start_transforms(source, frames_per_robot=3, voxel_size=0.05, stride=1)
    assert est[1].trustworthy(0.6, 0.03, 0.4)
    with pytest.raises(StartTransformError) as info:
        check_start_estimates(est, 0.6, 0.03, 0.4, {0: "/tb0", 1: "/tb1"})
    message = str(info.value)
    assert "robot 1 (/tb1)" in message and "[[replay.robots]]" in message and "--robot-start /tb1=" in message
