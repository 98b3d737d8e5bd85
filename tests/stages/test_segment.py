"""The segment stage: projection, matching, merging, objectness, O_rec, bad inputs, metrics, and the apartment capture."""

import dataclasses
import logging

import numpy as np
import pyarrow as pa
import pytest

from scanfleet.errors import InputError
from scanfleet.frames import Frame
from scanfleet.geometry import Intrinsics
from scanfleet.segment_metrics import gt_point_instances, instance_metrics, object_sizes, segment_metrics_rows
from scanfleet.stages.proposals import Proposal, SimDetector
from scanfleet.stages.segment import (Instance3D, SegmentState, contact_count, merge_instances, objectness,
                                      pack_voxels, point_instance_array, reconstruction_instances, reconstruction_mask,
                                      save_instance_topdown, segment, surface_points_from_frames, unpack_keys,
                                      voxel_keys, vocabulary_probabilities)
from scanfleet.config import SegmentConfig, SimDetectorConfig
from scanfleet.schema import make_table
from scanfleet.stages.vocabulary import normalize_rows, vocabulary_from_features

W, H = 40, 30
INTR = Intrinsics.from_fov(W, H, 90.0, 60.0)
PLANE_Z = 2.025  # a voxel centre on the 0.05 m grid
CFG = SegmentConfig(min_instance_points=1, min_region_voxels=1)


def plane_points():
    """Surface points S: one voxel centre per 0.05 m voxel of the plane z = PLANE_Z that the camera sees."""
    xs = (np.arange(-40, 40) + 0.5) * 0.05
    ys = (np.arange(-23, 23) + 0.5) * 0.05
    xx, yy = np.meshgrid(xs, ys)
    return np.stack([xx.ravel(), yy.ravel(), np.full(xx.size, PLANE_Z)], axis=1)


def plane_frame(index: int = 0, depth: float = PLANE_Z) -> Frame:
    return Frame(0, index * 1000, np.eye(4), INTR, np.zeros((H, W, 3), np.uint8),
                 np.full((H, W), depth, np.float32), None, index)


def rect(r0, r1, c0, c1):
    m = np.zeros((H, W), bool)
    m[r0:r1, c0:c1] = True
    return m


def basis(i, dim=8):
    e = np.zeros(dim, np.float32)
    e[i] = 1.0
    return e


def unit(v):
    return normalize_rows(np.asarray(v, np.float32)[None])[0]


VOCAB3 = vocabulary_from_features(["chair", "table", "lamp"], np.eye(3, 8))


def pixel_of(points):
    """Pixel (row, col) of world points seen by the identity-pose camera."""
    u = np.floor(INTR.fx * points[:, 0] / points[:, 2] + INTR.cx).astype(int)
    v = np.floor(INTR.fy * points[:, 1] / points[:, 2] + INTR.cy).astype(int)
    return v, u


def instance_point_sets(tables):
    pts = tables["segment_instance_points"].to_pydict()
    out = {}
    for i, iid in enumerate(pts["instance_id"]):
        out.setdefault(iid, set()).add(pts["point_index"][i])
    return out


# -- voxel keys ----------------------------------------------------------------------------------


def test_voxel_keys_round_trip_and_contact():
    coords = np.array([[0, 0, 0], [-5, 7, -1], [1000, -2000, 30], [-(2 ** 20), 2 ** 20 - 1, 0]])
    np.testing.assert_array_equal(unpack_keys(pack_voxels(coords)), coords)
    keys = np.sort(pack_voxels(coords))
    assert np.all(np.diff(keys) > 0)
    with pytest.raises(InputError, match="too far"):
        pack_voxels(np.array([[2 ** 21, 0, 0]]))
    a = np.sort(pack_voxels(np.array([[0, 0, 0], [1, 0, 0], [5, 5, 5]])))
    b = np.sort(pack_voxels(np.array([[2, 1, 0], [9, 9, 9]])))
    assert contact_count(a, b) == 1, "only (1,0,0) has a neighbour in b"
    assert contact_count(a, a) == 3
    np.testing.assert_array_equal(voxel_keys(np.array([[0.07, -0.01, 0.5]]), 0.05), pack_voxels(np.array([[1, -1, 10]])))


