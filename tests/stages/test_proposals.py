"""2D proposals: the simulated detector's model and the clip backend's wiring (tiny random model, no weights)."""

import dataclasses

import numpy as np
import pyarrow as pa
import pytest
from scipy import ndimage

from scanfleet.errors import ConfigError, InputError
from scanfleet.frames import Frame
from scanfleet.geometry import Intrinsics
from scanfleet.stages.proposals import (ClipProposer, SimDetector, TorchImageTextEncoder, categories_from_instances_table,
                                        depth_segments, hidden_boundary_fraction, load_open_clip, make_proposer,
                                        propose_frames)
from scanfleet.stages.segment import segment
from scanfleet.config import ClipProposerConfig, SegmentConfig, SimDetectorConfig
from scanfleet.stages.vocabulary import vocabulary_from_features

LABELS = ["wall", "floor", "chair", "office chair", "table", "lamp", "bed", "sofa chair", "desk", "cabinet"]


def small_vocab(dim: int = 24, seed: int = 0):
    """Ten labels with random features, 'chair'-like ones made similar."""
    rng = np.random.default_rng(seed)
    f = rng.normal(size=(len(LABELS), dim))
    f[LABELS.index("office chair")] = f[LABELS.index("chair")] + 0.5 * rng.normal(size=dim)
    f[LABELS.index("sofa chair")] = f[LABELS.index("chair")] + 0.7 * rng.normal(size=dim)
    return vocabulary_from_features(LABELS, f)


def synthetic_frame(instance: np.ndarray, depth: np.ndarray, time_ns: int = 0, index: int = 0) -> Frame:
    h, w = instance.shape
    intr = Intrinsics.from_fov(w, h, 90.0, 60.0)
    return Frame(0, time_ns, np.eye(4), intr, np.zeros((h, w, 3), np.uint8), depth.astype(np.float32),
                 instance.astype(np.int32), index)


def scene_image():
    """40x30 view: 1 a free-standing block, 2 a 2x2 speck, 3 a sliver along the image border, 4 seen through a hole in 5."""
    inst = np.zeros((30, 40), np.int32)
    depth = np.full((30, 40), 3.0, np.float32)
    inst[8:20, 8:22] = 1
    depth[8:20, 8:22] = 2.0
    inst[25:27, 2:4] = 2
    depth[25:27, 2:4] = 2.0
    inst[0:30, 39:40] = 3
    depth[0:30, 39:40] = 2.5
    inst[1:15, 24:38] = 5  # nearer, a frame around a hole through which 4 is seen
    depth[1:15, 24:38] = 1.5
    inst[4:12, 27:35] = 4
    depth[4:12, 27:35] = 2.8
    return inst, depth


CATEGORIES = {1: "chair", 2: "lamp", 3: "table", 4: "cabinet", 5: "desk"}


def test_hidden_boundary_share_counts_border_and_nearer_neighbours():
    inst, depth = scene_image()
    stats = hidden_boundary_fraction(inst, depth, margin=0.05)
    assert stats[1] == (12 * 14, 0.0)
    assert stats[3][1] == 1.0, "a sliver along the image border is all truncated"
    assert stats[4][1] == 1.0, "a block seen through a hole in a nearer one is all occluded"
    assert stats[5][1] == 0.0
    assert 0 not in stats


def test_sim_detects_visible_objects_and_misses_small_truncated_and_occluded_ones():
    inst, depth = scene_image()
    cfg = SimDetectorConfig(random_miss_rate=0.0, min_pixels=8)
    detector = SimDetector(small_vocab(), CATEGORIES, cfg)
    props = detector.propose(synthetic_frame(inst, depth))
    found = {int(np.bincount(inst[p.mask]).argmax()) for p in props}
    assert found == {1, 5}
    for p in props:
        assert p.mask.shape == inst.shape and p.mask.dtype == bool
        assert p.feature.shape == (24,) and abs(np.linalg.norm(p.feature) - 1) < 1e-5
        assert 0 < p.score <= 1


def test_sim_is_deterministic_and_seeded():
    inst, depth = scene_image()
    frame = synthetic_frame(inst, depth, time_ns=123, index=4)
    a = SimDetector(small_vocab(), CATEGORIES).propose(frame)
    b = SimDetector(small_vocab(), CATEGORIES).propose(frame)
    assert len(a) == len(b)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.mask, y.mask)
        np.testing.assert_array_equal(x.feature, y.feature)
    c = SimDetector(small_vocab(), CATEGORIES, SimDetectorConfig(seed=1)).propose(frame)
    assert any(not np.array_equal(x.feature, y.feature) for x, y in zip(a, c))
    # a frame's proposals do not depend on what was proposed before
    other = synthetic_frame(inst, depth, time_ns=999, index=5)
    detector = SimDetector(small_vocab(), CATEGORIES)
    detector.propose(other)
    again = detector.propose(frame)
    np.testing.assert_array_equal(again[0].feature, a[0].feature)


