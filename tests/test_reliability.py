"""Crash-safe resume, determinism, corruption and write failures (issue: reliability).

The short versions run in CI; `make test-all` runs the long ones (marked slow).
"""

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from scanfleet.configure import build_config
from scanfleet.errors import StoreError
from scanfleet.run.pipeline import default_run_id, run_reconstruction
from scanfleet.store import RunStore

SMOKE = {"capture.view_budget": 36}


MEASURED = ("planning_times",)  # wall-clock measurements: the only artifacts that differ between identical runs
TIMED_COLUMNS = {"training_log": "seconds"}  # logs whose other columns must match exactly


def _artifact_hashes(run_dir: Path) -> dict[str, str]:
    """Content hashes of every stage output and final table, but the measured planning times (and T_GP)."""
    import json

    from scanfleet.metrics import metrics_dict
    from scanfleet.store import sha256_file

    hashes = {}
    for marker in sorted(run_dir.glob("iter_*/*/_done.json")):
        for name, digest in json.loads(marker.read_text())["outputs"].items():
            if name in TIMED_COLUMNS:
                table = pq.read_table(marker.parent / f"{name}.parquet").drop([TIMED_COLUMNS[name]])
                digest = json.dumps(table.to_pydict(), sort_keys=True, default=str)
            if name not in MEASURED:
                hashes[f"{marker.parent.relative_to(run_dir)}/{name}"] = digest
    for path in sorted((run_dir / "final").glob("*.parquet")):
        if path.name == "metrics.parquet":
            values = metrics_dict(pq.read_table(path))
            values.pop("T_GP_s", None)
            hashes["final/metrics"] = json.dumps(values, sort_keys=True)
        else:
            hashes[f"final/{path.name}"] = sha256_file(path)
    return hashes


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("reference")
    summary = run_reconstruction(build_config("smoke", overrides=SMOKE), out, progress=False)
    return summary, _artifact_hashes(summary.run_dir)


def test_two_runs_with_the_same_seed_give_identical_artifacts(tmp_path, reference_run):
    summary, hashes = reference_run
    again = run_reconstruction(build_config("smoke", overrides=SMOKE), tmp_path, progress=False)
    assert _artifact_hashes(again.run_dir) == hashes
    assert {k: v for k, v in again.metrics.items() if k != "T_GP_s"} == {k: v for k, v in summary.metrics.items() if k != "T_GP_s"}


def _kill_and_resume(tmp_path: Path, delay: float) -> dict[str, str]:
    cfg = build_config("smoke", overrides=SMOKE)
    run_id = default_run_id(cfg)
    args = [sys.executable, "-m", "scanfleet.cli", "run", "--preset", "smoke", "--no-prefect", "--out", str(tmp_path)]
    for key, value in SMOKE.items():
        args += ["--set", f"{key}={value}"]
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(delay)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    store = RunStore(tmp_path, run_id)
    if store.exists():
        resumed = run_reconstruction(cfg, tmp_path, run_id=run_id, resume=True, progress=False)
    else:  # killed before the manifest was written: a plain start
        resumed = run_reconstruction(cfg, tmp_path, progress=False)
    return _artifact_hashes(resumed.run_dir)


@pytest.mark.parametrize("seed", [1])
def test_sigkill_then_resume_gives_the_same_results(tmp_path, reference_run, seed):
    _, hashes = reference_run
    delay = random.Random(seed).uniform(3.0, 6.0)  # the import alone takes about 3 s
    assert _kill_and_resume(tmp_path, delay) == hashes


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(2, 10))
def test_sigkill_at_random_points_full(tmp_path, reference_run, seed):
    _, hashes = reference_run
    delay = random.Random(seed).uniform(2.0, 9.0)
    assert _kill_and_resume(tmp_path, delay) == hashes


def test_corrupt_parquet_of_a_finished_iteration_is_detected_and_recomputed(tmp_path, reference_run, caplog):
    _, hashes = reference_run
    cfg = build_config("smoke", overrides=SMOKE)
    summary = run_reconstruction(cfg, tmp_path, progress=False)
    victim = summary.run_dir / "iter_0001" / "update_tsdf" / "occupancy_cells.parquet"
    data = bytearray(victim.read_bytes())
    data[len(data) // 3] ^= 0x5A
    victim.unlink()  # hard-linked into the shared cache: give the run its own damaged copy
    victim.write_bytes(bytes(data))
    assert any("does not match" in p for p in RunStore(tmp_path, summary.run_id).verify())
    with pytest.raises(StoreError, match="does not match the hash"):
        RunStore(tmp_path, summary.run_id).outputs(1, "update_tsdf").table("occupancy_cells")
    resumed = run_reconstruction(cfg, tmp_path, run_id=summary.run_id, resume=True, progress=False)
    assert "recomputing that stage" in caplog.text
    assert _artifact_hashes(resumed.run_dir) == hashes


def test_write_failure_keeps_earlier_iterations_readable(tmp_path, monkeypatch):
    """Simulated full disk: the third stage write fails; the error surfaces and earlier stages stay valid."""
    import scanfleet.store as store_module

    real = store_module.atomic_write_bytes
    calls = {"n": 0}

    def failing(path, data):
        if path.suffix == ".parquet" and "iter_0001" in str(path):
            calls["n"] += 1
            raise OSError(28, "No space left on device")
        return real(path, data)

    monkeypatch.setattr(store_module, "atomic_write_bytes", failing)
    cfg = build_config("smoke", overrides=SMOKE)
    with pytest.raises(OSError, match="No space left"):
        run_reconstruction(cfg, tmp_path, progress=False)
    store = RunStore(tmp_path, default_run_id(cfg))
    assert store.verify() == []
    assert store.marker(0, "update_tsdf") is not None and store.marker(1, "ingest") is None
    assert pq.read_table(store.stage_dir(0, "ingest") / "frames.parquet").num_rows > 0
    monkeypatch.setattr(store_module, "atomic_write_bytes", real)
    resumed = run_reconstruction(cfg, tmp_path, run_id=store.run_id, resume=True, progress=False)
    assert resumed.stages_cached >= 2
