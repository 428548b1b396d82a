"""Regressors from lip features to the correction layer (paper §5.2, ARCHITECTURE §7).

Two estimators in the scikit-learn style (hyperparameters in ``__init__``,
``fit(X, Y)``, ``predict(X)``, fitted attributes end in ``_``):

* :class:`RBFNetwork` — one hidden layer of N Gaussian neurons with fixed
  prototypes (every ``prototype_stride``-th training frame), a shared scale σ,
  and a linear output layer with an unpenalized bias, fitted by ridge
  regression. All D outputs (D = 9T, up to ~90,000) share one N×N system, so
  it is factored once and the weights come out of a single GEMM.
* :class:`AffineRegressor` — the paper's baseline ``y = A f + b`` with a
  Tikhonov (ridge) penalty on A.

Shapes: ``X`` is (n, M) features (one row per frame, M ≈ 53), ``Y`` is (n, D)
targets. Units are whatever the features and the correction layer carry.

σ normalization (decided here; the paper's "σ = 0.1" refers to a
normalization it does not state). Features are standardized with the training
mean and standard deviation, and the squared distance is divided by the
number of features M::

    φ_n(f) = exp(−||p_n − f||² / (M σ²))

so σ is the RMS per-feature distance, in training standard deviations, at
which a neuron's activation falls to 1/e — independent of how many features
the chosen feature set has (``pca``, ``distances`` or ``combined``). Two
unrelated frames are ≈ √2 apart on this scale, which is why useful σ lie
around 0.25–4 (:data:`DEFAULT_SIGMAS`), not at the paper's 0.1.

Ridge semantics are scikit-learn ``Ridge(alpha=λ, fit_intercept=True)``:
``min Σ_f ||r(f) − y_f||² + λ Σ_n ||w_n||²`` (a *sum* over frames, so the
useful λ grows with the number of training frames); the bias is fitted by
centring the design and the targets and is not penalized.

Hyperparameter selection (:func:`sweep_rbf`, :func:`sweep_affine`,
:func:`cross_validate_groups`) is cheap: the targets enter only through their
Gram matrix K = Ỹ Ỹᵀ (frames × frames, computed once, blockwise over D with
float64 accumulation), and for each σ the centred N×N design Gram matrix is
eigendecomposed once; the validation error for every λ is then a closed-form
expression in N×N quantities (no refit, no n_val × D prediction per λ).
"""

from __future__ import annotations

import re
from typing import Iterable, Sequence

import numpy as np
from sklearn.base import BaseEstimator, RegressorMixin
from sklearn.utils.validation import check_is_fitted, validate_data

from liplab.errors import InputError, SolveError

__all__ = [
    "RBFNetwork", "AffineRegressor", "sweep_rbf", "sweep_affine", "cross_validate_groups",
    "best_params", "prototype_indices", "prototype_strides", "DEFAULT_SIGMAS", "DEFAULT_LAMBDAS",
]

#: σ grid for sweeps (RMS per-feature distance in standard deviations, see module docstring).
DEFAULT_SIGMAS = (0.25, 0.5, 1.0, 2.0, 4.0)
#: λ grid for sweeps (ridge penalty; the data term is a sum over frames).
DEFAULT_LAMBDAS = tuple(10.0 ** np.arange(-4, 4))

# Columns of Y processed per block (as a number of elements): bounds the temporaries to
# ~64 MB of float32 while keeping each GEMM large enough to run at full BLAS speed.
_BLOCK_ELEMENTS = 1 << 24


# --------------------------------------------------------------------------- input checks

