"""The `bench` Prefect flow: scenes x variants x seeds as runs on a Dask cluster, then the paper's tables and plots.

Each (scene, variant, seed) is one Prefect task calling `run_reconstruction` on a worker of a
`prefect_dask.DaskTaskRunner`: a local cluster of `n_workers` processes with one thread each by
default, or an existing cluster by address. The run store is the cache: the same config gives the
same run id, a run whose manifest says 'complete' is not run again, and an unfinished one (a sweep
killed halfway) is resumed with `resume=True`, reusing every stage it had finished.

After the runs, `<out>/bench_<name>/` gets:

- `runs.csv`: one row per run (metrics, per-iteration mean T_task/T_colla/T_sr, status);
- `summary.csv`: per scene and method, mean and standard deviation over seeds of every metric;
- `summary.md`: the paper's two tables for our scenes (Table I, the ablation with quality and
  efficiency side by side, V1-V6; Table II, the comparison with the re-implemented baselines ACAMS and
  MS3DSR and V6, rows for the methods in the sweep), with what made them;
- `coverage_vs_views.png` (coverage of the reachable free space against views taken, per method),
  `psnr_vs_budget.png` (only when a scene was run at several view budgets: PSNR is measured once,
  at the end of a run) and `trajectories_<scene>.png` (each method's top-down run picture in a row);
- `bench.json`: the sweep and what happened to each run.

    from scanfleet.flows.bench import run_bench
    run_bench("smoke", "runs")          # presets: BENCH_PRESETS (smoke, default, paper)
"""

from __future__ import annotations

import scanfleet.flows  # noqa: F401  (Prefect defaults before prefect is imported)

import datetime as _dt
import hashlib
import json
import logging
import math
import os
import platform
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import pandas as pd
from prefect import flow, task
from prefect.cache_policies import NO_CACHE

from scanfleet.config import config_from_dict
from scanfleet.configure import build_config
from scanfleet.errors import ConfigError, ScanfleetError
from scanfleet.run.pipeline import default_run_id, run_reconstruction
from scanfleet.store import RunStore, atomic_write_bytes, atomic_write_json

log = logging.getLogger(__name__)

# -- variants ---------------------------------------------------------------------------------------

COMPARISON_METHODS: tuple[str, ...] = ("ACAMS", "MS3DSR", "V6")
"""Rows of Table II (the comparison with existing planners), the paper's order; V6 is 'ours'. ACAMS and MS3DSR are
our re-implementations of the two baselines (`scanfleet.stages.acams`, `scanfleet.stages.ms3dsr`)."""


def available_variants() -> list[str]:
    """Names of the variants a sweep can run: every one of scanfleet.variants (V1-V6, ACAMS, MS3DSR)."""
    from scanfleet.variants import VARIANTS

    return list(VARIANTS)


def _canonical_variant(name: str) -> str:
    return str(name).strip().upper()


def variant_overrides(name: str) -> dict[str, Any]:
    """The config overrides that make a run the named variant (the `variant` field, on which the loop dispatches,
    and the variant's own settings, `scanfleet.config.variant_overrides`); ConfigError naming the available ones."""
    from scanfleet.variants import variant_overrides as config_variant_overrides

    key = _canonical_variant(name)
    available = available_variants()
    if key not in available:
        raise ConfigError(f"unknown variant {name!r}; available variants: {', '.join(available)}")
    return {"variant": key, **config_variant_overrides(key)}


def variant_description(name: str) -> str:
    """One line saying what a variant is, for the tables."""
    from scanfleet.variants import VARIANTS

    variant = VARIANTS.get(name)
    return str(variant.description) if variant is not None else ""


# -- presets ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BenchPreset:
    """One named sweep: scenes x variants (None = every available one) x seeds at a run preset."""

    description: str
    scenes: tuple[str, ...]
    variants: tuple[str, ...] | None
    seeds: tuple[int, ...]
    preset: str
    n_workers: int = 2
    overrides: dict[str, Any] = field(default_factory=dict)
    scene_overrides: dict[str, dict[str, Any]] = field(default_factory=dict)


