"""Every notebook runs headless (nbclient, the venv's python3 kernel) on smoke runs and is stored without outputs."""

import os
import re
from pathlib import Path

import nbformat
import numpy as np
import pyarrow as pa
import pytest
from nbclient import NotebookClient

from scanfleet.configure import build_config
from scanfleet.inspect import Run
from scanfleet.run.pipeline import run_reconstruction
from scanfleet.store import RunStore

NOTEBOOKS = Path(__file__).resolve().parents[2] / "notebooks"
ALL_NOTEBOOKS = sorted(NOTEBOOKS.glob("*.ipynb"))


@pytest.fixture(scope="module")
def smoke_runs(tmp_path_factory):
    """Two smoke variants in one folder: the default capture (with planner artifacts in its last iteration, made up
    when the capture has no planner) and a scripted sweep with another TSDF voxel size (no planner artifacts)."""
    out = tmp_path_factory.mktemp("runs")
    base = {"capture.view_budget": 24}
    planned = run_reconstruction(build_config("smoke", overrides=base), out, progress=False)
    swept = run_reconstruction(build_config("smoke", overrides={**base, "capture.source": "sweep", "tsdf.voxel_size": 0.06}),
                               out, progress=False)
    last = planned.iterations - 1
    if "tasks" not in Run(out, planned.run_id).artifacts(last):
        _add_planner_artifacts(RunStore(out, planned.run_id), last)
    return out, planned.run_id, last, swept.run_id


def _add_planner_artifacts(store: RunStore, iteration: int) -> None:
    """Made-up frontiers, tasks, assignment, tours and trajectories, so the notebook's planner cells run too."""
    rng = np.random.default_rng(0)
    n = 4
    xy = rng.uniform(1.0, 5.0, size=(n, 2))
    tables = {
        "frontiers": pa.table({"cluster": np.repeat(np.arange(n), 3), "i": np.arange(3 * n, dtype=np.int32),
                               "j": np.zeros(3 * n, np.int32), "k": np.full(3 * n, 10, np.int32),
                               "x": np.repeat(xy[:, 0], 3).astype(np.float32), "y": np.repeat(xy[:, 1], 3).astype(np.float32),
                               "z": np.ones(3 * n, np.float32)}),
        "tasks": pa.table({"task_id": np.arange(n), "kind": ["exploration"] * n, "x": xy[:, 0], "y": xy[:, 1],
                           "z": np.ones(n), "yaw": rng.uniform(-3, 3, n), "pitch": np.zeros(n), "gain": np.ones(n),
                           "frontier_cluster": np.arange(n), "n_cells": np.full(n, 3, np.int32)}),
        "assignment": pa.table({"task_id": np.arange(n), "robot": np.array([0, 0, 1, 1], np.int32),
                                "cluster": np.array([0, 0, 1, 1], np.int32)}),
        "tours": pa.table({"robot": np.array([0, 0, 1, 1], np.int32), "order": np.array([0, 1, 0, 1], np.int32),
                           "task_id": np.arange(n), "cost_s": np.ones(n), "length_m": np.ones(n), "status": ["planned"] * n}),
        "trajectories": pa.table({"robot": np.array([0, 0, 1, 1], np.int32), "t_s": [0.0, 1.0, 0.0, 1.0],
                                  "x": xy[:, 0], "y": xy[:, 1], "z": np.ones(n), "yaw": np.zeros(n), "pitch": np.zeros(n)}),
    }
    store.write_stage(iteration, "plan", "test-planner-artifacts", tables, 0.01)


def _execute(path: Path, env: dict[str, str], cwd: Path) -> nbformat.NotebookNode:
    notebook = nbformat.read(path, as_version=4)
    saved = {key: os.environ.get(key) for key in env}
    os.environ.update(env)  # the kernel inherits this process's environment
    try:
        NotebookClient(notebook, kernel_name="python3", timeout=120, allow_errors=False,
                       resources={"metadata": {"path": str(cwd)}}).execute()
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
    return notebook


def _text(notebook: nbformat.NotebookNode) -> str:
    parts = []
    for cell in notebook.cells:
        for output in cell.get("outputs", []):
            parts.append(output.get("text", "") + str(output.get("data", {}).get("text/plain", "")))
    return "\n".join(parts)


def _images(notebook: nbformat.NotebookNode) -> int:
    return sum("image/png" in output.get("data", {}) for cell in notebook.cells for output in cell.get("outputs", []))


