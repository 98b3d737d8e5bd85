"""The re-implemented baselines: ACAMS (modes, modified MDMTSP by insertion) and MS3DSR (surface elements,
TSP-greedy allocation), their shared travel costs, and a run of each in the loop on the tiny scene."""

import math

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from scanfleet.config import (AcamsConfig, EsdfConfig, FrontierConfig, Ms3dsrConfig, OccupancyConfig, PathConfig,
                              ReconTaskConfig, RobotConfig, RunConfig, SensorConfig)
from scanfleet.configure import build_config
from scanfleet.stages.acams import (EXPLORATION, RECONSTRUCTION, incomplete_points, incompleteness_scores,
                                    incompleteness_tasks, insertion_assignment, solve_mdmtsp)
from scanfleet.run.planning import baseline_assignment
from scanfleet.stages.baselines import travel_cost_matrix
from scanfleet.stages.esdf import compute_esdf
from scanfleet.stages.ms3dsr import (greedy_allocation, surface_element_tasks, surface_elements, update_element_visits,
                                     visits_dict, visits_table)
from scanfleet.stages.occupancy import FREE, OCCUPIED, UNKNOWN, OccupancyGrid
from scanfleet.stages.paths import path_cost, solve_held_karp
from scanfleet.stages.recon_tasks import viewpoint_positions_free

RES = 0.1
ROBOT = RobotConfig()
SENSOR = SensorConfig()
V = ROBOT.v_max


def make_grid(states: np.ndarray) -> OccupancyGrid:
    grid = OccupancyGrid(np.zeros(3), states.shape, OccupancyConfig(resolution=RES))
    grid.observed[...] = states != UNKNOWN
    grid.log_odds[...] = np.where(states == OCCUPIED, 1.0, np.where(states == FREE, -1.0, 0.0))
    return grid


def room(nx=60, ny=60, nz=25) -> np.ndarray:
    """A walled room of nx x ny cells (0.1 m) with a floor, everything inside known free."""
    states = np.full((nx, ny, nz), FREE, np.int8)
    states[:, :, 0] = OCCUPIED
    states[[0, -1], :, :] = OCCUPIED
    states[:, [0, -1], :] = OCCUPIED
    return states


def euclid_costs(robots_xy, tasks_xy) -> np.ndarray:
    """(R + N, R + N) travel times (s) at v_max in open space."""
    nodes = np.concatenate([np.asarray(robots_xy, float), np.asarray(tasks_xy, float)])
    return np.linalg.norm(nodes[:, None] - nodes[None], axis=2) / V


def tour_time(C, r, tour, R):
    return path_cost(C[np.ix_([r] + [R + t for t in tour], [r] + [R + t for t in tour])], np.arange(1, len(tour) + 1))


# -- shared travel costs ------------------------------------------------------------------------------


def test_travel_costs_are_straight_in_the_open_around_walls_otherwise_and_infinite_across_them():
    states = room()
    states[30, 1:50, :] = OCCUPIED  # a wall at x = 3 m with a gap at its north end (y > 5 m)
    states[45:59, 40:59, :] = OCCUPIED  # a closed block; a viewpoint inside it reaches nothing
    grid = make_grid(states)
    esdf = compute_esdf(grid, EsdfConfig(), ROBOT)
    vps = np.array([[1.0, 1.0, 1, 0, 0], [2.0, 2.0, 1, 0, 0], [4.0, 1.0, 1, 0, 0], [5.2, 5.2, 1, 0, 0]])
    cost = travel_cost_matrix(esdf, vps, PathConfig(snap_radius=0.3), ROBOT)
    L = cost.length_m
    assert L[0, 1] == pytest.approx(math.hypot(1, 1))  # line of sight: straight
    assert L[0, 2] > 2 * 4.0  # around the wall through the gap near y = 5.5 m
    assert np.allclose(L[:3, :3], L[:3, :3].T) and np.all(np.diag(L)[:3] == 0)
    assert np.isinf(L[3, :3]).all() and np.isinf(cost.time_s[:3, 3]).all()
    assert cost.time_s[0, 1] == pytest.approx(L[0, 1] / V)


