"""Observable ground truth, held-out views and the run metrics built on them (smoke scene, coarse stations)."""

import numpy as np
import pytest

from scanfleet.configure import build_config
from scanfleet.datasets.scenes import box_room, load_scene
from scanfleet.evaluation.observable import (ObservableSettings, compute_observable, observable_ground_truth,
                                             reachable_stations)
from scanfleet.evaluation.views import config_held_out_views, held_out_views, nearest_training_distance

COARSE = ObservableSettings(station_spacing=1.0)


def test_every_face_of_an_empty_room_is_observable():
    room = box_room(4.0, 3.0)
    observable = compute_observable(room, COARSE, progress=False)
    assert observable.face_observable.all()
    assert len(observable.stations) >= 6


def test_observable_ground_truth_culls_hidden_faces_and_is_cached(tmp_path):
    scene = load_scene("tiny")
    first = observable_ground_truth(scene, COARSE, folder=tmp_path, progress=False)
    assert 0.5 < first.observable_fraction < 1.0  # tops of tall furniture, backs behind things
    cached = list(tmp_path.glob("observable-tiny-*.npz"))
    assert len(cached) == 1 and cached[0].with_suffix(".png").is_file()  # the top-down picture of what is culled
    again = observable_ground_truth(scene, COARSE, folder=tmp_path, progress=False)
    assert np.array_equal(first.face_observable, again.face_observable) and again.key == first.key
    short = observable_ground_truth(scene, ObservableSettings(station_spacing=1.0, max_range=1.0), folder=tmp_path,
                                    progress=False)
    assert short.key != first.key and short.face_observable.sum() < first.face_observable.sum()
    assert not (short.face_observable & ~first.face_observable).any()  # a shorter range sees a subset


def test_stations_stand_on_the_reachable_floor_at_camera_height():
    scene = load_scene("tiny")
    stations = reachable_stations(scene, COARSE)
    walk, origin = scene.traversable_map(0.05, COARSE.footprint_radius)
    cells = np.floor((stations[:, :2] - origin) / 0.05).astype(int)
    assert walk[cells[:, 0], cells[:, 1]].all()
    assert np.allclose(stations[:, 2], scene.floor_z + COARSE.camera_height)


def test_held_out_views_are_fixed_per_scene(tmp_path):
    scene = load_scene("tiny")
    config = build_config("default", overrides={"scene": "tiny"})
    assert config.metrics.n_test_views >= 100
    views = held_out_views(scene, 100, 1.0, 0.2, folder=tmp_path)
    assert views.shape == (100, 5)
    assert np.array_equal(views, held_out_views(scene, 100, 1.0, 0.2, folder=tmp_path))  # read back from the cache
    assert np.array_equal(views, held_out_views(scene, 100, 1.0, 0.2, folder=tmp_path / "elsewhere"))  # resampled: same
    assert np.array_equal(config_held_out_views(scene, config), config_held_out_views(
        scene, build_config("default", overrides={"scene": "tiny", "seed": 5})))  # the run's seed plays no part


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    from scanfleet.run.pipeline import run_reconstruction

    config = build_config("smoke", overrides={"gaussians.enabled": False})
    return config, run_reconstruction(config, tmp_path_factory.mktemp("runs"), progress=False)


def test_held_out_views_are_never_trained_on(smoke_run, caplog):
    from scanfleet.inspect import Run

    config, summary = smoke_run
    run = Run(summary.run_dir.parent, summary.run_id)
    trained = np.concatenate([np.stack([run.store.outputs(it, "ingest").table("viewpoints")[c].to_numpy()
                                        for c in ("x", "y", "z", "yaw", "pitch")], axis=1)
                              for it in range(summary.iterations)])
    views = config_held_out_views(load_scene(config.scene), config)
    distance = nearest_training_distance(views, trained)
    same_pose = [(np.abs(trained - v).max(axis=1) < 1e-6).any() for v in views]
    assert not any(same_pose)
    print(f"held-out views: nearest training pose {distance.min():.3f} m (median {np.median(distance):.2f} m) "
          f"over {len(views)} views and {len(trained)} training views")
    assert np.isfinite(distance).all()


