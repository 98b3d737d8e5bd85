"""A bench sweep's report: per-run rows, results cells, mean and 95 % intervals over seeds, paired differences,
equal-view comparisons, the paper's tables and plots. No Prefect here: `scanfleet.flows.bench` runs the sweep.

Every quality column of the tables is measured against the observable ground truth (`*_observable`, see
`scanfleet.evaluation.observable`); the full-mesh values stay in runs.csv and summary.csv. With n seeds a value is
the mean ± the half-width of its 95 % t-interval (t_{0.975, n-1} s / sqrt(n)); a paired difference is the mean over
seeds of (method - reference) on the same seed (same procedural layout), with its own t-interval.

Results cells: with a results folder, each finished run's row is kept as `<results>/<scene>/<method>/<run id>.csv`
(and its quality curve as `<run id>.curve.csv`); a sweep skips a cell that is there, and the report reads it, so a
sweep continues on any machine where the folder is (the run id holds a digest of the whole config).
"""

from __future__ import annotations

import datetime as _dt
import logging
import math
import os
import platform
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from scanfleet.store import RunStore, atomic_write_bytes, atomic_write_json

log = logging.getLogger(__name__)

COMPARISON_METHODS: tuple[str, ...] = ("ACAMS", "MS3DSR", "V6", "V6-EXPLORE-FIRST")
"""Rows of Table II (the comparison with existing planners), the paper's order; V6 is 'ours', and V6-EXPLORE-FIRST
(what `make run` runs) gets its row when it is in the sweep. ACAMS and MS3DSR are our re-implementations of the two
baselines (`scanfleet.stages.acams`, `scanfleet.stages.ms3dsr`)."""
OPTIONAL_COMPARISON_METHODS: tuple[str, ...] = ("V6-EXPLORE-FIRST",)
"""Table II rows shown only when present: a sweep without them is not missing a row of the paper's table."""
REFERENCE_METHODS: tuple[str, ...] = ("V1", "V6", "V6-EXPLORE-FIRST")
"""Methods every other one is compared with, seed by seed (paired differences), when they are in the sweep: the
frontier swarm, the paper's full method and `make run`'s method."""


def variant_description(name: str) -> str:
    """One line saying what a variant is, for the tables."""
    from scanfleet.variants import VARIANTS

    variant = VARIANTS.get(name)
    return str(variant.description) if variant is not None else ""


def run_status(out_dir: str | Path, run_id: str) -> str | None:
    """A run's manifest status ('complete', 'running', ...), or None when it was never started."""
    store = RunStore(out_dir, run_id)
    return store.read_manifest().get("status") if store.exists() else None


# -- columns ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MetricColumn:
    """A column of the tables: metric key, header, unit, decimals, whether lower is better, which table part."""

    key: str
    header: str
    unit: str
    decimals: int
    lower_is_better: bool
    part: str  # 'quality' or 'efficiency'


METRIC_COLUMNS: tuple[MetricColumn, ...] = (
    MetricColumn("psnr_db", "PSNR↑", "dB", 2, False, "quality"),
    MetricColumn("accuracy_observable_cm", "Acc↓", "cm", 2, True, "quality"),
    MetricColumn("completion_observable_cm", "Comp↓", "cm", 2, True, "quality"),
    MetricColumn("recall_observable", "Recall↑", "", 3, False, "quality"),
    MetricColumn("T_task_s", "T_task", "s", 4, True, "efficiency"),
    MetricColumn("T_colla_s", "T_colla", "s", 4, True, "efficiency"),
    MetricColumn("T_GP_s", "T_GP", "s", 2, True, "efficiency"),
    MetricColumn("path_length_m", "P.L.", "m", 1, True, "efficiency"),
)
EXTRA_METRICS: tuple[str, ...] = (
    "psnr_observable_db", "psnr_online_db", "ssim", "ssim_observable", "accuracy_cm", "completion_cm", "recall", "accuracy_median_observable_cm",
    "completion_median_observable_cm", "precision_observable", "observable_area_share", "recall_observable_auc",
    "T_sr_s", "coverage", "views", "iterations")
"""Also aggregated into summary.csv (not in the paper's tables)."""
COMPARISON_KEYS = ("psnr_db", "accuracy_observable_cm", "completion_observable_cm", "recall_observable", "T_GP_s",
                   "path_length_m")
PAIRED_KEYS = ("psnr_db", "recall_observable", "accuracy_observable_cm", "completion_observable_cm", "recall_observable_auc")
"""Metrics whose paired differences against the reference methods the report shows."""
PER_ITERATION_TIMES = {"T_task_s": "T_task", "T_colla_s": "T_colla", "T_sr_s": "T_sr"}
CURVE_METRICS = ("recall_observable", "psnr_db")
"""Read off the quality curves at equal view counts."""


