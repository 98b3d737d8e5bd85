"""The bench flow: the smoke sweep on a local Dask cluster of two workers, its tables, and resuming a killed sweep."""

import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from scanfleet.configure import build_config
from scanfleet.errors import ConfigError
from scanfleet.flows import bench
from scanfleet.flows.bench import (BENCH_PRESETS, METRIC_COLUMNS, aggregate, bench_flow, run_bench, run_status, sweep_runs,
                                   variant_overrides)
from scanfleet.store import RunStore

# the sweep the slow kill test kills: two short runs of the tiny scene (24 views, no 3DGS)
KILL_SWEEP = dict(scenes=["tiny"], variants=["V1", "V2"], seeds=[0], preset="smoke",
                  overrides={"capture.view_budget": 24, "gaussians.enabled": False})


def _timings(run_dir: Path) -> dict[int, list[dict]]:
    return {int(p.parent.name[5:]): pq.read_table(p).to_pylist() for p in sorted(run_dir.glob("iter_*/timings.parquet"))}


def _stage_rows(rows: list[dict]) -> list[dict]:
    return [r for r in rows if not r["stage"].startswith("T_")]  # T_task etc. are planning times, not stages


def _snapshot(run_dir: Path) -> dict:
    """What must not change when a sweep leaves a complete run alone: manifest and timing files."""
    files = [run_dir / "manifest.json", *sorted(run_dir.glob("iter_*/timings.parquet"))]
    return {str(p): (p.stat().st_mtime_ns, p.read_bytes()) for p in files}


# -- no runs ----------------------------------------------------------------------------------------


def test_variant_overrides_make_the_run_that_variant_and_unknown_names_list_the_available_ones():
    v2 = build_config("smoke", overrides=variant_overrides("v2"))
    assert v2.tasks.use_pitch and getattr(v2, "variant", "V2") == "V2"
    assert variant_overrides("V1").get("tasks.use_pitch", False) is False
    with pytest.raises(ConfigError, match="available variants: V1, V2"):
        variant_overrides("V7")


def test_the_baselines_are_variants_a_sweep_can_run():
    assert bench.available_variants() == ["V1", "V2", "V3", "V4", "V5", "V6", "ACAMS", "MS3DSR", "V6-CONTROL", "V6-GLOBAL",
                                         "V6-PACKAGED", "V6-EXPLORE-FIRST"]
    for name in ("acams", "MS3DSR"):
        config = build_config("smoke", overrides=variant_overrides(name))
        assert config.variant == name.upper() and config.paths.trajectory_backend == "bspline"
        assert "re-implementation" in bench.variant_description(name.upper())
    runs = sweep_runs(["tiny"], ["V6", "ACAMS", "MS3DSR"], [0], "smoke")
    assert len({r.run_id for r in runs}) == 3 and [r.config["variant"] for r in runs] == ["V6", "ACAMS", "MS3DSR"]


def test_sweep_configs_are_validated_up_front_and_distinct():
    runs = sweep_runs(["studio", "tiny"], ["V1", "V2"], [0], "smoke", overrides={"capture.view_budget": 24})
    assert [(r.scene, r.variant, r.seed) for r in runs] == [("studio", "V1", 0), ("studio", "V2", 0), ("tiny", "V1", 0),
                                                            ("tiny", "V2", 0)]
    assert len({r.run_id for r in runs}) == 4
    assert all(r.config["capture"]["view_budget"] == 24 and r.config["preset"] == "smoke" for r in runs)
    assert [r.config["tasks"]["use_pitch"] for r in runs] == [False, True, False, True]
    with pytest.raises(ConfigError, match="same config"):
        sweep_runs(["tiny"], ["V1", "v1"], [0], "smoke")
    with pytest.raises(ConfigError, match="unknown config key"):
        sweep_runs(["tiny"], ["V1"], [0], "smoke", overrides={"tsdf.voxel": 0.1})
    with pytest.raises(ConfigError, match="unknown bench preset"):
        run_bench("nightly", "unused")


def test_presets_match_the_issue():
    smoke, default, paper = BENCH_PRESETS["smoke"], BENCH_PRESETS["default"], BENCH_PRESETS["paper"]
    assert (smoke.scenes, smoke.variants, smoke.seeds, smoke.preset, smoke.n_workers) == (("studio", "tiny"), ("V1", "V2"),
                                                                                          (0,), "smoke", 2)
    assert set(default.scenes) == {"studio", "apartment", "house"} and default.variants is None and len(default.seeds) >= 5
    budgets = {r.scene: r.config["capture"]["view_budget"] for r in sweep_runs(paper.scenes, ["V1"], [0], paper.preset,
                                                                                 paper.overrides, paper.scene_overrides)}
    assert sorted(budgets.values()) == [500, 600, 600] and paper.overrides["robots"] == 4 and len(paper.seeds) >= 5


