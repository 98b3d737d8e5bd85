"""The `segment` stage: online open-vocabulary 3D instance segmentation (OVIR-3D style) and objectness.

Each 2D proposal is projected onto the surface points S with the frame's depth and pose: by default
("surface") every point of S is projected into the view and counts when it falls on a mask pixel
whose depth shows it (|z - depth| <= projection_radius + projection_slack_pixels pixel footprints);
"nearest" instead back-projects each mask pixel and snaps it to the nearest point of S within
`projection_radius` (cKDTree), which misses points when S is denser than the pixels. The voxels
(on the `voxel_size` grid) of those points are the projected region R. R joins every existing 3D instance O that it touches
enough - the share of the smaller of R and O lying in or next to (26-neighbourhood) the other is at
least match_overlap - and whose feature agrees (cosine >= match_similarity); if it joins several,
they are merged (the region shows they are one object); if none, it starts a new instance. A joined
instance adds the region's voxels (one detection vote each) and its feature, weighted by the
evidence (projected pixels x score). After every frame, instances that have come to touch
(merge_overlap, merge_similarity) are merged into the older one.

Instances own voxels, not point indices, so S may grow or be rebuilt between iterations: each
iteration's surface points are assigned to the instance with the most votes in their voxel.

Objectness follows the paper: C_i = softmax(softmax_scale * cos(f_i, F_vocab)), label = arg max,
objectness C^1_i = max; the reconstruction instances O_rec have c_min <= C^1_i <= c_max. A control
(`objectness_control`) can replace C^1 by values cut from the observations: the iteration's values
permuted among the instances ('shuffled') or drawn from U(0, 1) ('uniform'); labels stay as seen.

Keyframes (`segment_frames`): with the 'motion' policy (the default for the image proposers, whose
cost is seconds per frame) a frame is segmented only when its camera is at least
`keyframe_translation` from every earlier keyframe's or looks at least `keyframe_rotation_deg` away
from it; the keyframes are part of the state, so a resumed run skips the same frames. The stage's
`segment_report` says how many frames it segmented and the proposer's seconds per keyframe.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import pyarrow as pa
from scipy.spatial import cKDTree

from scanfleet.errors import InputError
from scanfleet.frames import Frame
from scanfleet.stages.proposals import Proposal
from scanfleet.config import SegmentConfig
from scanfleet.schema import SEGMENT_REC_INSTANCES, make_table
from scanfleet.stages.vocabulary import Vocabulary, normalize_rows

log = logging.getLogger(__name__)

_BITS = 21
_OFFSET = 1 << (_BITS - 1)
_FIELD = (1 << _BITS) - 1


# -- voxel keys -----------------------------------------------------------------------------------


def voxel_coords(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """(N, 3) metres -> (N, 3) int64 voxel indices floor(p / voxel_size)."""
    return np.floor(np.asarray(points, dtype=np.float64) / voxel_size).astype(np.int64)


def pack_voxels(coords: np.ndarray) -> np.ndarray:
    """(N, 3) int voxel indices (each within +-2^20) -> (N,) int64 keys that sort like (ix, iy, iz)."""
    c = np.asarray(coords, dtype=np.int64).reshape(-1, 3) + _OFFSET
    if c.size and (c.min() < 0 or c.max() > _FIELD):
        raise InputError(f"voxel indices beyond +-{_OFFSET}: the points are too far from the origin for the voxel grid")
    return (c[:, 0] << (2 * _BITS)) | (c[:, 1] << _BITS) | c[:, 2]


def unpack_keys(keys: np.ndarray) -> np.ndarray:
    """(N,) int64 keys -> (N, 3) int64 voxel indices."""
    k = np.asarray(keys, dtype=np.int64)
    return np.stack([(k >> (2 * _BITS)) & _FIELD, (k >> _BITS) & _FIELD, k & _FIELD], axis=1) - _OFFSET


_NEIGHBOUR_OFFSETS = np.array([(dx << (2 * _BITS)) + (dy << _BITS) + dz
                               for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)], dtype=np.int64)


def _isin_sorted(keys: np.ndarray, sorted_keys: np.ndarray) -> np.ndarray:
    pos = np.searchsorted(sorted_keys, keys)
    pos[pos == len(sorted_keys)] = 0
    return sorted_keys[pos] == keys


def contact_count(keys: np.ndarray, other: np.ndarray) -> int:
    """How many of the keys (K,) have their own voxel or one of its 26 neighbours among the sorted unique keys `other`."""
    if len(keys) == 0 or len(other) == 0:
        return 0
    hit = _isin_sorted(keys, other)
    rest = keys[~hit]
    if len(rest) == 0:
        return len(keys)
    near = _isin_sorted((rest[:, None] + _NEIGHBOUR_OFFSETS[None, :]).ravel(), other).reshape(len(rest), -1).any(axis=1)
    return int(hit.sum() + near.sum())


def voxel_keys(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """(N, 3) metres -> (N,) int64 voxel keys."""
    return pack_voxels(voxel_coords(points, voxel_size))


def surface_points_from_frames(frames: Sequence[Frame], voxel_size: float = 0.05, depth_max: float = 5.0) -> np.ndarray:
    """(P, 3) float64 surface points: back-projected depth of the frames, one centroid per occupied voxel (a stand-in for S)."""
    from scanfleet.geometry import backproject

    chunks = []
    for f in frames:
        depth = np.where(np.isfinite(f.depth) & (f.depth <= depth_max), f.depth, 0.0)
        pts, _ = backproject(depth, f.intrinsics, f.pose)
        chunks.append(pts)
    if not chunks or sum(len(c) for c in chunks) == 0:
        return np.zeros((0, 3))
    pts = np.concatenate(chunks)
    _, inverse, counts = np.unique(voxel_keys(pts, voxel_size), return_inverse=True, return_counts=True)
    sums = np.stack([np.bincount(inverse, weights=pts[:, a]) for a in range(3)], axis=1)
    return sums / counts[:, None]


# -- state ----------------------------------------------------------------------------------------


@dataclass
class Instance3D:
    """One 3D instance: sorted unique voxel keys (K,) with detection votes (K,), evidence-weighted feature sum (D,)."""

    instance_id: int
    keys: np.ndarray
    votes: np.ndarray
    feature_sum: np.ndarray
    evidence: float
    detections: int
    lo: np.ndarray = field(default=None, repr=False)
    hi: np.ndarray = field(default=None, repr=False)

    def __post_init__(self):
        if self.lo is None or self.hi is None:
            self._update_box()

    @property
    def feature(self) -> np.ndarray:
        """(D,) unit fused feature f^3D."""
        n = np.linalg.norm(self.feature_sum)
        return (self.feature_sum / n if n > 0 else self.feature_sum).astype(np.float32)

    def _update_box(self) -> None:
        if len(self.keys):
            c = unpack_keys(self.keys)
            self.lo, self.hi = c.min(axis=0), c.max(axis=0)
        else:
            self.lo, self.hi = np.zeros(3, np.int64), np.full(3, -1, np.int64)

    def copy(self) -> "Instance3D":
        return Instance3D(self.instance_id, self.keys.copy(), self.votes.copy(), self.feature_sum.copy(), self.evidence,
                          self.detections, self.lo.copy(), self.hi.copy())

    def count_in(self, keys: np.ndarray) -> int:
        """How many of the sorted unique keys are among this instance's voxels."""
        if len(self.keys) == 0 or len(keys) == 0:
            return 0
        pos = np.searchsorted(self.keys, keys)
        pos[pos == len(self.keys)] = 0
        return int(np.count_nonzero(self.keys[pos] == keys))

    def add_region(self, keys: np.ndarray, feature: np.ndarray, weight: float) -> None:
        """Fuse a projected region (sorted unique keys) with its unit feature and evidence weight."""
        pos = np.searchsorted(self.keys, keys)
        safe = np.minimum(pos, max(len(self.keys) - 1, 0))
        present = (pos < len(self.keys)) & (self.keys[safe] == keys) if len(self.keys) else np.zeros(len(keys), bool)
        self.votes[pos[present]] += 1.0
        new = ~present
        if new.any():
            self.keys = np.insert(self.keys, pos[new], keys[new])
            self.votes = np.insert(self.votes, pos[new], np.ones(int(new.sum()), np.float32))
            c = unpack_keys(keys[new])
            self.lo = np.minimum(self.lo, c.min(axis=0)) if len(self.keys) > new.sum() else c.min(axis=0)
            self.hi = np.maximum(self.hi, c.max(axis=0)) if len(self.keys) > new.sum() else c.max(axis=0)
        self.feature_sum = self.feature_sum + weight * np.asarray(feature, np.float64)
        self.evidence += float(weight)
        self.detections += 1

    def absorb(self, other: "Instance3D") -> None:
        """Merge another instance into this one (voxel votes add up, features add by evidence)."""
        keys = np.concatenate([self.keys, other.keys])
        votes = np.concatenate([self.votes, other.votes])
        uniq, inverse = np.unique(keys, return_inverse=True)
        self.keys = uniq
        self.votes = np.bincount(inverse, weights=votes).astype(np.float32)
        self.feature_sum = self.feature_sum + other.feature_sum
        self.evidence += other.evidence
        self.detections += other.detections
        self._update_box()