# -- projection ----------------------------------------------------------------------------------


def test_surface_projection_puts_exactly_the_points_under_the_mask_in_the_instance():
    S = plane_points()
    mask = rect(10, 20, 8, 30)
    _, tables = segment(None, S, [plane_frame()], [[Proposal(mask, basis(0), 1.0)]], VOCAB3, CFG)
    v, u = pixel_of(S)
    expected = set(np.flatnonzero(mask[np.clip(v, 0, H - 1), np.clip(u, 0, W - 1)] & (v >= 0) & (v < H) & (u >= 0) & (u < W)))
    sets = instance_point_sets(tables)
    assert list(sets) == [1]
    assert sets[1] == expected
    row = tables["segment_instances"].to_pylist()[0]
    assert row["point_count"] == len(expected) and row["label"] == "chair"


def test_nearest_projection_snaps_each_pixel_to_its_nearest_surface_point():
    S = plane_points()
    mask = rect(5, 12, 3, 15)
    cfg = dataclasses.replace(CFG, projection="nearest")
    _, tables = segment(None, S, [plane_frame()], [[Proposal(mask, basis(0), 1.0)]], VOCAB3, cfg)
    rows, cols = np.nonzero(mask)
    pix = np.stack([(cols + 0.5 - INTR.cx) / INTR.fx * PLANE_Z, (rows + 0.5 - INTR.cy) / INTR.fy * PLANE_Z,
                    np.full(len(rows), PLANE_Z)], axis=1)
    nearest = np.argmin(((pix[:, None, :] - S[None, :, :]) ** 2).sum(-1), axis=1)
    assert instance_point_sets(tables)[1] == set(nearest.tolist())


def test_a_nearer_surface_hides_the_points_behind_it():
    S = np.concatenate([plane_points(), plane_points() * [1, 1, 2]])  # a second plane twice as far
    mask = rect(10, 20, 10, 30)
    _, tables = segment(None, S, [plane_frame()], [[Proposal(mask, basis(0), 1.0)]], VOCAB3, CFG)
    owned = tables["segment_instance_points"].column("z").to_numpy()
    assert len(owned) and np.allclose(owned, PLANE_Z)


# -- matching and merging -------------------------------------------------------------------------


def test_regions_match_on_overlap_and_feature_else_start_new_instances():
    S = plane_points()
    frames = [plane_frame(i) for i in range(4)]
    chair = unit(basis(0) + 0.1 * basis(3))
    chair2 = unit(basis(0) + 0.2 * basis(4))
    props = [[Proposal(rect(5, 15, 5, 15), chair, 0.9)],
             [Proposal(rect(6, 16, 6, 16), chair2, 0.9)],        # same place, same kind: joins instance 1
             [Proposal(rect(5, 15, 5, 15), basis(1), 0.9)],       # same place, another kind: a new instance
             [Proposal(rect(5, 15, 28, 38), chair, 0.9)]]         # same kind far away: a new instance
    state, tables = segment(None, S, frames, props, VOCAB3, CFG)
    assert sorted(state.instances) == [1, 2, 3]
    assert state.instances[1].detections == 2 and state.instances[2].detections == 1
    labels = dict(zip(tables["segment_instances"]["instance_id"].to_pylist(), tables["segment_instances"]["label"].to_pylist()))
    assert labels[1] == "chair" and labels[3] == "chair"
    assert labels.get(2) in (None, "table"), "instance 2 owns the voxels where its votes win, if any"


def test_matched_features_fuse_weighted_by_evidence():
    S = plane_points()
    f_big, f_small = unit(basis(0) + 0.2 * basis(1)), unit(basis(0) + 0.3 * basis(2))
    big, small = rect(2, 22, 2, 30), rect(5, 10, 5, 12)
    state, _ = segment(None, S, [plane_frame(0), plane_frame(1)],
                       [[Proposal(big, f_big, 1.0)], [Proposal(small, f_small, 0.5)]], VOCAB3, CFG)
    inst = state.instances[1]
    expected = unit(big.sum() * 1.0 * f_big + small.sum() * 0.5 * f_small)
    np.testing.assert_allclose(inst.feature, expected, atol=1e-6)
    assert inst.evidence == pytest.approx(big.sum() + 0.5 * small.sum())


