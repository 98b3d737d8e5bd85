"""update_tsdf frames per second against a bare VoxelBlockGrid.integrate on the same frames.

Run: .venv/bin/python bench/bench_tsdf.py [--scene apartment] [--width 640 --height 480] [--frames 40]
Prints ours (TsdfMap.integrate: conversions, block lookup, integration, delta bookkeeping), the bare
Open3D calls on pre-made tensors, their ratio (target >= 0.8), and the occupancy update beside it.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import open3d as o3d
import open3d.core as o3c

from scanfleet.config import OccupancyConfig, TsdfConfig
from scanfleet.configure import build_config
from scanfleet.datasets.scenes import load_scene
from scanfleet.datasets.simulator import SimulatorSource, sweep_trajectory
from scanfleet.datasets.trajectory import viewpoints_table
from scanfleet.frames import DEPTH_SCALE
from scanfleet.geometry import Intrinsics, world_to_camera
from scanfleet.stages.occupancy import OccupancyGrid
from scanfleet.stages.tsdf import TsdfMap


def make_frames(scene_name: str, width: int, height: int, n_frames: int):
    """Rendered frames of a sweep of the scene at the given image size."""
    cfg = build_config("default", overrides={"scene": scene_name, "sensor.width": width, "sensor.height": height})
    scene = load_scene(scene_name)
    trajectory = sweep_trajectory(scene, 1, cfg.capture, cfg.robot)
    idx = np.linspace(0, len(trajectory) - 1, n_frames).round().astype(int)
    table = viewpoints_table(trajectory.robot[idx], trajectory.poses[idx], trajectory.time_ns[idx])
    return scene, SimulatorSource(scene, cfg.sensor).capture(table)


def bare_integrate(frames, cfg: TsdfConfig) -> float:
    """Seconds for compute_unique_block_coordinates + integrate on tensors prepared beforehand."""
    grid = o3d.t.geometry.VoxelBlockGrid(("tsdf", "weight", "color"), (o3c.float32, o3c.uint16, o3c.uint16),
                                         ((1), (1), (3)), cfg.voxel_size, cfg.block_resolution, cfg.block_count)
    prepared = []
    for f in frames:
        depth = o3d.t.geometry.Image(o3c.Tensor(np.round(f.depth * DEPTH_SCALE).astype(np.uint16)))
        color = o3d.t.geometry.Image(o3c.Tensor(f.rgb))
        prepared.append((depth, color, o3c.Tensor(f.intrinsics.matrix), o3c.Tensor(world_to_camera(f.pose))))
    start = time.perf_counter()
    for depth, color, k, ext in prepared:
        blocks = grid.compute_unique_block_coordinates(depth, k, ext, DEPTH_SCALE, cfg.depth_max, cfg.trunc_voxels)
        grid.integrate(blocks, depth, color, k, k, ext, DEPTH_SCALE, cfg.depth_max, cfg.trunc_voxels)
    return time.perf_counter() - start


def ours_integrate(frames, cfg: TsdfConfig) -> float:
    """Seconds for TsdfMap.integrate over the frames (from numpy frames)."""
    tsdf_map = TsdfMap(cfg)
    start = time.perf_counter()
    for f in frames:
        tsdf_map.integrate(f)
    return time.perf_counter() - start


def occupancy_update(frames, scene, cfg: OccupancyConfig) -> float:
    """Seconds for the occupancy grid's ray updates over the frames."""
    lo, hi = scene.bounds
    grid = OccupancyGrid.for_bounds(lo, hi, cfg)
    start = time.perf_counter()
    for f in frames:
        grid.integrate(f)
    return time.perf_counter() - start


def bench_tsdf(scene_name: str = "apartment", width: int = 640, height: int = 480, n_frames: int = 40, repeats: int = 3) -> dict:
    """Median timings over repeats; frames per second of ours, bare, and the occupancy update."""
    scene, frames = make_frames(scene_name, width, height, n_frames)
    cfg = build_config("default").tsdf
    bare_integrate(frames[:3], cfg), ours_integrate(frames[:3], cfg)  # warm up allocators and caches
    bare_times, ours_times = [], []
    for _ in range(repeats):  # alternate so that machine noise hits both alike
        bare_times.append(bare_integrate(frames, cfg))
        ours_times.append(ours_integrate(frames, cfg))
    bare, ours = np.median(bare_times), np.median(ours_times)
    occ = np.median([occupancy_update(frames, scene, build_config("default").occupancy) for _ in range(repeats)])
    return {"frames": n_frames, "size": f"{width}x{height}", "voxel_size": cfg.voxel_size,
            "bare_fps": n_frames / bare, "ours_fps": n_frames / ours, "ratio": bare / ours, "occupancy_fps": n_frames / occ,
            "ours_with_occupancy_fps": n_frames / (ours + occ)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default="apartment")
    parser.add_argument("--sizes", default="640x480,160x96")
    parser.add_argument("--frames", type=int, default=40)
    args = parser.parse_args()
    for size in args.sizes.split(","):
        w, h = (int(v) for v in size.split("x"))
        r = bench_tsdf(args.scene, w, h, args.frames)
        print(f"update_tsdf {r['size']} ({r['frames']} frames, voxel {r['voxel_size']} m): ours {r['ours_fps']:.1f} fps, "
              f"bare VoxelBlockGrid.integrate {r['bare_fps']:.1f} fps, ratio {r['ratio']:.2f} (target >= 0.8); "
              f"occupancy update {r['occupancy_fps']:.1f} fps; TSDF + occupancy {r['ours_with_occupancy_fps']:.1f} fps")


if __name__ == "__main__":
    main()
