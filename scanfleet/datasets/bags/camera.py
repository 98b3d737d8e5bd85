"""The camera of a bag: CameraInfo -> pinhole intrinsics and distortion, and undistortion without OpenCV.

ROS camera matrices put pixel centres at integer coordinates; scanfleet's Intrinsics (and COLMAP,
nerfstudio) put them at +0.5, so cx = K[0, 2] + 0.5.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from scanfleet.datasets.bag_writer import intrinsics_from_ros_k
from scanfleet.errors import InputError
from scanfleet.geometry import Intrinsics

DISTORTION_MODELS = ("plumb_bob", "rational_polynomial")

def distort_normalized(x: np.ndarray, y: np.ndarray, coeffs: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """Apply plumb_bob (k1 k2 p1 p2 k3) or rational_polynomial (.. k4 k5 k6) distortion to normalized coordinates."""
    d = np.zeros(8)
    c = np.asarray(coeffs, dtype=np.float64)[:8]
    d[: len(c)] = c
    k1, k2, p1, p2, k3, k4, k5, k6 = d
    r2 = x * x + y * y
    radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return xd, yd


def undistort_normalized(xd: np.ndarray, yd: np.ndarray, coeffs: Sequence[float], iterations: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """Invert `distort_normalized` by fixed-point iteration (as OpenCV's undistortPoints)."""
    x, y = np.array(xd, dtype=np.float64), np.array(yd, dtype=np.float64)
    for _ in range(iterations):
        dx, dy = distort_normalized(x, y, coeffs)
        x, y = x + (xd - dx), y + (yd - dy)
    return x, y


@dataclass(frozen=True)
class CameraModel:
    """A ROS CameraInfo: image size, row-major K (9), distortion D, model name, R (9) and P (12)."""

    width: int
    height: int
    k: tuple[float, ...]
    d: tuple[float, ...]
    distortion_model: str
    r: tuple[float, ...]
    p: tuple[float, ...]

    @property
    def has_distortion(self) -> bool:
        """True when any distortion coefficient is non-zero."""
        return any(abs(v) > 0 for v in self.d)

    def rectified_intrinsics(self) -> Intrinsics:
        """scanfleet intrinsics of the (undistorted) output images: P's camera if set and distorted, else K's."""
        p = np.asarray(self.p, dtype=np.float64)
        if self.has_distortion and p.size == 12 and p[0] > 0 and p[5] > 0:
            return intrinsics_from_ros_k(self.width, self.height, [p[0], p[1], p[2], p[4], p[5], p[6], 0, 0, 1])
        return intrinsics_from_ros_k(self.width, self.height, self.k)


class Undistorter:
    """Precomputed remap from a distorted camera (K, D) to its rectified camera: bilinear colour, nearest depth."""

    def __init__(self, camera: CameraModel) -> None:
        """Build the maps for one camera model."""
        if camera.distortion_model not in DISTORTION_MODELS:
            raise InputError(
                f"camera_info distortion model {camera.distortion_model!r} is not supported (supported: "
                f"{', '.join(DISTORTION_MODELS)}); set bags.undistort=False to use the images as they are")
        r = np.asarray(camera.r, dtype=np.float64).reshape(3, 3) if len(camera.r) == 9 and any(camera.r) else np.eye(3)
        out = camera.rectified_intrinsics()
        k = np.asarray(camera.k, dtype=np.float64).reshape(3, 3)
        h, w = camera.height, camera.width
        vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
        # ROS pixel coordinates of the output pixels -> normalized rays of the rectified camera.
        rays = np.stack([(uu - (out.cx - 0.5)) / out.fx, (vv - (out.cy - 0.5)) / out.fy, np.ones_like(uu)], axis=-1)
        rays = rays @ r  # rectified -> original camera frame (R maps original to rectified; R^T back)
        x, y = rays[..., 0] / rays[..., 2], rays[..., 1] / rays[..., 2]
        xd, yd = distort_normalized(x, y, camera.d)
        us = k[0, 0] * xd + k[0, 1] * yd + k[0, 2]
        vs = k[1, 1] * yd + k[1, 2]
        self.shape = (h, w)
        # nearest
        un, vn = np.round(us).astype(np.int64), np.round(vs).astype(np.int64)
        self.nearest_valid = ((un >= 0) & (un < w) & (vn >= 0) & (vn < h)).reshape(-1)
        self.nearest_index = (np.clip(vn, 0, h - 1) * w + np.clip(un, 0, w - 1)).reshape(-1)
        # bilinear
        valid = (us >= 0) & (us <= w - 1) & (vs >= 0) & (vs <= h - 1)
        u0 = np.clip(np.floor(us), 0, w - 2).astype(np.int64)
        v0 = np.clip(np.floor(vs), 0, h - 2).astype(np.int64)
        fu = np.clip(us - u0, 0, 1).astype(np.float32)
        fv = np.clip(vs - v0, 0, 1).astype(np.float32)
        i00 = (v0 * w + u0).astype(np.int32)
        self.bilinear_index = np.stack([i00, i00 + 1, i00 + w, i00 + w + 1]).reshape(4, -1)
        # fixed-point weights in 1/256 that sum to exactly 256 (0 outside the source image)
        weights = np.round(np.stack([(1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv]).reshape(3, -1) * 256).astype(np.int32)
        weights = np.concatenate([weights, 256 - weights.sum(axis=0, keepdims=True)]) * valid.reshape(1, -1)
        self.bilinear_weight = weights.astype(np.uint16)

    def color(self, rgb: np.ndarray) -> np.ndarray:
        """Undistort an (H, W, 3) uint8 image (bilinear; outside the source is black)."""
        h, w = self.shape
        rgba = np.zeros((h, w, 4), np.uint8)
        rgba[..., :3] = rgb
        packed = rgba.reshape(-1).view(np.uint32)  # one gather per corner moves all channels
        acc = np.zeros((h * w, 4), np.uint16)
        for i in range(4):
            acc += packed[self.bilinear_index[i]].view(np.uint8).reshape(-1, 4) * self.bilinear_weight[i][:, None]
        return ((acc[:, :3] + 128) >> 8).astype(np.uint8).reshape(h, w, 3)

    def depth(self, depth: np.ndarray) -> np.ndarray:
        """Undistort an (H, W) depth image (nearest neighbour; outside the source is 0 = invalid)."""
        out = depth.reshape(-1)[self.nearest_index]
        return np.where(self.nearest_valid, out, 0).astype(np.float32).reshape(self.shape)


def camera_model_from_msg(msg) -> CameraModel:
    """CameraModel of a sensor_msgs/CameraInfo message (ROS1 D, K, R, P or ROS2 d, k, r, p)."""
    def arr(name: str) -> tuple[float, ...]:
        value = getattr(msg, name, None)
        if value is None:
            value = getattr(msg, name.upper())
        return tuple(float(v) for v in np.asarray(value, dtype=np.float64).reshape(-1))

    return CameraModel(int(msg.width), int(msg.height), arr("k"), arr("d"), str(msg.distortion_model or "plumb_bob"), arr("r"), arr("p"))