def test_a_region_that_joins_two_instances_merges_them_into_the_older():
    S = plane_points()
    chair = unit(basis(0))
    props = [[Proposal(rect(5, 20, 2, 12), chair, 1.0)], [Proposal(rect(5, 20, 26, 36), chair, 1.0)],
             [Proposal(rect(5, 20, 6, 32), chair, 1.0)]]
    state, _ = segment(None, S, [plane_frame(i) for i in range(2)], props[:2], VOCAB3, CFG)
    assert sorted(state.instances) == [1, 2]
    state, tables = segment(state, S, [plane_frame(2)], props[2:], VOCAB3, CFG)
    assert sorted(state.instances) == [1]
    assert state.instances[1].detections == 3
    assert tables["segment_instances"]["instance_id"].to_pylist() == [1]


def hand_instance(iid, coords, feature):
    keys = np.sort(pack_voxels(np.asarray(coords)))
    return Instance3D(iid, keys, np.ones(len(keys), np.float32), np.asarray(feature, np.float64), 1.0, 1)


def test_merge_instances_on_hand_made_cases():
    grid = np.array([[x, y, 0] for x in range(10) for y in range(10)])
    state = SegmentState(0.05, {
        1: hand_instance(1, grid[:60], basis(0)),
        2: hand_instance(2, grid[20:100], basis(0)),           # overlaps 1 heavily, same feature: merges
        3: hand_instance(3, grid[20:100] + [0, 0, 1], basis(1)),  # touches both, other feature: stays
        4: hand_instance(4, grid + [30, 0, 0], basis(0)),        # same feature far away: stays
    }, next_id=5)
    assert merge_instances(state, 0.5, 0.85) == 1
    assert sorted(state.instances) == [1, 3, 4]
    assert len(state.instances[1].keys) == 100
    assert state.instances[1].votes.max() == 2.0, "voxels of both keep both votes"
    touching = SegmentState(0.05, {1: hand_instance(1, grid[:50], basis(0)),
                                   2: hand_instance(2, grid[50:] + [0, 0, 0], basis(0))}, next_id=3)
    assert merge_instances(touching, 0.5, 0.85) == 0, "halves that touch along one row stay apart"


def test_the_state_given_to_segment_is_not_changed():
    S = plane_points()
    state, _ = segment(None, S, [plane_frame()], [[Proposal(rect(5, 15, 5, 15), basis(0), 1.0)]], VOCAB3, CFG)
    before = state.to_tables()
    segment(state, S, [plane_frame(1)], [[Proposal(rect(5, 25, 5, 35), basis(0), 1.0)]], VOCAB3, CFG)
    after = state.to_tables()
    assert all(before[k].equals(after[k]) for k in before)


# -- objectness and O_rec ------------------------------------------------------------------------


def test_objectness_is_the_max_of_the_scaled_softmax():
    rng = np.random.default_rng(3)
    vocab = vocabulary_from_features(["chair", "table", "lamp", "bed"], rng.normal(size=(4, 8)))
    feature = unit(vocab.features[0] + 0.6 * vocab.features[1] + 0.2 * rng.normal(size=8))
    S = plane_points()
    _, tables = segment(None, S, [plane_frame()], [[Proposal(rect(5, 20, 5, 30), feature, 1.0)]], vocab, CFG)
    row = tables["segment_instances"].to_pylist()[0]
    cos = vocab.features.astype(np.float64) @ feature.astype(np.float64)
    p = np.exp(50 * cos - (50 * cos).max())
    p /= p.sum()
    assert row["objectness"] == pytest.approx(p.max(), rel=1e-5)
    assert row["label"] == vocab.labels[int(np.argmax(p))]
    order = np.argsort(-p)[:3]
    assert row["top_labels"] == [vocab.labels[i] for i in order]
    np.testing.assert_allclose(row["top_scores"], p[order], rtol=1e-5)
    rows, c1 = objectness(feature[None], vocab)
    assert rows[0] == np.argmax(p) and c1[0] == pytest.approx(p.max())
    np.testing.assert_allclose(vocabulary_probabilities(feature[None], vocab.features, 10.0).sum(), 1.0)


