"""Differentiable 3D Gaussian rasterizer: one functional API, a pure-PyTorch tiled backend and a gsplat backend.

Conventions (fixed for the project):
- world right-handed, z up, metres; camera OpenCV (x right, y down, z forward);
- ``viewmat`` is world-to-camera (4, 4) (as in gsplat), ``K`` the (3, 3) pinhole matrix in pixels;
- pixel (row i, column j) is sampled at image coordinates (j + 0.5, i + 0.5), the same frame as K's
  principal point, so a point projects to u = fx * x / z + cx;
- quaternions are (w, x, y, z) and need not be normalised; scales are linear standard deviations (metres);
- opacities are activated, in [0, 1]; colours are activated RGB, or SH coefficients with the gsplat/3DGS
  convention colour = max(SH(view dir) + 0.5, 0).

The image model is the classic 3DGS one (gsplat ``rasterize_mode="classic"``): EWA projection with a
0.3 px^2 low-pass added to the 2D covariance, alpha = min(0.999, opacity * exp(-sigma)), pairs with
alpha < 1/255 skipped, front-to-back compositing in order of camera z, and a pixel stops before the
Gaussian that would take its transmittance to 1e-4 or below.

The PyTorch backend bins Gaussians into square tiles (exact pixel bounding box of the alpha >= 1/255
ellipse, optionally tightened by an exact ellipse/tile test), sorts each tile's list by depth, caps it at
``max_gaussians_per_tile``, and composites the tiles in chunks of ``chunk_size`` Gaussians, dense
within a chunk (one GEMM gives log alpha from per-pair quadratic coefficients, one cumprod gives
the transmittances; no per-pixel scatter), skipping tiles once all their pixels have terminated. The
backward pass is hand-written (a custom autograd.Function): the forward keeps each chunk's weights and
alpha / (1 - alpha) (8 bytes per evaluated pixel-pair in float32), and the backward replays the chunks
front to back with three small GEMMs each. bench/bench_rasterizer.py compares it with plain autograd
through the same tiles.
"""

from __future__ import annotations

import bisect
import logging
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from scanfleet.stages.gaussians import native
from scanfleet.stages.gaussians.sh import MAX_SH_DEGREE, evaluate_sh, num_sh_bases

log = logging.getLogger(__name__)

ALPHA_THRESHOLD = 1.0 / 255.0  # pairs below this alpha are skipped
MAX_ALPHA = 0.999  # per-pair alpha clamp
TRANSMITTANCE_EPS = 1e-4  # a pixel stops before its transmittance would reach this
EPS2D = 0.3  # px^2 added to the projected covariance (low-pass filter)
BACKENDS = ("auto", "cpp", "torch", "gsplat")

_DUMMY_LOG_OPACITY = -1.0e4  # padding slots: their log alpha is clamped to _MIN_LOG_ALPHA, below the threshold
_MIN_LOG_ALPHA = -12.0  # log alpha is clamped here before exp (exp(-12) = 6e-6 < 1/255: no change in output)


# --------------------------------------------------------------------------------------------------
# Input checks
# --------------------------------------------------------------------------------------------------


def _as_matrix(value: Any, shape: tuple[int, int], name: str, like: torch.Tensor) -> torch.Tensor:
    """Turn a (shape) array or tensor into a tensor on like's device and dtype; ValueError otherwise."""
    tensor = value if isinstance(value, torch.Tensor) else torch.as_tensor(np.asarray(value, dtype=np.float64))
    if tuple(tensor.shape) != shape:
        raise ValueError(f"{name} must have shape {shape}, got {tuple(tensor.shape)}")
    tensor = tensor.detach().to(device=like.device, dtype=like.dtype)
    if not torch.isfinite(tensor).all():
        raise ValueError(f"{name} contains NaN or inf")
    return tensor


def _check_inputs(means, quats, scales, opacities, colors, sh_degree, width, height, near, far, backend, background):
    """Validate rasterize() arguments; raises ValueError naming the offending argument."""
    for name, value in (("means", means), ("quats", quats), ("scales", scales), ("opacities", opacities), ("colors", colors)):
        if not isinstance(value, torch.Tensor):
            raise ValueError(f"{name} must be a torch.Tensor, got {type(value).__name__}")
        if not value.is_floating_point():
            raise ValueError(f"{name} must be a floating-point tensor, got {value.dtype}")
    if means.ndim != 2 or means.shape[1] != 3:
        raise ValueError(f"means must have shape (N, 3), got {tuple(means.shape)}")
    n = means.shape[0]
    if tuple(quats.shape) != (n, 4):
        raise ValueError(f"quats must have shape ({n}, 4) (w, x, y, z), got {tuple(quats.shape)}")
    if tuple(scales.shape) != (n, 3):
        raise ValueError(f"scales must have shape ({n}, 3) (linear, metres), got {tuple(scales.shape)}")
    if tuple(opacities.shape) != (n,):
        raise ValueError(f"opacities must have shape ({n},), got {tuple(opacities.shape)}")
    if sh_degree is None:
        if colors.ndim != 2 or tuple(colors.shape) != (n, 3):
            raise ValueError(f"colors must have shape ({n}, 3) when sh_degree is None, got {tuple(colors.shape)}")
    else:
        if not isinstance(sh_degree, int) or not 0 <= sh_degree <= MAX_SH_DEGREE:
            raise ValueError(f"sh_degree must be an int in 0..{MAX_SH_DEGREE} or None, got {sh_degree!r}")
        if colors.ndim != 3 or colors.shape[0] != n or colors.shape[2] != 3 or colors.shape[1] < num_sh_bases(sh_degree):
            raise ValueError(
                f"colors must be SH coefficients of shape ({n}, K>={num_sh_bases(sh_degree)}, 3) for sh_degree "
                f"{sh_degree}, got {tuple(colors.shape)}"
            )
    for name, value in (("quats", quats), ("scales", scales), ("colors", colors)):
        if value.device != means.device or value.dtype != means.dtype:
            raise ValueError(f"{name} must be on {means.device} with dtype {means.dtype}, got {value.device} {value.dtype}")
    if opacities.device != means.device or opacities.dtype != means.dtype:
        raise ValueError(f"opacities must be on {means.device} with dtype {means.dtype}")
    if not (isinstance(width, (int, np.integer)) and isinstance(height, (int, np.integer)) and width > 0 and height > 0):
        raise ValueError(f"width and height must be positive ints, got {width!r} x {height!r}")
    if not (near > 0 and far > near):
        raise ValueError(f"need 0 < near < far, got near={near} far={far}")
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if n:
        with torch.no_grad():
            # One reduction per tensor (a NaN or inf makes the sum non-finite; an overflowing sum of finite values
            # falls through to the exact test), so the checks cost little beside a compiled-backend render.
            for name, value in (("means", means), ("quats", quats), ("scales", scales), ("opacities", opacities), ("colors", colors)):
                if not bool(torch.isfinite(value.sum())) and not bool(torch.isfinite(value).all()):
                    raise ValueError(f"{name} contains NaN or inf")
            low, high = torch.aminmax(opacities)
            if float(low) < 0 or float(high) > 1:
                raise ValueError("opacities must lie in [0, 1] (activated, not logits)")
            if float((quats * quats).sum(dim=-1).min()) < 1e-24:
                raise ValueError("quats contains a zero quaternion")
    if background is not None:
        if not isinstance(background, torch.Tensor):
            background = torch.as_tensor(np.asarray(background, dtype=np.float64))
        if tuple(background.shape) != (3,):
            raise ValueError(f"background must have shape (3,), got {tuple(background.shape)}")
        background = background.detach().to(device=means.device, dtype=means.dtype)
    return background


