"""The oracle (sim detector) and the packaged proposer side by side against a built-in scene's ground truth.

Run:  .venv/bin/python bench/bench_segment.py [--scene studio] [--size 160x96] [--spacing 1.5] [--yaws 6]
                                             [--batch 10] [--proposers sim,packaged] [--set key=value ...]

Capture: the scripted sweep of the scene (one robot, stations --spacing metres apart in each room, --yaws
views per station at each of capture.sweep_pitches_deg (-20 and 0 degrees), 90 x 60 degree field of view), rendered once. Frames are
fused in iterations of --batch frames through the segment stage's own driver (`segment_frames`: keyframe
choice, proposals, fusion), on surface points S rebuilt before each iteration from the depth of all frames
so far (back-projected, one centroid per 0.05 m voxel). Both proposers see the same frames and S; the sim
detector is given the renderer's instance ids and categories (what it fakes: the masks' imperfections and
the features' confusion, calibrated to visibility), the packaged proposer only the RGB image (and depth +
pose for its wall/floor/ceiling rule).

Printed per proposer: keyframes and seconds per keyframe (and the ratio to the oracle's); instance recall /
precision at IoU 0.5 on S (objects whose second-largest extent exceeds 0.3 m; structure left out) and label
accuracy of the matched objects, then per ground-truth category (objects, matched, labelled right); the
distribution of the final instances' objectness C^1; and, over the iterations, how many instances O_rec
leaves out on the C_min side (C^1 < C_min: taken as noise) and on the C_max side (C^1 > C_max: taken as
well reconstructed), against how many it keeps.
"""

from __future__ import annotations

import argparse
import collections
import logging
import time

import numpy as np

log = logging.getLogger("bench_segment")


def sweep_frames(scene, width: int, height: int, spacing: float, yaws: int):
    """The rendered frames of the scene's scripted sweep (one robot)."""
    from scanfleet.config import CaptureConfig, RobotConfig
    from scanfleet.datasets.renderer import Renderer
    from scanfleet.datasets.simulator import sweep_trajectory
    from scanfleet.frames import Frame
    from scanfleet.geometry import Intrinsics

    trajectory = sweep_trajectory(scene, 1, CaptureConfig(sweep_spacing=spacing, sweep_yaw_steps=yaws, view_budget=100_000),
                                  RobotConfig())
    intr = Intrinsics.from_fov(width, height, 90.0, 60.0)
    renderer = Renderer(scene)
    frames = []
    for i, (robot, pose, t) in enumerate(zip(trajectory.robot, trajectory.poses, trajectory.time_ns)):
        view = renderer.render(pose, intr)
        frames.append(Frame(int(robot), int(t), pose, intr, view.rgb, view.depth, view.instance, i))
    return frames


