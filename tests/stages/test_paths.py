"""Single-robot planning: ATSP solvers, t_lb, grid paths, the executed path and its view sampling."""

import itertools
import logging

import numpy as np
import pytest

from scanfleet.config import OccupancyConfig, RobotConfig
from scanfleet.errors import ConfigError, InputError
from scanfleet.schema import VIEWPOINTS
from scanfleet.stages.esdf import compute_esdf
from scanfleet.stages.occupancy import FREE, OCCUPIED, UNKNOWN, OccupancyGrid
from scanfleet.stages.paths import (
    path_cost, plan_paths, solve_greedy, solve_held_karp, solve_open_atsp, solve_ortools,
)
from scanfleet.config import EsdfConfig, PathConfig
from scanfleet.schema import TOURS, TRAJECTORIES, make_table
from scanfleet.stages.robots import RobotModel, travel_time_lb

RES = 0.1
ROBOT = RobotConfig()
MODEL = RobotModel.from_config(ROBOT)


def random_costs(n, seed):
    rng = np.random.default_rng(seed)
    p = rng.uniform(0, 10, (n + 1, 2))
    yaw = rng.uniform(-np.pi, np.pi, n + 1)
    length = np.linalg.norm(p[:, None] - p[None], axis=2) * rng.uniform(1.0, 1.3, (n + 1, n + 1))
    return MODEL.travel_time_lb(length, yaw[None, :] - yaw[:, None], 0.0)


def esdf_of(states):
    grid = OccupancyGrid(np.zeros(3), states.shape, OccupancyConfig(resolution=RES))
    grid.observed[...] = states != UNKNOWN
    grid.log_odds[...] = np.where(states == OCCUPIED, 1.0, np.where(states == FREE, -1.0, 0.0))
    return compute_esdf(grid, EsdfConfig(), ROBOT)


def open_room(nx=100, ny=60):
    """A known room of nx x ny cells (0.1 m) with walls around it and a floor."""
    states = np.full((nx, ny, 25), FREE, np.int8)
    states[:, :, 0] = OCCUPIED
    states[[0, -1], :, :] = OCCUPIED
    states[:, [0, -1], :] = OCCUPIED
    return states


def tasks_table(vps, ids=None):
    vps = np.asarray(vps, float).reshape(-1, 5)
    n = len(vps)
    ids = np.arange(n) if ids is None else np.asarray(ids)
    return make_table("tasks", {
        "task_id": ids, "kind": ["exploration"] * n, "x": vps[:, 0], "y": vps[:, 1], "z": vps[:, 2],
        "yaw": vps[:, 3], "pitch": vps[:, 4], "gain": np.ones(n), "frontier_cluster": ids,
        "n_cells": np.full(n, 10, np.int32)})


def assignment_table(task_ids, robots):
    return make_table("assignment", {"task_id": np.asarray(task_ids), "robot": np.asarray(robots, np.int32),
                                              "cluster": np.asarray(robots, np.int32)})


# -- ATSP -------------------------------------------------------------------------------------

def test_held_karp_is_exact_against_brute_force():
    for n in range(1, 8):
        C = random_costs(n, n)
        best = min(path_cost(C, o) for o in itertools.permutations(range(1, n + 1)))
        order = solve_held_karp(C)
        assert sorted(order.tolist()) == list(range(1, n + 1))
        assert path_cost(C, order) == pytest.approx(best)


def test_atsp_known_optimum_tasks_on_a_line_and_an_asymmetric_case():
    xs = np.array([0.0, 3.0, 1.0, 2.0, 5.0])  # robot at 0, tasks scattered on a line
    C = np.abs(xs[None] - xs[:, None]) / 0.5
    for solver in (solve_held_karp, solve_greedy, lambda c: solve_ortools(c, 0.0)):
        assert solver(C).tolist() == [2, 3, 1, 4]
    # asymmetric: going 1 -> 2 is cheap, 2 -> 1 is dear
    A = np.array([[0, 1, 1], [0, 0, 1], [0, 9, 0]], float)
    assert solve_held_karp(A).tolist() == [1, 2]
    assert solve_ortools(A, 0.0).tolist() == [1, 2]


def test_auto_solver_uses_held_karp_for_small_tours_and_ortools_above():
    order, solver = solve_open_atsp(random_costs(6, 1), "auto", held_karp_max=12)
    assert solver == "held_karp" and sorted(order.tolist()) == list(range(1, 7))
    C = random_costs(15, 2)
    order, solver = solve_open_atsp(C, "auto", held_karp_max=12, time_limit_s=0.0)
    assert solver == "ortools" and sorted(order.tolist()) == list(range(1, 16))
    exact = path_cost(C, solve_held_karp(C))
    assert path_cost(C, order) <= 1.05 * exact


# -- t_lb -------------------------------------------------------------------------------------