@dataclass
class SegmentState:
    """The online segmentation between iterations: instances by id, the next free id, frames fused so far."""

    voxel_size: float
    instances: dict[int, Instance3D] = field(default_factory=dict)
    next_id: int = 1
    frames_seen: int = 0
    feature_dim: int = 0
    keyframes: np.ndarray = field(default_factory=lambda: np.zeros((0, 9)))
    """(N, 9) float64 per segmented frame: robot, frame_index, time_ns, camera position (3), viewing direction (3)."""

    def copy(self) -> "SegmentState":
        """A deep copy (segment() never changes the state it is given)."""
        return SegmentState(self.voxel_size, {k: v.copy() for k, v in self.instances.items()}, self.next_id,
                            self.frames_seen, self.feature_dim, self.keyframes.copy())

    def add_keyframe(self, frame: Frame) -> None:
        """Record a frame as segmented (its camera position and viewing direction)."""
        row = np.concatenate([[frame.robot, frame.frame_index, frame.time_ns], frame.pose[:3, 3], frame.pose[:3, 2]])
        self.keyframes = np.vstack([self.keyframes, row[None].astype(np.float64)])

    def new_instance(self, keys: np.ndarray, feature: np.ndarray, weight: float) -> Instance3D:
        """Start an instance from a projected region."""
        inst = Instance3D(self.next_id, keys.copy(), np.ones(len(keys), np.float32),
                          weight * np.asarray(feature, np.float64), float(weight), 1)
        self.instances[inst.instance_id] = inst
        self.next_id += 1
        return inst

    def to_tables(self) -> dict[str, pa.Table]:
        """The state as two tables: 'segment_state_instances' (features, evidence) and 'segment_instance_voxels'."""
        ids = sorted(self.instances)
        meta = {"voxel_size": repr(self.voxel_size), "next_id": str(self.next_id), "frames_seen": str(self.frames_seen),
                "feature_dim": str(self.feature_dim)}
        state = make_table("segment_state_instances", {
            "instance_id": list(ids),
            "feature_sum": [self.instances[i].feature_sum.astype(np.float32).tolist() for i in ids],
            "evidence": [self.instances[i].evidence for i in ids],
            "detections": [self.instances[i].detections for i in ids],
        }, meta)
        keys = [self.instances[i].keys for i in ids]
        all_keys = np.concatenate(keys) if keys else np.zeros(0, np.int64)
        coords = unpack_keys(all_keys)
        voxels = make_table("segment_instance_voxels", {
            "instance_id": np.repeat(np.asarray(ids, np.int32), [len(k) for k in keys]) if ids else np.zeros(0, np.int32),
            "ix": coords[:, 0], "iy": coords[:, 1], "iz": coords[:, 2],
            "votes": np.concatenate([self.instances[i].votes for i in ids]) if ids else np.zeros(0, np.float32),
        }, meta)
        k = self.keyframes
        keyframes = make_table("segment_keyframes", {
            "robot": k[:, 0].astype(np.int32), "frame_index": k[:, 1].astype(np.int32), "time_ns": k[:, 2].astype(np.int64),
            "x": k[:, 3], "y": k[:, 4], "z": k[:, 5], "dx": k[:, 6], "dy": k[:, 7], "dz": k[:, 8]}, meta)
        return {"segment_state_instances": state, "segment_instance_voxels": voxels, "segment_keyframes": keyframes}

    @staticmethod
    def from_tables(state: pa.Table, voxels: pa.Table, keyframes: pa.Table | None = None) -> "SegmentState":
        """Rebuild a state from its `to_tables` tables (a state stored before keyframes existed has none)."""
        meta = {k.decode(): v.decode() for k, v in (state.schema.metadata or {}).items()}
        try:
            out = SegmentState(float(meta["voxel_size"]), {}, int(meta["next_id"]), int(meta["frames_seen"]), int(meta["feature_dim"]))
        except KeyError as exc:
            raise InputError(f"segmentation state table lacks the metadata {exc}") from None
        vid = voxels.column("instance_id").to_numpy()
        coords = np.stack([voxels.column(c).to_numpy() for c in ("ix", "iy", "iz")], axis=1) if voxels.num_rows else np.zeros((0, 3), np.int64)
        keys = pack_voxels(coords)
        votes = voxels.column("votes").to_numpy().astype(np.float32)
        d = state.to_pydict()
        for i, iid in enumerate(d["instance_id"]):
            sel = vid == iid
            order = np.argsort(keys[sel])
            out.instances[iid] = Instance3D(int(iid), keys[sel][order], votes[sel][order], np.asarray(d["feature_sum"][i], np.float64),
                                            float(d["evidence"][i]), int(d["detections"][i]))
        if keyframes is not None and keyframes.num_rows:
            out.keyframes = np.stack([keyframes.column(c).to_numpy().astype(np.float64) for c in
                                      ("robot", "frame_index", "time_ns", "x", "y", "z", "dx", "dy", "dz")], axis=1)
        return out


