"""UV sampling of textures (the renderer's and the inpainting's): texel-centre grids and bilinear
lookups, and smooth low-frequency noise.

UV convention (the same as USD ``primvars:st`` and OpenGL): ``u`` runs left to right over texture
columns, ``v`` runs bottom to top, so texel ``(row, col)`` of an ``(Ht, Wt)`` texture has its centre
at ``u = (col + 0.5) / Wt``, ``v = 1 - (row + 0.5) / Ht``.
"""

from __future__ import annotations

import cv2
import numpy as np


def uv_grid(height: int, width: int) -> np.ndarray:
    """(height, width, 2) float32 UV coordinates of texel centres (u right, v up)."""
    u = (np.arange(width, dtype=np.float32) + 0.5) / width
    v = 1.0 - (np.arange(height, dtype=np.float32) + 0.5) / height
    uu, vv = np.meshgrid(u, v)
    return np.stack([uu, vv], axis=-1)


def uv_to_texel(uv: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Continuous texel coordinates (col, row) of UVs (..., 2); integer + 0 is a texel centre."""
    uv = np.asarray(uv, dtype=np.float32)
    return uv[..., 0] * width - 0.5, (1.0 - uv[..., 1]) * height - 0.5


def sample_texture(tex: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookup of ``tex`` (Ht, Wt[, C]) at UVs (M, 2) → (M[, C]) float32 (edges clamped)."""
    tex = np.ascontiguousarray(tex, dtype=np.float32)
    Ht, Wt = tex.shape[:2]
    col, row = uv_to_texel(np.asarray(uv).reshape(-1, 2), Ht, Wt)
    M = len(col)
    if M == 0:
        return np.zeros((0,) + tex.shape[2:], np.float32)
    # cv2.remap is bilinear, vectorized and deterministic; its maps are 2-D images with sides < 32767,
    # so lay the M lookups out as rows of 1024 (padded).
    w = 1024
    h = -(-M // w)
    mc = np.zeros(h * w, np.float32)
    mr = np.zeros(h * w, np.float32)
    mc[:M], mr[:M] = col, row
    out = cv2.remap(tex, mc.reshape(h, w), mr.reshape(h, w), interpolation=cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return out.reshape((h * w,) + tex.shape[2:])[:M]


def lowfreq_noise(shape: tuple[int, int], rng: np.random.Generator, scale_px: float) -> np.ndarray:
    """Smooth zero-mean, unit-std noise of feature size ``scale_px`` texels, (H, W) float32.

    Drawn on a coarse grid (one sample per ``scale_px / 2``), smoothed and upsampled, so the cost
    does not grow with the feature size.
    """
    H, W = int(shape[0]), int(shape[1])
    step = max(1.0, scale_px / 2.0)
    h, w = int(np.ceil(H / step)) + 4, int(np.ceil(W / step)) + 4
    coarse = rng.standard_normal((h, w)).astype(np.float32)
    coarse = cv2.GaussianBlur(coarse, (0, 0), 1.0, borderType=cv2.BORDER_REFLECT)
    full = cv2.resize(coarse, (int(round(w * step)), int(round(h * step))), interpolation=cv2.INTER_CUBIC)
    off = int(round(2 * step))
    full = full[off:off + H, off:off + W]
    if full.shape != (H, W):  # rounding at tiny sizes
        full = cv2.resize(full, (W, H), interpolation=cv2.INTER_LINEAR)
    full = full - full.mean()
    sd = full.std()
    return (full / sd if sd > 0 else full).astype(np.float32)
