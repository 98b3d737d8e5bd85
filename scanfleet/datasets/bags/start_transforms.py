"""Start transforms (world <- odom) of recorded robots, estimated by ICP of their first depth frames."""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from scanfleet.datasets.bags.source import BagFrameSource
from scanfleet.errors import InputError
from scanfleet.geometry import backproject

log = logging.getLogger(__name__)

OVERLAP_DISTANCE_M = 0.1  # a point "overlaps" the reference when it lies this close after alignment


@dataclass(frozen=True)
class StartTransformEstimate:
    """A robot's estimated start transform (world <- odom) and the ICP residual."""

    robot: int
    transform: np.ndarray
    fitness: float
    """Fraction of the robot's points with a correspondence within max_correspondence_m."""
    inlier_rmse: float
    """RMS point-to-point distance (metres) of those correspondences (includes the clouds' sampling spacing)."""
    plane_rmse: float = 0.0
    """RMS point-to-plane distance (metres) of those correspondences: the alignment residual on surfaces."""
    reference: bool = False
    """True for the robot that defines the world (its configured start transform is kept)."""
    overlap: float = 1.0
    """Fraction of the robot's (downsampled) points within OVERLAP_DISTANCE_M of the reference after alignment."""

    def trustworthy(self, min_fitness: float, max_rmse_m: float, min_overlap: float) -> list[str]:
        """The checks this estimate fails (empty when it can be trusted)."""
        if self.reference:
            return []
        failed = []
        if self.fitness < min_fitness:
            failed.append(f"fitness {self.fitness:.2f} < {min_fitness:.2f}")
        if self.plane_rmse > max_rmse_m:
            failed.append(f"point-to-plane RMSE {self.plane_rmse:.3f} m > {max_rmse_m:.3f} m")
        if self.overlap < min_overlap:
            failed.append(f"overlap {self.overlap:.2f} < {min_overlap:.2f}")
        return failed


class StartTransformError(InputError):
    """ICP could not place a robot in the world reliably; its start transform must be given."""


def check_start_estimates(estimates: Mapping[int, StartTransformEstimate], min_fitness: float, max_rmse_m: float,
                          min_overlap: float, namespaces: Mapping[int, str] | None = None) -> None:
    """Raise StartTransformError naming each robot whose ICP start is not trustworthy, and what to pass instead."""
    namespaces = namespaces or {}
    bad = {r: e.trustworthy(min_fitness, max_rmse_m, min_overlap) for r, e in sorted(estimates.items())}
    bad = {r: f for r, f in bad.items() if f}
    if not bad:
        return
    lines = []
    for r, failed in bad.items():
        ns = namespaces.get(r, "")
        lines.append(f"robot {r}{f' ({ns})' if ns else ''}: " + ", ".join(failed))
    example_ns = namespaces.get(next(iter(bad)), "") or "/tb1"
    raise StartTransformError(
        "the ICP start transforms are not trustworthy (the robot's first frames do not overlap the reference robot's "
        "enough to place it): " + "; ".join(lines),
        hint="give each robot's start transform (world <- odom) instead: in the config file, [[replay.robots]] "
        f"namespace = \"{example_ns}\" start = [x, y, z, yaw_deg] (or [tx, ty, tz, qw, qx, qy, qz]), or on the command "
        f"line --robot-start {example_ns}=x,y,z,yaw_deg; with --estimate-start-transforms such a start is ICP's initial "
        "guess, so a rough one (within 0.25 m and 20 degrees) is enough. The thresholds are replay.icp_min_fitness, "
        "replay.icp_max_rmse_m and replay.icp_min_overlap")


