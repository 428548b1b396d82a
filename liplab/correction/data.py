"""Training and test data of the correction (§4.2, §5.1): per subject and per take, from the dataset.

Per subject (:class:`SubjectContext`): the tracker's identity and neutral ``C_0`` (model space),
the §4.1 registration of the tracked reference frame onto the HQ reference (an embedding of
every tracker vertex on the HQ surface and the model→world similarity), and the resampled HQ
reference ``Ĥ_ref``. Per take:

* canonical tracked shapes ``C_f`` = the tracked mesh with its estimated pose removed (model space);
* canonical truth ``Ĥ_f`` = the HQ mesh resampled through the embedding, rigidly aligned to
  ``Ĥ_ref`` on the stable (skull-attached) vertices, mapped to model space;
* the correction layer ``y_f`` = 9 scalars per mouth-mask triangle of ``F_Ĥf F_Cf^-1`` (eq. 1);
* the features ``f`` (:mod:`liplab.correction.model`) from ``C_f`` and the contour maps only;
  optionally centred on the subject: minus the subject's *feature centre*, the median of its raw
  features over its centre takes (:func:`centre_takes`; monocular inputs only, no truth). Like a
  per-speaker mean normalization in speech recognition, it removes what is constant for a person
  (lip thickness in the image, the tracker's person-specific expression bias), so a regressor
  trained on other people transfers to a new one (the GR regressor).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from liplab.errors import InputError
from liplab.features import inter_ocular
from liplab.geometry.poses import apply_pose, invert_pose, rigid_pose
from liplab.log import progress
from liplab.tracking.model import FaceModel

MONO = "mono"


# ------------------------------------------------------------------------------- tracker model
def load_face_model(dataset_root: str | Path) -> FaceModel:
    """The tracker's linear model of a dataset (``<root>/tracker/model.npz``)."""
    return FaceModel.for_dataset(dataset_root)


def face_mask(model: FaceModel) -> np.ndarray:
    """(T,) bool: mouth-mask triangles (all three vertices in the mouth region) — the correction layer."""
    return model.mouth_vertices[model.faces].all(axis=1)


def stable_vertices(model: FaceModel, frac: float = 0.05) -> np.ndarray:
    """(V,) bool: the model's skull-attached vertices (:meth:`FaceModel.stable_vertices`)."""
    return model.stable_vertices(frac)


def neutral_shape(model: FaceModel, alpha: np.ndarray) -> np.ndarray:
    """(V, 3) the model's neutral (all expression weights 0) with identity ``alpha``."""
    return model.shape(alpha, np.zeros(model.n_blendshapes))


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
    #: feature centres (M,) of this subject, by extractor configuration (:func:`feature_centre`)
    centres: dict = field(default_factory=dict)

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
    return apply_pose(invert_pose(poses), C_world), poses, tracked


def canonical_truth(take, ctx: SubjectContext) -> np.ndarray:
    """Ĥ_f in model space (F, V, 3): resampled HQ truth, rigidly aligned to Ĥ_ref on stable vertices."""
    from liplab.geometry import Embedding, resample

    if "GroundTruth" not in take.meshes():
        raise InputError(f"take {take.name} has no ground truth (HQ) mesh")
    H = take.read_mesh("GroundTruth").astype(np.float64)
    Hh = resample(H, ctx.hq_faces, Embedding(ctx.tri, ctx.bary))
    stable = stable_vertices(ctx.model)
    M = rigid_pose(Hh[:, stable], np.broadcast_to(ctx.H_ref_hat[stable], Hh[:, stable].shape))
    aligned = apply_pose(M, Hh)
    return apply_pose(invert_pose(ctx.model_to_world), aligned)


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


# ---------------------------------------------------------------------------- training data
@dataclass
class TakeData:
    subject: str
    take: str
    X: np.ndarray               # (F, M) features (rows of untracked frames are NaN)
    Y: np.ndarray | None        # (F, 9 T_mask) correction layer (None without truth)
    valid: np.ndarray           # (F,) usable frames (tracked, finite features)
    categories: list[str] = field(default_factory=list)