def test_aggregate_takes_mean_and_spread_over_seeds_and_markdown_shows_both():
    rows = [{"scene": "s", "method": "V1", "seed": seed, "run_id": f"r{seed}", "status": "complete", "view_budget": 48,
             "robots": 2, "capture_source": "planner", "gaussians": True,
             **{c.key: float(seed + 1) for c in METRIC_COLUMNS}} for seed in (0, 1, 2)]
    rows.append({**rows[0], "seed": 3, "run_id": "r3", "status": "running", "psnr_db": 100.0})  # unfinished: left out
    per_run = pd.DataFrame(rows)
    summary = aggregate(per_run)
    assert len(summary) == 1 and summary["n_seeds"].iloc[0] == 3
    assert summary["psnr_db_mean"].iloc[0] == pytest.approx(2.0) and summary["psnr_db_std"].iloc[0] == pytest.approx(1.0)
    assert summary["psnr_db_ci95"].iloc[0] == pytest.approx(4.302653 / math.sqrt(3), rel=1e-5)  # t(0.975, 2) s / sqrt(n)
    text = bench.summary_markdown("t", {"seeds": [0, 1, 2, 3], "preset": "smoke", "n_workers": 2}, summary, per_run, {}, [],
                                  {"commit": "abc"})
    assert "2.00 ± 2.48" in text and "`r3`" in text and "status running" in text and "observable ground truth" in text
    ours = pd.DataFrame([{**row, "method": "V6", "run_id": f"v6-{row['seed']}"} for row in rows[:3]])
    both = pd.concat([per_run, ours], ignore_index=True)
    text = bench.summary_markdown("t", {"seeds": [0, 1, 2, 3], "preset": "smoke", "n_workers": 2}, aggregate(both), both,
                                  {}, [], {"commit": "abc"})
    table_two = text.split("## Table II")[1].split("\n## ")[0]
    assert "| Ours (V6) |" in table_two and "| V1 |" not in table_two and "No row for ACAMS, MS3DSR: not in this sweep" in table_two
    # the baselines go to Table II only
    baselines = pd.DataFrame([{**row, "method": m, "run_id": f"{m}-{row['seed']}"} for row in rows[:3] for m in ("ACAMS", "MS3DSR")])
    every = pd.concat([both, baselines], ignore_index=True)
    text = bench.summary_markdown("t", {"seeds": [0, 1, 2, 3], "preset": "smoke", "n_workers": 2}, aggregate(every), every,
                                  {}, [], {"commit": "abc"})
    table_one, table_two = text.split("## Table I:")[1].split("## Table II")
    table_two = table_two.split("\n## ")[0]
    assert "| V1 |" in table_one and "| V6 |" in table_one and "ACAMS" not in table_one and "MS3DSR" not in table_one
    assert "| ACAMS |" in table_two and "| MS3DSR |" in table_two and "| Ours (V6) |" in table_two
    assert "No row for" not in table_two and "EXPLORE-FIRST" not in table_two  # an optional row, absent from the sweep
    # make run's method gets its own Table II row, and the baselines are paired against it
    first = pd.DataFrame([{**row, "method": "V6-EXPLORE-FIRST", "run_id": f"ef-{row['seed']}"} for row in rows[:3]])
    with_first = pd.concat([every, first], ignore_index=True)
    text = bench.summary_markdown("t", {"seeds": [0, 1, 2, 3], "preset": "smoke", "n_workers": 2}, aggregate(with_first),
                                  with_first, {}, [], {"commit": "abc"}, bench.paired_differences(with_first))
    table_two = text.split("## Table II")[1].split("\n## ")[0]
    assert "| Ours, exploration first (V6-EXPLORE-FIRST) |" in table_two and "| Ours (V6) |" in table_two
    assert "against V6-EXPLORE-FIRST" in text


