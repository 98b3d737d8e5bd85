"""Forward + backward timing of the Gaussian rasterizer (torch backend, dense reference, gsplat where CUDA exists).

Run:  .venv/bin/python bench/bench_rasterizer.py [--repeats 5] [--threads 2] [--quick]

Scene: Gaussians scattered on three planes in front of the camera (a back wall at 3 m, a floor, a
slanted box face at 1.5-2 m), scales 1-3 cm, opacities 0.3-1, random colours; 60 degree horizontal
field of view. Each figure is the median of --repeats runs of rasterize + loss.backward().

Pair counts, stated honestly:
- "evaluated": (pixel, Gaussian) pairs the torch backend actually computes: for every chunk it
  processes, pixels of the tile x Gaussians in the chunk (padding slots included), i.e. pixels x
  Gaussians whose alpha >= 1/255 ellipse overlaps the pixel's tile, up to the point where every pixel
  of the tile has terminated.
- "alpha>=1/255": pairs whose alpha is at least 1/255 with no early termination (what a
  per-pixel pair list without termination, like the NOTES.md prototype, composites); computed once with
  the dense reference where it fits, else with the torch backend and termination switched off.
- "composited": pairs that actually enter the compositing (alpha >= 1/255, before termination).
Throughput is given as alpha>=1/255 pairs per second of forward+backward (comparable to the NOTES.md
prototype's 1.5 M pairs/s) and as evaluated pairs per second.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import math
import statistics
import time

import torch

from scanfleet.stages.gaussians.rasterize import rasterize
from scanfleet.stages.gaussians.reference import rasterize_dense

rz = importlib.import_module("scanfleet.stages.gaussians.rasterize")  # the module, not the function
log = logging.getLogger("bench_rasterizer")

DENSE_MEMORY_LIMIT_BYTES = 6 * 1024**3  # the dense reference keeps ~12 (H, W, N) float32 tensors for backward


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


def time_fwd_bwd(render, params, repeats: int, sync=None) -> float:
    """Median seconds of render() + backward of a fixed random-weighted loss."""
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
    return statistics.median(times[1:])  # first run warms up


def significant_pairs(params, viewmat, K, width, height) -> int:
    """Pairs with alpha >= 1/255 (no termination), counted with the torch backend and termination disabled."""
    saved = rz.TRANSMITTANCE_EPS
    rz.TRANSMITTANCE_EPS = -1.0
    try:
        with torch.no_grad():
            info = rasterize(*params, viewmat, K, width, height, backend="torch", collect_stats=True)[3]
    finally:
        rz.TRANSMITTANCE_EPS = saved
    return info["composited_pairs"]


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--quick", action="store_true", help="only 160x120 with 10k Gaussians")
    parser.add_argument("--tile-size", type=int, default=16)
    parser.add_argument("--chunk-size", type=int, default=32)
    parser.add_argument("--tile-group", type=int, default=64)
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    torch.set_num_threads(args.threads)
    log.info("torch %s, %d threads, repeats %d", torch.__version__, torch.get_num_threads(), args.repeats)
    sizes = [(160, 120)] if args.quick else [(160, 120), (320, 240)]
    counts = [10_000] if args.quick else [10_000, 50_000]
    opts = dict(tile_size=args.tile_size, chunk_size=args.chunk_size, tile_group=args.tile_group)
    header = (f"{'image':>8} {'N':>6} | {'torch ms':>9} | {'dense ms':>9} {'ratio':>6} | {'alpha>=1/255':>12} "
              f"{'evaluated':>10} {'composited':>10} | {'M sig/s':>8} {'M eval/s':>8} | {'gsplat ms':>9}")
    log.info(header)
    log.info("-" * len(header))
    for width, height in sizes:
        viewmat, K = camera(width, height)
        for n in counts:
            params = make_scene(n)
            for p in params:
                p.requires_grad_(True)
            with torch.no_grad():
                info = rasterize(*params, viewmat, K, width, height, backend="torch", collect_stats=True, **opts)[3]
            sig = significant_pairs(params, viewmat, K, width, height)
            t_torch = time_fwd_bwd(lambda: rasterize(*params, viewmat, K, width, height, backend="torch", **opts), params, args.repeats)
            dense_bytes = 12 * width * height * n * 4
            if dense_bytes <= DENSE_MEMORY_LIMIT_BYTES:
                t_dense = time_fwd_bwd(lambda: rasterize_dense(*params, viewmat, K, width, height), params, max(1, args.repeats // 2))
                dense_txt = f"{t_dense * 1e3:9.1f} {t_dense / t_torch:6.1f}"
            else:
                dense_txt = f"{'skipped':>9} {'-':>6}"
                log.debug("dense reference skipped at %dx%d N=%d: needs about %.1f GB", width, height, n, dense_bytes / 1e9)
            gs_txt = f"{'no CUDA':>9}"
            if torch.cuda.is_available() and rz.gsplat_available():
                cuda_params = [p.detach().cuda().requires_grad_(True) for p in params]
                vm_c, K_c = viewmat.cuda(), K.cuda()
                t_gs = time_fwd_bwd(lambda: rasterize(*cuda_params, vm_c, K_c, width, height, backend="gsplat"), cuda_params,
                                    args.repeats, sync=torch.cuda.synchronize)
                gs_txt = f"{t_gs * 1e3:9.2f}"
            log.info(
                f"{width}x{height:<4} {n:>6} | {t_torch * 1e3:9.1f} | {dense_txt} | {sig:>12,} {info['evaluated_pairs']:>10,} "
                f"{info['composited_pairs']:>10,} | {sig / t_torch / 1e6:8.2f} {info['evaluated_pairs'] / t_torch / 1e6:8.2f} | {gs_txt}"
            )
    if not torch.cuda.is_available():
        log.info("gsplat column: no CUDA device here, gsplat not timed")
    log.info("dense reference 'skipped': its (H, W, N) tensors would exceed %.0f GB", DENSE_MEMORY_LIMIT_BYTES / 1024**3)


if __name__ == "__main__":
    main()