def curve_every_views(view_budget: int) -> int:
    """Spacing (views) of a run's quality curve: a sixth of its budget (100 at 600 views)."""
    return max(1, int(view_budget) // 6)


# -- rows and results cells -------------------------------------------------------------------------


def cell_path(results_dir: str | Path, scene: str, variant: str, run_id: str) -> Path:
    """Where a run's summary row is kept: <results>/<scene>/<method>/<run id>.csv (a mesh path's scene by its stem)."""
    from scanfleet.run.pipeline import scene_label

    return Path(results_dir) / scene_label(scene) / variant / f"{run_id}.csv"


def read_cell(results_dir: str | Path | None, run) -> tuple[dict[str, Any], pd.DataFrame | None] | None:
    """A kept results cell's row and quality curve, or None when there is none."""
    if not results_dir:
        return None
    path = cell_path(results_dir, run.scene, run.variant, run.run_id)
    if not path.is_file():
        return None
    row = pd.read_csv(path).iloc[0].to_dict()
    curve_path = path.with_suffix(".curve.csv")
    curve = pd.read_csv(curve_path) if curve_path.is_file() else None
    return row, curve


def folder_cells(folder: str | Path) -> pd.DataFrame:
    """The row of every results cell in one <results>/<scene>/<method> folder, with its file's stem as 'run_id'
    (complete or not, any preset); empty when the folder has none."""
    paths = sorted(Path(folder).glob("*.csv")) if Path(folder).is_dir() else []
    rows = [{**pd.read_csv(path, nrows=1).iloc[0].to_dict(), "run_id": path.stem}
            for path in paths if not path.name.endswith(".curve.csv")]
    return pd.DataFrame(rows)


def complete_cells(cells: pd.DataFrame) -> pd.DataFrame:
    """Of folder_cells' rows, the complete ones, oldest first (by finished_at, then run id)."""
    if cells.empty:
        return cells
    status = cells["status"].astype(str) if "status" in cells else pd.Series("complete", index=cells.index)
    complete = cells[status == "complete"].assign(finished_at=lambda t: t["finished_at"].fillna("").astype(str))
    return complete.sort_values(["finished_at", "run_id"])


def newest_complete_cells(cells: pd.DataFrame) -> pd.DataFrame:
    """Of folder_cells' rows, the newest complete one per seed, indexed by seed."""
    complete = complete_cells(cells)
    return complete.groupby("seed").last() if len(complete) else complete


def write_cell(results_dir: str | Path, run, row: dict[str, Any], curve: pd.DataFrame | None) -> Path:
    """Keep a complete run's row (and curve) as its results cell."""
    path = cell_path(results_dir, run.scene, run.variant, run.run_id)
    atomic_write_bytes(path, pd.DataFrame([row]).to_csv(index=False).encode())
    if curve is not None:
        atomic_write_bytes(path.with_suffix(".curve.csv"), curve.to_csv(index=False).encode())
    return path


def run_curve(out_dir: str | Path, run_id: str, view_budget: int) -> pd.DataFrame | None:
    """A complete run's quality curve (computed once, then read from its final/quality_curve.parquet)."""
    from scanfleet.flows.curves import quality_curve

    try:
        return quality_curve(out_dir, run_id, every_views=curve_every_views(view_budget)).to_pandas()
    except Exception as exc:  # noqa: BLE001 - a run without a curve still has its final metrics
        log.warning("no quality curve for run %s: %s", run_id, exc)
        return None


def read_run_row(out_dir: str | Path, run, curve: pd.DataFrame | None = None) -> dict[str, Any]:
    """One run's row from its store: identity, config facts, status, final metrics, per-iteration mean planning
    times and, from its quality curve, the area under recall_observable against views (over its view budget)."""
    from scanfleet.flows.curves import area_under_curve
    from scanfleet.inspect import Run

    config = run.config
    row: dict[str, Any] = {"scene": run.scene, "method": run.variant, "seed": run.seed, "run_id": run.run_id,
                           "status": run_status(out_dir, run.run_id) or "not started",
                           "view_budget": config["capture"]["view_budget"], "robots": config["robots"],
                           "capture_source": config["capture"]["source"], "gaussians": bool(config["gaussians"]["enabled"])}
    if row["status"] != "complete":
        return row
    stored = Run(out_dir, run.run_id)
    metrics = stored.metrics().set_index("name")["value"]
    for key in [c.key for c in METRIC_COLUMNS] + list(EXTRA_METRICS):
        if key in metrics.index:
            row[key] = float(metrics[key])
    timings = stored.timings()
    for key, stage in PER_ITERATION_TIMES.items():
        values = timings.loc[timings["stage"] == stage, "wall_s"]
        if len(values):
            row[key] = float(values.mean())
    if curve is not None and len(curve):
        row["recall_observable_auc"] = area_under_curve(curve, row["view_budget"], "recall_observable")
    row["finished_at"] = stored.manifest.get("finished_at")
    return row


def collect_runs(out_dir: str | Path, runs: list, results_dir: str | Path | None = None
                 ) -> tuple[pd.DataFrame, dict[str, pd.DataFrame]]:
    """Every run of the sweep as a row, in sweep order, and the quality curves by run id: from the run store when the
    run is complete there (writing its results cell when one is kept and missing), else from its results cell."""
    rows, curves = [], {}
    for run in runs:
        cell = read_cell(results_dir, run)
        if run_status(out_dir, run.run_id) == "complete":
            curve = run_curve(out_dir, run.run_id, run.config["capture"]["view_budget"])
            row = read_run_row(out_dir, run, curve)
            if results_dir and cell is None:
                write_cell(results_dir, run, row, curve)
        elif cell is not None:
            row, curve = cell
            row = {**row, "status": "complete"}
        else:
            row, curve = read_run_row(out_dir, run), None
        rows.append(row)
        if curve is not None:
            curves[run.run_id] = curve
    return pd.DataFrame(rows), curves


def run_table(out_dir: str | Path, runs: list, results_dir: str | Path | None = None) -> pd.DataFrame:
    """Every run of the sweep as a row (see collect_runs), in sweep order."""
    return collect_runs(out_dir, runs, results_dir)[0]


def add_equal_view_columns(per_run: pd.DataFrame, curves: dict[str, pd.DataFrame]) -> dict[str, int]:
    """Add `<metric>_at_eq` (CURVE_METRICS at the smallest final view count of any complete run of the scene) and
    `<metric>_at_budget` (at the scene's view budget) to per_run, in place; the equal view count per scene."""
    from scanfleet.flows.curves import value_at_views

    equal: dict[str, int] = {}
    if per_run.empty or "views" not in per_run:
        return equal
    complete = per_run["status"] == "complete"
    for scene in dict.fromkeys(per_run["scene"]):
        in_scene = complete & (per_run["scene"] == scene)
        views = per_run.loc[in_scene, "views"].dropna()
        if not len(views):
            continue
        equal[scene] = int(views.min())
        for index in per_run.index[in_scene]:
            curve = curves.get(per_run.at[index, "run_id"])
            for metric in CURVE_METRICS:
                at_eq = value_at_views(curve, equal[scene], metric) if curve is not None else math.nan
                at_budget = (value_at_views(curve, per_run.at[index, "view_budget"], metric)
                             if curve is not None else math.nan)
                per_run.loc[index, f"{metric}_at_eq"] = at_eq
                per_run.loc[index, f"{metric}_at_budget"] = at_budget
    return equal


def add_ceiling_columns(per_run: pd.DataFrame, runs: list, results_dir: str | Path | None = None) -> bool:
    """Add `recall_observable_of_ceiling` and `psnr_db_of_ceiling` (the run's value over its layout's stored oracle
    ceiling, `scanfleet.flows.oracle`, from the cache or the results folder) and the ceilings themselves to per_run,
    in place; whether any was found."""
    from scanfleet.config import config_from_dict
    from scanfleet.datasets.scenes import load_scene
    from scanfleet.flows.oracle import has_stored_ceilings, stored_ceiling

    found = False
    by_id = {r.run_id: r for r in runs}
    scenes: dict[tuple[str, int], Any] = {}
    for index, row in per_run.iterrows():
        run = by_id.get(row["run_id"])
        if run is None or row.get("status") != "complete" or not has_stored_ceilings(run.scene, results_dir=results_dir):
            continue
        config = config_from_dict(run.config)
        key = (run.scene, int(config.seed))
        if key not in scenes:
            scenes[key] = load_scene(run.scene, seed=config.seed)
        ceiling = stored_ceiling(scenes[key], config, results_dir=results_dir, partial=True)  # recall before PSNR
        if ceiling is None:
            continue
        found = True
        for metric in ("recall_observable", "psnr_db"):
            if metric in ceiling:
                per_run.loc[index, f"{metric}_ceiling"] = ceiling[metric]
                value = row.get(metric, math.nan)
                per_run.loc[index, f"{metric}_of_ceiling"] = float(value) / ceiling[metric] if ceiling[metric] else math.nan
    return found


# -- statistics -------------------------------------------------------------------------------------


def t_interval(values) -> tuple[float, float, int]:
    """(mean, half-width of the two-sided 95 % t-interval, n) of the finite values; half-width NaN below two values."""
    from scipy import stats

    x = np.asarray([v for v in values if v is not None and np.isfinite(v)], dtype=float)
    n = len(x)
    if n == 0:
        return math.nan, math.nan, 0
    if n == 1:
        return float(x[0]), math.nan, 1
    half = float(stats.t.ppf(0.975, n - 1) * x.std(ddof=1) / math.sqrt(n))
    return float(x.mean()), half, n


def _aggregated_keys(per_run: pd.DataFrame) -> list[str]:
    keys = [c.key for c in METRIC_COLUMNS] + list(EXTRA_METRICS)
    keys += [k for k in per_run.columns if k.endswith(("_at_eq", "_at_budget", "_ceiling", "_of_ceiling"))]
    return list(dict.fromkeys(keys))


def _seeds_with(group: pd.DataFrame, column: str) -> int:
    """How many of a method's runs have a value in `column` (a stored ceiling, for instance)."""
    return int(group[column].notna().sum()) if column in group else 0


def aggregate(per_run: pd.DataFrame) -> pd.DataFrame:
    """Per scene and method over the complete runs: n_seeds, then the mean, std (ddof=1) and 95 % t-interval
    half-width (`_ci95`) over seeds of each metric."""
    keys = _aggregated_keys(per_run)
    complete = per_run[per_run["status"] == "complete"] if "status" in per_run else per_run.iloc[0:0]
    rows = []
    for (scene, method), group in complete.groupby(["scene", "method"], sort=False):
        row: dict[str, Any] = {"scene": scene, "method": method, "description": variant_description(method),
                               "n_seeds": len(group), "seeds": " ".join(str(s) for s in group["seed"]),
                               "view_budget": " ".join(str(b) for b in sorted(set(group["view_budget"]))),
                               "robots": " ".join(str(b) for b in sorted(set(group["robots"]))),
                               "ceiling_seeds": _seeds_with(group, "recall_observable_ceiling"),
                               "psnr_ceiling_seeds": _seeds_with(group, "psnr_db_ceiling")}
        for key in keys:
            values = group[key].dropna() if key in group else pd.Series(dtype=float)
            mean, half, _ = t_interval(values.astype(float))
            row[f"{key}_mean"] = mean
            row[f"{key}_std"] = float(values.std(ddof=1)) if len(values) > 1 else math.nan
            row[f"{key}_ci95"] = half
        rows.append(row)
    columns = ["scene", "method", "description", "n_seeds", "seeds", "view_budget", "robots", "ceiling_seeds",
               "psnr_ceiling_seeds"] + \
        [f"{k}_{s}" for k in keys for s in ("mean", "std", "ci95")]
    return pd.DataFrame(rows, columns=columns)


def paired_differences(per_run: pd.DataFrame, references: tuple[str, ...] = REFERENCE_METHODS,
                       keys: tuple[str, ...] = PAIRED_KEYS) -> pd.DataFrame:
    """Per scene, reference and other method: for each key the mean over shared seeds of (method - reference), its
    95 % t-interval half-width and the number of pairs."""
    complete = per_run[per_run["status"] == "complete"] if "status" in per_run else per_run.iloc[0:0]
    rows = []
    for scene in dict.fromkeys(complete["scene"]) if len(complete) else []:
        in_scene = complete[complete["scene"] == scene]
        methods = list(dict.fromkeys(in_scene["method"]))
        for reference in references:
            if reference not in methods:
                continue
            base = in_scene[in_scene["method"] == reference].set_index("seed")
            for method in methods:
                if method == reference:
                    continue
                other = in_scene[in_scene["method"] == method].set_index("seed")
                seeds = sorted(set(base.index) & set(other.index))
                row: dict[str, Any] = {"scene": scene, "reference": reference, "method": method, "n_pairs": len(seeds)}
                for key in keys:
                    if key in other and key in base and seeds:
                        diff = other.loc[seeds, key].astype(float) - base.loc[seeds, key].astype(float)
                        mean, half, _ = t_interval(diff)
                    else:
                        mean, half = math.nan, math.nan
                    row[f"{key}_diff"], row[f"{key}_ci95"] = mean, half
                rows.append(row)
    return pd.DataFrame(rows)


def not_applicable_reason(key: str, per_run: pd.DataFrame) -> str | None:
    """Why a metric is missing from a sweep's complete runs (config facts), or None when it was measured everywhere."""
    complete = per_run[per_run["status"] == "complete"] if "status" in per_run else per_run.iloc[0:0]
    if complete.empty:
        return None
    missing = complete[complete[key].isna()] if key in complete else complete
    if missing.empty:
        return None
    if key == "psnr_db" and not missing["gaussians"].any():
        return "3DGS is off in these runs (gaussians.enabled=false): no map to render test views from"
    if key in ("T_task_s", "T_colla_s", "T_sr_s", "path_length_m", "T_GP_s") and (missing["capture_source"] != "planner").all():
        return "no planner in the loop (capture.source is not 'planner'): no planning times or driven paths"
    if key.endswith("_observable") or "_observable_" in key:
        return "not in these runs' final metrics (runs made before the observable ground truth existed)"
    return "not in these runs' final metrics (see their final/metrics.parquet)"


# -- writing the report -----------------------------------------------------------------------------


def _format_value(mean: float, spread: float, decimals: int) -> str:
    if mean is None or (isinstance(mean, float) and math.isnan(mean)):
        return "n/a"
    text = f"{mean:.{decimals}f}"
    if spread is not None and not (isinstance(spread, float) and math.isnan(spread)):
        text += f" ± {spread:.{decimals}f}"
    return text


def _markdown_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(" --- " for _ in header) + "|"]
    lines += ["| " + " | ".join(cell.replace("|", "\\|") for cell in row) + " |" for row in rows]
    return "\n".join(lines)