# -- ACAMS ----------------------------------------------------------------------------------------


def test_insertion_gives_every_task_to_one_robot_and_beats_the_nearest_robot_assignment_on_a_skewed_case():
    # robot 0 stands between two groups of tasks and is the nearest to all of them; robot 1 is a little off to the side
    left = np.stack([np.linspace(-3.4, -2.6, 5), np.zeros(5)], axis=1)
    right = np.stack([np.linspace(2.6, 3.4, 5), np.zeros(5)], axis=1)
    tasks_xy = np.concatenate([left, right])
    robots = np.array([[-0.5, 0.0], [0.0, 2.0]])
    C = euclid_costs(robots, tasks_xy)
    R, N = 2, len(tasks_xy)
    cfg = AcamsConfig()
    tours, costs, solves = insertion_assignment(C, np.ones((R, N), bool), cfg)
    assert sorted(t for tour in tours for t in tour) == list(range(N))  # each task exactly once
    assert costs == pytest.approx([tour_time(C, r, tours[r], R) for r in range(R)])
    assert solves > 0  # the tours were re-solved while assigning
    # naive: every task to its nearest robot, each tour then solved exactly
    nearest = np.argmin(C[:R, R:], axis=0)
    assert (nearest == 0).all()
    naive_tour = [R + t for t in range(N)]
    sub = C[np.ix_([0] + naive_tour, [0] + naive_tour)]
    naive_cost = path_cost(sub, solve_held_karp(sub))
    J_naive = naive_cost + cfg.makespan_weight * naive_cost
    J = costs.sum() + cfg.makespan_weight * costs.max()
    assert J < 0.7 * J_naive
    assert set(tours[0]) == set(range(5)) and set(tours[1]) == set(range(5, 10))  # one group each


def test_insertion_keeps_tasks_to_their_allowed_robots():
    tasks_xy = np.array([[1.0, 0.0], [2.0, 0.0], [3.0, 0.0]])
    C = euclid_costs([[0.0, 0.0], [0.0, 1.0]], tasks_xy)
    allowed = np.array([[True, False, False], [False, True, False]])  # task 2: no robot
    tours, _, _ = insertion_assignment(C, allowed, AcamsConfig())
    assert tours == [[0], [1]]


def test_modes_follow_the_tasks_near_each_robot_and_every_kind_gets_a_robot():
    exp_xy = np.array([[-3.0, 0.0], [-3.5, 0.5], [-4.0, 0.0]])
    rec_xy = np.array([[3.0, 0.0], [3.5, 0.5], [4.0, 0.0], [3.5, -0.5]])
    kinds = np.array([EXPLORATION] * 3 + [RECONSTRUCTION] * 4, dtype=object)
    robots = np.array([[-1.0, 0.0], [1.0, 0.0], [-1.0, 1.0]])
    C = euclid_costs(robots, np.concatenate([exp_xy, rec_xy]))
    sol = solve_mdmtsp(C, kinds, AcamsConfig())
    assert (sol.robot_of_task >= 0).all()
    assert sol.modes[1] == RECONSTRUCTION and sol.modes[0] == EXPLORATION
    for r, tour in enumerate(sol.tours):
        assert all(kinds[t] == sol.modes[r] for t in tour)  # a robot's tour holds tasks of its mode only
    # both robots near the exploration tasks: the reconstruction tasks still get one of them
    robots = np.array([[-2.0, 0.0], [-2.0, 1.0]])
    sol = solve_mdmtsp(euclid_costs(robots, np.concatenate([exp_xy, rec_xy])), kinds, AcamsConfig())
    assert sorted(sol.modes) == [EXPLORATION, RECONSTRUCTION] and (sol.robot_of_task >= 0).all()
    assert sol.n_assignments >= 2  # the mode search tried switches