# --------------------------------------------------------------------------------------------------
# Projection (EWA splatting)
# --------------------------------------------------------------------------------------------------


def quaternion_to_rotation(quats: torch.Tensor) -> torch.Tensor:
    """Quaternions (N, 4) wxyz, any norm -> rotation matrices (N, 3, 3)."""
    q = quats / quats.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(-1, 3, 3)


@dataclass
class Projection:
    """Visible Gaussians of one camera after EWA projection (all tensors indexed by visible Gaussian)."""

    ids: torch.Tensor  # (V,) int64 indices into the input Gaussians
    packed: torch.Tensor  # (V, 10): u, v (px), conic a, b, c, opacity, r, g, b, camera z (m); differentiable
    pixel_bounds: torch.Tensor  # (V, 4) int64 inclusive pixel bbox (col_min, col_max, row_min, row_max)
    radii: torch.Tensor  # (V,) int64 max bbox half extent in pixels

    @property
    def means2d(self) -> torch.Tensor:
        """(V, 2) projected means, pixels."""
        return self.packed[:, 0:2]

    @property
    def conics(self) -> torch.Tensor:
        """(V, 3) inverse 2D covariance (a, b, c): sigma = 0.5 (a dx^2 + c dy^2) + b dx dy."""
        return self.packed[:, 2:5]

    @property
    def opacities(self) -> torch.Tensor:
        """(V,) opacities."""
        return self.packed[:, 5]

    @property
    def colors(self) -> torch.Tensor:
        """(V, 3) colours (SH evaluated)."""
        return self.packed[:, 6:9]

    @property
    def depths(self) -> torch.Tensor:
        """(V,) camera z, metres."""
        return self.packed[:, 9]


def project_gaussians(means, quats, scales, opacities, colors, sh_degree, viewmat, K, width, height, near, far) -> Projection:
    """EWA-project Gaussians (N, ...) through one camera; culls z outside (near, far), alpha < 1/255, off-image."""
    with torch.no_grad():
        z_all = means.detach() @ viewmat[2, :3] + viewmat[2, 3]
        in_depth = (z_all > near) & (z_all < far) & (opacities.detach() >= ALPHA_THRESHOLD)
        ids = torch.nonzero(in_depth).squeeze(1)
    m = means.index_select(0, ids)
    rot_w2c, t_w2c = viewmat[:3, :3], viewmat[:3, 3]
    p_cam = m @ rot_w2c.T + t_w2c
    x, y, z = p_cam.unbind(-1)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    inv_z = 1.0 / z
    # Jacobian of the perspective projection, with the view-frustum clamp of 3DGS/gsplat (1.3 x fov).
    tan_fovx, tan_fovy = 0.5 * width / fx, 0.5 * height / fy
    lim_x_pos, lim_x_neg = (width - cx) / fx + 0.3 * tan_fovx, cx / fx + 0.3 * tan_fovx
    lim_y_pos, lim_y_neg = (height - cy) / fy + 0.3 * tan_fovy, cy / fy + 0.3 * tan_fovy
    tx = z * torch.minimum(torch.maximum(x * inv_z, -lim_x_neg), lim_x_pos)
    ty = z * torch.minimum(torch.maximum(y * inv_z, -lim_y_neg), lim_y_pos)
    zeros = torch.zeros_like(z)
    jac = torch.stack(
        [fx * inv_z, zeros, -fx * tx * inv_z * inv_z, zeros, fy * inv_z, -fy * ty * inv_z * inv_z], dim=-1
    ).reshape(-1, 2, 3)
    rs = quaternion_to_rotation(quats.index_select(0, ids)) * scales.index_select(0, ids)[:, None, :]  # R S
    t = (jac @ rot_w2c) @ rs  # (V, 2, 3)
    cov = t @ t.transpose(1, 2)  # (V, 2, 2)
    c00 = cov[:, 0, 0] + EPS2D
    c01 = cov[:, 0, 1]
    c11 = cov[:, 1, 1] + EPS2D
    inv_det = 1.0 / (c00 * c11 - c01 * c01)
    op = opacities.index_select(0, ids)
    if sh_degree is None:
        col = colors.index_select(0, ids)
    else:
        cam_center = -rot_w2c.T @ t_w2c
        col = evaluate_sh(sh_degree, colors.index_select(0, ids), m - cam_center)
    packed = torch.cat(
        [(fx * x * inv_z + cx)[:, None], (fy * y * inv_z + cy)[:, None], (c11 * inv_det)[:, None],
         (-c01 * inv_det)[:, None], (c00 * inv_det)[:, None], op[:, None], col, z[:, None]],
        dim=1,
    )
    with torch.no_grad():
        # Exact bbox of the ellipse where alpha >= 1/255: sigma <= log(255 * opacity).
        extent = torch.sqrt(2.0 * torch.log(op.detach() / ALPHA_THRESHOLD).clamp_min(0.0))
        rx = extent * torch.sqrt(c00.detach())
        ry = extent * torch.sqrt(c11.detach())
        u, v = packed[:, 0].detach(), packed[:, 1].detach()
        col_min = torch.ceil(u - rx - 0.5).clamp_min(0)
        col_max = torch.floor(u + rx - 0.5).clamp_max(width - 1)
        row_min = torch.ceil(v - ry - 0.5).clamp_min(0)
        row_max = torch.floor(v + ry - 0.5).clamp_max(height - 1)
        on_image = (col_min <= col_max) & (row_min <= row_max) & (inv_det.detach() > 0)
        keep = torch.nonzero(on_image).squeeze(1)
        bounds = torch.stack([col_min, col_max, row_min, row_max], dim=-1)[keep].long()
        radii = torch.ceil(torch.maximum(rx, ry))[keep].long()
    return Projection(ids=ids[keep], packed=packed.index_select(0, keep), pixel_bounds=bounds, radii=radii)


