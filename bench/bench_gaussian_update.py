"""Online 3DGS training on the scripted sweep of a built-in scene: time per update split by part, held-out PSNR.

Run:  .venv/bin/python bench/bench_gaussian_update.py apartment [--robots 4] [--frames-per-update 160] [--updates 4]
          [--backends cpp,torch] [--set gaussians.steps=60 ...]

Frames come from the simulator along the sweep capture; each update takes the next --frames-per-update frames
(default: capture.views_per_iteration per robot; the autonomous apartment run ingests about 160 per
iteration) with all earlier frames as the keyframe pool, and does what the run's update_gaussians stage does:
update_gaussians (seeding, Adam steps, opacity pruning), update_surface_uncertainty (H_occ) and the snapshot
tables (gaussians, occupied_voxels) written as Parquet. Each part is timed (wall seconds; on a shared machine
compare the parts and the backends of the same run, not absolute figures). With several --backends the same
updates run once per backend and the last line gives the ratio of their update times. PSNR is the run's metric:
the mean over metrics.n_test_views held-out views. The flow also prunes against the TSDF every 30 frames;
this bench trains the map alone.
"""

from __future__ import annotations

import argparse
import logging
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import torch

from scanfleet.configure import build_config
from scanfleet.datasets.scenes import load_scene
from scanfleet.datasets.simulator import SimulatorSource, sweep_trajectory
from scanfleet.datasets.trajectory import viewpoints_table
from scanfleet.run.perception import gaussians_table, held_out_truth, occupied_voxels_table, render_quality
from scanfleet.stages.gaussians import update_gaussians
from scanfleet.stages.gaussians.uncertainty import update_surface_uncertainty

log = logging.getLogger("bench_gaussian_update")
PARTS = ("seed", "steps", "prune", "uncertainty", "snapshot")


def iteration_chunks(robot: np.ndarray, per_robot: int) -> list[np.ndarray]:
    """Frame indices of each iteration: the next per_robot views of every robot, as the scripted capture groups them."""
    own = [np.flatnonzero(robot == r) for r in np.unique(robot)]
    chunks, start = [], 0
    while any(start < len(o) for o in own):
        chunks.append(np.concatenate([o[start:start + per_robot] for o in own]))
        start += per_robot
    return chunks


def run_updates(config, frames, chunks, views, truths, out_dir: Path) -> list[dict]:
    """Run the stage's work on each chunk; one dict of part -> seconds (and PSNR, Gaussians) per update."""
    torch.set_num_threads(config.gaussians.threads)
    gmap, cache, pool, results = None, None, [], []
    for index, chunk in enumerate(chunks):
        new = [frames[i] for i in chunk]
        t0 = time.perf_counter()
        gmap, rows = update_gaussians(gmap, new, pool, config.gaussians)
        t1 = time.perf_counter()
        cache, _, _ = update_surface_uncertainty(gmap, new, cache, config.uncertainty)
        t2 = time.perf_counter()
        pq.write_table(gaussians_table(gmap), out_dir / f"gaussians_{index}.parquet")
        pq.write_table(occupied_voxels_table(cache), out_dir / f"occupied_voxels_{index}.parquet")
        t3 = time.perf_counter()
        pool += new
        seed = sum(r["seconds"] for r in rows if r["kind"] == "seed")
        steps = sum(r["seconds"] for r in rows if r["kind"] == "step")
        n_steps = sum(1 for r in rows if r["kind"] == "step")
        part = {"seed": seed, "steps": steps, "prune": max(t1 - t0 - seed - steps, 0.0), "uncertainty": t2 - t1,
                "snapshot": t3 - t2, "total": t3 - t0, "n_steps": n_steps, "frames": len(new), "gaussians": len(gmap)}
        part["psnr"] = float(np.mean(render_quality(gmap, views, truths, config)[0])) if views is not None else float("nan")
        results.append(part)
        log.info("%-5s update %2d: %3d frames %7d Gaussians | seed %5.2f  steps %5.2f (%3d, %4.0f ms each)  prune+prep %4.2f  "
                 "uncertainty %5.2f  snapshot %4.2f | total %6.2f s | held-out PSNR %5.2f dB",
                 config.gaussians.backend, index, len(new), len(gmap), seed, steps, n_steps, 1e3 * steps / max(n_steps, 1),
                 part["prune"], part["uncertainty"], part["snapshot"], part["total"], part["psnr"])
    return results


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scene", nargs="?", default="studio")
    parser.add_argument("--robots", type=int, default=2)
    parser.add_argument("--frames-per-update", type=int, default=None, help="frames per update (default: views_per_iteration x robots)")
    parser.add_argument("--updates", type=int, default=None, help="stop after this many updates")
    parser.add_argument("--backends", default="auto", help="comma-separated rasterizer backends to run in turn, e.g. cpp,torch")
    parser.add_argument("--no-psnr", action="store_true", help="skip the held-out views (faster)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override, as on the CLI")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    logging.getLogger("scanfleet").setLevel(logging.WARNING)
    overrides = {"scene": args.scene, "robots": args.robots, "capture.source": "sweep"}
    overrides.update(dict(item.split("=", 1) for item in args.set))
    base = build_config("default", overrides=overrides)

    scene = load_scene(args.scene)
    source = SimulatorSource(scene, base.sensor, base.seed)
    traj = sweep_trajectory(scene, base.robots, base.capture, base.robot)
    frames = source.capture(viewpoints_table(traj.robot, traj.poses, traj.time_ns))
    views, truths = (None, None) if args.no_psnr else held_out_truth(scene, base, source.renderer)
    if args.frames_per_update:
        chunks = [np.arange(i, min(i + args.frames_per_update, len(frames))) for i in range(0, len(frames), args.frames_per_update)]
    else:
        chunks = iteration_chunks(traj.robot, base.capture.views_per_iteration)
    chunks = chunks[:args.updates] if args.updates else chunks
    log.info("%s: %d sweep frames %dx%d in %d updates of about %d frames, %d steps per update, %d torch threads",
             args.scene, sum(len(c) for c in chunks), base.sensor.width, base.sensor.height, len(chunks), len(chunks[0]),
             base.gaussians.steps, base.gaussians.threads)
    totals = {}
    with tempfile.TemporaryDirectory() as tmp:
        for backend in args.backends.split(","):
            config = build_config("default", overrides={**overrides, "gaussians.backend": backend, "uncertainty.backend": backend})
            results = run_updates(config, frames, chunks, views, truths, Path(tmp))
            mean = {p: float(np.mean([r[p] for r in results])) for p in (*PARTS, "total")}
            totals[backend] = mean["total"]
            log.info("%-5s mean per update: %s | total %.2f s | last PSNR %.2f dB", backend,
                     "  ".join(f"{p} {mean[p]:.2f} s ({100 * mean[p] / mean['total']:.0f}%)" for p in PARTS), mean["total"],
                     results[-1]["psnr"])
    if len(totals) > 1:
        first, *rest = totals
        for other in rest:
            log.info("update time %s / %s: %.2f", other, first, totals[other] / totals[first])


if __name__ == "__main__":
    main()
