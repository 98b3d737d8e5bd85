"""Reconstruction tasks (Algorithm 1) on hand-made grids: downsampling, POI spacing and order, the gain formula, bad input."""

import numpy as np
import pyarrow as pa
import pytest

from scanfleet.config import EsdfConfig, OccupancyConfig, RobotConfig, SensorConfig
from scanfleet.errors import ConfigError, InputError
from scanfleet.schema import TASKS
from scanfleet.stages.esdf import compute_esdf
from scanfleet.config import ReconTaskConfig
from scanfleet.stages.occupancy import FREE, OCCUPIED, UNKNOWN, OccupancyGrid
from scanfleet.stages.recon_tasks import (
    POIS, best_viewpoints, candidate_viewpoints, downsample_indices, generate_reconstruction_tasks, poi_eligible,
    reconstruction_instance_ids, reconstruction_tasks, select_pois, surface_tasks, viewpoint_gains,
)

RES = 0.1
ROBOT = RobotConfig()
SENSOR = SensorConfig()
BOX_LO, BOX_HI = np.array([3.0, 2.7, 0.0]), np.array([3.6, 3.3, 0.8])


def grid_from_states(states: np.ndarray) -> OccupancyGrid:
    grid = OccupancyGrid(np.zeros(3), states.shape, OccupancyConfig(resolution=RES))
    grid.observed[...] = states != UNKNOWN
    grid.log_odds[...] = np.where(states == OCCUPIED, 1.0, np.where(states == FREE, -1.0, 0.0))
    return grid


def cells(lo_m, hi_m):
    return tuple(slice(int(round(a / RES)), int(round(b / RES))) for a, b in zip(lo_m, hi_m))


def room_with_box():
    """A known 6 x 6 x 2.5 m room (floor occupied) with a 0.6 x 0.6 x 0.8 m box in the middle."""
    states = np.full((60, 60, 25), FREE, np.int8)
    states[:, :, 0] = OCCUPIED
    states[cells(BOX_LO, BOX_HI)] = OCCUPIED
    grid = grid_from_states(states)
    esdf = compute_esdf(grid, EsdfConfig(), ROBOT, np.array([[0.5, 0.5]]))
    return grid, esdf


def box_surface(step=0.05):
    """Points (M, 3) on the box's four sides and top, and which face each lies on (0 west, 1 east, 2 south, 3 north, 4 top)."""
    (x0, y0, z0), (x1, y1, z1) = BOX_LO, BOX_HI
    us = np.arange(step / 2, 0.6, step)
    zs = np.arange(0.1 + step / 2, z1, step)
    pts, face = [], []
    for f, (fix_axis, value) in enumerate(((0, x0), (0, x1), (1, y0), (1, y1))):
        a, b = np.meshgrid(us, zs, indexing="ij")
        p = np.zeros((a.size, 3))
        p[:, fix_axis] = value
        p[:, 1 - fix_axis] = (y0 if fix_axis == 0 else x0) + a.ravel()
        p[:, 2] = b.ravel()
        pts.append(p)
        face.append(np.full(a.size, f))
    a, b = np.meshgrid(us, us, indexing="ij")
    pts.append(np.stack([x0 + a.ravel(), y0 + b.ravel(), np.full(a.size, z1)], axis=1))
    face.append(np.full(a.size, 4))
    return np.concatenate(pts), np.concatenate(face)


def instances_table(ids, objectness, labels=None):
    labels = labels or [f"object{i}" for i in ids]
    return pa.table({"instance_id": pa.array(ids, pa.int64()), "label": pa.array(labels, pa.string()),
                     "objectness": pa.array(objectness, pa.float64())})


# -- downsampling and POIs ------------------------------------------------------------------------

def test_downsampling_keeps_every_n_down_th_point_from_the_first():
    assert downsample_indices(np.arange(12), 5).tolist() == [0, 5, 10]
    assert downsample_indices(np.array([7, 3, 9]), 5).tolist() == [7]
    assert downsample_indices(np.arange(4), 1).tolist() == [0, 1, 2, 3]
    assert downsample_indices(np.zeros(0, int), 5).size == 0


