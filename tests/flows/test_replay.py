"""A simulated capture written to ROS bags and replayed gives the same frames and TSDF metrics."""

import numpy as np
import pytest

from scanfleet.config import apply_overrides
from scanfleet.configure import build_config
from scanfleet.datasets.bag_writer import write_bag
from scanfleet.errors import InputError
from scanfleet.frames import table_to_frames
from scanfleet.run.pipeline import run_reconstruction


def _frames(summary, store_cls):
    store = store_cls(summary.run_dir.parent, summary.run_id)
    frames = []
    for it in store.iterations():
        frames += table_to_frames(store.outputs(it, "ingest").table("frames"))
    return sorted(frames, key=lambda f: (f.time_ns, f.robot))


@pytest.fixture(scope="module")
def direct_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("direct")
    return run_reconstruction(build_config("smoke", overrides={"capture.view_budget": 24}), out, progress=False)


@pytest.mark.parametrize("fmt", ["ros1", "ros2-sqlite3", "ros2-mcap"])
def test_bag_round_trip_gives_the_same_frames_and_metrics(tmp_path, direct_run, fmt):
    from scanfleet.store import RunStore

    frames = _frames(direct_run, RunStore)
    bag = write_bag(frames, tmp_path / ("rec.bag" if fmt == "ros1" else "rec"), fmt)
    cfg = apply_overrides(build_config("smoke"), {
        "capture.source": "replay", "replay.paths": str(bag), "replay.robots_from_namespaces": True,
        "replay.frames_per_iteration": 12, "scene": "studio",
        "replay.keyframe_translation_m": 0.0, "replay.keyframe_rotation_deg": 0.0})  # every frame, to compare them all
    replayed = run_reconstruction(cfg, tmp_path / "runs", progress=False)
    back = _frames(replayed, RunStore)
    assert len(back) == len(frames)
    for a, b in zip(frames, back):
        assert a.robot == b.robot and a.time_ns == b.time_ns
        assert np.allclose(a.pose, b.pose, atol=1e-6)
        assert np.abs(a.depth - b.depth).max() <= 0.0011
        assert np.array_equal(a.rgb, b.rgb)
    for name in ("accuracy_cm", "completion_cm", "recall"):
        assert replayed.metrics[name] == pytest.approx(direct_run.metrics[name], rel=0.02, abs=0.05)


def test_replay_of_a_missing_path_is_a_clear_error(tmp_path):
    cfg = apply_overrides(build_config("smoke"), {"capture.source": "replay", "replay.paths": str(tmp_path / "none.bag")})
    with pytest.raises(InputError):
        run_reconstruction(cfg, tmp_path / "runs", progress=False)
