"""The tiled PyTorch rasterizer against the dense reference; culling, empty maps, input checks, gsplat."""

from __future__ import annotations

import math

import pytest
import torch

from scanfleet.stages.gaussians.native import native_available
from scanfleet.stages.gaussians.rasterize import gsplat_available, rasterize
from scanfleet.stages.gaussians.reference import rasterize_dense

WIDTH, HEIGHT = 24, 16


def _scene(n=30, seed=0, opacity_range=(0.1, 1.0), scale_range=(0.02, 0.17), dtype=torch.float64, sh_degree=None):
    """n random Gaussians about 2 m in front of an identity camera."""
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g, dtype=dtype) * torch.tensor([0.5, 0.4, 0.3], dtype=dtype)
    means[:, 2] += 2.0
    quats = torch.randn(n, 4, generator=g, dtype=dtype)
    scales = scale_range[0] + (scale_range[1] - scale_range[0]) * torch.rand(n, 3, generator=g, dtype=dtype)
    lo, hi = opacity_range
    opacities = lo + (hi - lo) * torch.rand(n, generator=g, dtype=dtype)
    if sh_degree is None:
        colors = torch.rand(n, 3, generator=g, dtype=dtype)
    else:
        colors = 0.5 * torch.randn(n, (sh_degree + 1) ** 2, 3, generator=g, dtype=dtype)
    return [means, quats, scales, opacities, colors]


def _camera(dtype=torch.float64):
    K = torch.tensor([[20.0, 0.0, 12.0], [0.0, 20.0, 8.0], [0.0, 0.0, 1.0]], dtype=dtype)
    return torch.eye(4, dtype=dtype), K


def _weighted_loss(rgb, depth, alpha):
    """A loss with fixed random weights so every pixel and channel carries gradient."""
    g = torch.Generator().manual_seed(123)
    w_rgb = torch.rand(rgb.shape, generator=g, dtype=rgb.dtype)
    w_depth = torch.rand(depth.shape, generator=g, dtype=rgb.dtype)
    w_alpha = torch.rand(alpha.shape, generator=g, dtype=rgb.dtype) - 0.5
    return (rgb * w_rgb).sum() + (depth * w_depth).sum() + (alpha * w_alpha).sum()


def _compare(params, options, sh_degree=None, background=None, rtol=1e-9):
    viewmat, K = _camera(params[0].dtype)
    params = [p.clone().requires_grad_(True) for p in params]
    ours = rasterize(*params, viewmat, K, WIDTH, HEIGHT, backend="torch", background=background, sh_degree=sh_degree, **options)
    ref = rasterize_dense(*params, viewmat, K, WIDTH, HEIGHT, background=background, sh_degree=sh_degree)
    for name, a, b in zip(("rgb", "depth", "alpha"), ours[:3], ref):
        assert a.shape == b.shape, name
        torch.testing.assert_close(a, b, rtol=rtol, atol=1e-10, msg=f"{name} differs")
    grads_ours = torch.autograd.grad(_weighted_loss(*ours[:3]), params)
    grads_ref = torch.autograd.grad(_weighted_loss(*ref), params)
    for name, a, b in zip(("means", "quats", "scales", "opacities", "colors"), grads_ours, grads_ref):
        scale = b.abs().max().clamp_min(1e-12)
        assert float((a - b).abs().max() / scale) < 1e-8, f"gradient of {name} differs"
    return ours


TILINGS = [
    dict(),
    dict(tile_size=8, chunk_size=4, tile_group=2),
    dict(tile_size=4, chunk_size=3, tile_group=5, exact_tile_test=False),
    dict(tile_size=4, chunk_size=3),  # one group of all tiles: exercises compaction after termination
]


@pytest.mark.parametrize("options", TILINGS)
def test_forward_and_gradients_match_dense_reference(options):
    out = _compare(_scene(), options, background=torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64))
    assert float(out[2].detach().max()) > 0.5  # the scene actually covers the image


@pytest.mark.parametrize("options", TILINGS)
def test_early_termination_matches_dense_reference(options):
    params = _scene(n=80, opacity_range=(0.9, 1.0), scale_range=(0.1, 0.4))
    params[3][:12] = 1.0  # alpha clamped at 0.999 near these centres
    out = _compare(params, options)
    assert float(out[2].detach().max()) > 1 - 2e-4  # some pixels reach the 1e-4 transmittance cut-off


def test_spherical_harmonics_match_dense_reference():
    params = _scene(sh_degree=3)
    params[0][:, 0] += 0.3  # views off-axis so the higher bands matter
    _compare(params, dict(tile_size=8, chunk_size=8), sh_degree=3)


def test_float32_close_to_float64_reference():
    params64 = _scene()
    viewmat, K = _camera(torch.float32)
    ours = rasterize(*[p.float() for p in params64], viewmat, K, WIDTH, HEIGHT, backend="torch")
    ref = rasterize_dense(*params64, viewmat.double(), K.double(), WIDTH, HEIGHT)
    for a, b in zip(ours[:3], ref):
        assert float((a.double() - b).abs().max()) < 2e-4


def test_gaussians_behind_camera_or_beyond_far_are_culled():
    means, quats, scales, opacities, colors = _scene(n=10)
    behind = means.clone()
    behind[:, 2] = -behind[:, 2]  # all behind the camera
    viewmat, K = _camera()
    rgb, depth, alpha, info = rasterize(behind, quats, scales, opacities, colors, viewmat, K, WIDTH, HEIGHT)
    assert float(alpha.abs().max()) == 0.0 and float(rgb.abs().max()) == 0.0
    assert not bool(info["visible"].any())
    far = means.clone()
    far[:, 2] = 20.0
    alpha_far = rasterize(far, quats, scales, opacities, colors, viewmat, K, WIDTH, HEIGHT, far=10.0)[2]
    assert float(alpha_far.max()) == 0.0
    # Mixed: only the ones in front are drawn, and they are reported visible.
    mixed = torch.cat([means[:5], behind[5:]])
    info = rasterize(mixed, quats, scales, opacities, colors, viewmat, K, WIDTH, HEIGHT)[3]
    assert info["visible"][5:].sum() == 0 and info["visible"][:5].sum() > 0
    assert (info["radii"][info["visible"]] > 0).all()


