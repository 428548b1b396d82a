"""Boosted lip-contour detectors (paper §3.2.2; supervised boundary learning after Dollár, Tu & Belongie 2006).

One :class:`ContourDetector` per contour kind ("inner", "outer") and illumination condition is
trained from a few labelled frames: positives are the ROI pixels within ``tolerance_px`` of the
labelled polylines (1.5 px outer, 1.0 px inner by default), negatives are sampled from the rest
of the ROI (half of them "hard", i.e. drawn in proportion to the local gradient magnitude, so
other edges — teeth, the other lip contour, shading creases — are well represented); pixels in a
thin band just outside the positives are left out (their label is ambiguous). The classifier is a boosted ensemble of
depth-3 trees trained by one of two backends:

* ``"hgb"`` — scikit-learn's ``HistGradientBoostingClassifier`` (logistic loss, shrinkage);
* ``"opencv"`` — OpenCV's ``cv2.ml.Boost`` (Gentle AdaBoost).

Either way the trained ensemble is compiled into plain arrays (:mod:`liplab.contours.forest`) and
evaluated vectorized over the ROI's pixels, with a *soft cascade* (Bourdev & Brandt 2005): after
the first few trees, pixels whose partial score is below what ``cascade_recall`` of the training
positives reached are dropped (likelihood 0); the rest continue through all trees. The output is
a likelihood map in [0, 1], 0 outside the ROI.

Model files are ``.npz`` + JSON (:mod:`liplab.modelio`): the compiled trees, the feature
configuration, the image size trained on and the cascade; applying a detector to an image of
another size or with another feature configuration raises InputError.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from liplab.contours.features import (DEFAULT_CONFIG, FeatureConfig, check_roi, feature_names, feature_planes)
from liplab.contours.forest import MAX_DEPTH, Forest, from_boost, from_hgb
from liplab.errors import InputError

__all__ = ["ContourDetector", "mouth_roi", "detect", "polyline_distance", "KINDS", "BACKENDS"]

KINDS = ("inner", "outer")
BACKENDS = ("hgb", "opencv")
MODEL_NAME = "liplab.contours.ContourDetector"
DETECTOR_VERSION = 1


# ------------------------------------------------------------------------------------------ ROI
def mouth_roi(landmarks_68, image_size, margin: float = 0.12, *, min_pad_px: int = 4) -> tuple[int, int, int, int]:
    """Mouth region of interest (x0, y0, x1, y1), end exclusive, from the lip landmarks 48-67.

    The bounding box of the 20 lip landmarks grown by ``margin`` × the mouth width (plus
    ``min_pad_px``) on every side, clipped to ``image_size`` (W, H). About 200×130 px for a
    640×480 frontal frame. InputError when the landmarks are missing (NaN: a detector failure)
    or the mouth lies outside the image.
    """
    lm = np.asarray(landmarks_68, dtype=np.float64)
    if lm.shape != (68, 2):
        raise InputError(f"mouth_roi needs (68, 2) landmarks, got shape {lm.shape}")
    pts = lm[48:68]
    if not np.all(np.isfinite(pts)):
        raise InputError("mouth_roi: lip landmarks 48-67 are missing (NaN: no face/mouth detected in this frame)")
    W, H = (int(s) for s in image_size)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    pad = float(margin) * (hi[0] - lo[0]) + min_pad_px
    x0, y0 = int(np.floor(lo[0] - pad)), int(np.floor(lo[1] - pad))
    x1, y1 = int(np.ceil(hi[0] + pad)), int(np.ceil(hi[1] + pad))
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, W), min(y1, H)
    if x1 - x0 < 8 or y1 - y0 < 8:
        raise InputError(f"mouth_roi: the lip landmarks lie outside the {W}x{H} image")
    return x0, y0, x1, y1


# ------------------------------------------------------------------------------- label geometry
def _check_polylines(polylines, image_size, what: str) -> list[np.ndarray]:
    W, H = image_size
    out = []
    if polylines is None:
        return out
    if isinstance(polylines, np.ndarray) and polylines.ndim == 2:
        polylines = [polylines]
    for i, p in enumerate(polylines):
        a = np.asarray(p, dtype=np.float64)
        if a.ndim != 2 or a.shape[1] != 2 or len(a) < 1:
            raise InputError(f"{what}: polyline {i} must be (n, 2) xy points, got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise InputError(f"{what}: polyline {i} has NaN or Inf points")
        # one pixel of slack: contours traced on label maps may touch the border's outer edge
        if a[:, 0].min() < -1 or a[:, 1].min() < -1 or a[:, 0].max() > W + 1 or a[:, 1].max() > H + 1:
            raise InputError(f"{what}: polyline {i} has points outside the {W}x{H} image "
                             f"(x in [{a[:, 0].min():.1f}, {a[:, 0].max():.1f}], "
                             f"y in [{a[:, 1].min():.1f}, {a[:, 1].max():.1f}])")
        out.append(a)
    return out


def _densify(polylines: list[np.ndarray], step: float = 0.25) -> np.ndarray:
    pts = []
    for p in polylines:
        if len(p) == 1:
            pts.append(p)
            continue
        seg = np.diff(p, axis=0)
        n = np.maximum(np.ceil(np.sqrt((seg ** 2).sum(axis=1)) / step).astype(int), 1)
        t = np.concatenate([np.arange(k) / k for k in n])
        idx = np.repeat(np.arange(len(seg)), n)
        pts.append(p[idx] + seg[idx] * t[:, None])
        pts.append(p[-1:])
    return np.concatenate(pts) if pts else np.zeros((0, 2))


def polyline_distance(polylines, roi, *, max_dist: float = 8.0) -> np.ndarray:
    """(h, w) distance (px) from each ROI pixel centre to the nearest polyline (inf beyond ``max_dist``).

    Pixel (row i, col j) of the ROI has its centre at ``(x0 + j + 0.5, y0 + i + 0.5)`` (the
    convention of :meth:`liplab.camera.PinholeCamera.project`). Polylines are sampled every 0.25 px.
    """
    from scipy.spatial import cKDTree

    x0, y0, x1, y1 = roi
    h, w = y1 - y0, x1 - x0
    pts = _densify([np.asarray(p, float) for p in polylines])
    if len(pts) == 0:
        return np.full((h, w), np.inf, np.float32)
    jj, ii = np.meshgrid(np.arange(w), np.arange(h))
    q = np.stack([x0 + jj.ravel() + 0.5, y0 + ii.ravel() + 0.5], axis=1)
    d, _ = cKDTree(pts).query(q, distance_upper_bound=max_dist)
    return d.reshape(h, w).astype(np.float32)


# ------------------------------------------------------------------------------------ detector
class ContourDetector:
    """Supervised boundary detector for one lip contour (scikit-learn-like estimator).

    Args:
        kind: "inner" or "outer" (recorded in the model; the caller passes matching polylines).
        backend: "hgb" (scikit-learn HistGradientBoostingClassifier) or "opencv" (cv2.ml.Boost).
        max_iter: boosting rounds (trees of depth 3).
        learning_rate: shrinkage of the "hgb" backend.
        tolerance_px: pixels whose centre is within this distance of a labelled polyline are positives;
            None: 1.5 px for "outer" (a soft colour transition), 1.0 px for "inner" (often a thin dark line;
            the narrower band gave +0.03 to +0.05 F on the default dataset's studio frames).
        ignore_band_px: pixels within ``tolerance_px + ignore_band_px`` (but not positives) are not used.
        neg_ratio: negatives sampled per positive (per frame).
        hard_fraction: fraction of the negatives drawn in proportion to the gradient magnitude.
        cascade_recall: soft-cascade rejection keeps this fraction of the training positives at each
            checkpoint (``None`` or 1 disables the cascade: every pixel goes through every tree).
        features: the :class:`~liplab.contours.features.FeatureConfig`.
        seed: seeds the negative sampling and the backend.

    Fitted attributes: ``forest_`` (the compiled trees), ``cascade_`` (list of (n_trees, threshold)),
    ``image_size_`` (W, H), ``n_positives_``, ``n_negatives_``, ``fit_seconds_``, and ``native_`` (the
    backend's own model; only after :meth:`fit`, not saved — for comparisons).
    """

    def __init__(self, kind: str, *, backend: str = "hgb", max_iter: int = 120, learning_rate: float = 0.25,
                 tolerance_px: float | None = None, ignore_band_px: float = 1.0, neg_ratio: float = 3.0,
                 hard_fraction: float = 0.5, cascade_recall: float | None = 0.998,
                 features: FeatureConfig = DEFAULT_CONFIG, seed: int = 0):
        self.kind = kind
        self.backend = backend
        self.max_iter = max_iter
        self.learning_rate = learning_rate
        self.tolerance_px = tolerance_px
        self.ignore_band_px = ignore_band_px
        self.neg_ratio = neg_ratio
        self.hard_fraction = hard_fraction
        self.cascade_recall = cascade_recall
        self.features = features
        self.seed = seed
        self._check_params()

    # -- parameters
    def _check_params(self) -> None:
        if self.kind not in KINDS:
            raise InputError(f"contour kind must be one of {KINDS}, got {self.kind!r}")
        if self.backend not in BACKENDS:
            raise InputError(f"contour detector backend must be one of {BACKENDS}, got {self.backend!r}")
        if not (isinstance(self.max_iter, (int, np.integer)) and 1 <= self.max_iter <= 5000):
            raise InputError(f"max_iter must be an integer in [1, 5000], got {self.max_iter!r}")
        for name, lo, hi in (("learning_rate", 1e-4, 1.0), ("tolerance", 0.1, 10.0), ("ignore_band_px", 0.0, 10.0),
                             ("neg_ratio", 0.1, 100.0), ("hard_fraction", 0.0, 1.0)):
            v = self.tolerance if name == "tolerance" else getattr(self, name)
            if not (np.isfinite(v) and lo <= v <= hi):
                raise InputError(f"{name} must be in [{lo}, {hi}], got {v!r}")
        if self.cascade_recall is not None and not (0.5 <= self.cascade_recall <= 1.0):
            raise InputError(f"cascade_recall must be in [0.5, 1] or None, got {self.cascade_recall!r}")
        if not isinstance(self.features, FeatureConfig):
            raise InputError("features must be a liplab.contours.features.FeatureConfig")

    @property
    def tolerance(self) -> float:
        """The positive band half-width in px (``tolerance_px`` or the kind's default)."""
        if self.tolerance_px is not None:
            return float(self.tolerance_px)
        return 1.0 if self.kind == "inner" else 1.5

    def get_params(self) -> dict:
        return {k: getattr(self, k) for k in ("kind", "backend", "max_iter", "learning_rate", "tolerance_px",
                                              "ignore_band_px", "neg_ratio", "hard_fraction", "cascade_recall",
                                              "seed")}

    # -- training data
    def _samples(self, planes: np.ndarray, polylines: list[np.ndarray], roi, rng, names) -> tuple:
        M, h, w = planes.shape
        tol = self.tolerance
        d = polyline_distance(polylines, roi, max_dist=tol + self.ignore_band_px + 1.0).ravel()
        pos = np.flatnonzero(d <= tol)
        cand = np.flatnonzero(d > tol + self.ignore_band_px)
        n_neg = min(len(cand), int(round(self.neg_ratio * max(len(pos), 0.02 * h * w))))
        n_hard = int(round(self.hard_fraction * n_neg))
        flat = planes.reshape(M, -1)
        chosen = np.zeros(len(cand), bool)
        if n_hard:
            g = flat[names.index("L_gmag_s1")][cand] + flat[names.index("a_gmag_s1")][cand]
            g = np.maximum(g.astype(np.float64), 1e-6)
            hard = rng.choice(len(cand), size=n_hard, replace=False, p=g / g.sum())
            chosen[hard] = True
        rest = np.flatnonzero(~chosen)
        easy = rng.choice(rest, size=min(n_neg - n_hard, len(rest)), replace=False)
        chosen[easy] = True
        neg = cand[chosen]
        idx = np.concatenate([pos, neg])
        X = np.ascontiguousarray(flat[:, idx].T)
        y = np.concatenate([np.ones(len(pos), np.int32), np.zeros(len(neg), np.int32)])
        return X, y

    def fit(self, images, polylines, rois) -> "ContourDetector":
        """Train from labelled frames.

        Args:
            images: list of (H, W, 3) uint8 RGB frames, all of one size.
            polylines: per frame, a list of (n, 2) float xy pixel polylines of this detector's contour.
            rois: per frame, the (x0, y0, x1, y1) ROI (e.g. :func:`mouth_roi`).
        """
        self._check_params()
        images, polylines, rois = list(images), list(polylines), list(rois)
        if not images:
            raise InputError("ContourDetector.fit needs at least one labelled frame")
        if not (len(images) == len(polylines) == len(rois)):
            raise InputError(f"ContourDetector.fit: {len(images)} images, {len(polylines)} polyline sets and "
                             f"{len(rois)} ROIs (must be equal)")
        t0 = time.perf_counter()
        rng = np.random.default_rng(self.seed)
        names = feature_names(self.features)
        size = None
        Xs, ys = [], []
        for f, (img, polys, roi) in enumerate(zip(images, polylines, rois)):
            img = np.asarray(img)
            if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
                raise InputError(f"training frame {f}: expected (H, W, 3) uint8 RGB, got {img.dtype} {img.shape}")
            fsize = (img.shape[1], img.shape[0])
            if size is None:
                size = fsize
            elif fsize != size:
                raise InputError(f"training frame {f} is {fsize[0]}x{fsize[1]} but frame 0 is {size[0]}x{size[1]}; "
                                 f"train one detector per image size")
            polys = _check_polylines(polys, size, f"training frame {f} ({self.kind} contour)")
            roi = check_roi(roi, size)
            planes = feature_planes(img, roi, self.features)
            X, y = self._samples(planes, polys, roi, rng, names)
            Xs.append(X)
            ys.append(y)
        X, y = np.concatenate(Xs), np.concatenate(ys)
        if y.sum() == 0:
            raise InputError(f"no {self.kind} contour pixels inside the ROIs of the {len(images)} training frames")
        if y.sum() == len(y):
            raise InputError("no negative pixels could be sampled (ROIs too small?)")
        self.forest_ = self._fit_backend(X, y)
        self.cascade_ = self._fit_cascade(X[y == 1]) if self.cascade_recall not in (None, 1.0) else []
        self.image_size_ = tuple(int(s) for s in size)
        self.n_positives_ = int(y.sum())
        self.n_negatives_ = int(len(y) - y.sum())
        self.fit_seconds_ = time.perf_counter() - t0
        return self

    def _fit_backend(self, X: np.ndarray, y: np.ndarray) -> Forest:
        if self.backend == "hgb":
            from sklearn.ensemble import HistGradientBoostingClassifier

            clf = HistGradientBoostingClassifier(max_iter=int(self.max_iter), learning_rate=self.learning_rate,
                                                 max_depth=MAX_DEPTH, max_leaf_nodes=2 ** MAX_DEPTH,
                                                 min_samples_leaf=20, l2_regularization=1.0, early_stopping=False,
                                                 random_state=self.seed)
            from threadpoolctl import threadpool_limits

            # One OpenMP thread: on a busy 2-core machine two spinning threads made this 6x slower.
            with threadpool_limits(limits=1, user_api="openmp"):
                clf.fit(X, y)
            self.native_ = clf
            return from_hgb(clf)
        import cv2

        cv2.setRNGSeed(int(self.seed))
        boost = cv2.ml.Boost_create()
        boost.setBoostType(cv2.ml.BOOST_GENTLE)
        boost.setWeakCount(int(self.max_iter))
        boost.setMaxDepth(MAX_DEPTH)
        boost.setMinSampleCount(20)
        boost.setUseSurrogates(False)
        boost.setCVFolds(0)
        boost.setWeightTrimRate(0.95)
        boost.train(np.ascontiguousarray(X, np.float32), cv2.ml.ROW_SAMPLE, y.astype(np.int32))
        self.native_ = boost
        return from_boost(boost)

    def _fit_cascade(self, X_pos: np.ndarray) -> list[tuple[int, float]]:
        """Rejection thresholds on the partial raw score after a few checkpoints (soft cascade)."""
        T = self.forest_.n_trees
        checkpoints = [k for k in (6, 24) if k < T // 2]
        if not checkpoints:
            return []
        Xf = np.ascontiguousarray(X_pos.T)
        # split the allowed miss rate over the checkpoints
        q = (1.0 - self.cascade_recall) / len(checkpoints)
        out = []
        for k in checkpoints:
            s = self.forest_.raw(Xf, n_trees=k)
            out.append((k, float(np.quantile(s, q))))
        return out

    # -- prediction
    def _check_fitted(self) -> None:
        if not hasattr(self, "forest_"):
            raise InputError(f"this {self.kind} contour detector is not trained (call fit or load a model)")

    def _check_image(self, image) -> np.ndarray:
        img = np.asarray(image)
        if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            raise InputError(f"contour detection needs an (H, W, 3) uint8 RGB image, got {img.dtype} {img.shape}")
        W, H = self.image_size_
        if (img.shape[1], img.shape[0]) != (W, H):
            raise InputError(f"the {self.kind} contour detector was trained on {W}x{H} images but this image is "
                             f"{img.shape[1]}x{img.shape[0]}; retrain it for this camera")
        return img

    def score_planes(self, planes: np.ndarray) -> np.ndarray:
        """Likelihood (h, w) float32 in [0, 1] from feature planes (M, h, w) of this detector's configuration."""
        self._check_fitted()
        planes = np.asarray(planes)
        M = len(feature_names(self.features))
        if planes.ndim != 3 or planes.shape[0] != M or planes.dtype != np.float32:
            raise InputError(f"feature planes must be ({M}, h, w) float32 for feature configuration "
                             f"{self.features.key()}, got {planes.dtype} {planes.shape}")
        _, h, w = planes.shape
        X = planes.reshape(M, -1)
        forest = self.forest_
        if not self.cascade_:
            return forest.proba(X).reshape(h, w)
        out = np.zeros(h * w, np.float32)
        alive = np.arange(h * w)
        Xa = X
        raw = np.full(h * w, np.float32(forest.bias), np.float32)
        done = 0
        for k, thr in self.cascade_:
            part = forest.raw(Xa, k, start=done, bias=False)
            raw += part
            keep = raw >= thr
            alive, raw = alive[keep], raw[keep]
            Xa = np.take(Xa, np.flatnonzero(keep), axis=1)
            done = k
            if len(alive) == 0:
                return out.reshape(h, w)
        raw += forest.raw(Xa, start=done, bias=False)
        out[alive] = 1.0 / (1.0 + np.exp(-forest.scale * np.clip(raw, -60, 60)))
        return out.reshape(h, w)

    def predict_roi(self, image, roi) -> np.ndarray:
        """Likelihood (h, w) float32 in [0, 1] over the ROI only."""
        self._check_fitted()
        img = self._check_image(image)
        roi = check_roi(roi, self.image_size_)
        return self.score_planes(feature_planes(img, roi, self.features))

    def predict(self, image, roi) -> np.ndarray:
        """Likelihood map (H, W) float32 in [0, 1] of this contour, 0 outside the ROI."""
        self._check_fitted()
        img = self._check_image(image)
        x0, y0, x1, y1 = check_roi(roi, self.image_size_)
        out = np.zeros(img.shape[:2], np.float32)
        out[y0:y1, x0:x1] = self.score_planes(feature_planes(img, (x0, y0, x1, y1), self.features))
        return out

    # -- persistence
    def to_arrays(self) -> tuple[dict[str, np.ndarray], dict]:
        """(arrays, meta) for :func:`liplab.modelio.save_model`."""
        self._check_fitted()
        arrays = self.forest_.to_arrays()
        arrays["cascade"] = np.array(self.cascade_, np.float64).reshape(-1, 2)
        meta = {"model": MODEL_NAME, "detector_version": DETECTOR_VERSION, "params": self.get_params(),
                "kind": self.kind, "backend": self.backend, "image_size": list(self.image_size_),
                "feature_config": self.features.to_dict(), "feature_key": self.features.key(),
                "n_features": len(feature_names(self.features)), "n_trees": self.forest_.n_trees,
                "n_positives": self.n_positives_, "n_negatives": self.n_negatives_}
        return arrays, meta

    @classmethod
    def from_arrays(cls, arrays: dict, meta: dict, *, source: str = "model") -> "ContourDetector":
        if meta.get("model") != MODEL_NAME:
            raise InputError(f"{source} is not a contour detector (model {meta.get('model')!r})")
        if meta.get("detector_version") != DETECTOR_VERSION:
            raise InputError(f"{source} is contour detector version {meta.get('detector_version')!r}; this liplab "
                             f"reads version {DETECTOR_VERSION} (retrain with `liplab contours train`)")
        cfg = FeatureConfig.from_dict(meta.get("feature_config", {}))
        if cfg.key() != meta.get("feature_key") or len(feature_names(cfg)) != meta.get("n_features"):
            raise InputError(f"{source} was trained with another contour feature configuration or feature code "
                             f"version (key {meta.get('feature_key')!r}, this liplab computes {cfg.key()!r}); "
                             f"retrain it")
        params = dict(meta["params"])
        det = cls(params.pop("kind"), features=cfg, **params)
        det.forest_ = Forest.from_arrays(arrays)
        if det.forest_.n_features_used > meta["n_features"]:
            raise InputError(f"{source}: trees use feature {det.forest_.n_features_used - 1} of {meta['n_features']}")
        det.cascade_ = [(int(k), float(t)) for k, t in np.asarray(arrays.get("cascade", np.zeros((0, 2))))]
        det.image_size_ = tuple(int(s) for s in meta["image_size"])
        det.n_positives_ = int(meta.get("n_positives", 0))
        det.n_negatives_ = int(meta.get("n_negatives", 0))
        return det

    def save(self, path, *, overwrite: bool = False) -> Path:
        from liplab.modelio import save_model

        arrays, meta = self.to_arrays()
        return save_model(path, arrays, meta, overwrite=overwrite)

    @classmethod
    def load(cls, path, *, kind: str | None = None) -> "ContourDetector":
        """Load a detector written by :meth:`save` (InputError on another version/configuration or kind)."""
        from liplab.modelio import load_model

        arrays, meta = load_model(path, expect={"model": MODEL_NAME})
        det = cls.from_arrays(arrays, meta, source=str(path))
        if kind is not None and det.kind != kind:
            raise InputError(f"{path} is an {det.kind} contour detector, expected {kind}")
        return det


def detect(image, roi, detectors: dict[str, ContourDetector]) -> dict[str, np.ndarray]:
    """Run several detectors (e.g. {"inner": ..., "outer": ...}) on one frame, computing features once.

    Returns name → (H, W) float32 likelihood map (0 outside the ROI). All detectors must share the
    feature configuration and the image size.
    """
    if not detectors:
        raise InputError("detect: no detectors given")
    dets = list(detectors.values())
    for d in dets:
        d._check_fitted()
    cfg, size = dets[0].features, dets[0].image_size_
    for name, d in detectors.items():
        if d.features != cfg or d.image_size_ != size:
            raise InputError(f"detect: detector {name!r} uses another feature configuration or image size")
    img = dets[0]._check_image(image)
    x0, y0, x1, y1 = check_roi(roi, size)
    planes = feature_planes(img, (x0, y0, x1, y1), cfg)
    out = {}
    for name, d in detectors.items():
        m = np.zeros(img.shape[:2], np.float32)
        m[y0:y1, x0:x1] = d.score_planes(planes)
        out[name] = m
    return out
