"""Synthetic RGB-D views of a textured box corner (two walls and a floor), rendered by ray casting in numpy."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from scanfleet.stages.gaussians.frames import TrainingFrame

@pytest.fixture(autouse=True)
def _one_torch_thread():
    """Run these tests on one torch thread: tiny tensors gain nothing from two, and on a busy 2-core machine
    OpenMP's spinning workers make them up to 10x slower."""
    saved = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(saved)


# Planes n . p = c with a texture on the two in-plane axes: (normal, offset, axis u, axis v).
_PLANES = [
    (np.array([0.0, 1.0, 0.0]), 2.0, 0, 2),  # back wall y = 2
    (np.array([1.0, 0.0, 0.0]), -1.5, 1, 2),  # left wall x = -1.5
    (np.array([0.0, 0.0, 1.0]), 0.0, 0, 1),  # floor z = 0
]


def _texture(u: np.ndarray, v: np.ndarray, plane: int) -> np.ndarray:
    """Smooth colour pattern (blobs + stripes), different per plane, values in [0.1, 0.9]."""
    r = 0.5 + 0.4 * np.sin(3.0 * u + plane) * np.cos(2.0 * v)
    g = 0.5 + 0.4 * np.cos(2.5 * v - 1.3 * u + 2 * plane)
    b = 0.5 + 0.4 * np.sin(1.7 * (u + v) + 0.5 * plane)
    return np.stack([r, g, b], axis=-1)


def look_at(eye, target) -> np.ndarray:
    """Camera-to-world pose (OpenCV axes, world z up) at eye looking at target."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    fwd = target - eye
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([right, down, fwd], axis=1)
    pose[:3, 3] = eye
    return pose


def render_view(pose: np.ndarray, width: int = 64, height: int = 48, fov_deg: float = 70.0, frame_id: int = 0) -> TrainingFrame:
    """Ray-cast the box corner: rgb uint8 (H, W, 3), depth float32 camera z (H, W), pose, K."""
    f = (width / 2.0) / np.tan(np.radians(fov_deg) / 2.0)
    K = np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])
    ys, xs = np.mgrid[0:height, 0:width]
    dirs_cam = np.stack([(xs + 0.5 - K[0, 2]) / f, (ys + 0.5 - K[1, 2]) / f, np.ones_like(xs, float)], axis=-1)
    dirs = dirs_cam @ pose[:3, :3].T
    origin = pose[:3, 3]
    best_t = np.full((height, width), np.inf)
    rgb = np.zeros((height, width, 3))
    for i, (n, c, au, av) in enumerate(_PLANES):
        denom = dirs @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (c - origin @ n) / denom
        hit = origin + t[..., None] * dirs
        inside = (t > 0) & (hit[..., 0] >= -1.5 - 1e-6) & (hit[..., 1] <= 2.0 + 1e-6) & (hit[..., 2] >= -1e-6) & (hit[..., 2] <= 2.5)
        closer = inside & (t < best_t)
        best_t = np.where(closer, t, best_t)
        rgb = np.where(closer[..., None], _texture(hit[..., au], hit[..., av], i), rgb)
    depth = np.where(np.isfinite(best_t), best_t, 0.0).astype(np.float32)  # dirs have unit camera z: t is z
    return TrainingFrame(rgb=(np.clip(rgb, 0, 1) * 255).round().astype(np.uint8), depth=depth, pose=pose, K=K, frame_id=frame_id)


@pytest.fixture
def box_views():
    """Four training views and one held-out view of the textured box corner, 64x48."""
    target = np.array([-0.5, 1.2, 0.6])
    eyes = [(0.8, -1.2, 1.2), (0.3, -1.5, 1.0), (1.0, -0.8, 1.4), (0.0, -1.0, 1.1), (0.6, -1.1, 1.05)]
    views = [render_view(look_at(e, target), frame_id=i) for i, e in enumerate(eyes)]
    return views[:4], views[4]
