"""The compiled CPU rasterizer ("cpp") against the PyTorch backend and the dense reference; build and fallback."""

from __future__ import annotations

import logging

import pytest
import torch

from scanfleet.errors import NativeBuildError
from scanfleet.stages.gaussians import build as native_build
from scanfleet.stages.gaussians import native
from scanfleet.stages.gaussians.rasterize import rasterize
from scanfleet.stages.gaussians.reference import rasterize_dense

WIDTH, HEIGHT = 40, 24  # not a multiple of 16: partial tiles at the right and bottom edges


@pytest.fixture(scope="module", autouse=True)
def compiled_library():
    """Build the library for the current source if needed (a few seconds); skip when no compiler exists."""
    try:
        native_build.build()
    except NativeBuildError as exc:
        pytest.skip(f"compiled rasterizer cannot be built here: {exc}")
    native._library, native._load_failed = None, False  # a fresh load of the built library
    assert native.native_available()


def _scene(n=60, seed=0, opacity_range=(0.1, 1.0), scale_range=(0.02, 0.17), dtype=torch.float64, sh_degree=None):
    """n random Gaussians about 2 m in front of an identity camera (distinct depths: no sort ties)."""
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g, dtype=dtype) * torch.tensor([0.8, 0.5, 0.3], dtype=dtype)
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
    K = torch.tensor([[22.0, 0.0, 20.0], [0.0, 22.0, 12.0], [0.0, 0.0, 1.0]], dtype=dtype)
    return torch.eye(4, dtype=dtype), K


def _weighted_loss(rgb, depth, alpha, depth_weight=1.0):
    """A loss with fixed random weights so every pixel and channel carries gradient."""
    g = torch.Generator().manual_seed(123)  # drawn in float64 either way: the same weights for both precisions
    w_rgb = torch.rand(rgb.shape, generator=g, dtype=torch.float64).to(rgb.dtype)
    w_depth = torch.rand(depth.shape, generator=g, dtype=torch.float64).to(rgb.dtype)
    w_alpha = (torch.rand(alpha.shape, generator=g, dtype=torch.float64) - 0.5).to(rgb.dtype)
    return (rgb * w_rgb).sum() + depth_weight * (depth * w_depth).sum() + (alpha * w_alpha).sum()


def _render_and_grads(params, backend, depth_weight=1.0, **options):
    viewmat, K = _camera(params[0].dtype)
    leaves = [p.clone().requires_grad_(True) for p in params]
    out = rasterize(*leaves, viewmat, K, WIDTH, HEIGHT, backend=backend, **options)
    grads = torch.autograd.grad(_weighted_loss(*out[:3], depth_weight=depth_weight), leaves)
    return out, grads


def _assert_backends_agree(params, rtol=1e-9, **options):
    """cpp and torch backends: same images and the same gradient of every input (float64)."""
    ours, grads_ours = _render_and_grads(params, "cpp", **options)
    ref, grads_ref = _render_and_grads(params, "torch", **options)
    assert ours[3]["backend"] == "cpp" and ref[3]["backend"] == "torch"
    for name, a, b in zip(("rgb", "depth", "alpha"), ours[:3], ref[:3]):
        torch.testing.assert_close(a, b, rtol=rtol, atol=1e-10, msg=f"{name} differs")
    for name, a, b in zip(("means", "quats", "scales", "opacities", "colors"), grads_ours, grads_ref):
        scale = b.abs().max().clamp_min(1e-12)
        assert float((a - b).abs().max() / scale) < 1e-8, f"gradient of {name} differs"
    for key in ("radii", "visible"):
        assert torch.equal(ours[3][key], ref[3][key]), key
    for key in ("tile_pairs", "bbox_pairs", "dropped_pairs"):
        assert ours[3][key] == ref[3][key], key
    return ours


@pytest.mark.parametrize("options", [dict(), dict(tile_size=16), dict(exact_tile_test=False)])
def test_forward_and_every_gradient_match_torch_backend(options):
    out = _assert_backends_agree(_scene(), background=torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64), **options)
    assert float(out[2].detach().max()) > 0.5  # the scene actually covers the image


def test_early_termination_and_clamped_alpha_match():
    params = _scene(n=120, opacity_range=(0.9, 1.0), scale_range=(0.1, 0.4))
    params[3][:12] = 1.0  # alpha clamped at 0.999 near these centres
    out = _assert_backends_agree(params)
    assert float(out[2].detach().max()) > 1 - 2e-4  # some pixels reach the 1e-4 transmittance cut-off


def test_spherical_harmonics_and_dense_reference():
    params = _scene(sh_degree=3)
    params[0][:, 0] += 0.3  # views off-axis so the higher bands matter
    out = _assert_backends_agree(params, sh_degree=3)
    viewmat, K = _camera()
    dense = rasterize_dense(*params, viewmat, K, WIDTH, HEIGHT, sh_degree=3)
    for a, b in zip(out[:3], dense):
        torch.testing.assert_close(a.detach(), b, rtol=1e-9, atol=1e-10)


