"""The final 3DGS refinement measured on a finished run: held-out PSNR of its online map and after N refinement steps.

Run:  .venv/bin/python bench/bench_refine.py RUN_DIR [RUN_DIR ...] [--steps 300,600,1000,2000] [--csv OUT.csv]

Takes the run's last online map (the last iteration's prune or update_gaussians output) and every frame it ingested,
and for each step count runs `refine_gaussians` from that same online map (the function the run's refine_gaussians
stage calls, with the run's own gaussians settings), then renders the scene's held-out views. Prints per step count
the held-out PSNR (whole images and the observable surface), the gain over the online map, the Gaussian count and
the wall time of the refinement; the run itself is not changed. The refinement is deterministic (its seed, the online
map and the frames), so a step count equal to the run's `refine.steps` gives the value its refine_gaussians stage
gives; on a run made before that stage existed it gives what the stage would have given. `--csv` writes one row per
run and step count (run id, scene, variant, seed, steps, PSNR, the online map's PSNR).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import logging
import time
from pathlib import Path

import torch

from scanfleet.configure import stored_config
from scanfleet.datasets.scenes import load_scene
from scanfleet.flows.curves import _held_out, _image_scores
from scanfleet.frames import table_to_frames
from scanfleet.run.perception import gaussians_from_table
from scanfleet.stages.gaussians.refine import refine_gaussians
from scanfleet.store import RunStore

log = logging.getLogger("bench_refine")


def refine_run(run_dir: Path, steps_list: list[int]) -> list[dict]:
    """Held-out PSNR of one finished run's online map and after each step count; one dict per count (0: online)."""
    manifest_path = run_dir / "manifest.json"
    if not manifest_path.is_file():
        raise SystemExit(f"{run_dir} has no manifest.json: give a finished run's folder (runs/<run_id>)")
    manifest = json.loads(manifest_path.read_text())
    config = stored_config(manifest["config"])
    if not config.scene or not config.gaussians.enabled:
        raise SystemExit(f"{run_dir}: the run needs a ground-truth scene and a 3DGS map")
    store = RunStore(run_dir.parent, run_dir.name)
    last = int(manifest.get("iterations_done", 0)) - 1
    online = store.outputs(last, "prune") or store.outputs(last, "update_gaussians")
    if online is None:
        raise SystemExit(f"{run_dir}: iteration {last} has no stored Gaussian map")
    frames = [f for it in range(last + 1) for f in table_to_frames(store.outputs(it, "ingest").table("frames"))]
    torch.set_num_threads(config.gaussians.threads)
    held_out = _held_out(load_scene(config.scene, seed=config.seed), config)
    base, base_obs = _image_scores(gaussians_from_table(online.table("gaussians")), held_out, config)
    identity = {"run_id": run_dir.name, "scene": config.scene, "variant": config.variant, "seed": config.seed}
    n_online = online.table("gaussians").num_rows
    print(f"{run_dir.name} ({config.variant}): {len(frames)} frames, online map {n_online} Gaussians")
    print(f"{'steps':>6} {'PSNR dB':>8} {'obs dB':>8} {'gain dB':>8} {'Gaussians':>10} {'wall s':>7}")
    print(f"{0:>6} {base:8.2f} {base_obs:8.2f} {0.0:8.2f} {n_online:>10} {0.0:7.1f}")
    rows = [{**identity, "steps": 0, "psnr_db": base, "psnr_observable_db": base_obs, "psnr_online_db": base,
             "gaussians": n_online, "wall_s": 0.0}]
    for steps in steps_list:
        t0 = time.perf_counter()
        gmap, _ = refine_gaussians(gaussians_from_table(online.table("gaussians")), frames, config.gaussians,
                                   dataclasses.replace(config.refine, steps=steps))
        wall = time.perf_counter() - t0
        psnr, psnr_obs = _image_scores(gmap, held_out, config)
        print(f"{steps:>6} {psnr:8.2f} {psnr_obs:8.2f} {psnr - base:8.2f} {len(gmap):>10} {wall:7.1f}", flush=True)
        rows.append({**identity, "steps": steps, "psnr_db": psnr, "psnr_observable_db": psnr_obs, "psnr_online_db": base,
                     "gaussians": len(gmap), "wall_s": wall})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("run_dirs", type=Path, nargs="+")
    parser.add_argument("--steps", default="300,600,1000,2000", help="comma-separated refinement step counts")
    parser.add_argument("--csv", type=Path, default=None, help="also write the rows to this CSV file")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    steps_list = [int(s) for s in args.steps.split(",")]
    rows = []
    for run_dir in args.run_dirs:
        rows += refine_run(run_dir, steps_list)
        if args.csv:  # after every run: a long batch keeps what it measured
            with args.csv.open("w", newline="") as handle:
                writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
                writer.writeheader()
                writer.writerows(rows)


if __name__ == "__main__":
    main()
