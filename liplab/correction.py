"""The correction pipeline: training data (§4.2, §5.1), the correction model (§5.2), applying it.

Per subject (:class:`SubjectContext`): the tracker's identity and neutral ``C_0`` (model space),
the §4.1 registration of the tracked reference frame onto the HQ reference (an embedding of
every tracker vertex on the HQ surface and the model→world similarity), and the resampled HQ
reference ``Ĥ_ref``.

Per take:

* canonical tracked shapes ``C_f`` = the tracked mesh with its estimated pose removed (model space);
* canonical truth ``Ĥ_f`` = the HQ mesh resampled through the embedding, rigidly aligned to
  ``Ĥ_ref`` on the stable (skull-attached) vertices, mapped to model space;
* the correction layer ``y_f`` = 9 scalars per mouth-mask triangle of ``F_Ĥf F_Cf^-1`` (eq. 1);
* the features ``f`` (:mod:`liplab.features`) from ``C_f`` and the contour maps only.

:class:`CorrectionModel` bundles a feature extractor and a regressor (RBF network or affine),
trains on ``{(f, y_f)}`` with λ/σ chosen by leave-clips-out cross-validation, and corrects a take
from monocular inputs only (tracker output and contour maps): features → layer → Poisson
reconstruction of the canonical mesh → the tracked pose re-applied.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from liplab.errors import InputError
from liplab.features import (FEATURE_SETS, ContourSamples, ShapePCA, contour_distances, contour_samples,
                             inter_ocular, rotation_compensated_distances)
from liplab.log import log, progress, warn
from liplab.tracking.model import FaceModel

MONO = "mono"
MODEL_KIND = "liplab-correction"
INNER_LIP_LANDMARKS = np.arange(60, 68)     # iBUG 68: the inner lip contour


# ------------------------------------------------------------------------------- tracker model
def load_face_model(dataset_root: str | Path) -> FaceModel:
    """The tracker's linear model of a dataset (``<root>/tracker/model.npz``)."""
    return FaceModel.for_dataset(dataset_root)


def face_mask(model: FaceModel) -> np.ndarray:
    """(T,) bool: mouth-mask triangles (all three vertices in the mouth region) — the correction layer."""
    return model.mouth_vertices[model.faces].all(axis=1)


def stable_vertices(model: FaceModel, frac: float = 0.05) -> np.ndarray:
    """(V,) bool: skull-attached vertices outside the mouth region that no blendshape moves by more
    than ``frac`` of the largest blendshape motion (used for the rigid alignment of the truth)."""
    motion = np.linalg.norm(model.blendshapes, axis=-1).max(axis=0)
    return (~model.mouth_vertices) & (motion <= frac * motion.max())


def neutral_shape(model: FaceModel, alpha: np.ndarray) -> np.ndarray:
    """(V, 3) the model's neutral (all expression weights 0) with identity ``alpha``."""
    return model.shape(alpha, np.zeros(model.n_blendshapes))


