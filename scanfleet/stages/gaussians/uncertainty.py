"""Surface uncertainty after GS-Planner: per-pixel projection loss cached in hashed occupied voxels (H_occ)."""

from __future__ import annotations

import logging

import numpy as np
import torch

from scanfleet.config import UncertaintyConfig
from scanfleet.stages.gaussians.frames import prepare_frame
from scanfleet.stages.gaussians.model import GaussianMap

log = logging.getLogger(__name__)

_OFFSET = 1 << 20  # voxel coordinates in [-2^20, 2^20) per axis (+-52 km at 5 cm) pack into one int64
_MASK = (1 << 21) - 1


def pack_voxel_keys(ijk: np.ndarray) -> np.ndarray:
    """(n, 3) int voxel coordinates -> (n,) int64 keys (21 bits per axis)."""
    ijk = np.asarray(ijk, dtype=np.int64) + _OFFSET
    if ijk.size and (ijk.min() < 0 or ijk.max() > _MASK):
        raise ValueError("voxel coordinates out of the packable range (+-2^20 voxels per axis)")
    return (ijk[:, 0] << 42) | (ijk[:, 1] << 21) | ijk[:, 2]


def unpack_voxel_keys(keys: np.ndarray) -> np.ndarray:
    """(n,) int64 keys -> (n, 3) int64 voxel coordinates."""
    keys = np.asarray(keys, dtype=np.int64)
    return np.stack([(keys >> 42) & _MASK, (keys >> 21) & _MASK, keys & _MASK], axis=1) - _OFFSET


class OccupiedVoxelCache:
    """H_occ: per occupied voxel (voxel_size m), the running mean of the observed surface points and their losses.

    A voxel is created by its first observation (it takes that point and loss); every later observation
    updates both as a count-weighted running mean, so the result does not depend on observation order.
    """

    def __init__(self, voxel_size: float = 0.05):
        if not voxel_size > 0:
            raise ValueError(f"voxel_size must be > 0, got {voxel_size}")
        self.voxel_size = float(voxel_size)
        self.keys = np.zeros(0, dtype=np.int64)  # sorted
        self.point_sum = np.zeros((0, 3), dtype=np.float64)
        self.loss_sum = np.zeros(0, dtype=np.float64)
        self.count = np.zeros(0, dtype=np.int64)

    def __len__(self) -> int:
        return int(len(self.keys))

    def add(self, points: np.ndarray, losses: np.ndarray) -> None:
        """Insert (n, 3) world points (metres) with their (n,) losses; non-finite entries are dropped."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        losses = np.asarray(losses, dtype=np.float64).reshape(-1)
        if len(points) != len(losses):
            raise ValueError(f"{len(points)} points but {len(losses)} losses")
        ok = np.isfinite(points).all(axis=1) & np.isfinite(losses)
        if not ok.all():
            log.warning("H_occ: %d non-finite points/losses dropped", int((~ok).sum()))
            points, losses = points[ok], losses[ok]
        if len(points) == 0:
            return
        keys = pack_voxel_keys(np.floor(points / self.voxel_size).astype(np.int64))
        uniq, inverse = np.unique(keys, return_inverse=True)
        n_new = len(uniq)
        p_sum = np.zeros((n_new, 3))
        np.add.at(p_sum, inverse, points)
        l_sum = np.bincount(inverse, weights=losses, minlength=n_new)
        cnt = np.bincount(inverse, minlength=n_new).astype(np.int64)
        pos = np.searchsorted(self.keys, uniq)
        exists = (pos < len(self.keys)) & (self.keys[np.minimum(pos, len(self.keys) - 1)] == uniq) if len(self.keys) else np.zeros(n_new, bool)
        hit = pos[exists]
        self.point_sum[hit] += p_sum[exists]
        self.loss_sum[hit] += l_sum[exists]
        self.count[hit] += cnt[exists]
        fresh = ~exists
        if fresh.any():
            keys_all = np.concatenate([self.keys, uniq[fresh]])
            order = np.argsort(keys_all, kind="stable")
            self.keys = keys_all[order]
            self.point_sum = np.concatenate([self.point_sum, p_sum[fresh]])[order]
            self.loss_sum = np.concatenate([self.loss_sum, l_sum[fresh]])[order]
            self.count = np.concatenate([self.count, cnt[fresh]])[order]

    def surface_points(self) -> np.ndarray:
        """S: (M, 3) mean observed point per occupied voxel, metres."""
        return self.point_sum / np.maximum(self.count, 1)[:, None]

    def uncertainty(self) -> np.ndarray:
        """U_gs: (M,) mean projection loss per occupied voxel."""
        return self.loss_sum / np.maximum(self.count, 1)

    def voxel_coordinates(self) -> np.ndarray:
        """(M, 3) integer voxel coordinates."""
        return unpack_voxel_keys(self.keys)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Column arrays (for a Parquet artifact): ix, iy, iz, x, y, z, uncertainty, count."""
        ijk, s = self.voxel_coordinates(), self.surface_points()
        return {"ix": ijk[:, 0], "iy": ijk[:, 1], "iz": ijk[:, 2], "x": s[:, 0], "y": s[:, 1], "z": s[:, 2],
                "uncertainty": self.uncertainty(), "count": self.count.copy()}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], voxel_size: float = 0.05) -> "OccupiedVoxelCache":
        """Inverse of to_arrays()."""
        cache = cls(voxel_size)
        ijk = np.stack([np.asarray(arrays[k], dtype=np.int64) for k in ("ix", "iy", "iz")], axis=1)
        count = np.asarray(arrays["count"], dtype=np.int64)
        order = np.argsort(pack_voxel_keys(ijk), kind="stable")
        cache.keys = pack_voxel_keys(ijk)[order]
        pts = np.stack([np.asarray(arrays[k], dtype=np.float64) for k in ("x", "y", "z")], axis=1)
        cache.point_sum = (pts * count[:, None])[order]
        cache.loss_sum = (np.asarray(arrays["uncertainty"], dtype=np.float64) * count)[order]
        cache.count = count[order]
        return cache