def instances_table(objectness_values):
    n = len(objectness_values)
    return make_table("segment_instances", {
        "iteration": np.zeros(n, np.int32), "instance_id": np.arange(1, n + 1, dtype=np.int32), "label": ["chair"] * n,
        "class_id": np.full(n, 2, np.int32), "objectness": np.asarray(objectness_values, np.float32),
        "point_count": np.full(n, 10, np.int32), "voxel_count": np.full(n, 10, np.int32), "detections": np.ones(n, np.int32),
        "evidence": np.ones(n, np.float32), "top_labels": [["chair"]] * n, "top_scores": [[0.5]] * n,
        **{c: np.zeros(n) for c in ("cx", "cy", "cz", "size_x", "size_y", "size_z")}, "feature": [[1.0]] * n})


def test_reconstruction_instances_keep_c_min_to_c_max_inclusive():
    table = instances_table([0.1, 0.19999, 0.2, 0.4, 0.6, 0.60001, 0.95])
    rec = reconstruction_instances(table, 0.2, 0.6)
    assert rec["instance_id"].to_pylist() == [3, 4, 5]
    assert rec.schema.metadata[b"c_min"] == b"0.2"
    assert reconstruction_instances(table, 0.3, 0.5)["instance_id"].to_pylist() == [4]
    assert reconstruction_mask(np.array([0.2, 0.6]), 0.2, 0.6).all()


def test_segment_applies_both_thresholds_from_the_config():
    rng = np.random.default_rng(0)
    vocab = vocabulary_from_features(["chair", "table", "lamp"], rng.normal(size=(3, 8)))
    S = plane_points()
    props = [[Proposal(rect(2, 12, 2 + 9 * k, 9 + 9 * k), unit(vocab.features[0] + w * vocab.features[1]), 1.0)]
             for k, w in enumerate([0.0, 0.9, 1.0, 3.0])]
    for c_min, c_max in ((0.2, 0.6), (0.05, 0.99), (0.5, 0.5)):
        cfg = dataclasses.replace(CFG, c_min=c_min, c_max=c_max, match_similarity=0.999)
        _, tables = segment(None, S, [plane_frame(i) for i in range(4)], props, vocab, cfg)
        inst = tables["segment_instances"]
        c1 = inst["objectness"].to_numpy()
        expected = inst["instance_id"].to_numpy()[(c1 >= np.float32(c_min)) & (c1 <= np.float32(c_max))]
        assert tables["segment_rec_instances"]["instance_id"].to_pylist() == expected.tolist()
    assert inst.num_rows == 4


# -- bad input ------------------------------------------------------------------------------------


def test_frames_with_no_masks_are_fine(caplog):
    with caplog.at_level(logging.INFO):
        state, tables = segment(None, plane_points(), [plane_frame(0), plane_frame(1)], [[], []], VOCAB3, CFG)
    assert state.instances == {} and state.frames_seen == 2
    assert tables["segment_instances"].num_rows == 0 and tables["segment_instance_points"].num_rows == 0
    assert "brought no proposals" in caplog.text


def test_masks_with_no_valid_depth_are_skipped_with_a_warning(caplog):
    props = [[Proposal(rect(5, 15, 5, 15), basis(0), 1.0)]]
    with caplog.at_level(logging.WARNING):
        state, tables = segment(None, plane_points(), [plane_frame(depth=0.0)], props, VOCAB3, CFG)
    assert state.instances == {}
    assert "had valid depth" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        segment(None, np.zeros((0, 3)), [plane_frame()], props, VOCAB3, CFG)
    assert "no surface points yet" in caplog.text


