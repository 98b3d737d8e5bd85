"""The compiled CPU backend of rasterize() ("cpp"): ctypes bindings of native/tile_raster.cpp and its autograd Functions.

Same image model, arguments and outputs as the PyTorch backend (rasterize.py's docstring). The C++ side does
the EWA projection (forward and backward), the tile binning and the compositing (forward and backward);
SH evaluation and the packing of per-Gaussian rows stay in PyTorch autograd, so gradients reach every
input, and ``info["means2d"]`` can ``retain_grad()`` as with the PyTorch backend.

The library is built by ``python -m scanfleet.stages.gaussians.build`` (``make setup`` does it). When it
is missing, ``native_available()`` is False and rasterize(backend="auto") uses the PyTorch backend after
one warning that says how to build it.
"""

from __future__ import annotations

import ctypes
import logging
import threading
from dataclasses import dataclass

import torch

from scanfleet.stages.gaussians.sh import evaluate_sh

log = logging.getLogger(__name__)

_lock = threading.Lock()
_library: ctypes.CDLL | None = None
_load_failed = False
_warned_missing = False

ABI_VERSION = 5  # sf_abi_version() of native/tile_raster.cpp
NATIVE_TILE_SIZES = (8, 16)  # a tile row is one or two vectors of 8 float lanes
_P = ctypes.c_void_p
_I64 = ctypes.c_int64
_INT = ctypes.c_int


def _declare(lib: ctypes.CDLL) -> None:
    """Set argument types of every exported function (both precisions)."""
    for suffix, real in (("f32", ctypes.c_float), ("f64", ctypes.c_double)):
        getattr(lib, f"sf_project_forward_{suffix}").argtypes = [_I64, _P, _P, _P, _P, _P, _P, _INT, _INT, real, real, _P, _P, _P, _P, _INT]
        getattr(lib, f"sf_project_backward_{suffix}").argtypes = [_I64, _P, _P, _P, _P, _P, _INT, _INT, _P, _P, _P, _P, _P, _INT]
        fn = getattr(lib, f"sf_bin_tiles_{suffix}")
        fn.argtypes = [_I64, _P, _P, _INT, _INT, _INT, _INT, _INT, _INT, _I64, _I64, _P, _P, _P, _P]
        fn.restype = _I64
        getattr(lib, f"sf_composite_forward_{suffix}").argtypes = [_INT, _INT, _INT, _INT, _INT, _I64, _P, _P, _P, _P, _P, _P, _P, _P, _INT]
        getattr(lib, f"sf_composite_backward_{suffix}").argtypes = [_INT, _INT, _INT, _INT, _INT, _I64, _P, _P, _P, _P, _P, _P, _P, _P, _P, _INT]
        fn = getattr(lib, f"sf_cull_frustum_{suffix}")
        fn.argtypes = [_I64, _P, _P, _P, _P, _INT, _INT, real, real, _P]
        fn.restype = _I64
    lib.sf_bbox_pairs.argtypes = [_I64, _P, _INT]
    lib.sf_bbox_pairs.restype = _I64
    lib.sf_abi_version.restype = _INT
    if lib.sf_abi_version() != ABI_VERSION:
        raise AttributeError(f"library ABI {lib.sf_abi_version()}, expected {ABI_VERSION}")


def load_library() -> ctypes.CDLL | None:
    """The loaded library for the current source, or None when it is not built (or fails to load)."""
    global _library, _load_failed
    if _library is not None or _load_failed:
        return _library
    # imported here, not at module level, so that `python -m scanfleet.stages.gaussians.build` runs cleanly
    from scanfleet.stages.gaussians import build as native_build

    with _lock:
        if _library is None and not _load_failed:
            path = native_build.find_library()
            if path is None:
                _load_failed = True
                return None
            try:
                lib = ctypes.CDLL(str(path))
                _declare(lib)
            except (OSError, AttributeError) as exc:
                log.warning("compiled rasterizer %s does not load (%s); rebuild it with "
                            "`python -m scanfleet.stages.gaussians.build --force`", path, exc)
                _load_failed = True
                return None
            _library = lib
    return _library


def native_available() -> bool:
    """True when the compiled CPU rasterizer for the current source is built and loads."""
    return load_library() is not None


