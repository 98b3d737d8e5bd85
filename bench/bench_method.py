"""Method timings on a closed loop: per-iteration T_task, T_colla and per-robot T_sr medians for variants V4, V5, V6.

    .venv/bin/python bench/bench_method.py                         # apartment, 4 robots, 600 views, V4 V5 V6
    .venv/bin/python bench/bench_method.py --variants V1,V3,V6 --budget 300
    .venv/bin/python bench/bench_method.py --scene studio --robots 2 --budget 60

The loop has no Prefect, no 3DGS and no segmentation: the views are rendered by the ray-casting
simulator and integrated into the occupancy grid; the 3DGS and segmentation outputs are faked from the
scene's ground truth. Surface points S are points sampled uniformly on the mesh (`--points`), kept once a
view has seen them (the H_occ of the seen surfaces); their uncertainty U starts uniform in [0.2, 1] and
is multiplied by 0.6 each time a view sees the point (its projected depth matches the rendered depth
within 5 cm); each mesh instance is an instance with its category as label and objectness
0.1 + 0.8 * (the seen share of its points), a completeness proxy, so partly seen objects fall in
[C_min, C_max] = [0.2, 0.6]. Each iteration runs `scanfleet.run.planning.plan_iteration`: T_task = ESDF + frontiers +
exploration viewpoints + reconstruction tasks, T_colla = reachability + modes + clustering, T_sr = one
robot's ATSP tour and B-spline trajectory (`shared` is the grid graph built once for all robots).
Targets on the project's 2-core machine: T_task + T_colla < 0.15 s and T_sr < 0.1 s per robot. Wall times
depend on what else runs: the last column is the planning calls' CPU time over their wall time.
"""

from __future__ import annotations

import argparse
import logging
import time

import numpy as np

log = logging.getLogger("bench_method")


class FakePerception:
    """Surface points, uncertainty and instances faked from a scene's ground truth (see the module docs)."""

    def __init__(self, scene, n_points: int, seed: int = 0):
        points, faces = scene.sample_surface_points(n_points, seed=seed, return_faces=True)
        self.points = points.astype(np.float64)
        inst = scene.face_instance[faces].astype(np.int64)
        self.point_instance = np.where(inst > 0, inst, -1)
        rng = np.random.default_rng(seed)
        self.uncertainty = (0.2 + 0.8 * rng.random(len(points))).astype(np.float32)
        self.seen = np.zeros(len(points), bool)
        self.categories = {inst.instance_id: inst.category for inst in scene.instances}

    def observe(self, pose_c2w: np.ndarray, depth: np.ndarray, intr, max_range: float) -> None:
        """Mark the points a rendered view sees (projected depth within 5 cm of the rendered depth) and lower their U."""
        R, t = pose_c2w[:3, :3], pose_c2w[:3, 3]
        cam = (self.points - t) @ R  # world -> camera (OpenCV)
        z = cam[:, 2]
        ok = (z > 0.1) & (z < max_range)
        u = np.full(len(z), -1)
        v = np.full(len(z), -1)
        u[ok] = np.floor(intr.fx * cam[ok, 0] / z[ok] + intr.cx).astype(int)
        v[ok] = np.floor(intr.fy * cam[ok, 1] / z[ok] + intr.cy).astype(int)
        ok &= (u >= 0) & (u < intr.width) & (v >= 0) & (v < intr.height)
        idx = np.flatnonzero(ok)
        d = depth[v[idx], u[idx]]
        vis = idx[(d > 0) & (np.abs(d - z[idx]) < 0.05)]
        self.seen[vis] = True
        self.uncertainty[vis] *= 0.6

    def inputs(self):
        """SurfaceInputs of the seen points: S (M, 3), U (M,), the instances table and point_instance (M,)."""
        import pyarrow as pa

        from scanfleet.run.planning import SurfaceInputs

        keep = self.seen
        ids = np.array(sorted(i for i in self.categories if np.any(self.point_instance == i)), np.int64)
        owner = self.point_instance
        total = np.array([np.count_nonzero(owner == i) for i in ids])
        seen = np.array([np.count_nonzero((owner == i) & keep) for i in ids])
        objectness = 0.1 + 0.8 * seen / np.maximum(total, 1)
        table = pa.table({"instance_id": pa.array(ids, pa.int64()),
                          "label": pa.array([self.categories[int(i)] for i in ids], pa.string()),
                          "objectness": pa.array(objectness, pa.float64())})
        return SurfaceInputs(self.points[keep].astype(np.float32), self.uncertainty[keep], table, owner[keep])