def test_malformed_inputs_are_clear_errors():
    S, frame = plane_points(), plane_frame()
    with pytest.raises(InputError, match="one list per frame"):
        segment(None, S, [frame], [], VOCAB3, CFG)
    with pytest.raises(InputError, match="mask is"):
        segment(None, S, [frame], [[Proposal(np.ones((3, 3), bool), basis(0), 1.0)]], VOCAB3, CFG)
    with pytest.raises(InputError, match="proposer's own text encoder"):
        segment(None, S, [frame], [[Proposal(rect(0, 5, 0, 5), np.ones(5, np.float32), 1.0)]], VOCAB3, CFG)
    state, _ = segment(None, S, [frame], [[]], VOCAB3, CFG)
    with pytest.raises(InputError, match="voxel"):
        segment(state, S, [frame], [[]], VOCAB3, dataclasses.replace(CFG, voxel_size=0.1))


# -- online growth, state, picture ----------------------------------------------------------------


def test_instance_points_follow_voxels_when_surface_points_grow_and_reorder():
    full = plane_points()
    left = full[full[:, 0] < 0]
    mask = rect(0, H, 0, W)
    state, t1 = segment(None, left, [plane_frame(0)], [[Proposal(mask, basis(0), 1.0)]], VOCAB3, CFG, iteration=0)
    xyz1 = {tuple(p) for p in np.stack([t1["segment_instance_points"][c].to_numpy() for c in "xyz"], 1).round(4)}
    order = np.random.default_rng(0).permutation(len(full))
    grown = full[order]
    state, t2 = segment(state, grown, [], [], VOCAB3, CFG, iteration=1)
    pts = t2["segment_instance_points"]
    xyz2 = np.stack([pts[c].to_numpy() for c in "xyz"], 1)
    np.testing.assert_allclose(xyz2, grown[pts["point_index"].to_numpy()].astype(np.float32))
    assert {tuple(p) for p in xyz2.round(4)} == xyz1, "new points are not claimed until a view shows them"
    state, t3 = segment(state, grown, [plane_frame(1)], [[Proposal(mask, basis(0), 1.0)]], VOCAB3, CFG, iteration=2)
    assert t3["segment_instance_points"].num_rows == len(full)
    assert t3["segment_instances"]["instance_id"].to_pylist() == [1]
    assert t3["segment_instances"]["iteration"].to_pylist() == [2]


def test_state_round_trips_through_its_tables():
    S = plane_points()
    props = [[Proposal(rect(2, 12, 2, 20), basis(0), 0.8), Proposal(rect(15, 28, 10, 35), basis(1), 0.6)]]
    state, tables = segment(None, S, [plane_frame()], props, VOCAB3, CFG)
    restored = SegmentState.from_tables(tables["segment_state_instances"], tables["segment_instance_voxels"])
    assert restored.next_id == state.next_id and restored.frames_seen == 1
    _, again = segment(restored, S, [], [], VOCAB3, CFG)
    for name in ("segment_instances", "segment_instance_points", "segment_rec_instances"):
        assert again[name].equals(tables[name]), name


def test_top_down_instance_map_is_written(tmp_path):
    S = plane_points()
    props = [[Proposal(rect(2, 12, 2, 20), basis(0), 0.8), Proposal(rect(15, 28, 10, 35), basis(2), 0.6)]]
    _, tables = segment(None, S, [plane_frame()], props, VOCAB3, CFG)
    path = save_instance_topdown(tmp_path / "pictures" / "instances.png", S,
                                 point_instance_array(tables["segment_instance_points"], len(S)), tables["segment_instances"])
    from PIL import Image

    with Image.open(path) as img:
        assert img.size[0] > 500 and img.format == "PNG"


def test_surface_points_from_frames_are_voxel_centroids():
    S = surface_points_from_frames([plane_frame(0), plane_frame(1)], 0.05)
    keys = voxel_keys(S, 0.05)
    assert len(np.unique(keys)) == len(S)
    assert np.allclose(S[:, 2], PLANE_Z, atol=1e-5)


