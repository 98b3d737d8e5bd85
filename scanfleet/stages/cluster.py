"""Baseline multi-robot assignment: plain K-means on task positions, Hungarian matching clusters -> robots.

Tasks are clustered by K-means (Lloyd iterations, k-means++ seeding, best of `n_init` restarts)
on their xy positions into K = min(robots, tasks) clusters; the clusters are matched one-to-one
to robots by the Hungarian method (`scipy.optimize.linear_sum_assignment`) on the Euclidean distance
from each robot to each cluster centroid. Every task goes to exactly one robot; given a
reachability matrix, a task its robot cannot reach moves to the nearest robot that can. With more robots
than tasks, the unmatched robots get no task (they stay idle this iteration); zero robots raise
InputError. The paper's improved K-means (balanced loads) comes in a later issue.
"""

from __future__ import annotations

import logging
import time
from typing import NamedTuple

import numpy as np
import pyarrow as pa
from scipy.optimize import linear_sum_assignment

from scanfleet.errors import InputError
from scanfleet.config import ClusterConfig
from scanfleet.schema import empty_table, make_table

log = logging.getLogger(__name__)


class ClusterOutput(NamedTuple):
    """The assignment table (schema `assignment`) and timings (seconds)."""

    assignment: pa.Table
    timings: dict[str, float]


def kmeans(points: np.ndarray, k: int, cfg: ClusterConfig) -> tuple[np.ndarray, np.ndarray]:
    """K-means of points (N, D) into k clusters: labels (N,) in 0..k-1 and centroids (k, D); no cluster is empty."""
    points = np.asarray(points, float)
    n = len(points)
    if not 1 <= k <= n:
        raise ValueError(f"kmeans needs 1 <= k <= number of points, got k={k}, n={n}")
    rng = np.random.default_rng(cfg.seed)
    best = (np.inf, None, None)
    for _ in range(cfg.n_init):
        centroids = _kmeans_pp(points, k, rng)
        labels = np.zeros(n, int)
        for _ in range(cfg.max_iter):
            d2 = ((points[:, None, :] - centroids[None, :, :]) ** 2).sum(axis=2)
            labels = d2.argmin(axis=1)
            # an empty cluster takes the point farthest from its centroid among clusters of two or more
            counts = np.bincount(labels, minlength=k)
            for c in np.flatnonzero(counts == 0):
                spread = np.where(counts[labels] > 1, d2[np.arange(n), labels], -1.0)
                far = int(np.argmax(spread))
                counts[labels[far]] -= 1
                labels[far] = c
                counts[c] = 1
            new = np.stack([points[labels == c].mean(axis=0) for c in range(k)])
            if np.allclose(new, centroids):
                centroids = new
                break
            centroids = new
        inertia = float(((points - centroids[labels]) ** 2).sum())
        if inertia < best[0] - 1e-12:
            best = (inertia, labels.copy(), centroids.copy())
    return best[1], best[2]


def _kmeans_pp(points: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    centroids = [points[rng.integers(len(points))]]
    for _ in range(1, k):
        d2 = np.min(((points[:, None, :] - np.array(centroids)[None]) ** 2).sum(axis=2), axis=1)
        total = d2.sum()
        idx = rng.choice(len(points), p=d2 / total) if total > 0 else rng.integers(len(points))
        centroids.append(points[idx])
    return np.array(centroids, float)


def match_clusters_to_robots(centroids: np.ndarray, robot_xy: np.ndarray) -> np.ndarray:
    """(K,) robot index of each cluster centroid (K, 2), one-to-one, minimising the summed robot-centroid distance."""
    cost = np.linalg.norm(robot_xy[:, None, :2] - centroids[None, :, :2], axis=2)  # (R, K)
    rows, cols = linear_sum_assignment(cost)
    robot_of = np.full(len(centroids), -1, int)
    robot_of[cols] = rows
    return robot_of


def cluster_tasks(tasks: pa.Table, robot_states: np.ndarray, cfg: ClusterConfig,
                  reachable: np.ndarray | None = None) -> ClusterOutput:
    """Assign every task (table with task_id, x, y) to one of the robots (R, 5 viewpoints); (assignment, timings).

    `reachable` (N_tasks, R) bool, optional: which robot can reach which task (for example from the
    ESDF's traversable components). A task whose matched robot cannot reach it goes to the nearest
    robot that can; a task no robot reaches stays with its K-means robot (plan_paths drops it).
    """
    t0 = time.perf_counter()
    robot_states = np.asarray(robot_states, float)
    if robot_states.size == 0:
        raise InputError("cluster_tasks needs at least one robot; got zero robot states")
    robot_states = robot_states.reshape(-1, robot_states.shape[-1])
    n_robots = len(robot_states)
    if tasks.num_rows == 0:
        return ClusterOutput(empty_table("assignment"), {"T_colla": time.perf_counter() - t0})
    xy = np.stack([tasks["x"].to_numpy(), tasks["y"].to_numpy()], axis=1)
    k = min(n_robots, len(xy))
    labels, centroids = kmeans(xy, k, cfg)
    robot_of = match_clusters_to_robots(centroids, robot_states[:, :2])
    if k < n_robots:
        idle = sorted(set(range(n_robots)) - set(robot_of.tolist()))
        log.info("%d tasks for %d robots: robots %s get no task this iteration", len(xy), n_robots, idle)
    robot_of_task = robot_of[labels]
    if reachable is not None:
        reachable = np.asarray(reachable, bool).reshape(len(xy), n_robots)
        bad = ~reachable[np.arange(len(xy)), robot_of_task] & reachable.any(axis=1)
        if bad.any():
            dist = np.linalg.norm(xy[bad, None, :] - robot_states[None, :, :2], axis=2)
            dist[~reachable[bad]] = np.inf
            robot_of_task[bad] = dist.argmin(axis=1)
            log.debug("%d tasks moved to a robot that can reach them", int(bad.sum()))
    table = make_table("assignment", {
        "task_id": tasks["task_id"].to_numpy(), "robot": robot_of_task.astype(np.int32),
        "cluster": labels.astype(np.int32)})
    return ClusterOutput(table, {"T_colla": time.perf_counter() - t0})
