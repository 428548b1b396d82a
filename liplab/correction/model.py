"""The correction model (paper §5): features (§5.1) and a regressor (§5.2) that predict the layer.

:class:`FeatureExtractor` — the §5.1 feature configuration, fitted on the tracker model.
:class:`CorrectionModel` — a scikit-learn estimator: a feature extractor plus a regressor (RBF
network or affine) with *fixed* hyperparameters, trained on ``{(f, y_f)}`` of several takes.
:class:`LayerSearchCV` — the hyperparameter search, a separate object like scikit-learn's
``GridSearchCV``: λ, σ and the prototype spacing by leave-clips-out cross-validation on the
training takes, then the best model refitted on all of them.
Model files are ``.npz`` + JSON (:mod:`liplab.modelio`), never pickle.
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from sklearn.base import BaseEstimator, clone

from liplab.correction.data import SubjectContext, TakeData, face_mask
from liplab.errors import InputError
from liplab.features import (FEATURE_SETS, ContourSamples, ShapePCA, contour_distances, contour_samples,
                             rotation_compensated_distances)
from liplab.geometry.poses import apply_pose
from liplab.log import warn
from liplab.tracking.model import FaceModel

MODEL_KIND = "liplab-correction"
REGRESSORS = ("rbf", "affine")
#: feature centring: none, or minus the subject's feature centre (:func:`liplab.correction.data.feature_centre`)
CENTRES = ("none", "subject")
#: shrinkage of a regressor applied to people it was not trained on (the GR models of
#: :func:`liplab.evaluation.experiments.standard_specs`): the predicted layer moved this share of the way
#: from "no correction" (the tracker) to the prediction. Chosen by leave-one-subject-out on the
#: *training* takes of the default world's training subjects (train on three, correct the fourth's
#: training takes, lip error against the true correspondence; no test take read): gain over Base
#: 10.5% at 1.0, 11.0 / 11.8 / 12.2 / 12.1 / 11.6% at 0.5 / 0.6 / 0.7 / 0.8 / 0.9: on a person it was
#: not trained on, the regressor's full step overshoots (the σ/λ cross-validation, within the people
#: trained on, cannot see that).
GENERIC_SHRINKAGE = 0.7


@dataclass
class FeatureExtractor:
    """Feature configuration of §5.1 (+ rotation compensation), fitted on the tracker model.

    ``centre``: ``"subject"`` subtracts the subject's feature centre from every feature vector
    (done by :func:`liplab.correction.data.take_data`; :meth:`transform` gives raw features)."""

    feature_set: str = "combined"
    rotation_compensation: bool = False
    keep: float = 0.99
    reach_iod: float = 0.25
    centre: str = "none"
    pca_: ShapePCA | None = None
    samples_: ContourSamples | None = None

    def __post_init__(self):
        if self.feature_set not in FEATURE_SETS:
            raise InputError(f"unknown feature set '{self.feature_set}'; valid: {', '.join(FEATURE_SETS)}")
        if self.centre not in CENTRES:
            raise InputError(f"unknown feature centring '{self.centre}'; valid: {', '.join(CENTRES)}")

    @property
    def centre_key(self) -> tuple:
        """What a subject's feature centre depends on (besides the subject's data)."""
        return (self.feature_set, bool(self.rotation_compensation), float(self.keep), float(self.reach_iod))

    def fit(self, model: FaceModel) -> "FeatureExtractor":
        if model.contour_field is None or model.contour_level is None:
            raise InputError("the tracker model has no contour_field / contour_level (needed for the contour "
                             "distance features); add them to tracker/model.npz")
        self.pca_ = ShapePCA.fit(model.blendshapes, model.mouth_vertices, keep=self.keep)
        self.samples_ = contour_samples(model.neutral, model.faces, model.contour_field, model.contour_level,
                                        model.mouth_vertices)
        return self

    @property
    def n_features(self) -> int:
        k = self.pca_.n_components
        return {"pca": k, "distances": 20, "combined": k + 20}[self.feature_set]

    def needs_contours(self) -> bool:
        return self.feature_set != "pca"

    def transform(self, ctx: SubjectContext, C_canon, poses, camera=None, inner=None, outer=None) -> np.ndarray:
        """(F, M) features of canonical tracked shapes; contour maps needed unless feature_set == 'pca'."""
        parts = []
        if self.feature_set in ("pca", "combined"):
            parts.append(self.pca_.transform(C_canon, ctx.C0))
        if self.feature_set in ("distances", "combined"):
            if inner is None or outer is None or camera is None:
                raise InputError("contour distance features need the contour maps and the camera")
            V_world = apply_pose(poses, C_canon)
            lm_world = ctx.model.landmarks(V_world)
            feats, found, search = contour_distances(V_world, camera, outer, inner, self.samples_, lm_world,
                                                     reach_iod=self.reach_iod)
            if self.rotation_compensation:
                feats = rotation_compensated_distances(V_world, poses, camera, self.samples_, search,
                                                       np.full(len(C_canon), ctx.iod_model))
            parts.append(feats)
        return np.concatenate(parts, axis=1)

    def to_arrays(self) -> dict:
        return {"fx_pca_vertices": self.pca_.vertices, "fx_pca_components": self.pca_.components,
                "fx_pca_energy": self.pca_.energy, "fx_on": self.samples_.on.toarray(),
                "fx_out": self.samples_.out.toarray(), "fx_normal": self.samples_.normal}

    def meta(self) -> dict:
        return {"feature_set": self.feature_set, "rotation_compensation": self.rotation_compensation,
                "pca_keep": self.keep, "reach_iod": self.reach_iod, "centre": self.centre}

    @classmethod
    def from_arrays(cls, arrays: dict, meta: dict) -> "FeatureExtractor":
        import scipy.sparse as sp

        fx = cls(feature_set=meta["feature_set"], rotation_compensation=bool(meta["rotation_compensation"]),
                 keep=float(meta["pca_keep"]), reach_iod=float(meta["reach_iod"]),
                 centre=str(meta.get("centre", "none")))
        fx.pca_ = ShapePCA(vertices=arrays["fx_pca_vertices"], components=arrays["fx_pca_components"],
                           energy=arrays["fx_pca_energy"])
        fx.samples_ = ContourSamples(on=sp.csr_matrix(arrays["fx_on"]), out=sp.csr_matrix(arrays["fx_out"]),
                                     normal=arrays["fx_normal"])
        return fx




def training_arrays(data: list[TakeData], clip_frames: int = 20) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(X, Y, groups) of the valid frames of ``data``; ``groups`` names each frame's clip of
    ``clip_frames`` consecutive frames (``subject/take/k``): cross-validation holds out whole clips
    and the RBF prototypes sample every clip (a take here covers one phenomenon, so holding out whole
    takes would validate on phenomena absent from training)."""
    if not data:
        raise InputError("empty training set: no takes")
    missing = [f"{d.subject}/{d.take}" for d in data if d.Y is None]
    if missing:
        raise InputError(f"takes without ground truth cannot train: {', '.join(missing)}")
    X = np.concatenate([d.X for d in data])
    Y = np.concatenate([d.Y for d in data])
    groups = np.concatenate([[f"{d.subject}/{d.take}/{i // clip_frames}" for i in range(len(d.X))] for d in data])
    ok = np.concatenate([d.valid for d in data])
    if ok.sum() == 0:
        raise InputError("empty training set: no tracked frames with finite features")
    if (~ok).any():
        warn(f"training skips {int((~ok).sum())} untracked frame(s)")
    return X[ok], Y[ok], groups[ok]


