"""B-spline trajectory backend: clearance and speed on a corridor with a turn, L_exec, fallbacks, the backend contract."""

import math

import numpy as np
import pytest

from scanfleet.config import EsdfConfig, OccupancyConfig, PathConfig, RobotConfig
from scanfleet.errors import ConfigError
from scanfleet.schema import make_table
from scanfleet.stages.bspline import (
    basis_matrix, bspline_backend, bspline_trajectory, esdf_distance, optimise_leg,
)
from scanfleet.stages.esdf import compute_esdf
from scanfleet.config import BsplineConfig
from scanfleet.stages.occupancy import FREE, OCCUPIED, UNKNOWN, OccupancyGrid
from scanfleet.stages.paths import plan_paths, trajectory_backend
from scanfleet.stages.trajectories import Leg, SampledTrajectory, polyline_backend, profile_accelerations, speed_profile
from scanfleet.stages.robots import RobotModel

RES = 0.1
ROBOT = RobotConfig()
MODEL = RobotModel.from_config(ROBOT)


def walled_box():
    """A free 3 x 2 m box (0.05 m cells, 60 x 40 x 25) with a floor and four walls."""
    states = np.full((60, 40, 25), FREE, np.int8)
    states[:, :, 0] = OCCUPIED
    states[[0, -1], :, :] = OCCUPIED
    states[:, [0, -1], :] = OCCUPIED
    return states


def esdf_of(states, robots_xy):
    grid = OccupancyGrid(np.zeros(3), states.shape, OccupancyConfig(resolution=RES))
    grid.observed[...] = states != UNKNOWN
    grid.log_odds[...] = np.where(states == OCCUPIED, 1.0, np.where(states == FREE, -1.0, 0.0))
    return compute_esdf(grid, EsdfConfig(), ROBOT, np.asarray(robots_xy, float))


def corridor_with_a_turn():
    """An L-shaped corridor 1 m wide: north along x = 0.5..1.5 m from y = 0.5 to 6, then east along y = 5..6 m to x = 6."""
    states = np.full((70, 70, 25), OCCUPIED, np.int8)
    states[5:15, 5:60, 1:] = FREE
    states[5:60, 50:60, 1:] = FREE
    start = np.array([1.0, 1.0, 1.0, math.pi / 2, 0.0])
    return states, start, esdf_of(states, start[None, :2])


def one_task(vp, task_id=7):
    vp = np.asarray(vp, float).reshape(1, 5)
    tasks = make_table("tasks", {
        "task_id": np.array([task_id]), "kind": ["exploration"], "x": vp[:, 0], "y": vp[:, 1], "z": vp[:, 2],
        "yaw": vp[:, 3], "pitch": vp[:, 4], "gain": [1.0], "frontier_cluster": np.array([task_id]),
        "n_cells": np.array([1], np.int32)})
    assignment = make_table("assignment", {"task_id": np.array([task_id]), "robot": np.array([0], np.int32),
                                           "cluster": np.array([0], np.int32)})
    return tasks, assignment


def obstacle_distance(states, xy):
    """Exact distance (m) from points (S, 2) to the nearest obstacle column square of the grid."""
    cols = np.argwhere(states[:, :, 1:].any(axis=2) & (states[:, :, 1:] == OCCUPIED).any(axis=2))
    lo = cols * RES
    hi = lo + RES
    dx = np.maximum(np.maximum(lo[None, :, 0] - xy[:, None, 0], xy[:, None, 0] - hi[None, :, 0]), 0.0)
    dy = np.maximum(np.maximum(lo[None, :, 1] - xy[:, None, 1], xy[:, None, 1] - hi[None, :, 1]), 0.0)
    return np.hypot(dx, dy).min(axis=1)


