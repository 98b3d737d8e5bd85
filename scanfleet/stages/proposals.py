"""2D region proposals: per frame, masks with a feature vector in the vocabulary's embedding space.

A proposer turns a `Frame` into a list of `Proposal`s: a (H, W) bool mask, a unit feature (D,) in
the same space as the `Vocabulary` used to label the 3D instances, and a score in (0, 1].

`sim` - the simulated open-vocabulary detector (works from the renderer's instance ids)
--------------------------------------------------------------------------------------------
What it is given: the ground truth, i.e. each pixel's instance id and each instance's category. What it
fakes: the misses, the masks' imperfections and the features' confusion, by the model below; its
objectness is calibrated to visibility, so on built-in scenes the paper's premise (objectness tracks how
completely an object is seen) holds by construction. The `packaged` proposer below tests it.

For every instance id in `frame.instance` (0 = none) with a known category:

1. Detection. The instance is missed when its visible pixel count is below
   max(`min_pixels`, `min_pixel_fraction` x image pixels), or when it is heavily occluded: more
   than `max_hidden_boundary` of its silhouette (its boundary pixels) touches the image border
   (truncation) or a neighbouring pixel nearer by more than `occlusion_depth_margin` (an occluder).
   A detectable instance is still missed with probability `random_miss_rate`.
2. Visibility v in [0, 1] = min(1, pixels / (`reference_pixel_fraction` x image pixels))
   x (1 - hidden boundary share): large in the image and unoccluded gives v = 1.
3. Mask. The instance's pixels, then with probability `boundary_jitter` eroded or dilated by one
   pixel (half each; a dilation bleeds onto neighbours), then with probability `band_drop` a
   boundary band `band_width_px` wide is removed on one random side.
4. Feature. f = normalise(a t_c + (1 - a) (b m_object + (1 - b) m_view) + n) with t_c the text
   embedding of the true category; m_object the unit vector, fixed per object, with equal cosines
   to t_c and to `object_confusers` labels drawn from the `confuser_pool` labels most similar to
   the true one (a poorly seen object is ambiguous between its category and its look-alikes:
   objectness about 1 / (object_confusers + 1), rather than confidently wrong); m_view a
   Dirichlet(`confusion_concentration`) mix of t_c and `confusers` pool labels drawn in each view;
   b = `object_confusion`;
   n isotropic Gaussian noise of expected norm `feature_noise`. The weight a grows with the
   visibility: it is set, per object, so that the probability of the true label under the
   paper's objectness (softmax of `calibration_scale` x cosine over the vocabulary, for the
   object's expected mix) is true_probability_min + (true_probability_max - true_probability_min) v.
   With the softmax scale of 50, a fixed a would make objectness jump from near 0 to near 1
   within a few hundredths of a; the calibration makes it track how much of the object the view
   shows. Fused over views, an instance's objectness rises as better views arrive.
5. Score = clip(0.3 + 0.7 v + N(0, 0.05), 0.05, 1).

Every draw comes from a generator seeded with (seed, robot, time_ns, frame_index, instance id), so
a frame's proposals do not depend on which other frames were processed, or in which order. Walls,
floor and ceiling are detected like objects (OVIR-3D does the same with a generic vocabulary),
except that their silhouette is not counted as hidden (they extend past every view, so truncation
says nothing about them); `detect_structure=False` skips them. Instance ids with no category are ignored.

`packaged` - real perception from models shipped in PyPI packages (see `scanfleet.models`)
----------------------------------------------------------------------------------------
Masks: MobileSAM prompted by every SSD-MobileNetV2 COCO detection's box (score >= `detector_min_score`),
then by a `grid_points` x `grid_points` point grid for what the detector missed (a point already inside
a kept mask is skipped; a point mask is kept when MobileSAM's predicted IoU and its stability are high
enough). Masks outside [`min_mask_fraction`, `max_mask_fraction`] of the image and duplicates
(IoU >= `duplicate_iou` with a better one) are dropped; at most `max_masks` per frame.

Labels: the masked crop (outside the mask: the crop's mean colour) goes through EfficientNet-lite3
(ImageNet-1k probabilities). Source classes are carried onto ScanNet200 by the stored table
`scanfleet/data/label_map.tsv` (`scanfleet.models.label_map`: nearest ScanNet200 name by MiniLM
cosine, matched from 0.8); an unmatched class keeps its probability out of the vocabulary. A
box-prompted mask mixes its detection (probability = the score on the detection's matched label) with
the classifier's at `detector_weight`. The result is a distribution q over the K labels with mass
m = sum(q) <= 1; masks with m < `min_label_mass` are not proposed.

Feature: f = normalise(q @ F_vocab + (1 - m) u), with u the unit vector at the same cosine to every
vocabulary label (its softmax is flat: "none of these"): the label's text embedding when the models
agree on one label, a mixture when they hesitate, pulled towards no label in particular by the mass
they put outside the vocabulary. (The vocabulary's mean would not do: its nearest label, 'shelf',
gets C^1 = 0.6 from it, so unknown masks would land in O_rec.) The segment stage fuses
these features over views and computes C_i = softmax(50 cos(f_i, F_vocab)) exactly as on CLIP
features, so objectness is whatever the models' confidence makes of it: nothing is calibrated to
visibility. Score = MobileSAM's predicted IoU of the mask.

`clip` - an image backend for real recordings
---------------------------------------------
Masks are the connected regions between depth discontinuities (and strong colour edges) of the
frame, the largest `max_masks` above `min_mask_fraction` of the image. Each mask's feature is the
image embedding of its padded bounding-box crop (pixels outside the mask set to the crop's mean
colour) from an open_clip image tower loaded lazily from a local checkpoint; its vocabulary must
come from the same model's text tower (`ClipProposer.vocabulary`). Without weights it raises an
`InputError` that says how to provide them. It is tested for its wiring only, with a tiny randomly
initialised model: no accuracy is claimed for it.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping, Protocol, Sequence

import numpy as np
from scipy import ndimage

from scanfleet.errors import ConfigError, InputError
from scanfleet.frames import Frame
from scanfleet.config import ClipProposerConfig, PackagedProposerConfig, SegmentConfig, SimDetectorConfig
from scanfleet.stages.vocabulary import Vocabulary, normalize_rows, vocabulary_from_encoder

log = logging.getLogger(__name__)

_CROSS = ndimage.generate_binary_structure(2, 1)


@dataclass(frozen=True)
class Proposal:
    """One 2D region: mask (H, W) bool, unit feature (D,) float32 in the vocabulary's space, score in (0, 1]."""

    mask: np.ndarray
    feature: np.ndarray
    score: float = 1.0


