"""Online 3DGS training on the scripted sweep of a built-in scene: held-out PSNR per update, time per update, peak memory.

Run:  .venv/bin/python bench/bench_gaussian_update.py studio [--robots 2] [--set gaussians.steps=60 ...]

Frames come from the simulator along the run's sweep capture (default config: stations 1 m apart, 4 yaws x 2
pitches); update_gaussians runs on each iteration's frames (capture.views_per_iteration per robot) with all
earlier frames as the keyframe pool, as in the flow. PSNR is the run's metric: the mean over the scene's
metrics.n_test_views held-out views (seeded random free-space poses, pitch -20..+10 degrees). The flow also
prunes against the TSDF every 30 frames; this bench trains the map alone (the flow's figure is in its metrics).
"""

from __future__ import annotations

import argparse
import logging
import resource
import time

import numpy as np
import torch

from scanfleet.configure import build_config
from scanfleet.datasets.scenes import load_scene
from scanfleet.datasets.simulator import SimulatorSource, sweep_trajectory
from scanfleet.datasets.trajectory import viewpoints_table
from scanfleet.run.perception import held_out_truth, render_quality
from scanfleet.stages.gaussians import update_gaussians

log = logging.getLogger("bench_gaussian_update")


def iteration_chunks(robot: np.ndarray, per_robot: int) -> list[np.ndarray]:
    """Frame indices of each iteration: the next per_robot views of every robot, as the scripted capture groups them."""
    own = [np.flatnonzero(robot == r) for r in np.unique(robot)]
    chunks, start = [], 0
    while any(start < len(o) for o in own):
        chunks.append(np.concatenate([o[start:start + per_robot] for o in own]))
        start += per_robot
    return chunks


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scene", nargs="?", default="studio")
    parser.add_argument("--robots", type=int, default=2)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override, as on the CLI")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    logging.getLogger("scanfleet").setLevel(logging.WARNING)
    overrides = {"scene": args.scene, "robots": args.robots, "capture.source": "sweep"}
    overrides.update(dict(item.split("=", 1) for item in args.set))
    config = build_config("default", overrides=overrides)
    torch.set_num_threads(config.gaussians.threads)

    scene = load_scene(args.scene)
    source = SimulatorSource(scene, config.sensor, config.seed)
    traj = sweep_trajectory(scene, config.robots, config.capture, config.robot)
    frames = source.capture(viewpoints_table(traj.robot, traj.poses, traj.time_ns))
    views, truths = held_out_truth(scene, config, source.renderer)
    chunks = iteration_chunks(traj.robot, config.capture.views_per_iteration)
    log.info("%s: %d sweep frames %dx%d in %d updates, %d held-out views, %d steps per update, %d torch threads",
             args.scene, len(frames), config.sensor.width, config.sensor.height, len(chunks), len(views),
             config.gaussians.steps, torch.get_num_threads())
    gmap, pool, wall, cpu = None, [], [], []
    for chunk in chunks:
        new = [frames[i] for i in chunk]
        t0, c0 = time.perf_counter(), time.process_time()
        gmap, _ = update_gaussians(gmap, new, pool, config.gaussians)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        pool += new
        scores = render_quality(gmap, views, truths, config)[0]
        log.info("frames %4d  Gaussians %7d  update %6.2f s wall %6.2f s cpu  held-out PSNR %5.2f dB  peak RSS %4.0f MB",
                 len(pool), len(gmap), wall[-1], cpu[-1], float(np.mean(scores)),
                 resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
    log.info("mean update %.2f s wall, %.2f s cpu", float(np.mean(wall)), float(np.mean(cpu)))


if __name__ == "__main__":
    main()
