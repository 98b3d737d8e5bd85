"""The run's final stage, wired to the store: refine_gaussians, once, after the last iteration.

It sits in its own module (not scanfleet.run.perception) so that its code joins only its own cache key: the
iteration stages of a run that differs from another only in its `refine` section are taken from the shared cache.
"""

from __future__ import annotations

import logging

from scanfleet.frames import table_to_frames
from scanfleet.run.context import RunContext, run_cached
from scanfleet.store import StageOutputs

log = logging.getLogger(__name__)


def last_gaussians(ctx: RunContext, last_iteration: int) -> StageOutputs | None:
    """The stage that last wrote the online map: the last iteration's prune, else its update_gaussians (None: no map)."""
    return ctx.store.outputs(last_iteration, "prune") or ctx.store.outputs(last_iteration, "update_gaussians")


def refine_gaussians_stage(ctx: RunContext, last_iteration: int, online: StageOutputs) -> StageOutputs:
    """Train the online map `online` (the last stage that wrote it) on every frame of iterations 0..last_iteration
    (refine section); outputs the refined `gaussians` and the `training_log`, stored in the last iteration's folder."""
    import torch

    from scanfleet.run.perception import _training_log_table, gaussians_from_table, gaussians_table
    from scanfleet.stages.gaussians.refine import refine_gaussians

    ingested = [ctx.store.outputs(it, "ingest") for it in range(last_iteration + 1)]
    inputs = {"gaussians": online.hashes["gaussians"], **{f"frames_{it}": out.hashes["frames"] for it, out in enumerate(ingested)}}

    def compute():
        torch.set_num_threads(ctx.config.gaussians.threads)
        frames = [f for out in ingested for f in table_to_frames(out.table("frames"))]
        gmap, rows = refine_gaussians(gaussians_from_table(online.table("gaussians")), frames, ctx.config.gaussians,
                                      ctx.config.refine)
        return {"gaussians": gaussians_table(gmap), "training_log": _training_log_table(rows)}, gmap

    return run_cached(ctx, last_iteration, "refine_gaussians", inputs, compute)
