"""Per-pixel contour features: shapes, validation, box-sum oracle, translation equivariance, edge responses."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from liplab.contours.features import (DEFAULT_CONFIG, FeatureConfig, _box_view, feature_names, feature_planes,
                                      pixel_features)
from liplab.errors import InputError

NAMES = feature_names()


def _noise_image(seed=0, H=120, W=160):
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    import cv2

    return cv2.GaussianBlur(img, (0, 0), 2.0)


def test_shapes_names_and_dtype():
    img = _noise_image()
    f = pixel_features(img, (20, 30, 120, 90))
    assert f.shape == (60, 100, len(NAMES))
    assert f.dtype == np.float32
    assert np.all(np.isfinite(f))
    assert len(set(NAMES)) == len(NAMES)
    # every documented group is present
    for key in ("L", "a", "Ln", "an", "L_dy_s2", "a_gmag_s4", "L_cos2t_s1", "a_log_s1", "L_dyy_s1.5",
                "L_haar_ud_4", "a_above_16", "L_hist_chi2_45", "a_hist_chi2_0"):
        assert key in NAMES
    full = pixel_features(img, None)
    assert full.shape == (120, 160, len(NAMES))


def test_roi_is_clipped_and_validated():
    img = _noise_image()
    f = pixel_features(img, (-10, -5, 50, 40))
    assert f.shape == (40, 50, len(NAMES))
    with pytest.raises(InputError, match="ROI"):
        pixel_features(img, (150, 100, 152, 200))
    with pytest.raises(InputError, match="uint8"):
        pixel_features(img.astype(np.float32), None)
    with pytest.raises(InputError, match="RGB"):
        pixel_features(img[..., 0], None)


def test_box_view_matches_explicit_sums():
    import cv2

    rng = np.random.default_rng(3)
    p, h, w = 10, 7, 9
    pad = rng.standard_normal((h + 2 * p, w + 2 * p)).astype(np.float32)
    for kh, kw, r0, c0 in ((3, 5, -3, -2), (4, 4, 1, 1), (5, 3, -5, 1), (2, 7, 1, -3)):
        f = cv2.boxFilter(pad, cv2.CV_32F, (kw, kh), normalize=False, borderType=cv2.BORDER_REFLECT_101)
        view = _box_view(f, kh, kw, r0, c0, p, h, w)
        ref = np.array([[pad[p + i + r0:p + i + r0 + kh, p + j + c0:p + j + c0 + kw].sum() for j in range(w)]
                        for i in range(h)])
        np.testing.assert_allclose(view, ref, rtol=1e-5, atol=1e-4)


@settings(max_examples=15, deadline=None)
@given(dx=st.integers(-6, 6), dy=st.integers(-6, 6))
def test_translation_equivariance(dx, dy):
    """Shifting image and ROI together gives the same features (no off-by-one in any box or filter)."""
    img = _noise_image(5, 140, 180)
    roi = (50, 45, 130, 95)
    shifted = np.roll(img, (dy, dx), axis=(0, 1))
    # The robust normalization uses ROI statistics, so those shift along too; everything must match.
    a = feature_planes(img, roi)
    b = feature_planes(shifted, (roi[0] + dx, roi[1] + dy, roi[2] + dx, roi[3] + dy))
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)


def test_constant_image_has_no_structure():
    img = np.full((80, 100, 3), (180, 120, 100), np.uint8)
    f = feature_planes(img, (20, 20, 80, 60))
    for k, name in enumerate(NAMES):
        if any(s in name for s in ("_dx_", "_dy_", "gmag", "_log_", "_dxx_", "_dyy_", "_dxy_", "haar", "chi2")):
            assert np.abs(f[k]).max() < 1e-4, name


def test_horizontal_edge_responses():
    """Dark above, bright below: vertical derivative and up/down features respond, horizontal ones do not."""
    img = np.zeros((80, 100, 3), np.uint8)
    img[:40] = 60
    img[40:] = 200
    f = feature_planes(img, (20, 20, 80, 60))           # ROI rows 20..59: the edge is at ROI row 20
    idx = {n: i for i, n in enumerate(NAMES)}
    col = 30
    assert f[idx["L_dy_s1"], 19:22, col].max() > 0.1       # brighter downward
    assert np.abs(f[idx["L_dx_s1"], :, col]).max() < 1e-3
    assert f[idx["L_haar_ud_4"], 20, col] < -0.1           # mean above minus mean below
    assert abs(f[idx["L_haar_lr_4"], 20, col]) < 1e-4
    chi0, chi90 = f[idx["L_hist_chi2_0"]], f[idx["L_hist_chi2_90"]]
    assert chi0[20, col] > 0.5 and chi0[5, col] < 1e-3       # histogram difference across the edge only
    assert np.abs(chi90).max() < 1e-3
    assert f[idx["L_cos2t_s2"], 20, col] < -0.9            # gradient along y: cos 2θ = −1


def test_config_key_and_roundtrip():
    cfg = FeatureConfig(grad_sigmas=(1.0, 3.0), hist_bins=4)
    assert FeatureConfig.from_dict(cfg.to_dict()) == cfg
    assert cfg.key() != DEFAULT_CONFIG.key()
    assert len(feature_names(cfg)) < len(NAMES)
    with pytest.raises(InputError, match="configuration"):
        FeatureConfig.from_dict({"bogus": 1})
