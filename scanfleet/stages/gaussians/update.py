"""update_gaussians: grow and optimise the single global Gaussian map from new RGB-D frames (after Gaussian-SLAM)."""

from __future__ import annotations

import importlib
import logging
import math
import time
from dataclasses import replace

import numpy as np
import torch

from scanfleet.config import GaussianUpdateConfig
from scanfleet.stages.gaussians.frames import PreparedFrame, prepare_frame
from scanfleet.stages.gaussians.model import GaussianMap, cap_seeds, seeds_from_depth
from scanfleet.stages.gaussians.prune import prune_far_from_surface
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


class GradientStats:
    """Per Gaussian of a map: the summed norm of the view-space positional gradient (loss per pixel of mean motion)
    over the training renders that saw it, and how many renders saw it (what 3DGS densifies by)."""

    def __init__(self, n: int):
        self.total = torch.zeros(n)
        self.count = torch.zeros(n)
        self._pending: list = []

    def watch(self, info: dict) -> None:
        """Keep the gradient of this render's projected means (call before backward)."""
        packed = info.get("packed")  # (V, 10), u and v first; means2d is a view outside the graph, without a grad
        if packed is not None and packed.requires_grad and len(packed):
            packed.retain_grad()
            self._pending.append((packed, info["visible_ids"]))

    def collect(self) -> None:
        """Add the watched renders' gradients (call after backward)."""
        for packed, ids in self._pending:
            if packed.grad is not None:
                self.total.index_add_(0, ids.cpu(), packed.grad[:, :2].detach().norm(dim=1).cpu().to(self.total.dtype))
                self.count.index_add_(0, ids.cpu(), torch.ones(len(ids)))
        self._pending.clear()

    def mean(self) -> torch.Tensor:
        """(N,) mean gradient norm, 0 for Gaussians no render saw."""
        return torch.where(self.count > 0, self.total / self.count.clamp_min(1), torch.zeros_like(self.total))


def densify(gmap: GaussianMap, grad_mean: torch.Tensor, cfg: GaussianUpdateConfig, rng: np.random.Generator) -> tuple[GaussianMap, int]:
    """3DGS-style densification where the loss says so: the densify_fraction of Gaussians with the largest mean
    view-space gradient (within the max_gaussians cap) get a second Gaussian. Large ones (max scale above
    densify_split_scale metres) are split: both halves shrink by 1.6 and the new one sits at a point drawn from the
    parent; small ones are cloned in place (the following steps pull the two apart). Returns (map, Gaussians added)."""
    n = len(gmap)
    k = min(int(cfg.densify_fraction * n), cfg.max_gaussians - n, int((grad_mean > 0).sum()))
    if k <= 0:
        return gmap, 0
    idx = torch.topk(grad_mean, k).indices
    params = {name: t.detach().clone() for name, t in gmap.parameters().items()}
    with torch.no_grad():
        scales = params["log_scales"][idx].exp()
        split = scales.amax(dim=1) > cfg.densify_split_scale
        gen = torch.Generator().manual_seed(int(rng.integers(2**31)))
        rot = importlib.import_module("scanfleet.stages.gaussians.rasterize").quaternion_to_rotation(params["quats"][idx])
        offset = (rot @ (torch.randn(k, 3, generator=gen, dtype=scales.dtype) * scales)[..., None])[..., 0]
        child = {name: t[idx].clone() for name, t in params.items()}
        child["means"] = torch.where(split[:, None], child["means"] + offset, child["means"])
        shrink = torch.where(split, torch.full_like(split, math.log(1.6), dtype=scales.dtype), torch.zeros_like(split, dtype=scales.dtype))
        child["log_scales"] = child["log_scales"] - shrink[:, None]
        params["log_scales"][idx] = params["log_scales"][idx] - shrink[:, None]
    joined = [torch.cat([params[name], child[name]]) for name in params]
    return GaussianMap(*joined, sh_degree=gmap.sh_degree), k


def frame_losses(gmap: GaussianMap, frame: PreparedFrame, cfg: GaussianUpdateConfig, stats: GradientStats | None = None):
    """(total loss, colour L1, depth L1, rendered rgb) of one frame: colour over all pixels, depth over valid ones.

    The depth term compares the accumulated depth sum_i w_i z_i with the measured depth, so that pixels the map
    leaves transparent are penalised as well as wrong depths.
    """
    rgb, _, _, info = render_frame(gmap, frame, cfg)
    if stats is not None:
        stats.watch(info)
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


def prune_faint(gmap: GaussianMap, cfg: GaussianUpdateConfig) -> tuple[GaussianMap, int]:
    """Remove Gaussians below cfg.prune_opacity, larger than 2 cfg.max_scale or with a non-finite mean; (map, removed)."""
    with torch.no_grad():
        keep = (gmap.opacities >= cfg.prune_opacity) & (gmap.scales.amax(dim=1) <= 2 * cfg.max_scale)
        keep &= torch.isfinite(gmap.means).all(dim=1)
    n_pruned = int((~keep).sum())
    return (gmap.select(keep) if n_pruned else gmap), n_pruned


def update_steps(cfg: GaussianUpdateConfig, n_new_frames: int) -> int:
    """Adam steps of one update: cfg.steps plus cfg.steps_per_new_frame per new frame (rounded)."""
    return cfg.steps + int(round(cfg.steps_per_new_frame * n_new_frames))


