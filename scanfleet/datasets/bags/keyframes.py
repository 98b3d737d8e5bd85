"""Thinning a recording for replay: frames downscaled to a training resolution, keyframes chosen by motion.

A Kinect records 640 x 480 at 30 Hz; the maps do not need that: the TSDF (3 cm voxels) and the 3DGS map are
built from 160 x 120 frames as well as from the simulator's 160 x 96, and a robot that stood still or moved
a few centimetres adds nothing but time. ``downscale_frame`` averages colour over k x k blocks and takes
the median of the valid depths of each block (no flying pixels between a near and a far surface);
``motion_keyframes`` keeps a robot's frame when its camera moved at least min_translation metres or turned
at least min_rotation degrees since that robot's last kept frame.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from dataclasses import replace

import numpy as np

from scanfleet.frames import Frame
from scanfleet.geometry import Intrinsics


def downscale_factor(width: int, width_limit: int) -> int:
    """The integer factor that brings an image width to at most width_limit pixels (1 when width_limit is 0)."""
    if width_limit <= 0 or width <= width_limit:
        return 1
    return int(math.ceil(width / width_limit))


def downscale_frame(frame: Frame, factor: int) -> Frame:
    """The frame at 1/factor resolution: block-mean colour, block-median valid depth (0 where a block has none),
    intrinsics scaled (pixel centres stay at +0.5)."""
    if factor <= 1:
        return frame
    k = int(factor)
    intr = frame.intrinsics
    h, w = (intr.height // k) * k, (intr.width // k) * k
    rgb = frame.rgb[:h, :w].reshape(h // k, k, w // k, k, 3).astype(np.float32).mean(axis=(1, 3))
    blocks = frame.depth[:h, :w].reshape(h // k, k, w // k, k).transpose(0, 2, 1, 3).reshape(h // k, w // k, k * k)
    valid = blocks > 0
    n_valid = valid.sum(axis=2)
    ordered = np.sort(np.where(valid, blocks, np.inf), axis=2)  # valid depths first, in order
    lower = np.take_along_axis(ordered, np.maximum(n_valid - 1, 0)[..., None] // 2, axis=2)[..., 0]
    depth = np.where(n_valid > 0, lower, 0.0).astype(np.float32)  # the (lower) median of the valid depths
    scaled = Intrinsics(w // k, h // k, intr.fx / k, intr.fy / k, intr.cx / k, intr.cy / k)
    instance = None if frame.instance is None else frame.instance[:h:k, :w:k].copy()
    return replace(frame, intrinsics=scaled, rgb=np.clip(np.rint(rgb), 0, 255).astype(np.uint8), depth=depth,
                   instance=instance)


def rotation_angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle of the rotation between two poses' orientations, degrees."""
    r = a[:3, :3].T @ b[:3, :3]
    return float(np.degrees(np.arccos(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0))))


def motion_keyframes(frames: Iterable[Frame], min_translation: float, min_rotation_deg: float,
                     counts: dict | None = None) -> Iterator[Frame]:
    """The frames (in their order) that moved enough since their robot's last kept frame; both limits 0 keep all.

    counts: if given, gets 'kept' and 'dropped' totals."""
    last: dict[int, np.ndarray] = {}
    if counts is not None:
        counts.setdefault("kept", 0)
        counts.setdefault("dropped", 0)
    for frame in frames:
        prev = last.get(frame.robot)
        keep = (prev is None or (min_translation <= 0 and min_rotation_deg <= 0)
                or (min_translation > 0 and np.linalg.norm(frame.pose[:3, 3] - prev[:3, 3]) >= min_translation)
                or (min_rotation_deg > 0 and rotation_angle_deg(prev, frame.pose) >= min_rotation_deg))
        if counts is not None:
            counts["kept" if keep else "dropped"] += 1
        if keep:
            last[frame.robot] = frame.pose
            yield frame
