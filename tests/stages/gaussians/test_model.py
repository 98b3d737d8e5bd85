"""GaussianMap: seeding from depth, selection by mask, numpy round trip, rendering."""

from __future__ import annotations

import numpy as np
import torch

from scanfleet.stages.gaussians import GaussianMap, seeds_from_depth
from scanfleet.stages.gaussians.model import cap_seeds


def test_seeds_back_project_onto_a_plane_with_scale_from_depth():
    h, w = 24, 32
    K = np.array([[40.0, 0, 16.0], [0, 40.0, 12.0], [0, 0, 1]])
    depth = np.full((h, w), 2.0, np.float32)
    depth[0, :] = 0.0  # invalid row
    rgb = np.full((h, w, 3), 128, np.uint8)
    pose = np.eye(4)
    pose[:3, 3] = (1.0, 2.0, 3.0)
    seeds = seeds_from_depth(rgb, depth, pose, K, stride=4, scale_factor=0.5)
    assert len(seeds) == (h // 4) * (w // 4)
    torch.testing.assert_close(seeds.means[:, 2], torch.full((len(seeds),), 5.0))  # camera z 2 + pose z 3
    torch.testing.assert_close(seeds.scales, torch.full_like(seeds.scales, 0.5 * 4 * 2.0 / 40.0))
    torch.testing.assert_close(seeds.colors, torch.full_like(seeds.colors, 128 / 255))
    # The centre pixel of each block back-projects to its ray: pixel (row 2, col 2) -> x = (2.5 - 16) / 40 * 2 + 1.
    assert np.isclose(float(seeds.means[:, 0].min()), (2.5 - 16) / 40 * 2 + 1.0)
    masked = seeds_from_depth(rgb, depth, pose, K, stride=4, mask=np.zeros((h, w), bool))
    assert len(masked) == 0


def test_map_extend_select_and_numpy_round_trip():
    gmap = GaussianMap.empty(sh_degree=2)
    seeds = seeds_from_depth(np.zeros((8, 8, 3), np.uint8), np.ones((8, 8), np.float32), np.eye(4), np.eye(3) * 8 + np.diag([0, 0, -7]), stride=2)
    gmap = gmap.extend(seeds)
    assert len(gmap) == 16 and gmap.sh_rest.shape == (16, 8, 3)
    torch.testing.assert_close(gmap.opacities.detach(), seeds.opacities, atol=1e-6, rtol=0)
    keep = torch.arange(16) % 2 == 0
    half = gmap.select(keep)
    assert len(half) == 8
    torch.testing.assert_close(half.means, gmap.means[keep])
    with torch.no_grad():
        gmap.sh_rest.normal_()
    again = GaussianMap.from_numpy(gmap.to_numpy(), sh_degree=2)
    for name, value in gmap.parameters().items():
        torch.testing.assert_close(getattr(again, name), value, msg=name)


def test_cap_keeps_a_subset():
    seeds = seeds_from_depth(np.zeros((8, 8, 3), np.uint8), np.ones((8, 8), np.float32), np.eye(4), np.diag([8.0, 8.0, 1.0]), stride=1)
    capped = cap_seeds(seeds, 10, np.random.default_rng(0))
    assert len(capped) == 10
    assert len(cap_seeds(seeds, 1000, np.random.default_rng(0))) == 64


def test_render_of_a_seeded_frame_reproduces_it():
    h, w = 16, 16
    K = np.array([[16.0, 0, 8.0], [0, 16.0, 8.0], [0, 0, 1]])
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[..., 0] = 200
    gmap = GaussianMap.empty().extend(seeds_from_depth(rgb, np.full((h, w), 1.0, np.float32), np.eye(4), K, stride=1,
                                                       scale_factor=1.0, opacity=0.9))
    with torch.no_grad():
        out, depth, alpha, _ = gmap.render(torch.eye(4), torch.as_tensor(K, dtype=torch.float32), w, h)
    inner = (slice(3, -3), slice(3, -3))
    assert float(alpha[inner].min()) > 0.95
    assert abs(float(depth[inner].mean()) - 1.0) < 0.02
    assert abs(float(out[inner][..., 0].mean()) - 200 / 255) < 0.03
