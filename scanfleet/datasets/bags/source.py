"""BagFrameSource: frames of one or several robots from bags, in time order, with the read report; grouping into iterations."""

from __future__ import annotations

import heapq
import logging
import re
from collections import Counter
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from scanfleet.datasets.bag_config import BagConfig, RobotBagConfig, TopicMap, _norm_ns, resolve_topic
from scanfleet.datasets.bag_writer import interpolate_pose, intrinsics_from_ros_k
from scanfleet.datasets.bags.camera import CameraModel, Undistorter, camera_model_from_msg
from scanfleet.datasets.bags.containers import _BagStream
from scanfleet.datasets.bags.decoding import _SkipMessage, _stamp_ns, decode_color, decode_depth
from scanfleet.errors import InputError
from scanfleet.frames import Frame
from scanfleet.geometry import pose_from_translation_quat

log = logging.getLogger(__name__)

_IMAGE = "sensor_msgs/msg/Image"
_COMPRESSED = "sensor_msgs/msg/CompressedImage"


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

    def time_span(self) -> tuple[int, int] | None:
        """(first, last) message time of the bags in ns, from their indexes (None for a damaged bag read sequentially)."""
        spans = []
        for path in dict.fromkeys(s.path for s in self._streams):
            stream = _BagStream(path, self.config.default_typestore)
            try:
                if stream._reader is None:
                    return None
                spans.append((int(stream._reader.start_time), int(stream._reader.end_time)))
            finally:
                stream.close()
        return (min(s for s, _ in spans), max(e for _, e in spans)) if spans else None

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
