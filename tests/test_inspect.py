"""The reading API: listing runs, discovering stages and artifacts, verified loads, SQL across iterations."""

import json

import numpy as np
import pyarrow as pa
import pytest

from scanfleet.configure import build_config
from scanfleet.errors import StoreError
from scanfleet.inspect import Run, config_differences, list_runs, load_run, run_from_env
from scanfleet.run.pipeline import run_reconstruction
from scanfleet.store import RunStore


def _make_run(out_dir, run_id, created_at, iterations=3, status="complete", overrides=None):
    """A run written straight through the store, with a made-up planner stage that writes `tasks` and `viewpoints`."""
    store = RunStore(out_dir, run_id)
    config = build_config("smoke", overrides=overrides or {}).to_dict()
    store.write_manifest({"run_id": run_id, "created_at": created_at, "status": status, "seed": 0, "config": config,
                          "iterations_done": iterations, "views_done": 4 * iterations, "metrics": {"recall": 0.5}})
    for it in range(iterations):
        views = pa.table({"robot": pa.array([0, 1, 0, 1], pa.int32()), "x": [float(it)] * 4})
        store.write_stage(it, "ingest", f"{run_id}-ingest-{it}", {"viewpoints": views}, 0.1)
        tasks = {"task_id": pa.array(range(it + 1), pa.int64()), "gain": [1.0] * (it + 1)}
        if it == 2:
            tasks["kind"] = ["exploration"] * (it + 1)  # a column that appears later: schemas are merged
        store.write_stage(it, "plan", f"{run_id}-plan-{it}", {"tasks": pa.table(tasks), "next_viewpoints": views}, 0.2)
        store.write_timings(it, [{"iteration": it, "stage": "plan", "wall_s": 0.2, "cache_hit": False},
                                 {"iteration": it, "stage": "ingest", "wall_s": 0.1, "cache_hit": it > 0}])
    store.write_final_table("metrics", pa.table({"name": ["recall"], "value": [0.5], "unit": [""], "doc": [""]}))
    return Run(out_dir, run_id)


@pytest.fixture
def runs(tmp_path):
    older = _make_run(tmp_path, "older", "2026-01-01T00:00:00+00:00")
    newer = _make_run(tmp_path, "newer", "2026-02-01T00:00:00+00:00", iterations=2, status="running",
                      overrides={"tsdf.voxel_size": 0.06})
    return tmp_path, older, newer


def test_list_runs_newest_first_skipping_the_cache_and_folders_without_manifest(runs):
    out, _, _ = runs
    (out / "not-a-run").mkdir()
    (out / "broken").mkdir()
    (out / "broken" / "manifest.json").write_text("{not json")
    table = list_runs(out)
    assert list(table["run_id"]) == ["newer", "older", "broken"]
    assert list(table.columns[:8]) == ["run_id", "status", "scene", "robots", "preset", "seed", "iterations", "views"]
    row = table.set_index("run_id").loc["older"]
    assert (row["status"], row["scene"], row["robots"], row["preset"], row["iterations"]) == ("complete", "studio", 2, "smoke", 3)
    assert row["metrics"] == {"recall": 0.5}
    assert table.set_index("run_id").loc["broken", "status"] == "unreadable"
    assert list_runs(out / "nothing-here").empty


def test_stages_and_artifacts_are_discovered_from_markers_in_run_order(runs):
    _, run, _ = runs
    assert run.iterations() == [0, 1, 2]
    assert run.stages(0) == ["plan", "ingest"]  # the order of timings.parquet, not the alphabet
    assert run.artifacts(0, "plan") == ["next_viewpoints", "tasks"]
    assert run.artifacts(0) == ["next_viewpoints", "tasks", "viewpoints"]
    (run.store.iteration_dir(1) / "half_done").mkdir()  # a stage folder without a marker is not listed
    assert run.stages(1) == ["plan", "ingest"] and run.incomplete_stages(1) == ["half_done"]
    assert run.marker(2, "plan")["outputs"].keys() == {"tasks", "next_viewpoints"}