class Proposer(Protocol):
    """Anything that proposes feature-carrying masks for a frame."""

    def identity(self) -> str:
        """A string that changes whenever this proposer's output for the same frame could change."""

    def propose(self, frame: Frame) -> list[Proposal]:
        """The frame's proposals (possibly none)."""


def propose_frames(proposer: Proposer, frames: Sequence[Frame]) -> list[list[Proposal]]:
    """Proposals of every frame, in frame order."""
    return [proposer.propose(f) for f in frames]


# -- sim ------------------------------------------------------------------------------------------


def hidden_boundary_fraction(instance: np.ndarray, depth: np.ndarray, margin: float) -> dict[int, tuple[int, float]]:
    """Per instance id (> 0): (visible pixels, share of its boundary pixels on the image border or next to a nearer surface)."""
    inst = np.asarray(instance)
    h, w = inst.shape
    pad_id = np.pad(inst, 1, constant_values=-1)
    pad_d = np.pad(np.asarray(depth, dtype=np.float32), 1, constant_values=0.0)
    boundary = np.zeros((h, w), bool)
    hidden = np.zeros((h, w), bool)
    d0 = pad_d[1:-1, 1:-1]
    for dy, dx in ((-1, 0), (1, 0), (0, -1), (0, 1)):
        nid = pad_id[1 + dy:1 + dy + h, 1 + dx:1 + dx + w]
        nd = pad_d[1 + dy:1 + dy + h, 1 + dx:1 + dx + w]
        other = nid != inst
        boundary |= other
        hidden |= other & ((nid == -1) | ((nd > 0) & (d0 > 0) & (nd < d0 - margin)))
    ids, inverse, counts = np.unique(inst.ravel(), return_inverse=True, return_counts=True)
    n_boundary = np.bincount(inverse, weights=boundary.ravel(), minlength=len(ids))
    n_hidden = np.bincount(inverse, weights=hidden.ravel(), minlength=len(ids))
    out = {}
    for i, iid in enumerate(ids):
        if iid > 0:
            out[int(iid)] = (int(counts[i]), float(n_hidden[i] / n_boundary[i]) if n_boundary[i] > 0 else 0.0)
    return out


