"""RGB-D frames in memory and their frames-table form (PNG bytes; depth as 16-bit millimetres)."""

from __future__ import annotations

import io
import logging
from dataclasses import dataclass

import numpy as np
import pyarrow as pa
from PIL import Image

from scanfleet.errors import InputError
from scanfleet.geometry import Intrinsics, pose_from_translation_quat, pose_to_translation_quat
from scanfleet.schema import make_table

log = logging.getLogger(__name__)

DEPTH_SCALE = 1000.0  # millimetres per metre in 16-bit depth files
MAX_DEPTH_MM = 65535


@dataclass
class Frame:
    """One RGB-D frame: rgb (H, W, 3) uint8, depth (H, W) float32 metres (0 = invalid), pose camera-to-world (4, 4)."""

    robot: int
    time_ns: int
    pose: np.ndarray
    intrinsics: Intrinsics
    rgb: np.ndarray
    depth: np.ndarray
    instance: np.ndarray | None = None  # simulator only: (H, W) int32 instance ids, read only by the simulated detector
    frame_index: int = -1

    def validate(self) -> "Frame":
        """Check shapes and values; NaN/inf depth becomes 0 (invalid) with a warning. Returns self."""
        h, w = self.intrinsics.height, self.intrinsics.width
        if self.rgb.shape != (h, w, 3) or self.depth.shape != (h, w):
            raise InputError(f"frame of robot {self.robot} at {self.time_ns} ns: rgb {self.rgb.shape} / depth {self.depth.shape} do not match the intrinsics {w}x{h}")
        if self.pose.shape != (4, 4) or not np.all(np.isfinite(self.pose)):
            raise InputError(f"frame of robot {self.robot} at {self.time_ns} ns has a non-finite or malformed pose")
        bad = ~np.isfinite(self.depth)
        if bad.any():
            log.warning("frame of robot %d at %d ns: %d non-finite depth pixels set to 0 (invalid)", self.robot, self.time_ns, int(bad.sum()))
            self.depth = np.where(bad, 0.0, self.depth).astype(np.float32)
        return self


def encode_rgb_png(rgb: np.ndarray, compression: int = 1) -> bytes:
    """(H, W, 3) uint8 -> PNG bytes."""
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgb, dtype=np.uint8), mode="RGB").save(buf, format="PNG", compress_level=compression)
    return buf.getvalue()


def encode_depth_png(depth_m: np.ndarray, compression: int = 1) -> bytes:
    """(H, W) float32 metres -> 16-bit PNG of millimetres (0 = invalid, clipped at 65.535 m)."""
    mm = np.nan_to_num(depth_m, nan=0.0, posinf=0.0, neginf=0.0) * DEPTH_SCALE
    mm = np.clip(np.round(mm), 0, MAX_DEPTH_MM).astype(np.uint16)
    return encode_uint16_png(mm, compression)


def encode_uint16_png(values: np.ndarray, compression: int = 1) -> bytes:
    """(H, W) uint16 -> 16-bit grayscale PNG bytes."""
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(values, dtype=np.uint16)).save(buf, format="PNG", compress_level=compression)
    return buf.getvalue()


def decode_rgb_png(data: bytes) -> np.ndarray:
    """PNG bytes -> (H, W, 3) uint8."""
    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


def decode_uint16_png(data: bytes) -> np.ndarray:
    """16-bit PNG bytes -> (H, W) uint16."""
    return np.asarray(Image.open(io.BytesIO(data))).astype(np.uint16)


def decode_depth_png(data: bytes) -> np.ndarray:
    """16-bit millimetre PNG bytes -> (H, W) float32 metres."""
    return decode_uint16_png(data).astype(np.float32) / DEPTH_SCALE


def frames_to_table(frames: list[Frame], compression: int = 1) -> pa.Table:
    """Frames -> the frames table (schema `frames`)."""
    cols: dict[str, list] = {name: [] for name in (
        "robot", "frame_index", "time_ns", "tx", "ty", "tz", "qw", "qx", "qy", "qz",
        "width", "height", "fx", "fy", "cx", "cy", "rgb_png", "depth_png", "instance_png")}
    for f in frames:
        t, q = pose_to_translation_quat(f.pose)
        k = f.intrinsics
        for name, value in (("robot", f.robot), ("frame_index", f.frame_index), ("time_ns", f.time_ns),
                            ("tx", t[0]), ("ty", t[1]), ("tz", t[2]), ("qw", q[0]), ("qx", q[1]), ("qy", q[2]), ("qz", q[3]),
                            ("width", k.width), ("height", k.height), ("fx", k.fx), ("fy", k.fy), ("cx", k.cx), ("cy", k.cy)):
            cols[name].append(value)
        cols["rgb_png"].append(encode_rgb_png(f.rgb, compression))
        cols["depth_png"].append(encode_depth_png(f.depth, compression))
        cols["instance_png"].append(None if f.instance is None else encode_uint16_png(np.clip(f.instance, 0, 65535), compression))
    if not frames:
        from scanfleet.schema import empty_table

        return empty_table("frames")
    return make_table("frames", cols)


def table_to_frames(table: pa.Table) -> list[Frame]:
    """The frames table -> Frames (depth decoded to metres at millimetre precision)."""
    d = table.to_pydict()
    frames = []
    for i in range(table.num_rows):
        intr = Intrinsics(d["width"][i], d["height"][i], d["fx"][i], d["fy"][i], d["cx"][i], d["cy"][i])
        pose = pose_from_translation_quat(
            np.array([d["tx"][i], d["ty"][i], d["tz"][i]]), np.array([d["qw"][i], d["qx"][i], d["qy"][i], d["qz"][i]]))
        inst = d["instance_png"][i]
        frames.append(Frame(
            robot=d["robot"][i], time_ns=d["time_ns"][i], pose=pose, intrinsics=intr,
            rgb=decode_rgb_png(d["rgb_png"][i]), depth=decode_depth_png(d["depth_png"][i]),
            instance=None if inst is None else decode_uint16_png(inst).astype(np.int32),
            frame_index=d["frame_index"][i]))
    return frames
