"""The stall stop of an autonomous run: planned views that repeat views already taken (scanfleet.run.planning)."""

import numpy as np
import pytest

from scanfleet.configure import build_config
from scanfleet.errors import ConfigError
from scanfleet.run.planning import repeats_taken_views, viewpoint_array
from scanfleet.schema import make_table


def _views(rows):
    rows = np.asarray(rows, dtype=float)
    n = len(rows)
    return make_table("viewpoints", {"robot": np.zeros(n, np.int32), "order": np.arange(n, dtype=np.int32),
                                     "time_ns": np.zeros(n, np.int64), "x": rows[:, 0], "y": rows[:, 1], "z": rows[:, 2],
                                     "yaw": rows[:, 3], "pitch": rows[:, 4]})


def test_a_plan_repeats_taken_views_only_when_every_view_matches_one_in_position_yaw_and_pitch():
    taken = np.array([[1.0, 2.0, 1.0, np.pi - 0.01, -0.3], [4.0, 0.0, 1.0, 0.0, 0.0]])
    assert repeats_taken_views(np.array([[1.02, 2.0, 1.0, -np.pi + 0.02, -0.29]]), taken)  # yaw wraps at +-pi
    assert repeats_taken_views(taken[::-1].copy(), taken)
    assert not repeats_taken_views(np.array([[1.0, 2.0, 1.0, np.pi, -0.3], [2.0, 2.0, 1.0, 0.0, 0.0]]), taken)  # one new
    assert not repeats_taken_views(np.array([[1.0, 2.1, 1.0, np.pi, -0.3]]), taken)  # 10 cm away
    assert not repeats_taken_views(np.array([[4.0, 0.0, 1.0, 0.0, np.radians(10)]]), taken)  # another pitch
    assert not repeats_taken_views(np.zeros((0, 5)), taken) and not repeats_taken_views(taken, np.zeros((0, 5)))


def test_viewpoint_array_reads_a_viewpoints_table_in_x_y_z_yaw_pitch_order():
    rows = [[1.0, 2.0, 0.5, 0.1, -0.2], [3.0, 4.0, 1.0, -1.0, 0.3]]
    assert np.allclose(viewpoint_array(_views(rows)), rows)
    assert viewpoint_array(_views(np.zeros((0, 5)))).shape == (0, 5)


def test_the_stall_limit_is_a_validated_field_whose_default_keeps_the_kept_cells_run_ids():
    from scanfleet.config import run_id_dict

    default = build_config("default")
    assert default.capture.stall_iterations == 3
    assert "stall_iterations" not in run_id_dict(default)["capture"]  # the cells kept before it keep their ids
    never = build_config("default", overrides={"capture.stall_iterations": 0})
    assert run_id_dict(never)["capture"]["stall_iterations"] == 0
    with pytest.raises(ConfigError, match="capture.stall_iterations"):
        build_config("default", overrides={"capture.stall_iterations": -1}).validate()
