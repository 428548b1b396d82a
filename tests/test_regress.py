"""liplab.regress: RBF network and affine baseline against scikit-learn oracles, cheap sweeps
against explicit refits, bad input."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from sklearn.linear_model import Ridge

import liplab.regress as R
from liplab.errors import InputError
from liplab.regress import (AffineRegressor, RBFNetwork, best_params, cross_validate_groups, prototype_indices,
                            sweep_affine, sweep_rbf)


def make_data(n=150, M=7, D=11, seed=0, offset=0.0, dtype=np.float64):
    """Features on very different scales, targets a smooth nonlinear function of them."""
    rng = np.random.default_rng(seed)
    X = rng.standard_normal((n, M)) * np.geomspace(0.01, 100, M) + rng.standard_normal(M) * 10
    Xs = (X - X.mean(0)) / X.std(0)
    A = rng.standard_normal((M, D))
    Y = np.sin(Xs @ A / np.sqrt(M)) + 0.05 * rng.standard_normal((n, D)) + offset
    return X, Y.astype(dtype)


def standardize(X_ref, X):
    return (X - X_ref.mean(0)) / X_ref.std(0)


def mse64(model, X, Y):
    """Validation MSE with float64 predictions (predict() returns float32)."""
    if isinstance(model, RBFNetwork):
        pred = model.design(X) @ model.weights_.astype(np.float64) + model.bias_
    else:
        pred = X @ model.coef_.T.astype(np.float64) + model.intercept_
    return float(np.mean((pred - Y) ** 2))


# --------------------------------------------------------------------------- oracles

@pytest.mark.parametrize("sigma,lam,stride,std", [(1.0, 0.1, 10, True), (0.3, 2.0, 3, True),
                                                  (2.5, 1e-3, 7, True), (40.0, 0.5, 5, False)])
def test_rbf_weights_equal_sklearn_ridge_on_gaussian_design(sigma, lam, stride, std):
    X, Y = make_data()
    net = RBFNetwork(sigma=sigma, lam=lam, prototype_stride=stride, standardize=std).fit(X, Y)
    # the design the oracle sees is built independently of liplab
    Xs = standardize(X, X) if std else X
    P = Xs[::stride]
    sq = ((Xs[:, None, :] - P[None, :, :]) ** 2).sum(-1)
    Phi = np.exp(-sq / (X.shape[1] * sigma ** 2))
    np.testing.assert_allclose(net.design(X), Phi, rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(net.prototypes_, P, rtol=1e-12, atol=1e-12)
    ridge = Ridge(alpha=lam, fit_intercept=True, solver="cholesky").fit(Phi, Y)
    scale = np.abs(ridge.coef_).max()
    np.testing.assert_allclose(net.weights_, ridge.coef_.T, rtol=1e-6, atol=1e-8 * scale)
    np.testing.assert_allclose(net.bias_, ridge.intercept_, rtol=1e-6, atol=1e-8 * scale)
    np.testing.assert_allclose(net.predict(X), ridge.predict(Phi), rtol=1e-5, atol=1e-5)
    assert net.predict(X).dtype == np.float32
    assert net.weights_.shape == (P.shape[0], Y.shape[1]) and net.n_features_in_ == X.shape[1]


@pytest.mark.parametrize("lam", [2.0, 0.01, 50.0])
def test_affine_equals_sklearn_ridge_on_standardized_features(lam):
    X, Y = make_data(seed=1)
    reg = AffineRegressor(lam=lam).fit(X, Y)
    Xs = standardize(X, X)
    ridge = Ridge(alpha=lam, fit_intercept=True).fit(Xs, Y)
    np.testing.assert_allclose(reg.coef_, ridge.coef_ / X.std(0), rtol=1e-8)
    np.testing.assert_allclose(reg.predict(X), ridge.predict(Xs), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(X @ reg.coef_.T + reg.intercept_, ridge.predict(Xs), rtol=1e-9, atol=1e-9)
    assert reg.coef_.shape == (Y.shape[1], X.shape[1])


def test_affine_unstandardized_equals_ridge_on_raw_features():
    X, Y = make_data(seed=2)
    reg = AffineRegressor(lam=3.0, standardize=False).fit(X, Y)
    ridge = Ridge(alpha=3.0).fit(X, Y)
    np.testing.assert_allclose(reg.coef_, ridge.coef_, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(reg.intercept_, ridge.intercept_, rtol=1e-8, atol=1e-10)


def test_outputs_share_one_system_column_fits_agree():
    # Fitting all D outputs at once equals fitting each output alone.
    X, Y = make_data(D=5, seed=3)
    net = RBFNetwork(sigma=0.8, lam=0.2, prototype_stride=4).fit(X, Y)
    for d in range(Y.shape[1]):
        one = RBFNetwork(sigma=0.8, lam=0.2, prototype_stride=4).fit(X, Y[:, d:d + 1])
        np.testing.assert_allclose(one.weights_[:, 0], net.weights_[:, d], rtol=1e-9, atol=1e-12)


def test_blocked_pass_over_outputs_matches_single_block(monkeypatch):
    X, Y = make_data(D=37, seed=4)
    whole = RBFNetwork(sigma=1.0, lam=0.1, prototype_stride=5).fit(X, Y)
    X_va, Y_va = make_data(n=40, D=37, seed=5)
    df_whole = sweep_rbf(X, Y, X_va, Y_va, [0.5, 1.0], [0.1, 1.0], 5)
    monkeypatch.setattr(R, "_BLOCK_ELEMENTS", 3 * X.shape[0])  # 3 columns per block, ragged last block
    blocked = RBFNetwork(sigma=1.0, lam=0.1, prototype_stride=5).fit(X, Y)
    np.testing.assert_allclose(blocked.weights_, whole.weights_, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(blocked.bias_, whole.bias_, rtol=1e-12, atol=1e-12)
    df_blocked = sweep_rbf(X, Y, X_va, Y_va, [0.5, 1.0], [0.1, 1.0], 5)
    np.testing.assert_allclose(df_blocked.val_error, df_whole.val_error, rtol=1e-10)


def test_float32_targets_with_offset_stay_accurate():
    # Deformation-gradient-like targets: a large constant plus small variations, stored as float32.
    X, Y64 = make_data(n=300, D=20, seed=6)
    Y64 = 1.0 + 0.02 * Y64
    Y32 = Y64.astype(np.float32)
    n64 = RBFNetwork(sigma=1.0, lam=0.1, prototype_stride=10).fit(X, Y32.astype(np.float64))
    n32 = RBFNetwork(sigma=1.0, lam=0.1, prototype_stride=10).fit(X, Y32)
    assert n32.weights_.dtype == np.float32 and n64.weights_.dtype == np.float64
    p64 = n64.design(X) @ n64.weights_ + n64.bias_
    p32 = n32.predict(X).astype(np.float64)
    resid = np.sqrt(np.mean((p64 - Y64) ** 2))
    assert np.max(np.abs(p32 - p64)) < 1e-3 * resid
    X_va, Y_va = make_data(n=60, D=20, seed=7)
    Y_va = (1.0 + 0.02 * Y_va).astype(np.float32)
    df = sweep_rbf(X, Y32, X_va, Y_va, [1.0], [0.1], 10)
    np.testing.assert_allclose(df.val_error.iloc[0], mse64(n64, X_va, Y_va.astype(np.float64)), rtol=1e-4)


# --------------------------------------------------------------------------- sweeps equal explicit refits

def test_sweep_rbf_equals_explicit_refits():
    X, Y = make_data(n=200, seed=8)
    X_va, Y_va = make_data(n=60, seed=9)
    sigmas, lambdas = [0.3, 1.0, 3.0], [1e-3, 0.1, 10.0, 300.0]
    df = sweep_rbf(X, Y, X_va, Y_va, sigmas, lambdas, prototype_stride=10)
    assert list(df.columns) == ["sigma", "lam", "val_error"] and len(df) == 12
    assert list(df.sigma) == [s for s in sigmas for _ in lambdas]
    for _, row in df.iloc[[0, 5, 6, 11]].iterrows():
        net = RBFNetwork(sigma=row.sigma, lam=row.lam, prototype_stride=10).fit(X, Y)
        assert row.val_error == pytest.approx(mse64(net, X_va, Y_va), rel=1e-7)
    best = best_params(df)
    assert df.val_error.min() == pytest.approx(
        df[(df.sigma == best["sigma"]) & (df.lam == best["lam"])].val_error.iloc[0])


def test_sweep_rbf_with_groups_uses_per_clip_prototypes():
    X, Y = make_data(n=120, seed=10)
    groups = np.repeat([3, 1, 2], [45, 40, 35])
    X_va, Y_va = make_data(n=30, seed=11)
    df = sweep_rbf(X, Y, X_va, Y_va, [1.0], [0.5], 10, groups_tr=groups)
    net = RBFNetwork(sigma=1.0, lam=0.5).fit(X, Y, groups=groups)
    assert net.prototypes_.shape[0] == 5 + 4 + 4
    assert df.val_error.iloc[0] == pytest.approx(mse64(net, X_va, Y_va), rel=1e-7)


def test_sweep_affine_equals_explicit_refits():
    X, Y = make_data(n=100, seed=12)
    X_va, Y_va = make_data(n=50, seed=13)
    df = sweep_affine(X, Y, X_va, Y_va, [0.01, 2.0, 100.0])
    assert list(df.columns) == ["lam", "val_error"]
    for _, row in df.iterrows():
        reg = AffineRegressor(lam=row.lam).fit(X, Y)
        assert row.val_error == pytest.approx(mse64(reg, X_va, Y_va), rel=1e-8)


def _manual_cv(X, Y, groups, folds, make):
    sse, count = 0.0, 0
    for held in folds:
        va = np.isin(groups, held)
        model = make().fit(X[~va], Y[~va], groups=groups[~va])
        sse += mse64(model, X[va], Y[va]) * va.sum() * Y.shape[1]
        count += va.sum() * Y.shape[1]
    return sse / count


def test_cross_validate_groups_equals_manual_leave_clips_out():
    X, Y = make_data(n=180, seed=14)
    groups = np.repeat(["c", "a", "d", "b"], [50, 40, 50, 40])
    df = cross_validate_groups(X, Y, groups, [0.5, 2.0], [0.01, 1.0], prototype_stride=6)
    assert len(df) == 4 and (df.n_folds == 4).all()
    for _, row in df.iterrows():
        want = _manual_cv(X, Y, groups, [["c"], ["a"], ["d"], ["b"]],
                          lambda: RBFNetwork(sigma=row.sigma, lam=row.lam, prototype_stride=6))
        assert row.val_error == pytest.approx(want, rel=1e-7)
    # two folds: clips dealt round-robin in order of first appearance
    df2 = cross_validate_groups(X, Y, groups, lambdas=[0.5], model="affine", n_folds=2)
    assert "sigma" not in df2.columns
    want = _manual_cv(X, Y, groups, [["c", "d"], ["a", "b"]], lambda: AffineRegressor(lam=0.5))
    assert df2.val_error.iloc[0] == pytest.approx(want, rel=1e-8)


def test_rbf_beats_affine_on_a_nonlinear_problem():
    rng = np.random.default_rng(15)
    t = rng.uniform(-3, 3, (240, 2))
    Y = np.c_[np.sin(2 * t[:, 0]) * np.cos(t[:, 1]), np.tanh(3 * t[:, 1]), t[:, 0] ** 2]
    groups = np.repeat(np.arange(6), 40)
    rbf = cross_validate_groups(t, Y, groups, [0.25, 0.5, 1.0], [1e-3, 1e-1, 10.0], prototype_stride=3)
    aff = cross_validate_groups(t, Y, groups, lambdas=[1e-3, 1e-1, 10.0], model="affine")
    assert rbf.val_error.min() < 0.2 * aff.val_error.min()


@settings(max_examples=25, deadline=None)
@given(n=st.integers(12, 60), m=st.integers(1, 15), M=st.integers(1, 6), D=st.integers(1, 4),
       stride=st.integers(1, 8), log_sigma=st.floats(-1, 1), log_lam=st.floats(-2, 2), seed=st.integers(0, 10_000))
def test_property_sweep_equals_refit(n, m, M, D, stride, log_sigma, log_lam, seed):
    rng = np.random.default_rng(seed)
    X, Y = rng.standard_normal((n, M)), rng.standard_normal((n, D))
    X_va, Y_va = rng.standard_normal((m, M)), rng.standard_normal((m, D))
    sigma, lam = 10.0 ** log_sigma, 10.0 ** log_lam
    df = sweep_rbf(X, Y, X_va, Y_va, [sigma], [lam], stride)
    net = RBFNetwork(sigma=sigma, lam=lam, prototype_stride=stride).fit(X, Y)
    assert df.val_error.iloc[0] == pytest.approx(mse64(net, X_va, Y_va), rel=1e-6, abs=1e-10)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), shift=st.floats(-1e3, 1e3), log_scale=st.floats(-3, 3))
def test_property_standardized_models_ignore_feature_units(seed, shift, log_scale):
    # Changing the units/origin of the features (cm vs mm, another reference) changes nothing.
    rng = np.random.default_rng(seed)
    X, Y = rng.standard_normal((40, 3)), rng.standard_normal((40, 2))
    a = np.array([10.0 ** log_scale, 1.0, 2.0])
    for est in (RBFNetwork(sigma=0.7, lam=0.1, prototype_stride=4), AffineRegressor(lam=1.0)):
        p0 = est.fit(X, Y).predict(X)
        p1 = est.fit(X * a + shift, Y).predict(X * a + shift)
        np.testing.assert_allclose(p1, p0, rtol=1e-3, atol=1e-4)


# --------------------------------------------------------------------------- details

def test_prototype_indices():
    assert list(prototype_indices(25, 10)) == [0, 10, 20]
    g = np.array([0] * 12 + [5] * 3 + [0] * 2)  # a clip split in two runs is still one clip
    assert list(prototype_indices(17, 5, g)) == [0, 5, 10, 12]
    assert list(prototype_indices(17, 2, g)) == [0, 2, 4, 6, 8, 10, 12, 14, 15]
    with pytest.raises(InputError):
        prototype_indices(10, 0)


def test_prototype_distance_is_zero_on_prototypes_and_scaled_like_sigma():
    X, Y = make_data(n=50, M=4, seed=16)
    net = RBFNetwork(prototype_stride=10).fit(X, Y)
    d = net.prototype_distance(X)
    assert d.shape == (50,) and np.allclose(d[::10], 0, atol=1e-6) and (d >= 0).all()
    far = X.mean(0) + 5 * X.std(0)  # 5 standard deviations away in every feature
    assert net.prototype_distance(far[None])[0] > 3.5


def test_arrays_round_trip_exact_with_prefix():
    X, Y = make_data(seed=17, dtype=np.float32)
    for est in (RBFNetwork(sigma=0.9, lam=0.3, prototype_stride=6), AffineRegressor(lam=1.5)):
        est.fit(X, Y)
        arrays = est.to_arrays(prefix="regressor/")
        assert all(k.startswith("regressor/") and v.dtype != object for k, v in arrays.items())
        back = type(est).from_arrays(arrays, prefix="regressor/")
        assert back.get_params() == est.get_params()
        np.testing.assert_array_equal(back.predict(X), est.predict(X))


def test_from_arrays_rejects_wrong_kind_and_shapes():
    X, Y = make_data(seed=18)
    arrays = RBFNetwork().fit(X, Y).to_arrays()
    with pytest.raises(InputError, match="'rbf' regressor, expected 'affine'"):
        AffineRegressor.from_arrays(arrays)
    bad = dict(arrays, weights=arrays["weights"][:, :-1])
    with pytest.raises(InputError, match="weights"):
        RBFNetwork.from_arrays(bad)
    missing = {k: v for k, v in arrays.items() if k != "bias"}
    with pytest.raises(InputError, match="lack 'bias'"):
        RBFNetwork.from_arrays(missing)


# --------------------------------------------------------------------------- bad input

def _one_line(err):
    assert "\n" not in str(err.value)
    return str(err.value)


@pytest.mark.parametrize("est", [RBFNetwork(), AffineRegressor()])
def test_nan_features_and_targets_are_input_errors(est):
    X, Y = make_data(seed=19)
    Xn = X.copy()
    Xn[17, 2] = np.nan
    with pytest.raises(InputError) as err:
        est.fit(Xn, Y)
    assert "row 17" in _one_line(err) and "untracked" in str(err.value)
    Yn = Y.copy()
    Yn[33, 4] = np.inf
    with pytest.raises(InputError) as err:
        est.fit(X, Yn)
    assert "row 33" in _one_line(err)
    est.fit(X, Y)
    with pytest.raises(InputError, match="non-finite"):
        est.predict(Xn)


def test_sweeps_reject_nan():
    X, Y = make_data(n=60, seed=20)
    Yn = Y.copy()
    Yn[5, 0] = np.nan
    with pytest.raises(InputError, match="Y_val .*row 5"):
        sweep_rbf(X, Y, X[:20], Yn[:20], [1.0], [1.0])
    Xn = X.copy()
    Xn[3, 1] = np.nan
    with pytest.raises(InputError, match="X_tr .*row 3"):
        sweep_affine(Xn, Y, X, Y, [1.0])
    with pytest.raises(InputError, match="row 5"):
        cross_validate_groups(X, Yn, np.repeat([0, 1, 2], 20), [1.0], [1.0])


@pytest.mark.parametrize("est", [RBFNetwork(), AffineRegressor()])
def test_empty_and_inconsistent_inputs(est):
    from sklearn.exceptions import NotFittedError

    with pytest.raises(InputError, match="no frames"):
        est.fit(np.zeros((0, 5)), np.zeros((0, 3)))
    X, Y = make_data(seed=21)
    with pytest.raises(InputError, match="150"):
        est.fit(X, Y[:-1])
    with pytest.raises(InputError, match="Expected 2D array, got 1D array instead. Reshape") as err:
        est.fit(X[:, 0], Y)
    assert "\n" not in str(err.value) and len(str(err.value)) < 300
    with pytest.raises(NotFittedError):
        type(est)().predict(X)
    est.fit(X, Y)
    with pytest.raises(InputError, match="X has 6 features, but .* is expecting 7 features"):
        est.predict(X[:, :6])
    with pytest.raises(InputError, match="lam must be a positive"):
        type(est)(lam=0.0).fit(X, Y)


def test_sweep_and_cv_argument_errors():
    X, Y = make_data(n=60, seed=22)
    with pytest.raises(InputError, match="sigma must be a positive"):
        sweep_rbf(X, Y, X, Y, [1.0, -1.0], [1.0])
    with pytest.raises(InputError, match="lam grid is empty"):
        sweep_rbf(X, Y, X, Y, [1.0], [])
    with pytest.raises(InputError, match="outputs"):
        sweep_rbf(X, Y, X, Y[:, :3], [1.0], [1.0])
    with pytest.raises(InputError, match="at least 2 clips"):
        cross_validate_groups(X, Y, np.zeros(60), [1.0], [1.0])
    with pytest.raises(InputError, match="n_folds"):
        cross_validate_groups(X, Y, np.repeat([0, 1], 30), [1.0], [1.0], n_folds=3)
    with pytest.raises(InputError, match="model must be"):
        cross_validate_groups(X, Y, np.repeat([0, 1], 30), model="svm")


def test_constant_feature_and_single_frame_do_not_blow_up():
    X, Y = make_data(n=30, seed=23)
    X[:, 2] = 4.0  # a feature that never changes (e.g. a contour distance never reached)
    net = RBFNetwork(lam=0.1, prototype_stride=3).fit(X, Y)
    assert net.scale_[2] == 1.0 and np.isfinite(net.predict(X)).all()
    one = RBFNetwork().fit(X[:1], Y[:1])
    np.testing.assert_allclose(one.predict(X[:3]), np.repeat(Y[:1], 3, 0), rtol=1e-6)


def test_prototype_stride_grid_caps_the_prototype_count():
    from liplab.regress import MAX_PROTOTYPES, prototype_strides

    assert prototype_strides(1120) == [10, 5, 2, 1]
    assert prototype_strides(3300) == [10, 5]                   # 1,650 prototypes at stride 2: too many
    assert all(-(-3300 // s) <= MAX_PROTOTYPES for s in prototype_strides(3300))
    assert prototype_strides(10 ** 6) == [10]                  # always at least the paper's spacing
    assert prototype_strides(50, 3) == [3] and prototype_strides(50, [4, 2]) == [4, 2]
    with pytest.raises(InputError, match="positive integer"):
        prototype_strides(50, 0)


@pytest.mark.parametrize("est", [RBFNetwork(prototype_stride=1), AffineRegressor()])
def test_scikit_learn_estimator_contract(est):
    """The regressors are scikit-learn estimators: every check of check_estimator passes (params
    stored unchanged in __init__, clone, input validation, n_features_in_, NotFittedError, ...)."""
    import warnings

    from sklearn.base import clone
    from sklearn.utils.estimator_checks import check_estimator

    # predictions are float32 by design (9T ≈ 90,000 outputs per frame): the one check that wants float64
    expected = {"check_regressor_multioutput": "float32 predictions (memory of the 9T-output layer)"}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        results = check_estimator(est, on_fail=None, expected_failed_checks=expected)
    failed = [r["check_name"] for r in results if r["status"] == "failed"]
    assert not failed, failed
    assert sum(r["status"] == "passed" for r in results) >= 45
    assert clone(est).get_params() == est.get_params()