def warn_missing_once() -> None:
    """One warning per process that the PyTorch fallback is used, and how to build the compiled backend."""
    global _warned_missing
    if not _warned_missing:
        _warned_missing = True
        log.warning("compiled CPU rasterizer not built: using the PyTorch backend (about 5-10x slower). Build it with "
                    "`make setup` or `python -m scanfleet.stages.gaussians.build` (needs g++).")


def _lib() -> ctypes.CDLL:
    lib = load_library()
    if lib is None:
        raise RuntimeError("the compiled rasterizer is not built: run `python -m scanfleet.stages.gaussians.build`")
    return lib


def _suffix(dtype: torch.dtype) -> str:
    if dtype == torch.float32:
        return "f32"
    if dtype == torch.float64:
        return "f64"
    raise ValueError(f"backend='cpp' supports float32 and float64 tensors, got {dtype}")


def _ptr(t: torch.Tensor) -> int:
    return t.data_ptr()


def _real(dtype: torch.dtype, value: float):
    return ctypes.c_float(value) if dtype == torch.float32 else ctypes.c_double(value)


def cull_frustum(means: torch.Tensor, log_scales: torch.Tensor, viewmat: torch.Tensor, K: torch.Tensor, width: int,
                 height: int, near: float, far: float) -> torch.Tensor:
    """(V,) int64 ids (ascending) of the Gaussians that may be visible: centre z in (near, far) and a conservative
    bound of the alpha >= 1/255 footprint reaching the image. Raw parameters (N, 3) each; nothing is differentiated.

    Uses the compiled library when it is built, else the same bound in PyTorch; either way the renderer's own
    culling of the survivors is exact, so rendering only these ids gives the full map's image.
    """
    dtype = means.dtype
    means, log_scales = means.detach().contiguous(), log_scales.detach().contiguous()
    viewmat, K = viewmat.detach().to(dtype).contiguous(), K.detach().to(dtype).contiguous()
    lib = load_library()
    if lib is not None and dtype in (torch.float32, torch.float64) and not means.is_cuda:
        ids = torch.empty(means.shape[0], dtype=torch.int64)
        count = getattr(lib, f"sf_cull_frustum_{_suffix(dtype)}")(
            means.shape[0], _ptr(means), _ptr(log_scales), _ptr(viewmat), _ptr(K), width, height, _real(dtype, near),
            _real(dtype, far), _ptr(ids))
        return ids[:count]
    with torch.no_grad():
        p = means @ viewmat[:3, :3].T + viewmat[:3, 3]
        x, y, z = p.unbind(-1)
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        zs = torch.where(z > 0, z, torch.ones_like(z))
        tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
        tx = (x / zs).clamp(-(cx / fx + 0.3 * tan_x), (width - cx) / fx + 0.3 * tan_x)
        ty = (y / zs).clamp(-(cy / fy + 0.3 * tan_y), (height - cy) / fy + 0.3 * tan_y)
        s_max = log_scales.amax(dim=1).exp()
        jac2 = (fx * fx * (1 + tx * tx) + fy * fy * (1 + ty * ty)) / (zs * zs)
        radius = 3.34 * torch.sqrt(jac2 * s_max * s_max + 0.3) + 1
        u, v = fx * x / zs + cx, fy * y / zs + cy
        keep = (z > near) & (z < far) & (u + radius >= 0) & (u - radius <= width) & (v + radius >= 0) & (v - radius <= height)
        return torch.nonzero(keep).squeeze(1).to(means.device)