def test_paired_differences_pair_seeds_and_give_t_intervals():
    rows = [{"scene": "s", "method": m, "seed": seed, "run_id": f"{m}{seed}", "status": "complete", "view_budget": 48,
             "robots": 2, "capture_source": "planner", "gaussians": True, "psnr_db": base + seed + shift,
             "recall_observable": 0.5} for seed in range(5) for m, base, shift in (("V1", 20.0, 0.0), ("V6", 20.0, 1.0))]
    rows[-1]["psnr_db"] += 0.5  # V6 seed 4: +1.5 against V1
    paired = bench.paired_differences(pd.DataFrame(rows))
    v6 = paired[(paired["reference"] == "V1") & (paired["method"] == "V6")].iloc[0]
    diffs = [1.0, 1.0, 1.0, 1.0, 1.5]
    mean, half, n = bench.t_interval(diffs)
    assert v6["n_pairs"] == 5 and v6["psnr_db_diff"] == pytest.approx(1.1) and v6["psnr_db_ci95"] == pytest.approx(half)
    assert half == pytest.approx(2.776445 * pd.Series(diffs).std() / math.sqrt(5), rel=1e-5) and n == 5
    assert v6["recall_observable_diff"] == 0.0
    v1 = paired[(paired["reference"] == "V6") & (paired["method"] == "V1")].iloc[0]
    assert v1["psnr_db_diff"] == pytest.approx(-1.1)
    text = bench.summary_markdown("t", {"seeds": list(range(5)), "preset": "smoke", "n_workers": 2},
                                  bench.aggregate(pd.DataFrame(rows)), pd.DataFrame(rows), {}, [], {"commit": "abc"}, paired)
    assert "### s: against V1" in text and "| V6 | 5 | 1.10 ± " in text
    # make run's method is a reference when it ran, and no reference is invented when it did not
    assert set(paired["reference"]) == {"V1", "V6"}
    first = [{**row, "method": "V6-EXPLORE-FIRST", "psnr_db": row["psnr_db"] + 0.25} for row in rows if row["method"] == "V6"]
    paired = bench.paired_differences(pd.DataFrame(rows + first))
    v6 = paired[(paired["reference"] == "V6-EXPLORE-FIRST") & (paired["method"] == "V6")].iloc[0]
    assert v6["n_pairs"] == 5 and v6["psnr_db_diff"] == pytest.approx(-0.25)


def test_a_metric_that_does_not_apply_is_n_a_with_the_reason():
    rows = [{"scene": "s", "method": "V1", "seed": 0, "run_id": "r0", "status": "complete", "view_budget": 48, "robots": 2,
             "capture_source": "planner", "gaussians": False, **{c.key: 1.0 for c in METRIC_COLUMNS if c.key != "psnr_db"}}]
    per_run = pd.DataFrame(rows)
    text = bench.summary_markdown("t", {"seeds": [0], "preset": "smoke", "n_workers": 2}, aggregate(per_run), per_run, {},
                                  [], {"commit": "abc"})
    assert "| n/a |" in text and "PSNR↑ is n/a: 3DGS is off" in text


# -- the smoke sweep, started over a store with one run complete and one killed after its first iteration ---------


class _Killed(Exception):
    """Stands in for SIGKILL: raised after a run's manifest records its first iteration."""


def _break_after_first_iteration(config: dict, out: Path, run_id: str) -> None:
    """Run until the first iteration is stored, then stop as a kill would (a half-written stage left behind too)."""
    original = RunStore.update_manifest

    def update_then_die(self, **changes):
        manifest = original(self, **changes)
        if changes.get("iterations_done") == 1:
            raise _Killed
        return manifest

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(RunStore, "update_manifest", update_then_die)
        with pytest.raises(_Killed):
            bench.run_sweep_entry(config, str(out), run_id)
    half_written = out / run_id / "iter_0001" / "ingest"
    half_written.mkdir(parents=True)
    (half_written / "frames.parquet").write_bytes(b"PAR1 cut short")  # no _done.json: discarded on resume


def _assert_resumed_after_first_iteration(run_dir: Path) -> None:
    """Iteration 0 (stored before the kill) reused whole; every later iteration planned anew by this run."""
    timings = _timings(run_dir)
    assert len(timings) >= 2
    assert all(r["cache_hit"] for r in _stage_rows(timings[0]))
    for iteration in sorted(timings)[1:]:  # (its ingest may come from the shared cache when another run saw the same views)
        assert [r["cache_hit"] for r in timings[iteration] if r["stage"] == "generate_tasks"] == [False], iteration


@pytest.fixture(scope="module")
def smoke_sweep(tmp_path_factory):
    """`run_bench('smoke')` where (tiny, V1) is already complete and (tiny, V2) was killed after its first iteration."""
    out = tmp_path_factory.mktemp("bench")
    spec = BENCH_PRESETS["smoke"]
    runs = {(r.scene, r.variant): r for r in sweep_runs(spec.scenes, spec.variants, spec.seeds, spec.preset)}
    complete, killed = runs[("tiny", "V1")], runs[("tiny", "V2")]
    bench.run_sweep_entry(complete.config, str(out), complete.run_id)
    _break_after_first_iteration(killed.config, out, killed.run_id)
    assert run_status(out, complete.run_id) == "complete" and run_status(out, killed.run_id) == "running"
    complete_before = _snapshot(out / complete.run_id)
    start = time.perf_counter()
    report = run_bench("smoke", out, results_dir=out / "results")
    return out, report, time.perf_counter() - start, complete_before


