"""Vocabulary features: label file, on-disk cache, the offline text model (one test loads it)."""

import hashlib
import logging
import os

import numpy as np
import pytest

from scanfleet.errors import InputError
from scanfleet.stages import vocabulary as vocab_module
from scanfleet.stages.vocabulary import (Vocabulary, labels_path_candidates, load_vocabulary, read_labels,
                                         resolve_labels_path, vocabulary_from_features)


def hashed_encoder(dim: int = 16):
    """A deterministic stand-in text encoder (features from a hash of each phrase) that counts its calls."""
    calls = []

    def encode(texts):
        calls.append(list(texts))
        rows = []
        for t in texts:
            seed = int.from_bytes(hashlib.sha256(t.encode()).digest()[:8], "little")
            rows.append(np.random.default_rng(seed).normal(size=dim))
        return np.asarray(rows, np.float32)

    return encode, calls


def write_labels(path, labels):
    path.write_text("class_id\tlabel\n" + "".join(f"{i + 1}\t{x}\n" for i, x in enumerate(labels)), encoding="utf-8")
    return path


def test_package_label_file_has_the_200_scannet_labels():
    ids, labels = read_labels()
    assert len(labels) == 200 and len(set(labels)) == 200
    assert labels[0] == "wall" and ids[0] == 1
    assert {"chair", "table", "floor", "ceiling", "bed"} <= set(labels)
    assert resolve_labels_path() == labels_path_candidates()[0]


def test_missing_vocabulary_file_is_a_clear_error(tmp_path):
    missing = tmp_path / "nowhere.tsv"
    with pytest.raises(InputError, match="does not exist"):
        load_vocabulary(missing, cache_dir=tmp_path)


def test_no_label_file_anywhere_lists_the_places_tried(monkeypatch, tmp_path):
    monkeypatch.setattr(vocab_module, "labels_path_candidates", lambda: [tmp_path / "a.tsv", tmp_path / "b.tsv"])
    with pytest.raises(InputError, match=r"not found; looked in .*a\.tsv, .*b\.tsv"):
        resolve_labels_path()


@pytest.mark.parametrize("text, message", [
    ("class_id\tlabel\n1\tchair\nnot a line\n", r":3: expected"),
    ("class_id\tlabel\n1\tchair\n2\tchair\n", "repeats labels"),
    ("class_id\tlabel\n", "has no labels"),
])
def test_malformed_label_files_name_the_problem(tmp_path, text, message):
    path = tmp_path / "labels.tsv"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(InputError, match=message):
        read_labels(path)


def test_features_are_cached_by_model_and_label_file(tmp_path):
    labels = write_labels(tmp_path / "labels.tsv", ["chair", "table", "lamp"])
    encode, calls = hashed_encoder()
    first = load_vocabulary(labels, cache_dir=tmp_path / "cache", encode=encode, model_id="hash-16")
    second = load_vocabulary(labels, cache_dir=tmp_path / "cache", encode=encode, model_id="hash-16")
    assert len(calls) == 1, "the second load must come from the cache"
    np.testing.assert_allclose(first.features, second.features)
    np.testing.assert_allclose(np.linalg.norm(first.features, axis=1), 1.0, atol=1e-6)
    assert list((tmp_path / "cache" / "vocabulary").glob("hash-16-*.npz"))
    load_vocabulary(labels, cache_dir=tmp_path / "cache", encode=encode, model_id="hash-16-other")
    assert len(calls) == 2, "another model id is another cache entry"
    write_labels(labels, ["chair", "table", "lamp", "sofa chair"])
    changed = load_vocabulary(labels, cache_dir=tmp_path / "cache", encode=encode, model_id="hash-16")
    assert len(calls) == 3 and len(changed) == 4, "another label file is another cache entry"


def test_a_corrupt_cache_is_rebuilt(tmp_path, caplog):
    labels = write_labels(tmp_path / "labels.tsv", ["chair", "table"])
    encode, calls = hashed_encoder()
    load_vocabulary(labels, cache_dir=tmp_path, encode=encode, model_id="hash")
    for f in (tmp_path / "vocabulary").glob("*.npz"):
        f.write_bytes(b"not an npz")
    with caplog.at_level(logging.WARNING):
        vocab = load_vocabulary(labels, cache_dir=tmp_path, encode=encode, model_id="hash")
    assert len(calls) == 2 and len(vocab) == 2
    assert "unreadable" in caplog.text


def test_custom_encoder_needs_a_model_id(tmp_path):
    encode, _ = hashed_encoder()
    with pytest.raises(InputError, match="model_id"):
        load_vocabulary(write_labels(tmp_path / "l.tsv", ["chair"]), cache_dir=tmp_path, encode=encode)


def test_unknown_label_suggests_close_ones():
    vocab = vocabulary_from_features(["office chair", "table"], np.eye(2, 4))
    assert vocab.index("table") == 1
    with pytest.raises(InputError, match="did you mean 'office chair'"):
        vocab.index("office chairs")
    with pytest.raises(InputError, match="do not match"):
        Vocabulary(("a", "b"), np.array([1, 2]), np.ones((3, 4), np.float32), "x")


def test_real_text_model_embeds_the_vocabulary_offline(tmp_path):
    """The one test that loads the real text model (about 7 s), with no network."""
    vocab = load_vocabulary(cache_dir=tmp_path)
    assert os.environ.get("HF_HUB_OFFLINE") == "1"
    assert vocab.features.shape == (200, 384) and vocab.features.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(vocab.features, axis=1), 1.0, atol=1e-5)
    chair = vocab.feature("chair")
    assert chair @ vocab.feature("office chair") > chair @ vocab.feature("wall") + 0.2
    again = load_vocabulary(cache_dir=tmp_path)
    np.testing.assert_allclose(vocab.features, again.features)
