"""Dense reference renderer for tests: every pixel against every Gaussian, sorted by depth, plain autograd.

It implements the same image model as ``rasterize`` (see that module's docstring) in the most direct way:
no tiles, no bounding boxes, no budget, no custom backward. Memory is O(H * W * N); use it on tiny images.
"""

from __future__ import annotations

import torch

from scanfleet.stages.gaussians.sh import evaluate_sh

ALPHA_THRESHOLD = 1.0 / 255.0
MAX_ALPHA = 0.999
TRANSMITTANCE_EPS = 1e-4
EPS2D = 0.3


def _rotation_matrices(quats: torch.Tensor) -> torch.Tensor:
    """(N, 4) wxyz -> (N, 3, 3), written out term by term."""
    w, x, y, z = (quats / quats.norm(dim=1, keepdim=True)).unbind(1)
    row0 = torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], 1)
    row1 = torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], 1)
    row2 = torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], 1)
    return torch.stack([row0, row1, row2], 1)


def rasterize_dense(means, quats, scales, opacities, colors, viewmat, K, width, height, near=0.05, far=10.0,
                    background=None, sh_degree=None):
    """Dense reference: same arguments as rasterize() -> (rgb (H, W, 3), depth (H, W) normalised, alpha (H, W))."""
    viewmat = torch.as_tensor(viewmat, dtype=means.dtype, device=means.device)
    K = torch.as_tensor(K, dtype=means.dtype, device=means.device)
    keep = []
    for i in range(means.shape[0]):  # cull by camera depth, one Gaussian at a time (obviously correct)
        z = float(viewmat[2, :3] @ means[i].detach() + viewmat[2, 3])
        keep.append(near < z < far)
    ids = torch.tensor([i for i, k in enumerate(keep) if k], dtype=torch.long, device=means.device)
    n = len(ids)
    pix_x = torch.arange(width, dtype=means.dtype, device=means.device) + 0.5
    pix_y = torch.arange(height, dtype=means.dtype, device=means.device) + 0.5
    py, px = torch.meshgrid(pix_y, pix_x, indexing="ij")
    if n == 0:
        rgb = means.new_zeros(height, width, 3) + (0 if background is None else torch.as_tensor(background, dtype=means.dtype))
        return rgb, means.new_zeros(height, width), means.new_zeros(height, width)

    p_cam = means[ids] @ viewmat[:3, :3].T + viewmat[:3, 3]
    x, y, z = p_cam[:, 0], p_cam[:, 1], p_cam[:, 2]
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    u = fx * x / z + cx
    v = fy * y / z + cy
    # Jacobian with the 3DGS frustum clamp of x/z and y/z.
    tan_fovx, tan_fovy = 0.5 * width / fx, 0.5 * height / fy
    xz = torch.clamp(x / z, min=-(cx / fx + 0.3 * tan_fovx), max=(width - cx) / fx + 0.3 * tan_fovx)
    yz = torch.clamp(y / z, min=-(cy / fy + 0.3 * tan_fovy), max=(height - cy) / fy + 0.3 * tan_fovy)
    jac = torch.zeros(n, 2, 3, dtype=means.dtype, device=means.device)
    jac[:, 0, 0] = fx / z
    jac[:, 0, 2] = -fx * xz / z
    jac[:, 1, 1] = fy / z
    jac[:, 1, 2] = -fy * yz / z
    rot = _rotation_matrices(quats[ids])
    cov3d = rot @ torch.diag_embed(scales[ids] ** 2) @ rot.transpose(1, 2)
    w = viewmat[:3, :3]
    cov2d = jac @ w @ cov3d @ w.T @ jac.transpose(1, 2) + EPS2D * torch.eye(2, dtype=means.dtype, device=means.device)
    conic = torch.linalg.inv(cov2d)  # (n, 2, 2)

    if sh_degree is None:
        col = colors[ids]
    else:
        cam_center = -viewmat[:3, :3].T @ viewmat[:3, 3]
        col = evaluate_sh(sh_degree, colors[ids], means[ids] - cam_center)

    # Every pixel against every Gaussian: (H, W, n).
    dx = px[..., None] - u
    dy = py[..., None] - v
    sigma = 0.5 * (conic[:, 0, 0] * dx * dx + conic[:, 1, 1] * dy * dy) + conic[:, 0, 1] * dx * dy
    alpha = torch.clamp(opacities[ids] * torch.exp(-sigma), max=MAX_ALPHA)
    alpha = torch.where(alpha >= ALPHA_THRESHOLD, alpha, torch.zeros_like(alpha))

    order = torch.argsort(z.detach())
    alpha = alpha[..., order]
    col = col[order]
    depth_sorted = z[order]
    one_minus = 1.0 - alpha
    t_incl = torch.cumprod(one_minus, dim=-1)
    contributes = (t_incl > TRANSMITTANCE_EPS).detach()  # stop before the pair that takes T to <= 1e-4
    alpha = alpha * contributes
    t_incl = torch.cumprod(1.0 - alpha, dim=-1)
    t_excl = torch.cat([torch.ones_like(t_incl[..., :1]), t_incl[..., :-1]], dim=-1)
    weights = alpha * t_excl
    rgb = weights @ col
    t_final = t_incl[..., -1]
    if background is not None:
        rgb = rgb + t_final[..., None] * torch.as_tensor(background, dtype=means.dtype, device=means.device)
    acc_alpha = 1.0 - t_final
    acc_depth = weights @ depth_sorted
    depth = torch.where(acc_alpha > 0, acc_depth / acc_alpha.clamp_min(1e-10), torch.zeros_like(acc_alpha))
    return rgb, depth, acc_alpha
