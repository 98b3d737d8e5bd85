"""Mode assignment: robot counts from the global task shares, ranking by local task counts, edge cases."""

import numpy as np
import pytest

from scanfleet.errors import ConfigError, InputError
from scanfleet.schema import make_table
from scanfleet.config import ModeConfig
from scanfleet.stages.modes import MODES, assign_modes, exploring_robot_count, split_tasks


def tasks_at(xy, kind, first_id=0):
    xy = np.asarray(xy, float).reshape(-1, 2)
    n = len(xy)
    ids = np.arange(first_id, first_id + n)
    return make_table("tasks", {
        "task_id": ids, "kind": [kind] * n, "x": xy[:, 0], "y": xy[:, 1], "z": np.ones(n), "yaw": np.zeros(n),
        "pitch": np.zeros(n), "gain": np.ones(n), "frontier_cluster": ids if kind == "exploration" else np.full(n, -1),
        "n_cells": np.ones(n, np.int32)})


def robots_at(xy):
    xy = np.asarray(xy, float).reshape(-1, 2)
    return np.concatenate([xy, np.ones((len(xy), 1)), np.zeros((len(xy), 2))], axis=1)


def test_exploring_robot_count_rounds_the_global_share():
    assert exploring_robot_count(10, 10, 4) == 2
    assert exploring_robot_count(30, 10, 4) == 3
    assert exploring_robot_count(10, 30, 4) == 1
    assert exploring_robot_count(1, 7, 4) == 1  # 0.5 rounds up
    assert exploring_robot_count(1, 15, 4) == 0  # 0.25 rounds down: all reconstruct ...
    assert exploring_robot_count(1, 15, 4, min_per_mode=1) == 1  # ... unless each mode keeps a robot
    assert exploring_robot_count(15, 1, 4, min_per_mode=1) == 3
    # one kind only, or none
    assert exploring_robot_count(0, 5, 4) == 0
    assert exploring_robot_count(5, 0, 4) == 4
    assert exploring_robot_count(0, 0, 4) == 4
    # one robot: the larger share (an even split explores)
    assert exploring_robot_count(5, 5, 1) == 1
    assert exploring_robot_count(4, 5, 1) == 0
    assert exploring_robot_count(4, 5, 1, min_per_mode=1) == 0


def test_robots_rank_by_local_exploration_minus_reconstruction_tasks():
    # robot 0 sits among exploration tasks, robot 2 among reconstruction tasks, robot 1 in between,
    # robot 3 far from everything
    robots = robots_at([[0, 0], [10, 0], [20, 0], [100, 100]])
    exp = tasks_at([[1, 0], [0, 1], [-1, 0], [9, 3]], "exploration")
    rec = tasks_at([[20, 1], [21, 0], [19, 0], [11, 0], [12, 0], [20, -1]], "reconstruction", 1_000_000)
    out = assign_modes(exp, rec, robots, ModeConfig(d_local=6.0))
    m = out.modes
    assert m.schema.equals(MODES, check_metadata=False)
    assert m["n_exp_local"].to_pylist() == [3, 1, 0, 0]
    assert m["n_rec_local"].to_pylist() == [0, 2, 4, 0]
    assert m["score"].to_pylist() == [3, -1, -4, 0]
    assert m["rank"].to_pylist() == [0, 2, 3, 1]
    # 4 exploration and 6 reconstruction tasks: round(4 * 0.4) = 2 robots explore, the two best ranked
    assert m["mode"].to_pylist() == ["exploration", "reconstruction", "reconstruction", "exploration"]
    assert out.timings["n_exploring"] == 2


def test_ties_go_to_more_exploration_then_the_nearer_exploration_task_then_the_index():
    robots = robots_at([[0, 0], [20, 0], [40, 0], [60, 0]])
    exp = tasks_at([[2, 0], [22, 0], [18, 0], [41, 0], [38, 0], [61, 0], [58, 0]], "exploration")
    rec = tasks_at([[20, 2], [40, 2], [60, 2]], "reconstruction", 1_000_000)
    m = assign_modes(exp, rec, robots, ModeConfig(d_local=3.0)).modes
    assert m["score"].to_pylist() == [1, 1, 1, 1]
    assert m["n_exp_local"].to_pylist() == [1, 2, 2, 2]
    # robots 2 and 3 have an exploration task 1 m away, robot 1 only 2 m; robot 2 before 3 by index
    assert m["rank"].to_pylist() == [3, 2, 0, 1]
    assert m["mode"].to_pylist() == ["reconstruction", "exploration", "exploration", "exploration"]  # round(4 * 0.7) = 3


