"""Ray-casting renderer: RGB, z-depth, normals and instance ids of a scene for a pinhole camera.

One ``open3d.t.geometry.RaycastingScene`` (CPU) per scene; one ``cast_rays`` call per view
(or per batch of views). Conventions follow ``scanfleet.geometry``: OpenCV camera, pose
camera-to-world, depth is float32 z-depth in metres (0 = no measurement).

Shading is Lambertian with fixed lights: ambient ``AMBIENT`` plus the directional lights
``LIGHTS`` (direction towards the light, intensity), per triangle from its flat normal and
its albedo (``Scene.face_albedo``), so colour is one table look-up per pixel and fully
deterministic. Faces seen from behind are shaded with the flipped normal when the renderer
is two-sided (the default for user meshes; procedural scenes are consistently oriented).

Default sensor: ``DEFAULT_HFOV_DEG`` x ``DEFAULT_VFOV_DEG`` field of view, 0.1-5 m depth
range (``default_intrinsics(width, height)``).
"""

from __future__ import annotations

import hashlib
import logging
from dataclasses import dataclass

import numpy as np

from scanfleet.errors import InputError
from scanfleet.geometry import Intrinsics, invert_pose

log = logging.getLogger(__name__)

DEFAULT_HFOV_DEG = 90.0
DEFAULT_VFOV_DEG = 60.0
DEFAULT_MIN_RANGE = 0.1  # m
DEFAULT_MAX_RANGE = 5.0  # m
AMBIENT = 0.4
LIGHTS = (  # (direction towards the light, intensity)
    ((0.35, 0.55, 1.0), 0.45),
    ((-0.7, -0.4, 0.5), 0.3),
    ((0.0, 0.0, -1.0), 0.15),  # light bounced off the floor, so ceilings are not black
)
_INVALID = np.uint32(0xFFFFFFFF)


def default_intrinsics(width: int, height: int) -> Intrinsics:
    """The project's default sensor (90 x 60 degrees) at an image size in pixels."""
    return Intrinsics.from_fov(width, height, DEFAULT_HFOV_DEG, DEFAULT_VFOV_DEG)


@dataclass(frozen=True)
class DepthNoise:
    """Kinect-like depth noise, applied in this order to the ideal z-depth (metres).

    1. Edge dropout: a pixel whose depth differs from a 4-neighbour's by more than
       ``edge_threshold`` x its depth (or whose neighbour has no depth) lies on a
       discontinuity; pixels within ``edge_width`` pixels of one are dropped (set to 0)
       with probability ``edge_dropout``.
    2. Axial noise: z + N(0, sigma(z)^2) with sigma(z) = base + quadratic * (z - offset)^2,
       by default 0.0012 + 0.0019 (z - 0.4)^2 m (Nguyen et al. 2012, Kinect v1).
    3. Quantisation to ``quantisation`` metres (1 mm), then the range cut again.

    Seeded: the same seed, pose and image give the same noise.
    """

    seed: int = 0
    axial_base: float = 0.0012
    axial_quadratic: float = 0.0019
    axial_offset: float = 0.4
    edge_threshold: float = 0.05
    edge_width: int = 1
    edge_dropout: float = 0.5
    quantisation: float = 0.001

    def sigma(self, z: np.ndarray) -> np.ndarray:
        """Axial standard deviation (metres) at z-depth z (metres)."""
        return self.axial_base + self.axial_quadratic * (np.asarray(z) - self.axial_offset) ** 2

    def apply(self, depth: np.ndarray, rng: np.random.Generator, min_range: float, max_range: float) -> np.ndarray:
        """Noisy copy of a depth image (H, W) float32 metres (0 = invalid)."""
        from scipy.ndimage import binary_dilation

        d = depth.astype(np.float32, copy=True)
        valid = d > 0
        edge = np.zeros_like(valid)
        for axis in (0, 1):
            a, b = np.take(d, range(0, d.shape[axis] - 1), axis), np.take(d, range(1, d.shape[axis]), axis)
            va, vb = a > 0, b > 0
            jump = (va != vb) | (va & vb & (np.abs(a - b) > self.edge_threshold * np.maximum(a, b)))
            lo = [slice(None)] * 2
            hi = [slice(None)] * 2
            lo[axis], hi[axis] = slice(0, -1), slice(1, None)
            edge[tuple(lo)] |= jump
            edge[tuple(hi)] |= jump
        if self.edge_width > 1:
            edge = binary_dilation(edge, iterations=self.edge_width - 1)
        drop = edge & valid & (rng.random(d.shape) < self.edge_dropout)
        d[drop] = 0.0
        keep = d > 0
        z = d[keep]
        z = z + rng.standard_normal(z.shape).astype(np.float32) * self.sigma(z).astype(np.float32)
        if self.quantisation > 0:
            z = np.round(z / self.quantisation) * self.quantisation
        d[keep] = z
        d[(d < min_range) | (d > max_range)] = 0.0
        return d


