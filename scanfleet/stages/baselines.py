"""What the two re-implemented baseline planners share (the run's cluster stage dispatches to either by cluster.method).

The paper compares its method with two multi-robot reconstruction planners that have no public code; both
are re-implemented here from their papers (see the module docs of each for what is taken from the paper and
what is our simplification):

- ACAMS (Guo et al. 2022, `scanfleet.stages.acams`): exploration tasks from frontiers and reconstruction tasks
  from incomplete objects, explorer / reconstructor modes, and the task assignment as a modified multi-depot
  multiple TSP solved approximately by iterative insertion that recomputes the tours' TSP costs as it assigns;
- MS3DSR (Hardouin et al. 2023, `scanfleet.stages.ms3dsr`): viewpoints generated from surface elements at the
  frontier of the reconstructed surface, allocated by a multi-agent next-best-view routing (TSP-greedy).

Both run in the same loop as V1-V6: their tasks go into the `tasks` table of generate_tasks, their assignment
into the `assignment` table of cluster (T_colla), and `scanfleet.stages.paths.plan_paths` orders each robot's
tasks and times its trajectory (T_sr) as for every variant. Both need the travel times between robots and tasks,
which `travel_cost_matrix` computes on the ESDF's traversable map.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import pyarrow as pa
from scipy.sparse import csgraph

from scanfleet.config import PathConfig, RobotConfig
from scanfleet.schema import empty_table, make_table
from scanfleet.stages.esdf import Esdf, nearest_traversable, segments_on
from scanfleet.stages.paths import GridGraph, build_grid_graph
from scanfleet.stages.robots import RobotModel

ASSIGNMENTS = ("acams", "ms3dsr")
"""The baselines' assignment methods (values of cluster.method)."""


class TravelCosts(NamedTuple):
    """Travel between M viewpoints: t_lb times (M, M) s and path lengths (M, M) m; inf where no path joins them."""

    time_s: np.ndarray
    length_m: np.ndarray


def travel_cost_matrix(esdf: Esdf, viewpoints: np.ndarray, paths_cfg: PathConfig, robot_cfg: RobotConfig,
                       graph: GridGraph | None = None) -> TravelCosts:
    """Pairwise travel between viewpoints (M, 5): the straight segment where it stays traversable, else the
    shortest 8-connected grid path (Dijkstra from each viewpoint's cell), timed by the robot model's t_lb.

    A viewpoint off the traversable map is snapped to the nearest traversable cell within paths.snap_radius
    (the hop counts in its lengths); one with no such cell is unreachable from every other (inf).
    """
    vp = np.asarray(viewpoints, float).reshape(-1, 5)
    m = len(vp)
    length = np.full((m, m), np.inf)
    if m == 0:
        return TravelCosts(length.copy(), length)
    graph = graph if graph is not None else build_grid_graph(esdf)
    cells = nearest_traversable(esdf, vp[:, :2], paths_cfg.snap_radius)
    ok = cells[:, 0] >= 0
    node = np.full(m, -1, np.int64)
    node[ok] = graph.node_of[cells[ok, 0], cells[ok, 1]]
    ok &= node >= 0
    idx = np.flatnonzero(ok)
    if len(idx):
        on_map = esdf.lookup(esdf.traversable, vp[idx, :2], outside=False)
        xy = np.where(on_map[:, None], vp[idx, :2], esdf.cell_centers(cells[idx]))
        hop = np.linalg.norm(xy - vp[idx, :2], axis=1)
        sources, row = np.unique(node[idx], return_inverse=True)
        dist = csgraph.dijkstra(graph.matrix, directed=False, indices=sources)
        sub = dist[row][:, node[idx]]
        ii, jj = np.triu_indices(len(idx), 1)
        straight = segments_on(esdf.traversable, esdf.origin, esdf.resolution, xy[ii], xy[jj])
        euclid = np.linalg.norm(xy[ii] - xy[jj], axis=1)
        sub[ii[straight], jj[straight]] = np.minimum(sub[ii[straight], jj[straight]], euclid[straight])
        sub = np.minimum(sub, sub.T)  # the grid graph is undirected; the straight segments were set above the diagonal
        sub = sub + hop[:, None] + hop[None, :]
        np.fill_diagonal(sub, 0.0)
        length[np.ix_(idx, idx)] = sub
    model = RobotModel.from_config(robot_cfg)
    time_s = model.travel_time_lb(np.where(np.isfinite(length), length, 0.0), vp[None, :, 3] - vp[:, None, 3],
                                  vp[None, :, 4] - vp[:, None, 4])
    time_s = np.where(np.isfinite(length), time_s, np.inf)
    return TravelCosts(time_s, length)


def robot_task_costs(esdf: Esdf, robot_states: np.ndarray, tasks: pa.Table, paths_cfg: PathConfig,
                     robot_cfg: RobotConfig) -> TravelCosts:
    """travel_cost_matrix over the R robots then the N tasks of a tasks table: node r < R is robot r, R + i task i."""
    states = np.asarray(robot_states, float).reshape(-1, 5)
    targets = (np.stack([tasks[c].to_numpy() for c in ("x", "y", "z", "yaw", "pitch")], axis=1)
               if tasks.num_rows else np.zeros((0, 5)))
    return travel_cost_matrix(esdf, np.concatenate([states, targets]), paths_cfg, robot_cfg)


def assignment_table(task_ids: np.ndarray, robot_of_task: np.ndarray) -> pa.Table:
    """The `assignment` table of the tasks given a robot (robot_of_task >= 0); a robot's tasks form its one cluster."""
    robot_of_task = np.asarray(robot_of_task, np.int64)
    done = robot_of_task >= 0
    if not done.any():
        return empty_table("assignment")
    return make_table("assignment", {"task_id": np.asarray(task_ids, np.int64)[done],
                                     "robot": robot_of_task[done].astype(np.int32),
                                     "cluster": robot_of_task[done].astype(np.int32)})


class BaselineAssignment(NamedTuple):
    """The assignment table, the modes table (ACAMS; None for MS3DSR) and timings (seconds, counts)."""

    assignment: pa.Table
    modes: pa.Table | None
    timings: dict[str, float]
