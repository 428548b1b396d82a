"""Boundary precision / recall / F-measure in the style of the Berkeley segmentation benchmark (BSDS).

Protocol (Martin, Fowlkes & Malik 2004; the BSDS500 ``edgesEvalImg`` code):

1. **Thin the prediction.** Non-maximum suppression of the likelihood map across its ridges
   (:func:`nms`: the lightly smoothed map is compared with its neighbours at ±1 px along the ridge
   normal — the dominant direction of the local structure tensor — sampled bilinearly), then, at each threshold, the binary map is thinned
   to one-pixel width (``skimage.morphology.thin``, the ``bwmorph(..., 'thin', inf)`` of BSDS; run
   by an exact compiled equivalent on the set pixels only, :func:`liplab.contours._boundary.thin`).
2. **Rasterize the truth.** Ground-truth polylines (pixel xy, pixel centres at +0.5) are drawn as
   8-connected one-pixel curves (``cv2.polylines`` with sub-pixel precision).
3. **Match.** A predicted pixel and a true pixel may be matched when their distance is at most
   ``tol_px``; each pixel is matched at most once. BSDS's ``correspondPixels`` solves a min-cost
   assignment with outlier costs; its matched *count* is a maximum-cardinality bipartite matching
   of that tolerance graph, which is computed here exactly (augmenting paths on the pixel grid,
   :mod:`liplab.contours._boundary`; the maximum is unique, so any exact algorithm gives the same
   count — ``_match_count`` keeps the k-d tree + Hopcroft–Karp reference). precision = matched
   predicted pixels / predicted pixels, recall = matched true pixels / true pixels, F = 2PR / (P + R).
4. **Threshold.** A fixed ``threshold``, or a sweep: ``boundary_prf`` picks the best threshold of
   one image; :func:`boundary_prf_dataset` sums the counts over images per threshold and picks the
   single best threshold for the whole set (BSDS's ODS, "optimal dataset scale"), and also reports
   OIS (best threshold per image). The binary maps of a sweep are nested (a higher threshold keeps a
   subset), so two thresholds that keep the same number of pixels keep the same pixels: their
   counts are computed once.

Everything is restricted to the ROI when one is given (both the predicted and the true pixels).
"""

from __future__ import annotations

import cv2
import numpy as np

from liplab.errors import InputError

__all__ = ["nms", "rasterize_polylines", "boundary_counts", "boundary_prf", "boundary_prf_dataset",
           "canny_baseline", "DEFAULT_THRESHOLDS"]

DEFAULT_THRESHOLDS = np.concatenate([np.round(np.linspace(0.02, 0.98, 49), 4), [0.985, 0.99, 0.995, 0.998]])


def _roi_of(shape, roi):
    H, W = shape
    if roi is None:
        return 0, 0, W, H
    from liplab.contours.features import check_roi

    return check_roi(roi, (W, H))


