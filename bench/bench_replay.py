"""Replay time against recording time for a synthetic two-robot 640 x 480 recording, and the quality each setting gives.

Run:  .venv/bin/python bench/bench_replay.py [--frames 520] [--fps 5] [--settings defaults,denser,...] [--json out.json]

The recording: two robots driving through the built-in `studio` (0.3 m/s along the rooms' sweep stations, the
camera swinging +-50 degrees around the driving direction at 1 m height, pitch -10 degrees), rendered by the
simulator at 640 x 480 (90 x 74 degrees) at --fps frames per second per robot, written as a ROS1 bag (jpeg colour,
16UC1 depth, 200 Hz T265 odometry). It is cached under ~/.cache/scanfleet/bench_replay/ (its generation is not
timed). Each setting replays it through the whole DAG inline (`run_reconstruction`, no Prefect) from an empty run
folder, with the `default` preset and `studio` as the ground truth, and prints:

  replay s / recording s    the wall time of the whole replay (reading, every stage, final products) over the
                            recording's duration (the target is about 3 on this 2-core machine)
  frames                    frames replayed (after keyframe selection) of the frames recorded
  recall, accuracy          TSDF mesh against the scene (5 cm recall; cm)
  PSNR                      the final 3DGS map on 20 held-out views of the scene (160 x 96), dB

Settings whose full replay would take too long (full resolution) run on the first --prefix-seconds of the
recording instead, and their ratio is against that prefix's duration (marked "prefix").
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import tempfile
import time
from pathlib import Path

import numpy as np

log = logging.getLogger("bench_replay")

WIDTH, HEIGHT, HFOV, VFOV = 640, 480, 90.0, 74.0
SPEED = 0.3  # m/s
SETTINGS = {
    # name: (overrides, run on a prefix only)
    "defaults": ({}, False),
    "denser": ({"replay.keyframe_translation_m": 0.1, "replay.keyframe_rotation_deg": 10.0,
                "replay.frames_per_iteration": 40}, False),
    "every_frame": ({"replay.keyframe_translation_m": 0.0, "replay.keyframe_rotation_deg": 0.0}, False),
    "width_320": ({"replay.image_width_limit": 320}, False),
    "no_background_read": ({"replay.background_read": False}, False),
    "full_res_every_frame": ({"replay.image_width_limit": 0, "replay.keyframe_translation_m": 0.0,
                              "replay.keyframe_rotation_deg": 0.0, "replay.background_read": False}, True),
}


def robot_paths(scene, n_robots: int) -> list[np.ndarray]:
    """Per robot (M, 2) waypoints: the sweep stations of the rooms it is given, in order."""
    from scanfleet.config import CaptureConfig, RobotConfig
    from scanfleet.datasets.simulator import sweep_trajectory

    traj = sweep_trajectory(scene, n_robots, CaptureConfig(sweep_spacing=1.0, sweep_yaw_steps=1, sweep_pitches_deg=(0.0,)),
                            RobotConfig())
    xy = traj.poses[:, :2, 3]
    return [xy[traj.robot == r] for r in range(n_robots)]


def drive(waypoints: np.ndarray, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T, 2) positions and (T,) headings at times (s) driving waypoints back and forth at SPEED."""
    seg = np.diff(waypoints, axis=0)
    lengths = np.linalg.norm(seg, axis=1)
    keep = lengths > 1e-6
    seg, lengths, starts = seg[keep], lengths[keep], waypoints[:-1][keep]
    total = lengths.sum()
    cum = np.concatenate([[0.0], np.cumsum(lengths)])
    s = (times * SPEED) % (2 * total)
    backwards = s > total
    s = np.where(backwards, 2 * total - s, s)
    k = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(lengths) - 1)
    frac = (s - cum[k]) / lengths[k]
    pos = starts[k] + frac[:, None] * seg[k]
    heading = np.arctan2(seg[k, 1], seg[k, 0]) + np.where(backwards, np.pi, 0.0)
    return pos, heading