class CorrectionModel(BaseEstimator):
    """Feature extractor + regressor (RBF network or affine) predicting the correction layer.

    A scikit-learn estimator: hyperparameters stored unchanged in ``__init__`` (``get_params``,
    ``set_params`` and ``clone`` from :class:`~sklearn.base.BaseEstimator`), validated in
    :meth:`fit`; fitted attributes end in ``_``. ``sigma`` and ``prototype_stride`` are used by the
    RBF network only. Choosing them is :class:`LayerSearchCV`'s job. ``centre``: the features'
    centring (:data:`CENTRES`; ``"subject"`` for a regressor that must transfer to new people).
    ``shrinkage`` in (0, 1]: :meth:`predict_layer` returns ``I + shrinkage (y - I)`` in the 9-scalar
    encoding (``I`` the identity layer, "no correction"): 1 is the regressor's own prediction,
    smaller values pull it toward the tracker (:data:`GENERIC_SHRINKAGE` for new people).
    """

    def __init__(self, regressor: str = "rbf", feature_set: str = "combined", rotation_compensation: bool = False,
                 sigma: float = 1.0, lam: float = 0.1, prototype_stride: int = 10, clip_frames: int = 20,
                 centre: str = "none", shrinkage: float = 1.0):
        self.regressor = regressor
        self.feature_set = feature_set
        self.rotation_compensation = rotation_compensation
        self.centre = centre
        self.sigma = sigma
        self.lam = lam
        self.prototype_stride = prototype_stride
        self.clip_frames = clip_frames
        self.shrinkage = shrinkage

    def _check_params(self) -> None:
        if self.regressor not in REGRESSORS:
            raise InputError(f"unknown regressor '{self.regressor}'; use rbf or affine")
        if self.feature_set not in FEATURE_SETS:
            raise InputError(f"unknown feature set '{self.feature_set}'; valid: {', '.join(FEATURE_SETS)}")
        if self.centre not in CENTRES:
            raise InputError(f"unknown feature centring '{self.centre}'; valid: {', '.join(CENTRES)}")
        if isinstance(self.shrinkage, bool) or not isinstance(self.shrinkage, numbers.Real) \
                or not 0.0 < float(self.shrinkage) <= 1.0:
            raise InputError(f"shrinkage must be a number in (0, 1], got {self.shrinkage!r}")

    def make_extractor(self, model: FaceModel) -> FeatureExtractor:
        self._check_params()
        return FeatureExtractor(self.feature_set, self.rotation_compensation, centre=self.centre).fit(model)

    def fit(self, data: list[TakeData], model: FaceModel, fx: FeatureExtractor | None = None) -> "CorrectionModel":
        """Fit on the valid frames of the takes ``data`` (features from ``fx``, made from ``model`` when
        not given); returns self."""
        from liplab import regress

        self._check_params()
        self.extractor_ = fx or self.make_extractor(model)
        if self.extractor_.centre != self.centre:
            raise InputError(f"the feature extractor centres '{self.extractor_.centre}', the model '{self.centre}'")
        X, Y, groups = training_arrays(data, self.clip_frames)
        if self.regressor == "rbf":
            self.reg_ = regress.RBFNetwork(sigma=self.sigma, lam=self.lam, prototype_stride=int(self.prototype_stride))
            self.reg_.fit(X, Y, groups=groups)
        else:
            self.reg_ = regress.AffineRegressor(lam=self.lam)
            self.reg_.fit(X, Y)
            # keep every 10th training feature vector for the out-of-distribution score
            self.ood_prototypes_ = (X[::10] - self.reg_.mean_) / self.reg_.scale_
        self.topology_hash_ = model.topology_hash
        self.face_mask_ = face_mask(model)
        self.n_train_ = int(len(X))
        self.train_groups_ = sorted({g.rsplit("/", 1)[0] for g in groups.tolist()})
        return self

    @property
    def params_(self) -> dict:
        """The regressor's hyperparameters (σ and the prototype spacing for the RBF network)."""
        out = {"lam": float(self.lam)}
        if self.regressor == "rbf":
            out = {"sigma": float(self.sigma), **out, "prototype_stride": int(self.prototype_stride)}
        if float(self.shrinkage) != 1.0:
            out["shrinkage"] = float(self.shrinkage)
        return out

    def predict_layer(self, X: np.ndarray) -> np.ndarray:
        """(F, T_mask, 9) predicted correction layer (shrunk toward the identity layer when
        ``shrinkage`` < 1)."""
        y = self.reg_.predict(X).reshape(len(X), -1, 9)
        if float(self.shrinkage) == 1.0:
            return y
        from liplab.geometry.gradients import IDENTITY_LAYER

        I = IDENTITY_LAYER.astype(y.dtype)
        return I + y.dtype.type(self.shrinkage) * (y - I)

    def ood_score(self, X: np.ndarray) -> np.ndarray:
        """(F,) distance to the nearest prototype in standardized feature space (RMS per feature)."""
        if self.regressor == "rbf":
            return self.reg_.prototype_distance(X)
        Z = (X - self.reg_.mean_) / self.reg_.scale_
        d2 = ((Z[:, None, :] - self.ood_prototypes_[None]) ** 2).mean(-1)
        return np.sqrt(d2.min(axis=1))

    # ---------------------------------------------------------------------------- files
    def save(self, path: str | Path, *, overwrite: bool = False, extra_meta: dict | None = None) -> Path:
        from liplab.modelio import save_model

        arrays = {**self.extractor_.to_arrays(), **self.reg_.to_arrays(prefix="reg_"), "face_mask": self.face_mask_}
        if self.regressor == "affine":
            arrays["ood_prototypes"] = self.ood_prototypes_
        meta = {"kind": MODEL_KIND, "regressor": self.regressor, **self.extractor_.meta(),
                "params": self.params_, "topology_hash": self.topology_hash_, "n_train": self.n_train_,
                "train_groups": self.train_groups_, "prototype_stride": int(self.prototype_stride),
                "clip_frames": int(self.clip_frames), "shrinkage": float(self.shrinkage), **(extra_meta or {})}
        return save_model(path, arrays, meta, overwrite=overwrite)

    @classmethod
    def load(cls, path: str | Path, *, model: FaceModel | None = None, feature_set: str | None = None):
        from liplab import __version__, regress
        from liplab.modelio import load_model

        expect = {"kind": MODEL_KIND, "liplab_version": __version__}
        if model is not None:
            expect["topology_hash"] = model.topology_hash
        if feature_set is not None:
            expect["feature_set"] = feature_set
        arrays, meta = load_model(path, expect=expect)
        p = meta["params"]
        self = cls(meta["regressor"], meta["feature_set"], rotation_compensation=meta["rotation_compensation"],
                   sigma=float(p.get("sigma", 1.0)), lam=float(p["lam"]), prototype_stride=int(meta["prototype_stride"]),
                   clip_frames=int(meta.get("clip_frames", 20)), centre=str(meta.get("centre", "none")),
                   shrinkage=meta.get("shrinkage", 1.0))
        try:        # a damaged or hand-edited file: the same one-line error as a bad argument
            self._check_params()
        except InputError as err:
            raise InputError(f"model file {path}: {err}") from None
        self.extractor_ = FeatureExtractor.from_arrays(arrays, meta)
        kind = regress.RBFNetwork if meta["regressor"] == "rbf" else regress.AffineRegressor
        self.reg_ = kind.from_arrays(arrays, prefix="reg_")
        if meta["regressor"] == "affine":
            self.ood_prototypes_ = arrays["ood_prototypes"]
        self.face_mask_ = arrays["face_mask"].astype(bool)
        self.topology_hash_ = meta["topology_hash"]
        self.n_train_ = meta["n_train"]
        self.train_groups_ = meta["train_groups"]
        self.meta_ = meta
        return self


