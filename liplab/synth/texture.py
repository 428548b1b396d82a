"""Albedo textures in UV space: skin, lips with blood-flow-like colour variation, lip tattoos.

UV convention (the same as USD ``primvars:st`` and OpenGL): ``u`` runs left to
right over texture columns, ``v`` runs bottom to top, so texel ``(row, col)`` of
an ``(Ht, Wt)`` texture has its centre at ``u = (col + 0.5) / Wt``,
``v = 1 - (row + 0.5) / Ht``. :func:`uv_grid` gives these centres; build a lip
weight texture by evaluating your parametrization at them. Albedo is linear
RGB in [0, 1] (float32).

The images must not make contours trivial (ARCHITECTURE §9), so the lip colour
is allowed to sit close to the skin colour (``lip_contrast``), varies along the
lip at low frequency, and the skin carries blotchiness, pores and optional
freckles.
"""

from __future__ import annotations

import cv2
import numpy as np

from liplab.errors import InputError
from liplab.render.texture import lowfreq_noise

TATTOO_STYLES = ("dots", "stripes", "speckle")


def _check_weight(lip_weight_tex: np.ndarray) -> np.ndarray:
    w = np.asarray(lip_weight_tex, dtype=np.float32)
    if w.ndim != 2 or min(w.shape) < 4:
        raise InputError(f"lip weight texture must be a 2-D (Ht, Wt) array of at least 4x4, got shape {w.shape}")
    if not np.all(np.isfinite(w)):
        raise InputError("lip weight texture has NaN or Inf entries")
    return np.clip(w, 0.0, 1.0)


def _rgb(value, what: str) -> np.ndarray:
    v = np.asarray(value, dtype=np.float32).reshape(-1)
    if v.size != 3 or not np.all(np.isfinite(v)) or np.any(v < 0) or np.any(v > 1):
        raise InputError(f"{what} must be 3 linear RGB values in [0, 1], got {np.asarray(value).tolist()}")
    return v


def skin_lip_albedo(lip_weight_tex: np.ndarray, skin_rgb, lip_rgb, rng: np.random.Generator, *,
                    lip_variation: float = 0.12, skin_noise: float = 0.05, lip_contrast: float = 1.0,
                    freckles: float = 0.0, lip_lines: float = 0.04) -> np.ndarray:
    """Linear-RGB albedo texture of skin and lips.

    Args:
        lip_weight_tex: (Ht, Wt) in [0, 1]; 1 on the vermilion, 0 on skin, a smooth falloff across the
            vermilion border (its width sets how sharp the colour edge of the outer contour is).
        skin_rgb, lip_rgb: (3,) linear RGB base albedos.
        rng: random generator (all texture noise).
        lip_variation: relative amplitude of low-frequency lip colour variation (brightness and redness;
            blood-flow-like patches a few texture-tenths across).
        skin_noise: relative amplitude of skin blotchiness and pores.
        lip_contrast: scales the lip colour's difference from the skin (1 = as given, 0 = lips have the
            skin colour: the outer contour then shows only through shading).
        freckles: fraction of skin texels covered by small dark freckles (0 = none).
        lip_lines: relative amplitude of fine high-frequency lip texture (creases/wrinkles).
    Returns:
        (Ht, Wt, 3) float32 linear RGB in [0.005, 0.95].
    """
    w = _check_weight(lip_weight_tex)
    skin = _rgb(skin_rgb, "skin_rgb")
    lip = _rgb(lip_rgb, "lip_rgb")
    for nm, val, hi in (("lip_variation", lip_variation, 1.0), ("skin_noise", skin_noise, 1.0),
                        ("lip_contrast", lip_contrast, 3.0), ("freckles", freckles, 0.5), ("lip_lines", lip_lines, 1.0)):
        if not (np.isfinite(val) and 0 <= val <= hi):
            raise InputError(f"skin_lip_albedo: {nm} = {val} is outside [0, {hi}]")
    Ht, Wt = w.shape
    size = float(max(Ht, Wt))

    # Skin: large blotches (mostly redness), fine pores, optional freckles.
    blotch = lowfreq_noise((Ht, Wt), rng, size / 12)
    pores = cv2.GaussianBlur(rng.standard_normal((Ht, Wt)).astype(np.float32), (0, 0), max(0.6, size / 1500))
    pores /= max(float(pores.std()), 1e-6)
    redness = np.array([1.0, 0.55, 0.45], np.float32)
    skin_tex = skin[None, None, :] * (1 + skin_noise * (0.6 * blotch[..., None] * redness
                                                          + 0.35 * pores[..., None]))
    if freckles > 0:
        spots = lowfreq_noise((Ht, Wt), rng, max(2.0, size / 250))
        thr = np.quantile(spots, 1 - freckles)
        f = np.clip((spots - thr) / (abs(thr) * 0.3 + 1e-3), 0, 1)[..., None]
        skin_tex = skin_tex * (1 - 0.35 * f * np.array([0.7, 1.0, 1.15], np.float32))

    # Lips: colour relative to the skin scaled by the contrast, then blood-flow-like low-frequency
    # variation of brightness and of redness (R against G, B), plus fine creases.
    lip_eff = np.clip(skin + lip_contrast * (lip - skin), 0.005, 0.95)
    flow_l = lowfreq_noise((Ht, Wt), rng, size / 8)
    flow_r = lowfreq_noise((Ht, Wt), rng, size / 6)
    fine = cv2.GaussianBlur(rng.standard_normal((Ht, Wt)).astype(np.float32), (0, 0), max(0.7, size / 1000))
    fine /= max(float(fine.std()), 1e-6)
    hue = np.array([1.0, -0.6, -0.5], np.float32)
    lip_tex = lip_eff[None, None, :] * (1 + lip_variation * (flow_l[..., None]
                                                               + 0.8 * flow_r[..., None] * hue)
                                        + lip_lines * fine[..., None])
    out = (1 - w[..., None]) * skin_tex + w[..., None] * lip_tex
    return np.clip(out, 0.005, 0.95).astype(np.float32)