# -- objectness trend on a synthetic object -------------------------------------------------------


@pytest.fixture(scope="module")
def real_vocab():
    """The ScanNet200 vocabulary with the real text model's features (from the on-disk cache after the first run)."""
    from scanfleet.stages.vocabulary import load_vocabulary

    return load_vocabulary()


def test_objectness_rises_as_more_of_an_object_is_revealed(real_vocab):
    """A chair behind a sliding occluder: each view shows more of it, and its fused objectness rises."""
    from scipy.stats import spearmanr

    S = plane_points()
    correlations = []
    for seed in range(3):
        cfg = SimDetectorConfig(seed=seed, random_miss_rate=0.0, max_hidden_boundary=1.0)
        detector = SimDetector(real_vocab, {1: "chair", 2: "table"}, cfg)
        state, values = None, []
        for step, cut in enumerate([8, 11, 14, 18, 24, 30, 34]):
            inst = np.zeros((H, W), np.int32)
            inst[6:24, 4:34] = 1
            inst[:, cut:] = np.where(inst[:, cut:] == 1, 2, 0)  # the nearer occluder (2) covers columns >= cut
            frame = plane_frame(step)
            frame.instance, frame.depth = inst, np.where(inst == 2, 1.0, PLANE_Z).astype(np.float32)
            props = [p for p in detector.propose(frame) if (inst[p.mask] == 1).mean() > 0.5]
            state, tables = segment(state, S, [frame], [props], real_vocab, CFG)
            rows = [r for r in tables["segment_instances"].to_pylist() if r["point_count"] > 50]
            values.append(max((r["objectness"] for r in rows), default=0.0))
        assert rows[0]["label"] == "chair"
        assert values[-1] > values[0] + 0.05, values
        correlations.append(spearmanr(np.arange(len(values)), values).statistic)
    assert np.mean(correlations) > 0.6, correlations


# -- metrics --------------------------------------------------------------------------------------


def test_instance_metrics_on_hand_made_labels():
    gt = np.array([1] * 10 + [2] * 10 + [3] * 10 + [9] * 20 + [0] * 5)
    gt_labels = {1: "chair", 2: "table", 3: "lamp", 9: "wall"}
    sizes = {1: 0.8, 2: 1.2, 3: 0.2, 9: 4.0}
    pred = np.array([5] * 10 + [6] * 4 + [7] * 4 + [0] * 2 + [8] * 10 + [4] * 20 + [0] * 5)
    labels = {5: "chair", 6: "table", 7: "table", 8: "lamp", 4: "wall"}
    m = instance_metrics(pred, gt, labels, gt_labels, sizes, min_size=0.3, min_gt_points=5)
    assert m.gt_objects == 2, "the lamp is too small and the wall is structure"
    assert m.matched_objects == 1 and m.recall == 0.5, "the table is split in two halves below IoU 0.5"
    assert m.predicted == 4 and m.predicted_on_structure == 1
    assert m.matched_predicted == 2 and m.precision == 0.5, "chair and lamp match; the table halves do not"
    assert m.precision_all == pytest.approx(3 / 5)
    assert m.label_accuracy == 1.0
    wrong = {**labels, 5: "table"}
    assert instance_metrics(pred, gt, wrong, gt_labels, sizes, min_gt_points=5).label_accuracy == 0.0
    names = [r[0] for r in segment_metrics_rows(m)]
    assert {"instance_recall", "instance_precision", "label_accuracy"} <= set(names)
    with pytest.raises(InputError):
        instance_metrics(pred[:3], gt, labels, gt_labels)


def test_ground_truth_of_surface_points_comes_from_the_nearest_triangle():
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 0, 0], [6, 0, 0], [5, 1, 0]], np.float32)
    triangles = np.array([[0, 1, 2], [3, 4, 5]])
    points = np.array([[0.2, 0.2, 0.01], [5.2, 0.2, -0.02], [3.0, 3.0, 3.0]])
    np.testing.assert_array_equal(gt_point_instances(points, vertices, triangles, np.array([7, 8])), [7, 8, 0])
    table = pa.table({"instance_id": [1], **{f"bbox_min_{a}": [0.0] for a in "xyz"},
                      "bbox_max_x": [1.0], "bbox_max_y": [0.4], "bbox_max_z": [0.02]})
    assert object_sizes(table) == {1: pytest.approx(0.4)}
    assert object_sizes(table, "max") == {1: pytest.approx(1.0)}


