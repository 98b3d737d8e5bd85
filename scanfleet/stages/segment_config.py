"""Frozen configuration of the open-vocabulary segmentation stages (proposals, 3D fusion, objectness).

Defaults follow the paper where it gives a value: softmax scale lambda_e = 50, C_min = 0.2,
C_max = 0.6, instance points keyed on the 0.05 m grid of the occupied voxels H_occ. The fusion
thresholds are OVIR-3D's in spirit, tuned on the simulated detector (see `bench/bench_segment.py`).
These sections are meant to move into `scanfleet.config.RunConfig` later; every class has a
`validate()` that raises `ConfigError` like the sections there.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from scanfleet.errors import ConfigError


def _require(condition: bool, message: str) -> None:
    if not condition:
        raise ConfigError(message)


@dataclass(frozen=True)
class SimDetectorConfig:
    """The simulated open-vocabulary 2D detector (`sim` proposer); its model is in `scanfleet.stages.proposals`."""

    seed: int = 0
    """Seed of the detector's randomness; with the frame's robot, time and instance id it fixes every draw."""
    min_pixels: int = 8
    """An instance with fewer visible pixels than this is missed ..."""
    min_pixel_fraction: float = 0.002
    """... or with fewer than this share of the image's pixels (the larger of the two applies)."""
    max_hidden_boundary: float = 0.6
    """An instance is missed when more than this share of its silhouette lies on the image border or against a nearer
    surface (in the apartment sweep, 11 % of the objects' views; the median view has 0.35)."""
    occlusion_depth_margin: float = 0.05
    """A neighbouring pixel occludes when it is nearer by more than this (metres)."""
    random_miss_rate: float = 0.03
    """Chance that a detectable instance is missed anyway."""
    reference_pixel_fraction: float = 0.06
    """Visible pixels (as a share of the image) at which the size term of the visibility saturates at 1."""
    true_probability_min: float = 0.3
    """At visibility 0 a mask's feature gives its true label this probability under the objectness softmax ...
    (the weight a of the true category's embedding is solved per object for it)"""
    true_probability_max: float = 0.97
    """... and this one at visibility 1 (linear in between)."""
    calibration_scale: float = 50.0
    """Softmax scale the detector calibrates against: keep it equal to segment.softmax_scale."""
    clean_weight_min: float = 0.0
    """Lower clamp of the weight a."""
    clean_weight_max: float = 1.0
    """Upper clamp of the weight a."""
    object_confusion: float = 0.95
    """Share of the (1 - a) part that goes to the object's own ambiguity (fixed per object, like a detector that
    keeps hesitating between cabinet and kitchen cabinet for this one); the rest goes to confusers drawn in every view."""
    object_confusers: int = 3
    """Confusers fixed per object ..."""
    confusers: int = 2
    """... and confusers drawn per view; all come from the most similar labels ..."""
    confuser_pool: int = 8
    """... among this many nearest labels of the true one in the vocabulary."""
    confusion_concentration: float = 5.0
    """Dirichlet concentration of the confusers' weights: large spreads the confusion evenly (an unsure detector,
    low objectness), small lets one confuser dominate (a confidently wrong detector, high objectness)."""
    feature_noise: float = 0.1
    """Expected L2 norm of the isotropic Gaussian noise added to the feature before normalising."""
    boundary_jitter: float = 0.5
    """Chance that a mask is eroded or dilated by one pixel (half each)."""
    band_drop: float = 0.3
    """Chance that a boundary band on one random side of the mask is dropped."""
    band_width_px: int = 2
    """Width in pixels of the dropped boundary band."""
    detect_structure: bool = True
    """Detect walls, floor and ceiling too (as OVIR-3D does with a generic vocabulary); False skips them."""
    structure_labels: tuple[str, ...] = ("wall", "floor", "ceiling")
    """Categories treated as structure (skipped when detect_structure is False, left out of object recall)."""

    def validate(self) -> None:
        _require(self.min_pixels >= 1, "segment.sim.min_pixels must be at least 1")
        _require(0 <= self.min_pixel_fraction < 1, "segment.sim.min_pixel_fraction must be in [0, 1)")
        _require(0 < self.max_hidden_boundary <= 1, "segment.sim.max_hidden_boundary must be in (0, 1]")
        _require(self.occlusion_depth_margin >= 0, "segment.sim.occlusion_depth_margin must be non-negative")
        _require(0 <= self.random_miss_rate < 1, "segment.sim.random_miss_rate must be in [0, 1)")
        _require(0 < self.reference_pixel_fraction <= 1, "segment.sim.reference_pixel_fraction must be in (0, 1]")
        _require(0 <= self.clean_weight_min <= self.clean_weight_max <= 1,
                 "segment.sim needs 0 <= clean_weight_min <= clean_weight_max <= 1")
        _require(0 < self.true_probability_min <= self.true_probability_max < 1,
                 "segment.sim needs 0 < true_probability_min <= true_probability_max < 1")
        _require(self.calibration_scale > 0, "segment.sim.calibration_scale must be positive")
        _require(0 <= self.confusers <= self.confuser_pool and 0 <= self.object_confusers <= self.confuser_pool,
                 "segment.sim.confusers and object_confusers must be in [0, confuser_pool]")
        _require(0 <= self.object_confusion <= 1, "segment.sim.object_confusion must be in [0, 1]")
        _require(self.confusion_concentration > 0, "segment.sim.confusion_concentration must be positive")
        _require(self.feature_noise >= 0, "segment.sim.feature_noise must be non-negative")
        _require(0 <= self.boundary_jitter <= 1 and 0 <= self.band_drop <= 1, "segment.sim mask chances must be in [0, 1]")
        _require(self.band_width_px >= 1, "segment.sim.band_width_px must be at least 1")


