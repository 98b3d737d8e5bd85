"""Frames from ROS bags of real robots: Azure Kinect colour + registered depth, RealSense T265 odometry.

`BagFrameSource` reads ROS1 `.bag` files and ROS2 bag folders (sqlite3 or mcap) with rosbags'
AnyReader and yields `Frame`s in time order, merged across robots:

- colour (`rgb/image_raw`: bgra8, rgb8, bgr8, rgba8, mono8; or `rgb/image_raw/compressed`: jpeg, png)
  and registered depth (`depth_to_rgb/image_raw`: 16UC1 millimetres or 32FC1 metres) are paired by
  header stamp within `BagConfig.color_depth_tolerance_s`;
- intrinsics come from `rgb/camera_info` (ROS1 D, K, R, P or ROS2 d, k, r, p); with distortion
  (plumb_bob or rational_polynomial), colour (bilinear) and depth (nearest) are undistorted on ingest
  to the camera of P, without OpenCV;
- the camera pose is start (world <- odom) @ T265 pose (odom <- t265, slerped between odometry
  samples) @ T_t265_camera; frames without odometry within `pose_tolerance_s` are dropped and counted.

ROS camera matrices put pixel centres at integer coordinates; scanfleet's Intrinsics (and COLMAP,
nerfstudio) put them at +0.5, so cx = K[0, 2] + 0.5.

Damaged input: a missing topic raises InputError naming the topic and the fix; per-message problems
(unknown encoding, size mismatch, undecodable data, no pose) are counted in `ReadReport.skipped`; a
truncated or corrupt bag (a recorder killed mid-write, an unindexed `.bag.active`, a ROS2 folder
without metadata.yaml) is read sequentially up to the fault, with a warning, and what was read is kept.
"""

from __future__ import annotations

import heapq
import io
import logging
import re
import shutil
import sqlite3
import struct
import tempfile
from collections import Counter
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

from scanfleet.datasets.bag_config import BagConfig, RobotBagConfig, TopicMap, _norm_ns, resolve_topic
from scanfleet.datasets.bag_writer import interpolate_pose, intrinsics_from_ros_k
from scanfleet.errors import InputError
from scanfleet.frames import Frame
from scanfleet.geometry import Intrinsics, backproject, pose_from_translation_quat

log = logging.getLogger(__name__)

COLOR_ENCODINGS = ("bgra8", "rgb8", "bgr8", "rgba8", "mono8")
DEPTH_ENCODINGS = ("16UC1", "mono16", "32FC1")
DISTORTION_MODELS = ("plumb_bob", "rational_polynomial")

_IMAGE = "sensor_msgs/msg/Image"
_COMPRESSED = "sensor_msgs/msg/CompressedImage"


# ---------------------------------------------------------------------------------------------
# Report
# ---------------------------------------------------------------------------------------------
@dataclass
class ReadReport:
    """What a bag read produced: frames per robot, skips per reason, faults (damaged bags) and warnings."""

    frames: Counter = field(default_factory=Counter)
    """Frames yielded per robot id."""
    skipped: Counter = field(default_factory=Counter)
    """Skipped messages or frames per reason (no_depth, no_pose, pose_gap, unknown_color_encoding, ...)."""
    faults: list[str] = field(default_factory=list)
    """Damage found in the bags (reading stopped there; everything before it was kept)."""
    warnings: list[str] = field(default_factory=list)
    """Other things a user should know (encodings seen, distortion, salvage mode)."""

    @property
    def total_frames(self) -> int:
        """Frames yielded over all robots."""
        return int(sum(self.frames.values()))

    def skip(self, reason: str, detail: str = "") -> None:
        """Count one skip; the first skip of a reason is also logged and kept as a warning."""
        if self.skipped[reason] == 0 and detail:
            self.warn(f"{reason}: {detail}")
        self.skipped[reason] += 1

    def fault(self, message: str | None) -> None:
        """Record damage found in a bag (once per message); None is ignored."""
        if message and message not in self.faults:
            self.faults.append(message)
            self.warn(message)

    def warn(self, message: str) -> None:
        """Log a warning once and keep it."""
        if message not in self.warnings:
            self.warnings.append(message)
            log.warning(message)

    def summary(self) -> str:
        """One line: frames per robot, skips per reason, faults."""
        parts = [f"{self.total_frames} frames (" + ", ".join(f"robot {r}: {n}" for r, n in sorted(self.frames.items())) + ")"]
        if self.skipped:
            parts.append("skipped " + ", ".join(f"{k}: {v}" for k, v in sorted(self.skipped.items())))
        if self.faults:
            parts.append(f"{len(self.faults)} damaged bag(s), read up to the fault")
        return "; ".join(parts)


