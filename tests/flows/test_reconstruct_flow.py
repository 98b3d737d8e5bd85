"""Smoke run of the whole flow on the tiny scene, caching, and bad input."""

import json

import pyarrow.parquet as pq
import pytest

from scanfleet.configure import build_config
from scanfleet.errors import ConfigError, InputError
from scanfleet.metrics import metrics_dict
from scanfleet.run.pipeline import run_reconstruction


def _timings(run_dir):
    rows = []
    for path in sorted(run_dir.glob("iter_*/timings.parquet")):
        rows += pq.read_table(path).to_pylist()
    return rows


def test_prefect_flow_smoke_run_writes_every_artifact_and_reruns_from_cache(tmp_path):
    from scanfleet.flows.reconstruct import reconstruct_flow

    cfg = build_config("smoke")
    result = reconstruct_flow(cfg.to_dict(), str(tmp_path), None, False, False)
    run_dir = tmp_path / result["run_id"]
    manifest = json.loads((run_dir / "manifest.json").read_text())
    assert manifest["status"] == "complete" and manifest["config"] == cfg.to_dict()
    assert "open3d-cpu" in manifest["versions"] or "open3d" in manifest["versions"]
    for stage, artifacts in {"ingest": ["frames", "viewpoints"], "update_tsdf": ["tsdf_voxels", "occupancy_cells"]}.items():
        for artifact in artifacts:
            table = pq.read_table(run_dir / "iter_0000" / stage / f"{artifact}.parquet")
            assert table.num_rows > 0
    frames = pq.read_table(run_dir / "iter_0000" / "ingest" / "frames.parquet")
    assert frames.schema.field("depth_png").metadata[b"unit"] == b"mm"
    for name in ("metrics.parquet", "tsdf_mesh.ply", "occupancy_topdown.png", "mesh_vertices.parquet"):
        assert (run_dir / "final" / name).is_file()
    metrics = metrics_dict(pq.read_table(run_dir / "final" / "metrics.parquet"))
    assert 0 < metrics["recall"] <= 1 and metrics["accuracy_cm"] < 20
    assert all(not row["cache_hit"] for row in _timings(run_dir))

    again = reconstruct_flow(cfg.to_dict(), str(tmp_path), None, False, False)
    assert again["stages_recomputed"] == 0 and again["metrics"] == result["metrics"]  # T_GP too: the stored times
    assert all(row["cache_hit"] for row in _timings(run_dir))


def test_changing_one_stage_config_recomputes_only_that_stage(tmp_path):
    base = build_config("smoke", overrides={"capture.view_budget": 24, "gaussians.enabled": False})
    first = run_reconstruction(base, tmp_path, progress=False)
    changed = build_config("smoke", overrides={"capture.view_budget": 24, "gaussians.enabled": False, "tsdf.voxel_size": 0.06})
    second = run_reconstruction(changed, tmp_path, progress=False)
    assert second.run_id != first.run_id
    rows = [r for r in _timings(second.run_dir) if not r["stage"].startswith("T_")]
    # the planner reads only the occupancy grid, which a TSDF setting does not change: its plans are reused;
    # the segmentation fuses onto the TSDF surface, so it depends on the TSDF and is recomputed
    assert {r["stage"] for r in rows if r["cache_hit"]} == {"ingest", "generate_tasks", "assign_modes", "cluster", "plan_paths"}
    assert {r["stage"] for r in rows if not r["cache_hit"]} == {"update_tsdf", "segment"}


def test_unknown_scene_is_a_clear_error_and_writes_nothing(tmp_path):
    with pytest.raises(InputError, match="unknown scene 'atlantis'.*studio"):
        run_reconstruction(build_config("smoke", overrides={"scene": "atlantis"}), tmp_path, progress=False)
    assert not list(tmp_path.iterdir())


def test_bad_trajectory_fails_before_any_stage_is_done(tmp_path):
    bad = tmp_path / "traj.csv"
    bad.write_text("robot,x,y\n0,1,1\n")
    cfg = build_config("smoke", overrides={"capture.source": "trajectory", "capture.trajectory": str(bad)})
    with pytest.raises(InputError, match="missing z, yaw, pitch"):
        run_reconstruction(cfg, tmp_path / "runs", progress=False)
    assert not list((tmp_path / "runs").glob("*/iter_*/*/_done.json"))


def test_empty_mesh_is_a_clear_error(tmp_path):
    empty = tmp_path / "empty.ply"
    empty.write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\n"
                     "element face 0\nproperty list uchar int vertex_indices\nend_header\n")
    with pytest.raises(InputError, match="empty|no triangles"):
        run_reconstruction(build_config("smoke", overrides={"scene": str(empty)}), tmp_path / "runs", progress=False)


def test_missing_trajectory_option_is_a_config_error():
    with pytest.raises(ConfigError, match="capture.trajectory"):
        build_config("smoke", overrides={"capture.source": "trajectory"})