@pytest.mark.parametrize("path", ALL_NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_is_stored_without_outputs(path):
    notebook = nbformat.read(path, as_version=4)
    nbformat.validate(notebook)
    for cell in notebook.cells:
        if cell.cell_type == "code":
            assert cell.outputs == [] and cell.execution_count is None, f"{path.name} has stored outputs"


def test_inspect_run_notebook_with_and_without_planner_artifacts(smoke_runs, tmp_path):
    out, planned, last, swept = smoke_runs
    env = {"SCANFLEET_RUN": str(out / planned), "SCANFLEET_ITERATION": str(last)}
    executed = _execute(NOTEBOOKS / "01_inspect_run.ipynb", env, tmp_path)
    text = _text(executed)
    assert f"run {planned} (complete)" in text
    assert re.search(rf"planner artifacts in iteration {last}: frontiers, tasks, assignment, tours, trajectories", text)
    assert _images(executed) >= 6  # map, maps over the run, frames, planner, timings, known cells

    executed = _execute(NOTEBOOKS / "01_inspect_run.ipynb", {"SCANFLEET_RUN": str(out / swept), "SCANFLEET_ITERATION": "0"},
                        tmp_path)
    assert "planner artifacts in iteration 0: none" in _text(executed)


def test_compare_variants_notebook(smoke_runs, tmp_path):
    out = smoke_runs[0]
    executed = _execute(NOTEBOOKS / "02_compare_variants.ipynb", {"SCANFLEET_RUNS": str(out)}, tmp_path)
    text = _text(executed)
    assert "2 complete runs" in text and "tsdf.voxel_size" in text
    assert _images(executed) >= 3  # metrics, time per stage, curves


def _metric_rows(notebook: nbformat.NotebookNode) -> str:
    return next(str(o["data"]["text/plain"]) for cell in notebook.cells for o in cell.get("outputs", [])
                if "replay - direct" in str(o.get("data", {}).get("text/plain", "")))


def test_replay_bag_notebook_records_a_run_and_compares_paths(smoke_runs, tmp_path):
    out, planned = smoke_runs[0], smoke_runs[1]
    env = {"SCANFLEET_RUN": str(out / planned), "SCANFLEET_REPLAY_OUT": str(tmp_path / "replays")}
    executed = _execute(NOTEBOOKS / "03_replay_bag.ipynb", env, tmp_path)
    text = _text(executed)
    views = Run(out, planned).manifest["views_done"]
    assert f"recorded {views} frames of robots [0, 1]" in text and f"frames replayed: {views} of {views}" in text
    for name in ("direct run", "replay"):  # a bag round trip moves no pose
        found = re.search(rf"{name}: stored frame positions against the bag: (\d+) of (\d+) frames matched, max ([\d.]+) cm", text)
        assert found and found[1] == found[2] == str(views) and float(found[3]) < 0.01
    assert re.search(r"planned \(direct run\) vs recorded: [1-9]\d* recorded poses after a plan", text)
    assert re.search(r"planned \(replay\) vs recorded: \d+ recorded poses", text) and "path_error_max_cm" in text
    assert "accuracy_cm" in _metric_rows(executed)
    assert _images(executed) >= 2  # top-down paths, errors over time
    # the simulated robots drove their plans: every recorded pose after a plan lies on it
    from scanfleet.inspect import bag_trajectories, planned_vs_recorded

    bag = next((tmp_path / "replays" / "bags").glob("*.bag"))
    errors = planned_vs_recorded(Run(out, planned), bag_trajectories(bag))
    # the bag's odometry interpolates linearly between frames 0.4 s apart, so on the curved B-spline of V6 it cuts
    # the chords: millimetres off the planned path
    assert len(errors) and errors.path_error_m.max() < 0.01 and errors.error_m.max() < 0.05


def test_replay_bag_notebook_on_a_bag_alone(smoke_runs, tmp_path):
    """A ROS2 bag given by path, with no direct run and no ground truth: the replay alone."""
    from scanfleet.datasets.bag_writer import write_bag
    from scanfleet.frames import table_to_frames

    run = Run(smoke_runs[0], smoke_runs[1])
    frames = [f for it in run.iterations() for f in table_to_frames(run.table("frames", it))]
    bag = write_bag(frames, tmp_path / "tb", "ros2-mcap", odometry_rate_hz=20)
    env = {"SCANFLEET_BAG": str(bag), "SCANFLEET_REPLAY_OUT": str(tmp_path / "replays"), "SCANFLEET_FRAMES_PER_ITERATION": "8"}
    text = _text(_execute(NOTEBOOKS / "03_replay_bag.ipynb", env, tmp_path))
    assert "direct run: none" in text and f"replay: stored frame positions against the bag: {len(frames)} of {len(frames)}" in text
    assert "planned (direct run)" not in text and "planned (replay) vs recorded" in text
