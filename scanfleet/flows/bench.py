"""The `bench` Prefect flow: scenes x variants x seeds as runs on a Dask cluster, then the paper's tables and plots.

Each (scene, variant, seed) is one Prefect task calling `run_reconstruction` on a worker of a
`prefect_dask.DaskTaskRunner`: a local cluster of `n_workers` processes with one thread each by
default, or an existing cluster by address. The run store is the cache: the same config gives the
same run id, a run whose manifest says 'complete' is not run again, and an unfinished one (a sweep
killed halfway) is resumed with `resume=True`, reusing every stage it had finished.

With a results folder (`results_dir`; `scanfleet bench` keeps them in bench/results/), each finished run's
summary row and quality curve are kept there as a small CSV per (scene, method, seed) cell, and a sweep skips
the cells already there: commit them, and the sweep continues on any machine.

After the runs, `<out>/bench_<name>/` gets (`scanfleet.flows.bench_report` writes it):

- `runs.csv`: one row per run (metrics, per-iteration mean T_task/T_colla/T_sr, equal-view values, status);
- `summary.csv`: per scene and method, mean, standard deviation and 95 % t-interval over seeds of every metric;
- `paired.csv`: per scene, each method's paired difference against V1, V6 and V6-EXPLORE-FIRST (those in the sweep;
  same seeds), with intervals;
- `summary.md`: the paper's two tables for our scenes (Table I, the ablation with quality and
  efficiency side by side, V1-V6; Table II, the comparison with the re-implemented baselines ACAMS and
  MS3DSR, V6 and V6-EXPLORE-FIRST, rows for the methods in the sweep) on the observable ground truth, quality at equal view
  counts, paired differences, with what made them;
- `quality_vs_views.parquet` / `.png` (each run's curve; mean and interval per method),
  `coverage_vs_views.png`, `psnr_vs_budget.png` (several budgets only) and `trajectories_<scene>.png`;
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
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import pandas as pd
from prefect import flow, task
from prefect.cache_policies import NO_CACHE

from scanfleet.config import config_from_dict
from scanfleet.configure import build_config
from scanfleet.errors import ConfigError, InputError, ScanfleetError
from scanfleet.flows.bench_report import (COMPARISON_KEYS, COMPARISON_METHODS, EXTRA_METRICS,  # noqa: F401
                                          METRIC_COLUMNS, MetricColumn, aggregate, cell_path, complete_cells,
                                          curve_every_views, folder_cells, newest_complete_cells,
                                          not_applicable_reason, paired_differences, read_cell, read_run_row,
                                          run_status, run_table, summary_markdown, t_interval, variant_description,
                                          write_bench_report, write_cell)
from scanfleet.run.pipeline import default_run_id, run_reconstruction

log = logging.getLogger(__name__)

# -- variants ---------------------------------------------------------------------------------------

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
        "three scenes (studio, apartment, house), every available variant, five seeds (procedural layouts), default "
        "runs (600 views, 4 robots)",
        scenes=("studio", "apartment", "house"), variants=None, seeds=(0, 1, 2, 3, 4), preset="default"),
    "paper": BenchPreset(
        "the paper's budgets (600, 600, 500 views for its 187, 120 and 80 m^2 scenes: our house, apartment, studio), "
        "four robots, five seeds, paper runs (320 x 192 images, 2 cm TSDF)",
        scenes=("house", "apartment", "studio"), variants=None, seeds=(0, 1, 2, 3, 4), preset="paper",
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


def _kept(run_id: str) -> dict[str, Any]:
    """The outcome of a run whose results cell was kept before the sweep started."""
    return {"run_id": run_id, "previous_status": "kept result", "action": "kept result", "wall_s": 0.0,
            "stages_recomputed": 0, "stages_cached": 0}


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
    from scanfleet.flows.bench_report import run_curve

    run_curve(out_dir, run_id, config["capture"]["view_budget"])  # on the worker: the report then only reads it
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


def keep_run_cell(results_dir: str | Path, out_dir: str | Path, run: SweepRun) -> Path:
    """Keep a complete run's results cell (its row and quality curve, computed once from its store)."""
    from scanfleet.flows.bench_report import run_curve

    curve = run_curve(out_dir, run.run_id, run.config["capture"]["view_budget"])
    return write_cell(results_dir, run, read_run_row(out_dir, run, curve), curve)


