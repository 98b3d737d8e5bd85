"""Re-running part of a stored run: unchanged config reproduces it; a changed setting recomputes only downstream."""

import json

import pytest

from scanfleet.configure import build_config
from scanfleet.errors import InputError, StoreError
from scanfleet.run.pipeline import run_reconstruction
from scanfleet.run.rerun import rerun
from scanfleet.store import RunStore


@pytest.fixture(scope="module")
def parent(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs")
    cfg = build_config("smoke", overrides={"gaussians.enabled": False, "capture.view_budget": 40})
    return out, run_reconstruction(cfg, out, progress=False)


def test_rerun_with_unchanged_config_reproduces_the_stored_outputs(parent):
    out, summary = parent
    result = rerun(out, summary.run_id, 1, "cluster", {})
    stages = {r["stage"]: r["cache_hit"] for r in result["stages"] if not r["stage"].startswith("T_")}
    assert stages == {"cluster": True, "plan_paths": True}
    assert result["diff"]["cluster"]["changed"] == [] and result["diff"]["plan_paths"]["changed"] == []
    manifest = json.loads((RunStore(out, result["run_id"]).manifest_path).read_text())
    assert manifest["parent"]["run_id"] == summary.run_id


def test_rerun_with_a_changed_setting_recomputes_only_that_stage_and_after(parent):
    out, summary = parent
    result = rerun(out, summary.run_id, 1, "cluster", {"cluster.n_init": 1, "cluster.seed": 7})
    stages = {r["stage"]: r["cache_hit"] for r in result["stages"] if not r["stage"].startswith("T_")}
    assert stages["cluster"] is False and "generate_tasks" not in stages  # upstream: taken as stored
    # plan_paths keys on the assignment's content: recomputed exactly when the new clustering changed it
    assignment_changed = "assignment" in result["diff"]["cluster"]["changed"]
    assert stages["plan_paths"] is (not assignment_changed)
    child = RunStore(out, result["run_id"])
    parent_store = RunStore(out, summary.run_id)
    for stage in ("ingest", "update_tsdf", "segment", "generate_tasks"):
        assert child.marker(1, stage)["outputs"] == parent_store.marker(1, stage)["outputs"]
    assert child.iterations() == [0, 1]


def test_rerun_errors_name_the_problem(parent):
    out, summary = parent
    with pytest.raises(InputError, match="choose one of"):
        rerun(out, summary.run_id, 1, "ingest", {})
    with pytest.raises(StoreError, match="has no iteration 99"):
        rerun(out, summary.run_id, 99, "cluster", {})
