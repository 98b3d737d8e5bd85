"""Planner timings on a closed exploration loop: per-iteration T_task, T_colla and T_sr medians.

    .venv/bin/python bench/bench_planner.py                      # apartment, 4 robots, 600 views
    .venv/bin/python bench/bench_planner.py --scene studio --robots 2
    .venv/bin/python bench/bench_planner.py --atsp               # ATSP solver quality / time table

The loop has no Prefect and no files: render the next views (ray-casting simulator) -> Frame ->
OccupancyGrid.update -> plan_iteration (ESDF, frontiers, tasks, K-means, paths) -> next views,
from one view per robot at its start until the view budget is spent or no view is planned.
T_task = ESDF + frontier update + viewpoints; T_colla = assignment; T_sr = per-robot tour and path
(its sum over robots and its maximum are printed; `shared` is the grid graph built once for all
robots). Target on the project's 2-core machine: T_task + T_colla + sum(T_sr) < 0.25 s.
"""

from __future__ import annotations

import argparse
import itertools
import logging
import time

import numpy as np

log = logging.getLogger("bench_planner")


def run_loop(scene_name: str, n_robots: int, width: int, height: int, budget: int, use_pitch: bool) -> dict:
    from scanfleet.config import OccupancyConfig, RunConfig, apply_overrides
    from scanfleet.datasets.renderer import Renderer
    from scanfleet.datasets.scenes import load_scene
    from scanfleet.frames import Frame
    from scanfleet.geometry import viewpoint_to_pose
    from scanfleet.run.planning import plan_iteration
    from scanfleet.stages.occupancy import OccupancyGrid, update_occupancy
    from scanfleet.stages.robots import FleetState, validate_start_poses
    from scanfleet.variants import variant_overrides

    scene = load_scene(scene_name)
    renderer = Renderer(scene)
    # the exploration baseline: V1 (pitch 0) or V2 (pitch per task)
    config = apply_overrides(RunConfig(), {**variant_overrides("V2" if use_pitch else "V1"), "sensor.width": width,
                                           "sensor.height": height})
    sensor = config.sensor
    intr = sensor.intrinsics()
    robot = config.robot
    grid = OccupancyGrid.for_bounds(scene.bounds[0], scene.bounds[1], OccupancyConfig())
    starts = np.array([[x, y, scene.floor_z + robot.camera_height, yaw, 0.0] for x, y, yaw in scene.start_poses(n_robots)])
    validate_start_poses(starts, scene.bounds[0], scene.bounds[1], robot, floor_z=scene.floor_z)
    free = scene.free_space_mask(grid.origin, grid.resolution, grid.shape)
    z = grid.origin[2] + (np.arange(grid.shape[2]) + 0.5) * grid.resolution - scene.floor_z
    from scipy import ndimage

    labels, _ = ndimage.label(free & (np.abs(z - robot.camera_height) <= 0.5)[None, None, :])
    ids = [labels[tuple(c)] for c in grid.world_to_cell(starts[:, :3]) if labels[tuple(c)] > 0]
    target = np.isin(labels, ids)
    fleet = FleetState(starts)

    def capture(vps, robots, times):
        frames = []
        for vp, r, t in zip(vps, robots, times):
            pose = viewpoint_to_pose(*vp)
            view = renderer.render(pose, intr, max_range=sensor.max_range, min_range=sensor.min_range)
            frames.append(Frame(int(r), int(t), pose, intr, view.rgb, view.depth))
        update_occupancy(grid, frames)

    import pyarrow as pa

    pa.array(np.zeros(1))  # pyarrow imports pandas on its first array (~0.5 s): a process start-up cost, not planning
    capture(starts, np.arange(n_robots), np.zeros(n_robots))
    n_views = n_robots
    rows, coverage = [], [(n_views, float((grid.observed & target).sum() / target.sum()))]
    state = None
    t_loop = time.perf_counter()
    while n_views < budget:
        out = plan_iteration(config, grid, state, fleet.viewpoints, scene.floor_z, start_time_s=fleet.time_s)
        state = out.frontier_state
        tm = out.timings
        rows.append((tm["T_task"], tm["T_colla"], float(np.sum(tm["T_sr"])), float(np.max(tm["T_sr"])),
                     tm["paths_shared_s"], tm["esdf_s"], tm["frontiers_s"], tm["viewpoints_s"], tm["n_tasks"]))
        nv = out.paths.next_views
        if nv.num_rows == 0:
            break
        vps = np.stack([nv[c].to_numpy() for c in ("x", "y", "z", "yaw", "pitch")], axis=1)[: budget - n_views]
        capture(vps, nv["robot"].to_numpy(), nv["time_ns"].to_numpy())
        n_views += len(vps)
        fleet.advance(out.paths.robot_states, out.paths.duration_s, out.paths.path_length_m)
        coverage.append((n_views, float((grid.observed & target).sum() / target.sum())))
    return {"rows": np.array(rows), "coverage": coverage, "path_length": fleet.path_length_m,
            "loop_s": time.perf_counter() - t_loop, "time_s": fleet.time_s}


