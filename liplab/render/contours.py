"""Sub-pixel outer and inner lip contours from a render label map (the contour truth of the
synthetic world and of the renderer's tests)."""

from __future__ import annotations

import cv2
import numpy as np

from liplab.errors import InputError
from liplab.render.labels import INTERIOR_LABELS, LABELS


# -------------------------------------------------------------------------------------------- contours
def _boundary(a: np.ndarray, b: np.ndarray, sigma: float, min_length: float, offset) -> list[np.ndarray]:
    """Sub-pixel polylines where smoothed indicator ``a`` meets smoothed indicator ``b``."""
    from skimage.measure import find_contours

    if not a.any() or not b.any():
        return []
    sa = cv2.GaussianBlur(a.astype(np.float32), (0, 0), sigma, borderType=cv2.BORDER_REPLICATE)
    sb = cv2.GaussianBlur(b.astype(np.float32), (0, 0), sigma, borderType=cv2.BORDER_REPLICATE)
    tot = sa + sb
    # Only where the two classes together dominate: away from T-junctions with a third class.
    valid = tot > 0.6
    if not valid.any():
        return []
    f = np.where(valid, sa / np.maximum(tot, 1e-6), 0.0).astype(np.float64)
    out = []
    for c in find_contours(f, 0.5, mask=valid):
        if len(c) < 2:
            continue
        seg = np.diff(c, axis=0)
        if np.sqrt((seg ** 2).sum(axis=1)).sum() < min_length:
            continue
        # (row, col) → pixel (x, y); pixel centres are at +0.5.
        out.append(np.stack([c[:, 1] + offset[0] + 0.5, c[:, 0] + offset[1] + 0.5], axis=1).astype(np.float32))
    return out


def contours_from_labels(labels: np.ndarray, *, sigma: float = 0.8, min_length: float = 4.0,
                         lip_background_is_outer: bool = False) -> dict[str, list[np.ndarray]]:
    """Sub-pixel lip contours of a label map.

    Args:
        labels: (H, W) uint8 map of :data:`LABELS` (one sample per pixel centre).
        sigma: Gaussian smoothing (px) of the class indicators before the 0.5 iso-line is traced.
        min_length: polylines shorter than this (px) are dropped.
        lip_background_is_outer: also count lip/background boundaries (profile silhouettes) as outer.
    Returns:
        ``{"outer": [...], "inner": [...]}``, lists of ordered (n, 2) float32 pixel-xy polylines
        (closed ones repeat their first point). ``outer``: lip (upper ∪ lower) against skin.
        ``inner``: lip against mouth interior/teeth/tongue, plus the upper-lip/lower-lip boundary where
        the lips touch.
    """
    lab = np.asarray(labels)
    if lab.ndim != 2:
        raise InputError(f"contours_from_labels: labels must be (H, W), got shape {lab.shape}")
    if not (np.isfinite(sigma) and sigma > 0):
        raise InputError(f"contours_from_labels: sigma must be positive, got {sigma}")
    upper = lab == LABELS["upper_lip"]
    lower = lab == LABELS["lower_lip"]
    lip = upper | lower
    result: dict[str, list[np.ndarray]] = {"outer": [], "inner": []}
    if not lip.any():
        return result
    # Work in the lip's bounding box (+ margin for the smoothing): cost independent of the image size.
    rr, cc = np.nonzero(lip)
    pad = int(np.ceil(4 * sigma)) + 2
    r0, r1 = max(rr.min() - pad, 0), min(rr.max() + pad + 1, lab.shape[0])
    c0, c1 = max(cc.min() - pad, 0), min(cc.max() + pad + 1, lab.shape[1])
    sub = lab[r0:r1, c0:c1]
    off = (c0, r0)
    lip_s, up_s, lo_s = lip[r0:r1, c0:c1], upper[r0:r1, c0:c1], lower[r0:r1, c0:c1]
    skin = sub == LABELS["skin"]
    if lip_background_is_outer:
        skin = skin | (sub == LABELS["background"])
    interior = np.isin(sub, INTERIOR_LABELS)
    result["outer"] = _boundary(lip_s, skin, sigma, min_length, off)
    result["inner"] = (_boundary(lip_s, interior, sigma, min_length, off)
                       + _boundary(up_s, lo_s, sigma, min_length, off))
    return result


