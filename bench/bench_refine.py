"""The final 3DGS refinement measured on a finished run: held-out PSNR of its online map and after N refinement steps.

Run:  .venv/bin/python bench/bench_refine.py RUN_DIR [--steps 300,600,1000,2000]

Takes the run's last online map (the last iteration's prune or update_gaussians output) and every frame it ingested,
and for each step count runs `refine_gaussians` from that same online map (the function the run's refine_gaussians
stage calls, with the run's own gaussians settings), then renders the scene's held-out views. Prints per step count
the held-out PSNR (whole images and the observable surface), the gain over the online map, the Gaussian count and
the wall time of the refinement; the run itself is not changed.
"""

from __future__ import annotations

import argparse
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--steps", default="300,600,1000,2000", help="comma-separated refinement step counts")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    manifest_path = args.run_dir / "manifest.json"
    if not manifest_path.is_file():
        raise SystemExit(f"{args.run_dir} has no manifest.json: give a finished run's folder (runs/<run_id>)")
    manifest = json.loads(manifest_path.read_text())
    config = stored_config(manifest["config"])
    if not config.scene or not config.gaussians.enabled:
        raise SystemExit(f"{args.run_dir}: the run needs a ground-truth scene and a 3DGS map")
    store = RunStore(args.run_dir.parent, args.run_dir.name)
    last = int(manifest.get("iterations_done", 0)) - 1
    online = store.outputs(last, "prune") or store.outputs(last, "update_gaussians")
    if online is None:
        raise SystemExit(f"{args.run_dir}: iteration {last} has no stored Gaussian map")
    frames = [f for it in range(last + 1) for f in table_to_frames(store.outputs(it, "ingest").table("frames"))]
    torch.set_num_threads(config.gaussians.threads)
    held_out = _held_out(load_scene(config.scene, seed=config.seed), config)
    base, base_obs = _image_scores(gaussians_from_table(online.table("gaussians")), held_out, config)
    print(f"{args.run_dir.name}: {len(frames)} frames, online map {online.table('gaussians').num_rows} Gaussians")
    print(f"{'steps':>6} {'PSNR dB':>8} {'obs dB':>8} {'gain dB':>8} {'Gaussians':>10} {'wall s':>7}")
    print(f"{0:>6} {base:8.2f} {base_obs:8.2f} {0.0:8.2f} {online.table('gaussians').num_rows:>10} {0.0:7.1f}")
    for steps in (int(s) for s in args.steps.split(",")):
        t0 = time.perf_counter()
        gmap, _ = refine_gaussians(gaussians_from_table(online.table("gaussians")), frames, config.gaussians,
                                   dataclasses.replace(config.refine, steps=steps))
        wall = time.perf_counter() - t0
        psnr, psnr_obs = _image_scores(gmap, held_out, config)
        print(f"{steps:>6} {psnr:8.2f} {psnr_obs:8.2f} {psnr - base:8.2f} {len(gmap):>10} {wall:7.1f}", flush=True)


if __name__ == "__main__":
    main()
