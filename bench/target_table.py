"""Issue 15's target as one table: the paired differences of the full method against V1 and both baselines, per scene.

Run:  .venv/bin/python bench/target_table.py bench/results/studio_ceiling/runs.csv \
          bench/results/apartment_ceiling/runs.csv bench/results/house_ceiling/runs.csv [--method V6-EXPLORE-FIRST]

Each `runs.csv` is a bench report's per-run table (`scanfleet bench --from-results ...` writes one). Prints a
Markdown table with a row per (method - reference) and, per scene, observable recall and refined PSNR as the mean
± the half-width of the paired 95 % t-interval over the seeds both have; bold where the interval excludes zero,
which is what the target asks of every cell with the full method on the left.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import pandas as pd

from scanfleet.flows.bench_report import paired_differences

REFERENCES = ("V1", "ACAMS", "MS3DSR")
COLUMNS = (("recall_observable", "recall", 3), ("psnr_db", "PSNR (dB)", 2))


def cell(mean: float, half: float, decimals: int) -> str:
    """'+m ± h', bold when the interval [m - h, m + h] excludes zero; 'n/a' without pairs."""
    if not math.isfinite(mean):
        return "n/a"
    text = f"{mean:+.{decimals}f} ± {half:.{decimals}f}"
    return f"**{text}**" if math.isfinite(half) and abs(mean) > half else text


def target_table(per_run: pd.DataFrame, methods: list[str]) -> str:
    """Markdown: one row per method - reference, a recall and a PSNR column per scene (in the order of the runs)."""
    paired = paired_differences(per_run, references=REFERENCES, keys=tuple(k for k, _, _ in COLUMNS))
    scenes = list(dict.fromkeys(per_run["scene"]))
    header = ["difference"] + [f"{scene} {label}" for scene in scenes for _, label, _ in COLUMNS]
    lines = ["| " + " | ".join(header) + " |", "| " + " | ".join("---" for _ in header) + " |"]
    for method in methods:
        for reference in REFERENCES:
            row = [f"{method} - {reference}"]
            for scene in scenes:
                hit = paired[(paired["scene"] == scene) & (paired["method"] == method) & (paired["reference"] == reference)]
                for key, _, decimals in COLUMNS:
                    row.append(cell(float(hit[f"{key}_diff"].iloc[0]), float(hit[f"{key}_ci95"].iloc[0]), decimals)
                               if len(hit) else "n/a")
            lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="bench reports' runs.csv files, one per scene")
    parser.add_argument("--method", action="append", help="methods on the left (default: V6 and V6-EXPLORE-FIRST)")
    args = parser.parse_args()
    missing = [str(p) for p in args.runs if not p.is_file()]
    if missing:
        raise SystemExit(f"no such runs.csv: {', '.join(missing)}; make one with `scanfleet bench --from-results ...`")
    per_run = pd.concat([pd.read_csv(p) for p in args.runs], ignore_index=True)
    print(target_table(per_run, args.method or ["V6", "V6-EXPLORE-FIRST"]))


if __name__ == "__main__":
    main()