class _ProjectFunction(torch.autograd.Function):
    """(means, quats, scales) -> geom (N, 6): u, v (px), conic a, b, c, camera z; plus pixel bounds, radii, visibility."""

    @staticmethod
    def forward(ctx, means, quats, scales, opacities, viewmat, K, width, height, near, far, nthreads):
        dtype = means.dtype
        means, quats, scales = means.contiguous(), quats.contiguous(), scales.contiguous()
        opacities, viewmat, K = opacities.detach().contiguous(), viewmat.contiguous(), K.contiguous()
        n = means.shape[0]
        geom = torch.empty(n, 6, dtype=dtype)
        bounds = torch.empty(n, 4, dtype=torch.int32)
        radius = torch.empty(n, dtype=torch.int32)
        visible = torch.empty(n, dtype=torch.uint8)
        getattr(_lib(), f"sf_project_forward_{_suffix(dtype)}")(
            n, _ptr(means), _ptr(quats), _ptr(scales), _ptr(opacities), _ptr(viewmat), _ptr(K), width, height,
            _real(dtype, near), _real(dtype, far), _ptr(geom), _ptr(bounds), _ptr(radius), _ptr(visible), nthreads)
        ctx.save_for_backward(means, quats, scales, viewmat, K, visible)
        ctx.size = (width, height, nthreads)
        ctx.mark_non_differentiable(bounds, radius, visible)
        return geom, bounds, radius, visible

    @staticmethod
    def backward(ctx, grad_geom, _grad_bounds, _grad_radius, _grad_visible):
        means, quats, scales, viewmat, K, visible = ctx.saved_tensors
        width, height, nthreads = ctx.size
        dtype = means.dtype
        n = means.shape[0]
        grad_geom = grad_geom.to(dtype).contiguous()
        grad_means = torch.empty(n, 3, dtype=dtype)
        grad_quats = torch.empty(n, 4, dtype=dtype)
        grad_scales = torch.empty(n, 3, dtype=dtype)
        getattr(_lib(), f"sf_project_backward_{_suffix(dtype)}")(
            n, _ptr(means), _ptr(quats), _ptr(scales), _ptr(viewmat), _ptr(K), width, height, _ptr(visible),
            _ptr(grad_geom), _ptr(grad_means), _ptr(grad_quats), _ptr(grad_scales), nthreads)
        return grad_means, grad_quats, grad_scales, None, None, None, None, None, None, None, None


@dataclass
class NativeTilePlan:
    """Per-tile depth-sorted pair lists of the compiled backend (pairs index the packed visible Gaussians)."""

    tile_size: int
    tiles_x: int
    tiles_y: int
    width: int
    height: int
    bounds: torch.Tensor  # (V, 4) int32 inclusive pixel bbox of each packed Gaussian (col_min, col_max, row_min, row_max)
    pair_gaussian: torch.Tensor  # (M,) int32, grouped by tile, near to far
    tile_offsets: torch.Tensor  # (T,) int64
    tile_counts: torch.Tensor  # (T,) int64 after the per-tile cap
    bbox_pairs: int
    dropped_pairs: int

    @property
    def tile_pairs(self) -> int:
        return int(self.tile_counts.sum())