# -- objectness -----------------------------------------------------------------------------------


def vocabulary_probabilities(features: np.ndarray, vocab_features: np.ndarray, scale: float = 50.0) -> np.ndarray:
    """(n, D) instance features, (K, D) unit vocabulary features -> (n, K) softmax(scale * cosine) per row."""
    f = normalize_rows(np.atleast_2d(features)).astype(np.float64)
    logits = scale * (f @ np.asarray(vocab_features, np.float64).T)
    logits -= logits.max(axis=1, keepdims=True)
    e = np.exp(logits)
    return e / e.sum(axis=1, keepdims=True)


def objectness(features: np.ndarray, vocab: Vocabulary, scale: float = 50.0) -> tuple[np.ndarray, np.ndarray]:
    """(n, D) features -> label rows L_i (n,) int and objectness C^1_i (n,) float: arg max and max of the softmax."""
    p = vocabulary_probabilities(features, vocab.features, scale)
    rows = p.argmax(axis=1)
    return rows, p[np.arange(len(p)), rows]


def objectness_control(c1: np.ndarray, control: str, seed: int = 0, iteration: int = 0) -> np.ndarray:
    """(n,) observed C^1 -> the values O_rec reads: as observed, permuted among the instances ('shuffled'), or U(0, 1) ('uniform')."""
    c = np.asarray(c1, np.float64)
    if control == "observed" or len(c) == 0:
        return c
    rng = np.random.default_rng([int(seed), int(iteration), 0x0B1EC7])
    if control == "shuffled":
        return rng.permutation(c)
    if control == "uniform":
        return rng.uniform(0.0, 1.0, size=len(c))
    raise InputError(f"objectness control must be 'observed', 'shuffled' or 'uniform', not {control!r}")


