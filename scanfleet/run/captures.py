"""Captures: where each iteration's frames come from, and when a run stops.

- `ScriptedCapture`: the simulator renders a fixed list of views (a sweep or a trajectory file),
  one batch per iteration.
- `ReplayCapture`: frames recorded by real robots (ROS bags) or exported (COLMAP), grouped into
  iterations in time order; the views are the recorded camera poses.
- `PlannerCapture`: the autonomous capture, the planner's next views rendered by the simulator.

`build_capture` makes the capture a config describes.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from scanfleet.config import ReplayConfig, RunConfig
from scanfleet.datasets.bag_config import BagConfig, Extrinsic
from scanfleet.datasets.bag_config import RobotBagConfig
from scanfleet.datasets.bags import BagFrameSource, group_frames
from scanfleet.datasets.bags.background import BackgroundGroups
from scanfleet.datasets.bags.keyframes import downscale_factor, downscale_frame, motion_keyframes
from scanfleet.datasets.bags.start_transforms import resolve_start_transforms
from scanfleet.datasets.scenes import load_scene
from scanfleet.datasets.simulator import SimulatorSource, sweep_trajectory
from scanfleet.datasets.trajectory import load_trajectory, viewpoints_table
from scanfleet.errors import InputError
from scanfleet.frames import Frame
from scanfleet.geometry import backproject, viewpoints_to_poses
from scanfleet.metrics import FreeSpaceOracle
from scanfleet.plots import save_replay_starts
from scanfleet.stages.robots import spin_viewpoints, start_viewpoints, validate_start_poses
from scanfleet.stages.vocabulary import embed_texts

log = logging.getLogger(__name__)


class ScriptedCapture:
    """A fixed list of views per iteration, rendered by the simulator."""

    def __init__(self, source, batches: list[pa.Table], bounds: np.ndarray, scene=None):
        self.source = source
        self.batches = batches
        self.bounds = np.asarray(bounds, float)
        self.scene = scene

    def identity(self) -> str:
        """What the frames of a given view request depend on."""
        return self.source.identity()

    def views(self, iteration: int) -> pa.Table | None:
        """The views of an iteration, or None when the capture is over."""
        return self.batches[iteration] if iteration < len(self.batches) else None

    def frames(self, iteration: int, views: pa.Table, first_frame_index: int) -> list[Frame]:
        """Render the views."""
        return self.source.capture(views, first_frame_index)


class ReplayCapture:
    """Recorded frames grouped into iterations in time order; the views are the recorded poses."""

    def __init__(self, groups, identity: dict[str, Any], scene=None, margin: float = 0.5, bounds: np.ndarray | None = None):
        """groups: a list of frame lists, or a BackgroundGroups being read (then bounds, or a scene, must be given)."""
        self._identity = json.dumps(identity, sort_keys=True, default=str)
        self.scene = scene
        if hasattr(groups, "get"):  # read in the background: the first iterations run while the rest is decoded
            self.groups = groups
            self.bounds = scene.bounds if scene is not None else np.asarray(bounds, float)
            return
        if not groups or not any(groups):
            raise InputError("the recording has no usable frames (see the read report above)")
        self.groups = [g for g in groups if g]
        self.bounds = scene.bounds if scene is not None else recorded_bounds([f for g in self.groups for f in g], margin)

    def identity(self) -> str:
        return self._identity

    def _group(self, iteration: int) -> list[Frame] | None:
        if hasattr(self.groups, "get"):
            group = self.groups.get(iteration)
            if group is None and iteration == 0:
                raise InputError("the recording has no usable frames (see the read report above)")
            return group
        return self.groups[iteration] if iteration < len(self.groups) else None

    def views(self, iteration: int) -> pa.Table | None:
        group = self._group(iteration)
        if group is None:
            draw = self.__dict__.pop("_draw_at_end", None)
            if draw is not None:
                draw(self.groups.all())
            return None
        return viewpoints_table(np.array([f.robot for f in group], np.int32), np.stack([f.pose for f in group]),
                                np.array([f.time_ns for f in group], np.int64))

    def record(self, store) -> None:
        """Write the start transforms chosen to the manifest and draw the robots' odometry in the world
        (final/replay_start_transforms.png)."""
        starts = getattr(self, "start_transforms", None)
        if not starts:
            return
        store.update_manifest(replay_start_transforms=starts)

        def draw(groups) -> None:
            tracks: dict[int, list[np.ndarray]] = {}
            for group in groups:
                for f in group:
                    tracks.setdefault(int(f.robot), []).append(f.pose[:3, 3])
            save_replay_starts(store.final_dir / "replay_start_transforms.png", {r: np.stack(p) for r, p in tracks.items()},
                               starts, title=store.run_id)

        if hasattr(self.groups, "get"):
            self._draw_at_end = draw  # once the background reader has read every frame (views() returns None)
        else:
            draw(self.groups)

    def frames(self, iteration: int, views: pa.Table, first_frame_index: int) -> list[Frame]:
        out = []
        for offset, f in enumerate(self._group(iteration)):
            out.append(Frame(f.robot, f.time_ns, f.pose, f.intrinsics, f.rgb, f.depth, f.instance, first_frame_index + offset))
        return out


def recorded_bounds(frames: list[Frame], margin: float = 0.5, stride: int = 8) -> np.ndarray:
    """(2, 3) box around the camera positions and the (strided) depth points of recorded frames."""
    points = [np.stack([f.pose[:3, 3] for f in frames])]
    for f in frames:
        pts, _ = backproject(f.depth, f.intrinsics, f.pose, stride)
        if len(pts):
            points.append(pts)
    allpts = np.concatenate(points)
    lo = np.percentile(allpts, 0.5, axis=0) - margin
    hi = np.percentile(allpts, 99.5, axis=0) + margin
    return np.stack([lo, hi])


def bag_config(replay: ReplayConfig) -> BagConfig:
    """The bag reader's settings from the replay config section, with each [[replay.robots]] entry's start and extrinsic."""
    t = replay.t265_to_camera
    robots = tuple(RobotBagConfig(robot=r.robot if r.robot >= 0 or replay.robots_from_namespaces else k,
                                  namespace=r.namespace, start=Extrinsic.from_matrix(r.start_matrix()),
                                  t265_to_camera=(Extrinsic(tuple(r.t265_to_camera[:3]), tuple(r.t265_to_camera[3:]))
                                                  if r.t265_to_camera else None))
                   for k, r in enumerate(replay.robots))
    return BagConfig(robots=robots, robots_from_namespaces=replay.robots_from_namespaces,
                     t265_to_camera=Extrinsic(tuple(t[:3]), tuple(t[3:])),
                     color_depth_tolerance_s=replay.color_depth_tolerance_s, pose_tolerance_s=replay.pose_tolerance_s,
                     undistort=replay.undistort)


def bag_replay_capture(paths: list[str], frames_per_iteration: int | None, iteration_seconds: float | None,
                       robots_from_namespaces: bool = False, scene=None, bag_config=None, estimate_starts: bool = False,
                       icp_limits: tuple[float, float, float] = (0.6, 0.03, 0.4), width_limit: int = 0,
                       keyframes: tuple[float, float] = (0.0, 0.0), background: bool = False):
    """A ReplayCapture over ROS bags, with the read report and the start transforms chosen (ICP-checked when estimated).

    icp_limits: least fitness, largest point-to-plane RMSE (m) and least overlap an ICP start must reach; width_limit:
    frames wider than this are downscaled (0: never); keyframes: (metres, degrees) a robot must move or turn for its
    next frame to be replayed; background: read the bag in a thread while the first iterations run."""
    source = BagFrameSource(paths if len(paths) > 1 else paths[0], bag_config, robots_from_namespaces=robots_from_namespaces)
    source, starts = resolve_start_transforms(source, estimate_starts, *icp_limits)
    for record in starts:
        log.info("robot %d%s start (world <- odom) from %s: %s", record["robot"],
                 f" ({record['namespace']})" if record["namespace"] else "", record["source"],
                 ", ".join(f"{v:.3f}" for v in record["start"]))
    counts: dict[str, int] = {}

    def frames():
        for f in motion_keyframes(source, keyframes[0], keyframes[1], counts):
            yield downscale_frame(f, downscale_factor(f.intrinsics.width, width_limit))
        log.info("read %d frames (%d replayed as keyframes, %d dropped as too close to the last): %s",
                 counts.get("kept", 0) + counts.get("dropped", 0), counts.get("kept", 0), counts.get("dropped", 0),
                 source.report.summary())

    groups = group_frames(frames(), iteration_seconds=iteration_seconds, frames_per_iteration=frames_per_iteration)
    stats = [{"path": str(Path(p).resolve()), "size": Path(p).stat().st_size if Path(p).is_file() else
              sum(q.stat().st_size for q in Path(p).rglob("*") if q.is_file()),
              "mtime_ns": Path(p).stat().st_mtime_ns} for p in paths]
    identity = {"kind": "bag", "bags": stats, "config": repr(bag_config), "namespaces": robots_from_namespaces,
                "frames_per_iteration": frames_per_iteration, "iteration_seconds": iteration_seconds,
                "start_transforms": starts, "width_limit": width_limit, "keyframes": list(keyframes)}
    if background:
        bounds = None if scene is not None else odometry_bounds(source.camera_tracks())
        capture = ReplayCapture(BackgroundGroups(groups), identity, scene, bounds=bounds)
    else:
        capture = ReplayCapture(list(groups), identity, scene)
    capture.start_transforms = starts
    capture.time_span_ns = source.time_span()  # the progress bar counts seconds of recording
    residuals = {r["robot"]: {k: r[k] for k in ("fitness", "plane_rmse_m", "overlap") if k in r} for r in starts if "fitness" in r}
    return capture, source.report, residuals


def odometry_bounds(tracks: dict, reach: float = 4.0, below: float = 1.5, above: float = 2.0) -> np.ndarray:
    """(2, 3) box for a recording read in the background (its depth is not known yet): the camera positions from
    odometry, widened by `reach` metres sideways, `below` down and `above` up."""
    positions = np.concatenate([poses[:, :3, 3] for _, poses in tracks.values() if len(poses)])
    lo, hi = positions.min(axis=0), positions.max(axis=0)
    return np.stack([lo - np.array([reach, reach, below]), hi + np.array([reach, reach, above])])


class PlannerCapture:
    """Autonomous capture: the robots spin at their start poses, then take the views the planner plans."""

    def __init__(self, source, scene, start_viewpoints: np.ndarray, spin_views: int):
        self.source = source
        self.scene = scene
        self.bounds = np.asarray(scene.bounds, float)
        self.start_viewpoints = np.asarray(start_viewpoints, float)
        spins = spin_viewpoints(self.start_viewpoints, spin_views)  # (R, n, 5)
        robots = np.repeat(np.arange(len(spins), dtype=np.int32), spins.shape[1])
        poses = viewpoints_to_poses(spins.reshape(-1, 5))
        times = np.tile(np.arange(spins.shape[1], dtype=np.int64) * 400_000_000, len(spins))
        self._views: dict[int, pa.Table] = {0: viewpoints_table(robots, poses, times)}

    def identity(self) -> str:
        return self.source.identity()

    def views(self, iteration: int) -> pa.Table | None:
        return self._views.get(iteration)

    def set_views(self, iteration: int, views: pa.Table) -> None:
        """The views the planner chose for an iteration."""
        self._views[iteration] = views

    def frames(self, iteration: int, views: pa.Table, first_frame_index: int) -> list[Frame]:
        return self.source.capture(views, first_frame_index)


def scripted_capture(config: RunConfig):
    """The simulator capture of a run: a sweep of the scene's rooms or a trajectory file, batched per iteration."""
    cap = config.capture
    trajectory = load_trajectory(cap.trajectory, n_robots=config.robots) if cap.source == "trajectory" else None
    scene = load_scene(config.scene, seed=config.seed, mesh_options=config.scene_import, encode=embed_texts)
    if trajectory is None:
        trajectory = sweep_trajectory(scene, config.robots, cap, config.robot)
    if len(trajectory) == 0:
        raise InputError("the capture has no views")
    batches = trajectory.iteration_batches(cap.views_per_iteration, cap.view_budget)
    return ScriptedCapture(SimulatorSource(scene, config.sensor, config.seed), batches, scene.bounds, scene)