def test_a_run_reports_exact_and_observable_metrics(smoke_run):
    _, summary = smoke_run
    m = summary.metrics
    for key in ("accuracy_cm", "accuracy_median_cm", "completion_cm", "recall", "precision", "recall_observable",
                "accuracy_observable_cm", "completion_observable_cm", "observable_area_share", "samples_per_m2"):
        assert key in m, key
    assert m["samples_per_m2"] == 200.0
    assert 0.5 < m["observable_area_share"] < 1.0
    assert m["recall_observable"] >= m["recall"]  # the culled faces are ones the robots cannot see
    assert m["accuracy_cm"] < 2.5  # exact distances at the smoke 5 cm TSDF


def test_scenes_export_writes_both_meshes(tmp_path):
    import open3d as o3d
    from typer.testing import CliRunner

    from scanfleet.cli import app

    result = CliRunner().invoke(app, ["scenes", "--export", "tiny", "--out", str(tmp_path)])
    assert result.exit_code == 0, result.output
    full = o3d.io.read_triangle_mesh(str(tmp_path / "tiny_gt.ply"))
    observable = o3d.io.read_triangle_mesh(str(tmp_path / "tiny_gt_observable.ply"))
    assert 0 < len(observable.triangles) < len(full.triangles)
    assert (tmp_path / "tiny_observable_topdown.png").is_file()


def test_quality_curve_from_stored_iterations_is_cached(smoke_run):
    from scanfleet.flows.curves import CURVE_COLUMNS, quality_curve

    _, summary = smoke_run
    curve = quality_curve(summary.run_dir.parent, summary.run_id, every_views=10)
    assert tuple(curve.column_names) == CURVE_COLUMNS
    frame = curve.to_pandas()
    assert list(frame["views"]) == sorted(frame["views"]) and frame["views"].iloc[-1] == summary.metrics["views"]
    assert frame["recall_observable"].iloc[-1] == pytest.approx(summary.metrics["recall_observable"], abs=1e-9)
    assert frame["psnr_db"].isna().all()  # 3DGS off in this run
    assert (summary.run_dir / "final" / "quality_curve.parquet").is_file()
    assert quality_curve(summary.run_dir.parent, summary.run_id, every_views=10).to_pandas().equals(frame)  # NaN-equal


def test_curve_arithmetic():
    from scanfleet.flows.curves import area_under_curve, curve_iterations, value_at_views

    assert curve_iterations([8, 40, 40, 40], 50) == [2, 3] and curve_iterations([8, 40, 40, 40], 40) == [1, 2, 3] and curve_iterations([30, 30], 100) == [1]
    curve = {"views": [100, 200], "recall_observable": [0.5, 1.0]}
    assert value_at_views(curve, 150, "recall_observable") == pytest.approx(0.75)
    assert value_at_views(curve, 400, "recall_observable") == 1.0 and np.isnan(value_at_views(curve, 50, "recall_observable"))
    # 0 -> 0.5 over 0..100 (area 25), 0.5 -> 1 over 100..200 (75), then 1.0 held to 400 (200): 300 / 400
    assert area_under_curve(curve, 400) == pytest.approx(0.75)