def test_reachability_limits_the_counts_to_tasks_a_robot_can_reach():
    robots = robots_at([[0, 0], [4, 0]])
    exp = tasks_at([[1, 0], [3, 0]], "exploration")
    rec = tasks_at([[2, 1], [2, -1], [30, 30]], "reconstruction", 1_000_000)
    plain = assign_modes(exp, rec, robots, ModeConfig()).modes
    assert plain["n_rec_local"].to_pylist() == [2, 2]
    # a wall at x = 2.5: robot 0 reaches the first exploration task and both nearby reconstruction tasks,
    # robot 1 the second exploration task only; nobody reaches the far reconstruction task
    exp_reach = np.array([[True, False], [False, True]])
    rec_reach = np.array([[True, False], [True, False], [False, False]])
    m = assign_modes(exp, rec, robots, ModeConfig(), exp_reach, rec_reach).modes
    assert m["n_exp_local"].to_pylist() == [1, 1]
    assert m["n_rec_local"].to_pylist() == [2, 0]
    assert m["mode"].to_pylist() == ["reconstruction", "exploration"]  # 2 : 2 reachable tasks -> one robot explores
    # a third robot boxed in (reaches nothing) is ranked last, explores, and is not counted in the split
    three = robots_at([[0, 0], [4, 0], [2, 0.5]])
    m3 = assign_modes(exp, rec, three, ModeConfig(), np.c_[exp_reach, [False, False]],
                      np.c_[rec_reach, [False, False, False]])
    assert m3.modes["rank"].to_pylist()[2] == 2 and m3.timings["n_idle"] == 1
    assert m3.modes["mode"].to_pylist() == ["reconstruction", "exploration", "exploration"]


def test_one_kind_only_puts_every_robot_in_the_other_mode():
    robots = robots_at([[0, 0], [3, 0], [6, 0]])
    exp = tasks_at([[1, 0], [2, 0]], "exploration")
    rec = tasks_at([[1, 1]], "reconstruction", 1_000_000)
    assert set(assign_modes(exp, rec.slice(0, 0), robots, ModeConfig()).modes["mode"].to_pylist()) == {"exploration"}
    assert set(assign_modes(exp.slice(0, 0), rec, robots, ModeConfig()).modes["mode"].to_pylist()) == {"reconstruction"}
    assert set(assign_modes(None, None, robots, ModeConfig()).modes["mode"].to_pylist()) == {"exploration"}


def test_one_robot_and_no_robot():
    exp = tasks_at([[1, 0]], "exploration")
    rec = tasks_at([[1, 1], [2, 2]], "reconstruction", 1_000_000)
    m = assign_modes(exp, rec, robots_at([[0, 0]]), ModeConfig()).modes
    assert m.num_rows == 1 and m["mode"].to_pylist() == ["reconstruction"]
    with pytest.raises(InputError, match="at least one robot"):
        assign_modes(exp, rec, np.zeros((0, 5)), ModeConfig())


def test_split_tasks_by_kind_and_config_validation():
    both = make_table("tasks", {k: np.concatenate([tasks_at([[0, 0]], "exploration")[k].to_numpy(zero_copy_only=False),
                                                   tasks_at([[1, 1]], "reconstruction", 9)[k].to_numpy(zero_copy_only=False)])
                                for k in tasks_at([[0, 0]], "exploration").column_names})
    exp, rec = split_tasks(both)
    assert exp["task_id"].to_pylist() == [0] and rec["task_id"].to_pylist() == [9]
    ModeConfig().validate()
    with pytest.raises(ConfigError):
        ModeConfig(d_local=0).validate()


def test_a_robot_reaching_one_kind_only_takes_that_mode():
    # robot 0 reaches only the reconstruction tasks, robots 1 and 2 only exploration tasks: the global share
    # (3 exploration : 2 reconstruction -> 2 explore) would rank robot 0 first to explore, but it has nothing to
    # explore, so it reconstructs and the two others explore
    robots = robots_at([[0, 0], [5, 0], [6, 0]])
    exp = tasks_at([[0.5, 0], [5.5, 0], [6.5, 0]], "exploration")
    rec = tasks_at([[0, 1], [5, 1]], "reconstruction", 1_000_000)
    exp_reach = np.array([[False, True, True], [False, True, True], [False, True, True]])
    rec_reach = np.array([[True, False, False], [True, False, False]])
    m = assign_modes(exp, rec, robots, ModeConfig(), exp_reach, rec_reach).modes
    assert m["mode"].to_pylist() == ["reconstruction", "exploration", "exploration"]
    # nobody reaches a reconstruction task: every robot explores rather than standing idle in reconstruction mode
    m = assign_modes(exp, rec, robots, ModeConfig(), np.ones((3, 3), bool), np.zeros((2, 3), bool)).modes
    assert set(m["mode"].to_pylist()) == {"exploration"}