def reconstruction_mask(objectness_values: np.ndarray, c_min: float, c_max: float) -> np.ndarray:
    """(n,) bool: c_min <= C^1 <= c_max (the reconstruction instances O_rec)."""
    c = np.asarray(objectness_values)
    c = c if c.dtype in (np.float32, np.float64) else c.astype(np.float64)
    return (c >= c.dtype.type(c_min)) & (c <= c.dtype.type(c_max))  # thresholds in the values' precision


def reconstruction_instances(instances: pa.Table, c_min: float = 0.2, c_max: float = 0.6) -> pa.Table:
    """The rows of a segment_instances table that form O_rec, as a segment_rec_instances table."""
    keep = reconstruction_mask(instances.column("objectness").to_numpy(), c_min, c_max)
    sub = instances.filter(pa.array(keep))
    meta = {k.decode(): v.decode() for k, v in (instances.schema.metadata or {}).items() if k not in (b"doc", b"schema_version")}
    meta.update({"c_min": repr(c_min), "c_max": repr(c_max)})
    return make_table("segment_rec_instances", {name: sub.column(name) for name in SEGMENT_REC_INSTANCES.names}, meta)


# -- the stage ------------------------------------------------------------------------------------


class _Surface:
    """The surface points S of one segment call with their voxel keys, and how pixels land on them."""

    BLOCK = 1.0  # m, edge of the blocks that frustum culling tests

    def __init__(self, points: np.ndarray, keys: np.ndarray, cfg: SegmentConfig):
        self.points, self.keys = points, keys
        self._tree = cKDTree(points) if cfg.projection == "nearest" else None
        if self._tree is None:
            block = voxel_keys(points, self.BLOCK)
            self._order = np.argsort(block, kind="stable")
            uniq, starts = np.unique(block[self._order], return_index=True)
            self._starts = starts
            self._ends = np.append(starts[1:], len(points))
            self._centres = (unpack_keys(uniq) + 0.5) * self.BLOCK

    def _in_frustum(self, frame: Frame, depth_max: float) -> np.ndarray:
        """Indices of the points in blocks that may meet the view frustum (conservative)."""
        k = frame.intrinsics
        c = (self._centres - frame.pose[:3, 3]) @ frame.pose[:3, :3]
        r = 0.5 * np.sqrt(3.0) * self.BLOCK
        keep = (c[:, 2] >= -r) & (c[:, 2] <= depth_max + r)
        for axis, lo, hi, f in ((0, -k.cx, k.width - k.cx, k.fx), (1, -k.cy, k.height - k.cy, k.fy)):
            for slope, sign in ((hi / f, 1.0), (lo / f, -1.0)):
                # inside the plane through the camera centre: sign * (x - slope * z) <= 0, with margin r
                keep &= sign * (c[:, axis] - slope * c[:, 2]) <= r * np.sqrt(1.0 + slope * slope)
        sel = np.flatnonzero(keep)
        if len(sel) == 0:
            return np.zeros(0, np.int64)
        return np.concatenate([self._order[self._starts[b]:self._ends[b]] for b in sel])

    def hits(self, frame: Frame, depth: np.ndarray, pixels: np.ndarray, cfg: SegmentConfig) -> tuple[np.ndarray, np.ndarray]:
        """(pixel index, voxel key) pairs: which surface voxels the selected pixels (H*W bool) of a frame show."""
        k = frame.intrinsics
        if not pixels.any():
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        if self._tree is not None:
            pix = np.flatnonzero(pixels)
            rows, cols = np.divmod(pix, k.width)
            d = depth[pix].astype(np.float64)
            cam = np.stack([(cols + 0.5 - k.cx) / k.fx * d, (rows + 0.5 - k.cy) / k.fy * d, d], axis=1)
            world = cam @ frame.pose[:3, :3].T + frame.pose[:3, 3]
            dist, idx = self._tree.query(world, distance_upper_bound=cfg.projection_radius)
            hit = np.isfinite(dist)
            return pix[hit], self.keys[idx[hit]]
        # "surface": project S into the view; a point counts where it is what the pixel's depth shows
        candidates = self._in_frustum(frame, cfg.depth_max + cfg.projection_radius)
        cam = (self.points[candidates] - frame.pose[:3, 3]) @ frame.pose[:3, :3]
        z = cam[:, 2]
        front = np.flatnonzero(z > 1e-6)
        z = z[front]
        u = np.floor(k.fx * cam[front, 0] / z + k.cx).astype(np.int64)
        v = np.floor(k.fy * cam[front, 1] / z + k.cy).astype(np.int64)
        inside = (u >= 0) & (u < k.width) & (v >= 0) & (v < k.height)
        front, z, pix = front[inside], z[inside], (v * k.width + u)[inside]
        sel = pixels[pix]
        front, z, pix = front[sel], z[sel], pix[sel]
        d = depth[pix]
        tolerance = cfg.projection_radius + cfg.projection_slack_pixels * d / min(k.fx, k.fy)
        seen = np.abs(z - d) <= tolerance
        return pix[seen], self.keys[candidates[front[seen]]]


@dataclass
class _FrameReport:
    proposals: int = 0
    no_depth: int = 0
    matched: int = 0
    created: int = 0