def test_pois_are_picked_by_decreasing_uncertainty_and_at_least_d_poi_apart():
    x = np.arange(0.0, 5.01, 0.25)  # 21 points on a line, 0.25 m apart
    pts = np.stack([x, np.zeros_like(x), np.zeros_like(x)], axis=1)
    sigma = np.exp(-((x - 2.0) ** 2))  # peak at x = 2
    chosen = select_pois(pts, sigma, 1.2)
    assert chosen[0] == 8  # the most uncertain point first
    assert np.all(np.diff(sigma[chosen]) <= 0)  # in order of decreasing uncertainty
    d = np.linalg.norm(pts[chosen][:, None] - pts[chosen][None], axis=2)
    assert d[~np.eye(len(chosen), dtype=bool)].min() >= 1.2 - 1e-9
    # ... and maximal: every other point lies within d_POI of a POI
    rest = np.setdiff1d(np.arange(len(x)), chosen)
    assert np.all(np.linalg.norm(pts[rest][:, None] - pts[chosen][None], axis=2).min(axis=1) < 1.2)
    # the greedy order: from 2.0 the next best are at 0.75/3.25 (tie -> the earlier point), then ...
    assert pts[chosen, 0].tolist() == [2.0, 0.75, 3.25, 4.5]
    assert select_pois(pts, sigma, 1.2, max_pois=2).tolist() == chosen[:2].tolist()


def test_pois_skip_points_without_uncertainty():
    pts = np.array([[0.0, 0, 0], [5.0, 0, 0], [10.0, 0, 0]])
    assert select_pois(pts, np.array([0.0, 0.5, 0.0]), 1.2).tolist() == [1]
    assert select_pois(pts, np.zeros(3), 1.2).size == 0
    assert select_pois(pts, np.array([0.1, 0.5, 0.2]), 1.2, min_uncertainty=0.15).tolist() == [1, 2]
    assert select_pois(np.zeros((0, 3)), np.zeros(0), 1.2).size == 0


def test_reconstruction_instances_by_objectness_thresholds():
    table = instances_table([1, 2, 3, 4, 5], [0.1, 0.2, 0.45, 0.6, 0.9])
    assert reconstruction_instance_ids(table, 0.2, 0.6).tolist() == [2, 3, 4]
    nan = instances_table([1], [float("nan")])
    assert reconstruction_instance_ids(nan, 0.2, 0.6).size == 0
    with pytest.raises(InputError, match="objectness"):
        reconstruction_instance_ids(pa.table({"instance_id": [1]}), 0.2, 0.6)


# -- gain ------------------------------------------------------------------------------------------

def open_room():
    states = np.full((60, 60, 25), FREE, np.int8)
    states[:, :, 0] = OCCUPIED
    return states


def test_gain_is_the_exact_sum_over_visible_points_and_drops_occluded_ones():
    cfg = ReconTaskConfig()
    vp = np.array([[1.0, 3.05, 1.05, 0.0, 0.0]])
    pts = np.array([[2.05, 3.05, 1.05], [3.05, 3.35, 0.85], [3.55, 4.05, 1.05],
                    [0.0, 3.05, 1.05],  # behind the camera
                    [6.5, 3.05, 1.05],  # beyond the 5 m range
                    [2.0, 3.05, 2.4]])  # above the 30 degree half field of view
    sigma = np.array([0.5, 1.0, 2.0, 1.0, 1.0, 1.0])
    d = np.linalg.norm(pts - vp[0, :3], axis=1)
    grid = grid_from_states(open_room())
    gain, n_vis = viewpoint_gains(vp, pts, sigma, grid, SENSOR, cfg)
    assert n_vis[0] == 3
    assert gain[0] == pytest.approx(np.sum(sigma[:3] * np.exp(-0.5 * d[:3])), rel=1e-12)
    # a wall between the camera and the third point hides it
    states = open_room()
    states[cells((2.5, 3.7, 0.5), (2.8, 4.2, 1.5))] = OCCUPIED
    gain, n_vis = viewpoint_gains(vp, pts, sigma, grid_from_states(states), SENSOR, cfg)
    assert n_vis[0] == 2
    assert gain[0] == pytest.approx(np.sum(sigma[:2] * np.exp(-0.5 * d[:2])), rel=1e-12)
    # zero uncertainty contributes nothing and is not counted as visible
    gain, n_vis = viewpoint_gains(vp, pts[:1], np.zeros(1), grid, SENSOR, cfg)
    assert gain[0] == 0.0 and n_vis[0] == 0