def test_the_robot_that_reaches_both_kinds_reconstructs_when_the_other_can_only_explore():
    # robot 0 reaches everything and has the best score; robot 1 reaches one exploration task only. The share
    # (5 : 3 over two robots) gives one explorer: ranking alone would send robot 0 exploring and leave robot 1 in
    # reconstruction mode with nothing it can reach
    robots = robots_at([[0, 0], [20, 0]])
    exp = tasks_at([[1, 0], [2, 0], [3, 0], [4, 0], [19, 0]], "exploration")
    rec = tasks_at([[0, 1], [1, 1], [2, 1]], "reconstruction", 1_000_000)
    exp_reach = np.array([[True, False]] * 4 + [[False, True]])
    m = assign_modes(exp, rec, robots, ModeConfig(split="global"), exp_reach, np.array([[True, False]] * 3)).modes
    assert m["mode"].to_pylist() == ["reconstruction", "exploration"]
    # split part by part (the default), robot 0's own part has 4 exploration : 3 reconstruction tasks: it explores
    m = assign_modes(exp, rec, robots, ModeConfig(), exp_reach, np.array([[True, False]] * 3)).modes
    assert m["mode"].to_pylist() == ["exploration", "exploration"]


def test_each_part_of_the_free_space_splits_its_own_robots():
    """make run's second iteration: robots 0 and 2 share a part with 25 exploration and 16 reconstruction tasks,
    robot 1 has 19 : 8 in its own, robot 3 12 : 6. The global split (56 : 30 over 4 robots, one reconstructs) put the
    reconstruction robot where the fewest reconstruction tasks were (robot 3: 6 of 30 assigned); per part, one
    of the pair 0 / 2 reconstructs and 16 are."""
    robots = robots_at([[0, 0], [30, 0], [1, 0], [60, 0]])
    part_of_robot = np.array([0, 1, 0, 2])

    def tasks_in(counts, kind, first_id):
        xy = np.concatenate([np.c_[np.full(n, 30.0 * [0, 1, 2][p] + 0.5), np.linspace(-2, 2, n)] for p, n in enumerate(counts)])
        part = np.concatenate([np.full(n, p) for p, n in enumerate(counts)])
        return tasks_at(xy, kind, first_id), part[:, None] == np.array([0, 1, 2])[part_of_robot][None, :]

    exp, exp_reach = tasks_in([25, 19, 12], "exploration", 0)
    rec, rec_reach = tasks_in([16, 8, 6], "reconstruction", 1_000_000)
    glob = assign_modes(exp, rec, robots, ModeConfig(split="global"), exp_reach, rec_reach).modes["mode"].to_pylist()
    assert glob.count("reconstruction") == 1
    m = assign_modes(exp, rec, robots, ModeConfig(), exp_reach, rec_reach)
    modes = m.modes["mode"].to_pylist()
    assert modes.count("reconstruction") == 1 and modes.index("reconstruction") in (0, 2)
    assert sorted(m.modes["rank"].to_pylist()) == [0, 1, 2, 3] and m.timings["n_exploring"] == 3
    # a robot boxed in alone is ranked last and idle
    five = np.concatenate([robots, robots_at([[90, 0]])])
    m5 = assign_modes(exp, rec, five, ModeConfig(), np.c_[exp_reach, np.zeros(len(exp_reach), bool)],
                      np.c_[rec_reach, np.zeros(len(rec_reach), bool)])
    assert m5.modes["rank"].to_pylist()[4] == 4 and m5.timings["n_idle"] == 1
    assert m5.modes["mode"].to_pylist()[:4] == modes


def test_exploration_first_reconstructs_only_where_no_exploration_task_is_left():
    # robots 0 and 1 share a part with exploration and reconstruction tasks, robot 2's part has reconstruction
    # tasks only. The paper's share (4 : 6 over the pair) sends one of the pair to reconstruct; exploration first
    # keeps both exploring, and only robot 2, with no frontier left in its part, reconstructs
    robots = robots_at([[0, 0], [1, 0], [30, 0]])
    exp = tasks_at([[0.5, 0], [1.5, 0], [2.5, 0], [3.5, 0]], "exploration")
    rec = tasks_at([[0, 1], [1, 1], [2, 1], [3, 1], [4, 1], [5, 1], [30, 1], [31, 1]], "reconstruction", 1_000_000)
    exp_reach = np.array([[True, True, False]] * 4)
    rec_reach = np.array([[True, True, False]] * 6 + [[False, False, True]] * 2)
    paper = assign_modes(exp, rec, robots, ModeConfig(), exp_reach, rec_reach).modes["mode"].to_pylist()
    assert paper.count("reconstruction") == 2 and paper[2] == "reconstruction"
    first = assign_modes(exp, rec, robots, ModeConfig(share="exploration_first"), exp_reach, rec_reach).modes
    assert first["mode"].to_pylist() == ["exploration", "exploration", "reconstruction"]
    # once no exploration task is left anywhere, every robot reconstructs, as with the paper's share
    done = assign_modes(tasks_at(np.zeros((0, 2)), "exploration"), rec, robots, ModeConfig(share="exploration_first"),
                        None, rec_reach).modes
    assert set(done["mode"].to_pylist()) == {"reconstruction"}
    with pytest.raises(ConfigError, match="modes.share"):
        ModeConfig(share="half").validate()
