"""The ablation variants V1-V6 and the baselines as data: their config values, and one planning iteration of each."""

import ast
import hashlib
import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from scanfleet.config import OccupancyConfig, RunConfig, apply_overrides
from scanfleet.configure import build_config
from scanfleet.errors import ConfigError
from scanfleet.run.planning import SurfaceInputs, plan_iteration
from scanfleet.stages.occupancy import FREE, OCCUPIED, UNKNOWN, OccupancyGrid
from scanfleet.variants import BASELINES, CONTROLS, DEFAULT_VARIANT, VARIANTS, get_variant, variant_overrides

RES = 0.1
ABLATION = {n: v for n, v in VARIANTS.items() if n not in BASELINES and n not in CONTROLS}


def column(key: str, names=ABLATION) -> list:
    return [VARIANTS[n].values[key] for n in names]


def test_the_six_variants_and_what_each_composes():
    assert list(ABLATION) == ["V1", "V2", "V3", "V4", "V5", "V6"] and DEFAULT_VARIANT == "V6"
    assert column("tasks.use_pitch") == [False, True, True, True, True, True]
    assert column("recon_tasks.source") == ["none", "none", "surface", "semantic", "semantic", "semantic"]
    assert column("modes.enabled") == [False, False, False, False, True, True]
    assert column("cluster.method") == ["plain"] * 4 + ["improved_kmeans"] * 2
    assert column("improved_kmeans.capacity_model") == ["improved"] * 4 + ["dong", "improved"]  # Dong's model, stated once
    assert set(column("tasks.source")) == {"frontiers"}
    # one motion model for every method (issue 15): the variants differ in planning only
    assert column("paths.trajectory_backend") == ["bspline"] * 6
    assert all(v.description and v.name == k for k, v in VARIANTS.items())


def test_the_two_baselines_are_variants_of_their_own():
    assert list(VARIANTS)[6:8] == list(BASELINES) == ["ACAMS", "MS3DSR"]
    keys = ("tasks.source", "recon_tasks.source", "cluster.method", "modes.enabled", "paths.trajectory_backend")
    assert [VARIANTS["ACAMS"].values[k] for k in keys] == ["frontiers", "incompleteness", "acams", False, "bspline"]
    assert [VARIANTS["MS3DSR"].values[k] for k in keys] == ["surface_elements", "none", "ms3dsr", False, "bspline"]
    assert all("re-implementation" in VARIANTS[n].description for n in BASELINES)
    assert get_variant("acams") is VARIANTS["ACAMS"]


def test_every_variant_states_the_same_fields_and_they_are_config_fields():
    keys = {frozenset(v.values) for v in VARIANTS.values()}
    assert len(keys) == 1, "every variant states every field a variant sets, so none inherits another's by accident"
    for name in VARIANTS:
        config = build_config("smoke", overrides={"variant": name})
        assert config.variant == name
        for key, value in VARIANTS[name].values.items():
            section, field = key.split(".")
            assert getattr(getattr(config, section), field) == value
    assert get_variant("v3") is VARIANTS["V3"]
    with pytest.raises(ConfigError, match="V1"):
        get_variant("V7")
    with pytest.raises(ConfigError, match="unknown variant"):
        build_config("smoke", overrides={"variant": "V7"})
    # a file or --set still changes a variant's value
    assert build_config("smoke", overrides={"variant": "V6", "modes.enabled": False}).modes.enabled is False


def test_variants_are_data_and_config_does_not_import_them():
    root = Path(__file__).resolve().parents[1] / "scanfleet"
    imported = {node.module for node in ast.walk(ast.parse((root / "variants.py").read_text())) if isinstance(node, ast.ImportFrom)}
    assert imported <= {"__future__", "dataclasses", "types", "typing", "scanfleet.errors"}
    config_imports = {getattr(node, "module", None) or alias.name for node in ast.walk(ast.parse((root / "config.py").read_text()))
                      if isinstance(node, (ast.Import, ast.ImportFrom)) for alias in node.names}
    assert not any("variants" in str(name) or "bag_config" in str(name) for name in config_imports)