def update_gaussians(gmap: GaussianMap | None, new_frames, keyframes_pool=(), cfg: GaussianUpdateConfig = GaussianUpdateConfig()):
    """Seed, optimise and prune the map with new frames; returns (new map, training-log rows (dicts, LOG_COLUMNS)).

    new_frames / keyframes_pool: frames with rgb (H,W,3) uint8, depth (H,W) float32 metres (0 = invalid, NaN
    allowed with a warning), pose camera-to-world (4,4), K (3,3) (or a scanfleet Frame with intrinsics).
    Seeding: one Gaussian per seed_pixel_stride^2 block where the current render has alpha < seed_alpha_threshold
    or a depth error > seed_depth_error. Optimisation: update_steps() Adam steps of L1 colour (+ SSIM) + lambda_depth *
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
    n_steps = update_steps(cfg, len(new))
    densify_step = int(cfg.densify_at * n_steps) if cfg.densify_fraction > 0 else -1
    stats = GradientStats(len(gmap)) if densify_step > 0 else None
    n_densified = 0
    n_blind = 0
    for step in range(n_steps):
        if step == densify_step:
            t0 = time.perf_counter()
            gmap, n_densified = densify(gmap, stats.mean(), cfg, rng)
            opt, stats = _optimizer(gmap, cfg), None
            rows.append(_row("densify", step, n_gaussians=len(gmap), n_added=n_densified, seconds=time.perf_counter() - t0))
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
            loss, color_l1, depth_l1, rgb = frame_losses(gmap, frame, cfg, stats)
            total = total + loss
            color_sum += float(color_l1.detach())
            depth_sum += float(depth_l1.detach())
            mse_sum += float(((rgb.detach() - frame.rgb) ** 2).mean())
        if total.requires_grad:
            total.backward()
            if stats is not None:
                stats.collect()
            opt.step()
        else:  # no Gaussian in any chosen frame's view (a camera turned away from the map): nothing to learn here
            n_blind += 1
        k = len(chosen)
        psnr = 10 * math.log10(1.0 / max(mse_sum / k, 1e-12))
        rows.append(_row("step", step, chosen[0].frame_id if k == 1 else -1, float(total.detach()) / k, color_sum / k, depth_sum / k,
                         psnr, len(gmap), seconds=time.perf_counter() - t0))

    if n_blind:
        log.warning("update_gaussians: %d of %d steps drew frames that see no Gaussian; they trained nothing", n_blind,
                    n_steps)

    # 3. Opacity (and oversize) pruning.
    gmap, n_pruned = prune_faint(gmap, cfg)
    rows.append(_row("prune", n_gaussians=len(gmap), n_pruned=n_pruned, seconds=time.perf_counter() - t_start))
    log.info("update_gaussians: %d new frames, %d Gaussians (%d pruned), %.2f s", len(new), len(gmap), n_pruned,
             time.perf_counter() - t_start)
    return gmap, rows


def prune_chunks(n_new: int, frames_before: int, every: int) -> list[tuple[int, int, bool]]:
    """Split n_new frames, the run having seen frames_before, into (start, stop, prune after) chunks that end where the
    run's frame count reaches a multiple of `every` (prune after: True) or at the last new frame (False otherwise)."""
    chunks, start = [], 0
    while start < n_new:
        stop = min(n_new, start + every - (frames_before + start) % every)
        chunks.append((start, stop, (frames_before + stop) % every == 0))
        start = stop
    return chunks


def update_gaussians_pruning_every(gmap: GaussianMap | None, new_frames, keyframes_pool, cfg: GaussianUpdateConfig,
                                   surface_points: np.ndarray, prune_cfg, frames_before: int):
    """update_gaussians with the paper's ASH pruning every prune_cfg.every_frames frames: (map, log rows, n pruned).

    The new frames are trained in the chunks of prune_chunks(); each chunk is one update_gaussians call (seed,
    optimise, densify, opacity prune) whose older keyframes include the earlier chunks, and after each chunk that
    reaches a multiple of every_frames frames of the run, Gaussians farther than prune_cfg.max_distance from the
    (P, 3) TSDF surface points (metres) are removed (log rows of kind 'surface_prune'). The update's base Adam steps
    (cfg.steps) are shared out over the chunks by their frame counts, so a whole update trains as many steps as one
    update_gaussians call on every new frame.
    """
    frames, pool = list(new_frames), list(keyframes_pool)
    rows: list[dict] = []
    n_pruned = 0
    for start, stop, prune_after in prune_chunks(len(frames), frames_before, prune_cfg.every_frames):
        base_steps = round(cfg.steps * stop / len(frames)) - round(cfg.steps * start / len(frames))
        gmap, chunk_rows = update_gaussians(gmap, frames[start:stop], pool, replace(cfg, steps=base_steps))
        rows += chunk_rows
        pool += frames[start:stop]
        if prune_after and gmap is not None and len(gmap):
            t0 = time.perf_counter()
            gmap, removed = prune_far_from_surface(gmap, surface_points, prune_cfg)
            n_pruned += removed
            rows.append(_row("surface_prune", n_gaussians=len(gmap), n_pruned=removed, seconds=time.perf_counter() - t0))
    return gmap, rows, n_pruned