def test_oracle_ceilings_are_kept_in_the_cache_and_the_results_folder_and_divide_the_bench_values(tmp_path, monkeypatch):
    """Storage and lookup of ceilings (the captures themselves run in tests/flows/test_bench.py, on the bench's workers)."""
    import pandas as pd

    from scanfleet.flows import oracle
    from scanfleet.flows.bench import missing_ceilings, oracle_layouts, sweep_runs
    from scanfleet.flows.bench_report import add_ceiling_columns

    monkeypatch.setenv("SCANFLEET_CACHE_DIR", str(tmp_path / "cache"))
    quick = {"metrics.oracle_station_spacing": 2.0}
    config = build_config("smoke", overrides={"scene": "tiny", **quick})
    scene = load_scene("tiny")
    results = tmp_path / "results"
    runs = sweep_runs(["tiny"], ["V1", "V2"], [0], "smoke", overrides=quick)
    assert len(oracle_layouts(runs)) == 1 and len(missing_ceilings(runs, str(results))) == 1  # one layout, no ceiling
    assert oracle.captures_needed(config) == ("geometry", "image")
    assert oracle.stored_ceiling(scene, config, results_dir=results) is None
    # what oracle_ceiling writes after the geometry capture (one stored before the image capture has a PSNR of its own)
    oracle.keep_capture(scene, config, "geometry", None, results, {"recall_observable": 0.9, "psnr_db": 25.0, "views": 48.0})
    assert oracle.stored_ceiling(scene, config) is None and len(missing_ceilings(runs, str(results))) == 1
    assert oracle.stored_ceiling(scene, config, partial=True) == {"recall_observable": 0.9, "views": 48.0,
                                                                  "psnr_three_pitches_db": 25.0}
    per_run = pd.DataFrame([{"run_id": runs[0].run_id, "status": "complete", "recall_observable": 0.45, "psnr_db": 27.0}])
    assert add_ceiling_columns(per_run, runs[:1])  # recall against the geometry capture, no PSNR ceiling yet
    assert per_run.loc[0, "recall_observable_of_ceiling"] == pytest.approx(0.5) and "psnr_db_of_ceiling" not in per_run
    oracle.keep_capture(scene, config, "image", None, results, {"psnr_db": 30.0, "psnr_observable_db": 31.0, "views": 16.0})
    ceiling = {"recall_observable": 0.9, "views": 48.0, "psnr_three_pitches_db": 25.0, "psnr_db": 30.0,
               "psnr_observable_db": 31.0, "image_views": 16.0}
    assert oracle.stored_ceiling(scene, config) == ceiling and missing_ceilings(runs, str(results)) == []
    kept = sorted(p.name for p in (results / "tiny" / oracle.ORACLE_FOLDER).iterdir())
    assert len(kept) == 2 and kept[0].startswith("oracle-image-tiny-") and kept[1].startswith("oracle-tiny-")
    per_run = per_run[["run_id", "status", "recall_observable", "psnr_db"]].copy()
    assert add_ceiling_columns(per_run, runs[:1])
    assert per_run.loc[0, "psnr_db_of_ceiling"] == pytest.approx(0.9)

    # another machine: an empty cache and the committed results folder
    monkeypatch.setenv("SCANFLEET_CACHE_DIR", str(tmp_path / "other-cache"))
    assert oracle.stored_ceiling(scene, config) is None and len(missing_ceilings(runs, None)) == 1
    per_run = per_run[["run_id", "status", "recall_observable", "psnr_db"]].copy()
    assert not add_ceiling_columns(per_run.copy(), runs[:1])
    assert add_ceiling_columns(per_run, runs[:1], results)
    assert per_run.loc[0, "recall_observable_of_ceiling"] == pytest.approx(0.5)
    assert oracle.oracle_ceiling("tiny", config, tmp_path / "runs", progress=False, results_dir=results) == ceiling
    assert oracle.stored_ceiling(scene, config) == ceiling  # read from the results folder (no capture), cached here
    assert not (tmp_path / "runs").exists()
    # without a 3DGS map there is no PSNR to bound: the geometry capture is the whole ceiling
    no_splats = build_config("smoke", overrides={"scene": "tiny", **quick, "gaussians.enabled": False})
    assert oracle.captures_needed(no_splats) == ("geometry",)
    oracle.keep_capture(scene, no_splats, "geometry", None, None, {"recall_observable": 0.8, "views": 48.0})
    assert oracle.stored_ceiling(scene, no_splats) == {"recall_observable": 0.8, "views": 48.0}
    # the image capture: one pitch, the middle of the held-out views' range, within the robot's limits
    assert oracle.image_pitch_deg(config) == pytest.approx(-5.0)
    assert oracle.image_pitch_deg(build_config("smoke", overrides={"robot.pitch_min_deg": 0.0})) == pytest.approx(0.0)
    image_views = oracle.oracle_viewpoints(scene, config, "image")
    assert np.allclose(image_views[:, 4], np.radians(-5.0))
    assert 3 * len(image_views) == len(oracle.oracle_viewpoints(scene, config))
    assert oracle.oracle_key(scene, config, "image") != oracle.oracle_key(scene, config)
    with pytest.raises(ValueError, match="geometry, image"):
        oracle.oracle_key(scene, config, "everything")
    coarser = build_config("smoke", overrides={"scene": "tiny", **quick, "metrics.oracle_station_spacing": 3.0})
    assert oracle.oracle_key(scene, coarser) != oracle.oracle_key(scene, config)
    assert len(oracle.oracle_viewpoints(scene, coarser)) < len(oracle.oracle_viewpoints(scene, config))
    # the capture's update size changes its 3DGS map, so it is part of the ceiling's key and layout
    cadence = {**quick, "capture.views_per_iteration": oracle.ORACLE_VIEWS_PER_ITERATION + 10}
    assert oracle.oracle_key(scene, build_config("smoke", overrides={"scene": "tiny", **cadence})) != oracle.oracle_key(scene, config)
    assert len(oracle_layouts(runs + sweep_runs(["tiny"], ["V1"], [0], "smoke", overrides=cadence))) == 2
    # the runs' pruning cadence is not: a ceiling is captured pruning once per update, so both cadences share it
    once = build_config("smoke", overrides={"scene": "tiny", **quick, "prune.cadence": "iteration"})
    assert config.prune.cadence == "frames" and oracle.oracle_key(scene, once) == oracle.oracle_key(scene, config)
    assert oracle.oracle_key(scene, once, "image") == oracle.oracle_key(scene, config, "image")
    once_runs = sweep_runs(["tiny"], ["V1"], [0], "smoke", overrides={**quick, "prune.cadence": "iteration"})
    assert len(oracle_layouts(runs + once_runs)) == 1
    # the refinement (the ceiling's PSNR is the refined map's) and the runs' budget, which scales it, are in the key
    for changed in ({"refine.steps": 7}, {"capture.view_budget": 13}):
        other = build_config("smoke", overrides={"scene": "tiny", **quick, **changed})
        assert oracle.oracle_key(scene, other) != oracle.oracle_key(scene, config)
    assert oracle.oracle_refine_steps(1000, 2400, 600) == 4000 and oracle.oracle_refine_steps(1000, 300, 600) == 1000
    # the image capture trains no less than any run in all: 60 updates of 10 views (40 + 20 steps each) and 1000
    defaults = build_config("default", overrides={"scene": "tiny"})
    assert oracle.run_training_steps(defaults) == 60 * 60 + 1000
    # 288 views in updates of 50: five of 140 steps and one of 116 (38 views), so 3784 refinement steps make 4600
    assert oracle.image_refine_steps(defaults, 288) == 4600 - (5 * 140 + 116) == 3784
    assert oracle.image_refine_steps(defaults, 3000) == oracle.oracle_refine_steps(1000, 3000, 600) == 5000  # per frame
    assert oracle.oracle_key(scene, build_config("smoke", overrides={"scene": "tiny", **quick, "capture.views_per_iteration": 20}),
                             "image") != oracle.oracle_key(scene, config, "image")