BENCH_PRESETS: dict[str, BenchPreset] = {
    "smoke": BenchPreset(
        "CI: two tiny scenes, V1 and V2, one seed, smoke runs (48 views, 2 robots), two local Dask workers; about 1 min",
        scenes=("studio", "tiny"), variants=("V1", "V2"), seeds=(0,), preset="smoke"),
    "default": BenchPreset(
        "three scenes (studio, apartment, house), every available variant, one seed, default runs (600 views, 4 robots)",
        scenes=("studio", "apartment", "house"), variants=None, seeds=(0,), preset="default"),
    "paper": BenchPreset(
        "the paper's budgets (600, 600, 500 views for its 187, 120 and 80 m^2 scenes: our house, apartment, studio), "
        "four robots, three seeds, paper runs (320 x 192 images, 2 cm TSDF)",
        scenes=("house", "apartment", "studio"), variants=None, seeds=(0, 1, 2), preset="paper",
        overrides={"robots": 4},
        scene_overrides={"house": {"capture.view_budget": 600}, "apartment": {"capture.view_budget": 600},
                         "studio": {"capture.view_budget": 500}}),
}


# -- the sweep --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SweepRun:
    """One run of a sweep: where it sits in the sweep, its config (to_dict form) and its run id."""

    scene: str
    variant: str
    seed: int
    config: dict[str, Any]
    run_id: str


def sweep_runs(scenes: Iterable[str], variants: Iterable[str], seeds: Iterable[int], preset: str,
               overrides: dict[str, Any] | None = None,
               scene_overrides: dict[str, dict[str, Any]] | None = None) -> list[SweepRun]:
    """Every (scene, variant, seed) of a sweep with its validated config; a ConfigError before anything runs."""
    scenes, variants, seeds = list(scenes), [_canonical_variant(v) for v in variants], [int(s) for s in seeds]
    if not scenes or not variants or not seeds:
        raise ConfigError(f"a sweep needs at least one scene, variant and seed (got {scenes}, {variants}, {seeds})")
    runs = []
    for scene in scenes:
        for variant in variants:
            for seed in seeds:
                config = build_config(preset, overrides={"scene": scene, "seed": seed, **variant_overrides(variant),
                                                         **(scene_overrides or {}).get(scene, {}), **(overrides or {})})
                runs.append(SweepRun(scene, variant, seed, config.to_dict(), default_run_id(config)))
    ids = [r.run_id for r in runs]
    duplicates = sorted({i for i in ids if ids.count(i) > 1})
    if duplicates:
        raise ConfigError(f"sweep entries with the same config (run ids {', '.join(duplicates)}): two variants with the "
                          f"same overrides, or a repeated scene or seed")
    return runs


def default_bench_name(preset: str, runs: list[SweepRun]) -> str:
    """A name for a sweep without one: the run preset and a digest of the sweep's run ids."""
    digest = hashlib.sha256("\n".join(r.run_id for r in runs).encode()).hexdigest()[:8]
    return f"{preset}-{digest}"


def run_status(out_dir: str | Path, run_id: str) -> str | None:
    """A run's manifest status ('complete', 'running', ...), or None when it was never started."""
    store = RunStore(out_dir, run_id)
    return store.read_manifest().get("status") if store.exists() else None


def _left_alone(run_id: str) -> dict[str, Any]:
    """The outcome of a run that was complete before the sweep started."""
    return {"run_id": run_id, "previous_status": "complete", "action": "complete already", "wall_s": 0.0,
            "stages_recomputed": 0, "stages_cached": 0}


def run_sweep_entry(config: dict[str, Any], out_dir: str, run_id: str, rerun_complete: bool = False) -> dict[str, Any]:
    """Run, resume or skip one run of a sweep (skip when its manifest says complete); what happened, as a dict."""
    status = run_status(out_dir, run_id)
    if status == "complete" and not rerun_complete:
        return _left_alone(run_id)
    outcome = {"run_id": run_id, "previous_status": status, "pid": os.getpid()}
    resume = status is not None and status != "complete"
    start = time.perf_counter()
    summary = run_reconstruction(config_from_dict(config), out_dir, run_id=run_id, resume=resume, progress=False)
    return {**outcome, "action": "resumed" if resume else ("rerun" if status == "complete" else "fresh"),
            "wall_s": time.perf_counter() - start, "stages_recomputed": summary.stages_recomputed,
            "stages_cached": summary.stages_cached}


