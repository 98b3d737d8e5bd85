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
within a chunk (batched matrix products, no per-pixel scatter), dropping tiles whose pixels have all
terminated. The backward pass is hand-written (a custom autograd.Function replaying the same chunks
front to back), which is several times faster than autograd through the chunks and needs no per-pair
memory.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from scanfleet.stages.gaussians.sh import MAX_SH_DEGREE, evaluate_sh, num_sh_bases

log = logging.getLogger(__name__)

ALPHA_THRESHOLD = 1.0 / 255.0  # pairs below this alpha are skipped
MAX_ALPHA = 0.999  # per-pair alpha clamp
TRANSMITTANCE_EPS = 1e-4  # a pixel stops before its transmittance would reach this
EPS2D = 0.3  # px^2 added to the projected covariance (low-pass filter)
BACKENDS = ("auto", "torch", "gsplat")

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
            for name, value in (("means", means), ("quats", quats), ("scales", scales), ("opacities", opacities), ("colors", colors)):
                if not torch.isfinite(value).all():
                    raise ValueError(f"{name} contains NaN or inf")
            if (opacities < 0).any() or (opacities > 1).any():
                raise ValueError("opacities must lie in [0, 1] (activated, not logits)")
            if (quats.norm(dim=-1) < 1e-12).any():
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
    means2d: torch.Tensor  # (V, 2) pixels
    conics: torch.Tensor  # (V, 3) inverse 2D covariance (a, b, c): sigma = 0.5 (a dx^2 + c dy^2) + b dx dy
    depths: torch.Tensor  # (V,) camera z, metres
    opacities: torch.Tensor  # (V,)
    colors: torch.Tensor  # (V, 3)
    pixel_bounds: torch.Tensor  # (V, 4) int64 inclusive pixel bbox (col_min, col_max, row_min, row_max)
    radii: torch.Tensor  # (V,) int64 max bbox half extent in pixels


def project_gaussians(means, quats, scales, opacities, colors, sh_degree, viewmat, K, width, height, near, far) -> Projection:
    """EWA-project Gaussians (N, ...) through one camera; culls z outside (near, far), alpha < 1/255, off-image."""
    with torch.no_grad():
        z_all = means.detach() @ viewmat[2, :3] + viewmat[2, 3]
        in_depth = (z_all > near) & (z_all < far) & (opacities.detach() >= ALPHA_THRESHOLD)
        ids = torch.nonzero(in_depth).squeeze(1)
    m = means[ids]
    rot_w2c, t_w2c = viewmat[:3, :3], viewmat[:3, 3]
    p_cam = m @ rot_w2c.T + t_w2c
    x, y, z = p_cam.unbind(-1)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    inv_z = 1.0 / z
    means2d = torch.stack([fx * x * inv_z + cx, fy * y * inv_z + cy], dim=-1)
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
    rs = quaternion_to_rotation(quats[ids]) * scales[ids][:, None, :]  # R S, (V, 3, 3)
    t = (jac @ rot_w2c) @ rs  # (V, 2, 3)
    cov = t @ t.transpose(1, 2)  # (V, 2, 2)
    c00 = cov[:, 0, 0] + EPS2D
    c01 = cov[:, 0, 1]
    c11 = cov[:, 1, 1] + EPS2D
    det = c00 * c11 - c01 * c01
    conics = torch.stack([c11 / det, -c01 / det, c00 / det], dim=-1)
    op = opacities[ids]
    if sh_degree is None:
        col = colors[ids]
    else:
        cam_center = -rot_w2c.T @ t_w2c
        col = evaluate_sh(sh_degree, colors[ids], m - cam_center)
    with torch.no_grad():
        # Exact bbox of the ellipse where alpha >= 1/255: sigma <= log(255 * opacity).
        extent = torch.sqrt(2.0 * torch.log(op.detach() / ALPHA_THRESHOLD).clamp_min(0.0))
        rx = extent * torch.sqrt(c00.detach())
        ry = extent * torch.sqrt(c11.detach())
        u, v = means2d.detach().unbind(-1)
        col_min = torch.ceil(u - rx - 0.5).clamp_min(0)
        col_max = torch.floor(u + rx - 0.5).clamp_max(width - 1)
        row_min = torch.ceil(v - ry - 0.5).clamp_min(0)
        row_max = torch.floor(v + ry - 0.5).clamp_max(height - 1)
        on_image = (col_min <= col_max) & (row_min <= row_max) & (det.detach() > 0)
        keep = torch.nonzero(on_image).squeeze(1)
        bounds = torch.stack([col_min, col_max, row_min, row_max], dim=-1)[keep].long()
        radii = torch.ceil(torch.maximum(rx, ry))[keep].long()
    return Projection(
        ids=ids[keep], means2d=means2d[keep], conics=conics[keep], depths=z[keep], opacities=op[keep],
        colors=col[keep], pixel_bounds=bounds, radii=radii,
    )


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
        dy = (-b * dx / c).clamp(min=y0 - my, max=y1 - my)
        best = torch.minimum(best, 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy)
    for ye in (y0, y1):  # horizontal edges
        dy = ye - my
        dx = (-b * dy / a).clamp(min=x0 - mx, max=x1 - mx)
        best = torch.minimum(best, 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy)
    return inside | (best <= log_level)


