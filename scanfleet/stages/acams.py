"""ACAMS, re-implemented: Guo et al. 2022, *Asynchronous Collaborative Autoscanning with Mode Switching for
Multi-Robot Scene Reconstruction* (ACM TOG 41(6)). No public code exists; this follows the paper's method
description at the level of detail our loop has.

Taken from the paper:

- two kinds of scanning tasks with a scanning mode each: exploration tasks (frontier viewpoints, done by robots
  in explorer mode) and reconstruction tasks (viewpoints on incomplete objects, done by robots in reconstructor
  mode); a robot's tour holds tasks of its own mode only, and robots switch mode between assignments;
- the task assignment as a modified multi-depot multiple TSP (MDMTSP): the robots are the depots, each robot's
  tour is an open path from where it stands, and the objective is the summed tour time plus a makespan term,
  J = sum_r C_r + w max_r C_r (`acams.makespan_weight`), with the mode constraint above;
- its approximate iterative solver: tasks are inserted one at a time where the marginal increase of J is the
  smallest (over every robot of the task's mode and every position of its tour), and the robot's tour is
  re-solved as a TSP after each insertion, so that the next insertion sees the recomputed tour costs
  (`insertion_assignment`); around it, the mode switching: starting from each robot in the mode of its
  nearest task, each round tries switching every robot's mode, solves the assignment again for each, and keeps
  the best switch that lowers J, until none does or `acams.mode_rounds` rounds ran (`solve_mdmtsp`). This
  repeated TSP work is what the paper (Section II) names as ACAMS's cost; it shows in T_colla.

Our simplifications:

- incompleteness: ACAMS scores segmented objects by point cloud completion (a learned network and a shape
  database we do not have). Here an object's incompleteness score is the share of its surface points that lie
  within `acams.incomplete_radius` of a 3D frontier cell (a known-free cell next to unknown space: the open
  boundary of what was seen of it), and objects (instances other than walls, floor and ceiling) scoring at least `acams.min_incompleteness` get reconstruction
  tasks. Their viewpoints come from the same POI and viewpoint machinery as the paper's Algorithm 1
  (`scanfleet.stages.recon_tasks.reconstruction_tasks`, its candidate rings, visibility and gain), with the
  per-point weight sigma_k = 1 for incomplete points and 0 otherwise instead of the 3DGS uncertainty, so the
  POIs sit on the open boundaries of incomplete objects. The objects and their surface points are the
  segmentation's (its S: the 3DGS map's occupied voxels when 3DGS runs, the TSDF's surface otherwise), so ACAMS
  needs no 3DGS map;
- the modes are scanning roles only: both modes use the same robot model and camera (ACAMS gives explorers a
  higher speed and a longer range than reconstructors; the simulator has one robot model for all robots);
- synchronous: every robot replans every iteration after L_exec metres, like V1-V6 (ACAMS's task flow replans
  asynchronously when one robot finishes its tasks); a robot's mode is decided afresh at each assignment from
  where it stands, so the mode switch itself costs nothing;
- travel costs between tasks are t_lb over the ESDF's traversable map (`baselines.travel_cost_matrix`); tasks no
  robot of their mode can reach stay unassigned this iteration.
"""

from __future__ import annotations

import logging
from dataclasses import replace
from typing import NamedTuple

import numpy as np
import pyarrow as pa
from scipy.spatial import cKDTree

from scanfleet.config import AcamsConfig, PathConfig, ReconTaskConfig, RobotConfig, SensorConfig
from scanfleet.schema import MODES
from scanfleet.stages.baselines import BaselineAssignment, assignment_table, robot_task_costs
from scanfleet.stages.esdf import Esdf
from scanfleet.stages.frontiers import frontier_flags
from scanfleet.stages.occupancy import OccupancyGrid
from scanfleet.stages.paths import path_cost, solve_open_atsp
from scanfleet.stages.recon_tasks import ReconTaskOutput, reconstruction_tasks
from scanfleet.stages.vocabulary import STRUCTURE_LABELS

log = logging.getLogger(__name__)

EXPLORATION, RECONSTRUCTION = "exploration", "reconstruction"
KINDS = (EXPLORATION, RECONSTRUCTION)


# ---------------------------------------------------------------------------------------------
# Reconstruction tasks from incomplete objects
# ---------------------------------------------------------------------------------------------

