"""The correction stages: `liplab train` (fit a model on training takes) and `liplab correct`
(apply it to takes from monocular inputs only: tracker output and contour maps).

"Correct a take and write it" exists once: :func:`corrected_meshes` computes, :func:`write_corrected`
writes ``/Take/Tracker/Corrected/<name>`` (mesh, per-frame OOD score and corrected flag, the model's
name); :func:`correct` and the evaluation protocols both go through them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from liplab.correction.data import (SubjectContext, canonical_tracker, collect, load_face_model,
                                    load_subject_context, take_data)
from liplab.correction.model import CorrectionModel, LayerSearchCV
from liplab.errors import InputError
from liplab.geometry.poses import apply_pose
from liplab.log import progress

BATCH = 64      # frames per reconstruction batch (memory)


def make_reconstructor(ctx: SubjectContext, mask: np.ndarray):
    """The prefactored Poisson reconstruction of a subject's tracker neutral for a layer mask."""
    from liplab.geometry import Reconstructor

    return Reconstructor(ctx.C0, ctx.model.faces, mask)


def corrected_meshes(C: np.ndarray, poses: np.ndarray, X: np.ndarray, valid: np.ndarray, cm: CorrectionModel,
                     reconstructor, *, label: str = "correct", smooth=None, fallback: float | None = None,
                     fps: float = 30.0, return_weights: bool = False):
    """World meshes (F, V, 3) and OOD scores (F,) (NaN where not corrected) of canonical tracked
    shapes ``C`` (F, V, 3) with poses (F, 4, 4) and features ``X`` (F, M); frames not ``valid``
    keep the tracker's mesh.

    ``smooth``: a :class:`liplab.correction.temporal.Smoother` (None: none) over the runs of valid
    frames (``fps``: the take's frame rate, for the one-euro filter); ``fallback``: an OOD threshold
    above which the layer is blended back toward Base (:func:`~liplab.correction.temporal.fallback_weights`).
    The OOD score is always that of the unsmoothed features. ``return_weights``: also the (F,) weight
    of the predicted layer (1 = full correction, 0 = Base)."""
    from liplab.correction import temporal

    out = C.copy()
    ood = np.full(len(C), np.nan)
    weights = np.ones(len(C))
    idx = np.flatnonzero(valid)
    sm = smooth if smooth is not None else temporal.Smoother()
    Xp = sm.apply(X, valid, fps) if sm.on == "features" else X
    layers = None
    if sm.active and sm.on == "layer" and idx.size:        # the whole take's layers, then the filter
        layers = np.zeros((len(C), *cm.predict_layer(X[idx[:1]]).shape[1:]))
        for s in range(0, len(idx), BATCH):
            layers[idx[s:s + BATCH]] = cm.predict_layer(X[idx[s:s + BATCH]])
        layers = sm.apply(layers, valid, fps)
    for s in progress(range(0, len(idx), BATCH), desc=label, total=-(-len(idx) // BATCH), unit="batch"):
        j = idx[s:s + BATCH]
        y = layers[j] if layers is not None else cm.predict_layer(Xp[j])
        ood[j] = cm.ood_score(X[j])
        if fallback is not None:
            weights[j] = temporal.fallback_weights(ood[j], fallback)
            y = temporal.blend_to_base(y, weights[j])
        out[j] = reconstructor.reconstruct(C[j], y)
    if sm.active and sm.on == "mesh":
        out = sm.apply(out, valid, fps)
    V = apply_pose(poses, out)
    return (V, ood, weights) if return_weights else (V, ood)


def resolve_temporal(cm: CorrectionModel, smooth="none", ood_fallback="none"):
    """The smoother and the fallback threshold of ``--smooth`` / ``--ood-fallback`` values for a
    model: ``auto`` is the model's own cross-validated choice (``temporal`` in its file, written by
    `liplab train`; none when the file has no choice)."""
    from liplab.correction import temporal

    sm, fb = temporal.parse_smooth(smooth), temporal.parse_fallback(ood_fallback)
    choice = (getattr(cm, "meta_", None) or {}).get("temporal") or {}
    if sm == "auto":
        sm = temporal.parse_smooth(choice.get("smooth", "none"))
    if fb == "auto":
        fb = choice.get("ood_fallback")
        fb = None if fb is None else float(fb)
    return sm, fb


def correct_take(take, ctx: SubjectContext, cm: CorrectionModel, *, reconstructor=None, smooth=None,
                 fallback: float | None = None):
    """Corrected meshes (F, V, 3, world), OOD score (F,), corrected flag (F,) of a take."""
    td = take_data(take, ctx, cm.extractor_, with_layer=False)
    C, poses, _ = canonical_tracker(take)
    V, ood = corrected_meshes(C, poses, td.X, td.valid, cm, reconstructor or make_reconstructor(ctx, cm.face_mask_),
                              label=f"correct {take.name}", smooth=smooth, fallback=fallback, fps=take.fps)
    return V, ood, td.valid


def write_corrected(take, name: str, V: np.ndarray, ood: np.ndarray, corrected: np.ndarray, faces: np.ndarray,
                    model_label: str, attributes: dict | None = None) -> None:
    """Write a take's corrected meshes as ``Tracker/Corrected/<name>`` (one atomic save of the take)."""
    which = f"Corrected/{name}"
    prim = f"Tracker/Corrected/{name}"
    take.write_mesh(which, np.asarray(V, np.float32), faces, overwrite=True)
    take.write_frame_data(prim, "ood", np.nan_to_num(ood, nan=-1.0).astype(np.float32))
    take.write_frame_data(prim, "corrected", np.asarray(corrected).astype(np.uint8))
    take.write_attribute(prim, "model", str(model_label))
    for k, v in (attributes or {}).items():
        take.write_attribute(prim, k, str(v))
    take.save()


def train(dataset, *, subjects: str | None, takes: str | None = "train_*", regressor: str = "rbf",
          feature_set: str = "combined", rotation_compensation: bool = False, centre: str = "none",
          shrinkage: float = 1.0, sigma=None, lam=None, prototype_stride=None, out: str | Path,
          overwrite: bool = False, executor=None, temporal_cv: bool = True) -> tuple[CorrectionModel, dict]:
    """Train a correction model on the chosen takes and save it (`liplab train`); the grids
    ``sigma``/``lam``/``prototype_stride`` (None: the defaults, one value: fixed) go to
    :class:`LayerSearchCV`. ``temporal_cv``: also choose the temporal smoother and the OOD fallback
    threshold by cross-validation on the same training takes
    (:func:`liplab.correction.temporal.choose`), stored in the file for ``correct --smooth auto``."""
    from liplab.dataset.select import select_takes
    from liplab.io_utils import check_output_file

    check_output_file(out, overwrite=overwrite, what="model file")  # before the training, not after it
    out = Path(out)
    ds, pairs = select_takes(dataset, subjects=subjects, takes=takes, kinds=("train",))
    model = load_face_model(ds.root)
    est = CorrectionModel(regressor, feature_set, rotation_compensation=rotation_compensation, centre=centre,
                          shrinkage=shrinkage)
    fx = est.make_extractor(model)
    contexts: dict = {}
    data = collect(ds, pairs, fx, model, contexts=contexts)
    search = LayerSearchCV(est, sigmas=sigma, lambdas=lam, prototype_strides=prototype_stride)
    cm = search.fit(data, model, fx, executor=executor).best_estimator_
    meta = {"dataset": str(ds.root), "takes": [f"{s.name}/{t}" for s, t in pairs]}
    info = {"frames": cm.n_train_, "takes": len(pairs), "params": cm.params_, "features": fx.n_features}
    if temporal_cv:
        from liplab.correction import temporal

        fps = float(np.median([s.take(t).fps for s, t in pairs]))
        try:
            meta["temporal"] = temporal.choose(ds, data, cm, model, contexts, fps)
            info["temporal"] = {k: meta["temporal"][k] for k in ("smooth", "ood_fallback")}
        except InputError as why:        # too few clips: no choice stored, auto means none
            info["temporal"] = {"skipped": str(why)}
    cm.meta_ = meta
    cm.save(out, overwrite=overwrite, extra_meta=meta)
    return cm, info


def correct(dataset, *, model_path: str | Path, subjects: str | None = None, takes: str | None = None,
            name: str | None = None, overwrite: bool = False, executor=None, smooth="auto",
            ood_fallback="auto") -> list[dict]:
    """Correct the chosen takes with a trained model and write ``Corrected/<name>`` (`liplab correct`):
    one :func:`correct_take_task` per take on ``executor`` (in-process by default), longest first;
    results in selection order. ``smooth`` / ``ood_fallback``: see :func:`resolve_temporal` (``auto``:
    the model's cross-validated choice)."""
    from liplab.dataset.select import select_takes
    from liplab.parallel import Executor, Task, remove_stale_temporaries

    ds, pairs = select_takes(dataset, subjects=subjects, takes=takes)
    from liplab.correction.temporal import parse_fallback, parse_smooth

    parse_smooth(smooth), parse_fallback(ood_fallback)      # bad values fail before anything runs
    model = load_face_model(ds.root)
    cm = CorrectionModel.load(model_path, model=model)     # a bad model file fails before anything runs
    sm, fb = resolve_temporal(cm, smooth, ood_fallback)
    name = name or Path(model_path).stem.replace("-", "_").replace(".", "_")
    which = f"Corrected/{name}"
    todo = []
    for sub, tname in pairs:      # refuse before anything is written
        take = sub.take(tname)
        if which in take.meshes() and not overwrite:
            raise InputError(f"take {sub.name}/{tname} already has {which} (use --overwrite to replace it)")
        todo.append((sub.name, tname, take.num_frames))
    order = sorted(range(len(todo)), key=lambda i: -todo[i][2])
    mp = str(Path(model_path).resolve())
    tasks = [Task(correct_take_task, (str(ds.root), mp, todo[i][0], todo[i][1], name, sm.spec(), fb),
                  f"{todo[i][0]}/{todo[i][1]} frames 0-{max(todo[i][2] - 1, 0)}") for i in order]
    try:
        res = (executor or Executor()).run(tasks, desc="correct")
    finally:
        for s in dict.fromkeys(s for s, _, _ in todo):
            remove_stale_temporaries(ds.root / s)     # left by a worker killed while writing
    results = [None] * len(todo)
    for i, r in zip(order, res):
        results[i] = r
    return results


def correct_take_task(root: str, model_path: str, subject: str, take_name: str, name: str, smooth: str = "none",
                      fallback: float | None = None) -> dict:
    """Task: correct one take and write it (opens the dataset and the model itself); a result dict.
    ``smooth``: a resolved ``--smooth`` spec; ``fallback``: the OOD threshold or None."""
    from liplab.correction.temporal import parse_smooth

    from liplab.dataset import Dataset

    ds = Dataset.open(root)
    model = load_face_model(ds.root)
    cm = CorrectionModel.load(model_path, model=model)
    sub = ds.subject(subject)
    take = sub.take(take_name)
    ctx = load_subject_context(sub, model, need_correspondence=False)
    sm = parse_smooth(smooth)
    V, ood, ok = correct_take(take, ctx, cm, smooth=sm, fallback=fallback)
    write_corrected(take, name, V, ood, ok, model.faces, Path(model_path).name,
                    {"smooth": sm.spec(), "oodFallback": "none" if fallback is None else f"{fallback:g}"})
    return {"subject": subject, "take": take_name, "frames": len(V), "corrected": int(ok.sum()),
            "smooth": sm.spec(), "ood_fallback": fallback,
            "ood_mean": float(np.nanmean(ood)) if ok.any() else float("nan"), "path": str(take.path)}