def test_travel_time_lower_bound_is_the_slowest_of_moving_turning_and_tilting():
    assert MODEL.travel_time_lb(1.0, 0.0, 0.0) == pytest.approx(2.0)  # 1 m at 0.5 m/s
    assert MODEL.travel_time_lb(0.1, np.radians(90), 0.0) == pytest.approx(1.5)  # 90 deg at 60 deg/s
    assert MODEL.travel_time_lb(0.1, 0.0, np.radians(30)) == pytest.approx(1.0)  # 30 deg at 30 deg/s
    assert MODEL.travel_time_lb(0.0, np.radians(-340), 0.0) == pytest.approx(1 / 3)  # wraps to 20 deg
    a = np.array([0.0, 0.0, 1.0, np.radians(170), 0.0])
    b = np.array([1.0, 0.0, 1.0, np.radians(-170), np.radians(-15)])
    assert travel_time_lb(a, b, 0.2, MODEL) == pytest.approx(0.5)  # pitch 15 deg dominates (yaw 20 deg: 0.33 s)


# -- plan_paths -------------------------------------------------------------------------------

def view_array(table):
    return np.stack([table[c].to_numpy() for c in ("x", "y", "z", "yaw", "pitch")], axis=1)


def test_executed_path_is_at_most_l_exec_with_views_every_0_4_s():
    esdf = esdf_of(open_room())
    start = np.array([[1.0, 3.0, 1.0, np.pi, 0.0]])  # looking away from the tasks
    tasks = tasks_table([[9.0, 3.0, 1.0, 0.0, 0.0], [5.0, 1.0, 1.0, -np.pi / 2, 0.0]])
    cfg = PathConfig()
    plan = plan_paths(esdf, start, tasks, assignment_table([0, 1], [0, 0]), cfg, ROBOT)
    assert plan.next_views.schema.equals(VIEWPOINTS, check_metadata=False)
    assert plan.tours.schema.equals(TOURS, check_metadata=False)
    assert plan.trajectories.schema.equals(TRAJECTORIES, check_metadata=False)
    assert plan.tours["task_id"].to_pylist() == [1, 0]  # (5, 1) first, then (9, 3)
    views = view_array(plan.next_views)
    path = np.concatenate([start[:, :2], views[:, :2]])
    steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
    assert np.all(steps <= cfg.sample_dt * ROBOT.v_max + 1e-6)  # 0.2 m apart at most
    assert plan.path_length_m[0] == pytest.approx(cfg.l_exec)
    assert steps.sum() <= cfg.l_exec + 1e-6
    # views every 0.4 s (plus one at the task reached); yaw and pitch within their rates
    times = plan.next_views["time_ns"].to_numpy() / 1e9
    gaps = np.diff(np.concatenate([[0.0], times]))
    assert np.all(gaps <= cfg.sample_dt + 1e-6) and np.median(gaps) == pytest.approx(cfg.sample_dt)
    dyaw = np.abs(np.angle(np.exp(1j * np.diff(np.concatenate([start[:, 3], views[:, 3]])))))
    assert np.all(dyaw <= np.radians(ROBOT.yaw_rate_deg) * gaps + 1e-6)
    # task 1 is reached, facing its yaw, with a view taken there
    reached = np.all(np.isclose(views[:, :2], [5.0, 1.0]), axis=1)
    assert reached.any() and views[reached][0, 3] == pytest.approx(-np.pi / 2)
    # the new robot state is the last view; the trajectory starts at the robot at t = 0
    np.testing.assert_allclose(plan.robot_states[0], views[-1])
    traj = plan.trajectories
    assert traj["t_s"][0].as_py() == 0.0 and traj["x"][0].as_py() == 1.0
    assert np.all(np.diff(traj["t_s"].to_numpy()) <= cfg.trajectory_dt + 1e-9)
    assert esdf.lookup(esdf.traversable, views[:, :2]).all()


def test_paths_go_around_walls_through_the_door():
    states = open_room()
    states[50, :, :] = OCCUPIED  # a wall at x = 5 m ...
    states[50, 40:50, 1:21] = FREE  # ... with a 1 m door at y = 4-5 m
    esdf = esdf_of(states)
    start = np.array([[2.0, 1.0, 1.0, 0.0, 0.0]])
    tasks = tasks_table([[8.0, 1.0, 1.0, 0.0, 0.0]])
    plan = plan_paths(esdf, start, tasks, assignment_table([0], [0]), PathConfig(l_exec=30.0, max_views_per_robot=200), ROBOT)
    tour = plan.tours.to_pylist()[0]
    assert tour["status"] == "planned" and tour["length_m"] > 6.0 + 1.0  # longer than the straight 6 m
    assert tour["cost_s"] == pytest.approx(tour["length_m"] / ROBOT.v_max)
    views = view_array(plan.next_views)
    assert np.allclose(views[-1, :2], [8.0, 1.0])  # reached
    assert esdf.lookup(esdf.traversable, views[:, :2]).all()
    crossing = views[np.abs(views[:, 0] - 5.0) < 0.15]
    assert len(crossing) and np.all((crossing[:, 1] > 4.0) & (crossing[:, 1] < 5.0))
    # the smoothed path is close to the shortest path around the door jamb, whose cell centre is at
    # (5.05, 3.95): the robot keeps 0.3 m from it (footprint 0.2 + margin 0.05 + half a cell)
    corner = np.array([5.05, 4.25])
    shortest = np.linalg.norm(corner - [2.0, 1.0]) + np.linalg.norm(corner - [8.0, 1.0])
    assert plan.path_length_m[0] == pytest.approx(tour["length_m"], rel=0.1)
    assert shortest - 0.05 < plan.path_length_m[0] < 1.05 * shortest