def _best(values: list[float], lower_is_better: bool) -> float | None:
    finite = [v for v in values if v is not None and not math.isnan(v)]
    if len(finite) < 2:
        return None
    return min(finite) if lower_is_better else max(finite)


def _metric_table(summary: pd.DataFrame, columns: list[MetricColumn], bold_parts: tuple[str, ...],
                  method_label) -> str:
    best = {c.key: _best(list(summary[f"{c.key}_mean"]), c.lower_is_better) for c in columns}
    header = ["Method", "What it is", "seeds"] + [f"{c.header} ({c.unit})" if c.unit else c.header for c in columns]
    rows = []
    for _, row in summary.iterrows():
        cells = [method_label(row["method"]), row["description"] or "-", str(row["n_seeds"])]
        for c in columns:
            cell = _format_value(row[f"{c.key}_mean"], row[f"{c.key}_ci95"], c.decimals)
            if c.part in bold_parts and best[c.key] is not None and row[f"{c.key}_mean"] == best[c.key]:
                cell = f"**{cell}**"
            cells.append(cell)
        rows.append(cells)
    return _markdown_table(header, rows)


def _equal_view_table(summary: pd.DataFrame, equal_views: int | None, budget: str) -> str | None:
    """Recall and PSNR at the equal view count and at the budget, and the area under recall-vs-views. The curves'
    PSNR is the online map's (each iteration's, as the planner had it), not the final refined one's."""
    columns = [("recall_observable_at_eq", f"Recall@{equal_views}", 3), ("psnr_db_at_eq", f"online PSNR@{equal_views} (dB)", 2),
               ("recall_observable_at_budget", f"Recall@{budget}", 3), ("psnr_db_at_budget", f"online PSNR@{budget} (dB)", 2),
               ("recall_observable_auc", "Recall AUC", 3)]
    if str(equal_views) == str(budget):  # every run took the whole budget: one count to show
        columns = [c for c in columns if not c[0].endswith("_at_budget")]
    columns = [c for c in columns if f"{c[0]}_mean" in summary]
    if not columns or summary.empty or equal_views is None:
        return None
    rows = [[row["method"], str(row["n_seeds"])] + [_format_value(row[f"{k}_mean"], row[f"{k}_ci95"], d)
                                                    for k, _, d in columns] for _, row in summary.iterrows()]
    return _markdown_table(["Method", "seeds"] + [h for _, h, _ in columns], rows)