def test_smoke_sweep_runs_on_two_dask_workers_and_fills_every_column(smoke_sweep):
    out, report, _, _ = smoke_sweep
    assert report["sweep"]["n_workers"] == 2 and not report["failed"]
    assert [(r["scene"], r["variant"], r["status"]) for r in report["runs"]] == [
        ("studio", "V1", "complete"), ("studio", "V2", "complete"), ("tiny", "V1", "complete"), ("tiny", "V2", "complete")]
    assert len({r["pid"] for r in report["runs"] if r["action"] != "complete already"}) == 2  # both workers ran runs
    bench_dir = out / "bench_smoke"
    summary = pd.read_csv(bench_dir / "summary.csv", keep_default_na=False)
    assert list(zip(summary.scene, summary.method)) == [("studio", "V1"), ("studio", "V2"), ("tiny", "V1"), ("tiny", "V2")]
    for column in METRIC_COLUMNS:
        values = summary[f"{column.key}_mean"].astype(float)
        assert values.notna().all() and all(math.isfinite(v) for v in values), column.key
        assert (summary[f"{column.key}_std"] == "n/a").all()  # one seed: no spread
    assert (summary["recall_mean"].astype(float).between(0, 1)).all() and (summary["T_task_s_mean"].astype(float) > 0).all()
    markdown = (bench_dir / "summary.md").read_text()
    table_one = markdown.split("## Table I")[1].split("## Table II")[0]
    assert table_one.count("| V1 |") == 2 and table_one.count("| V2 |") == 2 and "n/a" not in table_one
    assert "No row for ACAMS, MS3DSR, V6: not in this sweep" in markdown
    assert "Commit " in markdown and "## Notes" not in markdown
    for name in ("coverage_vs_views.png", "quality_vs_views.png", "quality_vs_views.parquet", "trajectories_studio.png",
                 "trajectories_tiny.png", "runs.csv", "paired.csv", "bench.json"):
        assert (bench_dir / name).stat().st_size > 0, name
    assert not (bench_dir / "psnr_vs_budget.png").exists()  # one budget per scene: coverage curves only


def test_sweep_reruns_only_the_runs_that_had_not_finished(smoke_sweep):
    out, report, _, complete_before = smoke_sweep
    actions = {(r["scene"], r["variant"]): r["action"] for r in report["runs"]}
    assert actions == {("studio", "V1"): "fresh", ("studio", "V2"): "fresh", ("tiny", "V1"): "complete already",
                       ("tiny", "V2"): "resumed"}
    ids = {(r["scene"], r["variant"]): r["run_id"] for r in report["runs"]}
    assert _snapshot(out / ids[("tiny", "V1")]) == complete_before  # the complete run was not touched
    resumed = json.loads((out / ids[("tiny", "V2")] / "manifest.json").read_text())
    assert "resumed_at" in resumed and resumed["iterations_done"] >= 2
    _assert_resumed_after_first_iteration(out / ids[("tiny", "V2")])
    assert not any("resumed_at" in json.loads((out / ids[k] / "manifest.json").read_text())
                   for k in (("studio", "V1"), ("studio", "V2")))


def test_smoke_sweep_again_reruns_nothing_and_starts_no_cluster(smoke_sweep):
    out, report, first_s, _ = smoke_sweep
    before = {r["run_id"]: _snapshot(out / r["run_id"]) for r in report["runs"]}
    summary_before = Path(report["summary_csv"]).read_text()
    start = time.perf_counter()
    again = run_bench("smoke", out)
    assert {r["action"] for r in again["runs"]} == {"complete already"}
    assert {r["run_id"]: _snapshot(out / r["run_id"]) for r in again["runs"]} == before
    assert time.perf_counter() - start < first_s / 2
    assert Path(again["summary_csv"]).read_text() == summary_before  # the same tables, read back from the store


def test_results_cells_are_kept_and_a_sweep_elsewhere_skips_them(smoke_sweep, tmp_path):
    import shutil

    out, report, _, _ = smoke_sweep
    cells = sorted((out / "results").rglob("*.csv"))
    assert len([c for c in cells if not c.name.endswith(".curve.csv")]) == 4
    assert len([c for c in cells if c.name.endswith(".curve.csv")]) == 4
    elsewhere = tmp_path / "other-machine"
    shutil.copytree(out / "results", elsewhere / "results")  # the committed cells, without the run folders
    again = run_bench("smoke", elsewhere / "runs", results_dir=elsewhere / "results")
    assert {r["action"] for r in again["runs"]} == {"kept result"}
    assert not any((elsewhere / "runs").glob("*/manifest.json"))  # nothing was run
    first = pd.read_csv(report["summary_csv"]).set_index(["scene", "method"])
    second = pd.read_csv(again["summary_csv"]).set_index(["scene", "method"])
    for key in ("recall_observable_mean", "psnr_db_mean", "accuracy_observable_cm_mean", "recall_observable_auc_mean"):
        assert second[key].to_numpy() == pytest.approx(first[key].to_numpy()), key
    markdown = Path(again["summary_md"]).read_text()
    assert "## Quality at equal view counts" in markdown and "Recall AUC" in markdown


