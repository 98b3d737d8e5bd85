"""Write frames into ROS1 / ROS2 bags with the topics of the Azure Kinect ROS driver and a RealSense T265.

The reader (`scanfleet.datasets.bags`) gives the frames back: colour, registered depth and
camera_info per frame, and T265-style odometry from which the camera pose is recovered. The
odometry is the camera pose with the inverse start transform and the inverse extrinsic applied:

    pose_t265 (odom <- t265) = inv(start) @ pose_camera @ inv(T_t265_camera)

Camera matrices follow ROS (pixel centres at integer coordinates); scanfleet's Intrinsics put pixel
centres at +0.5, so cx_ros = cx - 0.5 (see `ros_k_from_intrinsics`).
"""

from __future__ import annotations

import functools
import io
import logging
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np
from PIL import Image

from scanfleet.datasets.bag_config import BagConfig, resolve_topic
from scanfleet.errors import InputError
from scanfleet.frames import Frame
from scanfleet.geometry import Intrinsics, invert_pose, pose_to_translation_quat, quat_to_matrix, matrix_to_quat

log = logging.getLogger(__name__)

BAG_FORMATS = ("ros1", "ros2-sqlite3", "ros2-mcap")
COLOR_ENCODINGS = ("bgra8", "rgb8", "bgr8", "png", "jpeg")
DEPTH_ENCODINGS = ("16UC1", "32FC1")
COLOR_FRAME_ID = "rgb_camera_link"
ODOM_FRAME_ID = "camera_odom_frame"
POSE_FRAME_ID = "camera_pose_frame"

_IMAGE = "sensor_msgs/msg/Image"
_COMPRESSED = "sensor_msgs/msg/CompressedImage"
_CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
_ODOMETRY = "nav_msgs/msg/Odometry"