def test_tile_budget_drops_the_same_pairs():
    params = _scene(n=150, opacity_range=(0.5, 1.0), scale_range=(0.2, 0.4))
    out = _assert_backends_agree(params, max_gaussians_per_tile=10)
    assert out[3]["dropped_pairs"] > 0


def test_float32_close_to_float64_reference():
    params64 = _scene(n=200)
    viewmat, K = _camera(torch.float32)
    ours = rasterize(*[p.float() for p in params64], viewmat, K, WIDTH, HEIGHT, backend="cpp")
    ref = rasterize_dense(*params64, viewmat.double(), K.double(), WIDTH, HEIGHT)
    for a, b in zip(ours[:3], ref):
        assert float((a.double() - b).abs().max()) < 2e-4
    grads32 = _render_and_grads([p.float() for p in params64], "cpp")[1]
    grads64 = _render_and_grads(params64, "cpp")[1]
    for name, a, b in zip(("means", "quats", "scales", "opacities", "colors"), grads32, grads64):
        assert float((a.double() - b).norm() / b.norm()) < 1e-3, name


def test_two_threads_give_the_one_thread_result():
    params = _scene(n=300)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one, grads_one = _render_and_grads(params, "cpp")
        torch.set_num_threads(2)
        two, grads_two = _render_and_grads(params, "cpp")
    finally:
        torch.set_num_threads(threads)
    for a, b in zip(one[:3], two[:3]):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    for a, b in zip(grads_one, grads_two):  # per-thread gradient buffers summed in another order
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


def test_the_backward_with_two_threads_repeats_to_the_last_bit():
    """Which thread sums which tile must not depend on timing (it did with dynamic scheduling: float32 gradients
    then differed between two calls in their last bits, enough to change a whole run with gaussians.threads 2)."""
    params = [p.float() for p in _scene(n=3000, scale_range=(0.02, 0.3))]
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        first = _render_and_grads(params, "cpp")[1]
        for _ in range(4):
            again = _render_and_grads(params, "cpp")[1]
            assert all(torch.equal(a, b) for a, b in zip(first, again))
    finally:
        torch.set_num_threads(threads)


def test_small_training_run_follows_the_torch_backend():
    """Twenty Adam steps fitting a target image: the cpp and torch backends give the same parameters (float64)."""
    target_params = _scene(n=40, seed=5)
    viewmat, K = _camera()
    with torch.no_grad():
        target = rasterize(*target_params, viewmat, K, WIDTH, HEIGHT, backend="torch")[0]
    start = _scene(n=40, seed=6)
    results = {}
    for backend in ("cpp", "torch"):
        means, quats, scales, opac, colors = [p.clone().requires_grad_(True) for p in start]
        opt = torch.optim.Adam([means, quats, scales, opac, colors], lr=1e-3)
        losses = []
        for _ in range(20):
            opt.zero_grad()
            rgb = rasterize(means, quats, scales.abs() + 1e-3, opac.clamp(0.0, 1.0), colors, viewmat, K, WIDTH, HEIGHT,
                            backend=backend)[0]
            loss = (rgb - target).abs().mean()
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
        results[backend] = (losses, [p.detach() for p in (means, quats, scales, opac, colors)])
    assert results["cpp"][0][-1] < results["cpp"][0][0]  # it trains
    for a, b in zip(results["cpp"][0], results["torch"][0]):
        assert abs(a - b) < 1e-9
    for a, b in zip(results["cpp"][1], results["torch"][1]):
        torch.testing.assert_close(a, b, rtol=1e-7, atol=1e-9)


def test_gaussians_behind_or_off_image_and_empty_maps():
    means, quats, scales, opacities, colors = _scene(n=10, dtype=torch.float32)
    viewmat, K = _camera(torch.float32)
    behind = means.clone()
    behind[:, 2] = -behind[:, 2]
    rgb, depth, alpha, info = rasterize(behind, quats, scales, opacities, colors, viewmat, K, WIDTH, HEIGHT, backend="cpp")
    assert float(alpha.abs().max()) == 0.0 and not bool(info["visible"].any())
    off = means.clone().requires_grad_(True)
    with torch.no_grad():
        off[:, 0] += 50.0
    rgb, depth, alpha, info = rasterize(off, quats, scales, opacities, colors, viewmat, K, WIDTH, HEIGHT, backend="cpp")
    (rgb.sum() + alpha.sum()).backward()
    assert float(alpha.detach().max()) == 0.0 and float(off.grad.abs().max()) == 0.0
    empty = [torch.zeros(0, 3), torch.zeros(0, 4), torch.zeros(0, 3), torch.zeros(0), torch.zeros(0, 3)]
    rgb, depth, alpha, info = rasterize(*empty, viewmat, K, WIDTH, HEIGHT, backend="cpp")
    assert rgb.shape == (HEIGHT, WIDTH, 3) and float(alpha.abs().max()) == 0.0