def box_world():
    """A room with two boxes: box 1 seen all round; box 2 with unknown space behind it (its east side unseen)."""
    states = room(nz=20)
    states[15:21, 25:31, 1:8] = OCCUPIED  # box 1, x 1.5-2.1 m
    states[38:44, 25:31, 1:8] = OCCUPIED  # box 2, x 3.8-4.4 m
    states[44:50, 22:34, 1:12] = UNKNOWN  # behind box 2
    grid = make_grid(states)
    pts, owner = [], []
    for iid, x0 in ((1, 1.5), (2, 3.8)):
        ys, zs = np.meshgrid(np.arange(2.52, 3.1, 0.05), np.arange(0.12, 0.8, 0.05), indexing="ij")
        for x in (x0, x0 + 0.6):  # west and east faces
            pts.append(np.stack([np.full(ys.size, x), ys.ravel(), zs.ravel()], axis=1))
            owner.append(np.full(ys.size, iid))
    S = np.concatenate(pts)
    point_instance = np.concatenate(owner).astype(np.int64)
    return grid, S, point_instance


def test_incompleteness_marks_the_open_side_of_an_object_and_its_tasks_look_there():
    grid, S, point_instance = box_world()
    incomplete = incomplete_points(S, grid, 0.25)
    ids, score = incompleteness_scores(point_instance, incomplete)
    assert list(ids) == [1, 2] and score[0] == 0 and score[1] > 0.3
    assert np.all(S[incomplete, 0] > 4.0)  # only box 2's east face
    esdf = compute_esdf(grid, EsdfConfig(), ROBOT, np.array([[1.0, 1.0]]))
    instances = pa.table({"instance_id": pa.array([1, 2, 7], pa.int64()), "label": ["box", "box", "wall"]})
    out = incompleteness_tasks(S, point_instance, instances, grid, esdf, AcamsConfig(), ReconTaskConfig(), ROBOT, SENSOR)
    assert out.tasks.num_rows >= 1 and set(out.tasks["kind"].to_pylist()) == {RECONSTRUCTION}
    assert set(out.pois["instance_id"].to_pylist()) == {2}
    assert np.all(out.tasks["task_id"].to_numpy() >= ReconTaskConfig().task_id_base)
    # structure instances get no task, however incomplete
    walls = pa.table({"instance_id": pa.array([2], pa.int64()), "label": ["wall"]})
    assert incompleteness_tasks(S, point_instance, walls, grid, esdf, AcamsConfig(), ReconTaskConfig(), ROBOT,
                                SENSOR).tasks.num_rows == 0


def test_acams_assignment_tables_on_a_grid():
    grid, S, point_instance = box_world()
    robots = np.array([[1.0, 1.0, 1.0, 0, 0], [1.0, 5.0, 1.0, 0, 0]])
    esdf = compute_esdf(grid, EsdfConfig(), ROBOT, robots[:, :2])
    tasks = pa.table({"task_id": pa.array([0, 1, 1_000_000], pa.int64()), "kind": [EXPLORATION, EXPLORATION, RECONSTRUCTION],
                      "x": [1.0, 1.5, 3.5], "y": [2.0, 4.5, 1.5], "z": [1.0] * 3, "yaw": [0.0] * 3, "pitch": [0.0] * 3})
    out = baseline_assignment("acams", tasks, robots, esdf, RunConfig(robot=ROBOT))
    assert sorted(out.assignment["task_id"].to_pylist()) == [0, 1, 1_000_000]
    mode = dict(zip(out.modes["robot"].to_pylist(), out.modes["mode"].to_pylist()))
    kind = dict(zip(tasks["task_id"].to_pylist(), tasks["kind"].to_pylist()))
    assert all(kind[t] == mode[r] for t, r in zip(out.assignment["task_id"].to_pylist(), out.assignment["robot"].to_pylist()))
    assert out.modes["n_exp_local"].to_pylist() == [sum(kind[t] == EXPLORATION and r == robot for t, r in
                                                        zip(out.assignment["task_id"].to_pylist(),
                                                            out.assignment["robot"].to_pylist())) for robot in (0, 1)]
    assert out.timings["T_colla"] > 0


# -- MS3DSR ---------------------------------------------------------------------------------------


