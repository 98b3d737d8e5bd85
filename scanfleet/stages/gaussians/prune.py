"""ASH-guided pruning: remove Gaussians whose mean is far from every TSDF surface point."""

from __future__ import annotations

import logging

import numpy as np
from scipy.spatial import cKDTree

from scanfleet.config import PruneConfig
from scanfleet.stages.gaussians.model import GaussianMap

log = logging.getLogger(__name__)


def surface_keep_mask(means: np.ndarray, surface_points: np.ndarray, max_distance: float = 0.05) -> tuple[np.ndarray, int]:
    """(N, 3) Gaussian means, (P, 3) surface points (metres) -> (keep (N,) bool: within max_distance, n_pruned).

    With no (finite) surface points nothing is pruned and a warning is logged.
    """
    means = np.asarray(means, dtype=np.float64).reshape(-1, 3)
    pts = np.asarray(surface_points, dtype=np.float64).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(means) == 0:
        return np.zeros(0, dtype=bool), 0
    if len(pts) == 0:
        log.warning("prune: no surface points; keeping all %d Gaussians", len(means))
        return np.ones(len(means), dtype=bool), 0
    finite = np.isfinite(means).all(axis=1)
    dist = np.full(len(means), np.inf)
    dist[finite], _ = cKDTree(pts).query(means[finite], k=1, distance_upper_bound=max_distance * (1 + 1e-9))
    keep = dist <= max_distance
    return keep, int((~keep).sum())


def prune_far_from_surface(gmap: GaussianMap, surface_points: np.ndarray, cfg: PruneConfig = PruneConfig()) -> tuple[GaussianMap, int]:
    """Remove Gaussians more than cfg.max_distance from the nearest surface point; returns (map, n_pruned)."""
    keep, n_pruned = surface_keep_mask(gmap.means.detach().cpu().numpy(), surface_points, cfg.max_distance)
    log.info("prune: %d of %d Gaussians farther than %.3f m from the surface removed", n_pruned, len(gmap), cfg.max_distance)
    if n_pruned == 0:
        return gmap, 0
    return gmap.select(keep), n_pruned
