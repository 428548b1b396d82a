"""BSDS-style boundary evaluation: exact cases, one-to-one matching against an assignment oracle, Canny."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from liplab.contours.evaluate import (_match_count, boundary_counts, boundary_prf, boundary_prf_dataset,
                                      canny_baseline, nms, rasterize_polylines)
from liplab.errors import InputError

H, W = 60, 80
LINE = [np.array([[10.5, 30.5], [70.5, 30.5]])]       # horizontal line through pixel row 30, cols 10..70
ARC = [np.stack([40.5 + 25 * np.cos(t), 30.5 + 15 * np.sin(t)], 1) for t in [np.linspace(0.2, 2.9, 60)]]


def _soft(mask, sigma=1.0):
    import cv2

    m = cv2.GaussianBlur(mask.astype(np.float32), (0, 0), sigma)
    return m / m.max()


def test_rasterization_is_thin_and_on_the_pixels():
    r = rasterize_polylines(LINE, (H, W))
    assert r.sum() == 61 and r[30, 10:71].all()
    arc = rasterize_polylines(ARC, (H, W))
    assert 45 < arc.sum() < 70                      # ~55 px of arc, one pixel per step
    assert arc.sum() == np.count_nonzero(arc)


def test_perfect_and_shifted_predictions():
    gt = rasterize_polylines(ARC, (H, W))
    res = boundary_prf(_soft(gt), ARC)
    assert res["f"] > 0.98 and res["precision"] > 0.99 and res["recall"] > 0.97   # (endpoints may thin away)
    line = _soft(rasterize_polylines(LINE, (H, W)))
    assert boundary_prf(line, [p + [0.0, 2.0] for p in LINE], tol_px=2.0)["f"] > 0.99
    assert boundary_prf(line, [p + [0.0, 3.0] for p in LINE], tol_px=2.0)["f"] == 0.0
    empty = boundary_prf(np.zeros((H, W), np.float32), ARC)
    assert empty["recall"] == 0 and empty["f"] == 0


def test_matching_is_one_to_one():
    """Two parallel lines, both within tolerance of one true line: only one of them can be matched."""
    pred = np.zeros((H, W), np.float32)
    pred[30, 10:71] = 1.0
    pred[32, 10:71] = 1.0
    res = boundary_prf(pred, LINE, tol_px=2.0, threshold=0.5, thin=False)
    assert res["recall"] == pytest.approx(1.0)
    assert res["precision"] == pytest.approx(0.5, abs=0.02)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000), n_p=st.integers(0, 25), n_g=st.integers(0, 25), tol=st.floats(0.5, 4.0))
def test_matching_count_equals_assignment_oracle(seed, n_p, n_g, tol):
    from scipy.optimize import linear_sum_assignment

    rng = np.random.default_rng(seed)
    P = rng.integers(0, 12, (n_p, 2)).astype(float)
    G = rng.integers(0, 12, (n_g, 2)).astype(float)
    got = _match_count(P, G, tol)
    if n_p == 0 or n_g == 0:
        assert got == 0
        return
    d = np.sqrt(((P[:, None] - G[None]) ** 2).sum(-1))
    cost = (d > tol + 1e-9).astype(float)           # 0 = may be matched
    r, c = linear_sum_assignment(cost)
    assert got == int((cost[r, c] == 0).sum())


def test_roi_restricts_both_sides():
    gt = rasterize_polylines(LINE, (H, W))
    pred = _soft(gt)
    false = np.zeros((H, W), bool)
    false[5, :] = True                                 # a false edge outside the ROI
    pred = np.maximum(pred, _soft(false))
    inside = boundary_prf(pred, LINE, roi=(0, 20, W, 45))
    everywhere = boundary_prf(pred, LINE)
    assert inside["precision"] > 0.98 and everywhere["precision"] < 0.7


def test_nms_thins_a_blurred_ridge():
    gt = rasterize_polylines(LINE, (H, W))
    thick = _soft(gt, 2.0)
    thin = nms(thick)
    assert (thin[:, 20:60] > 0.5).sum(axis=0).max() == 1
    assert (thin[30, 15:65] > 0.5).all()


def test_dataset_ods_sums_counts():
    gt = rasterize_polylines(ARC, (H, W))
    good, bad = _soft(gt), np.zeros((H, W), np.float32)
    res = boundary_prf_dataset([good, bad], [ARC, ARC])
    assert res["n_images"] == 2
    assert res["precision"] > 0.99 and res["recall"] == pytest.approx(0.5, abs=0.02)
    c = boundary_counts(good, ARC, thresholds=[0.2])
    assert c["n_gt"][0] - 2 <= c["matched"][0] <= c["n_pred"][0]
    with pytest.raises(InputError):
        boundary_prf_dataset([good], [ARC, ARC])
    with pytest.raises(InputError, match="NaN"):
        boundary_prf(np.full((H, W), np.nan), ARC)


def test_canny_baseline_is_soft_and_inside_roi():
    img = np.zeros((H, W, 3), np.uint8)
    img[30:] = 200
    m = canny_baseline(img, (10, 10, 70, 50))
    assert m.dtype == np.float32 and m.min() >= 0 and m.max() <= 1
    assert m[:10].max() == 0 and m[:, :10].max() == 0
    assert m[29:31, 20:60].max() == 1.0
    res = boundary_prf(m, [np.array([[10.5, 29.5], [69.5, 29.5]])], roi=(10, 10, 70, 50), thin=False)
    assert res["f"] > 0.9


# ------------------------------------------------------------------ the compiled fast path = the references
def _random_mask(rng, h, w, density, blobs):
    m = rng.random((h, w)) < density
    for _ in range(blobs):                                # thick blobs and bands: several thinning passes
        y, x = rng.integers(0, h), rng.integers(0, w)
        m[max(y - rng.integers(1, 6), 0):y + rng.integers(1, 6), max(x - rng.integers(1, 9), 0):x + rng.integers(1, 9)] = True
    return m


def test_thin_tables_are_skimages():
    from skimage.morphology._skeletonize import G123_LUT, G123P_LUT

    from liplab.contours._boundary import thin_luts

    a, b = thin_luts()
    assert np.array_equal(a, G123_LUT) and np.array_equal(b, G123P_LUT)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 100_000), h=st.integers(1, 40), w=st.integers(1, 40), density=st.floats(0.0, 0.9),
       blobs=st.integers(0, 6))
def test_thin_kernel_equals_skimage(seed, h, w, density, blobs):
    from skimage.morphology import thin as sk_thin

    from liplab.contours._boundary import thin, thin_luts

    m = _random_mask(np.random.default_rng(seed), h, w, density, blobs)
    pad = np.zeros((h + 2, w + 2), np.uint8)
    pad[1:-1, 1:-1] = m
    n = thin(pad, *thin_luts())
    ref = sk_thin(m)
    assert np.array_equal(pad[1:-1, 1:-1].astype(bool), ref) and n == ref.sum()
    assert not pad[0].any() and not pad[-1].any() and not pad[:, 0].any() and not pad[:, -1].any()


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 100_000), h=st.integers(1, 30), w=st.integers(1, 30), dp=st.floats(0.0, 0.6),
       dg=st.floats(0.0, 0.6), tol=st.floats(0.5, 4.0))
def test_match_kernel_equals_hopcroft_karp(seed, h, w, dp, dg, tol):
    from liplab.contours._boundary import match_count
    from liplab.contours.evaluate import _tolerance_offsets

    rng = np.random.default_rng(seed)
    P, G = rng.random((h, w)) < dp, rng.random((h, w)) < dg
    gidx = np.full((h, w), -1, np.int64)
    gidx[G] = np.arange(G.sum())
    got = match_count(P.astype(np.uint8), gidx, int(G.sum()), _tolerance_offsets(tol))
    assert got == _match_count(np.argwhere(P).astype(float), np.argwhere(G).astype(float), tol)


def test_tolerance_offsets_are_the_kd_tree_ball():
    from scipy.spatial import cKDTree

    from liplab.contours.evaluate import _tolerance_offsets

    grid = np.argwhere(np.ones((21, 21), bool)).astype(float) - 10
    for tol in (0.5, 1.0, 1.5, 2.0, 2.5, np.sqrt(5), 3.0, 4.2):
        ball = cKDTree(grid).query_ball_point([0.0, 0.0], r=tol + 1e-9)
        assert sorted(map(tuple, grid[ball].astype(int))) == sorted(map(tuple, _tolerance_offsets(tol)))


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 100_000), thin=st.booleans(), tol=st.sampled_from([1.0, 2.0, 3.0]))
def test_boundary_counts_equal_the_reference(seed, thin, tol):
    """Soft maps with ridges, plateaus, noise and repeated values (the Canny-like case), every threshold."""
    from liplab.contours.evaluate import _boundary_counts_reference

    rng = np.random.default_rng(seed)
    gt = rasterize_polylines(ARC, (H, W)) | rasterize_polylines(LINE, (H, W))
    soft = _soft(np.roll(gt, rng.integers(-3, 4), axis=0), rng.uniform(0.6, 2.5))
    soft = np.clip(soft + rng.normal(0, rng.uniform(0, 0.3), soft.shape), 0, 1).astype(np.float32)
    if not thin:
        soft = np.round(soft * 9) / 9                      # k/9 levels: many thresholds keep the same pixels
    roi = (int(rng.integers(0, 20)), int(rng.integers(0, 15)), int(rng.integers(50, W + 1)), int(rng.integers(40, H + 1)))
    a = boundary_counts(soft, ARC, tol_px=tol, roi=roi, thin=thin)
    b = _boundary_counts_reference(soft, ARC, tol_px=tol, roi=roi, thin=thin)
    for k in ("threshold", "n_pred", "n_gt", "matched"):
        assert np.array_equal(a[k], b[k]), k
