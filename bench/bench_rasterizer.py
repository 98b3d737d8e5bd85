"""Forward + backward timing of the Gaussian rasterizer: compiled CPU backend vs the PyTorch one, same run.

Run:  .venv/bin/python bench/bench_rasterizer.py [--repeats 5] [--threads 2] [--quick]

Scene: Gaussians scattered on three planes in front of the camera (a back wall at 3 m, a floor, a
slanted box face at 1.5-2 m), scales 1-3 cm, opacities 0.3-1, random colours; 60 degree horizontal
field of view. Each figure is the median of --repeats runs of rasterize + loss.backward(); the two
backends are timed in alternation (cpp, torch, cpp, torch, ...) so that load from other processes on a
shared machine hits both alike, and "cpp / torch" is the ratio of their pairs/s (> 1: cpp faster).

Pair counts, stated honestly:
- "alpha>=1/255": (pixel, Gaussian) pairs whose alpha is at least 1/255 with no early termination
  (what a per-pixel pair list without termination composites); computed once per scene. Throughput
  ("M pairs/s") is these pairs per second of forward + backward, for either backend alike.
- "evaluated": pairs the torch backend actually computes (pixels of a tile x Gaussians of its chunks,
  padding included, up to the point where every pixel of the tile has terminated).
"autograd" is the same tiled image model differentiated by plain autograd (no custom backward, no chunks,
no early exit), to show what the torch backend's hand-written backward buys; "dense" is the
every-pixel-every-Gaussian reference where it fits in memory.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import math
import statistics
import time

import torch

from scanfleet.stages.gaussians.native import native_available
from scanfleet.stages.gaussians.rasterize import rasterize
from scanfleet.stages.gaussians.reference import rasterize_dense

rz = importlib.import_module("scanfleet.stages.gaussians.rasterize")  # the module, not the function
log = logging.getLogger("bench_rasterizer")

DENSE_BYTES_PER_PAIR = 64  # measured: the dense reference keeps ~16 (H, W, N) float32 tensors for backward


def make_scene(n: int, seed: int = 0, device: str = "cpu"):
    """n Gaussians on three planes in front of a camera at the origin looking along +z (OpenCV)."""
    g = torch.Generator().manual_seed(seed)
    third = n // 3
    sizes = [third, third, n - 2 * third]
    pts = []
    # Back wall z = 3 m, 4 m x 3 m.
    u, v = torch.rand(sizes[0], generator=g), torch.rand(sizes[0], generator=g)
    pts.append(torch.stack([(u - 0.5) * 4.0, (v - 0.5) * 3.0, torch.full_like(u, 3.0)], 1))
    # Floor y = 0.9 m (below the camera; y is down), z from 1 to 3 m.
    u, v = torch.rand(sizes[1], generator=g), torch.rand(sizes[1], generator=g)
    pts.append(torch.stack([(u - 0.5) * 4.0, torch.full_like(u, 0.9), 1.0 + 2.0 * v], 1))
    # Slanted box face, about 0.8 m x 0.8 m, z 1.5 to 2 m.
    u, v = torch.rand(sizes[2], generator=g), torch.rand(sizes[2], generator=g)
    pts.append(torch.stack([-0.6 + 0.8 * u, -0.2 + 0.8 * v, 1.5 + 0.5 * u], 1))
    means = torch.cat(pts)
    scales = 0.01 + 0.02 * torch.rand(n, 3, generator=g)
    scales[:, 2] *= 0.3  # flattish splats
    quats = torch.randn(n, 4, generator=g)
    opac = 0.3 + 0.7 * torch.rand(n, generator=g)
    colors = torch.rand(n, 3, generator=g)
    return [t.to(device) for t in (means, quats, scales, opac, colors)]


def camera(width: int, height: int, device: str = "cpu"):
    """Identity view (camera at origin, OpenCV axes) and K for a 60 degree horizontal field of view."""
    f = (width / 2.0) / math.tan(math.radians(30.0))
    K = torch.tensor([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]], device=device)
    return torch.eye(4, device=device), K


def time_fwd_bwd(render, params, repeats: int, sync=None) -> tuple[float, float]:
    """(median, best) seconds of render() + backward of loss = sum(rgb) + 0.1 sum(depth) + sum(alpha), after a warm-up."""
    times = []
    for _ in range(repeats + 1):
        for p in params:
            p.grad = None
        t0 = time.perf_counter()
        rgb, depth, alpha = render()[:3]
        loss = rgb.sum() + 0.1 * depth.sum() + alpha.sum()
        loss.backward()
        if sync:
            sync()
        times.append(time.perf_counter() - t0)
    return statistics.median(times[1:]), min(times[1:])  # the first run warms up


def significant_pairs(params, viewmat, K, width, height, tile_size: int = 8) -> int:
    """Exact count of (pixel, Gaussian) pairs with alpha >= 1/255, ignoring termination (no compositing)."""
    with torch.no_grad():
        proj = rz.project_gaussians(*params, None, viewmat, K, width, height, 0.05, 10.0)
        plan = rz.build_tile_plan(proj, width, height, tile_size, None, True)
        coef = rz._pair_tables(proj.packed, plan)[0][:-1]  # drop the padding row
        basis = rz._pixel_basis(tile_size, coef.dtype, coef.device)
        ts = tile_size
        rows = torch.arange(plan.tiles_y * ts)
        cols = torch.arange(plan.tiles_x * ts)
        on_image = (rows[:, None] < height) & (cols[None, :] < width)
        on_image = on_image.reshape(plan.tiles_y, ts, plan.tiles_x, ts).permute(0, 2, 1, 3).reshape(-1, ts * ts)
        total = 0
        for i in range(0, len(plan.pair_tile), 8192):
            alpha = torch.exp((coef[i:i + 8192] @ basis).clamp_(min=-20.0)).clamp_(max=rz.MAX_ALPHA)
            total += int(((alpha >= rz.ALPHA_THRESHOLD) & on_image[plan.pair_tile[i:i + 8192]]).sum())
    return total


def rasterize_tiles_autograd(means, quats, scales, opacities, colors, viewmat, K, width, height, tile_size=8):
    """The same tiled image model with plain autograd (no custom backward, no chunking or early exit): for timing only."""
    proj = rz.project_gaussians(means, quats, scales, opacities, colors, None, viewmat, K, width, height, 0.05, 10.0)
    plan = rz.build_tile_plan(proj, width, height, tile_size, None, True)
    coef, feat, _, _, _ = rz._pair_tables(proj.packed, plan)
    basis = rz._pixel_basis(tile_size, coef.dtype, coef.device)
    n_tiles, n_pix = plan.tiles_x * plan.tiles_y, tile_size * tile_size
    order = torch.argsort(plan.tile_counts, descending=True)
    counts = plan.tile_counts[order].tolist()
    acc_tiles, t_tiles, tile_ids = [], [], []
    group = rz._auto_tile_group(tile_size, 32)
    for g0 in range(0, sum(c > 0 for c in counts), group):
        tiles = order[g0:g0 + group]
        slots = torch.arange(counts[g0])
        index = torch.where(slots[None] < plan.tile_counts[tiles][:, None], plan.tile_offsets[tiles][:, None] + slots[None],
                            coef.shape[0] - 1)
        log_alpha = coef[index] @ basis  # (A, L, P)
        alpha = torch.exp(log_alpha.clamp(min=-12.0))
        alpha = torch.where(alpha >= rz.ALPHA_THRESHOLD, alpha, torch.zeros_like(alpha)).clamp(max=rz.MAX_ALPHA)
        keep = (torch.cumprod(1 - alpha, dim=1) > rz.TRANSMITTANCE_EPS).detach()
        alpha = alpha * keep
        t_after = torch.cumprod(1 - alpha, dim=1)
        t_before = torch.cat([torch.ones_like(t_after[:, :1]), t_after[:, :-1]], dim=1)
        acc_tiles.append(torch.bmm((alpha * t_before).transpose(1, 2), feat[index]))
        t_tiles.append(t_after[:, -1])
        tile_ids.append(tiles)
    ids = torch.cat(tile_ids)
    acc = torch.zeros(n_tiles, n_pix, 4).index_copy(0, ids, torch.cat(acc_tiles))
    t_final = torch.ones(n_tiles, n_pix).index_copy(0, ids, torch.cat(t_tiles))
    rgb_depth = rz._tiles_to_image(acc, plan)
    alpha_img = 1 - rz._tiles_to_image(t_final, plan)
    depth = torch.where(alpha_img > 0, rgb_depth[..., 3] / alpha_img.clamp_min(1e-10), torch.zeros_like(alpha_img))
    return rgb_depth[..., :3], depth, alpha_img


def time_alternating(renders: dict, params, repeats: int) -> dict[str, tuple[float, float]]:
    """{name: (median, best) seconds} of each render's forward + backward, the renders timed in turn each repeat."""
    times = {name: [] for name in renders}
    for _ in range(repeats + 1):
        for name, render in renders.items():
            times[name].append(_one_run(render, params))
    return {name: (statistics.median(t[1:]), min(t[1:])) for name, t in times.items()}  # the first run warms up