def test_batched_branch_and_bound_equals_scoring_every_candidate():
    grid, esdf = room_with_box()
    pts, face = box_surface()
    rng = np.random.default_rng(3)
    sigma = rng.uniform(0, 1, len(pts)) * (face != 4)
    cfg = ReconTaskConfig(max_gain_points=len(pts))  # no subsampling: exact gains
    pois = [pts[0], pts[200], pts[-1]]
    cands = [candidate_viewpoints(p, esdf, grid, cfg, ROBOT) for p in pois]
    best, _ = best_viewpoints(cands, [pts] * 3, [sigma] * 3, grid, SENSOR, cfg)
    for c, (vp, gain, n_vis) in zip(cands, best):
        gains, vis = viewpoint_gains(c, pts, sigma, grid, SENSOR, cfg)
        assert gain == pytest.approx(gains.max())
        k = int(np.argmax(gains))
        assert n_vis == vis[k]
    # subsampled target sets: every k-th point, the sum scaled by k, close to the exact gain
    approx, _ = best_viewpoints(cands, [pts] * 3, [sigma] * 3, grid, SENSOR, ReconTaskConfig(max_gain_points=300))
    for (_, exact, _), (_, gain, _) in zip(best, approx):
        assert gain == pytest.approx(exact, rel=0.15)


def test_candidates_look_at_the_poi_from_reachable_free_space():
    grid, esdf = room_with_box()
    poi = np.array([3.0, 3.0, 0.4])
    cfg = ReconTaskConfig()
    cand = candidate_viewpoints(poi, esdf, grid, cfg, ROBOT)
    assert len(cand) > 0
    assert np.all(esdf.lookup(esdf.reachable, cand[:, :2]))
    assert np.allclose(cand[:, 2], esdf.camera_z)
    d = poi[:2] - cand[:, :2]
    np.testing.assert_allclose(np.cos(cand[:, 3]), d[:, 0] / np.linalg.norm(d, axis=1), atol=1e-9)
    aim = np.arctan2(poi[2] - cand[:, 2], np.linalg.norm(d, axis=1))
    np.testing.assert_allclose(cand[:, 4], np.clip(aim, np.radians(ROBOT.pitch_min_deg), np.radians(ROBOT.pitch_max_deg)))
    assert np.all(cand[:, 4] < 0)  # the POI is below the camera
    flat = candidate_viewpoints(poi, esdf, grid, ReconTaskConfig(aim_pitch=False), ROBOT)
    assert np.all(flat[:, 4] == 0)
    # a POI whose rings are all inside obstacles or off the map has no candidate
    assert len(candidate_viewpoints(np.array([30.0, 30.0, 1.0]), esdf, grid, cfg, ROBOT)) == 0


# -- the whole stage -------------------------------------------------------------------------------

def scene_inputs():
    grid, esdf = room_with_box()
    pts, face = box_surface()
    n = len(pts)
    # instance 5 (objectness 0.4) is the box's west, south and top faces with uncertainty on the west face;
    # instance 6 (0.9, complete) the east face; instance 7 (0.1, noise) the north face
    point_instance = np.select([face == 1, face == 3], [6, 7], 5).astype(np.int64)
    U = np.where(face == 0, 1.0, 0.1).astype(np.float32)
    instances = instances_table([5, 6, 7, 8], [0.4, 0.9, 0.1, 0.5])
    S = pts.astype(np.float32)
    # instance 8 has points but no uncertainty at all
    S = np.concatenate([S, np.array([[1.0, 5.0, 0.5], [1.1, 5.0, 0.5]], np.float32)])
    U = np.concatenate([U, np.zeros(2, np.float32)])
    point_instance = np.concatenate([point_instance, [8, 8]])
    assert len(S) == n + 2
    return S, U, instances, point_instance, grid, esdf


