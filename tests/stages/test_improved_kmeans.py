"""Improved K-means (the paper's objective), Dong et al.'s capacity model and cluster_by_mode against plain K-means."""

import numpy as np
import pytest

from scanfleet.config import ClusterConfig
from scanfleet.errors import ConfigError, InputError
from scanfleet.schema import ASSIGNMENT, make_table
from scanfleet.stages.cluster import cluster_tasks
from scanfleet.stages.improved_kmeans import (
    cluster_by_mode, cluster_objective, dong_capacity_kmeans, improved_kmeans, objective_terms, plain_kmeans,
)
from scanfleet.config import ImprovedKMeansConfig, ModeConfig
from scanfleet.stages.modes import assign_modes

CFG = ImprovedKMeansConfig()


def skewed_case():
    """24 tasks in a dense blob near three robots and 6 tasks spread along a far arc."""
    rng = np.random.default_rng(0)
    dense = rng.normal([1.0, 1.0], 0.4, (24, 2))
    sparse = np.array([[8, 0], [9, 3], [8, 6], [6, 9], [3, 9], [0, 8]], float)
    robots = np.array([[0.0, 0.0], [2.0, 0.0], [0.0, 2.0]])
    return np.concatenate([dense, sparse]), robots


def tasks_table(xy, kinds=None, first_id=100):
    xy = np.asarray(xy, float).reshape(-1, 2)
    n = len(xy)
    kinds = kinds if kinds is not None else ["exploration"] * n
    ids = np.arange(first_id, first_id + n)
    return make_table("tasks", {
        "task_id": ids, "kind": list(kinds), "x": xy[:, 0], "y": xy[:, 1], "z": np.ones(n), "yaw": np.zeros(n),
        "pitch": np.zeros(n), "gain": np.ones(n), "frontier_cluster": ids, "n_cells": np.ones(n, np.int32)})


def robots_at(xy):
    xy = np.asarray(xy, float).reshape(-1, 2)
    return np.concatenate([xy, np.ones((len(xy), 1)), np.zeros((len(xy), 2))], axis=1)


def test_improved_kmeans_balances_counts_and_internal_distances_better_than_plain_kmeans():
    X, robots = skewed_case()
    plain = plain_kmeans(X, robots, ClusterConfig())
    improved = improved_kmeans(X, robots, CFG)
    dong = dong_capacity_kmeans(X, robots, CFG)
    counts_plain = np.bincount(plain.labels, minlength=3)
    counts_improved = np.bincount(improved.labels, minlength=3)
    assert counts_plain.max() - counts_plain.min() >= 15  # plain K-means follows the geometry: 24 / 3 / 3
    assert counts_improved.max() - counts_improved.min() <= 1
    D_plain, D_improved = plain.details["D"], improved.details["D"]
    spread = lambda D: np.abs(D - D.mean()).sum()  # noqa: E731
    assert spread(D_improved) < 0.5 * spread(D_plain)
    assert spread(D_improved) < spread(dong.details["D"])  # Dong balances counts only
    # the improved objective is lower than that of the plain and Dong clusterings of the same tasks
    J_plain = cluster_objective(X, robots, plain.labels, CFG, plain.robot_of_cluster)
    J_dong = cluster_objective(X, robots, dong.labels, CFG, dong.robot_of_cluster)
    assert improved.objective < J_plain and improved.objective < J_dong
    assert improved.objective == pytest.approx(cluster_objective(X, robots, improved.labels, CFG, improved.robot_of_cluster))
    # Dong's own objective (no |D_r - D_mean| term) is also at least as low as plain K-means'
    no_balance = ImprovedKMeansConfig(capacity_model="dong")
    assert dong.objective <= cluster_objective(X, robots, plain.labels, no_balance, plain.robot_of_cluster) + 1e-9
    assert dong.objective == pytest.approx(cluster_objective(X, robots, dong.labels, ImprovedKMeansConfig(weight_balance=0.0),
                                                             dong.robot_of_cluster))


def test_improved_kmeans_never_loses_to_plain_kmeans_on_random_instances():
    rng = np.random.default_rng(1)
    for trial in range(8):
        n, r = int(rng.integers(3, 40)), int(rng.integers(1, 5))
        X = rng.uniform(0, 10, (n, 2)) * rng.uniform(0.2, 1, 2)
        robots = rng.uniform(0, 10, (r, 2))
        plain = plain_kmeans(X, robots, ClusterConfig(seed=CFG.seed))
        improved = improved_kmeans(X, robots, CFG)
        assert improved.objective <= cluster_objective(X, robots, plain.labels, CFG) + 1e-9