def _one_run(render, params) -> float:
    """Seconds of one render() + backward of loss = sum(rgb) + 0.1 sum(depth) + sum(alpha)."""
    for p in params:
        p.grad = None
    t0 = time.perf_counter()
    rgb, depth, alpha = render()[:3]
    (rgb.sum() + 0.1 * depth.sum() + alpha.sum()).backward()
    return time.perf_counter() - t0


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--quick", action="store_true", help="only 160x120 with 10k Gaussians")
    parser.add_argument("--tile-size", type=int, default=8)
    parser.add_argument("--chunk-size", type=int, default=32)
    parser.add_argument("--tile-group", type=int, default=None)
    parser.add_argument("--no-reference", action="store_true", help="skip the autograd and dense columns")
    parser.add_argument("--dense-limit-gb", type=float, default=4.0, help="skip the dense reference above this estimate")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    torch.set_num_threads(args.threads)
    have_cpp = native_available()
    log.info("torch %s, %d threads, repeats %d, compiled backend: %s", torch.__version__, torch.get_num_threads(), args.repeats,
             "built" if have_cpp else "NOT BUILT (python -m scanfleet.stages.gaussians.build)")
    # (width, height, N); the first row is small enough for the dense reference to fit in memory.
    configs = [(160, 120, 2_000), (160, 120, 10_000)]
    if not args.quick:
        configs += [(160, 120, 50_000), (320, 240, 10_000), (320, 240, 50_000)]
    opts = dict(tile_size=args.tile_size, chunk_size=args.chunk_size, tile_group=args.tile_group)
    header = (f"{'image':>8} {'N':>6} | {'cpp ms':>7} {'torch ms':>9} | {'M pairs/s cpp':>13} {'torch':>6} | {'cpp / torch':>11} | "
              f"{'autograd':>8} {'dense ms':>9} | {'alpha>=1/255':>12} {'evaluated':>10} | {'gsplat ms':>9}")
    log.info(header)
    log.info("-" * len(header))
    for width, height, n in configs:
        viewmat, K = camera(width, height)
        params = make_scene(n)
        for p in params:
            p.requires_grad_(True)
        with torch.no_grad():
            info = rasterize(*params, viewmat, K, width, height, backend="torch", collect_stats=True, **opts)[3]
        sig = significant_pairs(params, viewmat, K, width, height)
        renders = {"torch": lambda: rasterize(*params, viewmat, K, width, height, backend="torch", **opts)}
        if have_cpp:
            renders = {"cpp": lambda: rasterize(*params, viewmat, K, width, height, backend="cpp", tile_size=args.tile_size),
                       **renders}
        timed = time_alternating(renders, params, args.repeats)
        t_torch = timed["torch"][0]
        if have_cpp:
            t_cpp = timed["cpp"][0]
            cpp_txt = f"{t_cpp * 1e3:7.1f} {t_torch * 1e3:9.1f} | {sig / t_cpp / 1e6:13.1f} {sig / t_torch / 1e6:6.1f} | {t_torch / t_cpp:10.1f}x"
        else:
            cpp_txt = f"{'-':>7} {t_torch * 1e3:9.1f} | {'-':>13} {sig / t_torch / 1e6:6.1f} | {'-':>11}"
        ref_txt = f"{'-':>8} {'-':>9}"
        if not args.no_reference:
            t_auto = statistics.median(_one_run(lambda: rasterize_tiles_autograd(*params, viewmat, K, width, height, args.tile_size),
                                                params) for _ in range(max(1, args.repeats // 2)))
            dense_bytes = DENSE_BYTES_PER_PAIR * width * height * n
            if dense_bytes <= args.dense_limit_gb * 1024**3:
                t_dense = _one_run(lambda: rasterize_dense(*params, viewmat, K, width, height), params)
                ref_txt = f"{t_auto * 1e3:8.1f} {t_dense * 1e3:9.1f}"
            else:
                ref_txt = f"{t_auto * 1e3:8.1f} {'> %.0f GB' % (dense_bytes / 1024**3):>9}"
        gs_txt = f"{'no CUDA':>9}"
        if torch.cuda.is_available() and rz.gsplat_available():
            cuda_params = [p.detach().cuda().requires_grad_(True) for p in params]
            vm_c, K_c = viewmat.cuda(), K.cuda()
            t_gs, _ = time_fwd_bwd(lambda: rasterize(*cuda_params, vm_c, K_c, width, height, backend="gsplat"), cuda_params,
                                args.repeats, sync=torch.cuda.synchronize)
            gs_txt = f"{t_gs * 1e3:9.2f}"
        log.info(f"{width}x{height:<4} {n:>6} | {cpp_txt} | {ref_txt} | {sig:>12,} {info['evaluated_pairs']:>10,} | {gs_txt}")
    if not torch.cuda.is_available():
        log.info("gsplat column: no CUDA device here, gsplat not timed")
    log.info("dense column '> X GB': skipped, the naive reference would need about X GB (%d bytes per pixel x Gaussian)",
             DENSE_BYTES_PER_PAIR)


if __name__ == "__main__":
    main()
