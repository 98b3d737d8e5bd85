"""scanfleet: a centralized multi-robot planner for 3D reconstruction with Gaussian splatting."""

__version__ = "0.1.0"
