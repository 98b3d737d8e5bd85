"""Materials and the procedural albedo: value noise and one pattern per material, sampled on a world texel grid."""

from __future__ import annotations

from enum import IntEnum

import numpy as np


class Material(IntEnum):
    """Material ids stored per face; each has its own procedural pattern."""

    PLASTER = 0
    WALLPAPER = 1
    WOOD = 2
    TILE = 3
    FABRIC = 4
    PAINTED = 5
    METAL = 6
    CERAMIC = 7
    FOLIAGE = 8
    CEILING = 9
    SCREEN = 10
    ART = 11
    RUG = 12
    VERTEX_COLOR = 13  # user meshes: colour comes from the file


# Axes spanning the plane of a face whose normal is along axis k (horizontal first on walls).
_PLANE_AXES = {0: (1, 2), 1: (0, 2), 2: (0, 1)}


def _mix32(h: np.ndarray) -> np.ndarray:
    """lowbias32 integer hash of a uint32 array."""
    h = h ^ (h >> np.uint32(16))
    h = h * np.uint32(0x7FEB352D)
    h = h ^ (h >> np.uint32(15))
    h = h * np.uint32(0x846CA68B)
    return h ^ (h >> np.uint32(16))


def _hash01(seed: np.ndarray, *coords: np.ndarray) -> np.ndarray:
    """Deterministic hash of integer lattice coordinates to float32 in [0, 1)."""
    h = np.asarray(seed).astype(np.uint32)
    for c, prime in zip(coords, (0x8DA6B343, 0xD8163841, 0xCB1AB31F)):
        h = _mix32(h ^ (np.asarray(c).astype(np.int64).astype(np.uint32) * np.uint32(prime)))
    return (h >> np.uint32(8)).astype(np.float32) * np.float32(1.0 / (1 << 24))


def _value_noise(p: np.ndarray, scale: float, seed: np.ndarray) -> np.ndarray:
    """Smooth 3D value noise in [0, 1) of points (N, 3) at a lattice spacing of scale metres."""
    q = p / scale
    i = np.floor(q)
    f = q - i
    w = f * f * (3.0 - 2.0 * f)
    i = i.astype(np.int64)
    out = np.zeros(len(p), dtype=np.float64)
    for dx in (0, 1):
        wx = w[:, 0] if dx else 1.0 - w[:, 0]
        for dy in (0, 1):
            wy = w[:, 1] if dy else 1.0 - w[:, 1]
            for dz in (0, 1):
                wz = w[:, 2] if dz else 1.0 - w[:, 2]
                out += wx * wy * wz * _hash01(seed, i[:, 0] + dx, i[:, 1] + dy, i[:, 2] + dz)
    return out


def _fbm(p: np.ndarray, scale: float, seed: np.ndarray) -> np.ndarray:
    """Two octaves of value noise in [0, 1)."""
    return (2.0 * _value_noise(p, scale, seed) + _value_noise(p, scale * 0.45, seed + np.uint32(7919))) / 3.0


