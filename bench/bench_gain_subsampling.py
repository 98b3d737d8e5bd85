"""The 256-point gain subsampling (`recon_tasks.max_gain_points`) against the exact gain, on finished runs.

Run:  .venv/bin/python bench/bench_gain_subsampling.py RUN_DIR [RUN_DIR ...] [--csv OUT.csv]

For every iteration of each run (from the second on: the first plans from the start poses, which the store does not
keep as a table) it rebuilds the inputs of that iteration's reconstruction tasks from the store (occupancy grid,
ESDF at the robots' poses, U_gs of H_occ, the instances), then scores every POI's candidates twice with
`best_viewpoints`: as the run did (targets above max_gain_points subsampled, every k-th point, the sum scaled by k)
and exactly (every target point). It first checks that the subsampled pass gives the stored tasks again. Prints per
run the number of POIs scored and the largest target set, then over the POIs whose target set is above the cap (below
it both passes are the same computation): how often the two passes choose the same viewpoint, the exact gain of the
subsampled pass's choice as a share of the exact best (p5 / median / mean), and the seconds of both passes. `--csv`
writes one row per POI.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import logging
import time
from pathlib import Path

import numpy as np
import pyarrow.compute as pc

import scanfleet.stages.recon_tasks as recon_tasks
from scanfleet.configure import stored_config
from scanfleet.datasets.scenes import load_scene
from scanfleet.run.planning import _surface_inputs, planning_esdf, reconstruction_source, reconstruction_tasks, robot_states
from scanfleet.stages.occupancy import OccupancyGrid
from scanfleet.store import RunStore

log = logging.getLogger("bench_gain_subsampling")


class _Recorder:
    """Stands in for recon_tasks.best_viewpoints: runs the subsampled pass the run ran, then the exact one, and keeps both."""

    def __init__(self, original):
        self.original = original
        self.rows: list[dict] = []
        self.seconds = {"subsampled": 0.0, "exact": 0.0}
        self.n_pois = self.largest = 0

    def __call__(self, candidates, targets, sigmas, grid, sensor, cfg, batch: int = 2):
        t0 = time.perf_counter()
        sub, rays = self.original(candidates, targets, sigmas, grid, sensor, cfg, batch)
        t1 = time.perf_counter()
        exact_cfg = dataclasses.replace(cfg, max_gain_points=max(1, max((len(t) for t in targets), default=1)))
        full, _ = self.original(candidates, targets, sigmas, grid, sensor, exact_cfg, batch)
        t2 = time.perf_counter()
        self.seconds["subsampled"] += t1 - t0
        self.seconds["exact"] += t2 - t1
        self.n_pois += len(targets)
        self.largest = max([self.largest] + [len(t) for t in targets])
        for j, ((vp_sub, _, _), (vp_best, gain_best, _)) in enumerate(zip(sub, full)):
            n_targets = len(targets[j])
            if vp_best is None or n_targets <= cfg.max_gain_points:
                continue
            if vp_sub is None:
                gain_of_sub = 0.0
            else:  # the subsampled choice scored over every target point
                gain_of_sub = float(recon_tasks.viewpoint_gains(vp_sub[None], targets[j], sigmas[j], grid, sensor, cfg)[0][0])
            self.rows.append({"n_targets": n_targets, "same_viewpoint": bool(vp_sub is not None and np.allclose(vp_sub, vp_best)),
                              "exact_best_gain": gain_best, "exact_gain_of_subsampled": gain_of_sub,
                              "share": gain_of_sub / gain_best if gain_best > 0 else 1.0})
        return sub, rays


def measure_run(run_dir: Path) -> tuple[list[dict], dict[str, float]]:
    """POI rows (targets above the cap) and counts (POIs, largest target set, seconds of both passes) of one finished
    run's iterations 1.. (see the module docs)."""
    manifest_path = run_dir / "manifest.json"
    if not manifest_path.is_file():
        raise SystemExit(f"{run_dir} has no manifest.json: give a finished run's folder (runs/<run_id>)")
    manifest = json.loads(manifest_path.read_text())
    config = stored_config(manifest["config"])
    store = RunStore(run_dir.parent, run_dir.name)
    floor_z = float(load_scene(config.scene, seed=config.seed).floor_z) if config.scene else float(config.esdf.floor_z)
    recorder = _Recorder(recon_tasks.best_viewpoints)
    recon_tasks.best_viewpoints = recorder
    try:
        for it in range(1, int(manifest.get("iterations_done", 0))):
            generated = store.outputs(it, "generate_tasks")
            gaussians, segmented = store.outputs(it, "update_gaussians"), store.outputs(it, "segment")
            source = reconstruction_source(config, gaussians is not None, segmented is not None)
            if source not in ("semantic", "surface") or generated is None:
                continue
            grid = OccupancyGrid.from_table(store.outputs(it, "update_tsdf").table("occupancy_cells"), config.occupancy)
            states = robot_states(store.outputs(it - 1, "plan_paths").table("robots"))
            esdf = planning_esdf(config, floor_z, grid, states)
            tasks, _ = reconstruction_tasks(config, source, _surface_inputs(source, gaussians, segmented), grid, esdf)
            stored = generated.table("tasks")
            stored = stored.filter(pc.equal(stored["kind"], "reconstruction"))
            if tasks.num_rows != stored.num_rows or not np.allclose(tasks["gain"].to_numpy(), stored["gain"].to_numpy()):
                raise SystemExit(f"{run_dir.name} iteration {it}: the rebuilt reconstruction tasks differ from the stored "
                                 f"ones ({tasks.num_rows} against {stored.num_rows}); was the run made at another commit?")
    finally:
        recon_tasks.best_viewpoints = recorder.original
    for row in recorder.rows:
        row.update({"run_id": run_dir.name, "variant": config.variant, "seed": config.seed})
    return recorder.rows, {**recorder.seconds, "pois": recorder.n_pois, "largest": recorder.largest}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="finished runs' folders (runs/<run_id>) with reconstruction tasks")
    parser.add_argument("--csv", type=Path, help="write one row per POI here")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    every: list[dict] = []
    print(f"{'run':<38} {'POIs':>5} {'largest':>7} {'POIs>cap':>8} {'same vp':>8} {'share p5':>9} {'median':>7} {'mean':>6} {'sub s':>6} {'exact s':>8}")
    for run_dir in args.runs:
        rows, seconds = measure_run(run_dir)
        every += rows
        share = np.array([r["share"] for r in rows]) if rows else np.ones(1)
        same = np.mean([r["same_viewpoint"] for r in rows]) if rows else float("nan")
        print(f"{run_dir.name:<38} {seconds['pois']:>5} {seconds['largest']:>7} {len(rows):>8} {same:8.2f} {np.percentile(share, 5):9.3f} {np.median(share):7.3f} "
              f"{share.mean():6.3f} {seconds['subsampled']:6.1f} {seconds['exact']:8.1f}")
    if every:
        share = np.array([r["share"] for r in every])
        print(f"{'all':<38} {'':>5} {'':>7} {len(every):>8} {np.mean([r['same_viewpoint'] for r in every]):8.2f} "
              f"{np.percentile(share, 5):9.3f} {np.median(share):7.3f} {share.mean():6.3f}")
    if args.csv and every:
        args.csv.parent.mkdir(parents=True, exist_ok=True)
        with args.csv.open("w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(every[0]))
            writer.writeheader()
            writer.writerows(every)


if __name__ == "__main__":
    main()