@task(name="bench_oracle", task_run_name="oracle-{scene}-s{seed}", cache_policy=NO_CACHE, persist_result=False,
      log_prints=False)
def bench_oracle(scene: str, seed: int, config: dict, out_dir: str, results_dir: str | None = None) -> dict:
    """One layout's exhaustive capture (the ceiling) as a Prefect task, beside the sweep's runs on the Dask workers."""
    from scanfleet.flows.oracle import oracle_ceiling

    _quiet_dask_logs()
    return oracle_ceiling(scene, config_from_dict(config), Path(out_dir) / "oracle", progress=False,
                          results_dir=results_dir)


def oracle_layouts(runs: list[SweepRun]) -> list[SweepRun]:
    """One run per (scene, seed, settings the ceiling depends on): the layouts whose ceiling a sweep needs."""
    from scanfleet.flows.oracle import ceiling_settings

    chosen: dict[tuple, SweepRun] = {}
    for run in runs:
        settings = json.dumps(ceiling_settings(config_from_dict(run.config)), sort_keys=True)
        chosen.setdefault((run.scene, run.seed, settings), run)
    return list(chosen.values())


def missing_ceilings(runs: list[SweepRun], results_dir: str | None) -> list[SweepRun]:
    """Of oracle_layouts(runs), those with a capture of their ceiling (`oracle.captures_needed`) stored neither in the
    cache nor in the results folder."""
    from scanfleet.datasets.scenes import load_scene
    from scanfleet.flows.oracle import stored_ceiling

    missing = []
    for run in oracle_layouts(runs):
        config = config_from_dict(run.config)
        if stored_ceiling(load_scene(run.scene, seed=config.seed), config, results_dir=results_dir) is None:
            missing.append(run)
    return missing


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
    # without a dashboard the scheduler still serves /health on an HTTP port: a free one, not 8787, so a second
    # bench (or the tests beside one) starts without Dask's "port already in use" warning
    return DaskTaskRunner(cluster_kwargs={"n_workers": int(n_workers), "threads_per_worker": 1, "processes": True,
                                          "dashboard_address": None, "scheduler_kwargs": {"dashboard_address": ":0"},
                                          "env": env})


class BenchRunsFailed(ScanfleetError):
    """Some runs of a sweep failed; the tables of the others are written (`.report`), rerunning resumes the rest."""

    def __init__(self, message: str, report: dict[str, Any]):
        super().__init__(message)
        self.report = report


