"""update_gaussians on synthetic views: the loss drops, held-out PSNR rises, bad input does not crash."""

from __future__ import annotations

import logging

import numpy as np
import torch

from scanfleet.stages.gaussians import GaussianMap, GaussianUpdateConfig, TrainingFrame, psnr, update_gaussians
from scanfleet.stages.gaussians.frames import prepare_frame
from scanfleet.stages.gaussians.update import LOG_COLUMNS, render_frame


def _held_out_psnr(gmap, frame, cfg):
    prepared = prepare_frame(frame)
    with torch.no_grad():
        rgb = render_frame(gmap, prepared, cfg)[0]
    return psnr(rgb, prepared.rgb)


def test_training_lowers_loss_and_raises_held_out_psnr(box_views):
    train, held_out = box_views
    seeded_only = update_gaussians(None, train, [], GaussianUpdateConfig(steps=0, seed_pixel_stride=2))[0]
    cfg = GaussianUpdateConfig(steps=40, seed_pixel_stride=2)
    gmap, rows = update_gaussians(None, train[:2], [], cfg)
    first = _held_out_psnr(gmap, held_out, cfg)
    gmap, rows2 = update_gaussians(gmap, train[2:], train[:2], cfg)
    second = _held_out_psnr(gmap, held_out, cfg)
    steps = [r for r in rows if r["kind"] == "step"]
    assert np.mean([r["loss"] for r in steps[-5:]]) < 0.5 * np.mean([r["loss"] for r in steps[:5]])
    assert all(set(r) == set(LOG_COLUMNS) for r in rows + rows2)
    assert second > _held_out_psnr(seeded_only, held_out, cfg) + 3.0  # optimisation, not only seeding
    assert second > first - 0.5 and second > 24.0
    assert [r["kind"] for r in rows2][:2] == ["seed", "seed"] and rows2[-1]["kind"] == "prune"


def test_seeding_only_where_the_map_does_not_explain_the_frame(box_views):
    train, _ = box_views
    cfg = GaussianUpdateConfig(steps=20, seed_pixel_stride=2)
    gmap, _ = update_gaussians(None, train[:1], [], cfg)
    n = len(gmap)
    gmap, rows = update_gaussians(gmap, train[:1], [], cfg)  # the same frame again: little to add
    assert rows[0]["n_added"] < 0.1 * n


def test_nan_and_zero_depth_are_handled_with_warnings(box_views, caplog):
    train, _ = box_views
    frame = train[0]
    depth = frame.depth.copy()
    depth[:10] = np.nan
    depth[10:20] = 0.0
    bad = TrainingFrame(frame.rgb, depth, frame.pose, frame.K, frame_id=7)
    with caplog.at_level(logging.WARNING):
        gmap, rows = update_gaussians(None, [bad], [], GaussianUpdateConfig(steps=3, seed_pixel_stride=4))
    assert "NaN" in caplog.text
    assert len(gmap) > 0 and torch.isfinite(gmap.means).all()
    # No seed lands in the invalid rows: every seed back-projects from a valid pixel.
    assert rows[0]["n_added"] == int((depth[2::4, 2::4] > 0).sum())


def test_empty_frames_and_no_gaussians_do_not_crash(box_views, caplog):
    train, _ = box_views
    frame = train[0]
    empty = TrainingFrame(np.zeros((0, 0, 3), np.uint8), np.zeros((0, 0), np.float32), frame.pose, frame.K)
    no_depth = TrainingFrame(frame.rgb, np.zeros_like(frame.depth), frame.pose, frame.K)
    with caplog.at_level(logging.WARNING):
        gmap, rows = update_gaussians(None, [empty], [], GaussianUpdateConfig(steps=2))
        assert len(gmap) == 0 and rows == []
        gmap, rows = update_gaussians(gmap, [no_depth], [], GaussianUpdateConfig(steps=2))
        assert len(gmap) == 0
        gmap, rows = update_gaussians(GaussianMap.empty(), [], [], GaussianUpdateConfig(steps=2))
        assert len(gmap) == 0
    assert "skipped" in caplog.text and "no Gaussians" in caplog.text and "no usable new frame" in caplog.text


def test_gaussian_cap_is_respected(box_views, caplog):
    train, _ = box_views
    with caplog.at_level(logging.WARNING):
        gmap, _ = update_gaussians(None, train, [], GaussianUpdateConfig(steps=1, seed_pixel_stride=2, max_gaussians=300))
    assert len(gmap) <= 300
    assert "cap" in caplog.text


def test_downscaled_training_and_sh_degree(box_views):
    train, held_out = box_views
    cfg = GaussianUpdateConfig(steps=10, seed_pixel_stride=1, image_downscale=2, sh_degree=1)
    gmap, rows = update_gaussians(None, train[:2], [], cfg)
    assert gmap.sh_degree == 1 and gmap.sh_rest.shape[1:] == (3, 3)
    assert rows[-1]["n_gaussians"] == len(gmap) > 0