def test_table_frame_and_across_iterations(runs):
    _, run, _ = runs
    assert run.table("tasks", 1).num_rows == 2
    assert run.table("tasks", -1).num_rows == 3  # negative iterations count from the end
    assert list(run.frame("viewpoints", 0, stage="ingest")["robot"]) == [0, 1, 0, 1]
    tasks = run.across("tasks")
    assert tasks.column_names[0] == "iteration"
    assert tasks.column("iteration").to_pylist() == [0, 1, 1, 2, 2, 2]
    assert tasks.column("kind").to_pylist()[:3] == [None] * 3  # the column added in iteration 2
    assert run.across("tasks", iterations=[2]).num_rows == 3
    timings = run.timings()
    assert list(timings.columns) == ["iteration", "stage", "wall_s", "cache_hit"] and len(timings) == 6
    assert run.metrics().set_index("name").loc["recall", "value"] == 0.5
    assert run.final_tables() == ["metrics"]


def test_missing_things_are_clear_errors_that_name_what_exists(runs):
    out, run, _ = runs
    with pytest.raises(StoreError, match=r"no run 'nope'.*newer, older"):
        Run(out, "nope")
    with pytest.raises(StoreError, match=r"no iteration 7; it has iterations 0-2"):
        run.table("tasks", 7)
    with pytest.raises(StoreError, match=r"no artifact 'trajectories'; it has: next_viewpoints \(plan\), tasks \(plan\)"):
        run.table("trajectories", 0)
    with pytest.raises(StoreError, match=r"stage 'cluster' .* does not exist; completed stages: plan, ingest"):
        run.artifacts(0, "cluster")
    with pytest.raises(StoreError, match=r"stage 'ingest' .* has no artifact 'tasks'; it wrote: viewpoints"):
        run.table("tasks", 0, stage="ingest")
    with pytest.raises(StoreError, match=r"no iteration of run older has artifact 'gaussians'; artifacts: .*tasks"):
        run.across("gaussians")
    with pytest.raises(StoreError, match=r"no final table 'tsdf_mesh'; it has: metrics"):
        run.final_table("tsdf_mesh")


def test_an_artifact_written_by_two_stages_needs_a_stage(tmp_path):
    store = RunStore(tmp_path, "r")
    store.write_manifest({"run_id": "r", "created_at": "2026-01-01T00:00:00+00:00", "config": build_config("smoke").to_dict()})
    store.write_stage(0, "ingest", "a", {"viewpoints": pa.table({"x": [1.0]})}, 0.0)
    store.write_stage(0, "plan_views", "b", {"viewpoints": pa.table({"x": [2.0, 3.0]})}, 0.0)
    run = Run(tmp_path, "r")
    with pytest.raises(StoreError, match="written by stages ingest, plan_views; pass stage="):
        run.table("viewpoints", 0)
    assert run.table("viewpoints", 0, stage="plan_views").num_rows == 2
    assert run.across("viewpoints", stage="ingest").num_rows == 1
    assert run.sql("SELECT stage, count(*) AS n FROM viewpoints GROUP BY stage ORDER BY stage").to_dict("list") == \
        {"stage": ["ingest", "plan_views"], "n": [1, 2]}


def test_a_damaged_artifact_is_detected_by_table_and_sql(runs):
    _, run, _ = runs
    assert run.sql("SELECT count(*) AS n FROM tasks")["n"][0] == 6
    path = run.path("tasks", 1)
    path.write_bytes(path.read_bytes()[:-9] + b"corrupted")
    with pytest.raises(StoreError, match="does not match the hash"):
        run.table("tasks", 1)
    with pytest.raises(StoreError, match="does not match the hash"):
        run.sql("SELECT count(*) FROM tasks")
    assert run.sql("SELECT count(*) AS n FROM viewpoints")["n"][0] == 12  # other views are not held up