def test_changing_the_gaussian_training_recomputes_only_the_gaussian_branch(tmp_path):
    # V1's planner reads only the occupancy grid; past 30 frames, so a pruning pass runs
    once = {"capture.view_budget": 40, "variant": "V1", "prune.cadence": "iteration"}  # the prune stage in the DAG
    base = build_config("smoke", overrides=once)
    run_reconstruction(base, tmp_path, progress=False)
    changed = build_config("smoke", overrides={**once, "gaussians.steps": 10})
    second = run_reconstruction(changed, tmp_path, progress=False)
    rows = [r for r in _timings(second.run_dir) if not r["stage"].startswith("T_")]
    # S for the segmentation is H_occ, which the 3DGS map's losses fill
    assert {r["stage"] for r in rows if r["cache_hit"]} == {"ingest", "update_tsdf", "generate_tasks", "assign_modes", "cluster",
                                                            "plan_paths"}
    assert {r["stage"] for r in rows if not r["cache_hit"]} == {"update_gaussians", "prune", "segment"}
    # V6's reconstruction tasks read the surface uncertainty U_gs, so its planner follows the 3DGS map
    v6 = build_config("smoke", overrides={"capture.view_budget": 40, "variant": "V6", "gaussians.steps": 10})
    run_reconstruction(v6, tmp_path, progress=False)
    v6_changed = build_config("smoke", overrides={"capture.view_budget": 40, "variant": "V6", "gaussians.steps": 12})
    third = run_reconstruction(v6_changed, tmp_path, progress=False)
    rows = [r for r in _timings(third.run_dir) if not r["stage"].startswith("T_")]
    assert {r["stage"] for r in rows if r["cache_hit"]} == {"ingest", "update_tsdf"}


def test_full_method_v6_smoke_run_makes_reconstruction_tasks_modes_and_smooth_paths(tmp_path):
    cfg = build_config("smoke", overrides={"variant": "V6", "capture.view_budget": 60})
    assert cfg.paths.trajectory_backend == "bspline" and cfg.tasks.use_pitch and cfg.recon_tasks.source == "semantic"
    summary = run_reconstruction(cfg, tmp_path, progress=False)
    store_dirs = sorted(summary.run_dir.glob("iter_*"))
    kinds, modes_seen = set(), set()
    for it_dir in store_dirs:
        tasks = pq.read_table(it_dir / "generate_tasks" / "tasks.parquet")
        kinds |= set(tasks["kind"].to_pylist())
        modes_seen |= set(pq.read_table(it_dir / "assign_modes" / "modes.parquet")["mode"].to_pylist())  # its own stage
    assert "reconstruction" in kinds and "exploration" in kinds
    assert modes_seen, "the mode assignment wrote no modes"
    assert (store_dirs[-1] / "generate_tasks" / "pois.parquet").is_file()
    assert summary.metrics["views"] <= 60 and summary.metrics["psnr_db"] > 0


def test_the_prefect_executor_hands_stage_arguments_over_without_walking_them():
    """Prefect walked every field of a stage's arguments looking for futures while the stage beside it changed the
    maps: 'dictionary changed size during iteration' in the smoke flow under load. A mapping that fails whenever it
    is walked stands for that here; the stage gets the very objects it was given."""
    from dataclasses import dataclass, field

    from prefect import flow

    from scanfleet.flows.reconstruct import PrefectExecutor

    class Changing(dict):
        def items(self):
            raise RuntimeError("dictionary changed size during iteration")

    @dataclass
    class Context:
        maps: dict = field(default_factory=lambda: Changing(a=1))

    ctx = Context()

    @flow
    def one_stage() -> bool:
        got, n = PrefectExecutor().submit("stage", lambda c, n: (c, n), ctx, 3).result()
        return got is ctx and n == 3

    assert one_stage()


def test_the_final_refinement_changes_only_the_final_map_and_is_cached(tmp_path):
    base = build_config("smoke", overrides={"capture.view_budget": 24, "variant": "V1", "refine.steps": 0})
    first = run_reconstruction(base, tmp_path, progress=False)
    assert "psnr_online_db" not in first.metrics
    refined = build_config("smoke", overrides={"capture.view_budget": 24, "variant": "V1", "refine.steps": 60})
    second = run_reconstruction(refined, tmp_path, progress=False)
    # every iteration stage comes from the shared cache: the planner never sees the refined map
    assert all(r["cache_hit"] for r in _timings(second.run_dir) if not r["stage"].startswith("T_"))
    assert second.stages_recomputed == 1  # refine_gaussians alone
    last = max(second.run_dir.glob("iter_*"))
    assert (last / "refine_gaussians" / "gaussians.parquet").is_file()
    assert second.metrics["psnr_online_db"] == pytest.approx(first.metrics["psnr_db"])
    assert second.metrics["psnr_db"] > second.metrics["psnr_online_db"]
    assert run_reconstruction(refined, tmp_path, progress=False).stages_recomputed == 0


def test_pruning_every_30_frames_inside_the_update_replaces_the_prune_stage(tmp_path):
    """prune.cadence 'frames': no prune stage runs; update_gaussians prunes once per 30 frames of the run against that
    iteration's TSDF surface (its training log says how many it removed); the run id changes only with the setting."""
    from scanfleet.config import run_id_dict

    base = build_config("smoke", overrides={"capture.view_budget": 64, "variant": "V1", "refine.steps": 0,
                                            "prune.cadence": "iteration"})
    cfg = build_config("smoke", overrides={"capture.view_budget": 64, "variant": "V1", "refine.steps": 0})
    assert cfg.prune.cadence == "frames"  # the default, the paper's
    assert "cadence" not in run_id_dict(base)["prune"] and run_id_dict(cfg)["prune"]["cadence"] == "frames"
    result = run_reconstruction(cfg, tmp_path, progress=False)
    stages = {r["stage"] for r in _timings(result.run_dir)}
    assert "update_gaussians" in stages and "prune" not in stages
    assert not list(result.run_dir.glob("iter_*/prune"))
    logs = [pq.read_table(p).to_pandas() for p in sorted(result.run_dir.glob("iter_*/update_gaussians/training_log.parquet"))]
    surface_passes = sum(int((log["kind"] == "surface_prune").sum()) for log in logs)
    assert surface_passes == 64 // 30
    assert result.metrics["psnr_db"] > 10