# ------------------------------------------------------------------------------ rigid helpers
def _invert_similarity(M: np.ndarray) -> np.ndarray:
    """Inverse of (..., 4, 4) similarity transforms."""
    A = M[..., :3, :3]
    Ainv = np.linalg.inv(A)
    out = np.zeros_like(M)
    out[..., :3, :3] = Ainv
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Ainv, M[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def _apply(M: np.ndarray, X: np.ndarray) -> np.ndarray:
    return X @ np.swapaxes(M[..., :3, :3], -1, -2) + M[..., None, :3, 3]


def _kabsch_batch(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Rigid (F, 4, 4) transforms mapping src (F, N, 3) onto dst (F, N, 3) in least squares."""
    cs, cd = src.mean(1, keepdims=True), dst.mean(1, keepdims=True)
    H = np.einsum("fni,fnj->fij", src - cs, dst - cd)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.einsum("fij,fjk->fik", U, Vt)))
    D = np.tile(np.eye(3), (len(src), 1, 1))
    D[:, 2, 2] = d
    R = np.swapaxes(Vt, 1, 2) @ D @ np.swapaxes(U, 1, 2)
    M = np.tile(np.eye(4), (len(src), 1, 1))
    M[:, :3, :3] = R
    M[:, :3, 3] = cd[:, 0] - np.einsum("fij,fj->fi", R, cs[:, 0])
    return M


# ------------------------------------------------------------------------------ subject context
@dataclass
class SubjectContext:
    """What every take of a subject shares (all from monocular tracking + the reference capture)."""

    name: str
    model: FaceModel
    alpha: np.ndarray
    C0: np.ndarray                         # (V, 3) tracker neutral with the subject's identity, model space
    tri: np.ndarray | None = None          # embedding of tracker vertices on the HQ topology
    bary: np.ndarray | None = None
    model_to_world: np.ndarray | None = None   # (4, 4) similarity of the registration (reference frame)
    H_ref_hat: np.ndarray | None = None    # (V, 3) resampled HQ reference, world
    hq_faces: np.ndarray | None = None
    iod_model: float = 1.0

    @property
    def has_correspondence(self) -> bool:
        return self.tri is not None


def tracker_identity(subject) -> tuple[np.ndarray, float]:
    """(alpha, scale) written by `liplab track` into the subject's "tracker" array group."""
    if "tracker" not in subject.array_groups():
        raise InputError(f"subject {subject.name} has not been tracked yet (run `liplab track` first)")
    arr = subject.read_arrays("tracker")
    return np.asarray(arr["alpha"], np.float64), float(np.asarray(arr.get("scale", 1.0)))


def load_subject_context(subject, model: FaceModel, *, need_correspondence: bool = True) -> SubjectContext:
    alpha, _ = tracker_identity(subject)
    C0 = neutral_shape(model, alpha)
    ctx = SubjectContext(name=subject.name, model=model, alpha=alpha, C0=C0,
                         iod_model=float(inter_ocular(model.landmarks(C0))))
    if "correspondence" in subject.array_groups():
        a = subject.read_arrays("correspondence")
        ctx.tri, ctx.bary = a["tri"].astype(np.int64), a["bary"].astype(np.float64)
        ctx.model_to_world = a["model_to_world"]
        ctx.H_ref_hat = a["H_ref_hat"]
        ctx.hq_faces = a["hq_faces"].astype(np.int64)
    elif need_correspondence:
        raise InputError(f"subject {subject.name} has no tracker↔HQ correspondence (run `liplab correspond` first)")
    return ctx


#: §4.1 settings, chosen on the *training* subjects' reference captures (embedding error against the
#: world's truth, evaluation only; `liplab evaluate registration`): the detected landmarks are off by
#: ~0.1 cm, so they only seed a stiff registration that the dense closest points and the lip lines finish
REGISTRATION_STIFFNESS = (10.0, 3.0, 1.0)
REGISTRATION_LANDMARK_WEIGHT = 10.0
#: weights of the lip lines (per line point, relative to one dense closest-point constraint)
LIP_LINE_WEIGHTS = {"vermilion": 10.0, "inner": 5.0}


def correspond_subject(subject, model: FaceModel, *, overwrite: bool = False,
                       stiffness=REGISTRATION_STIFFNESS, landmark_weight: float = REGISTRATION_LANDMARK_WEIGHT,
                       lip_lines: dict | None = LIP_LINE_WEIGHTS) -> dict:
    """§4.1: register the tracked reference frame onto the HQ reference capture; store the embedding.

    Landmarks: the tracker's 68 landmark points on its tracked reference mesh and the 68
    landmarks of the subject's reference capture (back-projected detections on the HQ mesh).
    """
    from liplab.geometry import register, resample

    if "correspondence" in subject.array_groups() and not overwrite:
        raise InputError(f"subject {subject.name} already has a correspondence (use --overwrite to recompute)")
    if not subject.has_reference():
        raise InputError(f"subject {subject.name} has no reference capture: cannot register tracker and HQ meshes")
    ref = subject.read_reference()
    if "reference" not in subject.takes():
        raise InputError(f"subject {subject.name} has no 'reference' take (tracked reference frame)")
    take = subject.take("reference")
    H_ref = ref["points"].astype(np.float64)
    lm3 = ref.get("landmarks")
    lm_info = {"landmarks": "reference capture"}
    if lm3 is None:
        lm3, lm_info = reference_landmarks(take, H_ref, ref["faces"])
    C_ref, poses, tracked = canonical_tracker(take)
    if not tracked[0]:
        raise InputError(f"subject {subject.name}: the reference frame is untracked")
    src = C_ref[0]
    hq_faces = ref["faces"].astype(np.int64)
    lm3 = np.asarray(lm3, np.float64)
    curves = []
    if lip_lines:
        curves, lines_info = _lip_line_constraints(take, model, src, H_ref, hq_faces, lm3, lip_lines)
        lm_info.update(lines_info)
    reg = register(src, model.faces, H_ref, hq_faces, model.landmarks(src), lm3, stiffness=stiffness,
                   landmark_weight=landmark_weight, curves=curves)
    s, R, t = reg.similarity
    M = np.eye(4)
    M[:3, :3] = s * R
    M[:3, 3] = t
    H_ref_hat = resample(H_ref, hq_faces, reg.embedding)
    subject.write_arrays("correspondence", {"tri": reg.embedding.tri.astype(np.int64),
                                            "bary": reg.embedding.bary.astype(np.float64),
                                            "model_to_world": M, "H_ref_hat": H_ref_hat, "hq_faces": hq_faces})
    info = {"landmark_error_cm": float(np.mean(reg.landmark_error)), "distance_cm": float(np.mean(reg.distance)),
            "dense_constraints": int(reg.n_constraints), **lm_info}
    return info


def _lip_line_constraints(take, model: FaceModel, src, H_ref, hq_faces, lm3, weights: dict):
    """The lip lines of the tracker template and of the HQ reference as registration curves (§4.1):
    the tracker's vermilion iso-line ↔ the red-lip edge in the reference images, the tracker's mouth
    opening ↔ the lips' occluding contour seen from the tracking camera."""
    import scipy.sparse as sp

    from liplab.dataset.images import read_image
    from liplab.geometry import lip_lines as ll

    views = []
    for name in take.cameras():
        if "frame" in take.asset_kinds(name) and take.has_calibration(name):
            img = read_image(take.assets(name, "frame")[0]).astype(np.float64)
            views.append((take.read_camera(name), img / 255.0 if img.max() > 1.5 else img))
    if not views:
        raise InputError(f"take {take.name}: no calibrated images of the reference capture for its lip lines")
    colors, seen = ll.vertex_colors(H_ref, hq_faces, views)
    # the red lip: a small green share of the colour (independent of the shading's brightness)
    score = -colors[:, 1] / np.maximum(colors.sum(axis=1), 1e-9)
    front = take.read_camera(MONO) if MONO in take.cameras() else views[0][0]
    curves, info = [], {}
    mouth = model.mouth_vertices
    if weights.get("vermilion"):
        border = ll.vermilion_border(H_ref, hq_faces, score, seen, lm3[48:60], camera=front)
        _, rows = ll.iso_line(src, model.faces, model.contour_field, model.contour_level, mask=mouth)
        curves.append((rows, border, weights["vermilion"]))
        info["vermilion_points"] = int(len(border))
    if weights.get("inner"):
        from matplotlib.path import Path as Polygon

        loop = front.project(lm3[48:60])
        inside = Polygon(loop).contains_points(front.project(H_ref))
        inner = ll.silhouette_points(H_ref, hq_faces, front.center, inside)
        ring = ll.boundary_vertices(model.faces, model.n_vertices, mouth)
        rows = sp.csr_matrix((np.ones(len(ring)), (np.arange(len(ring)), ring)), shape=(len(ring), model.n_vertices))
        if len(inner):
            curves.append((rows, inner, weights["inner"]))
        info["inner_points"] = int(len(inner))
    return curves, info


def reference_landmarks(take, H_ref: np.ndarray, hq_faces: np.ndarray, *, tracking_camera: str = MONO):
    """(68, 3) landmarks of the reference capture, triangulated from the 2D detections of its studio
    views (every calibrated camera of the reference take with a ``landmarks`` series, except the
    tracking camera) and moved onto the HQ reference surface; and a dict describing them."""
    from liplab.camera import triangulate
    from liplab.geometry import closest_points

    cams, pix = [], []
    for name in take.cameras():
        if name == tracking_camera or "landmarks" not in take.frame_data(f"Capture/Cameras/{name}"):
            continue
        lm = take.read_frame_data(f"Capture/Cameras/{name}", "landmarks").astype(np.float64)
        if lm.ndim != 3 or lm.shape[1:] != (68, 2):
            raise InputError(f"take {take.name}: camera {name} landmarks have shape {lm.shape}, expected (F, 68, 2)")
        cams.append(take.read_camera(name))
        pix.append(lm[0])
    if len(cams) < 2:
        raise InputError(f"take {take.name}: the reference capture has no 3D landmarks and fewer than two studio "
                         f"views with detected landmarks to triangulate them from")
    pix = np.stack(pix)
    # the inner-lip landmarks (60-67) sit on the *visible* inner contour, which moves with the view
    # point: not one surface point, so they are not triangulated (the registration's lip lines and
    # closest points place the inner lip)
    pix[:, INNER_LIP_LANDMARKS] = np.nan
    X, rms = triangulate(cams, pix)
    lips_inner = np.zeros(68, bool)
    lips_inner[INNER_LIP_LANDMARKS] = True
    if not np.isfinite(X[~lips_inner]).all():
        bad = int(np.flatnonzero(~np.isfinite(X).all(axis=1))[0])
        raise InputError(f"take {take.name}: landmark {bad} is detected in fewer than two studio views")
    _, on_surface, dist = closest_points(H_ref, hq_faces, np.where(lips_inner[:, None], 0.0, X))
    on_surface[lips_inner] = np.nan
    return on_surface, {"landmarks": f"triangulated from {len(cams)} views",
                        "landmark_reprojection_px": float(np.nanmean(rms)),
                        "landmark_to_surface_cm": float(np.mean(dist[~lips_inner]))}


# --------------------------------------------------------------------------------- per take
def canonical_tracker(take) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Canonical tracked shapes (F, V, 3) in model space, poses (F, 4, 4) model→world, tracked (F,) bool."""
    if "Coarse" not in take.meshes():
        raise InputError(f"take {take.name} has no tracker output (run `liplab track` first)")
    C_world = take.read_mesh("Coarse").astype(np.float64)
    poses = take.read_frame_data("Tracker/Coarse", "pose").astype(np.float64)
    try:
        tracked = take.read_frame_data("Tracker/Coarse", "tracked").astype(bool).reshape(-1)
    except InputError:
        tracked = np.ones(len(C_world), bool)
    return _apply(_invert_similarity(poses), C_world), poses, tracked


def canonical_truth(take, ctx: SubjectContext) -> np.ndarray:
    """Ĥ_f in model space (F, V, 3): resampled HQ truth, rigidly aligned to Ĥ_ref on stable vertices."""
    from liplab.geometry import Embedding, resample

    if "GroundTruth" not in take.meshes():
        raise InputError(f"take {take.name} has no ground truth (HQ) mesh")
    H = take.read_mesh("GroundTruth").astype(np.float64)
    Hh = resample(H, ctx.hq_faces, Embedding(ctx.tri, ctx.bary))
    stable = stable_vertices(ctx.model)
    M = _kabsch_batch(Hh[:, stable], np.broadcast_to(ctx.H_ref_hat[stable], Hh[:, stable].shape))
    aligned = _apply(M, Hh)
    return _apply(_invert_similarity(ctx.model_to_world), aligned)


def truth_world(take, ctx: SubjectContext) -> np.ndarray:
    """Ĥ_f in world coordinates (F, V, 3): the HQ truth resampled at the tracker vertices."""
    from liplab.geometry import Embedding, resample

    return resample(take.read_mesh("GroundTruth").astype(np.float64), ctx.hq_faces, Embedding(ctx.tri, ctx.bary))


def read_contour_maps(take, cam: str = MONO) -> tuple[np.ndarray, np.ndarray]:
    """(F, H, W) inner and outer likelihood maps of a take (EXR assets ``contours``)."""
    from liplab.dataset.exr import read_exr

    if "contours" not in take.asset_kinds(cam):
        raise InputError(f"take {take.name} has no contour maps (run `liplab contours detect` first)")
    inner, outer = [], []
    for p in take.assets(cam, "contours"):
        ch, _ = read_exr(p)
        if "inner" not in ch or "outer" not in ch:
            raise InputError(f"{p}: contour map needs channels 'inner' and 'outer', has {sorted(ch)}")
        inner.append(ch["inner"])
        outer.append(ch["outer"])
    return np.stack(inner), np.stack(outer)


# --------------------------------------------------------------------------------- features
@dataclass
class FeatureExtractor:
    """Feature configuration of §5.1 (+ rotation compensation), fitted on the tracker model."""

    feature_set: str = "combined"
    rotation_compensation: bool = False
    keep: float = 0.99
    reach_iod: float = 0.25
    pca_: ShapePCA | None = None
    samples_: ContourSamples | None = None

    def __post_init__(self):
        if self.feature_set not in FEATURE_SETS:
            raise InputError(f"unknown feature set '{self.feature_set}'; valid: {', '.join(FEATURE_SETS)}")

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
            V_world = _apply(poses, C_canon)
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
                "pca_keep": self.keep, "reach_iod": self.reach_iod}

    @classmethod
    def from_arrays(cls, arrays: dict, meta: dict) -> "FeatureExtractor":
        import scipy.sparse as sp

        fx = cls(feature_set=meta["feature_set"], rotation_compensation=bool(meta["rotation_compensation"]),
                 keep=float(meta["pca_keep"]), reach_iod=float(meta["reach_iod"]))
        fx.pca_ = ShapePCA(vertices=arrays["fx_pca_vertices"], components=arrays["fx_pca_components"],
                           energy=arrays["fx_pca_energy"])
        fx.samples_ = ContourSamples(on=sp.csr_matrix(arrays["fx_on"]), out=sp.csr_matrix(arrays["fx_out"]),
                                     normal=arrays["fx_normal"])
        return fx


# ---------------------------------------------------------------------------- training data
@dataclass
class TakeData:
    subject: str
    take: str
    X: np.ndarray               # (F, M) features (rows of untracked frames are NaN)
    Y: np.ndarray | None        # (F, 9 T_mask) correction layer (None without truth)
    valid: np.ndarray           # (F,) usable frames (tracked, finite features)
    categories: list[str] = field(default_factory=list)


def take_data(take, ctx: SubjectContext, fx: FeatureExtractor, *, with_layer: bool = True,
              reconstructor=None) -> TakeData:
    """Features (and the correction layer when the take has a truth) of one take."""
    C, poses, tracked = canonical_tracker(take)
    inner = outer = camera = None
    if fx.needs_contours():
        inner, outer = read_contour_maps(take)
        camera = take.read_camera(MONO)
        if inner.shape[0] != len(C):
            raise InputError(f"take {take.name}: {inner.shape[0]} contour maps for {len(C)} tracked frames")
    X = fx.transform(ctx, C, poses, camera, inner, outer)
    valid = tracked & np.isfinite(X).all(axis=1)
    X[~valid] = np.nan
    Y = None
    if with_layer:
        H = canonical_truth(take, ctx)
        from liplab.geometry import correction_layer

        Y = correction_layer(C, H, ctx.model.faces, face_mask(ctx.model)).reshape(len(C), -1).astype(np.float32)
    return TakeData(ctx.name, take.name, X, Y, valid, take.categories() or [""] * len(C))


# -------------------------------------------------------------------------------- the model
class CorrectionModel:
    """Feature extractor + regressor (RBF network or affine) predicting the correction layer.

    Parameters follow scikit-learn: hyperparameters in ``__init__``, ``fit(datasets)``, fitted
    attributes end in ``_``. ``sigmas``/``lambdas`` are the cross-validation grids (leave-clips-out
    over takes); a single value fixes the hyperparameter.
    """

    def __init__(self, regressor: str = "rbf", feature_set: str = "combined", *, rotation_compensation: bool = False,
                 sigmas=None, lambdas=None, prototype_stride=None, n_folds: int | None = 5,
                 clip_frames: int = 20):
        if regressor not in ("rbf", "affine"):
            raise InputError(f"unknown regressor '{regressor}'; use rbf or affine")
        self.regressor = regressor
        self.feature_set = feature_set
        self.rotation_compensation = rotation_compensation
        self.sigmas = sigmas
        self.lambdas = lambdas
        self.prototype_stride = prototype_stride
        self.n_folds = n_folds
        self.clip_frames = clip_frames

    def make_extractor(self, model: FaceModel) -> FeatureExtractor:
        return FeatureExtractor(self.feature_set, self.rotation_compensation).fit(model)

    def fit(self, data: list[TakeData], model: FaceModel, fx: FeatureExtractor | None = None, *,
            executor=None) -> "CorrectionModel":
        """Fit on the takes' valid frames; λ/σ by cross-validation (its (fold, σ) pairs as tasks on
        ``executor``, a :class:`liplab.parallel.Executor`, when given: exactly the same table)."""
        from liplab import regress

        self.extractor_ = fx or self.make_extractor(model)
        X = np.concatenate([d.X for d in data])
        Y = np.concatenate([d.Y for d in data])
        # cross-validation holds out *clips* of clip_frames consecutive frames (a take here covers one
        # phenomenon, so holding out whole takes would validate on phenomena absent from training)
        groups = np.concatenate([[f"{d.subject}/{d.take}/{i // self.clip_frames}" for i in range(len(d.X))]
                                 for d in data])
        ok = np.concatenate([d.valid for d in data])
        if ok.sum() == 0:
            raise InputError("empty training set: no tracked frames with finite features")
        skipped = int((~ok).sum())
        if skipped:
            warn(f"training skips {skipped} untracked frame(s)")
        X, Y, groups = X[ok], Y[ok], groups[ok]
        sig = regress.DEFAULT_SIGMAS if self.sigmas is None else np.atleast_1d(self.sigmas)
        lam = regress.DEFAULT_LAMBDAS if self.lambdas is None else np.atleast_1d(self.lambdas)
        strides = regress.prototype_strides(len(X), self.prototype_stride) if self.regressor == "rbf" else [None]
        n_groups = len(np.unique(groups))
        if (len(lam) > 1 or (self.regressor == "rbf" and len(sig) * len(strides) > 1)) and n_groups >= 2:
            # the prototype spacing is cross-validated with λ and σ: the paper's every-10th-frame rule
            # was made for ~3,300 training frames; smaller training sets want denser prototypes
            tables = []
            for stride in strides:
                cv = regress.cross_validate_groups(X, Y, groups, sig, lam, model=self.regressor,
                                                   n_folds=min(self.n_folds or n_groups, n_groups),
                                                   prototype_stride=stride or 10, executor=executor)
                tables.append(cv if stride is None else cv.assign(prototype_stride=stride))
            cv = pd.concat(tables, ignore_index=True)
            best = regress.best_params(cv)
            self.cv_ = cv
        else:
            best = {"sigma": float(sig[0]), "lam": float(lam[0])}
            if strides[0] is not None:
                best["prototype_stride"] = strides[0]
            self.cv_ = None
        if self.regressor == "rbf":
            self.prototype_stride_ = int(best["prototype_stride"])
            self.reg_ = regress.RBFNetwork(sigma=best["sigma"], lam=best["lam"], prototype_stride=self.prototype_stride_)
            self.reg_.fit(X, Y, groups=groups)
        else:
            self.prototype_stride_ = 10
            self.reg_ = regress.AffineRegressor(lam=best["lam"])
            self.reg_.fit(X, Y)
            # keep every 10th training feature vector for the out-of-distribution score
            self.ood_prototypes_ = (X[::10] - self.reg_.mean_) / self.reg_.scale_ if hasattr(self.reg_, "mean_") \
                else X[::10]
        self.params_ = best
        self.topology_hash_ = model.topology_hash
        self.face_mask_ = face_mask(model)
        self.n_train_ = int(len(X))
        self.train_groups_ = sorted({g.rsplit("/", 1)[0] for g in groups.tolist()})
        return self

    def predict_layer(self, X: np.ndarray) -> np.ndarray:
        """(F, T_mask, 9) predicted correction layer."""
        return self.reg_.predict(X).reshape(len(X), -1, 9)

    def ood_score(self, X: np.ndarray) -> np.ndarray:
        """(F,) distance to the nearest prototype in standardized feature space (RMS per feature)."""
        if self.regressor == "rbf":
            return self.reg_.prototype_distance(X)
        Z = (X - self.reg_.mean_) / self.reg_.scale_ if hasattr(self.reg_, "mean_") else X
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
                "train_groups": self.train_groups_, "prototype_stride": self.prototype_stride_,
                **(extra_meta or {})}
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
        self = cls(meta["regressor"], meta["feature_set"], rotation_compensation=meta["rotation_compensation"],
                   prototype_stride=int(meta["prototype_stride"]))
        self.prototype_stride_ = int(meta["prototype_stride"])
        self.extractor_ = FeatureExtractor.from_arrays(arrays, meta)
        kind = regress.RBFNetwork if meta["regressor"] == "rbf" else regress.AffineRegressor
        self.reg_ = kind.from_arrays(arrays, prefix="reg_")
        if meta["regressor"] == "affine":
            self.ood_prototypes_ = arrays["ood_prototypes"]
        self.face_mask_ = arrays["face_mask"].astype(bool)
        self.params_ = meta["params"]
        self.topology_hash_ = meta["topology_hash"]
        self.n_train_ = meta["n_train"]
        self.train_groups_ = meta["train_groups"]
        self.meta_ = meta
        return self


# ------------------------------------------------------------------------------- correcting
def make_reconstructor(ctx: SubjectContext, mask: np.ndarray):
    from liplab.geometry import Reconstructor

    return Reconstructor(ctx.C0, ctx.model.faces, mask)


def correct_take(take, ctx: SubjectContext, cm: CorrectionModel, *, reconstructor=None, batch: int = 64):
    """Corrected meshes (F, V, 3, world), OOD score (F,), corrected flag (F,) of a take.

    Uses monocular inputs only: tracker output (C_f, pose) and contour maps. Untracked frames keep
    the tracker's mesh (flag False).
    """
    td = take_data(take, ctx, cm.extractor_, with_layer=False)
    C, poses, _ = canonical_tracker(take)
    rec = reconstructor or make_reconstructor(ctx, cm.face_mask_)
    out = C.copy()
    ood = np.full(len(C), np.nan)
    idx = np.flatnonzero(td.valid)
    for s in progress(range(0, len(idx), batch), desc=f"correct {take.name}", total=-(-len(idx) // batch),
                      unit="batch"):
        j = idx[s:s + batch]
        layer = cm.predict_layer(td.X[j])
        out[j] = rec.reconstruct(C[j], layer)
        ood[j] = cm.ood_score(td.X[j])
    return _apply(poses, out), ood, td.valid


# ------------------------------------------------------------------------------ stage helpers
def collect(ds, pairs, fx: FeatureExtractor, model: FaceModel, *, with_layer: bool = True,
            contexts: dict | None = None) -> list[TakeData]:
    """TakeData of (subject, take name) pairs, with a progress bar; subject contexts cached in ``contexts``."""
    contexts = {} if contexts is None else contexts
    out = []
    for sub, name in progress(pairs, desc="assemble", total=len(pairs), unit="take"):
        if sub.name not in contexts:
            contexts[sub.name] = load_subject_context(sub, model, need_correspondence=with_layer)
        out.append(take_data(sub.take(name), contexts[sub.name], fx, with_layer=with_layer))
    return out


def train(dataset, *, subjects: str | None, takes: str | None = "train_*", regressor: str = "rbf",
          feature_set: str = "combined", rotation_compensation: bool = False, sigma=None, lam=None,
          prototype_stride=None, out: str | Path, overwrite: bool = False, executor=None) -> tuple[CorrectionModel, dict]:
    """Train a correction model on the chosen takes and save it (`liplab train`)."""
    from liplab.io_utils import check_output_file
    check_output_file(out, overwrite=overwrite, what="model file")  # before the training, not after it
    from liplab.dataset.select import select_takes

    out = Path(out)
    if out.exists() and not overwrite:
        raise InputError(f"{out} already exists (use --overwrite to replace it)")
    ds, pairs = select_takes(dataset, subjects=subjects, takes=takes, kinds=("train",))
    model = load_face_model(ds.root)
    cm = CorrectionModel(regressor, feature_set, rotation_compensation=rotation_compensation,
                         sigmas=sigma, lambdas=lam, prototype_stride=prototype_stride)
    fx = cm.make_extractor(model)
    data = collect(ds, pairs, fx, model)
    missing = [f"{d.subject}/{d.take}" for d in data if d.Y is None]
    if missing:
        raise InputError(f"takes without ground truth cannot train: {', '.join(missing)}")
    cm.fit(data, model, fx, executor=executor)
    cm.save(out, overwrite=overwrite, extra_meta={"dataset": str(ds.root), "takes": [f"{s.name}/{t}" for s, t in pairs]})
    info = {"frames": cm.n_train_, "takes": len(pairs), "params": cm.params_, "features": fx.n_features}
    return cm, info


def correct(dataset, *, model_path: str | Path, subjects: str | None = None, takes: str | None = None,
            name: str | None = None, overwrite: bool = False, executor=None) -> list[dict]:
    """Correct the chosen takes with a trained model and write ``Corrected/<name>`` (`liplab correct`).

    ``executor`` (:class:`liplab.parallel.Executor` on a cluster): one task per take
    (:func:`correct_take_task`); same results, in the same order.
    """
    from liplab.dataset.select import select_takes

    ds, pairs = select_takes(dataset, subjects=subjects, takes=takes)
    model = load_face_model(ds.root)
    cm = CorrectionModel.load(model_path, model=model)
    name = name or Path(model_path).stem.replace("-", "_").replace(".", "_")
    which = f"Corrected/{name}"
    if executor is not None and executor.distributed:
        return _correct_on_executor(executor, ds, pairs, model_path, name, overwrite)
    results, recs = [], {}
    for sub, tname in pairs:
        take = sub.take(tname)
        if which in take.meshes() and not overwrite:
            raise InputError(f"take {sub.name}/{tname} already has {which} (use --overwrite to replace it)")
        ctx = load_subject_context(sub, model, need_correspondence=False)
        if sub.name not in recs:
            recs[sub.name] = make_reconstructor(ctx, cm.face_mask_)
        V, ood, ok = correct_take(take, ctx, cm, reconstructor=recs[sub.name])
        take.write_mesh(which, V.astype(np.float32), model.faces, overwrite=True)
        take.write_frame_data(which, "ood", np.nan_to_num(ood, nan=-1.0).astype(np.float32))
        take.write_frame_data(which, "corrected", ok.astype(np.uint8))
        take.write_attribute(which, "model", str(Path(model_path).name))
        take.save()
        results.append({"subject": sub.name, "take": tname, "frames": len(V), "corrected": int(ok.sum()),
                        "ood_mean": float(np.nanmean(ood)) if ok.any() else float("nan"), "path": str(take.path)})
    return results


def correct_take_task(root: str, model_path: str, subject: str, take: str, name: str, overwrite: bool) -> dict:
    """Worker task: :func:`correct` of one take (opens the dataset and the model itself, writes the take
    atomically); returns its result dict."""
    return correct(Path(root) / subject / take, model_path=model_path, name=name, overwrite=overwrite)[0]


def _correct_on_executor(executor, ds, pairs, model_path, name: str, overwrite: bool) -> list[dict]:
    from liplab.parallel import Task, remove_stale_temporaries

    which = f"Corrected/{name}"
    todo = []
    for sub, tname in pairs:      # refuse before anything is written, like the in-process run does per take
        take = sub.take(tname)
        if which in take.meshes() and not overwrite:
            raise InputError(f"take {sub.name}/{tname} already has {which} (use --overwrite to replace it)")
        todo.append((sub.name, tname, take.num_frames))
    order = sorted(range(len(todo)), key=lambda i: -todo[i][2])       # longest takes first
    mp = str(Path(model_path).resolve())
    tasks = [Task(correct_take_task, (str(ds.root), mp, todo[i][0], todo[i][1], name, overwrite),
                  f"{todo[i][0]}/{todo[i][1]} frames 0-{max(todo[i][2] - 1, 0)}") for i in order]
    try:
        res = executor.run(tasks, desc="correct")
    finally:
        for s in dict.fromkeys(s for s, _, _ in todo):
            remove_stale_temporaries(ds.root / s)     # left by a worker killed while writing
    results = [None] * len(todo)
    for i, r in zip(order, res):
        results[i] = r
    return results