def segment(state: SegmentState | None, surface_points: np.ndarray, frames: Sequence[Frame],
            proposals: Sequence[Sequence[Proposal]], vocab: Vocabulary, cfg: SegmentConfig | None = None,
            iteration: int = 0, proposer: str = "sim") -> tuple[SegmentState, dict[str, pa.Table]]:
    """Fuse the frames' proposals onto the surface points S (M, 3) metres; returns the new state and the artifact tables.

    Tables: segment_instances, segment_instance_points, segment_rec_instances, plus the state's
    segment_state_instances, segment_instance_voxels and segment_keyframes. The given state is not changed.
    `proposer` (the resolved name) picks the feature-similarity thresholds (`similarity_thresholds`).
    """
    cfg = cfg or SegmentConfig()
    cfg.validate()
    match_similarity, merge_similarity = similarity_thresholds(cfg, proposer)
    if len(frames) != len(proposals):
        raise InputError(f"segment got {len(frames)} frames but {len(proposals)} proposal lists; give one list per frame")
    if state is None:
        state = SegmentState(cfg.voxel_size, feature_dim=vocab.dim)
    else:
        if abs(state.voxel_size - cfg.voxel_size) > 1e-12:
            raise InputError(f"the segmentation state uses {state.voxel_size} m voxels but segment.voxel_size is {cfg.voxel_size}; "
                             "start a new state or keep the voxel size of the run")
        state = state.copy()
    if state.feature_dim and state.feature_dim != vocab.dim:
        raise InputError(f"the segmentation state holds {state.feature_dim}-d features but the vocabulary {vocab.dim}-d ({vocab.model_id})")
    state.feature_dim = vocab.dim
    points = np.asarray(surface_points, dtype=np.float64).reshape(-1, 3)
    finite = np.isfinite(points).all(axis=1)
    if not finite.all():
        log.warning("segment: %d non-finite surface points ignored", int((~finite).sum()))
    point_keys = np.full(len(points), -1, np.int64)
    point_keys[finite] = voxel_keys(points[finite], cfg.voxel_size)
    total = _FrameReport()
    if len(points) == 0 or not finite.any():
        if any(len(p) for p in proposals):
            log.warning("segment: no surface points yet; the %d frames' proposals were not fused", len(frames))
    else:
        surface = _Surface(points[finite], point_keys[finite], cfg)
        for frame, props in zip(frames, proposals):
            report = _fuse_frame(state, surface, frame, props, vocab.dim, cfg, match_similarity, merge_similarity)
            for name in ("proposals", "no_depth", "matched", "created"):
                setattr(total, name, getattr(total, name) + getattr(report, name))
            state.frames_seen += 1
    for frame in frames:
        state.add_keyframe(frame)
    if total.proposals and total.no_depth == total.proposals:
        log.warning("segment: none of the %d proposals of %d frames had valid depth on the surface points; nothing fused "
                    "(check that the frames' depth is in metres and that S covers what they see)", total.proposals, len(frames))
    elif total.no_depth:
        log.info("segment: %d of %d proposals had no valid depth on the surface points (beyond range or off S); skipped",
                 total.no_depth, total.proposals)
    if frames and total.proposals == 0:
        log.info("segment: the %d frames brought no proposals", len(frames))
    log.info("segment: %d frames, %d proposals, %d matched, %d new; %d instances",
             len(frames), total.proposals, total.matched, total.created, len(state.instances))
    tables = segment_tables(state, points, point_keys, vocab, cfg, iteration)
    return state, tables


def similarity_thresholds(cfg: SegmentConfig, proposer: str) -> tuple[float, float]:
    """(match, merge) feature cosines for the resolved proposer: 'packaged' has its own (its features are label mixtures)."""
    if proposer == "packaged":
        return cfg.packaged.match_similarity, cfg.packaged.merge_similarity
    return cfg.match_similarity, cfg.merge_similarity


def keyframe_policy(cfg: SegmentConfig, proposer: str) -> str:
    """'all' or 'motion': the configured policy, 'auto' resolved ('all' for the sim detector, else 'motion')."""
    if cfg.keyframes != "auto":
        return cfg.keyframes
    return "all" if proposer == "sim" else "motion"


def select_keyframes(state: SegmentState | None, frames: Sequence[Frame], cfg: SegmentConfig, proposer: str = "sim") -> list[int]:
    """Indices of the frames that add view: not within keyframe_translation (m) AND keyframe_rotation_deg of the
    viewing direction of any earlier keyframe (the state's, then those picked here, in frame order); at most
    max_keyframes of them (evenly spread) when that is set."""
    if keyframe_policy(cfg, proposer) == "all":
        return list(range(len(frames)))
    views = state.keyframes[:, 3:9] if state is not None and len(state.keyframes) else np.zeros((0, 6))
    cos_limit = np.cos(np.radians(cfg.keyframe_rotation_deg))
    picked = []
    for i, f in enumerate(frames):
        pos, direction = f.pose[:3, 3], f.pose[:3, 2]
        if len(views):
            near = np.linalg.norm(views[:, :3] - pos, axis=1) < cfg.keyframe_translation
            aligned = views[:, 3:] @ direction > cos_limit
            if np.any(near & aligned):
                continue
        picked.append(i)
        views = np.vstack([views, np.concatenate([pos, direction])[None]])
    if cfg.max_keyframes and len(picked) > cfg.max_keyframes:
        picked = [picked[int(k)] for k in np.unique(np.round(np.linspace(0, len(picked) - 1, cfg.max_keyframes)))]
    return picked


