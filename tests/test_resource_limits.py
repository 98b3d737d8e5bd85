"""Resource limits: the TSDF map-memory cap and the process-memory guard (scanfleet.limits).

The cap is checked before a frame changes the map, so reaching it leaves the map, and everything
already written to the run store, as it was.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pyarrow.parquet as pq
import pytest

import scanfleet.limits as limits
from scanfleet.config import TsdfConfig
from scanfleet.configure import build_config
from scanfleet.errors import ResourceLimitError
from scanfleet.frames import Frame
from scanfleet.geometry import Intrinsics, viewpoint_to_pose
from scanfleet.limits import (
    check_tsdf_capacity,
    grown_capacity,
    memory_guard,
    tsdf_block_bytes,
    tsdf_max_blocks,
)
from scanfleet.stages.tsdf import TsdfMap

INTR = Intrinsics.from_fov(48, 32, 90, 60)
SMALL = TsdfConfig(voxel_size=0.05, block_count=100)


def turning_frames(n: int = 8) -> list[Frame]:
    """A camera turning in place in front of walls 2-3 m away: each frame adds new blocks."""
    rng = np.random.default_rng(3)
    frames = []
    for i in range(n):
        pose = viewpoint_to_pose(0.0, 0.0, 1.0, 0.6 * i, 0.0)
        depth = np.full((INTR.height, INTR.width), 2.0 + 0.1 * (i % 5), np.float32)
        rgb = rng.integers(0, 256, (INTR.height, INTR.width, 3), dtype=np.uint8)
        frames.append(Frame(0, i * 100_000_000, pose, INTR, rgb, depth, frame_index=i))
    return frames


def _state(tsdf_map: TsdfMap):
    hashmap = tsdf_map.grid.hashmap()
    return (hashmap.size(), hashmap.capacity(), tsdf_map.frames_integrated, len(tsdf_map.touched_blocks),
            tsdf_map.to_table().to_pydict())


def test_bytes_per_block():
    assert tsdf_block_bytes(TsdfConfig(block_resolution=8)) == 12 * 512 + 136 == 6280
    assert tsdf_block_bytes(TsdfConfig(block_resolution=4)) == 12 * 64 + 136 == 904
    assert tsdf_block_bytes(TsdfConfig(block_resolution=16)) == 12 * 4096 + 136
    assert tsdf_max_blocks(SMALL, None) is None
    assert tsdf_max_blocks(SMALL, 10 * 6280 + 5) == 10


def test_measured_bytes_per_block_match_the_documented_figure():
    """RSS before/after a grid of 20,000 blocks at resolution 8, in a fresh process: within 10% of tsdf_block_bytes."""
    code = "import json, scanfleet.limits as l; print(json.dumps(l.measure_tsdf_block_bytes(8, 20000)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=300)
    measured = json.loads(out.stdout.strip().splitlines()[-1])
    expected = tsdf_block_bytes(TsdfConfig(block_resolution=8))
    assert abs(measured["total"] - expected) <= 0.10 * expected, measured
    assert measured["preallocate"] >= 0.9 * 12 * 512, measured  # Open3D zeroes the whole capacity up front


def test_growth_rule_matches_open3d(monkeypatch):
    """The check predicts Open3D's rehash: capacity stays while size + touched keys fit, else max(2 x capacity, size + touched)."""
    import open3d.core as o3c

    import scanfleet.stages.tsdf as tsdf_module

    seen = []
    real = tsdf_module.check_tsdf_capacity

    def spy(tsdf_map, max_bytes, incoming=None):
        hashmap = tsdf_map.grid.hashmap()
        seen.append((hashmap.capacity(), hashmap.size(), 0 if incoming is None else int(incoming.shape[0])))
        return real(tsdf_map, max_bytes, incoming)

    monkeypatch.setattr(tsdf_module, "check_tsdf_capacity", spy)
    tsdf_map = TsdfMap(SMALL)
    capacities = []
    for frame in turning_frames():
        tsdf_map.integrate(frame)
        capacities.append(tsdf_map.grid.hashmap().capacity())
    assert [grown_capacity(*s) for s in seen] == capacities
    assert len(set(capacities)) >= 3
    # a batch of keys that are all in the map already still grows it
    hashmap = tsdf_map.grid.hashmap()
    keys = tsdf_map.to_table()
    size, capacity = hashmap.size(), hashmap.capacity()
    present = np.unique(np.stack([keys["ix"].to_numpy(), keys["iy"].to_numpy(), keys["iz"].to_numpy()], 1) // SMALL.block_resolution, axis=0)
    hashmap.activate(o3c.Tensor(np.ascontiguousarray(np.repeat(present, capacity // len(present) + 1, axis=0)[: capacity], np.int32)))
    assert hashmap.size() == size and hashmap.capacity() == grown_capacity(capacity, size, capacity) > capacity


def test_tiny_cap_stops_with_a_clear_message_and_leaves_the_map_unchanged():
    cap = 700 * tsdf_block_bytes(SMALL)
    tsdf_map = TsdfMap(SMALL, max_map_bytes=cap)
    fused = 0
    with pytest.raises(ResourceLimitError) as err:
        for frame in turning_frames():
            before = _state(tsdf_map)
            tsdf_map.integrate(frame)
            fused += 1
    assert fused >= 1, "the cap should let the first frames in"
    message = str(err.value)
    assert "TSDF map memory cap reached" in message and "limits.max_map_mb" in message
    assert "tsdf.voxel_size" in message and f"{cap / limits.MB:,.1f} MB" in message
    assert "The map was not changed" in message
    assert _state(tsdf_map) == before  # nothing of the refused frame was fused
    hashmap = tsdf_map.grid.hashmap()
    assert hashmap.capacity() * tsdf_block_bytes(SMALL) <= cap


def test_preallocation_over_the_cap_is_refused_before_open3d_allocates(monkeypatch):
    import open3d as o3d

    def no_grid(*args, **kwargs):
        raise AssertionError("the grid must not be allocated")

    monkeypatch.setattr(o3d.t.geometry, "VoxelBlockGrid", no_grid)
    with pytest.raises(ResourceLimitError, match=r"tsdf.block_count = 40,000 .* Lower tsdf.block_count to at most 16,697"):
        TsdfMap(TsdfConfig(), max_map_bytes=100 * limits.MB)


def test_a_map_under_the_cap_is_unaffected():
    frames = turning_frames()
    free, capped = TsdfMap(SMALL), TsdfMap(SMALL, max_map_bytes=64 * limits.MB)
    for frame in frames:
        free.integrate(frame)
        capped.integrate(frame)
    assert free.to_table().equals(capped.to_table())
    assert free.to_table(only_touched=True).equals(capped.to_table(only_touched=True))
    a, b = free.extract_mesh(), capped.extract_mesh()
    assert np.array_equal(np.asarray(a.vertices), np.asarray(b.vertices))
    assert np.array_equal(np.asarray(a.triangles), np.asarray(b.triangles))
    check_tsdf_capacity(capped, 64 * limits.MB)  # and it says so


def test_restoring_snapshots_respects_the_cap():
    tsdf_map = TsdfMap(SMALL)
    for frame in turning_frames():
        tsdf_map.integrate(frame)
    snapshot = tsdf_map.to_table()
    restored = TsdfMap.from_tables([snapshot], SMALL, max_map_bytes=64 * limits.MB)
    assert restored.to_table().equals(snapshot)
    with pytest.raises(ResourceLimitError, match="limits.max_map_mb"):
        TsdfMap.from_tables([snapshot], SMALL, max_map_bytes=300 * tsdf_block_bytes(SMALL))


def test_pipeline_stops_at_the_cap_and_earlier_iterations_stay_readable(tmp_path, monkeypatch):
    """A smoke run whose map outgrows the cap in iteration 1: ResourceLimitError, iteration 0 intact, resume finishes."""
    import scanfleet.run.context as run_context
    import scanfleet.run.pipeline as pipeline
    from scanfleet.store import RunStore

    # one start view per robot, so that iteration 0 stays under the cap and iteration 1 crosses it
    cfg = build_config("smoke", overrides={"capture.view_budget": 36, "tsdf.block_count": 100, "capture.initial_spin_views": 1})
    cap = 2000 * tsdf_block_bytes(cfg.tsdf)  # iteration 0 grows the map to 864 blocks; the step to 1,728 needs 2,592 at once

    class CappedTsdfMap(TsdfMap):
        def __init__(self, tsdf_cfg, max_map_bytes=None):
            super().__init__(tsdf_cfg, max_map_bytes=cap if max_map_bytes is None else max_map_bytes)

    monkeypatch.setattr(run_context, "TsdfMap", CappedTsdfMap)
    with pytest.raises(ResourceLimitError, match="limits.max_map_mb"):
        pipeline.run_reconstruction(cfg, tmp_path, progress=False)
    store = RunStore(tmp_path, pipeline.default_run_id(cfg))
    assert store.verify() == []
    done = [it for it in store.iterations() if store.marker(it, "update_tsdf") is not None]
    assert done and done == list(range(len(done))), "the iterations before the cap are complete"
    failed = len(done)
    assert store.marker(failed, "update_tsdf") is None
    assert not any(p.suffix == ".parquet" for p in store.stage_dir(failed, "update_tsdf").glob("*")), "no partial outputs"
    for it in done:
        assert pq.read_table(store.stage_dir(it, "update_tsdf") / "tsdf_voxels.parquet").num_rows > 0
        assert store.outputs(it, "update_tsdf").table("tsdf_voxels").num_rows > 0
    monkeypatch.setattr(run_context, "TsdfMap", TsdfMap)  # a higher cap (here: none), then resume
    resumed = pipeline.run_reconstruction(cfg, tmp_path, run_id=store.run_id, resume=True, progress=False)
    assert resumed.stages_cached >= 2
    assert store.verify() == []


# -- the process guard ------------------------------------------------------------------------------


def test_memory_guard_under_the_cap_returns_the_rss():
    rss = memory_guard(1_000_000)
    assert 10 < rss < 1_000_000
    assert memory_guard(None) > 0 and memory_guard(0) > 0


def test_memory_guard_over_the_cap_raises_a_clear_error():
    with pytest.raises(ResourceLimitError) as err:
        memory_guard(1, what="after update_tsdf")
    message = str(err.value)
    assert "process memory cap reached after update_tsdf" in message
    assert "limits.max_rss_mb" in message and "1 MB" in message and "--resume" in message


def test_memory_guard_without_psutil_reads_proc(monkeypatch):
    psutil = pytest.importorskip("psutil")
    with_psutil = limits.current_rss_bytes()
    monkeypatch.setitem(sys.modules, "psutil", None)  # import psutil now fails
    from_proc = limits.current_rss_bytes()
    assert abs(from_proc - with_psutil) < 0.2 * with_psutil
    assert psutil is not None