def test_bspline_stays_clear_by_the_footprint_and_within_the_speed_limit_round_a_corner():
    states, start, esdf = corridor_with_a_turn()
    tasks, assignment = one_task([5.0, 5.5, 1.0, 0.0, -0.2])
    cfg = PathConfig(trajectory_backend="bspline", l_exec=20.0, max_views_per_robot=100)
    plan = plan_paths(esdf, start[None], tasks, assignment, cfg, ROBOT)  # the backend is chosen by the config alone
    assert plan.tasks_reached == [7]
    tr = plan.trajectories
    t = tr["t_s"].to_numpy()
    xy = np.stack([tr["x"].to_numpy(), tr["y"].to_numpy()], axis=1)
    assert obstacle_distance(states, xy).min() >= ROBOT.footprint_radius
    speed = np.linalg.norm(np.diff(xy, axis=0), axis=1) / np.diff(t)
    assert speed.max() <= ROBOT.v_max + 1e-6
    np.testing.assert_allclose(plan.robot_states[0], [5.0, 5.5, 1.0, 0.0, -0.2], atol=1e-9)
    # yaw and pitch within their rate limits
    yaw = tr["yaw"].to_numpy()
    dyaw = np.abs((np.diff(yaw) + np.pi) % (2 * np.pi) - np.pi)
    assert np.all(dyaw <= MODEL.yaw_rate * np.diff(t) + 1e-9)
    assert np.all(np.abs(np.diff(tr["pitch"].to_numpy())) <= MODEL.pitch_rate * np.diff(t) + 1e-9)
    # views every sample_dt (and at the task)
    vt = plan.next_views["time_ns"].to_numpy() / 1e9
    assert np.all(np.diff(vt) <= cfg.sample_dt + 1e-6)


def test_optimised_leg_is_smooth_feasible_and_clear_on_its_own_samples():
    states, start, esdf = corridor_with_a_turn()
    path = np.array([[1.0, 1.0], [1.0, 5.5], [5.0, 5.5]])  # through the corner's centre line
    bcfg = BsplineConfig()
    profile, report = optimise_leg(path, esdf, MODEL, bcfg)
    assert profile is not None and report.kind == "bspline"
    assert report.min_clearance >= ROBOT.footprint_radius
    assert report.max_speed <= bcfg.v_max + 1e-9 and report.max_acceleration <= bcfg.a_max + 1e-9
    np.testing.assert_allclose(profile.xy[0], path[0])
    np.testing.assert_allclose(profile.xy[-1], path[-1])
    dt = np.diff(profile.times)
    v = np.diff(profile.xy, axis=0) / dt[:, None]
    acc = np.diff(v, axis=0) / (0.5 * (dt[1:] + dt[:-1]))[:, None]
    assert np.linalg.norm(v, axis=1).max() <= bcfg.v_max * 1.001
    assert np.linalg.norm(acc, axis=1).max() <= bcfg.a_max * 1.05
    assert obstacle_distance(states, profile.xy).min() >= ROBOT.footprint_radius
    # the corner is cut smoothly: no sharp turn between consecutive samples
    heading = np.arctan2(v[:, 1], v[:, 0])
    moving = np.linalg.norm(v, axis=1) > 0.05
    assert np.abs(np.diff(heading[moving])).max() < 0.2


def test_executed_length_stops_at_l_exec():
    states, start, esdf = corridor_with_a_turn()
    tasks, assignment = one_task([5.0, 5.5, 1.0, 0.0, 0.0])
    cfg = PathConfig(trajectory_backend="bspline", l_exec=3.0)
    plan = plan_paths(esdf, start[None], tasks, assignment, cfg, ROBOT, bspline=BsplineConfig())
    assert plan.path_length_m[0] == pytest.approx(3.0, abs=1e-6)
    assert plan.tasks_reached == []
    xy = np.stack([plan.trajectories["x"].to_numpy(), plan.trajectories["y"].to_numpy()], axis=1)
    assert np.linalg.norm(np.diff(xy, axis=0), axis=1).sum() == pytest.approx(3.0, abs=0.02)


def test_a_leg_that_stays_in_collision_falls_back_to_the_polyline():
    states = np.full((60, 30, 25), FREE, np.int8)
    states[:, :, 0] = OCCUPIED
    states[28:33, :, 1:] = OCCUPIED  # a wall across the room at x = 2.8..3.3
    esdf = esdf_of(states, [[1.0, 1.5]])
    start = np.array([1.0, 1.5, 1.0, 0.0, 0.0])
    leg = Leg(np.array([[1.0, 1.5], [5.0, 1.5]]), np.array([5.0, 1.5, 1.0, 0.0, 0.0]), 3)  # straight through it
    cfg = PathConfig(l_exec=10.0, max_views_per_robot=100)
    traj, report = bspline_trajectory(start, [leg], MODEL, cfg, esdf)
    assert report.mode == "per_leg" and report.fallbacks == 1 and "clearance" in report.splines[0].reason
    reference = polyline_backend(start, [leg], MODEL, cfg)
    np.testing.assert_allclose(traj.states[-1], reference.states[-1])
    assert traj.length_m == pytest.approx(reference.length_m)


