import numpy as np

from scanfleet.config import OccupancyConfig
from scanfleet.frames import Frame
from scanfleet.geometry import Intrinsics, viewpoint_to_pose
from scanfleet.stages.occupancy import FREE, OCCUPIED, UNKNOWN, OccupancyGrid, update_occupancy


def _wall_frame(distance: float, intr: Intrinsics) -> Frame:
    depth = np.full((intr.height, intr.width), distance, np.float32)
    rgb = np.zeros((intr.height, intr.width, 3), np.uint8)
    return Frame(0, 0, viewpoint_to_pose(0.05, 0.05, 1.05, 0.0, 0.0), intr, rgb, depth)


def test_free_along_ray_and_occupied_at_hit():
    cfg = OccupancyConfig(resolution=0.1, ray_stride=1, margin=0.0)
    grid = OccupancyGrid.for_bounds(np.array([-1.0, -2.0, 0.0]), np.array([4.0, 2.0, 2.0]), cfg)
    intr = Intrinsics.from_fov(15, 11, 90, 60)
    update_occupancy(grid, [_wall_frame(2.0, intr)])
    states = grid.states()
    # the central ray runs along +x at y = 0.05, z = 1.05: cells x in [0.1, 1.9) free, the cell at x = 2.05 occupied
    centre = grid.world_to_cell(np.array([[0.05, 0.05, 1.05]]))[0]
    j, k = centre[1], centre[2]
    for x in np.arange(0.15, 1.9, 0.1):
        i = grid.world_to_cell(np.array([[x, 0.05, 1.05]]))[0][0]
        assert states[i, j, k] == FREE, x
    hit = grid.world_to_cell(np.array([[2.05, 0.05, 1.05]]))[0]
    assert states[tuple(hit)] == OCCUPIED
    behind = grid.world_to_cell(np.array([[2.55, 0.05, 1.05]]))[0]
    assert states[tuple(behind)] == UNKNOWN
    assert grid.changed_box is not None


def test_repeated_hits_flip_a_free_cell_and_snapshot_round_trip():
    cfg = OccupancyConfig(resolution=0.1, ray_stride=2, margin=0.0)
    grid = OccupancyGrid.for_bounds(np.array([-1.0, -2.0, 0.0]), np.array([4.0, 2.0, 2.0]), cfg)
    intr = Intrinsics.from_fov(15, 11, 90, 60)
    update_occupancy(grid, [_wall_frame(3.0, intr)] * 3)
    cell = tuple(grid.world_to_cell(np.array([[2.05, 0.05, 1.05]]))[0])
    assert grid.states()[cell] == FREE
    update_occupancy(grid, [_wall_frame(2.0, intr)] * 4)
    assert grid.states()[cell] == OCCUPIED
    restored = OccupancyGrid.from_table(grid.to_table(), cfg)
    assert np.array_equal(restored.states(), grid.states())
    assert np.array_equal(restored.log_odds, grid.log_odds)


def test_frame_without_depth_changes_nothing(caplog):
    cfg = OccupancyConfig(resolution=0.1, margin=0.0)
    grid = OccupancyGrid.for_bounds(np.zeros(3), np.ones(3) * 2, cfg)
    intr = Intrinsics.from_fov(15, 11, 90, 60)
    update_occupancy(grid, [_wall_frame(0.0, intr)])
    assert grid.counts()["unknown"] == np.prod(grid.shape)
    assert "no valid depth" in caplog.text
