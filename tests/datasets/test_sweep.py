"""The scripted sweep capture: stations in every room, each seen at several yaws and pitches."""

from __future__ import annotations

import numpy as np
import pytest

from scanfleet.config import CaptureConfig, RobotConfig
from scanfleet.datasets.scenes import load_scene
from scanfleet.datasets.simulator import sweep_trajectory
from scanfleet.errors import ConfigError


def _pitch_deg(poses: np.ndarray) -> np.ndarray:
    # camera z axis (optical axis) in the world; pitch is its elevation
    forward = poses[:, :3, 2]
    return np.degrees(np.arcsin(np.clip(forward[:, 2], -1, 1)))


def test_sweep_takes_every_pitch_at_every_yaw():
    scene = load_scene("studio")
    level = sweep_trajectory(scene, 2, CaptureConfig(view_budget=10_000, sweep_pitches_deg=(0.0,)), RobotConfig())
    pitched = sweep_trajectory(scene, 2, CaptureConfig(view_budget=10_000, sweep_pitches_deg=(-20.0, 0.0)), RobotConfig())
    assert len(pitched.poses) == 2 * len(level.poses)
    np.testing.assert_allclose(_pitch_deg(level.poses), 0.0, atol=1e-6)
    assert sorted(set(np.round(_pitch_deg(pitched.poses), 3))) == [-20.0, 0.0]
    # the same stations: positions of the pitched sweep are those of the level one, each twice
    np.testing.assert_allclose(np.unique(pitched.poses[:, :3, 3], axis=0), np.unique(level.poses[:, :3, 3], axis=0))


def test_sweep_pitches_are_validated():
    with pytest.raises(ConfigError, match="sweep_pitches_deg"):
        CaptureConfig(sweep_pitches_deg=()).validate()
    with pytest.raises(ConfigError, match="sweep_pitches_deg"):
        CaptureConfig(sweep_pitches_deg=(95.0,)).validate()