@dataclass(frozen=True)
class ClipProposerConfig:
    """The `clip` proposer for real images: depth-discontinuity masks, features from an open_clip image tower."""

    model_name: str = "ViT-B-32"
    """open_clip architecture name of the weights (e.g. ViT-B-32, ViT-B-16)."""
    weights: str = ""
    """Path of a local open_clip checkpoint (.pt/.bin/.safetensors); nothing is downloaded."""
    device: str = "cpu"
    """torch device of the encoder."""
    prompt: str = "a photo of a {}"
    """Text prompt of each vocabulary label for the CLIP text tower."""
    depth_edge_relative: float = 0.04
    """Neighbouring pixels whose depths differ by more than this share of the nearer depth are split ..."""
    depth_edge_absolute: float = 0.03
    """... plus this many metres."""
    color_edge: float = 90.0
    """Neighbouring pixels whose RGB values differ by more than this (sum of absolute differences, 0-765) are split; 0 disables."""
    min_mask_fraction: float = 0.004
    """Connected regions smaller than this share of the image are not proposed."""
    max_masks: int = 24
    """At most this many masks per frame (the largest)."""
    crop_padding: float = 0.1
    """Context added around a mask's bounding box, as a share of its size, before the crop is encoded."""
    batch_size: int = 16
    """Crops encoded per forward pass."""

    def validate(self) -> None:
        _require(self.depth_edge_relative >= 0 and self.depth_edge_absolute >= 0, "segment.clip depth edge thresholds must be non-negative")
        _require(self.color_edge >= 0, "segment.clip.color_edge must be non-negative")
        _require(0 <= self.min_mask_fraction < 1, "segment.clip.min_mask_fraction must be in [0, 1)")
        _require(self.max_masks >= 1 and self.batch_size >= 1, "segment.clip.max_masks and batch_size must be at least 1")
        _require(self.crop_padding >= 0, "segment.clip.crop_padding must be non-negative")
        _require("{}" in self.prompt, "segment.clip.prompt must contain {} where the label goes")


