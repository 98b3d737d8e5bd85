"""Real spherical harmonics up to degree 3, in the 3DGS / gsplat convention (colour = SH(dir) + 0.5)."""

from __future__ import annotations

import torch

SH_C0 = 0.28209479177387814
SH_C1 = 0.4886025119029199
SH_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
SH_C3 = (
    -0.5900435899266435,
    2.890611442640554,
    -0.4570457994644658,
    0.3731763325901154,
    -0.4570457994644658,
    1.445305721320277,
    -0.5900435899266435,
)

MAX_SH_DEGREE = 3


def num_sh_bases(degree: int) -> int:
    """Number of SH coefficients per colour channel for a degree: (degree + 1) ** 2."""
    return (degree + 1) ** 2


def rgb_to_sh_dc(rgb: torch.Tensor) -> torch.Tensor:
    """Colour in [0, 1] (..., 3) -> degree-0 SH coefficient (..., 3) such that evaluate_sh gives rgb back."""
    return (rgb - 0.5) / SH_C0


def sh_dc_to_rgb(dc: torch.Tensor) -> torch.Tensor:
    """Degree-0 SH coefficient (..., 3) -> view-independent colour (..., 3) (not clamped)."""
    return dc * SH_C0 + 0.5


def evaluate_sh(degree: int, coeffs: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
    """SH coefficients (N, K, 3), view directions (N, 3) (any length) -> colours (N, 3) = max(SH + 0.5, 0)."""
    if degree < 0 or degree > MAX_SH_DEGREE:
        raise ValueError(f"sh_degree must be in 0..{MAX_SH_DEGREE}, got {degree}")
    if coeffs.shape[-2] < num_sh_bases(degree):
        raise ValueError(f"sh_degree {degree} needs {num_sh_bases(degree)} coefficients per channel, got {coeffs.shape[-2]}")
    result = SH_C0 * coeffs[:, 0]
    if degree >= 1:
        d = dirs / dirs.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        x, y, z = d[:, 0:1], d[:, 1:2], d[:, 2:3]
        result = result - SH_C1 * y * coeffs[:, 1] + SH_C1 * z * coeffs[:, 2] - SH_C1 * x * coeffs[:, 3]
        if degree >= 2:
            xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
            result = (
                result
                + SH_C2[0] * xy * coeffs[:, 4]
                + SH_C2[1] * yz * coeffs[:, 5]
                + SH_C2[2] * (2.0 * zz - xx - yy) * coeffs[:, 6]
                + SH_C2[3] * xz * coeffs[:, 7]
                + SH_C2[4] * (xx - yy) * coeffs[:, 8]
            )
            if degree >= 3:
                result = (
                    result
                    + SH_C3[0] * y * (3.0 * xx - yy) * coeffs[:, 9]
                    + SH_C3[1] * xy * z * coeffs[:, 10]
                    + SH_C3[2] * y * (4.0 * zz - xx - yy) * coeffs[:, 11]
                    + SH_C3[3] * z * (2.0 * zz - 3.0 * xx - 3.0 * yy) * coeffs[:, 12]
                    + SH_C3[4] * x * (4.0 * zz - xx - yy) * coeffs[:, 13]
                    + SH_C3[5] * z * (xx - yy) * coeffs[:, 14]
                    + SH_C3[6] * x * (xx - 3.0 * yy) * coeffs[:, 15]
                )
    return torch.clamp_min(result + 0.5, 0.0)