def test_the_result_is_a_local_optimum_of_single_moves_and_deterministic():
    rng = np.random.default_rng(4)
    X = rng.uniform(0, 6, (14, 2))
    robots = rng.uniform(0, 6, (3, 2))
    res = improved_kmeans(X, robots, CFG)
    again = improved_kmeans(X, robots, CFG)
    assert np.array_equal(res.labels, again.labels) and res.objective == again.objective
    counts = np.bincount(res.labels, minlength=3)
    for i in range(len(X)):
        if counts[res.labels[i]] < 2:
            continue
        for c in range(3):
            if c != res.labels[i]:
                moved = res.labels.copy()
                moved[i] = c
                assert cluster_objective(X, robots, moved, CFG) >= res.objective - 1e-9


def test_clusters_are_non_empty_and_robots_matched_one_to_one():
    X, robots = skewed_case()
    res = improved_kmeans(X, robots, CFG)
    assert sorted(np.unique(res.labels).tolist()) == [0, 1, 2]
    assert sorted(res.robot_of_cluster.tolist()) == [0, 1, 2]
    J, terms = objective_terms(X, robots, res.labels, res.robot_of_cluster, CFG)
    assert J == pytest.approx(res.objective)
    assert terms["counts"].sum() == len(X)


def test_edge_cases_fewer_tasks_than_robots_one_robot_no_task():
    robots = np.array([[0.0, 0.0], [5.0, 0.0], [10.0, 0.0]])
    two = improved_kmeans(np.array([[9.0, 0.0], [1.0, 0.0]]), robots, CFG)
    assert sorted(two.labels.tolist()) == [0, 1]
    assert {int(two.robot_of_cluster[two.labels[0]]), int(two.robot_of_cluster[two.labels[1]])} == {2, 0}
    one = improved_kmeans(np.random.default_rng(0).uniform(0, 5, (7, 2)), robots[:1], CFG)
    assert set(one.labels.tolist()) == {0} and one.robot_of_cluster.tolist() == [0]
    none = improved_kmeans(np.zeros((0, 2)), robots, CFG)
    assert none.labels.size == 0 and none.objective == 0.0
    with pytest.raises(InputError):
        improved_kmeans(np.zeros((3, 2)), np.zeros((0, 2)), CFG)


# -- cluster_by_mode -----------------------------------------------------------------------------

def mixed_case():
    rng = np.random.default_rng(2)
    exp_xy = np.concatenate([rng.uniform([0, 0], [4, 4], (10, 2)), rng.uniform([10, 0], [14, 4], (6, 2))])
    rec_xy = rng.uniform([5, 8], [9, 12], (12, 2))  # 16 : 12 tasks -> round(4 * 16 / 28) = 2 robots explore
    xy = np.concatenate([exp_xy, rec_xy])
    kinds = ["exploration"] * len(exp_xy) + ["reconstruction"] * len(rec_xy)
    robots = robots_at([[1, 1], [12, 1], [6, 9], [8, 11]])
    return tasks_table(xy, kinds), robots


def test_tasks_of_each_mode_go_to_the_robots_of_that_mode():
    tasks, robots = mixed_case()
    exp = tasks.filter(np.array(tasks["kind"].to_pylist()) == "exploration")
    rec = tasks.filter(np.array(tasks["kind"].to_pylist()) == "reconstruction")
    modes = assign_modes(exp, rec, robots, ModeConfig()).modes
    mode_of = dict(zip(modes["robot"].to_pylist(), modes["mode"].to_pylist()))
    assert [mode_of[r] for r in range(4)] == ["exploration", "exploration", "reconstruction", "reconstruction"]
    for method in ("improved", "dong", "plain"):
        out = cluster_by_mode(tasks, modes, robots, CFG, method)
        a = out.assignment
        assert a.schema.equals(ASSIGNMENT, check_metadata=False)
        assert sorted(a["task_id"].to_pylist()) == sorted(tasks["task_id"].to_pylist())
        kind_of = dict(zip(tasks["task_id"].to_pylist(), tasks["kind"].to_pylist()))
        for tid, r in zip(a["task_id"].to_pylist(), a["robot"].to_pylist()):
            assert mode_of[r] == kind_of[tid]
        cluster_robot = {}
        for c, r in zip(a["cluster"].to_pylist(), a["robot"].to_pylist()):
            assert cluster_robot.setdefault(c, r) == r  # a cluster id belongs to one robot across modes
        assert len(set(cluster_robot.values())) == len(cluster_robot) == 4
        assert out.timings["T_colla"] >= 0
    # merged (modes None): every robot is in one pool
    merged = cluster_by_mode(tasks, None, robots, CFG, "plain").assignment
    base = cluster_tasks(tasks, robots, ClusterConfig(seed=CFG.seed)).assignment
    assert merged["robot"].to_pylist() == base["robot"].to_pylist()