def test_the_ceiling_table_counts_the_seeds_whose_layout_has_a_ceiling():
    """Ceilings arrive one layout at a time (hours each on a large scene): the table says over how many seeds."""
    import pandas as pd

    from scanfleet.flows.bench_report import _ceiling_table, aggregate

    per_run = pd.DataFrame({"scene": "studio", "method": "V6", "seed": [0, 1, 2], "status": "complete", "view_budget": 600,
                            "robots": 4, "recall_observable": [0.95, 0.96, 0.97],
                            "recall_observable_ceiling": [0.98, 0.99, np.nan],
                            "recall_observable_of_ceiling": [0.95 / 0.98, 0.96 / 0.99, np.nan]})
    summary = aggregate(per_run)
    assert summary.loc[0, "ceiling_seeds"] == 2 and summary.loc[0, "n_seeds"] == 3
    assert summary.loc[0, "recall_observable_ceiling_mean"] == pytest.approx(0.985)
    assert "| V6 | 2 of 3 | 0 of 3 |" in _ceiling_table(summary)


def test_the_geometry_capture_may_skip_the_3dgs_map_since_nothing_upstream_of_the_tsdf_reads_it():
    """The geometry capture (a fixed trajectory: its views are no stage's output) trains no 3DGS map."""
    from scanfleet.run import dag

    upstream, grown = {"update_tsdf"}, True
    while grown:
        sources = {source for source, target, _, _ in dag.edges() if target in upstream}
        grown = not sources <= upstream
        upstream |= sources
    assert upstream == {"ingest", "update_tsdf"}
