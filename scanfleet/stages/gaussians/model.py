"""The global Gaussian map: raw (unconstrained) torch parameters, seeding from depth, pruning, a count cap."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import torch

from scanfleet.stages.gaussians.native import cull_frustum
from scanfleet.stages.gaussians.rasterize import rasterize
from scanfleet.stages.gaussians.sh import SH_C0, num_sh_bases, rgb_to_sh_dc

log = logging.getLogger(__name__)

PARAMETER_NAMES = ("means", "log_scales", "quats", "opacity_logits", "sh_dc", "sh_rest")


def _logit(p: torch.Tensor) -> torch.Tensor:
    p = p.clamp(1e-6, 1 - 1e-6)
    return torch.log(p) - torch.log1p(-p)


@dataclass
class GaussianSeeds:
    """New Gaussians in activated form (numpy-free torch tensors on the map's device)."""

    means: torch.Tensor  # (n, 3) metres, world
    scales: torch.Tensor  # (n, 3) metres
    colors: torch.Tensor  # (n, 3) in [0, 1]
    opacities: torch.Tensor  # (n,)

    def __len__(self) -> int:
        return int(self.means.shape[0])


class GaussianMap:
    """N Gaussians as leaf tensors: means (N,3) m, log_scales (N,3), quats (N,4) wxyz, opacity_logits (N,),
    sh_dc (N,3) degree-0 SH, sh_rest (N,K-1,3) higher bands (K = (sh_degree+1)^2)."""

    def __init__(self, means, log_scales, quats, opacity_logits, sh_dc, sh_rest, sh_degree: int = 0):
        self.sh_degree = int(sh_degree)
        n = means.shape[0]
        k = num_sh_bases(self.sh_degree) - 1
        shapes = {"means": (n, 3), "log_scales": (n, 3), "quats": (n, 4), "opacity_logits": (n,), "sh_dc": (n, 3), "sh_rest": (n, k, 3)}
        for name, value in zip(PARAMETER_NAMES, (means, log_scales, quats, opacity_logits, sh_dc, sh_rest)):
            if tuple(value.shape) != shapes[name]:
                raise ValueError(f"GaussianMap.{name} must have shape {shapes[name]}, got {tuple(value.shape)}")
            setattr(self, name, value.detach().clone().requires_grad_(True))

    # ---- construction ---------------------------------------------------------------------------

    @classmethod
    def empty(cls, sh_degree: int = 0, device="cpu", dtype=torch.float32) -> "GaussianMap":
        """A map with no Gaussians."""
        k = num_sh_bases(sh_degree) - 1
        z = lambda *s: torch.zeros(*s, device=device, dtype=dtype)  # noqa: E731
        return cls(z(0, 3), z(0, 3), z(0, 4), z(0), z(0, 3), z(0, k, 3), sh_degree)

    @classmethod
    def from_activated(cls, means, scales, quats, opacities, colors, sh_degree: int = 0, sh_rest=None) -> "GaussianMap":
        """Map from activated values: scales (N,3) m, opacities in (0,1), colors (N,3) in [0,1]."""
        means = torch.as_tensor(means, dtype=torch.float32)
        n = means.shape[0]
        k = num_sh_bases(sh_degree) - 1
        if sh_rest is None:
            sh_rest = torch.zeros(n, k, 3, dtype=means.dtype, device=means.device)
        return cls(
            means,
            torch.log(torch.as_tensor(scales, dtype=means.dtype).clamp_min(1e-8)),
            torch.as_tensor(quats, dtype=means.dtype),
            _logit(torch.as_tensor(opacities, dtype=means.dtype)),
            rgb_to_sh_dc(torch.as_tensor(colors, dtype=means.dtype)),
            torch.as_tensor(sh_rest, dtype=means.dtype),
            sh_degree,
        )

    # ---- views ----------------------------------------------------------------------------------

    def __len__(self) -> int:
        return int(self.means.shape[0])

    @property
    def device(self):
        return self.means.device

    @property
    def dtype(self):
        return self.means.dtype

    def parameters(self) -> dict[str, torch.Tensor]:
        """Name -> leaf tensor (requires grad)."""
        return {name: getattr(self, name) for name in PARAMETER_NAMES}

    @property
    def scales(self) -> torch.Tensor:
        """(N, 3) linear scales, metres."""
        return torch.exp(self.log_scales)

    @property
    def opacities(self) -> torch.Tensor:
        """(N,) opacities in (0, 1)."""
        return torch.sigmoid(self.opacity_logits)

    @property
    def colors(self) -> torch.Tensor:
        """(N, 3) view-independent colours (degree-0 part), clamped at 0 like the renderer."""
        return torch.clamp_min(self.sh_dc * SH_C0 + 0.5, 0.0)

    def sh_coefficients(self) -> torch.Tensor:
        """(N, K, 3) all SH coefficients."""
        return torch.cat([self.sh_dc[:, None, :], self.sh_rest], dim=1)

    def activated(self, ids: torch.Tensor | None = None):
        """(means, quats, scales, opacities, SH (n, K, 3)) of the Gaussians ids (all when None), differentiable."""
        take = (lambda t: t) if ids is None else (lambda t: t.index_select(0, ids))  # noqa: E731
        return (take(self.means), take(self.quats), torch.exp(take(self.log_scales)), torch.sigmoid(take(self.opacity_logits)),
                torch.cat([take(self.sh_dc)[:, None, :], take(self.sh_rest)], dim=1))

    def render(self, viewmat, K, width: int, height: int, background=None, backend: str = "auto", near: float = 0.05,
               far: float = 12.0, extra: "GaussianMap | None" = None, cull: bool = True, **options):
        """Rasterize the map (and extra, a second map of the same SH degree, drawn with it) through one camera:
        rasterize()'s (rgb, depth, alpha, info), info's per-Gaussian entries indexed over this map then extra.

        With cull (CPU tensors), a conservative frustum test on the raw parameters picks the Gaussians that may
        reach the image first, and only those are activated and rasterized: the same image at a cost that grows
        with what the camera sees rather than with the map (a frame of the apartment sees a fraction of it).
        """
        maps = [m for m in (self, extra) if m is not None and (m is self or len(m))]
        if extra is not None and len(extra) and extra.sh_degree != self.sh_degree:
            raise ValueError(f"extra has SH degree {extra.sh_degree}, the map {self.sh_degree}")
        cull = cull and not self.means.is_cuda
        if cull:
            vm = torch.as_tensor(np.asarray(viewmat, dtype=np.float64) if not isinstance(viewmat, torch.Tensor) else viewmat)
            Km = torch.as_tensor(np.asarray(K, dtype=np.float64) if not isinstance(K, torch.Tensor) else K)
            vm, Km = vm.to(self.dtype), Km.to(self.dtype)
        parts, offsets, ids_all, offset = [], [], [], 0
        for m in maps:
            ids = cull_frustum(m.means, m.log_scales, vm, Km, int(width), int(height), near, far) if cull else None
            parts.append(m.activated(ids))
            ids_all.append((torch.arange(len(m), device=m.device) if ids is None else ids) + offset)
            offset += len(m)
        tensors = parts[0] if len(parts) == 1 else [torch.cat(group) for group in zip(*parts)]
        rgb, depth, alpha, info = rasterize(*tensors, viewmat, K, width, height, near=near, far=far, backend=backend,
                                            background=background, sh_degree=self.sh_degree, **options)
        if cull or len(parts) > 1:
            ids = torch.cat(ids_all)
            radii = torch.zeros(offset, dtype=torch.long, device=self.device)
            radii[ids] = info["radii"]
            visible_ids = info.get("visible_ids")
            if visible_ids is None:  # gsplat reports radii only
                visible_ids = torch.nonzero(info["radii"] > 0).squeeze(1)
            info = {**info, "radii": radii, "visible": radii > 0, "visible_ids": ids[visible_ids]}
        return rgb, depth, alpha, info

    # ---- editing --------------------------------------------------------------------------------

    def extend(self, seeds: GaussianSeeds) -> "GaussianMap":
        """A new map with the seeds appended (identity rotations, zero higher SH bands)."""
        n = len(seeds)
        if n == 0:
            return self
        dev, dt = self.device, self.dtype
        k = num_sh_bases(self.sh_degree) - 1
        quats = torch.zeros(n, 4, device=dev, dtype=dt)
        quats[:, 0] = 1.0
        new = [
            seeds.means.to(dev, dt), torch.log(seeds.scales.to(dev, dt).clamp_min(1e-8)), quats,
            _logit(seeds.opacities.to(dev, dt)), rgb_to_sh_dc(seeds.colors.to(dev, dt)), torch.zeros(n, k, 3, device=dev, dtype=dt),
        ]
        old = [t.detach() for t in self.parameters().values()]
        return GaussianMap(*[torch.cat([o, m]) for o, m in zip(old, new)], sh_degree=self.sh_degree)

    def extend_map(self, other: "GaussianMap") -> "GaussianMap":
        """A new map with other's Gaussians (same SH degree) appended; self when other is empty."""
        if len(other) == 0:
            return self
        if other.sh_degree != self.sh_degree:
            raise ValueError(f"cannot join maps of SH degree {self.sh_degree} and {other.sh_degree}")
        joined = [torch.cat([a.detach(), b.detach().to(self.device, self.dtype)]) for a, b in
                  zip(self.parameters().values(), other.parameters().values())]
        return GaussianMap(*joined, sh_degree=self.sh_degree)

    def select(self, keep: torch.Tensor | np.ndarray) -> "GaussianMap":
        """A new map with only the Gaussians where keep (N,) bool is True."""
        keep = torch.as_tensor(keep, device=self.device)
        if keep.dtype != torch.bool or tuple(keep.shape) != (len(self),):
            raise ValueError(f"keep must be a ({len(self)},) bool mask, got {tuple(keep.shape)} {keep.dtype}")
        idx = torch.nonzero(keep).squeeze(1)
        return GaussianMap(*[t.detach().index_select(0, idx) for t in self.parameters().values()], sh_degree=self.sh_degree)

    def to_numpy(self) -> dict[str, np.ndarray]:
        """Raw parameters as float32 numpy arrays (for Parquet/PLY), sh_rest flattened to (N, 3*(K-1)) channel-major."""
        out = {name: t.detach().cpu().numpy().astype(np.float32) for name, t in self.parameters().items()}
        k = num_sh_bases(self.sh_degree) - 1
        out["sh_rest"] = np.ascontiguousarray(out["sh_rest"].transpose(0, 2, 1)).reshape(len(self), 3 * k)
        return out

    @classmethod
    def from_numpy(cls, arrays: dict[str, np.ndarray], sh_degree: int = 0, device="cpu") -> "GaussianMap":
        """Inverse of to_numpy()."""
        n = len(arrays["means"])
        k = num_sh_bases(sh_degree) - 1
        rest = np.asarray(arrays.get("sh_rest", np.zeros((n, 3 * k), np.float32)), dtype=np.float32).reshape(n, 3, k)
        t = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float32), device=device)  # noqa: E731
        return cls(t(arrays["means"]), t(arrays["log_scales"]), t(arrays["quats"]), t(arrays["opacity_logits"]),
                   t(arrays["sh_dc"]), t(rest.transpose(0, 2, 1)), sh_degree)


