"""Exploration tasks and the ESDF on hand-made grids: viewpoint rejection, gains, occlusion, pitch."""

import numpy as np
import pytest

from scanfleet.config import OccupancyConfig, RobotConfig, SensorConfig
from scanfleet.stages.esdf import compute_esdf
from scanfleet.stages.frontiers import update_frontiers
from scanfleet.stages.occupancy import FREE, OCCUPIED, UNKNOWN, OccupancyGrid
from scanfleet.config import EsdfConfig, ExplorationTaskConfig, FrontierConfig
from scanfleet.schema import TASKS
from scanfleet.stages.tasks import candidate_viewpoints, evaluate_cluster, generate_tasks, occluded

RES = 0.1
ROBOT = RobotConfig()
SENSOR = SensorConfig()


def grid_from_states(states: np.ndarray) -> OccupancyGrid:
    grid = OccupancyGrid(np.zeros(3), states.shape, OccupancyConfig(resolution=RES))
    grid.observed[...] = states != UNKNOWN
    grid.log_odds[...] = np.where(states == OCCUPIED, 1.0, np.where(states == FREE, -1.0, 0.0))
    grid.changed_box = (np.zeros(3, int), np.array(states.shape) - 1)
    return grid


def cells(lo_m, hi_m):
    """Index slices of the cells whose centres lie in the box [lo_m, hi_m] (metres)."""
    return tuple(slice(int(round(a / RES)), int(round(b / RES))) for a, b in zip(lo_m, hi_m))


def room(obstacle=True, unknown_lo=(3.0, 2.5, 0.2), unknown_hi=(4.0, 3.5, 1.5)) -> np.ndarray:
    """A 6 x 6 x 2.5 m known room with a floor, an unknown box (the frontier) and optionally a pillar west of it."""
    states = np.full((60, 60, 25), FREE, np.int8)
    states[:, :, 0] = OCCUPIED
    states[cells(unknown_lo, unknown_hi)] = UNKNOWN
    if obstacle:
        states[cells((1.0, 2.0, 0.0), (2.0, 4.0, 2.5))] = OCCUPIED  # a pillar 1.0-2.0 m west of the box
    return states


def plan(states, cfg=ExplorationTaskConfig(), sensor=SENSOR, robots=((0.5, 0.5),)):
    grid = grid_from_states(states)
    esdf = compute_esdf(grid, EsdfConfig(), ROBOT, np.array(robots, float))
    frontiers = update_frontiers(grid, None, FrontierConfig(min_cluster_size=5))
    out = generate_tasks(grid, frontiers, esdf, cfg, ROBOT, sensor)
    return grid, esdf, frontiers, out


def test_esdf_marks_obstacles_unknown_columns_and_clearance():
    grid = grid_from_states(room())
    esdf = compute_esdf(grid, EsdfConfig(), ROBOT, np.array([[0.5, 0.5]]))
    assert esdf.obstacle[15, 30] and not esdf.obstacle[5, 5]  # the pillar; the floor layer is not an obstacle
    assert esdf.unknown[35, 30] and not esdf.unknown[5, 5]  # the unknown box at camera height
    assert esdf.distance[15, 30] < 0 < esdf.distance[5, 5]
    assert abs(esdf.distance[24, 30] - 0.5) < 1e-6  # 0.5 m east of the pillar's last cell
    assert not esdf.traversable[21, 30] and esdf.traversable[24, 30]
    assert esdf.reachable[5, 5] and not esdf.reachable[15, 30]
    # unknown space as free space when asked
    lenient = compute_esdf(grid, EsdfConfig(unknown_as_obstacle=False), ROBOT)
    assert lenient.distance[35, 30] > 0


def test_viewpoints_in_obstacles_or_near_unknown_space_are_rejected():
    grid, esdf, frontiers, out = plan(room())
    assert len(frontiers.clusters) == 1
    (cluster,) = frontiers.clusters.values()
    positions, valid = candidate_viewpoints(cluster.centre, esdf, ExplorationTaskConfig())
    assert len(positions) == 3 * 24
    in_pillar = (positions[:, 0] > 0.8) & (positions[:, 0] < 2.2) & (positions[:, 1] > 1.8) & (positions[:, 1] < 4.2)
    assert in_pillar.any() and not valid[in_pillar].any()
    near_unknown = (positions[:, 0] > 2.8) & (positions[:, 0] < 4.2) & (positions[:, 1] > 2.3) & (positions[:, 1] < 3.7)
    assert not valid[near_unknown].any()
    assert valid.any()
    clearance = esdf.lookup(esdf.distance, positions[valid, :2])
    assert np.all(clearance >= ROBOT.footprint_radius)
    # the chosen task: a valid candidate, facing the cluster, unoccluded, with a positive gain
    assert out.tasks.num_rows == 1 and out.tasks.schema.equals(TASKS, check_metadata=False)
    task = out.tasks.to_pylist()[0]
    assert task["kind"] == "exploration" and task["task_id"] == cluster.cluster_id == task["frontier_cluster"]
    xy = np.array([task["x"], task["y"]])
    assert esdf.lookup(esdf.reachable, xy[None])[0]
    assert not ((0.8 < xy[0] < 2.2) and (1.8 < xy[1] < 4.2))
    assert task["z"] == pytest.approx(ROBOT.camera_height) and task["pitch"] == 0.0
    to_centre = np.arctan2(cluster.centre[1] - xy[1], cluster.centre[0] - xy[0])
    assert abs(np.angle(np.exp(1j * (task["yaw"] - to_centre)))) < 1e-9
    assert 5.0 <= task["gain"] <= cluster.size
    assert 1.5 - 1e-6 <= np.hypot(*(xy - cluster.centre[:2])) <= 2.5 + 1e-6