@task(name="bench_run", task_run_name="{scene}-{variant}-s{seed}", cache_policy=NO_CACHE, persist_result=False,
      log_prints=False)
def bench_run(scene: str, variant: str, seed: int, config: dict, out_dir: str, run_id: str,
              rerun_complete: bool = False) -> dict:
    """One run of the sweep as a Prefect task (on a Dask worker)."""
    _quiet_dask_logs()
    return {"scene": scene, "variant": variant, "seed": seed,
            **run_sweep_entry(config, out_dir, run_id, rerun_complete)}


def _quiet_dask_logs() -> None:
    """Dask logs every worker start and stop at INFO; keep its warnings (memory, killed workers) only."""
    logger = logging.getLogger("distributed")
    if logger.getEffectiveLevel() < logging.WARNING:
        logger.setLevel(logging.WARNING)


def _prefect_api_url() -> str | None:
    """The API the current flow talks to (its temporary local server unless PREFECT_API_URL is set)."""
    from prefect.context import FlowRunContext
    from prefect.settings import PREFECT_API_URL

    if PREFECT_API_URL.value():
        return str(PREFECT_API_URL.value())
    context = FlowRunContext.get()
    client = getattr(context, "client", None) if context is not None else None
    return str(client.api_url) if client is not None else None


def dask_task_runner(dask_address: str | None = None, n_workers: int = 2, prefect_api_url: str | None = None):
    """A DaskTaskRunner on an existing scheduler (address) or on a local cluster of n_workers processes, 1 thread each.

    Local workers get PREFECT_API_URL, so their task runs report to this flow's API instead of each
    starting a temporary server of its own (about 15 s each); Dask's dashboard is off. Workers of an
    existing cluster keep their own environment: start them with PREFECT_API_URL set to a Prefect
    server they can reach.
    """
    try:
        from prefect_dask import DaskTaskRunner
    except ImportError as exc:
        raise ScanfleetError("the bench needs prefect-dask: pip install -e '.[dask]'") from exc
    _quiet_dask_logs()  # after importing distributed, which sets its loggers to INFO
    if dask_address:
        return DaskTaskRunner(address=dask_address)
    if n_workers < 1:
        raise ConfigError(f"n_workers must be at least 1, not {n_workers}")
    env = {"DASK_LOGGING__DISTRIBUTED": "warning"}
    if prefect_api_url:
        env["PREFECT_API_URL"] = prefect_api_url
    return DaskTaskRunner(cluster_kwargs={"n_workers": int(n_workers), "threads_per_worker": 1, "processes": True,
                                          "dashboard_address": None, "env": env})


class BenchRunsFailed(ScanfleetError):
    """Some runs of a sweep failed; the tables of the others are written (`.report`), rerunning resumes the rest."""

    def __init__(self, message: str, report: dict[str, Any]):
        super().__init__(message)
        self.report = report


