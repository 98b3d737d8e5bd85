"""Recorded robots with their own start transforms: [[replay.robots]] in a TOML file, --robot-start, the ICP checks,
and the chosen transforms in the manifest and a picture."""

from __future__ import annotations

import json

import numpy as np
import pytest

from scanfleet.config import apply_overrides, robots_with_cli_entries
from scanfleet.configure import build_config
from scanfleet.datasets.bag_config import BagConfig, Extrinsic, RobotBagConfig
from scanfleet.datasets.bag_writer import write_bag
from scanfleet.datasets.bags import StartTransformError
from scanfleet.errors import ConfigError
from scanfleet.frames import table_to_frames
from scanfleet.geometry import pose_from_translation_quat
from scanfleet.run.pipeline import run_reconstruction
from scanfleet.store import RunStore

# robot 0 powered on at (0.5, -0.3) turned 30 degrees, robot 1 at (-1, 2) turned -60 degrees (world <- odom)
STARTS = {0: (0.5, -0.3, 0.0, 30.0), 1: (-1.0, 2.0, 0.0, -60.0)}


def start_matrix(x, y, z, yaw_deg):
    half = np.radians(yaw_deg) / 2
    return pose_from_translation_quat(np.array([x, y, z]), np.array([np.cos(half), 0.0, 0.0, np.sin(half)]))


def run_frames(summary):
    store = RunStore(summary.run_dir.parent, summary.run_id)
    frames = []
    for it in store.iterations():
        frames += table_to_frames(store.outputs(it, "ingest").table("frames"))
    return sorted(frames, key=lambda f: (f.time_ns, f.robot)), store


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """A two-robot smoke run written as a ROS1 bag whose odometry starts at each robot's own power-on pose."""
    out = tmp_path_factory.mktemp("recording")
    direct = run_reconstruction(build_config("smoke", overrides={"capture.view_budget": 16}), out / "runs", progress=False)
    frames, _ = run_frames(direct)
    config = BagConfig(robots=tuple(RobotBagConfig(robot=r, namespace=f"/tb{r}", start=Extrinsic.from_matrix(start_matrix(*s)))
                                    for r, s in STARTS.items()))
    return frames, write_bag(frames, out / "two_robots.bag", "ros1", config=config)


def test_two_robot_bag_replays_with_start_transforms_from_a_toml_file(tmp_path, recording):
    frames, bag = recording
    toml = tmp_path / "replay.toml"
    x, y, z, yaw = STARTS[1]
    q = pose_from_translation_quat(np.zeros(3), np.array([np.cos(np.radians(yaw) / 2), 0, 0, np.sin(np.radians(yaw) / 2)]))
    from scanfleet.geometry import pose_to_translation_quat

    _, quat = pose_to_translation_quat(q)
    toml.write_text(f"""
[replay]
robots_from_namespaces = true
frames_per_iteration = 8
keyframe_translation_m = 0.0   # every frame, to compare them all with the recording
keyframe_rotation_deg = 0.0

[[replay.robots]]
namespace = "/tb0"
start = [{', '.join(str(v) for v in STARTS[0])}]   # x, y, z, yaw_deg

[[replay.robots]]
namespace = "/tb1"
start = [{x}, {y}, {z}, {', '.join(repr(float(v)) for v in quat)}]   # tx, ty, tz, qw, qx, qy, qz
""")
    cfg = build_config("smoke", str(toml), {"capture.source": "replay", "replay.paths": str(bag), "scene": "studio"})
    assert [r.namespace for r in cfg.replay.robots] == ["/tb0", "/tb1"]
    replayed = run_reconstruction(cfg, tmp_path / "runs", progress=False)
    back, store = run_frames(replayed)
    assert len(back) == len(frames)
    for a, b in zip(frames, back):
        assert a.robot == b.robot and np.allclose(a.pose, b.pose, atol=1e-5)  # in the world, as recorded
    manifest = store.read_manifest()
    chosen = {r["robot"]: r for r in manifest["replay_start_transforms"]}
    assert {r: c["source"] for r, c in chosen.items()} == {0: "config", 1: "config"}
    np.testing.assert_allclose(start_matrix(*STARTS[0])[:3, 3], chosen[0]["start"][:3], atol=1e-9)
    assert (store.final_dir / "replay_start_transforms.png").stat().st_size > 10_000
    assert json.loads(json.dumps(manifest["config"]["replay"]["robots"]))[1]["namespace"] == "/tb1"


def test_without_start_transforms_the_robots_stay_in_their_odometry_frames(tmp_path, recording):
    frames, bag = recording
    cfg = apply_overrides(build_config("smoke"), {"capture.source": "replay", "replay.paths": str(bag),
                                                  "replay.robots_from_namespaces": True, "scene": ""})
    from scanfleet.run.captures import build_capture

    capture = build_capture(cfg)
    sources = {r["robot"]: r["source"] for r in capture.start_transforms}
    assert sources == {0: "default (identity)", 1: "default (identity)"}
    first = {f.robot: f for f in reversed(frames)}
    replay_first = {f.robot: f for f in reversed([f for g in capture.groups for f in g])}
    for r in (0, 1):  # the recorded pose is start @ odometry pose
        assert np.allclose(start_matrix(*STARTS[r]) @ replay_first[r].pose, first[r].pose, atol=1e-5)


def test_a_poor_icp_alignment_stops_the_replay_with_what_to_pass(tmp_path, recording):
    _, bag = recording
    cfg = apply_overrides(build_config("smoke"), {"capture.source": "replay", "replay.paths": str(bag),
                                                  "replay.robots_from_namespaces": True, "replay.estimate_start_transforms": True,
                                                  "scene": ""})
    with pytest.raises(StartTransformError) as info:
        run_reconstruction(cfg, tmp_path / "runs", progress=False)
    message = str(info.value)
    assert "not trustworthy" in message and "robot 1 (/tb1)" in message
    assert "[[replay.robots]]" in message and "--robot-start /tb1=" in message


def test_command_line_robot_entries():
    base = build_config("smoke").replay.robots
    entries = robots_with_cli_entries(base, ["/tb1=2.0,0.5,0,90", "/tb0=0,0,0,1,0,0,0"], ["/tb1=0.1,0,0,0.5,-0.5,0.5,-0.5"])
    cfg = apply_overrides(build_config("smoke"), {"replay.robots": entries})
    by_ns = {r.namespace: r for r in cfg.replay.robots}
    assert by_ns["/tb1"].start == (2.0, 0.5, 0.0, 90.0) and by_ns["/tb1"].t265_to_camera[0] == 0.1
    np.testing.assert_allclose(by_ns["/tb1"].start_matrix(), start_matrix(2.0, 0.5, 0.0, 90.0), atol=1e-12)
    with pytest.raises(ConfigError, match="NAMESPACE=numbers"):
        robots_with_cli_entries(base, ["2.0,0.5,0,90"], [])
    with pytest.raises(ConfigError, match="7 numbers"):
        apply_overrides(build_config("smoke"), {"replay.robots": [{"namespace": "/tb0", "start": [1.0, 2.0]}]})
    with pytest.raises(ConfigError, match="unknown key 'strat'"):
        apply_overrides(build_config("smoke"), {"replay.robots": [{"namespace": "/tb0", "strat": [1.0, 2.0, 0, 0]}]})
