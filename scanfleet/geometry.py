"""Conventions: frames, poses, viewpoints, intrinsics and their converters.

World: right-handed, z up, metres. Camera: OpenCV (x right, y down, z forward).
A pose is camera-to-world, a 4x4 float64 matrix. A viewpoint is
(x, y, z, yaw, pitch): yaw in radians about world z from +x, pitch in radians,
positive looking up. Time is int64 nanoseconds. Depth is float32 metres in
memory and 16-bit millimetres in files. Quaternions are (w, x, y, z).

Converters to nerfstudio (OpenGL camera-to-world) and COLMAP (world-to-camera)
live here and only here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# OpenCV camera axes -> OpenGL camera axes (x right, y up, z backward).
_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels; (cx, cy) is the principal point, pixel centres at +0.5."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @staticmethod
    def from_fov(width: int, height: int, hfov_deg: float, vfov_deg: float) -> "Intrinsics":
        """Intrinsics for an image of width x height pixels with the given full fields of view (degrees)."""
        fx = (width / 2.0) / np.tan(np.radians(hfov_deg) / 2.0)
        fy = (height / 2.0) / np.tan(np.radians(vfov_deg) / 2.0)
        return Intrinsics(int(width), int(height), float(fx), float(fy), width / 2.0, height / 2.0)

    @property
    def matrix(self) -> np.ndarray:
        """The 3x3 camera matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, factor: float) -> "Intrinsics":
        """The same camera at an image size scaled by factor."""
        return Intrinsics(
            int(round(self.width * factor)), int(round(self.height * factor)),
            self.fx * factor, self.fy * factor, self.cx * factor, self.cy * factor,
        )


def camera_rotation(yaw: float, pitch: float) -> np.ndarray:
    """3x3 camera-to-world rotation of an OpenCV camera looking along (yaw, pitch), no roll."""
    forward = np.array([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)])
    right = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
    down = np.cross(forward, right)
    return np.stack([right, down, forward], axis=1)


def viewpoint_to_pose(x: float, y: float, z: float, yaw: float, pitch: float) -> np.ndarray:
    """4x4 camera-to-world pose of a viewpoint (metres, radians)."""
    pose = np.eye(4)
    pose[:3, :3] = camera_rotation(yaw, pitch)
    pose[:3, 3] = (x, y, z)
    return pose


def viewpoints_to_poses(viewpoints: np.ndarray) -> np.ndarray:
    """(N, 5) viewpoints (x, y, z, yaw, pitch) -> (N, 4, 4) camera-to-world poses."""
    viewpoints = np.asarray(viewpoints, dtype=np.float64).reshape(-1, 5)
    return np.stack([viewpoint_to_pose(*v) for v in viewpoints]) if len(viewpoints) else np.zeros((0, 4, 4))


def pose_to_viewpoint(pose: np.ndarray) -> np.ndarray:
    """4x4 camera-to-world pose -> (x, y, z, yaw, pitch); roll is dropped."""
    forward = pose[:3, 2]
    yaw = float(np.arctan2(forward[1], forward[0]))
    pitch = float(np.arcsin(np.clip(forward[2], -1.0, 1.0)))
    return np.array([pose[0, 3], pose[1, 3], pose[2, 3], yaw, pitch])


def wrap_angle(angle):
    """Wrap radians to [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) -> 3x3 rotation matrix."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """3x3 rotation matrix -> unit quaternion (w, x, y, z) with w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    trace = np.trace(R)
    if trace > 0:
        s = 2.0 * np.sqrt(trace + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def pose_from_translation_quat(t: np.ndarray, q_wxyz: np.ndarray) -> np.ndarray:
    """Translation (3,) and quaternion (w, x, y, z) -> 4x4 pose."""
    pose = np.eye(4)
    pose[:3, :3] = quat_to_matrix(q_wxyz)
    pose[:3, 3] = t
    return pose


def pose_to_translation_quat(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """4x4 pose -> translation (3,) and quaternion (w, x, y, z)."""
    return np.asarray(pose[:3, 3], dtype=np.float64).copy(), matrix_to_quat(pose[:3, :3])


def invert_pose(pose: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform."""
    inv = np.eye(4)
    R = pose[:3, :3]
    inv[:3, :3] = R.T
    inv[:3, 3] = -R.T @ pose[:3, 3]
    return inv


def world_to_camera(pose_c2w: np.ndarray) -> np.ndarray:
    """Camera-to-world (OpenCV) -> world-to-camera, the view matrix of rasterizers and COLMAP."""
    return invert_pose(pose_c2w)


def opencv_to_opengl_c2w(pose_c2w: np.ndarray) -> np.ndarray:
    """OpenCV camera-to-world -> OpenGL camera-to-world (nerfstudio's transforms.json)."""
    return pose_c2w @ _CV_TO_GL


def opengl_to_opencv_c2w(pose_gl: np.ndarray) -> np.ndarray:
    """OpenGL camera-to-world (nerfstudio) -> OpenCV camera-to-world."""
    return pose_gl @ _CV_TO_GL


def colmap_from_c2w(pose_c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV camera-to-world -> COLMAP (qvec wxyz, tvec) of the world-to-camera transform."""
    w2c = invert_pose(pose_c2w)
    return matrix_to_quat(w2c[:3, :3]), w2c[:3, 3].copy()


def c2w_from_colmap(qvec_wxyz: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    """COLMAP world-to-camera (qvec wxyz, tvec) -> OpenCV camera-to-world."""
    return invert_pose(pose_from_translation_quat(tvec, qvec_wxyz))


def pixel_rays(intr: Intrinsics, stride: int = 1) -> np.ndarray:
    """(H', W', 3) unit-z ray directions in the camera frame through pixel centres (every stride-th pixel)."""
    u = np.arange(stride // 2, intr.width, stride) + 0.5
    v = np.arange(stride // 2, intr.height, stride) + 0.5
    uu, vv = np.meshgrid(u, v)
    return np.stack([(uu - intr.cx) / intr.fx, (vv - intr.cy) / intr.fy, np.ones_like(uu)], axis=-1)


def backproject(depth: np.ndarray, intr: Intrinsics, pose_c2w: np.ndarray, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Depth (H, W) metres (z-depth, 0 = invalid) -> world points (M, 3) and their flat pixel indices (M,)."""
    rays = pixel_rays(intr, stride)
    d = depth[stride // 2 :: stride, stride // 2 :: stride][: rays.shape[0], : rays.shape[1]]
    valid = np.isfinite(d) & (d > 0)
    pts_cam = rays[valid] * d[valid][:, None]
    pts_world = pts_cam @ pose_c2w[:3, :3].T + pose_c2w[:3, 3]
    rows, cols = np.nonzero(valid)
    flat = (rows * stride + stride // 2) * intr.width + (cols * stride + stride // 2)
    return pts_world, flat