def build_tile_plan(proj: Projection, width: int, height: int, tile_size: int, max_gaussians_per_tile: int, exact_tile_test: bool) -> TilePlan:
    """Bin visible Gaussians into tiles and depth-sort each tile's list; caps each tile at the budget."""
    device = proj.means2d.device
    tiles_x, tiles_y = -(-width // tile_size), -(-height // tile_size)
    n_tiles = tiles_x * tiles_y
    with torch.no_grad():
        b = proj.pixel_bounds
        tx0, tx1 = b[:, 0] // tile_size, b[:, 1] // tile_size
        ty0, ty1 = b[:, 2] // tile_size, b[:, 3] // tile_size
        span_x = tx1 - tx0 + 1
        per_gauss = span_x * (ty1 - ty0 + 1)
        gauss = torch.repeat_interleave(torch.arange(len(per_gauss), device=device), per_gauss)
        starts = torch.cumsum(per_gauss, 0) - per_gauss
        local = torch.arange(len(gauss), device=device) - starts[gauss]
        tile_x = tx0[gauss] + local % span_x[gauss]
        tile_y = ty0[gauss] + local // span_x[gauss]
        n_bbox_pairs = len(gauss)
        if exact_tile_test and len(gauss):
            # Only pairs whose Gaussian has several tiles can be rejected; test them all anyway (cheap).
            px0 = (tile_x * tile_size).to(proj.means2d.dtype) + 0.5
            py0 = (tile_y * tile_size).to(proj.means2d.dtype) + 0.5
            px1 = torch.clamp_max(px0 + (tile_size - 1), width - 0.5)
            py1 = torch.clamp_max(py0 + (tile_size - 1), height - 0.5)
            log_level = torch.log(proj.opacities.detach() / ALPHA_THRESHOLD)[gauss]
            touch = _ellipse_touches_rectangles(
                proj.means2d.detach()[gauss], proj.conics.detach()[gauss], log_level, px0, px1, py0, py1
            ) | (per_gauss[gauss] == 1)
            gauss, tile_x, tile_y = gauss[touch], tile_x[touch], tile_y[touch]
        tile = tile_y * tiles_x + tile_x
        depth_rank = torch.empty_like(proj.depths, dtype=torch.long)
        depth_rank[torch.argsort(proj.depths.detach())] = torch.arange(len(proj.depths), device=device)
        key = tile * max(len(proj.depths), 1) + depth_rank[gauss]
        order = torch.argsort(key)
        gauss, tile = gauss[order], tile[order]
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


def pair_log_alpha_coefficients(means2d, conics, opacities, pair_gaussian, pair_tile, tiles_x, tile_size):
    """Per (tile, Gaussian) pair (M, 6) coefficients c with log(raw alpha) = c . [x^2, xy, y^2, x, y, 1] (tile-local)."""
    tile_cx = (pair_tile % tiles_x).to(means2d.dtype) * tile_size + tile_size / 2.0
    tile_cy = (pair_tile // tiles_x).to(means2d.dtype) * tile_size + tile_size / 2.0
    m = means2d[pair_gaussian]
    mx, my = m[:, 0] - tile_cx, m[:, 1] - tile_cy
    con = conics[pair_gaussian]
    a, b, c = con[:, 0], con[:, 1], con[:, 2]
    log_o = torch.log(opacities[pair_gaussian])
    return torch.stack(
        [-0.5 * a, -b, -0.5 * c, a * mx + b * my, b * mx + c * my,
         log_o - (0.5 * a * mx * mx + b * mx * my + 0.5 * c * my * my)],
        dim=-1,
    )


@dataclass
class _ChunkRecord:
    """What the backward pass needs of one forward chunk (saved instead of recomputed)."""

    start: int  # first slot of the chunk in the group's padded lists
    weights: torch.Tensor  # (A, c, P) w = alpha * T_before
    odds: torch.Tensor  # (A, c, P) alpha / (1 - alpha)
    clamped: torch.Tensor | None  # (A, c, P) bool, pairs whose alpha hit MAX_ALPHA (None when there are none)
    newly_done: torch.Tensor | None  # (A, P) bool, pixels that terminated in this chunk
    subset: torch.Tensor | None  # indices into the previous chunk's tiles when the group was compacted before it


@dataclass
class _GroupRecord:
    """One group of tiles composited together."""

    tiles: torch.Tensor  # (A,) tile ids
    pair_index: torch.Tensor  # (A, Lpad) row of each slot in the pair table (pad row for empty slots)
    chunks: list = field(default_factory=list)


def _composite_group(rows, t_start, basis, chunk, opaque_chunks, save, stats):
    """Composite one group (rows (A, Lpad, 6+F)) front to back; returns (acc (A,P,F), T_final (A,P), chunk records)."""
    n_tiles, n_slots, _ = rows.shape
    dtype, device = rows.dtype, rows.device
    n_pix = basis.shape[1]
    n_feat = rows.shape[2] - 6
    one = torch.ones((), dtype=dtype, device=device)
    acc_out = torch.zeros(n_tiles, n_pix, n_feat, dtype=dtype, device=device)
    t_final_out = torch.ones(n_tiles, n_pix, dtype=dtype, device=device)
    records = []
    cur = torch.arange(n_tiles, device=device)  # group tiles still being composited
    t_carry = t_start.clone()
    t_final = torch.ones_like(t_carry)
    acc = torch.zeros(n_tiles, n_pix, n_feat, dtype=dtype, device=device)
    rows_cur = rows
    subset = None
    for start in range(0, n_slots, chunk):
        coef = rows_cur[:, start:start + chunk, :6]
        feat = rows_cur[:, start:start + chunk, 6:]
        a_cur = coef.shape[0]
        # log alpha = coef . basis. Clamp before exp: exp of very negative numbers would give denormals,
        # and any arithmetic on denormals is ~30x slower on x86. Skipped pairs get alpha exactly 0.
        alpha = torch.matmul(coef, basis).clamp_(min=_MIN_LOG_ALPHA).exp_()
        alpha = F.threshold(alpha, ALPHA_THRESHOLD, 0.0, inplace=True)
        clamped = None
        if opaque_chunks[start // chunk]:
            clamped = alpha > MAX_ALPHA
            alpha.clamp_(max=MAX_ALPHA)
        # Transmittance: cumprod over [T_start, 1 - alpha_0, 1 - alpha_1, ...] gives T before and after each pair.
        trans = torch.empty(a_cur, chunk + 1, n_pix, dtype=dtype, device=device)
        trans[:, 0] = t_carry
        one_minus = trans[:, 1:]
        torch.sub(one, alpha, out=one_minus)
        trans = torch.cumprod(trans, dim=1)
        t_before = trans[:, :-1]
        last = trans[:, -1]
        newly_done = (last <= TRANSMITTANCE_EPS) & (t_carry > 0)
        if bool(newly_done.any()):
            keep = trans[:, 1:] > TRANSMITTANCE_EPS  # a prefix of the chunk for every pixel
            t_end = torch.where(keep, trans[:, 1:], 2.0).amin(dim=1)
            t_end = torch.where(t_end > 1.0, t_carry, t_end)  # nothing kept: T stays at its start value
            t_final = torch.where(newly_done, t_end, t_final)
            t_carry = torch.where(newly_done, torch.zeros_like(t_carry), last)
            alpha.mul_(keep)
            t_before.masked_fill_(~keep, 0.0)  # past termination T may underflow to denormals: drop them
        else:
            newly_done = None
            t_carry = last.clone()
        weights = t_before * alpha
        acc.baddbmm_(weights.transpose(1, 2), feat)
        if stats is not None:
            stats["evaluated_pairs"] += alpha.numel()
            stats["composited_pairs"] += int((weights > 0).sum())
        if save:
            odds = alpha.div_(one_minus)  # alpha is no longer needed
            records.append(_ChunkRecord(start, weights, odds, clamped, newly_done, subset))
        subset = None
        alive = t_carry.amax(dim=1) > 0
        n_alive = int(alive.sum())
        if n_alive == 0:
            break
        if n_alive <= a_cur // 2 and start + chunk < n_slots:
            # Compact: most tiles of the group are finished; write them out and carry on with the rest.
            done_tiles = torch.nonzero(~alive).squeeze(1)
            acc_out[cur[done_tiles]] = acc[done_tiles]
            t_final_out[cur[done_tiles]] = t_final[done_tiles]
            subset = torch.nonzero(alive).squeeze(1)
            cur, acc, t_final, t_carry = cur[subset], acc[subset], t_final[subset], t_carry[subset]
            rows_cur = rows_cur[subset]
    t_final = torch.where(t_carry > 0, t_carry, t_final)
    acc_out[cur] = acc
    t_final_out[cur] = t_final
    return acc_out, t_final_out, records


def _group_backward(records, rows, grad_acc, remaining, basis_t, chunk):
    """Replay a group's chunks front to back; returns (A, Lpad, 6+F) gradients of its pair rows."""
    grad_rows = torch.zeros_like(rows)
    cur = None  # indices of the group tiles in the current chunk (None = all)
    rows_cur, g_cur, rem = rows, grad_acc, remaining
    for rec in records:
        if rec.subset is not None:
            cur = rec.subset if cur is None else cur[rec.subset]
            rows_cur, g_cur, rem = rows_cur[rec.subset], g_cur[rec.subset], rem[rec.subset]
        sl = slice(rec.start, rec.start + chunk)
        feat = rows_cur[:, sl, 6:]
        g_dot_f = torch.matmul(feat, g_cur.transpose(1, 2))  # (A, c, P)
        grad_feat = torch.matmul(rec.weights, g_cur)  # (A, c, F)
        wgf = g_dot_f.mul_(rec.weights)
        suffix = torch.cumsum(wgf, dim=1)
        torch.sub(rem[:, None, :], suffix, out=suffix)  # derivative mass of the pairs behind each pair
        rem = suffix[:, -1].clone()
        if rec.newly_done is not None:
            rem = torch.where(rec.newly_done, torch.zeros_like(rem), rem)
        # d L / d log alpha_i = w_i G.f_i - alpha_i / (1 - alpha_i) * (sum_{j>i} w_j G.f_j + T_N dL/dT_N)
        g_log_alpha = wgf.addcmul_(rec.odds, suffix, value=-1.0)
        if rec.clamped is not None:
            g_log_alpha.masked_fill_(rec.clamped, 0.0)
        grad_coef = torch.matmul(g_log_alpha, basis_t)  # (A, c, 6)
        block = torch.cat([grad_coef, grad_feat], dim=-1)
        if cur is None:
            grad_rows[:, sl] = block
        else:
            grad_rows[cur, sl] = block
    return grad_rows


class _TileCompositeFunction(torch.autograd.Function):
    """Front-to-back compositing of per-pair coefficients and features into tiles, with a hand-written backward."""

    @staticmethod
    def forward(ctx, pair_coef, pair_feat, pair_opacity, plan: TilePlan, chunk_size: int, tile_group: int, stats: dict | None):
        device, dtype = pair_coef.device, pair_coef.dtype
        ts = plan.tile_size
        n_tiles, n_pix = plan.tiles_x * plan.tiles_y, ts * ts
        basis = _pixel_basis(ts, dtype, device)
        n_feat = pair_feat.shape[1]
        save = ctx.needs_input_grad[0] or ctx.needs_input_grad[1]
        pad_coef = torch.zeros(1, 6, dtype=dtype, device=device)
        pad_coef[0, 5] = _DUMMY_LOG_OPACITY
        table = torch.cat([torch.cat([pair_coef, pad_coef]), torch.cat([pair_feat, pair_feat.new_zeros(1, n_feat)])], dim=1)
        opaque = torch.cat([pair_opacity > MAX_ALPHA, torch.zeros(1, dtype=torch.bool, device=device)])
        pad_row = table.shape[0] - 1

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
        if stats is not None:
            stats.update(evaluated_pairs=0, composited_pairs=0, groups=0)
        groups = []
        for g0 in range(0, n_nonempty, tile_group):
            tiles = order[g0:g0 + tile_group]
            n_slots = -(-counts_sorted[g0] // chunk_size) * chunk_size
            slots = torch.arange(n_slots, device=device)
            pair_index = torch.where(slots[None, :] < counts[tiles][:, None], offsets[tiles][:, None] + slots[None, :], pad_row)
            rows = table[pair_index]  # (A, Lpad, 6 + F)
            opaque_chunks = opaque[pair_index].reshape(len(tiles), -1, chunk_size).any(dim=2).any(dim=0).tolist()
            t_start = on_image[tiles].to(dtype)
            acc_g, t_final_g, records = _composite_group(rows, t_start, basis, chunk_size, opaque_chunks, save, stats)
            acc[tiles] = acc_g
            t_final[tiles] = t_final_g
            if save:
                groups.append(_GroupRecord(tiles, pair_index, records))
        if stats is not None:
            stats["groups"] = len(groups)
        ctx.plan, ctx.chunk_size, ctx.groups = plan, chunk_size, groups
        ctx.save_for_backward(table, acc, t_final)
        return acc, t_final

    @staticmethod
    def backward(ctx, grad_acc, grad_t_final):
        table, acc, t_final = ctx.saved_tensors
        device, dtype = table.device, table.dtype
        basis_t = _pixel_basis(ctx.plan.tile_size, dtype, device).T.contiguous()
        if grad_acc is None:
            grad_acc = torch.zeros_like(acc)
        if grad_t_final is None:
            grad_t_final = torch.zeros_like(t_final)
        grad_acc = grad_acc.contiguous()
        # Per pixel: sum_j w_j G.f_j + T_N dL/dT_N over all pairs; decreases as pairs are visited.
        remaining = (grad_acc * acc).sum(-1) + t_final * grad_t_final
        grad_table = torch.zeros_like(table)
        for group in ctx.groups:
            rows = table[group.pair_index]
            grad_rows = _group_backward(group.chunks, rows, grad_acc[group.tiles], remaining[group.tiles], basis_t, ctx.chunk_size)
            grad_table[group.pair_index] = grad_rows  # pad slots all write the pad row, which is dropped
        grad_table = grad_table[:-1]
        return grad_table[:, :6], grad_table[:, 6:], None, None, None, None, None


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
    pg, pt = plan.pair_gaussian, plan.pair_tile
    pair_coef = pair_log_alpha_coefficients(proj.means2d, proj.conics, proj.opacities, pg, pt, plan.tiles_x, tile_size)
    pair_feat = torch.cat([proj.colors, proj.depths[:, None]], dim=-1)[pg]
    stats = {} if collect_stats else None
    acc, t_final = _TileCompositeFunction.apply(
        pair_coef, pair_feat, proj.opacities.detach()[pg], plan, chunk_size, tile_group, stats
    )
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
    tile_size: int = 16,
    chunk_size: int = 32,
    tile_group: int = 64,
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
        backend: "torch" (pure PyTorch, CPU or GPU), "gsplat" (CUDA + gsplat), or "auto" (gsplat when it
            imports and the tensors are on CUDA, else torch).
        background: optional (3,) colour composited behind the Gaussians (rgb += T_final * background).
        sh_degree: None for RGB colours, else 0..3.
        tile_size, chunk_size, tile_group: torch backend tiling: tile side in pixels, Gaussians per compositing
            chunk, tiles per batched chunk.
        max_gaussians_per_tile: torch backend budget: the nearest this many Gaussians of each tile are kept.
        exact_tile_test: torch backend: drop (tile, Gaussian) pairs whose alpha >= 1/255 ellipse misses the tile.
        collect_stats: torch backend: count evaluated / composited pairs in info (costs a little).

    Returns:
        rgb: (H, W, 3) composited colour (plus T_final * background when given).
        depth: (H, W) expected camera-z depth, **normalised**: sum_i w_i z_i / alpha (metres), 0 where alpha == 0
            (gsplat's "ED"); the unnormalised sum_i w_i z_i is info["accumulated_depth"].
        alpha: (H, W) accumulated opacity 1 - T_final in [0, 1].
        info: dict with "backend", "radii" (N,) int64 pixel radius (0 = culled), "visible" (N,) bool,
            "means2d" (V, 2) projected means of the visible Gaussians "visible_ids" (V,) (torch backend; call
            ``info["means2d"].retain_grad()`` before backward for densification statistics), "depths" (V,),
            "accumulated_depth" (H, W) and, for the torch backend, pair counts ("tile_pairs", "bbox_pairs",
            "dropped_pairs", and with collect_stats "evaluated_pairs", "composited_pairs").
    """
    background = _check_inputs(means, quats, scales, opacities, colors, sh_degree, width, height, near, far, backend, background)
    viewmat = _as_matrix(viewmat, (4, 4), "viewmat", means)
    K = _as_matrix(K, (3, 3), "K", means)
    if not (float(K[0, 0]) > 0 and float(K[1, 1]) > 0):
        raise ValueError(f"K must have positive focal lengths, got fx={float(K[0, 0])} fy={float(K[1, 1])}")
    width, height = int(width), int(height)
    if tile_size < 1 or chunk_size < 1 or tile_group < 1:
        raise ValueError("tile_size, chunk_size and tile_group must be >= 1")
    if backend == "auto":
        backend = "gsplat" if means.is_cuda and gsplat_available() else "torch"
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
    if backend == "gsplat":
        return _rasterize_gsplat(means, quats, scales, opacities, colors, sh_degree, viewmat, K, width, height, near, far, background)
    return _rasterize_torch(means, quats, scales, opacities, colors, sh_degree, viewmat, K, width, height, near, far, background,
                            tile_size, chunk_size, tile_group, max_gaussians_per_tile, exact_tile_test, collect_stats)
