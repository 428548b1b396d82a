"""Boosted contour detectors on small synthetic renders: accuracy vs Canny, cascade, model files, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from liplab.contours import synthetic
from liplab.contours.detector import ContourDetector, detect, mouth_roi, polyline_distance
from liplab.contours.evaluate import boundary_prf_dataset, canny_baseline
from liplab.errors import InputError

SIZE = (320, 240)


@pytest.fixture(scope="module")
def frames():
    return synthetic.render_mouth_frames(7, seed=4, size=SIZE)


@pytest.fixture(scope="module")
def trained(frames):
    train = frames[:4]
    dets = {}
    for kind in ("outer", "inner"):
        dets[kind] = ContourDetector(kind, max_iter=40, seed=1).fit(
            [f.image for f in train], [f.contours[kind] for f in train], [f.roi for f in train])
    return dets


def test_mouth_roi_from_landmarks(frames):
    f = frames[0]
    x0, y0, x1, y1 = f.roi
    lm = f.landmarks[48:68]
    assert x0 < lm[:, 0].min() and x1 > lm[:, 0].max() and y0 < lm[:, 1].min() and y1 > lm[:, 1].max()
    bad = f.landmarks.copy()
    bad[50] = np.nan
    with pytest.raises(InputError, match="NaN"):
        mouth_roi(bad, SIZE)
    with pytest.raises(InputError, match="outside"):
        mouth_roi(f.landmarks + 1000, SIZE)
    with pytest.raises(InputError, match=r"\(68, 2\)"):
        mouth_roi(f.landmarks[:60], SIZE)


def test_polyline_distance_oracle():
    line = [np.array([[2.5, 5.5], [12.5, 5.5]])]
    d = polyline_distance(line, (0, 0, 16, 10), max_dist=4.0)
    assert d[5, 2:13].max() < 1e-6            # pixel centres on the line
    assert abs(d[7, 6] - 2.0) < 1e-6
    assert abs(d[5, 14] - 2.0) < 1e-6          # beyond the end point
    assert np.isinf(d[0, 0])                   # farther than max_dist


def test_detector_beats_canny_on_unseen_frames(frames, trained):
    test = frames[4:]
    maps = [detect(f.image, f.roi, trained) for f in test]
    canny = [canny_baseline(f.image, f.roi) for f in test]
    for kind, floor in (("outer", 0.8), ("inner", 0.7)):
        ours = boundary_prf_dataset([m[kind] for m in maps], [f.contours[kind] for f in test], [f.roi for f in test])
        base = boundary_prf_dataset(canny, [f.contours[kind] for f in test], [f.roi for f in test], thin=False)
        assert ours["f"] >= floor, (kind, ours)
        assert ours["f"] > base["f"], (kind, ours, base)


def test_prediction_map_properties(frames, trained):
    f = frames[5]
    m = trained["outer"].predict(f.image, f.roi)
    assert m.shape == (SIZE[1], SIZE[0]) and m.dtype == np.float32
    assert m.min() >= 0 and m.max() <= 1
    x0, y0, x1, y1 = f.roi
    outside = np.ones(m.shape, bool)
    outside[y0:y1, x0:x1] = False
    assert m[outside].max() == 0
    np.testing.assert_array_equal(trained["outer"].predict_roi(f.image, f.roi), m[y0:y1, x0:x1])
    both = detect(f.image, f.roi, trained)
    np.testing.assert_array_equal(both["outer"], m)


def test_cascade_only_zeroes_rejected_pixels(frames, trained):
    """Soft cascade: survivors keep exactly the full-ensemble probability; rejected pixels get 0."""
    from liplab.contours.features import feature_planes

    det = trained["inner"]
    assert det.cascade_
    planes = feature_planes(frames[4].image, frames[4].roi)
    with_cascade = det.score_planes(planes)
    saved = det.cascade_
    try:
        det.cascade_ = []
        full = det.score_planes(planes)
    finally:
        det.cascade_ = saved
    alive = with_cascade > 0
    np.testing.assert_allclose(with_cascade[alive], full[alive], rtol=1e-5, atol=1e-6)
    assert alive.mean() < 0.8                   # the cascade does reject pixels
    likely = full > 0.5
    assert (likely & ~alive).sum() <= 0.03 * likely.sum()   # ... and almost only unlikely ones


def test_compiled_forest_matches_native_backend(frames):
    from liplab.contours.features import feature_planes

    train = frames[:1]
    planes = feature_planes(frames[4].image, frames[4].roi)
    X = planes.reshape(planes.shape[0], -1)
    for backend in ("hgb", "opencv"):
        det = ContourDetector("outer", backend=backend, max_iter=10, neg_ratio=1.0, cascade_recall=None).fit(
            [f.image for f in train], [f.contours["outer"] for f in train], [f.roi for f in train])
        ours = det.score_planes(planes).ravel()
        if backend == "hgb":
            from threadpoolctl import threadpool_limits

            with threadpool_limits(limits=1, user_api="openmp"):   # OpenMP spinning is slow on busy CI
                ref = det.native_.predict_proba(X.T)[:, 1]
        else:
            import cv2

            _, raw = det.native_.predict(np.ascontiguousarray(X.T), None,
                                         cv2.ml.STAT_MODEL_RAW_OUTPUT | cv2.ml.DTREES_PREDICT_SUM)
            ref = 1 / (1 + np.exp(-2 * raw.ravel()))
        np.testing.assert_allclose(ours, ref, atol=1e-5)


def test_training_is_deterministic(frames):
    args = ([f.image for f in frames[:2]], [f.contours["outer"] for f in frames[:2]], [f.roi for f in frames[:2]])
    a = ContourDetector("outer", max_iter=10, seed=3).fit(*args)
    b = ContourDetector("outer", max_iter=10, seed=3).fit(*args)
    np.testing.assert_array_equal(a.forest_.threshold, b.forest_.threshold)
    np.testing.assert_array_equal(a.forest_.leaf, b.forest_.leaf)


def test_save_load_roundtrip_and_refusals(tmp_path, frames, trained):
    import json

    det = trained["inner"]
    path = det.save(tmp_path / "inner.npz")
    with pytest.raises(InputError, match="already exists"):
        det.save(path)
    back = ContourDetector.load(path, kind="inner")
    f = frames[4]
    np.testing.assert_array_equal(back.predict(f.image, f.roi), det.predict(f.image, f.roi))
    assert back.image_size_ == SIZE and back.cascade_ == det.cascade_
    with pytest.raises(InputError, match="outer"):
        ContourDetector.load(path, kind="outer")
    # applied to another image size
    big = np.zeros((480, 640, 3), np.uint8)
    with pytest.raises(InputError, match="320x240"):
        back.predict(big, (100, 100, 300, 230))
    # another feature configuration or feature-code version
    from liplab.modelio import load_model, save_model

    arrays, meta = load_model(path)
    for key, value in (("feature_key", "0123456789ab"), ("detector_version", 99), ("model", "something")):
        bad = dict(meta)
        bad[key] = value
        for k in ("format", "format_version", "liplab_version"):
            bad.pop(k)
        p = save_model(tmp_path / f"bad_{key}.npz", arrays, bad)
        with pytest.raises(InputError):
            ContourDetector.load(p)
    (tmp_path / "junk.npz").write_text(json.dumps({"not": "a model"}))
    with pytest.raises(InputError):
        ContourDetector.load(tmp_path / "junk.npz")


def test_bad_input(frames):
    f = frames[0]
    det = ContourDetector("outer", max_iter=5)
    with pytest.raises(InputError, match="not trained"):
        det.predict(f.image, f.roi)
    with pytest.raises(InputError, match="kind"):
        ContourDetector("middle")
    with pytest.raises(InputError, match="backend"):
        ContourDetector("outer", backend="xgboost")
    with pytest.raises(InputError, match="equal"):
        det.fit([f.image], [f.contours["outer"]] * 2, [f.roi])
    with pytest.raises(InputError, match="outside"):
        det.fit([f.image], [[p + [500.0, 0.0] for p in f.contours["outer"]]], [f.roi])
    with pytest.raises(InputError, match="NaN"):
        det.fit([f.image], [[np.full((3, 2), np.nan)]], [f.roi])
    with pytest.raises(InputError, match="no outer contour"):
        det.fit([f.image], [[np.array([[1.0, 1.0], [3.0, 1.0]])]], [f.roi])
    small = f.image[::2, ::2].copy()
    with pytest.raises(InputError, match="per image size"):
        det.fit([f.image, small], [f.contours["outer"]] * 2, [f.roi, (10, 10, 60, 50)])
