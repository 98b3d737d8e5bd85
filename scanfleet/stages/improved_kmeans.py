"""Task clustering per mode: the paper's improved K-means, Dong et al.'s capacity model, and cluster_by_mode.

The improved K-means (eq. k-means of the paper) splits the N tasks of one mode into K = min(R, N)
clusters, one per robot of that mode, and matches robots to clusters, minimising

    J = sum_r  w_D D_r + w_g gamma(R_r, w_r) + w_N (N_r - N_mean)^2 + w_B |D_r - D_mean|

with w_r the centroid of cluster r's tasks, D_r the sum of the Euclidean (xy) distances of its tasks
to w_r, gamma the distance from its matched robot to w_r, N_r its task count, N_mean = N / K and
D_mean the mean of the D_r (all weights 1 by default, as in the paper). Dong et al. 2019's capacity
model (variant V5, `capacity_model='dong'`) is the same objective without the internal-distance balance
(w_B = 0), optimised the same way.

Optimisation (deterministic for a seed):
1. starting clusterings: the plain K-means of `scanfleet.stages.cluster.kmeans` (the baseline's own
   result for the same seed, so the improved objective is never worse than the baseline's clustering),
   Lloyd iterations seeded at the robots' positions (K = R), and further k-means++ restarts (n_init in all);
2. robots are matched to clusters by the Hungarian method on gamma (exact for fixed clusters);
3. local search by steepest descent: every single-task move to another cluster (a cluster never
   empties) and every swap of a task with one of its `swap_neighbours` nearest tasks in another cluster
   is scored exactly under the fixed matching (centroids, D_r, gamma, the count term and the balance
   term all recomputed for the changed clusters); the best improving one is applied, robots are
   re-matched by the Hungarian method (which can only lower J), and this repeats until nothing improves
   or `max_moves` is reached. J strictly decreases at every step, so the search terminates.
The start whose local optimum has the lowest J wins.

`cluster_by_mode` clusters the tasks of each mode (by their kind) among the robots of that mode (the
modes table of `assign_modes`; None: one merged pool of all tasks and robots, variants V1-V4) with
method 'improved', 'dong' or 'plain'. A mode with tasks but no robot leaves its tasks unassigned this
iteration (logged); a mode with robots but no task leaves them idle. Given a reachability matrix
(N, R), the pool splits by reachability: robots that reach the same tasks (one traversable component)
form a group, each task joins the group of the nearest robot that reaches it, and each group's tasks are
clustered among its robots (robots that reach none of the pool's tasks get none); tasks no robot of the
pool reaches stay unassigned this iteration (counted in the timings as `unreachable_<mode>`): handing them
to a robot that cannot get there only made plan_paths drop them with a warning.
"""

from __future__ import annotations

import logging
import time
from typing import NamedTuple

import numpy as np
import pyarrow as pa
from scipy.optimize import linear_sum_assignment

from scanfleet.config import ClusterConfig
from scanfleet.errors import InputError
from scanfleet.schema import empty_table, make_table
from scanfleet.stages.cluster import ClusterOutput, kmeans, match_clusters_to_robots
from scanfleet.config import ImprovedKMeansConfig
from scanfleet.stages.modes import EXPLORATION, RECONSTRUCTION

log = logging.getLogger(__name__)

METHODS = ("improved", "dong", "plain")


class KMeansResult(NamedTuple):
    """labels (N,) in 0..K-1, robot_of_cluster (K,) robot index, objective J, details (terms, counts of moves, start used)."""

    labels: np.ndarray
    robot_of_cluster: np.ndarray
    objective: float
    details: dict


# ---------------------------------------------------------------------------------------------
# The objective
# ---------------------------------------------------------------------------------------------

def _weights(cfg: ImprovedKMeansConfig) -> tuple[float, float, float, float]:
    balance = 0.0 if cfg.capacity_model == "dong" else cfg.weight_balance
    return cfg.weight_internal, cfg.weight_robot, cfg.weight_count, balance