def test_sql_has_one_view_per_artifact_with_iteration_and_stage_columns(runs):
    _, run, _ = runs
    assert set(run.views()) == {"next_viewpoints", "tasks", "viewpoints", "timings", "final_metrics"}
    timings = run.sql("SELECT iteration, stage, wall_s FROM timings ORDER BY iteration, stage")
    assert list(timings.columns) == ["iteration", "stage", "wall_s"] and len(timings) == 6
    per_iteration = run.sql("SELECT iteration, stage, count(*) AS n FROM tasks GROUP BY ALL ORDER BY iteration")
    assert per_iteration.to_dict("list") == {"iteration": [0, 1, 2], "stage": ["plan"] * 3, "n": [1, 2, 3]}
    joined = run.sql("SELECT t.iteration, sum(t.wall_s) AS s FROM timings t JOIN tasks k USING (iteration) "
                     "GROUP BY ALL ORDER BY 1")
    assert len(joined) == 3
    assert run.sql("SELECT value FROM final_metrics WHERE name = 'recall'")["value"][0] == 0.5
    con = run.connection()
    assert con.execute("SELECT count(*) FROM viewpoints").fetchone()[0] == 12
    con.close()


def test_load_run_from_a_run_folder_an_out_folder_an_id_or_the_environment(runs, monkeypatch):
    out, older, _ = runs
    assert load_run(older.run_dir).run_id == "older"
    assert load_run(out).run_id == "newer"  # the newest by created_at
    assert load_run("older", out_dir=out).run_id == "older"
    assert load_run(None, out_dir=out).run_id == "newer"
    monkeypatch.setenv("SCANFLEET_RUN", str(older.run_dir))
    assert run_from_env().run_id == "older"
    with pytest.raises(StoreError, match="no runs under .*scanfleet run --preset smoke"):
        load_run(None, out_dir=out / "empty")


def test_polars_when_installed(runs):
    _, run, _ = runs
    try:
        import polars  # noqa: F401
    except ImportError:
        with pytest.raises(ImportError, match="pip install polars"):
            run.polars("tasks", 0)
        return
    assert run.polars("tasks").height == 6 and run.polars("tasks", 0).height == 1


def test_config_differences_shows_only_the_keys_that_differ(runs):
    _, older, newer = runs
    diff = config_differences([older, newer])
    assert list(diff.columns) == ["tsdf.voxel_size"]
    assert diff.loc["newer", "tsdf.voxel_size"] == 0.06


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs")
    config = build_config("smoke", overrides={"capture.view_budget": 12, "capture.source": "sweep"})
    summary = run_reconstruction(config, out, progress=False)
    return Run(out, summary.run_id), summary


def test_a_real_run_decodes_frames_and_rebuilds_the_occupancy_grid(smoke_run):
    run, summary = smoke_run
    assert run.status == "complete" and run.iterations() == list(range(summary.iterations))
    assert run.stages(0)[:2] == ["ingest", "update_tsdf"]  # then the planner's stages, when the capture has one
    frames = run.frames(0, limit=2)
    sensor = run.config["sensor"]
    assert len(frames) == 2 and frames[0].rgb.shape == (sensor["height"], sensor["width"], 3)
    assert frames[0].depth.dtype == np.float32 and frames[0].depth.max() > 0
    assert len(run.frames(0)) == run.table("frames", 0).num_rows
    grid = run.occupancy(-1)
    metrics = run.metrics().set_index("name")["value"]
    assert grid.counts()["occupied"] == metrics["occupancy_occupied_cells"]
    assert run.sql("SELECT count(*) AS n FROM frames")["n"][0] == summary.views
    stages = set(run.sql("SELECT DISTINCT stage FROM timings")["stage"])
    assert set(run.stages(0)) <= stages
    assert json.loads((run.run_dir / "manifest.json").read_text())["run_id"] == run.run_id
