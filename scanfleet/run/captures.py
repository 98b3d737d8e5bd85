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
from scanfleet.datasets.bags import BagFrameSource, estimate_start_transforms, group_frames
from scanfleet.datasets.scenes import load_scene
from scanfleet.datasets.simulator import SimulatorSource, sweep_trajectory
from scanfleet.datasets.trajectory import load_trajectory, viewpoints_table
from scanfleet.errors import InputError
from scanfleet.frames import Frame
from scanfleet.geometry import backproject, viewpoints_to_poses
from scanfleet.metrics import FreeSpaceOracle
from scanfleet.stages.robots import spin_viewpoints, start_viewpoints, validate_start_poses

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

    def __init__(self, groups: list[list[Frame]], identity: dict[str, Any], scene=None, margin: float = 0.5):
        if not groups or not any(groups):
            raise InputError("the recording has no usable frames (see the read report above)")
        self.groups = [g for g in groups if g]
        self._identity = json.dumps(identity, sort_keys=True, default=str)
        self.scene = scene
        self.bounds = scene.bounds if scene is not None else recorded_bounds([f for g in self.groups for f in g], margin)

    def identity(self) -> str:
        return self._identity

    def views(self, iteration: int) -> pa.Table | None:
        if iteration >= len(self.groups):
            return None
        group = self.groups[iteration]
        return viewpoints_table(np.array([f.robot for f in group], np.int32), np.stack([f.pose for f in group]),
                                np.array([f.time_ns for f in group], np.int64))

    def frames(self, iteration: int, views: pa.Table, first_frame_index: int) -> list[Frame]:
        out = []
        for offset, f in enumerate(self.groups[iteration]):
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
    """The bag reader's settings from the replay config section."""
    t = replay.t265_to_camera
    return BagConfig(robots_from_namespaces=replay.robots_from_namespaces, t265_to_camera=Extrinsic(tuple(t[:3]), tuple(t[3:])),
                     color_depth_tolerance_s=replay.color_depth_tolerance_s, pose_tolerance_s=replay.pose_tolerance_s,
                     undistort=replay.undistort)


def bag_replay_capture(paths: list[str], frames_per_iteration: int | None, iteration_seconds: float | None,
                       robots_from_namespaces: bool = False, scene=None, bag_config=None, estimate_starts: bool = False):
    """A ReplayCapture over ROS bags, with the read report (and ICP residuals when start poses are estimated)."""
    source = BagFrameSource(paths if len(paths) > 1 else paths[0], bag_config, robots_from_namespaces=robots_from_namespaces)
    residuals = {}
    if estimate_starts:
        estimates = estimate_start_transforms(source)
        source = source.with_start_transforms({r: e.transform for r, e in estimates.items()})
        residuals = {r: {"fitness": e.fitness, "plane_rmse_m": e.plane_rmse, "inlier_rmse_m": e.inlier_rmse} for r, e in estimates.items()}
        for r, res in residuals.items():
            log.info("robot %d start transform by ICP: fitness %.2f, point-to-plane RMSE %.3f m", r, res["fitness"], res["plane_rmse_m"])
    frames = source.frames()
    log.info("read %d frames: %s", len(frames), source.report.summary())
    groups = list(group_frames(frames, iteration_seconds=iteration_seconds, frames_per_iteration=frames_per_iteration))
    stats = [{"path": str(Path(p).resolve()), "size": Path(p).stat().st_size if Path(p).is_file() else
              sum(q.stat().st_size for q in Path(p).rglob("*") if q.is_file()),
              "mtime_ns": Path(p).stat().st_mtime_ns} for p in paths]
    identity = {"kind": "bag", "bags": stats, "config": repr(bag_config), "namespaces": robots_from_namespaces,
                "frames_per_iteration": frames_per_iteration, "iteration_seconds": iteration_seconds,
                "estimated_starts": residuals}
    return ReplayCapture(groups, identity, scene), source.report, residuals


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
    scene = load_scene(config.scene, seed=config.seed)
    if trajectory is None:
        trajectory = sweep_trajectory(scene, config.robots, cap, config.robot)
    if len(trajectory) == 0:
        raise InputError("the capture has no views")
    batches = trajectory.iteration_batches(cap.views_per_iteration, cap.view_budget)
    return ScriptedCapture(SimulatorSource(scene, config.sensor, config.seed), batches, scene.bounds, scene)


def planner_capture(config: RunConfig):
    """The autonomous capture: robots start at the scene's start poses (validated) and follow the planner."""
    scene = load_scene(config.scene, seed=config.seed)
    starts = start_viewpoints(scene.start_poses(config.robots, config.robot.footprint_radius), config.robot, scene.floor_z)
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
    scene = load_scene(config.scene, seed=config.seed) if config.scene else None
    capture, _, _ = bag_replay_capture(list(rp.paths), rp.frames_per_iteration or None, rp.iteration_seconds or None,
                                       rp.robots_from_namespaces, scene, bag_config(rp), rp.estimate_start_transforms)
    return capture
