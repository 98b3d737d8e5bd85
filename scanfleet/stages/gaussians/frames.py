"""RGB-D frames as the 3DGS stages use them: validation, downscaling, and torch camera tensors."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import torch

log = logging.getLogger(__name__)


@dataclass
class TrainingFrame:
    """rgb (H, W, 3) uint8, depth (H, W) float32 metres (0 = invalid), pose camera-to-world (4, 4) float64, K (3, 3)."""

    rgb: np.ndarray
    depth: np.ndarray
    pose: np.ndarray
    K: np.ndarray
    frame_id: int = -1


@dataclass
class PreparedFrame:
    """A validated (optionally downscaled) frame with torch tensors for rendering and losses."""

    frame_id: int
    rgb: torch.Tensor  # (h, w, 3) float in [0, 1]
    depth: torch.Tensor  # (h, w) metres, 0 = invalid
    viewmat: torch.Tensor  # (4, 4) world-to-camera
    K: torch.Tensor  # (3, 3)
    pose: np.ndarray  # (4, 4) camera-to-world
    rgb_np: np.ndarray  # (h, w, 3) float32
    depth_np: np.ndarray  # (h, w) float32
    K_np: np.ndarray  # (3, 3) float64

    @property
    def width(self) -> int:
        return int(self.rgb.shape[1])

    @property
    def height(self) -> int:
        return int(self.rgb.shape[0])


def as_training_frame(frame, index: int = -1) -> TrainingFrame:
    """Accept a TrainingFrame, a scanfleet Frame (rgb, depth, pose, intrinsics) or a dict with those keys."""
    if isinstance(frame, TrainingFrame):
        return frame
    get = frame.get if isinstance(frame, dict) else lambda k, d=None: getattr(frame, k, d)
    K = get("K")
    if K is None:
        intr = get("intrinsics")
        K = getattr(intr, "matrix", intr)
    frame_id = get("frame_id", None)
    if frame_id is None:
        frame_id = get("frame_index", index)
    return TrainingFrame(rgb=get("rgb"), depth=get("depth"), pose=get("pose"), K=K, frame_id=int(frame_id if frame_id is not None else index))


def _downscale_mean(img: np.ndarray, factor: int) -> np.ndarray:
    h, w = img.shape[0] // factor * factor, img.shape[1] // factor * factor
    img = img[:h, :w]
    return img.reshape(h // factor, factor, w // factor, factor, *img.shape[2:]).mean(axis=(1, 3))


def _downscale_depth(depth: np.ndarray, factor: int) -> np.ndarray:
    """Mean of the valid (> 0) depths of each block; 0 where a block has none."""
    h, w = depth.shape[0] // factor * factor, depth.shape[1] // factor * factor
    d = depth[:h, :w].reshape(h // factor, factor, w // factor, factor)
    valid = d > 0
    count = valid.sum(axis=(1, 3))
    total = np.where(valid, d, 0.0).sum(axis=(1, 3))
    return np.where(count > 0, total / np.maximum(count, 1), 0.0).astype(np.float32)


def prepare_frame(frame, index: int = -1, downscale: int = 1, max_depth: float = np.inf, device="cpu") -> PreparedFrame | None:
    """Validate one frame (NaN/inf depth -> 0 with a warning) and downscale it; None (with a warning) if unusable."""
    try:
        f = as_training_frame(frame, index)
        rgb = np.asarray(f.rgb)
        depth = np.asarray(f.depth, dtype=np.float32)
        pose = np.asarray(f.pose, dtype=np.float64)
        K = np.asarray(f.K, dtype=np.float64)
    except Exception as exc:  # noqa: BLE001 - any malformed frame is skipped, not fatal
        log.warning("frame %d skipped: cannot read rgb/depth/pose/K (%s)", index, exc)
        return None
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.shape[0] == 0 or rgb.shape[1] == 0:
        log.warning("frame %d skipped: rgb has shape %s, expected (H, W, 3) with H, W > 0", f.frame_id, rgb.shape)
        return None
    if depth.shape != rgb.shape[:2]:
        log.warning("frame %d skipped: depth shape %s does not match rgb %s", f.frame_id, depth.shape, rgb.shape[:2])
        return None
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)) or K.shape != (3, 3) or not np.all(np.isfinite(K)):
        log.warning("frame %d skipped: malformed or non-finite pose / K", f.frame_id)
        return None
    bad = ~np.isfinite(depth)
    if bad.any():
        log.warning("frame %d: %d NaN/inf depth pixels treated as invalid (0)", f.frame_id, int(bad.sum()))
        depth = np.where(bad, 0.0, depth).astype(np.float32)
    depth = np.where((depth > 0) & (depth < max_depth), depth, 0.0).astype(np.float32)
    rgb = rgb.astype(np.float32) / 255.0 if rgb.dtype == np.uint8 else np.clip(rgb.astype(np.float32), 0.0, 1.0)
    if downscale > 1:
        if rgb.shape[0] < downscale or rgb.shape[1] < downscale:
            log.warning("frame %d skipped: %dx%d is smaller than the downscale factor %d", f.frame_id, rgb.shape[1], rgb.shape[0], downscale)
            return None
        rgb = _downscale_mean(rgb, downscale).astype(np.float32)
        depth = _downscale_depth(depth, downscale)
        K = K.copy()
        K[0, :] /= downscale
        K[1, :] /= downscale
    viewmat = np.linalg.inv(pose)
    return PreparedFrame(
        frame_id=f.frame_id,
        rgb=torch.as_tensor(rgb, device=device),
        depth=torch.as_tensor(depth, device=device),
        viewmat=torch.as_tensor(viewmat, dtype=torch.float32, device=device),
        K=torch.as_tensor(K, dtype=torch.float32, device=device),
        pose=pose,
        rgb_np=rgb,
        depth_np=depth,
        K_np=K,
    )
