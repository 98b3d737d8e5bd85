"""Start transforms (world <- odom) of recorded robots, estimated by ICP of their first depth frames."""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from scanfleet.datasets.bags.source import BagFrameSource
from scanfleet.errors import InputError
from scanfleet.geometry import backproject

log = logging.getLogger(__name__)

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
        results[r] = StartTransformEstimate(r, transform, float(result.fitness), float(result.inlier_rmse), plane_rmse)
        log.info("robot %d start transform by ICP: fitness %.3f, inlier RMSE %.4f m, point-to-plane RMSE %.4f m",
                 r, result.fitness, result.inlier_rmse, plane_rmse)
        if result.fitness < 0.3:
            log.warning("robot %d: ICP fitness %.2f is low; the start transform may be wrong (give a closer initial guess)", r, result.fitness)
    return results