def test_empty_map_gives_background_and_zero_alpha():
    empty = [torch.zeros(0, 3), torch.zeros(0, 4), torch.zeros(0, 3), torch.zeros(0), torch.zeros(0, 3)]
    viewmat, K = _camera(torch.float32)
    bg = torch.tensor([0.2, 0.4, 0.6])
    rgb, depth, alpha, info = rasterize(*empty, viewmat, K, WIDTH, HEIGHT, background=bg)
    assert rgb.shape == (HEIGHT, WIDTH, 3) and depth.shape == (HEIGHT, WIDTH) and alpha.shape == (HEIGHT, WIDTH)
    torch.testing.assert_close(rgb, bg.expand(HEIGHT, WIDTH, 3))
    assert float(alpha.abs().max()) == 0.0 and float(depth.abs().max()) == 0.0
    assert info["radii"].shape == (0,)


def test_gaussians_all_off_image_give_background():
    means, quats, scales, opacities, colors = _scene(n=5, dtype=torch.float32)
    means[:, 0] += 50.0  # far to the right, outside the field of view
    viewmat, K = _camera(torch.float32)
    for p in (means, opacities, colors):
        p.requires_grad_(True)
    rgb, depth, alpha, info = rasterize(means, quats, scales, opacities, colors, viewmat, K, WIDTH, HEIGHT)
    assert float(alpha.detach().max()) == 0.0
    (rgb.sum() + alpha.sum()).backward()
    assert float(means.grad.abs().max()) == 0.0


def test_input_checks_raise_value_error():
    params = _scene(n=4, dtype=torch.float32)
    viewmat, K = _camera(torch.float32)
    bad_cases = [
        (0, torch.zeros(4, 2)),  # means (N, 2)
        (1, torch.zeros(3, 4)),  # quats wrong N
        (3, torch.full((4,), 1.5)),  # opacity above 1
        (4, torch.zeros(4, 4)),  # colours (N, 4)
        (0, torch.full((4, 3), float("nan"))),  # NaN means
    ]
    for index, value in bad_cases:
        args = list(params)
        args[index] = value
        with pytest.raises(ValueError):
            rasterize(*args, viewmat, K, WIDTH, HEIGHT)
    with pytest.raises(ValueError, match="viewmat"):
        rasterize(*params, torch.eye(3), K, WIDTH, HEIGHT)
    with pytest.raises(ValueError, match="backend"):
        rasterize(*params, viewmat, K, WIDTH, HEIGHT, backend="vulkan")
    with pytest.raises(ValueError, match="near"):
        rasterize(*params, viewmat, K, WIDTH, HEIGHT, near=2.0, far=1.0)
    with pytest.raises(ValueError, match="sh"):
        rasterize(*params, viewmat, K, WIDTH, HEIGHT, sh_degree=1)  # (N, 3) colours are not SH
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="gsplat"):
            rasterize(*params, viewmat, K, WIDTH, HEIGHT, backend="gsplat")


def test_auto_backend_on_cpu_is_the_compiled_one_when_built_else_torch():
    params = _scene(n=4, dtype=torch.float32)
    viewmat, K = _camera(torch.float32)
    expected = "cpp" if native_available() else "torch"
    assert rasterize(*params, viewmat, K, WIDTH, HEIGHT, backend="auto")[3]["backend"] == expected


def test_tile_budget_keeps_nearest():
    params = _scene(n=60, opacity_range=(0.5, 1.0), scale_range=(0.2, 0.4), dtype=torch.float32)
    viewmat, K = _camera(torch.float32)
    full = rasterize(*params, viewmat, K, WIDTH, HEIGHT)
    capped = rasterize(*params, viewmat, K, WIDTH, HEIGHT, max_gaussians_per_tile=10)
    assert capped[3]["dropped_pairs"] > 0 and full[3]["dropped_pairs"] == 0
    assert float(capped[2].mean()) <= float(full[2].mean()) + 1e-6


@pytest.mark.skipif(not (torch.cuda.is_available() and gsplat_available()), reason="needs CUDA and gsplat")
def test_torch_and_gsplat_backends_agree_on_cuda():
    params = [p.float().cuda() for p in _scene(n=200, seed=3)]
    viewmat, K = [t.float().cuda() for t in _camera()]
    width, height = 64, 48
    K = K.clone()
    K[0, 2], K[1, 2] = width / 2.0, height / 2.0
    grads = []
    outs = []
    for backend in ("torch", "gsplat"):
        leaves = [p.clone().requires_grad_(True) for p in params]
        rgb, depth, alpha, _ = rasterize(*leaves, viewmat, K, width, height, backend=backend)
        outs.append((rgb, depth, alpha))
        (rgb.sum() + alpha.sum() + 0.1 * depth.sum()).backward()
        grads.append([p.grad for p in leaves])
    for a, b in zip(outs[0], outs[1]):
        assert float((a - b).abs().max()) < 1e-3
    for name, a, b in zip(("means", "quats", "scales", "opacities", "colors"), *grads):
        assert float((a - b).abs().max() / b.abs().max().clamp_min(1e-6)) < 1e-2, name
    assert math.isfinite(float(outs[0][0].sum()))