def test_a_complete_run_whose_cell_was_not_kept_gets_it_without_running_again(smoke_sweep):
    """A sweep stopped between a run's end and the write of its cell: the next sweep keeps the cell from the store."""
    out, report, _, _ = smoke_sweep
    cell = sorted((out / "results" / "tiny" / "V1").glob("*.csv"))
    row = next(c for c in cell if not c.name.endswith(".curve.csv"))
    before = row.read_text()
    row.unlink()
    row.with_suffix(".curve.csv").unlink()
    again = run_bench("smoke", out, results_dir=out / "results")
    actions = {(r["scene"], r["variant"]): r["action"] for r in again["runs"]}
    assert actions[("tiny", "V1")] == "complete already" and set(actions.values()) <= {"complete already", "kept result"}
    assert row.read_text() == before and row.with_suffix(".curve.csv").is_file()


def test_compare_variants_notebook_shows_the_sweeps_summary(smoke_sweep, tmp_path):
    import nbformat
    from nbclient import NotebookClient

    notebook = nbformat.read(Path(__file__).resolve().parents[2] / "notebooks" / "02_compare_variants.ipynb", as_version=4)
    saved = os.environ.get("SCANFLEET_RUNS")
    os.environ["SCANFLEET_RUNS"] = str(smoke_sweep[0])  # the kernel inherits this process's environment
    try:
        NotebookClient(notebook, kernel_name="python3", timeout=120, allow_errors=False,
                       resources={"metadata": {"path": str(tmp_path)}}).execute()
    finally:
        os.environ.pop("SCANFLEET_RUNS") if saved is None else os.environ.update(SCANFLEET_RUNS=saved)
    text = "\n".join(o.get("text", "") + str(o.get("data", {}).get("text/plain", ""))
                     for cell in notebook.cells for o in cell.get("outputs", []))
    assert "4 complete runs" in text and "bench summary bench_smoke" in text and "psnr_db_mean" in text


# -- a real kill (slow) -----------------------------------------------------------------------------


@pytest.fixture
def dask_cluster():
    """An existing local cluster (two workers, one thread each) that reports to this process's Prefect API."""
    from distributed import LocalCluster
    from prefect.server.api.server import SubprocessASGIServer

    api_url = os.environ.get("PREFECT_API_URL")
    if not api_url:
        server = SubprocessASGIServer()
        server.start()
        api_url = server.api_url
    cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                           env={"PREFECT_API_URL": api_url})
    yield cluster.scheduler_address
    cluster.close()


def test_oracle_ceilings_run_on_the_workers_beside_the_runs_and_are_kept_with_the_cells(tmp_path):
    from scanfleet.datasets.scenes import load_scene
    from scanfleet.flows.oracle import ORACLE_FOLDER, image_refine_steps, oracle_cadence, oracle_viewpoints

    # a handful of stations; a small 3DGS map, so that the image capture runs as well
    quick = {"capture.view_budget": 24, "metrics.oracle_station_spacing": 2.0, "refine.steps": 20,
             "gaussians.steps": 5, "gaussians.steps_per_new_frame": 0.5, "gaussians.image_downscale": 4}
    report = run_bench("smoke", tmp_path / "runs", n_workers=2, scenes=["tiny"], variants=["V1"], seeds=[0],
                       overrides=quick, results_dir=tmp_path / "results", oracle=True, name="ceiling")
    assert not report["failed"] and [r["status"] for r in report["runs"]] == ["complete"]
    folder = tmp_path / "results" / "tiny" / ORACLE_FOLDER
    geometry, image = (json.loads(p.read_text()) for p in [*folder.glob("oracle-tiny-*.json"), *folder.glob("oracle-image-tiny-*.json")])
    config = build_config("smoke", overrides={"scene": "tiny", **quick})
    assert geometry["views"] == len(oracle_viewpoints(load_scene("tiny"), config)) and 0.5 < geometry["metrics"]["recall_observable"] <= 1
    assert "psnr_db" not in geometry["metrics"] and image["metrics"]["psnr_db"] > 10
    assert image["views"] == len(oracle_viewpoints(load_scene("tiny"), config, "image")) == geometry["views"] // 3
    captures = list((tmp_path / "runs" / "oracle").glob("oracle-tiny-*/iter_*"))  # in updates of 50 views
    assert len(captures) == math.ceil(geometry["views"] / oracle_cadence(config.capture.views_per_iteration)) > 0
    manifest = json.loads(next((tmp_path / "runs" / "oracle").glob("oracle-tiny-*/manifest.json")).read_text())
    assert manifest["config"]["gaussians"]["enabled"] is False  # the geometry capture trains no 3DGS map
    manifest = json.loads(next((tmp_path / "runs" / "oracle").glob("oracle-image-tiny-*/manifest.json")).read_text())
    assert manifest["config"]["refine"]["steps"] == image_refine_steps(config, image["views"])
    assert manifest["config"]["prune"]["cadence"] == "iteration" != config.prune.cadence  # one pass per 50-view update
    per_run = pd.read_csv(report["runs_csv"])
    assert 0 < per_run.loc[0, "recall_observable_of_ceiling"] <= 1.05  # a 24-view run against a capture of every station
    assert per_run.loc[0, "psnr_db_of_ceiling"] > 0
    assert "## Against the oracle ceiling" in Path(report["summary_md"]).read_text()