def incomplete_points(S: np.ndarray, grid: OccupancyGrid, radius: float) -> np.ndarray:
    """(M,) bool: which surface points S (M, 3) m lie within radius of a 3D frontier cell (known free, unknown neighbour)."""
    S = np.asarray(S, float).reshape(-1, 3)
    shape = np.array(grid.shape)
    frontier = np.argwhere(frontier_flags(grid, np.zeros(3, np.int64), shape - 1, 6))
    if not len(S) or not len(frontier):
        return np.zeros(len(S), bool)
    distance, _ = cKDTree(grid.cell_centers(frontier)).query(S, distance_upper_bound=radius)
    return np.isfinite(distance)


def incompleteness_scores(point_instance: np.ndarray, incomplete: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Instance ids (K,) (those of point_instance >= 0) and each one's share of incomplete points (K,) in [0, 1]."""
    point_instance = np.asarray(point_instance, np.int64).reshape(-1)
    member = point_instance >= 0
    ids, inverse = np.unique(point_instance[member], return_inverse=True)
    if not len(ids):
        return ids, np.zeros(0)
    counts = np.bincount(inverse, minlength=len(ids))
    open_counts = np.bincount(inverse, weights=np.asarray(incomplete, float)[member], minlength=len(ids))
    return ids, open_counts / counts


def incompleteness_tasks(S: np.ndarray, point_instance: np.ndarray, instances: pa.Table | None, grid: OccupancyGrid,
                         esdf: Esdf, cfg: AcamsConfig, recon_cfg: ReconTaskConfig, robot_cfg: RobotConfig,
                         sensor: SensorConfig) -> ReconTaskOutput:
    """ACAMS reconstruction tasks: POIs on the incomplete points of the incomplete objects (see the module docs).

    S (M, 3) m are the surface points, point_instance (M,) their instance ids (-1: none); instances (instance_id,
    label), optional, names the structure instances (walls, floor, ceiling), which are no objects and get no task.
    Returns the tasks (kind 'reconstruction', ids recon_tasks.task_id_base + k), the POIs and timings, as
    `reconstruction_tasks`.
    """
    S = np.asarray(S, float).reshape(-1, 3)
    point_instance = np.asarray(point_instance, np.int64).reshape(-1).copy()
    if instances is not None and instances.num_rows and {"instance_id", "label"} <= set(instances.column_names):
        labels = np.asarray(instances["label"].to_pylist(), dtype=object)
        structure = np.asarray(instances["instance_id"].to_numpy(zero_copy_only=False), np.int64)[np.isin(labels, STRUCTURE_LABELS)]
        point_instance[np.isin(point_instance, structure)] = -1
    incomplete = incomplete_points(S, grid, cfg.incomplete_radius)
    ids, score = incompleteness_scores(point_instance, incomplete)
    # the instance filter of Algorithm 1 keeps c_min <= objectness <= c_max: objectness 1 - score keeps score >= min
    instances = pa.table({"instance_id": pa.array(ids, pa.int64()), "objectness": pa.array(1.0 - score, pa.float64())})
    rc = replace(recon_cfg, c_min=0.0, c_max=1.0 - cfg.min_incompleteness, min_uncertainty=0.0)
    out = reconstruction_tasks(S, incomplete.astype(np.float64), instances, point_instance, grid, esdf, rc, robot_cfg, sensor)
    out.timings.update({"n_incomplete_points": float(incomplete.sum()),
                        "n_incomplete_instances": float((score >= max(cfg.min_incompleteness, 1e-12)).sum())})
    return out


# ---------------------------------------------------------------------------------------------
# The modified MDMTSP and its approximate iterative solver
# ---------------------------------------------------------------------------------------------

class MdmtspSolution(NamedTuple):
    """robot_of_task (N,) (-1: unassigned), tours (per robot, task indices in order), tour_cost_s (R,), modes (R,),
    objective J (with the penalty of unassigned tasks), and how many TSPs and assignments were solved."""

    robot_of_task: np.ndarray
    tours: list[list[int]]
    tour_cost_s: np.ndarray
    modes: list[str]
    objective: float
    n_tsp_solves: int
    n_assignments: int


def insertion_assignment(C: np.ndarray, allowed: np.ndarray, cfg: AcamsConfig) -> tuple[list[list[int]], np.ndarray, int]:
    """Cheapest-insertion MDMTSP: tours (task indices per robot), tour costs (R,) s, TSPs solved.

    C (R + N, R + N) s: node r < R is robot r (a depot; its tour is an open path from it), node R + i task i.
    allowed (R, N) bool: which robot may take which task (its mode, and a finite cost). Repeatedly the
    unassigned task, robot and tour position with the smallest increase of J = sum_r C_r + w max_r C_r is
    inserted; then that robot's tour is re-solved as an open ATSP (`acams.resolve_tours`; kept when no
    better than the insertion order) and its cost recomputed. Tasks no robot is allowed stay out.
    """
    R, N = allowed.shape
    tours: list[list[int]] = [[] for _ in range(R)]
    costs = np.zeros(R)
    left = allowed.any(axis=0)
    w = cfg.makespan_weight
    solves = 0
    while left.any():
        c_max = costs.max()
        best = (np.inf, -1, -1, -1, 0.0)
        for r in range(R):
            cand = np.flatnonzero(left & allowed[r])
            if not len(cand):
                continue
            seq = np.array([r] + [R + t for t in tours[r]])
            nodes = R + cand
            add = C[seq[:, None], nodes[None, :]]  # (K, n): after seq[k] ...
            if len(seq) > 1:  # ... and before seq[k + 1], except at the end
                nxt = seq[1:]
                add[:-1] += C[nodes[None, :], nxt[:, None]] - C[seq[:-1], nxt][:, None]
            k = np.argmin(add, axis=0)
            delta = add[k, np.arange(len(cand))]
            others = np.delete(costs, r).max() if R > 1 else 0.0
            increase = delta + w * (np.maximum(others, costs[r] + delta) - c_max)
            i = int(np.argmin(increase))
            if increase[i] < best[0] - 1e-12:
                best = (float(increase[i]), r, int(cand[i]), int(k[i]), float(delta[i]))
        _, r, t, k, delta = best
        if r < 0:
            break
        tours[r].insert(k, t)
        left[t] = False
        costs[r] += delta
        if cfg.resolve_tours and len(tours[r]) >= 3:  # up to two tasks the insertion tried every order
            nodes = np.array([r] + [R + t for t in tours[r]])
            sub = C[np.ix_(nodes, nodes)]
            order, _ = solve_open_atsp(sub, "auto", cfg.held_karp_max_tasks, 0.0)
            solves += 1
            cost = path_cost(sub, order)
            if cost < costs[r] - 1e-9:
                tours[r] = [tours[r][o - 1] for o in order]
                costs[r] = cost
    return tours, costs, solves


def initial_modes(C: np.ndarray, kinds: np.ndarray, n_robots: int) -> list[str]:
    """Each robot in the mode of its nearest reachable task (exploration when it reaches none); when there are at
    least as many robots as kinds of reachable task, every such kind gets a robot (the nearest one that can be spared)."""
    R = n_robots
    kinds = np.asarray(kinds, dtype=object)
    cost = C[:R, R:]
    modes = [EXPLORATION] * R
    for r in range(R):
        finite = np.isfinite(cost[r])
        if finite.any():
            modes[r] = str(kinds[np.flatnonzero(finite)[np.argmin(cost[r, finite])]])
    present = [k for k in KINDS if np.isfinite(cost[:, kinds == k]).any()]
    if len(present) <= R:
        for kind in present:
            if kind in modes:
                continue
            nearest = np.min(np.where(kinds[None, :] == kind, cost, np.inf), axis=1)
            spare = [r for r in range(R) if modes.count(modes[r]) > 1]
            if spare:
                modes[min(spare, key=lambda r: (nearest[r], r))] = kind
    return modes


def _objective(costs: np.ndarray, n_unassigned: int, penalty: float, cfg: AcamsConfig) -> float:
    return float(costs.sum() + cfg.makespan_weight * (costs.max() if len(costs) else 0.0) + penalty * n_unassigned)


def solve_mdmtsp(C: np.ndarray, kinds: np.ndarray, cfg: AcamsConfig) -> MdmtspSolution:
    """Modes and tours of R robots over N tasks of the given kinds (N,) under costs C (R + N, R + N) s.

    The mode-switching search of the module docs around `insertion_assignment`. A task that some robot could
    reach but none of its mode does counts in J with a penalty of twice the largest finite cost (x (1 + w)), so that a
    switch leaving a kind of task without robots is not mistaken for a cheaper plan.
    """
    kinds = np.asarray(kinds, dtype=object).reshape(-1)
    N = len(kinds)
    R = len(C) - N
    reach = np.isfinite(C[:R, R:])
    finite = C[np.isfinite(C)]
    penalty = 2.0 * (1.0 + cfg.makespan_weight) * (float(finite.max()) if len(finite) else 1.0) + 1.0
    solved: dict[tuple[str, ...], tuple[float, list[list[int]], np.ndarray]] = {}
    solves = 0

    def evaluate(modes: tuple[str, ...]) -> float:
        nonlocal solves
        if modes not in solved:
            allowed = reach & (np.asarray(modes, dtype=object)[:, None] == kinds[None, :])
            tours, costs, n = insertion_assignment(C, allowed, cfg)
            solves += n
            n_out = int(reach.any(axis=0).sum() - sum(len(t) for t in tours))
            solved[modes] = (_objective(costs, n_out, penalty, cfg), tours, costs)
        return solved[modes][0]

    current = tuple(initial_modes(C, kinds, R))
    best = evaluate(current)
    for _ in range(cfg.mode_rounds):
        options = []
        for r in range(R):
            for kind in KINDS:
                if kind != current[r]:
                    options.append(current[:r] + (kind,) + current[r + 1:])
        scored = [(evaluate(m), m) for m in options]
        if not scored:
            break
        value, modes = min(scored, key=lambda s: s[0])
        if value >= best - 1e-9:
            break
        best, current = value, modes
    _, tours, costs = solved[current]
    robot_of_task = np.full(N, -1, np.int64)
    for r, tour in enumerate(tours):
        robot_of_task[tour] = r
    return MdmtspSolution(robot_of_task, tours, costs, list(current), best, solves, len(solved))


def modes_table(modes: list[str], tours: list[list[int]], kinds: np.ndarray) -> pa.Table:
    """The `modes` table of an ACAMS solution: each robot's mode and the tasks of each kind in its tour."""
    kinds = np.asarray(kinds, dtype=object)
    n_exp = np.array([int(np.sum(kinds[t] == EXPLORATION)) if t else 0 for t in tours], np.int32)
    n_rec = np.array([int(np.sum(kinds[t] == RECONSTRUCTION)) if t else 0 for t in tours], np.int32)
    score = n_exp - n_rec
    order = np.lexsort((np.arange(len(modes)), -score))
    rank = np.empty(len(modes), np.int32)
    rank[order] = np.arange(len(modes))
    return pa.Table.from_arrays([pa.array(np.arange(len(modes), dtype=np.int32)), pa.array(list(modes), pa.string()),
                                 pa.array(n_exp), pa.array(n_rec), pa.array(score.astype(np.int32)), pa.array(rank)],
                                schema=MODES)


def acams_assignment(tasks: pa.Table, robot_states: np.ndarray, esdf: Esdf, cfg: AcamsConfig, paths_cfg: PathConfig,
                     robot_cfg: RobotConfig) -> BaselineAssignment:
    """ACAMS's assignment of the tasks (kind, x, y, z, yaw, pitch) to robots at robot_states (R, 5): tables and timings."""
    import time

    states = np.asarray(robot_states, float).reshape(-1, 5)
    R = len(states)
    if tasks.num_rows == 0:
        return BaselineAssignment(assignment_table(np.zeros(0), np.zeros(0)), modes_table([EXPLORATION] * R, [[] for _ in range(R)], np.zeros(0)),
                                  {"n_tsp_solves": 0.0})
    t0 = time.perf_counter()
    C = robot_task_costs(esdf, states, tasks, paths_cfg, robot_cfg).time_s
    t1 = time.perf_counter()
    kinds = np.asarray(tasks["kind"].to_pylist(), dtype=object)
    solution = solve_mdmtsp(C, kinds, cfg)
    t2 = time.perf_counter()
    log.debug("ACAMS: %d tasks, modes %s, J %.1f s, %d TSPs over %d assignments in %.0f ms", tasks.num_rows,
              solution.modes, solution.objective, solution.n_tsp_solves, solution.n_assignments, 1e3 * (t2 - t0))
    return BaselineAssignment(assignment_table(tasks["task_id"].to_numpy(), solution.robot_of_task),
                              modes_table(solution.modes, solution.tours, kinds),
                              {"costs_s": t1 - t0, "solve_s": t2 - t1, "objective_s": solution.objective,
                               "n_tsp_solves": float(solution.n_tsp_solves), "n_assignments": float(solution.n_assignments),
                               "n_unassigned": float((solution.robot_of_task < 0).sum())})
