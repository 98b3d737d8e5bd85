"""What each robot did per iteration, from a run's stored planner outputs: final/robot_activity.parquet and .png.

Evidence for comparing planners (issue 15): per iteration and robot its mode, the exploration and
reconstruction tasks it was given and reached, reconstruction tasks dropped (unreachable, or past
L_exec), whether it sat idle, and its motion: time moving vs turning in place, distance, mean / max speed
and max acceleration. The kinematics come from the executed trajectory rows (`trajectories`, every
trajectory_dt and at each view) by divided differences, with the robot at rest before and after the
iteration's motion (each iteration starts from rest), so a motion that starts or stops at once shows as
a large acceleration. Everything here reads tables: the run (`scanfleet.run.pipeline`) and
`scanfleet.inspect.robot_activity` hand them over from the store.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from scanfleet.metrics import Metric
from scanfleet.schema import empty_table, make_table

MIN_KINEMATIC_DT = 0.05
"""Shortest step (s) over which trajectory_kinematics measures a velocity (half the default trajectory_dt)."""

ACTIVITY_INPUTS = {"generate_tasks": ("tasks",), "assign_modes": ("modes",), "cluster": ("assignment", "modes"),
                   "plan_paths": ("tours", "trajectories", "next_views")}
"""The stage outputs (stage -> artifacts) robot_activity reads per iteration; a later stage's `modes` wins."""


def trajectory_kinematics(t_s: np.ndarray, xy: np.ndarray, angles: np.ndarray) -> dict[str, float]:
    """Duration, moving and turning time (s), length (m), mean / max speed (m/s), max acceleration (m/s^2) of
    one robot's trajectory rows: times (T,), positions (T, 2), yaw and pitch (T, 2) rad."""
    t_s, xy, angles = np.asarray(t_s, float), np.asarray(xy, float), np.asarray(angles, float)
    out = dict(duration_s=0.0, moving_s=0.0, turning_s=0.0, length_m=0.0, mean_speed=0.0, max_speed=0.0, max_acceleration=0.0)
    if len(t_s) < 2:
        return out
    keep = np.concatenate([[True], np.diff(t_s) > 1e-9])
    t_s, xy, angles = t_s[keep], xy[keep], angles[keep]
    if len(t_s) < 2:
        return out
    dt = np.diff(t_s)
    step = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    turn = np.abs((np.diff(angles, axis=0) + np.pi) % (2 * np.pi) - np.pi).sum(axis=1)
    moving = step > 1e-6
    # speeds and accelerations over steps of at least MIN_KINEMATIC_DT: a view or a task splits a step into slivers
    # (down to milliseconds) whose few-millimetre chords of the sampled path would stand for a velocity direction
    coarse = [0]
    for i in range(1, len(t_s)):
        if t_s[i] - t_s[coarse[-1]] >= MIN_KINEMATIC_DT - 1e-9 or i == len(t_s) - 1:
            coarse.append(i)
    if len(coarse) > 2 and t_s[coarse[-1]] - t_s[coarse[-2]] < MIN_KINEMATIC_DT - 1e-9:
        del coarse[-2]  # the last row always stays: merge the sliver before it
    tc, xyc = t_s[coarse], xy[coarse]
    velocity = np.diff(xyc, axis=0) / np.diff(tc)[:, None]
    t_s = tc
    # at rest before and after: a zero velocity over a vanishing interval at each end
    v_all = np.concatenate([np.zeros((1, 2)), velocity, np.zeros((1, 2))])
    mid = np.concatenate([[t_s[0]], 0.5 * (t_s[1:] + t_s[:-1]), [t_s[-1]]])
    acc = np.linalg.norm(np.diff(v_all, axis=0), axis=1) / np.maximum(np.diff(mid), 1e-9)
    duration = float(tc[-1] - tc[0])
    length = float(step.sum())
    out.update(duration_s=duration, moving_s=float(dt[moving].sum()), turning_s=float(dt[~moving & (turn > 1e-6)].sum()),
               length_m=length, mean_speed=length / duration if duration > 0 else 0.0,
               max_speed=float(np.linalg.norm(velocity, axis=1).max()), max_acceleration=float(acc.max()))
    return out


def stored_activity_inputs(outputs_of: Callable[[int, str], Any], iterations: Iterable[int]) -> Iterator[tuple[int, dict[str, pa.Table]]]:
    """(iteration, tables) for robot_activity from a store's reader `outputs_of(iteration, stage)` (RunStore.outputs:
    None or what the stage wrote, with `.hashes` naming its artifacts and `.table(name)` reading one)."""
    for it in iterations:
        tables: dict[str, pa.Table] = {}
        for stage, names in ACTIVITY_INPUTS.items():
            out = outputs_of(it, stage)
            for name in names if out is not None else ():
                if name in out.hashes:
                    tables[name] = out.table(name)
        yield it, tables