def segment_frames(state: SegmentState | None, surface_points: np.ndarray, frames: Sequence[Frame], proposer,
                   vocab: Vocabulary, cfg: SegmentConfig | None = None, iteration: int = 0,
                   proposer_name: str = "sim") -> tuple[SegmentState, dict[str, pa.Table]]:
    """Keyframes of the frames -> proposals -> `segment`; adds the 'segment_report' table (frames, keyframes, s/keyframe)."""
    import time

    from tqdm import tqdm

    cfg = cfg or SegmentConfig()
    picked = select_keyframes(state, frames, cfg, proposer_name)
    keyframes = [frames[i] for i in picked]
    start = time.perf_counter()
    slow = proposer_name != "sim" and len(keyframes) > 1
    proposals = [proposer.propose(f) for f in tqdm(keyframes, desc=f"segment ({proposer_name})", unit="keyframe",
                                                  disable=not slow, leave=False)]
    seconds = time.perf_counter() - start
    n_props = sum(len(p) for p in proposals)
    per = seconds / len(keyframes) if keyframes else 0.0
    log.info("segment: %d of %d frames are keyframes (%s), %d proposals, %.2f s per keyframe",
             len(keyframes), len(frames), keyframe_policy(cfg, proposer_name), n_props, per)
    state, tables = segment(state, surface_points, keyframes, proposals, vocab, cfg, iteration, proposer_name)
    tables["segment_report"] = make_table("segment_report", {
        "iteration": [iteration], "proposer": [proposer_name], "frames": [len(frames)], "keyframes": [len(keyframes)],
        "proposals": [n_props], "propose_s": [seconds], "seconds_per_keyframe": [per]})
    return state, tables


def _fuse_frame(state: SegmentState, surface: "_Surface", frame: Frame, props: Sequence[Proposal], dim: int,
                cfg: SegmentConfig, match_similarity: float, merge_similarity: float) -> _FrameReport:
    report = _FrameReport(proposals=len(props))
    name = f"frame {frame.frame_index} of robot {frame.robot}"
    if not props:
        log.debug("%s: no proposals", name)
        return report
    k = frame.intrinsics
    h, w = k.height, k.width
    union = np.zeros(h * w, bool)
    for p in props:
        if p.mask.shape != (h, w):
            raise InputError(f"{name}: a proposal mask is {p.mask.shape} but the frame is {h}x{w}")
        if np.shape(p.feature) != (dim,):
            raise InputError(f"{name}: a proposal feature has shape {np.shape(p.feature)} but the vocabulary is {dim}-d; "
                             "build the vocabulary with the proposer's own text encoder")
        union |= p.mask.ravel()
    depth = np.asarray(frame.depth, np.float32)
    if depth.shape != (h, w):
        raise InputError(f"{name}: depth {depth.shape} does not match the intrinsics {w}x{h}")
    valid_depth = (np.isfinite(depth) & (depth > 0) & (depth <= cfg.depth_max)).ravel()
    hit_pixels, hit_keys = surface.hits(frame, depth.ravel(), union & valid_depth, cfg)
    touched: set[int] = set()
    for p in sorted(props, key=lambda q: -q.score):
        inside = p.mask.ravel()[hit_pixels]
        if not inside.any():
            report.no_depth += 1
            continue
        region = np.unique(hit_keys[inside])
        if len(region) < cfg.min_region_voxels:
            report.no_depth += 1
            continue
        feature = np.asarray(p.feature, np.float32)
        weight = float(np.count_nonzero(p.mask.ravel() & valid_depth)) * float(p.score)
        matches = _matching_instances(state, region, feature, cfg.match_overlap, match_similarity)
        if not matches:
            inst = state.new_instance(region, feature, weight)
            report.created += 1
        else:
            inst = _absorb_all(state, matches)
            inst.add_region(region, feature, weight)
            report.matched += 1
            touched.difference_update(matches)
        touched.add(inst.instance_id)
    if report.no_depth:
        log.debug("%s: %d of %d proposals had no valid depth on the surface points; skipped", name, report.no_depth, len(props))
    if touched:
        merge_instances(state, cfg.merge_overlap, merge_similarity, touched)
    return report


def _candidates(state: SegmentState, lo: np.ndarray, hi: np.ndarray, exclude: int = -1) -> list[Instance3D]:
    """Instances whose voxel bounding box meets the box lo..hi (voxel indices, inclusive)."""
    insts = [inst for iid, inst in state.instances.items() if iid != exclude]
    if not insts:
        return []
    los = np.array([inst.lo for inst in insts])
    his = np.array([inst.hi for inst in insts])
    meets = np.all(los <= hi, axis=1) & np.all(his >= lo, axis=1)
    return [insts[i] for i in np.flatnonzero(meets)]


def _matching_instances(state: SegmentState, region: np.ndarray, feature: np.ndarray, min_overlap: float,
                        min_similarity: float) -> list[int]:
    """Ids of the instances a region (sorted unique keys) matches: overlap/min and feature cosine both high enough."""
    c = unpack_keys(region)
    lo, hi = c.min(axis=0), c.max(axis=0)
    out = []
    for inst in _candidates(state, lo - 1, hi + 1):
        if float(inst.feature @ feature) < min_similarity:
            continue
        if _contact_ratio(region, inst.keys, inst.lo, inst.hi, lo, hi, min_overlap) >= min_overlap:
            out.append(inst.instance_id)
    return out


