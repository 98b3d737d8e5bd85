"""Paired differences between two folders of results cells, on the seeds both have: a tuning sweep against the default.

Run:  .venv/bin/python bench/compare_cells.py bench/results/studio/ACAMS \
          bench/results_tuning/acams_min_incompleteness_0.3/studio/ACAMS [--since 2026-12-18T12:00]

Each folder holds the cells `scanfleet bench` keeps (`<results>/<scene>/<method>/<run id>.csv`); the newest complete
cell of each seed is used, and `--since` leaves out cells finished before a time (older code, say). Prints per metric
the mean ± 95 % t-interval half-width over seeds of the second folder's values and of (second - first) on the
shared seeds. The bench report (`scanfleet bench --from-results`) pairs methods of one results folder; this pairs
two folders, so a sweep made with `--set ... --results DIR` can be read against the default cells.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd

from scanfleet.flows.bench_report import folder_cells, newest_complete_cells, t_interval

METRICS = (("psnr_db", "refined PSNR (dB)", 2), ("recall_observable", "recall", 3),
           ("completion_observable_cm", "completion (cm)", 2), ("recall_observable_auc", "recall AUC", 3),
           ("path_length_m", "path (m)", 1), ("T_GP_s", "T_GP (s)", 2))


def newest_since(cells: pd.DataFrame, since: str = "") -> pd.DataFrame:
    """One row per seed (maybe none): the newest complete of these cells finished at or after `since` (ISO time)."""
    return newest_complete_cells(cells[cells["finished_at"].astype(str) >= since])


def newest_cells(folder: Path, since: str = "") -> pd.DataFrame:
    """One row per seed: the newest complete cell in folder finished at or after `since` (ISO time, '' for any)."""
    cells = folder_cells(folder)
    if cells.empty:
        raise SystemExit(f"no results cell in {folder}: give a folder `scanfleet bench` kept cells in (<results>/<scene>/<method>)")
    newest = newest_since(cells, since)
    if newest.empty:
        raise SystemExit(f"no complete cell in {folder} finished at or after {since!r}")
    return newest


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("reference", type=Path, help="cells of the reference (the default config)")
    parser.add_argument("other", type=Path, help="cells of the config to compare (a tuning sweep's)")
    parser.add_argument("--since", default="", help="leave out cells finished before this ISO time")
    args = parser.parse_args()
    reference, other = newest_cells(args.reference, args.since), newest_cells(args.other, args.since)
    seeds = sorted(set(reference.index) & set(other.index))
    if len(seeds) < 2:
        raise SystemExit(f"only {len(seeds)} seed(s) in both folders: a paired interval needs at least two")
    print(f"{args.other} - {args.reference}, seeds {seeds}")
    print("| metric | other | other - reference |")
    print("| --- | --- | --- |")
    for key, label, digits in METRICS:
        if key not in other or key not in reference:
            continue
        mean, half, _ = t_interval(other.loc[seeds, key].astype(float))
        diff, diff_half, _ = t_interval(other.loc[seeds, key].astype(float) - reference.loc[seeds, key].astype(float))
        print(f"| {label} | {mean:.{digits}f} ± {half:.{digits}f} | {diff:+.{digits}f} ± {diff_half:.{digits}f} |")


if __name__ == "__main__":
    main()