KILL_SCRIPT = textwrap.dedent("""
    import json, sys
    from scanfleet.flows.bench import bench_flow

    if __name__ == "__main__":
        sweep = json.loads(sys.argv[1])
        bench_flow(**sweep, out_dir=sys.argv[2], n_workers=1, name="killed")
""")


@pytest.mark.slow
def test_sweep_killed_with_sigkill_halfway_and_started_again_reruns_only_the_unfinished(tmp_path, dask_cluster):
    """The real thing: a sweep process (flow, Dask worker, Prefect server) killed once its first run is complete;
    started again on an existing cluster (by address)."""
    sweep = KILL_SWEEP
    runs = sweep_runs(**sweep)
    script = tmp_path / "sweep.py"
    script.write_text(KILL_SCRIPT)
    process = subprocess.Popen([sys.executable, str(script), json.dumps(sweep), str(tmp_path / "runs")],
                               start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    out = tmp_path / "runs"
    deadline = time.monotonic() + 300
    try:
        while time.monotonic() < deadline:
            statuses = [run_status(out, r.run_id) for r in runs]
            second = RunStore(out, runs[1].run_id)
            if statuses[0] == "complete" and second.exists() and second.read_manifest().get("iterations_done", 0) >= 1:
                break
            assert process.poll() is None, "the sweep ended before it could be killed"
            time.sleep(0.2)
        else:
            pytest.fail("the first run did not complete in time")
    finally:
        os.killpg(process.pid, signal.SIGKILL)  # the sweep's own process group: flow, worker, Prefect server
        process.wait()
    if run_status(out, runs[1].run_id) == "complete":
        pytest.skip("the second run finished before the kill landed")
    first_before = _snapshot(out / runs[0].run_id)

    report = bench_flow(**sweep, out_dir=str(out), dask_address=dask_cluster, name="killed")
    assert [r["action"] for r in report["runs"]] == ["complete already", "resumed"]
    assert _snapshot(out / runs[0].run_id) == first_before
    _assert_resumed_after_first_iteration(out / runs[1].run_id)


def test_a_report_from_the_kept_cells_alone_takes_the_newest_cell_of_each_seed(tmp_path):
    """`scanfleet bench --from-results`: the smoke sweep's ten kept cells (committed under bench/results_before_paper_cadence/studio) make
    the same paired table without running anything; an older cell of the same seed (another commit's config) is
    left out and named."""
    import shutil

    from scanfleet.flows.bench import report_from_results

    kept = Path(__file__).resolve().parents[2] / "bench" / "results_before_paper_cadence" / "studio"
    results = tmp_path / "results"
    shutil.copytree(kept, results / "studio")
    v1 = sorted(p for p in (results / "studio" / "V1").glob("*.csv") if not p.name.endswith(".curve.csv"))
    row = pd.read_csv(v1[0])
    old_id = f"studio-smoke-r2-s{int(row['seed'][0])}-00000000"
    row.assign(run_id=old_id, finished_at="2026-01-01T00:00:00+00:00", psnr_db=0.0).to_csv(
        results / "studio" / "V1" / f"{old_id}.csv", index=False)
    report = report_from_results("smoke", tmp_path / "runs", ["studio"], ["V1", "V6"], None, results)
    assert len(report["cells"]["used"]) == 10 and old_id not in report["cells"]["used"]
    assert len(report["cells"]["replaced"]) == 1 and "00000000" in report["cells"]["replaced"][0]
    paired = pd.read_csv(report["paired_csv"])
    v6_v1 = paired[(paired["reference"] == "V1") & (paired["method"] == "V6")].iloc[0]
    assert v6_v1["n_pairs"] == 5
    np.testing.assert_allclose(v6_v1["psnr_db_diff"], -1.49, atol=0.01)  # bench/RESULTS.md, the smoke sweep
    assert "Paired differences" in Path(report["summary_md"]).read_text()


def test_a_user_meshs_cells_are_kept_under_its_stem_and_found_again(tmp_path):
    """A mesh path as the scene: its cells go to <results>/<stem>/<method>/ (a path joined as it is would have put
    them beside the mesh, or failed on it once the run was done)."""
    import open3d as o3d

    from scanfleet.flows.bench import kept_cell_runs
    from scanfleet.flows.bench_report import cell_path, read_cell, write_cell

    mesh = tmp_path / "meshes" / "office.ply"
    mesh.parent.mkdir()
    o3d.io.write_triangle_mesh(str(mesh), o3d.geometry.TriangleMesh.create_box(6.0, 4.0, 2.6))
    run = sweep_runs([str(mesh)], ["V1"], [0], "smoke")[0]
    results = tmp_path / "results"
    assert cell_path(results, run.scene, run.variant, run.run_id) == results / "office" / "V1" / f"{run.run_id}.csv"
    write_cell(results, run, {"scene": run.scene, "method": "V1", "seed": 0, "run_id": run.run_id, "status": "complete",
                              "finished_at": "2026-12-23T00:00:00+00:00", "psnr_db": 20.0}, None)
    assert read_cell(results, run)[0]["psnr_db"] == 20.0
    found, _ = kept_cell_runs(results, [str(mesh)], ["V1"], None, "smoke")
    assert [r.run_id for r in found] == [run.run_id]
    assert not (mesh.parent / "V1").exists()


def test_the_bench_command_takes_a_seed_range(tmp_path):
    """`scanfleet bench --seed 0..4` is seeds 0-4 (the form bench/RESULTS.md writes); a reversed range is a clear error."""
    import shutil

    from typer.testing import CliRunner

    from scanfleet.cli import app

    kept = Path(__file__).resolve().parents[2] / "bench" / "results_before_paper_cadence" / "studio"
    results = tmp_path / "results"
    shutil.copytree(kept, results / "studio")
    common = ["bench", "--preset", "smoke", "--scene", "studio", "--variant", "V1", "--variant", "V6", "--from-results",
              "--results", str(results), "--out", str(tmp_path / "runs")]
    result = CliRunner().invoke(app, [*common, "--seed", "0..4"])
    assert result.exit_code == 0, result.output
    paired = pd.read_csv(tmp_path / "runs" / "bench_smoke-from-results" / "paired.csv")
    assert paired[(paired["reference"] == "V1") & (paired["method"] == "V6")].iloc[0]["n_pairs"] == 5
    reversed_range = CliRunner().invoke(app, [*common, "--seed", "4..0"])
    assert reversed_range.exit_code != 0 and "lower seed first" in reversed_range.output
    with_oracle = CliRunner().invoke(app, [*common, "--seed", "0", "--oracle"])  # reading only: nothing to capture
    assert with_oracle.exit_code != 0 and "scanfleet bench --oracle" in with_oracle.output


def test_compare_cells_pairs_a_tuning_sweeps_cells_with_the_default_ones(tmp_path):
    """bench/compare_cells.py on the committed cells: ACAMS with min_incompleteness 0.3 against its default on studio
    (bench/RESULTS.md quotes these figures); an empty folder is a clear error."""
    repo = Path(__file__).resolve().parents[2]
    script = repo / "bench" / "compare_cells.py"
    tuned = repo / "bench" / "results_tuning" / "acams_min_incompleteness_0.3" / "studio" / "ACAMS"
    done = subprocess.run([sys.executable, str(script), str(repo / "bench" / "results_before_paper_cadence" / "studio" / "ACAMS"), str(tuned),
                           "--since", "2026-12-18T13:00"], capture_output=True, text=True, cwd=repo, check=True)
    assert "seeds [0, 1, 2, 3, 4]" in done.stdout
    assert "| refined PSNR (dB) | 28.35 ± 0.84 | +0.27 ± 0.81 |" in done.stdout
    assert "| recall | 0.960 ± 0.009 | +0.002 ± 0.007 |" in done.stdout
    failed = subprocess.run([sys.executable, str(script), str(tmp_path), str(tuned)], capture_output=True, text=True, cwd=repo)
    assert failed.returncode != 0 and "no results cell in" in failed.stderr


def test_shared_parts_counts_robots_given_fewer_tasks_of_their_mode_than_they_reach():
    """bench/bench_shared_parts.py: a robot alone in its part takes every task of its mode it reaches (not sharing);
    two explorers that reach the same 10 tasks and split them share; an iteration without a modes table is skipped."""
    import importlib.util
    from types import SimpleNamespace

    import pyarrow as pa

    script = Path(__file__).resolve().parents[2] / "bench" / "bench_shared_parts.py"
    spec = importlib.util.spec_from_file_location("bench_shared_parts", script)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)

    def outputs(**tables):
        return SimpleNamespace(hashes=dict.fromkeys(tables, "h"), table=lambda name: tables[name])

    modes = pa.table({"robot": [0, 1, 2], "mode": ["exploration", "exploration", "reconstruction"],
                      "n_exp_local": [10, 10, 4], "n_rec_local": [0, 0, 3]})
    assignment = pa.table({"task_id": list(range(13)), "robot": [0] * 6 + [1] * 4 + [2] * 3})
    stored = {(0, "assign_modes"): outputs(modes=modes), (0, "cluster"): outputs(assignment=assignment),
              (1, "cluster"): outputs(assignment=assignment)}
    run = SimpleNamespace(iterations=lambda: [0, 1], store=SimpleNamespace(outputs=lambda it, stage: stored.get((it, stage))))
    assert module.shared_robot_iterations(run) == (2, 3)