def _ceiling_table(summary: pd.DataFrame) -> str | None:
    columns = [("recall_observable_ceiling", "ceiling recall", 3), ("recall_observable_of_ceiling", "recall / ceiling", 3),
               ("psnr_db_ceiling", "ceiling PSNR (dB)", 2), ("psnr_db_of_ceiling", "PSNR / ceiling", 3)]
    columns = [c for c in columns if f"{c[0]}_mean" in summary and summary[f"{c[0]}_mean"].notna().any()]
    if not columns or summary.empty:
        return None
    # over the seeds whose layout has a stored capture, which may be fewer than the method's runs
    rows = [[row["method"], f"{row['ceiling_seeds']} of {row['n_seeds']}",
             f"{row['psnr_ceiling_seeds']} of {row['n_seeds']}"] +
            [_format_value(row[f"{k}_mean"], row[f"{k}_ci95"], d) for k, _, d in columns]
            for _, row in summary.iterrows()]
    return _markdown_table(["Method", "seeds with a recall ceiling", "with a PSNR ceiling"] + [h for _, h, _ in columns],
                           rows)


def _comparison_label(method: str) -> str:
    return {"V6": "Ours (V6)", "V6-EXPLORE-FIRST": "Ours, exploration first (V6-EXPLORE-FIRST)"}.get(method, method)


