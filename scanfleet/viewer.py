"""Optional live view of a run with Rerun (`--viewer rerun`, the `viewer` extra): an observer at the edge.

`run_reconstruction(..., observer=viewer)` calls `viewer.on_iteration(iteration, outputs, config)` after
each iteration with that iteration's stage outputs (the same tables the run store holds); the viewer logs

    world/robot<r>/camera         the iteration's frames: pose, pinhole, RGB and depth (timeline `frame`)
    world/robot<r>/path           the camera positions captured so far (the executed trajectory)
    world/robot<r>/planned        the trajectory the planner stored for the robot
    world/robots                  the robots' poses after planning
    world/occupancy/occupied      occupied cells of the occupancy grid
    world/tsdf/surface            TSDF voxels near the zero level set, in their fused colour
    world/gaussians               the 3D Gaussians' means in their degree-0 colour
    world/frontiers               frontier cells, one class per cluster
    world/tasks                   tasks (colour of the robot they went to) and their view directions

on the timeline `iteration`. Nothing here is imported by the core; rerun-sdk is needed only when a
viewer is asked for, and its absence is a clear error.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

from scanfleet.errors import InputError

log = logging.getLogger(__name__)

VIEWERS = ("rerun",)
MISSING_RERUN = "--viewer rerun needs rerun-sdk, which is not installed: install scanfleet[viewer] (pip install 'scanfleet[viewer]')"
# matplotlib's tab10, so that robot r has the colour C<r> of the notebooks and pictures
ROBOT_COLORS = np.array([[31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189],
                         [140, 86, 75], [227, 119, 194], [127, 127, 127], [188, 189, 34], [23, 190, 207]], np.uint8)
SH_C0 = 0.28209479177387814  # degree-0 spherical harmonic


def import_rerun():
    """The rerun module, or an InputError that says to install the `viewer` extra."""
    try:
        import rerun
    except ImportError as exc:
        raise InputError(MISSING_RERUN) from exc
    return rerun


def check_viewer(kind: str | None) -> None:
    """Fail early (before a run starts) when a viewer is unknown or its package is missing."""
    if kind in (None, "", "none"):
        return
    if kind not in VIEWERS:
        raise InputError(f"unknown viewer {kind!r}; choose one of: {', '.join(VIEWERS)}")
    import_rerun()


def make_viewer(kind: str | None, name: str, save: str | Path | None = None, spawn: bool | None = None):
    """The observer for `--viewer KIND` (None when no viewer is asked for); saves to `save` (.rrd) or spawns a viewer."""
    check_viewer(kind)
    if kind in (None, "", "none"):
        return None
    return RerunViewer(name, save=save, spawn=spawn)


def robot_color(robot: int) -> np.ndarray:
    """RGB of a robot (matplotlib's C<robot>)."""
    return ROBOT_COLORS[int(robot) % len(ROBOT_COLORS)]


class RerunViewer:
    """Logs each iteration's frames, maps, Gaussians, frontiers, tasks and trajectories to a Rerun recording."""

    def __init__(self, name: str, save: str | Path | None = None, spawn: bool | None = None, max_points: int = 200_000,
                 seed: int = 0) -> None:
        """A recording named `name`, written to the .rrd file `save` and/or sent to a spawned viewer (default: spawn without save)."""
        rr = import_rerun()
        self.rr = rr
        self.max_points = int(max_points)
        self.rng = np.random.default_rng(seed)
        self.rec = rr.RecordingStream(application_id="scanfleet", recording_id=name)
        self.save_path = Path(save) if save else None
        if self.save_path is not None:
            self.save_path.parent.mkdir(parents=True, exist_ok=True)
            self.rec.save(str(self.save_path))
        if spawn or (spawn is None and self.save_path is None):
            self.rec.spawn()
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self._paths: dict[int, list[np.ndarray]] = {}
        self._surface_keys = np.zeros(0, np.int64)
        self._surface_rows = np.zeros((0, 6), np.float32)  # x, y, z, r, g, b
        self.iterations_logged = 0

    # -- the observer hook ---------------------------------------------------------------------

    def on_iteration(self, iteration: int, outputs: dict[str, Any], config) -> None:
        """Log what the iteration's stages produced (missing stages are skipped)."""
        self.rec.set_time("iteration", sequence=iteration)
        tables = {}
        for stage, out in outputs.items():
            for artifact in out.hashes:
                tables.setdefault(artifact, (stage, out))
        table = lambda artifact, stage=None: _table(outputs, tables, artifact, stage)  # noqa: E731
        self._log_frames(iteration, outputs.get("ingest"))
        self._log_occupancy(table("occupancy_cells"), config)
        self._log_tsdf(table("tsdf_voxels"), config)
        self._log_gaussians(table("gaussians", "prune") if "prune" in outputs else table("gaussians", "update_gaussians"))
        self._log_frontiers(table("frontiers"))
        self._log_tasks(table("tasks"), table("assignment"))
        self._log_plans(table("trajectories"), table("robots", "plan_paths"))
        self.iterations_logged += 1

    def close(self) -> None:
        """Flush the recording (and finish the .rrd file)."""
        self.rec.flush()
        if self.save_path is not None:
            self.rec.disconnect()
            log.info("viewer: %d iterations logged to %s", self.iterations_logged, self.save_path)

    # -- what is logged --------------------------------------------------------------------------

    def _points(self, *arrays: np.ndarray) -> tuple[np.ndarray, ...]:
        """Arrays cut to at most max_points rows (a seeded random subset)."""
        n = len(arrays[0])
        if n <= self.max_points:
            return arrays
        keep = np.sort(self.rng.choice(n, self.max_points, replace=False))
        return tuple(a[keep] for a in arrays)

    def _log_frames(self, iteration: int, ingested) -> None:
        if ingested is None:
            return
        from scanfleet.frames import table_to_frames

        rr = self.rr
        frames = ingested.value if ingested.value is not None else table_to_frames(ingested.table("frames"))
        for frame in frames:
            self.rec.set_time("frame", sequence=int(frame.frame_index))
            base = f"world/robot{frame.robot}/camera"
            k = frame.intrinsics
            self.rec.log(base, rr.Transform3D(translation=frame.pose[:3, 3], mat3x3=frame.pose[:3, :3]))
            self.rec.log(base, rr.Pinhole(image_from_camera=[[k.fx, 0.0, k.cx], [0.0, k.fy, k.cy], [0.0, 0.0, 1.0]],
                                          resolution=[k.width, k.height], camera_xyz=rr.ViewCoordinates.RDF,
                                          image_plane_distance=0.3, color=robot_color(frame.robot)))
            self.rec.log(f"{base}/rgb", rr.Image(frame.rgb))
            self.rec.log(f"{base}/depth", rr.DepthImage(frame.depth, meter=1.0))
            self._paths.setdefault(frame.robot, []).append(frame.pose[:3, 3].copy())
        self.rec.reset_time()
        self.rec.set_time("iteration", sequence=iteration)
        for robot, points in self._paths.items():
            self.rec.log(f"world/robot{robot}/path", rr.LineStrips3D([np.array(points)], colors=[robot_color(robot)], radii=0.02))

    def _log_occupancy(self, cells, config) -> None:
        if cells is None:
            return
        from scanfleet.stages.occupancy import OCCUPIED, OccupancyGrid

        grid = OccupancyGrid.from_table(cells, config.occupancy)
        state = cells["state"].to_numpy()
        index = np.stack([cells[c].to_numpy() for c in ("i", "j", "k")], axis=1)[state == OCCUPIED]
        (centres,) = self._points(grid.cell_centers(index))
        self.rec.log("world/occupancy/occupied", self.rr.Points3D(centres, radii=0.5 * grid.resolution,
                                                                  colors=[[90, 90, 90]]))

    def _log_tsdf(self, voxels, config) -> None:
        """Near-surface voxels, merged with those of earlier iterations (each iteration stores only the blocks it touched)."""
        if voxels is None:
            return
        ix, iy, iz = (voxels[c].to_numpy().astype(np.int64) for c in ("ix", "iy", "iz"))
        keys = ((ix + 2**20) << 42) | ((iy + 2**20) << 21) | (iz + 2**20)
        stale = np.isin(self._surface_keys, keys)
        near = (np.abs(voxels["tsdf"].to_numpy()) < 0.5) & (voxels["weight"].to_numpy() > 0)
        size = float(config.tsdf.voxel_size)
        rows = np.stack([ix * size, iy * size, iz * size] + [voxels[c].to_numpy() for c in ("r", "g", "b")], axis=1)
        self._surface_keys = np.concatenate([self._surface_keys[~stale], keys[near]])
        self._surface_rows = np.concatenate([self._surface_rows[~stale], rows[near].astype(np.float32)])
        (rows,) = self._points(self._surface_rows)
        self.rec.log("world/tsdf/surface", self.rr.Points3D(rows[:, :3], colors=rows[:, 3:].astype(np.uint8), radii=0.5 * size))

    def _log_gaussians(self, gaussians) -> None:
        if gaussians is None or gaussians.num_rows == 0:
            return
        means = np.stack([gaussians[c].to_numpy() for c in ("x", "y", "z")], axis=1)
        rgb = np.clip(0.5 + SH_C0 * np.stack([gaussians[f"f_dc_{i}"].to_numpy() for i in range(3)], axis=1), 0.0, 1.0)
        alpha = 1.0 / (1.0 + np.exp(-gaussians["opacity_logit"].to_numpy()))
        scale = np.exp(np.stack([gaussians[f"log_scale_{i}"].to_numpy() for i in range(3)], axis=1).mean(axis=1))
        means, rgb, alpha, scale = self._points(means, rgb, alpha, scale)
        colors = (np.concatenate([rgb, alpha[:, None]], axis=1) * 255).round().astype(np.uint8)
        self.rec.log("world/gaussians", self.rr.Points3D(means, colors=colors, radii=np.clip(scale, 0.002, 0.05)))

    def _log_frontiers(self, frontiers) -> None:
        if frontiers is None:
            return
        points = np.stack([frontiers[c].to_numpy() for c in ("x", "y", "z")], axis=1).reshape(-1, 3)
        self.rec.log("world/frontiers", self.rr.Points3D(points, class_ids=frontiers["cluster"].to_numpy(), radii=0.04,
                                                         colors=[[255, 200, 0]]))

    def _log_tasks(self, tasks, assignment) -> None:
        if tasks is None:
            return
        rr = self.rr
        xyz = np.stack([tasks[c].to_numpy() for c in ("x", "y", "z")], axis=1).reshape(-1, 3).astype(np.float64)
        yaw, pitch = tasks["yaw"].to_numpy(), tasks["pitch"].to_numpy()
        robot = np.full(len(xyz), -1)
        if assignment is not None and assignment.num_rows:
            by_task = dict(zip(assignment["task_id"].to_pylist(), assignment["robot"].to_pylist()))
            robot = np.array([by_task.get(t, -1) for t in tasks["task_id"].to_pylist()], dtype=int).reshape(-1)
        colors = np.array([robot_color(r) if r >= 0 else [160, 160, 160] for r in robot], np.uint8).reshape(-1, 3)
        labels = [f"task {t} ({kind})" for t, kind in zip(tasks["task_id"].to_pylist(), tasks["kind"].to_pylist())]
        directions = 0.4 * np.stack([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)], axis=1)
        self.rec.log("world/tasks", rr.Points3D(xyz, colors=colors, radii=0.08, labels=labels, show_labels=False))
        self.rec.log("world/tasks/views", rr.Arrows3D(origins=xyz, vectors=directions.reshape(-1, 3), colors=colors))

    def _log_plans(self, trajectories, robots) -> None:
        rr = self.rr
        if trajectories is not None:
            robot = trajectories["robot"].to_numpy()
            xyz = np.stack([trajectories[c].to_numpy() for c in ("x", "y", "z")], axis=1).reshape(-1, 3)
            for r in self._paths.keys() | set(robot.tolist()):
                strip = xyz[robot == r]
                self.rec.log(f"world/robot{r}/planned", rr.LineStrips3D([strip] if len(strip) > 1 else [],
                                                                        colors=[robot_color(r)], radii=0.01))
        if robots is not None and robots.num_rows:
            xyz = np.stack([robots[c].to_numpy() for c in ("x", "y", "z")], axis=1)
            ids = robots["robot"].to_numpy()
            self.rec.log("world/robots", rr.Points3D(xyz, colors=[robot_color(r) for r in ids], radii=0.15,
                                                     labels=[f"robot {r}" for r in ids]))


def _table(outputs: dict[str, Any], index: dict[str, tuple[str, Any]], artifact: str, stage: str | None = None):
    """An artifact of the iteration (from `stage`, else the first stage that wrote it), or None."""
    if stage is not None:
        out = outputs.get(stage)
        return out.table(artifact) if out is not None and artifact in out.hashes else None
    found = index.get(artifact)
    return found[1].table(artifact) if found else None
