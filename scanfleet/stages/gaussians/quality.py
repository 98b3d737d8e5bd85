"""Image quality metrics: PSNR and a cheap SSIM (Gaussian window 11, sigma 1.5), numpy or torch inputs."""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F


def _as_float_image(img) -> torch.Tensor:
    """(H, W, 3) or (H, W) uint8 / float array or tensor -> float tensor in [0, 1] (uint8 divided by 255)."""
    if isinstance(img, np.ndarray):
        t = torch.from_numpy(np.ascontiguousarray(img))
    else:
        t = img
    if t.dtype == torch.uint8:
        return t.float() / 255.0
    return t.float() if t.dtype not in (torch.float32, torch.float64) else t


def psnr(img, ref, mask=None, max_value: float = 1.0) -> float:
    """PSNR in dB of img against ref ((H, W, C) or (H, W), [0, 1] floats or uint8); optional (H, W) bool mask."""
    a = _as_float_image(img).detach()
    b = _as_float_image(ref).detach().to(a.dtype)
    if a.shape != b.shape:
        raise ValueError(f"psnr: shapes differ, {tuple(a.shape)} vs {tuple(b.shape)}")
    err = (a - b) ** 2
    if mask is not None:
        m = torch.as_tensor(np.asarray(mask) if isinstance(mask, np.ndarray) else mask, dtype=torch.bool)
        err = err[m]
    if err.numel() == 0:
        return float("nan")
    mse = float(err.mean())
    return float("inf") if mse == 0 else 10.0 * math.log10(max_value**2 / mse)


def _gaussian_window(size: int, sigma: float, dtype, device) -> torch.Tensor:
    x = torch.arange(size, dtype=dtype, device=device) - (size - 1) / 2.0
    g = torch.exp(-(x**2) / (2 * sigma**2))
    return g / g.sum()


def ssim_map(img: torch.Tensor, ref: torch.Tensor, window: int = 11, sigma: float = 1.5) -> torch.Tensor:
    """Differentiable SSIM map (H, W) of two (H, W, C) float tensors in [0, 1] (separable Gaussian window, valid padding
    by reflection)."""
    if img.ndim == 2:
        img, ref = img[..., None], ref[..., None]
    c = img.shape[-1]
    x = img.permute(2, 0, 1)[None]
    y = ref.permute(2, 0, 1)[None].to(x.dtype)
    g = _gaussian_window(window, sigma, x.dtype, x.device)
    kx = g.view(1, 1, 1, -1).repeat(c, 1, 1, 1)
    ky = g.view(1, 1, -1, 1).repeat(c, 1, 1, 1)
    pad = window // 2

    def blur(t):
        t = F.pad(t, (pad, pad, pad, pad), mode="reflect") if min(t.shape[-2:]) > pad else F.pad(t, (pad, pad, pad, pad), mode="replicate")
        return F.conv2d(F.conv2d(t, kx, groups=c), ky, groups=c)

    mu_x, mu_y = blur(x), blur(y)
    sxx = blur(x * x) - mu_x * mu_x
    syy = blur(y * y) - mu_y * mu_y
    sxy = blur(x * y) - mu_x * mu_y
    c1, c2 = 0.01**2, 0.03**2
    s = ((2 * mu_x * mu_y + c1) * (2 * sxy + c2)) / ((mu_x**2 + mu_y**2 + c1) * (sxx + syy + c2))
    return s[0].mean(dim=0)


def ssim(img, ref, mask=None) -> float:
    """Mean SSIM of img against ref ((H, W, C) or (H, W), [0, 1] floats or uint8), over the (H, W) bool mask if given
    (the SSIM map is computed on the whole image, then averaged over the masked pixels; NaN for an empty mask)."""
    a, b = _as_float_image(img).detach(), _as_float_image(ref).detach()
    if a.shape != b.shape:
        raise ValueError(f"ssim: shapes differ, {tuple(a.shape)} vs {tuple(b.shape)}")
    s = ssim_map(a, b.to(a.dtype))
    if mask is None:
        return float(s.mean())
    m = torch.as_tensor(np.asarray(mask) if isinstance(mask, np.ndarray) else mask, dtype=torch.bool)
    if tuple(m.shape) != tuple(s.shape):
        raise ValueError(f"ssim: mask shape {tuple(m.shape)} differs from the image's {tuple(s.shape)}")
    return float(s[m].mean()) if bool(m.any()) else float("nan")