class LayerSearchCV:
    """Hyperparameter search of a :class:`CorrectionModel`, like scikit-learn's ``GridSearchCV``.

    Grids: ``sigmas``, ``lambdas`` (default :data:`liplab.regress.DEFAULT_SIGMAS` / ``DEFAULT_LAMBDAS``)
    and ``prototype_strides`` (default: :func:`liplab.regress.prototype_strides` of the training
    size — the paper's every-10th-frame rule was made for ~3,300 training frames, smaller training
    sets want denser prototypes). The criterion is the RMS layer error on held-out clips
    (leave-clips-out, ``n_folds`` folds), computed in closed form (:func:`liplab.regress.cross_validate_groups`,
    its (fold, σ) pairs as tasks on ``executor``: exactly the same table). A grid with one point
    skips the cross-validation. After :meth:`fit`: ``cv_results_`` (DataFrame or None),
    ``best_params_``, ``best_estimator_`` (refitted on all the training frames).
    """

    def __init__(self, estimator: CorrectionModel, *, sigmas=None, lambdas=None, prototype_strides=None,
                 n_folds: int | None = 5):
        self.estimator = estimator
        self.sigmas = sigmas
        self.lambdas = lambdas
        self.prototype_strides = prototype_strides
        self.n_folds = n_folds

    def fit(self, data: list[TakeData], model: FaceModel, fx: FeatureExtractor | None = None, *,
            executor=None) -> "LayerSearchCV":
        from liplab import regress

        est = self.estimator
        fx = fx or est.make_extractor(model)
        X, Y, groups = training_arrays(data, est.clip_frames)
        rbf = est.regressor == "rbf"
        sig = regress.DEFAULT_SIGMAS if self.sigmas is None else np.atleast_1d(self.sigmas)
        lam = regress.DEFAULT_LAMBDAS if self.lambdas is None else np.atleast_1d(self.lambdas)
        strides = regress.prototype_strides(len(X), self.prototype_strides) if rbf else [None]
        n_groups = len(np.unique(groups))
        if (len(lam) > 1 or (rbf and len(sig) * len(strides) > 1)) and n_groups >= 2:
            tables = []
            for stride in strides:
                cv = regress.cross_validate_groups(X, Y, groups, sig, lam, model=est.regressor,
                                                   n_folds=min(self.n_folds or n_groups, n_groups),
                                                   prototype_stride=stride or 10, executor=executor)
                tables.append(cv if stride is None else cv.assign(prototype_stride=stride))
            self.cv_results_ = pd.concat(tables, ignore_index=True)
            best = regress.best_params(self.cv_results_)
        else:
            self.cv_results_ = None
            best = {"lam": float(lam[0])}
            if rbf:
                best.update(sigma=float(sig[0]), prototype_stride=int(strides[0]))
        self.best_params_ = best
        self.best_estimator_ = clone(est).set_params(**best).fit(data, model, fx)
        return self