def _column(table: pa.Table | None, name: str) -> np.ndarray:
    return table[name].to_numpy(zero_copy_only=False) if table is not None and table.num_rows else np.zeros(0)


def iteration_activity(iteration: int, n_robots: int, tables: Mapping[str, pa.Table | None]) -> dict[str, list]:
    """The robot_activity columns of one iteration from its tables (tasks, modes, assignment, tours, trajectories,
    next_views; a missing one counts as empty)."""
    kind_of = dict(zip(_column(tables.get("tasks"), "task_id").tolist(), _column(tables.get("tasks"), "kind").tolist()))
    rec_ids = {t for t, k in kind_of.items() if k == "reconstruction"}
    modes = tables.get("modes")
    mode_of = dict(zip(_column(modes, "robot").tolist(), _column(modes, "mode").tolist()))
    a_task, a_robot = _column(tables.get("assignment"), "task_id"), _column(tables.get("assignment"), "robot")
    tours = tables.get("tours")
    t_robot, t_task = _column(tours, "robot"), _column(tours, "task_id")
    t_status, t_reached = _column(tours, "status"), _column(tours, "reached")
    traj = tables.get("trajectories")
    tr_robot = _column(traj, "robot")
    v_robot = _column(tables.get("next_views"), "robot")
    cols: dict[str, list] = {}
    unassigned = len(rec_ids - set(a_task.tolist()))
    for r in range(n_robots):
        given = a_task[a_robot == r].tolist()
        n_rec = sum(t in rec_ids for t in given)
        mine = t_robot == r
        reached = set(t_task[mine & t_reached.astype(bool)].tolist()) if len(t_reached) else set()
        unreachable = set(t_task[mine & (t_status == "unreachable")].tolist()) if len(t_status) else set()
        planned = set(t_task[mine & (t_status == "planned")].tolist()) if len(t_status) else set()
        sel = tr_robot == r
        kin = trajectory_kinematics(_column(traj, "t_s")[sel], np.stack([_column(traj, "x")[sel], _column(traj, "y")[sel]], axis=1),
                                    np.stack([_column(traj, "yaw")[sel], _column(traj, "pitch")[sel]], axis=1))
        row = dict(iteration=iteration, robot=r, mode=mode_of.get(r, "pooled"),
                   exp_tasks_assigned=len(given) - n_rec, rec_tasks_assigned=n_rec,
                   exp_tasks_reached=len(reached - rec_ids), rec_tasks_reached=len(reached & rec_ids),
                   rec_tasks_unreachable=len(unreachable & rec_ids), rec_tasks_not_reached=len((planned - reached) & rec_ids),
                   rec_tasks_generated=len(rec_ids), rec_tasks_unassigned=unassigned,
                   idle=not given and kin["duration_s"] == 0.0, **kin, views=int((v_robot == r).sum()))
        for k, v in row.items():
            cols.setdefault(k, []).append(v)
    return cols


def robot_activity(iterations: Iterable[tuple[int, Mapping[str, pa.Table | None]]], n_robots: int) -> pa.Table:
    """The robot_activity table of a run from (iteration, tables) pairs (see iteration_activity)."""
    cols: dict[str, list] = {}
    for iteration, tables in iterations:
        for k, v in iteration_activity(iteration, n_robots, tables).items():
            cols.setdefault(k, []).extend(v)
    return make_table("robot_activity", cols) if cols.get("robot") else empty_table("robot_activity")