def projection_loss(rendered_rgb: np.ndarray, rendered_depth: np.ndarray, rgb: np.ndarray, depth: np.ndarray,
                    lambda_depth: float = 0.5) -> np.ndarray:
    """Per-pixel L_proj (H, W) = mean_c |rgb_render - rgb| + lambda_depth * |depth_render - depth| (depth term 0 where
    the measured depth is invalid). Colours in [0, 1], depths in metres."""
    color = np.abs(np.asarray(rendered_rgb, np.float64) - np.asarray(rgb, np.float64)).mean(axis=-1)
    depth = np.asarray(depth, np.float64)
    depth_err = np.where(depth > 0, np.abs(np.asarray(rendered_depth, np.float64) - depth), 0.0)
    return color + lambda_depth * depth_err


def update_surface_uncertainty(gmap: GaussianMap, frames, cache: OccupiedVoxelCache | None = None,
                               cfg: UncertaintyConfig = UncertaintyConfig()):
    """Render each frame, compute L_proj, back-project it with the measured depth into H_occ.

    Returns (cache, S (M, 3) surface points in metres, U_gs (M,) uncertainty). The rendered depth is the
    accumulated depth sum_i w_i z_i, so surfaces the map leaves transparent count as unexplained.
    """
    if cache is None:
        cache = OccupiedVoxelCache(cfg.voxel_size)
    elif abs(cache.voxel_size - cfg.voxel_size) > 1e-12:
        raise ValueError(f"cache voxel size {cache.voxel_size} differs from cfg.voxel_size {cfg.voxel_size}")
    # All frames' points go into the cache in one add (a count-weighted mean does not depend on the order): one
    # merge into the sorted voxel keys instead of one per frame.
    points, losses = [], []
    for index, raw in enumerate(frames):
        frame = prepare_frame(raw, index, cfg.image_downscale, cfg.max_depth, gmap.device)
        if frame is None:
            continue
        valid = frame.depth_np > 0
        if not valid.any():
            log.warning("frame %d has no valid depth: no surface uncertainty from it", frame.frame_id)
            continue
        if len(gmap):
            with torch.no_grad():
                rgb, _, _, info = gmap.render(frame.viewmat, frame.K, frame.width, frame.height, backend=cfg.backend,
                                              far=cfg.max_depth)
            rendered_rgb, rendered_depth = rgb.cpu().numpy(), info["accumulated_depth"].cpu().numpy()
        else:
            rendered_rgb = np.zeros_like(frame.rgb_np)
            rendered_depth = np.zeros_like(frame.depth_np)
        loss = projection_loss(rendered_rgb, rendered_depth, frame.rgb_np, frame.depth_np, cfg.lambda_depth)
        s = max(1, int(cfg.pixel_stride))
        ys, xs = np.nonzero(valid[::s, ::s])
        ys, xs = ys * s, xs * s
        d = frame.depth_np[ys, xs].astype(np.float64)
        K = frame.K_np
        cam = np.stack([(xs + 0.5 - K[0, 2]) / K[0, 0] * d, (ys + 0.5 - K[1, 2]) / K[1, 1] * d, d], axis=1)
        points.append(cam @ frame.pose[:3, :3].T + frame.pose[:3, 3])
        losses.append(loss[ys, xs])
    if points:
        cache.add(np.concatenate(points), np.concatenate(losses))
    return cache, cache.surface_points(), cache.uncertainty()
