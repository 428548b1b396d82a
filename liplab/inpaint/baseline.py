"""The plain image-space baseline: detect dark tattoo pixels, fill them with OpenCV's Telea inpainting.

Detection (no geometry beyond the lip region's pixels): grey value ``Y`` (mean of the sRGB channels);
its median filter over ``window_px`` (odd, at least 5; it should span a few ink marks) is the
local un-inked level; a lip pixel is ink when ``Y < (1 − darkness) · median`` (a relative threshold:
the ink covers too much of the lips for a MAD-based one); the mask is dilated by ``dilate_px``
(the optics blur the ink's rim). Fill: ``cv2.inpaint(frame, mask, radius, cv2.INPAINT_TELEA)``.
"""

from __future__ import annotations

import cv2
import numpy as np

from liplab.errors import InputError


def detect_dark_tattoo(image: np.ndarray, lip: np.ndarray, *, window_px: int, darkness: float = 0.25,
                       dilate_px: int = 1) -> np.ndarray:
    """(H, W) uint8 mask (255 = ink) of dark outliers inside the lip pixels ``lip`` (H, W) bool."""
    img = np.asarray(image)
    lip = np.asarray(lip, bool)
    if img.shape[:2] != lip.shape:
        raise InputError(f"tattoo detection: image {img.shape[:2]} and lip mask {lip.shape} differ")
    win = max(5, int(window_px) | 1)
    Y = img.astype(np.float32).mean(axis=2)
    # Median over lip pixels only: outside the lips put the lip median, so the skin around does not
    # pull the local level at the lip boundary.
    ys, xs = np.nonzero(lip)
    if len(ys) == 0:
        return np.zeros(lip.shape, np.uint8)
    pad = win
    y0, y1 = max(ys.min() - pad, 0), min(ys.max() + pad + 1, lip.shape[0])
    x0, x1 = max(xs.min() - pad, 0), min(xs.max() + pad + 1, lip.shape[1])
    Yr = Y[y0:y1, x0:x1]
    lr = lip[y0:y1, x0:x1]
    fill = float(np.median(Yr[lr]))
    Yf = np.where(lr, Yr, fill)
    med = cv2.medianBlur(np.clip(np.rint(Yf), 0, 255).astype(np.uint8), win).astype(np.float32)
    ink = lr & (Yr < (1.0 - darkness) * med)
    m = ink.astype(np.uint8) * 255
    if dilate_px > 0:
        m = cv2.dilate(m, np.ones((2 * dilate_px + 1, 2 * dilate_px + 1), np.uint8))
    out = np.zeros(lip.shape, np.uint8)
    out[y0:y1, x0:x1] = m
    return out


def telea_inpaint(image: np.ndarray, lip: np.ndarray, *, window_px: int, darkness: float = 0.25,
                  dilate_px: int = 1, radius: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """Baseline inpainting of one frame: (inpainted (H, W, 3) uint8, ink mask (H, W) uint8)."""
    mask = detect_dark_tattoo(image, lip, window_px=window_px, darkness=darkness, dilate_px=dilate_px)
    img = np.ascontiguousarray(image)
    if not mask.any():
        return img.copy(), mask
    return cv2.inpaint(img, mask, float(radius), cv2.INPAINT_TELEA), mask