def frontier_world():
    """A room whose east part (x > 4.5 m) is unknown, with a box (fully seen) near its middle."""
    states = room()
    states[45:59, 1:59, 1:] = UNKNOWN
    states[25:31, 27:33, 0:8] = OCCUPIED
    return make_grid(states)


def test_surface_element_viewpoints_lie_in_free_space_and_face_their_element():
    grid = frontier_world()
    robots = np.array([[1.0, 1.0], [1.0, 5.0]])
    esdf = compute_esdf(grid, EsdfConfig(), ROBOT, robots)
    cfg = Ms3dsrConfig()
    out = surface_element_tasks(grid, esdf, cfg, FrontierConfig(), 0.0, ROBOT, SENSOR)
    tasks, elements = out.tasks, out.elements
    assert tasks.num_rows >= 4 and set(tasks["kind"].to_pylist()) == {"exploration"}
    assert np.all(tasks["task_id"].to_numpy() >= cfg.task_id_base)
    # the surface frontier here is where the room's walls meet the unknown part: near x = 4.5 m, at y = 0 or 6 m
    assert np.all(elements["x"].to_numpy() > 4.0)
    assert np.all(np.minimum(elements["y"].to_numpy(), 6.0 - elements["y"].to_numpy()) < 0.3)
    vps = np.stack([tasks[c].to_numpy() for c in ("x", "y", "z", "yaw", "pitch")], axis=1)
    assert viewpoint_positions_free(vps[:, :2], esdf, grid).all()
    by_task = {t: i for i, t in enumerate(elements["task_id"].to_pylist()) if t >= 0}
    for k, task_id in enumerate(tasks["task_id"].to_pylist()):
        e = by_task[task_id]
        element = np.array([elements[c][e].as_py() for c in ("x", "y", "z")])
        normal = np.array([elements[c][e].as_py() for c in ("nx", "ny")])
        to_element = element[:2] - vps[k, :2]
        assert abs(math.remainder(vps[k, 3] - math.atan2(to_element[1], to_element[0]), 2 * math.pi)) < 1e-6  # yaw at it
        assert np.dot(-to_element, normal) > 0  # on its observed side
        assert min(abs(np.linalg.norm(to_element) - d) for d in cfg.view_distances) < 1e-6
        assert int(elements["element_id"][e].as_py()) == tasks["frontier_cluster"][k].as_py()
    assert np.all(tasks["gain"].to_numpy() >= cfg.min_gain)


def test_surface_elements_keep_their_ids_and_visited_ones_are_given_up():
    grid = frontier_world()
    cfg = Ms3dsrConfig()
    first = surface_elements(grid, cfg)
    again = surface_elements(grid, cfg)
    assert len(first.element_id) > 2 and np.array_equal(first.element_id, again.element_id)
    gone = int(first.element_id[0])
    tasks = pa.table({"task_id": pa.array([cfg.task_id_base, 5], pa.int64()), "frontier_cluster": pa.array([gone, 9], pa.int64())})
    tours = pa.table({"task_id": pa.array([cfg.task_id_base, 5], pa.int64()), "reached": [True, True]})
    visits = update_element_visits({}, tasks, tours, cfg.task_id_base)
    assert visits == {gone: 1}  # a frontier task (id below the base) is not an element's
    visits = update_element_visits(visits_dict(visits_table(visits)), tasks, tours, cfg.task_id_base)
    assert visits == {gone: 2}
    left = surface_elements(grid, cfg, visits=visits)
    assert gone not in left.element_id and len(left.element_id) == len(first.element_id) - 1