def tattoo_pattern(lip_weight_tex: np.ndarray, rng: np.random.Generator, *, style: str = "dots",
                   density: float = 0.5, size_px: float | None = None, threshold: float = 0.6) -> np.ndarray:
    """Ink coverage (alpha) of a temporary lip tattoo, (Ht, Wt) float32 in [0, 1].

    The paper applies dark patterns to the vermilion so multi-view stereo has texture to match; the
    ink lies only where ``lip_weight_tex > threshold`` (with a soft edge). Styles:

    * ``dots``: random dots of a few sizes (the printed dot patterns of Fig. 3b),
    * ``stripes``: wavy stripes running across the texture's v direction,
    * ``speckle``: irregular blobs (sponge-applied ink).

    ``density`` in (0, 1] scales how much of the vermilion is inked; ``size_px`` is the typical
    mark size in texels (default: texture size / 120).
    """
    w = _check_weight(lip_weight_tex)
    if style not in TATTOO_STYLES:
        raise InputError(f"unknown tattoo style {style!r}; valid styles: {', '.join(TATTOO_STYLES)}")
    if not (np.isfinite(density) and 0 < density <= 1):
        raise InputError(f"tattoo density = {density} is outside (0, 1]")
    Ht, Wt = w.shape
    size = float(max(Ht, Wt))
    s = float(size_px) if size_px is not None else max(2.0, size / 120)
    if not (np.isfinite(s) and s > 0):
        raise InputError(f"tattoo size_px = {size_px} must be positive")

    if style == "dots":
        # Jittered grid of dot centres (one per cell, kept with probability ~ density), splatted as
        # impulses and grown into disks by a distance transform: vectorized, any number of dots.
        cell = 3.0 * s
        ny, nx = int(np.ceil(Ht / cell)), int(np.ceil(Wt / cell))
        jy, jx = rng.uniform(0.15, 0.85, (2, ny, nx))
        keep = rng.uniform(size=(ny, nx)) < min(1.0, 0.35 + 0.65 * density)
        radius = s * rng.choice([0.6, 0.9, 1.25], size=(ny, nx), p=[0.4, 0.4, 0.2])
        cy = ((np.arange(ny)[:, None] + jy) * cell)[keep]
        cx = ((np.arange(nx)[None, :] + jx) * cell)[keep]
        r = radius[keep]
        iy = np.clip(cy.astype(int), 0, Ht - 1)
        ix = np.clip(cx.astype(int), 0, Wt - 1)
        seeds = np.ones((Ht, Wt), np.uint8)
        seeds[iy, ix] = 0
        dist, lab = cv2.distanceTransformWithLabels(seeds, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
        # Radius of the nearest dot: labels index the zero pixels in raster order.
        rad_img = np.zeros((Ht, Wt), np.float32)
        rad_img[iy, ix] = r
        zero_rr, zero_cc = np.nonzero(seeds == 0)
        lut = np.concatenate([[0.0], rad_img[zero_rr, zero_cc]]).astype(np.float32)
        rnear = lut[lab]
        alpha = np.clip(rnear - dist + 0.5, 0, 1)
    elif style == "stripes":
        col = np.arange(Wt, dtype=np.float32)[None, :]
        warp = lowfreq_noise((Ht, Wt), rng, size / 10) * (1.5 * s)
        period = 3.0 * s / (0.5 + 0.5 * density)
        phase = rng.uniform(0, 2 * np.pi)
        wave = np.cos(2 * np.pi * (col + warp) / period + phase)
        duty = 0.2 + 0.3 * density  # inked fraction of each period
        alpha = np.clip((wave - np.cos(np.pi * duty)) * 4 + 0.5, 0, 1)
    else:  # speckle
        blobs = lowfreq_noise((Ht, Wt), rng, 2 * s)
        thr = np.quantile(blobs, 1 - 0.35 * density)
        alpha = np.clip((blobs - thr) / (0.25 * max(float(blobs.std()), 1e-6)), 0, 1)

    edge = np.clip((w - threshold) / 0.15, 0, 1)
    return (alpha * edge).astype(np.float32)


def apply_tattoo(albedo: np.ndarray, alpha: np.ndarray, ink_rgb=(0.05, 0.05, 0.08)) -> np.ndarray:
    """Composite dark ink over an albedo texture: ``albedo · (1 − α) + ink · α`` (new array)."""
    albedo = np.asarray(albedo, dtype=np.float32)
    alpha = np.asarray(alpha, dtype=np.float32)
    if albedo.ndim != 3 or albedo.shape[2] != 3 or alpha.shape != albedo.shape[:2]:
        raise InputError(f"apply_tattoo: albedo (Ht, Wt, 3) and alpha (Ht, Wt) must match, got "
                         f"{albedo.shape} and {alpha.shape}")
    ink = _rgb(ink_rgb, "ink_rgb")
    a = np.clip(alpha, 0, 1)[..., None]
    return (albedo * (1 - a) + ink * a).astype(np.float32)