def run_loop(scene_name: str, n_robots: int, variant_name: str, width: int, height: int, budget: int, n_points: int) -> dict:
    """One closed loop of a variant; per-iteration timing rows and the run's totals."""
    from scanfleet.config import OccupancyConfig, RunConfig, apply_overrides
    from scanfleet.datasets.renderer import Renderer
    from scanfleet.datasets.scenes import load_scene
    from scanfleet.frames import Frame
    from scanfleet.geometry import viewpoint_to_pose
    from scanfleet.run.planning import plan_iteration
    from scanfleet.stages.occupancy import OccupancyGrid, update_occupancy
    from scanfleet.stages.robots import FleetState, validate_start_poses
    from scanfleet.variants import variant_overrides

    config = apply_overrides(RunConfig(), {**variant_overrides(variant_name), "sensor.width": width, "sensor.height": height})
    scene = load_scene(scene_name)
    renderer = Renderer(scene)
    sensor = config.sensor
    intr = sensor.intrinsics()
    robot = config.robot
    grid = OccupancyGrid.for_bounds(scene.bounds[0], scene.bounds[1], OccupancyConfig())
    starts = np.array([[x, y, scene.floor_z + robot.camera_height, yaw, 0.0] for x, y, yaw in scene.start_poses(n_robots)])
    validate_start_poses(starts, scene.bounds[0], scene.bounds[1], robot, floor_z=scene.floor_z)
    fleet = FleetState(starts)
    perception = FakePerception(scene, n_points)

    def capture(vps, robots, times):
        frames = []
        for vp, r, t in zip(vps, robots, times):
            pose = viewpoint_to_pose(*vp)
            view = renderer.render(pose, intr, max_range=sensor.max_range, min_range=sensor.min_range)
            frames.append(Frame(int(r), int(t), pose, intr, view.rgb, view.depth))
            perception.observe(pose, view.depth, intr, sensor.max_range)
        update_occupancy(grid, frames)

    import pyarrow as pa

    pa.array(np.zeros(1))  # pyarrow imports pandas on its first array: a process start-up cost, not planning
    capture(starts, np.arange(n_robots), np.zeros(n_robots))
    n_views = n_robots
    rows, t_sr = [], []
    state = None
    t_loop = time.perf_counter()
    cpu = wall = 0.0
    while n_views < budget:
        surface = perception.inputs()
        w0, c0 = time.perf_counter(), time.process_time()
        out = plan_iteration(config, grid, state, fleet.viewpoints, scene.floor_z, surface=surface, start_time_s=fleet.time_s)
        wall += time.perf_counter() - w0
        cpu += time.process_time() - c0
        state = out.frontier_state
        tm = out.timings
        rows.append((tm["T_task"], tm["T_colla"], tm["paths_shared_s"], tm["esdf_s"], tm["frontiers_s"], tm["viewpoints_s"],
                     tm["recon_tasks_s"], tm["modes_s"], tm["cluster_s"], tm["n_exploration_tasks"], tm["n_reconstruction_tasks"]))
        t_sr.extend(tm["T_sr"])
        nv = out.paths.next_views
        if nv.num_rows == 0:
            break
        vps = np.stack([nv[c].to_numpy() for c in ("x", "y", "z", "yaw", "pitch")], axis=1)[: budget - n_views]
        capture(vps, nv["robot"].to_numpy(), nv["time_ns"].to_numpy())
        n_views += len(vps)
        fleet.advance(out.paths.robot_states, out.paths.duration_s, out.paths.path_length_m)
    return {"rows": np.array(rows).reshape(-1, 11), "t_sr": np.array(t_sr), "views": n_views,
            "loop_s": time.perf_counter() - t_loop, "path_length": fleet.path_length_m,
            "seen": float(perception.seen.mean()), "mean_u": float(perception.uncertainty.mean()),
            "cpu_share": cpu / max(wall, 1e-9)}


def warm_up() -> None:
    """First calls of OR-tools routing and L-BFGS-B cost up to ~1.5 s once per process: pay them before timing."""
    from scipy.optimize import minimize

    from scanfleet.stages.paths import solve_ortools

    solve_ortools(np.random.default_rng(0).uniform(1, 10, (16, 16)), 0.0)
    minimize(lambda z: (float((z * z).sum()), 2 * z), np.ones(4), jac=True, method="L-BFGS-B")


def report(args) -> None:
    warm_up()
    print(f"{args.scene}, {args.robots} robots, {args.width}x{args.height} px, budget {args.budget} views, "
          f"{args.points} ground-truth surface points")
    head = ["T_task", "T_colla", "sum", "T_sr", "T_sr p90", "T_sr max", "shared", "rec_tasks", "cluster", "n_exp", "n_rec"]
    print(f"{'variant':<8s}{'iters':>6s}" + "".join(f"{h:>10s}" for h in head) + f"{'seen':>7s}{'path m':>8s}{'loop s':>8s}{'cpu/wall':>9s}")
    for name in args.variants.split(","):
        res = run_loop(args.scene, args.robots, name.strip(), args.width, args.height, args.budget, args.points)
        rows, t_sr = res["rows"], res["t_sr"]
        med = np.median(rows, axis=0) if len(rows) else np.zeros(11)
        vals = [med[0], med[1], np.median(rows[:, 0] + rows[:, 1]) if len(rows) else 0.0, np.median(t_sr),
                np.percentile(t_sr, 90), t_sr.max(), med[2], med[6], med[8], med[9], med[10]]
        print(f"{name:<8s}{len(rows):>6d}" + "".join(f"{v:>10.4f}" if k < 9 else f"{v:>10.0f}" for k, v in enumerate(vals))
              + f"{res['seen']:>7.3f}{res['path_length'].sum():>8.1f}{res['loop_s']:>8.1f}{res['cpu_share']:>9.2f}")
    print("medians over iterations (s); T_sr over robot-iterations; targets: T_task + T_colla < 0.15 s, T_sr < 0.1 s;")
    print("cpu/wall: process CPU time over wall time of the planning calls (well below 1: other processes share the cores)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scene", default="apartment")
    parser.add_argument("--robots", type=int, default=4)
    parser.add_argument("--variants", default="V4,V5,V6")
    parser.add_argument("--budget", type=int, default=600)
    parser.add_argument("--points", type=int, default=60000)
    parser.add_argument("--width", type=int, default=160)
    parser.add_argument("--height", type=int, default=96)
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    report(args)


if __name__ == "__main__":
    main()