@flow(name="bench", log_prints=False, validate_parameters=False)
def bench_flow(scenes: list[str], variants: list[str], seeds: list[int], preset: str = "smoke", out_dir: str = "runs",
               dask_address: str | None = None, n_workers: int = 2, overrides: dict | None = None,
               scene_overrides: dict | None = None, name: str | None = None, rerun_complete: bool = False) -> dict:
    """Run a sweep on Dask (runs already complete are skipped, unfinished ones resumed), then write tables and plots."""
    started = _dt.datetime.now(_dt.timezone.utc)
    runs = sweep_runs(scenes, variants, seeds, preset, overrides, scene_overrides)
    name = name or default_bench_name(preset, runs)
    out = str(out_dir)
    Path(out).mkdir(parents=True, exist_ok=True)
    outcomes: dict[str, dict[str, Any]] = {}
    pending = []
    for run in runs:
        if run_status(out, run.run_id) == "complete" and not rerun_complete:
            outcomes[run.run_id] = _left_alone(run.run_id)
        else:
            pending.append(run)
    log.info("bench %s: %d runs, %d complete already, %d to run", name, len(runs), len(runs) - len(pending), len(pending))
    failures: dict[str, str] = {}
    if pending:
        from prefect.futures import as_completed

        runner = dask_task_runner(dask_address, n_workers, _prefect_api_url())
        with runner:
            futures = {runner.submit(bench_run, {"scene": r.scene, "variant": r.variant, "seed": r.seed, "config": r.config,
                                                 "out_dir": out, "run_id": r.run_id, "rerun_complete": rerun_complete}): r
                       for r in pending}
            for future in as_completed(list(futures)):
                run = futures[future]
                try:
                    outcome = future.result()
                except Exception as exc:  # noqa: BLE001 - one failed run must not lose the others
                    failures[run.run_id] = f"{type(exc).__name__}: {exc}"
                    log.error("bench %s: run %s failed: %s", name, run.run_id, failures[run.run_id])
                    continue
                outcomes[run.run_id] = outcome
                log.info("bench %s: run %s %s in %.0f s (%d stages computed, %d reused)", name, run.run_id,
                         outcome["action"], outcome["wall_s"], outcome["stages_recomputed"], outcome["stages_cached"])
    sweep = {"name": name, "scenes": list(scenes), "variants": [_canonical_variant(v) for v in variants],
             "seeds": [int(s) for s in seeds], "preset": preset, "overrides": dict(overrides or {}),
             "scene_overrides": dict(scene_overrides or {}), "dask_address": dask_address,
             "n_workers": None if dask_address else int(n_workers), "started_at": started.isoformat()}
    report = write_bench_report(out, name, runs, outcomes, failures, sweep)
    if failures:
        raise BenchRunsFailed(f"bench {name}: {len(failures)} of {len(runs)} runs failed ({', '.join(failures)}); "
                              f"the tables in {report['bench_dir']} cover the others; run the sweep again to resume", report)
    return report


def run_bench(preset: str = "smoke", out_dir: str | Path = "runs", dask_address: str | None = None,
              n_workers: int | None = None, scenes: list[str] | None = None, variants: list[str] | None = None,
              seeds: list[int] | None = None, overrides: dict[str, Any] | None = None, name: str | None = None,
              rerun_complete: bool = False) -> dict:
    """Run a bench preset (BENCH_PRESETS), optionally narrowed or changed; the report dict of `bench_flow`."""
    if preset not in BENCH_PRESETS:
        raise ConfigError(f"unknown bench preset {preset!r}; choose one of {', '.join(BENCH_PRESETS)}")
    spec = BENCH_PRESETS[preset]
    chosen_scenes = list(scenes or spec.scenes)
    chosen_variants = list(variants or spec.variants or available_variants())
    chosen_seeds = [int(s) for s in (seeds if seeds is not None and len(seeds) else spec.seeds)]
    merged = {**spec.overrides, **(overrides or {})}
    sweep_runs(chosen_scenes, chosen_variants, chosen_seeds, spec.preset, merged, spec.scene_overrides)  # fail fast
    return bench_flow(chosen_scenes, chosen_variants, chosen_seeds, spec.preset, str(out_dir), dask_address,
                      n_workers or spec.n_workers, merged, spec.scene_overrides, name or preset, rerun_complete)


# -- reading the runs -------------------------------------------------------------------------------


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
    MetricColumn("accuracy_cm", "Acc↓", "cm", 2, True, "quality"),
    MetricColumn("completion_cm", "Comp↓", "cm", 2, True, "quality"),
    MetricColumn("recall", "Recall↑", "", 3, False, "quality"),
    MetricColumn("T_task_s", "T_task", "s", 4, True, "efficiency"),
    MetricColumn("T_colla_s", "T_colla", "s", 4, True, "efficiency"),
    MetricColumn("T_GP_s", "T_GP", "s", 2, True, "efficiency"),
    MetricColumn("path_length_m", "P.L.", "m", 1, True, "efficiency"),
)
EXTRA_METRICS: tuple[str, ...] = ("T_sr_s", "coverage", "views", "iterations")
"""Also aggregated into summary.csv (not in the paper's tables)."""
COMPARISON_KEYS = ("psnr_db", "accuracy_cm", "completion_cm", "recall", "T_GP_s", "path_length_m")
PER_ITERATION_TIMES = {"T_task_s": "T_task", "T_colla_s": "T_colla", "T_sr_s": "T_sr"}


