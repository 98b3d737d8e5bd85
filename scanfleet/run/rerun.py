"""Re-run part of a recorded run offline: one iteration's stages from a given stage on, with a changed config.

The stages before it are taken from the parent run as they were stored (hard links, nothing is
re-rendered or re-trained); the chosen stage and the ones after it in that iteration run with the new
config; the result is a new run whose manifest points to its parent, with a diff of the outputs.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
from pathlib import Path
from typing import Any

from scanfleet.config import RunConfig, apply_overrides
from scanfleet.configure import stored_config
from scanfleet.errors import InputError, StoreError
from scanfleet.run.captures import build_capture
from scanfleet.run.context import RunContext, new_maps
from scanfleet.run.pipeline import initial_robots, open_run
from scanfleet.run.planning import (PLANNER_STAGES, PlannerState, assign_modes_stage, cluster_stage, generate_tasks_stage,
                                    plan_paths_stage)
from scanfleet.store import DONE_MARKER, RunStore, atomic_write_json

log = logging.getLogger(__name__)

RERUNNABLE = PLANNER_STAGES


def _link_stage(parent: RunStore, child: RunStore, iteration: int, stage: str) -> None:
    source = parent.stage_dir(iteration, stage)
    target = child.stage_dir(iteration, stage)
    shutil.rmtree(target, ignore_errors=True)
    target.mkdir(parents=True)
    for path in source.iterdir():
        try:
            os.link(path, target / path.name)
        except OSError:
            shutil.copy2(path, target / path.name)


def rerun(out_dir: str | Path, parent_id: str, iteration: int, stage: str, overrides: dict[str, Any],
          run_id: str | None = None) -> dict[str, Any]:
    """Re-run `stage` and the stages after it in `iteration` of run `parent_id` with config overrides; returns a summary
    with the new run id, which stages were recomputed or came from the cache, and the diff of their outputs."""
    if stage not in RERUNNABLE:
        raise InputError(f"--stage {stage!r} cannot be re-run alone; choose one of {', '.join(RERUNNABLE)}")
    parent = RunStore(out_dir, parent_id)
    manifest = parent.read_manifest()
    if iteration not in parent.iterations():
        raise StoreError(f"run {parent_id} has no iteration {iteration}; it has {parent.iterations()}")
    if parent.marker(iteration, stage) is None:
        raise StoreError(f"run {parent_id} has no completed {stage} in iteration {iteration}")
    config: RunConfig = apply_overrides(stored_config(manifest["config"]), overrides)
    tag = json.dumps(overrides, sort_keys=True, default=str)
    run_id = run_id or f"{parent_id}-rerun-i{iteration}-{stage}-{hashlib.sha256(tag.encode()).hexdigest()[:6]}"
    child = open_run(config, out_dir, run_id, resume=RunStore(out_dir, run_id).exists())
    child.update_manifest(parent={"run_id": parent_id, "iteration": iteration, "stage": stage, "overrides": overrides})
    order = RERUNNABLE.index(stage)
    for it in range(iteration + 1):
        for stage_dir in sorted(parent.iteration_dir(it).iterdir()):
            name = stage_dir.name
            if not stage_dir.is_dir() or not (stage_dir / DONE_MARKER).is_file():
                continue
            if it == iteration and name in RERUNNABLE[order:]:
                continue
            _link_stage(parent, child, it, name)
    ctx = RunContext(config, child, build_capture(config))
    maps, planner = new_maps(ctx), PlannerState()
    fused = child.outputs(iteration, "update_tsdf")
    if iteration > 0:
        robots = child.outputs(iteration - 1, "plan_paths").table("robots")
        previous_tours = child.outputs(iteration - 1, "plan_paths").table("tours")
        previous_gen_key = child.outputs(iteration - 1, "generate_tasks").key
    else:
        robots, previous_tours, previous_gen_key = initial_robots(ctx), None, ""
    generated = child.outputs(iteration, "generate_tasks") if order > 0 else generate_tasks_stage(
        ctx, iteration, fused, maps, planner, robots, previous_tours, previous_gen_key)
    moded = child.outputs(iteration, "assign_modes") if order > 1 else assign_modes_stage(
        ctx, iteration, generated, fused, maps, planner, robots)
    clustered = child.outputs(iteration, "cluster") if order > 2 else cluster_stage(
        ctx, iteration, generated, moded, fused, maps, planner, robots)
    plan_paths_stage(ctx, iteration, generated, clustered, fused, maps, planner, robots)
    diff = diff_outputs(parent, child, iteration, RERUNNABLE[order:])
    summary = {"run_id": run_id, "run_dir": str(child.run_dir), "parent": parent_id, "iteration": iteration,
               "stages": [{"stage": t["stage"], "cache_hit": t["cache_hit"], "wall_s": t["wall_s"]} for t in ctx.timings],
               "diff": diff}
    atomic_write_json(child.run_dir / "rerun_diff.json", summary)
    child.update_manifest(status="rerun", iterations_done=iteration + 1)
    return summary


def diff_outputs(parent: RunStore, child: RunStore, iteration: int, stages) -> dict[str, Any]:
    """Per re-run stage: which artifacts changed; for the assignment, the tasks that changed robot; for tours, the new orders."""
    out: dict[str, Any] = {}
    for stage in stages:
        a, b = parent.outputs(iteration, stage), child.outputs(iteration, stage)
        entry: dict[str, Any] = {"changed": sorted(k for k in b.hashes if a.hashes.get(k) != b.hashes[k] and k != "planning_times"),
                                 "unchanged": sorted(k for k in b.hashes if a.hashes.get(k) == b.hashes[k])}
        if stage == "cluster":
            old = dict(zip(a.table("assignment")["task_id"].to_pylist(), a.table("assignment")["robot"].to_pylist()))
            new = dict(zip(b.table("assignment")["task_id"].to_pylist(), b.table("assignment")["robot"].to_pylist()))
            entry["tasks_changed_robot"] = [{"task_id": t, "from": old.get(t), "to": r} for t, r in sorted(new.items()) if old.get(t) != r]
        if stage == "plan_paths":
            def orders(table):
                rows = sorted(zip(table["robot"].to_pylist(), table["order"].to_pylist(), table["task_id"].to_pylist()))
                result: dict[int, list[int]] = {}
                for r, o, t in rows:
                    if o >= 0:
                        result.setdefault(int(r), []).append(int(t))
                return result
            before, after = orders(a.table("tours")), orders(b.table("tours"))
            entry["tours_changed"] = {r: {"from": before.get(r, []), "to": after.get(r, [])}
                                      for r in sorted(set(before) | set(after)) if before.get(r) != after.get(r)}
        out[stage] = entry
    return out
