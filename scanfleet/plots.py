"""Pictures of a run: top-down maps (matplotlib, PNG)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from scanfleet.stages.occupancy import FREE, OCCUPIED, OccupancyGrid  # noqa: E402


def occupancy_topdown(grid: OccupancyGrid, z_min: float, z_max: float) -> np.ndarray:
    """(ny, nx) int8 top-down view of the band z_min..z_max: occupied if any cell is, else free if any is, else unknown."""
    states = grid.states()
    k0 = int(np.clip(np.floor((z_min - grid.origin[2]) / grid.resolution + 1e-6), 0, grid.shape[2] - 1))
    k1 = int(np.clip(np.ceil((z_max - grid.origin[2]) / grid.resolution), k0 + 1, grid.shape[2]))
    band = states[:, :, k0:k1]
    top = np.zeros(grid.shape[:2], np.int8)
    top[(band == FREE).any(axis=2)] = FREE
    top[(band == OCCUPIED).any(axis=2)] = OCCUPIED
    return top.T


def draw_occupancy(ax, grid: OccupancyGrid, z_min: float, z_max: float) -> None:
    """Draw the top-down occupancy (unknown grey, free white, occupied black) on a matplotlib axis, in metres."""
    top = occupancy_topdown(grid, z_min, z_max)
    rgb = np.full(top.shape + (3,), 0.75)
    rgb[top == FREE] = 1.0
    rgb[top == OCCUPIED] = 0.1
    extent = (grid.origin[0], grid.origin[0] + grid.shape[0] * grid.resolution,
              grid.origin[1], grid.origin[1] + grid.shape[1] * grid.resolution)
    ax.imshow(rgb, origin="lower", extent=extent, interpolation="nearest")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal")


def save_occupancy_topdown(grid: OccupancyGrid, path: Path, camera_height: float = 1.0, title: str = "") -> Path:
    """Write a PNG of the occupancy grid seen from above (band 0.1 m above the floor to the camera height + 0.3 m)."""
    floor = grid.origin[2] + grid.cfg.margin
    fig, ax = plt.subplots(figsize=(8, 6), dpi=100)
    draw_occupancy(ax, grid, floor + 0.1, floor + camera_height + 0.3)
    ax.set_title(title or "occupancy (grey unknown, white free, black occupied)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