def make_recording(path: Path, n_frames: int, fps: float, scene_name: str = "studio") -> float:
    """Render and write the recording (module docstring); returns its duration in seconds."""
    from scanfleet.datasets.bag_writer import write_bag
    from scanfleet.datasets.renderer import Renderer
    from scanfleet.datasets.scenes import load_scene
    from scanfleet.frames import Frame
    from scanfleet.geometry import Intrinsics, viewpoint_to_pose

    scene = load_scene(scene_name)
    renderer = Renderer(scene)
    intr = Intrinsics.from_fov(WIDTH, HEIGHT, HFOV, VFOV)
    per_robot = int(math.ceil(n_frames / 2))
    times = np.arange(per_robot) / fps
    frames = []
    start = time.perf_counter()
    for r, waypoints in enumerate(robot_paths(scene, 2)):
        pos, heading = drive(waypoints, times)
        for i, t in enumerate(times):
            yaw = heading[i] + np.radians(50.0) * np.sin(2 * np.pi * t / 8.0 + r)
            pose = viewpoint_to_pose(pos[i, 0], pos[i, 1], scene.floor_z + 1.0, yaw, np.radians(-10.0))
            view = renderer.render(pose, intr, max_range=5.0, min_range=0.1)
            frames.append(Frame(r, int(1e9 + t * 1e9) + r * 1000, pose, intr, view.rgb, view.depth))
    log.info("rendered %d frames at %dx%d in %.0f s", len(frames), WIDTH, HEIGHT, time.perf_counter() - start)
    write_bag(frames, path, "ros1", color_encoding="jpeg", depth_encoding="16UC1", odometry_rate_hz=200.0, overwrite=True)
    return float(times[-1] + 1.0 / fps)


def held_out_psnr(run_dir: Path, config) -> tuple[float, int]:
    """PSNR of the run's final 3DGS map on the scene's held-out views (as a simulated run measures it), and its size."""
    from scanfleet.datasets.scenes import load_scene
    from scanfleet.run.perception import gaussians_from_table, held_out_truth, render_quality
    from scanfleet.store import RunStore

    store = RunStore(run_dir.parent, run_dir.name)
    last = store.iterations()[-1]
    out = store.outputs(last, "prune") or store.outputs(last, "update_gaussians")
    if out is None:
        return float("nan"), 0
    gmap = gaussians_from_table(out.table("gaussians"))
    scene = load_scene(config.scene)
    views, truths = held_out_truth(scene, config)
    psnrs, _, _ = render_quality(gmap, views, truths, config)
    return float(np.mean(psnrs)), len(gmap)


def replay(bag: Path, overrides: dict, out: Path, until_s: float | None) -> dict:
    """Replay the bag with the default preset and these overrides; wall time and quality."""
    from scanfleet.config import apply_overrides
    from scanfleet.configure import build_config
    from scanfleet.run.pipeline import run_reconstruction

    cfg = apply_overrides(build_config("default"), {"capture.source": "replay", "replay.paths": str(bag),
                                                   "replay.robots_from_namespaces": True, "scene": "studio", **overrides})
    path = bag
    if until_s is not None:  # a prefix of the recording, as its own bag
        path = prefix_bag(bag, until_s, out / "prefix.bag")
        cfg = apply_overrides(cfg, {"replay.paths": str(path)})
    import resource

    start, cpu0 = time.perf_counter(), resource.getrusage(resource.RUSAGE_SELF)
    summary = run_reconstruction(cfg, out / "runs", progress=False)
    wall = time.perf_counter() - start
    cpu1 = resource.getrusage(resource.RUSAGE_SELF)
    cpu = (cpu1.ru_utime - cpu0.ru_utime) + (cpu1.ru_stime - cpu0.ru_stime)
    psnr, gaussians = held_out_psnr(summary.run_dir, cfg)
    from scanfleet.inspect import load_run

    per_stage = load_run(summary.run_dir).timings().groupby("stage")["wall_s"].sum().sort_values(ascending=False)
    return {"wall_s": wall, "cpu_s": cpu, "frames": int(summary.views), "recall": summary.metrics.get("recall"),
            "accuracy_cm": summary.metrics.get("accuracy_cm"), "psnr_db": psnr, "gaussians": gaussians,
            "iterations": int(summary.iterations), "stage_s": {k: round(float(v), 1) for k, v in per_stage.items()}}