def test_densify_splits_large_and_clones_small_gaussians_with_the_largest_gradients():
    from scanfleet.stages.gaussians.update import densify

    n = 10
    scales = torch.full((n, 3), 0.01)
    scales[:5] = 0.05  # the first five are above densify_split_scale
    gmap = GaussianMap.from_activated(torch.randn(n, 3), scales, torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1),
                                      torch.full((n,), 0.5), torch.rand(n, 3))
    grad = torch.zeros(n)
    grad[[1, 2, 7, 8]] = torch.tensor([4.0, 3.0, 2.0, 1.0])
    cfg = GaussianUpdateConfig(densify_fraction=0.3, densify_split_scale=0.02)
    dense, added = densify(gmap, grad, cfg, np.random.default_rng(0))
    assert added == 3 and len(dense) == n + 3  # 30 % of ten, the three largest gradients: 1, 2 and 7
    ratio = float(np.log(1.6))
    for parent, child in ((1, n), (2, n + 1)):  # split: both shrink by 1.6, the child moves off the parent's mean
        torch.testing.assert_close(dense.log_scales[parent], gmap.log_scales[parent] - ratio)
        torch.testing.assert_close(dense.log_scales[child], gmap.log_scales[parent] - ratio)
        assert float((dense.means[child] - gmap.means[parent]).norm()) > 0
    torch.testing.assert_close(dense.means[n + 2], gmap.means[7])  # clone: an exact copy
    torch.testing.assert_close(dense.log_scales[n + 2], gmap.log_scales[7])
    torch.testing.assert_close(dense.means[:n], gmap.means)
    capped, added = densify(gmap, grad, GaussianUpdateConfig(densify_fraction=0.3, max_gaussians=11), np.random.default_rng(0))
    assert added == 1 and len(capped) == 11
    assert densify(gmap, torch.zeros(n), cfg, np.random.default_rng(0))[1] == 0  # no gradient seen: nothing to do


def test_densification_during_an_update_follows_the_loss(box_views):
    train, held_out = box_views
    cfg = GaussianUpdateConfig(steps=30, steps_per_new_frame=0, seed_pixel_stride=2, densify_fraction=0.1)
    gmap, rows = update_gaussians(None, train, [], cfg)
    (row,) = [r for r in rows if r["kind"] == "densify"]
    seeded = sum(r["n_added"] for r in rows if r["kind"] == "seed")
    assert row["step"] == 15 and row["n_added"] == int(0.1 * seeded) and row["n_gaussians"] == seeded + row["n_added"]
    assert _held_out_psnr(gmap, held_out, cfg) > 20.0


def test_steps_grow_with_the_number_of_new_frames(box_views):
    train, _ = box_views
    cfg = GaussianUpdateConfig(steps=4, steps_per_new_frame=2.5, seed_pixel_stride=4)
    for n_new in (1, 2):
        _, rows = update_gaussians(None, train[:n_new], [], cfg)
        assert sum(r["kind"] == "step" for r in rows) == 4 + round(2.5 * n_new)


def test_a_frame_that_sees_no_gaussian_trains_nothing_instead_of_failing(box_views, caplog):
    """A new frame with no valid depth (nothing to seed) facing away from the map renders no Gaussian, so its loss has
    no gradient: backward() raised 'element 0 of tensors does not require grad' (four of five MS3DSR apartment runs)."""
    from scanfleet.stages.gaussians.frames import TrainingFrame

    train, held_out = box_views
    cfg = GaussianUpdateConfig(steps=10, steps_per_new_frame=0, seed_pixel_stride=2, new_frame_share=1.0)
    gmap, _ = update_gaussians(None, train[:2], [], cfg)
    away = train[0].pose.copy()
    away[:3, :3] = away[:3, :3] @ np.diag([-1.0, 1.0, -1.0])  # turned half a circle about the camera's y axis
    blind = TrainingFrame(train[0].rgb, np.zeros_like(train[0].depth), away, train[0].K, frame_id=99)
    before = gmap.means.detach().clone()
    with caplog.at_level(logging.WARNING):
        after, rows = update_gaussians(gmap, [blind], [], cfg)
    assert sum(r["kind"] == "step" for r in rows) == 10
    assert torch.equal(after.means.detach(), before)  # nothing was learnt from it
    assert "see no Gaussian" in caplog.text


def test_prune_chunks_end_at_every_multiple_of_the_runs_frame_count():
    from scanfleet.stages.gaussians.update import prune_chunks

    assert prune_chunks(70, 20, 30) == [(0, 10, True), (10, 40, True), (40, 70, True)]
    assert prune_chunks(25, 0, 30) == [(0, 25, False)]
    assert prune_chunks(45, 31, 30) == [(0, 29, True), (29, 45, False)]
    assert prune_chunks(0, 5, 30) == []


def test_pruning_every_two_frames_inside_the_update_keeps_only_gaussians_near_the_surface(box_views):
    """The paper's cadence: the four views are trained two at a time and pruned after each pair against the floor
    alone, so no wall Gaussian survives; the update trains as many Adam steps as one call on all four views."""
    from scanfleet.config import PruneConfig
    from scanfleet.stages.gaussians.update import update_gaussians_pruning_every, update_steps

    train, _ = box_views
    cfg = GaussianUpdateConfig(steps=9, steps_per_new_frame=2.0, seed_pixel_stride=2)
    g = np.arange(-1.5, 2.0, 0.02)
    x, y = np.meshgrid(g, np.arange(-2.0, 2.0, 0.02))
    floor = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
    prune = PruneConfig(max_distance=0.05, every_frames=2, cadence="frames")
    whole, whole_rows = update_gaussians(None, train, [], cfg)
    gmap, rows, n_pruned = update_gaussians_pruning_every(None, train, [], cfg, floor, prune, frames_before=0)
    assert (whole.means[:, 2].abs() > 0.05).sum() > 100  # the walls are in the unpruned map
    assert len(gmap) > 100 and bool((gmap.means[:, 2].abs() <= 0.05).all())
    surface_rows = [r for r in rows if r["kind"] == "surface_prune"]
    assert len(surface_rows) == 2 and sum(r["n_pruned"] for r in surface_rows) == n_pruned > 100
    assert sum(r["kind"] == "step" for r in rows) == sum(r["kind"] == "step" for r in whole_rows) == update_steps(cfg, 4)
    assert all(set(r) == set(LOG_COLUMNS) for r in rows)
