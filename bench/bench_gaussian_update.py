"""Online 3DGS training on a scripted sweep of a built-in scene: held-out PSNR, time per update, peak memory.

Run:  .venv/bin/python bench/bench_gaussian_update.py studio [--steps 40] [--frames-per-update 10] [--threads 1]

Frames come from the simulator (sweep capture, default sensor); every --frames-per-update frames,
update_gaussians runs with all earlier frames as the keyframe pool. Held-out views: --test-views seeded
random poses near the sweep stations (position jitter 0.2 m, random yaw, pitch in [-0.3, 0.2] rad);
PSNR is over their pixels with valid depth. This is a stand-in until the flow computes the issue's
metric on the simulator's free-space test views.
"""

from __future__ import annotations

import argparse
import logging
import resource
import time

import numpy as np
import torch

from scanfleet.config import CaptureConfig, RobotConfig, SensorConfig
from scanfleet.datasets.scenes import load_scene
from scanfleet.datasets.simulator import SimulatorSource, sweep_trajectory
from scanfleet.datasets.trajectory import viewpoints_table
from scanfleet.geometry import viewpoint_to_pose
from scanfleet.stages.gaussians import GaussianUpdateConfig, psnr, update_gaussians
from scanfleet.stages.gaussians.frames import prepare_frame
from scanfleet.stages.gaussians.update import render_frame

log = logging.getLogger("bench_gaussian_update")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scene", nargs="?", default="studio")
    parser.add_argument("--steps", type=int, default=GaussianUpdateConfig.steps)
    parser.add_argument("--frames-per-update", type=int, default=10)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--test-views", type=int, default=12)
    parser.add_argument("--seed", type=int, default=123)
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    logging.getLogger("scanfleet").setLevel(logging.WARNING)
    torch.set_num_threads(args.threads)

    scene = load_scene(args.scene)
    source = SimulatorSource(scene, SensorConfig())
    traj = sweep_trajectory(scene, 1, CaptureConfig(source="sweep"), RobotConfig())
    frames = source.capture(viewpoints_table(traj.robot, traj.poses, traj.time_ns))
    rng = np.random.default_rng(args.seed)
    stations = traj.poses[rng.choice(len(traj.poses), min(args.test_views, len(traj.poses)), replace=False)][:, :3, 3]
    test_poses = np.stack([
        viewpoint_to_pose(*(p + rng.uniform(-0.2, 0.2, 3)), rng.uniform(0, 2 * np.pi), rng.uniform(-0.3, 0.2)) for p in stations
    ])
    tests = [prepare_frame(f) for f in source.capture(viewpoints_table(np.zeros(len(test_poses), np.int32), test_poses,
                                                                       np.zeros(len(test_poses), np.int64)))]
    cfg = GaussianUpdateConfig(steps=args.steps)
    log.info("%s: %d sweep frames %dx%d, %d held-out views, %d steps per update, %d torch threads", args.scene, len(frames),
             frames[0].rgb.shape[1], frames[0].rgb.shape[0], len(tests), args.steps, torch.get_num_threads())
    gmap, pool, wall, cpu = None, [], [], []
    for start in range(0, len(frames), args.frames_per_update):
        new = frames[start:start + args.frames_per_update]
        t0, c0 = time.perf_counter(), time.process_time()
        gmap, _ = update_gaussians(gmap, new, pool, cfg)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        pool += new
        with torch.no_grad():
            scores = [psnr(render_frame(gmap, t, cfg)[0], t.rgb, mask=t.depth_np > 0) for t in tests]
        log.info("frames %4d  Gaussians %7d  update %6.2f s wall %6.2f s cpu  held-out PSNR %5.2f dB  peak RSS %4.0f MB",
                 len(pool), len(gmap), wall[-1], cpu[-1], float(np.mean(scores)),
                 resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
    log.info("mean update %.2f s wall, %.2f s cpu", float(np.mean(wall)), float(np.mean(cpu)))


if __name__ == "__main__":
    main()
