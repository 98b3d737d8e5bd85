"""Trajectory backends of plan_paths: the legs of a robot's executed path, timed and sampled into views.

A backend takes the robot's start viewpoint (5,), its legs (`Leg`: polyline to a task and the task),
the robot model and the PathConfig, and returns a `SampledTrajectory`. 'polyline' (here) moves at
v_max along the legs; 'bspline' (`scanfleet.stages.bspline`) fits an optimised B-spline through them.
`plan_paths` picks one by `paths.trajectory_backend`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from scanfleet.config import PathConfig
from scanfleet.stages.robots import RobotModel


def polyline_length(points: np.ndarray) -> float:
    """Length (m) of a polyline (m, 2+)."""
    points = np.asarray(points, float)
    return float(np.linalg.norm(np.diff(points[:, :2], axis=0), axis=1).sum()) if len(points) > 1 else 0.0

@dataclass
class Leg:
    """One leg of the executed path: polyline (m, 2) metres from the previous node to the task, and the task."""

    points: np.ndarray
    target: np.ndarray  # (5,) viewpoint of the task
    task_id: int


@dataclass
class SampledTrajectory:
    """Times t_s (T,) and viewpoints (T, 5) of the motion (row 0 = start, t = 0), which rows are views, length (m)."""

    t_s: np.ndarray
    states: np.ndarray
    is_view: np.ndarray
    length_m: float
    tasks_reached: list[int]


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def _toward(value: float, target: float, max_step: float) -> float:
    delta = target - value
    return target if abs(delta) <= max_step else value + math.copysign(max_step, delta)


def polyline_backend(start: np.ndarray, legs: list[Leg], model: RobotModel, cfg: PathConfig) -> SampledTrajectory:
    """Time the legs at v_max with rate-limited yaw/pitch toward each task; views every sample_dt, at tasks, and at the end.

    The motion is integrated in steps of at most trajectory_dt (cut short at view times and at task
    arrivals): the position advances up to v_max * h along the leg's polyline, yaw and pitch up to
    their rate * h toward the task's; a task is reached when all three are. The executed length
    never exceeds l_exec; at most max_views_per_robot views are taken.
    """
    x, y, z, yaw, pitch = (float(v) for v in start)
    t = travelled = 0.0
    rows = [(0.0, x, y, z, yaw, pitch, False)]
    reached: list[int] = []
    next_view = cfg.sample_dt
    eps = 1e-9
    n_views = 0
    max_time = cfg.max_views_per_robot * cfg.sample_dt + 1.0
    for leg in legs:
        pts = [(float(px), float(py)) for px, py in (leg.points[:, :2] if len(leg.points) >= 2 else [(x, y), leg.target[:2]])]
        seg = 1  # the vertex the robot is heading to
        goal_yaw, goal_pitch = _wrap(float(leg.target[3])), float(leg.target[4])
        arrived = False
        while not arrived and travelled < cfg.l_exec - eps and t < max_time and n_views < cfg.max_views_per_robot:
            h = min(cfg.trajectory_dt, next_view - t)
            remaining = 0.0 if seg >= len(pts) else math.hypot(pts[seg][0] - x, pts[seg][1] - y) + sum(
                math.hypot(pts[q + 1][0] - pts[q][0], pts[q + 1][1] - pts[q][1]) for q in range(seg, len(pts) - 1))
            dyaw = _wrap(goal_yaw - yaw)
            need = max(remaining / model.v_max, abs(dyaw) / model.yaw_rate, abs(goal_pitch - pitch) / model.pitch_rate)
            budget = cfg.l_exec - travelled
            if need <= h + eps and remaining <= budget + eps:
                h, step = need, remaining
                arrived = True
            else:
                step = min(model.v_max * h, remaining, budget)
            travelled += step
            while step > eps and seg < len(pts):  # walk `step` metres along the polyline
                gap = math.hypot(pts[seg][0] - x, pts[seg][1] - y)
                if gap <= step:
                    x, y = pts[seg]
                    step -= gap
                    seg += 1
                else:
                    x += (pts[seg][0] - x) * step / gap
                    y += (pts[seg][1] - y) * step / gap
                    step = 0.0
            if arrived:
                x, y, yaw, pitch = float(leg.target[0]), float(leg.target[1]), goal_yaw, goal_pitch
                reached.append(leg.task_id)
            else:
                yaw = _wrap(yaw + math.copysign(min(abs(dyaw), model.yaw_rate * h), dyaw))
                pitch = _toward(pitch, goal_pitch, model.pitch_rate * h)
            t += h
            is_view = t >= next_view - eps or (arrived and cfg.view_at_tasks)
            rows.append((t, x, y, z, yaw, pitch, is_view))
            if is_view:
                next_view = t + cfg.sample_dt
                n_views += 1
        if not arrived:
            break
    if not rows[-1][6] and len(rows) > 1 and n_views < cfg.max_views_per_robot:
        rows[-1] = (*rows[-1][:6], True)  # the last pose of the iteration is always captured
    data = np.array([r[:6] for r in rows], float)
    return SampledTrajectory(data[:, 0], data[:, 1:], np.array([r[6] for r in rows]), travelled, reached)


TrajectoryBackend = Callable[[np.ndarray, list[Leg], RobotModel, PathConfig], SampledTrajectory]