# -- the apartment --------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def apartment_capture():
    """A scripted sweep of `apartment` (one robot, stations 1.5 m apart, 6 yaws, 80x50 images, 90x60 degrees)."""
    scenes = pytest.importorskip("scanfleet.datasets.scenes")
    from scanfleet.config import CaptureConfig, RobotConfig
    from scanfleet.datasets.renderer import Renderer
    from scanfleet.datasets.simulator import sweep_trajectory
    from scanfleet.stages.vocabulary import load_vocabulary

    scene = scenes.load_scene("apartment")
    trajectory = sweep_trajectory(scene, 1, CaptureConfig(sweep_spacing=1.5, sweep_yaw_steps=6, view_budget=1000), RobotConfig())
    intr = Intrinsics.from_fov(80, 50, 90.0, 60.0)
    renderer = Renderer(scene)
    frames = []
    for i, (robot, pose, t) in enumerate(zip(trajectory.robot, trajectory.poses, trajectory.time_ns)):
        view = renderer.render(pose, intr)
        frames.append(Frame(int(robot), int(t), pose, intr, view.rgb, view.depth, view.instance, i))
    return scene, renderer, frames, load_vocabulary()


def run_capture(scene, frames, vocab, cfg, batch=10, tsdf=None):
    """Fuse the frames in iterations of `batch`, S rebuilt before each: back-projected depth, or the TSDF's surface."""
    from scanfleet.stages.proposals import categories_from_instances_table, propose_frames

    categories = categories_from_instances_table(scene.instances_table())
    props = propose_frames(SimDetector(vocab, categories, cfg.sim), frames)
    state = None
    for start in range(0, len(frames), batch):
        if tsdf is None:
            S = surface_points_from_frames(frames[:start + batch], cfg.voxel_size)
        else:
            for f in frames[start:start + batch]:
                tsdf.integrate(f)
            S = tsdf.surface_points().astype(np.float64)
        state, tables = segment(state, S, frames[start:start + batch], props[start:start + batch], vocab, cfg, start // batch)
    return S, tables, categories


def apartment_metrics(scene, S, tables, categories):
    gt = gt_point_instances(S, scene.vertices, scene.triangles, scene.face_instance)
    pred = point_instance_array(tables["segment_instance_points"], len(S))
    inst = tables["segment_instances"]
    labels = dict(zip(inst["instance_id"].to_pylist(), inst["label"].to_pylist()))
    return instance_metrics(pred, gt, labels, categories, object_sizes(scene.instances_table()), min_size=0.3)


@pytest.mark.slow
def test_apartment_instance_recall_on_the_tsdf_surface(apartment_capture):
    """The same capture with S = the TSDF mesh's vertices (denser than the pixels): about 45 s."""
    from scanfleet.config import TsdfConfig
    from scanfleet.stages.tsdf import TsdfMap

    scene, _, frames, vocab = apartment_capture
    S, tables, categories = run_capture(scene, frames, vocab, SegmentConfig(), tsdf=TsdfMap(TsdfConfig()))
    m = apartment_metrics(scene, S, tables, categories)
    logging.getLogger(__name__).info("apartment on the TSDF surface: %s", m.as_dict())
    assert m.recall >= 0.7 and m.precision >= 0.5, m.as_dict()


def test_apartment_instance_recall_at_iou_half(apartment_capture):
    scene, _, frames, vocab = apartment_capture
    cfg = SegmentConfig()
    S, tables, categories = run_capture(scene, frames, vocab, cfg)
    inst = tables["segment_instances"]
    m = apartment_metrics(scene, S, tables, categories)
    logging.getLogger(__name__).info("apartment, %d frames: %s", len(frames), m.as_dict())
    assert m.gt_objects >= 40
    assert m.recall >= 0.7, m.as_dict()
    assert m.precision >= 0.6, m.as_dict()
    assert m.label_accuracy >= 0.6, m.as_dict()
    assert 0 < tables["segment_rec_instances"].num_rows < inst.num_rows


def test_apartment_objectness_of_an_object_rises_as_more_of_it_is_seen(apartment_capture):
    """Views that turn towards one object (it enters the image from the side) and then approach it."""
    scene, renderer, _, vocab = apartment_capture
    from scanfleet.geometry import viewpoint_to_pose
    from scanfleet.stages.proposals import categories_from_instances_table

    table = scene.instances_table().to_pylist()
    categories = categories_from_instances_table(scene.instances_table())
    candidates = [r for r in table if r["category"] in ("wardrobe", "refrigerator")]
    assert candidates, "the apartment has a large object to look at"
    obj = candidates[0]
    room = scene.rooms[obj["room"]]
    walkable, origin = scene.traversable_map(0.05, 0.35)
    free_xy = (np.argwhere(walkable) + 0.5) * 0.05 + origin
    x0, y0, x1, y1 = room.interior
    free_xy = free_xy[(free_xy[:, 0] > x0) & (free_xy[:, 0] < x1) & (free_xy[:, 1] > y0) & (free_xy[:, 1] < y1)]
    centre = np.array([(obj["bbox_min_x"] + obj["bbox_max_x"]) / 2, (obj["bbox_min_y"] + obj["bbox_max_y"]) / 2])
    dist = np.linalg.norm(free_xy - centre, axis=1)
    far = free_xy[np.argmax(np.where(dist < 4.0, dist, 0.0))]
    near = free_xy[np.argmin(np.abs(dist - 0.6 * np.linalg.norm(far - centre)) + np.linalg.norm(free_xy - far, axis=1) / 10)]
    intr = Intrinsics.from_fov(80, 50, 90.0, 60.0)
    poses = []
    for xy, turn in [(far, 75), (far, 62), (far, 50), (far, 35), (far, 15), (far, 0), (near, 0)]:
        heading = np.arctan2(*(centre - xy)[::-1]) + np.radians(turn)
        poses.append(viewpoint_to_pose(xy[0], xy[1], 1.0, heading, -0.2))
    frames = []
    for i, pose in enumerate(poses):
        view = renderer.render(pose, intr)
        frames.append(Frame(0, i * 400_000_000, pose, intr, view.rgb, view.depth, view.instance, i))
    visible = [int((f.instance == obj["instance_id"]).sum()) for f in frames]
    assert visible[0] < visible[-2], visible
    detector = SimDetector(vocab, categories, SegmentConfig().sim)
    S_all = surface_points_from_frames(frames, 0.05)
    gt = gt_point_instances(S_all, scene.vertices, scene.triangles, scene.face_instance)
    state, values = None, []
    for i, frame in enumerate(frames):
        state, tables = segment(state, S_all, [frame], [detector.propose(frame)], vocab, SegmentConfig(), i)
        pred = point_instance_array(tables["segment_instance_points"], len(S_all))
        ids, counts = np.unique(pred[(gt == obj["instance_id"]) & (pred > 0)], return_counts=True)
        mostly_on_it = [(n, i) for i, n in zip(ids, counts) if n >= 0.5 * np.count_nonzero(pred == i)]
        c1 = dict(zip(tables["segment_instances"]["instance_id"].to_pylist(), tables["segment_instances"]["objectness"].to_pylist()))
        values.append(c1[int(max(mostly_on_it)[1])] if mostly_on_it else 0.0)  # the object's own instance, if any
    from scipy.stats import spearmanr

    logging.getLogger(__name__).info("objectness of %s %d over views showing %s of its pixels: %s", obj["category"],
                                     obj["instance_id"], visible, np.round(values, 3).tolist())
    assert values[-1] > values[0], values
    assert spearmanr(np.arange(len(values)), values).statistic > 0.5, values
