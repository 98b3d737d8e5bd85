"""update_gaussians: grow and optimise the single global Gaussian map from new RGB-D frames (after Gaussian-SLAM)."""

from __future__ import annotations

import logging
import math
import time

import numpy as np
import torch

from scanfleet.config import GaussianUpdateConfig
from scanfleet.stages.gaussians.frames import PreparedFrame, prepare_frame
from scanfleet.stages.gaussians.model import GaussianMap, cap_seeds, seeds_from_depth
from scanfleet.stages.gaussians.quality import ssim_map

log = logging.getLogger(__name__)

LOG_COLUMNS = ("kind", "step", "frame_id", "loss", "color_l1", "depth_l1", "psnr", "n_gaussians", "n_added", "n_pruned", "seconds")


def _row(kind, step=-1, frame_id=-1, loss=math.nan, color_l1=math.nan, depth_l1=math.nan, psnr=math.nan, n_gaussians=0,
         n_added=0, n_pruned=0, seconds=0.0) -> dict:
    return dict(kind=kind, step=int(step), frame_id=int(frame_id), loss=float(loss), color_l1=float(color_l1),
                depth_l1=float(depth_l1), psnr=float(psnr), n_gaussians=int(n_gaussians), n_added=int(n_added),
                n_pruned=int(n_pruned), seconds=float(seconds))


def render_frame(gmap: GaussianMap, frame: PreparedFrame, cfg: GaussianUpdateConfig, extra: GaussianMap | None = None):
    """Render the map (and extra) from a prepared frame's camera: (rgb (h,w,3), depth (h,w) normalised, alpha, info)."""
    return gmap.render(frame.viewmat, frame.K, frame.width, frame.height, backend=cfg.backend, near=cfg.near, far=cfg.far,
                       extra=extra)


def frame_losses(gmap: GaussianMap, frame: PreparedFrame, cfg: GaussianUpdateConfig):
    """(total loss, colour L1, depth L1, rendered rgb) of one frame: colour over all pixels, depth over valid ones.

    The depth term compares the accumulated depth sum_i w_i z_i with the measured depth, so that pixels the map
    leaves transparent are penalised as well as wrong depths.
    """
    rgb, _, _, info = render_frame(gmap, frame, cfg)
    color_l1 = (rgb - frame.rgb).abs().mean()
    if cfg.ssim_weight > 0:
        color_term = (1 - cfg.ssim_weight) * color_l1 + cfg.ssim_weight * (1 - ssim_map(rgb, frame.rgb).mean())
    else:
        color_term = color_l1
    valid = frame.depth > 0
    if bool(valid.any()):
        depth_l1 = (info["accumulated_depth"] - frame.depth).abs()[valid].mean()
    else:
        depth_l1 = rgb.new_zeros(())
    return color_term + cfg.lambda_depth * depth_l1, color_l1, depth_l1, rgb


def seed_mask(gmap: GaussianMap, frame: PreparedFrame, cfg: GaussianUpdateConfig, pending: GaussianMap | None = None) -> np.ndarray:
    """(h, w) bool: valid depth where the map (with the pending seeds of this update) does not explain the frame (low
    alpha or a large depth error)."""
    valid = frame.depth_np > 0
    if len(gmap) == 0 and (pending is None or len(pending) == 0):
        return valid
    with torch.no_grad():
        _, depth, alpha, _ = render_frame(gmap, frame, cfg, extra=pending)
    alpha = alpha.cpu().numpy()
    depth = depth.cpu().numpy()
    low_alpha = alpha < cfg.seed_alpha_threshold
    wrong_depth = np.abs(depth - frame.depth_np) > cfg.seed_depth_error
    return valid & (low_alpha | wrong_depth)


def _optimizer(gmap: GaussianMap, cfg: GaussianUpdateConfig) -> torch.optim.Adam:
    groups = [
        {"params": [gmap.means], "lr": cfg.lr_means},
        {"params": [gmap.log_scales], "lr": cfg.lr_log_scales},
        {"params": [gmap.quats], "lr": cfg.lr_quats},
        {"params": [gmap.opacity_logits], "lr": cfg.lr_opacity_logits},
        {"params": [gmap.sh_dc], "lr": cfg.lr_sh_dc},
    ]
    if gmap.sh_rest.numel():
        groups.append({"params": [gmap.sh_rest], "lr": cfg.lr_sh_rest})
    # fused: one multi-tensor kernel per step instead of about ten passes per parameter (the map is the whole scene,
    # so the optimizer step is O(N) however little a frame sees)
    return torch.optim.Adam(groups, eps=1e-15, fused=gmap.means.dtype in (torch.float32, torch.float64))


