"""3D Gaussian splatting map: rasterizer, map model, online update, surface uncertainty, pruning, PLY I/O.

Note: ``scanfleet.stages.gaussians.rasterize`` as an attribute is the function; import the module with
``importlib.import_module("scanfleet.stages.gaussians.rasterize")`` if you need its internals.
"""

from scanfleet.config import GaussianUpdateConfig, PruneConfig, UncertaintyConfig
from scanfleet.stages.gaussians.frames import TrainingFrame, prepare_frame
from scanfleet.stages.gaussians.model import GaussianMap, GaussianSeeds, seeds_from_depth
from scanfleet.stages.gaussians.ply import gaussian_ply_properties, read_gaussian_ply, write_gaussian_ply
from scanfleet.stages.gaussians.prune import prune_far_from_surface, surface_keep_mask
from scanfleet.stages.gaussians.quality import psnr, ssim
from scanfleet.stages.gaussians.rasterize import gsplat_available, project_gaussians, rasterize
from scanfleet.stages.gaussians.reference import rasterize_dense
from scanfleet.stages.gaussians.uncertainty import OccupiedVoxelCache, projection_loss, update_surface_uncertainty
from scanfleet.stages.gaussians.update import LOG_COLUMNS, update_gaussians

__all__ = [
    "GaussianMap", "GaussianSeeds", "GaussianUpdateConfig", "LOG_COLUMNS", "OccupiedVoxelCache", "PruneConfig",
    "TrainingFrame", "UncertaintyConfig", "gaussian_ply_properties", "gsplat_available", "prepare_frame",
    "project_gaussians", "projection_loss", "prune_far_from_surface", "psnr", "rasterize", "rasterize_dense",
    "read_gaussian_ply", "seeds_from_depth", "ssim", "surface_keep_mask", "update_gaussians",
    "update_surface_uncertainty", "write_gaussian_ply",
]