def test_backend_contract_and_missing_esdf():
    states, start, esdf = corridor_with_a_turn()
    leg = Leg(np.array([[1.0, 1.0], [1.0, 4.0]]), np.array([1.0, 4.0, 1.0, math.pi / 2, 0.0]), 5)
    cfg = PathConfig()
    traj = trajectory_backend(PathConfig(trajectory_backend="bspline"), esdf)(start, [leg], MODEL, cfg)
    assert isinstance(traj, SampledTrajectory)
    assert traj.t_s[0] == 0.0 and traj.is_view[-1] and traj.tasks_reached == [5]
    assert traj.states.shape[1] == 5 and len(traj.t_s) == len(traj.states) == len(traj.is_view)
    same = bspline_backend(start, [leg], MODEL, cfg, esdf=esdf)
    np.testing.assert_allclose(same.states, traj.states)
    # without an ESDF: the polyline backend, exactly
    fallback = bspline_backend(start, [leg], MODEL, cfg)
    reference = polyline_backend(start, [leg], MODEL, cfg)
    np.testing.assert_allclose(fallback.states, reference.states)
    # no legs / a zero-length leg (turning in place)
    assert len(bspline_backend(start, [], MODEL, cfg, esdf=esdf).t_s) == 1
    turn = Leg(np.array([[1.0, 1.0], [1.0, 1.0]]), np.array([1.0, 1.0, 1.0, 0.0, 0.0]), 9)
    spun = bspline_backend(start, [turn], MODEL, cfg, esdf=esdf)
    assert spun.tasks_reached == [9] and spun.length_m == 0.0
    assert spun.t_s[-1] == pytest.approx((math.pi / 2) / MODEL.yaw_rate)


def test_spline_basis_and_esdf_interpolation():
    B = basis_matrix(8, np.linspace(0, 5, 11))
    np.testing.assert_allclose(B.sum(axis=1), 1.0)  # partition of unity
    P = np.arange(8, dtype=float)[:, None] * np.array([[1.0, 2.0]])
    np.testing.assert_allclose(B @ P, np.stack([np.linspace(1, 6, 11), 2 * np.linspace(1, 6, 11)], axis=1))  # linear
    _, _, esdf = corridor_with_a_turn()
    xy = np.array([[1.03, 2.21], [1.27, 5.43], [3.3, 5.61]])
    d, g = esdf_distance(esdf, xy)
    eps = 1e-5
    for axis in range(2):
        shift = np.zeros(2)
        shift[axis] = eps
        num = (esdf_distance(esdf, xy + shift)[0] - esdf_distance(esdf, xy - shift)[0]) / (2 * eps)
        np.testing.assert_allclose(g[:, axis], num, atol=1e-6)
    assert d[0] == pytest.approx(0.5, abs=0.05)  # mid-corridor: 0.5 m to the wall cell centres


def test_config_validation_and_unknown_backend():
    BsplineConfig().validate()
    with pytest.raises(ConfigError):
        BsplineConfig(a_max=0).validate()
    states, start, esdf = corridor_with_a_turn()
    tasks, assignment = one_task([1.0, 3.0, 1.0, 0.0, 0.0])
    with pytest.raises(ConfigError, match="trajectory_backend"):
        plan_paths(esdf, start[None], tasks, assignment, PathConfig(trajectory_backend="clothoid"), ROBOT)
    assert trajectory_backend(PathConfig(trajectory_backend="polyline"), esdf) is polyline_backend
    assert PathConfig().trajectory_backend == "bspline"  # one motion model for every method


def test_one_spline_passes_through_several_tasks_without_stopping():
    states = walled_box()
    start = np.array([0.8, 0.8, 1.0, 0.0, 0.0])
    esdf = esdf_of(states, start[None, :2])
    targets = [np.array([2.5, 0.8, 1.0, 0.0, 0.0]), np.array([4.0, 1.5, 1.0, 0.4, 0.0]), np.array([4.5, 3.0, 1.0, 1.2, -0.2])]
    legs, prev = [], start
    for k, tgt in enumerate(targets):
        legs.append(Leg(np.stack([prev[:2], tgt[:2]]), tgt, 20 + k))
        prev = tgt
    cfg = PathConfig(l_exec=20.0, max_views_per_robot=100)
    traj, report = bspline_trajectory(start, legs, MODEL, cfg, esdf)
    assert report.mode == "single" and report.splines[0].max_waypoint_error <= BsplineConfig().waypoint_tolerance
    assert traj.tasks_reached == [20, 21, 22]
    np.testing.assert_allclose(traj.states[-1], targets[-1], atol=1e-9)
    # at the intermediate tasks the robot keeps moving
    xy, t = traj.states[:, :2], traj.t_s
    for tgt in targets[:2]:
        k = int(np.argmin(np.linalg.norm(xy - tgt[:2], axis=1)))
        assert np.linalg.norm(xy[k] - tgt[:2]) <= 0.1
        speed = np.linalg.norm(xy[k + 1] - xy[k - 1]) / (t[k + 1] - t[k - 1])
        assert speed > 0.2
    # quicker than stopping at every task (one rest-to-rest spline per leg)
    stops = sum(np.linalg.norm(leg.points[1] - leg.points[0]) / 0.5 + 2 * 0.5 / 0.5 for leg in legs)
    assert traj.t_s[-1] < stops
    # a view at each task
    for tgt in targets:
        assert np.any(np.all(np.isclose(traj.states[traj.is_view][:, 3:], tgt[3:]), axis=1))


