"""The final refinement: more steps over every frame raise an under-trained map's held-out PSNR; off or empty is a no-op."""

from __future__ import annotations

import torch

from scanfleet.config import RefineConfig
from scanfleet.stages.gaussians import GaussianMap, GaussianUpdateConfig, psnr, update_gaussians
from scanfleet.stages.gaussians.frames import prepare_frame
from scanfleet.stages.gaussians.refine import refine_gaussians
from scanfleet.stages.gaussians.update import LOG_COLUMNS, render_frame


def _held_out_psnr(gmap, frame, cfg):
    prepared = prepare_frame(frame)
    with torch.no_grad():
        return psnr(render_frame(gmap, prepared, cfg)[0], prepared.rgb)


def _copy(gmap):
    return GaussianMap.from_numpy(gmap.to_numpy(), gmap.sh_degree)


def test_refining_an_under_trained_map_on_every_frame_raises_held_out_psnr(box_views):
    train, held_out = box_views
    cfg = GaussianUpdateConfig(steps=5, seed_pixel_stride=2)
    online, _ = update_gaussians(None, train, [], cfg)  # seeded, barely trained: the online map of a fast loop
    before = _held_out_psnr(online, held_out, cfg)
    refined, rows = refine_gaussians(_copy(online), train, cfg, RefineConfig(steps=60))
    after = _held_out_psnr(refined, held_out, cfg)
    assert after > before + 2.0, (before, after)
    steps = [r for r in rows if r["kind"] == "step"]
    assert len(steps) == 60 and rows[-1]["kind"] == "prune" and all(set(r) == set(LOG_COLUMNS) for r in rows)
    assert {r["frame_id"] for r in steps} > {0}  # the draws cover the frames, not only the first
    # the same inputs and seed: the same refined map
    again, _ = refine_gaussians(_copy(online), train, cfg, RefineConfig(steps=60))
    assert torch.equal(again.means, refined.means) and torch.equal(again.sh_dc, refined.sh_dc)


def test_zero_steps_an_empty_map_or_no_frame_leave_the_map_unchanged(box_views):
    train, _ = box_views
    cfg = GaussianUpdateConfig(steps=2, seed_pixel_stride=4)
    gmap, _ = update_gaussians(None, train[:1], [], cfg)
    means = gmap.means.detach().clone()
    for result in (refine_gaussians(gmap, train, cfg, RefineConfig(steps=0)), refine_gaussians(gmap, [], cfg, RefineConfig(steps=5))):
        assert torch.equal(result[0].means, means) and result[1] == []
    empty, rows = refine_gaussians(GaussianMap.empty(0), train, cfg, RefineConfig(steps=5))
    assert len(empty) == 0 and rows == []
