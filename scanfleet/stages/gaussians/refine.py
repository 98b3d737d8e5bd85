"""The final refinement of the global 3DGS map: once the capture has ended, more Adam steps on all the run's frames.

The online updates train each frame about once (update_gaussians: 40 + 2 per new frame steps, a third of them on
the new frames), which keeps the loop fast and the uncertainty current but leaves the map under-trained. SLAM-style
3DGS systems finish with a pass over all keyframes; this is that pass, with the online update's loss, optimiser and
opacity prune (scanfleet.stages.gaussians.update), each step on one frame drawn uniformly from every frame seen.
"""

from __future__ import annotations

import logging
import math
import time

import numpy as np
import torch

from scanfleet.config import GaussianUpdateConfig, RefineConfig
from scanfleet.stages.gaussians.frames import prepare_frame
from scanfleet.stages.gaussians.model import GaussianMap
# the online update's own optimiser and log rows: the refinement must train exactly as the updates do
from scanfleet.stages.gaussians.update import _optimizer, _row, frame_losses, prune_faint

log = logging.getLogger(__name__)


def refine_gaussians(gmap: GaussianMap, frames, gaussians: GaussianUpdateConfig = GaussianUpdateConfig(),
                     cfg: RefineConfig = RefineConfig(), progress: bool = False) -> tuple[GaussianMap, list[dict]]:
    """cfg.steps Adam steps of the online loss on frames drawn uniformly from `frames` (every frame of the run),
    then the opacity / oversize prune; returns (refined map, training-log rows (LOG_COLUMNS), kind 'step' then 'prune').

    frames: rgb (H,W,3) uint8, depth (H,W) float32 metres, pose camera-to-world (4,4), K (3,3) (scanfleet Frames);
    the map is changed in place and returned. A map without Gaussians, no usable frame or steps = 0: unchanged.
    """
    from tqdm.auto import tqdm

    t_start = time.perf_counter()
    rows: list[dict] = []
    prepared = [p for p in (prepare_frame(f, i, gaussians.image_downscale, gaussians.far, gmap.device)
                            for i, f in enumerate(frames)) if p is not None]
    if cfg.steps == 0 or len(gmap) == 0 or not prepared:
        if cfg.steps and len(gmap):
            log.warning("refine_gaussians: no usable frame among %d; map unchanged", len(frames))
        return gmap, rows
    rng = np.random.default_rng([cfg.seed, len(gmap), len(prepared)])
    opt = _optimizer(gmap, gaussians)
    blind = 0
    for step in tqdm(range(cfg.steps), desc="refine 3DGS", unit="step", disable=not progress, leave=False):
        t0 = time.perf_counter()
        chosen = [prepared[int(rng.integers(len(prepared)))] for _ in range(gaussians.frames_per_step)]
        opt.zero_grad(set_to_none=True)
        total, color_sum, depth_sum, mse_sum = 0.0, 0.0, 0.0, 0.0
        for frame in chosen:
            loss, color_l1, depth_l1, rgb = frame_losses(gmap, frame, gaussians)
            total = total + loss
            color_sum += float(color_l1.detach())
            depth_sum += float(depth_l1.detach())
            mse_sum += float(((rgb.detach() - frame.rgb) ** 2).mean())
        if isinstance(total, torch.Tensor) and total.requires_grad:
            total.backward()
            opt.step()
        else:  # the drawn frames see no Gaussian
            blind += 1
        k = len(chosen)
        rows.append(_row("step", step, chosen[0].frame_id if k == 1 else -1, float(total.detach() if isinstance(total, torch.Tensor) else total) / k, color_sum / k,
                         depth_sum / k, 10 * math.log10(1.0 / max(mse_sum / k, 1e-12)), len(gmap),
                         seconds=time.perf_counter() - t0))
    if blind:
        log.warning("refine_gaussians: %d of %d steps drew frames that see no Gaussian", blind, cfg.steps)
    gmap, n_pruned = prune_faint(gmap, gaussians)
    rows.append(_row("prune", n_gaussians=len(gmap), n_pruned=n_pruned, seconds=time.perf_counter() - t_start))
    log.info("refine_gaussians: %d steps on %d frames, %d Gaussians (%d pruned), %.1f s", cfg.steps, len(prepared),
             len(gmap), n_pruned, time.perf_counter() - t_start)
    return gmap, rows
