"""Does a run depend on the machine's threads, timing or CPU kernels? The same config run in fresh processes under
different thread and kernel settings, compared stage by stage.

Run: .venv/bin/python bench/bench_determinism.py [--preset smoke] [--scene studio] [--variant V6] [--set key=value ...]
     [--only A,D]
Runs the config in subprocesses with the same seed (A: OMP/MKL/OpenBLAS threads 1; B: the same again, a repeat;
C: 2 BLAS threads and Open3D on every core, under another process's load if any; D: A's threads on the kernels of
an older CPU, which is how two machines' libraries differ: OpenBLAS's Sandy Bridge kernels (AVX, no FMA), NumPy
without its X86_V3 (AVX2/FMA) loops, PyTorch's non-vectorised ATen kernels and oneDNN capped at SSE4.1; Open3D's
compiled kernels cannot be switched), then compares every stored stage output table (timing columns dropped) in
order and prints the first iteration, stage and table where a run differs from A, and each final metric that
differs, with both values.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

TIMING_COLUMNS = {"seconds", "wall_s", "time_s_wall"}
"""Columns that hold measured durations: they differ on every run and carry no result."""
VARIANTS = {
    "A": {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"},
    "B": {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"},
    "C": {"OMP_NUM_THREADS": "2", "MKL_NUM_THREADS": "2", "OPENBLAS_NUM_THREADS": "2"},
    "D": {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
          "OPENBLAS_CORETYPE": "Sandybridge", "NPY_DISABLE_CPU_FEATURES": "X86_V3", "ATEN_CPU_CAPABILITY": "default",
          "ONEDNN_MAX_CPU_ISA": "SSE41"},
}
RUN_SCRIPT = """
import json, sys
from scanfleet.configure import build_config
from scanfleet.run.pipeline import run_reconstruction
config = build_config(sys.argv[1], overrides=json.loads(sys.argv[2]))
summary = run_reconstruction(config, sys.argv[3], run_id="run", progress=False)
print(json.dumps(summary.metrics))
"""


def run_variant(name: str, preset: str, overrides: dict, out: Path) -> dict:
    env = {**os.environ, **VARIANTS[name]}
    done = subprocess.run([sys.executable, "-c", RUN_SCRIPT, preset, json.dumps(overrides), str(out / name)], env=env,
                          capture_output=True, text=True, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def first_difference(a: Path, b: Path) -> str | None:
    """The first (iteration, stage, table) whose content differs between two run folders, or None."""
    for iteration_dir in sorted(a.glob("iter_*")):
        for stage_dir in sorted(p for p in iteration_dir.iterdir() if p.is_dir()):
            for table in sorted(stage_dir.glob("*.parquet")):
                other = b / iteration_dir.name / stage_dir.name / table.name
                if not other.is_file():
                    return f"{iteration_dir.name}/{stage_dir.name}/{table.name} is missing from the second run"
                x, y = pq.read_table(table), pq.read_table(other)
                keep = [c for c in x.column_names if c not in TIMING_COLUMNS]
                if x.column_names != y.column_names or x.num_rows != y.num_rows:
                    return f"{iteration_dir.name}/{stage_dir.name}/{table.name} (columns or row count)"
                fx, fy = x.select(keep).to_pandas(), y.select(keep).to_pandas()
                differ = [c for c in keep if not fx[c].equals(fy[c])]  # NaN-aware, exact
                if differ:
                    return f"{iteration_dir.name}/{stage_dir.name}/{table.name} (columns {', '.join(differ)})"
    return None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="smoke")
    parser.add_argument("--scene", default="studio")
    parser.add_argument("--variant", default="", help="a variant's overrides (V1, V6, V6-EXPLORE-FIRST ...)")
    parser.add_argument("--set", action="append", default=[], help="config override key=value")
    parser.add_argument("--only", default=",".join(VARIANTS), help="the settings to run, comma-separated (A always)")
    args = parser.parse_args()
    from scanfleet.config import parse_set_options
    from scanfleet.flows.bench import variant_overrides

    overrides = {"scene": args.scene, **(variant_overrides(args.variant) if args.variant else {}),
                 **parse_set_options(args.set)}
    chosen = ["A"] + [n for n in dict.fromkeys(args.only.split(",")) if n and n != "A"]
    unknown = [n for n in chosen if n not in VARIANTS]
    if unknown:
        parser.error(f"unknown settings {', '.join(unknown)}: choose among {', '.join(VARIANTS)}")
    with tempfile.TemporaryDirectory(prefix="determinism-") as folder:
        out = Path(folder)
        metrics = {name: run_variant(name, args.preset, overrides, out) for name in chosen}
        for name in chosen[1:]:
            where = first_difference(out / "A" / "run", out / name / "run")
            print(f"A vs {name} ({VARIANTS[name]}): " + ("every stored stage output identical" if where is None
                                                         else f"first difference at {where}"))
            diffs = {k: abs(metrics[name][k] - v) for k, v in metrics["A"].items()
                     if k in metrics[name] and np.isfinite(v) and np.isfinite(metrics[name][k])
                     and not k.startswith("T_") and k not in ("wall_s",)}
            changed = {k: d for k, d in diffs.items() if d > 0}
            print(f"  final metrics that differ: {len(changed)} of {len(diffs)}"
                  + "".join(f"\n    {k}: {metrics['A'][k]:.6g} vs {metrics[name][k]:.6g} (difference {metrics[name][k] - metrics['A'][k]:+.3g})"
                     for k in sorted(changed)))


if __name__ == "__main__":
    main()
