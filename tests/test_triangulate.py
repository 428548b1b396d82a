"""Multi-view landmark triangulation (liplab.camera.triangulate) against OpenCV and exact data."""

from __future__ import annotations

import numpy as np
import pytest

from liplab.camera import PinholeCamera, triangulate
from liplab.errors import InputError


def _rig(n=4, seed=0):
    rng = np.random.default_rng(seed)
    cams = []
    for k in range(n):
        az = np.deg2rad(-40 + 80 * k / max(n - 1, 1))
        eye = 60 * np.array([np.sin(az), rng.uniform(-0.2, 0.2), np.cos(az)])
        cams.append(PinholeCamera.look_at(eye, np.zeros(3), fx=1500.0, width=640, height=480, name=f"c{k}"))
    return cams


def test_exact_points_are_recovered():
    cams = _rig(4)
    X = np.random.default_rng(1).uniform(-5, 5, (30, 3))
    pix = np.stack([c.project(X) for c in cams])
    Y, rms = triangulate(cams, pix)
    assert np.abs(Y - X).max() < 1e-8
    assert rms.max() < 1e-6


def test_two_views_match_opencv():
    import cv2

    cams = _rig(2, seed=3)
    X = np.random.default_rng(2).uniform(-4, 4, (20, 3))
    pix = np.stack([c.project(X) for c in cams]) + np.random.default_rng(4).normal(0, 0.5, (2, 20, 2))
    P = [c.K @ np.hstack([c.R, c.t[:, None]]) for c in cams]
    Xh = cv2.triangulatePoints(P[0], P[1], pix[0].T, pix[1].T)
    ref = (Xh[:3] / Xh[3]).T
    Y, _ = triangulate(cams, pix)
    # both minimize the same algebraic error up to the per-view scaling (same focal length here)
    assert np.abs(Y - ref).max() < 1e-6


def test_missing_views_and_bad_shapes():
    cams = _rig(3)
    X = np.zeros((2, 3))
    pix = np.stack([c.project(X) for c in cams])
    pix[1:, 1] = np.nan                      # point 1 seen by one camera only
    Y, rms = triangulate(cams, pix)
    assert np.isfinite(Y[0]).all() and np.isnan(Y[1]).all() and np.isnan(rms[1])
    with pytest.raises(InputError, match="cameras, points, 2"):
        triangulate(cams, pix[:2])
