"""The ablation variants V1-V6: their compositions, config overrides, and one planning iteration of each."""

import numpy as np
import pyarrow as pa
import pytest

from scanfleet.config import EsdfConfig, OccupancyConfig, PlanningConfig, RobotConfig, RunConfig, SensorConfig
from scanfleet.errors import ConfigError
from scanfleet.config import MethodConfig
from scanfleet.stages.occupancy import FREE, OCCUPIED, UNKNOWN, OccupancyGrid
from scanfleet.stages.paths import TRAJECTORY_BACKENDS
from scanfleet.variants import (
    BASELINES, DEFAULT_VARIANT, VARIANTS, SurfaceInputs, apply_method_overrides, get_variant, plan_variant_iteration,
)

RES = 0.1
ROBOT = RobotConfig()
SENSOR = SensorConfig()
ABLATION = {n: v for n, v in VARIANTS.items() if n not in BASELINES}


def test_the_six_variants_and_what_each_composes():
    assert list(ABLATION) == ["V1", "V2", "V3", "V4", "V5", "V6"] and DEFAULT_VARIANT == "V6"
    assert [v.run_overrides["tasks.use_pitch"] for v in ABLATION.values()] == [False, True, True, True, True, True]
    assert [v.recon_source for v in ABLATION.values()] == [None, None, "surface", "semantic", "semantic", "semantic"]
    assert [v.mode_assignment for v in ABLATION.values()] == [False, False, False, False, True, True]
    assert [v.clustering for v in ABLATION.values()] == ["plain", "plain", "plain", "plain", "dong", "improved"]
    assert {v.task_source for v in ABLATION.values()} == {"frontiers"}
    # the B-spline goes with the full method; V1-V5 keep the smoothed grid path (measured better on apartment)
    assert {n: v.trajectory_backend for n, v in ABLATION.items()} == {**{f"V{i}": "polyline" for i in range(1, 6)}, "V6": "bspline"}
    assert all(v.description and v.name == k for k, v in VARIANTS.items())


def test_the_two_baselines_are_variants_of_their_own():
    assert list(VARIANTS)[6:] == list(BASELINES) == ["ACAMS", "MS3DSR"]
    acams, ms3dsr = VARIANTS["ACAMS"], VARIANTS["MS3DSR"]
    assert (acams.task_source, acams.recon_source, acams.clustering) == ("frontiers", "incompleteness", "acams")
    assert (ms3dsr.task_source, ms3dsr.recon_source, ms3dsr.clustering) == ("surface_elements", None, "ms3dsr")
    assert not acams.mode_assignment and not ms3dsr.mode_assignment  # ACAMS switches modes inside its own solver
    assert {acams.trajectory_backend, ms3dsr.trajectory_backend} == {"polyline"}
    assert all("re-implementation" in v.description for v in (acams, ms3dsr))
    assert get_variant("acams") is acams and RunConfig(variant="MS3DSR").validate().variant == "MS3DSR"


def test_overrides_apply_to_the_run_config_and_the_method_sections():
    for variant in VARIANTS.values():
        config = variant.apply(RunConfig())
        assert config.tasks.use_pitch == variant.run_overrides["tasks.use_pitch"]
        assert config.paths.trajectory_backend == variant.trajectory_backend
        method = variant.method_config()
        if variant.recon_source in ("surface", "semantic"):
            assert method.recon_tasks.source == variant.recon_source
        if variant.clustering in ("dong", "improved"):
            assert method.improved_kmeans.capacity_model == variant.clustering
        assert set(variant.overrides()) >= set(variant.run_overrides)
    assert get_variant("v3") is VARIANTS["V3"]
    with pytest.raises(ConfigError, match="V1"):
        get_variant("V7")
    with pytest.raises(ConfigError, match="unknown method config key"):
        apply_method_overrides(MethodConfig(), {"recon_tasks.n_downs": 3})
    with pytest.raises(ConfigError):
        apply_method_overrides(MethodConfig(), {"recon_tasks.n_down": 0})