def _paired_table(paired: pd.DataFrame, scene: str, reference: str) -> str | None:
    part = paired[(paired["scene"] == scene) & (paired["reference"] == reference)] if len(paired) else paired
    if part.empty:
        return None
    headers = {"psnr_db": ("ΔPSNR (dB)", 2), "recall_observable": ("ΔRecall", 3), "accuracy_observable_cm": ("ΔAcc (cm)", 2),
               "completion_observable_cm": ("ΔComp (cm)", 2), "recall_observable_auc": ("ΔRecall AUC", 3)}
    keys = [k for k in PAIRED_KEYS if f"{k}_diff" in part]
    rows = [[row["method"], str(row["n_pairs"])] + [_format_value(row[f"{k}_diff"], row[f"{k}_ci95"], headers[k][1])
                                                    for k in keys] for _, row in part.iterrows()]
    return _markdown_table([f"Method - {reference}", "pairs"] + [headers[k][0] for k in keys], rows)


def _provenance() -> dict[str, Any]:
    """Commit (and whether scanfleet/ has uncommitted changes), versions and machine of this report."""
    from scanfleet import __version__

    repo = Path(__file__).resolve().parents[2]
    facts: dict[str, Any] = {"scanfleet": __version__, "python": platform.python_version(),
                             "machine": f"{platform.system()} {platform.machine()}, {os.cpu_count()} CPU cores"}
    try:
        pages = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        facts["machine"] += f", {pages / 2 ** 30:.0f} GiB memory"
    except (ValueError, OSError, AttributeError):
        pass
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=repo, capture_output=True, text=True,
                                timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "scanfleet"], cwd=repo, capture_output=True,
                               text=True, timeout=10, check=True).stdout.strip()
        facts["commit"] = commit + (" (with uncommitted changes under scanfleet/)" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        facts["commit"] = "unknown (not a git checkout)"
    return facts


def summary_markdown(name: str, sweep: dict[str, Any], summary: pd.DataFrame, per_run: pd.DataFrame,
                     failures: dict[str, str], plots: list[str], provenance: dict[str, Any],
                     paired: pd.DataFrame | None = None, equal_views: dict[str, int] | None = None) -> str:
    """summary.md: what was run, Table I (ablation) and Table II (comparison) per scene, equal-view comparison,
    paired differences against V1, V6 and V6-EXPLORE-FIRST, notes, plots."""
    scenes = list(dict.fromkeys(per_run["scene"])) if len(per_run) else []
    complete = int((per_run["status"] == "complete").sum()) if len(per_run) else 0
    overrides = ", ".join(f"`{k}={v}`" for k, v in sweep.get("overrides", {}).items()) or "none"
    paired = paired if paired is not None else pd.DataFrame()
    equal_views = equal_views or {}
    lines = [f"# Bench `{name}`", "",
             f"{len(scenes)} scenes x {summary['method'].nunique() if len(summary) else 0} methods x "
             f"{len(sweep.get('seeds', []))} seeds: {complete} of {len(per_run)} runs complete. "
             f"Run preset `{sweep.get('preset')}`, extra overrides {overrides}; runs on "
             + (f"the Dask cluster at `{sweep['dask_address']}`" if sweep.get("dask_address")
                else f"a local Dask cluster of {sweep.get('n_workers')} workers") + ".", "",
             f"Commit {provenance.get('commit')}, scanfleet {provenance.get('scanfleet')}, Python "
             f"{provenance.get('python')}, {provenance.get('machine')}; started {sweep.get('started_at')}, "
             f"written {_dt.datetime.now(_dt.timezone.utc).isoformat(timespec='seconds')}.", "",
             "Values are the mean over seeds ± the half-width of its 95 % t-interval (only the mean with one seed). "
             "Quality: PSNR of the 3DGS map on the scene's held-out views (whole images); accuracy and completion (cm, "
             "exact point-to-triangle distances) and recall (share within 5 cm) of the TSDF mesh against the "
             "**observable ground truth** (the faces a robot's camera can see from the reachable floor; full-mesh "
             "values are in summary.csv). Efficiency: T_task and T_colla are per-iteration means of the task generation "
             "and multi-robot collaboration times (s), T_GP the total planning time over the run (T_task + T_colla + "
             "T_sr, s), P.L. the path length of all robots (m). Bold: the best mean of a quality column in the scene.",
             ""]
    quality_efficiency = list(METRIC_COLUMNS)
    comparison = [c for c in METRIC_COLUMNS if c.key in COMPARISON_KEYS]
    lines += ["## Table I: ablation (quality and efficiency side by side)", ""]
    from scanfleet.variants import BASELINES

    for scene in scenes:
        scene_rows = summary[summary["scene"] == scene] if len(summary) else summary
        part = scene_rows[~scene_rows["method"].isin(BASELINES)] if len(scene_rows) else scene_rows  # the ablation: V1-V6
        facts = per_run[per_run["scene"] == scene].iloc[0]
        lines += [f"### {scene} ({facts['view_budget']} views, {facts['robots']} robots)", ""]
        lines += [_metric_table(part, quality_efficiency, ("quality",), lambda m: m) if len(part) else
                  "No complete run of this scene." if not len(scene_rows) else "Only baselines ran on this scene (Table II).",
                  ""]
    lines += ["## Table II: comparison with existing planners", ""]
    present = [m for m in COMPARISON_METHODS if len(summary) and (summary["method"] == m).any()]
    missing = [m for m in COMPARISON_METHODS if m not in present and m not in OPTIONAL_COMPARISON_METHODS]
    if present:
        for scene in scenes:
            part = summary[(summary["scene"] == scene) & summary["method"].isin(present)]
            if len(part):
                lines += [f"### {scene}", "", _metric_table(part, comparison, ("quality", "efficiency"),
                                                            _comparison_label), ""]
    if missing:
        lines += [f"No row for {', '.join(missing)}: not in this sweep.", ""]
    equal_parts = []
    for scene in scenes:
        scene_rows = summary[summary["scene"] == scene] if len(summary) else summary
        budget = str(per_run[per_run["scene"] == scene].iloc[0]["view_budget"])
        table = _equal_view_table(scene_rows, equal_views.get(scene), budget)
        if table:
            equal_parts += [f"### {scene} (equal count: {equal_views.get(scene)} views, the fewest any run took)", "",
                            table, ""]
    if equal_parts:
        lines += ["## Quality at equal view counts", "",
                  "From each run's quality curve (its metrics after every sixth of the budget, rebuilt from the stored "
                  "iterations): observable recall and PSNR at the fewest views any run of the scene took and at the "
                  "budget (a run that stopped early keeps its last value), and the area under recall against views "
                  "over the budget, divided by it (1.0: full recall from the first view).", ""] + equal_parts
    ceiling_parts = []
    for scene in scenes:
        scene_rows = summary[summary["scene"] == scene] if len(summary) else summary
        table = _ceiling_table(scene_rows)
        if table:
            ceiling_parts += [f"### {scene}", "", table, ""]
    if ceiling_parts:
        lines += ["## Against the oracle ceiling", "",
                  "The ceiling is what exhaustive captures with the same sensor and map settings reach on the same "
                  "layout, from stations on the reachable floor (`metrics.oracle_station_spacing` apart, 1 m by "
                  "default; `scanfleet.flows.oracle`): recall's from 8 yaws at the robot's lowest, middle and highest "
                  "pitch, PSNR's from 8 yaws at the middle of the held-out views' pitch range, its 3DGS map trained "
                  "no less than any run's (the three-pitch capture is no PSNR ceiling: on apartment seed 1 it scored "
                  "below most methods' 600 views, bench/RESULTS.md). Each value is a method's over the ceiling of its "
                  "seed's layout, then averaged.",
                  ""] + ceiling_parts
    paired_parts = []
    for scene in scenes:
        for reference in REFERENCE_METHODS:
            table = _paired_table(paired, scene, reference)
            if table:
                paired_parts += [f"### {scene}: against {reference}", "", table, ""]
    if paired_parts:
        lines += ["## Paired differences", "",
                  "Mean over seeds of (method - reference) on the same seed (the same procedural layout) ± the half-width "
                  "of its 95 % t-interval: an interval that excludes 0 is a difference the seeds support.", ""]
        lines += paired_parts
    notes = []
    for column in METRIC_COLUMNS:
        reason = not_applicable_reason(column.key, per_run)
        if reason:
            notes.append(f"- {column.header} is n/a: {reason}.")
    unfinished = per_run[per_run["status"] != "complete"] if len(per_run) else per_run
    for _, row in unfinished.iterrows():
        why = failures.get(row["run_id"], f"status {row['status']}")
        notes.append(f"- run `{row['run_id']}` ({row['scene']}, {row['method']}, seed {row['seed']}) is left out: {why}.")
    if notes:
        lines += ["## Notes", ""] + notes + [""]
    if plots:
        lines += ["## Plots", ""] + [f"![{Path(p).stem}]({Path(p).name})" for p in plots] + [""]
    lines += ["## Runs", "", _markdown_table(["scene", "method", "seed", "run id", "status"],
                                             [[str(r["scene"]), str(r["method"]), str(r["seed"]), f"`{r['run_id']}`",
                                               str(r["status"])] for _, r in per_run.iterrows()]), ""]
    return "\n".join(lines)


def write_bench_report(out_dir: str | Path, name: str, runs: list, outcomes: dict[str, dict[str, Any]],
                       failures: dict[str, str], sweep: dict[str, Any], results_dir: str | Path | None = None
                       ) -> dict[str, Any]:
    """Write runs.csv, summary.csv, paired.csv, summary.md, the plots and bench.json under <out>/bench_<name>/; the
    report dict."""
    bench_dir = Path(out_dir) / f"bench_{name}"
    bench_dir.mkdir(parents=True, exist_ok=True)
    per_run, curves = collect_runs(out_dir, runs, results_dir)
    equal_views = add_equal_view_columns(per_run, curves)
    add_ceiling_columns(per_run, runs, results_dir)
    summary = aggregate(per_run)
    paired = paired_differences(per_run)
    atomic_write_bytes(bench_dir / "runs.csv", per_run.to_csv(index=False, na_rep="n/a").encode())
    atomic_write_bytes(bench_dir / "summary.csv", summary.to_csv(index=False, na_rep="n/a").encode())
    atomic_write_bytes(bench_dir / "paired.csv", paired.to_csv(index=False, na_rep="n/a").encode())
    curve_rows = [curve.assign(run_id=run_id) for run_id, curve in curves.items()]
    if curve_rows:
        pd.concat(curve_rows, ignore_index=True).to_parquet(bench_dir / "quality_vs_views.parquet", index=False)
    plots = write_plots(out_dir, bench_dir, per_run, curves)
    provenance = _provenance()
    markdown = summary_markdown(name, sweep, summary, per_run, failures, [str(p) for p in plots], provenance, paired,
                                equal_views)
    atomic_write_bytes(bench_dir / "summary.md", markdown.encode())
    report = {"name": name, "bench_dir": str(bench_dir), "summary_csv": str(bench_dir / "summary.csv"),
              "summary_md": str(bench_dir / "summary.md"), "runs_csv": str(bench_dir / "runs.csv"),
              "paired_csv": str(bench_dir / "paired.csv"), "results_dir": str(results_dir) if results_dir else None,
              "plots": [str(p) for p in plots], "sweep": sweep, "provenance": provenance,
              "runs": [{"scene": r.scene, "variant": r.variant, "seed": r.seed, "run_id": r.run_id,
                        **outcomes.get(r.run_id, {"action": "failed" if r.run_id in failures else "not run"}),
                        "status": run_status(out_dir, r.run_id) or ("kept result" if read_cell(results_dir, r)
                                                                     else "not started")} for r in runs],
              "failed": dict(failures)}
    atomic_write_json(bench_dir / "bench.json", report)
    log.info("bench %s: tables and plots in %s", name, bench_dir)
    return report


# -- plots ------------------------------------------------------------------------------------------


def _method_colours(methods: list[str]) -> dict[str, Any]:
    import matplotlib

    # tab10 repeats after ten methods (the default sweep has twelve: V1 and ACAMS were both blue); tab20 does not
    cmap = matplotlib.colormaps["tab10" if len(methods) <= 10 else "tab20"]
    return {m: cmap(i % cmap.N) for i, m in enumerate(methods)}


LINE_STYLES = ("-", "--", "-.", ":")
"""Cycled per method, so that methods with identical curves (say V5 and V6 on one scene) stay visible."""


def write_plots(out_dir: str | Path, bench_dir: Path, per_run: pd.DataFrame,
                curves: dict[str, pd.DataFrame] | None = None) -> list[Path]:
    """Coverage and quality (observable recall, PSNR) against views per method, PSNR against budget (several budgets
    only), trajectories per scene."""
    import matplotlib

    matplotlib.use("Agg")
    complete = per_run[per_run["status"] == "complete"] if len(per_run) else per_run
    if complete.empty:
        return []
    paths = [plot_coverage_vs_views(out_dir, bench_dir / "coverage_vs_views.png", complete)]
    if curves:
        paths.append(plot_quality_vs_views(bench_dir / "quality_vs_views.png", complete, curves))
    budgets = complete.groupby("scene")["view_budget"].nunique()
    if (budgets > 1).any():
        paths.append(plot_psnr_vs_budget(bench_dir / "psnr_vs_budget.png", complete))
    for scene in dict.fromkeys(complete["scene"]):
        path = plot_trajectories(out_dir, bench_dir / f"trajectories_{scene}.png", complete[complete["scene"] == scene])
        if path is not None:
            paths.append(path)
    return [p for p in paths if p is not None]


def plot_coverage_vs_views(out_dir: str | Path, path: Path, complete: pd.DataFrame) -> Path | None:
    """One panel per scene: each run's coverage of the reachable free space after each iteration against views taken."""
    import matplotlib.pyplot as plt

    from scanfleet.inspect import Run

    scenes = list(dict.fromkeys(complete["scene"]))
    methods = list(dict.fromkeys(complete["method"]))
    colours = _method_colours(methods)
    styles = {m: LINE_STYLES[i % len(LINE_STYLES)] for i, m in enumerate(methods)}
    fig, axes = plt.subplots(1, len(scenes), figsize=(4.8 * len(scenes), 3.8), squeeze=False)
    drawn = False
    for ax, scene in zip(axes[0], scenes):
        labelled = set()
        for _, row in complete[complete["scene"] == scene].iterrows():
            if not RunStore(out_dir, row["run_id"]).exists():
                continue  # a results cell kept from another machine: no stored run to draw from
            run = Run(out_dir, row["run_id"])
            if "coverage" not in run.final_tables():
                continue
            curve = run.final_table("coverage").to_pandas()
            label = row["method"] if row["method"] not in labelled else None
            labelled.add(row["method"])
            ax.plot(curve["views"], curve["coverage"], marker="o", markersize=3, color=colours[row["method"]], label=label,
                    linestyle=styles[row["method"]], alpha=0.9 if complete["seed"].nunique() == 1 else 0.6)
            drawn = True
        ax.set_title(scene)
        ax.set_xlabel("views taken (all robots)")
        ax.set_ylabel("coverage of reachable free space")
        ax.set_ylim(0, 1.02)
        ax.grid(alpha=0.3)
        if labelled:
            ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    if drawn:
        fig.savefig(path, dpi=110)
    plt.close(fig)
    return path if drawn else None


def plot_quality_vs_views(path: Path, complete: pd.DataFrame, curves: dict[str, pd.DataFrame]) -> Path | None:
    """Two rows of panels, one column per scene: observable recall and PSNR against views, per method the mean over
    seeds (a run that stopped keeps its last value) with the band of its 95 % t-interval, from the first view count
    where every run of the method has a point."""
    import matplotlib.pyplot as plt

    from scanfleet.flows.curves import value_at_views

    scenes = list(dict.fromkeys(complete["scene"]))
    methods = list(dict.fromkeys(complete["method"]))
    colours = _method_colours(methods)
    styles = {m: LINE_STYLES[i % len(LINE_STYLES)] for i, m in enumerate(methods)}
    metrics = [("recall_observable", "recall (observable GT)"), ("psnr_db", "PSNR (dB, held-out views, online map)")]
    fig, axes = plt.subplots(2, len(scenes), figsize=(4.8 * len(scenes), 7.2), squeeze=False)
    drawn = False
    for column, scene in enumerate(scenes):
        part = complete[complete["scene"] == scene]
        for row_index, (metric, label) in enumerate(metrics):
            ax = axes[row_index][column]
            for method, group in part.groupby("method", sort=False):
                runs = [curves[r] for r in group["run_id"] if r in curves and np.isfinite(curves[r][metric]).any()]
                if not runs:
                    continue
                grid = np.unique(np.concatenate([np.asarray(c["views"], float) for c in runs]))
                # from the view count where every run has a point: before it the few runs that have one make a
                # t-interval of two or three values (t = 12.7 for two), a band that says nothing
                first = max(float(np.asarray(c["views"], float)[np.isfinite(np.asarray(c[metric], float))].min()) for c in runs)
                grid = grid[grid >= first]
                values = np.array([[value_at_views(c, v, metric) for v in grid] for c in runs])
                stats = [t_interval(values[:, j]) for j in range(len(grid))]
                mean = np.array([m for m, _, _ in stats])
                half = np.array([h if np.isfinite(h) else 0.0 for _, h, _ in stats])
                ax.plot(grid, mean, marker="o", markersize=3, color=colours[method], linestyle=styles[method],
                        label=f"{method} ({len(runs)})")
                ax.fill_between(grid, mean - half, mean + half, color=colours[method], alpha=0.15)
                drawn = True
            ax.set_title(f"{scene}: {label}", fontsize=10)
            ax.set_xlabel("views taken (all robots)")
            ax.grid(alpha=0.3)
            if ax.lines:
                ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    if drawn:
        fig.savefig(path, dpi=110)
    plt.close(fig)
    return path if drawn else None


def plot_psnr_vs_budget(path: Path, complete: pd.DataFrame) -> Path | None:
    """One panel per scene: final PSNR (mean ± std over seeds) against the view budget, per method."""
    import matplotlib.pyplot as plt

    scenes = list(dict.fromkeys(complete["scene"]))
    colours = _method_colours(list(dict.fromkeys(complete["method"])))
    fig, axes = plt.subplots(1, len(scenes), figsize=(4.8 * len(scenes), 3.8), squeeze=False)
    for ax, scene in zip(axes[0], scenes):
        part = complete[complete["scene"] == scene]
        if "psnr_db" not in part:
            continue
        for method, group in part.groupby("method", sort=False):
            stats = group.groupby("view_budget")["psnr_db"].agg(["mean", "std"]).reset_index()
            ax.errorbar(stats["view_budget"], stats["mean"], yerr=stats["std"].fillna(0.0), marker="o", capsize=3,
                        color=colours[method], label=method)
        ax.set_title(scene)
        ax.set_xlabel("view budget")
        ax.set_ylabel("PSNR (dB) at the end of the run")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_trajectories(out_dir: str | Path, path: Path, scene_runs: pd.DataFrame) -> Path | None:
    """A row of each method's top-down run picture (final/topdown.png of its first seed) on one scene."""
    import matplotlib.pyplot as plt

    pictures = []
    for method, group in scene_runs.groupby("method", sort=False):
        row = group.sort_values("seed").iloc[0]
        picture = Path(out_dir) / row["run_id"] / "final" / "topdown.png"
        if picture.is_file():
            pictures.append((method, row, picture))
    if not pictures:
        return None
    fig, axes = plt.subplots(1, len(pictures), figsize=(5.0 * len(pictures), 4.2), squeeze=False)
    for ax, (method, row, picture) in zip(axes[0], pictures):
        ax.imshow(plt.imread(picture))
        ax.set_axis_off()
        length = row.get("path_length_m", math.nan)
        coverage = row.get("coverage", math.nan)
        ax.set_title(f"{method} (seed {row['seed']}): P.L. {length:.0f} m, coverage {coverage:.2f}", fontsize=10)
    fig.suptitle(f"{scene_runs['scene'].iloc[0]}: trajectories per method", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
