"""Compiled boosted trees: identical to the backends' own predictions; hand-built trees; arrays round trip."""

from __future__ import annotations

import numpy as np
import pytest

from liplab.contours.forest import Forest, _compile, from_boost, from_hgb
from liplab.errors import InputError


def _data(n=3000, M=12, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.standard_normal((n, M)).astype(np.float32)
    X[:, 3] = np.round(X[:, 3] * 2) / 2          # ties at thresholds: exercises the x <= t rounding
    y = ((X[:, 0] + X[:, 1] * X[:, 2] + 0.5 * X[:, 3] + 0.3 * rng.standard_normal(n)) > 0.4).astype(np.int32)
    return X, y


def test_hgb_compiled_equals_predict_proba():
    from sklearn.ensemble import HistGradientBoostingClassifier

    X, y = _data()
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="openmp"):
        clf = HistGradientBoostingClassifier(max_iter=40, max_depth=3, max_leaf_nodes=8, early_stopping=False,
                                             random_state=0).fit(X, y)
    forest = from_hgb(clf)
    Xt, _ = _data(2000, seed=1)
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="openmp"):
        ref = clf.predict_proba(Xt)[:, 1]
    np.testing.assert_allclose(forest.proba(np.ascontiguousarray(Xt.T)), ref, atol=2e-6)
    assert forest.n_trees == 40


def test_hgb_deeper_trees_are_refused():
    from sklearn.ensemble import HistGradientBoostingClassifier

    X, y = _data()
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="openmp"):
        clf = HistGradientBoostingClassifier(max_iter=3, max_leaf_nodes=31, early_stopping=False).fit(X, y)
    with pytest.raises(InputError, match="deeper"):
        from_hgb(clf)


@pytest.mark.parametrize("boost_type", ["REAL", "GENTLE", "LOGIT", "DISCRETE"])
def test_boost_compiled_equals_raw_sum(boost_type):
    import cv2

    X, y = _data()
    b = cv2.ml.Boost_create()
    b.setBoostType(getattr(cv2.ml, f"BOOST_{boost_type}"))
    b.setWeakCount(30)
    b.setMaxDepth(3)
    b.setUseSurrogates(False)
    b.setCVFolds(0)
    b.train(X, cv2.ml.ROW_SAMPLE, y)
    forest = from_boost(b)
    Xt, _ = _data(2000, seed=2)
    _, raw = b.predict(Xt, None, cv2.ml.STAT_MODEL_RAW_OUTPUT | cv2.ml.DTREES_PREDICT_SUM)
    np.testing.assert_allclose(forest.raw(np.ascontiguousarray(Xt.T)), raw.ravel(), atol=1e-4)
    _, labels = b.predict(Xt)
    assert np.mean((forest.proba(np.ascontiguousarray(Xt.T)) > 0.5) == (labels.ravel() > 0.5)) > 0.999


def test_hand_built_tree_and_padding():
    # depth-1 tree: x0 > 0.5 → 2 else −1; plus a depth-2 tree on x1
    t1 = ("split", 0, np.float32(0.5), ("leaf", -1.0), ("leaf", 2.0))
    t2 = ("split", 1, np.float32(0.0), ("split", 0, np.float32(-1.0), ("leaf", 0.1), ("leaf", 0.2)), ("leaf", 0.3))
    f = _compile([t1, t2], bias=0.5, scale=1.0)
    X = np.array([[0.5, 0.6, -2.0, 3.0], [0.0, 0.0, 1.0, -1.0]], np.float32)
    expect = 0.5 + np.where(X[0] > 0.5, 2.0, -1.0) + np.where(X[1] > 0, 0.3, np.where(X[0] > -1, 0.2, 0.1))
    np.testing.assert_allclose(f.raw(X), expect, rtol=1e-6)
    np.testing.assert_allclose(f.raw(X, 1, bias=False) + f.raw(X, start=1, bias=False) + 0.5, expect, rtol=1e-6)
    g = Forest.from_arrays(f.to_arrays("x_"), "x_")
    np.testing.assert_array_equal(g.raw(X), f.raw(X))
    p = f.proba(X)
    assert np.all((p > 0) & (p < 1))


def test_forest_validation():
    with pytest.raises(InputError, match="forest arrays"):
        Forest(np.zeros((2, 6)), np.zeros((2, 7)), np.zeros((2, 8)))
    f = Forest(np.zeros((1, 7)), np.zeros((1, 7)), np.zeros((1, 8)))
    with pytest.raises(InputError, match="float32"):
        f.raw(np.zeros((3, 4)))
    with pytest.raises(InputError, match="lacks"):
        Forest.from_arrays({})