def bin_tiles(packed: torch.Tensor, bounds: torch.Tensor, width: int, height: int, tile_size: int,
              max_gaussians_per_tile: int | None, exact_tile_test: bool) -> NativeTilePlan:
    """Bin packed visible Gaussians (V, 10) with pixel bounds (V, 4) into depth-sorted per-tile lists (C++)."""
    packed = packed.detach().contiguous()
    bounds = bounds.to(torch.int32).contiguous()
    tiles_x, tiles_y = -(-width // tile_size), -(-height // tile_size)
    n_tiles = tiles_x * tiles_y
    capacity = int(_lib().sf_bbox_pairs(bounds.shape[0], _ptr(bounds), tile_size))
    pair_gaussian = torch.empty(max(capacity, 1), dtype=torch.int32)
    offsets = torch.zeros(n_tiles, dtype=torch.int64)
    counts = torch.zeros(n_tiles, dtype=torch.int64)
    stats = torch.zeros(1, dtype=torch.int64)
    m = getattr(_lib(), f"sf_bin_tiles_{_suffix(packed.dtype)}")(
        packed.shape[0], _ptr(packed), _ptr(bounds), tile_size, tiles_x, tiles_y, width, height, int(bool(exact_tile_test)),
        int(max_gaussians_per_tile or 0), capacity, _ptr(pair_gaussian), _ptr(offsets), _ptr(counts), _ptr(stats))
    if m < 0:  # cannot happen: the exact test only removes bbox pairs
        raise RuntimeError("tile binning overflowed its bounding-box capacity")
    dropped = int(stats[0])
    if dropped:
        log.debug("tile budget %s: dropped %d farthest (tile, Gaussian) pairs", max_gaussians_per_tile, dropped)
    return NativeTilePlan(tile_size, tiles_x, tiles_y, width, height, bounds, pair_gaussian[:m], offsets, counts, capacity, dropped)


class _CompositeFunction(torch.autograd.Function):
    """Packed visible Gaussians (V, 10) -> accumulated rgb + depth (H, W, 4) and final transmittance (H, W)."""

    @staticmethod
    def forward(ctx, packed, plan: NativeTilePlan, nthreads: int):
        dtype = packed.dtype
        packed = packed.contiguous()
        h, w = plan.height, plan.width
        acc = torch.empty(h, w, 4, dtype=dtype)
        t_final = torch.empty(h, w, dtype=dtype)
        n_visited = torch.empty(h, w, dtype=torch.int32)
        getattr(_lib(), f"sf_composite_forward_{_suffix(dtype)}")(
            plan.tile_size, plan.tiles_x, plan.tiles_y, w, h, packed.shape[0], _ptr(packed), _ptr(plan.bounds), _ptr(plan.pair_gaussian), _ptr(plan.tile_offsets),
            _ptr(plan.tile_counts), _ptr(acc), _ptr(t_final), _ptr(n_visited), nthreads)
        ctx.save_for_backward(packed, t_final, n_visited)
        ctx.plan = plan
        ctx.nthreads = nthreads
        return acc, t_final

    @staticmethod
    def backward(ctx, grad_acc, grad_t_final):
        packed, t_final, n_visited = ctx.saved_tensors
        plan = ctx.plan
        dtype = packed.dtype
        grad_acc = torch.zeros(plan.height, plan.width, 4, dtype=dtype) if grad_acc is None else grad_acc.to(dtype).contiguous()
        grad_t_final = torch.zeros_like(t_final) if grad_t_final is None else grad_t_final.to(dtype).contiguous()
        grad_packed = torch.empty_like(packed)
        getattr(_lib(), f"sf_composite_backward_{_suffix(dtype)}")(
            plan.tile_size, plan.tiles_x, plan.tiles_y, plan.width, plan.height, packed.shape[0], _ptr(packed),
            _ptr(plan.bounds), _ptr(plan.pair_gaussian), _ptr(plan.tile_offsets), _ptr(t_final), _ptr(n_visited), _ptr(grad_acc),
            _ptr(grad_t_final), _ptr(grad_packed), ctx.nthreads)
        ctx.plan = None
        return grad_packed, None, None


def rasterize_native(means, quats, scales, opacities, colors, sh_degree, viewmat, K, width, height, near, far, background,
                     tile_size, max_gaussians_per_tile, exact_tile_test):
    """Compiled CPU backend of rasterize() (arguments already checked): (rgb, depth, alpha, info)."""
    if means.is_cuda:
        raise ValueError("backend='cpp' runs on CPU tensors; use backend='gsplat' (or 'torch') for CUDA tensors")
    if tile_size not in NATIVE_TILE_SIZES:
        raise ValueError(f"backend='cpp' needs tile_size in {NATIVE_TILE_SIZES} (rows of 8 SIMD lanes), got {tile_size}")
    _suffix(means.dtype)
    nthreads = max(1, torch.get_num_threads())
    geom, bounds, radius, visible = _ProjectFunction.apply(means, quats, scales, opacities, viewmat, K, width, height,
                                                           float(near), float(far), nthreads)
    ids = torch.nonzero(visible).squeeze(1)
    geom_v = geom.index_select(0, ids)
    if sh_degree is None:
        col = colors.index_select(0, ids)
    else:
        cam_center = -viewmat[:3, :3].T @ viewmat[:3, 3]
        col = evaluate_sh(sh_degree, colors.index_select(0, ids), means.index_select(0, ids) - cam_center)
    packed = torch.cat([geom_v[:, :5], opacities.index_select(0, ids)[:, None], col, geom_v[:, 5:6]], dim=1)
    with torch.no_grad():
        plan = bin_tiles(packed, bounds.index_select(0, ids), width, height, tile_size, max_gaussians_per_tile, exact_tile_test)
    acc, t_img = _CompositeFunction.apply(packed, plan, nthreads)
    alpha = 1.0 - t_img
    rgb = acc[..., :3]
    if background is not None:
        rgb = rgb + t_img[..., None] * background
    accumulated_depth = acc[..., 3]
    depth = torch.where(alpha > 0, accumulated_depth / alpha.clamp_min(1e-10), torch.zeros_like(alpha))
    radii = radius.long()
    info = {
        "backend": "cpp",
        "visible": visible.bool(),
        "radii": radii,
        "visible_ids": ids,
        "means2d": packed[:, 0:2],
        "packed": packed,
        "depths": packed[:, 9],
        "accumulated_depth": accumulated_depth,
        "tile_pairs": plan.tile_pairs,
        "bbox_pairs": plan.bbox_pairs,
        "dropped_pairs": plan.dropped_pairs,
    }
    return rgb, depth, alpha, info