def test_unreachable_tasks_are_dropped_with_a_warning_and_recorded(caplog):
    states = open_room()
    states[50, :, :] = OCCUPIED  # a wall with no door
    esdf = esdf_of(states)
    start = np.array([[2.0, 1.0, 1.0, 0.0, 0.0]])
    tasks = tasks_table([[8.0, 1.0, 1.0, 0.0, 0.0], [3.0, 4.0, 1.0, 0.0, 0.0]], ids=[7, 8])
    with caplog.at_level(logging.WARNING):
        plan = plan_paths(esdf, start, tasks, assignment_table([7, 8], [0, 0]), PathConfig(), ROBOT)
    rows = {r["task_id"]: r for r in plan.tours.to_pylist()}
    assert rows[7]["status"] == "unreachable" and rows[7]["order"] == -1 and np.isnan(rows[7]["cost_s"])
    assert rows[8]["status"] == "planned" and rows[8]["order"] == 0
    assert "unreachable" in caplog.text and "[7]" in caplog.text
    assert np.all(view_array(plan.next_views)[:, 0] < 5.0)


def test_idle_robots_stay_and_bad_inputs_raise_clear_errors():
    esdf = esdf_of(open_room())
    starts = np.array([[2.0, 1.0, 1.0, 0.0, 0.0], [7.0, 4.0, 1.0, 1.0, 0.0]])
    tasks = tasks_table([[4.0, 1.0, 1.0, 0.0, 0.0]])
    plan = plan_paths(esdf, starts, tasks, assignment_table([0], [0]), PathConfig(), ROBOT, start_time_s=[10.0, 20.0])
    np.testing.assert_allclose(plan.robot_states[1], starts[1])
    assert set(plan.next_views["robot"].to_pylist()) == {0}
    assert plan.next_views["time_ns"][0].as_py() == pytest.approx(10.4e9)
    assert len(plan.timings["T_sr"]) == 2
    with pytest.raises(InputError, match="at least one robot"):
        plan_paths(esdf, np.zeros((0, 5)), tasks, assignment_table([0], [0]), PathConfig(), ROBOT)
    with pytest.raises(InputError, match="robots"):
        plan_paths(esdf, starts, tasks, assignment_table([0], [5]), PathConfig(), ROBOT)
    with pytest.raises(ConfigError, match="trajectory_backend"):
        plan_paths(esdf, starts, tasks, assignment_table([0], [0]), PathConfig(trajectory_backend="clothoid"), ROBOT)
    empty = plan_paths(esdf, starts, tasks_table(np.zeros((0, 5))), assignment_table([], []), PathConfig(), ROBOT)
    assert empty.next_views.num_rows == 0 and empty.tours.num_rows == 0


def test_a_robot_a_little_off_the_traversable_map_is_snapped_back():
    esdf = esdf_of(open_room())
    start = np.array([[0.2, 3.0, 1.0, 0.0, 0.0]])  # 0.1 m from the wall cells: too close
    assert not esdf.lookup(esdf.traversable, start[:, :2])[0]
    tasks = tasks_table([[3.0, 3.0, 1.0, 0.0, 0.0]])
    plan = plan_paths(esdf, start, tasks, assignment_table([0], [0]), PathConfig(), ROBOT)
    views = view_array(plan.next_views)
    assert np.allclose(views[-1, :2], [3.0, 3.0])
    assert esdf.lookup(esdf.traversable, views[1:, :2]).all()


def test_elkai_adapter_rotates_the_closed_tour_to_start_at_the_robot(monkeypatch):
    import sys
    import types

    from scanfleet.stages.paths import solve_elkai

    class FakeMatrix:
        def __init__(self, rows):
            self.rows = rows

        def solve_tsp(self, runs=1):
            return [2, 0, 3, 1, 2]  # a closed tour that does not start at node 0

    monkeypatch.setitem(sys.modules, "elkai", types.SimpleNamespace(DistanceMatrix=FakeMatrix))
    assert solve_elkai(random_costs(3, 0)).tolist() == [3, 1, 2]
    monkeypatch.setitem(sys.modules, "elkai", None)  # not installed
    with pytest.raises(ConfigError, match="elkai"):
        solve_elkai(random_costs(3, 0))
