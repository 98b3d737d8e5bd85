"""Single-robot planning: an open ATSP tour over each robot's tasks, then the path it executes.

Per robot, the nodes are its current viewpoint and its tasks. The cost of going from node i to
node j is the time lower bound t_lb = max(length / v_max, |dyaw| / yaw rate, |dpitch| / pitch rate),
where the length is the straight distance when the segment stays on traversable cells of the ESDF
(clearance >= footprint + margin from obstacles and unknown space) and otherwise the shortest
8-connected grid path (Dijkstra from each node over the traversable cells, which gives the same
distances as A* from each pair, at once for all targets). The open tour (no return) is solved by
`solve_open_atsp`: exact Held-Karp DP up to `held_karp_max_tasks` tasks, OR-tools routing above
(figures in the module docs of the bench). Tasks no grid path reaches are dropped with a warning and
recorded in the tours table as 'unreachable'.

The executed path follows the tour: the grid path to the first tasks, shortcut against the
traversable map (the inflated obstacle map), is timed by a trajectory backend. The 'polyline'
backend moves at v_max along it while yaw and pitch turn toward the next task's at their rate
limits (the robot waits at a task until both are reached), and takes a view every `sample_dt`
seconds (and at each task reached), until the executed length reaches `l_exec` or the tour ends.
`paths.trajectory_backend` picks the backend: 'polyline' (`scanfleet.stages.trajectories`) or
'bspline' (`scanfleet.stages.bspline`, which reads the ESDF and the `bspline` config section passed in).

One planning iteration (ESDF, frontiers, tasks, modes, assignment, paths) is chained by
`scanfleet.run.planning.plan_iteration`.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import numpy as np
import pyarrow as pa
from ortools.constraint_solver import pywrapcp, routing_enums_pb2  # imported here: the first import takes ~0.15 s
from scipy import sparse
from scipy.sparse import csgraph

from scanfleet.config import BsplineConfig, PathConfig, RobotConfig
from scanfleet.errors import ConfigError, InputError
from scanfleet.geometry import wrap_angle
from scanfleet.schema import empty_table, make_table
from scanfleet.stages.bspline import bspline_backend
from scanfleet.stages.esdf import Esdf, nearest_traversable, segments_on
from scanfleet.stages.robots import RobotModel
from scanfleet.stages.trajectories import Leg, TrajectoryBackend, polyline_backend, polyline_length

TRAJECTORY_BACKENDS = ("polyline", "bspline")
"""The values of paths.trajectory_backend."""

log = logging.getLogger(__name__)

# ---------------------------------------------------------------------------------------------
# Open-path asymmetric TSP
# ---------------------------------------------------------------------------------------------
# All solvers take a cost matrix C (n + 1, n + 1) in seconds (C[i, j] from node i to node j;
# column 0 is ignored: the path does not return to the robot) and return the order of nodes 1..n.
# Measured on this machine (2 cores) by `bench/bench_planner.py --atsp` (random t_lb instances, worst
# of 3 against the exact / a 2 s guided-local-search reference): Held-Karp 1 ms at 10 tasks, 6 ms at
# 12, 19 ms at 13, 77 ms at 14; OR-tools first solution + local search (the default, deterministic)
# 2-8 ms and within 4 % at 13-20 tasks, 14 ms and within 7 % at 30-40; 50 ms of guided local search
# reaches the reference at 15-20 tasks but makes runs depend on wall time. Most tours have <= 12 tasks.

_BIG = 1e9  # stands in for infinite costs inside the solvers


def path_cost(C: np.ndarray, order: np.ndarray) -> float:
    """Cost (s) of the open path 0 -> order[0] -> ... -> order[-1] under C."""
    nodes = np.concatenate([[0], np.asarray(order, int)])
    return float(C[nodes[:-1], nodes[1:]].sum())


def _finite(C: np.ndarray) -> np.ndarray:
    C = np.asarray(C, float).copy()
    C[~np.isfinite(C)] = _BIG
    return C


def solve_held_karp(C: np.ndarray) -> np.ndarray:
    """Exact open-path ATSP order (n,) of nodes 1..n by dynamic programming over subsets."""
    C = _finite(C)
    n = len(C) - 1
    if n <= 0:
        return np.zeros(0, int)
    if n == 1:
        return np.array([1])
    D = C[1:, 1:]
    full = (1 << n) - 1
    dp = np.full((full + 1, n), np.inf)
    parent = np.full((full + 1, n), -1, np.int16)
    bit = 1 << np.arange(n)
    dp[bit, np.arange(n)] = C[0, 1:]
    masks = np.arange(full + 1)
    popcount = np.zeros(full + 1, np.int64)
    for b in range(n):
        popcount += (masks >> b) & 1
    for size in range(2, n + 1):
        M = masks[popcount == size]
        has = ((M[:, None] >> np.arange(n)[None, :]) & 1).astype(bool)  # (m, n): j in mask
        prev = M[:, None] ^ bit[None, :]  # (m, n): mask without j
        cand = dp[prev] + D.T[None, :, :]  # (m, j, i): reach i over prev, then i -> j
        best_i = np.argmin(cand, axis=2)
        best = np.take_along_axis(cand, best_i[..., None], axis=2)[..., 0]
        best[~has] = np.inf
        dp[M] = best
        parent[M] = best_i
    last = int(np.argmin(dp[full]))
    order = []
    mask = full
    while last >= 0:
        order.append(last + 1)
        nxt = int(parent[mask, last])
        mask ^= 1 << last
        last = nxt if mask else -1
    return np.array(order[::-1], int)


def solve_ortools(C: np.ndarray, time_limit_s: float = 0.05) -> np.ndarray:
    """Open-path ATSP order (n,) by OR-tools routing (first solution, then guided local search for time_limit_s)."""
    C = _finite(C)
    n1 = len(C)
    if n1 <= 2:
        return np.arange(1, n1)
    end = n1  # a dummy end node reached for free from every node: the path is open
    size = n1 + 1
    scale = 1000.0  # milliseconds, integer costs
    M = np.zeros((size, size), np.int64)
    M[:n1, :n1] = np.minimum(np.round(C * scale), 2**40).astype(np.int64)
    M[:, 0] = 0
    M[end, :] = 0
    manager = pywrapcp.RoutingIndexManager(size, 1, [0], [end])
    routing = pywrapcp.RoutingModel(manager)
    if hasattr(routing, "RegisterTransitMatrix"):
        callback = routing.RegisterTransitMatrix(M.tolist())
    else:  # older OR-tools: a Python callback
        rows = M.tolist()
        callback = routing.RegisterTransitCallback(lambda a, b: rows[manager.IndexToNode(a)][manager.IndexToNode(b)])
    routing.SetArcCostEvaluatorOfAllVehicles(callback)
    params = pywrapcp.DefaultRoutingSearchParameters()
    params.first_solution_strategy = routing_enums_pb2.FirstSolutionStrategy.PATH_CHEAPEST_ARC
    if time_limit_s > 0:
        params.local_search_metaheuristic = routing_enums_pb2.LocalSearchMetaheuristic.GUIDED_LOCAL_SEARCH
        params.time_limit.FromMilliseconds(max(1, int(round(time_limit_s * 1000))))
    solution = routing.SolveWithParameters(params)
    if solution is None:
        log.warning("OR-tools found no tour; falling back to the greedy solver")
        return solve_greedy(C)
    order = []
    index = solution.Value(routing.NextVar(routing.Start(0)))
    while not routing.IsEnd(index):
        order.append(manager.IndexToNode(index))
        index = solution.Value(routing.NextVar(index))
    return np.array(order, int)


def solve_greedy(C: np.ndarray, max_rounds: int = 50) -> np.ndarray:
    """Open-path ATSP order (n,) by nearest neighbour then first-improvement or-opt (segment moves of 1-3 nodes)."""
    C = _finite(C)
    n = len(C) - 1
    if n <= 0:
        return np.zeros(0, int)
    left = set(range(1, n + 1))
    order, cur = [], 0
    while left:
        nxt = min(left, key=lambda j: C[cur, j])
        order.append(nxt)
        left.remove(nxt)
        cur = nxt
    best = path_cost(C, order)
    for _ in range(max_rounds):
        improved = False
        for seg in (1, 2, 3):
            for i in range(len(order) - seg + 1):
                piece = order[i:i + seg]
                rest = order[:i] + order[i + seg:]
                for k in range(len(rest) + 1):
                    if k == i:
                        continue
                    cand = rest[:k] + piece + rest[k:]
                    cost = path_cost(C, cand)
                    if cost < best - 1e-9:
                        order, best, improved = cand, cost, True
                        break
                if improved:
                    break
            if improved:
                break
        if not improved:
            break
    return np.array(order, int)


def solve_elkai(C: np.ndarray) -> np.ndarray:
    """Open-path ATSP order (n,) by LKH-3 through the optional `elkai` package (non-commercial licence)."""
    try:
        import elkai
    except ImportError as exc:  # pragma: no cover - optional dependency
        from scanfleet.errors import ConfigError

        raise ConfigError("paths.solver='elkai' needs the optional package elkai (pip install 'scanfleet[lkh]'; "
                          "non-commercial licence)") from exc
    C = _finite(C)
    n1 = len(C)
    if n1 <= 2:
        return np.arange(1, n1)
    M = C.copy()
    M[:, 0] = 0.0  # closing edge back to the start is free: an open path
    tour = [int(t) for t in elkai.DistanceMatrix(np.round(M * 1000).astype(int).tolist()).solve_tsp(runs=1)]
    if tour[-1] == tour[0]:
        tour = tour[:-1]  # a closed tour lists its first node again at the end
    k = tour.index(0)
    return np.array(tour[k + 1:] + tour[:k], int)


SOLVERS = {"held_karp": solve_held_karp, "ortools": solve_ortools, "greedy": solve_greedy, "elkai": solve_elkai}


def solve_open_atsp(C: np.ndarray, solver: str = "auto", held_karp_max: int = 12, time_limit_s: float = 0.05) -> tuple[np.ndarray, str]:
    """Order (n,) of nodes 1..n of the open path from node 0 under costs C (n + 1, n + 1), and the solver used."""
    n = len(C) - 1
    if solver == "auto":
        solver = "held_karp" if n <= held_karp_max else "ortools"
    if solver == "ortools":
        return solve_ortools(C, time_limit_s), solver
    return SOLVERS[solver](C), solver


# ---------------------------------------------------------------------------------------------
# Grid paths on the traversable map
# ---------------------------------------------------------------------------------------------

@dataclass
class GridGraph:
    """8-connected graph of the traversable cells: node_of (nx, ny) node id or -1, cells (N, 2), CSR weights (m)."""

    node_of: np.ndarray
    cells: np.ndarray
    matrix: sparse.csr_matrix


def build_grid_graph(esdf: Esdf) -> GridGraph:
    """The graph of traversable cells; diagonal moves need both side cells traversable (no corner cutting)."""
    trav = esdf.traversable
    nx, ny = trav.shape
    cells = np.argwhere(trav)
    node_of = np.full(trav.shape, -1, np.int64)
    node_of[cells[:, 0], cells[:, 1]] = np.arange(len(cells))
    src, dst, weight = [], [], []
    ii, jj = cells[:, 0], cells[:, 1]
    for dx, dy in ((1, 0), (0, 1), (1, 1), (1, -1)):
        ni, nj = ii + dx, jj + dy
        ok = (ni < nx) & (nj >= 0) & (nj < ny)
        ok[ok] = trav[ni[ok], nj[ok]]
        if dx and dy:
            ok[ok] &= trav[ni[ok], jj[ok]] & trav[ii[ok], nj[ok]]
        src.append(node_of[ii[ok], jj[ok]])
        dst.append(node_of[ni[ok], nj[ok]])
        weight.append(np.full(int(ok.sum()), esdf.resolution * (np.sqrt(2.0) if dx and dy else 1.0)))
    src_a, dst_a, w_a = np.concatenate(src), np.concatenate(dst), np.concatenate(weight)
    matrix = sparse.csr_matrix((w_a, (src_a, dst_a)), shape=(len(cells), len(cells)))
    return GridGraph(node_of, cells, matrix)


def _grid_path(pred_row: np.ndarray, source: int, target: int, graph: GridGraph) -> np.ndarray:
    """Cells (m, 2) of the shortest path source -> target from one row of Dijkstra predecessors."""
    nodes = [target]
    while nodes[-1] != source:
        p = int(pred_row[nodes[-1]])
        if p < 0:
            return np.zeros((0, 2), int)
        nodes.append(p)
    return graph.cells[np.array(nodes[::-1])]


def shortcut_path(points: np.ndarray, esdf: Esdf) -> np.ndarray:
    """Shortcut a polyline (m, 2) m: from each kept point jump to the farthest later point in straight line of sight on the traversable map."""
    points = np.asarray(points, float)
    if len(points) <= 2:
        return points
    kept = [0]
    i = 0
    while i < len(points) - 1:
        later = points[i + 1:]
        ok = segments_on(esdf.traversable, esdf.origin, esdf.resolution, np.repeat(points[i:i + 1], len(later), 0), later)
        far = np.flatnonzero(ok)
        i = i + 1 + (int(far[-1]) if len(far) else 0)
        kept.append(i)
    return points[kept]




# ---------------------------------------------------------------------------------------------
# plan_paths
# ---------------------------------------------------------------------------------------------

class PathPlan(NamedTuple):
    """Tours, trajectories, next views (schema `viewpoints`), new robot states (R, 5), per-robot length (m) and duration (s), timings, task ids reached."""

    tours: pa.Table
    trajectories: pa.Table
    next_views: pa.Table
    robot_states: np.ndarray
    path_length_m: np.ndarray
    duration_s: np.ndarray
    timings: dict
    tasks_reached: list[int]


@dataclass
class RobotTour:
    """The tour of one robot: ordered task ids with leg costs (s) and lengths (m), dropped task ids, legs."""

    order: list[int]
    cost_s: list[float]
    length_m: list[float]
    dropped: list[int]
    legs: list[Leg]
    solver: str = ""


def plan_robot_tour(start: np.ndarray, task_ids: np.ndarray, targets: np.ndarray, esdf: Esdf, graph: GridGraph,
                    model: RobotModel, cfg: PathConfig) -> RobotTour:
    """Order one robot's tasks (ids (n,), viewpoints (n, 5)) from its viewpoint start (5,) and build the legs within l_exec."""
    n = len(task_ids)
    start = np.asarray(start, float)
    start_cell = nearest_traversable(esdf, start[None, :2], cfg.snap_radius)[0]
    if n == 0:
        return RobotTour([], [], [], [], [])
    if start_cell[0] < 0:
        log.warning("robot at (%.2f, %.2f) is more than %.2f m from traversable space: its %d tasks are dropped",
                    start[0], start[1], cfg.snap_radius, n)
        return RobotTour([], [], [], [int(t) for t in task_ids], [])
    task_cells = nearest_traversable(esdf, targets[:, :2], cfg.snap_radius)
    targets = np.array(targets, float, copy=True)
    moved = (task_cells[:, 0] >= 0) & np.any(esdf.world_to_cell(targets[:, :2]) != task_cells, axis=1)
    if moved.any():  # a task off the traversable map moves to the nearest traversable cell
        targets[moved, :2] = esdf.cell_centers(task_cells[moved])
    # node 0 is the robot (at its snapped cell when it stands off the traversable map)
    start_xy = start[:2] if esdf.traversable[start_cell[0], start_cell[1]] else esdf.cell_centers(start_cell[None])[0]
    hop = float(np.hypot(*(start_xy - start[:2])))
    node_xy = np.concatenate([start_xy[None], targets[:, :2]])
    node_cells = np.concatenate([start_cell[None], task_cells])
    valid = node_cells[:, 0] >= 0
    node_ids = np.full(n + 1, -1, np.int64)
    node_ids[valid] = graph.node_of[node_cells[valid, 0], node_cells[valid, 1]]
    ok = node_ids >= 0
    # straight segments where they stay on traversable cells ...
    ii, jj = np.triu_indices(n + 1, 1)
    pair = ok[ii] & ok[jj]
    los = np.zeros((n + 1, n + 1), bool)
    los[ii[pair], jj[pair]] = segments_on(esdf.traversable, esdf.origin, esdf.resolution, node_xy[ii[pair]], node_xy[jj[pair]])
    los |= los.T
    np.fill_diagonal(los, ok)
    L = np.where(los, np.linalg.norm(node_xy[:, None] - node_xy[None], axis=2), np.inf)
    # ... grid shortest paths for the other pairs, from a small vertex cover of them (the graph is undirected)
    todo = np.triu(~los & ok[:, None] & ok[None, :], 1)
    sources: list[int] = []
    while todo.any():
        v = int(np.argmax(todo.sum(axis=0) + todo.sum(axis=1)))
        sources.append(v)
        todo[v, :] = False
        todo[:, v] = False
    pred = np.zeros((0, len(graph.cells)), np.int32)
    if sources:
        dist, pred = csgraph.dijkstra(graph.matrix, directed=False, indices=node_ids[sources], return_predecessors=True)
        for r, v in enumerate(sources):
            grid_len = np.where(ok, dist[r, np.maximum(node_ids, 0)], np.inf)
            fill = ~los[v]
            L[v, fill] = grid_len[fill]
            L[fill, v] = grid_len[fill]
    row_of = {v: r for r, v in enumerate(sources)}
    L[0, 1:] += hop
    reachable = np.isfinite(L[0, 1:])
    dropped = [int(t) for t in task_ids[~reachable]]
    if dropped:
        log.warning("tasks %s are unreachable from the robot at (%.2f, %.2f); dropped", dropped, start[0], start[1])
    keep = np.flatnonzero(reachable)
    if not len(keep):
        return RobotTour([], [], [], dropped, [])
    nodes = np.concatenate([[0], keep + 1])  # the reduced node set, as indices into the n + 1 nodes
    Lk = L[np.ix_(nodes, nodes)]
    vps = np.concatenate([start[None], targets[keep]])
    C = model.travel_time_lb(Lk, vps[None, :, 3] - vps[:, None, 3], vps[None, :, 4] - vps[:, None, 4])
    order, solver = solve_open_atsp(C, cfg.solver, cfg.held_karp_max_tasks, cfg.ortools_time_limit_s)
    seq = np.concatenate([[0], order])
    costs = [float(C[a, b]) for a, b in zip(seq[:-1], seq[1:])]
    lengths = [float(Lk[a, b]) for a, b in zip(seq[:-1], seq[1:])]
    # legs until l_exec is covered
    legs: list[Leg] = []
    covered = 0.0
    for a, b in zip(seq[:-1], seq[1:]):
        if covered >= cfg.l_exec:
            break
        ga, gb = int(nodes[a]), int(nodes[b])
        tgt = targets[gb - 1]
        if los[ga, gb]:
            body = np.stack([node_xy[ga], tgt[:2]])
        else:
            if ga in row_of:
                cells = _grid_path(pred[row_of[ga]], int(node_ids[ga]), int(node_ids[gb]), graph)
            else:
                cells = _grid_path(pred[row_of[gb]], int(node_ids[gb]), int(node_ids[ga]), graph)[::-1]
            body = shortcut_path(np.concatenate([node_xy[ga][None], esdf.cell_centers(cells), tgt[None, :2]]), esdf)
        pts = np.concatenate([start[None, :2], body]) if ga == 0 and hop > 0 else body
        legs.append(Leg(pts, tgt, int(task_ids[gb - 1])))
        covered += polyline_length(pts)
    return RobotTour([int(task_ids[keep[o - 1]]) for o in order], costs, lengths, dropped, legs, solver)