# ---------------------------------------------------------------------------------------------
# Camera model and undistortion
# ---------------------------------------------------------------------------------------------
def distort_normalized(x: np.ndarray, y: np.ndarray, coeffs: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """Apply plumb_bob (k1 k2 p1 p2 k3) or rational_polynomial (.. k4 k5 k6) distortion to normalized coordinates."""
    d = np.zeros(8)
    c = np.asarray(coeffs, dtype=np.float64)[:8]
    d[: len(c)] = c
    k1, k2, p1, p2, k3, k4, k5, k6 = d
    r2 = x * x + y * y
    radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return xd, yd


def undistort_normalized(xd: np.ndarray, yd: np.ndarray, coeffs: Sequence[float], iterations: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """Invert `distort_normalized` by fixed-point iteration (as OpenCV's undistortPoints)."""
    x, y = np.array(xd, dtype=np.float64), np.array(yd, dtype=np.float64)
    for _ in range(iterations):
        dx, dy = distort_normalized(x, y, coeffs)
        x, y = x + (xd - dx), y + (yd - dy)
    return x, y


@dataclass(frozen=True)
class CameraModel:
    """A ROS CameraInfo: image size, row-major K (9), distortion D, model name, R (9) and P (12)."""

    width: int
    height: int
    k: tuple[float, ...]
    d: tuple[float, ...]
    distortion_model: str
    r: tuple[float, ...]
    p: tuple[float, ...]

    @property
    def has_distortion(self) -> bool:
        """True when any distortion coefficient is non-zero."""
        return any(abs(v) > 0 for v in self.d)

    def rectified_intrinsics(self) -> Intrinsics:
        """scanfleet intrinsics of the (undistorted) output images: P's camera if set and distorted, else K's."""
        p = np.asarray(self.p, dtype=np.float64)
        if self.has_distortion and p.size == 12 and p[0] > 0 and p[5] > 0:
            return intrinsics_from_ros_k(self.width, self.height, [p[0], p[1], p[2], p[4], p[5], p[6], 0, 0, 1])
        return intrinsics_from_ros_k(self.width, self.height, self.k)


class Undistorter:
    """Precomputed remap from a distorted camera (K, D) to its rectified camera: bilinear colour, nearest depth."""

    def __init__(self, camera: CameraModel) -> None:
        """Build the maps for one camera model."""
        if camera.distortion_model not in DISTORTION_MODELS:
            raise InputError(
                f"camera_info distortion model {camera.distortion_model!r} is not supported (supported: "
                f"{', '.join(DISTORTION_MODELS)}); set bags.undistort=False to use the images as they are")
        r = np.asarray(camera.r, dtype=np.float64).reshape(3, 3) if len(camera.r) == 9 and any(camera.r) else np.eye(3)
        out = camera.rectified_intrinsics()
        k = np.asarray(camera.k, dtype=np.float64).reshape(3, 3)
        h, w = camera.height, camera.width
        vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
        # ROS pixel coordinates of the output pixels -> normalized rays of the rectified camera.
        rays = np.stack([(uu - (out.cx - 0.5)) / out.fx, (vv - (out.cy - 0.5)) / out.fy, np.ones_like(uu)], axis=-1)
        rays = rays @ r  # rectified -> original camera frame (R maps original to rectified; R^T back)
        x, y = rays[..., 0] / rays[..., 2], rays[..., 1] / rays[..., 2]
        xd, yd = distort_normalized(x, y, camera.d)
        us = k[0, 0] * xd + k[0, 1] * yd + k[0, 2]
        vs = k[1, 1] * yd + k[1, 2]
        self.shape = (h, w)
        # nearest
        un, vn = np.round(us).astype(np.int64), np.round(vs).astype(np.int64)
        self.nearest_valid = ((un >= 0) & (un < w) & (vn >= 0) & (vn < h)).reshape(-1)
        self.nearest_index = (np.clip(vn, 0, h - 1) * w + np.clip(un, 0, w - 1)).reshape(-1)
        # bilinear
        valid = (us >= 0) & (us <= w - 1) & (vs >= 0) & (vs <= h - 1)
        u0 = np.clip(np.floor(us), 0, w - 2).astype(np.int64)
        v0 = np.clip(np.floor(vs), 0, h - 2).astype(np.int64)
        fu = np.clip(us - u0, 0, 1).astype(np.float32)
        fv = np.clip(vs - v0, 0, 1).astype(np.float32)
        i00 = (v0 * w + u0).astype(np.int32)
        self.bilinear_index = np.stack([i00, i00 + 1, i00 + w, i00 + w + 1]).reshape(4, -1)
        # fixed-point weights in 1/256 that sum to exactly 256 (0 outside the source image)
        weights = np.round(np.stack([(1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv]).reshape(3, -1) * 256).astype(np.int32)
        weights = np.concatenate([weights, 256 - weights.sum(axis=0, keepdims=True)]) * valid.reshape(1, -1)
        self.bilinear_weight = weights.astype(np.uint16)

    def color(self, rgb: np.ndarray) -> np.ndarray:
        """Undistort an (H, W, 3) uint8 image (bilinear; outside the source is black)."""
        h, w = self.shape
        rgba = np.zeros((h, w, 4), np.uint8)
        rgba[..., :3] = rgb
        packed = rgba.reshape(-1).view(np.uint32)  # one gather per corner moves all channels
        acc = np.zeros((h * w, 4), np.uint16)
        for i in range(4):
            acc += packed[self.bilinear_index[i]].view(np.uint8).reshape(-1, 4) * self.bilinear_weight[i][:, None]
        return ((acc[:, :3] + 128) >> 8).astype(np.uint8).reshape(h, w, 3)

    def depth(self, depth: np.ndarray) -> np.ndarray:
        """Undistort an (H, W) depth image (nearest neighbour; outside the source is 0 = invalid)."""
        out = depth.reshape(-1)[self.nearest_index]
        return np.where(self.nearest_valid, out, 0).astype(np.float32).reshape(self.shape)


def camera_model_from_msg(msg) -> CameraModel:
    """CameraModel of a sensor_msgs/CameraInfo message (ROS1 D, K, R, P or ROS2 d, k, r, p)."""
    def arr(name: str) -> tuple[float, ...]:
        value = getattr(msg, name, None)
        if value is None:
            value = getattr(msg, name.upper())
        return tuple(float(v) for v in np.asarray(value, dtype=np.float64).reshape(-1))

    return CameraModel(int(msg.width), int(msg.height), arr("k"), arr("d"), str(msg.distortion_model or "plumb_bob"), arr("r"), arr("p"))


# ---------------------------------------------------------------------------------------------
# Image decoding
# ---------------------------------------------------------------------------------------------
class _SkipMessage(Exception):
    """A message that cannot be used; args = (reason, detail)."""


def _image_rows(msg, channels: int, dtype: np.dtype) -> np.ndarray:
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    itemsize = np.dtype(dtype).itemsize
    data = np.asarray(msg.data, dtype=np.uint8)
    row_bytes = width * channels * itemsize
    if step < row_bytes or data.size < step * height or height == 0 or width == 0:
        raise _SkipMessage("corrupt_message", f"image {width}x{height} step {step} has {data.size} bytes of data; the message is damaged")
    rows = data[: step * height].reshape(height, step)[:, :row_bytes]
    dt = np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<")
    values = np.ascontiguousarray(rows).view(dt).reshape(height, width, channels) if channels > 1 else np.ascontiguousarray(rows).view(dt).reshape(height, width)
    return values.astype(np.dtype(dtype).newbyteorder("="), copy=False)


def _pick_channels(pixels: np.ndarray, order: tuple[int, int, int]) -> np.ndarray:
    """(H, W, C) -> contiguous (H, W, 3) with the given channel order (one plane copy per channel: 4x faster than a reversed view)."""
    out = np.empty(pixels.shape[:2] + (3,), np.uint8)
    for i, c in enumerate(order):
        out[..., i] = pixels[..., c]
    return out


def decode_color(msg) -> np.ndarray:
    """sensor_msgs/Image (bgra8, rgb8, bgr8, rgba8, mono8) or CompressedImage (jpeg, png) -> (H, W, 3) uint8 RGB."""
    if hasattr(msg, "format") and not hasattr(msg, "encoding"):
        try:
            return np.asarray(Image.open(io.BytesIO(np.asarray(msg.data, dtype=np.uint8).tobytes())).convert("RGB"))
        except Exception as err:  # PIL raises many types on bad data
            raise _SkipMessage("undecodable_image", f"compressed colour image ({msg.format!r}) could not be decoded: {err}") from None
    enc = str(msg.encoding).lower()
    if enc == "bgra8":
        return _pick_channels(_image_rows(msg, 4, np.uint8), (2, 1, 0))
    if enc == "rgba8":
        return _pick_channels(_image_rows(msg, 4, np.uint8), (0, 1, 2))
    if enc == "rgb8":
        return _image_rows(msg, 3, np.uint8)
    if enc == "bgr8":
        return _pick_channels(_image_rows(msg, 3, np.uint8), (2, 1, 0))
    if enc == "mono8":
        return np.repeat(_image_rows(msg, 1, np.uint8)[..., None], 3, axis=-1)
    raise _SkipMessage("unknown_color_encoding", f"colour encoding {msg.encoding!r} is not supported (supported: "
                       f"{', '.join(COLOR_ENCODINGS)}, or a jpeg/png CompressedImage); set the Azure Kinect driver's "
                       "color_format to bgra8")


def decode_depth(msg, scale_16uc1: float = 0.001) -> np.ndarray:
    """sensor_msgs/Image 16UC1 (units of scale_16uc1 metres) or 32FC1 (metres) -> (H, W) float32 metres, 0 = invalid."""
    enc = str(msg.encoding)
    if enc in ("16UC1", "mono16"):
        return _image_rows(msg, 1, np.uint16).astype(np.float32) * np.float32(scale_16uc1)
    if enc == "32FC1":
        depth = _image_rows(msg, 1, np.float32).astype(np.float32)
        return np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)
    raise _SkipMessage("unknown_depth_encoding", f"depth encoding {enc!r} is not supported (supported: "
                       f"{', '.join(DEPTH_ENCODINGS)}); record the driver's depth_to_rgb/image_raw topic")


def _stamp_ns(msg, fallback: int) -> int:
    stamp = msg.header.stamp
    t = int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
    return t if t > 0 else int(fallback)


# ---------------------------------------------------------------------------------------------
# Opening bags: AnyReader, or a sequential scan of a damaged bag
# ---------------------------------------------------------------------------------------------
def _default_typestore(path: Path, name: str):
    from rosbags.typesys import Stores, get_typestore

    if name == "auto":
        name = "ros1_noetic" if path.suffix == ".bag" or path.name.endswith(".bag.active") else "ros2_humble"
    return get_typestore(Stores.ROS1_NOETIC if name == "ros1_noetic" else Stores.ROS2_HUMBLE)


def _normalize_msgtype(name: str) -> str:
    parts = name.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else name


class _ScanError(Exception):
    """The file is not a bag of the expected kind at all."""


def _truncated_sqlite(path: Path) -> str | None:
    """A reason when a ROS2 bag's sqlite3 file is shorter than its header's page size x page count, else None."""
    files = [path] if path.suffix == ".db3" else sorted(path.glob("*.db3")) if path.is_dir() else []
    for db in files:
        try:
            with db.open("rb") as f:
                header = f.read(100)
        except OSError:
            continue
        if len(header) < 100 or not header.startswith(b"SQLite format 3\x00"):
            continue
        page_size = int.from_bytes(header[16:18], "big") or 65536
        if page_size == 1:
            page_size = 65536
        pages = int.from_bytes(header[28:32], "big")
        expected = page_size * pages
        actual = db.stat().st_size
        if pages and actual < expected:
            return f"{db.name} is {actual} bytes but its header says {expected} (truncated)"
    return None


class _BagStream:
    """One open bag: its topics, a typestore, and raw messages of chosen topics in time order."""

    def __init__(self, path: Path, default_typestore: str = "auto") -> None:
        from rosbags.highlevel import AnyReader

        self.path = path
        self.fault: str | None = None
        self.salvage_reason: str | None = None
        self._reader = None
        self._default = _default_typestore(path, default_typestore)
        self.is_ros1 = path.suffix == ".bag" or path.name.endswith(".bag.active")
        if not path.exists():
            raise InputError(f"bag {path} does not exist; pass a ROS1 .bag file or a ROS2 bag folder")
        try:
            reader = AnyReader([path], default_typestore=self._default)
            reader.open()
        except Exception as err:  # AnyReaderError, ReaderError, sqlite/yaml/struct errors of damaged files
            self.salvage_reason = f"{type(err).__name__}: {err}"
            self._open_salvage()
            return
        short = _truncated_sqlite(path)
        if short:  # sqlite reads a file cut inside its last page as complete, the missing bytes as zeros
            reader.close()
            self.salvage_reason = short
            self._open_salvage()
            return
        self._reader = reader
        self.is_ros1 = not reader.is2
        self.typestore = reader.typestore
        self.topics = {name: info.msgtype for name, info in reader.topics.items()}

    # -- salvage ----------------------------------------------------------------------------
    def _scanner_kind(self) -> tuple[str, Path]:
        p = self.path
        if p.is_file():
            with p.open("rb") as f:
                head = f.read(16)
            if head.startswith(b"#ROSBAG V2.0"):
                return "ros1", p
            if head.startswith(b"\x89MCAP"):
                return "mcap", p
            if head.startswith(b"SQLite format 3"):
                return "sqlite", p
            raise _ScanError(f"{p} is neither a ROS1 bag, an mcap file nor an sqlite3 file")
        for pattern, kind in (("*.mcap", "mcap"), ("*.db3", "sqlite")):
            files = sorted(p.glob(pattern))
            if files:
                if len(files) > 1:
                    log.warning("damaged bag %s has %d storage files; salvaging only %s", p, len(files), files[0].name)
                return kind, files[0]
        raise _ScanError(f"{p} holds no .mcap or .db3 storage file")

    def _open_salvage(self) -> None:
        try:
            kind, file = self._scanner_kind()
        except _ScanError as err:
            raise InputError(f"cannot read bag {self.path} ({self.salvage_reason}); {err}. Pass a ROS1 .bag file or a "
                             "ROS2 bag folder (metadata.yaml + .db3 or .mcap)") from None
        self._kind, self._file = kind, file
        self.is_ros1 = kind == "ros1"
        connections: dict[int, tuple[str, str, str, str]] = {}
        try:
            for event in self._scan(want=None, meta_only=True):
                if event[0] == "conn":
                    connections[event[1]] = event[2:]
        except _ScanError as err:
            raise InputError(f"cannot read bag {self.path} ({self.salvage_reason}); {err}") from None
        except Exception as err:  # damage inside the file: keep the topics found before it
            log.debug("scan of damaged bag %s stopped: %s", self.path, err)
        if not connections:
            raise InputError(f"bag {self.path} is damaged ({self.salvage_reason}) and no topic could be recovered from it; "
                             "re-record it, or repair it (`rosbag reindex` for ROS1, `ros2 bag reindex` for ROS2)")
        self._connections = connections
        self.topics = {topic: msgtype for topic, msgtype, _, _ in connections.values()}
        self.typestore = self._salvage_typestore(connections.values())
        log.debug("bag %s could not be opened normally (%s); reading it sequentially", self.path, self.salvage_reason)

    def _salvage_typestore(self, connections: Iterable[tuple[str, str, str, str]]):
        from rosbags.typesys import get_types_from_idl, get_types_from_msg

        store = self._default
        for _, msgtype, fmt, definition in connections:
            if msgtype in store.types or not definition:
                continue
            try:
                store.register(get_types_from_idl(definition) if fmt == "idl" else get_types_from_msg(definition, msgtype))
            except Exception as err:
                log.warning("message type %s of damaged bag %s could not be registered: %s", msgtype, self.path, err)
        return store

    def _scan(self, want: set[int] | None, meta_only: bool = False) -> Iterator[tuple]:
        scanner = {"ros1": _scan_ros1, "mcap": _scan_mcap, "sqlite": _scan_sqlite}[self._kind]
        yield from scanner(self._file, want, meta_only, self)

    # -- reading ----------------------------------------------------------------------------
    def deserialize(self, data: bytes, msgtype: str):
        """Deserialize a raw message with the bag's typestore."""
        if self.is_ros1:
            return self.typestore.deserialize_ros1(data, msgtype)
        return self.typestore.deserialize_cdr(data, msgtype)

    def messages(self, topics: Iterable[str]) -> Iterator[tuple[str, str, int, bytes]]:
        """(topic, msgtype, bag time ns, raw data) of the given topics in bag order; stops at damage (self.fault)."""
        topics = set(topics)
        try:
            if self._reader is not None:
                conns = [c for c in self._reader.connections if c.topic in topics]
                for conn, time_ns, data in self._reader.messages(connections=conns):
                    yield conn.topic, conn.msgtype, time_ns, data
            else:
                ids = {cid for cid, (topic, *_rest) in self._connections.items() if topic in topics}
                for event in self._scan(want=ids):
                    if event[0] == "msg":
                        topic, msgtype = self._connections[event[1]][:2]
                        yield topic, msgtype, event[2], event[3]
        except GeneratorExit:
            raise
        except Exception as err:
            self.fault = f"bag {self.path} is damaged ({type(err).__name__}: {err}); reading stopped there, the messages before it are kept"

    def close(self) -> None:
        """Close the underlying reader."""
        if self._reader is not None:
            try:
                self._reader.close()
            except Exception:  # already closed
                pass
            self._reader = None


def _read_exact(f, size: int) -> bytes | None:
    data = f.read(size)
    return data if len(data) == size else None


def _ros1_fields(blob: bytes) -> dict[str, bytes]:
    fields, pos = {}, 0
    while pos + 4 <= len(blob):
        (size,) = struct.unpack_from("<I", blob, pos)
        pos += 4
        name, _, value = blob[pos : pos + size].partition(b"=")
        fields[name.decode(errors="replace")] = value
        pos += size
    return fields


def _ros1_records(buf, stream: _BagStream) -> Iterator[tuple[dict[str, bytes], bytes]]:
    """(header fields, data) records from a file-like object; stops at the first incomplete record."""
    while True:
        raw = buf.read(4)
        if not raw:
            return
        if len(raw) < 4:
            stream.fault = f"bag {stream.path} ends inside a record (truncated); the messages before it are kept"
            return
        (hlen,) = struct.unpack("<I", raw)
        header = _read_exact(buf, hlen)
        dlen_raw = _read_exact(buf, 4) if header is not None else None
        if header is None or dlen_raw is None:
            stream.fault = f"bag {stream.path} ends inside a record (truncated); the messages before it are kept"
            return
        (dlen,) = struct.unpack("<I", dlen_raw)
        data = buf.read(dlen)
        fields = _ros1_fields(header)
        if len(data) < dlen:
            stream.fault = f"bag {stream.path} ends inside a record (truncated); the messages before it are kept"
            if fields.get("op") == b"\x05" and fields.get("compression", b"none") == b"none":
                yield fields, data  # a partial uncompressed chunk: its complete records are usable
            return
        yield fields, data


def _scan_ros1(path: Path, want: set[int] | None, meta_only: bool, stream: _BagStream) -> Iterator[tuple]:
    """Sequential scan of a ROS1 bag without relying on its index: ('conn', id, topic, type, fmt, def) and ('msg', id, t, data)."""
    import bz2

    with path.open("rb") as f:
        if f.readline() != b"#ROSBAG V2.0\n":
            raise _ScanError(f"{path} is not a ROS1 v2.0 bag (file magic is invalid)")
        for fields, data in _ros1_records(f, stream):
            op = fields.get("op", b"\x00")[:1]
            if op != b"\x05":
                continue
            compression = fields.get("compression", b"none").decode()
            try:
                if compression == "bz2":
                    data = bz2.decompress(data)
                elif compression == "lz4":
                    import lz4.frame

                    data = lz4.frame.decompress(data)
            except Exception as err:
                stream.fault = f"bag {path}: a {compression} chunk could not be decompressed ({err}); reading stopped there"
                return
            sub = io.BytesIO(data)
            for rfields, rdata in _ros1_records(sub, stream):
                rop = rfields.get("op", b"\x00")[:1]
                if rop == b"\x07":
                    conn = struct.unpack("<I", rfields["conn"])[0]
                    info = _ros1_fields(rdata)
                    topic = rfields.get("topic", b"").decode()
                    yield ("conn", conn, topic if topic.startswith("/") else f"/{topic}", _normalize_msgtype(info.get("type", b"").decode()),
                           "msg", info.get("message_definition", b"").decode())
                elif rop == b"\x02" and not meta_only:
                    conn = struct.unpack("<I", rfields["conn"])[0]
                    if want is None or conn in want:
                        sec, nsec = struct.unpack("<II", rfields["time"])
                        yield ("msg", conn, sec * 1_000_000_000 + nsec, rdata)


def _scan_mcap(path: Path, want: set[int] | None, meta_only: bool, stream: _BagStream) -> Iterator[tuple]:
    """Sequential scan of an mcap file up to its end or first damage."""
    schemas: dict[int, tuple[str, str, str]] = {}

    def records(buf: bytes, top: bool) -> Iterator[tuple]:
        pos, n = 0, len(buf)
        while pos < n:
            if pos + 9 > n:
                stream.fault = f"bag {path} ends inside a record (truncated); the messages before it are kept"
                return
            op = buf[pos]
            (length,) = struct.unpack_from("<Q", buf, pos + 1)
            body = buf[pos + 9 : pos + 9 + length]
            pos += 9 + length
            complete = len(body) == length
            if op == 0x06:  # chunk
                if len(body) < 32:
                    stream.fault = f"bag {path} ends inside a chunk (truncated); the messages before it are kept"
                    return
                _, _, usize, _ = struct.unpack_from("<QQQI", body, 0)
                (clen,) = struct.unpack_from("<I", body, 28)
                compression = body[32 : 32 + clen].decode()
                (rlen,) = struct.unpack_from("<Q", body, 32 + clen)
                payload = body[40 + clen : 40 + clen + rlen]
                if compression:
                    if not complete or len(payload) < rlen:
                        stream.fault = f"bag {path} ends inside a compressed chunk (truncated); the messages before it are kept"
                        return
                    payload = _mcap_decompress(payload, compression, usize)
                yield from records(payload, False)
                if not complete:
                    stream.fault = f"bag {path} ends inside a chunk (truncated); the messages before it are kept"
                    return
                continue
            if not complete:
                stream.fault = f"bag {path} ends inside a record (truncated); the messages before it are kept"
                return
            if op == 0x03:
                (sid,) = struct.unpack_from("<H", body, 0)
                name, p = _mcap_string(body, 2)
                enc, p = _mcap_string(body, p)
                data, _ = _mcap_string(body, p)
                schemas[sid] = (name, enc, data)
            elif op == 0x04:
                cid, sid = struct.unpack_from("<HH", body, 0)
                topic, _ = _mcap_string(body, 4)
                topic = topic if topic.startswith("/") else f"/{topic}"
                name, enc, data = schemas.get(sid, ("", "", ""))
                yield ("conn", cid, topic, name, "idl" if "idl" in enc else "msg", data)
            elif op == 0x05 and not meta_only:
                cid, _, log_time, _ = struct.unpack_from("<HIQQ", body, 0)
                if want is None or cid in want:
                    yield ("msg", cid, log_time, body[22:])
            elif op == 0x02 and top:  # footer
                return

    with path.open("rb") as f:
        if f.read(8) != b"\x89MCAP0\r\n":
            raise _ScanError(f"{path} is not an mcap file (magic is invalid)")
        content = f.read()
    yield from records(content, True)


def _mcap_string(buf: bytes, pos: int) -> tuple[str, int]:
    (n,) = struct.unpack_from("<I", buf, pos)
    return buf[pos + 4 : pos + 4 + n].decode(errors="replace"), pos + 4 + n


def _mcap_decompress(data: bytes, compression: str, size: int) -> bytes:
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(data)
    if compression == "zstd":
        try:
            from compression import zstd  # Python 3.14
        except ImportError:
            from backports import zstd
        return zstd.decompress(data)
    raise _ScanError(f"unsupported mcap chunk compression {compression!r}")


def _scan_sqlite(path: Path, want: set[int] | None, meta_only: bool, stream: _BagStream) -> Iterator[tuple]:
    """Read a damaged rosbag2 sqlite3 file: a copy padded to its declared size, read row by row up to the damage.

    When the file was short (truncated), the last message read of each topic is dropped: its
    final page may be missing and read as zeros.
    """
    with path.open("rb") as f:
        header = f.read(100)
    if not header.startswith(b"SQLite format 3"):
        raise _ScanError(f"{path} is not an sqlite3 file")
    page_size = struct.unpack(">H", header[16:18])[0]
    page_size = 65536 if page_size == 1 else page_size
    declared = page_size * struct.unpack(">I", header[28:32])[0]
    size = path.stat().st_size
    with tempfile.TemporaryDirectory(prefix="scanfleet-salvage-") as tmp:
        copy = Path(tmp) / path.name
        shutil.copyfile(path, copy)
        padded = declared > size
        if padded:
            with copy.open("r+b") as f:
                f.truncate(declared)
        con = sqlite3.connect(f"file:{copy}?mode=ro", uri=True)
        try:
            try:
                topics = con.execute("SELECT id, name, type FROM topics").fetchall()
            except sqlite3.DatabaseError as err:
                raise _ScanError(f"its topics table is unreadable ({err})") from None
            for tid, name, typ in topics:
                yield ("conn", int(tid), str(name), str(typ), "msg", "")
            if meta_only:
                return
            held: dict[int, tuple] = {}
            try:
                for tid, ts, data in con.execute("SELECT topic_id, timestamp, data FROM messages"):
                    if want is not None and tid not in want:
                        continue
                    if padded:
                        prev, held[tid] = held.get(tid), ("msg", int(tid), int(ts), bytes(data))
                        if prev is not None:
                            yield prev
                    else:
                        yield ("msg", int(tid), int(ts), bytes(data))
                if padded:
                    stream.fault = f"bag {path} is truncated; the last message of each topic was dropped, the messages before it are kept"
            except sqlite3.DatabaseError as err:
                stream.fault = f"bag {path} is damaged ({err}); the last message of each topic read was dropped, the messages before it are kept"
        finally:
            con.close()


# ---------------------------------------------------------------------------------------------
# Poses
# ---------------------------------------------------------------------------------------------
class PoseTrack:
    """T265 odometry samples of one robot and the camera pose at any time (slerp, within a tolerance)."""

    def __init__(self, times_ns: np.ndarray, poses_odom_t265: np.ndarray, start: np.ndarray, t265_to_camera: np.ndarray, tolerance_ns: int) -> None:
        """Samples sorted by time; start is world <- odom, t265_to_camera is t265 <- camera."""
        order = np.argsort(times_ns, kind="stable")
        self.times = np.asarray(times_ns, dtype=np.int64)[order]
        self.poses = np.asarray(poses_odom_t265, dtype=np.float64)[order]
        self.start = np.asarray(start, dtype=np.float64)
        self.t265_to_camera = np.asarray(t265_to_camera, dtype=np.float64)
        self.tolerance_ns = int(tolerance_ns)

    def t265_pose(self, time_ns: int) -> tuple[np.ndarray | None, str]:
        """(odom <- t265 pose, '') at a time, or (None, reason) with reason no_pose or pose_gap."""
        times, tol = self.times, self.tolerance_ns
        if len(times) == 0:
            return None, "no_pose"
        i = int(np.searchsorted(times, time_ns, side="left"))
        if i < len(times) and times[i] == time_ns:
            return self.poses[i], ""
        if i == 0 or i == len(times):
            j = 0 if i == 0 else len(times) - 1
            return (self.poses[j], "") if abs(int(times[j]) - time_ns) <= tol else (None, "no_pose")
        ta, tb = int(times[i - 1]), int(times[i])
        if time_ns - ta > tol or tb - time_ns > tol:
            return None, "pose_gap"
        return interpolate_pose(self.poses[i - 1], self.poses[i], (time_ns - ta) / (tb - ta)), ""

    def camera_pose(self, time_ns: int) -> tuple[np.ndarray | None, str]:
        """(world <- camera pose, '') at a time, or (None, reason)."""
        pose, reason = self.t265_pose(time_ns)
        if pose is None:
            return None, reason
        return self.start @ pose @ self.t265_to_camera, ""


def _odometry_pose(msg) -> np.ndarray:
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    quat = np.array([q.w, q.x, q.y, q.z], dtype=np.float64)
    norm = np.linalg.norm(quat)
    if not np.isfinite(norm) or norm < 1e-9:
        raise _SkipMessage("corrupt_message", "odometry orientation is not a valid quaternion")
    return pose_from_translation_quat(np.array([p.x, p.y, p.z], dtype=np.float64), quat / norm)


# ---------------------------------------------------------------------------------------------
# The frame source
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _RobotStream:
    path: Path
    robot: int
    namespace: str
    color_topic: str
    depth_topic: str
    info_topic: str
    odom_topic: str
    start: np.ndarray
    t265_to_camera: np.ndarray


class BagFrameSource:
    """Frames of one or several robots from ROS1 / ROS2 bags, in time order (iterate it, or use `grouped`)."""

    def __init__(
        self,
        paths: str | Path | Sequence[str | Path],
        config: BagConfig | None = None,
        *,
        robots_from_namespaces: bool | None = None,
        start_transforms: Mapping[int, np.ndarray] | None = None,
    ) -> None:
        """Open the bags and check their topics. Several paths: one robot each (or namespaced robots in each)."""
        self.paths = [Path(p) for p in ([paths] if isinstance(paths, (str, Path)) else paths)]
        if not self.paths:
            raise InputError("BagFrameSource got no bag paths; pass a .bag file or a ROS2 bag folder")
        self.config = config or BagConfig()
        self.config.validate()
        self.robots_from_namespaces = self.config.robots_from_namespaces if robots_from_namespaces is None else robots_from_namespaces
        self.start_transforms = {int(k): np.asarray(v, dtype=np.float64) for k, v in (start_transforms or {}).items()}
        self.report = ReadReport()
        self._streams = self._plan()

    @property
    def robots(self) -> list[int]:
        """Robot ids in this source."""
        return [s.robot for s in self._streams]

    def with_start_transforms(self, transforms: Mapping[int, np.ndarray]) -> "BagFrameSource":
        """A new source over the same bags with these start transforms (world <- odom) per robot."""
        merged = {**self.start_transforms, **{int(k): np.asarray(v) for k, v in transforms.items()}}
        return BagFrameSource(self.paths, self.config, robots_from_namespaces=self.robots_from_namespaces, start_transforms=merged)

    # -- planning ---------------------------------------------------------------------------
    def _list_topics(self, path: Path) -> dict[str, str]:
        stream = _BagStream(path, self.config.default_typestore)
        try:
            if stream.salvage_reason:
                self.report.warn(f"bag {path} could not be opened normally ({stream.salvage_reason}); reading it sequentially, "
                                 "messages up to the damage are kept. Repair it with `rosbag reindex` (ROS1) or "
                                 "`ros2 bag reindex` (ROS2) for a full read")
            return dict(stream.topics)
        finally:
            stream.close()

    def _plan(self) -> list[_RobotStream]:
        cfg = self.config
        topics_by_path = {p: self._list_topics(p) for p in self.paths}
        entries: list[tuple[Path, RobotBagConfig]] = []
        if self.robots_from_namespaces:
            found: list[tuple[Path, str]] = []
            for path, topics in topics_by_path.items():
                namespaces = discover_namespaces(topics, cfg.topics)
                if not namespaces:
                    raise InputError(f"bag {path}: no robot namespaces found (looked for <ns>/{cfg.topics.color} or "
                                     f"<ns>/{cfg.topics.color_compressed}); topics are: {_topic_list(topics)}. "
                                     "Turn robots_from_namespaces off for a single robot, or set bags.topics.color")
                found += [(path, ns) for ns in namespaces]
            ids = _ids_from_namespaces([ns for _, ns in found])
            entries = [(path, cfg.robot_config(rid, namespace=ns)) for (path, ns), rid in zip(found, ids)]
        elif cfg.robots:
            if len(self.paths) == 1:
                entries = [(self.paths[0], r) for r in cfg.robots]
            elif len(self.paths) == len(cfg.robots):
                entries = list(zip(self.paths, cfg.robots))
            else:
                raise InputError(f"{len(self.paths)} bag paths but {len(cfg.robots)} robots in bags.robots; list one robot per "
                                 "path, or pass one bag with namespaced robots")
        else:
            entries = [(path, cfg.robot_config(i)) for i, path in enumerate(self.paths)]
        ids = [e.robot for _, e in entries]
        if len(set(ids)) != len(ids):
            raise InputError(f"robot ids {ids} are not unique; give each robot its own id in bags.robots")
        return [self._robot_stream(path, entry, topics_by_path[path]) for path, entry in entries]

    def _robot_stream(self, path: Path, entry: RobotBagConfig, topics: dict[str, str]) -> _RobotStream:
        ns, tm = entry.namespace, entry.topics
        color = resolve_topic(ns, tm.color)
        if color not in topics:
            compressed = resolve_topic(ns, tm.color_compressed)
            if compressed not in topics:
                raise InputError(f"bag {path}: robot {entry.robot} has no colour topic ({color} or {compressed}); topics are: "
                                 f"{_topic_list(topics)}. Record the Azure Kinect colour topic, or set the robot's topics.color"
                                 + ("; for namespaced robots pass robots_from_namespaces=True" if _has_namespaced(topics, tm) else ""))
            color = compressed
        needed = {"depth": resolve_topic(ns, tm.depth), "camera_info": resolve_topic(ns, tm.camera_info), "odometry": resolve_topic(ns, tm.odometry)}
        for kind, topic in needed.items():
            if topic not in topics:
                raise InputError(f"bag {path}: robot {entry.robot} has no {kind} topic {topic}; topics are: {_topic_list(topics)}. "
                                 f"Record it (see the README's topic list), or set the robot's topics.{kind}")
        start = self.start_transforms.get(entry.robot, entry.start.matrix())
        return _RobotStream(path, entry.robot, _norm_ns(ns), color, needed["depth"], needed["camera_info"], needed["odometry"],
                            np.asarray(start, dtype=np.float64), self.config.extrinsic_for(entry))

    # -- reading ----------------------------------------------------------------------------
    def __iter__(self) -> Iterator[Frame]:
        """Frames of all robots in time order (ties by robot id); fills self.report."""
        self.report = ReadReport(warnings=list(self.report.warnings))
        generators = [self._robot_frames(s) for s in self._streams]
        index = 0
        try:
            for frame in heapq.merge(*generators, key=lambda f: (f.time_ns, f.robot)):
                frame.frame_index = index
                index += 1
                self.report.frames[frame.robot] += 1
                yield frame
        finally:
            for gen in generators:
                gen.close()
        if index == 0:
            raise InputError(f"the bags gave no frames: {self.report.summary()}. "
                             + ("; ".join(self.report.warnings[-3:]) if self.report.warnings else "Check the topics and tolerances"))
        log.info("bag replay: %s", self.report.summary())

    def frames(self) -> list[Frame]:
        """All frames as a list (reads the whole bag)."""
        return list(self)

    def camera_tracks(self) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        """Per robot the recorded camera trajectory from odometry alone (no image decoded): times (ns), world <- camera poses."""
        tracks = {}
        for rs in self._streams:
            stream = _BagStream(rs.path, self.config.default_typestore)
            try:
                track, _ = self._read_odometry_and_info(stream, rs)
            finally:
                stream.close()
            tracks[rs.robot] = (track.times, rs.start @ track.poses @ rs.t265_to_camera)
        return tracks

    def grouped(self, iteration_seconds: float | None = None, frames_per_iteration: int | None = None) -> Iterator[list[Frame]]:
        """Frames grouped into iterations in time order (see group_frames)."""
        return group_frames(self, iteration_seconds=iteration_seconds, frames_per_iteration=frames_per_iteration)

    def _robot_frames(self, rs: _RobotStream) -> Iterator[Frame]:
        cfg, report = self.config, self.report
        stream = _BagStream(rs.path, cfg.default_typestore)
        try:
            track, infos = self._read_odometry_and_info(stream, rs)
            report.fault(stream.fault)
            stream.fault = None
            yield from self._pair_images(stream, rs, track, infos)
            report.fault(stream.fault)
        finally:
            stream.close()

    def _read_odometry_and_info(self, stream: _BagStream, rs: _RobotStream) -> tuple[PoseTrack, list[tuple[int, CameraModel]]]:
        times, poses, infos = [], [], []
        for topic, msgtype, time_ns, data in stream.messages([rs.odom_topic, rs.info_topic]):
            try:
                msg = stream.deserialize(data, msgtype)
                if topic == rs.odom_topic:
                    poses.append(_odometry_pose(msg))
                    times.append(_stamp_ns(msg, time_ns))
                else:
                    model = camera_model_from_msg(msg)
                    if not infos or infos[-1][1] != model:
                        infos.append((_stamp_ns(msg, time_ns), model))
            except _SkipMessage as skip:
                self.report.skip(*skip.args)
            except Exception as err:  # deserialization of a damaged message
                self.report.skip("corrupt_message", f"robot {rs.robot}: a {topic} message could not be decoded ({err})")
        if not times:
            raise InputError(f"bag {rs.path}: robot {rs.robot}'s odometry topic {rs.odom_topic} has no readable messages; "
                             "record the T265's /camera/odom/sample")
        if not infos:
            raise InputError(f"bag {rs.path}: robot {rs.robot}'s camera_info topic {rs.info_topic} has no readable messages; "
                             "record the Azure Kinect's rgb/camera_info")
        gaps = np.diff(np.sort(np.asarray(times)))
        tol_ns = int(self.config.pose_tolerance_s * 1e9)
        if len(gaps) and gaps.max() > 2 * tol_ns:
            self.report.warn(f"robot {rs.robot}: odometry has {int((gaps > 2 * tol_ns).sum())} gap(s) longer than "
                             f"{2 * self.config.pose_tolerance_s:.3f} s (longest {gaps.max() / 1e9:.3f} s); frames in them are dropped")
        for _, model in infos:
            if model.has_distortion:
                self.report.warn(f"robot {rs.robot}: camera_info has {model.distortion_model} distortion"
                                 + ("; undistorting colour (bilinear) and depth (nearest) on ingest" if self.config.undistort else "; bags.undistort is off, images are used as they are"))
                break
        track = PoseTrack(np.asarray(times), np.stack(poses), rs.start, rs.t265_to_camera, tol_ns)
        return track, sorted(infos, key=lambda x: x[0])

    def _pair_images(self, stream: _BagStream, rs: _RobotStream, track: PoseTrack, infos: list[tuple[int, CameraModel]]) -> Iterator[Frame]:
        """Pair colour and depth by header stamp, attach pose and intrinsics, undistort; yields in colour time order."""
        tol = int(self.config.color_depth_tolerance_s * 1e9)
        horizon = tol + 1_000_000_000  # a colour image waits at most this long (stream time) for its depth
        colors: list[tuple] = []  # (header stamp ns, msgtype, deserialized message), sorted by stamp
        depths: list[tuple] = []
        latest_depth = latest_any = -(2**62)
        undistorters: dict[CameraModel, Undistorter] = {}
        report = self.report

        def header_stamp(msgtype: str, data: bytes, fallback: int):
            msg = stream.deserialize(data, msgtype)
            return _stamp_ns(msg, fallback), msg

        def ready(final: bool) -> Iterator[Frame]:
            while colors:
                tc = colors[0][0]
                if not final and latest_depth < tc + tol and latest_any < tc + horizon:
                    return
                while depths and depths[0][0] < tc - tol:
                    depths.pop(0)
                    report.skip("depth_without_color", f"robot {rs.robot}: depth images without a colour image within "
                                f"{self.config.color_depth_tolerance_s} s are dropped")
                color = colors.pop(0)
                best = None
                for j, d in enumerate(depths):
                    if d[0] > tc + tol:
                        break
                    if best is None or abs(d[0] - tc) < abs(depths[best][0] - tc):
                        best = j
                if best is None:
                    report.skip("no_depth", f"robot {rs.robot}: colour images without a depth image within "
                                f"{self.config.color_depth_tolerance_s} s are dropped")
                    continue
                depth = depths.pop(best)
                frame = self._make_frame(rs, track, infos, undistorters, color, depth)
                if frame is not None:
                    yield frame

        for topic, msgtype, time_ns, data in stream.messages([rs.color_topic, rs.depth_topic]):
            try:
                stamp, msg = header_stamp(msgtype, data, time_ns)
            except Exception as err:
                report.skip("corrupt_message", f"robot {rs.robot}: a {topic} message could not be decoded ({err})")
                continue
            latest_any = max(latest_any, stamp)
            target = colors if topic == rs.color_topic else depths
            if topic == rs.depth_topic:
                latest_depth = max(latest_depth, stamp)
            _insort(target, (stamp, msgtype, msg))
            yield from ready(False)
        yield from ready(True)
        for _ in depths:
            report.skip("depth_without_color")

    def _make_frame(self, rs: _RobotStream, track: PoseTrack, infos, undistorters, color, depth) -> Frame | None:
        report, cfg = self.report, self.config
        time_ns = color[0]
        pose, reason = track.camera_pose(time_ns)
        if pose is None:
            report.skip(reason, f"robot {rs.robot}: frames without odometry within {cfg.pose_tolerance_s} s are dropped "
                        "(raise bags.pose_tolerance_s if the T265 publishes slower)")
            return None
        try:
            rgb = decode_color(color[2])
            dep = decode_depth(depth[2], cfg.depth_16uc1_scale)
        except _SkipMessage as skip:
            report.skip(*skip.args)
            return None
        model = infos[0][1]
        for t, m in infos:
            if t <= time_ns + int(cfg.color_depth_tolerance_s * 1e9):
                model = m
        if rgb.shape[:2] != dep.shape or rgb.shape[:2] != (model.height, model.width):
            report.skip("size_mismatch", f"robot {rs.robot}: colour {rgb.shape[1]}x{rgb.shape[0]}, depth {dep.shape[1]}x{dep.shape[0]} "
                        f"and camera_info {model.width}x{model.height} differ; record depth_to_rgb (registered) depth")
            return None
        if model.has_distortion and cfg.undistort:
            und = undistorters.get(model)
            if und is None:
                und = undistorters[model] = Undistorter(model)
            rgb, dep = und.color(rgb), und.depth(dep)
            intr = model.rectified_intrinsics()
        else:
            intr = intrinsics_from_ros_k(model.width, model.height, model.k)
        return Frame(robot=rs.robot, time_ns=int(time_ns), pose=pose, intrinsics=intr, rgb=rgb, depth=dep.astype(np.float32, copy=False))


def _insort(items: list, item: tuple) -> None:
    """Insert keeping items sorted by their first element (stable; the common case appends)."""
    i = len(items)
    while i > 0 and items[i - 1][0] > item[0]:
        i -= 1
    items.insert(i, item)


def _topic_list(topics: Mapping[str, str], limit: int = 12) -> str:
    names = sorted(topics)
    return ", ".join(names[:limit]) + (f", ... ({len(names)} in all)" if len(names) > limit else "") if names else "(none)"


def _has_namespaced(topics: Mapping[str, str], tm: TopicMap) -> bool:
    return bool(discover_namespaces(topics, tm)) and "" not in discover_namespaces(topics, tm)


def discover_namespaces(topics: Iterable[str], topic_map: TopicMap | None = None) -> list[str]:
    """Namespaces with a colour topic (`/tb0/rgb/image_raw` -> `/tb0`), sorted; '' for a robot at the root."""
    tm = topic_map or TopicMap()
    found = set()
    for topic in topics:
        for rel in (tm.color, tm.color_compressed):
            if rel.startswith("/"):
                continue
            suffix = "/" + rel.strip("/")
            if topic.endswith(suffix):
                found.add(_norm_ns(topic[: -len(suffix)]))
    # a compressed topic's namespace would end with the raw colour name; drop those duplicates
    return sorted(found)


def _ids_from_namespaces(namespaces: list[str]) -> list[int]:
    """Robot ids from namespaces' trailing numbers (`/tb3` -> 3) when unique, else their order."""
    nums = [re.search(r"(\d+)$", ns) for ns in namespaces]
    if all(nums):
        ids = [int(m.group(1)) for m in nums]
        if len(set(ids)) == len(ids):
            return ids
    return list(range(len(namespaces)))


# ---------------------------------------------------------------------------------------------
# Grouping and start transforms
# ---------------------------------------------------------------------------------------------
def group_frames(frames: Iterable[Frame], iteration_seconds: float | None = None, frames_per_iteration: int | None = None) -> Iterator[list[Frame]]:
    """Group time-ordered frames into iterations: by time windows of iteration_seconds from the first frame, or by count.

    Windows without frames are skipped; frames_per_iteration counts frames of all robots together.
    """
    if (iteration_seconds is None) == (frames_per_iteration is None):
        raise InputError("group frames either by iteration_seconds or by frames_per_iteration (exactly one of them)")
    if iteration_seconds is not None and iteration_seconds <= 0 or frames_per_iteration is not None and frames_per_iteration < 1:
        raise InputError("iteration_seconds must be positive and frames_per_iteration at least 1")
    group: list[Frame] = []
    t0: int | None = None
    current = 0
    last_t = None
    for frame in frames:
        if last_t is not None and frame.time_ns < last_t:
            raise InputError(f"frames are not in time order ({frame.time_ns} ns after {last_t} ns); sort them before grouping")
        last_t = frame.time_ns
        if frames_per_iteration is not None:
            group.append(frame)
            if len(group) == frames_per_iteration:
                yield group
                group = []
            continue
        if t0 is None:
            t0 = frame.time_ns
        window = int((frame.time_ns - t0) // int(iteration_seconds * 1e9))
        if window != current and group:
            yield group
            group = []
        current = window
        group.append(frame)
    if group:
        yield group


@dataclass(frozen=True)
class StartTransformEstimate:
    """A robot's estimated start transform (world <- odom) and the ICP residual."""

    robot: int
    transform: np.ndarray
    fitness: float
    """Fraction of the robot's points with a correspondence within max_correspondence_m."""
    inlier_rmse: float
    """RMS point-to-point distance (metres) of those correspondences (includes the clouds' sampling spacing)."""
    plane_rmse: float = 0.0
    """RMS point-to-plane distance (metres) of those correspondences: the alignment residual on surfaces."""
    reference: bool = False
    """True for the robot that defines the world (its configured start transform is kept)."""


def estimate_start_transforms(
    source: BagFrameSource,
    *,
    reference_points: np.ndarray | None = None,
    frames_per_robot: int = 5,
    voxel_size: float = 0.05,
    max_correspondence_m: float = 0.25,
    initial: Mapping[int, np.ndarray] | None = None,
    stride: int = 4,
) -> dict[int, StartTransformEstimate]:
    """Register each robot's first depth frames against a reference cloud with Open3D point-to-plane ICP.

    The reference is `reference_points` (N, 3) in the world (a map) if given, else the first
    robot's first frames placed with its configured start transform. Initial guesses are
    `initial` or the configured start transforms; ICP refines them, so they must be within about
    max_correspondence_m and 20 degrees. Returns per robot the transform, fitness and inlier RMSE.
    """
    import open3d as o3d

    initial = {int(k): np.asarray(v, dtype=np.float64) for k, v in (initial or {}).items()}
    configured = {s.robot: s.start for s in source._streams}
    odom_source = BagFrameSource(source.paths, source.config, robots_from_namespaces=source.robots_from_namespaces,
                                 start_transforms={r: np.eye(4) for r in configured})
    clouds: dict[int, list[np.ndarray]] = {r: [] for r in configured}
    counts = Counter()
    frames_iter = iter(odom_source)
    try:
        for frame in frames_iter:
            if counts[frame.robot] < frames_per_robot:
                pts, _ = backproject(frame.depth, frame.intrinsics, frame.pose, stride=stride)
                clouds[frame.robot].append(pts)
                counts[frame.robot] += 1
            if all(counts[r] >= frames_per_robot for r in configured):
                break
    finally:
        frames_iter.close()

    def cloud(points: np.ndarray):
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
        pc = pc.voxel_down_sample(voxel_size)
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=voxel_size * 4, max_nn=30))
        return pc

    robots = sorted(configured)
    for r in robots:
        if not clouds[r]:
            raise InputError(f"robot {r} has no frames with depth to register; check its topics and odometry")
    results: dict[int, StartTransformEstimate] = {}
    if reference_points is None:
        ref = robots[0]
        target_pts = np.concatenate(clouds[ref]) @ configured[ref][:3, :3].T + configured[ref][:3, 3]
        results[ref] = StartTransformEstimate(ref, configured[ref].copy(), 1.0, 0.0, reference=True)
        to_register = robots[1:]
    else:
        target_pts = np.asarray(reference_points, dtype=np.float64).reshape(-1, 3)
        to_register = robots
    target = cloud(target_pts)
    if len(target.points) < 10:
        raise InputError("the reference cloud has fewer than 10 points after downsampling; give a denser map or more frames")
    for r in to_register:
        src = cloud(np.concatenate(clouds[r]))
        init = initial.get(r, configured[r])
        result = o3d.pipelines.registration.registration_icp(
            src, target, max_correspondence_m, init,
            o3d.pipelines.registration.TransformationEstimationPointToPlane(),
            o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=60))
        transform = np.asarray(result.transformation).copy()
        corr = np.asarray(result.correspondence_set)
        plane_rmse = 0.0
        if len(corr):
            moved = np.asarray(src.points)[corr[:, 0]] @ transform[:3, :3].T + transform[:3, 3]
            offsets = moved - np.asarray(target.points)[corr[:, 1]]
            plane_rmse = float(np.sqrt(np.mean(np.sum(offsets * np.asarray(target.normals)[corr[:, 1]], axis=1) ** 2)))
        results[r] = StartTransformEstimate(r, transform, float(result.fitness), float(result.inlier_rmse), plane_rmse)
        log.info("robot %d start transform by ICP: fitness %.3f, inlier RMSE %.4f m, point-to-plane RMSE %.4f m",
                 r, result.fitness, result.inlier_rmse, plane_rmse)
        if result.fitness < 0.3:
            log.warning("robot %d: ICP fitness %.2f is low; the start transform may be wrong (give a closer initial guess)", r, result.fitness)
    return results
