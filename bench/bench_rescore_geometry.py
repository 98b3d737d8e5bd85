"""A finished run's final geometry scored again with another TSDF meshing weight (`tsdf.min_weight`), from its store.

Run:  .venv/bin/python bench/bench_rescore_geometry.py RUN_DIR [RUN_DIR ...] [--min-weight 1] [--csv OUT.csv]

Rebuilds the run's TSDF from its stored deltas (every iteration's update_tsdf), meshes it with the run's own
`tsdf.min_weight` and with `--min-weight`, and scores both meshes against the scene's ground truth (exact distances,
observable and full). Runs stored before `min_weight` existed read back with min_weight 2 (their weight_threshold 1.0
was Open3D's strict weight > 1: surfaces seen in one frame only were dropped), so the default `--min-weight 1` shows
what that cost them. For a method whose planner never reads the TSDF mesh or the Gaussian map (V1, V2: they plan
on the occupancy grid alone) the rescored geometry is what a rerun gives; for the others it is their views, scored
right. Prints per run the observable recall, completion and accuracy both ways; `--csv` writes one row per run.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import logging
from pathlib import Path

from scanfleet.configure import stored_config
from scanfleet.datasets.scenes import load_scene
from scanfleet.errors import StoreError
from scanfleet.evaluation.geometry import geometry_against_scene, scene_surfaces
from scanfleet.metrics import metrics_dict, metrics_table
from scanfleet.run.context import stored_tsdf_deltas
from scanfleet.stages.tsdf import TsdfMap
from scanfleet.store import RunStore

log = logging.getLogger("bench_rescore_geometry")
KEYS = ("recall_observable", "completion_observable_cm", "accuracy_observable_cm", "recall", "completion_cm")


def rescore_run(run_dir: Path, min_weight: int) -> dict:
    """The run's final geometry metrics with its own min_weight and with `min_weight` (one dict, keys suffixed)."""
    manifest_path = run_dir / "manifest.json"
    if not manifest_path.is_file():
        raise SystemExit(f"{run_dir} has no manifest.json: give a finished run's folder (runs/<run_id>)")
    manifest = json.loads(manifest_path.read_text())
    config = stored_config(manifest["config"])
    if not config.scene:
        raise SystemExit(f"{run_dir}: the run has no ground-truth scene to score against")
    store = RunStore(run_dir.parent, run_dir.name)
    try:
        deltas = list(stored_tsdf_deltas(store, int(manifest.get("iterations_done", 0)), f"cannot rescore {run_dir}"))
    except StoreError as exc:
        raise SystemExit(str(exc)) from None
    scene = load_scene(config.scene, seed=config.seed)
    surfaces = scene_surfaces(scene, config)
    row = {"run_id": run_dir.name, "scene": config.scene, "variant": config.variant, "seed": config.seed,
           "stored_min_weight": config.tsdf.min_weight, "min_weight": min_weight}
    for suffix, weight in (("stored", config.tsdf.min_weight), ("rescored", min_weight)):
        tsdf_cfg = dataclasses.replace(config.tsdf, min_weight=weight)
        mesh = TsdfMap.from_tables(deltas, tsdf_cfg).extract_mesh()
        metrics = metrics_dict(metrics_table(geometry_against_scene(mesh, scene, config, surfaces)))
        row.update({f"{k}_{suffix}": metrics[k] for k in KEYS})
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="finished runs' folders (runs/<run_id>)")
    parser.add_argument("--min-weight", type=int, default=1, help="frames a voxel needs to be meshed (default 1)")
    parser.add_argument("--csv", type=Path, help="write one row per run here")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    rows = []
    print(f"{'run':<38} {'method':<8} {'w':>3} {'recall':>15} {'completion cm':>15} {'accuracy cm':>13}")
    for run_dir in args.runs:
        r = rescore_run(run_dir, args.min_weight)
        rows.append(r)
        print(f"{r['run_id']:<38} {r['variant']:<8} {r['stored_min_weight']}>{r['min_weight']} "
              f"{r['recall_observable_stored']:.3f} > {r['recall_observable_rescored']:.3f} "
              f"{r['completion_observable_cm_stored']:6.2f} > {r['completion_observable_cm_rescored']:6.2f} "
              f"{r['accuracy_observable_cm_stored']:5.2f} > {r['accuracy_observable_cm_rescored']:5.2f}")
    if args.csv and rows:
        args.csv.parent.mkdir(parents=True, exist_ok=True)
        with args.csv.open("w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)


if __name__ == "__main__":
    main()
