"""Settings of the ROS bag reader and writer: topics, tolerances, the T265 -> camera extrinsic, start transforms.

Frozen dataclasses with every field documented where it is declared (the lead moves them into
scanfleet/config.py later).

Topic names: a name without a leading slash is resolved under the robot's namespace
(`rgb/image_raw` -> `/rgb/image_raw` for the empty namespace, `/tb0/rgb/image_raw` for `/tb0`);
a name with a leading slash is used as it is.

Poses: the T265 reports the pose of its pose frame in its odometry frame (ROS body axes:
x forward, y left, z up), starting at its power-on pose. The camera pose in the common world is

    pose_camera (world <- camera) = start_transform (world <- odom) @ pose_t265 (odom <- t265) @ T_t265_camera (t265 <- camera)
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from scanfleet.errors import ConfigError
from scanfleet.geometry import pose_from_translation_quat

# ROS body axes (x forward, y left, z up) <- OpenCV optical axes (x right, y down, z forward).
BODY_FROM_OPTICAL_QUAT_WXYZ = (0.5, -0.5, 0.5, -0.5)


@dataclass(frozen=True)
class TopicMap:
    """Topic names of one robot; defaults are those of the Azure Kinect ROS driver and the RealSense T265."""

    color: str = "rgb/image_raw"
    """Raw colour image (sensor_msgs/Image; bgra8, rgb8, bgr8, rgba8 or mono8)."""
    color_compressed: str = "rgb/image_raw/compressed"
    """Compressed colour image (sensor_msgs/CompressedImage, jpeg or png); used when the raw topic is absent."""
    depth: str = "depth_to_rgb/image_raw"
    """Depth registered to the colour camera (sensor_msgs/Image; 16UC1 millimetres or 32FC1 metres)."""
    camera_info: str = "rgb/camera_info"
    """Colour camera calibration (sensor_msgs/CameraInfo), used for colour and registered depth."""
    odometry: str = "camera/odom/sample"
    """T265 odometry (nav_msgs/Odometry): pose of the T265 pose frame in its odometry frame."""


@dataclass(frozen=True)
class Extrinsic:
    """A rigid transform as translation (metres) and unit quaternion (w, x, y, z)."""

    translation: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Translation in metres."""
    quat_wxyz: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    """Rotation as a unit quaternion (w, x, y, z)."""

    def matrix(self) -> np.ndarray:
        """The 4x4 transform."""
        return pose_from_translation_quat(np.asarray(self.translation, dtype=np.float64), np.asarray(self.quat_wxyz, dtype=np.float64))

    @staticmethod
    def from_matrix(transform: np.ndarray) -> "Extrinsic":
        """An Extrinsic from a 4x4 rigid transform."""
        from scanfleet.geometry import pose_to_translation_quat

        t, q = pose_to_translation_quat(np.asarray(transform, dtype=np.float64))
        return Extrinsic(tuple(float(x) for x in t), tuple(float(x) for x in q))

    def validate(self, name: str) -> None:
        """Raise ConfigError if the quaternion is not close to unit length or a value is not finite."""
        q = np.asarray(self.quat_wxyz, dtype=np.float64)
        t = np.asarray(self.translation, dtype=np.float64)
        if q.shape != (4,) or t.shape != (3,) or not (np.all(np.isfinite(q)) and np.all(np.isfinite(t))):
            raise ConfigError(f"{name}: translation must be 3 finite numbers and quat_wxyz 4 finite numbers")
        if abs(np.linalg.norm(q) - 1.0) > 1e-3:
            raise ConfigError(f"{name}.quat_wxyz {self.quat_wxyz} is not a unit quaternion (norm {np.linalg.norm(q):.4f}); normalise it")


DEFAULT_T265_TO_CAMERA = Extrinsic((0.0, 0.0, 0.0), BODY_FROM_OPTICAL_QUAT_WXYZ)


@dataclass(frozen=True)
class RobotBagConfig:
    """Where one robot's messages are in a bag and where its odometry frame sits in the world."""

    robot: int = 0
    """Robot id given to this robot's frames; -1 (with a namespace): the id found for the namespace."""
    namespace: str = ""
    """Topic namespace of this robot, e.g. `/tb0`; empty for topics at the root."""
    topics: TopicMap = field(default_factory=TopicMap)
    """Topic names, relative to the namespace unless they start with a slash."""
    start: Extrinsic = field(default_factory=Extrinsic)
    """Start transform world <- odom: where the T265 was at power-on, in the common world frame."""
    t265_to_camera: Extrinsic | None = None
    """Per-robot T265 pose frame <- colour camera extrinsic; None uses BagConfig.t265_to_camera."""


