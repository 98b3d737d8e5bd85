"""The robot model and the fleet's state.

Each robot is a ground robot carrying an RGB-D camera at a fixed height `RobotConfig.camera_height`
above the floor; it is holonomic in the plane (it moves in any direction at up to v_max), its yaw is
free (turned at up to the yaw rate) and the camera pitch is limited to [pitch_min, pitch_max] (turned
at up to the pitch rate). Its footprint is a disc of `footprint_radius` used for collision checks.
A robot's state is its camera viewpoint (x, y, z, yaw, pitch) in world coordinates (z up, metres,
radians; yaw about z from +x, pitch positive up), as in `scanfleet.geometry`.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from scanfleet.config import RobotConfig
from scanfleet.errors import InputError
from scanfleet.geometry import wrap_angle

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RobotModel:
    """Rate limits of one robot in SI units (m/s, rad/s, rad, m/s^2), from a RobotConfig."""

    camera_height: float
    footprint_radius: float
    v_max: float
    yaw_rate: float
    pitch_rate: float
    pitch_min: float
    pitch_max: float
    a_max: float = 0.5

    @classmethod
    def from_config(cls, cfg: RobotConfig) -> "RobotModel":
        """The model of a robot configured by cfg (degrees converted to radians)."""
        return cls(cfg.camera_height, cfg.footprint_radius, cfg.v_max, np.radians(cfg.yaw_rate_deg),
                   np.radians(cfg.pitch_rate_deg), np.radians(cfg.pitch_min_deg), np.radians(cfg.pitch_max_deg), cfg.a_max)

    def travel_time_lb(self, length, dyaw, dpitch):
        """t_lb (s) = max(length / v_max, |dyaw| / yaw rate, |dpitch| / pitch rate); arrays broadcast, dyaw is wrapped."""
        dyaw = np.abs(wrap_angle(dyaw))
        return np.maximum(np.maximum(np.asarray(length) / self.v_max, dyaw / self.yaw_rate), np.abs(dpitch) / self.pitch_rate)

    def clip_pitch(self, pitch):
        """Pitch (rad) clipped to the camera's limits."""
        return np.clip(pitch, self.pitch_min, self.pitch_max)


def travel_time_lb(a: np.ndarray, b: np.ndarray, length, model: RobotModel):
    """t_lb (s) between viewpoints a (..., 5) and b (..., 5) given the path length(s) between them (m)."""
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    return model.travel_time_lb(length, b[..., 3] - a[..., 3], b[..., 4] - a[..., 4])


@dataclass
class FleetState:
    """Mutable state of all robots: viewpoints (R, 5), clocks (R,) seconds, odometry (R,) metres."""

    viewpoints: np.ndarray
    time_s: np.ndarray = field(default=None)  # type: ignore[assignment]
    path_length_m: np.ndarray = field(default=None)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        self.viewpoints = np.asarray(self.viewpoints, np.float64).reshape(-1, 5).copy()
        n = len(self.viewpoints)
        self.time_s = np.zeros(n) if self.time_s is None else np.asarray(self.time_s, np.float64).copy()
        self.path_length_m = np.zeros(n) if self.path_length_m is None else np.asarray(self.path_length_m, np.float64).copy()

    @property
    def n_robots(self) -> int:
        """Number of robots."""
        return len(self.viewpoints)

    def advance(self, viewpoints: np.ndarray, duration_s: np.ndarray, length_m: np.ndarray) -> None:
        """Move every robot to its new viewpoint (R, 5) after duration_s (R,) seconds and length_m (R,) metres."""
        self.viewpoints = np.asarray(viewpoints, np.float64).reshape(-1, 5).copy()
        self.time_s = self.time_s + np.asarray(duration_s, float)
        self.path_length_m = self.path_length_m + np.asarray(length_m, float)


def start_viewpoints(xy_yaw: np.ndarray, robot_cfg: RobotConfig, floor_z: float = 0.0) -> np.ndarray:
    """(R, 5) start viewpoints from (R, 3) x, y, yaw (as `Scene.start_poses` gives): camera height, pitch 0."""
    xy_yaw = np.asarray(xy_yaw, dtype=np.float64).reshape(-1, 3)
    out = np.zeros((len(xy_yaw), 5))
    out[:, :2] = xy_yaw[:, :2]
    out[:, 2] = floor_z + robot_cfg.camera_height
    out[:, 3] = wrap_angle(xy_yaw[:, 2])
    return out