class SimDetector:
    """The simulated open-vocabulary detector (model in the module docstring); seeded and deterministic."""

    def __init__(self, vocab: Vocabulary, category_of: Mapping[int, str], cfg: SimDetectorConfig | None = None):
        self.vocab = vocab
        self.cfg = cfg or SimDetectorConfig()
        self.cfg.validate()
        self.category_of = {int(k): str(v) for k, v in category_of.items()}
        unknown = sorted({v for v in self.category_of.values() if v not in vocab.labels})
        if unknown:
            raise InputError(f"the sim detector got categories that are not in the vocabulary ({vocab.model_id}): {unknown}")
        self._row_of = {iid: vocab.index(label) for iid, label in self.category_of.items()}
        self._structure_rows = {vocab.index(x) for x in self.cfg.structure_labels if x in vocab.labels}
        sims = vocab.features @ vocab.features.T
        np.fill_diagonal(sims, -np.inf)
        pool = min(self.cfg.confuser_pool, len(vocab) - 1)
        self._pools = np.argsort(-sims, axis=1)[:, :pool] if pool > 0 else np.zeros((len(vocab), 0), int)
        self._warned_unknown: set[int] = set()
        self._objects: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    def identity(self) -> str:
        import json

        return json.dumps({"proposer": "sim", "cfg": self.cfg.__dict__, "vocab": self.vocab.model_id,
                           "vocab_labels": len(self.vocab), "categories": sorted(self.category_of.items())}, sort_keys=True, default=str)

    def propose(self, frame: Frame) -> list[Proposal]:
        """Proposals of one simulator frame (needs `frame.instance`)."""
        if frame.instance is None:
            raise InputError(f"frame {frame.frame_index} of robot {frame.robot} has no instance image: the sim detector "
                             "works on simulator frames only; use segment.proposer='packaged' for recordings")
        cfg = self.cfg
        inst = np.asarray(frame.instance)
        h, w = inst.shape
        if (h, w) != (frame.intrinsics.height, frame.intrinsics.width):
            raise InputError(f"frame {frame.frame_index}: instance image {inst.shape} does not match the intrinsics")
        stats = hidden_boundary_fraction(inst, frame.depth, cfg.occlusion_depth_margin)
        min_pixels = max(cfg.min_pixels, cfg.min_pixel_fraction * h * w)
        reference = cfg.reference_pixel_fraction * h * w
        slices = ndimage.find_objects(np.where(inst > 0, inst, 0).astype(np.int64)) if stats else []
        proposals = []
        for iid, (pixels, hidden) in sorted(stats.items()):
            row = self._row_of.get(iid)
            if row is None:
                if iid not in self._warned_unknown:
                    log.debug("sim detector: instance %d has no category; ignored", iid)
                    self._warned_unknown.add(iid)
                continue
            structure = row in self._structure_rows
            if structure:
                if not cfg.detect_structure:
                    continue
                hidden = 0.0  # walls, floor and ceiling extend past every view: truncation says nothing about them
            rng = np.random.default_rng([cfg.seed, max(frame.robot, 0), max(frame.time_ns, 0), frame.frame_index + 1, iid])
            if pixels < min_pixels or hidden > cfg.max_hidden_boundary or rng.random() < cfg.random_miss_rate:
                continue
            visibility = min(1.0, pixels / reference) * (1.0 - hidden)
            rs, cs = _padded_box(slices[iid - 1], cfg.band_width_px + 2, h, w)
            crop = self._imperfect_mask(inst[rs, cs] == iid, rng)
            if not crop.any():
                continue
            mask = np.zeros((h, w), bool)
            mask[rs, cs] = crop
            feature = self._feature(row, iid, visibility, rng)
            score = float(np.clip(0.3 + 0.7 * visibility + rng.normal(0.0, 0.05), 0.05, 1.0))
            proposals.append(Proposal(mask, feature, score))
        return proposals

    def _imperfect_mask(self, mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        cfg = self.cfg
        u = rng.random()
        if u < cfg.boundary_jitter / 2:
            eroded = ndimage.binary_erosion(mask, _CROSS)
            mask = eroded if eroded.any() else mask
        elif u < cfg.boundary_jitter:
            mask = ndimage.binary_dilation(mask, _CROSS)
        if rng.random() < cfg.band_drop:
            inner = ndimage.binary_erosion(mask, _CROSS, iterations=cfg.band_width_px)
            band = mask & ~inner
            rows, cols = np.nonzero(mask)
            theta = rng.uniform(0.0, 2.0 * np.pi)
            br, bc = np.nonzero(band)
            side = (br - rows.mean()) * np.sin(theta) + (bc - cols.mean()) * np.cos(theta) > 0
            dropped = mask.copy()
            dropped[br[side], bc[side]] = False
            if dropped.any():
                mask = dropped
        return mask

    def _ambiguous_mix(self, row: int, pool: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray | None:
        """The unit point in the span of the true label and k labels of its pool that has the same cosine to each of them."""
        k = min(k, len(pool))
        if k == 0:
            return None
        labels = np.concatenate([[row], rng.choice(pool, size=k, replace=False)])
        T = self.vocab.features[labels].astype(np.float64)
        weights = np.linalg.lstsq(T @ T.T, np.ones(k + 1), rcond=None)[0]
        mix = weights @ T
        norm = np.linalg.norm(mix)
        return mix / norm if norm > 1e-9 else T.mean(axis=0)

    def _confusion(self, row: int, pool: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray | None:
        """A Dirichlet mix of the true label and k labels of its pool: the embedding of an unsure detector."""
        k = min(k, len(pool))
        if k == 0:
            return None
        picked = np.concatenate([[row], rng.choice(pool, size=k, replace=False)])
        weights = rng.dirichlet(np.full(k + 1, self.cfg.confusion_concentration))
        return weights @ self.vocab.features[picked].astype(np.float64)

    def _object_mix(self, row: int, iid: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per object: its fixed confusion mix (D,) and the curve a -> probability of its true label (grid, values)."""
        cached = self._objects.get(iid)
        if cached is None:
            cfg = self.cfg
            F = self.vocab.features.astype(np.float64)
            pool = self._pools[row]
            own = self._ambiguous_mix(row, pool, cfg.object_confusers, np.random.default_rng([cfg.seed, iid, 7]))
            view_mean = (F[row] + F[pool].sum(axis=0)) / (len(pool) + 1) if len(pool) else None
            parts = [(cfg.object_confusion, own), (1.0 - cfg.object_confusion, view_mean)]
            parts = [(w, m) for w, m in parts if m is not None and w > 0]
            expected = sum(w * m for w, m in parts) / sum(w for w, _ in parts) if parts else np.zeros(F.shape[1])
            grid = np.linspace(0.0, 1.0, 41)
            feats = normalize_rows(grid[:, None] * F[row] + (1.0 - grid[:, None]) * expected)
            logits = (cfg.calibration_scale * feats @ self.vocab.features.T).astype(np.float64)
            logits -= logits.max(axis=1, keepdims=True)
            p = np.exp(logits)
            p_true = np.maximum.accumulate(p[:, row] / p.sum(axis=1))  # monotone for the inversion
            cached = (own if own is not None else np.zeros(F.shape[1]), grid, p_true)
            self._objects[iid] = cached
        return cached

    def clean_weight(self, row: int, iid: int, visibility: float) -> float:
        """The weight a of the true category's embedding for an object seen with this visibility (0-1)."""
        cfg = self.cfg
        _, grid, p_true = self._object_mix(row, iid)
        target = cfg.true_probability_min + (cfg.true_probability_max - cfg.true_probability_min) * visibility
        a = float(np.interp(target, p_true, grid)) if p_true[-1] > p_true[0] else float(visibility)
        return float(np.clip(a, cfg.clean_weight_min, cfg.clean_weight_max))

    def _feature(self, row: int, iid: int, visibility: float, rng: np.random.Generator) -> np.ndarray:
        cfg = self.cfg
        F = self.vocab.features
        own, _, _ = self._object_mix(row, iid)
        a = self.clean_weight(row, iid, visibility)
        per_view = self._confusion(row, self._pools[row], cfg.confusers, rng)
        if per_view is None:
            mix = own
        else:
            mix = cfg.object_confusion * own + (1.0 - cfg.object_confusion) * per_view
        f = a * F[row].astype(np.float64) + (1.0 - a) * mix
        if cfg.feature_noise > 0:
            f = f + rng.normal(0.0, cfg.feature_noise / np.sqrt(F.shape[1]), size=F.shape[1])
        return normalize_rows(f[None])[0]


def _padded_box(box: tuple[slice, slice], pad: int, h: int, w: int) -> tuple[slice, slice]:
    rs, cs = box
    return slice(max(0, rs.start - pad), min(h, rs.stop + pad)), slice(max(0, cs.start - pad), min(w, cs.stop + pad))


def categories_from_instances_table(table) -> dict[int, str]:
    """{instance id: category label} from a scene's instances table (columns instance_id|id and label|category)."""
    names = set(table.column_names)
    id_col = next((c for c in ("instance_id", "id", "instance") if c in names), None)
    label_col = next((c for c in ("label", "category", "class_name", "category_label") if c in names), None)
    if id_col is None or label_col is None:
        raise InputError(f"the scene's instances table has columns {sorted(names)}; the sim detector needs an instance id "
                         "column (instance_id) and a category column (label)")
    pairs = zip(table.column(id_col).to_pylist(), table.column(label_col).to_pylist())
    if "class_id" in names:  # class_id -1: an imported mesh's open-vocabulary name outside the vocabulary
        pairs = ((i, c) for (i, c), k in zip(pairs, table.column("class_id").to_pylist()) if k is None or k >= 0)
    return {int(i): str(c) for i, c in pairs}


# -- clip -----------------------------------------------------------------------------------------


def depth_segments(depth: np.ndarray, rgb: np.ndarray | None, cfg: ClipProposerConfig) -> list[np.ndarray]:
    """(H, W) bool masks: connected regions of valid depth between depth discontinuities and colour edges, largest first."""
    d = np.asarray(depth, dtype=np.float32)
    h, w = d.shape
    valid = np.isfinite(d) & (d > 0)
    cut = ~valid
    col = None if rgb is None or cfg.color_edge <= 0 else np.asarray(rgb, dtype=np.int32)
    for axis in (0, 1):
        a = d[:-1] if axis == 0 else d[:, :-1]
        b = d[1:] if axis == 0 else d[:, 1:]
        edge = np.abs(a - b) > cfg.depth_edge_relative * np.minimum(a, b) + cfg.depth_edge_absolute
        if col is not None:
            ca = col[:-1] if axis == 0 else col[:, :-1]
            cb = col[1:] if axis == 0 else col[:, 1:]
            edge |= np.abs(ca - cb).sum(axis=-1) > cfg.color_edge
        if axis == 0:
            cut[:-1] |= edge
        else:
            cut[:, :-1] |= edge
    labels, n = ndimage.label(~cut, structure=_CROSS)
    if n == 0:
        return []
    sizes = np.bincount(labels.ravel(), minlength=n + 1)
    sizes[0] = 0
    order = np.argsort(-sizes)
    min_size = max(1, cfg.min_mask_fraction * h * w)
    return [labels == k for k in order[: cfg.max_masks] if sizes[k] >= min_size]


class ImageTextEncoder(Protocol):
    """An image tower and a text tower that embed into one space (CLIP-like)."""

    model_id: str
    image_size: int

    def encode_images(self, images: np.ndarray) -> np.ndarray:
        """(B, S, S, 3) float32 RGB in [0, 1] -> (B, D) features."""

    def encode_texts(self, texts: Sequence[str]) -> np.ndarray:
        """n phrases -> (n, D) features."""


class TorchImageTextEncoder:
    """An ImageTextEncoder over torch callables: image_fn (B, 3, S, S) normalised -> (B, D); text_fn list[str] -> (n, D)."""

    def __init__(self, image_fn: Callable, text_fn: Callable, image_size: int, model_id: str,
                 mean: Sequence[float] = (0.48145466, 0.4578275, 0.40821073),
                 std: Sequence[float] = (0.26862954, 0.26130258, 0.27577711), device: str = "cpu"):
        self.image_fn, self.text_fn = image_fn, text_fn
        self.image_size, self.model_id, self.device = int(image_size), model_id, device
        self.mean = np.asarray(mean, np.float32)
        self.std = np.asarray(std, np.float32)

    def encode_images(self, images: np.ndarray) -> np.ndarray:
        import torch

        x = (np.asarray(images, np.float32) - self.mean) / self.std
        with torch.no_grad():
            t = torch.from_numpy(np.ascontiguousarray(x.transpose(0, 3, 1, 2))).to(self.device)
            return self.image_fn(t).float().cpu().numpy()

    def encode_texts(self, texts: Sequence[str]) -> np.ndarray:
        import torch

        with torch.no_grad():
            return self.text_fn(list(texts)).float().cpu().numpy()


def load_open_clip(model_name: str, weights: str | Path, device: str = "cpu") -> TorchImageTextEncoder:
    """An open_clip model from a local checkpoint as an ImageTextEncoder (imports open_clip lazily; never downloads)."""
    how = (f"download an open_clip checkpoint for {model_name!r} on a machine with network access (e.g. the "
           f"laion2b_s34b_b79k weights of ViT-B-32 as open_clip_pytorch_model.bin) and pass its path with "
           f"segment.clip.weights=PATH; or use segment.proposer='sim' on simulator frames")
    if not weights:
        raise InputError(f"the clip proposer needs local weights and none were given: {how}")
    path = Path(weights)
    if not path.is_file():
        raise InputError(f"the clip proposer's weights {path} do not exist: {how}")
    try:
        import open_clip
    except ImportError as exc:
        raise InputError("the clip proposer needs open_clip, which is not installed: pip install open_clip_torch==3.3.0 "
                         "(keep torch at the project's CPU build, e.g. with a constraint torch==2.13.0)") from exc
    import torch

    try:
        model, _, preprocess = open_clip.create_model_and_transforms(model_name, pretrained=str(path), device=device)
    except RuntimeError as exc:
        raise InputError(f"could not load {path} as open_clip {model_name!r}: {exc}") from exc
    model.eval()
    tokenizer = open_clip.get_tokenizer(model_name)
    image_size = model.visual.image_size
    image_size = int(image_size[0] if isinstance(image_size, (tuple, list)) else image_size)
    mean = getattr(model.visual, "image_mean", None) or open_clip.OPENAI_DATASET_MEAN
    std = getattr(model.visual, "image_std", None) or open_clip.OPENAI_DATASET_STD
    return TorchImageTextEncoder(
        model.encode_image, lambda texts: model.encode_text(tokenizer(texts).to(device)), image_size,
        f"open_clip:{model_name}:{path.name}:{path.stat().st_size}", mean, std, device)


class ClipProposer:
    """Depth-discontinuity masks with image-tower features; the encoder is loaded on first use from cfg.weights."""

    def __init__(self, cfg: ClipProposerConfig | None = None, encoder: ImageTextEncoder | None = None):
        self.cfg = cfg or ClipProposerConfig()
        self.cfg.validate()
        self._encoder = encoder

    @property
    def encoder(self) -> ImageTextEncoder:
        """The image/text encoder (loaded lazily from the configured local weights)."""
        if self._encoder is None:
            self._encoder = load_open_clip(self.cfg.model_name, self.cfg.weights, self.cfg.device)
        return self._encoder

    def identity(self) -> str:
        import json

        return json.dumps({"proposer": "clip", "cfg": self.cfg.__dict__, "encoder": self.encoder.model_id}, sort_keys=True, default=str)

    def vocabulary(self, labels_path: str | Path | None = None, cache_dir: str | Path | None = None) -> Vocabulary:
        """The label file embedded with this encoder's text tower (prompted), cached on disk under the encoder's id."""
        prompt = self.cfg.prompt
        return vocabulary_from_encoder(lambda labels: self.encoder.encode_texts([prompt.format(x) for x in labels]),
                                       f"{self.encoder.model_id}|{prompt}", labels_path, cache_dir)

    def propose(self, frame: Frame) -> list[Proposal]:
        """Masks between depth/colour edges, each with the unit image feature of its masked crop; score 1."""
        masks = depth_segments(frame.depth, frame.rgb, self.cfg)
        if not masks:
            return []
        crops = np.stack([self._crop(frame.rgb, m) for m in masks])
        feats = []
        for start in range(0, len(crops), self.cfg.batch_size):
            feats.append(self.encoder.encode_images(crops[start:start + self.cfg.batch_size]))
        features = normalize_rows(np.concatenate(feats))
        return [Proposal(m, f, 1.0) for m, f in zip(masks, features)]

    def _crop(self, rgb: np.ndarray, mask: np.ndarray) -> np.ndarray:
        import torch

        rows, cols = np.nonzero(mask)
        h, w = mask.shape
        pr = int(np.ceil(self.cfg.crop_padding * (rows.max() - rows.min() + 1)))
        pc = int(np.ceil(self.cfg.crop_padding * (cols.max() - cols.min() + 1)))
        r0, r1 = max(0, rows.min() - pr), min(h, rows.max() + pr + 1)
        c0, c1 = max(0, cols.min() - pc), min(w, cols.max() + pc + 1)
        crop = np.asarray(rgb[r0:r1, c0:c1], np.float32) / 255.0
        inside = mask[r0:r1, c0:c1]
        crop = np.where(inside[..., None], crop, crop[inside].mean(axis=0))
        size = self.encoder.image_size
        t = torch.from_numpy(np.ascontiguousarray(crop.transpose(2, 0, 1)))[None]
        t = torch.nn.functional.interpolate(t, size=(size, size), mode="bilinear", align_corners=False)
        return t[0].numpy().transpose(1, 2, 0)


# -- packaged -------------------------------------------------------------------------------------


def masked_crop(rgb: np.ndarray, mask: np.ndarray, padding: float) -> np.ndarray:
    """(h, w, 3) uint8 crop of the mask's padded box; pixels outside the mask get the mask's mean colour."""
    rows, cols = np.nonzero(mask)
    h, w = mask.shape
    pr = int(np.ceil(padding * (rows.max() - rows.min() + 1)))
    pc = int(np.ceil(padding * (cols.max() - cols.min() + 1)))
    r0, r1 = max(0, rows.min() - pr), min(h, rows.max() + pr + 1)
    c0, c1 = max(0, cols.min() - pc), min(w, cols.max() + pc + 1)
    crop = np.asarray(rgb[r0:r1, c0:c1])
    inside = mask[r0:r1, c0:c1]
    mean = crop[inside].mean(axis=0)
    return np.where(inside[..., None], crop, np.rint(mean)).astype(np.uint8)


def mask_iou_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(n, H, W) and (m, H, W) bool masks -> (n, m) IoU."""
    fa = a.reshape(len(a), -1).astype(np.float32)
    fb = b.reshape(len(b), -1).astype(np.float32)
    inter = fa @ fb.T
    union = fa.sum(1)[:, None] + fb.sum(1)[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1), 0.0)


@dataclass(frozen=True)
class LabelledMask:
    """A packaged-model mask before it becomes a Proposal: mask (H, W), distribution q (K,), mass, score, source."""

    mask: np.ndarray
    distribution: np.ndarray
    score: float
    source: str  # 'box' (a detection prompted it) or 'point'
    coco_id: int = 0


def equal_similarity_direction(features: np.ndarray) -> np.ndarray:
    """(D,) unit vector with the same cosine to every row of the (K, D) unit features (the least-norm solution):
    the embedding of "none of these labels", whose softmax over the vocabulary is flat."""
    F = np.asarray(features, np.float64)
    weights = np.linalg.lstsq(F @ F.T, np.ones(len(F)), rcond=None)[0]
    u = weights @ F
    norm = np.linalg.norm(u)
    return (u / norm if norm > 1e-9 else normalize_rows(F.mean(axis=0)[None])[0].astype(np.float64)).astype(np.float32)


class PackagedProposer:
    """MobileSAM masks labelled by the packaged COCO detector and ImageNet classifier (model in the module docstring)."""

    def __init__(self, vocab: Vocabulary, cfg: PackagedProposerConfig | None = None):
        from scanfleet.models.label_map import label_map

        self.vocab = vocab
        self.cfg = cfg or PackagedProposerConfig()
        self.cfg.validate()
        table = label_map()
        self._coco = table.projection("coco", 91, vocab.labels)
        self._imagenet = table.projection("imagenet", 1000, vocab.labels)
        self._generic = equal_similarity_direction(vocab.features)
        self._predictor = None
        self.masks_dropped_unlabelled = 0

    @property
    def predictor(self):
        """MobileSAM at the configured encoder size (loaded on first use)."""
        if self._predictor is None:
            from scanfleet.models.mobile_sam import MobileSamPredictor, load_mobile_sam

            self._predictor = MobileSamPredictor(self.cfg.encoder_size, load_mobile_sam())
        return self._predictor

    def identity(self) -> str:
        import json

        from scanfleet.hashing import sha256_file
        from scanfleet.models import packages
        from scanfleet.models.label_map import TABLE_PATH

        files = [f.identity() for f in (packages.MOBILE_SAM, packages.SSD_GRAPH, packages.EFFICIENTNET)]
        return json.dumps({"proposer": "packaged", "cfg": self.cfg.__dict__, "vocab": self.vocab.model_id, "files": files,
                           "label_map": sha256_file(TABLE_PATH)}, sort_keys=True, default=str)

    def labelled_masks(self, frame: Frame) -> list[LabelledMask]:
        """The frame's masks with their ScanNet200 label distributions (see the module docstring), computed with
        `cfg.threads` model threads (one by default), whatever the machine's cores or the last stage's setting."""
        from scanfleet.determinism import fixed_model_threads

        with fixed_model_threads(self.cfg.threads or 1):
            return self._labelled_masks(frame)

    def _labelled_masks(self, frame: Frame) -> list[LabelledMask]:
        from scanfleet.models.classifier import classify
        from scanfleet.models.detector import detect

        cfg = self.cfg
        rgb = np.asarray(frame.rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise InputError(f"frame {frame.frame_index} of robot {frame.robot}: the packaged proposer needs (H, W, 3) uint8 RGB, "
                             f"got {rgb.shape} {rgb.dtype}")
        h, w = rgb.shape[:2]
        dets = detect(rgb, cfg.detector_min_score)
        sam = self.predictor
        sam.set_image(rgb)
        masks, scores, sources, coco = [], [], [], []
        det_score: dict[int, float] = {}
        if dets:
            pred = sam.predict(boxes=np.array([d.box for d in dets], np.float32))
            masks += list(pred.masks)
            scores += [float(x) for x in pred.iou]
            sources += ["box"] * len(dets)
            coco += [d.coco_id for d in dets]
            det_score = {i: d.score for i, d in enumerate(dets)}
        if cfg.grid_points > 0:
            g = (np.arange(cfg.grid_points) + 0.5) / cfg.grid_points
            gx, gy = np.meshgrid(g * w, g * h)
            pts = np.stack([gx.ravel(), gy.ravel()], axis=1)
            if masks:
                covered = np.any(np.stack(masks), axis=0)
                pts = pts[~covered[np.clip(pts[:, 1].astype(int), 0, h - 1), np.clip(pts[:, 0].astype(int), 0, w - 1)]]
            if len(pts):
                pred = sam.predict(points=pts[:, None, :], multimask=True)
                keep = (pred.iou >= cfg.min_predicted_iou) & (pred.stability >= cfg.min_stability)
                for i in np.flatnonzero(keep):
                    masks.append(pred.masks[i])
                    scores.append(float(pred.iou[i]))
                    sources.append("point")
                    coco.append(0)
        if not masks:
            return []
        stack = np.stack(masks)
        area = stack.reshape(len(stack), -1).mean(axis=1)
        order = [i for i in np.argsort(-np.asarray(scores), kind="stable")
                 if cfg.min_mask_fraction <= area[i] <= cfg.max_mask_fraction]
        kept: list[int] = []
        for i in order:
            if kept and mask_iou_matrix(stack[i:i + 1], stack[kept]).max() >= cfg.duplicate_iou:
                continue
            kept.append(i)
            if len(kept) >= cfg.max_masks:
                break
        if not kept:
            return []
        structure = {i: self._structure_label(frame, stack[i]) if cfg.structure_from_geometry else None for i in kept}
        objects = [i for i in kept if structure[i] is None]  # the classifier's time goes to the masks a plane does not explain
        probs = dict(zip(objects, classify([masked_crop(rgb, stack[i], cfg.crop_padding) for i in objects]))) if objects else {}
        out = []
        for i in kept:
            q = np.zeros(len(self.vocab))
            if structure[i] is not None:
                q[structure[i]] = cfg.structure_confidence
            else:
                q = probs[i].astype(np.float64) @ self._imagenet
                if sources[i] == "box":
                    det = self._coco[coco[i]] * det_score[i]
                    q = cfg.detector_weight * det + (1.0 - cfg.detector_weight) * q
            out.append(LabelledMask(stack[i], q, scores[i], sources[i], coco[i]))
        return out

    def _structure_label(self, frame: Frame, mask: np.ndarray) -> int | None:
        """The vocabulary row of 'wall', 'floor' or 'ceiling' when the mask's depth is one large plane, else None.

        Uses only the frame's depth and pose (gravity is world -z): a plane whose normal is within 15 degrees of
        vertical is floor below the camera and ceiling above it; within 15 degrees of horizontal it is a wall. It
        must span at least structure_min_extent metres (5-95 % range) in its two in-plane directions and hold most
        of the mask (75 % of its points within 5 cm of the plane: masks bleed a little onto their neighbours)."""
        from scanfleet.geometry import backproject

        cfg = self.cfg
        depth = np.where(mask, np.asarray(frame.depth, np.float32), 0.0)
        pts, _ = backproject(depth, frame.intrinsics, frame.pose)
        if len(pts) < 30:
            return None
        inliers = pts
        for _ in range(3):  # refit on the inliers: a mask that bleeds onto a neighbour must not tilt the plane
            centre = np.median(inliers, axis=0)
            _, evecs = np.linalg.eigh(np.cov((inliers - centre).T))
            normal = evecs[:, 0]
            inliers = pts[np.abs((pts - centre) @ normal) <= 0.05]
            if len(inliers) < 0.75 * len(pts):
                return None
        in_plane = (inliers - centre) @ evecs[:, 1:]
        span = np.percentile(in_plane, 95, axis=0) - np.percentile(in_plane, 5, axis=0)
        if span.min() < cfg.structure_min_extent:
            return None
        nz = abs(float(normal[2]))
        if nz > np.cos(np.radians(15)):
            name = "floor" if inliers[:, 2].mean() < frame.pose[2, 3] else "ceiling"
        elif nz < np.sin(np.radians(15)):
            name = "wall"
        else:
            return None
        return self.vocab.index(name) if name in self.vocab.labels else None

    def feature(self, distribution: np.ndarray) -> np.ndarray:
        """(K,) distribution with mass m <= 1 -> (D,) unit feature normalise(q @ F_vocab + (1 - m) u)."""
        q = np.asarray(distribution, np.float64)
        mass = float(np.clip(q.sum(), 0.0, 1.0))
        return normalize_rows((q @ self.vocab.features.astype(np.float64) + (1.0 - mass) * self._generic)[None])[0]

    def propose(self, frame: Frame) -> list[Proposal]:
        """Proposals of one RGB frame: MobileSAM masks with label-mixture features, score = predicted IoU."""
        out = []
        for lm in self.labelled_masks(frame):
            if lm.distribution.sum() < self.cfg.min_label_mass:
                self.masks_dropped_unlabelled += 1
                continue
            out.append(Proposal(lm.mask, self.feature(lm.distribution), float(np.clip(lm.score, 0.05, 1.0))))
        return out


def resolve_proposer(cfg: SegmentConfig, has_scene_labels: bool, replay: bool) -> str:
    """The proposer 'auto' stands for: 'sim' on a scene with instance labels, 'packaged' on replays and unlabelled meshes."""
    if cfg.proposer != "auto":
        return cfg.proposer
    return "packaged" if replay or not has_scene_labels else "sim"


def make_proposer(cfg: SegmentConfig, vocab: Vocabulary | None = None, category_of: Mapping[int, str] | None = None,
                  encoder: ImageTextEncoder | None = None) -> Proposer:
    """The configured proposer: 'sim' needs the vocabulary and the scene's {instance id: category}; 'packaged' the
    vocabulary; 'clip' its weights. 'auto' becomes 'sim' when categories are given, else 'packaged'."""
    name = resolve_proposer(cfg, bool(category_of), replay=False)
    if name == "packaged":
        if vocab is None:
            raise ConfigError("segment.proposer='packaged' needs the vocabulary")
        return PackagedProposer(vocab, cfg.packaged)
    if name == "sim":
        if vocab is None or category_of is None:
            raise ConfigError("segment.proposer='sim' needs the vocabulary and the scene's instance categories")
        return SimDetector(vocab, category_of, cfg.sim)
    if name == "clip":
        return ClipProposer(cfg.clip, encoder)
    raise ConfigError(f"segment.proposer must be 'auto', 'sim', 'packaged' or 'clip', not {cfg.proposer!r}")
