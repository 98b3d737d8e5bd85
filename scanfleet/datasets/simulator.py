"""The simulator frame source (render requested views of a scene) and the scripted sweep capture."""

from __future__ import annotations

import hashlib
import json
import logging
from typing import Protocol

import numpy as np
import pyarrow as pa

from scanfleet.config import CaptureConfig, RobotConfig, SensorConfig
from scanfleet.frames import Frame
from scanfleet.store import code_version
from scanfleet.datasets.trajectory import Trajectory, viewpoints_to_poses

log = logging.getLogger(__name__)


class FrameSource(Protocol):
    """Anything that turns requested views into frames (the simulator) or yields recorded ones (bags)."""

    def identity(self) -> str:
        """A string that changes whenever the frames this source gives for the same request could change."""

    def capture(self, viewpoints: pa.Table) -> list[Frame]:
        """Frames for a `viewpoints` table, in its row order."""


class SimulatorSource:
    """Renders the requested views of a scene with the ray-casting renderer (the simulated RGB-D sensor)."""

    def __init__(self, scene, sensor: SensorConfig, seed: int = 0):
        from scanfleet.datasets import renderer as renderer_module
        from scanfleet.datasets.renderer import Renderer

        self.scene = scene
        self.sensor = sensor
        self.seed = seed
        self.renderer = Renderer(scene)
        self.intrinsics = sensor.intrinsics()
        self._code = code_version(renderer_module, type(scene))
        self._scene_hash = scene_content_hash(scene)

    def identity(self) -> str:
        return json.dumps({"scene": self.scene.name, "scene_hash": self._scene_hash, "seed": self.seed,
                           "sensor": self.sensor.__dict__, "code": self._code}, sort_keys=True, default=str)

    def capture(self, viewpoints: pa.Table, first_frame_index: int = 0) -> list[Frame]:
        poses = viewpoints_to_poses(viewpoints)
        robots = viewpoints["robot"].to_numpy()
        times = viewpoints["time_ns"].to_numpy()
        frames = []
        for i, pose in enumerate(poses):
            view = self.renderer.render(
                pose, self.intrinsics, min_range=self.sensor.min_range, max_range=self.sensor.max_range,
                noise=self.sensor.depth_noise, noise_seed=self.seed * 1_000_003 + first_frame_index + i)
            frames.append(Frame(int(robots[i]), int(times[i]), pose, self.intrinsics, view.rgb, view.depth,
                                instance=view.instance, frame_index=first_frame_index + i))
        return frames


def scene_content_hash(scene) -> str:
    """SHA-256 of a scene's geometry, labels and colours: what the simulated sensor sees."""
    h = hashlib.sha256()
    for array in (scene.vertices, scene.triangles, scene.face_instance, scene.face_albedo):
        h.update(np.ascontiguousarray(array).tobytes())
    return h.hexdigest()[:16]


def sweep_trajectory(scene, n_robots: int, capture: CaptureConfig, robot: RobotConfig) -> Trajectory:
    """A scripted capture from the scene's rooms: stations on a grid in each room's free space, each seen in
    several yaw directions; rooms are shared out between robots to balance their view counts.

    This stands in for the planner: it reads the scene's floor plan, which a planner never does.
    """
    spacing = capture.sweep_spacing
    clearance = robot.footprint_radius + 0.15
    room_stations = []
    walkable, walk_origin = scene.traversable_map(0.05, clearance)
    for room in scene.rooms:
        x0, y0, x1, y1 = room.interior
        nx = max(1, int(np.floor((x1 - x0 - 2 * clearance) / spacing)) + 1)
        ny = max(1, int(np.floor((y1 - y0 - 2 * clearance) / spacing)) + 1)
        xs = np.linspace(x0 + clearance, x1 - clearance, nx) if nx > 1 else np.array([(x0 + x1) / 2])
        ys = np.linspace(y0 + clearance, y1 - clearance, ny) if ny > 1 else np.array([(y0 + y1) / 2])
        xx, yy = np.meshgrid(xs, ys)
        pts = np.stack([xx.ravel(), yy.ravel()], axis=1)
        if len(pts):
            # boustrophedon order so consecutive stations are neighbours
            order = np.lexsort((np.where((np.round((pts[:, 1] - y0) / spacing) % 2) == 0, pts[:, 0], -pts[:, 0]), pts[:, 1]))
            pts = pts[order]
        cells = np.floor((pts - walk_origin) / 0.05).astype(int)
        inside = np.all((cells >= 0) & (cells < np.array(walkable.shape)), axis=1)
        free = np.zeros(len(pts), bool)
        free[inside] = walkable[cells[inside, 0], cells[inside, 1]]
        room_stations.append(pts[free])
    room_stations = [s for s in room_stations if len(s)]
    if not room_stations:
        from scanfleet.errors import InputError

        raise InputError(f"scene {scene.name!r} has no free floor for a sweep; lower capture.sweep_spacing or robot.footprint_radius")
    # share rooms out: largest first, each to the robot with the fewest stations so far
    loads = [0] * n_robots
    assigned: list[list[np.ndarray]] = [[] for _ in range(n_robots)]
    for stations in sorted(room_stations, key=len, reverse=True):
        r = int(np.argmin(loads))
        assigned[r].append(stations)
        loads[r] += len(stations)
    yaws = np.arange(capture.sweep_yaw_steps) * (2 * np.pi / capture.sweep_yaw_steps)
    pitches = [float(np.radians(p)) for p in capture.sweep_pitches_deg]
    robots, poses = [], []
    from scanfleet.geometry import viewpoint_to_pose

    for r in range(n_robots):
        for stations in assigned[r]:
            for s_index, (x, y) in enumerate(stations):
                offset = (s_index % 2) * (np.pi / capture.sweep_yaw_steps)  # alternate so yaws interleave
                for yaw in yaws + offset:
                    for pitch in pitches:
                        robots.append(r)
                        poses.append(viewpoint_to_pose(x, y, robot.camera_height, float(yaw), pitch))
    robots = np.array(robots, np.int32)
    poses = np.stack(poses)
    # thin evenly when the sweep is longer than the budget
    if len(robots) > capture.view_budget:
        keep = np.zeros(len(robots), bool)
        for r in range(n_robots):
            idx = np.flatnonzero(robots == r)
            share = int(round(capture.view_budget * len(idx) / len(robots)))
            keep[idx[np.linspace(0, len(idx) - 1, max(share, 1)).round().astype(int)]] = True
        robots, poses = robots[keep], poses[keep]
    time_ns = np.zeros(len(robots), np.int64)
    for r in range(n_robots):
        sel = robots == r
        time_ns[sel] = np.arange(sel.sum(), dtype=np.int64) * 400_000_000
    log.info("sweep: %d views over %d robots (%s per robot)", len(robots), n_robots,
             ", ".join(str(int((robots == r).sum())) for r in range(n_robots)))
    return Trajectory(robots, poses, time_ns)