def small_world():
    """A known 6 x 6 m room with an unknown east part (frontiers), a box (an instance) and two robots."""
    states = np.full((60, 60, 25), FREE, np.int8)
    states[:, :, 0] = OCCUPIED
    states[[0, -1], :, :] = OCCUPIED
    states[:, [0, -1], :] = OCCUPIED
    states[45:59, 1:59, 1:] = UNKNOWN
    states[25:31, 27:33, 0:8] = OCCUPIED  # the box, 2.5-3.1 m x 2.7-3.3 m, 0.8 m high
    grid = OccupancyGrid(np.zeros(3), states.shape, OccupancyConfig(resolution=RES))
    grid.observed[...] = states != UNKNOWN
    grid.log_odds[...] = np.where(states == OCCUPIED, 1.0, np.where(states == FREE, -1.0, 0.0))
    grid.changed_box = (np.zeros(3, int), np.array(states.shape) - 1)
    ys, zs = np.meshgrid(np.arange(2.72, 3.3, 0.05), np.arange(0.12, 0.8, 0.05), indexing="ij")
    west = np.stack([np.full(ys.size, 2.5), ys.ravel(), zs.ravel()], axis=1)
    south = np.stack([ys.ravel() - 0.2, np.full(ys.size, 2.7), zs.ravel()], axis=1)
    S = np.concatenate([west, south]).astype(np.float32)
    U = np.concatenate([np.ones(len(west)), np.full(len(south), 0.2)]).astype(np.float32)
    point_instance = np.full(len(S), 4, np.int64)
    instances = pa.table({"instance_id": pa.array([4], pa.int64()), "label": ["cabinet"], "objectness": [0.4]})
    robots = np.array([[1.0, 1.0, 1.0, 0.0, 0.0], [1.0, 5.0, 1.0, 0.0, 0.0]])
    return grid, SurfaceInputs(S, U, instances, point_instance), robots


@pytest.mark.parametrize("name", list(ABLATION))
def test_one_planning_iteration_of_each_variant(name):
    variant = VARIANTS[name]
    grid, surface, robots = small_world()
    planning = PlanningConfig(esdf=EsdfConfig())
    plan = plan_variant_iteration(variant, grid, None, robots, planning, ROBOT, SENSOR, surface=surface)
    assert "bspline" not in TRAJECTORY_BACKENDS  # registered for the iteration only
    t = plan.timings
    assert t["T_task"] > 0 and t["T_colla"] >= 0 and len(t["T_sr"]) == 2
    kinds = set(plan.tasks["kind"].to_pylist())
    assert "exploration" in kinds
    if variant.recon_source is None:
        assert kinds == {"exploration"} and plan.pois.num_rows == 0
    else:
        assert "reconstruction" in kinds
        expected = {-1} if variant.recon_source == "surface" else {4}
        assert set(plan.pois["instance_id"].to_pylist()) == expected
    pitches = plan.tasks.filter(pa.compute.equal(plan.tasks["kind"], "exploration"))["pitch"].to_numpy()
    if name == "V1":
        assert np.all(pitches == 0)
    assert sorted(plan.assignment["task_id"].to_pylist()) == sorted(plan.tasks["task_id"].to_pylist()) or variant.mode_assignment
    if variant.mode_assignment:
        mode_of = dict(zip(plan.modes["robot"].to_pylist(), plan.modes["mode"].to_pylist()))
        kind_of = dict(zip(plan.tasks["task_id"].to_pylist(), plan.tasks["kind"].to_pylist()))
        for tid, r in zip(plan.assignment["task_id"].to_pylist(), plan.assignment["robot"].to_pylist()):
            assert kind_of[tid] == mode_of[r]
    else:
        assert plan.modes is None
    assert plan.paths.next_views.num_rows > 0


@pytest.mark.parametrize("name", list(BASELINES))
def test_one_planning_iteration_of_each_baseline(name):
    grid, surface, robots = small_world()
    grid.observed[25:31, 22:27, 1:9] = False  # unknown space south of the box: the box is incomplete (ACAMS)
    plan = plan_variant_iteration(VARIANTS[name], grid, None, robots, PlanningConfig(esdf=EsdfConfig()), ROBOT, SENSOR,
                                  surface=surface)
    t = plan.timings
    assert t["T_task"] > 0 and t["T_colla"] > 0 and len(t["T_sr"]) == 2
    ids = set(plan.tasks["task_id"].to_pylist())
    assert set(plan.assignment["task_id"].to_pylist()) <= ids and plan.assignment.num_rows > 0
    if name == "ACAMS":
        assert set(plan.tasks["kind"].to_pylist()) == {"exploration", "reconstruction"}
        assert set(plan.pois["instance_id"].to_pylist()) == {4} and plan.modes.num_rows == 2
        assert sorted(plan.assignment["task_id"].to_pylist()) == sorted(ids)  # the robots reach every task here
    else:
        assert set(plan.tasks["kind"].to_pylist()) == {"exploration"} and plan.modes is None
        assert min(ids) >= 2_000_000 and plan.assignment.num_rows <= 2 * 3
    assert plan.paths.next_views.num_rows > 0