def run_proposer(name: str, frames, scene, vocab, cfg, batch: int) -> dict:
    """Fuse the frames with one proposer; its final tables, timings and per-iteration O_rec sides."""
    from dataclasses import replace

    from scanfleet.stages.proposals import categories_from_instances_table, make_proposer
    from scanfleet.stages.segment import segment_frames, surface_points_from_frames

    categories = categories_from_instances_table(scene.instances_table())
    cfg = replace(cfg, proposer=name)
    proposer = make_proposer(cfg, vocab, categories if name == "sim" else None)
    state, tables, S = None, {}, np.zeros((0, 3))
    sides = collections.Counter()
    keyframes = propose_s = 0.0
    start = time.perf_counter()
    for first in range(0, len(frames), batch):
        S = surface_points_from_frames(frames[:first + batch], cfg.voxel_size)
        state, tables = segment_frames(state, S, frames[first:first + batch], proposer, vocab, cfg, first // batch, name)
        report = tables["segment_report"].to_pylist()[0]
        keyframes += report["keyframes"]
        propose_s += report["propose_s"]
        c1 = tables["segment_instances"]["objectness"].to_numpy()
        sides["below C_min"] += int((c1 < cfg.c_min).sum())
        sides["above C_max"] += int((c1 > cfg.c_max).sum())
        sides["in O_rec"] += int(((c1 >= cfg.c_min) & (c1 <= cfg.c_max)).sum())
    return {"tables": tables, "S": S, "keyframes": int(keyframes), "propose_s": propose_s,
            "total_s": time.perf_counter() - start, "sides": sides, "categories": categories}


def evaluate(result: dict, scene) -> tuple:
    from scanfleet.segment_metrics import gt_point_instances, instance_metrics, object_sizes
    from scanfleet.stages.segment import point_instance_array

    tables, S = result["tables"], result["S"]
    gt = gt_point_instances(S, scene.vertices, scene.triangles, scene.face_instance)
    pred = point_instance_array(tables["segment_instance_points"], len(S))
    inst = tables["segment_instances"]
    labels = dict(zip(inst["instance_id"].to_pylist(), inst["label"].to_pylist()))
    m = instance_metrics(pred, gt, labels, result["categories"], object_sizes(scene.instances_table(), "second"), 0.3)
    return m, inst


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default="studio", help="built-in scene")
    parser.add_argument("--size", default="160x96", help="image WIDTHxHEIGHT in pixels (the default preset's sensor)")
    parser.add_argument("--spacing", type=float, default=1.5, help="sweep station spacing (m)")
    parser.add_argument("--yaws", type=int, default=6, help="yaw directions per station")
    parser.add_argument("--batch", type=int, default=10, help="frames per iteration")
    parser.add_argument("--proposers", default="sim,packaged", help="comma-separated; the first is the reference of the ratios")
    parser.add_argument("--set", action="append", default=[], help="segment config override, e.g. packaged.grid_points=6")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")

    from scanfleet.config import RunConfig, apply_overrides
    from scanfleet.datasets.scenes import load_scene
    from scanfleet.stages.vocabulary import load_vocabulary

    width, height = (int(x) for x in args.size.lower().split("x"))
    cfg = apply_overrides(RunConfig(), {f"segment.{kv.split('=', 1)[0]}": kv.split("=", 1)[1] for kv in args.set}).segment
    scene = load_scene(args.scene)
    frames = sweep_frames(scene, width, height, args.spacing, args.yaws)
    vocab = load_vocabulary()
    names = [x.strip() for x in args.proposers.split(",") if x.strip()]
    print(f"{args.scene} sweep: {len(frames)} frames {width}x{height}, {args.batch} frames per iteration; "
          f"C_min {cfg.c_min}, C_max {cfg.c_max}")
    results = {}
    for name in names:
        res = run_proposer(name, frames, scene, vocab, cfg, args.batch)
        m, inst = evaluate(res, scene)
        results[name] = (res, m, inst)
    ref_res, ref_m, _ = results[names[0]]
    print(f"\n{'proposer':10s} {'keyframes':>9s} {'s/keyframe':>10s} {'x ref':>6s} {'recall':>7s} {'precision':>9s} "
          f"{'label acc':>9s} {'instances':>9s}")
    ref_per = ref_res["propose_s"] / max(ref_res["keyframes"], 1)
    for name in names:
        res, m, inst = results[name]
        per = res["propose_s"] / max(res["keyframes"], 1)
        print(f"{name:10s} {res['keyframes']:4d}/{len(frames):<4d} {per:10.3f} {per / ref_per if ref_per else float('nan'):6.1f} "
              f"{m.recall:7.3f} {m.precision:9.3f} {m.label_accuracy:9.3f} {inst.num_rows:9d}")
    for name in names[1:]:
        _, m, _ = results[name]
        print(f"{name} / {names[0]}: recall x{m.recall / ref_m.recall if ref_m.recall else float('nan'):.2f}, "
              f"precision x{m.precision / ref_m.precision if ref_m.precision else float('nan'):.2f}, "
              f"label accuracy x{m.label_accuracy / ref_m.label_accuracy if ref_m.label_accuracy else float('nan'):.2f}")

    print("\nper category (evaluated objects): objects, then per proposer matched/labelled right")
    per_cat = collections.defaultdict(lambda: collections.defaultdict(lambda: [0, 0, 0]))
    for name in names:
        for row in results[name][1].matches:
            c = per_cat[row["category"]][name]
            c[0] += 1
            c[1] += bool(row["matched"])
            c[2] += bool(row["label_correct"])
    print(f"  {'category':18s} {'objects':>7s} " + " ".join(f"{n + ' m/l':>14s}" for n in names))
    for cat in sorted(per_cat):
        first = per_cat[cat][names[0]]
        print(f"  {cat:18s} {first[0]:7d} " + " ".join(f"{per_cat[cat][n][1]:>8d}/{per_cat[cat][n][2]:<5d}" for n in names))

    print("\nobjectness C^1 of the final instances, and O_rec's cut over all iterations")
    for name in names:
        res, _, inst = results[name]
        c1 = inst["objectness"].to_numpy()
        hist = np.histogram(c1, bins=[0, 0.2, 0.4, 0.6, 0.8, 1.0001])[0] if len(c1) else np.zeros(5, int)
        q = np.percentile(c1, [10, 50, 90]).round(3).tolist() if len(c1) else []
        s = res["sides"]
        total = max(sum(s.values()), 1)
        print(f"  {name:10s} C1 p10/p50/p90 {q}; per 0.2 bin {hist.tolist()}; instance-iterations: below C_min "
              f"{s['below C_min']} ({s['below C_min'] / total:.0%}), above C_max {s['above C_max']} "
              f"({s['above C_max'] / total:.0%}), in O_rec {s['in O_rec']} ({s['in O_rec'] / total:.0%})")


if __name__ == "__main__":
    main()
