"""3DGS settings compared on the same views: a finished run's own viewpoints replayed as a fixed capture.

Run:  .venv/bin/python bench/bench_gaussian_replay.py RUN_DIR [--setting "gaussians.steps_per_new_frame=0"]
          [--setting "gaussians.seed_pixel_stride=4 gaussians.keyframe_sample=16"] [--out /tmp/replays]

An autonomous run's held-out PSNR mixes two things: how well 3DGS learns from the views, and which views the planner
took (which the 3DGS uncertainty itself steers). Replaying the run's stored viewpoints (every iteration's
`ingest/viewpoints.parquet`) as a scripted capture with the run's config, grouped in as many iterations as the run
had, removes the second: every setting trains on the same frames. Each `--setting` (space-separated `key=value`
overrides) is one replay; the run's own config, replayed, is the reference, printed first. Prints per setting the
held-out PSNR (whole images and observable surface), SSIM, the Gaussian count and the replay's wall time, and the
difference against the reference; one replay of make run's 600 views costs about 2-3 min here.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import tempfile
import time
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from scanfleet.config import apply_overrides
from scanfleet.configure import stored_config
from scanfleet.run.pipeline import run_reconstruction

log = logging.getLogger("bench_gaussian_replay")


def run_viewpoints(run_dir: Path) -> tuple[pa.Table, int, int]:
    """All the run's ingested viewpoints (one table), its iteration count and the most views one robot took in one."""
    files = sorted(run_dir.glob("iter_*/ingest/viewpoints.parquet"))
    if not files:
        raise SystemExit(f"{run_dir} holds no iter_*/ingest/viewpoints.parquet: give a finished run's folder")
    tables = [pq.read_table(f) for f in files]
    per_robot = max(max(t.group_by("robot").aggregate([("order", "count")])["order_count"].to_pylist()) for t in tables)
    return pa.concat_tables(tables), len(tables), int(per_robot)


def parse_setting(text: str) -> dict[str, str]:
    """'a.b=1 c.d=x' -> {'a.b': '1', 'c.d': 'x'}."""
    pairs = [item.split("=", 1) for item in text.split()]
    if any(len(p) != 2 for p in pairs):
        raise SystemExit(f"--setting {text!r}: expected space-separated section.key=value items")
    return dict(pairs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--setting", action="append", default=[], help="space-separated section.key=value overrides")
    parser.add_argument("--out", type=Path, default=None, help="keep the replays here (default: a temporary folder)")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    manifest = json.loads((args.run_dir / "manifest.json").read_text())
    base = stored_config(manifest["config"])
    views, n_iterations, per_robot = run_viewpoints(args.run_dir)
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or Path(tmp)
        out.mkdir(parents=True, exist_ok=True)
        trajectory = out / "viewpoints.parquet"
        pq.write_table(views, trajectory)
        replay = {"capture.source": "trajectory", "capture.trajectory": str(trajectory),
                  "capture.views_per_iteration": per_robot, "capture.view_budget": views.num_rows}
        print(f"{args.run_dir.name}: {views.num_rows} views in {n_iterations} iterations (up to {per_robot} per robot)")
        print(f"{'setting':<60} {'PSNR dB':>8} {'obs dB':>7} {'SSIM':>6} {'Gaussians':>10} {'wall s':>7} {'dPSNR':>6}")
        reference = None
        for k, text in enumerate(["(the run's config)"] + args.setting):
            overrides = {**replay, **({} if k == 0 else parse_setting(text))}
            config = apply_overrides(base, overrides)
            t0 = time.perf_counter()
            result = run_reconstruction(config, out / f"replay_{k}", run_id=f"replay-{k}", progress=False)
            m = result.metrics
            psnr = float(m.get("psnr_db", math.nan))
            reference = psnr if reference is None else reference
            print(f"{text:<60} {psnr:>8.2f} {m.get('psnr_observable_db', math.nan):>7.2f} {m.get('ssim', math.nan):>6.3f} "
                  f"{int(m.get('gaussians', 0)):>10d} {time.perf_counter() - t0:>7.0f} {psnr - reference:>+6.2f}")


if __name__ == "__main__":
    main()