def test_backend_reports_polyline_fallbacks_without_crashing(caplog):
    """A leg the optimiser cannot clear falls back to the polyline and is logged (this path once crashed)."""
    import logging

    import scanfleet.stages.bspline as bs

    class Report:  # what bspline_trajectory returns when a leg fell back
        fallbacks = 1

    original = bs.bspline_trajectory
    bs.bspline_trajectory = lambda *args, **kwargs: ("trajectory", Report())
    try:
        with caplog.at_level(logging.DEBUG, logger="scanfleet.stages.bspline"):
            assert bs.bspline_backend(None, [1, 2], None, None, esdf=object()) == "trajectory"
    finally:
        bs.bspline_trajectory = original
    assert "1 of 2 legs fell back" in caplog.text


def test_per_segment_timing_keeps_the_path_and_the_limits_and_is_faster():
    from dataclasses import replace

    # a straight 4 m path: the trapezoid, 4 / 0.5 + 0.5 / 0.5 = 9 s (1 s of the way to accelerate and to brake)
    s = np.linspace(0.0, 4.0, 801)
    times, speeds = speed_profile(s, np.zeros_like(s), 0.5, 0.5)
    assert times[-1] == pytest.approx(9.0, rel=1e-3) and speeds.max() == pytest.approx(0.5)
    states, start, esdf = corridor_with_a_turn()
    path = np.array([[1.0, 1.0], [1.0, 5.5], [5.0, 5.5]])
    stretched, _ = optimise_leg(path, esdf, MODEL, replace(BsplineConfig(), retime=False))
    bcfg = BsplineConfig()
    timed, report = optimise_leg(path, esdf, MODEL, bcfg)
    assert timed is not None and timed.duration < stretched.duration
    np.testing.assert_allclose(timed.xy, stretched.xy)  # the same geometry, only the timing changes
    # the spline's own derivatives: speed and tangential + centripetal acceleration within the limits
    assert timed.speeds.max() <= bcfg.v_max + 1e-9
    assert profile_accelerations(timed.s, timed.speeds, timed.curvature).max() <= bcfg.a_max * (1 + 1e-6)
    assert report.max_acceleration <= bcfg.a_max * (1 + 1e-6)
    # and close to what the limits allow: mean speed over the motion within 25 % of v_max on this 8.5 m L-path
    assert timed.length / timed.duration >= 0.75 * bcfg.v_max
    assert report.min_clearance >= ROBOT.footprint_radius


def executed_kinematics(traj):
    """Speeds (T-1,) and accelerations (T-2,) of a sampled trajectory by divided differences (mean over each step)."""
    t, xy = traj.t_s, traj.states[:, :2]
    keep = np.concatenate([[True], np.diff(t) > 1e-9])
    t, xy = t[keep], xy[keep]
    v = np.diff(xy, axis=0) / np.diff(t)[:, None]
    mid = 0.5 * (t[1:] + t[:-1])
    a = np.diff(v, axis=0) / np.diff(mid)[:, None]
    return np.linalg.norm(v, axis=1), np.linalg.norm(a, axis=1)


