"""Renderer throughput: our full render (rays, cast, depth, instances, shading) against a bare cast_rays.

Run: ``python bench/bench_renderer.py [scene] [width] [height] [n_views]``.
Both sides cast the same rays into the same RaycastingScene; the bare side's rays are built
beforehand and not timed. Timings alternate view by view and keep the best of ``repeats``
passes, to damp the noise of a shared machine.
"""

from __future__ import annotations

import json
import logging
import sys
import time

import numpy as np

log = logging.getLogger(__name__)


def _bench_poses(scene, n_views: int) -> np.ndarray:
    """(n, 4, 4) camera poses at 1.0 m above the floor, spread over the scene, looking in varied directions."""
    from scanfleet.geometry import viewpoint_to_pose

    starts = scene.start_poses(n_views)
    yaws = starts[:, 2] + np.linspace(0.0, 2.0 * np.pi, n_views, endpoint=False)
    return np.stack([viewpoint_to_pose(x, y, scene.floor_z + 1.0, yaw, -0.1) for (x, y, _), yaw in zip(starts, yaws)])


def bench_renderer(scene_name: str = "apartment", width: int = 640, height: int = 480, n_views: int = 20,
                   repeats: int = 3, seed: int = 0) -> dict:
    """Rays per second of Renderer.render against bare RaycastingScene.cast_rays on the same rays and scene."""
    import open3d as o3d

    from scanfleet.datasets.renderer import Renderer, default_intrinsics
    from scanfleet.datasets.scenes import load_scene

    t0 = time.perf_counter()
    scene = load_scene(scene_name, seed=seed)
    t1 = time.perf_counter()
    renderer = Renderer(scene)
    t2 = time.perf_counter()
    intr = default_intrinsics(width, height)
    poses = _bench_poses(scene, n_views)
    bare_rays = [o3d.core.Tensor(renderer.rays(p[None], intr)) for p in poses]
    renderer.render(poses[0], intr)  # warm-up
    renderer.raycasting.cast_rays(bare_rays[0])
    best_ours, best_bare = np.full(n_views, np.inf), np.full(n_views, np.inf)
    for _ in range(repeats):
        for i, pose in enumerate(poses):
            s = time.perf_counter()
            renderer.raycasting.cast_rays(bare_rays[i])
            best_bare[i] = min(best_bare[i], time.perf_counter() - s)
            s = time.perf_counter()
            renderer.render(pose, intr)
            best_ours[i] = min(best_ours[i], time.perf_counter() - s)
    n_rays = n_views * width * height
    ours, bare = n_rays / best_ours.sum(), n_rays / best_bare.sum()
    return {
        "scene": scene_name, "width": width, "height": height, "n_views": n_views, "n_faces": scene.n_faces,
        "scene_build_s": round(t1 - t0, 3), "renderer_build_s": round(t2 - t1, 3),
        "ours_rays_per_s": round(ours), "bare_rays_per_s": round(bare), "ratio": round(ours / bare, 3),
        "ours_ms_per_view": round(1e3 * best_ours.mean(), 2), "bare_ms_per_view": round(1e3 * best_bare.mean(), 2),
    }


def main(argv: list[str]) -> None:
    """Print the benchmark for the scene, width, height and view count given on the command line."""
    logging.basicConfig(level=logging.WARNING)
    args = dict(zip(("scene_name", "width", "height", "n_views"), argv))
    for key in ("width", "height", "n_views"):
        if key in args:
            args[key] = int(args[key])
    result = bench_renderer(**args)
    print(json.dumps(result, indent=2))
    print(f"renderer: ours {result['ours_rays_per_s'] / 1e6:.2f} M rays/s, bare cast_rays "
          f"{result['bare_rays_per_s'] / 1e6:.2f} M rays/s, ratio {result['ratio']:.2f} (target >= 0.8)")


if __name__ == "__main__":
    main(sys.argv[1:])