def variant_config(name: str) -> RunConfig:
    return apply_overrides(RunConfig(), variant_overrides(name))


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
    config = variant_config(name)
    grid, surface, robots = small_world()
    plan = plan_iteration(config, grid, None, robots, surface=surface)
    t = plan.timings
    assert t["T_task"] > 0 and t["T_colla"] >= 0 and len(t["T_sr"]) == 2
    kinds = set(plan.tasks["kind"].to_pylist())
    assert "exploration" in kinds
    source = config.recon_tasks.source
    if source == "none":
        assert kinds == {"exploration"} and plan.pois.num_rows == 0
    else:
        assert "reconstruction" in kinds
        expected = {-1} if source == "surface" else {4}
        assert set(plan.pois["instance_id"].to_pylist()) == expected
    pitches = plan.tasks.filter(pa.compute.equal(plan.tasks["kind"], "exploration"))["pitch"].to_numpy()
    if name == "V1":
        assert np.all(pitches == 0)
    assert sorted(plan.assignment["task_id"].to_pylist()) == sorted(plan.tasks["task_id"].to_pylist()) or config.modes.enabled
    if config.modes.enabled:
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
    plan = plan_iteration(variant_config(name), grid, None, robots, surface=surface)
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


def test_a_run_stored_before_variants_were_fields_resumes_as_its_variant():
    from scanfleet.configure import stored_config

    old = build_config("smoke", overrides={"variant": "V1"}).to_dict()
    for section, field in (("tasks", "source"), ("modes", "enabled"), ("cluster", "method")):
        del old[section][field]
    old["recon_tasks"]["source"] = "semantic"  # the old default, which V1 never read
    config = stored_config(old)
    assert (config.modes.enabled, config.cluster.method, config.tasks.source) == (False, "plain", "frontiers")
    assert config.recon_tasks.source == "none"  # V1 made no reconstruction tasks, whatever the dead field said
    current = build_config("smoke", overrides={"variant": "V1", "recon_tasks.source": "surface"})
    assert stored_config(current.to_dict()) == current  # a run stored now reads back as it is


def test_a_run_stored_before_the_pruning_cadence_existed_reads_back_pruning_once_per_iteration():
    from scanfleet.configure import stored_config

    current = build_config("smoke", overrides={"variant": "V6"})
    assert current.prune.cadence == "frames"  # the paper's every 30 frames
    old = current.to_dict()
    del old["prune"]["cadence"]
    assert stored_config(old).prune.cadence == "iteration"  # what every run made before the field did


def test_the_control_is_v6_with_objectness_cut_from_the_observations():
    assert list(VARIANTS)[8:] == list(CONTROLS) == ["V6-CONTROL", "V6-GLOBAL", "V6-PACKAGED",
                                                      "V6-EXPLORE-FIRST"]
    control, v6 = VARIANTS["V6-CONTROL"].values, VARIANTS["V6"].values
    assert {k for k in control if control[k] != v6[k]} == {"segment.objectness_control"}
    fleet_wide = VARIANTS["V6-GLOBAL"].values
    assert {k: fleet_wide[k] for k in fleet_wide if fleet_wide[k] != v6[k]} == {"modes.split": "global"}
    packaged = VARIANTS["V6-PACKAGED"].values
    assert {k: packaged[k] for k in packaged if packaged[k] != v6[k]} == {"segment.proposer": "packaged"}
    assert build_config("smoke", overrides={"variant": "V6-PACKAGED", "scene": "studio"}).segment.proposer == "packaged"
    assert build_config("smoke", overrides={"variant": "V6", "scene": "studio"}).segment.proposer == "auto"
    first = VARIANTS["V6-EXPLORE-FIRST"].values
    assert {k: first[k] for k in first if first[k] != v6[k]} == {"modes.share": "exploration_first"}
    assert control["segment.objectness_control"] == "shuffled" and set(column("segment.objectness_control")) == {"observed"}
    assert build_config("smoke", overrides={"variant": "v6-control"}).segment.objectness_control == "shuffled"