def test_ablation_steps_prints_table_one_and_pairs_each_step_on_shared_seeds(tmp_path):
    """bench/ablation_steps.py on house's committed cells gives the figures bench/RESULTS.md quotes (V5 and V6 identical
    on every seed); a step whose methods share one seed is left out with a note; a missing folder is a clear error."""
    repo = Path(__file__).resolve().parents[2]
    script = repo / "bench" / "ablation_steps.py"
    done = subprocess.run([sys.executable, str(script), str(repo / "bench" / "results_before_paper_cadence" / "house"), "--since",
                           "2026-12-18T09:00"], capture_output=True, text=True, cwd=repo, check=True)
    assert "| V1 | 5 | 23.62 ± 1.28 | 0.757 ± 0.088 |" in done.stdout
    assert "| V6 - V5 | the improved K-means | 5 | +0.00 ± 0.00 | +0.000 ± 0.000 |" in done.stdout
    assert "| V6 - V2 | the semantic half (V4-V6 together) | 5 | -0.63 ± 1.41 | **-0.060 ± 0.050** |" in done.stdout

    import shutil
    scene = tmp_path / "house"
    for method in ("V1", "V2"):
        (scene / method).mkdir(parents=True)
    for cell in sorted((repo / "bench" / "results_before_paper_cadence" / "house" / "V1").glob("*-s[01]-*.csv")):
        shutil.copy(cell, scene / "V1")
    for cell in sorted((repo / "bench" / "results_before_paper_cadence" / "house" / "V2").glob("*-s0-*.csv")):
        shutil.copy(cell, scene / "V2")
    partial = subprocess.run([sys.executable, str(script), str(scene)], capture_output=True, text=True, cwd=repo, check=True)
    assert "left out: V2 - V1: 1 shared seed(s); a paired interval needs two" in partial.stdout
    assert "| V1 | 2 |" in partial.stdout and "| V2 | 1 |" in partial.stdout
    missing = subprocess.run([sys.executable, str(script), str(tmp_path / "nowhere")], capture_output=True, text=True, cwd=repo)
    assert missing.returncode != 0 and "is not a folder" in missing.stderr