@dataclass
class RenderedView:
    """One rendered view: rgb (H, W, 3) uint8, depth (H, W) float32 z-depth metres (0: no hit or out of range),
    normals (H, W, 3) float32 world frame facing the camera (0: no hit), instance (H, W) int32 (0: no hit)."""

    rgb: np.ndarray
    depth: np.ndarray
    normals: np.ndarray
    instance: np.ndarray
    pose_c2w: np.ndarray
    intrinsics: Intrinsics


class Renderer:
    """Renders a scene by ray casting on the CPU."""

    def __init__(self, scene, two_sided: bool | None = None, noise: DepthNoise | None = None, nthreads: int = 0):
        """Build the ray-casting BVH of scene; two_sided=None: on for user meshes, off for procedural scenes."""
        import open3d as o3d

        from scanfleet.datasets.scenes import MeshScene

        self.scene = scene
        self.two_sided = isinstance(scene, MeshScene) if two_sided is None else bool(two_sided)
        self.noise = noise if noise is not None else DepthNoise()
        self.nthreads = int(nthreads)
        self._o3d = o3d
        self.raycasting = o3d.t.geometry.RaycastingScene(nthreads=self.nthreads)
        self.raycasting.add_triangles(o3d.core.Tensor(np.ascontiguousarray(scene.vertices, dtype=np.float32)),
                                      o3d.core.Tensor(np.ascontiguousarray(scene.triangles, dtype=np.uint32)))
        n_faces = scene.n_faces
        normals = scene.face_normals.astype(np.float64)
        albedo = scene.face_albedo.astype(np.float64)
        # colour tables: row F is the background (no hit); the back-face table follows at offset F + 1
        tables = []
        for side in (1.0, -1.0) if self.two_sided else (1.0,):
            shade = np.full(n_faces, AMBIENT)
            for direction, intensity in LIGHTS:
                light = np.asarray(direction, dtype=np.float64)
                shade += intensity * np.clip(side * normals @ (light / np.linalg.norm(light)), 0.0, None)
            rgb = np.clip(np.rint(albedo * np.minimum(shade, 1.0)[:, None]), 0, 255).astype(np.uint8)
            tables.append(np.concatenate([rgb, np.zeros((1, 3), np.uint8)]))
        self._color_table = np.concatenate(tables)
        self._instance_table = np.concatenate([scene.face_instance.astype(np.int32), np.zeros(1, np.int32)])
        self._n_faces = n_faces

    # -- rays ------------------------------------------------------------------------------------
    def _ray_tensor(self, pose_c2w: np.ndarray, intr: Intrinsics):
        """(H, W, 6) float32 Open3D tensor of world rays through pixel centres, directions with unit camera z."""
        o3d = self._o3d
        # Open3D builds them in C++ on its own threads; numpy's BLAS threads, which keep spinning
        # after a matmul, would slow the cast that follows by a fifth.
        return o3d.t.geometry.RaycastingScene.create_rays_pinhole(
            o3d.core.Tensor(intr.matrix), o3d.core.Tensor(invert_pose(pose_c2w)), intr.width, intr.height)

    def rays(self, poses_c2w: np.ndarray, intr: Intrinsics) -> np.ndarray:
        """(B, H, W, 6) float32 world rays (origin, direction with unit camera z) for (B, 4, 4) poses."""
        poses = np.asarray(poses_c2w, dtype=np.float64).reshape(-1, 4, 4)
        out = np.empty((len(poses), intr.height, intr.width, 6), dtype=np.float32)
        for b, pose in enumerate(poses):
            out[b] = self._ray_tensor(pose, intr).numpy()
        return out

    # -- rendering -------------------------------------------------------------------------------
    def render(self, pose_c2w: np.ndarray, intr: Intrinsics, max_range: float = DEFAULT_MAX_RANGE,
               min_range: float = DEFAULT_MIN_RANGE, noise: bool = False, noise_seed: int | None = None) -> RenderedView:
        """Render one view for a (4, 4) camera-to-world pose; noise=True applies ``self.noise`` (seeded, see DepthNoise)."""
        return self.render_batch(np.asarray(pose_c2w)[None], intr, max_range, min_range, noise,
                                 None if noise_seed is None else [noise_seed])[0]

    def render_batch(self, poses_c2w: np.ndarray, intr: Intrinsics, max_range: float = DEFAULT_MAX_RANGE,
                     min_range: float = DEFAULT_MIN_RANGE, noise: bool = False,
                     noise_seeds=None) -> list[RenderedView]:
        """Render (B, 4, 4) poses with one cast_rays call; noise seeds default to a hash of each pose."""
        poses = np.asarray(poses_c2w, dtype=np.float64)
        if poses.ndim != 3 or poses.shape[1:] != (4, 4):
            raise InputError(f"poses must be (B, 4, 4) camera-to-world matrices, got shape {poses.shape}")
        if not np.isfinite(poses).all():
            raise InputError("poses contain NaN or inf")
        if not 0 <= min_range < max_range:
            raise InputError(f"need 0 <= min_range < max_range, got {min_range}, {max_range}")
        if intr.width <= 0 or intr.height <= 0:
            raise InputError(f"image size must be positive, got {intr.width} x {intr.height}")
        if len(poses) == 1:
            rays = self._ray_tensor(poses[0], intr).reshape((1, intr.height, intr.width, 6))
        else:
            rays = self._o3d.core.Tensor.from_numpy(self.rays(poses, intr))
        hit = self.raycasting.cast_rays(rays, nthreads=self.nthreads)
        t = hit["t_hit"].numpy()  # (B, H, W), z-depth since ray directions have unit camera z
        prim = hit["primitive_ids"].numpy()
        normals = hit["primitive_normals"].numpy()
        depth = np.where((t >= min_range) & (t <= max_range), t, np.float32(0.0))
        index = np.minimum(prim, np.uint32(self._n_faces))  # no hit -> the background row
        instance = np.take(self._instance_table, index)
        if self.two_sided:
            back = np.einsum("...k,...k->...", normals, rays.numpy()[..., 3:]) > 0
            normals = np.where(back[..., None], -normals, normals)
            index = index + back.astype(np.uint32) * np.uint32(self._n_faces + 1)
        rgb = np.take(self._color_table, index, axis=0)
        views = []
        for b in range(len(poses)):
            d = depth[b]
            if noise:
                seed = noise_seeds[b] if noise_seeds is not None else _pose_seed(poses[b])
                rng = np.random.default_rng([self.noise.seed, int(seed) & 0xFFFFFFFFFFFF])
                d = self.noise.apply(d, rng, min_range, max_range)
            views.append(RenderedView(rgb[b], d, normals[b], instance[b], poses[b].copy(), intr))
        return views

    def cast(self, rays: np.ndarray) -> dict:
        """Bare cast_rays on (..., 6) float32 rays: dict of numpy arrays (t_hit, primitive_ids, primitive_normals, ...)."""
        hit = self.raycasting.cast_rays(self._o3d.core.Tensor.from_numpy(np.ascontiguousarray(rays, dtype=np.float32)),
                                        nthreads=self.nthreads)
        return {k: v.numpy() for k, v in hit.items()}


def _pose_seed(pose: np.ndarray) -> int:
    """A deterministic 48-bit seed from a pose's bytes."""
    return int.from_bytes(hashlib.blake2b(np.ascontiguousarray(pose, dtype=np.float64).tobytes(), digest_size=6).digest(), "little")
