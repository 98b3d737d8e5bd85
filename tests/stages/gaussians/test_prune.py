"""ASH-guided pruning removes Gaussians off the surface and keeps those on it."""

from __future__ import annotations

import logging

import numpy as np
import torch

from scanfleet.stages.gaussians import GaussianMap, PruneConfig, prune_far_from_surface, surface_keep_mask


def _plane_points(spacing=0.02):
    """TSDF-like surface samples of the plane z = 0 on a 2 cm grid."""
    g = np.arange(-1.0, 1.0 + 1e-9, spacing)
    x, y = np.meshgrid(g, g)
    return np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)


def test_prune_removes_off_surface_and_keeps_on_surface():
    surface = _plane_points()
    rng = np.random.default_rng(1)
    on = np.stack([rng.uniform(-0.9, 0.9, 100), rng.uniform(-0.9, 0.9, 100), rng.uniform(-0.02, 0.02, 100)], axis=1)
    off = np.stack([rng.uniform(-0.9, 0.9, 30), rng.uniform(-0.9, 0.9, 30), rng.uniform(0.1, 0.5, 30)], axis=1)
    means = np.concatenate([on, off])
    n = len(means)
    gmap = GaussianMap.from_activated(means, np.full((n, 3), 0.01), np.tile([1.0, 0, 0, 0], (n, 1)), np.full(n, 0.5),
                                      np.full((n, 3), 0.5))
    pruned, n_pruned = prune_far_from_surface(gmap, surface, PruneConfig(max_distance=0.05))
    assert n_pruned == 30 and len(pruned) == 100
    torch.testing.assert_close(pruned.means, torch.as_tensor(on, dtype=torch.float32))


def test_keep_mask_threshold_and_edge_cases(caplog):
    surface = np.array([[0.0, 0.0, 0.0]])
    keep, n = surface_keep_mask(np.array([[0.049, 0, 0], [0.051, 0, 0], [np.nan, 0, 0]]), surface, 0.05)
    assert keep.tolist() == [True, False, False] and n == 2
    keep, n = surface_keep_mask(np.zeros((0, 3)), surface)
    assert keep.shape == (0,) and n == 0
    with caplog.at_level(logging.WARNING):
        keep, n = surface_keep_mask(np.ones((4, 3)), np.zeros((0, 3)))
    assert keep.all() and n == 0 and "no surface points" in caplog.text
    gmap, n = prune_far_from_surface(GaussianMap.empty(), surface)
    assert len(gmap) == 0 and n == 0