def test_target_table_prints_the_full_methods_paired_differences_per_scene(tmp_path):
    """bench/target_table.py on studio's committed report gives the row bench/RESULTS.md quotes (bold where the paired
    interval excludes zero); a method without runs reads n/a; a missing runs.csv is a clear error."""
    repo = Path(__file__).resolve().parents[2]
    script = repo / "bench" / "target_table.py"
    runs = repo / "bench" / "results" / "studio_ceiling" / "runs.csv"
    done = subprocess.run([sys.executable, str(script), str(runs), "--method", "V6", "--method", "V9"],
                          capture_output=True, text=True, cwd=repo, check=True)
    assert "| difference | studio recall | studio PSNR (dB) |" in done.stdout
    assert "| V6 - V1 | **+0.033 ± 0.007** | +0.42 ± 0.61 |" in done.stdout
    assert "| V9 - ACAMS | n/a | n/a |" in done.stdout
    missing = subprocess.run([sys.executable, str(script), str(tmp_path / "runs.csv")], capture_output=True, text=True, cwd=repo)
    assert missing.returncode != 0 and "no such runs.csv" in missing.stderr


def test_the_bench_cluster_starts_without_a_port_warning_while_port_8787_is_taken():
    """Two benches at once (or the tests beside one): the second's scheduler takes a free HTTP port, silently."""
    import socket
    import warnings

    from distributed import LocalCluster

    holder = socket.socket()
    try:
        holder.bind(("", 8787))
        holder.listen()
    except OSError:
        pass  # something already holds it: the case under test
    kwargs = {**bench.dask_task_runner(n_workers=1).cluster_kwargs, "processes": False}
    kwargs.pop("env")  # the worker processes' environment; in-process workers take none
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        cluster = LocalCluster(**kwargs)
        port = cluster.scheduler.http_server.port
        cluster.close()
    holder.close()
    assert port != 8787 and not [w for w in caught if "already in use" in str(w.message)]