def _contact_ratio(a: np.ndarray, b: np.ndarray, b_lo: np.ndarray, b_hi: np.ndarray, a_lo: np.ndarray, a_hi: np.ndarray,
                   threshold: float) -> float:
    """Share of the smaller of two sorted unique key sets whose voxels touch (or are in) the other.

    A value below threshold may be an upper bound only (the voxels of the smaller set near the other's box).
    """
    (small, large, lo, hi) = (a, b, b_lo, b_hi) if len(a) <= len(b) else (b, a, a_lo, a_hi)
    if len(small) == 0:
        return 0.0
    c = unpack_keys(small)
    near = np.all((c >= lo - 1) & (c <= hi + 1), axis=1)
    bound = near.sum() / len(small)
    if bound < threshold:
        return float(bound)
    return contact_count(small[near], large) / len(small)


def _absorb_all(state: SegmentState, ids: list[int]) -> Instance3D:
    """Merge the instances into the oldest of them (the smallest id) and return it."""
    ids = sorted(ids)
    keep = state.instances[ids[0]]
    for iid in ids[1:]:
        keep.absorb(state.instances.pop(iid))
        log.debug("a region joined instances %d and %d: merged", ids[0], iid)
    return keep


def merge_instances(state: SegmentState, min_overlap: float, min_similarity: float, among: set[int] | None = None) -> int:
    """Merge instance pairs with |A & B| / min(|A|, |B|) >= min_overlap and feature cosine >= min_similarity; returns merges done."""
    merges = 0
    pending = set(state.instances) if among is None else set(among) & set(state.instances)
    while pending:
        iid = pending.pop()
        inst = state.instances.get(iid)
        if inst is None:
            continue
        for other in _candidates(state, inst.lo - 1, inst.hi + 1, exclude=iid):
            if float(inst.feature @ other.feature) < min_similarity:
                continue
            ratio = _contact_ratio(inst.keys, other.keys, other.lo, other.hi, inst.lo, inst.hi, min_overlap)
            if ratio < min_overlap:
                continue
            keep, gone = (inst, other) if inst.instance_id < other.instance_id else (other, inst)
            keep.absorb(gone)
            del state.instances[gone.instance_id]
            pending.discard(gone.instance_id)
            pending.add(keep.instance_id)
            merges += 1
            log.debug("merged instance %d into %d (contact %.2f)", gone.instance_id, keep.instance_id, ratio)
            break
    return merges


# -- outputs --------------------------------------------------------------------------------------


def point_owners(state: SegmentState, point_keys: np.ndarray, eligible: Sequence[int] | None = None) -> np.ndarray:
    """(M,) int32 owning instance of each point's voxel key (0 = none): the eligible instance with the most votes there."""
    ids = sorted(state.instances) if eligible is None else sorted(eligible)
    out = np.zeros(len(point_keys), np.int32)
    if not ids or len(point_keys) == 0:
        return out
    keys = np.concatenate([state.instances[i].keys for i in ids])
    votes = np.concatenate([state.instances[i].votes for i in ids])
    owner = np.repeat(np.asarray(ids, np.int32), [len(state.instances[i].keys) for i in ids])
    order = np.lexsort((owner, -votes, keys))
    keys, owner = keys[order], owner[order]
    first = np.ones(len(keys), bool)
    first[1:] = keys[1:] != keys[:-1]
    keys, owner = keys[first], owner[first]
    pos = np.searchsorted(keys, point_keys)
    pos[pos == len(keys)] = 0
    hit = (keys[pos] == point_keys) & (point_keys >= 0)
    out[hit] = owner[pos[hit]]
    return out


def segment_tables(state: SegmentState, points: np.ndarray, point_keys: np.ndarray, vocab: Vocabulary,
                   cfg: SegmentConfig, iteration: int = 0) -> dict[str, pa.Table]:
    """The artifact tables of a state over this iteration's surface points (M, 3) and their voxel keys (M,)."""
    eligible = [i for i, inst in state.instances.items() if inst.detections >= cfg.min_detections]
    owners = point_owners(state, point_keys, eligible)
    for _ in range(2):  # instances too small to report give their points to the next best owner
        counts = np.bincount(owners, minlength=state.next_id)
        small = [i for i in eligible if counts[i] < cfg.min_instance_points]
        if not small:
            break
        eligible = [i for i in eligible if counts[i] >= cfg.min_instance_points]
        owners = point_owners(state, point_keys, eligible)
    counts = np.bincount(owners, minlength=state.next_id)
    ids = sorted(i for i in eligible if counts[i] >= cfg.min_instance_points)
    meta = {"iteration": str(iteration), "voxel_size": repr(cfg.voxel_size), "vocabulary": vocab.model_id,
            "softmax_scale": repr(cfg.softmax_scale)}
    n = len(ids)
    if n:
        features = np.stack([state.instances[i].feature for i in ids])
        probs = vocabulary_probabilities(features, vocab.features, cfg.softmax_scale)
    else:
        features = np.zeros((0, vocab.dim), np.float32)
        probs = np.zeros((0, len(vocab)))
    k = min(cfg.top_k, len(vocab))
    top = np.argsort(-probs, axis=1)[:, :k]
    rows = top[:, 0] if n else np.zeros(0, int)
    c1 = probs[np.arange(n), rows] if n else np.zeros(0)
    c1 = objectness_control(c1, cfg.objectness_control, cfg.control_seed, iteration)
    meta["objectness_control"] = cfg.objectness_control
    centroid, size = _owned_boxes(points, owners, ids)
    instances = make_table("segment_instances", {
        "iteration": np.full(n, iteration, np.int32),
        "instance_id": np.asarray(ids, np.int32),
        "label": [vocab.labels[r] for r in rows],
        "class_id": vocab.class_ids[rows] if n else np.zeros(0, np.int32),
        "objectness": c1.astype(np.float32),
        "point_count": counts[ids].astype(np.int32) if n else np.zeros(0, np.int32),
        "voxel_count": np.asarray([len(state.instances[i].keys) for i in ids], np.int32),
        "detections": np.asarray([state.instances[i].detections for i in ids], np.int32),
        "evidence": np.asarray([state.instances[i].evidence for i in ids], np.float32),
        "top_labels": [[vocab.labels[r] for r in t] for t in top],
        "top_scores": [probs[j, t].astype(np.float32).tolist() for j, t in enumerate(top)],
        "cx": centroid[:, 0], "cy": centroid[:, 1], "cz": centroid[:, 2],
        "size_x": size[:, 0], "size_y": size[:, 1], "size_z": size[:, 2],
        "feature": [f.tolist() for f in features],
    }, meta)
    owned = np.flatnonzero(owners > 0)
    coords = unpack_keys(point_keys[owned])
    instance_points = make_table("segment_instance_points", {
        "point_index": owned.astype(np.int32),
        "x": points[owned, 0], "y": points[owned, 1], "z": points[owned, 2],
        "ix": coords[:, 0], "iy": coords[:, 1], "iz": coords[:, 2],
        "instance_id": owners[owned],
    }, meta)
    rec = reconstruction_instances(instances, cfg.c_min, cfg.c_max)
    tables = {"segment_instances": instances, "segment_instance_points": instance_points, "segment_rec_instances": rec}
    tables.update(state.to_tables())
    return tables