def test_reconstruction_tasks_cover_the_uncertain_instance_only():
    S, U, instances, point_instance, grid, esdf = scene_inputs()
    cfg = ReconTaskConfig()
    out = reconstruction_tasks(S, U, instances, point_instance, grid, esdf, cfg, ROBOT, SENSOR)
    tasks, pois = out.tasks, out.pois
    assert tasks.schema.equals(TASKS, check_metadata=False)
    assert pois.schema.equals(POIS, check_metadata=False)
    assert tasks.num_rows >= 1
    assert set(pois["instance_id"].to_pylist()) == {5}  # 6 and 7 fall outside [C_min, C_max], 8 has no uncertainty
    assert set(tasks["kind"].to_pylist()) == {"reconstruction"}
    assert set(tasks["frontier_cluster"].to_pylist()) == {-1}
    ids = tasks["task_id"].to_numpy()
    assert ids.tolist() == list(range(cfg.task_id_base, cfg.task_id_base + tasks.num_rows))
    # the first POI is on the uncertain west face, and its task looks at it from the west
    first = pois.slice(0, 1).to_pylist()[0]
    assert first["uncertainty"] == pytest.approx(1.0) and first["x"] == pytest.approx(BOX_LO[0])
    row = tasks.filter(pa.compute.equal(tasks["task_id"], first["task_id"])).to_pylist()[0]
    assert row["x"] < BOX_LO[0]
    # POIs of the instance at least d_POI apart
    p = np.stack([pois[c].to_numpy() for c in "xyz"], axis=1)
    d = np.linalg.norm(p[:, None] - p[None], axis=2)
    assert len(p) == 1 or d[~np.eye(len(p), dtype=bool)].min() >= cfg.d_poi - 1e-6
    # the gain is g(v) of the task's viewpoint over the instance's downsampled points
    members = downsample_indices(np.flatnonzero(point_instance == 5), cfg.n_down)
    vp = np.array([[row[c] for c in ("x", "y", "z", "yaw", "pitch")]])
    gain, n_vis = viewpoint_gains(vp, S[members].astype(float), U[members].astype(float), grid, SENSOR, cfg)
    assert row["gain"] == pytest.approx(gain[0], rel=1e-6)
    assert row["n_cells"] == n_vis[0]
    assert out.timings["recon_tasks_s"] >= 0 and out.timings["n_instances"] == 2


def test_surface_tasks_ignore_instances():
    S, U, _, _, grid, esdf = scene_inputs()
    out = surface_tasks(S, U, grid, esdf, ReconTaskConfig(source="surface"), ROBOT, SENSOR)
    assert out.tasks.num_rows >= 1
    assert set(out.pois["instance_id"].to_pylist()) == {-1}
    assert out.pois["uncertainty"][0].as_py() == pytest.approx(1.0)
    via = generate_reconstruction_tasks("surface", S, U, None, None, grid, esdf, ReconTaskConfig(), ROBOT, SENSOR)
    assert via.tasks.equals(out.tasks)
    none = generate_reconstruction_tasks(None, S, U, None, None, grid, esdf, ReconTaskConfig(), ROBOT, SENSOR)
    assert none.tasks.num_rows == 0


def test_no_task_without_uncertainty_or_inputs():
    S, U, instances, point_instance, grid, esdf = scene_inputs()
    cfg = ReconTaskConfig()
    zero = reconstruction_tasks(S, np.zeros_like(U), instances, point_instance, grid, esdf, cfg, ROBOT, SENSOR)
    assert zero.tasks.num_rows == 0 and zero.pois.num_rows == 0
    empty = reconstruction_tasks(np.zeros((0, 3)), np.zeros(0), instances, np.zeros(0, np.int64), grid, esdf, cfg, ROBOT, SENSOR)
    assert empty.tasks.num_rows == 0 and empty.tasks.schema.equals(TASKS, check_metadata=False)
    none = reconstruction_tasks(S, U, instances.slice(0, 0), point_instance, grid, esdf, cfg, ROBOT, SENSOR)
    assert none.tasks.num_rows == 0
    unowned = reconstruction_tasks(S, U, instances, np.full(len(S), -1), grid, esdf, cfg, ROBOT, SENSOR)
    assert unowned.tasks.num_rows == 0
    assert surface_tasks(np.zeros((0, 3)), np.zeros(0), grid, esdf, cfg, ROBOT, SENSOR).tasks.num_rows == 0


# -- POI visits (recon_tasks.max_poi_visits) ------------------------------------------------------

def test_a_point_near_max_visits_visited_pois_is_not_eligible():
    points = np.array([[0.0, 0, 0], [0.55, 0, 0], [2.0, 0, 0]])
    visited = np.array([[0.0, 0, 0.1], [0.1, 0, 0]])  # two visits near the first point, one near the second
    assert poi_eligible(points, visited, 0.5, 0) is None  # no limit
    assert poi_eligible(points, np.zeros((0, 3)), 0.5, 2) is None  # nothing visited yet
    assert poi_eligible(points, visited, 0.5, 2).tolist() == [False, True, True]
    assert poi_eligible(points, visited, 0.5, 1).tolist() == [False, False, True]
    assert poi_eligible(points, visited, 0.05, 1).tolist() == [True, True, True]