def trajectory_backend(cfg: PathConfig, esdf: Esdf, bspline: BsplineConfig | None = None) -> TrajectoryBackend:
    """The backend `cfg.trajectory_backend` names, bound to what it reads (the B-spline: the ESDF and its config)."""
    if cfg.trajectory_backend == "polyline":
        return polyline_backend
    if cfg.trajectory_backend == "bspline":
        return partial(bspline_backend, esdf=esdf, bspline_cfg=bspline or BsplineConfig())
    raise ConfigError(f"paths.trajectory_backend {cfg.trajectory_backend!r} is not available; choose one of {TRAJECTORY_BACKENDS}")


def plan_paths(esdf: Esdf, robot_states: np.ndarray, tasks: pa.Table, assignment: pa.Table, cfg: PathConfig,
               robot_cfg: RobotConfig, start_time_s=0.0, bspline: BsplineConfig | None = None) -> PathPlan:
    """Tours, executed trajectories and next views of every robot (viewpoints (R, 5); clocks start_time_s, scalar or (R,)).

    The trajectory backend is `cfg.trajectory_backend`; `bspline` is its config when that is 'bspline' (defaults if None).
    """
    t_start = time.perf_counter()
    backend = trajectory_backend(cfg, esdf, bspline)
    robot_states = np.asarray(robot_states, float)
    if robot_states.size == 0:
        raise InputError("plan_paths needs at least one robot; got zero robot states")
    robot_states = robot_states.reshape(-1, 5)
    n_robots = len(robot_states)
    clocks = np.broadcast_to(np.asarray(start_time_s, float), (n_robots,))
    model = RobotModel.from_config(robot_cfg)
    graph = build_grid_graph(esdf)
    graph_s = time.perf_counter() - t_start

    task_index = {int(t): i for i, t in enumerate(tasks["task_id"].to_numpy())} if tasks.num_rows else {}
    targets_all = (np.stack([tasks[c].to_numpy() for c in ("x", "y", "z", "yaw", "pitch")], axis=1)
                   if tasks.num_rows else np.zeros((0, 5)))
    a_task = assignment["task_id"].to_numpy() if assignment.num_rows else np.zeros(0, np.int64)
    a_robot = assignment["robot"].to_numpy() if assignment.num_rows else np.zeros(0, np.int32)
    unknown_ids = sorted(set(a_task.tolist()) - set(task_index))
    if unknown_ids:
        raise InputError(f"the assignment names tasks {unknown_ids[:5]} that are not in the tasks table")
    bad_robots = sorted(set(a_robot[(a_robot < 0) | (a_robot >= n_robots)].tolist()))
    if bad_robots:
        raise InputError(f"the assignment names robots {bad_robots} but there are {n_robots} robot states")

    tour_cols = {k: [] for k in ("robot", "order", "task_id", "cost_s", "length_m", "status", "reached")}
    traj_cols = {k: [] for k in ("robot", "t_s", "x", "y", "z", "yaw", "pitch")}
    view_cols = {k: [] for k in ("robot", "order", "time_ns", "x", "y", "z", "yaw", "pitch")}
    new_states = robot_states.copy()
    lengths = np.zeros(n_robots)
    durations = np.zeros(n_robots)
    t_sr: list[float] = []
    solvers: list[str] = []
    reached: list[int] = []
    for r in range(n_robots):
        t0 = time.perf_counter()
        ids = a_task[a_robot == r]
        targets = targets_all[[task_index[int(t)] for t in ids]] if len(ids) else np.zeros((0, 5))
        tour = plan_robot_tour(robot_states[r], ids, targets, esdf, graph, model, cfg)
        traj = backend(robot_states[r], tour.legs, model, cfg) if tour.legs else None
        t_sr.append(time.perf_counter() - t0)
        solvers.append(tour.solver)
        reached_r = set(traj.tasks_reached) if traj is not None else set()
        reached.extend(traj.tasks_reached if traj is not None else [])
        for o, (tid, c, le) in enumerate(zip(tour.order, tour.cost_s, tour.length_m)):
            for k, v in zip(tour_cols, (r, o, tid, c, le, "planned", tid in reached_r)):
                tour_cols[k].append(v)
        for tid in tour.dropped:
            for k, v in zip(tour_cols, (r, -1, tid, float("nan"), float("nan"), "unreachable", False)):
                tour_cols[k].append(v)
        if traj is None:
            continue
        for t, s in zip(traj.t_s, traj.states):
            for k, v in zip(traj_cols, (r, t, *s)):
                traj_cols[k].append(float(v) if k != "robot" else v)
        for o, (t, s) in enumerate(zip(traj.t_s[traj.is_view], traj.states[traj.is_view])):
            for k, v in zip(view_cols, (r, o, int(round((clocks[r] + t) * 1e9)), *s)):
                view_cols[k].append(v)
        new_states[r] = traj.states[-1]
        lengths[r] = traj.length_m
        durations[r] = traj.t_s[-1]
    tours = make_table("tours", tour_cols) if tour_cols["robot"] else empty_table("tours")
    trajectories = make_table("trajectories", traj_cols) if traj_cols["robot"] else empty_table("trajectories")
    next_views = make_table("viewpoints", view_cols) if view_cols["robot"] else empty_table("viewpoints")
    timings = {"T_sr": t_sr, "graph_s": graph_s, "solvers": solvers, "total_s": time.perf_counter() - t_start}
    return PathPlan(tours, trajectories, next_views, new_states, lengths, durations, timings, reached)
