"""The compiled contour search (liplab._contour_search) against its numpy reference, bitwise."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from liplab.features import search_contours, search_contours_reference


def _maps(rng, F, H, W, smooth):
    m = rng.random((F, H, W)).astype(np.float32)
    if smooth:          # real likelihood maps: smooth ridges, so maxima and ties are sparse
        import cv2

        m = np.stack([cv2.GaussianBlur(x, (0, 0), 2.5) for x in m])
        m /= m.max()
    return m


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2 ** 31), F=st.integers(1, 4), N=st.integers(1, 12), smooth=st.booleans(),
       step=st.sampled_from([0.5, 0.25, 1.0]), threshold=st.floats(0.0, 0.9), min_gap=st.floats(0.0, 3.0),
       float64=st.booleans())
def test_kernel_is_bitwise_the_reference(seed, F, N, smooth, step, threshold, min_gap, float64):
    rng = np.random.default_rng(seed)
    H, W = 40, 56
    outer, inner = _maps(rng, F, H, W, smooth), _maps(rng, F, H, W, smooth)
    if float64:
        outer, inner = outer.astype(np.float64), inner.astype(np.float64)
    p = rng.uniform(-8, 64, (F, N, 2))                 # some start points outside the image
    ang = rng.uniform(0, 2 * np.pi, (F, N))
    d = np.stack([np.cos(ang), np.sin(ang)], -1)
    reach = rng.uniform(0.3, 20, F)
    got = search_contours(p, d, outer, inner, reach, step=step, threshold=threshold, min_gap=min_gap)
    want = search_contours_reference(p, d, outer, inner, reach, step=step, threshold=threshold, min_gap=min_gap)
    for g, w in zip(got, want):
        assert g.shape == w.shape and g.dtype == w.dtype and g.tobytes() == w.tobytes()


def test_search_finds_a_drawn_contour():
    """A horizontal outer ridge on pixel row 16 (centre y = 16.5, 3.5 px above the start) and an
    inner ridge on row 24 (8 px below the outer one)."""
    H, W = 40, 40
    row = np.arange(H)[:, None]
    outer = np.exp(-0.5 * (row - 16.0) ** 2) * np.ones((1, W))
    inner = np.exp(-0.5 * (row - 24.0) ** 2) * np.ones((1, W))
    p = np.array([[[20.0, 20.0]]])
    d = np.array([[[0.0, -1.0]]])                      # out of the mouth = up
    a, b, found = search_contours(p, d, outer[None], inner[None], np.array([10.0]))
    assert found[0, 0] and a[0, 0] == 3.5 and b[0, 0] == 8.0
    empty = search_contours(np.zeros((0, 3, 2)), np.zeros((0, 3, 2)), outer[None][:0], inner[None][:0], np.zeros(0))
    assert [x.shape for x in empty] == [(0, 3)] * 3