def test_occluded_rays_do_not_count_and_hidden_candidates_lose():
    grid = grid_from_states(room())
    occ = (grid.observed & (grid.log_odds > 0)).reshape(-1)
    start = np.array([[0.5, 3.0, 1.0], [2.5, 3.0, 1.0]])
    end = np.array([[2.95, 3.0, 1.0], [2.95, 3.0, 1.0]])
    np.testing.assert_array_equal(occluded(start, end, occ, grid, 1.0), [True, False])
    # a thin wall between a candidate and the cluster hides the cluster from it
    states = room(obstacle=False)
    states[cells((2.4, 2.0, 0.0), (2.5, 4.0, 2.5))] = OCCUPIED  # 0.1 m thick, 2 m wide, west of the box
    grid = grid_from_states(states)
    occ = (grid.observed & (grid.log_odds > 0)).reshape(-1)
    frontiers = update_frontiers(grid, None, FrontierConfig(min_cluster_size=5))
    (cluster,) = frontiers.clusters.values()
    west = np.array([[cluster.centre[0] - 1.5, cluster.centre[1], 1.0]])
    south = np.array([[cluster.centre[0], cluster.centre[1] - 2.5, 1.0]])
    pitches = np.zeros(1)
    cfg = ExplorationTaskConfig()
    assert evaluate_cluster(cluster, west, grid, occ, cfg, SENSOR, pitches) == (None, 0.0)
    vp_south, gain_south = evaluate_cluster(cluster, south, grid, occ, cfg, SENSOR, pitches)
    assert gain_south > 0
    no_walls = np.zeros_like(occ)
    _, gain_west_unoccluded = evaluate_cluster(cluster, west, grid, no_walls, cfg, SENSOR, pitches)
    assert gain_west_unoccluded > 0
    vp, gain = evaluate_cluster(cluster, np.concatenate([west, south]), grid, occ, cfg, SENSOR, pitches)
    np.testing.assert_allclose(vp, vp_south)
    assert gain == gain_south


def test_low_frontiers_need_pitch_and_use_pitch_finds_it():
    narrow = SensorConfig(hfov_deg=90.0, vfov_deg=20.0)
    states = room(obstacle=False, unknown_lo=(3.0, 2.5, 0.2), unknown_hi=(4.0, 3.5, 0.4))
    _, _, _, flat = plan(states, ExplorationTaskConfig(use_pitch=False), narrow)
    _, _, _, pitched = plan(states, ExplorationTaskConfig(use_pitch=True), narrow)
    assert pitched.tasks.num_rows == 1
    pitch = pitched.tasks["pitch"][0].as_py()
    assert np.radians(ROBOT.pitch_min_deg) - 1e-9 <= pitch < 0
    flat_gain = flat.tasks["gain"][0].as_py() if flat.tasks.num_rows else 0.0
    assert pitched.tasks["gain"][0].as_py() > flat_gain


def test_cached_viewpoints_are_reused_while_nothing_changes():
    grid = grid_from_states(room())
    esdf = compute_esdf(grid, EsdfConfig(), ROBOT, np.array([[0.5, 0.5]]))
    frontiers = update_frontiers(grid, None, FrontierConfig(min_cluster_size=5))
    first = generate_tasks(grid, frontiers, esdf, ExplorationTaskConfig(), ROBOT, SENSOR)
    second = generate_tasks(grid, frontiers, esdf, ExplorationTaskConfig(), ROBOT, SENSOR)
    assert first.timings["clusters_evaluated"] == 1 and second.timings["clusters_evaluated"] == 0
    assert first.tasks.equals(second.tasks)


def test_no_frontiers_no_tasks():
    states = np.full((20, 20, 20), FREE, np.int8)
    states[:, :, 0] = OCCUPIED
    _, _, frontiers, out = plan(states)
    assert not frontiers.clusters and out.tasks.num_rows == 0 and out.frontiers.num_rows == 0
