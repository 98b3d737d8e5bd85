"""How often the task clustering had a choice: robot-iterations where a robot shared its part of the free space with
another robot of its mode.

Run:  .venv/bin/python bench/bench_shared_parts.py RUN [RUN ...]      (run ids under runs/, or run folders)

`cluster_by_mode` splits each mode's pool by reachability: robots that reach the same tasks form a group, and only a
group of two or more robots is clustered (by the improved K-means for V6, Dong et al.'s capacity model for V5). A robot
alone in its group takes every task of its mode it reaches. So per robot-iteration with a mode this counts a robot as
sharing when it was given fewer tasks of its mode than it reaches (`assign_modes`' n_exp_local / n_rec_local). Where
no robot shares, V5 and V6 plan the same (house, five seeds: 0 of 100). Runs without modes (V1-V4, pooled) are listed
as such. Reads the stored stage outputs only; nothing is recomputed.
"""

from __future__ import annotations

import argparse
import logging

from scanfleet.inspect import load_run

log = logging.getLogger("bench_shared_parts")


def shared_robot_iterations(run) -> tuple[int, int]:
    """(robot-iterations sharing a group with a robot of the same mode, robot-iterations with a mode) of a stored run."""
    shared = total = 0
    for iteration in run.iterations():
        modes_out, cluster_out = run.store.outputs(iteration, "assign_modes"), run.store.outputs(iteration, "cluster")
        if modes_out is None or cluster_out is None or "modes" not in modes_out.hashes:
            continue
        modes = modes_out.table("modes").to_pandas()
        given = cluster_out.table("assignment").to_pandas().groupby("robot").size()
        for row in modes.itertuples():
            reachable = row.n_exp_local if row.mode == "exploration" else row.n_rec_local
            total += 1
            shared += int(given.get(row.robot, 0)) < reachable
    return shared, total


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("runs", nargs="+", help="run ids (under --out) or run folders")
    parser.add_argument("--out", default="runs", help="folder of runs the ids are under")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    all_shared = all_total = 0
    for name in args.runs:
        run = load_run(name, args.out)
        shared, total = shared_robot_iterations(run)
        variant = run.config.get("variant", "?")
        if total == 0:
            log.info("%s (%s): no mode assignment stored (a pooled variant): nothing to count", run.run_id, variant)
            continue
        all_shared, all_total = all_shared + shared, all_total + total
        log.info("%s (%s): %d of %d robot-iterations shared their part with a robot of their mode", run.run_id, variant,
                 shared, total)
    if len(args.runs) > 1 and all_total:
        log.info("all: %d of %d", all_shared, all_total)


if __name__ == "__main__":
    main()
