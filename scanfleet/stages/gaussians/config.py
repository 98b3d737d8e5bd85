"""Frozen configs of the 3DGS stages (to be moved into scanfleet.config by the lead)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class GaussianUpdateConfig:
    """Seeding, optimisation and pruning of the global Gaussian map in update_gaussians."""

    sh_degree: int = 0
    """SH degree of the colours: 0 (view-independent, default on the CPU) up to 3 (the paper's value)."""
    max_gaussians: int = 300_000
    """Cap on the map size; seeding beyond it keeps a random subset of the new seeds and warns."""
    steps: int = 40
    """Adam steps per update_gaussians call; each step renders frames_per_step frames."""
    frames_per_step: int = 1
    """Frames rendered (and their losses summed) per Adam step."""
    keyframe_sample: int = 4
    """Older keyframes drawn at random from the pool to train beside the new frames (fights forgetting)."""
    new_frame_share: float = 0.5
    """Fraction of steps that train on a new frame; the rest train on the sampled older keyframes."""
    lr_means: float = 2e-3
    """Adam learning rate of the means, metres."""
    lr_log_scales: float = 5e-3
    """Adam learning rate of log(scale)."""
    lr_quats: float = 1e-3
    """Adam learning rate of the (unnormalised) quaternions."""
    lr_opacity_logits: float = 5e-2
    """Adam learning rate of the opacity logits."""
    lr_sh_dc: float = 5e-3
    """Adam learning rate of the degree-0 SH coefficients."""
    lr_sh_rest: float = 2.5e-4
    """Adam learning rate of the higher SH bands."""
    lambda_depth: float = 0.5
    """Weight of the L1 depth loss (metres) beside the L1 colour loss."""
    ssim_weight: float = 0.0
    """Weight w of SSIM in the colour loss (1 - w) L1 + w (1 - SSIM); 0 skips SSIM (cheaper on the CPU)."""
    seed_alpha_threshold: float = 0.5
    """Seed new Gaussians where the current render's alpha is below this."""
    seed_depth_error: float = 0.1
    """Also seed where |rendered depth - measured depth| exceeds this many metres (and alpha is high)."""
    seed_pixel_stride: int = 4
    """Seed one Gaussian per stride x stride pixel block of the seed mask."""
    seed_scale_factor: float = 0.5
    """Initial scale = factor * stride * depth / focal (so neighbouring seeds overlap a little)."""
    seed_opacity: float = 0.7
    """Opacity of new Gaussians."""
    min_scale: float = 1e-3
    """Lower bound of initial scales, metres."""
    max_scale: float = 0.2
    """Upper bound of initial scales, metres; larger Gaussians are pruned after optimisation too."""
    prune_opacity: float = 0.005
    """Gaussians below this opacity after optimisation are removed."""
    image_downscale: int = 1
    """Train on frames downscaled by this integer factor (2 is 4x cheaper); seeding uses the same images."""
    near: float = 0.05
    """Near plane of the training renders, metres."""
    far: float = 12.0
    """Far plane of the training renders, metres; measured depth beyond it is ignored."""
    backend: str = "auto"
    """Rasterizer backend: auto, torch or gsplat."""
    seed: int = 0
    """Random seed of keyframe sampling and seed subsampling."""


@dataclass(frozen=True)
class UncertaintyConfig:
    """Per-pixel projection loss cached into hashed occupied voxels (H_occ), after GS-Planner."""

    voxel_size: float = 0.05
    """Edge of the hashed occupied voxels, metres."""
    lambda_depth: float = 0.5
    """L_proj = L_color + lambda_depth * L_depth (the paper's 0.5)."""
    pixel_stride: int = 2
    """Use every stride-th pixel of each frame (per axis) to build the cache."""
    max_depth: float = 12.0
    """Measured depth beyond this (metres) is ignored."""
    image_downscale: int = 1
    """Render frames downscaled by this integer factor before computing the loss."""
    backend: str = "auto"
    """Rasterizer backend."""


@dataclass(frozen=True)
class PruneConfig:
    """ASH-guided pruning: Gaussians far from every TSDF surface point are removed."""

    max_distance: float = 0.05
    """A Gaussian whose mean is farther than this (metres) from the nearest surface point is pruned."""
