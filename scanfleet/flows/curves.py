"""Quality against views: a finished run's metrics after every N views, from its stored per-iteration artifacts.

The TSDF is rebuilt by applying the stored per-iteration deltas in order; at each point its mesh is measured
against the scene (exact distances, whole and observable ground truth) and, when the run kept a 3DGS map, the map
of that iteration is scored on the scene's held-out views. The curve is saved as `final/quality_curve.parquet`
with a key of what made it, so asking again for a finished run's curve costs only a file read.
"""

from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

log = logging.getLogger(__name__)

CURVE_VERSION = 1
"""Part of the curve's cache key: bump it when what a curve holds changes."""
CURVE_COLUMNS = ("iteration", "views", "recall", "recall_observable", "accuracy_observable_cm",
                 "completion_observable_cm", "coverage", "psnr_db", "psnr_observable_db")


def curve_iterations(views_per_iteration: list[int], every_views: int) -> list[int]:
    """The iterations a curve samples: the first one at or past each multiple of every_views, and the last."""
    cumulative = np.cumsum(views_per_iteration)
    chosen, next_mark = [], every_views
    for it, total in enumerate(cumulative):
        if total >= next_mark:
            chosen.append(it)
            next_mark = (int(total) // every_views + 1) * every_views
    if len(cumulative) and (not chosen or chosen[-1] != len(cumulative) - 1):
        chosen.append(len(cumulative) - 1)
    return chosen


def _curve_key(manifest: dict, every_views: int, with_psnr: bool) -> str:
    config = manifest.get("config", {})
    text = json.dumps({"version": CURVE_VERSION, "every": every_views, "psnr": with_psnr,
                       "metrics": config.get("metrics"), "robot": config.get("robot"), "sensor": config.get("sensor"),
                       "finished_at": manifest.get("finished_at"), "iterations": manifest.get("iterations_done")},
                      sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def quality_curve(out_dir: str | Path, run_id: str, every_views: int = 100, with_psnr: bool = True,
                  progress: bool = False) -> pa.Table:
    """The run's metrics after every `every_views` views (CURVE_COLUMNS; NaN where a metric does not apply), cached
    in the run's final/quality_curve.parquet."""
    from tqdm.auto import tqdm

    from scanfleet.configure import stored_config
    from scanfleet.datasets.scenes import load_scene
    from scanfleet.errors import StoreError
    from scanfleet.evaluation.geometry import geometry_against_scene, scene_surfaces
    from scanfleet.metrics import metrics_dict, metrics_table
    from scanfleet.run.context import stored_tsdf_deltas
    from scanfleet.run.perception import gaussians_from_table
    from scanfleet.stages.tsdf import TsdfMap
    from scanfleet.store import RunStore

    store = RunStore(out_dir, run_id)
    manifest = store.read_manifest()
    if manifest.get("status") != "complete":
        raise StoreError(f"run {run_id} is not complete (status {manifest.get('status')}); finish it first")
    key = _curve_key(manifest, every_views, with_psnr)
    path = store.final_dir / "quality_curve.parquet"
    if path.is_file():
        cached = pq.read_table(path)
        if (cached.schema.metadata or {}).get(b"curve_key", b"").decode() == key:
            return cached
    config = stored_config(manifest["config"])
    if not config.scene:
        raise StoreError(f"run {run_id} has no ground-truth scene: no quality curve")
    scene = load_scene(config.scene, seed=config.seed)
    iterations = int(manifest.get("iterations_done", 0))
    views = [store.outputs(it, "ingest").table("viewpoints").num_rows for it in range(iterations)]
    chosen = set(curve_iterations(views, every_views))
    coverage = {}
    if "coverage" in {p.stem for p in store.final_dir.glob("*.parquet")}:
        table = pq.read_table(store.final_dir / "coverage.parquet")
        coverage = dict(zip(table["iteration"].to_pylist(), table["coverage"].to_pylist()))
    surfaces = scene_surfaces(scene, config)
    held_out = _held_out(scene, config) if with_psnr and config.gaussians.enabled else None
    tsdf = TsdfMap(config.tsdf)
    rows = {c: [] for c in CURVE_COLUMNS}
    deltas = stored_tsdf_deltas(store, iterations, f"cannot rebuild the quality curve of run {run_id}")
    for it, delta in tqdm(enumerate(deltas), total=iterations, desc=f"curve {run_id}", unit="iter", disable=not progress):
        tsdf.apply_table(delta)
        if it not in chosen:
            continue
        m = metrics_dict(metrics_table(geometry_against_scene(tsdf.extract_mesh(), scene, config, surfaces)))
        psnr = psnr_obs = float("nan")
        if held_out is not None:
            last = store.outputs(it, "prune") or store.outputs(it, "update_gaussians")
            if last is not None:
                psnr, psnr_obs = _image_scores(gaussians_from_table(last.table("gaussians")), held_out, config)
        values = {"iteration": it, "views": int(sum(views[:it + 1])), "coverage": coverage.get(it, float("nan")),
                  "psnr_db": psnr, "psnr_observable_db": psnr_obs}
        for c in CURVE_COLUMNS:
            rows[c].append(values[c] if c in values else float(m.get(c, float("nan"))))
    table = pa.table({c: pa.array(rows[c], pa.int32() if c in ("iteration", "views") else pa.float64())
                      for c in CURVE_COLUMNS}).replace_schema_metadata({"curve_key": key, "every_views": str(every_views)})
    from scanfleet.store import atomic_write_bytes, table_to_parquet_bytes

    atomic_write_bytes(path, table_to_parquet_bytes(table))
    return table


def _held_out(scene, config):
    from scanfleet.datasets.renderer import Renderer
    from scanfleet.evaluation.observable import ObservableSettings, observable_ground_truth
    from scanfleet.evaluation.views import config_held_out_views, render_truth

    views = config_held_out_views(scene, config)
    observable = observable_ground_truth(scene, ObservableSettings.from_config(config), progress=False)
    truths, masks = render_truth(scene, views, config, Renderer(scene), observable.face_observable)
    return views, truths, masks


def _image_scores(gmap, held_out, config) -> tuple[float, float]:
    from scanfleet.evaluation.views import image_quality

    scores, _ = image_quality(gmap, *held_out, config)
    finite = lambda xs: float(np.mean([x for x in xs if np.isfinite(x)])) if any(np.isfinite(xs)) else float("nan")  # noqa: E731
    return finite(scores["psnr"]), finite(scores["psnr_observable"])


def value_at_views(curve, views: float, column: str) -> float:
    """A curve's column at a view count: linear between its points, its last value past its end (the run stopped
    there), NaN before its first point."""
    x = np.asarray(curve["views"], dtype=float)
    y = np.asarray(curve[column], dtype=float)
    ok = np.isfinite(y)
    x, y = x[ok], y[ok]
    if not len(x) or views < x[0]:
        return float("nan")
    return float(np.interp(views, x, y))


def area_under_curve(curve, budget: float, column: str = "recall_observable") -> float:
    """Mean of a column over 0..budget views (area under the curve / budget): 0 at 0 views, linear between points,
    held at the last value after the run stopped."""
    x = np.asarray(curve["views"], dtype=float)
    y = np.asarray(curve[column], dtype=float)
    ok = np.isfinite(y)
    x, y = x[ok], y[ok]
    if not len(x) or budget <= 0:
        return float("nan")
    xs = np.concatenate([[0.0], x[x < budget], [budget]])
    ys = np.concatenate([[0.0], y[x < budget], [np.interp(budget, x, y)]])
    return float(np.trapezoid(ys, xs) / budget)
