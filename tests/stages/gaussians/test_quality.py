"""PSNR and SSIM helpers."""

from __future__ import annotations

import math

import numpy as np
import torch

from scanfleet.stages.gaussians import psnr, ssim


def test_psnr_values():
    ref = np.zeros((8, 8, 3), np.float32)
    img = np.full((8, 8, 3), 0.1, np.float32)
    assert math.isclose(psnr(img, ref), 20.0, rel_tol=1e-5)
    assert psnr(ref, ref) == float("inf")
    assert math.isclose(psnr((img * 255).astype(np.uint8), (ref * 255).astype(np.uint8)), psnr(np.full_like(img, 25 / 255), ref), rel_tol=1e-6)
    mask = np.zeros((8, 8), bool)
    mask[:2] = True
    assert math.isclose(psnr(torch.as_tensor(img), torch.as_tensor(ref), mask=mask), 20.0, rel_tol=1e-5)


def test_ssim_identity_and_noise():
    rng = np.random.default_rng(0)
    img = rng.random((32, 32, 3)).astype(np.float32)
    assert math.isclose(ssim(img, img), 1.0, rel_tol=1e-5)
    noisy = np.clip(img + rng.normal(0, 0.2, img.shape), 0, 1).astype(np.float32)
    assert ssim(noisy, img) < 0.9
    assert ssim(np.clip(img + 0.02, 0, 1), img) > ssim(noisy, img)