def _centroids(X: np.ndarray, labels: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    counts = np.bincount(labels, minlength=k).astype(float)
    sums = np.stack([np.bincount(labels, weights=X[:, d], minlength=k) for d in range(X.shape[1])], axis=1)
    return sums / np.maximum(counts, 1.0)[:, None], counts


def match_robots(centroids: np.ndarray, robot_xy: np.ndarray) -> np.ndarray:
    """(K,) robot index of each centroid (K, 2), one-to-one, minimising the summed robot-centroid distance (Hungarian)."""
    cost = np.linalg.norm(robot_xy[:, None, :] - centroids[None, :, :], axis=2)  # (R, K)
    rows, cols = linear_sum_assignment(cost)
    robot_of = np.full(len(centroids), -1, np.int64)
    robot_of[cols] = rows
    return robot_of


def objective_terms(tasks_xy: np.ndarray, robot_xy: np.ndarray, labels: np.ndarray, robot_of_cluster: np.ndarray,
                    cfg: ImprovedKMeansConfig) -> tuple[float, dict]:
    """The improved K-means objective J of a clustering (labels (N,), robots (K,)) and its per-cluster terms."""
    X = np.asarray(tasks_xy, float).reshape(-1, 2)
    Rxy = np.asarray(robot_xy, float).reshape(-1, 2)
    labels = np.asarray(labels, np.int64)
    k = len(robot_of_cluster)
    w, counts = _centroids(X, labels, k)
    D = np.bincount(labels, weights=np.linalg.norm(X - w[labels], axis=1), minlength=k) if len(X) else np.zeros(k)
    gamma = np.linalg.norm(Rxy[robot_of_cluster] - w, axis=1) if k else np.zeros(0)
    n_mean = len(X) / k if k else 0.0
    d_mean = D.mean() if k else 0.0
    wd, wg, wn, wb = _weights(cfg)
    count_term = (counts - n_mean) ** 2
    balance_term = np.abs(D - d_mean)
    total = float(wd * D.sum() + wg * gamma.sum() + wn * count_term.sum() + wb * balance_term.sum())
    return total, {"D": D, "gamma": gamma, "counts": counts.astype(np.int64), "count_term": count_term,
                   "balance_term": balance_term, "centroids": w}


def cluster_objective(tasks_xy: np.ndarray, robot_xy: np.ndarray, labels: np.ndarray, cfg: ImprovedKMeansConfig,
                      robot_of_cluster: np.ndarray | None = None) -> float:
    """J of any clustering labels (N,) of tasks (N, 2) m for robots (R, 2) m; robots are matched by the Hungarian method when not given."""
    X = np.asarray(tasks_xy, float).reshape(-1, 2)
    labels = np.asarray(labels, np.int64)
    if not len(X):
        return 0.0
    k = int(labels.max()) + 1
    if robot_of_cluster is None:
        robot_of_cluster = match_robots(_centroids(X, labels, k)[0], np.asarray(robot_xy, float).reshape(-1, 2))
    return objective_terms(X, robot_xy, labels, robot_of_cluster, cfg)[0]


# ---------------------------------------------------------------------------------------------
# Local search
# ---------------------------------------------------------------------------------------------

def _balance_sum(D_new: np.ndarray) -> np.ndarray:
    """sum_k |D_k - mean(D)| over the last axis."""
    return np.abs(D_new - D_new.mean(axis=-1, keepdims=True)).sum(axis=-1)


def _best_move(X: np.ndarray, labels: np.ndarray, k: int, Rxy: np.ndarray, robot_of: np.ndarray,
               cfg: ImprovedKMeansConfig, neighbours: np.ndarray | None) -> tuple[float, tuple]:
    """The most improving single move or swap under the fixed matching: (delta J, ('move', i, c) | ('swap', i, j))."""
    wd, wg, wn, wb = _weights(cfg)
    n = len(X)
    xs, ys = X[:, 0], X[:, 1]
    w, counts = _centroids(X, labels, k)
    sx, sy = w[:, 0] * counts, w[:, 1] * counts
    D = np.bincount(labels, weights=np.hypot(xs - w[labels, 0], ys - w[labels, 1]), minlength=k)
    rx, ry = Rxy[robot_of, 0], Rxy[robot_of, 1]  # (K,) matched robot of each cluster
    gamma = np.hypot(rx - w[:, 0], ry - w[:, 1])
    base_bal = np.abs(D - D.mean()).sum()
    # members of each cluster padded to (K, m): index, coordinates, validity
    order = np.argsort(labels, kind="stable")
    m = int(counts.max())
    first = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(int)
    slot = np.arange(n) - first[labels[order]]
    idx = np.full((k, m), -1, np.int64)
    idx[labels[order], slot] = order
    valid = idx >= 0
    px, py = xs[np.maximum(idx, 0)], ys[np.maximum(idx, 0)]
    best = (0.0, ())
    a = labels
    na = counts[a]
    rows = np.arange(n)
    # -- single moves i: a -> c -----------------------------------------------------------------
    movable = na >= 2
    if movable.any() and k >= 2:
        wox = (sx[a] - xs) / np.maximum(na - 1, 1)  # centroid of a without i
        woy = (sy[a] - ys) / np.maximum(na - 1, 1)
        others = valid[a] & (idx[a] != rows[:, None])  # (N, m)
        D_out = (np.hypot(px[a] - wox[:, None], py[a] - woy[:, None]) * others).sum(axis=1)
        wix = (sx[None, :] + xs[:, None]) / (counts[None, :] + 1)  # (N, K) centroid of c with i
        wiy = (sy[None, :] + ys[:, None]) / (counts[None, :] + 1)
        D_in = ((np.hypot(px[None] - wix[:, :, None], py[None] - wiy[:, :, None]) * valid[None]).sum(axis=2)
                + np.hypot(xs[:, None] - wix, ys[:, None] - wiy))  # (N, K)
        g_out = np.hypot(rx[a] - wox, ry[a] - woy)
        g_in = np.hypot(rx[None, :] - wix, ry[None, :] - wiy)
        D_new = np.broadcast_to(D, (n, k, k)).copy()
        D_new[rows, :, a] = D_out[:, None]
        cols = np.arange(k)
        D_new[rows[:, None], cols[None, :], cols[None, :]] = D_in
        delta = (wd * (D_out[:, None] - D[a][:, None] + D_in - D[None, :])
                 + wg * (g_out[:, None] - gamma[a][:, None] + g_in - gamma[None, :])
                 + wn * (2.0 * (counts[None, :] - na[:, None]) + 2.0)
                 + wb * (_balance_sum(D_new) - base_bal))
        delta[rows, a] = np.inf
        delta[~movable] = np.inf
        i, c = np.unravel_index(int(np.argmin(delta)), delta.shape)
        if delta[i, c] < best[0]:
            best = (float(delta[i, c]), ("move", int(i), int(c)))
    # -- swaps i <-> j between clusters ---------------------------------------------------------
    if neighbours is not None and neighbours.size and k >= 2:
        pi = np.repeat(rows, neighbours.shape[1])
        pj = neighbours.reshape(-1)
        ok = labels[pi] != labels[pj]
        pi, pj = pi[ok], pj[ok]
        if len(pi):
            ca, cc = labels[pi], labels[pj]
            dx, dy = xs[pj] - xs[pi], ys[pj] - ys[pi]
            wax, way = (sx[ca] + dx) / counts[ca], (sy[ca] + dy) / counts[ca]  # a with j instead of i
            wcx, wcy = (sx[cc] - dx) / counts[cc], (sy[cc] - dy) / counts[cc]  # c with i instead of j
            ma = valid[ca] & (idx[ca] != pi[:, None])
            mc = valid[cc] & (idx[cc] != pj[:, None])
            Da = (np.hypot(px[ca] - wax[:, None], py[ca] - way[:, None]) * ma).sum(axis=1) + np.hypot(xs[pj] - wax, ys[pj] - way)
            Dc = (np.hypot(px[cc] - wcx[:, None], py[cc] - wcy[:, None]) * mc).sum(axis=1) + np.hypot(xs[pi] - wcx, ys[pi] - wcy)
            ga = np.hypot(rx[ca] - wax, ry[ca] - way)
            gc = np.hypot(rx[cc] - wcx, ry[cc] - wcy)
            D_new = np.broadcast_to(D, (len(pi), k)).copy()
            r = np.arange(len(pi))
            D_new[r, ca] = Da
            D_new[r, cc] = Dc
            delta = (wd * (Da + Dc - D[ca] - D[cc]) + wg * (ga + gc - gamma[ca] - gamma[cc])
                     + wb * (_balance_sum(D_new) - base_bal))
            q = int(np.argmin(delta))
            if delta[q] < best[0]:
                best = (float(delta[q]), ("swap", int(pi[q]), int(pj[q])))
    return best


def _local_search(X: np.ndarray, labels: np.ndarray, k: int, Rxy: np.ndarray, cfg: ImprovedKMeansConfig,
                  neighbours: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, float, dict]:
    labels = labels.copy()
    robot_of = match_robots(_centroids(X, labels, k)[0], Rxy)
    J, _ = objective_terms(X, Rxy, labels, robot_of, cfg)
    moves = swaps = rematches = 0
    tol = 1e-9 * max(1.0, abs(J))
    for _ in range(cfg.max_moves):
        delta, step = _best_move(X, labels, k, Rxy, robot_of, cfg, neighbours)
        if not step or delta > -tol:
            break
        new = labels.copy()
        if step[0] == "move":
            new[step[1]] = step[2]
        else:
            new[step[1]], new[step[2]] = labels[step[2]], labels[step[1]]
        new_robot_of = match_robots(_centroids(X, new, k)[0], Rxy)
        J_new, _ = objective_terms(X, Rxy, new, new_robot_of, cfg)
        if J_new > J - tol:  # floating-point noise only: the exact delta said it improves
            break
        rematches += int(np.any(new_robot_of != robot_of))
        labels, robot_of, J = new, new_robot_of, J_new
        moves += step[0] == "move"
        swaps += step[0] == "swap"
    return labels, robot_of, J, {"moves": moves, "swaps": swaps, "rematches": rematches}


def _lloyd(X: np.ndarray, centroids: np.ndarray, iters: int) -> np.ndarray:
    """Lloyd iterations from the given centroids (K, 2); an empty cluster takes the farthest point of a cluster of two or more."""
    n, k = len(X), len(centroids)
    labels = np.zeros(n, np.int64)
    for _ in range(iters):
        d2 = ((X[:, None, :] - centroids[None]) ** 2).sum(axis=2)
        labels = d2.argmin(axis=1)
        counts = np.bincount(labels, minlength=k)
        for c in np.flatnonzero(counts == 0):
            spread = np.where(counts[labels] > 1, d2[np.arange(n), labels], -1.0)
            far = int(np.argmax(spread))
            counts[labels[far]] -= 1
            labels[far] = c
            counts[c] = 1
        new = _centroids(X, labels, k)[0]
        if np.allclose(new, centroids):
            break
        centroids = new
    return labels


def _neighbours(X: np.ndarray, m: int) -> np.ndarray | None:
    if m <= 0 or len(X) < 2:
        return None
    m = min(m, len(X) - 1)
    d = np.linalg.norm(X[:, None] - X[None], axis=2)
    np.fill_diagonal(d, np.inf)
    return np.argsort(d, axis=1, kind="stable")[:, :m]


def improved_kmeans(tasks_xy: np.ndarray, robot_xy: np.ndarray, cfg: ImprovedKMeansConfig) -> KMeansResult:
    """Cluster tasks (N, 2) m among robots (R, 2) m minimising the improved K-means objective; see the module docs."""
    X = np.asarray(tasks_xy, float).reshape(-1, 2)
    Rxy = np.asarray(robot_xy, float)
    if Rxy.size == 0:
        raise InputError("improved_kmeans needs at least one robot")
    Rxy = Rxy.reshape(-1, Rxy.shape[-1])[:, :2]
    n = len(X)
    if n == 0:
        return KMeansResult(np.zeros(0, np.int64), np.zeros(0, np.int64), 0.0, {"start": "", "moves": 0, "swaps": 0})
    k = min(len(Rxy), n)
    starts: list[tuple[str, np.ndarray]] = []
    plain_labels, _ = kmeans(X, k, ClusterConfig(n_init=4, max_iter=cfg.lloyd_iter, seed=cfg.seed))
    starts.append(("plain", np.asarray(plain_labels, np.int64)))
    if cfg.n_init >= 2 and k == len(Rxy) and k > 1:
        starts.append(("robots", _lloyd(X, Rxy.copy(), cfg.lloyd_iter)))
    for extra in range(max(0, cfg.n_init - len(starts))):
        lab, _ = kmeans(X, k, ClusterConfig(n_init=1, max_iter=cfg.lloyd_iter, seed=cfg.seed + 1 + extra))
        starts.append((f"kmeans++{extra + 1}", np.asarray(lab, np.int64)))
    neighbours = _neighbours(X, cfg.swap_neighbours)
    best = None
    seen: set[bytes] = set()
    for name, labels in starts:
        key = _canonical(labels).tobytes()
        if key in seen:
            continue
        seen.add(key)
        lab, robot_of, J, stats = _local_search(X, labels, k, Rxy, cfg, neighbours)
        if best is None or J < best[2] - 1e-12:
            best = (lab, robot_of, J, {"start": name, **stats})
    labels, robot_of, J, stats = best
    _, terms = objective_terms(X, Rxy, labels, robot_of, cfg)
    stats.update({"starts": len(seen), **terms})
    return KMeansResult(labels, robot_of, float(J), stats)


def dong_capacity_kmeans(tasks_xy: np.ndarray, robot_xy: np.ndarray, cfg: ImprovedKMeansConfig) -> KMeansResult:
    """Dong et al. 2019's capacity model (moving cost + task-count balance, no internal-distance balance), same optimiser."""
    from dataclasses import replace

    return improved_kmeans(tasks_xy, robot_xy, replace(cfg, capacity_model="dong"))


def _canonical(labels: np.ndarray) -> np.ndarray:
    """Labels renumbered by first appearance (equal partitions compare equal)."""
    _, first, inverse = np.unique(labels, return_index=True, return_inverse=True)
    rank = np.argsort(np.argsort(first))
    return rank[inverse]


def plain_kmeans(tasks_xy: np.ndarray, robot_xy: np.ndarray, cfg: ClusterConfig) -> KMeansResult:
    """The baseline: plain K-means (scanfleet.stages.cluster) and Hungarian matching, in the same result form (J under default weights)."""
    X = np.asarray(tasks_xy, float).reshape(-1, 2)
    Rxy = np.asarray(robot_xy, float).reshape(-1, np.shape(robot_xy)[-1])[:, :2]
    if not len(X):
        return KMeansResult(np.zeros(0, np.int64), np.zeros(0, np.int64), 0.0, {"start": "plain"})
    k = min(len(Rxy), len(X))
    labels, centroids = kmeans(X, k, cfg)
    robot_of = match_clusters_to_robots(centroids, Rxy).astype(np.int64)
    J, terms = objective_terms(X, Rxy, labels, robot_of, ImprovedKMeansConfig())
    return KMeansResult(np.asarray(labels, np.int64), robot_of, J, {"start": "plain", **terms})


# ---------------------------------------------------------------------------------------------
# cluster_by_mode
# ---------------------------------------------------------------------------------------------

def cluster_by_mode(tasks: pa.Table, modes: pa.Table | None, robot_states: np.ndarray, cfg: ImprovedKMeansConfig,
                    method: str = "improved", reachable: np.ndarray | None = None,
                    plain_cfg: ClusterConfig | None = None) -> ClusterOutput:
    """Assignment (task_id, robot, cluster) of tasks (kind, x, y) to robots (R, 5), per mode (modes table; None: merged pool)."""
    t0 = time.perf_counter()
    if method not in METHODS:
        raise InputError(f"unknown clustering method {method!r}; use one of {METHODS}")
    states = np.asarray(robot_states, float)
    if states.size == 0:
        raise InputError("cluster_by_mode needs at least one robot; got zero robot states")
    states = states.reshape(-1, states.shape[-1])
    n_robots = len(states)
    n = tasks.num_rows
    if n == 0:
        return ClusterOutput(empty_table("assignment"), {"T_colla": time.perf_counter() - t0})
    xy = np.stack([tasks["x"].to_numpy(), tasks["y"].to_numpy()], axis=1).astype(float)
    if modes is None:
        pools = [("merged", np.arange(n), np.arange(n_robots))]
    else:
        if modes.num_rows != n_robots:
            raise InputError(f"the modes table has {modes.num_rows} robots but there are {n_robots} robot states")
        kind = np.asarray(tasks["kind"].to_pylist(), dtype=object)
        robot_mode = dict(zip(modes["robot"].to_pylist(), modes["mode"].to_pylist()))
        pools = []
        for mode in (EXPLORATION, RECONSTRUCTION):
            robots = np.array([r for r in range(n_robots) if robot_mode.get(r) == mode], np.int64)
            pools.append((mode, np.flatnonzero(kind == mode), robots))
        other = np.flatnonzero(~np.isin(kind, [EXPLORATION, RECONSTRUCTION]))
        if len(other):
            log.warning("%d tasks of unknown kind are not assigned", len(other))
    if reachable is not None:
        reachable = np.asarray(reachable, bool).reshape(n, n_robots)
    robot_of_task = np.full(n, -1, np.int64)
    cluster_of_task = np.full(n, -1, np.int64)
    timings: dict[str, float] = {}
    next_cluster = 0
    for mode, task_idx, robots in pools:
        if not len(task_idx):
            continue
        if not len(robots):
            log.info("%d %s tasks but no robot in that mode: unassigned this iteration", len(task_idx), mode)
            timings[f"unassigned_{mode}"] = float(len(task_idx))
            continue
        X = xy[task_idx]
        Rxy = states[robots, :2]
        sub = reachable[np.ix_(task_idx, robots)] if reachable is not None else np.ones((len(task_idx), len(robots)), bool)
        local_robot = np.linalg.norm(X[:, None, :] - Rxy[None], axis=2).argmin(axis=1)
        reached = sub.any(axis=1)
        if (~reached).any():  # no robot of the pool reaches them: left for a later iteration, when the map opens up
            log.info("%d %s tasks no robot of that mode reaches: unassigned this iteration", int((~reached).sum()), mode)
            timings[f"unreachable_{mode}"] = float((~reached).sum())
        # robots with the same reachable set (one traversable component) share their tasks; each task joins the
        # group of the nearest robot that reaches it; robots that reach none of the pool's tasks get nothing
        dist = np.where(sub, np.linalg.norm(X[:, None, :] - Rxy[None], axis=2), np.inf)
        owner = dist.argmin(axis=1)
        _, group_of_robot = np.unique(sub.T, axis=0, return_inverse=True)
        group_of_robot = group_of_robot.reshape(-1)
        objective = 0.0
        for g in np.unique(group_of_robot[owner[reached]]):
            members = np.flatnonzero(group_of_robot == g)
            rows = np.flatnonzero(reached & (group_of_robot[owner] == g))
            Xg, Rg = X[rows], Rxy[members]
            if method == "plain":
                res = plain_kmeans(Xg, Rg, plain_cfg or ClusterConfig(seed=cfg.seed))
            elif method == "dong":
                res = dong_capacity_kmeans(Xg, Rg, cfg)
            else:
                res = improved_kmeans(Xg, Rg, cfg)
            local_robot[rows] = members[res.robot_of_cluster[res.labels]]
            objective += res.objective
        timings[f"objective_{mode}"] = float(objective)
        robot_of_task[task_idx[reached]] = robots[local_robot[reached]]
        # clusters are matched one-to-one to robots: a task's cluster id is that of its robot's cluster
        cluster_of_task[task_idx[reached]] = next_cluster + local_robot[reached]
        next_cluster += len(robots)
    done = robot_of_task >= 0
    if not done.any():
        return ClusterOutput(empty_table("assignment"), {"T_colla": time.perf_counter() - t0, **timings})
    table = make_table("assignment", {
        "task_id": tasks["task_id"].to_numpy()[done], "robot": robot_of_task[done].astype(np.int32),
        "cluster": cluster_of_task[done].astype(np.int32)})
    timings["T_colla"] = time.perf_counter() - t0
    return ClusterOutput(table, timings)
