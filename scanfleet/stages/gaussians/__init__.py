"""3D Gaussian splatting map: rasterizer, map model, online update, surface uncertainty, pruning, PLY I/O."""

from scanfleet.stages.gaussians.rasterize import gsplat_available, project_gaussians, rasterize
from scanfleet.stages.gaussians.reference import rasterize_dense

__all__ = ["gsplat_available", "project_gaussians", "rasterize", "rasterize_dense"]