# --------------------------------------------------------------------------------------------------
# Tile binning
# --------------------------------------------------------------------------------------------------


@dataclass
class TilePlan:
    """Per-tile depth-sorted lists of (tile, Gaussian) pairs, laid out contiguously by tile."""

    tile_size: int
    tiles_x: int
    tiles_y: int
    width: int
    height: int
    pair_gaussian: torch.Tensor  # (M,) visible-Gaussian index of each pair, grouped by tile, near to far
    pair_tile: torch.Tensor  # (M,) tile index of each pair
    tile_offsets: torch.Tensor  # (T,) first pair of each tile
    tile_counts: torch.Tensor  # (T,) pairs of each tile after the budget cap
    dropped_pairs: int = 0  # pairs beyond the per-tile budget (farthest first)
    stats: dict = field(default_factory=dict)


def _ellipse_touches_rectangles(mean, conic, log_level, x0, x1, y0, y1):
    """Exact test per pair: min of sigma over the rectangle [x0,x1]x[y0,y1] (pixel centres) <= log_level."""
    a, b, c = conic.unbind(-1)
    mx, my = mean.unbind(-1)
    inside = (mx >= x0) & (mx <= x1) & (my >= y0) & (my <= y1)
    best = torch.full_like(mx, float("inf"))
    for xe in (x0, x1):  # vertical edges: dx fixed, minimise over dy in [y0 - my, y1 - my]
        dx = xe - mx
        dy = torch.minimum(torch.maximum(-b * dx / c, y0 - my), y1 - my)
        best = torch.minimum(best, 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy)
    for ye in (y0, y1):  # horizontal edges
        dy = ye - my
        dx = torch.minimum(torch.maximum(-b * dy / a, x0 - mx), x1 - mx)
        best = torch.minimum(best, 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy)
    return inside | (best <= log_level)


