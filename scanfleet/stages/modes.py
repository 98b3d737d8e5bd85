"""Mode assignment: which robots explore and which reconstruct, from the global and local task distributions.

Global share: with N_exp exploration and N_rec reconstruction tasks and R robots, the number of
exploring robots is n_exp = floor(R * N_exp / (N_exp + N_rec) + 0.5) (round half up, so an even split
of one robot explores). Edge cases: no reconstruction task (or no task at all) -> every robot explores;
no exploration task -> every robot reconstructs; one robot -> it explores when N_exp >= N_rec. With
`min_robots_per_mode` = 1, when both kinds exist and R >= 2, n_exp is clipped to [1, R - 1].

Local ranking: each robot counts the exploration and reconstruction tasks within d_local (xy
distance) of it, N_exp_local and N_rec_local, and scores N_exp_local - N_rec_local. Robots are ranked by
decreasing score (ties: more local exploration tasks, then the nearer exploration task, then the lower
robot index); the first n_exp explore, the rest reconstruct. The table keeps the counts, score and rank
that led to each decision.

Reachability (optional, `exploration_reachable` / `reconstruction_reachable`, (N, R) bool as for the
clustering): a robot's local counts then include only the tasks it can reach, and the global shares only
tasks some robot can reach (a robot boxed into its own part of the known map should not be sent to
reconstruct objects only others can get to). A robot that reaches tasks of one kind only takes that mode
(a reconstruction-mode robot with no reachable reconstruction task would stand still); the robots that
reach both kinds fill the rest of the global split by rank. A robot that reaches no task at all is left
out of the split and ranked last, in exploration mode (it has nothing to do until the map around it opens up).
"""

from __future__ import annotations

import logging
import time
from typing import NamedTuple

import numpy as np
import pyarrow as pa

from scanfleet.schema import MODES

from scanfleet.errors import InputError
from scanfleet.config import ModeConfig

log = logging.getLogger(__name__)

EXPLORATION, RECONSTRUCTION = "exploration", "reconstruction"




class ModeOutput(NamedTuple):
    """The modes table (schema `MODES`) and timings (seconds, counts)."""

    modes: pa.Table
    timings: dict[str, float]


def exploring_robot_count(n_exp: int, n_rec: int, n_robots: int, min_per_mode: int = 0) -> int:
    """Number of robots in exploration mode from the global task counts (see the module docs for rounding and edge cases)."""
    if n_robots <= 0:
        return 0
    if n_rec <= 0:
        return n_robots
    if n_exp <= 0:
        return 0
    count = int(np.floor(n_robots * n_exp / (n_exp + n_rec) + 0.5))
    if min_per_mode and n_robots >= 2:
        count = min(max(count, 1), n_robots - 1)
    return count


def _xy(table: pa.Table | None) -> np.ndarray:
    if table is None or table.num_rows == 0:
        return np.zeros((0, 2))
    return np.stack([table["x"].to_numpy(), table["y"].to_numpy()], axis=1).astype(float)