def estimate_start_transforms(
    source: BagFrameSource,
    *,
    reference_points: np.ndarray | None = None,
    frames_per_robot: int = 5,
    voxel_size: float = 0.05,
    max_correspondence_m: float = 0.25,
    initial: Mapping[int, np.ndarray] | None = None,
    stride: int = 4,
) -> dict[int, StartTransformEstimate]:
    """Register each robot's first depth frames against a reference cloud with Open3D point-to-plane ICP.

    The reference is `reference_points` (N, 3) in the world (a map) if given, else the first
    robot's first frames placed with its configured start transform. Initial guesses are
    `initial` or the configured start transforms; ICP refines them, so they must be within about
    max_correspondence_m and 20 degrees. Returns per robot the transform, fitness and inlier RMSE.
    """
    import open3d as o3d

    initial = {int(k): np.asarray(v, dtype=np.float64) for k, v in (initial or {}).items()}
    configured = {s.robot: s.start for s in source._streams}
    odom_source = BagFrameSource(source.paths, source.config, robots_from_namespaces=source.robots_from_namespaces,
                                 start_transforms={r: np.eye(4) for r in configured})
    clouds: dict[int, list[np.ndarray]] = {r: [] for r in configured}
    counts = Counter()
    frames_iter = iter(odom_source)
    try:
        for frame in frames_iter:
            if counts[frame.robot] < frames_per_robot:
                pts, _ = backproject(frame.depth, frame.intrinsics, frame.pose, stride=stride)
                clouds[frame.robot].append(pts)
                counts[frame.robot] += 1
            if all(counts[r] >= frames_per_robot for r in configured):
                break
    finally:
        frames_iter.close()

    def cloud(points: np.ndarray):
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
        pc = pc.voxel_down_sample(voxel_size)
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=voxel_size * 4, max_nn=30))
        return pc

    robots = sorted(configured)
    for r in robots:
        if not clouds[r]:
            raise InputError(f"robot {r} has no frames with depth to register; check its topics and odometry")
    results: dict[int, StartTransformEstimate] = {}
    if reference_points is None:
        ref = robots[0]
        target_pts = np.concatenate(clouds[ref]) @ configured[ref][:3, :3].T + configured[ref][:3, 3]
        results[ref] = StartTransformEstimate(ref, configured[ref].copy(), 1.0, 0.0, reference=True)
        to_register = robots[1:]
    else:
        target_pts = np.asarray(reference_points, dtype=np.float64).reshape(-1, 3)
        to_register = robots
    target = cloud(target_pts)
    target_tree = cKDTree(np.asarray(target.points))
    if len(target.points) < 10:
        raise InputError("the reference cloud has fewer than 10 points after downsampling; give a denser map or more frames")
    for r in to_register:
        src = cloud(np.concatenate(clouds[r]))
        init = initial.get(r, configured[r])
        result = o3d.pipelines.registration.registration_icp(
            src, target, max_correspondence_m, init,
            o3d.pipelines.registration.TransformationEstimationPointToPlane(),
            o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=60))
        transform = np.asarray(result.transformation).copy()
        corr = np.asarray(result.correspondence_set)
        plane_rmse = 0.0
        if len(corr):
            moved = np.asarray(src.points)[corr[:, 0]] @ transform[:3, :3].T + transform[:3, 3]
            offsets = moved - np.asarray(target.points)[corr[:, 1]]
            plane_rmse = float(np.sqrt(np.mean(np.sum(offsets * np.asarray(target.normals)[corr[:, 1]], axis=1) ** 2)))
        moved_all = np.asarray(src.points) @ transform[:3, :3].T + transform[:3, 3]
        distance, _ = target_tree.query(moved_all, distance_upper_bound=OVERLAP_DISTANCE_M)
        overlap = float(np.isfinite(distance).mean()) if len(moved_all) else 0.0
        results[r] = StartTransformEstimate(r, transform, float(result.fitness), float(result.inlier_rmse), plane_rmse,
                                            overlap=overlap)
        log.info("robot %d start transform by ICP: fitness %.3f, inlier RMSE %.4f m, point-to-plane RMSE %.4f m, overlap %.2f",
                 r, result.fitness, result.inlier_rmse, plane_rmse, overlap)
    return results


def resolve_start_transforms(source: BagFrameSource, estimate: bool, min_fitness: float = 0.6, max_rmse_m: float = 0.03,
                             min_overlap: float = 0.4) -> tuple[BagFrameSource, list[dict]]:
    """The source placed in the world and one record per robot of the start transform chosen and where it came from.

    estimate: ICP from the configured starts (checked; StartTransformError when not trustworthy); else the configured
    starts (identity for robots the config does not list). A record: robot, namespace, start (tx, ty, tz, qw, qx, qy, qz),
    source ('config', 'default (identity)', 'icp' or 'icp reference') and, for ICP, fitness, plane_rmse_m and overlap."""
    from scanfleet.geometry import pose_to_translation_quat

    streams = {s.robot: s for s in source._streams}
    configured = {r.robot for r in source.config.robots if r.robot >= 0} | {
        s.robot for s in source._streams for r in source.config.robots
        if r.namespace and r.namespace.strip("/") == s.namespace.strip("/")}
    estimates: dict[int, StartTransformEstimate] = {}
    if estimate:
        estimates = estimate_start_transforms(source)
        check_start_estimates(estimates, min_fitness, max_rmse_m, min_overlap, {r: s.namespace for r, s in streams.items()})
        source = source.with_start_transforms({r: e.transform for r, e in estimates.items()})
    records = []
    for s in source._streams:
        t, q = pose_to_translation_quat(np.asarray(s.start, dtype=np.float64))
        record = {"robot": int(s.robot), "namespace": s.namespace, "start": [float(x) for x in (*t, *q)]}
        if s.robot in estimates:
            e = estimates[s.robot]
            record["source"] = "icp reference" if e.reference else "icp"
            if not e.reference:
                record.update(fitness=e.fitness, plane_rmse_m=e.plane_rmse, overlap=e.overlap)
        else:
            record["source"] = "config" if s.robot in configured else "default (identity)"
        records.append(record)
    return source, records