@dataclass(frozen=True)
class BagConfig:
    """ROS bag replay and recording settings."""

    robots: tuple[RobotBagConfig, ...] = ()
    """Robots to read; empty means one robot per bag path (id = path index) with the default topics,
    or, with robots_from_namespaces, one robot per namespace found."""
    robots_from_namespaces: bool = False
    """Find robots from topic namespaces (`/tb0/rgb/image_raw`, `/tb1/rgb/image_raw`, ...); settings of a
    namespace listed in `robots` are used for it, others get the defaults and the id from the
    namespace's trailing number (or their sorted position)."""
    topics: TopicMap = field(default_factory=TopicMap)
    """Default topic names of robots not listed in `robots`."""
    t265_to_camera: Extrinsic = DEFAULT_T265_TO_CAMERA
    """Extrinsic T265 pose frame <- Kinect colour camera (OpenCV axes). The default is the axis change
    from ROS body axes to optical axes with zero offset: measure your mount and set it."""
    color_depth_tolerance_s: float = 0.010
    """Colour and depth images whose header stamps differ by at most this many seconds form a frame."""
    pose_tolerance_s: float = 0.050
    """A frame gets a pose when odometry samples within this many seconds bracket it (slerp between
    them), or, before the first or after the last sample, when one is this close; else it is dropped."""
    depth_16uc1_scale: float = 0.001
    """Metres per unit of 16UC1 depth (the Azure Kinect driver publishes millimetres)."""
    undistort: bool = True
    """Undistort colour (bilinear) and depth (nearest) on ingest when camera_info has distortion."""
    default_typestore: str = "auto"
    """Message types for bags without definitions: auto (ROS1 Noetic for .bag, ROS2 Humble otherwise),
    ros1_noetic or ros2_humble."""

    def robot_config(self, robot: int, namespace: str | None = None) -> RobotBagConfig:
        """Settings of a robot: the entry of `robots` with this namespace (if given) or id, else the defaults."""
        if namespace is not None:
            for entry in self.robots:
                if _norm_ns(entry.namespace) == _norm_ns(namespace):
                    return entry if entry.robot >= 0 else replace(entry, robot=robot)  # -1: the id found for the namespace
            return RobotBagConfig(robot=robot, namespace=namespace, topics=self.topics)
        for entry in self.robots:
            if entry.robot == robot:
                return entry
        return RobotBagConfig(robot=robot, topics=self.topics)

    def extrinsic_for(self, robot_cfg: RobotBagConfig) -> np.ndarray:
        """4x4 T265 pose frame <- camera transform of a robot."""
        return (robot_cfg.t265_to_camera or self.t265_to_camera).matrix()

    def validate(self) -> None:
        """Raise ConfigError on out-of-range values."""
        if self.color_depth_tolerance_s < 0 or self.pose_tolerance_s < 0:
            raise ConfigError("bags.color_depth_tolerance_s and bags.pose_tolerance_s must be >= 0 seconds")
        if self.depth_16uc1_scale <= 0:
            raise ConfigError("bags.depth_16uc1_scale must be positive (0.001 for millimetres)")
        if self.default_typestore not in ("auto", "ros1_noetic", "ros2_humble"):
            raise ConfigError(f"bags.default_typestore {self.default_typestore!r} is not one of auto, ros1_noetic, ros2_humble")
        self.t265_to_camera.validate("bags.t265_to_camera")
        ids = [r.robot for r in self.robots if r.robot >= 0]
        if len(set(ids)) != len(ids):
            raise ConfigError(f"bags.robots has duplicate robot ids {ids}; give each robot its own id")
        for r in self.robots:
            r.start.validate(f"bags.robots[{r.robot}].start")
            if r.t265_to_camera is not None:
                r.t265_to_camera.validate(f"bags.robots[{r.robot}].t265_to_camera")


def _norm_ns(namespace: str) -> str:
    """'/tb0/' or 'tb0' -> '/tb0'; '' or '/' -> ''."""
    ns = namespace.strip("/")
    return f"/{ns}" if ns else ""


def resolve_topic(namespace: str, name: str) -> str:
    """Full topic name of `name` under `namespace` (names starting with a slash are absolute)."""
    if name.startswith("/"):
        return name
    return f"{_norm_ns(namespace)}/{name.strip('/')}"
