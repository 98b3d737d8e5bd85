"""Baseline assignment: K-means on task positions, Hungarian matching of clusters to robots."""

import numpy as np
import pytest

from scanfleet.errors import InputError
from scanfleet.stages.cluster import cluster_tasks, kmeans
from scanfleet.config import ClusterConfig
from scanfleet.schema import ASSIGNMENT, make_table


def tasks_at(xy) -> "pa.Table":  # noqa: F821
    xy = np.asarray(xy, float).reshape(-1, 2)
    n = len(xy)
    return make_table("tasks", {
        "task_id": np.arange(100, 100 + n), "kind": ["exploration"] * n, "x": xy[:, 0], "y": xy[:, 1],
        "z": np.ones(n), "yaw": np.zeros(n), "pitch": np.zeros(n), "gain": np.ones(n),
        "frontier_cluster": np.arange(100, 100 + n), "n_cells": np.full(n, 10, np.int32)})


def robots_at(xy) -> np.ndarray:
    xy = np.asarray(xy, float).reshape(-1, 2)
    return np.concatenate([xy, np.ones((len(xy), 1)), np.zeros((len(xy), 2))], axis=1)


def test_every_task_goes_to_exactly_one_robot():
    rng = np.random.default_rng(0)
    tasks = tasks_at(rng.uniform(0, 10, (37, 2)))
    out = cluster_tasks(tasks, robots_at(rng.uniform(0, 10, (4, 2))), ClusterConfig())
    a = out.assignment
    assert a.schema.equals(ASSIGNMENT, check_metadata=False)
    assert sorted(a["task_id"].to_pylist()) == sorted(tasks["task_id"].to_pylist())
    assert set(a["robot"].to_pylist()) == {0, 1, 2, 3}  # one non-empty cluster per robot
    robot_of_cluster = {}
    for c, r in zip(a["cluster"].to_pylist(), a["robot"].to_pylist()):
        assert robot_of_cluster.setdefault(c, r) == r  # a cluster belongs to one robot
    assert len(set(robot_of_cluster.values())) == len(robot_of_cluster)  # and a robot to one cluster
    assert out.timings["T_colla"] >= 0


def test_clusters_are_matched_to_the_nearest_robots():
    west = np.random.default_rng(1).normal([0.0, 0.0], 0.3, (10, 2))
    east = np.random.default_rng(2).normal([10.0, 0.0], 0.3, (10, 2))
    tasks = tasks_at(np.concatenate([west, east]))
    out = cluster_tasks(tasks, robots_at([[11.0, 1.0], [-1.0, -1.0]]), ClusterConfig())
    robots = np.array(out.assignment["robot"].to_pylist())
    assert np.all(robots[:10] == 1) and np.all(robots[10:] == 0)


def test_more_robots_than_tasks_leaves_robots_idle():
    tasks = tasks_at([[1.0, 1.0], [5.0, 5.0]])
    out = cluster_tasks(tasks, robots_at([[0, 0], [1.2, 1.0], [9, 9], [5, 5.5], [3, 3]]), ClusterConfig())
    assert out.assignment.num_rows == 2
    assert sorted(out.assignment["robot"].to_pylist()) == [1, 3]


def test_zero_robots_is_a_clear_error_and_zero_tasks_an_empty_assignment():
    with pytest.raises(InputError, match="at least one robot"):
        cluster_tasks(tasks_at([[1.0, 1.0]]), np.zeros((0, 5)), ClusterConfig())
    out = cluster_tasks(tasks_at(np.zeros((0, 2))), robots_at([[0, 0]]), ClusterConfig())
    assert out.assignment.num_rows == 0 and out.assignment.schema.equals(ASSIGNMENT, check_metadata=False)


def test_kmeans_is_deterministic_and_never_leaves_a_cluster_empty():
    points = np.zeros((5, 2))  # all the same point
    labels, centroids = kmeans(points, 3, ClusterConfig())
    assert set(labels.tolist()) == {0, 1, 2} and np.all(np.isfinite(centroids))
    rng = np.random.default_rng(4)
    pts = rng.uniform(0, 10, (50, 2))
    a = kmeans(pts, 4, ClusterConfig(seed=7))
    b = kmeans(pts, 4, ClusterConfig(seed=7))
    np.testing.assert_array_equal(a[0], b[0])
    with pytest.raises(ValueError):
        kmeans(pts, 51, ClusterConfig())