def test_select_pois_skips_points_not_eligible_without_them_blocking_others():
    points = np.array([[0.0, 0, 0], [0.5, 0, 0], [3.0, 0, 0]])
    sigma = np.array([0.9, 0.8, 0.1])
    assert select_pois(points, sigma, 1.2).tolist() == [0, 2]  # the second lies within d_POI of the first
    # the first is left out: it no longer suppresses its neighbour, which becomes a POI
    assert select_pois(points, sigma, 1.2, eligible=np.array([False, True, True])).tolist() == [1, 2]
    assert select_pois(points, sigma, 1.2, eligible=np.zeros(3, bool)).size == 0


def test_a_poi_visited_max_poi_visits_times_gives_way_to_the_next_uncertain_point():
    S, U, instances, point_instance, grid, esdf = scene_inputs()
    cfg = ReconTaskConfig(max_poi_visits=2)
    first = reconstruction_tasks(S, U, instances, point_instance, grid, esdf, cfg, ROBOT, SENSOR).pois
    xyz = np.array([[first[c][0].as_py() for c in "xyz"]])
    once = reconstruction_tasks(S, U, instances, point_instance, grid, esdf, cfg, ROBOT, SENSOR, visited_pois=xyz).pois
    assert once.equals(first)  # one visit of two: Algorithm 1 unchanged
    twice = reconstruction_tasks(S, U, instances, point_instance, grid, esdf, cfg, ROBOT, SENSOR,
                                 visited_pois=np.repeat(xyz, 2, axis=0)).pois
    p = np.stack([twice[c].to_numpy() for c in "xyz"], axis=1)
    assert len(p) and np.linalg.norm(p - xyz, axis=1).min() >= cfg.poi_visit_radius
    # with the limit off the visits are ignored
    off = reconstruction_tasks(S, U, instances, point_instance, grid, esdf, ReconTaskConfig(), ROBOT, SENSOR,
                               visited_pois=np.repeat(xyz, 5, axis=0)).pois
    assert off.equals(first)
    # the surface source reads them alike
    surface_cfg = ReconTaskConfig(source="surface", max_poi_visits=1)
    base = surface_tasks(S, U, grid, esdf, surface_cfg, ROBOT, SENSOR).pois
    top = np.array([[base[c][0].as_py() for c in "xyz"]])
    moved = surface_tasks(S, U, grid, esdf, surface_cfg, ROBOT, SENSOR, visited_pois=top).pois
    q = np.stack([moved[c].to_numpy() for c in "xyz"], axis=1)
    assert len(q) == 0 or np.linalg.norm(q - top, axis=1).min() >= surface_cfg.poi_visit_radius


def test_bad_inputs_raise_input_errors():
    S, U, instances, point_instance, grid, esdf = scene_inputs()
    cfg = ReconTaskConfig()
    with pytest.raises(InputError, match="uncertainty"):
        reconstruction_tasks(S, U[:-1], instances, point_instance, grid, esdf, cfg, ROBOT, SENSOR)
    with pytest.raises(InputError, match="point_instance"):
        reconstruction_tasks(S, U, instances, point_instance[:-1], grid, esdf, cfg, ROBOT, SENSOR)
    with pytest.raises(InputError, match="non-negative"):
        reconstruction_tasks(S, -U, instances, point_instance, grid, esdf, cfg, ROBOT, SENSOR)
    with pytest.raises(InputError, match=r"\(M, 3\)"):
        surface_tasks(S[:, :2], U, grid, esdf, cfg, ROBOT, SENSOR)
    with pytest.raises(InputError, match="source"):
        generate_reconstruction_tasks("magic", S, U, None, None, grid, esdf, cfg, ROBOT, SENSOR)


def test_config_validation():
    ReconTaskConfig().validate()
    for bad in ({"n_down": 0}, {"d_poi": 0.0}, {"c_min": 0.7}, {"source": "lidar"}, {"radii": ()},
                {"max_poi_visits": -1}, {"max_poi_visits": 256}, {"poi_visit_radius": 0.0}):
        with pytest.raises(ConfigError):
            ReconTaskConfig(**bad).validate()