@dataclass(frozen=True)
class SegmentConfig:
    """Online 3D instance segmentation: 2D proposals fused onto the surface points S (OVIR-3D style)."""

    proposer: str = "sim"
    """'sim' (simulated detector from the renderer's instance ids) or 'clip' (image backend with local weights)."""
    voxel_size: float = 0.05
    """Edge (m) of the grid that keys instance points: instances own voxels, so S may change between iterations."""
    projection: str = "surface"
    """How masks land on S: 'surface' projects every surface point into the view and keeps those on a mask pixel
    whose depth shows them (all of S under the mask, however dense S is); 'nearest' back-projects each mask pixel
    and snaps it to the nearest surface point within projection_radius (one point per pixel)."""
    projection_radius: float = 0.05
    """Distance (m): 'nearest' snaps a back-projected pixel to a surface point this close; 'surface' accepts a point
    whose depth is this close to the pixel's (plus the slack below)."""
    projection_slack_pixels: float = 1.0
    """'surface' also accepts this many pixel footprints (depth / focal length) of depth difference, for slanted surfaces."""
    depth_max: float = 5.0
    """Mask pixels deeper than this (m) are not projected."""
    min_region_voxels: int = 3
    """A projected region on fewer voxels than this is dropped (a mask with no usable depth)."""
    match_overlap: float = 0.4
    """A region joins the instances whose contact with it reaches this: the share of the smaller of the two voxel
    sets that lies in, or next to (26-neighbourhood), the other (a view that sees another side of an object touches
    what earlier views saw of it). When a region joins several instances they are merged into the oldest ..."""
    match_similarity: float = 0.9
    """... provided the cosine between the mask feature and the instance feature reaches this. Tuned on the sim
    detector: views of one object have cosine above 0.98 in 95 % of pairs, objects of other categories below 0.76 and
    other objects of the same category below 0.87 in half of the pairs. Re-tune for the clip backend."""
    merge_overlap: float = 0.5
    """Two instances merge when their contact (as for match_overlap) reaches this ..."""
    merge_similarity: float = 0.9
    """... and their features' cosine reaches this."""
    min_instance_points: int = 10
    """Instances owning fewer surface points than this are left out of the artifacts (they stay in the state)."""
    min_detections: int = 1
    """Instances fused from fewer detections than this are left out of the artifacts."""
    softmax_scale: float = 50.0
    """lambda_e: cosine similarities to the vocabulary are scaled by this before the softmax."""
    c_min: float = 0.2
    """C_min: instances with objectness below this are taken as noise and are not reconstruction instances."""
    c_max: float = 0.6
    """C_max: instances with objectness above this count as well reconstructed and are not reconstruction instances."""
    top_k: int = 3
    """Labels with scores kept per instance in the instances table."""
    plot_z_max: float = 1.9
    """The top-down instance map leaves out surface points above this height (m), so the ceiling does not hide the room."""
    sim: SimDetectorConfig = field(default_factory=SimDetectorConfig)
    """The simulated detector."""
    clip: ClipProposerConfig = field(default_factory=ClipProposerConfig)
    """The image backend."""

    def validate(self) -> None:
        _require(self.proposer in ("sim", "clip"), f"segment.proposer must be 'sim' or 'clip', not {self.proposer!r}")
        _require(0.005 <= self.voxel_size <= 0.5, "segment.voxel_size must be in [0.005, 0.5] m")
        _require(self.projection in ("surface", "nearest"), f"segment.projection must be 'surface' or 'nearest', not {self.projection!r}")
        _require(self.projection_radius > 0, "segment.projection_radius must be positive")
        _require(self.projection_slack_pixels >= 0, "segment.projection_slack_pixels must be non-negative")
        _require(self.depth_max > 0, "segment.depth_max must be positive")
        _require(self.min_region_voxels >= 1, "segment.min_region_voxels must be at least 1")
        for name in ("match_overlap", "merge_overlap"):
            _require(0 < getattr(self, name) <= 1, f"segment.{name} must be in (0, 1]")
        for name in ("match_similarity", "merge_similarity"):
            _require(-1 <= getattr(self, name) <= 1, f"segment.{name} must be in [-1, 1]")
        _require(self.min_instance_points >= 1 and self.min_detections >= 1, "segment.min_instance_points and min_detections must be at least 1")
        _require(self.softmax_scale > 0, "segment.softmax_scale must be positive")
        _require(0 <= self.c_min <= self.c_max <= 1, "segment needs 0 <= c_min <= c_max <= 1")
        _require(self.top_k >= 1, "segment.top_k must be at least 1")
        self.sim.validate()
        self.clip.validate()