def read_run_row(out_dir: str | Path, run: SweepRun) -> dict[str, Any]:
    """One run's row: identity, config facts, status, final metrics and per-iteration mean planning times."""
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
    row["finished_at"] = stored.manifest.get("finished_at")
    return row


def run_table(out_dir: str | Path, runs: list[SweepRun]) -> pd.DataFrame:
    """Every run of the sweep as a row (see read_run_row), in sweep order."""
    return pd.DataFrame([read_run_row(out_dir, run) for run in runs])


def aggregate(per_run: pd.DataFrame) -> pd.DataFrame:
    """Per scene and method over the complete runs: n_seeds, then mean and std (over seeds, ddof=1) of each metric."""
    keys = [c.key for c in METRIC_COLUMNS] + list(EXTRA_METRICS)
    complete = per_run[per_run["status"] == "complete"] if "status" in per_run else per_run.iloc[0:0]
    rows = []
    for (scene, method), group in complete.groupby(["scene", "method"], sort=False):
        row: dict[str, Any] = {"scene": scene, "method": method, "description": variant_description(method),
                               "n_seeds": len(group), "seeds": " ".join(str(s) for s in group["seed"]),
                               "view_budget": " ".join(str(b) for b in sorted(set(group["view_budget"]))),
                               "robots": " ".join(str(b) for b in sorted(set(group["robots"])))}
        for key in keys:
            values = group[key].dropna() if key in group else pd.Series(dtype=float)
            row[f"{key}_mean"] = float(values.mean()) if len(values) else math.nan
            row[f"{key}_std"] = float(values.std(ddof=1)) if len(values) > 1 else math.nan
        rows.append(row)
    columns = ["scene", "method", "description", "n_seeds", "seeds", "view_budget", "robots"] + \
        [f"{k}_{s}" for k in keys for s in ("mean", "std")]
    return pd.DataFrame(rows, columns=columns)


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
    return "not in these runs' final metrics (see their final/metrics.parquet)"


# -- writing the report -----------------------------------------------------------------------------


def _format_value(mean: float, std: float, decimals: int) -> str:
    if mean is None or (isinstance(mean, float) and math.isnan(mean)):
        return "n/a"
    text = f"{mean:.{decimals}f}"
    if std is not None and not (isinstance(std, float) and math.isnan(std)):
        text += f" ± {std:.{decimals}f}"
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
            cell = _format_value(row[f"{c.key}_mean"], row[f"{c.key}_std"], c.decimals)
            if c.part in bold_parts and best[c.key] is not None and row[f"{c.key}_mean"] == best[c.key]:
                cell = f"**{cell}**"
            cells.append(cell)
        rows.append(cells)
    return _markdown_table(header, rows)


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
                     failures: dict[str, str], plots: list[str], provenance: dict[str, Any]) -> str:
    """summary.md: what was run, Table I (ablation) and Table II (comparison) per scene, notes, plots."""
    scenes = list(dict.fromkeys(per_run["scene"])) if len(per_run) else []
    complete = int((per_run["status"] == "complete").sum()) if len(per_run) else 0
    overrides = ", ".join(f"`{k}={v}`" for k, v in sweep.get("overrides", {}).items()) or "none"
    lines = [f"# Bench `{name}`", "",
             f"{len(scenes)} scenes x {summary['method'].nunique() if len(summary) else 0} methods x "
             f"{len(sweep.get('seeds', []))} seeds: {complete} of {len(per_run)} runs complete. "
             f"Run preset `{sweep.get('preset')}`, extra overrides {overrides}; runs on "
             + (f"the Dask cluster at `{sweep['dask_address']}`" if sweep.get("dask_address")
                else f"a local Dask cluster of {sweep.get('n_workers')} workers") + ".", "",
             f"Commit {provenance.get('commit')}, scanfleet {provenance.get('scanfleet')}, Python "
             f"{provenance.get('python')}, {provenance.get('machine')}; started {sweep.get('started_at')}, "
             f"written {_dt.datetime.now(_dt.timezone.utc).isoformat(timespec='seconds')}.", "",
             "Values are the mean ± the standard deviation over seeds (only the mean with one seed: a spread needs two). "
             "Quality: PSNR of the 3DGS map on held-out views, accuracy and completion (cm) and recall of the TSDF mesh "
             "against the ground truth. Efficiency: T_task and T_colla are per-iteration means of the task generation and "
             "multi-robot collaboration times (s), T_GP the total planning time over the run (T_task + T_colla + T_sr, s), "
             "P.L. the path length of all robots (m). Bold: the best mean of a quality column in the scene.", ""]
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
    missing = [m for m in COMPARISON_METHODS if m not in present]
    if present:
        for scene in scenes:
            part = summary[(summary["scene"] == scene) & summary["method"].isin(present)]
            if len(part):
                lines += [f"### {scene}", "", _metric_table(part, comparison, ("quality", "efficiency"),
                                                            lambda m: "Ours (V6)" if m == "V6" else m), ""]
    if missing:
        lines += [f"No row for {', '.join(missing)}: not in this sweep.", ""]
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


