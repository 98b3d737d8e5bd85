"""Closed-loop exploration without Prefect: render views -> Frame -> OccupancyGrid -> planner stages -> next views.

Coverage is measured against the scene's ground truth: the reachable free space is the set of
occupancy-grid cells whose centres are free in `scene.free_space_mask`, lie in the camera-height band
(camera height +- 0.5 m above the floor) and are 6-connected inside that band to a robot's start
camera position; a cell is covered once the grid has observed it (free or occupied).
"""

import logging

import numpy as np
import pytest
from scipy import ndimage

from scanfleet.config import OccupancyConfig, RobotConfig, SensorConfig
from scanfleet.frames import Frame
from scanfleet.metrics import FreeSpaceOracle, reachable_free_space
from scanfleet.geometry import viewpoint_to_pose
from scanfleet.stages.occupancy import OccupancyGrid, update_occupancy
from scanfleet.config import RunConfig, apply_overrides
from scanfleet.run.planning import plan_iteration
from scanfleet.variants import variant_overrides
from scanfleet.stages.robots import (
    FleetState, footprint_probe_points, spin_viewpoints, start_viewpoints, validate_start_poses,
)

scenes = pytest.importorskip("scanfleet.datasets.scenes")
renderer_module = pytest.importorskip("scanfleet.datasets.renderer")

log = logging.getLogger(__name__)

VIEW_BUDGET = 600
SPIN_VIEWS = 1  # one view per robot at its start, so that the planner, not a spin, does the exploring


def run_exploration(scene_name: str, n_robots: int, sensor: SensorConfig, budget: int = VIEW_BUDGET):
    """Explore a scene; returns the history of (views, coverage), all views (N, 5), timings, the fleet and the ground truth."""
    scene = scenes.load_scene(scene_name)
    renderer = renderer_module.Renderer(scene)
    intr = sensor.intrinsics()
    robot = RobotConfig()
    config = apply_overrides(RunConfig(sensor=sensor, robot=robot), variant_overrides("V1"))  # the exploration baseline
    grid = OccupancyGrid.for_bounds(scene.bounds[0], scene.bounds[1], OccupancyConfig())
    gt = FreeSpaceOracle(scene)
    starts = start_viewpoints(scene.start_poses(n_robots), robot, scene.floor_z)
    validate_start_poses(starts, scene.bounds[0], scene.bounds[1], robot, gt.is_free, floor_z=scene.floor_z)
    target = reachable_free_space(scene, grid, starts, robot.camera_height)
    assert target.any(), "the start poses are not in the camera band's free space"
    fleet = FleetState(starts)

    def capture(viewpoints, robots, times_ns):
        frames = []
        for vp, r, t in zip(viewpoints, robots, times_ns):
            pose = viewpoint_to_pose(*vp)
            view = renderer.render(pose, intr, max_range=sensor.max_range, min_range=sensor.min_range)
            frames.append(Frame(int(r), int(t), pose, intr, view.rgb, view.depth))
        update_occupancy(grid, frames)

    spin = spin_viewpoints(starts, SPIN_VIEWS)
    views = [spin.reshape(-1, 5)]
    capture(views[0], np.repeat(np.arange(n_robots), SPIN_VIEWS), np.zeros(n_robots * SPIN_VIEWS))
    n_views = len(views[0])
    history = [(n_views, float((grid.observed & target).sum() / target.sum()))]
    timings = []
    frontier_state = None
    while n_views < budget:
        out = plan_iteration(config, grid, frontier_state, fleet.viewpoints, scene.floor_z, start_time_s=fleet.time_s)
        frontier_state = out.frontier_state
        timings.append(out.timings)
        nv = out.paths.next_views
        if nv.num_rows == 0:
            log.info("no views planned (%d tasks left): exploration ends", out.tasks.num_rows)
            break
        vps = np.stack([nv[c].to_numpy() for c in ("x", "y", "z", "yaw", "pitch")], axis=1)[: budget - n_views]
        capture(vps, nv["robot"].to_numpy(), nv["time_ns"].to_numpy())
        views.append(vps)
        n_views += len(vps)
        fleet.advance(out.paths.robot_states, out.paths.duration_s, out.paths.path_length_m)
        history.append((n_views, float((grid.observed & target).sum() / target.sum())))
    return history, np.concatenate(views), timings, fleet, gt


@pytest.fixture(scope="module")
def studio_run():
    return run_exploration("studio", 2, SensorConfig(width=64, height=40, hfov_deg=90.0, vfov_deg=60.0,
                                                     min_range=0.1, max_range=5.0))


def test_two_robots_explore_studio_to_90_percent_within_the_budget(studio_run):
    history, views, timings, fleet, gt = studio_run
    n_views, coverage = history[-1]
    log.info("coverage over views: %s", [(n, round(c, 3)) for n, c in history])
    assert n_views <= VIEW_BUDGET
    assert history[0][1] < 0.6  # the start views alone see little
    assert coverage >= 0.9, f"explored {coverage:.1%} of the reachable free space with {n_views} views"
    assert fleet.path_length_m.min() > 1.0  # both robots moved


def test_no_view_is_taken_inside_an_obstacle(studio_run):
    _, views, _, _, gt = studio_run
    assert gt.is_free(views[:, :3]).all(), "a camera position lies inside the scene's geometry"
    probes = footprint_probe_points(views, RobotConfig())
    free = gt.is_free(probes.reshape(-1, 3)).reshape(probes.shape[:2])
    assert free[:, 9:].all(), "a robot footprint (mid height or camera height) overlaps the scene's geometry"
