import os

import pyarrow as pa
import pytest

from scanfleet.errors import StoreError
from scanfleet.schema import make_table
from scanfleet.store import RunStore, atomic_write_bytes, run_stage


def _table(value: float) -> pa.Table:
    return make_table("metrics", {"name": ["x"], "value": [value], "unit": ["m"], "doc": [""]})


def test_atomic_write_leaves_old_file_on_failure(tmp_path, monkeypatch):
    path = tmp_path / "a.bin"
    atomic_write_bytes(path, b"old")

    def broken_replace(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", broken_replace)
    with pytest.raises(OSError):
        atomic_write_bytes(path, b"new")
    assert path.read_bytes() == b"old"
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_cache_hit_and_invalidation(tmp_path):
    store = RunStore(tmp_path, "run")
    calls = []

    def compute(v):
        def fn():
            calls.append(v)
            return {"metrics": _table(v)}, None
        return fn

    first = run_stage(store, 0, "stage", '{"a": 1}', "code1", {"in": "h"}, compute(1.0))
    again = run_stage(store, 0, "stage", '{"a": 1}', "code1", {"in": "h"}, compute(1.0))
    assert not first.cache_hit and again.cache_hit and calls == [1.0]
    assert again.table("metrics")["value"].to_pylist() == [1.0]
    changed = run_stage(store, 0, "stage", '{"a": 2}', "code1", {"in": "h"}, compute(2.0))
    assert not changed.cache_hit and calls == [1.0, 2.0]
    new_code = run_stage(store, 0, "stage", '{"a": 2}', "code2", {"in": "h"}, compute(3.0))
    new_input = run_stage(store, 0, "stage", '{"a": 2}', "code2", {"in": "h2"}, compute(4.0))
    assert not new_code.cache_hit and not new_input.cache_hit


def test_shared_cache_between_runs(tmp_path):
    a, b = RunStore(tmp_path, "a"), RunStore(tmp_path, "b")
    run_stage(a, 0, "s", "{}", "c", {}, lambda: ({"metrics": _table(1.0)}, None))
    reused = run_stage(b, 0, "s", "{}", "c", {}, lambda: pytest.fail("should come from the cache"))
    assert reused.cache_hit and reused.table("metrics")["value"].to_pylist() == [1.0]


def test_incomplete_stage_is_not_done_and_is_discarded(tmp_path):
    store = RunStore(tmp_path, "run")
    stage_dir = store.stage_dir(0, "s")
    stage_dir.mkdir(parents=True)
    (stage_dir / "metrics.parquet").write_bytes(b"half")
    assert store.marker(0, "s") is None
    assert store.discard_incomplete() == [stage_dir]
    assert not stage_dir.exists()


def test_corruption_is_detected(tmp_path):
    store = RunStore(tmp_path, "run")
    out = run_stage(store, 0, "s", "{}", "c", {}, lambda: ({"metrics": _table(1.0)}, None))
    path = out.directory / "metrics.parquet"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    os.unlink(path)  # the file is hard-linked into the cache; write a new inode
    path.write_bytes(bytes(data))
    assert store.verify() == [f"{path} does not match its recorded hash"]
    with pytest.raises(StoreError, match="does not match"):
        store.outputs(0, "s").table("metrics")


def test_schema_rejects_missing_columns():
    with pytest.raises(StoreError, match="missing columns"):
        make_table("metrics", {"name": ["x"]})
