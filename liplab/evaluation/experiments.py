"""The paper's experiments on a dataset: which models to train, which takes to correct, per-frame errors.

Regressor types (paper §6): **PS** person-specific (trained and tested on one subject, disjoint
takes), **MS** multi-person (trained on the training subjects, tested on any of them), **GR**
generalization (the test subject left out of training; for subjects never trained on, the GR
model trained on every training subject). GR models centre the features on each subject
(:func:`liplab.correction.data.feature_centre`), so what is constant for a person does not have to
transfer, and shrink their prediction toward the tracker (:data:`liplab.correction.model.GENERIC_SHRINKAGE`);
PS and MS, which see the test subject in training, use the raw features and their full prediction. Models are
cached under ``<dataset>/models/<name>.npz`` with a key of their recipe, the dataset's provenance
and the code, so a rerun trains only what changed.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from liplab.errors import InputError
from liplab.log import log, warn


@dataclass(frozen=True)
class ModelSpec:
    name: str
    regressor: str = "rbf"
    feature_set: str = "combined"
    subjects: tuple = ()
    rotation_compensation: bool = False
    centre: str = "none"
    #: share of each training take's clips used (the learning curve); 1.0 = all of them
    fraction: float = 1.0
    #: the model's ``shrinkage`` (:class:`liplab.correction.CorrectionModel`); 1.0 = its full prediction
    shrinkage: float = 1.0

    def key(self, ds_key: str, code_key: str) -> str:
        d = asdict(self)
        for k in ("fraction", "shrinkage"):     # a default keeps the key it had before the field existed
            if d[k] == 1.0:
                del d[k]
        return hashlib.sha256(json.dumps([d, ds_key, code_key], sort_keys=True).encode()).hexdigest()[:16]


def subsample_clips(data: list, fraction: float, clip_frames: int = 10) -> list:
    """``data`` (TakeData) keeping ``fraction`` of each take's segments of ``clip_frames`` consecutive
    frames (rounded half up, at least one), whole segments in time order. The segments are a seeded
    permutation of the take's (seeded by subject and take name), so a smaller fraction's segments are
    a subset of a larger one's. Segments of 10 frames make 25/50/75% exact on 40-frame takes."""
    import zlib

    if not 0.0 < fraction <= 1.0:
        raise InputError(f"training fraction must be in (0, 1], got {fraction}")
    if fraction == 1.0:
        return data
    out = []
    for d in data:
        n = len(d.X)
        clips = -(-n // clip_frames)
        rng = np.random.default_rng(zlib.crc32(f"{d.subject}/{d.take}".encode()))
        keep = np.sort(rng.permutation(clips)[:max(1, int(np.floor(fraction * clips + 0.5)))])
        rows = np.flatnonzero(np.isin(np.arange(n) // clip_frames, keep))
        out.append(dataclasses.replace(d, X=d.X[rows], Y=None if d.Y is None else d.Y[rows], valid=d.valid[rows],
                                       categories=[d.categories[i] for i in rows] if d.categories else []))
    return out


def load_true_embedding(ds, n_vertices: int):
    """The world's true embedding of the tracker vertices on the HQ topology
    (``truth/correspondence.npz`` of a synthetic dataset), or None. Evaluation only."""
    from liplab.geometry import Embedding
    from liplab.tracking.evaluate import load_correspondence

    if not (Path(ds.root) / "truth" / "correspondence.npz").is_file():
        return None
    tri, bary = load_correspondence(ds.root, n_vertices)
    return Embedding(tri, bary)


def train_subjects(ds) -> list[str]:
    """Subjects that may be trained on (the manifest's trainable subjects) and have training takes."""
    man = ds.manifest()
    with_takes = {s for s, _ in man.takes_with("train")}
    return [s for s in man.trainable_subjects() if s in with_takes]


def role_takes(ds, role: str, subjects=None) -> list[tuple[str, str]]:
    """(subject, take) of a role (reference, train, test, outdoor, calibration), in dataset order."""
    return ds.manifest().takes_with(role, subjects)


def standard_specs(ds, *, regressor="rbf", feature_set="combined") -> dict[str, ModelSpec]:
    """PS per training subject, MS on all training subjects, GR leaving each one out (subject-centred
    features, prediction shrunk by :data:`~liplab.correction.model.GENERIC_SHRINKAGE`) and ``gr:all``
    (GR on every training subject: the GR model of subjects never trained on)."""
    from liplab.correction.model import GENERIC_SHRINKAGE

    subs = train_subjects(ds)
    if not subs:
        raise InputError(f"{ds.root}: no trainable subject has training takes (role train in the manifest)")
    specs = {"ms": ModelSpec(f"ms_{regressor}_{feature_set}", regressor, feature_set, tuple(subs))}
    for s in subs:
        specs[f"ps:{s}"] = ModelSpec(f"ps_{s}_{regressor}_{feature_set}", regressor, feature_set, (s,))
        others = tuple(x for x in subs if x != s)
        if others:
            specs[f"gr:{s}"] = ModelSpec(f"gr_no{s}_{regressor}_{feature_set}", regressor, feature_set, others,
                                         centre="subject", shrinkage=GENERIC_SHRINKAGE)
    specs["gr:all"] = ModelSpec(f"gr_all_{regressor}_{feature_set}", regressor, feature_set, tuple(subs),
                                centre="subject", shrinkage=GENERIC_SHRINKAGE)
    return specs


def _cached_model(path: Path, key: str, face_model):
    """The CorrectionModel cached at ``path`` when its ``cache_key`` is ``key``, else None. The key is
    read first without the arrays, so a stale model costs no read of its ~150 MB of weights and a
    valid one is read once. (Keeping models in memory across the per-take worker tasks was tried:
    it saved no measurable time, and the paper run with it peaked at 8.3 GiB, 7.5 before.)"""
    from liplab.correction import CorrectionModel
    from liplab.modelio import model_meta

    meta = model_meta(path)
    if meta is None or meta.get("cache_key") != key:
        return None
    try:
        return CorrectionModel.load(path, model=face_model)
    except InputError:
        return None


#: the code a trained model depends on: the import closure of the correction package
MODEL_CODE = ("liplab.correction",)


def dataset_key(ds) -> str:
    prov = ds.provenance or {}
    return hashlib.sha256(json.dumps({k: prov.get(k) for k in ("recipe", "profile", "seed", "frames", "liplab_version")},
                                     sort_keys=True, default=str).encode()).hexdigest()[:16]


class Experiment:
    """Trains (or reuses) models and corrects test takes on one dataset, with cached per-take features."""

    def __init__(self, ds, *, models_dir: Path | None = None, force: bool = False, executor=None,
                 metric: str = "auto"):
        """``executor``: a :class:`liplab.parallel.Executor`; on a cluster, the protocols evaluate one
        take per task and the λ/σ cross-validation runs its (fold, σ) pairs as tasks. ``metric``:
        the primary metric (``auto``: true correspondence when the dataset knows it, else surface)."""
        from liplab.correction import load_face_model

        self.ds = ds
        self.executor = executor
        self.model = load_face_model(ds.root)
        self.models_dir = Path(models_dir or ds.root / "models")
        self.models_dir.mkdir(exist_ok=True)
        self.force = force
        self.contexts: dict = {}
        self._train_data: dict = {}
        self._test_data: dict = {}
        self._models: dict = {}
        self._recs: dict = {}
        self.ds_key = dataset_key(ds)
        from liplab.codekeys import code_key

        self.code_key = code_key(*MODEL_CODE)
        self.true_embedding = load_true_embedding(ds, self.model.n_vertices)
        if metric not in ("auto", "true", "surface"):
            raise InputError(f"unknown primary metric {metric!r}; use auto, true or surface")
        if metric == "true" and self.true_embedding is None:
            warn(f"{ds.root} has no known correspondence (truth/correspondence.npz): "
                 "the true-correspondence metric falls back to the surface distance")
        #: "true" on data with a known correspondence (synthetic), else "surface"
        self.primary_metric = "surface" if metric == "surface" or self.true_embedding is None else "true"

    # ------------------------------------------------------------------ data
    def _extractor(self, feature_set: str, rotation_compensation: bool, centre: str = "none"):
        from liplab.correction import FeatureExtractor

        return FeatureExtractor(feature_set, rotation_compensation, centre=centre).fit(self.model)

    def _centre(self, subject: str, fx) -> np.ndarray:
        """The subject's feature centre for ``fx`` (in its context), from the model cache
        (``<models>/feature_centres/``, keyed by the dataset, the code and the extractor) or computed
        (from the raw training features already assembled, when they are) and stored there: worker
        tasks then do not recompute it from the subject's centre takes."""
        from liplab.correction import feature_centre, load_subject_context
        from liplab.io_utils import atomic_path

        ctx = self.contexts.get(subject)
        if ctx is None:
            ctx = self.contexts[subject] = load_subject_context(self.ds.subject(subject), self.model,
                                                                need_correspondence=False)
        if fx.centre_key in ctx.centres:
            return ctx.centres[fx.centre_key]
        k = hashlib.sha1(json.dumps([subject, list(fx.centre_key), self.ds_key, self.code_key]).encode()).hexdigest()[:20]
        f = self.models_dir / "feature_centres" / f"{subject}_{k}.npy"
        if f.is_file():
            try:
                ctx.centres[fx.centre_key] = np.load(f, allow_pickle=False)
                return ctx.centres[fx.centre_key]
            except (OSError, ValueError):
                pass
        raw = self._train_data.get((subject, fx.feature_set, fx.rotation_compensation, "none"), [])
        c = feature_centre(self.ds.subject(subject), ctx, fx, known={d.take: (d.X, d.valid) for d in raw})
        f.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(f) as tmp:
            np.save(tmp, c, allow_pickle=False)
        return c

    def _centred(self, subject: str, data: list, feature_set: str, rc: bool, centre: str) -> list:
        """``data`` (raw-feature TakeData of one subject) with the features centred as ``centre`` says:
        the same arrays :func:`liplab.correction.take_data` gives with a centring extractor, without
        computing the features and layers a second time."""
        if centre == "none":
            return data
        c = self._centre(subject, self._extractor(feature_set, rc, centre))
        return [dataclasses.replace(d, X=d.X - c) for d in data]

    def train_data(self, subject: str, feature_set: str, rc: bool = False, centre: str = "none"):
        key = (subject, feature_set, rc, centre)
        if key not in self._train_data:
            if centre != "none":
                raw = self.train_data(subject, feature_set, rc)
                self._train_data[key] = self._centred(subject, raw, feature_set, rc, centre)
                return self._train_data[key]
            from liplab.correction import collect

            sub = self.ds.subject(subject)
            pairs = [(sub, t) for _, t in role_takes(self.ds, "train", [subject])]
            self._train_data[key] = collect(self.ds, pairs, self._extractor(feature_set, rc), self.model,
                                            contexts=self.contexts)
        return self._train_data[key]

    def test_data(self, subject: str, take: str, feature_set: str, rc: bool = False, *, with_layer: bool = True,
                  centre: str = "none"):
        """TakeData of a test take (cached per take and extractor). ``with_layer``: with the correction
        layer of its truth (``Y``), when it has one; correcting a take needs only the features, so an
        entry cached without its layer gets it added when a caller asks for it."""
        key = (subject, take, feature_set, rc, centre)
        td = self._test_data.get(key)
        if td is not None and (td.Y is not None or not with_layer):
            return td
        if centre != "none":
            raw = self.test_data(subject, take, feature_set, rc, with_layer=with_layer)
            self._test_data[key] = self._centred(subject, [raw], feature_set, rc, centre)[0]
            return self._test_data[key]
        from liplab.correction import collect, correction_targets

        sub = self.ds.subject(subject)
        tk = sub.take(take)
        has_truth = "GroundTruth" in tk.meshes()
        if td is not None:                      # features cached; the layer is asked for now
            if has_truth:
                td = self._test_data[key] = dataclasses.replace(td, Y=correction_targets(tk, self.contexts[subject]))
            return td
        self._test_data[key] = collect(self.ds, [(sub, take)], self._extractor(feature_set, rc), self.model,
                                       with_layer=with_layer and has_truth, contexts=self.contexts)[0]
        return self._test_data[key]

    # ---------------------------------------------------------------- models
    def get_model(self, spec: ModelSpec):
        from liplab.correction import CorrectionModel, LayerSearchCV

        if spec.name in self._models:
            return self._models[spec.name]
        path = self.models_dir / f"{spec.name}.npz"
        key = spec.key(self.ds_key, self.code_key)
        if path.exists() and not self.force:
            cm = _cached_model(path, key, self.model)
            if cm is not None:
                self._models[spec.name] = cm
                return cm
        data = subsample_clips([d for s in spec.subjects
                                for d in self.train_data(s, spec.feature_set, spec.rotation_compensation, spec.centre)],
                               spec.fraction)
        est = CorrectionModel(spec.regressor, spec.feature_set, rotation_compensation=spec.rotation_compensation,
                              centre=spec.centre, shrinkage=spec.shrinkage)
        search = LayerSearchCV(est).fit(data, self.model,
                                        self._extractor(spec.feature_set, spec.rotation_compensation, spec.centre),
                                        executor=self.executor)
        cm = search.best_estimator_
        cm.save(path, overwrite=True, extra_meta={"cache_key": key, "spec": asdict(spec), "dataset": str(self.ds.root)})
        if search.cv_results_ is not None:
            search.cv_results_.to_csv(self.models_dir / f"{spec.name}_cv.csv", index=False)
        log(f"trained {spec.name} on {cm.n_train_} frames ({', '.join(f'{k} = {v:g}' for k, v in cm.params_.items())})"
            f"; wrote {path}")
        self._models[spec.name] = cm
        return cm

    def cv_table(self, spec: ModelSpec) -> pd.DataFrame | None:
        p = self.models_dir / f"{spec.name}_cv.csv"
        self.get_model(spec)
        return pd.read_csv(p) if p.exists() else None

    # --------------------------------------------------------------- correct
    def reconstructor(self, ctx, mask: np.ndarray):
        """The prefactored reconstruction of a subject's tracker neutral for a layer mask (cached)."""
        from liplab.correction import make_reconstructor

        key = (ctx.name, hashlib.sha1(np.packbits(mask).tobytes()).hexdigest())
        if key not in self._recs:
            self._recs[key] = make_reconstructor(ctx, mask)
        return self._recs[key]

    def corrected(self, spec: ModelSpec, subject: str, take: str, *, write: bool = False) -> np.ndarray:
        """Corrected world meshes (F, V, 3) of a test take (untracked frames keep the tracker's mesh);
        ``write``: also store them in the take, as `liplab correct` does."""
        from liplab.correction import canonical_tracker, corrected_meshes, write_corrected

        cm = self.get_model(spec)
        td = self.test_data(subject, take, spec.feature_set, spec.rotation_compensation, with_layer=False,
                            centre=spec.centre)
        tk = self.ds.subject(subject).take(take)
        C, poses, _ = canonical_tracker(tk)
        rec = self.reconstructor(self.contexts[subject], cm.face_mask_)
        V, ood = corrected_meshes(C, poses, td.X, td.valid, cm, rec, label=f"correct {subject}/{take}")
        if write:
            write_corrected(tk, spec.name, V, ood, td.valid, self.model.faces, spec.name)
        return V


def test_takes(ds, subjects, pattern: str | None = None, *, role: str = "test") -> list[tuple[str, str]]:
    """(subject, take) of the ``role`` takes (default: test) of ``subjects``, optionally narrowed
    by a take-name ``pattern``."""
    import fnmatch

    for s in subjects:
        if s not in ds.subjects():
            raise InputError(f"the dataset has no subject {s}; it has {', '.join(ds.subjects())}")
    return [(s, t) for s, t in role_takes(ds, role, subjects)
            if pattern is None or fnmatch.fnmatchcase(t, pattern)]


METRIC_LABELS = {
    "true": "true correspondence",
    "surface": "surface distance",
    "registration": "registration-based (paper's protocol)",
}
#: per-frame error columns (cm) of each metric
METRIC_COLUMNS = {"true": "true_cm", "surface": "surface_cm", "registration": "registration_cm"}


def _surface_errors_cached(exp: Experiment, meshes: dict, H: np.ndarray, hq_faces: np.ndarray) -> dict:
    """Surface errors (F,) per method; the slow ICP + ray casting runs only for meshes not measured
    before: the cache (``<models>/surface_errors/``) is keyed by the bytes of the meshes, the HQ frames,
    the masks and the metric's code, so a cached value is exactly what a recomputation gives (the
    protocols measure the same Base and MS meshes several times)."""
    from liplab.evaluation.metrics import surface_errors
    from liplab.io_utils import atomic_path
    from liplab.codekeys import code_key as closure_key

    m = exp.model
    h = hashlib.sha1()
    for a in (H, hq_faces, m.mouth_vertices, m.lip_vertices):
        h.update(np.ascontiguousarray(a).tobytes())
    h.update(closure_key("liplab.evaluation.metrics").encode())
    base = h.hexdigest()
    cache = Path(exp.models_dir) / "surface_errors"
    keys = {meth: hashlib.sha1((base + hashlib.sha1(np.ascontiguousarray(V, np.float64).tobytes()).hexdigest())
                               .encode()).hexdigest()[:24] for meth, V in meshes.items()}
    out, todo = {}, []
    for meth, k in keys.items():
        f = cache / f"{k}.npy"
        if f.is_file():
            try:
                out[meth] = np.load(f, allow_pickle=False)
                continue
            except (OSError, ValueError):
                pass
        todo.append(meth)
    if todo:        # every method against the same HQ frames: one BVH per frame for all of them
        cache.mkdir(parents=True, exist_ok=True)
        for meth, e in zip(todo, surface_errors([meshes[t] for t in todo], H, hq_faces, m.mouth_vertices,
                                                m.lip_vertices)):
            out[meth] = e
            with atomic_path(cache / f"{keys[meth]}.npy") as tmp:
                np.save(tmp, e, allow_pickle=False)
    return out


def frame_errors(exp: Experiment, subject: str, take: str, meshes: dict[str, np.ndarray], *,
                 surface: bool = True) -> pd.DataFrame:
    """Per-frame lip-region errors (cm) of several methods' world meshes on one take, in every metric.

    Columns ``true_cm`` (against the truth resampled through the world's known correspondence, when
    the dataset has one), ``surface_cm`` (distance to the HQ surface, no correspondence; computed
    when ``surface``), ``registration_cm`` (through liplab's own §4.1 embedding — what the training
    targets are built through, so only for comparison with the paper) and ``error_cm``: the primary
    metric of the experiment (:attr:`Experiment.primary_metric`).
    """
    from liplab.evaluation.metrics import lip_error
    from liplab.geometry import Embedding, resample

    tk = exp.ds.subject(subject).take(take)
    ctx = exp.contexts.get(subject)
    if ctx is None:
        from liplab.correction import load_subject_context

        ctx = exp.contexts[subject] = load_subject_context(exp.ds.subject(subject), exp.model,
                                                           need_correspondence=False)
    H = tk.read_mesh("GroundTruth").astype(np.float64)
    hq_faces = tk.read_faces("GroundTruth").astype(np.int64)
    m = exp.model
    n = len(H)
    cats = tk.categories() or ["?"] * n
    try:
        tracked = tk.read_frame_data("Tracker/Coarse", "tracked").astype(bool).reshape(-1)
    except InputError:
        tracked = np.ones(n, bool)
    nan = np.full(n, np.nan)
    truth = {}
    if exp.true_embedding is not None:
        truth["true"] = resample(H, hq_faces, exp.true_embedding)
    if ctx.has_correspondence:
        truth["registration"] = resample(H, hq_faces, Embedding(ctx.tri, ctx.bary))
    errs = {k: {} for k in METRIC_COLUMNS}
    for metric, Hh in truth.items():
        for method, V in meshes.items():
            errs[metric][method] = lip_error(V, Hh, m.mouth_vertices, m.lip_vertices)
    need_surface = surface or exp.primary_metric == "surface"
    if need_surface:
        errs["surface"] = _surface_errors_cached(exp, meshes, H, hq_faces)
    rows = []
    for method, V in meshes.items():
        cols = {METRIC_COLUMNS[k]: errs[k].get(method, nan) for k in METRIC_COLUMNS}
        cols["error_cm"] = cols[METRIC_COLUMNS[exp.primary_metric]]
        for f in range(len(V)):
            rows.append({"subject": subject, "take": take, "frame": f, "category": cats[f], "tracked": bool(tracked[f]),
                         "method": method, **{k: float(v[f]) for k, v in cols.items()}})
    return pd.DataFrame(rows)
