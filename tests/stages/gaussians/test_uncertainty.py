"""H_occ: voxel hashing, running-mean averaging, and the per-frame projection loss."""

from __future__ import annotations

import numpy as np
import torch

from scanfleet.stages.gaussians import (GaussianMap, GaussianUpdateConfig, OccupiedVoxelCache, UncertaintyConfig,
                                        projection_loss, update_gaussians, update_surface_uncertainty)
from scanfleet.stages.gaussians.uncertainty import pack_voxel_keys, unpack_voxel_keys


def test_new_voxel_takes_point_and_loss_existing_voxel_averages():
    cache = OccupiedVoxelCache(0.05)
    cache.add(np.array([[0.01, 0.01, 0.01]]), np.array([1.0]))
    np.testing.assert_allclose(cache.surface_points(), [[0.01, 0.01, 0.01]])
    np.testing.assert_allclose(cache.uncertainty(), [1.0])
    cache.add(np.array([[0.03, 0.03, 0.03], [0.5, 0.5, 0.5]]), np.array([3.0, 7.0]))  # same voxel + a new one
    assert len(cache) == 2
    order = np.argsort(cache.surface_points()[:, 0])
    np.testing.assert_allclose(cache.uncertainty()[order], [2.0, 7.0])
    np.testing.assert_allclose(cache.surface_points()[order][0], [0.02, 0.02, 0.02])
    cache.add(np.array([[0.04, 0.02, 0.0]]), np.array([5.0]))  # running mean over all three observations
    np.testing.assert_allclose(cache.uncertainty()[order], [3.0, 7.0])
    np.testing.assert_array_equal(cache.voxel_coordinates()[order], [[0, 0, 0], [10, 10, 10]])


def test_negative_coordinates_keys_and_array_round_trip():
    ijk = np.array([[-3, 4, -5], [1000, -2000, 7], [0, 0, 0]])
    np.testing.assert_array_equal(unpack_voxel_keys(pack_voxel_keys(ijk)), ijk)
    cache = OccupiedVoxelCache(0.05)
    cache.add(np.random.default_rng(0).normal(size=(500, 3)), np.random.default_rng(1).random(500))
    cache.add(np.array([[np.nan, 0, 0]]), np.array([1.0]))  # dropped
    again = OccupiedVoxelCache.from_arrays(cache.to_arrays(), 0.05)
    np.testing.assert_array_equal(again.keys, cache.keys)
    np.testing.assert_allclose(again.uncertainty(), cache.uncertainty())
    np.testing.assert_allclose(again.surface_points(), cache.surface_points())


def test_projection_loss_is_colour_plus_half_depth():
    rgb = np.zeros((2, 2, 3))
    rendered = np.full((2, 2, 3), 0.2)
    depth = np.array([[1.0, 0.0], [2.0, 2.0]])
    rendered_depth = np.array([[1.5, 9.0], [2.0, 1.0]])
    loss = projection_loss(rendered, rendered_depth, rgb, depth, 0.5)
    np.testing.assert_allclose(loss, [[0.2 + 0.25, 0.2], [0.2, 0.2 + 0.5]])


def test_surface_uncertainty_from_frames(box_views):
    train, _ = box_views
    cfg = UncertaintyConfig(pixel_stride=2)
    _, points_empty, u_empty = update_surface_uncertainty(GaussianMap.empty(), train[:1], None, cfg)
    gmap, _ = update_gaussians(None, train[:2], [], GaussianUpdateConfig(steps=20, seed_pixel_stride=2))
    cache, points, u = update_surface_uncertainty(gmap, train[:2], None, cfg)
    assert points.shape == (len(cache), 3) and u.shape == (len(cache),)
    assert len(cache) > 50 and np.isfinite(points).all()
    # Surface points lie on the box planes (x = -1.5, y = 2 or z = 0) up to the voxel averaging.
    on_plane = np.minimum.reduce([np.abs(points[:, 0] + 1.5), np.abs(points[:, 1] - 2.0), np.abs(points[:, 2])])
    assert np.quantile(on_plane, 0.9) < 0.03
    # A trained map explains the frames much better than an empty one.
    assert np.median(u) < 0.5 * np.median(u_empty)
    with torch.no_grad():
        assert torch.isfinite(gmap.means).all()