def write_bench_report(out_dir: str | Path, name: str, runs: list[SweepRun], outcomes: dict[str, dict[str, Any]],
                       failures: dict[str, str], sweep: dict[str, Any]) -> dict[str, Any]:
    """Write runs.csv, summary.csv, summary.md, the plots and bench.json under <out>/bench_<name>/; the report dict."""
    bench_dir = Path(out_dir) / f"bench_{name}"
    bench_dir.mkdir(parents=True, exist_ok=True)
    per_run = run_table(out_dir, runs)
    summary = aggregate(per_run)
    atomic_write_bytes(bench_dir / "runs.csv", per_run.to_csv(index=False, na_rep="n/a").encode())
    atomic_write_bytes(bench_dir / "summary.csv", summary.to_csv(index=False, na_rep="n/a").encode())
    plots = write_plots(out_dir, bench_dir, per_run)
    provenance = _provenance()
    markdown = summary_markdown(name, sweep, summary, per_run, failures, [str(p) for p in plots], provenance)
    atomic_write_bytes(bench_dir / "summary.md", markdown.encode())
    report = {"name": name, "bench_dir": str(bench_dir), "summary_csv": str(bench_dir / "summary.csv"),
              "summary_md": str(bench_dir / "summary.md"), "runs_csv": str(bench_dir / "runs.csv"),
              "plots": [str(p) for p in plots], "sweep": sweep, "provenance": provenance,
              "runs": [{"scene": r.scene, "variant": r.variant, "seed": r.seed, "run_id": r.run_id,
                        **outcomes.get(r.run_id, {"action": "failed" if r.run_id in failures else "not run"}),
                        "status": run_status(out_dir, r.run_id) or "not started"} for r in runs],
              "failed": dict(failures)}
    atomic_write_json(bench_dir / "bench.json", report)
    log.info("bench %s: tables and plots in %s", name, bench_dir)
    return report


# -- plots ------------------------------------------------------------------------------------------


def _method_colours(methods: list[str]) -> dict[str, Any]:
    import matplotlib

    cmap = matplotlib.colormaps["tab10"]
    return {m: cmap(i % 10) for i, m in enumerate(methods)}


LINE_STYLES = ("-", "--", "-.", ":")
"""Cycled per method, so that methods with identical curves (say V5 and V6 on one scene) stay visible."""


def write_plots(out_dir: str | Path, bench_dir: Path, per_run: pd.DataFrame) -> list[Path]:
    """Coverage against views per method, PSNR against budget (several budgets only), trajectories per scene."""
    import matplotlib

    matplotlib.use("Agg")
    complete = per_run[per_run["status"] == "complete"] if len(per_run) else per_run
    if complete.empty:
        return []
    paths = [plot_coverage_vs_views(out_dir, bench_dir / "coverage_vs_views.png", complete)]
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