def report_loop(args) -> None:
    res = run_loop(args.scene, args.robots, args.width, args.height, args.budget, args.use_pitch)
    rows = res["rows"]
    names = ["T_task", "T_colla", "T_sr_sum", "T_sr_max", "shared", "esdf", "frontiers", "viewpoints"]
    per_iter = rows[:, 0] + rows[:, 1] + rows[:, 2] + rows[:, 4]
    print(f"{args.scene}, {args.robots} robots, {args.width}x{args.height} px, {len(rows)} iterations, "
          f"{res['coverage'][-1][0]} views, loop {res['loop_s']:.1f} s")
    print("per iteration (s):   " + "  ".join(f"{n:>10s}" for n in names + ["planning"]))
    for label, fn in (("median", np.median), ("p90", lambda a, axis: np.percentile(a, 90, axis=axis)), ("max", np.max)):
        vals = list(fn(rows[:, :8], axis=0)) + [fn(per_iter, axis=0)]
        print(f"  {label:<18s}" + "  ".join(f"{v:10.4f}" for v in vals))
    med = np.median(rows, axis=0)
    print(f"median T_task + T_colla + sum(T_sr) + shared = {np.median(per_iter):.3f} s "
          f"(target < 0.25 s); with max(T_sr) instead of the sum {med[0] + med[1] + med[3] + med[4]:.3f} s")
    print(f"T_GP (total planning time) = {per_iter.sum():.2f} s; median tasks per iteration {med[8]:.0f}")
    print(f"path length per robot (m): {np.round(res['path_length'], 1).tolist()}, total {res['path_length'].sum():.1f} m; "
          f"mission time per robot (s): {np.round(res['time_s'], 1).tolist()}")
    print("coverage of the reachable free space (camera height +- 0.5 m) over views:")
    print("  " + ", ".join(f"{n}: {c:.3f}" for n, c in res["coverage"]))


def report_atsp() -> None:
    from scanfleet.stages.paths import path_cost, solve_greedy, solve_held_karp, solve_ortools
    from scanfleet.stages.robots import RobotModel
    from scanfleet.config import RobotConfig

    model = RobotModel.from_config(RobotConfig())
    rng = np.random.default_rng(0)

    def instance(n):
        p = rng.uniform(0, 10, (n + 1, 2))
        yaw = rng.uniform(-np.pi, np.pi, n + 1)
        length = np.linalg.norm(p[:, None] - p[None], axis=2) * rng.uniform(1.0, 1.3, (n + 1, n + 1))
        return model.travel_time_lb(length, yaw[None] - yaw[:, None], 0.0)

    solve_ortools(instance(4), 0.0)  # import and warm-up
    print("open ATSP, t_lb costs of random points in 10 x 10 m (path length x U(1, 1.3)); cost / reference, time (ms)")
    print("reference: Held-Karp (exact) up to 13 tasks, OR-tools with 2 s of guided local search above")
    for n in (6, 8, 10, 12, 13, 15, 20, 30, 40):
        out = {k: [] for k in ("hk", "ort0", "ort50", "greedy")}
        for _ in range(3):
            C = instance(n)
            if n <= 13:
                t = time.perf_counter()
                ref = path_cost(C, solve_held_karp(C))
                out["hk"].append((1.0, time.perf_counter() - t))
            else:
                ref = path_cost(C, solve_ortools(C, 2.0))
            for key, fn in (("ort0", lambda c: solve_ortools(c, 0.0)), ("ort50", lambda c: solve_ortools(c, 0.05)),
                            ("greedy", solve_greedy)):
                t = time.perf_counter()
                cost = path_cost(C, fn(C))
                out[key].append((cost / ref, time.perf_counter() - t))
        cells = []
        for key, vals in out.items():
            if vals:
                q = np.array(vals)
                cells.append(f"{key} {q[:, 0].max():.3f} {1e3 * np.median(q[:, 1]):5.1f}ms")
        print(f"  n={n:2d}: " + " | ".join(cells))
    for n in itertools.islice((14, 15), 2):
        C = instance(n)
        t = time.perf_counter()
        solve_held_karp(C)
        print(f"  Held-Karp n={n}: {1e3 * (time.perf_counter() - t):.0f} ms")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default="apartment")
    parser.add_argument("--robots", type=int, default=4)
    parser.add_argument("--width", type=int, default=160)
    parser.add_argument("--height", type=int, default=96)
    parser.add_argument("--budget", type=int, default=600)
    parser.add_argument("--use-pitch", action="store_true", help="variant V2: choose the camera pitch per task")
    parser.add_argument("--atsp", action="store_true", help="print the ATSP solver table instead")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if args.atsp:
        report_atsp()
    else:
        report_loop(args)


if __name__ == "__main__":
    main()