def activity_metrics(activity: pa.Table) -> list[Metric]:
    """Per robot and for the fleet: mean speed (length / time over the run), max speed and max acceleration."""
    if activity.num_rows == 0:
        return []
    robot = activity["robot"].to_numpy()
    length, duration = activity["length_m"].to_numpy(), activity["duration_s"].to_numpy()
    vmax, amax = activity["max_speed"].to_numpy(), activity["max_acceleration"].to_numpy()
    moving, turning = activity["moving_s"].to_numpy(), activity["turning_s"].to_numpy()
    out = [Metric("mean_speed", float(length.sum() / max(duration.sum(), 1e-9)), "m/s", "fleet distance / fleet motion time"),
           Metric("max_speed", float(vmax.max()), "m/s", "largest speed of any robot between trajectory rows"),
           Metric("max_acceleration", float(amax.max()), "m/s^2", "largest acceleration of any robot (divided differences)"),
           Metric("moving_share", float(moving.sum() / max(duration.sum(), 1e-9)), "ratio", "share of the motion time spent moving"),
           Metric("turning_share", float(turning.sum() / max(duration.sum(), 1e-9)), "ratio", "share spent turning in place"),
           Metric("idle_robot_iterations", int(activity["idle"].to_numpy().sum()), "count", "robot-iterations with no task and no motion"),
           Metric("rec_tasks_reached", int(activity["rec_tasks_reached"].to_numpy().sum()), "count", "reconstruction tasks reached")]
    for r in np.unique(robot):
        sel = robot == r
        out += [Metric(f"mean_speed_robot{r}", float(length[sel].sum() / max(duration[sel].sum(), 1e-9)), "m/s", f"robot {r}: distance / motion time"),
                Metric(f"max_speed_robot{r}", float(vmax[sel].max()), "m/s", f"robot {r}: largest speed"),
                Metric(f"max_acceleration_robot{r}", float(amax[sel].max()), "m/s^2", f"robot {r}: largest acceleration")]
    return out


def save_activity_plot(activity: pa.Table, path: Path, coverage: pa.Table | None = None, title: str = "") -> Path:
    """PNG: per robot and iteration, time moving / turning (bar edge: its mode) and the tasks it took and reached;
    the fleet's reconstruction tasks generated / reached / dropped; coverage against views when given."""
    from scanfleet.plots import ROBOT_COLORS, plt  # the Agg backend is chosen there

    df = activity.to_pandas()
    n_panels = 3 + (coverage is not None and coverage.num_rows > 0)
    fig, axes = plt.subplots(n_panels, 1, figsize=(10, 2.6 * n_panels), dpi=100, squeeze=False)
    axes = axes[:, 0]
    robots = sorted(df["robot"].unique()) if len(df) else []
    width = 0.8 / max(len(robots), 1)
    for k, r in enumerate(robots):
        d = df[df["robot"] == r]
        x = d["iteration"].to_numpy() + (k - 0.5 * (len(robots) - 1)) * width
        color = ROBOT_COLORS[int(r) % len(ROBOT_COLORS)]
        edges = ["black" if m == "reconstruction" else "none" for m in d["mode"]]
        axes[0].bar(x, d["moving_s"], width, color=color, edgecolor=edges, label=f"robot {r} moving")
        axes[0].bar(x, d["turning_s"], width, bottom=d["moving_s"], color=color, alpha=0.35, edgecolor=edges)
        idle = d["idle"].to_numpy()
        axes[0].scatter(x[idle], np.zeros(idle.sum()), marker="x", color=color)
        axes[1].bar(x, d["exp_tasks_assigned"], width, color=color, alpha=0.35)
        axes[1].bar(x, d["rec_tasks_assigned"], width, bottom=d["exp_tasks_assigned"], color=color, hatch="//",
                    edgecolor=["k" if n > 0 else "none" for n in d["rec_tasks_assigned"]])
        axes[1].scatter(x, d["exp_tasks_reached"] + d["rec_tasks_reached"], marker="o", s=12, color="k")
    axes[0].set_ylabel("s (light: turning)")
    axes[0].set_title((title + ": " if title else "") + "motion per robot and iteration (black edge: reconstruction mode, x: idle)")
    axes[0].legend(fontsize=7, ncol=4)
    axes[1].set_ylabel("tasks")
    axes[1].set_title("tasks given (light: exploration, hatched: reconstruction), dots: reached")
    if len(df):
        fleet = df.groupby("iteration").agg(generated=("rec_tasks_generated", "first"), unassigned=("rec_tasks_unassigned", "first"),
                                            reached=("rec_tasks_reached", "sum"), unreachable=("rec_tasks_unreachable", "sum"),
                                            later=("rec_tasks_not_reached", "sum"))
        for name in fleet.columns:
            axes[2].plot(fleet.index, fleet[name], marker=".", label=name)
        axes[2].legend(fontsize=7, ncol=5)
    axes[2].set_ylabel("reconstruction tasks")
    axes[2].set_xlabel("iteration")
    if len(df):
        ticks = np.unique(df["iteration"].to_numpy())
        for ax in axes[:3]:
            ax.set_xticks(ticks if len(ticks) <= 30 else ticks[:: int(np.ceil(len(ticks) / 30))])
    if n_panels == 4:
        axes[3].plot(coverage["views"].to_numpy(), coverage["coverage"].to_numpy(), marker=".")
        axes[3].set_xlabel("views")
        axes[3].set_ylabel("coverage")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
