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


ROBOT_COLORS = ("tab:red", "tab:blue", "tab:green", "tab:orange", "tab:purple", "tab:brown", "tab:pink", "tab:olive")


def save_run_topdown(store, iterations: int, grid: OccupancyGrid, path: Path, floor_z: float = 0.0,
                     camera_height: float = 1.0, title: str = "") -> Path:
    """Write a PNG of a run from above: occupancy, the last frontiers and tasks, each robot's path and views in its colour."""
    fig, ax = plt.subplots(figsize=(9, 7), dpi=100)
    draw_occupancy(ax, grid, floor_z + 0.1, floor_z + camera_height + 0.3)
    paths: dict[int, list[np.ndarray]] = {}
    views: dict[int, list[np.ndarray]] = {}
    last_frontiers = last_tasks = None
    for it in range(iterations):
        ingest = store.outputs(it, "ingest")
        if ingest is not None:
            v = ingest.table("viewpoints")
            for r in np.unique(v["robot"].to_numpy()):
                sel = v["robot"].to_numpy() == r
                views.setdefault(int(r), []).append(np.stack([v["x"].to_numpy()[sel], v["y"].to_numpy()[sel]], axis=1))
        planned = store.outputs(it, "plan_paths")
        if planned is not None:
            t = planned.table("trajectories")
            for r in np.unique(t["robot"].to_numpy()):
                sel = t["robot"].to_numpy() == r
                paths.setdefault(int(r), []).append(np.stack([t["x"].to_numpy()[sel], t["y"].to_numpy()[sel]], axis=1))
        generated = store.outputs(it, "generate_tasks")
        if generated is not None:
            last_frontiers, last_tasks = generated.table("frontiers"), generated.table("tasks")
    if last_frontiers is not None and last_frontiers.num_rows:
        ax.scatter(last_frontiers["x"].to_numpy(), last_frontiers["y"].to_numpy(), s=2, c="gold", label="frontiers (last)")
    if last_tasks is not None and last_tasks.num_rows:
        ax.scatter(last_tasks["x"].to_numpy(), last_tasks["y"].to_numpy(), marker="*", s=80, c="magenta",
                   edgecolors="k", linewidths=0.5, label="tasks (last)", zorder=4)
    for r in sorted(set(paths) | set(views)):
        color = ROBOT_COLORS[r % len(ROBOT_COLORS)]
        for segment in paths.get(r, []):
            ax.plot(segment[:, 0], segment[:, 1], "-", color=color, lw=1.5)
        if views.get(r):
            pts = np.concatenate(views[r])
            ax.scatter(pts[:, 0], pts[:, 1], s=6, color=color, label=f"robot {r} views")
            ax.scatter(pts[:1, 0], pts[:1, 1], s=60, marker="o", facecolors="none", edgecolors=color, linewidths=2)
    ax.legend(loc="upper right", fontsize=7, framealpha=0.8)
    ax.set_title(title or "run from above")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def save_scene_check(scene, check, path: Path) -> Path:
    """Top-down picture of a scene check: the mesh's faces by height, the free floor, the reachable floor
    (hatched by room) and the floor height, so a user sees whether robots have somewhere to go."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(8, 7))
    c = scene.face_centroids
    order = np.argsort(c[:, 2])
    ax.scatter(c[order, 0], c[order, 1], c=c[order, 2], s=0.5, cmap="Greys", alpha=0.5, rasterized=True)
    res = 0.05
    ox, oy = check.origin
    nx, ny = check.free_floor.shape
    extent = (ox, ox + nx * res, oy, oy + ny * res)
    ax.imshow(np.where(check.free_floor.T, 1.0, np.nan), origin="lower", extent=extent, cmap="Blues", vmin=0, vmax=2, alpha=0.5)
    rooms = np.where(check.reachable & (check.room_map >= 0), check.room_map, -1).astype(float)
    rooms[rooms < 0] = np.nan
    if np.isfinite(rooms).any():
        ax.imshow(rooms.T, origin="lower", extent=extent, cmap="tab10", alpha=0.45, interpolation="nearest")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"{check.name}: floor {check.floor_z:.2f} m, free {check.free_floor_area:.1f} m², "
                 f"reachable {check.reachable_floor_area:.1f} m², {len(check.rooms)} rooms", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def save_replay_starts(path: Path, tracks: dict, starts: list[dict], title: str = "") -> Path:
    """Top-down picture of recorded robots in the world: each robot's camera path (odometry placed by its start
    transform, robot r in colour C<r>) and its start frame (world <- odom) with its x axis, labelled with where
    the transform came from (config, identity default, ICP with its fitness)."""
    from scanfleet.geometry import pose_from_translation_quat

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(7, 6))
    for record in starts:
        r = int(record["robot"])
        colour = f"C{r % 10}"
        xyz = tracks.get(r)
        if xyz is not None and len(xyz):
            ax.plot(xyz[:, 0], xyz[:, 1], "-", color=colour, lw=1.2)
            ax.plot(xyz[-1, 0], xyz[-1, 1], "s", color=colour, ms=4)
        s = record["start"]
        start = pose_from_translation_quat(np.array(s[:3]), np.array(s[3:]))
        x_axis = start[:3, 0]
        label = f"robot {r}{' ' + record['namespace'] if record.get('namespace') else ''}: {record['source']}"
        if "fitness" in record:
            label += f" (fitness {record['fitness']:.2f}, RMSE {100 * record['plane_rmse_m']:.1f} cm, overlap {record['overlap']:.2f})"
        ax.plot(start[0, 3], start[1, 3], "o", color=colour, ms=7, label=label)
        ax.arrow(start[0, 3], start[1, 3], 0.4 * x_axis[0], 0.4 * x_axis[1], color=colour, width=0.02, length_includes_head=True)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(fontsize=7, loc="best")
    ax.set_title(f"{title}: start transforms (o, arrow: odometry x axis) and camera paths", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