def test_greedy_allocation_spreads_the_robots_and_skips_what_they_cannot_reach():
    # two robots side by side, two groups of three overlapping viewpoints in opposite directions
    left = np.array([[-3.0, 0.0], [-3.2, 0.2], [-3.2, -0.2]])
    right = np.array([[3.0, 0.0], [3.2, 0.2], [3.2, -0.2]])
    xy = np.concatenate([left, right])
    vps = np.concatenate([xy, np.ones((6, 1)), np.concatenate([np.full((3, 1), math.pi), np.zeros((3, 1))]),
                          np.zeros((6, 1))], axis=1)
    C = euclid_costs([[0.0, 0.1], [0.0, -0.1]], xy)
    robot_of, taken = greedy_allocation(C, np.full(6, 10.0), vps, 2, Ms3dsrConfig(max_viewpoints_per_robot=3))
    groups = [{0 if v < 3 else 1 for v in t} for t in taken]
    assert (robot_of >= 0).all() and all(len(g) == 1 for g in groups) and groups[0] != groups[1]
    # without the overlap discount the nearer robot takes a whole group and the next best too
    _, taken = greedy_allocation(C, np.full(6, 10.0), vps, 2, Ms3dsrConfig(max_viewpoints_per_robot=3, overlap_discount=0.0))
    assert len({0 if v < 3 else 1 for v in taken[0]}) == 1 and len(taken[0]) == 3
    # a viewpoint no robot reaches is never taken; a limit of one each stops early
    C[:, 2] = C[2, :] = np.inf
    robot_of, taken = greedy_allocation(C, np.full(6, 10.0), vps, 2, Ms3dsrConfig(max_viewpoints_per_robot=1))
    assert robot_of[0] == -1 and [len(t) for t in taken] == [1, 1]


def test_ms3dsr_allocation_on_a_grid_assigns_reachable_viewpoints_only():
    grid = frontier_world()
    robots = np.array([[1.0, 1.0, 1.0, 0, 0], [1.0, 5.0, 1.0, 0, 0]])
    esdf = compute_esdf(grid, EsdfConfig(), ROBOT, robots[:, :2])
    tasks = surface_element_tasks(grid, esdf, Ms3dsrConfig(), FrontierConfig(), 0.0, ROBOT, SENSOR).tasks
    out = baseline_assignment("ms3dsr", tasks, robots, esdf, RunConfig(robot=ROBOT))
    counts = np.bincount(out.assignment["robot"].to_numpy(), minlength=2)
    assert out.modes is None and list(counts) == [3, 3]  # each robot takes its next best views
    assert set(out.assignment["task_id"].to_pylist()) <= set(tasks["task_id"].to_pylist())
    assert out.timings["T_colla"] > 0


# -- in the loop ----------------------------------------------------------------------------------


@pytest.mark.parametrize("name, gaussians", [("ACAMS", False), ("MS3DSR", True)])
def test_each_baseline_runs_in_the_loop_on_the_tiny_scene(name, gaussians, tmp_path):
    """Neither baseline needs the 3DGS map: ACAMS runs without it (its objects' surface is then the TSDF's)."""
    from scanfleet.run.pipeline import run_reconstruction

    cfg = build_config("smoke", overrides={"variant": name, "scene": "tiny", "capture.view_budget": 30,
                                           "gaussians.enabled": gaussians})
    assert cfg.variant == name and cfg.paths.trajectory_backend == "bspline" and cfg.tasks.use_pitch
    summary = run_reconstruction(cfg, tmp_path, progress=False)
    assert summary.iterations >= 2 and 0 < summary.metrics["views"] <= 30 and summary.metrics["coverage"] > 0.3
    iters = sorted(summary.run_dir.glob("iter_*"))
    assigned = 0
    for it in iters:
        for stage, names in (("generate_tasks", ("tasks", "planning_times")), ("assign_modes", ("modes", "planning_times")),
                             ("cluster", ("assignment", "planning_times")),
                             ("plan_paths", ("tours", "trajectories", "next_views", "robots", "planning_times"))):
            for artifact in names:
                assert (it / stage / f"{artifact}.parquet").is_file(), (it.name, stage, artifact)
        assigned += pq.read_table(it / "cluster" / "assignment.parquet").num_rows
        timed = set(pq.read_table(it / "timings.parquet")["stage"].to_pylist())
        assert {"T_task", "T_colla", "T_sr"} <= timed
        if name == "ACAMS":
            modes = pq.read_table(it / "cluster" / "modes.parquet")
            assert set(modes["mode"].to_pylist()) <= {EXPLORATION, RECONSTRUCTION}
        else:
            assert (it / "generate_tasks" / "surface_elements.parquet").is_file()
            tasks = pq.read_table(it / "generate_tasks" / "tasks.parquet")
            assert np.all(tasks["task_id"].to_numpy() >= Ms3dsrConfig().task_id_base)
    assert assigned > 0
    if name == "ACAMS":
        kinds = set()
        for it in iters:
            kinds |= set(pq.read_table(it / "generate_tasks" / "tasks.parquet")["kind"].to_pylist())
        assert kinds == {EXPLORATION, RECONSTRUCTION}