def _owned_boxes(points: np.ndarray, owners: np.ndarray, ids: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) centroid and (n, 3) axis-aligned extent of the points owned by each id (ids all own points)."""
    n = len(ids)
    if n == 0:
        return np.zeros((0, 3)), np.zeros((0, 3))
    sel = np.flatnonzero(owners > 0)
    order = sel[np.argsort(owners[sel], kind="stable")]
    grouped = owners[order]
    starts = np.searchsorted(grouped, ids)
    pts = points[order]
    counts = np.diff(np.append(starts, len(order)))
    sums = np.add.reduceat(pts, starts, axis=0)
    lo = np.minimum.reduceat(pts, starts, axis=0)
    hi = np.maximum.reduceat(pts, starts, axis=0)
    return sums / counts[:, None], hi - lo


def point_instance_array(instance_points: pa.Table, n_points: int) -> np.ndarray:
    """(n_points,) int32 instance id of each surface point (0 = none) from a segment_instance_points table."""
    out = np.zeros(n_points, np.int32)
    out[instance_points.column("point_index").to_numpy()] = instance_points.column("instance_id").to_numpy()
    return out


# -- picture --------------------------------------------------------------------------------------


def draw_instance_map(ax, points: np.ndarray, point_instance: np.ndarray, instances: pa.Table, z_max: float = 1.9,
                      structure_labels: Sequence[str] = ("wall", "floor", "ceiling")) -> None:
    """Top-down instance map on a matplotlib axis: points (M, 3) coloured by instance, objects labelled with objectness."""
    import matplotlib

    pts = np.asarray(points)
    inst = np.asarray(point_instance)
    keep = pts[:, 2] <= z_max if len(pts) else np.zeros(0, bool)
    d = instances.to_pydict()
    label_of = dict(zip(d["instance_id"], d["label"]))
    structure = {i for i, lab in label_of.items() if lab in structure_labels}
    is_structure = np.isin(inst, list(structure)) if structure else np.zeros(len(inst), bool)
    background = keep & ((inst == 0) | is_structure)
    ax.scatter(pts[background, 0], pts[background, 1], s=0.3, c="0.8", linewidths=0, rasterized=True)
    objects = keep & (inst > 0) & ~is_structure
    if objects.any():
        order = np.argsort(pts[objects, 2])
        cmap = matplotlib.colormaps["tab20"]
        colors = cmap((inst[objects][order] * 7) % 20)
        ax.scatter(pts[objects][order, 0], pts[objects][order, 1], s=1.0, c=colors, linewidths=0, rasterized=True)
    for iid, label, c1, x, y, z in zip(d["instance_id"], d["label"], d["objectness"], d["cx"], d["cy"], d["cz"]):
        if iid in structure or z > z_max:
            continue
        ax.text(x, y, f"{label}\n{c1:.2f}", fontsize=5, ha="center", va="center",
                bbox=dict(boxstyle="round,pad=0.1", fc="white", alpha=0.6, lw=0))
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal")


def save_instance_topdown(path: str | Path, points: np.ndarray, point_instance: np.ndarray, instances: pa.Table,
                          cfg: SegmentConfig | None = None, title: str = "instances (label, objectness)") -> Path:
    """Write the top-down instance map PNG (matplotlib Agg) of surface points (M, 3) with their instance ids (M,)."""
    from matplotlib.figure import Figure  # no pyplot: the process's backend (a notebook's inline one) stays as it is

    cfg = cfg or SegmentConfig()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig = Figure(figsize=(8, 8), dpi=150)
    ax = fig.add_subplot()
    draw_instance_map(ax, points, point_instance, instances, cfg.plot_z_max, cfg.sim.structure_labels)
    ax.set_title(title)
    fig.savefig(path, bbox_inches="tight")
    return path
