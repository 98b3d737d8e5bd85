"""Segment-stage milliseconds per frame on `apartment`, with the instance metrics of the same run.

Run:  .venv/bin/python bench/bench_segment.py [--size 80x50] [--spacing 1.5] [--yaws 6] [--batch 10]
                                             [--surface backprojected|tsdf] [--projection surface|nearest]
                                             [--picture PATH]

Capture: the scripted sweep of `apartment` (one robot, stations --spacing metres apart in each room,
--yaws views per station, 90 x 60 degree field of view), rendered once. Frames are fused in
iterations of --batch frames; before each iteration the surface points S are rebuilt from all frames
so far: 'backprojected' = the depth back-projected and voxelised at 0.05 m (one centroid per
voxel), 'tsdf' = the vertices of the TSDF mesh (0.03 m voxels, the pipeline's surface until the 3DGS
surface lands). Timed separately: the sim detector (proposals) and the segment stage itself (its
wall time per frame, tables included; S and the proposals are inputs, not counted). Metrics: instance
recall / precision at IoU 0.5 on S for objects whose second-largest extent exceeds 0.3 m (and the
largest extent, for comparison), label accuracy of matched objects, and O_rec's size.
"""

from __future__ import annotations

import argparse
import logging
import time

import numpy as np

log = logging.getLogger("bench_segment")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", default="80x50", help="image WIDTHxHEIGHT in pixels")
    parser.add_argument("--spacing", type=float, default=1.5, help="sweep station spacing (m)")
    parser.add_argument("--yaws", type=int, default=6, help="views per station")
    parser.add_argument("--batch", type=int, default=10, help="frames per iteration")
    parser.add_argument("--surface", choices=("backprojected", "tsdf"), default="backprojected")
    parser.add_argument("--projection", choices=("surface", "nearest"), default="surface")
    parser.add_argument("--picture", default="", help="write the top-down instance map PNG here")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")

    import dataclasses

    from scanfleet.config import CaptureConfig, RobotConfig, TsdfConfig
    from scanfleet.datasets.renderer import Renderer
    from scanfleet.datasets.scenes import load_scene
    from scanfleet.datasets.simulator import sweep_trajectory
    from scanfleet.frames import Frame
    from scanfleet.geometry import Intrinsics
    from scanfleet.segment_metrics import gt_point_instances, instance_metrics, object_sizes
    from scanfleet.stages.proposals import SimDetector, categories_from_instances_table, propose_frames
    from scanfleet.stages.segment import point_instance_array, save_instance_topdown, segment, surface_points_from_frames
    from scanfleet.config import SegmentConfig
    from scanfleet.stages.tsdf import TsdfMap
    from scanfleet.stages.vocabulary import load_vocabulary

    width, height = (int(x) for x in args.size.lower().split("x"))
    scene = load_scene("apartment")
    trajectory = sweep_trajectory(scene, 1, CaptureConfig(sweep_spacing=args.spacing, sweep_yaw_steps=args.yaws,
                                                          view_budget=100_000), RobotConfig())
    intr = Intrinsics.from_fov(width, height, 90.0, 60.0)
    renderer = Renderer(scene)
    frames = []
    for i, (robot, pose, t) in enumerate(zip(trajectory.robot, trajectory.poses, trajectory.time_ns)):
        view = renderer.render(pose, intr)
        frames.append(Frame(int(robot), int(t), pose, intr, view.rgb, view.depth, view.instance, i))
    vocab = load_vocabulary()
    cfg = dataclasses.replace(SegmentConfig(), projection=args.projection)
    categories = categories_from_instances_table(scene.instances_table())
    detector = SimDetector(vocab, categories, cfg.sim)
    start = time.perf_counter()
    proposals = propose_frames(detector, frames)
    propose_s = time.perf_counter() - start

    tsdf = TsdfMap(TsdfConfig()) if args.surface == "tsdf" else None
    state, tables, segment_s, S = None, {}, 0.0, np.zeros((0, 3))
    rec_sizes = []
    for first in range(0, len(frames), args.batch):
        batch = slice(first, first + args.batch)
        if tsdf is not None:
            for f in frames[batch]:
                tsdf.integrate(f)
            S = tsdf.surface_points().astype(np.float64)
        else:
            S = surface_points_from_frames(frames[:first + args.batch], cfg.voxel_size)
        start = time.perf_counter()
        state, tables = segment(state, S, frames[batch], proposals[batch], vocab, cfg, first // args.batch)
        segment_s += time.perf_counter() - start
        rec_sizes.append(tables["segment_rec_instances"].num_rows)

    gt = gt_point_instances(S, scene.vertices, scene.triangles, scene.face_instance)
    pred = point_instance_array(tables["segment_instance_points"], len(S))
    inst = tables["segment_instances"]
    labels = dict(zip(inst["instance_id"].to_pylist(), inst["label"].to_pylist()))
    second = instance_metrics(pred, gt, labels, categories, object_sizes(scene.instances_table(), "second"), 0.3)
    largest = instance_metrics(pred, gt, labels, categories, object_sizes(scene.instances_table(), "max"), 0.3)
    n = len(frames)
    print(f"apartment sweep: {n} frames {width}x{height}, {len(S)} surface points ({args.surface}), "
          f"projection '{args.projection}', {args.batch} frames per iteration")
    print(f"  sim proposals   {1000 * propose_s / n:7.1f} ms/frame ({np.mean([len(p) for p in proposals]):.1f} masks/frame)")
    print(f"  segment stage   {1000 * segment_s / n:7.1f} ms/frame")
    for name, m in (("second extent > 0.3 m", second), ("largest extent > 0.3 m", largest)):
        print(f"  objects with {name}: recall {m.recall:.3f} ({m.matched_objects}/{m.gt_objects}), precision "
              f"{m.precision:.3f} ({m.matched_predicted}/{m.predicted}; all {m.precision_all:.3f}), "
              f"label accuracy {m.label_accuracy:.3f}")
    c1 = inst["objectness"].to_numpy()
    print(f"  instances {inst.num_rows}, objectness quartiles {np.percentile(c1, [25, 50, 75]).round(2).tolist()}, "
          f"O_rec per iteration {rec_sizes}")
    if args.picture:
        path = save_instance_topdown(args.picture, S, pred, inst, cfg, title=f"apartment: {inst.num_rows} instances")
        print(f"  picture: {path}")


if __name__ == "__main__":
    main()
