"""Bag reading + decoding throughput for 640x480 frames: ROS1, ROS2 sqlite3 and ROS2 mcap.

Run:  .venv/bin/python bench/bench_bags.py [--frames 100] [--repeats 3] [--width 640 --height 480] [--json out.json]

Writes a bag of --frames frames (one robot, textured colour, smooth depth, 200 Hz T265-style
odometry) per format and encoding into a temporary folder, then times BagFrameSource reading it
back to Frames (deserialisation, colour/depth pairing, pose slerp, colour and depth decoding).
Each figure is the best of --repeats passes (the bag is in the page cache after writing, as on a
second replay). The distorted case adds undistortion of colour (bilinear) and depth (nearest).
"""

from __future__ import annotations

import argparse
import json
import logging
import tempfile
import time
from pathlib import Path

import numpy as np

from scanfleet.datasets.bag_writer import BagWriter, write_bag
from scanfleet.datasets.bags import BagFrameSource
from scanfleet.frames import Frame
from scanfleet.geometry import Intrinsics, viewpoint_to_pose

log = logging.getLogger("bench_bags")


def synthetic_frames(n: int, width: int, height: int) -> list[Frame]:
    """n frames of one robot with a textured colour image and a smooth depth image."""
    intr = Intrinsics.from_fov(width, height, 90.0, 59.0)
    rng = np.random.default_rng(0)
    vv, uu = np.mgrid[0:height, 0:width]
    frames = []
    for i in range(n):
        rgb = np.stack([(uu + 3 * i) % 256, (vv + 5 * i) % 256, ((uu // 16 + vv // 16) % 2) * 200], axis=-1).astype(np.uint8)
        rgb = np.clip(rgb.astype(int) + rng.integers(-8, 8, rgb.shape), 0, 255).astype(np.uint8)
        depth = (1.5 + 0.5 * np.sin(uu / 80.0 + i * 0.1) + vv / height).astype(np.float32)
        pose = viewpoint_to_pose(0.05 * i, 0.0, 1.0, 0.02 * i, 0.0)
        frames.append(Frame(0, 1_000_000_000 + i * 33_333_333, pose, intr, rgb, depth))
    return frames


def time_read(path: Path, repeats: int) -> tuple[float, int]:
    """Best wall time of reading every frame of a bag, and the frame count."""
    best, count = float("inf"), 0
    for _ in range(repeats):
        start = time.perf_counter()
        count = sum(1 for _ in BagFrameSource(path))
        best = min(best, time.perf_counter() - start)
    return best, count


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--json", type=Path, default=None, help="also write the results as JSON here")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    logging.getLogger("scanfleet").setLevel(logging.ERROR)  # the distorted case warns once per read

    frames = synthetic_frames(args.frames, args.width, args.height)
    cases = [
        ("ros1", "bgra8", "16UC1", False),
        ("ros2-sqlite3", "bgra8", "16UC1", False),
        ("ros2-mcap", "bgra8", "16UC1", False),
        ("ros1", "rgb8", "32FC1", False),
        ("ros1", "jpeg", "16UC1", False),
        ("ros1", "bgra8", "16UC1", True),
    ]
    results = []
    with tempfile.TemporaryDirectory(prefix="scanfleet-bench-bags-") as tmp:
        for i, (fmt, color, depth, distorted) in enumerate(cases):
            path = Path(tmp) / (f"case{i}.bag" if fmt == "ros1" else f"case{i}")
            start = time.perf_counter()
            if distorted:
                with BagWriter(path, fmt, namespaces={0: ""}, color_encoding=color, depth_encoding=depth) as w:
                    for f in frames:
                        w.write_camera_pose(0, f.time_ns, f.pose)
                        w.write_camera_info(0, f.time_ns, f.intrinsics, (-0.1, 0.02, 0.001, 0.0, 0.0))
                        w.write_color(0, f.time_ns, f.rgb)
                        w.write_depth(0, f.time_ns, f.depth)
            else:
                write_bag(frames, path, fmt, color_encoding=color, depth_encoding=depth, odometry_rate_hz=200.0)
            write_s = time.perf_counter() - start
            size = sum(p.stat().st_size for p in ([path] if path.is_file() else path.iterdir()))
            read_s, count = time_read(path, args.repeats)
            row = {"format": fmt, "color": color, "depth": depth, "undistort": distorted, "frames": count,
                   "read_s": round(read_s, 4), "fps": round(count / read_s, 1), "write_s": round(write_s, 3),
                   "bag_mb": round(size / 1e6, 1), "width": args.width, "height": args.height}
            results.append(row)
            log.info("%-13s %-5s %-5s undistort=%-5s  %3d frames  read %.3f s  %6.1f frames/s  (write %.2f s, %.0f MB)",
                     fmt, color, depth, distorted, count, read_s, count / read_s, write_s, size / 1e6)
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