def assign_modes(exploration_tasks: pa.Table | None, reconstruction_tasks: pa.Table | None, robot_states: np.ndarray,
                 cfg: ModeConfig, exploration_reachable: np.ndarray | None = None,
                 reconstruction_reachable: np.ndarray | None = None) -> ModeOutput:
    """Modes of robots at robot_states (R, 5) from exploration and reconstruction task tables (x, y in m); (modes, timings).

    The optional reachability masks (N_exp, R) and (N_rec, R) restrict the counts to reachable tasks.
    """
    t0 = time.perf_counter()
    states = np.asarray(robot_states, float)
    if states.size == 0:
        raise InputError("assign_modes needs at least one robot; got zero robot states")
    states = states.reshape(-1, states.shape[-1])
    n_robots = len(states)
    exp_xy, rec_xy = _xy(exploration_tasks), _xy(reconstruction_tasks)
    d_exp = np.linalg.norm(states[:, None, :2] - exp_xy[None], axis=2) if len(exp_xy) else np.zeros((n_robots, 0))
    d_rec = np.linalg.norm(states[:, None, :2] - rec_xy[None], axis=2) if len(rec_xy) else np.zeros((n_robots, 0))
    near_exp, near_rec = d_exp <= cfg.d_local, d_rec <= cfg.d_local
    n_exp, n_rec = len(exp_xy), len(rec_xy)
    if exploration_reachable is not None and n_exp:
        mask = np.asarray(exploration_reachable, bool).reshape(n_exp, n_robots).T
        near_exp &= mask
        d_exp = np.where(mask, d_exp, np.inf)
        n_exp = int(mask.any(axis=0).sum())
    if reconstruction_reachable is not None and n_rec:
        mask = np.asarray(reconstruction_reachable, bool).reshape(n_rec, n_robots).T
        near_rec &= mask
        n_rec = int(mask.any(axis=0).sum())
    n_exp_local = near_exp.sum(axis=1)
    n_rec_local = near_rec.sum(axis=1)
    score = n_exp_local - n_rec_local
    nearest_exp = d_exp.min(axis=1) if d_exp.shape[1] else np.full(n_robots, np.inf)

    def reaches(mask, n):  # (R,) bool: the robot reaches at least one task of that kind
        if mask is None or not n:
            return np.full(n_robots, n > 0)
        return np.asarray(mask, bool).reshape(n, n_robots).any(axis=0)

    reach_exp, reach_rec = reaches(exploration_reachable, len(exp_xy)), reaches(reconstruction_reachable, len(rec_xy))
    active = reach_exp | reach_rec
    if not active.any():
        active = np.ones(n_robots, bool)
        reach_exp, reach_rec = np.full(n_robots, len(exp_xy) > 0), np.full(n_robots, len(rec_xy) > 0)
    # lexsort: the last key is the primary one
    rank_order = np.lexsort((np.arange(n_robots), nearest_exp, -n_exp_local, -score, ~active))
    rank = np.empty(n_robots, np.int64)
    rank[rank_order] = np.arange(n_robots)
    n_explore = exploring_robot_count(n_exp, n_rec, int(active.sum()), cfg.min_robots_per_mode)
    # a robot reaching tasks of one kind only takes that mode; the others fill the rest of the split by rank
    forced_exp = active & reach_exp & ~reach_rec
    flexible = active & reach_exp & reach_rec
    n_free_explore = int(np.clip(n_explore - forced_exp.sum(), 0, flexible.sum()))
    flexible_rank = np.empty(n_robots, np.int64)
    flexible_rank[rank_order] = np.cumsum(flexible[rank_order]) - 1
    explore = ~(reach_rec & active) | forced_exp | (flexible & (flexible_rank < n_free_explore))
    modes = np.where(explore, EXPLORATION, RECONSTRUCTION)
    n_explore = int(explore.sum())
    table = pa.Table.from_arrays([
        pa.array(np.arange(n_robots, dtype=np.int32)), pa.array(modes.tolist(), pa.string()),
        pa.array(n_exp_local.astype(np.int32)), pa.array(n_rec_local.astype(np.int32)),
        pa.array(score.astype(np.int32)), pa.array(rank.astype(np.int32))], schema=MODES)
    log.debug("modes: %d exploration tasks, %d reconstruction tasks -> %d of %d robots explore (%s)", n_exp, n_rec,
              n_explore, n_robots, modes.tolist())
    return ModeOutput(table, {"modes_s": time.perf_counter() - t0, "n_exploring": float(n_explore),
                              "n_idle": float((~active).sum())})


def split_tasks(tasks: pa.Table) -> tuple[pa.Table, pa.Table]:
    """(exploration, reconstruction) rows of a tasks table, by its kind column."""
    kind = np.asarray(tasks["kind"].to_pylist(), dtype=object) if tasks.num_rows else np.zeros(0, object)
    exp = np.flatnonzero(kind == EXPLORATION)
    rec = np.flatnonzero(kind == RECONSTRUCTION)
    return tasks.take(pa.array(exp, pa.int64())), tasks.take(pa.array(rec, pa.int64()))