def test_sim_masks_are_imperfect_only_near_the_boundary():
    inst, depth = scene_image()
    truth = inst == 1
    near = ndimage.binary_dilation(truth, iterations=1)
    core = ndimage.binary_erosion(truth, iterations=3)
    detector = SimDetector(small_vocab(), CATEGORIES, SimDetectorConfig(random_miss_rate=0.0))
    differing = 0
    for t in range(40):
        props = detector.propose(synthetic_frame(inst, depth, time_ns=t, index=t))
        mask = next(p.mask for p in props if inst[p.mask].tolist().count(1) > 0.5 * p.mask.sum())
        assert not (mask & ~near).any(), "a mask grows by one pixel at most"
        assert mask[core].all(), "the object's core is always in its mask"
        differing += not np.array_equal(mask, truth)
    assert differing > 10


def test_features_get_cleaner_as_more_of_the_object_is_visible():
    vocab = small_vocab()
    chair = vocab.feature("chair")
    cfg = SimDetectorConfig(random_miss_rate=0.0, reference_pixel_fraction=0.15)
    detector = SimDetector(vocab, {1: "chair"}, cfg)
    cos = {}
    for name, rows in (("large", slice(5, 25)), ("small", slice(12, 16))):
        inst = np.zeros((30, 40), np.int32)
        inst[rows, 12:28] = 1
        depth = np.where(inst > 0, 2.0, 3.0).astype(np.float32)
        values = [p.feature @ chair for t in range(30) for p in detector.propose(synthetic_frame(inst, depth, t, t))]
        cos[name] = np.mean(values)
    assert cos["large"] > cos["small"] + 0.05


def test_structure_can_be_skipped():
    inst = np.zeros((30, 40), np.int32)
    inst[:15] = 1
    inst[15:] = 2
    depth = np.full((30, 40), 2.0, np.float32)
    cats = {1: "wall", 2: "floor"}
    cfg = SimDetectorConfig(random_miss_rate=0.0)
    assert len(SimDetector(small_vocab(), cats, cfg).propose(synthetic_frame(inst, depth))) == 2
    skip = dataclasses.replace(cfg, detect_structure=False)
    assert SimDetector(small_vocab(), cats, skip).propose(synthetic_frame(inst, depth)) == []


def test_sim_bad_inputs_are_clear_errors():
    with pytest.raises(InputError, match="not in the vocabulary.*'armchair'"):
        SimDetector(small_vocab(), {1: "armchair"})
    frame = synthetic_frame(*scene_image())
    frame.instance = None
    with pytest.raises(InputError, match="no instance image"):
        SimDetector(small_vocab(), CATEGORIES).propose(frame)
    with pytest.raises(ConfigError):
        SimDetector(small_vocab(), CATEGORIES, SimDetectorConfig(clean_weight_min=0.9, clean_weight_max=0.5))


def test_categories_from_a_scene_instances_table():
    table = pa.table({"instance_id": pa.array([1, 2], pa.int32()), "category": ["chair", "wall"]})
    assert categories_from_instances_table(table) == {1: "chair", 2: "wall"}
    with pytest.raises(InputError, match="instance id column"):
        categories_from_instances_table(pa.table({"x": [1]}))


# -- clip -----------------------------------------------------------------------------------------


def tiny_encoder(dim: int = 8):
    """A randomly initialised conv image tower and a hashed-character text tower, both dim-d."""
    import torch

    torch.manual_seed(0)
    image = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3, stride=2), torch.nn.ReLU(), torch.nn.AdaptiveAvgPool2d(1),
                                torch.nn.Flatten(), torch.nn.Linear(4, dim))
    table = torch.nn.EmbeddingBag(64, dim, mode="mean")

    def text(texts):
        ids = [torch.tensor([ord(c) % 64 for c in t]) for t in texts]
        offsets = torch.tensor([0] + [len(x) for x in ids[:-1]]).cumsum(0)
        return table(torch.cat(ids), offsets)

    return TorchImageTextEncoder(image, text, image_size=16, model_id="tiny-random")