def planner_capture(config: RunConfig):
    """The autonomous capture: robots start at the scene's start poses (validated) and follow the planner."""
    scene = load_scene(config.scene, seed=config.seed, mesh_options=config.scene_import, encode=embed_texts)
    starts = start_viewpoints(scene.start_poses(config.robots, config.robot.footprint_radius, config.capture.start_layout),
                             config.robot, scene.floor_z)
    lo, hi = scene.bounds
    validate_start_poses(starts, lo, hi, config.robot, FreeSpaceOracle(scene).is_free, scene.floor_z)
    return PlannerCapture(SimulatorSource(scene, config.sensor, config.seed), scene, starts, config.capture.initial_spin_views)


def build_capture(config: RunConfig):
    """The capture a config describes: the planner (autonomous), the simulator (sweep or trajectory) or a replay."""
    if config.capture.source == "planner":
        return planner_capture(config)
    if config.capture.source != "replay":
        return scripted_capture(config)
    rp = config.replay
    if not rp.paths:
        raise InputError("capture.source='replay' needs replay.paths (scanfleet replay PATH ...)")
    scene = load_scene(config.scene, seed=config.seed, mesh_options=config.scene_import, encode=embed_texts) if config.scene else None
    capture, _, _ = bag_replay_capture(list(rp.paths), rp.frames_per_iteration or None, rp.iteration_seconds or None,
                                       rp.robots_from_namespaces, scene, bag_config(rp), rp.estimate_start_transforms,
                                       (rp.icp_min_fitness, rp.icp_max_rmse_m, rp.icp_min_overlap), rp.image_width_limit,
                                       (rp.keyframe_translation_m, rp.keyframe_rotation_deg), rp.background_read)
    return capture
