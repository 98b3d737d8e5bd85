"""Scripted trajectories: a Parquet or CSV list of camera poses per robot.

Two accepted layouts (one row per view, rows of a robot in capture order):
- viewpoints: `robot, x, y, z, yaw, pitch` (metres, radians; yaw about world z from +x, pitch up);
- poses: `robot, tx, ty, tz, qw, qx, qy, qz` (camera-to-world, OpenCV camera, quaternion wxyz).
An optional `time_ns` column gives capture times; without it views are 0.4 s apart per robot.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

from scanfleet.errors import InputError
from scanfleet.geometry import pose_from_translation_quat, pose_to_viewpoint, viewpoint_to_pose
from scanfleet.schema import make_table

VIEWPOINT_COLUMNS = ("robot", "x", "y", "z", "yaw", "pitch")
POSE_COLUMNS = ("robot", "tx", "ty", "tz", "qw", "qx", "qy", "qz")
DEFAULT_VIEW_INTERVAL_NS = 400_000_000


@dataclass
class Trajectory:
    """Views per robot: robot (N,) int, poses (N, 4, 4) camera-to-world, time_ns (N,) int64, in capture order."""

    robot: np.ndarray
    poses: np.ndarray
    time_ns: np.ndarray

    @property
    def n_robots(self) -> int:
        return int(self.robot.max()) + 1 if len(self.robot) else 0

    def __len__(self) -> int:
        return len(self.robot)

    def iteration_batches(self, views_per_robot: int, budget: int) -> list[pa.Table]:
        """Split into iterations of up to views_per_robot views per robot, at most budget views in all (`viewpoints` tables)."""
        per_robot = [np.flatnonzero(self.robot == r) for r in range(self.n_robots)]
        batches = []
        taken = 0
        step = 0
        while taken < budget and any(step * views_per_robot < len(idx) for idx in per_robot):
            rows = []
            for idx in per_robot:
                chunk = idx[step * views_per_robot : (step + 1) * views_per_robot]
                rows.extend(chunk.tolist())
            rows = rows[: budget - taken]
            taken += len(rows)
            batches.append(viewpoints_table(self.robot[rows], self.poses[rows], self.time_ns[rows]))
            step += 1
        return batches


def viewpoints_table(robot: np.ndarray, poses: np.ndarray, time_ns: np.ndarray) -> pa.Table:
    """Views as a `viewpoints` table (order = position within each robot's batch)."""
    vps = np.array([pose_to_viewpoint(p) for p in poses]).reshape(-1, 5)
    order = np.zeros(len(robot), np.int32)
    for r in np.unique(robot):
        sel = robot == r
        order[sel] = np.arange(sel.sum())
    return make_table("viewpoints", {
        "robot": np.asarray(robot, np.int32), "order": order, "time_ns": np.asarray(time_ns, np.int64),
        "x": vps[:, 0], "y": vps[:, 1], "z": vps[:, 2], "yaw": vps[:, 3], "pitch": vps[:, 4]})


def viewpoints_to_poses(table: pa.Table) -> np.ndarray:
    """A `viewpoints` table -> (N, 4, 4) camera-to-world poses."""
    cols = [table[c].to_numpy() for c in ("x", "y", "z", "yaw", "pitch")]
    return np.stack([viewpoint_to_pose(*v) for v in zip(*cols)]) if table.num_rows else np.zeros((0, 4, 4))


def _read_table(path: Path) -> pa.Table:
    if not path.is_file():
        raise InputError(f"trajectory file {path} does not exist")
    try:
        if path.suffix.lower() == ".parquet":
            return pq.read_table(path)
        if path.suffix.lower() in (".csv", ".txt"):
            return pacsv.read_csv(path)
    except (pa.ArrowInvalid, OSError) as exc:
        raise InputError(f"trajectory file {path} could not be read: {exc}") from None
    raise InputError(f"trajectory file {path}: use a .parquet or .csv file")


def load_trajectory(path: str | Path, n_robots: int | None = None) -> Trajectory:
    """Read and validate a trajectory file; a clear InputError names any missing column or bad row."""
    path = Path(path)
    try:
        table = _read_table(path)
        column_names = list(table.column_names)
    except UnicodeDecodeError:
        raise InputError(f"trajectory file {path}: the header is not UTF-8 text") from None
    duplicates = sorted({c for c in column_names if column_names.count(c) > 1})
    if duplicates:
        raise InputError(f"trajectory file {path} names the columns {duplicates} more than once; keep one of each")
    names = set(column_names)
    if set(VIEWPOINT_COLUMNS) <= names:
        layout = VIEWPOINT_COLUMNS
    elif set(POSE_COLUMNS) <= names:
        layout = POSE_COLUMNS
    else:
        missing_vp = [c for c in VIEWPOINT_COLUMNS if c not in names]
        missing_pose = [c for c in POSE_COLUMNS if c not in names]
        raise InputError(
            f"trajectory file {path} has columns {sorted(names)}; it needs either {', '.join(VIEWPOINT_COLUMNS)} "
            f"(missing {', '.join(missing_vp)}) or {', '.join(POSE_COLUMNS)} (missing {', '.join(missing_pose)})")
    if table.num_rows == 0:
        raise InputError(f"trajectory file {path} has no rows")
    try:
        values = {c: table[c].to_numpy(zero_copy_only=False).astype(np.float64) for c in layout}
    except (ValueError, TypeError, pa.ArrowInvalid, pa.ArrowNotImplementedError) as exc:
        raise InputError(f"trajectory file {path}: non-numeric values ({exc})") from None
    for column, v in values.items():
        bad = np.flatnonzero(~np.isfinite(v))
        if len(bad):
            rows = ", ".join(str(i + 1) for i in bad[:5])
            raise InputError(f"trajectory file {path}: column {column!r} has NaN/inf or empty values in data rows {rows}"
                             + (" and more" if len(bad) > 5 else "") + "; fix or remove those rows")
    robot = values["robot"]
    if np.any(robot < 0) or np.any(robot != np.round(robot)) or np.any(robot >= 65536):
        raise InputError(f"trajectory file {path}: 'robot' must hold small non-negative integers (0, 1, ...)")
    robot = robot.astype(np.int32)
    if n_robots is not None and robot.max() >= n_robots:
        raise InputError(f"trajectory file {path} has views for robot {robot.max()} but the run has --robots {n_robots}; "
                         f"pass --robots {robot.max() + 1} or drop those rows")
    if layout == VIEWPOINT_COLUMNS:
        poses = np.stack([viewpoint_to_pose(*v) for v in zip(*(values[c] for c in VIEWPOINT_COLUMNS[1:]))])
    else:
        quats = np.stack([values[c] for c in ("qw", "qx", "qy", "qz")], axis=1)
        norms = np.linalg.norm(quats, axis=1)
        if np.any(norms < 1e-6):
            raise InputError(f"trajectory file {path}: zero quaternion in data rows {np.flatnonzero(norms < 1e-6)[:5] + 1}")
        trans = np.stack([values[c] for c in ("tx", "ty", "tz")], axis=1)
        poses = np.stack([pose_from_translation_quat(t, q) for t, q in zip(trans, quats)])
    if "time_ns" in names:
        try:
            times = table["time_ns"].to_numpy(zero_copy_only=False).astype(np.float64)
        except (ValueError, TypeError, pa.ArrowInvalid, pa.ArrowNotImplementedError):
            raise InputError(f"trajectory file {path}: 'time_ns' must hold integer nanoseconds") from None
        bad = np.flatnonzero(~np.isfinite(times) | (np.abs(times) >= 2.0**62))
        if len(bad):
            raise InputError(f"trajectory file {path}: 'time_ns' is empty, NaN or out of range in data rows "
                             f"{', '.join(str(i + 1) for i in bad[:5])}")
        time_ns = table["time_ns"].to_numpy(zero_copy_only=False).astype(np.int64) if pa.types.is_integer(table["time_ns"].type) \
            else np.round(times).astype(np.int64)
    else:
        time_ns = np.zeros(len(robot), np.int64)
        for r in np.unique(robot):
            sel = robot == r
            time_ns[sel] = np.arange(sel.sum(), dtype=np.int64) * DEFAULT_VIEW_INTERVAL_NS
    return Trajectory(robot, poses, time_ns)


def write_trajectory(path: str | Path, trajectory: Trajectory) -> None:
    """Write a trajectory in the viewpoint layout (CSV or Parquet by suffix)."""
    path = Path(path)
    table = viewpoints_table(trajectory.robot, trajectory.poses, trajectory.time_ns).drop(["order"])
    if path.suffix.lower() == ".parquet":
        pq.write_table(table, path)
    else:
        pacsv.write_csv(table, path)
