"""Table I of one scene from its results cells: each method's mean ± 95 % interval, then the paper's steps paired.

Run:  .venv/bin/python bench/ablation_steps.py bench/results/house [--since 2026-12-18T12:00]

The folder is one scene's results (`<results>/<scene>/`, one sub-folder of cells per method, as `scanfleet bench`
keeps them). Prints two Markdown tables: per method (V1-V6 and whichever other methods have cells) the mean ± the
half-width of the 95 % t-interval over seeds; then the ablation's steps (V2 - V1, V3 - V2, ... and the two
summaries V6 - V2 and V3 - V1, plus V6-EXPLORE-FIRST - V2 where it ran) as paired differences on the seeds both
methods have, in bold where the interval excludes zero. A step whose two methods share fewer than two seeds is
left out with a note. The bench report (`scanfleet bench --from-results`) pairs every method against V1 and V6;
this pairs each method against the one before it in the ablation.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parent))
from compare_cells import newest_since  # noqa: E402  (the sibling script; bench/ is not a package)

from scanfleet.flows.bench_report import folder_cells, t_interval  # noqa: E402

METRICS = (("psnr_db", "refined PSNR (dB)", 2), ("recall_observable", "recall", 3),
           ("completion_observable_cm", "completion (cm)", 2), ("recall_observable_auc", "recall AUC", 3))
EXTRA = (("views", "views", 0), ("path_length_m", "path (m)", 1), ("T_GP_s", "T_GP (s)", 2))
METHOD_ORDER = ("V1", "V2", "V3", "V4", "V5", "V6", "V6-EXPLORE-FIRST", "V6-CONTROL", "V6-GLOBAL", "V6-PACKAGED",
                "ACAMS", "MS3DSR")
STEPS = (("V2", "V1", "camera pitch per viewpoint"),
         ("V3", "V2", "surface-uncertainty reconstruction tasks"),
         ("V4", "V3", "semantic instead of surface tasks"),
         ("V5", "V4", "mode assignment, Dong's K-means"),
         ("V6", "V5", "the improved K-means"),
         ("V6", "V2", "the semantic half (V4-V6 together)"),
         ("V6-EXPLORE-FIRST", "V2", "the semantic half, exploring first"),
         ("V3", "V1", "AIISRFE's tasks against the frontier swarm"))


def scene_cells(scene_dir: Path, since: str = "") -> dict[str, pd.DataFrame]:
    """Method name -> its newest complete cell per seed (indexed by seed), for every method folder with cells."""
    if not scene_dir.is_dir():
        raise SystemExit(f"{scene_dir} is not a folder: give one scene's results folder, e.g. bench/results/house")
    cells: dict[str, pd.DataFrame] = {}
    for folder in sorted(p for p in scene_dir.iterdir() if p.is_dir()):
        kept = folder_cells(folder)
        newest = newest_since(kept, since) if not kept.empty else kept
        if len(newest):  # a method with no complete cell after `since` is absent from the table
            cells[folder.name] = newest
    if not cells:
        raise SystemExit(f"no complete results cell under {scene_dir}/<method>/ (finished at or after {since!r})")
    return cells


def _cell(values: pd.Series, digits: int, signed: bool = False, bold_if_separated: bool = False) -> str:
    mean, half, n = t_interval(values.astype(float))
    sign = "+" if signed else ""
    text = f"{mean:{sign}.{digits}f}" + (f" ± {half:.{digits}f}" if n >= 2 else "")
    if bold_if_separated and n >= 2 and abs(mean) > half:
        text = f"**{text}**"
    return text


def method_table(cells: dict[str, pd.DataFrame]) -> list[str]:
    """Markdown lines: one row per method, mean ± interval over its seeds."""
    order = [m for m in METHOD_ORDER if m in cells] + sorted(m for m in cells if m not in METHOD_ORDER)
    columns = [m for m in METRICS + EXTRA if any(m[0] in cells[name] for name in order)]
    lines = ["| method | seeds | " + " | ".join(label for _, label, _ in columns) + " |",
             "| --- | --- | " + " | ".join("---" for _ in columns) + " |"]
    for name in order:
        frame = cells[name]
        values = [_cell(frame[key], digits) if key in frame else "" for key, _, digits in columns]
        lines.append(f"| {name} | {len(frame)} | " + " | ".join(values) + " |")
    return lines


def step_table(cells: dict[str, pd.DataFrame]) -> tuple[list[str], list[str]]:
    """(Markdown lines of the paired steps, notes on the steps left out)."""
    lines = ["| step | what it adds | pairs | " + " | ".join(label for _, label, _ in METRICS) + " |",
             "| --- | --- | --- | " + " | ".join("---" for _ in METRICS) + " |"]
    notes: list[str] = []
    for later, earlier, what in STEPS:
        if later not in cells or earlier not in cells:
            notes.append(f"{later} - {earlier}: no cells of {later if later not in cells else earlier}")
            continue
        seeds = sorted(set(cells[later].index) & set(cells[earlier].index))
        if len(seeds) < 2:
            notes.append(f"{later} - {earlier}: {len(seeds)} shared seed(s); a paired interval needs two")
            continue
        values = []
        for key, _, digits in METRICS:
            if key in cells[later] and key in cells[earlier]:
                diff = cells[later].loc[seeds, key].astype(float) - cells[earlier].loc[seeds, key].astype(float)
                values.append(_cell(diff, digits, signed=True, bold_if_separated=True))
            else:
                values.append("")
        lines.append(f"| {later} - {earlier} | {what} | {len(seeds)} | " + " | ".join(values) + " |")
    return lines, notes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("scene_dir", type=Path, help="one scene's results folder (<results>/<scene>)")
    parser.add_argument("--since", default="", help="leave out cells finished before this ISO time")
    args = parser.parse_args()
    cells = scene_cells(args.scene_dir, args.since)
    print("\n".join(method_table(cells)))
    print()
    steps, notes = step_table(cells)
    print("\n".join(steps))
    for note in notes:
        print(f"left out: {note}")


if __name__ == "__main__":
    main()