@pytest.mark.parametrize("backend", ["bspline", "polyline"])
def test_limits_hold_along_every_executed_trajectory(backend):
    """Both backends under v_max and a_max: on the rows every trajectory_dt and views every 0.4 s, tasks with turns,
    the cut at L_exec or by the view cap, and the robot at rest at the start and where its motion ends."""
    states = walled_box()
    start = np.array([0.8, 0.8, 1.0, 0.0, 0.0])
    esdf = esdf_of(states, start[None, :2])
    targets = [np.array([2.5, 0.8, 1.0, 2.5, 0.0]), np.array([4.0, 1.5, 1.0, 0.4, 0.0]), np.array([4.5, 3.0, 1.0, -1.2, -0.2]),
               np.array([1.0, 3.0, 1.0, 0.0, 0.0])]
    legs, prev = [], start
    for k, tgt in enumerate(targets):
        legs.append(Leg(np.stack([prev[:2], 0.5 * (prev[:2] + tgt[:2]) + [0.2, -0.2], tgt[:2]]), tgt, 20 + k))
        prev = tgt
    for l_exec, max_views in ((20.0, 200), (4.0, 200), (20.0, 12)):  # all legs; cut at L_exec; cut by the view cap
        cfg = PathConfig(l_exec=l_exec, max_views_per_robot=max_views, trajectory_backend=backend)
        traj = trajectory_backend(cfg, esdf, BsplineConfig())(start, legs, MODEL, cfg)
        speed, acc = executed_kinematics(traj)
        assert traj.length_m > (3.9 if max_views > 12 else 1.0)
        assert speed.max() <= MODEL.v_max * 1.001
        assert acc.max() <= MODEL.a_max * 1.05, (backend, l_exec, acc.max())
        assert speed[0] < 0.06 and speed[-1] < 0.06  # from rest, to rest
        views = traj.t_s[traj.is_view]
        assert np.diff(views).max() <= cfg.sample_dt + 1e-9
        assert np.abs(np.diff(traj.states[:, 3])).max() <= MODEL.yaw_rate * cfg.trajectory_dt + 1e-6




@pytest.mark.parametrize("backend", ["bspline", "polyline"])
def test_a_task_left_the_way_the_robot_came_is_a_stop(backend):
    """Out to a task and back along the same line: the spline has a cusp at the task, where the robot must be at
    rest (it reversed at speed before, 10 m/s^2 by divided differences; found in `make run`'s apartment run)."""
    states = walled_box()
    start = np.array([0.8, 1.5, 1.0, 0.0, 0.0])
    esdf = esdf_of(states, start[None, :2])
    out, back = np.array([3.5, 1.5, 1.0, 0.0, 0.0]), np.array([1.5, 1.5, 1.0, math.pi, 0.0])
    legs = [Leg(np.stack([start[:2], out[:2]]), out, 1), Leg(np.stack([out[:2], back[:2]]), back, 2)]
    cfg = PathConfig(l_exec=20.0, max_views_per_robot=200, trajectory_backend=backend)
    traj = trajectory_backend(cfg, esdf, BsplineConfig())(start, legs, MODEL, cfg)
    speed, acc = executed_kinematics(traj)
    assert traj.length_m > 4.5
    assert acc.max() <= MODEL.a_max * 1.05, acc.max()


def test_cusp_samples_flags_where_a_path_turns_back():
    """The sample where a sampled path reverses is flagged, also across a repeated point; gentle turns are not."""
    from scanfleet.stages.trajectories import cusp_samples

    xy = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [2.0, 0.0], [1.0, 0.1], [1.0, 1.0], [1.5, 2.0]])
    assert cusp_samples(xy).tolist() == [False, False, False, True, False, False, False]
    assert not cusp_samples(np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.5], [3.0, 1.5]])).any()


def test_a_robot_that_reaches_l_exec_while_moving_is_brought_to_rest():
    """A profile whose own stop lies beyond L_exec (a per-leg spline longer than the grid path the stop was measured
    on) used to end the iteration at speed: 0.2 m/s to 0 in one row, 4 m/s^2, in make run's apartment run."""
    from scanfleet.stages.trajectories import polyline_profile, sample_to_rest

    start = np.array([0.0, 0.0, 1.0, 0.0, 0.0])
    target = np.array([8.0, 0.0, 1.0, 0.0, 0.0])
    leg = Leg(np.stack([start[:2], target[:2]]), target, 7)
    cfg = PathConfig(l_exec=3.0, max_views_per_robot=200)
    profile = polyline_profile(np.stack([start[:2], target[:2]]), MODEL.v_max, MODEL.a_max, np.array([8.0]), stop_length=5.0)  # stop past L_exec
    traj = sample_to_rest(start, [(profile, [(leg, True)])], MODEL, cfg)
    speed, acc = executed_kinematics(traj)
    assert 2.0 < traj.length_m <= 3.0 + 1e-6
    assert speed[-1] < 0.06 and acc.max() <= MODEL.a_max * 1.05, (speed[-1], acc.max())
    assert 7 not in traj.tasks_reached