@functools.lru_cache(maxsize=2)
def _typestore(ros1: bool):
    """The writer's message types (ROS1 Noetic or ROS2 Humble); cached, its serializers compile once per process."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)


def ros_k_from_intrinsics(intr: Intrinsics) -> np.ndarray:
    """Row-major 3x3 ROS camera matrix (9,) of scanfleet intrinsics (principal point shifted by -0.5 px)."""
    return np.array([intr.fx, 0.0, intr.cx - 0.5, 0.0, intr.fy, intr.cy - 0.5, 0.0, 0.0, 1.0])


def intrinsics_from_ros_k(width: int, height: int, k: Sequence[float]) -> Intrinsics:
    """scanfleet Intrinsics of a row-major ROS camera matrix (principal point shifted by +0.5 px)."""
    k = np.asarray(k, dtype=np.float64).reshape(-1)
    return Intrinsics(int(width), int(height), float(k[0]), float(k[4]), float(k[2]) + 0.5, float(k[5]) + 0.5)


def default_namespaces(robots: Iterable[int]) -> dict[int, str]:
    """Namespaces the writer uses by default: none for a single robot, `/tb<id>` for several."""
    ids = sorted(set(robots))
    return {ids[0]: ""} if len(ids) == 1 else {r: f"/tb{r}" for r in ids}


class BagWriter:
    """Writes colour, registered depth, camera_info and T265 odometry topics into a new bag (context manager)."""

    def __init__(
        self,
        path: str | Path,
        format: str = "ros1",
        *,
        config: BagConfig | None = None,
        namespaces: Mapping[int, str] | None = None,
        color_encoding: str = "bgra8",
        depth_encoding: str = "16UC1",
        overwrite: bool = False,
    ) -> None:
        """Prepare a writer; `namespaces` maps robot id -> namespace (default: the config's or `/tb<id>`)."""
        if format not in BAG_FORMATS:
            raise InputError(f"bag format {format!r} is not one of {', '.join(BAG_FORMATS)}")
        if color_encoding not in COLOR_ENCODINGS:
            raise InputError(f"colour encoding {color_encoding!r} is not one of {', '.join(COLOR_ENCODINGS)}")
        if depth_encoding not in DEPTH_ENCODINGS:
            raise InputError(f"depth encoding {depth_encoding!r} is not one of {', '.join(DEPTH_ENCODINGS)}")
        self.path = Path(path)
        self.format = format
        self.config = config or BagConfig()
        self.config.validate()
        self.namespaces = dict(namespaces) if namespaces is not None else None
        self.color_encoding = color_encoding
        self.depth_encoding = depth_encoding
        self.is_ros1 = format == "ros1"
        self.typestore = _typestore(self.is_ros1)
        if self.path.exists():
            if not overwrite:
                raise InputError(f"{self.path} exists already; choose a new path or pass overwrite=True")
            _remove_path(self.path)
        self._writer = None
        self._connections: dict[str, object] = {}
        self._seq: dict[str, int] = {}
        self.message_count = 0

    # -- lifecycle -------------------------------------------------------------------------
    def open(self) -> "BagWriter":
        """Create the bag on disk."""
        if self.is_ros1:
            from rosbags.rosbag1 import Writer as Writer1

            self._writer = Writer1(self.path)
        else:
            from rosbags.rosbag2 import StoragePlugin, Writer as Writer2

            plugin = StoragePlugin.MCAP if self.format == "ros2-mcap" else StoragePlugin.SQLITE3
            self._writer = Writer2(self.path, version=8, storage_plugin=plugin)
        self._writer.open()
        return self

    def close(self) -> None:
        """Finish the bag (writes the index / metadata)."""
        if self._writer is not None:
            self._writer.close()
            self._writer = None
            log.info("wrote %d messages to %s (%s)", self.message_count, self.path, self.format)

    def __enter__(self) -> "BagWriter":
        return self.open()

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()

    # -- topics ----------------------------------------------------------------------------
    def namespace(self, robot: int) -> str:
        """Namespace of a robot's topics."""
        if self.namespaces is not None:
            if robot not in self.namespaces:
                raise InputError(f"robot {robot} has no namespace in the writer's namespaces {self.namespaces}; add it")
            return self.namespaces[robot]
        for entry in self.config.robots:
            if entry.robot == robot:
                return entry.namespace
        return f"/tb{robot}"

    def topic(self, robot: int, kind: str) -> str:
        """Full topic name of kind (color, color_compressed, depth, camera_info, odometry) for a robot."""
        cfg = self.config.robot_config(robot)
        return resolve_topic(self.namespace(robot), getattr(cfg.topics, kind))

    def _connection(self, topic: str, msgtype: str):
        if self._writer is None:
            raise InputError("the bag writer is not open; use it as a context manager (with BagWriter(...) as w:)")
        conn = self._connections.get(topic)
        if conn is None:
            conn = self._writer.add_connection(topic, msgtype, typestore=self.typestore)
            self._connections[topic] = conn
        return conn

    def _header(self, topic: str, time_ns: int, frame_id: str):
        types = self.typestore.types
        stamp = types["builtin_interfaces/msg/Time"](sec=int(time_ns // 1_000_000_000), nanosec=int(time_ns % 1_000_000_000))
        if self.is_ros1:
            seq = self._seq.get(topic, 0)
            self._seq[topic] = seq + 1
            return types["std_msgs/msg/Header"](seq=seq, stamp=stamp, frame_id=frame_id)
        return types["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)

    def _write(self, topic: str, msgtype: str, time_ns: int, msg) -> None:
        conn = self._connection(topic, msgtype)
        data = self.typestore.serialize_ros1(msg, msgtype) if self.is_ros1 else self.typestore.serialize_cdr(msg, msgtype)
        self._writer.write(conn, int(time_ns), data)
        self.message_count += 1

    # -- messages --------------------------------------------------------------------------
    def write_image(self, robot: int, time_ns: int, kind: str, pixels: np.ndarray, encoding: str) -> None:
        """Write a raw sensor_msgs/Image on the robot's `kind` topic (color or depth) with the given encoding."""
        pixels = np.ascontiguousarray(pixels)
        height, width = pixels.shape[:2]
        big_endian = pixels.dtype.byteorder == ">" or (pixels.dtype.byteorder == "=" and np.little_endian is False)
        topic = self.topic(robot, kind)
        msg = self.typestore.types[_IMAGE](
            header=self._header(topic, time_ns, COLOR_FRAME_ID), height=height, width=width, encoding=encoding,
            is_bigendian=int(big_endian), step=int(pixels.strides[0]), data=pixels.reshape(-1).view(np.uint8))
        self._write(topic, _IMAGE, time_ns, msg)

    def write_compressed_color(self, robot: int, time_ns: int, rgb: np.ndarray, fmt: str = "png") -> None:
        """Write a sensor_msgs/CompressedImage (png or jpeg) on the robot's compressed colour topic."""
        buf = io.BytesIO()
        Image.fromarray(np.ascontiguousarray(rgb, dtype=np.uint8)).save(buf, format="PNG" if fmt == "png" else "JPEG", **({"compress_level": 1} if fmt == "png" else {"quality": 95, "subsampling": 0}))
        topic = self.topic(robot, "color_compressed")
        msg = self.typestore.types[_COMPRESSED](
            header=self._header(topic, time_ns, COLOR_FRAME_ID), format=f"rgb8; {fmt} compressed rgb8",
            data=np.frombuffer(buf.getvalue(), dtype=np.uint8))
        self._write(topic, _COMPRESSED, time_ns, msg)

    def write_color(self, robot: int, time_ns: int, rgb: np.ndarray) -> None:
        """Write a colour image (H, W, 3) uint8 RGB in the writer's colour encoding."""
        enc = self.color_encoding
        if enc in ("png", "jpeg"):
            self.write_compressed_color(robot, time_ns, rgb, enc)
            return
        rgb = np.asarray(rgb, dtype=np.uint8)
        if enc == "rgb8":
            pixels = rgb
        elif enc == "bgr8":
            pixels = rgb[..., ::-1]
        else:  # bgra8, the Azure Kinect driver's default
            pixels = np.concatenate([rgb[..., ::-1], np.full(rgb.shape[:2] + (1,), 255, np.uint8)], axis=-1)
        self.write_image(robot, time_ns, "color", pixels, enc)

    def write_depth(self, robot: int, time_ns: int, depth_m: np.ndarray) -> None:
        """Write depth (H, W) float32 metres (0 = invalid) in the writer's depth encoding."""
        depth = np.nan_to_num(np.asarray(depth_m, dtype=np.float32), nan=0.0, posinf=0.0, neginf=0.0)
        if self.depth_encoding == "16UC1":
            units = np.clip(np.round(depth / self.config.depth_16uc1_scale), 0, 65535).astype(np.uint16)
            self.write_image(robot, time_ns, "depth", units, "16UC1")
        else:
            self.write_image(robot, time_ns, "depth", depth, "32FC1")

    def write_camera_info(self, robot: int, time_ns: int, intr: Intrinsics, distortion: Sequence[float] = (0.0,) * 5,
                          distortion_model: str = "plumb_bob") -> None:
        """Write sensor_msgs/CameraInfo (ROS1 D,K,R,P or ROS2 d,k,r,p) for the robot's colour camera."""
        k = ros_k_from_intrinsics(intr)
        p = np.array([k[0], 0.0, k[2], 0.0, 0.0, k[4], k[5], 0.0, 0.0, 0.0, 1.0, 0.0])
        types = self.typestore.types
        topic = self.topic(robot, "camera_info")
        roi = types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        arrays = {"d": np.asarray(distortion, dtype=np.float64), "k": k, "r": np.eye(3).reshape(-1), "p": p}
        if self.is_ros1:
            arrays = {key.upper(): value for key, value in arrays.items()}
        msg = types[_CAMERA_INFO](header=self._header(topic, time_ns, COLOR_FRAME_ID), height=intr.height, width=intr.width,
                                  distortion_model=distortion_model, binning_x=0, binning_y=0, roi=roi, **arrays)
        self._write(topic, _CAMERA_INFO, time_ns, msg)

    def write_t265_odometry(self, robot: int, time_ns: int, pose_odom_t265: np.ndarray) -> None:
        """Write nav_msgs/Odometry: the T265 pose frame in its odometry frame (4x4)."""
        types = self.typestore.types
        t, q = pose_to_translation_quat(np.asarray(pose_odom_t265, dtype=np.float64))
        topic = self.topic(robot, "odometry")
        pose = types["geometry_msgs/msg/Pose"](
            position=types["geometry_msgs/msg/Point"](x=float(t[0]), y=float(t[1]), z=float(t[2])),
            orientation=types["geometry_msgs/msg/Quaternion"](x=float(q[1]), y=float(q[2]), z=float(q[3]), w=float(q[0])))
        zero3 = types["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
        msg = types[_ODOMETRY](
            header=self._header(topic, time_ns, ODOM_FRAME_ID), child_frame_id=POSE_FRAME_ID,
            pose=types["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
            twist=types["geometry_msgs/msg/TwistWithCovariance"](
                twist=types["geometry_msgs/msg/Twist"](linear=zero3, angular=zero3), covariance=np.zeros(36)))
        self._write(topic, _ODOMETRY, time_ns, msg)

    def t265_pose_of_camera(self, robot: int, pose_camera: np.ndarray) -> np.ndarray:
        """The T265 odometry pose (odom <- t265) that reads back as this camera-to-world pose."""
        cfg = self.config.robot_config(robot)
        return invert_pose(cfg.start.matrix()) @ np.asarray(pose_camera, dtype=np.float64) @ invert_pose(self.config.extrinsic_for(cfg))

    def write_camera_pose(self, robot: int, time_ns: int, pose_camera: np.ndarray) -> None:
        """Write T265 odometry that the reader turns back into this camera-to-world pose."""
        self.write_t265_odometry(robot, time_ns, self.t265_pose_of_camera(robot, pose_camera))

    def write_frame(self, frame: Frame, *, odometry: bool = True, distortion: Sequence[float] | None = None) -> None:
        """Write one frame: camera_info, colour, depth and (by default) odometry at the frame's time."""
        if odometry:
            self.write_camera_pose(frame.robot, frame.time_ns, frame.pose)
        self.write_camera_info(frame.robot, frame.time_ns, frame.intrinsics, distortion if distortion is not None else (0.0,) * 5)
        self.write_color(frame.robot, frame.time_ns, frame.rgb)
        self.write_depth(frame.robot, frame.time_ns, frame.depth)


def write_bag(
    frames: Iterable[Frame],
    path: str | Path,
    format: str = "ros1",
    *,
    config: BagConfig | None = None,
    namespaces: Mapping[int, str] | None = None,
    color_encoding: str = "bgra8",
    depth_encoding: str = "16UC1",
    odometry_rate_hz: float | None = None,
    overwrite: bool = False,
) -> Path:
    """Write frames to a bag (ros1, ros2-sqlite3, ros2-mcap) that BagFrameSource reads back; returns the path.

    Namespaces default to none for one robot and `/tb<id>` for several (read those back with
    robots_from_namespaces=True). With odometry_rate_hz, odometry is written at that rate (poses
    slerped between frames, plus one sample at every frame time) like a T265 at 200 Hz; else one
    sample per frame.
    """
    frames = sorted(frames, key=lambda f: (f.time_ns, f.robot))
    if not frames:
        raise InputError("write_bag got no frames; pass at least one Frame")
    if namespaces is None and not (config and config.robots):
        namespaces = default_namespaces(f.robot for f in frames)
    with BagWriter(path, format, config=config, namespaces=namespaces, color_encoding=color_encoding,
                   depth_encoding=depth_encoding, overwrite=overwrite) as writer:
        odometry = _odometry_samples(frames, odometry_rate_hz)
        events = [(t, 0, robot, pose) for robot, samples in odometry.items() for t, pose in samples]
        events += [(f.time_ns, 1, f.robot, i) for i, f in enumerate(frames)]
        events.sort(key=lambda e: (e[0], e[1], e[2]))
        for time_ns, kind, robot, payload in events:
            if kind == 0:
                writer.write_camera_pose(robot, time_ns, payload)
            else:
                writer.write_frame(frames[payload], odometry=False)
    return Path(path)


def _odometry_samples(frames: list[Frame], rate_hz: float | None) -> dict[int, list[tuple[int, np.ndarray]]]:
    """Per robot (time_ns, camera pose) samples: the frame poses, plus a uniform grid slerped between them."""
    by_robot: dict[int, list[Frame]] = {}
    for f in frames:
        by_robot.setdefault(f.robot, []).append(f)
    out: dict[int, list[tuple[int, np.ndarray]]] = {}
    for robot, fs in by_robot.items():
        samples = {f.time_ns: f.pose for f in fs}
        if rate_hz and len(fs) > 1:
            step = int(round(1e9 / rate_hz))
            times = np.array([f.time_ns for f in fs])
            for t in range(int(times[0]) + step, int(times[-1]), step):
                if t in samples:
                    continue
                i = int(np.searchsorted(times, t)) - 1
                a, b = fs[i], fs[i + 1]
                alpha = (t - a.time_ns) / max(b.time_ns - a.time_ns, 1)
                samples[t] = interpolate_pose(a.pose, b.pose, alpha)
        out[robot] = sorted(samples.items())
    return out


def interpolate_pose(pose_a: np.ndarray, pose_b: np.ndarray, alpha: float) -> np.ndarray:
    """Rigid pose between two poses: translation lerp, rotation slerp, alpha in [0, 1]."""
    qa, qb = matrix_to_quat(pose_a[:3, :3]), matrix_to_quat(pose_b[:3, :3])
    pose = np.eye(4)
    pose[:3, :3] = quat_to_matrix(slerp(qa, qb, alpha))
    pose[:3, 3] = (1.0 - alpha) * pose_a[:3, 3] + alpha * pose_b[:3, 3]
    return pose


def slerp(qa: np.ndarray, qb: np.ndarray, alpha: float) -> np.ndarray:
    """Spherical linear interpolation of unit quaternions (w, x, y, z), shortest arc."""
    qa = np.asarray(qa, dtype=np.float64)
    qb = np.asarray(qb, dtype=np.float64)
    dot = float(np.dot(qa, qb))
    if dot < 0.0:
        qb, dot = -qb, -dot
    if dot > 0.9995:
        q = qa + alpha * (qb - qa)
        return q / np.linalg.norm(q)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    q = (np.sin((1.0 - alpha) * theta) * qa + np.sin(alpha * theta) * qb) / np.sin(theta)
    return q / np.linalg.norm(q)


def _remove_path(path: Path) -> None:
    import shutil

    if path.is_dir():
        shutil.rmtree(path)
    else:
        path.unlink()
