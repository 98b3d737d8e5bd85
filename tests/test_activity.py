"""Per-robot activity (scanfleet.activity): kinematics of trajectory rows and the per-iteration table."""

import math

import numpy as np
import pyarrow as pa
import pytest

from scanfleet.activity import activity_metrics, iteration_activity, robot_activity, trajectory_kinematics
from scanfleet.schema import ROBOT_ACTIVITY


def trapezoid_rows(length=3.0, v=0.5, a=0.5, dt=0.1):
    """Rows of a rest-to-rest straight motion with a trapezoidal speed profile, then a 90 degree turn in place."""
    ramp = v / a
    cruise = (length - v * ramp) / v
    total = 2 * ramp + cruise
    t = np.arange(0.0, total + 1e-9, dt)
    t = np.append(t[t < total], total)
    s = np.where(t < ramp, 0.5 * a * t ** 2,
                 np.where(t < ramp + cruise, 0.5 * v * ramp + v * (t - ramp), length - 0.5 * a * (total - t) ** 2))
    turn_t = total + np.arange(1, 16) * dt
    t = np.concatenate([t, turn_t])
    xy = np.stack([np.concatenate([s, np.full(15, length)]), np.zeros(len(t))], axis=1)
    yaw = np.concatenate([np.zeros(len(s)), np.linspace(0, math.pi / 2, 16)[1:]])
    return t, xy, np.stack([yaw, np.zeros(len(t))], axis=1), total


def test_kinematics_of_a_trapezoid_and_a_turn_in_place():
    t, xy, angles, total = trapezoid_rows()
    k = trajectory_kinematics(t, xy, angles)
    assert k["length_m"] == pytest.approx(3.0)
    assert k["moving_s"] == pytest.approx(total) and k["turning_s"] == pytest.approx(1.5)
    assert k["duration_s"] == pytest.approx(total + 1.5)
    assert k["mean_speed"] == pytest.approx(3.0 / (total + 1.5))
    assert k["max_speed"] == pytest.approx(0.5, abs=1e-6)
    assert k["max_acceleration"] == pytest.approx(0.5, rel=0.02)
    # a robot that starts at full speed shows the jump (from rest before the iteration)
    jump = trajectory_kinematics(np.array([0.0, 0.1, 0.2]), np.array([[0, 0], [0.05, 0], [0.1, 0]]), np.zeros((3, 2)))
    assert jump["max_acceleration"] == pytest.approx(10.0)


def test_the_activity_table_of_one_iteration():
    t, xy, angles, _ = trapezoid_rows()
    traj = pa.table({"robot": np.zeros(len(t), np.int32), "t_s": t, "x": xy[:, 0], "y": xy[:, 1], "z": np.ones(len(t)),
                     "yaw": angles[:, 0], "pitch": angles[:, 1]})
    tasks = pa.table({"task_id": [1, 2, 1_000_000, 1_000_001], "kind": ["exploration", "exploration", "reconstruction", "reconstruction"]})
    assignment = pa.table({"task_id": [1, 1_000_000, 2], "robot": [0, 0, 0], "cluster": [0, 0, 0]})
    tours = pa.table({"robot": [0, 0, 0], "task_id": [1, 1_000_000, 2], "status": ["planned", "planned", "unreachable"],
                      "reached": [True, False, False]})
    modes = pa.table({"robot": [0, 1], "mode": ["reconstruction", "exploration"]})
    views = pa.table({"robot": np.zeros(7, np.int32)})
    tables = {"tasks": tasks, "assignment": assignment, "tours": tours, "trajectories": traj, "modes": modes, "next_views": views}
    cols = iteration_activity(3, 2, tables)
    assert cols["mode"] == ["reconstruction", "exploration"]
    assert cols["exp_tasks_assigned"] == [2, 0] and cols["rec_tasks_assigned"] == [1, 0]
    assert cols["exp_tasks_reached"] == [1, 0] and cols["rec_tasks_reached"] == [0, 0]
    assert cols["rec_tasks_not_reached"] == [1, 0] and cols["rec_tasks_unreachable"] == [0, 0]
    assert cols["rec_tasks_generated"] == [2, 2] and cols["rec_tasks_unassigned"] == [1, 1]
    assert cols["idle"] == [False, True] and cols["views"] == [7, 0]
    table = robot_activity([(3, tables), (4, {})], 2)
    assert table.schema.equals(ROBOT_ACTIVITY, check_metadata=False) and table.num_rows == 4
    assert table["mode"].to_pylist()[2:] == ["pooled", "pooled"]  # no modes stored: one pool
    metrics = {m.name: m.value for m in activity_metrics(table)}
    assert metrics["max_acceleration"] == pytest.approx(0.5, rel=0.02) and metrics["idle_robot_iterations"] == 3