def wall_faces():
    """Vertices (V, 3) on the inner faces of frontier_world's south (y = 0.1 m) and north (y = 5.9 m) walls, every
    2 cm, with normals all (0, -1, 0): right for the north wall, the wrong sign for the south one."""
    x, z = np.meshgrid(np.arange(0.12, 5.9, 0.02), np.arange(0.12, 2.4, 0.02), indexing="ij")
    south = np.stack([x.ravel(), np.full(x.size, 0.1), z.ravel()], axis=1)
    north = np.stack([x.ravel(), np.full(x.size, 5.9), z.ravel()], axis=1)
    vertices = np.concatenate([south, north])
    return vertices, np.tile([0.0, -1.0, 0.0], (len(vertices), 1))


def test_the_tsdf_surface_frontier_is_where_the_surface_meets_the_unknown_with_normals_to_the_free_side():
    from scanfleet.stages.ms3dsr import tsdf_surface_frontier

    grid = frontier_world()
    vertices, normals = wall_faces()
    points, n = tsdf_surface_frontier(grid, vertices, normals, 0.05)
    assert len(points) > 50
    # only the part of the walls beside the unknown east (x >= 4.5 m, within one 0.1 m cell)
    assert points[:, 0].min() > 4.3
    south = points[:, 1] < 3.0
    assert south.any() and (~south).any()
    np.testing.assert_allclose(n[south], [[0.0, 1.0, 0.0]] * int(south.sum()), atol=1e-9)  # turned toward the room
    np.testing.assert_allclose(n[~south], [[0.0, -1.0, 0.0]] * int((~south).sum()), atol=1e-9)
    # the frontier band limits the height
    banded, _ = tsdf_surface_frontier(grid, vertices, normals, 0.05, k_range=(2, 10))
    assert banded[:, 2].max() < 1.1 + 1e-9 and banded[:, 2].min() > 0.2 - 1e-9


def test_ms3dsr_viewpoints_from_the_tsdf_surface_face_their_elements_from_free_space():
    grid = frontier_world()
    esdf = compute_esdf(grid, EsdfConfig(), ROBOT, np.array([[1.0, 1.0], [1.0, 5.0]]))
    cfg = Ms3dsrConfig()
    assert cfg.surface == "tsdf"
    out = surface_element_tasks(grid, esdf, cfg, FrontierConfig(), 0.0, ROBOT, SENSOR, tsdf_surface=wall_faces())
    tasks, elements = out.tasks, out.elements
    assert tasks.num_rows >= 2
    assert np.all(elements["x"].to_numpy() > 4.3)
    vps = np.stack([tasks[c].to_numpy() for c in ("x", "y")], axis=1)
    assert viewpoint_positions_free(vps, esdf, grid).all()
    ny = elements["ny"].to_numpy()
    assert np.all(np.sign(ny) == np.where(elements["y"].to_numpy() < 3.0, 1.0, -1.0))  # into the room
    # without a TSDF surface it falls back to the occupancy cells, as with surface='occupancy'
    fallback = surface_element_tasks(grid, esdf, cfg, FrontierConfig(), 0.0, ROBOT, SENSOR).elements
    occupancy = surface_element_tasks(grid, esdf, Ms3dsrConfig(surface="occupancy"), FrontierConfig(), 0.0, ROBOT, SENSOR).elements
    assert fallback.equals(occupancy)
