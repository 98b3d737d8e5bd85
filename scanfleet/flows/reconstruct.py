"""The `reconstruct` Prefect flow: each stage of each iteration runs as a Prefect task."""

from __future__ import annotations

import scanfleet.flows  # noqa: F401  (Prefect defaults before prefect is imported)

from typing import Any, Callable

from prefect import flow, task
from prefect.cache_policies import NO_CACHE
from prefect.utilities.annotations import opaque

from scanfleet.config import config_from_dict
from scanfleet.run.pipeline import RunSummary, run_reconstruction
from scanfleet.viewer import make_viewer


class PrefectExecutor:
    """Submits each stage as a Prefect task on the flow's task runner (threads by default).

    Caching is the run store's (content-addressed Parquet artifacts), so Prefect's own cache and
    result persistence are off for these tasks. The arguments go in `opaque`: Prefect would otherwise walk every
    field of the run context and the maps looking for futures, while the stage running beside (update_tsdf next to
    update_gaussians) changes them: "dictionary changed size during iteration" under load. The pipeline passes
    results, never futures, so nothing is lost but Prefect's task-input edges.
    """

    def __init__(self) -> None:
        self._tasks: dict[str, Any] = {}

    def submit(self, name: str, fn: Callable, *args: Any):
        if name not in self._tasks:
            self._tasks[name] = task(fn, name=name, cache_policy=NO_CACHE, persist_result=False, log_prints=False)
        return self._tasks[name].submit(*(opaque(arg) for arg in args))


@flow(name="reconstruct", log_prints=False, validate_parameters=False)
def reconstruct_flow(config: dict, out_dir: str = "runs", run_id: str | None = None, resume: bool = False,
                     progress: bool = True, viewer: dict | None = None) -> dict:
    """Run or resume one reconstruction (with `viewer`: make_viewer's options); returns the run summary as a dict."""
    observer = make_viewer(**viewer) if viewer else None
    try:
        summary: RunSummary = run_reconstruction(config_from_dict(config), out_dir, run_id, resume,
                                                 executor=PrefectExecutor(), progress=progress, observer=observer)
    finally:
        if observer is not None:
            observer.close()
    return {**summary.__dict__, "run_dir": str(summary.run_dir)}
