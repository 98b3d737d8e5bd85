import numpy as np
import pytest

from scanfleet.datasets.trajectory import Trajectory, load_trajectory, write_trajectory
from scanfleet.errors import InputError
from scanfleet.geometry import viewpoint_to_pose


def _trajectory(n=7):
    robot = np.array([0, 1] * n)[:n].astype(np.int32)
    poses = np.stack([viewpoint_to_pose(i * 0.1, 0, 1, 0.1 * i, 0) for i in range(n)])
    return Trajectory(robot, poses, np.arange(n, dtype=np.int64) * 10)


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_round_trip_and_batches(tmp_path, suffix):
    path = tmp_path / f"t{suffix}"
    write_trajectory(path, _trajectory())
    t = load_trajectory(path, n_robots=2)
    assert np.allclose(t.poses, _trajectory().poses)
    batches = t.iteration_batches(views_per_robot=2, budget=6)
    assert [b.num_rows for b in batches] == [4, 2]


def test_missing_columns_are_named(tmp_path):
    path = tmp_path / "t.csv"
    path.write_text("robot,x,y,z\n0,1,2,3\n")
    with pytest.raises(InputError, match="missing yaw, pitch"):
        load_trajectory(path)


def test_nan_pose_is_reported_with_its_row(tmp_path):
    path = tmp_path / "t.csv"
    path.write_text("robot,x,y,z,yaw,pitch\n0,1,2,1,0,0\n0,nan,2,1,0,0\n")
    with pytest.raises(InputError, match="column 'x' has NaN.*rows 2"):
        load_trajectory(path)


def test_robot_beyond_run_and_missing_file(tmp_path):
    path = tmp_path / "t.csv"
    write_trajectory(path, _trajectory())
    with pytest.raises(InputError, match="--robots 2"):
        load_trajectory(path, n_robots=1)
    with pytest.raises(InputError, match="does not exist"):
        load_trajectory(tmp_path / "none.csv")
