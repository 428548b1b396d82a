"""Boosted depth-limited decision trees compiled to arrays, evaluated vectorized over pixels.

Both training backends of :class:`liplab.contours.detector.ContourDetector` (scikit-learn's
``HistGradientBoostingClassifier`` and OpenCV's ``cv2.ml.Boost``) produce additive ensembles of
small trees. Their own predictors walk each tree per sample (pointer chasing; 20-200 ns per tree
and pixel on this hardware), which is too slow for ~26,000 mouth pixels at 30 frames/s. Here a
trained ensemble is compiled into fixed-shape arrays of *complete* binary trees of depth
:data:`MAX_DEPTH` (shallower leaves are padded with always-left dummy splits) and evaluated on
feature-major data ``(M, n)``: every split is one contiguous vectorized comparison over all pixels,
the 7 split bits of a tree form a 7-bit code, and a per-tree 128-entry table maps the code to the
leaf value. The compiled form is also what a model file stores (plain arrays, no pickle, no
library-private objects at load time).

Outputs are identical to the backends' own predictions up to float32 rounding of the sums
(thresholds are rounded toward −∞ to float32, so ``x <= t`` is decided exactly as in float64).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from liplab.errors import InputError

MAX_DEPTH = 3
N_SPLITS = 2 ** MAX_DEPTH - 1        # 7 internal nodes, heap order: children of k are 2k+1, 2k+2
N_LEAVES = 2 ** MAX_DEPTH            # 8
N_CODES = 2 ** N_SPLITS              # 128 possible split-bit patterns


def _code_tables(leaf: np.ndarray) -> np.ndarray:
    """(T, 1, 256) leaf value for every 7-bit split pattern (node k's bit has weight 2^(6−k): Horner order).

    Entries 128-255 are unused (cv2.LUT needs 256-entry tables).
    """
    codes = np.arange(N_CODES)
    node = np.zeros(N_CODES, np.int64)
    for _ in range(MAX_DEPTH):
        right = (codes >> (N_SPLITS - 1 - node)) & 1
        node = 2 * node + 1 + right
    tables = np.zeros((leaf.shape[0], 1, 256), np.float32)
    tables[:, 0, :N_CODES] = leaf[:, node - N_SPLITS]
    return tables


def _f32_floor(t: np.ndarray) -> np.ndarray:
    """Largest float32 ≤ t (so that float32 x <= result ⟺ x <= t)."""
    t = np.asarray(t, np.float64)
    f = t.astype(np.float32)
    over = f.astype(np.float64) > t
    f[over] = np.nextafter(f[over], np.float32(-np.inf))
    return f


@dataclass
class Forest:
    """Additive ensemble: ``raw(x) = bias + Σ_t leaf_t(x)``, ``P(edge | x) = sigmoid(scale · raw(x))``.

    Attributes:
        feature: (T, 7) int32 split feature per heap-ordered internal node.
        threshold: (T, 7) float32; a sample goes right when ``x[feature] > threshold``.
        leaf: (T, 8) float32 leaf values.
        bias, scale: raw-score offset and logistic scale (2 for AdaBoost, 1 for gradient boosting).
    """

    feature: np.ndarray
    threshold: np.ndarray
    leaf: np.ndarray
    bias: float = 0.0
    scale: float = 1.0

    def __post_init__(self):
        self.feature = np.ascontiguousarray(self.feature, dtype=np.int32)
        self.threshold = np.ascontiguousarray(self.threshold, dtype=np.float32)
        self.leaf = np.ascontiguousarray(self.leaf, dtype=np.float32)
        T = self.feature.shape[0]
        if (self.feature.shape != (T, N_SPLITS) or self.threshold.shape != (T, N_SPLITS)
                or self.leaf.shape != (T, N_LEAVES)):
            raise InputError(f"forest arrays must be (T, {N_SPLITS}), (T, {N_SPLITS}), (T, {N_LEAVES}); got "
                             f"{self.feature.shape}, {self.threshold.shape}, {self.leaf.shape}")
        if T and self.feature.min() < 0:
            raise InputError("forest has negative feature indices")
        if not (np.all(np.isfinite(self.leaf)) and np.isfinite(self.bias) and np.isfinite(self.scale)):
            raise InputError("forest has non-finite leaf values")
        self._tables = _code_tables(self.leaf)

    @property
    def n_trees(self) -> int:
        return int(self.feature.shape[0])

    @property
    def n_features_used(self) -> int:
        return int(self.feature.max()) + 1 if self.n_trees else 0

    def raw(self, X: np.ndarray, n_trees: int | None = None, *, start: int = 0, bias: bool = True) -> np.ndarray:
        """Raw scores (n,) float32 of feature-major samples ``X`` (M, n) float32.

        Sums trees ``start`` .. ``n_trees`` − 1 (default: all), plus the bias when ``bias``.
        """
        X = np.asarray(X)
        if X.dtype != np.float32 or X.ndim != 2:
            raise InputError(f"forest input must be feature-major (M, n) float32, got {X.dtype} {X.shape}")
        if X.shape[0] < self.n_features_used:
            raise InputError(f"forest uses {self.n_features_used} features, input has {X.shape[0]}")
        import cv2

        n = X.shape[1]
        out = np.full((1, n), np.float32(self.bias if bias else 0.0), np.float32)
        if n == 0:
            return out[0]
        code = np.empty((1, n), np.uint8)
        bit = np.empty((1, n), bool)
        bit_u8 = bit.view(np.uint8)
        feat, thr, tables = self.feature, self.threshold, self._tables
        X = X.reshape(X.shape[0], 1, n)
        # Per tree: 7 contiguous comparisons, the bits packed by Horner's rule (code = 2·code + bit, only
        # additions: numpy's uint8 shifts are not vectorized), and one table lookup (cv2.LUT).
        for t in range(start, self.n_trees if n_trees is None else min(n_trees, self.n_trees)):
            ft, tt = feat[t], thr[t]
            np.greater(X[ft[0]], tt[0], out=code, casting="unsafe")
            for k in range(1, N_SPLITS):
                np.greater(X[ft[k]], tt[k], out=bit)
                np.add(code, code, out=code)
                np.add(code, bit_u8, out=code)
            out += cv2.LUT(code, tables[t])
        return out[0]

    def proba(self, X: np.ndarray) -> np.ndarray:
        """P(edge) (n,) float32 in [0, 1] of feature-major samples ``X`` (M, n) float32."""
        z = self.raw(X)
        z *= np.float32(-self.scale)
        np.clip(z, -60, 60, out=z)
        np.exp(z, out=z)
        z += 1
        return np.reciprocal(z, out=z)

    def to_arrays(self, prefix: str = "") -> dict[str, np.ndarray]:
        return {f"{prefix}feature": self.feature, f"{prefix}threshold": self.threshold, f"{prefix}leaf": self.leaf,
                f"{prefix}bias_scale": np.array([self.bias, self.scale], np.float64)}

    @classmethod
    def from_arrays(cls, arrays: dict, prefix: str = "") -> "Forest":
        try:
            bias, scale = (float(v) for v in np.asarray(arrays[f"{prefix}bias_scale"]).reshape(2))
            return cls(arrays[f"{prefix}feature"], arrays[f"{prefix}threshold"], arrays[f"{prefix}leaf"],
                       bias, scale)
        except KeyError as err:
            raise InputError(f"model file lacks the forest array {err}") from None


# ------------------------------------------------------------------------------------ compilation
# A tree before compilation is nested tuples: ("leaf", value) or ("split", feature, threshold, left, right),
# going right when x > threshold.
def _complete(node, feat, thr, leaf, k: int, depth: int) -> None:
    """Write ``node`` into heap slot ``k`` (internal) at ``depth`` of the complete arrays."""
    if depth == MAX_DEPTH:
        if node[0] != "leaf":
            raise InputError(f"tree deeper than {MAX_DEPTH} levels cannot be compiled")
        leaf[k - N_SPLITS] = node[1]
        return
    if node[0] == "leaf":
        # padding: always go left (x > +inf never holds); both subtrees carry the leaf value
        feat[k], thr[k] = 0, np.float32(np.inf)
        _complete(node, feat, thr, leaf, 2 * k + 1, depth + 1)
        _complete(node, feat, thr, leaf, 2 * k + 2, depth + 1)
        return
    _, f, t, left, right = node
    feat[k], thr[k] = f, t
    _complete(left, feat, thr, leaf, 2 * k + 1, depth + 1)
    _complete(right, feat, thr, leaf, 2 * k + 2, depth + 1)


def _compile(trees: list, bias: float, scale: float) -> Forest:
    T = len(trees)
    feat = np.zeros((T, N_SPLITS), np.int32)
    thr = np.zeros((T, N_SPLITS), np.float32)
    leaf = np.zeros((T, N_LEAVES), np.float64)
    for i, tree in enumerate(trees):
        _complete(tree, feat[i], thr[i], leaf[i], 0, 0)
    return Forest(feat, thr, leaf.astype(np.float32), bias, scale)


def from_hgb(clf) -> Forest:
    """Compile a fitted binary ``HistGradientBoostingClassifier`` (numerical features, depth ≤ 3).

    Reads the fitted predictors (``clf._predictors``: scikit-learn's tree arrays; private, so it is
    only touched here, right after fitting). P(class 1) = sigmoid(raw).
    """
    predictors = getattr(clf, "_predictors", None)
    if predictors is None or getattr(clf, "n_trees_per_iteration_", 1) != 1:
        raise InputError("from_hgb needs a fitted binary HistGradientBoostingClassifier")
    trees = []
    for (pred,) in predictors:
        nodes = pred.nodes
        if np.any(nodes["is_categorical"]):
            raise InputError("categorical splits cannot be compiled")
        thr32 = _f32_floor(nodes["num_threshold"])

        def build(i, nodes=nodes, thr32=thr32):
            nd = nodes[i]
            if nd["is_leaf"]:
                return ("leaf", float(nd["value"]))
            return ("split", int(nd["feature_idx"]), thr32[i], build(int(nd["left"])), build(int(nd["right"])))
        trees.append(build(0))
    bias = float(np.asarray(clf._baseline_prediction).reshape(-1)[0])
    return _compile(trees, bias, 1.0)


def from_boost(boost) -> Forest:
    """Compile a trained two-class ``cv2.ml.Boost`` (ordered variables, no surrogates, depth ≤ 3).

    The model is read from its own serialization (``write`` to an in-memory FileStorage): nodes
    are stored depth-first with a ``le`` (go left when x <= c) or ``gt`` (inverted) split. The raw
    sum is the half log-odds of class label 1 for Real/Gentle/Logit AdaBoost (Friedman, Hastie &
    Tibshirani 2000), so P = sigmoid(2 · raw).
    """
    import cv2

    fs = cv2.FileStorage(".yml", cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY)
    boost.write(fs)
    text = fs.releaseAndGetString()
    fs = cv2.FileStorage(text, cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)

    def seq(name):
        node = fs.getNode(name)
        return [] if node.empty() else [int(node.at(i).real()) for i in range(node.size())]

    if seq("class_labels") != [0, 1]:
        raise InputError("from_boost needs a Boost classifier trained on labels {0, 1}")
    var_map = seq("var_idx")
    trees_node = fs.getNode("trees")
    trees = []
    for ti in range(trees_node.size()):
        nodes = trees_node.at(ti).getNode("nodes")
        it = iter(range(nodes.size()))

        def build():
            nd = nodes.at(next(it))
            sp = nd.getNode("splits")
            if sp.empty() or sp.size() == 0:
                return ("leaf", nd.getNode("value").real())
            s0 = sp.at(0)
            var = int(s0.getNode("var").real())
            if var_map and var_map != list(range(len(var_map))):
                raise InputError("cv2.ml.Boost model trained on a subset of variables cannot be compiled")
            le, gt = s0.getNode("le"), s0.getNode("gt")
            left = build()
            right = build()
            if not le.empty():
                return ("split", var, _f32_floor(le.real()), left, right)
            if not gt.empty():
                # inverted split: left when x > c  ⟺  right when x <= c
                return ("split", var, _f32_floor(gt.real()), right, left)
            raise InputError("cv2.ml.Boost model has a categorical split; only ordered features are compiled")
        trees.append(build())
    return _compile(trees, 0.0, 2.0)