def _check_pred(pred) -> np.ndarray:
    p = np.asarray(pred, dtype=np.float32)
    if p.ndim != 2 or p.size == 0:
        raise InputError(f"boundary evaluation needs an (H, W) likelihood map, got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise InputError("boundary evaluation: the likelihood map has NaN or Inf values")
    return p


def nms(pred: np.ndarray, *, sigma: float = 1.0) -> np.ndarray:
    """Non-maximum suppression of an (H, W) likelihood map across its ridges; suppressed pixels are 0."""
    E = _check_pred(pred)
    H, W = E.shape
    S = cv2.GaussianBlur(E, (0, 0), sigma, borderType=cv2.BORDER_REFLECT_101) if sigma > 0 else E
    # Ridge normal from the structure tensor (gradient outer products averaged over ~2 px): on both
    # flanks of a ridge the gradients point across it, so the dominant direction is the normal at the
    # crest *and* in the tails (a Hessian-based normal flips to the tangent in the convex tails).
    gx = cv2.Sobel(S, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(S, cv2.CV_32F, 0, 1, ksize=3)
    jxx = cv2.GaussianBlur(gx * gx, (0, 0), 2.0)
    jyy = cv2.GaussianBlur(gy * gy, (0, 0), 2.0)
    jxy = cv2.GaussianBlur(gx * gy, (0, 0), 2.0)
    theta = 0.5 * np.arctan2(2 * jxy, jxx - jyy)
    nx, ny = np.cos(theta).astype(np.float32), np.sin(theta).astype(np.float32)
    jj, ii = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    keep = S > 0
    for s in (1.0, -1.0):
        # compare the smoothed map (Dollár's edgesNms smooths first): plateaus of a saturated
        # likelihood would otherwise survive as bands several pixels wide
        nb = cv2.remap(S, jj + s * nx, ii + s * ny, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        keep &= S >= nb - 1e-7
    return np.where(keep, S, 0.0).astype(np.float32)


def rasterize_polylines(polylines, shape) -> np.ndarray:
    """(H, W) bool one-pixel-wide 8-connected rasterization of xy pixel polylines (centres at +0.5)."""
    H, W = shape
    canvas = np.zeros((H, W), np.uint8)
    shift = 4
    for i, p in enumerate(polylines or []):
        a = np.asarray(p, dtype=np.float64)
        if a.ndim != 2 or a.shape[1] != 2:
            raise InputError(f"ground-truth polyline {i} must be (n, 2) xy points, got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise InputError(f"ground-truth polyline {i} has NaN or Inf points")
        pts = np.round((a - 0.5) * (1 << shift)).astype(np.int32).reshape(-1, 1, 2)
        if len(pts) == 1:
            x, y = int(round(a[0, 0] - 0.5)), int(round(a[0, 1] - 0.5))
            if 0 <= x < W and 0 <= y < H:
                canvas[y, x] = 1
            continue
        cv2.polylines(canvas, [pts], False, 1, thickness=1, lineType=cv2.LINE_8, shift=shift)
    return canvas.astype(bool)


def _match_count(P: np.ndarray, G: np.ndarray, tol: float) -> int:
    """Maximum-cardinality matching between point sets P, G (k, 2) with edges for distance ≤ tol.

    The reference (k-d tree + Hopcroft–Karp) of the pixel-grid kernel that :func:`boundary_counts`
    uses (:func:`liplab.contours._boundary.match_count`); tests and ``liplab bench evaluation``
    compare the two."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import maximum_bipartite_matching
    from scipy.spatial import cKDTree

    if len(P) == 0 or len(G) == 0:
        return 0
    pairs = cKDTree(P).query_ball_tree(cKDTree(G), r=tol + 1e-9)
    rows = np.repeat(np.arange(len(P)), [len(p) for p in pairs])
    if len(rows) == 0:
        return 0
    cols = np.concatenate([np.asarray(p, np.int64) for p in pairs if p])
    graph = csr_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(len(P), len(G)))
    match = maximum_bipartite_matching(graph, perm_type="column")
    return int((match >= 0).sum())


def _tolerance_offsets(tol: float) -> np.ndarray:
    """(k, 2) int64 pixel offsets (dy, dx) within ``tol``: the k-d tree's test d² ≤ (tol + 1e-9)²."""
    r = int(np.floor(tol + 1e-9))
    d = np.arange(-r, r + 1)
    dy, dx = (a.ravel() for a in np.meshgrid(d, d, indexing="ij"))
    keep = (dy * dy + dx * dx).astype(np.float64) <= (tol + 1e-9) ** 2
    return np.ascontiguousarray(np.stack([dy[keep], dx[keep]], 1), dtype=np.int64)


def _prepare(pred, gt_polylines, tol_px, roi, thresholds, thin, nms_sigma):
    E = _check_pred(pred)
    if not (np.isfinite(tol_px) and tol_px > 0):
        raise InputError(f"tol_px must be positive, got {tol_px}")
    H, W = E.shape
    x0, y0, x1, y1 = _roi_of((H, W), roi)
    thr = DEFAULT_THRESHOLDS if thresholds is None else np.atleast_1d(np.asarray(thresholds, np.float64))
    if thin:
        E = nms(E, sigma=nms_sigma)
    E = E[y0:y1, x0:x1]
    gt = rasterize_polylines(gt_polylines, (H, W))[y0:y1, x0:x1]
    return E, gt, thr


def boundary_counts(pred, gt_polylines, *, tol_px: float = 2.0, roi=None, thresholds=None,
                    thin: bool = True, nms_sigma: float = 1.0) -> dict:
    """Per-threshold match counts of one image (see the module docstring).

    Returns dict of arrays over ``thresholds``: ``threshold``, ``n_pred``, ``n_gt`` (scalar
    broadcast), ``matched`` (the matching is one-to-one: matched predicted = matched true pixels).
    ``thin=False`` skips NMS and thinning (for maps that are already thin, e.g. Canny).
    Exactly :func:`_boundary_counts_reference` (skimage thinning, k-d tree + Hopcroft–Karp), faster.
    """
    from liplab.contours import _boundary

    E, gt, thr = _prepare(pred, gt_polylines, tol_px, roi, thresholds, thin, nms_sigma)
    h, w = E.shape
    gidx = np.full((h, w), -1, np.int64)
    n_gt = int(np.count_nonzero(gt))
    gidx[gt] = np.arange(n_gt)
    offsets = _tolerance_offsets(tol_px)
    lut1, lut2 = _boundary.thin_luts()
    padded = np.zeros((h + 2, w + 2), np.uint8)
    n_pred, matched = np.zeros(len(thr), np.int64), np.zeros(len(thr), np.int64)
    done: dict[int, tuple[int, int]] = {}       # pixels kept -> (n_pred, matched): nested maps
    for k, t in enumerate(thr):
        b = E >= max(t, 1e-12)
        n = int(np.count_nonzero(b))
        if n not in done:
            if n == 0:
                done[n] = (0, 0)
            else:
                padded[1:-1, 1:-1] = b
                n_p = _boundary.thin(padded, lut1, lut2) if thin else n
                done[n] = (n_p, int(_boundary.match_count(padded[1:-1, 1:-1], gidx, n_gt, offsets)))
        n_pred[k], matched[k] = done[n]
    return {"threshold": thr, "n_pred": n_pred, "n_gt": np.full(len(thr), n_gt, np.int64), "matched": matched}


def _boundary_counts_reference(pred, gt_polylines, *, tol_px: float = 2.0, roi=None, thresholds=None,
                               thin: bool = True, nms_sigma: float = 1.0) -> dict:
    """:func:`boundary_counts` as first written (skimage thinning and :func:`_match_count` at every
    threshold): the oracle of the tests and the reference of ``liplab bench evaluation``."""
    from skimage.morphology import thin as sk_thin

    E, gt, thr = _prepare(pred, gt_polylines, tol_px, roi, thresholds, thin, nms_sigma)
    G = np.argwhere(gt).astype(np.float64)
    n_pred, matched = np.zeros(len(thr), np.int64), np.zeros(len(thr), np.int64)
    for k, t in enumerate(thr):
        b = E >= max(t, 1e-12)
        if thin and b.any():
            b = sk_thin(b)
        P = np.argwhere(b).astype(np.float64)
        n_pred[k] = len(P)
        matched[k] = _match_count(P, G, tol_px)
    return {"threshold": thr, "n_pred": n_pred, "n_gt": np.full(len(thr), len(G), np.int64), "matched": matched}


def _prf(matched, n_pred, n_gt):
    matched, n_pred, n_gt = (np.asarray(v, np.float64) for v in (matched, n_pred, n_gt))
    p = np.where(n_pred > 0, matched / np.maximum(n_pred, 1), 1.0)   # no detections: vacuous precision
    r = np.where(n_gt > 0, matched / np.maximum(n_gt, 1), 1.0)
    f = np.where(p + r > 0, 2 * p * r / np.maximum(p + r, 1e-12), 0.0)
    return p, r, f


def boundary_prf(pred, gt_polylines, *, tol_px: float = 2.0, roi=None, threshold: float | None = None,
                 thin: bool = True) -> dict:
    """Boundary precision, recall and F-measure of one likelihood map against true polylines.

    Args:
        pred: (H, W) float likelihood (e.g. a detector's map, or :func:`canny_baseline`).
        gt_polylines: list of (n, 2) xy pixel polylines.
        tol_px: matching tolerance in pixels.
        roi: (x0, y0, x1, y1) evaluation region, or None (whole image).
        threshold: a fixed threshold, or None for the best over :data:`DEFAULT_THRESHOLDS`.
        thin: NMS + thinning of the prediction (BSDS); False for maps that are already thin.
    Returns:
        dict(precision, recall, f, threshold, n_pred, n_gt, matched).
    """
    thr = None if threshold is None else [float(threshold)]
    c = boundary_counts(pred, gt_polylines, tol_px=tol_px, roi=roi, thresholds=thr, thin=thin)
    p, r, f = _prf(c["matched"], c["n_pred"], c["n_gt"])
    k = int(np.argmax(f))
    return {"precision": float(p[k]), "recall": float(r[k]), "f": float(f[k]), "threshold": float(c["threshold"][k]),
            "n_pred": int(c["n_pred"][k]), "n_gt": int(c["n_gt"][k]), "matched": int(c["matched"][k])}


def boundary_prf_dataset(preds, gt_polylines, rois=None, *, tol_px: float = 2.0, threshold: float | None = None,
                         thin: bool = True) -> dict:
    """ODS/OIS boundary scores over several images (counts summed per threshold, as BSDS).

    Returns dict(precision, recall, f, threshold) at the best common threshold (ODS; or at the
    fixed ``threshold``), plus ``ois_f`` (best threshold per image) and ``n_images``.
    """
    preds = list(preds)
    gts = list(gt_polylines)
    rois = [None] * len(preds) if rois is None else list(rois)
    if not preds or not (len(preds) == len(gts) == len(rois)):
        raise InputError(f"boundary_prf_dataset: {len(preds)} maps, {len(gts)} polyline sets, {len(rois)} ROIs")
    thr = None if threshold is None else [float(threshold)]
    tot = None
    ois = np.zeros(3)
    for pred, gt, roi in zip(preds, gts, rois):
        c = boundary_counts(pred, gt, tol_px=tol_px, roi=roi, thresholds=thr, thin=thin)
        _, _, f = _prf(c["matched"], c["n_pred"], c["n_gt"])
        k = int(np.argmax(f))
        ois += [c["matched"][k], c["n_pred"][k], c["n_gt"][k]]
        if tot is None:
            tot = {key: np.array(v) for key, v in c.items()}
        else:
            for key in ("n_pred", "n_gt", "matched"):
                tot[key] = tot[key] + c[key]
    p, r, f = _prf(tot["matched"], tot["n_pred"], tot["n_gt"])
    k = int(np.argmax(f))
    _, _, f_ois = _prf(ois[0], ois[1], ois[2])
    return {"precision": float(p[k]), "recall": float(r[k]), "f": float(f[k]), "threshold": float(tot["threshold"][k]),
            "ois_f": float(f_ois), "n_images": len(preds)}


CANNY_HIGH = (8, 12, 18, 27, 40, 60, 90, 135, 200)


def canny_baseline(image, roi=None, *, sigma: float = 1.0, high=CANNY_HIGH, low_ratio: float = 0.4) -> np.ndarray:
    """OpenCV Canny on the (grey) mouth region at several threshold pairs, as a soft map in [0, 1].

    Each pair (high, low_ratio · high) gives a thin binary edge map; the result is their mean, so
    thresholding it at k / n selects "edges found by at least k of the n pairs" (≈ the k-th pair's
    hysteresis thresholds) and the threshold sweep of the evaluation picks the best pair. 0 outside
    the ROI. Edges are already one pixel wide: evaluate with ``thin=False``.
    """
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise InputError(f"canny_baseline needs an (H, W, 3) uint8 RGB image, got {img.dtype} {img.shape}")
    H, W = img.shape[:2]
    x0, y0, x1, y1 = _roi_of((H, W), roi)
    pad = int(np.ceil(3 * sigma)) + 2
    xa, ya, xb, yb = max(x0 - pad, 0), max(y0 - pad, 0), min(x1 + pad, W), min(y1 + pad, H)
    grey = cv2.cvtColor(np.ascontiguousarray(img[ya:yb, xa:xb]), cv2.COLOR_RGB2GRAY)
    if sigma > 0:
        grey = cv2.GaussianBlur(grey, (0, 0), sigma)
    acc = np.zeros(grey.shape, np.float32)
    for hi in high:
        acc += cv2.Canny(grey, low_ratio * hi, hi, L2gradient=True) > 0
    acc /= len(high)
    out = np.zeros((H, W), np.float32)
    out[y0:y1, x0:x1] = acc[y0 - ya:y1 - ya, x0 - xa:x1 - xa]
    return out