def build_tile_plan(proj: Projection, width: int, height: int, tile_size: int, max_gaussians_per_tile: int | None,
                    exact_tile_test: bool) -> TilePlan:
    """Bin visible Gaussians into tiles and depth-sort each tile's list; caps each tile at the budget."""
    device = proj.packed.device
    tiles_x, tiles_y = -(-width // tile_size), -(-height // tile_size)
    n_tiles = tiles_x * tiles_y
    with torch.no_grad():
        packed = proj.packed.detach()
        by_depth = torch.argsort(packed[:, 9])  # pairs are generated near to far, then stably grouped by tile
        b = proj.pixel_bounds.index_select(0, by_depth)
        tx0, tx1 = b[:, 0] // tile_size, b[:, 1] // tile_size
        ty0, ty1 = b[:, 2] // tile_size, b[:, 3] // tile_size
        span_x = tx1 - tx0 + 1
        per_gauss = span_x * (ty1 - ty0 + 1)
        gauss = torch.repeat_interleave(torch.arange(len(per_gauss), device=device), per_gauss)
        starts = torch.cumsum(per_gauss, 0) - per_gauss
        local = torch.arange(len(gauss), device=device) - starts.index_select(0, gauss)
        span_g = span_x.index_select(0, gauss)
        tile_x = tx0.index_select(0, gauss) + local % span_g
        tile_y = ty0.index_select(0, gauss) + local // span_g
        n_bbox_pairs = len(gauss)
        if exact_tile_test and len(gauss):
            multi = torch.nonzero(per_gauss.index_select(0, gauss) > 1).squeeze(1)  # single-tile pairs always pass
            if len(multi):
                gm = gauss.index_select(0, multi)
                px0 = (tile_x.index_select(0, multi) * tile_size).to(packed.dtype) + 0.5
                py0 = (tile_y.index_select(0, multi) * tile_size).to(packed.dtype) + 0.5
                px1 = torch.clamp_max(px0 + (tile_size - 1), width - 0.5)
                py1 = torch.clamp_max(py0 + (tile_size - 1), height - 0.5)
                g_rows = packed.index_select(0, by_depth).index_select(0, gm)
                log_level = torch.log(g_rows[:, 5] / ALPHA_THRESHOLD)
                touch = _ellipse_touches_rectangles(g_rows[:, 0:2], g_rows[:, 2:5], log_level, px0, px1, py0, py1)
                keep = torch.ones(len(gauss), dtype=torch.bool, device=device)
                keep.index_copy_(0, multi, touch)
                kept = torch.nonzero(keep).squeeze(1)
                gauss, tile_x, tile_y = gauss.index_select(0, kept), tile_x.index_select(0, kept), tile_y.index_select(0, kept)
        tile = (tile_y * tiles_x + tile_x).to(torch.int32)
        tile_sorted, order = torch.sort(tile, stable=True)
        gauss = by_depth.index_select(0, gauss.index_select(0, order))
        tile = tile_sorted.long()
        counts = torch.bincount(tile, minlength=n_tiles)
        offsets = torch.cumsum(counts, 0) - counts
        dropped = 0
        if max_gaussians_per_tile is not None and len(gauss) and int(counts.max()) > max_gaussians_per_tile:
            capped = counts.clamp_max(max_gaussians_per_tile)
            dropped = int((counts - capped).sum())
            log.debug("tile budget %d: dropped %d farthest (tile, Gaussian) pairs", max_gaussians_per_tile, dropped)
            counts = capped
    return TilePlan(
        tile_size=tile_size, tiles_x=tiles_x, tiles_y=tiles_y, width=width, height=height,
        pair_gaussian=gauss, pair_tile=tile, tile_offsets=offsets, tile_counts=counts, dropped_pairs=dropped,
        stats={"bbox_pairs": n_bbox_pairs, "tile_pairs": int(counts.sum())},
    )


# --------------------------------------------------------------------------------------------------
# Tiled compositing (custom autograd)
# --------------------------------------------------------------------------------------------------


def _pixel_basis(tile_size: int, dtype, device) -> torch.Tensor:
    """(6, P) quadratic monomials [x^2, xy, y^2, x, y, 1] of tile-local pixel-centre coordinates."""
    r = torch.arange(tile_size, dtype=dtype, device=device) + 0.5 - tile_size / 2.0
    py, px = torch.meshgrid(r, r, indexing="ij")
    px, py = px.reshape(-1), py.reshape(-1)
    return torch.stack([px * px, px * py, py * py, px, py, torch.ones_like(px)])


def _pair_tables(packed, plan: TilePlan):
    """Per (tile, Gaussian) pair: log-alpha coefficients (M+1, 6) and features (M+1, 4), last row = padding.

    log(raw alpha) of a pair at tile-local pixel (x, y) is coef . [x^2, xy, y^2, x, y, 1]; the padding
    row gives alpha = 0. Also returns the local means (mx, my) (M,) used by the backward pass.
    """
    ts = plan.tile_size
    m = plan.pair_gaussian.shape[0]
    rows = packed.index_select(0, plan.pair_gaussian)  # (M, 10)
    tile_cx = (plan.pair_tile % plan.tiles_x).to(packed.dtype) * ts + ts / 2.0
    tile_cy = (plan.pair_tile // plan.tiles_x).to(packed.dtype) * ts + ts / 2.0
    mx, my = rows[:, 0] - tile_cx, rows[:, 1] - tile_cy
    a, b, c = rows[:, 2], rows[:, 3], rows[:, 4]
    amx_bmy = a * mx + b * my
    bmx_cmy = b * mx + c * my
    pad = torch.zeros(1, 6, dtype=packed.dtype, device=packed.device)
    pad[0, 5] = _DUMMY_LOG_OPACITY
    coef = torch.cat([
        torch.stack([-0.5 * a, -b, -0.5 * c, amx_bmy, bmx_cmy, torch.log(rows[:, 5]) - 0.5 * (mx * amx_bmy + my * bmx_cmy)], 1),
        pad,
    ])
    feat = torch.cat([rows[:, 6:10], pad[:, :4] * 0])
    return coef, feat, rows, mx, my


def _pair_tables_backward(grad_coef, grad_feat, rows, mx, my, pair_gaussian, n_visible):
    """Chain rule from per-pair coefficient/feature gradients to the packed per-Gaussian tensor (V, 10)."""
    h0, h1, h2, h3, h4, h5 = grad_coef.unbind(1)
    a, b, c, o = rows[:, 2], rows[:, 3], rows[:, 4], rows[:, 5]
    amx_bmy = a * mx + b * my
    bmx_cmy = b * mx + c * my
    grad_rows = torch.cat([
        torch.stack([
            h3 * a + h4 * b - h5 * amx_bmy,
            h3 * b + h4 * c - h5 * bmx_cmy,
            -0.5 * h0 + h3 * mx - 0.5 * h5 * mx * mx,
            -h1 + h3 * my + h4 * mx - h5 * mx * my,
            -0.5 * h2 + h4 * my - 0.5 * h5 * my * my,
            h5 / o,
        ], 1),
        grad_feat,
    ], 1)
    return rows.new_zeros(n_visible, rows.shape[1]).index_add_(0, pair_gaussian, grad_rows)


@dataclass
class _ChunkRecord:
    """What the backward pass needs of one forward chunk (saved, not recomputed)."""

    n_tiles: int  # the chunk covers the first n_tiles of the group's current tiles
    pair_index: torch.Tensor  # (n, c) pair-table row of each slot (the padding row for empty slots)
    feat: torch.Tensor  # (n, c, F) features of the slots
    weights: torch.Tensor  # (n, c, P) w = alpha * T_before
    odds: torch.Tensor  # (n, c, P) alpha / (1 - alpha)
    clamped_rows: torch.Tensor | None  # (k,) flat (tile, slot) rows holding opacity > MAX_ALPHA pairs (None: none)
    unclamped: torch.Tensor | None  # (k, P) 1.0 where alpha < MAX_ALPHA, 0.0 where clamped
    newly_done: torch.Tensor | None  # (n, P) bool, pixels that terminated in this chunk
    subset: torch.Tensor | None  # when not None, the group was compacted to these current tiles before this chunk


def _composite_group(coef_rows, feat_rows, pair_index, opaque_rows, counts, t_start, basis, chunk, opaque_chunks, save, stats):
    """Composite one group front to back; returns (acc (A, P, F), T_final (A, P), chunk records).

    Tiles are sorted by pair count (largest first), so the tiles that still have pairs at a slot are a
    prefix of the current tile list: a chunk covers only them (no padding beyond chunk rounding). When at
    least half of the tiles have terminated, the group is compacted to the rest.
    """
    n_group, n_slots, _ = coef_rows.shape
    dtype, device = coef_rows.dtype, coef_rows.device
    n_pix = basis.shape[1]
    n_feat = feat_rows.shape[2]
    one = torch.ones((), dtype=dtype, device=device)
    acc_out = t_final_out = None
    records = []
    cur = None  # group-local indices of the current tiles (None: all, in order)
    neg_counts = [-x for x in counts]
    t_carry = t_start.clone()
    t_final = torch.ones_like(t_carry)
    acc = torch.zeros(n_group, n_pix, n_feat, dtype=dtype, device=device)
    subset = None
    base = 0  # slot of column 0 of coef_rows / feat_rows / pair_index (they are cut on compaction)
    for start in range(0, n_slots, chunk):
        n = bisect.bisect_left(neg_counts, -start)  # tiles with count > start
        if n == 0:
            break
        sl = slice(start - base, start - base + chunk)
        coef, feat = coef_rows[:n, sl], feat_rows[:n, sl]
        t_cur = t_carry[:n]
        # log alpha = coef . basis (one GEMM). Clamp before exp: exp of very negative numbers gives denormals,
        # and arithmetic on denormals is ~30x slower on x86. Skipped pairs get alpha exactly 0.
        alpha = torch.mm(coef.reshape(-1, 6), basis).view(n, chunk, n_pix).clamp_(min=_MIN_LOG_ALPHA).exp_()
        alpha = F.threshold(alpha, ALPHA_THRESHOLD, 0.0, inplace=True)
        clamped_rows = unclamped = None
        if opaque_chunks[start // chunk]:
            # Only pairs with opacity > MAX_ALPHA can be clamped: handle their rows alone.
            clamped_rows = torch.nonzero(opaque_rows[:n, sl].reshape(-1)).squeeze(1)
            flat = alpha.view(n * chunk, n_pix)
            rows_alpha = flat.index_select(0, clamped_rows)
            if save:
                unclamped = torch.ceil_(torch.rsub(rows_alpha, MAX_ALPHA).clamp_(min=0.0))
            flat.index_copy_(0, clamped_rows, rows_alpha.clamp_(max=MAX_ALPHA))
        # w_i = T_before_i alpha_i = T_after_i * alpha_i / (1 - alpha_i): one cumprod of (1 - alpha), started at T.
        one_minus = torch.rsub(alpha, 1.0)
        odds = alpha.div_(one_minus)  # alpha / (1 - alpha); alpha itself is not needed any more
        one_minus[:, 0].mul_(t_cur)
        t_after = torch.cumprod(one_minus, dim=1)
        last = t_after[:, -1].clone()
        newly_done = (last <= TRANSMITTANCE_EPS) & (t_cur > 0)
        terminated = bool(newly_done.any())
        if terminated:
            # Past the cut-off T may underflow into denormals; zero everything below 1e-30 (compares only).
            t_after = F.threshold(t_after, 1e-30, 0.0, inplace=True)
            odds.mul_(torch.ceil_(F.threshold(t_after, TRANSMITTANCE_EPS, 0.0)))  # keep pairs while T_after > eps
        weights = t_after.mul_(odds)
        if terminated:
            t_end = t_cur - weights.sum(dim=1)  # T after the last composited pair
            t_final[:n] = torch.where(newly_done, t_end, t_final[:n])
            t_carry[:n] = torch.where(newly_done, torch.zeros_like(last), last)
        else:
            newly_done = None
            t_carry[:n] = last
        acc[:n].baddbmm_(weights.transpose(1, 2), feat)
        if stats is not None:
            stats["evaluated_pairs"] += weights.numel()
            stats["composited_pairs"] += int((weights > 0).sum())
        if save:
            records.append(_ChunkRecord(n, pair_index[:n, sl], feat.contiguous(), weights, odds, clamped_rows, unclamped,
                                        newly_done, subset))
        subset = None
        if terminated:
            alive = t_carry.amax(dim=1) > 0
            alive[n:] = False  # tiles without pairs left are finished too
            n_alive = int(alive.sum())
            if n_alive == 0:
                break
            if n_alive <= len(neg_counts) // 2 and start + chunk < n_slots:
                # Compact: write finished tiles out, keep the rest (still sorted by count).
                if acc_out is None:
                    acc_out = torch.zeros(n_group, n_pix, n_feat, dtype=dtype, device=device)
                    t_final_out = torch.ones(n_group, n_pix, dtype=dtype, device=device)
                keep_tiles = torch.nonzero(alive).squeeze(1)
                done_tiles = torch.nonzero(~alive).squeeze(1)
                cur_ids = torch.arange(len(neg_counts), device=device) if cur is None else cur
                acc_out[cur_ids[done_tiles]] = acc[done_tiles]
                t_final_out[cur_ids[done_tiles]] = torch.where(
                    t_carry[done_tiles] > 0, t_carry[done_tiles], t_final[done_tiles]
                )
                cur = cur_ids[keep_tiles]
                acc, t_final, t_carry = acc[keep_tiles], t_final[keep_tiles], t_carry[keep_tiles]
                base = start + chunk
                cut = slice(base - (start - sl.start), None)
                coef_rows, feat_rows = coef_rows[keep_tiles, cut], feat_rows[keep_tiles, cut]
                pair_index = pair_index[keep_tiles, cut]
                if opaque_rows is not None:
                    opaque_rows = opaque_rows[keep_tiles, cut]
                neg_counts = [neg_counts[i] for i in keep_tiles.tolist()]
                subset = keep_tiles
    t_final = torch.where(t_carry > 0, t_carry, t_final)
    if cur is None:
        return acc, t_final, records
    acc_out[cur] = acc
    t_final_out[cur] = t_final
    return acc_out, t_final_out, records


def _group_backward(records, grad_acc_t, remaining, basis_t, tril, out):
    """Replay a group's chunks front to back; appends (pair rows, grad coef, grad feat) of each chunk to out.

    grad_acc_t: (A, F, P) dL/d(accumulated features) of the group's tiles, transposed; remaining: (A, P).
    """
    g_cur, rem = grad_acc_t, remaining
    for rec in records:
        if rec.subset is not None:
            g_cur, rem = g_cur[rec.subset], rem[rec.subset]
        n = rec.n_tiles
        g = g_cur[:n]
        g_dot_f = torch.bmm(rec.feat, g)  # (n, c, P)
        grad_feat = torch.bmm(rec.weights, g.transpose(1, 2))  # (n, c, F)
        wgf = g_dot_f.mul_(rec.weights)
        suffix = torch.matmul(tril, wgf)  # inclusive cumulative sum over the chunk (a GEMM beats cumsum here)
        torch.sub(rem[:n, None, :], suffix, out=suffix)  # derivative mass of the pairs behind each pair
        if rec.newly_done is None:
            rem[:n] = suffix[:, -1]
        else:
            rem[:n] = torch.where(rec.newly_done, torch.zeros_like(suffix[:, -1]), suffix[:, -1])
        # d L / d log alpha_i = w_i G.f_i - alpha_i / (1 - alpha_i) * (sum_{j>i} w_j G.f_j + T_N dL/dT_N)
        g_log_alpha = wgf.addcmul_(rec.odds, suffix, value=-1.0)
        if rec.clamped_rows is not None:
            flat = g_log_alpha.view(-1, g_log_alpha.shape[-1])
            flat.index_copy_(0, rec.clamped_rows, flat.index_select(0, rec.clamped_rows).mul_(rec.unclamped))
        grad_coef = torch.mm(g_log_alpha.view(-1, g_log_alpha.shape[-1]), basis_t)  # (n * c, 6)
        out.append((rec.pair_index.reshape(-1), grad_coef, grad_feat.reshape(-1, grad_feat.shape[-1])))


def _auto_tile_group(tile_size: int, chunk_size: int) -> int:
    """Tiles per group so that one chunk holds about 2^17 (pixel, pair) elements (512 KB in float32)."""
    return max(1, (1 << 17) // (tile_size * tile_size * chunk_size))


class _TileRasterFunction(torch.autograd.Function):
    """Packed projected Gaussians (V, 10) -> tiles (T, P, 4) accumulated rgb+depth and (T, P) final transmittance."""

    @staticmethod
    def forward(ctx, packed, plan: TilePlan, chunk_size: int, tile_group: int, stats: dict | None):
        device, dtype = packed.device, packed.dtype
        ts = plan.tile_size
        n_tiles, n_pix = plan.tiles_x * plan.tiles_y, ts * ts
        basis = _pixel_basis(ts, dtype, device)
        save = ctx.needs_input_grad[0]
        coef_table, feat_table, rows, mx, my = _pair_tables(packed, plan)
        opaque = torch.cat([rows[:, 5] > MAX_ALPHA, torch.zeros(1, dtype=torch.bool, device=device)])
        pad_row = coef_table.shape[0] - 1
        n_feat = feat_table.shape[1]

        # Pixels outside the image start terminated (transmittance 0); they are cropped away.
        rows_i = torch.arange(plan.tiles_y * ts, device=device)
        cols_i = torch.arange(plan.tiles_x * ts, device=device)
        on_image = (rows_i[:, None] < plan.height) & (cols_i[None, :] < plan.width)
        on_image = on_image.reshape(plan.tiles_y, ts, plan.tiles_x, ts).permute(0, 2, 1, 3).reshape(n_tiles, n_pix)
        t_final = torch.ones(n_tiles, n_pix, dtype=dtype, device=device)
        acc = torch.zeros(n_tiles, n_pix, n_feat, dtype=dtype, device=device)
        counts, offsets = plan.tile_counts, plan.tile_offsets
        order = torch.argsort(counts, descending=True, stable=True)
        counts_sorted = counts[order].tolist()
        n_nonempty = sum(1 for x in counts_sorted if x > 0)
        any_opaque = bool(opaque.any())
        if stats is not None:
            stats.update(evaluated_pairs=0, composited_pairs=0)
        groups = []
        for g0 in range(0, n_nonempty, tile_group):
            tiles = order[g0:g0 + tile_group]
            group_counts = counts_sorted[g0:g0 + len(tiles)]
            n_slots = -(-group_counts[0] // chunk_size) * chunk_size
            slots = torch.arange(n_slots, device=device)
            pair_index = torch.where(slots[None, :] < counts[tiles][:, None], offsets[tiles][:, None] + slots[None, :], pad_row)
            flat_index = pair_index.reshape(-1)
            coef_rows = coef_table.index_select(0, flat_index).view(len(tiles), n_slots, 6)
            feat_rows = feat_table.index_select(0, flat_index).view(len(tiles), n_slots, n_feat)
            if any_opaque:
                opaque_rows = opaque.index_select(0, flat_index).view(len(tiles), n_slots)
                opaque_chunks = opaque_rows.view(len(tiles), -1, chunk_size).any(dim=2).any(dim=0).tolist()
            else:
                opaque_rows = None
                opaque_chunks = [False] * (n_slots // chunk_size)
            t_start = on_image[tiles].to(dtype)
            acc_g, t_final_g, records = _composite_group(
                coef_rows, feat_rows, pair_index, opaque_rows, group_counts, t_start, basis, chunk_size, opaque_chunks,
                save, stats
            )
            acc[tiles] = acc_g
            t_final[tiles] = t_final_g
            if save:
                groups.append((tiles, records))
        ctx.groups = groups
        ctx.tile_size = ts
        ctx.chunk_size = chunk_size
        ctx.pair_gaussian = plan.pair_gaussian
        ctx.n_visible = packed.shape[0]
        ctx.save_for_backward(acc, t_final, rows, mx, my)
        return acc, t_final

    @staticmethod
    def backward(ctx, grad_acc, grad_t_final):
        acc, t_final, rows, mx, my = ctx.saved_tensors
        device, dtype = acc.device, acc.dtype
        basis_t = _pixel_basis(ctx.tile_size, dtype, device).T.contiguous()
        if grad_acc is None:
            grad_acc = torch.zeros_like(acc)
        if grad_t_final is None:
            grad_t_final = torch.zeros_like(t_final)
        grad_acc = grad_acc.contiguous()
        # Per pixel: sum_j w_j G.f_j + T_N dL/dT_N over all pairs; decreases as pairs are visited.
        remaining = (grad_acc * acc).sum(-1) + t_final * grad_t_final
        tril = torch.tril(torch.ones(ctx.chunk_size, ctx.chunk_size, dtype=dtype, device=device))
        pieces = []
        for tiles, records in ctx.groups:
            g_t = grad_acc.index_select(0, tiles).transpose(1, 2).contiguous()
            _group_backward(records, g_t, remaining.index_select(0, tiles), basis_t, tril, pieces)
        ctx.groups = None
        if not pieces:
            return torch.zeros(ctx.n_visible, rows.shape[1], dtype=dtype, device=device), None, None, None, None
        # Chain rule straight from the visited slots to the Gaussians. Padding slots (the extra last row) have
        # alpha = 0, hence exactly zero gradients; they land on a dummy Gaussian that is dropped.
        index = torch.cat([p[0] for p in pieces])
        pad_rows = torch.zeros(1, rows.shape[1], dtype=dtype, device=device)
        pad_rows[0, 5] = 1.0  # opacity 1 of the padding row: no division by zero
        zero = torch.zeros(1, dtype=dtype, device=device)
        slot_rows = torch.cat([rows, pad_rows]).index_select(0, index)
        slot_mx = torch.cat([mx, zero]).index_select(0, index)
        slot_my = torch.cat([my, zero]).index_select(0, index)
        slot_gaussian = torch.cat([ctx.pair_gaussian, ctx.pair_gaussian.new_full((1,), ctx.n_visible)]).index_select(0, index)
        grad_packed = _pair_tables_backward(
            torch.cat([p[1] for p in pieces]), torch.cat([p[2] for p in pieces]), slot_rows, slot_mx, slot_my,
            slot_gaussian, ctx.n_visible + 1,
        )[:-1]
        return grad_packed, None, None, None, None


def _tiles_to_image(tiles: torch.Tensor, plan: TilePlan) -> torch.Tensor:
    """(T, P, ...) tile layout -> (H, W, ...) image."""
    ts = plan.tile_size
    rest = tiles.shape[2:]
    img = tiles.reshape(plan.tiles_y, plan.tiles_x, ts, ts, *rest).transpose(1, 2)
    img = img.reshape(plan.tiles_y * ts, plan.tiles_x * ts, *rest)
    return img[: plan.height, : plan.width]


def _rasterize_torch(means, quats, scales, opacities, colors, sh_degree, viewmat, K, width, height, near, far, background,
                     tile_size, chunk_size, tile_group, max_gaussians_per_tile, exact_tile_test, collect_stats):
    """Pure-PyTorch tiled backend of rasterize()."""
    proj = project_gaussians(means, quats, scales, opacities, colors, sh_degree, viewmat, K, width, height, near, far)
    plan = build_tile_plan(proj, width, height, tile_size, max_gaussians_per_tile, exact_tile_test)
    stats = {} if collect_stats else None
    if tile_group is None:
        tile_group = _auto_tile_group(tile_size, chunk_size)
    acc, t_final = _TileRasterFunction.apply(proj.packed, plan, chunk_size, tile_group, stats)
    acc_img = _tiles_to_image(acc, plan)
    t_img = _tiles_to_image(t_final, plan)
    alpha = 1.0 - t_img
    rgb = acc_img[..., :3]
    if background is not None:
        rgb = rgb + t_img[..., None] * background
    accumulated_depth = acc_img[..., 3]
    depth = torch.where(alpha > 0, accumulated_depth / alpha.clamp_min(1e-10), torch.zeros_like(alpha))
    radii = torch.zeros(means.shape[0], dtype=torch.long, device=means.device)
    radii[proj.ids] = proj.radii
    info = {
        "backend": "torch",
        "visible": radii > 0,
        "radii": radii,
        "visible_ids": proj.ids,
        "means2d": proj.means2d,
        "packed": proj.packed,
        "depths": proj.depths,
        "accumulated_depth": accumulated_depth,
        "tile_pairs": plan.stats["tile_pairs"],
        "bbox_pairs": plan.stats["bbox_pairs"],
        "dropped_pairs": plan.dropped_pairs,
    }
    if stats is not None:
        info.update(stats)
    return rgb, depth, alpha, info


# --------------------------------------------------------------------------------------------------
# gsplat backend
# --------------------------------------------------------------------------------------------------


def gsplat_available() -> bool:
    """True when gsplat imports and CUDA is usable."""
    if not torch.cuda.is_available():
        return False
    try:
        import gsplat  # noqa: F401
    except Exception:  # noqa: BLE001 - any import failure means "not available"
        return False
    return True


def _rasterize_gsplat(means, quats, scales, opacities, colors, sh_degree, viewmat, K, width, height, near, far, background):
    """gsplat backend of rasterize() (CUDA tensors): gsplat.rasterization with render_mode RGB+ED, classic mode."""
    import gsplat

    render, alphas, meta = gsplat.rasterization(
        means, quats, scales, opacities, colors, viewmat[None], K[None], int(width), int(height),
        near_plane=float(near), far_plane=float(far), eps2d=EPS2D, sh_degree=sh_degree, packed=False,
        tile_size=16, backgrounds=None if background is None else background[None], render_mode="RGB+ED",
        rasterize_mode="classic",
    )
    rgb, depth, alpha = render[0, ..., :3], render[0, ..., 3], alphas[0, ..., 0]
    radii = meta["radii"][0]
    if radii.ndim == 2:  # gsplat >= 1.5 gives (N, 2) per-axis radii
        radii = radii.amax(dim=-1)
    radii = radii.long()
    accumulated_depth = depth * alpha
    info = {"backend": "gsplat", "visible": radii > 0, "radii": radii, "means2d": meta["means2d"][0],
            "depths": meta["depths"][0], "accumulated_depth": accumulated_depth, "gsplat_meta": meta}
    return rgb, depth, alpha, info


# --------------------------------------------------------------------------------------------------
# Public API
# --------------------------------------------------------------------------------------------------


def _auto_backend(means: torch.Tensor, tile_size: int) -> str:
    """gsplat for CUDA tensors when it imports; on the CPU the compiled backend when built, else PyTorch (one warning)."""
    if means.is_cuda:
        return "gsplat" if gsplat_available() else "torch"
    if means.dtype in (torch.float32, torch.float64) and tile_size in native.NATIVE_TILE_SIZES:
        if native.native_available():
            return "cpp"
        native.warn_missing_once()
    return "torch"


def rasterize(
    means: torch.Tensor,
    quats: torch.Tensor,
    scales: torch.Tensor,
    opacities: torch.Tensor,
    colors: torch.Tensor,
    viewmat,
    K,
    width: int,
    height: int,
    near: float = 0.05,
    far: float = 10.0,
    backend: str = "auto",
    background=None,
    sh_degree: int | None = None,
    tile_size: int = 8,
    chunk_size: int = 32,
    tile_group: int | None = None,
    max_gaussians_per_tile: int | None = 8192,
    exact_tile_test: bool = True,
    collect_stats: bool = False,
):
    """Render N Gaussians through one pinhole camera; differentiable w.r.t. means, quats, scales, opacities, colors.

    Args:
        means: (N, 3) world positions, metres.
        quats: (N, 4) rotations, (w, x, y, z), any non-zero norm.
        scales: (N, 3) linear standard deviations along the Gaussian's axes, metres.
        opacities: (N,) activated opacities in [0, 1].
        colors: (N, 3) activated RGB when ``sh_degree`` is None, else (N, K, 3) SH coefficients with
            K >= (sh_degree + 1)^2 (colour = max(SH(dir) + 0.5, 0), dir from camera centre to mean).
        viewmat: (4, 4) world-to-camera, OpenCV axes (tensor or array; not differentiated).
        K: (3, 3) intrinsics in pixels (not differentiated).
        width, height: image size in pixels.
        near, far: camera-z clipping planes in metres; Gaussians with centre z outside (near, far) are culled.
        backend: "cpp" (the compiled CPU backend, native.py; built by `make setup`), "torch" (pure PyTorch, CPU
            or GPU, the reference), "gsplat" (CUDA + gsplat), or "auto" (gsplat when it imports and the tensors
            are on CUDA; on the CPU cpp when it is built, else torch after one warning).
        background: optional (3,) colour composited behind the Gaussians (rgb += T_final * background).
        sh_degree: None for RGB colours, else 0..3.
        tile_size, chunk_size, tile_group: tiling: tile side in pixels (cpp: 8 or 16); torch backend only:
            Gaussians per compositing chunk, tiles per batched chunk.
        max_gaussians_per_tile: torch and cpp budget: the nearest this many Gaussians of each tile are kept.
        exact_tile_test: torch and cpp: drop (tile, Gaussian) pairs whose alpha >= 1/255 ellipse misses the tile.
        collect_stats: torch backend: count evaluated / composited pairs in info (costs a little).

    Returns:
        rgb: (H, W, 3) composited colour (plus T_final * background when given).
        depth: (H, W) expected camera-z depth, **normalised**: sum_i w_i z_i / alpha (metres), 0 where alpha == 0
            (gsplat's "ED"); the unnormalised sum_i w_i z_i is info["accumulated_depth"].
        alpha: (H, W) accumulated opacity 1 - T_final in [0, 1].
        info: dict with "backend", "radii" (N,) int64 pixel radius (0 = culled), "visible" (N,) bool,
            "means2d" (V, 2) projected means of the visible Gaussians "visible_ids" (V,) (torch and cpp backends),
            "packed" (V, 10) the rows the compositing differentiates (u, v, conic, opacity, rgb, z; call
            ``info["packed"].retain_grad()`` before backward: its grad[:, :2] is the view-space positional gradient
            that densification uses), "depths" (V,),
            "accumulated_depth" (H, W) and, for the torch backend, pair counts ("tile_pairs", "bbox_pairs",
            "dropped_pairs", and with collect_stats "evaluated_pairs", "composited_pairs").
    """
    background = _check_inputs(means, quats, scales, opacities, colors, sh_degree, width, height, near, far, backend, background)
    viewmat = _as_matrix(viewmat, (4, 4), "viewmat", means)
    K = _as_matrix(K, (3, 3), "K", means)
    if not (float(K[0, 0]) > 0 and float(K[1, 1]) > 0):
        raise ValueError(f"K must have positive focal lengths, got fx={float(K[0, 0])} fy={float(K[1, 1])}")
    width, height = int(width), int(height)
    if tile_size < 1 or chunk_size < 1 or (tile_group is not None and tile_group < 1):
        raise ValueError("tile_size, chunk_size and tile_group must be >= 1")
    if backend == "auto":
        backend = _auto_backend(means, tile_size)
    if backend == "gsplat":
        if not means.is_cuda:
            raise ValueError("backend='gsplat' needs CUDA tensors; use backend='torch' on the CPU")
        if not gsplat_available():
            raise ValueError("backend='gsplat' requested but gsplat is not installed (pip install gsplat) or CUDA is unusable")
    n = means.shape[0]
    if n == 0:
        zeros = means.new_zeros(height, width)
        rgb = means.new_zeros(height, width, 3)
        if background is not None:
            rgb = rgb + background
        info = {"backend": backend, "radii": torch.zeros(0, dtype=torch.long, device=means.device),
                "visible": torch.zeros(0, dtype=torch.bool, device=means.device),
                "visible_ids": torch.zeros(0, dtype=torch.long, device=means.device),
                "means2d": means.new_zeros(0, 2), "depths": means.new_zeros(0), "accumulated_depth": zeros,
                "tile_pairs": 0, "bbox_pairs": 0, "dropped_pairs": 0}
        return rgb, zeros, zeros.clone(), info
    if backend == "cpp":
        if not native.native_available():
            raise ValueError("backend='cpp' requested but the compiled rasterizer is not built: run "
                             "`python -m scanfleet.stages.gaussians.build` (or `make setup`)")
        return native.rasterize_native(means, quats, scales, opacities, colors, sh_degree, viewmat, K, width, height, near,
                                       far, background, tile_size, max_gaussians_per_tile, exact_tile_test)
    if backend == "gsplat":
        return _rasterize_gsplat(means, quats, scales, opacities, colors, sh_degree, viewmat, K, width, height, near, far, background)
    return _rasterize_torch(means, quats, scales, opacities, colors, sh_degree, viewmat, K, width, height, near, far, background,
                            tile_size, chunk_size, tile_group, max_gaussians_per_tile, exact_tile_test, collect_stats)