def test_all_tasks_in_one_mode_and_one_robot():
    tasks, robots = mixed_case()
    exp_only = tasks.filter(np.array(tasks["kind"].to_pylist()) == "exploration")
    modes = assign_modes(exp_only, None, robots, ModeConfig()).modes
    a = cluster_by_mode(exp_only, modes, robots, CFG).assignment
    assert a.num_rows == exp_only.num_rows and set(a["robot"].to_pylist()) == {0, 1, 2, 3}
    single = robots[:1]
    modes1 = assign_modes(exp_only, tasks.filter(np.array(tasks["kind"].to_pylist()) == "reconstruction"), single,
                          ModeConfig()).modes
    a1 = cluster_by_mode(tasks, modes1, single, CFG).assignment
    assert set(a1["robot"].to_pylist()) == {0}
    kinds = dict(zip(tasks["task_id"].to_pylist(), tasks["kind"].to_pylist()))
    assert {kinds[t] for t in a1["task_id"].to_pylist()} == {modes1["mode"][0].as_py()}  # the other kind waits
    empty = cluster_by_mode(tasks.slice(0, 0), modes, robots, CFG)
    assert empty.assignment.num_rows == 0
    with pytest.raises(InputError, match="at least one robot"):
        cluster_by_mode(tasks, None, np.zeros((0, 5)), CFG)
    with pytest.raises(InputError, match="method"):
        cluster_by_mode(tasks, None, robots, CFG, "spectral")


def test_unreachable_tasks_move_to_a_robot_of_the_mode_that_reaches_them():
    tasks, robots = mixed_case()
    n = tasks.num_rows
    exp = tasks.filter(np.array(tasks["kind"].to_pylist()) == "exploration")
    rec = tasks.filter(np.array(tasks["kind"].to_pylist()) == "reconstruction")
    modes = assign_modes(exp, rec, robots, ModeConfig()).modes
    reachable = np.ones((n, 4), bool)
    reachable[:10, 0] = False  # robot 0 cannot reach the tasks of its own area
    reachable[-1, :] = False  # nobody reaches the last task
    a = cluster_by_mode(tasks, modes, robots, CFG, "improved", reachable).assignment
    robot_of = dict(zip(a["task_id"].to_pylist(), a["robot"].to_pylist()))
    ids = tasks["task_id"].to_pylist()
    assert all(robot_of[ids[i]] == 1 for i in range(10))  # the other exploring robot
    assert ids[-1] not in robot_of  # nobody can get there: unassigned this iteration rather than dropped later
    # a robot that reaches none of its mode's tasks gets no cluster: its mode-mate takes them all
    reachable[:16, 0] = False
    a = cluster_by_mode(tasks, modes, robots, CFG, "improved", reachable).assignment
    robots_exp = [r for t, r in zip(a["task_id"].to_pylist(), a["robot"].to_pylist()) if t in ids[:16]]
    assert set(robots_exp) == {1}


def test_config_validation():
    CFG.validate()
    with pytest.raises(ConfigError):
        ImprovedKMeansConfig(weight_count=-1).validate()
    with pytest.raises(ConfigError):
        ImprovedKMeansConfig(n_init=0).validate()
    with pytest.raises(ConfigError):
        ImprovedKMeansConfig(capacity_model="acams").validate()


def test_tasks_are_clustered_among_the_robots_of_their_component():
    rng = np.random.default_rng(5)
    left, right = rng.uniform([0, 0], [4, 6], (20, 2)), rng.uniform([10, 0], [14, 6], (4, 2))
    tasks = tasks_table(np.concatenate([left, right]))
    robots = robots_at([[1, 1], [3, 5], [11, 1], [13, 5]])
    component_of_task = np.r_[np.zeros(20, int), np.ones(4, int)]
    reachable = component_of_task[:, None] == np.array([0, 0, 1, 1])[None, :]
    for method in ("improved", "dong", "plain"):
        a = cluster_by_mode(tasks, None, robots, CFG, method, reachable).assignment
        robot = np.array(a["robot"].to_pylist())
        assert set(robot[:20]) == {0, 1} and set(robot[20:]) == {2, 3}
    counts = np.bincount(cluster_by_mode(tasks, None, robots, CFG, "improved", reachable).assignment["robot"].to_numpy())
    assert counts.tolist()[:2] in ([10, 10], [9, 11], [11, 9]) and counts[2:].tolist() == [2, 2]