def _as_features(X, what: str = "X", n_features: int | None = None) -> np.ndarray:
    """(n, M) float64 copy-free view of ``X``; InputError on bad shape or non-finite values."""
    try:
        X = np.asarray(X, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise InputError(f"{what} is not a numeric array ({err})") from None
    if X.ndim != 2:
        raise InputError(f"{what} must be 2-D (frames × features), got shape {X.shape}")
    if X.shape[0] == 0:
        raise InputError(f"{what} has no frames (empty training set?)")
    if X.shape[1] == 0:
        raise InputError(f"{what} has no features")
    if n_features is not None and X.shape[1] != n_features:
        raise InputError(f"{what} has {X.shape[1]} features per frame but the model was fitted on {n_features}")
    bad = ~np.isfinite(X).all(axis=1)
    if bad.any():
        rows = np.flatnonzero(bad)
        raise InputError(f"{what} has non-finite values in {rows.size} frame(s) (first: row {rows[0]}); "
                         f"skip untracked frames before fitting or predicting")
    return X


def _as_targets(Y, n: int, what: str = "Y") -> np.ndarray:
    """(n, D) targets as float64 if given as float64, else float32 (no copy when already so)."""
    Y = np.asarray(Y)
    if Y.dtype != np.float64:
        try:
            Y = np.asarray(Y, dtype=np.float32)
        except (TypeError, ValueError) as err:
            raise InputError(f"{what} is not a numeric array ({err})") from None
    if Y.ndim != 2:
        raise InputError(f"{what} must be 2-D (frames × outputs), got shape {Y.shape}")
    if Y.shape[0] != n:
        raise InputError(f"{what} has {Y.shape[0]} frames but X has {n}")
    if Y.shape[1] == 0:
        raise InputError(f"{what} has no outputs")
    return Y


def _raise_nonfinite(Y: np.ndarray, what: str) -> None:
    """Error path only: name the first frame of ``Y`` with a NaN/inf (a full scan, done once)."""
    step = _block_cols(Y.shape[1], Y.shape[0])
    for i0 in range(0, Y.shape[0], step):
        bad = ~np.isfinite(Y[i0:i0 + step]).all(axis=1)
        if bad.any():
            rows = np.flatnonzero(bad) + i0
            raise InputError(f"{what} has non-finite values in frame(s) starting at row {rows[0]}; "
                             f"skip untracked frames before fitting")


def _positive(value, name: str) -> float:
    value = float(value)
    if not np.isfinite(value) or value <= 0:
        raise InputError(f"{name} must be a positive number, got {value}")
    return value


def _block_cols(n_rows: int, D: int) -> int:
    return int(max(1, min(D, _BLOCK_ELEMENTS // max(n_rows, 1))))


# --------------------------------------------------------------------------- shared building blocks

def _standardization(X: np.ndarray, standardize: bool) -> tuple[np.ndarray, np.ndarray]:
    """Per-feature (mean, scale) of the training features; constant features get scale 1."""
    M = X.shape[1]
    if not standardize:
        return np.zeros(M), np.ones(M)
    mean = X.mean(axis=0)
    scale = X.std(axis=0)
    tiny = 10 * np.finfo(np.float64).eps * np.maximum(1.0, np.abs(mean))
    scale = np.where(scale > tiny, scale, 1.0)
    return mean, scale


def prototype_indices(n: int, stride: int, groups=None) -> np.ndarray:
    """Rows used as RBF prototypes: every ``stride``-th row, in the given order.

    With ``groups`` (one clip id per row), every ``stride``-th row *of each clip*,
    starting at the clip's first row, so every training clip is sampled
    uniformly in time (paper: "temporally uniform sampling of the training
    sequences"). Returns sorted row indices.
    """
    stride = int(stride)
    if stride < 1:
        raise InputError(f"prototype_stride must be a positive integer, got {stride}")
    if groups is None:
        return np.arange(0, n, stride)
    groups = np.asarray(groups)
    if groups.shape != (n,):
        raise InputError(f"groups must have one clip id per frame ({n}), got shape {groups.shape}")
    _, inverse = np.unique(groups, return_inverse=True)
    # rank of each row within its group, in row order (vectorized: stable sort by group)
    order = np.argsort(inverse, kind="stable")
    sorted_g = inverse[order]
    starts = np.r_[0, np.flatnonzero(np.diff(sorted_g)) + 1]
    rank_sorted = np.arange(n) - np.repeat(starts, np.diff(np.r_[starts, n]))
    rank = np.empty(n, dtype=np.int64)
    rank[order] = rank_sorted
    return np.flatnonzero(rank % stride == 0)


def _gaussian_design(Xs: np.ndarray, prototypes: np.ndarray, sigma: float) -> np.ndarray:
    """φ[i, n] = exp(−||p_n − x_i||² / (M σ²)) for standardized rows Xs (n, M), prototypes (N, M)."""
    M = Xs.shape[1]
    sq = (np.einsum("ij,ij->i", Xs, Xs)[:, None] + np.einsum("ij,ij->i", prototypes, prototypes)[None, :]
          - 2.0 * (Xs @ prototypes.T))
    np.maximum(sq, 0.0, out=sq)  # cancellation can leave tiny negatives
    sq *= -1.0 / (M * sigma * sigma)
    return np.exp(sq, out=sq)


def _ridge_operator(Phi_c: np.ndarray, lam: float) -> np.ndarray:
    """H = (Φcᵀ Φc + λ I)⁻¹ Φcᵀ (N, n), float64: the weights are then W = H Y.

    Because the columns of the centred design Φc sum to zero, H annihilates
    constant columns, so H Y = H (Y − ȳ) — but the targets are still centred
    block by block before the GEMM to keep float32 accumulation accurate.
    """
    import scipy.linalg

    G = Phi_c.T @ Phi_c
    G[np.diag_indices_from(G)] += lam
    try:
        c = scipy.linalg.cho_factor(G, lower=False, check_finite=False)
        return scipy.linalg.cho_solve(c, Phi_c.T, check_finite=False)
    except np.linalg.LinAlgError:
        # Numerically indefinite at tiny λ (near-duplicate prototypes): eigen-solve instead.
        evals, evecs = np.linalg.eigh(G - lam * np.eye(G.shape[0]))
        evals = np.maximum(evals, 0.0) + lam
        if not np.all(evals > 0):
            raise SolveError(f"ridge system is singular at λ = {lam}") from None
        return evecs @ ((evecs.T @ Phi_c.T) / evals[:, None])


def _ridge_fit(design: np.ndarray, Y: np.ndarray, lam: float) -> tuple[np.ndarray, np.ndarray]:
    """Ridge with unpenalized intercept on a float64 design (n, K) and targets Y (n, D).

    Returns (W (K, D) in Y's compute dtype, b (D,) float64) with Y ≈ design @ W + b.
    One K×K factorization; one pass over Y in column blocks (centre, GEMM).
    """
    n, D = Y.shape
    dtype = np.float64 if Y.dtype == np.float64 else np.float32
    dmean = design.mean(axis=0)
    H = _ridge_operator(design - dmean, lam)
    Hd = H.astype(dtype)
    W = np.empty((design.shape[1], D), dtype=dtype)
    b = np.empty(D, dtype=np.float64)
    step = _block_cols(n, D)
    with np.errstate(invalid="ignore", over="ignore"):  # non-finite Y is reported below
        for j0 in range(0, D, step):
            sl = slice(j0, min(D, j0 + step))
            blk = np.array(Y[:, sl], dtype=dtype)  # contiguous copy of one column block
            ymean = blk.mean(axis=0, dtype=np.float64)
            blk -= ymean.astype(dtype)
            Wb = Hd @ blk
            W[:, sl] = Wb
            b[sl] = ymean - dmean @ Wb.astype(np.float64)
    # NaN/inf anywhere in Y reaches ȳ and hence b: one cheap check instead of a pass over Y.
    if not np.isfinite(b).all():
        _raise_nonfinite(Y, "Y")
        raise InputError("Y values are too large: the fitted bias overflows")
    return W, b


# --------------------------------------------------------------------------- estimators

def _validated(est, X, Y=None, *, reset: bool):
    """scikit-learn's input validation (2-D finite numeric X, consistent ``n_features_in_``; Y numeric,
    its dtype kept so float32 targets are not copied), with its value errors as one-line InputErrors
    that name the first bad frame (a wrong *type*, e.g. an object that is no number, stays a TypeError)."""
    try:
        if Y is None:
            return validate_data(est, X, reset=reset, dtype=np.float64)
        return validate_data(est, X, Y, reset=reset, multi_output=True, y_numeric=True, dtype=np.float64)
    except InputError:
        raise
    except ValueError as err:
        # one line: no array dump (scikit-learn quotes the offending array in some messages)
        msg = re.sub(r":? ?array=\[.*?\]\.?", ".", " ".join(str(err).split()))
        if "NaN" in msg or "infinity" in msg:
            for name, arr in (("X", X), ("Y", Y)):
                if arr is None:
                    continue
                a = np.asarray(arr, dtype=np.float64)
                bad = ~np.isfinite(a.reshape(len(a), -1)).all(axis=1)
                if bad.any():
                    msg += (f" {name} has non-finite values in {int(bad.sum())} frame(s) (first: row "
                            f"{int(np.flatnonzero(bad)[0])}); skip untracked frames before fitting or predicting")
                    break
        elif "0 sample(s)" in msg:
            msg += " (no frames: empty training set?)"
        raise InputError(msg) from None


class RBFNetwork(RegressorMixin, BaseEstimator):
    """Gaussian RBF network with ridge-fitted linear output layer (paper Eq. 3–4).

    ``r(f) = Σ_n w_n φ_n(f) + b`` with ``φ_n(f) = exp(−||p_n − s(f)||² / (M σ²))``,
    where ``s(f) = (f − mean_) / scale_`` standardizes the M features (see the
    module docstring for why the distance is divided by M), the prototypes p_n
    are the standardized training rows chosen by :func:`prototype_indices`, the
    weights minimize ``Σ ||r(f) − y||² + λ Σ ||w_n||²`` and b is not penalized.

    A scikit-learn estimator (``get_params``/``set_params``/``clone`` from
    :class:`~sklearn.base.BaseEstimator`; ``score`` is R²). ``Y`` may be 1-D
    (one output) or (n, D).

    Fitted attributes: ``mean_``, ``scale_`` (M,), ``prototypes_`` (N, M)
    standardized, ``weights_`` (N, D) (float32 unless Y was float64),
    ``bias_`` (D,), ``n_features_in_`` (M), ``n_outputs_`` (D).
    """

    kind = "rbf"

    def __init__(self, sigma: float = 1.0, lam: float = 0.1, prototype_stride: int = 10, standardize: bool = True):
        self.sigma = sigma
        self.lam = lam
        self.prototype_stride = prototype_stride
        self.standardize = standardize

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.target_tags.multi_output = True      # all 9T outputs share one system
        return tags

    # -- fitting
    def fit(self, X, Y, groups=None) -> "RBFNetwork":
        """Fit on features X (n, M) and targets Y (n, D); ``groups`` (n,) clip ids select
        prototypes per clip (see :func:`prototype_indices`). Returns self."""
        sigma = _positive(self.sigma, "sigma")
        lam = _positive(self.lam, "lam")
        if Y is None:
            raise InputError(f"{type(self).__name__} requires y to be passed, but the target y is None")
        X, Y = _validated(self, X, Y, reset=True)
        self._y_1d = Y.ndim == 1
        Y = _as_targets(Y.reshape(-1, 1) if self._y_1d else Y, X.shape[0])
        self.mean_, self.scale_ = _standardization(X, bool(self.standardize))
        Xs = (X - self.mean_) / self.scale_
        self.prototypes_ = Xs[prototype_indices(X.shape[0], self.prototype_stride, groups)].copy()
        self.n_features_in_ = X.shape[1]
        self.n_outputs_ = Y.shape[1]
        self.weights_, self.bias_ = _ridge_fit(_gaussian_design(Xs, self.prototypes_, sigma), Y, lam)
        return self

    def _check_fitted(self) -> None:
        check_is_fitted(self, "weights_")

    # -- inference
    def design(self, X) -> np.ndarray:
        """Gaussian activations (n, N) float64 of features X (n, M)."""
        self._check_fitted()
        X = _validated(self, X, reset=False)
        return _gaussian_design((X - self.mean_) / self.scale_, self.prototypes_, float(self.sigma))

    def predict(self, X) -> np.ndarray:
        """Predicted targets (n, D) float32 for features X (n, M)."""
        Phi = self.design(X)
        out = Phi.astype(self.weights_.dtype) @ self.weights_
        out += self.bias_.astype(out.dtype)
        out = out.astype(np.float32, copy=False)
        return out[:, 0] if getattr(self, "_y_1d", False) else out

    def prototype_distance(self, X) -> np.ndarray:
        """Per-frame out-of-distribution score (n,): RMS per-feature distance (in training
        standard deviations, the same scale as σ) to the nearest prototype."""
        self._check_fitted()
        X = _validated(self, X, reset=False)
        Xs = (X - self.mean_) / self.scale_
        P = self.prototypes_
        sq = np.einsum("ij,ij->i", Xs, Xs)[:, None] + np.einsum("ij,ij->i", P, P)[None, :] - 2.0 * (Xs @ P.T)
        return np.sqrt(np.maximum(sq.min(axis=1), 0.0) / Xs.shape[1])

    # -- serialization (plain arrays; see liplab.modelio for the file)
    def to_arrays(self, prefix: str = "") -> dict[str, np.ndarray]:
        """All fitted state and hyperparameters as named numpy arrays (no objects)."""
        self._check_fitted()
        p = prefix
        return {f"{p}kind": np.array(self.kind), f"{p}sigma": np.array(float(self.sigma)),
                f"{p}lam": np.array(float(self.lam)), f"{p}prototype_stride": np.array(int(self.prototype_stride)),
                f"{p}standardize": np.array(bool(self.standardize)), f"{p}mean": self.mean_,
                f"{p}scale": self.scale_, f"{p}prototypes": self.prototypes_, f"{p}weights": self.weights_,
                f"{p}bias": self.bias_}

    @classmethod
    def from_arrays(cls, arrays: dict, prefix: str = "") -> "RBFNetwork":
        """Rebuild a fitted network from :meth:`to_arrays` output; InputError if inconsistent."""
        a = _take(arrays, prefix, cls.kind, ("sigma", "lam", "prototype_stride", "standardize", "mean", "scale",
                                            "prototypes", "weights", "bias"))
        net = cls(sigma=float(a["sigma"]), lam=float(a["lam"]), prototype_stride=int(a["prototype_stride"]),
                  standardize=bool(a["standardize"]))
        M = a["mean"].shape[0] if a["mean"].ndim == 1 else -1
        N = a["prototypes"].shape[0] if a["prototypes"].ndim == 2 else -1
        D = a["bias"].shape[0] if a["bias"].ndim == 1 else -1
        expect = {"mean": (M,), "scale": (M,), "prototypes": (N, M), "weights": (N, D), "bias": (D,)}
        _check_shapes(a, expect, prefix)
        net.mean_, net.scale_ = a["mean"].astype(np.float64), a["scale"].astype(np.float64)
        net.prototypes_ = a["prototypes"].astype(np.float64)
        net.weights_, net.bias_ = _weight_dtype(a["weights"]), a["bias"].astype(np.float64)
        net.n_features_in_, net.n_outputs_ = M, D
        return net


class AffineRegressor(RegressorMixin, BaseEstimator):
    """Affine baseline ``y = A f + b`` with ridge (Tikhonov) penalty λ||A||² (paper: λ = 2.0).

    With ``standardize`` (default) the penalty applies to the coefficients of
    the standardized features, i.e. this equals ``Ridge(alpha=λ)`` fitted on
    ``(X − mean_) / scale_``; ``coef_`` (D, M) and ``intercept_`` (D,) are then
    expressed for the *raw* features: ``predict(X) = X @ coef_.T + intercept_``.
    A scikit-learn estimator, like :class:`RBFNetwork`.
    """

    kind = "affine"

    def __init__(self, lam: float = 2.0, standardize: bool = True):
        self.lam = lam
        self.standardize = standardize

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.target_tags.multi_output = True
        return tags

    def fit(self, X, Y, groups=None) -> "AffineRegressor":
        """Fit on features X (n, M) and targets Y (n, D); ``groups`` is accepted and ignored."""
        lam = _positive(self.lam, "lam")
        if Y is None:
            raise InputError(f"{type(self).__name__} requires y to be passed, but the target y is None")
        X, Y = _validated(self, X, Y, reset=True)
        self._y_1d = Y.ndim == 1
        Y = _as_targets(Y.reshape(-1, 1) if self._y_1d else Y, X.shape[0])
        self.mean_, self.scale_ = _standardization(X, bool(self.standardize))
        W, b = _ridge_fit((X - self.mean_) / self.scale_, Y, lam)  # W (M, D) on standardized features
        # back to raw features: x_s @ W + b = x @ (W / scale) + (b − (mean/scale) @ W)
        coef = W / self.scale_[:, None].astype(W.dtype)
        self.coef_ = np.ascontiguousarray(coef.T)
        self.intercept_ = b - (self.mean_ / self.scale_) @ W.astype(np.float64)
        self.n_features_in_ = X.shape[1]
        self.n_outputs_ = Y.shape[1]
        return self

    def _check_fitted(self) -> None:
        check_is_fitted(self, "coef_")

    def predict(self, X) -> np.ndarray:
        """Predicted targets (n, D) float32 for features X (n, M)."""
        self._check_fitted()
        X = _validated(self, X, reset=False)
        out = X.astype(self.coef_.dtype) @ self.coef_.T
        out += self.intercept_.astype(out.dtype)
        out = out.astype(np.float32, copy=False)
        return out[:, 0] if getattr(self, "_y_1d", False) else out

    def to_arrays(self, prefix: str = "") -> dict[str, np.ndarray]:
        self._check_fitted()
        p = prefix
        return {f"{p}kind": np.array(self.kind), f"{p}lam": np.array(float(self.lam)),
                f"{p}standardize": np.array(bool(self.standardize)), f"{p}mean": self.mean_,
                f"{p}scale": self.scale_, f"{p}coef": self.coef_, f"{p}intercept": self.intercept_}

    @classmethod
    def from_arrays(cls, arrays: dict, prefix: str = "") -> "AffineRegressor":
        a = _take(arrays, prefix, cls.kind, ("lam", "standardize", "mean", "scale", "coef", "intercept"))
        reg = cls(lam=float(a["lam"]), standardize=bool(a["standardize"]))
        M = a["mean"].shape[0] if a["mean"].ndim == 1 else -1
        D = a["intercept"].shape[0] if a["intercept"].ndim == 1 else -1
        _check_shapes(a, {"mean": (M,), "scale": (M,), "coef": (D, M), "intercept": (D,)}, prefix)
        reg.mean_, reg.scale_ = a["mean"].astype(np.float64), a["scale"].astype(np.float64)
        reg.coef_, reg.intercept_ = _weight_dtype(a["coef"]), a["intercept"].astype(np.float64)
        reg.n_features_in_, reg.n_outputs_ = M, D
        return reg


def _take(arrays: dict, prefix: str, kind: str, keys: Iterable[str]) -> dict[str, np.ndarray]:
    got = arrays.get(f"{prefix}kind")
    if got is None or str(np.asarray(got)[()]) != kind:
        shown = None if got is None else str(np.asarray(got)[()])
        raise InputError(f"model arrays under '{prefix}' hold a '{shown}' regressor, expected '{kind}'")
    out = {}
    for key in keys:
        if f"{prefix}{key}" not in arrays:
            raise InputError(f"model arrays lack '{prefix}{key}' for the {kind} regressor")
        value = np.asarray(arrays[f"{prefix}{key}"])
        if value.dtype.kind not in "biuf":
            raise InputError(f"model array '{prefix}{key}' is not numeric (dtype {value.dtype})")
        out[key] = value
    return out


def _weight_dtype(w: np.ndarray) -> np.ndarray:
    return w if w.dtype == np.float64 else w.astype(np.float32, copy=False)


def _check_shapes(a: dict, expect: dict, prefix: str) -> None:
    for key, shape in expect.items():
        if -1 in shape or a[key].shape != shape:
            raise InputError(f"model array '{prefix}{key}' has shape {a[key].shape}, expected {shape}")
        if a[key].dtype.kind == "f" and not np.isfinite(a[key]).all():
            raise InputError(f"model array '{prefix}{key}' contains non-finite values")


# --------------------------------------------------------------------------- cheap hyperparameter sweeps

def _target_gram(blocks: Sequence[np.ndarray], what: Sequence[str]) -> np.ndarray:
    """K = Ỹ Ỹᵀ (float64) over the rows of all target matrices stacked (without stacking them).

    Ỹ is centred with the mean of the first matrix (an arbitrary shift that the
    sweep's double centring removes again; it keeps float32 products accurate).
    One pass over the D columns in blocks: each block is a float32 (or float64)
    GEMM, accumulated into the float64 K.
    """
    sizes = [b.shape[0] for b in blocks]
    n = sum(sizes)
    D = blocks[0].shape[1]
    for b, w in zip(blocks, what):
        if b.shape[1] != D:
            raise InputError(f"{w} has {b.shape[1]} outputs but {what[0]} has {D}")
    dtype = np.float64 if all(b.dtype == np.float64 for b in blocks) else np.float32
    K = np.zeros((n, n), dtype=np.float64)
    step = _block_cols(n, D)
    offsets = np.r_[0, np.cumsum(sizes)]
    with np.errstate(invalid="ignore", over="ignore"):  # non-finite targets are reported below
        for j0 in range(0, D, step):
            sl = slice(j0, min(D, j0 + step))
            Z = np.empty((n, sl.stop - sl.start), dtype=dtype)
            for b, o0, o1 in zip(blocks, offsets[:-1], offsets[1:]):
                Z[o0:o1] = b[:, sl]
            Z -= Z[:sizes[0]].mean(axis=0, dtype=np.float64).astype(dtype)
            K += Z @ Z.T  # numpy dispatches A @ A.T to BLAS syrk
    # NaN/inf in any target row spreads into K (via the block mean): check K, not every block.
    if not np.isfinite(K).all():
        for b, w in zip(blocks, what):
            _raise_nonfinite(b, w)
        raise InputError("targets are too large: their Gram matrix overflows")
    return K


def _centred_gram_blocks(K: np.ndarray, tr: np.ndarray, va: np.ndarray):
    """Blocks of the target Gram matrix after centring every row with the training mean u:
    Kc[a, b] = <y_a − u, y_b − u>. Returns (Kc_TT, Kc_TV, trace Kc_VV)."""
    r = K[:, tr].mean(axis=1)  # <y_a, u>
    s = r[tr].mean()           # <u, u>
    Ktt = K[np.ix_(tr, tr)] - r[tr][:, None] - r[tr][None, :] + s
    Ktv = K[np.ix_(tr, va)] - r[tr][:, None] - r[va][None, :] + s
    tvv = float(np.sum(K[va, va] - 2.0 * r[va] + s))
    return Ktt, Ktv, tvv


def _closed_form_errors(Phi_tr: np.ndarray, Phi_va: np.ndarray, Ktt: np.ndarray, Ktv: np.ndarray, tvv: float,
                        lambdas: np.ndarray) -> np.ndarray:
    """Validation sum of squared errors of ridge(λ) for every λ, without refitting.

    With the training-centred designs Φc, Φvc, G = Φcᵀ Φc = V Λ Vᵀ, B = Φcᵀ Yc
    and d_k(λ) = 1 / (Λ_k + λ), the weights are W = V diag(d) Vᵀ B and

        E(λ) = ||Yvc||² − 2 Σ_k d_k q_k + dᵀ (G̃v ∘ P̃) d,

    where q = diag(Vᵀ B Cᵀ V) with C = Φvcᵀ Yvc, P̃ = Vᵀ B Bᵀ V and
    G̃v = Vᵀ Φvcᵀ Φvc V. B Bᵀ = Φcᵀ Kc_TT Φc and B Cᵀ = Φcᵀ Kc_TV Φvc need only
    the target Gram matrix, so per λ the cost is O(N²).
    """
    mu = Phi_tr.mean(axis=0)
    Pc = Phi_tr - mu
    Pv = Phi_va - mu
    evals, V = np.linalg.eigh(Pc.T @ Pc)
    evals = np.maximum(evals, 0.0)
    PcV = Pc @ V
    PvV = Pv @ V
    Pt = PcV.T @ (Ktt @ PcV)               # Vᵀ B Bᵀ V
    q = np.einsum("ik,ik->k", PcV, Ktv @ PvV)  # diag(Vᵀ B Cᵀ V)
    Gv = PvV.T @ PvV                        # Vᵀ Φvcᵀ Φvc V
    Mq = Gv * Pt
    d = 1.0 / (evals[None, :] + lambdas[:, None])  # (L, N)
    E = tvv - 2.0 * d @ q + np.einsum("lj,jk,lk->l", d, Mq, d)
    return np.maximum(E, 0.0)


def _grid(values, name: str) -> np.ndarray:
    arr = np.atleast_1d(np.asarray(values, dtype=np.float64)).ravel()
    if arr.size == 0:
        raise InputError(f"{name} grid is empty")
    for v in arr:
        _positive(v, name)
    return arr


def _sweep_designs(X_tr: np.ndarray, X_va: np.ndarray, sigma: float | None, stride: int, groups_tr, standardize: bool):
    mean, scale = _standardization(X_tr, standardize)
    Xs_tr = (X_tr - mean) / scale
    Xs_va = (X_va - mean) / scale
    if sigma is None:  # affine: the design is the standardized features themselves
        return Xs_tr, Xs_va
    P = Xs_tr[prototype_indices(X_tr.shape[0], stride, groups_tr)]
    return _gaussian_design(Xs_tr, P, sigma), _gaussian_design(Xs_va, P, sigma)


def sweep_rbf(X_tr, Y_tr, X_val, Y_val, sigmas=DEFAULT_SIGMAS, lambdas=DEFAULT_LAMBDAS, prototype_stride: int = 10,
              *, groups_tr=None, standardize: bool = True):
    """Validation error of :class:`RBFNetwork` (σ, λ) for every grid point, on held-out frames.

    Each grid point's value equals fitting ``RBFNetwork(σ, λ, prototype_stride,
    standardize).fit(X_tr, Y_tr, groups_tr)`` and measuring the mean squared
    error of its predictions on (X_val, Y_val), averaged over frames and
    outputs — but computed in closed form (module docstring): one pass over
    the targets for all σ and λ, one N×N eigendecomposition per σ.

    Returns a pandas DataFrame with columns ``sigma``, ``lam``, ``val_error``
    (one row per grid point, σ-major in the given order).
    """
    return _sweep(X_tr, Y_tr, X_val, Y_val, _grid(sigmas, "sigma"), _grid(lambdas, "lam"), prototype_stride,
                  groups_tr, standardize)


def sweep_affine(X_tr, Y_tr, X_val, Y_val, lambdas=DEFAULT_LAMBDAS, *, standardize: bool = True):
    """Validation mean squared error of :class:`AffineRegressor` (λ) for every λ (columns ``lam``,
    ``val_error``); same closed form as :func:`sweep_rbf` with the standardized features as design."""
    df = _sweep(X_tr, Y_tr, X_val, Y_val, None, _grid(lambdas, "lam"), 1, None, standardize)
    return df.drop(columns="sigma")


def _sweep(X_tr, Y_tr, X_val, Y_val, sigmas, lambdas, stride, groups_tr, standardize):
    import pandas as pd

    X_tr = _as_features(X_tr, "X_tr")
    X_val = _as_features(X_val, "X_val", n_features=X_tr.shape[1])
    Y_tr = _as_targets(Y_tr, X_tr.shape[0], "Y_tr")
    Y_val = _as_targets(Y_val, X_val.shape[0], "Y_val")
    K = _target_gram([Y_tr, Y_val], ["Y_tr", "Y_val"])
    n, m = X_tr.shape[0], X_val.shape[0]
    tr, va = np.arange(n), np.arange(n, n + m)
    Ktt, Ktv, tvv = _centred_gram_blocks(K, tr, va)
    del K
    denom = m * Y_tr.shape[1]
    rows = []
    for sigma in (sigmas if sigmas is not None else [None]):
        Ptr, Pva = _sweep_designs(X_tr, X_val, sigma, stride, groups_tr, standardize)
        E = _closed_form_errors(Ptr, Pva, Ktt, Ktv, tvv, lambdas)
        rows.extend({"sigma": np.nan if sigma is None else float(sigma), "lam": float(lam), "val_error": e / denom}
                    for lam, e in zip(lambdas, E))
    return pd.DataFrame(rows, columns=["sigma", "lam", "val_error"])


def _group_folds(groups: np.ndarray, n_folds: int | None) -> list[tuple[np.ndarray, np.ndarray]]:
    # Clips in order of first appearance, dealt round-robin to the folds: deterministic,
    # and consecutive clips (often the same take) land in different folds.
    _, first, inverse = np.unique(groups, return_index=True, return_inverse=True)
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    clip_rank = rank[inverse]
    n_groups = order.size
    if n_groups < 2:
        raise InputError(f"cross-validation needs at least 2 clips (groups), got {n_groups}")
    k = n_groups if n_folds is None else int(n_folds)
    if not 2 <= k <= n_groups:
        raise InputError(f"n_folds must be between 2 and the number of clips ({n_groups}), got {k}")
    fold_of_row = clip_rank % k
    return [(np.flatnonzero(fold_of_row != f), np.flatnonzero(fold_of_row == f)) for f in range(k)]


def cross_validate_groups(X, Y, groups, sigmas=DEFAULT_SIGMAS, lambdas=DEFAULT_LAMBDAS, *, model: str = "rbf",
                          n_folds: int | None = None, prototype_stride: int = 10, standardize: bool = True,
                          executor=None):
    """Leave-clips-out cross-validation of the RBF network (or the affine baseline).

    ``groups`` (n,) gives each frame's clip id. With ``n_folds=None`` every clip
    is held out once (leave-one-clip-out); otherwise the clips are dealt
    round-robin (in order of first appearance) to ``n_folds`` folds. Each fold
    refits the standardization and picks prototypes (per clip, every
    ``prototype_stride``-th frame) from its own training rows, exactly as
    ``fit`` would. The target Gram matrix is computed once for all folds.

    Returns a DataFrame with ``sigma`` (omitted for ``model="affine"``),
    ``lam``, ``val_error`` (mean squared error over all held-out frames and
    outputs, pooled over folds), ``val_error_std`` (spread of the per-fold
    errors) and ``n_folds``.

    ``executor`` (:class:`liplab.parallel.Executor` on a cluster): the target Gram matrix is computed
    here, shipped to the workers once, and every (fold, σ) pair is one task
    (:func:`cv_fold_task`); the per-fold errors are summed in the same order as in-process, so
    the table is exactly equal.
    """
    import pandas as pd

    if model not in ("rbf", "affine"):
        raise InputError(f"model must be 'rbf' or 'affine', got '{model}'")
    X = _as_features(X)
    Y = _as_targets(Y, X.shape[0])
    groups = np.asarray(groups)
    if groups.shape != (X.shape[0],):
        raise InputError(f"groups must have one clip id per frame ({X.shape[0]}), got shape {groups.shape}")
    lambdas = _grid(lambdas, "lam")
    sig = [None] if model == "affine" else list(_grid(sigmas, "sigma"))
    folds = _group_folds(groups, n_folds)
    K = _target_gram([Y], ["Y"])
    D = Y.shape[1]
    sse = np.zeros((len(sig), lambdas.size))
    per_fold = np.zeros((len(folds), len(sig), lambdas.size))
    # one (fold, σ) task each, in-process or on a cluster (the same table: BLAS runs on one thread)
    E_all = _cv_on_executor(executor, K, X, groups, folds, sig, lambdas, prototype_stride, standardize)
    for f, (tr, va) in enumerate(folds):
        for i in range(len(sig)):
            E = E_all[f * len(sig) + i]
            sse[i] += E
            per_fold[f, i] = E / (va.size * D)
    total = sum(va.size for _, va in folds) * D
    rows = []
    for i, sigma in enumerate(sig):
        for j, lam in enumerate(lambdas):
            row = {"lam": float(lam), "val_error": sse[i, j] / total,
                   "val_error_std": float(per_fold[:, i, j].std()), "n_folds": len(folds)}
            if sigma is not None:
                row = {"sigma": float(sigma), **row}
            rows.append(row)
    return pd.DataFrame(rows)


def cv_fold_task(K: np.ndarray, X: np.ndarray, groups: np.ndarray, tr: np.ndarray, va: np.ndarray, sigma,
                 lambdas: np.ndarray, prototype_stride: int, standardize: bool) -> np.ndarray:
    """Worker task of :func:`cross_validate_groups`: validation SSE (L,) of one fold and one σ
    (``None``: affine) for every λ — the same computation as the in-process loop (both run BLAS
    on one thread, :mod:`liplab.numerics`, so the table is exactly the in-process one)."""
    Ktt, Ktv, tvv = _centred_gram_blocks(K, tr, va)
    Ptr, Pva = _sweep_designs(X[tr], X[va], sigma, prototype_stride, groups[tr], standardize)
    return _closed_form_errors(Ptr, Pva, Ktt, Ktv, tvv, lambdas)


def _cv_on_executor(executor, K, X, groups, folds, sig, lambdas, prototype_stride, standardize) -> list:
    from liplab.parallel import Executor, Task

    executor = executor or Executor()
    with executor:
        Kf, Xf, gf = executor.scatter(K), executor.scatter(X), executor.scatter(groups)
        tasks = [Task(cv_fold_task, (Kf, Xf, gf, tr, va, sigma, lambdas, prototype_stride, standardize),
                      f"cv fold {f + 1}/{len(folds)} ({va.size} held-out frames) "
                      + ("affine" if sigma is None else f"sigma {sigma:g}"))
                 for f, (tr, va) in enumerate(folds) for sigma in sig]
        return executor.run(tasks, desc="cross-validation")


def best_params(results) -> dict:
    """The grid point with the lowest ``val_error`` of a sweep / cross-validation DataFrame,
    as a dict of its hyperparameters (``sigma`` and ``lam``, or just ``lam``; ``prototype_stride``
    when the table has that column)."""
    if len(results) == 0:
        raise InputError("hyperparameter sweep has no results")
    row = results.loc[results["val_error"].idxmin()]
    out = {k: float(row[k]) for k in ("sigma", "lam") if k in results.columns}
    if "prototype_stride" in results.columns:
        out["prototype_stride"] = int(row["prototype_stride"])
    return out


DEFAULT_PROTOTYPE_STRIDES = (10, 5, 2, 1)
MAX_PROTOTYPES = 1200     # beyond this the (N, N) eigendecompositions of the sweep dominate training


def prototype_strides(n_train: int, stride=None) -> list[int]:
    """The prototype spacings to cross-validate for ``n_train`` training frames.

    ``stride`` None: :data:`DEFAULT_PROTOTYPE_STRIDES` (the paper's every-10th-frame first), keeping
    those with at most :data:`MAX_PROTOTYPES` prototypes (always at least the sparsest); an int or a
    sequence of ints: exactly those."""
    if stride is not None:
        out = [int(s) for s in np.atleast_1d(stride)]
        if not out or min(out) < 1:
            raise InputError(f"prototype stride must be a positive integer, got {stride}")
        return out
    keep = [s for s in DEFAULT_PROTOTYPE_STRIDES if -(-n_train // s) <= MAX_PROTOTYPES]
    return keep or [DEFAULT_PROTOTYPE_STRIDES[0]]