@flow(name="bench", log_prints=False, validate_parameters=False)
def bench_flow(scenes: list[str], variants: list[str], seeds: list[int], preset: str = "smoke", out_dir: str = "runs",
               dask_address: str | None = None, n_workers: int = 2, overrides: dict | None = None,
               scene_overrides: dict | None = None, name: str | None = None, rerun_complete: bool = False,
               results_dir: str | None = None, oracle: bool = False) -> dict:
    """Run a sweep on Dask (cells kept in results_dir and runs already complete are skipped, unfinished ones
    resumed; each finished run's cell kept as it finishes), then write tables and plots."""
    started = _dt.datetime.now(_dt.timezone.utc)
    runs = sweep_runs(scenes, variants, seeds, preset, overrides, scene_overrides)
    name = name or default_bench_name(preset, runs)
    out = str(out_dir)
    Path(out).mkdir(parents=True, exist_ok=True)
    outcomes: dict[str, dict[str, Any]] = {}
    pending = []
    for run in runs:
        if not rerun_complete and read_cell(results_dir, run) is not None:
            outcomes[run.run_id] = _kept(run.run_id)
        elif run_status(out, run.run_id) == "complete" and not rerun_complete:
            outcomes[run.run_id] = _left_alone(run.run_id)
            if results_dir:  # finished, but the sweep stopped before keeping its cell
                keep_run_cell(results_dir, out, run)
                log.info("bench %s: kept the cell of %s, complete in %s before this sweep", name, run.run_id, out)
        else:
            pending.append(run)
    log.info("bench %s: %d runs, %d complete already or kept in the results folder, %d to run", name, len(runs), len(runs) - len(pending), len(pending))
    # each layout's exhaustive capture, stored once beside its observable ground truth (and in the results folder):
    # on the workers with the runs, the longest first, since one capture costs several runs
    ceilings = missing_ceilings(runs, results_dir) if oracle else []
    if oracle:
        log.info("bench %s: %d layout ceilings to complete (of their two captures, one already stored is not run "
                 "again), %d complete already", name, len(ceilings), len(oracle_layouts(runs)) - len(ceilings))
    failures: dict[str, str] = {}
    if pending or ceilings:
        from prefect.futures import as_completed

        runner = dask_task_runner(dask_address, n_workers, _prefect_api_url())
        with runner:
            oracle_futures = {runner.submit(bench_oracle, {"scene": r.scene, "seed": r.seed, "config": r.config,
                                                           "out_dir": out, "results_dir": results_dir}): r
                              for r in ceilings}
            futures = {runner.submit(bench_run, {"scene": r.scene, "variant": r.variant, "seed": r.seed, "config": r.config,
                                                 "out_dir": out, "run_id": r.run_id, "rerun_complete": rerun_complete}): r
                       for r in pending}
            for future in as_completed(list(oracle_futures) + list(futures)):
                if future in oracle_futures:
                    layout = oracle_futures[future]
                    try:
                        ceiling = future.result()
                        log.info("bench %s: ceiling of %s seed %d: recall_observable %.3f, psnr %.2f dB (%d views)", name,
                                 layout.scene, layout.seed, ceiling.get("recall_observable", math.nan),
                                 ceiling.get("psnr_db", math.nan), int(ceiling.get("views", 0)))
                    except Exception as exc:  # noqa: BLE001 - a failed ceiling leaves the runs' tables whole
                        failures[f"oracle-{layout.scene}-s{layout.seed}"] = f"{type(exc).__name__}: {exc}"
                        log.error("bench %s: ceiling of %s seed %d failed: %s", name, layout.scene, layout.seed, exc)
                    continue
                run = futures[future]
                try:
                    outcome = future.result()
                except Exception as exc:  # noqa: BLE001 - one failed run must not lose the others
                    failures[run.run_id] = f"{type(exc).__name__}: {exc}"
                    log.error("bench %s: run %s failed: %s", name, run.run_id, failures[run.run_id])
                    continue
                outcomes[run.run_id] = outcome
                if results_dir:  # kept as it finishes: a sweep stopped later loses nothing done
                    keep_run_cell(results_dir, out, run)
                log.info("bench %s: run %s %s in %.0f s (%d stages computed, %d reused)", name, run.run_id,
                         outcome["action"], outcome["wall_s"], outcome["stages_recomputed"], outcome["stages_cached"])
    sweep = {"name": name, "scenes": list(scenes), "variants": [_canonical_variant(v) for v in variants],
             "seeds": [int(s) for s in seeds], "preset": preset, "overrides": dict(overrides or {}),
             "scene_overrides": dict(scene_overrides or {}), "dask_address": dask_address,
             "n_workers": None if dask_address else int(n_workers), "started_at": started.isoformat(),
             "results_dir": results_dir}
    report = write_bench_report(out, name, runs, outcomes, failures, sweep, results_dir)
    if failures:
        raise BenchRunsFailed(f"bench {name}: {len(failures)} of {len(runs)} runs failed ({', '.join(failures)}); "
                              f"the tables in {report['bench_dir']} cover the others; run the sweep again to resume", report)
    return report


def kept_cell_runs(results_dir: str | Path, scenes: list[str], variants: list[str], seeds: list[int] | None,
                   preset: str, overrides: dict[str, Any] | None = None,
                   scene_overrides: dict[str, dict[str, Any]] | None = None) -> tuple[list[SweepRun], list[str]]:
    """The newest complete results cell of each (scene, variant, seed) made with the run preset, whatever code or
    config made it, as SweepRuns (with the current code's config, and the cell's run id); notes on older cells
    that a newer one replaced."""
    runs, notes = [], []
    for scene in scenes:
        for variant in (_canonical_variant(v) for v in variants):
            cells = folder_cells(cell_path(results_dir, scene, variant, "-").parent)
            if cells.empty:
                continue
            cells = cells[cells["run_id"].str.contains(f"-{preset}-", regex=False)]
            if seeds is not None:
                cells = cells[cells["seed"].isin(list(seeds))]
            complete = complete_cells(cells)
            for seed, best in newest_complete_cells(cells).iterrows():
                config = build_config(preset, overrides={"scene": scene, "seed": int(seed), **variant_overrides(variant),
                                                         **(scene_overrides or {}).get(scene, {}), **(overrides or {})})
                runs.append(SweepRun(scene, variant, int(seed), config.to_dict(), best["run_id"]))
                older = complete[(complete["seed"] == seed) & (complete["run_id"] != best["run_id"])]["run_id"]
                if len(older):
                    notes.append(f"{scene} {variant} seed {seed}: the newest cell {best['run_id']} replaces "
                                 f"{', '.join(sorted(older))}")
    return runs, notes