def validate_start_poses(
    starts: np.ndarray,
    bounds_min: np.ndarray,
    bounds_max: np.ndarray,
    robot_cfg: RobotConfig,
    is_free: Callable[[np.ndarray], np.ndarray] | None = None,
    floor_z: float = 0.0,
) -> np.ndarray:
    """Check start viewpoints (R, 5) against the scene box (3,) and free space; return them as float64 (R, 5).

    `is_free` maps (N, 3) world points to (N,) bools (True = free space), for example the scene's
    ground-truth free-space helper; the footprint disc is tested at three heights from the floor up
    to the camera. Raises InputError naming the robot and the problem: no robots, a malformed or
    non-finite pose, a pose outside the scene, in an obstacle, or a pitch outside the camera's limits.
    """
    starts = np.asarray(starts, dtype=np.float64)
    if starts.size == 0:
        raise InputError("no robots: give at least one start pose (robots >= 1)")
    if starts.ndim != 2 or starts.shape[1] != 5:
        raise InputError(f"start poses must be an (R, 5) array of x, y, z, yaw, pitch, not shape {starts.shape}")
    lo = np.asarray(bounds_min, float)
    hi = np.asarray(bounds_max, float)
    model = RobotModel.from_config(robot_cfg)
    for r, (x, y, z, yaw, pitch) in enumerate(starts):
        if not np.all(np.isfinite(starts[r])):
            raise InputError(f"start pose of robot {r} is not finite: {starts[r].tolist()}")
        if not (lo[0] <= x <= hi[0] and lo[1] <= y <= hi[1]):
            raise InputError(
                f"start pose of robot {r} at ({x:.2f}, {y:.2f}) m is outside the scene, whose floor spans "
                f"x {lo[0]:.2f}..{hi[0]:.2f} m and y {lo[1]:.2f}..{hi[1]:.2f} m; choose a start inside it")
        if abs(z - (floor_z + robot_cfg.camera_height)) > 0.05:
            raise InputError(
                f"start pose of robot {r} has camera height z={z:.2f} m but the robot's camera is at "
                f"{floor_z + robot_cfg.camera_height:.2f} m (floor {floor_z:.2f} m + robot.camera_height)")
        if not (model.pitch_min - 1e-9 <= pitch <= model.pitch_max + 1e-9):
            raise InputError(
                f"start pose of robot {r} has pitch {np.degrees(pitch):.1f} deg outside the camera's limits "
                f"{robot_cfg.pitch_min_deg:.0f}..{robot_cfg.pitch_max_deg:.0f} deg")
    if is_free is not None:
        points = footprint_probe_points(starts, robot_cfg, floor_z)
        free = np.asarray(is_free(points.reshape(-1, 3)), bool).reshape(points.shape[:2])
        for r in np.flatnonzero(~free.all(axis=1)):
            bad = points[r][~free[r]][0]
            raise InputError(
                f"start pose of robot {int(r)} at ({starts[r, 0]:.2f}, {starts[r, 1]:.2f}) m is in an obstacle: its "
                f"footprint (radius {robot_cfg.footprint_radius:.2f} m) hits the scene at ({bad[0]:.2f}, {bad[1]:.2f}, "
                f"{bad[2]:.2f}) m; choose a start in free space")
    for a in range(len(starts)):
        for b in range(a + 1, len(starts)):
            if np.hypot(*(starts[a, :2] - starts[b, :2])) < 2 * robot_cfg.footprint_radius:
                raise InputError(f"start poses of robots {a} and {b} overlap (closer than two footprint radii)")
    return starts


def footprint_probe_points(viewpoints: np.ndarray, robot_cfg: RobotConfig, floor_z: float = 0.0) -> np.ndarray:
    """(R, P, 3) points on and in each robot's footprint disc at three heights, for free-space checks."""
    viewpoints = np.asarray(viewpoints, float).reshape(-1, 5)
    angles = np.linspace(0.0, 2 * np.pi, 8, endpoint=False)
    ring = np.concatenate([[[0.0, 0.0]], robot_cfg.footprint_radius * np.stack([np.cos(angles), np.sin(angles)], 1)])
    heights = floor_z + np.array([0.15, 0.5 * robot_cfg.camera_height, robot_cfg.camera_height])
    offsets = np.array([[dx, dy, h] for h in heights for dx, dy in ring])
    pts = np.repeat(viewpoints[:, None, :3], len(offsets), axis=1).copy()
    pts[..., :2] += offsets[None, :, :2]
    pts[..., 2] = offsets[None, :, 2]
    return pts


def spin_viewpoints(viewpoints: np.ndarray, n_views: int = 8) -> np.ndarray:
    """(R, n_views, 5) views turning each robot in place through a full turn from its yaw (pitch kept)."""
    viewpoints = np.asarray(viewpoints, float).reshape(-1, 5)
    out = np.repeat(viewpoints[:, None, :], n_views, axis=1).copy()
    out[..., 3] = wrap_angle(viewpoints[:, None, 3] + 2 * np.pi * np.arange(n_views)[None, :] / n_views)
    return out
