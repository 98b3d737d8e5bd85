"""Paired held-out PSNR differences between methods, from results cells and from bench_refine.py CSVs together.

Run:  .venv/bin/python bench/paired_psnr.py --scene apartment --cells V1 --cells V6 \
          --refined bench/results/apartment_refined/baselines_refined.csv --steps 1000 [--reference V6]

A method's per-seed PSNR comes from its newest complete results cell (`bench/results/<scene>/<method>/`, the
`psnr_db` column; cells made before the refine_gaussians stage, without `psnr_online_db`, are left out) for each
`--cells` method, and from the
rows of a bench_refine.py CSV at `--steps` for the others (runs made before the stage existed, refined afterwards
with the same function; the online value beside). Prints per method the mean ± 95 % t-interval half-width over
seeds of the refined and the online PSNR, then per method the paired difference against the reference on the
seeds both have. The bench report (`scanfleet bench --from-results`) does the same for cells alone.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd

from scanfleet.flows.bench_report import folder_cells, newest_complete_cells, t_interval


def cell_values(results: Path, scene: str, method: str) -> pd.DataFrame:
    """seed, psnr_db, psnr_online_db of the newest complete cell per seed of one method."""
    cells = folder_cells(results / scene / method)
    # a cell without psnr_online_db was made before the refine_gaussians stage: its psnr_db is the online map's
    if "psnr_online_db" in cells:
        cells = cells[cells["psnr_online_db"].notna()]
    newest = newest_complete_cells(cells) if "psnr_online_db" in cells else cells.iloc[0:0]
    if newest.empty:
        raise SystemExit(f"no complete results cell with a refined PSNR in {results / scene / method}")
    return newest.reset_index()[["seed", "psnr_db", "psnr_online_db"]].astype({"seed": int, "psnr_db": float, "psnr_online_db": float})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scene", required=True)
    parser.add_argument("--cells", action="append", default=[], help="a method read from its results cells")
    parser.add_argument("--refined", type=Path, action="append", default=[], help="a bench_refine.py CSV")
    parser.add_argument("--steps", type=int, default=1000, help="the CSV rows' step count to use")
    parser.add_argument("--reference", default="V6")
    parser.add_argument("--results", type=Path, default=Path("bench/results"))
    args = parser.parse_args()
    per_method = {m: cell_values(args.results, args.scene, m) for m in args.cells}
    for path in args.refined:
        table = pd.read_csv(path)
        table = table[(table["scene"] == args.scene) & (table["steps"] == args.steps)]
        for method, group in table.groupby("variant"):
            if method not in per_method:
                per_method[method] = group[["seed", "psnr_db", "psnr_online_db"]].reset_index(drop=True)
    if args.reference not in per_method:
        raise SystemExit(f"the reference {args.reference} has no values: add it with --cells or --refined")
    print(f"{args.scene}: held-out PSNR (dB), mean ± 95 % half-width over seeds")
    print(f"{'method':>8} {'seeds':>5} {'refined':>15} {'online':>15}")
    for method, values in per_method.items():
        mean, half, n = t_interval(values["psnr_db"])
        online, online_half, _ = t_interval(values["psnr_online_db"])
        print(f"{method:>8} {n:>5} {mean:8.2f} ± {half:4.2f} {online:8.2f} ± {online_half:4.2f}")
    reference = per_method[args.reference].set_index("seed")
    print(f"paired against {args.reference} (method - {args.reference}, shared seeds)")
    print(f"{'method':>8} {'pairs':>5} {'refined':>15} {'online':>15}")
    for method, values in per_method.items():
        if method == args.reference:
            continue
        joined = values.merge(reference.reset_index(), on="seed", suffixes=("", "_ref"))
        diff, half, n = t_interval(joined["psnr_db"] - joined["psnr_db_ref"])
        diff_online, half_online, _ = t_interval(joined["psnr_online_db"] - joined["psnr_online_db_ref"])
        print(f"{method:>8} {n:>5} {diff:+8.2f} ± {half:4.2f} {diff_online:+8.2f} ± {half_online:4.2f}")


if __name__ == "__main__":
    main()