def test_unsupported_inputs_raise_value_error():
    params = _scene(n=4, dtype=torch.float32)
    viewmat, K = _camera(torch.float32)
    with pytest.raises(ValueError, match="tile_size"):
        rasterize(*params, viewmat, K, WIDTH, HEIGHT, backend="cpp", tile_size=4)
    with pytest.raises(ValueError, match="float32 and float64"):
        rasterize(*[p.to(torch.bfloat16) for p in params], viewmat, K, WIDTH, HEIGHT, backend="cpp")


def test_auto_backend_is_cpp_when_built_else_torch_with_one_warning(monkeypatch, caplog):
    params = _scene(n=4, dtype=torch.float32)
    viewmat, K = _camera(torch.float32)
    assert rasterize(*params, viewmat, K, WIDTH, HEIGHT, backend="auto")[3]["backend"] == "cpp"
    assert rasterize(*params, viewmat, K, WIDTH, HEIGHT, backend="auto", tile_size=4)[3]["backend"] == "torch"
    monkeypatch.setattr(native, "_library", None)
    monkeypatch.setattr(native, "_load_failed", True)  # as when no library matches the source
    monkeypatch.setattr(native, "_warned_missing", False)
    with caplog.at_level(logging.WARNING, logger="scanfleet.stages.gaussians.native"):
        for _ in range(3):
            assert rasterize(*params, viewmat, K, WIDTH, HEIGHT, backend="auto")[3]["backend"] == "torch"
    warnings = [r for r in caplog.records if "not built" in r.getMessage()]
    assert len(warnings) == 1 and "scanfleet.stages.gaussians.build" in warnings[0].getMessage()
    with pytest.raises(ValueError, match="not built"):
        rasterize(*params, viewmat, K, WIDTH, HEIGHT, backend="cpp")


def test_build_is_keyed_on_the_source_and_needs_a_compiler(monkeypatch, tmp_path):
    assert native_build.find_library() is not None
    assert native_build.source_key() in native_build.find_library().name
    assert native_build.build() == native_build.find_library()  # already built: nothing to do
    monkeypatch.setattr(native_build, "find_library", lambda: None)
    monkeypatch.setattr(native_build.shutil, "which", lambda name: None)
    monkeypatch.delenv("CXX", raising=False)
    with pytest.raises(NativeBuildError, match="g\\+\\+"):
        native_build.build()


def _wide_map(n=400, seed=1):
    """A GaussianMap spread around the camera (most of it behind or beside the view), float64."""
    from scanfleet.stages.gaussians.model import GaussianMap

    g = torch.Generator().manual_seed(seed)
    means = (torch.rand(n, 3, generator=g, dtype=torch.float64) - 0.5) * torch.tensor([12.0, 8.0, 12.0], dtype=torch.float64)
    scales = 0.01 + 0.3 * torch.rand(n, 3, generator=g, dtype=torch.float64)
    quats = torch.randn(n, 4, generator=g, dtype=torch.float64)
    opac = 0.2 + 0.8 * torch.rand(n, generator=g, dtype=torch.float64)
    colors = torch.rand(n, 3, generator=g, dtype=torch.float64)
    gmap = GaussianMap.from_activated(means.float(), scales.float(), quats.float(), opac.float(), colors.float())
    return GaussianMap(*[t.double() for t in gmap.parameters().values()], sh_degree=0)


def test_frustum_cull_keeps_the_image_and_the_gradients():
    gmap = _wide_map()
    viewmat, K = _camera()
    ids = native.cull_frustum(gmap.means, gmap.log_scales, viewmat, K, WIDTH, HEIGHT, 0.05, 12.0)
    assert 0 < len(ids) < len(gmap) // 2  # it culls most of this map
    monkey_ids = None
    lib, failed = native._library, native._load_failed
    try:  # the PyTorch fallback gives the same ids
        native._library, native._load_failed = None, True
        monkey_ids = native.cull_frustum(gmap.means, gmap.log_scales, viewmat, K, WIDTH, HEIGHT, 0.05, 12.0)
    finally:
        native._library, native._load_failed = lib, failed
    assert torch.equal(ids, monkey_ids)
    outs, grads = [], []
    for cull in (True, False):
        for p in gmap.parameters().values():
            p.grad = None
        rgb, depth, alpha, info = gmap.render(viewmat, K, WIDTH, HEIGHT, backend="cpp", cull=cull)
        _weighted_loss(rgb, depth, alpha).backward()
        outs.append((rgb.detach(), depth.detach(), alpha.detach(), info["radii"], info["visible_ids"]))
        grads.append([p.grad.clone() for p in gmap.parameters().values() if p.grad is not None])
    for a, b in zip(*outs):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-12)
    for a, b in zip(*grads):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-12)


def test_render_with_an_extra_map_equals_the_joined_map():
    gmap, extra = _wide_map(300, seed=2), _wide_map(200, seed=3)
    viewmat, K = _camera()
    with torch.no_grad():
        both = gmap.render(viewmat, K, WIDTH, HEIGHT, backend="cpp", extra=extra)
        joined = gmap.extend_map(extra).render(viewmat, K, WIDTH, HEIGHT, backend="cpp")
    for a, b in zip(both[:3], joined[:3]):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-12)
    assert torch.equal(both[3]["radii"], joined[3]["radii"])