def test_a_field_added_after_cells_were_kept_leaves_the_run_ids_as_they_were():
    """bench/results*/ hold cells by run id: modes.share at its default must not change V6's (kept) id."""
    from scanfleet.config import DIGEST_NEUTRAL_DEFAULTS, run_id_dict
    from scanfleet.run.pipeline import default_run_id

    # the kept cells of before 2026-12-24 pruned once per iteration; the paper's cadence is the default since
    v6 = build_config("default", overrides={**variant_overrides("V6"), "scene": "house", "prune.cadence": "iteration"})
    before = v6.to_dict()
    for dotted, default in DIGEST_NEUTRAL_DEFAULTS.items():
        section, field_name = dotted.split(".")
        assert before[section].pop(field_name) == default
    assert run_id_dict(v6) == before  # the dict a config had before the fields existed
    bench = Path(__file__).resolve().parents[1] / "bench"
    seed_1 = build_config("default", overrides={**variant_overrides("V6"), "scene": "house", "seed": 1,
                                                "prune.cadence": "iteration"})
    assert (bench / "results_before_paper_cadence" / "house" / "V6" / f"{default_run_id(seed_1)}.csv").is_file()
    # the default cadence keeps the id its cells had when it was a departure measured with --set prune.cadence=frames
    paper = build_config("default", overrides={**variant_overrides("V6"), "scene": "house", "seed": 1})
    assert paper.prune.cadence == "frames" and run_id_dict(paper)["prune"]["cadence"] == "frames"
    assert (bench / "results" / "house" / "V6" / f"{default_run_id(paper)}.csv").is_file()
    assert default_run_id(paper) != default_run_id(seed_1)
    digest = hashlib.sha256(json.dumps(before, sort_keys=True).encode()).hexdigest()[:8]
    assert default_run_id(v6) == f"house-default-r4-s0-{digest}"
    first = build_config("default", overrides={**variant_overrides("V6-EXPLORE-FIRST"), "scene": "house"})
    assert run_id_dict(first)["modes"]["share"] == "exploration_first" and default_run_id(first) != default_run_id(v6)
    together = build_config("default", overrides={**variant_overrides("V6"), "scene": "house", "capture.start_layout": "together"})
    assert default_run_id(together) != default_run_id(v6)


def test_plan_iteration_carries_the_poi_visits_when_the_limit_is_on():
    from scanfleet.run.planning import poi_visit_positions

    grid, surface, robots = small_world()
    off = plan_iteration(variant_config("V3"), grid, None, robots, surface=surface)
    assert off.poi_visits is None  # the paper's Algorithm 1 keeps no visits
    config = apply_overrides(variant_config("V3"), {"recon_tasks.max_poi_visits": 1})
    first = plan_iteration(config, grid, None, robots, surface=surface, iteration=0)
    reached = set(first.paths.tasks_reached) & set(first.pois["task_id"].to_pylist())
    assert first.poi_visits.num_rows == len(reached) >= 1
    assert set(first.poi_visits["iteration"].to_pylist()) == {0}
    second = plan_iteration(config, grid, None, robots, surface=surface, poi_visits=first.poi_visits, iteration=1)
    p = np.stack([second.pois[c].to_numpy() for c in "xyz"], axis=1)
    if len(p):  # the POIs reached before are no POIs any more, nor is anything within the radius of them
        d = np.linalg.norm(p[:, None] - poi_visit_positions(first.poi_visits)[None], axis=2)
        assert d.min() >= config.recon_tasks.poi_visit_radius
    assert second.poi_visits.num_rows >= first.poi_visits.num_rows