def raw_features(take, ctx: SubjectContext, fx, C=None, poses=None, tracked=None) -> tuple[np.ndarray, np.ndarray]:
    """(F, M) uncentred features of a take (NaN rows where not usable) and the (F,) usable flags."""
    if C is None:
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
    return X, valid


def centre_takes(subject) -> list[str]:
    """The takes a subject's feature centre is measured on: its training takes when the dataset's
    manifest gives it any (every trained subject then has the same mix of phenomena), else every
    take except the reference capture and detector-calibration takes."""
    man = subject.dataset.manifest()
    names = [t for _, t in man.takes_with("train", [subject.name])]
    if names:
        return names
    skip = {"reference", "calibration"}
    return [t for t in subject.takes()
            if t != "reference" and getattr(man.takes.get((subject.name, t)), "role", None) not in skip]


def feature_centre(subject, ctx: SubjectContext, fx, known: dict | None = None) -> np.ndarray:
    """(M,) the subject's feature centre for extractor ``fx``: the median of its raw features over
    the usable frames of :func:`centre_takes` (cached in ``ctx.centres``). Monocular inputs only.
    ``known``: {take name: (X, valid)} raw features already computed (not computed again)."""
    key = fx.centre_key
    if key not in ctx.centres:
        names = centre_takes(subject)
        known = known or {}
        rows = [X[v] for X, v in (known[t] if t in known else raw_features(subject.take(t), ctx, fx) for t in names)]
        X = np.concatenate(rows) if rows else np.zeros((0, fx.n_features))
        if len(X) == 0:
            raise InputError(f"subject {subject.name}: no tracked frames to centre the features on "
                             f"(centre takes: {', '.join(names) or 'none'}); track its takes first")
        ctx.centres[key] = np.median(X, axis=0)
    return ctx.centres[key]


def correction_targets(take, ctx: SubjectContext, C: np.ndarray | None = None) -> np.ndarray:
    """(F, 9 T_mask) float32: the correction layer of a take's truth (eq. 1), from its canonical tracked
    shapes ``C`` (read from the take when None) to its canonical truth."""
    from liplab.geometry import correction_layer

    if not ctx.has_correspondence:
        raise InputError(f"subject {ctx.name} has no tracker↔HQ correspondence (run `liplab correspond` first)")
    if C is None:
        C, _, _ = canonical_tracker(take)
    H = canonical_truth(take, ctx)
    return correction_layer(C, H, ctx.model.faces, face_mask(ctx.model)).reshape(len(C), -1).astype(np.float32)


def take_data(take, ctx: SubjectContext, fx, *, with_layer: bool = True,
              reconstructor=None) -> TakeData:
    """Features (and the correction layer when the take has a truth) of one take; ``fx`` is a fitted
    :class:`liplab.correction.model.FeatureExtractor` (that module imports this one); with
    ``fx.centre == "subject"`` minus the subject's :func:`feature_centre`."""
    C, poses, tracked = canonical_tracker(take)
    X, valid = raw_features(take, ctx, fx, C, poses, tracked)
    if fx.centre == "subject":
        if take.subject is None:
            raise InputError(f"take {take.name}: subject-centred features need the take's subject (open it "
                             "through its dataset)")
        X = X - feature_centre(take.subject, ctx, fx)
    Y = correction_targets(take, ctx, C) if with_layer else None
    return TakeData(ctx.name, take.name, X, Y, valid, take.categories() or [""] * len(C))


def collect(ds, pairs, fx, model: FaceModel, *, with_layer: bool = True,
            contexts: dict | None = None) -> list[TakeData]:
    """TakeData of (subject, take name) pairs, with a progress bar; subject contexts cached in ``contexts``."""
    contexts = {} if contexts is None else contexts
    out = []
    for sub, name in progress(pairs, desc="assemble", total=len(pairs), unit="take"):
        if sub.name not in contexts:
            contexts[sub.name] = load_subject_context(sub, model, need_correspondence=with_layer)
        out.append(take_data(sub.take(name), contexts[sub.name], fx, with_layer=with_layer))
    return out


