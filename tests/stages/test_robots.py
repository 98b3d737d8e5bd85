"""Robot model, fleet state and start-pose validation."""

import numpy as np
import pytest

from scanfleet.config import RobotConfig
from scanfleet.errors import InputError
from scanfleet.stages.robots import (
    FleetState, RobotModel, footprint_probe_points, spin_viewpoints, start_viewpoints, validate_start_poses,
)

ROBOT = RobotConfig()
LO, HI = np.array([0.0, 0.0, 0.0]), np.array([6.0, 4.0, 2.6])


def free_outside_box(points):
    """Free space of a 6 x 4 m room with a box obstacle at x 2-3 m, y 1-2 m, up to 0.8 m high."""
    p = np.asarray(points)
    in_box = (p[:, 0] > 2) & (p[:, 0] < 3) & (p[:, 1] > 1) & (p[:, 1] < 2) & (p[:, 2] < 0.8)
    inside = np.all((p > LO) & (p < HI), axis=1)
    return inside & ~in_box


def test_model_converts_degrees_to_radians():
    m = RobotModel.from_config(ROBOT)
    assert m.yaw_rate == pytest.approx(np.pi / 3) and m.pitch_rate == pytest.approx(np.pi / 6)
    assert m.clip_pitch(-2.0) == pytest.approx(np.radians(-45)) and m.clip_pitch(1.0) == pytest.approx(np.radians(30))


def test_good_start_poses_pass():
    starts = start_viewpoints(np.array([[1.0, 1.0, 0.0], [5.0, 3.0, -np.pi]]), ROBOT)
    np.testing.assert_allclose(starts, [[1.0, 1.0, 1.0, 0.0, 0.0], [5.0, 3.0, 1.0, -np.pi, 0.0]])
    np.testing.assert_array_equal(validate_start_poses(starts, LO, HI, ROBOT, free_outside_box), starts)


def test_start_pose_in_an_obstacle_is_a_clear_error():
    starts = np.array([[1.0, 1.0, 1.0, 0.0, 0.0], [2.1, 1.5, 1.0, 0.0, 0.0]])  # robot 1's footprint hits the box
    with pytest.raises(InputError, match=r"robot 1 at \(2.10, 1.50\) m is in an obstacle"):
        validate_start_poses(starts, LO, HI, ROBOT, free_outside_box)
    # the footprint counts, not only the centre: 0.15 m from the box edge with a 0.2 m radius
    with pytest.raises(InputError, match="in an obstacle"):
        validate_start_poses(np.array([[1.85, 1.5, 1.0, 0.0, 0.0]]), LO, HI, ROBOT, free_outside_box)


def test_start_pose_outside_the_scene_and_malformed_poses_are_clear_errors():
    with pytest.raises(InputError, match="robot 0 at \\(7.00, 1.00\\) m is outside the scene"):
        validate_start_poses(np.array([[7.0, 1.0, 1.0, 0.0, 0.0]]), LO, HI, ROBOT, free_outside_box)
    with pytest.raises(InputError, match="no robots"):
        validate_start_poses(np.zeros((0, 5)), LO, HI, ROBOT)
    with pytest.raises(InputError, match=r"\(R, 5\)"):
        validate_start_poses(np.zeros((2, 3)), LO, HI, ROBOT)
    with pytest.raises(InputError, match="not finite"):
        validate_start_poses(np.array([[np.nan, 1.0, 1.0, 0.0, 0.0]]), LO, HI, ROBOT)
    with pytest.raises(InputError, match="camera height"):
        validate_start_poses(np.array([[1.0, 1.0, 1.5, 0.0, 0.0]]), LO, HI, ROBOT)
    with pytest.raises(InputError, match="pitch"):
        validate_start_poses(np.array([[1.0, 1.0, 1.0, 0.0, 1.2]]), LO, HI, ROBOT)
    with pytest.raises(InputError, match="overlap"):
        validate_start_poses(np.array([[1.0, 1.0, 1.0, 0.0, 0.0], [1.1, 1.0, 1.0, 0.0, 0.0]]), LO, HI, ROBOT)


def test_footprint_probes_spin_views_and_fleet_state():
    probes = footprint_probe_points(np.array([[1.0, 2.0, 1.0, 0.0, 0.0]]), ROBOT)
    assert probes.shape == (1, 27, 3)
    assert np.max(np.hypot(probes[0, :, 0] - 1.0, probes[0, :, 1] - 2.0)) == pytest.approx(ROBOT.footprint_radius)
    spin = spin_viewpoints(np.array([[1.0, 2.0, 1.0, 0.5, 0.0]]), 8)
    assert spin.shape == (1, 8, 5) and spin[0, 0, 3] == pytest.approx(0.5)
    assert np.allclose(np.diff(np.unwrap(spin[0, :, 3])), np.pi / 4)
    fleet = FleetState(np.zeros((2, 5)))
    fleet.advance(np.ones((2, 5)), [2.0, 3.0], [1.0, 0.5])
    fleet.advance(np.ones((2, 5)), [1.0, 1.0], [1.0, 1.0])
    np.testing.assert_allclose(fleet.time_s, [3.0, 4.0])
    np.testing.assert_allclose(fleet.path_length_m, [2.0, 1.5])
    assert fleet.n_robots == 2