def two_plane_frame():
    depth = np.full((30, 40), 2.0, np.float32)
    depth[:, 20:] = 3.0
    depth[0, 0] = 0.0
    rgb = np.zeros((30, 40, 3), np.uint8)
    rgb[..., 0] = np.arange(40, dtype=np.uint8)[None] * 3
    return Frame(0, 0, np.eye(4), Intrinsics.from_fov(40, 30, 90, 60), rgb, depth, None, 0)


def test_depth_segments_split_at_depth_discontinuities():
    frame = two_plane_frame()
    masks = depth_segments(frame.depth, frame.rgb, ClipProposerConfig())
    assert len(masks) == 2
    near, far = sorted(masks, key=lambda m: m[:, :20].sum(), reverse=True)
    assert not near[:, 20:].any() and not far[:, :20].any()
    assert near.sum() >= 30 * 19 - 1 and far.sum() >= 30 * 19
    assert not (near & far).any()
    assert not any(m[0, 0] for m in masks), "invalid depth is in no mask"


def test_clip_backend_wiring_with_a_tiny_random_model(tmp_path):
    """Wiring only: masks, unit features in the encoder's space, a vocabulary from its text tower; no accuracy claimed."""
    labels = tmp_path / "labels.tsv"
    labels.write_text("class_id\tlabel\n1\twall\n2\tchair\n3\ttable\n", encoding="utf-8")
    proposer = ClipProposer(ClipProposerConfig(), encoder=tiny_encoder())
    vocab = proposer.vocabulary(labels, cache_dir=tmp_path)
    assert vocab.features.shape == (3, 8)
    frame = two_plane_frame()
    props = proposer.propose(frame)
    assert len(props) == 2
    for p in props:
        assert p.feature.shape == (8,) and abs(np.linalg.norm(p.feature) - 1) < 1e-5
    # the proposals fuse into 3D instances like any other
    ys, xs = np.mgrid[0:30, 0:40]
    rays = np.stack([(xs + 0.5 - 20) / 20, (ys + 0.5 - 15) / (15 / np.tan(np.radians(30))), np.ones_like(xs, float)], -1)
    surface = (rays * frame.depth[..., None]).reshape(-1, 3)[frame.depth.ravel() > 0]
    state, tables = segment(None, surface, [frame], [props], vocab, SegmentConfig(min_instance_points=5))
    assert tables["segment_instances"].num_rows == 2
    assert "clip" in proposer.identity()


def test_clip_backend_without_weights_says_how_to_provide_them(tmp_path):
    proposer = ClipProposer(ClipProposerConfig())
    with pytest.raises(InputError, match=r"needs local weights.*segment\.clip\.weights=PATH"):
        proposer.propose(two_plane_frame())
    with pytest.raises(InputError, match="do not exist"):
        load_open_clip("ViT-B-32", tmp_path / "missing.bin")


def test_open_clip_loader_with_a_tiny_random_checkpoint(tmp_path):
    """Runs only where open_clip is installed: a tiny randomly initialised CLIP saved and loaded back from disk."""
    open_clip = pytest.importorskip("open_clip")
    import json

    import torch

    config = {"embed_dim": 8, "vision_cfg": {"image_size": 32, "layers": 1, "width": 16, "patch_size": 16, "head_width": 8},
              "text_cfg": {"context_length": 77, "vocab_size": 49408, "width": 16, "heads": 2, "layers": 1}}
    (tmp_path / "TinyCLIP.json").write_text(json.dumps(config))
    open_clip.add_model_config(tmp_path)
    model = open_clip.create_model("TinyCLIP")
    torch.save(model.state_dict(), tmp_path / "tiny.pt")
    encoder = load_open_clip("TinyCLIP", tmp_path / "tiny.pt")
    proposer = ClipProposer(ClipProposerConfig(model_name="TinyCLIP", weights=str(tmp_path / "tiny.pt")), encoder)
    props = proposer.propose(two_plane_frame())
    assert props and props[0].feature.shape == (8,)
    assert encoder.encode_texts(["a photo of a chair"]).shape == (1, 8)


def test_make_proposer_picks_the_configured_backend():
    vocab = small_vocab()
    assert isinstance(make_proposer(SegmentConfig(), vocab, CATEGORIES), SimDetector)
    assert isinstance(make_proposer(SegmentConfig(proposer="clip")), ClipProposer)
    with pytest.raises(ConfigError, match="needs the vocabulary"):
        make_proposer(SegmentConfig())
    frames = [synthetic_frame(*scene_image(), time_ns=t, index=t) for t in range(3)]
    assert len(propose_frames(make_proposer(SegmentConfig(), vocab, CATEGORIES), frames)) == 3
