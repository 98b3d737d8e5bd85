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

Exploration first (`ModeConfig.share` = 'exploration_first', not the paper's): the global share is replaced by "every
robot that reaches an exploration task explores"; the robots that reach only reconstruction tasks reconstruct, so
reconstruction takes the views left once a robot's part of the map has no frontier.

Parts of the free space (`ModeConfig.split` = 'component', the default): robots that reach different task sets
(early on, unknown space often parts them) are split part by part, each part's robots by the tasks they reach,
so that reconstruction robots stand where reconstruction tasks are; 'global' takes one split over the whole fleet.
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

    The optional reachability masks (N_exp, R) and (N_rec, R) restrict the counts to reachable tasks; with
    cfg.split 'component' the robots that reach the same tasks (one part of the free space) are split among
    themselves, by the tasks they reach (ranks are then within the part).
    """
    t0 = time.perf_counter()
    states = np.asarray(robot_states, float)
    if states.size == 0:
        raise InputError("assign_modes needs at least one robot; got zero robot states")
    states = states.reshape(-1, states.shape[-1])
    n_robots = len(states)
    groups = _robot_groups(exploration_reachable, reconstruction_reachable, _rows(exploration_tasks),
                           _rows(reconstruction_tasks), n_robots) if cfg.split == "component" else []
    if len(groups) > 1:
        parts = []
        for robots in groups:
            exp_sel = _reached_by(exploration_reachable, _rows(exploration_tasks), n_robots, robots)
            rec_sel = _reached_by(reconstruction_reachable, _rows(reconstruction_tasks), n_robots, robots)
            if not exp_sel.any() and not rec_sel.any():
                parts.append((robots, None))  # reaches no task: explores, idle, ranked last
                continue
            part = assign_modes(_take(exploration_tasks, exp_sel), _take(reconstruction_tasks, rec_sel), states[robots],
                                cfg, _sub(exploration_reachable, exp_sel, robots, n_robots),
                                _sub(reconstruction_reachable, rec_sel, robots, n_robots))
            parts.append((robots, part))
        return _merge_parts(parts, n_robots, time.perf_counter() - t0)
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
    if cfg.share == "exploration_first":  # every robot that reaches an exploration task explores
        n_explore = int(active.sum()) if n_exp else 0
    else:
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


def _rows(table: pa.Table | None) -> int:
    return 0 if table is None else table.num_rows


def _robot_groups(exp_reach, rec_reach, n_exp: int, n_rec: int, n_robots: int) -> list[np.ndarray]:
    """Robots grouped by the set of tasks they reach (one group per part of the free space); [] without masks."""
    masks = [np.asarray(m, bool).reshape(n, n_robots) for m, n in ((exp_reach, n_exp), (rec_reach, n_rec)) if m is not None and n]
    if not masks:
        return []
    signature = np.concatenate(masks, axis=0).T  # (R, N): what each robot reaches
    _, group = np.unique(signature, axis=0, return_inverse=True)
    group = group.reshape(-1)
    return [np.flatnonzero(group == g) for g in sorted(set(group.tolist()), key=lambda g: int(np.flatnonzero(group == g)[0]))]


def _reached_by(mask, n: int, n_robots: int, robots: np.ndarray) -> np.ndarray:
    """(n,) bool: tasks some robot of `robots` reaches (all tasks without a mask)."""
    if mask is None or not n:
        return np.ones(n, bool)
    return np.asarray(mask, bool).reshape(n, n_robots)[:, robots].any(axis=1)


def _take(table: pa.Table | None, keep: np.ndarray) -> pa.Table | None:
    return None if table is None else table.filter(pa.array(keep))


def _sub(mask, keep: np.ndarray, robots: np.ndarray, n_robots: int):
    if mask is None or not len(keep):
        return None
    return np.asarray(mask, bool).reshape(len(keep), n_robots)[np.ix_(keep, robots)]


def _merge_parts(parts: list[tuple[np.ndarray, ModeOutput | None]], n_robots: int, seconds: float) -> ModeOutput:
    """One modes table (robots in index order) from the per-part outputs (None: a part that reaches no task).
    Ranks run part after part (parts in the order of their first robot), the robots that reach nothing last."""
    columns = {name: [0] * n_robots for name in MODES.names}
    columns["mode"] = [EXPLORATION] * n_robots
    columns["robot"] = list(range(n_robots))
    n_exploring = n_idle = 0.0
    offset = 0
    for robots, part in parts:
        if part is None:
            continue
        rows = part.modes.to_pydict()
        for k, r in enumerate(robots.tolist()):
            for name in ("mode", "n_exp_local", "n_rec_local", "score"):
                columns[name][r] = rows[name][k]
            columns["rank"][r] = offset + rows["rank"][k]
        offset += len(robots)
        n_exploring += part.timings.get("n_exploring", 0.0)
        n_idle += part.timings.get("n_idle", 0.0)
    for robots, part in parts:
        if part is None:
            for r in robots.tolist():
                columns["rank"][r] = offset
                offset += 1
            n_exploring += len(robots)
            n_idle += len(robots)
    table = pa.Table.from_pydict(columns, schema=MODES)
    return ModeOutput(table, {"modes_s": seconds, "n_exploring": n_exploring, "n_idle": n_idle})


def split_tasks(tasks: pa.Table) -> tuple[pa.Table, pa.Table]:
    """(exploration, reconstruction) rows of a tasks table, by its kind column."""
    kind = np.asarray(tasks["kind"].to_pylist(), dtype=object) if tasks.num_rows else np.zeros(0, object)
    exp = np.flatnonzero(kind == EXPLORATION)
    rec = np.flatnonzero(kind == RECONSTRUCTION)
    return tasks.take(pa.array(exp, pa.int64())), tasks.take(pa.array(rec, pa.int64()))
