"""The optional Rerun viewer: an observer the pipeline calls after each iteration, never needed by the core."""

import sys

import pytest
from typer.testing import CliRunner

from scanfleet.cli import app
from scanfleet.configure import build_config
from scanfleet.errors import InputError
from scanfleet.run.pipeline import run_reconstruction
from scanfleet.viewer import check_viewer

SMOKE = ["--preset", "smoke", "--no-prefect", "--set", "capture.view_budget=12"]


class Recorder:
    """An observer that keeps what each iteration handed it."""

    def __init__(self):
        self.calls = []

    def on_iteration(self, iteration, outputs, config):
        self.calls.append((iteration, sorted(outputs), {name: sorted(out.hashes) for name, out in outputs.items()}))


def test_the_pipeline_hands_each_iteration_s_stage_outputs_to_an_observer(tmp_path):
    observer = Recorder()
    summary = run_reconstruction(build_config("smoke", overrides={"capture.view_budget": 8}), tmp_path, progress=False,
                                 observer=observer)
    assert [c[0] for c in observer.calls] == list(range(summary.iterations))
    for _, stages, artifacts in observer.calls:
        assert {"ingest", "update_tsdf", "update_gaussians", "generate_tasks", "cluster", "plan_paths"} <= set(stages)
        assert "frames" in artifacts["ingest"] and "trajectories" in artifacts["plan_paths"]


def test_without_rerun_sdk_the_viewer_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "rerun", None)  # `import rerun` raises ImportError
    with pytest.raises(InputError, match=r"install scanfleet\[viewer\]"):
        check_viewer("rerun")
    runner = CliRunner()
    result = runner.invoke(app, ["run", *SMOKE, "--out", str(tmp_path), "--viewer", "rerun"])
    assert result.exit_code == 2 and "install scanfleet[viewer]" in result.output
    assert not any(tmp_path.iterdir())  # it failed before the run started
    bag = tmp_path / "x.bag"
    bag.write_bytes(b"")
    result = runner.invoke(app, ["replay", str(bag), "--out", str(tmp_path), "--no-prefect", "--viewer-save", str(tmp_path / "r.rrd")])
    assert result.exit_code == 2 and "install scanfleet[viewer]" in result.output
    check_viewer(None)  # no viewer asked for: nothing is imported


def test_an_unknown_viewer_names_the_choices():
    with pytest.raises(InputError, match="choose one of: rerun"):
        check_viewer("open3d")


def test_run_and_replay_with_the_rerun_viewer_write_recordings(tmp_path):
    pytest.importorskip("rerun", reason="rerun-sdk is not installed (the optional `viewer` extra)")
    from scanfleet.datasets.bag_writer import write_bag
    from scanfleet.frames import table_to_frames
    from scanfleet.inspect import load_run

    runner = CliRunner()
    rrd = tmp_path / "run.rrd"
    result = runner.invoke(app, ["run", *SMOKE, "--out", str(tmp_path / "runs"), "--viewer", "rerun", "--viewer-save", str(rrd)])
    assert result.exit_code == 0, result.output
    assert rrd.stat().st_size > 10_000
    paths = _entity_paths(rrd)
    if paths is not None:
        for expected in ("/world/robot0/camera", "/world/robot0/camera/rgb", "/world/robot1/camera/depth", "/world/robot0/path",
                         "/world/robot0/planned", "/world/robots", "/world/occupancy/occupied", "/world/tsdf/surface",
                         "/world/gaussians", "/world/frontiers", "/world/tasks"):
            assert expected in paths, f"{expected} not logged; logged: {sorted(paths)}"

    run = load_run(out_dir=tmp_path / "runs")
    frames = [f for it in run.iterations() for f in table_to_frames(run.table("frames", it))]
    bag = write_bag(frames, tmp_path / "rec.bag", "ros1")
    replay_rrd = tmp_path / "replay.rrd"
    result = runner.invoke(app, ["replay", str(bag), "--robots-from-namespaces", "--preset", "smoke", "--frames-per-iteration", "6",
                                 "--out", str(tmp_path / "runs"), "--no-prefect", "--viewer-save", str(replay_rrd)])
    assert result.exit_code == 0, result.output
    assert replay_rrd.stat().st_size > 10_000
    paths = _entity_paths(replay_rrd)
    if paths is not None:
        assert {"/world/robot0/camera/rgb", "/world/tsdf/surface", "/world/tasks"} <= paths


def _entity_paths(rrd):
    """Entity paths in an .rrd file, or None where this rerun-sdk has no reader."""
    try:
        from rerun.chunk import RrdReader
    except ImportError:
        return None
    return {str(p) for p in RrdReader(str(rrd)).store().schema().entity_paths()}
