"""How often a run's reconstruction tasks send a robot back to a POI it reached before.

Run:  .venv/bin/python bench/poi_revisits.py RUN_DIR [RUN_DIR ...] [--radius 0.5]

For each run folder (with its per-iteration artifacts), every POI whose reconstruction task a robot reached is
counted against the POIs reached in earlier iterations within --radius metres. Prints one Markdown row per run:
the variant, the reconstruction tasks reached, how many of them lay near one earlier visit and near two or more,
and the share near two or more (what `recon_tasks.max_poi_visits` 2 would have redirected).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.spatial import cKDTree

from scanfleet.inspect import load_run
from scanfleet.run.planning import poi_visit_positions, record_poi_visits


def revisit_counts(run, radius: float) -> list[int]:
    """Per reached POI of the run, in order: the POIs reached in earlier iterations within radius m.

    The visits are rebuilt with the planner's own `record_poi_visits`, so runs made without the limit (which store
    no `poi_visits`) are counted alike."""
    visits, before = None, poi_visit_positions(None)
    counts: list[int] = []
    for it in run.iterations():
        artifacts = run.artifacts(it)
        if "pois" not in artifacts or "tours" not in artifacts:
            continue
        tours = run.table("tours", it)
        visits = record_poi_visits(visits, run.table("pois", it), tours.filter(tours["reached"])["task_id"].to_numpy(), it)
        positions = poi_visit_positions(visits)
        new = positions[len(before):]
        if len(before) and len(new):
            counts += cKDTree(before).query_ball_point(new, radius, return_length=True).tolist()
        else:
            counts += [0] * len(new)
        before = positions
    return counts


def revisit_table(run_dirs: list[Path], radius: float) -> pd.DataFrame:
    """One row per run: run, variant, reached, near_one, near_two_or_more, share_two_or_more."""
    rows = []
    for path in run_dirs:
        run = load_run(path)
        counts = np.array(revisit_counts(run, radius), int)
        n = len(counts)
        rows.append({"run": run.run_id, "variant": run.manifest["config"].get("variant", ""), "reached": n,
                     "near_one": int((counts == 1).sum()), "near_two_or_more": int((counts >= 2).sum()),
                     "share_two_or_more": float((counts >= 2).mean()) if n else float("nan")})
    return pd.DataFrame(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run folders")
    parser.add_argument("--radius", type=float, default=0.5, help="metres within which a POI counts as revisited")
    args = parser.parse_args()
    table = revisit_table(args.runs, args.radius)
    print(f"reconstruction tasks reached within {args.radius} m of POIs reached before\n")
    print("| run | variant | reached | near one | near two or more | share near two or more |")
    print("| --- | --- | --- | --- | --- | --- |")
    for r in table.itertuples():
        print(f"| {r.run} | {r.variant} | {r.reached} | {r.near_one} | {r.near_two_or_more} | {r.share_two_or_more:.0%} |")


if __name__ == "__main__":
    main()