def _hsv_to_rgb(h: np.ndarray, s: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Vectorised HSV (all in [0, 1]) -> RGB (N, 3) in [0, 1]."""
    h6 = (h % 1.0) * 6.0
    k = np.stack([(5.0 + h6) % 6.0, (3.0 + h6) % 6.0, (1.0 + h6) % 6.0], axis=1)
    return v[:, None] - v[:, None] * s[:, None] * np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0)


def _pattern(material: int, p: np.ndarray, axis: np.ndarray, seed: np.ndarray, base: np.ndarray,
             orient: np.ndarray, texel: float) -> np.ndarray:
    """Albedo (N, 3) in [0, 1] of one material at texel-centre points p (N, 3) on faces with normal axis (N,)."""
    a = np.where(axis == 0, p[:, 1], p[:, 0])
    b = np.where(axis == 2, p[:, 1], p[:, 2])
    a, b = np.where(orient == 1, b, a), np.where(orient == 1, a, b)
    cell = np.floor(p / texel).astype(np.int64)
    white = _hash01(seed, cell[:, 0], cell[:, 1], cell[:, 2])
    m = Material(material)
    if m in (Material.PLASTER, Material.CEILING):
        amp = 0.16 if m is Material.PLASTER else 0.08
        f = 1.0 - amp + amp * _fbm(p, 0.7, seed) + 0.05 * (white - 0.5)
        return base * f[:, None]
    if m is Material.WALLPAPER:
        period = max(2, round(0.12 / texel)) * texel
        stripe = np.floor(a / period) % 2
        f = 0.88 + 0.1 * stripe + 0.08 * (_fbm(p, 0.25, seed) - 0.5) + 0.03 * (white - 0.5)
        return base * f[:, None]
    if m is Material.WOOD:
        plank_w = max(2, round(0.15 / texel)) * texel
        plank = np.floor(a / plank_w).astype(np.int64)
        board_len = 1.2
        board = np.floor((b + 1.7 * _hash01(seed, plank)) / board_len).astype(np.int64)
        tint = 0.78 + 0.34 * _hash01(seed + np.uint32(13), plank, board)
        grain = 0.9 + 0.1 * np.sin(2.0 * np.pi * (a / (plank_w * 0.5) + 2.5 * _fbm(p, 0.35, seed)))
        seam = np.where((a - plank * plank_w) < texel * 0.999, 0.82, 1.0) if plank_w >= 4 * texel else 1.0
        f = tint * grain * seam + 0.04 * (white - 0.5)
        return base * f[:, None]
    if m is Material.TILE:
        n = max(2, round(0.3 / texel))
        tile = n * texel
        ia, ib = np.floor(a / tile).astype(np.int64), np.floor(b / tile).astype(np.int64)
        la = np.floor(a / texel).astype(np.int64) - ia * n
        lb = np.floor(b / texel).astype(np.int64) - ib * n
        grout = ((la == 0) | (lb == 0)) if n >= 4 else np.zeros(len(p), dtype=bool)
        checker = 0.93 + 0.07 * ((ia + ib) % 2)
        f = checker * (0.9 + 0.12 * _hash01(seed, ia, ib)) + 0.03 * (white - 0.5)
        col = base * f[:, None]
        col[grout] = 0.62 * np.array([0.9, 0.88, 0.85])
        return col
    if m is Material.FABRIC:
        weave = 0.94 + 0.06 * (cell.sum(axis=1) % 2)
        f = (0.76 + 0.24 * _fbm(p, 0.18, seed)) * weave + 0.04 * (white - 0.5)
        return base * f[:, None]
    if m is Material.PAINTED:
        f = 0.9 + 0.1 * _fbm(p, 0.45, seed) + 0.05 * (white - 0.5)
        return base * f[:, None]
    if m is Material.METAL:
        streak = _hash01(seed, np.floor(b / texel).astype(np.int64))
        f = 0.82 + 0.12 * streak + 0.1 * _fbm(p, 0.6, seed)
        return base * f[:, None]
    if m is Material.CERAMIC:
        f = 0.92 + 0.08 * _fbm(p, 0.3, seed) + 0.02 * (white - 0.5)
        return base * f[:, None]
    if m is Material.FOLIAGE:
        f = (0.45 + 0.55 * white) * (0.7 + 0.3 * _fbm(p, 0.12, seed))
        return base * f[:, None]
    if m is Material.SCREEN:
        f = 0.7 + 0.6 * _fbm(p, 0.5, seed)
        return base * f[:, None]
    if m is Material.ART:
        hue = _hash01(seed) + 1.4 * _fbm(p, 0.14, seed)
        sat = 0.35 + 0.45 * _value_noise(p, 0.3, seed + np.uint32(3))
        val = 0.45 + 0.5 * _fbm(p, 0.09, seed + np.uint32(5))
        return _hsv_to_rgb(hue, sat, val)
    if m is Material.RUG:
        band = (np.floor(a / max(2, round(0.12 / texel)) / texel) % 3).astype(np.int64)
        palette = np.stack([base, base * 0.55, 1.0 - 0.6 * base], axis=1)  # (N, 3 bands, 3)
        col = palette[np.arange(len(p)), band]
        return col * (0.85 + 0.15 * _fbm(p, 0.2, seed))[:, None]
    raise ValueError(f"no pattern for material {material}")