def update_gaussians(gmap: GaussianMap | None, new_frames, keyframes_pool=(), cfg: GaussianUpdateConfig = GaussianUpdateConfig()):
    """Seed, optimise and prune the map with new frames; returns (new map, training-log rows (dicts, LOG_COLUMNS)).

    new_frames / keyframes_pool: frames with rgb (H,W,3) uint8, depth (H,W) float32 metres (0 = invalid, NaN
    allowed with a warning), pose camera-to-world (4,4), K (3,3) (or a scanfleet Frame with intrinsics).
    Seeding: one Gaussian per seed_pixel_stride^2 block where the current render has alpha < seed_alpha_threshold
    or a depth error > seed_depth_error. Optimisation: cfg.steps Adam steps of L1 colour (+ SSIM) + lambda_depth *
    L1 depth, each on a new frame (share new_frame_share) or one of keyframe_sample older keyframes drawn from the
    pool. Then Gaussians below prune_opacity or above max_scale are removed.
    """
    t_start = time.perf_counter()
    rows: list[dict] = []
    if gmap is None or (len(gmap) == 0 and gmap.sh_degree != cfg.sh_degree):
        gmap = GaussianMap.empty(cfg.sh_degree)
    rng = np.random.default_rng([cfg.seed, len(gmap), len(keyframes_pool)])
    device = gmap.device
    prepare = lambda f, i: prepare_frame(f, i, cfg.image_downscale, cfg.far, device)  # noqa: E731
    new = [p for p in (prepare(f, i) for i, f in enumerate(new_frames)) if p is not None]
    if not new:
        log.warning("update_gaussians: no usable new frame (%d given); map unchanged", len(new_frames))
        return gmap, rows

    # 1. Seed where the map does not explain the new frames. Each frame is rendered with the seeds of the frames
    # before it (so overlapping new frames do not seed the same surface twice); the seeds are kept apart in a
    # small pending map and joined to the big one once at the end, not copied into it frame by frame.
    pending = GaussianMap.empty(gmap.sh_degree, device=device, dtype=gmap.dtype)
    for frame in new:
        t0 = time.perf_counter()
        mask = seed_mask(gmap, frame, cfg, pending)
        seeds = seeds_from_depth(
            frame.rgb_np, frame.depth_np, frame.pose, frame.K_np, cfg.seed_pixel_stride, mask, cfg.seed_scale_factor,
            cfg.seed_opacity, cfg.min_scale, cfg.max_scale,
        )
        seeds = cap_seeds(seeds, cfg.max_gaussians - len(gmap) - len(pending), rng)
        pending = pending.extend(seeds)
        if not (frame.depth_np > 0).any():
            log.warning("frame %d has no valid depth: nothing seeded from it", frame.frame_id)
        rows.append(_row("seed", frame_id=frame.frame_id, n_gaussians=len(gmap) + len(pending), n_added=len(seeds),
                         seconds=time.perf_counter() - t0))
    gmap = gmap.extend_map(pending)

    if len(gmap) == 0:
        log.warning("update_gaussians: the map has no Gaussians (no valid depth seen yet); optimisation skipped")
        return gmap, rows

    # 2. Optimise over the new frames and a sample of older keyframes.
    pool = list(keyframes_pool)
    n_old = min(cfg.keyframe_sample, len(pool))
    old_idx = rng.choice(len(pool), size=n_old, replace=False) if n_old else []
    old = [p for p in (prepare(pool[i], int(i)) for i in old_idx) if p is not None]
    opt = _optimizer(gmap, cfg)
    for step in range(cfg.steps):
        t0 = time.perf_counter()
        chosen = []
        for _ in range(cfg.frames_per_step):
            use_new = not old or rng.random() < cfg.new_frame_share
            source = new if use_new else old
            chosen.append(source[int(rng.integers(len(source)))])
        opt.zero_grad(set_to_none=True)
        total = color_sum = depth_sum = 0.0
        mse_sum = 0.0
        for frame in chosen:
            loss, color_l1, depth_l1, rgb = frame_losses(gmap, frame, cfg)
            total = total + loss
            color_sum += float(color_l1.detach())
            depth_sum += float(depth_l1.detach())
            mse_sum += float(((rgb.detach() - frame.rgb) ** 2).mean())
        total.backward()
        opt.step()
        k = len(chosen)
        psnr = 10 * math.log10(1.0 / max(mse_sum / k, 1e-12))
        rows.append(_row("step", step, chosen[0].frame_id if k == 1 else -1, float(total.detach()) / k, color_sum / k, depth_sum / k,
                         psnr, len(gmap), seconds=time.perf_counter() - t0))

    # 3. Opacity (and oversize) pruning.
    with torch.no_grad():
        keep = (gmap.opacities >= cfg.prune_opacity) & (gmap.scales.amax(dim=1) <= 2 * cfg.max_scale)
        keep &= torch.isfinite(gmap.means).all(dim=1)
    n_pruned = int((~keep).sum())
    if n_pruned:
        gmap = gmap.select(keep)
    rows.append(_row("prune", n_gaussians=len(gmap), n_pruned=n_pruned, seconds=time.perf_counter() - t_start))
    log.info("update_gaussians: %d new frames, %d Gaussians (%d pruned), %.2f s", len(new), len(gmap), n_pruned,
             time.perf_counter() - t_start)
    return gmap, rows