def prefix_bag(bag: Path, until_s: float, dest: Path) -> Path:
    """The first until_s seconds of a recording, rewritten as a bag."""
    from scanfleet.datasets.bag_writer import write_bag
    from scanfleet.datasets.bags import BagFrameSource

    frames = list(BagFrameSource(bag, robots_from_namespaces=True))
    t0 = frames[0].time_ns
    keep = [f for f in frames if f.time_ns - t0 < until_s * 1e9]
    write_bag(keep, dest, "ros1", color_encoding="jpeg", odometry_rate_hz=200.0, overwrite=True)
    return dest


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=520, help="frames over both robots (at least 500 for the README figure)")
    parser.add_argument("--fps", type=float, default=5.0, help="frames per second per robot")
    parser.add_argument("--settings", default=",".join(SETTINGS), help=f"comma-separated, of {', '.join(SETTINGS)}")
    parser.add_argument("--prefix-seconds", type=float, default=10.0, help="recording seconds for the prefix-only settings")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    logging.getLogger("scanfleet").setLevel(logging.WARNING)

    cache = Path.home() / ".cache" / "scanfleet" / "bench_replay"
    cache.mkdir(parents=True, exist_ok=True)
    bag = cache / f"studio-{args.frames}-{WIDTH}x{HEIGHT}-{args.fps:g}fps.bag"
    meta = bag.with_suffix(".json")
    if bag.is_file() and meta.is_file():
        duration = json.loads(meta.read_text())["duration_s"]
    else:
        duration = make_recording(bag, args.frames, args.fps)
        meta.write_text(json.dumps({"duration_s": duration}))
    log.info("recording %s: %d frames, %.1f s, %.0f MB", bag.name, args.frames, duration, bag.stat().st_size / 1e6)

    rows = []
    for name in [s for s in args.settings.split(",") if s]:
        overrides, prefix_only = SETTINGS[name]
        with tempfile.TemporaryDirectory() as tmp:
            until = args.prefix_seconds if prefix_only else None
            log.info("replaying with %s%s", name, f" (first {until:g} s)" if until else "")
            result = replay(bag, overrides, Path(tmp), until)
        recorded = min(duration, until) if until else duration
        recorded_frames = int(round(args.frames * recorded / duration))
        rows.append({"setting": name, "recording_s": recorded, "ratio": result["wall_s"] / recorded,
                     "recorded_frames": recorded_frames, "prefix": bool(until), **result})
        log.info("%s: %.0f s for %.0f s of recording (x%.2f)", name, result["wall_s"], recorded, result["wall_s"] / recorded)

    print(f"\nreplay of a two-robot {WIDTH}x{HEIGHT} recording, {args.frames} frames, {duration:.0f} s (default preset, studio)")
    print(f"load average at the end {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores (the wall times scale with it; CPU s less)")
    print(f"{'setting':22s} {'replay s':>9s} {'cpu s':>7s} {'rec. s':>7s} {'ratio':>6s} {'frames':>11s} {'recall':>7s} {'acc cm':>7s} {'PSNR':>6s} {'gauss':>7s}")
    for r in rows:
        print(f"{r['setting']:22s} {r['wall_s']:9.1f} {r['cpu_s']:7.0f} {r['recording_s']:7.1f} {r['ratio']:6.2f} "
              f"{r['frames']:5d}/{r['recorded_frames']:<5d} {r['recall']:7.3f} {r['accuracy_cm']:7.2f} {r['psnr_db']:6.2f} "
              f"{(r['gaussians'] or 0):7.0f}" + ("  (prefix)" if r["prefix"] else ""))
    print("\nseconds per stage, summed over the iterations (the rest of the replay time: reading, final mesh and metrics)")
    for r in rows:
        print(f"{r['setting']:22s} {r['iterations']:3d} iterations: " + ", ".join(f"{k} {v:.0f}" for k, v in list(r["stage_s"].items())[:6]))
    if args.json:
        args.json.write_text(json.dumps({"frames": args.frames, "duration_s": duration, "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
