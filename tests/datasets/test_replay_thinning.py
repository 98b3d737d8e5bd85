"""Thinning a recording for replay: downscaling, keyframes by motion, reading in a background thread."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from scanfleet.datasets.bags.background import BackgroundGroups
from scanfleet.datasets.bags.keyframes import downscale_factor, downscale_frame, motion_keyframes
from scanfleet.frames import Frame
from scanfleet.geometry import Intrinsics, backproject, viewpoint_to_pose


def test_downscale_keeps_the_geometry():
    intr = Intrinsics.from_fov(640, 480, 90.0, 74.0)
    vv, uu = np.mgrid[0:480, 0:640]
    depth = (2.0 + 0.002 * uu).astype(np.float32)  # a slanted wall
    depth[:, :8] = 0.0  # a band of invalid pixels
    rgb = np.stack([uu % 256, vv % 256, np.full_like(uu, 7)], -1).astype(np.uint8)
    pose = viewpoint_to_pose(1.0, 2.0, 1.0, 0.3, -0.1)
    frame = Frame(0, 5, pose, intr, rgb, depth)
    assert downscale_factor(640, 160) == 4 and downscale_factor(64, 160) == 1 and downscale_factor(640, 0) == 1
    small = downscale_frame(frame, 4)
    assert (small.intrinsics.width, small.intrinsics.height) == (160, 120)
    assert small.rgb.shape == (120, 160, 3) and small.depth.shape == (120, 160)
    assert (small.depth[:, :2] == 0).all() and (small.depth[:, 2:] > 0).all()  # all-invalid blocks stay invalid
    assert small.rgb[0, 0, 2] == 7 and abs(int(small.rgb[0, 5, 0]) - int(rgb[0, 20:24, 0].mean())) <= 1
    # the downscaled points lie on the same wall as the full-resolution ones
    full_pts, _ = backproject(frame.depth, frame.intrinsics, pose, 1)
    small_pts, _ = backproject(small.depth, small.intrinsics, pose, 1)
    normal = np.cross(full_pts[1] - full_pts[0], full_pts[641] - full_pts[0])
    from scipy.spatial import cKDTree

    dist, _ = cKDTree(full_pts).query(small_pts)
    assert np.median(dist) < 0.01 and np.isfinite(normal).all()


def test_motion_keyframes():
    intr = Intrinsics.from_fov(16, 12, 90.0, 70.0)
    frames = []
    for i in range(20):  # robot 0 creeps 3 cm a frame, robot 1 turns 3 degrees a frame
        for r, (x, yaw) in enumerate(((0.03 * i, 0.0), (0.0, np.radians(3.0 * i)))):
            frames.append(Frame(r, i * 10 + r, viewpoint_to_pose(x, 0.0, 1.0, yaw, 0.0), intr,
                                np.zeros((12, 16, 3), np.uint8), np.ones((12, 16), np.float32)))
    counts = {}
    kept = list(motion_keyframes(frames, 0.1, 10.0, counts))
    by_robot = {r: [f.time_ns // 10 for f in kept if f.robot == r] for r in (0, 1)}
    assert by_robot[0] == [0, 4, 8, 12, 16] and by_robot[1] == [0, 4, 8, 12, 16]
    assert counts == {"kept": 10, "dropped": 30}
    assert len(list(motion_keyframes(frames, 0.0, 0.0))) == 40


def test_background_groups_hand_over_groups_as_they_are_read():
    release = threading.Event()

    def slow():
        yield [1]
        release.wait(5)
        yield [2, 3]
        yield []  # empty groups are skipped
        yield [4]

    groups = BackgroundGroups(slow())
    assert groups.get(0) == [1]  # the first group is there before the rest is read
    assert not groups.done
    release.set()
    assert groups.get(1) == [2, 3] and groups.get(2) == [4] and groups.get(3) is None
    assert groups.all() == [[1], [2, 3], [4]] and [g for g in groups] == [[1], [2, 3], [4]]


def test_background_groups_raise_the_reader_error_where_it_happened():
    def broken():
        yield [1]
        time.sleep(0.01)
        raise ValueError("damaged message")

    groups = BackgroundGroups(broken())
    assert groups.get(0) == [1]
    with pytest.raises(ValueError, match="damaged"):
        groups.get(1)