# ---- seeding ------------------------------------------------------------------------------------


def seeds_from_depth(rgb: np.ndarray, depth: np.ndarray, pose: np.ndarray, K: np.ndarray, stride: int = 4,
                     mask: np.ndarray | None = None, scale_factor: float = 0.5, opacity: float = 0.7,
                     min_scale: float = 1e-3, max_scale: float = 0.2, max_depth: float = np.inf) -> GaussianSeeds:
    """Back-project one RGB-D frame into Gaussians: one per stride x stride block (its centre pixel) with valid depth.

    rgb (H, W, 3) uint8 or float in [0, 1]; depth (H, W) metres (0/NaN = invalid); pose camera-to-world (4, 4);
    K (3, 3). Optional mask (H, W) bool restricts the pixels. Scale = scale_factor * stride * depth / focal.
    """
    depth = np.asarray(depth, dtype=np.float32)
    h, w = depth.shape
    rgb = np.asarray(rgb)
    colors = rgb.astype(np.float32) / 255.0 if rgb.dtype == np.uint8 else rgb.astype(np.float32)
    ys = np.arange(stride // 2, h, stride)
    xs = np.arange(stride // 2, w, stride)
    yy, xx = np.meshgrid(ys, xs, indexing="ij")
    yy, xx = yy.reshape(-1), xx.reshape(-1)
    d = depth[yy, xx]
    valid = np.isfinite(d) & (d > 0) & (d < max_depth)
    if mask is not None:
        valid &= np.asarray(mask, dtype=bool)[yy, xx]
    yy, xx, d = yy[valid], xx[valid], d[valid].astype(np.float64)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    cam = np.stack([(xx + 0.5 - cx) / fx * d, (yy + 0.5 - cy) / fy * d, d], axis=1)
    world = cam @ np.asarray(pose)[:3, :3].T + np.asarray(pose)[:3, 3]
    scale = np.clip(scale_factor * stride * d / (0.5 * (fx + fy)), min_scale, max_scale)
    return GaussianSeeds(
        means=torch.as_tensor(world, dtype=torch.float32),
        scales=torch.as_tensor(np.repeat(scale[:, None], 3, axis=1), dtype=torch.float32),
        colors=torch.as_tensor(colors[yy, xx], dtype=torch.float32),
        opacities=torch.full((len(d),), float(opacity), dtype=torch.float32),
    )


def cap_seeds(seeds: GaussianSeeds, room: int, generator: np.random.Generator) -> GaussianSeeds:
    """Keep a random subset of at most room seeds (room = cap - current count); warns when seeds are dropped."""
    n = len(seeds)
    if n <= room:
        return seeds
    room = max(room, 0)
    log.warning("Gaussian cap reached: keeping %d of %d new Gaussians", room, n)
    idx = torch.as_tensor(np.sort(generator.choice(n, size=room, replace=False)), dtype=torch.long)
    return GaussianSeeds(seeds.means[idx], seeds.scales[idx], seeds.colors[idx], seeds.opacities[idx])