def report_from_results(preset: str = "default", out_dir: str | Path = "runs", scenes: list[str] | None = None,
                        variants: list[str] | None = None, seeds: list[int] | None = None,
                        results_dir: str | Path = "bench/results", name: str | None = None) -> dict:
    """The bench's tables and plots from the kept results cells alone (nothing runs): the newest cell of each
    (scene, variant, seed), so cells made by different commits of a long sweep make one report. The report dict of
    write_bench_report, with the cells it used and the older ones it left out under 'cells'."""
    if preset not in BENCH_PRESETS:
        raise ConfigError(f"unknown bench preset {preset!r}; choose one of {', '.join(BENCH_PRESETS)}")
    spec = BENCH_PRESETS[preset]
    chosen_scenes = list(scenes or spec.scenes)
    chosen_variants = list(variants or spec.variants or available_variants())
    runs, notes = kept_cell_runs(results_dir, chosen_scenes, chosen_variants, seeds, spec.preset, spec.overrides,
                                 spec.scene_overrides)
    if not runs:
        raise InputError(f"no complete results cell of preset {spec.preset!r} for {', '.join(chosen_scenes)} x "
                         f"{', '.join(chosen_variants)} under {results_dir}: run `scanfleet bench` first")
    for note in notes:
        log.info("bench report: %s", note)
    sweep = {"preset": spec.preset, "scenes": chosen_scenes, "variants": chosen_variants,
             "seeds": sorted({r.seed for r in runs}), "overrides": {}, "n_workers": "(from kept results)",
             "started_at": "(from kept results)", "from_results": str(results_dir)}
    report = write_bench_report(out_dir, name or f"{preset}-from-results", runs, {r.run_id: _kept(r.run_id) for r in runs},
                                {}, sweep, results_dir)
    report["cells"] = {"used": [r.run_id for r in runs], "replaced": notes}
    return report


def run_bench(preset: str = "smoke", out_dir: str | Path = "runs", dask_address: str | None = None,
              n_workers: int | None = None, scenes: list[str] | None = None, variants: list[str] | None = None,
              seeds: list[int] | None = None, overrides: dict[str, Any] | None = None, name: str | None = None,
              rerun_complete: bool = False, results_dir: str | Path | None = None, oracle: bool = False) -> dict:
    """Run a bench preset (BENCH_PRESETS), optionally narrowed or changed; the report dict of `bench_flow`.
    results_dir: keep each finished run's results cell there and skip the cells already there. oracle: also run
    (once per layout, then stored) each layout's exhaustive capture, so the tables show the ceiling."""
    if preset not in BENCH_PRESETS:
        raise ConfigError(f"unknown bench preset {preset!r}; choose one of {', '.join(BENCH_PRESETS)}")
    spec = BENCH_PRESETS[preset]
    chosen_scenes = list(scenes or spec.scenes)
    chosen_variants = list(variants or spec.variants or available_variants())
    chosen_seeds = [int(s) for s in (seeds if seeds is not None and len(seeds) else spec.seeds)]
    merged = {**spec.overrides, **(overrides or {})}
    sweep_runs(chosen_scenes, chosen_variants, chosen_seeds, spec.preset, merged, spec.scene_overrides)  # fail fast
    return bench_flow(chosen_scenes, chosen_variants, chosen_seeds, spec.preset, str(out_dir), dask_address,
                      n_workers or spec.n_workers, merged, spec.scene_overrides, name or preset, rerun_complete,
                      str(results_dir) if results_dir else None, oracle)
