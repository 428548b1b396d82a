"""The diagnosis ladder (`liplab evaluate ladder`): where between the truth and Ours the signal is lost.

On the same test frames, every rung in all three metrics (true correspondence, surface distance,
registration-based):

* **base** — the tracker;
* **target (true embedding)** — the correction layer computed from the truth resampled through the
  world's *true* correspondence, applied through the reconstruction: the floor of layer +
  reconstruction (what a perfect registration and a perfect regressor would reach);
* **target (estimated embedding)** — the layer built through liplab's own §4.1 registration, i.e.
  exactly what training sees, applied through the reconstruction: the best the regressor could do
  with the targets it is given;
* **constant layer** — the mean training layer (MS training set): the floor any regressor must beat;
* **oracle features** — an RBF network on the world's true expression controls (jaw, roll, pucker,
  sticky, …) instead of the monocular features, trained on the same targets: is the feature space
  the bottleneck?
* **ours** — the RBF network on the real features (MS).

With ``oracle_targets = true`` the protocol also trains Ours and the oracle-feature network on
true-embedding targets, which says what a better registration would be worth.

The true correspondence and the true controls are the world's secrets: only this evaluation reads
them (``truth/``), never a pipeline stage. A dataset without them (real data) cannot run the
ladder's oracle rungs; they are reported as skipped.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pandas as pd

from liplab.errors import InputError
from liplab.evaluation.registry import ProtocolSkipped, protocol
from liplab.evaluation.tables import check_subjects, md_table, ordering_checks, summary_table
from liplab.log import log

RUNGS = {
    "base": "Base (tracker)",
    "target_true": "target through the true embedding, reconstructed (floor of layer + reconstruction)",
    "target_est": "target through the estimated embedding, reconstructed (what training sees)",
    "constant": "constant layer (mean training layer)",
    "oracle_features": "RBF on oracle features (true controls), estimated-embedding targets",
    "oracle_features_true_targets": "RBF on oracle features, true-embedding targets",
    "ours_true_targets": "Ours (MS) trained on true-embedding targets",
    "ours": "Ours (MS): RBF on real features, estimated-embedding targets",
}


def true_context(ctx, subject, embedding):
    """``ctx`` with the tracker↔HQ embedding replaced by ``embedding`` (an evaluation-only oracle)."""
    from liplab.geometry import resample

    ref = subject.read_reference()
    H_ref = ref["points"].astype(np.float64)
    return dataclasses.replace(ctx, tri=embedding.tri, bary=embedding.bary,
                               H_ref_hat=resample(H_ref, ctx.hq_faces, embedding))


def _controls(ds, subject: str, take: str) -> np.ndarray:
    p = Path(ds.root) / subject / "truth" / f"{take}.npz"
    if not p.is_file():
        raise InputError(f"no true controls for {subject}/{take} ({p}): the ladder's oracle rungs need a synthetic dataset")
    with np.load(p, allow_pickle=False) as z:
        return z["controls"].astype(np.float64)


def _layer(take, ctx, model):
    from liplab.correction import canonical_tracker, canonical_truth, face_mask
    from liplab.geometry import correction_layer

    C, _, _ = canonical_tracker(take)
    H = canonical_truth(take, ctx)
    return correction_layer(C, H, model.faces, face_mask(model)).reshape(len(C), -1).astype(np.float32)


def _fit(data, model, fx, executor):
    from liplab.correction import CorrectionModel, LayerSearchCV

    return LayerSearchCV(CorrectionModel("rbf", fx.feature_set)).fit(data, model, fx, executor=executor)


def registration_table(ds, exp) -> pd.DataFrame:
    """§4.1 at the reference: distance (cm) between the HQ reference sampled through liplab's
    embedding and through the true one, per subject, on the lip and the mouth-region vertices."""
    from liplab.geometry import Embedding, resample

    rows = []
    m = exp.model
    for s in ds.subjects():
        sub = ds.subject(s)
        if "correspondence" not in sub.array_groups():
            continue
        a = sub.read_arrays("correspondence")
        ref = sub.read_reference()
        H = ref["points"].astype(np.float64)
        F = a["hq_faces"].astype(np.int64)
        d = np.linalg.norm(resample(H, F, Embedding(a["tri"], a["bary"])) - resample(H, F, exp.true_embedding), axis=1)
        rows.append({"subject": s, "lip_mean_cm": round(float(d[m.lip_vertices].mean()), 4),
                     "lip_p90_cm": round(float(np.percentile(d[m.lip_vertices], 90)), 4),
                     "mouth_mean_cm": round(float(d[m.mouth_vertices].mean()), 4)})
    return pd.DataFrame(rows)


@protocol("ladder", "test_subjects", "test_takes", "oracle_targets")
def run_ladder(proto, ds, exp):
    from liplab.correction import canonical_tracker
    from liplab.geometry.poses import apply_pose
    from liplab.evaluation.experiments import frame_errors, standard_specs, test_takes, train_subjects

    emb = exp.true_embedding
    if emb is None:

        raise ProtocolSkipped(f"{ds.root} has no known correspondence (truth/correspondence.npz): the ladder needs the "
                         "world's truth; run it on a synthetic dataset")
    subs = train_subjects(ds)
    missing = [f"{s}/{t}" for s, t in ds.manifest().takes_with("train", subs)
               if not (Path(ds.root) / s / "truth" / f"{t}.npz").is_file()]
    if missing:
        raise ProtocolSkipped(f"{ds.root} has no true expression controls for {missing[0]} (truth/<take>.npz, written "
                              f"only by `liplab synth`): the ladder's oracle rungs need them")
    subjects = proto.get("test_subjects") or subs
    check_subjects(ds, subjects, "test subjects")
    specs = standard_specs(ds)
    ms = exp.get_model(specs["ms"])
    fx = ms.extractor_
    model = exp.model
    train = {s: exp.train_data(s, "combined") for s in subs}
    true_ctx = {s: true_context(exp.contexts[s], ds.subject(s), emb) for s in subs}
    for s in subjects:
        if s not in exp.contexts:
            exp.test_data(s, test_takes(ds, [s])[0][1], "combined", with_layer=False)
        true_ctx.setdefault(s, true_context(exp.contexts[s], ds.subject(s), emb))

    # training sets: the method's own (features, estimated targets) and the oracle variants
    def with_y(data, fn):
        return [dataclasses.replace(d, Y=fn(d)) for d in data]

    data_est = [d for s in subs for d in train[s]]
    y_true = {(d.subject, d.take): _layer(ds.subject(d.subject).take(d.take), true_ctx[d.subject], model)
              for d in data_est}
    data_true = with_y(data_est, lambda d: y_true[(d.subject, d.take)])
    ctrl = {(d.subject, d.take): _controls(ds, d.subject, d.take) for d in data_est}
    oracle_fx = dataclasses.replace(fx, feature_set="pca")      # stored only: the oracle features are given
    as_oracle = lambda data: [dataclasses.replace(d, X=ctrl[(d.subject, d.take)],      # noqa: E731
                                                  valid=d.valid.copy()) for d in data]
    want_true = bool(proto.get("oracle_targets", True))
    log("ladder: training the oracle-feature network (estimated-embedding targets)")
    m_oracle = _fit(as_oracle(data_est), model, oracle_fx, exp.executor)
    m_oracle_t = m_ours_t = None
    if want_true:
        log("ladder: training the oracle-feature and real-feature networks on true-embedding targets")
        m_oracle_t = _fit(as_oracle(data_true), model, oracle_fx, exp.executor)
        m_ours_t = _fit(data_true, model, fx, exp.executor)
    Y_all = np.concatenate([d.Y[d.valid] for d in data_est])
    mean_layer = Y_all.mean(axis=0)

    frames = []
    for s, tname in test_takes(ds, subjects, proto.get("test_takes")):
        tk = ds.subject(s).take(tname)
        td = exp.test_data(s, tname, "combined")
        ctx = exp.contexts[s]
        C, poses, _ = canonical_tracker(tk)
        rec = exp.reconstructor(ctx, ms.face_mask_)
        idx = np.flatnonzero(td.valid)

        def mesh(layers):
            out = C.copy()
            if idx.size:
                out[idx] = rec.reconstruct(C[idx], np.asarray(layers, np.float64).reshape(len(idx), -1, 9))
            return apply_pose(poses, out)

        X_or = _controls(ds, s, tname)[idx]
        meshes = {"base": tk.read_mesh("Coarse").astype(np.float64),
                  "target_true": mesh(_layer(tk, true_ctx[s], model)[idx]),
                  "target_est": mesh(td.Y[idx]),
                  "constant": mesh(np.broadcast_to(mean_layer, (idx.size, mean_layer.size))),
                  "oracle_features": mesh(m_oracle.best_estimator_.reg_.predict(X_or))}
        if want_true:
            meshes["oracle_features_true_targets"] = mesh(m_oracle_t.best_estimator_.reg_.predict(X_or))
            meshes["ours_true_targets"] = mesh(m_ours_t.best_estimator_.reg_.predict(td.X[idx]))
        meshes["ours"] = exp.corrected(specs["ms"], s, tname)
        frames.append(frame_errors(exp, s, tname, meshes, surface=True))
    err = pd.concat(frames, ignore_index=True)
    rungs = [r for r in RUNGS if r in set(err["method"])]
    t = summary_table(err, rungs)
    base = float(t.loc[t["method"] == "base", "mean_cm"].iloc[0])
    t["vs_base_pct"] = [round(100 * (base - v) / base, 1) for v in t["mean_cm"]]
    t.insert(1, "rung", [RUNGS[m] for m in t["method"]])
    cat = summary_table(err, rungs, by="category")
    piv = {metric: cat.pivot(index="category", columns="method", values=f"{metric}_mean_cm")[rungs].round(4)
           for metric in ("true", "surface", "registration")}
    checks = ordering_checks(err, [("ours", "<", "base"), ("ours", "<", "constant"), ("oracle_features", "<", "ours"),
                                   ("target_est", "<", "base"), ("ours_true_targets", "<", "ours")])
    def cv_row(name, params, table):
        best = np.nan if table is None or not len(table) else round(float(np.sqrt(table["val_error"].min())), 5)
        return {"network": name, **params, "cv_rms": best}

    cv = pd.DataFrame([cv_row("ours", ms.params_, exp.cv_table(specs["ms"]))]
                      + [cv_row(name, m.best_params_, m.cv_results_)
                         for name, m in (("oracle_features", m_oracle), ("ours_true_targets", m_ours_t),
                                         ("oracle_features_true_targets", m_oracle_t)) if m is not None])
    md = ["## The ladder (all test frames of " + ", ".join(subjects) + "; MS training set)", "",
          md_table(t[["method", "rung", "frames", "mean_cm", "ci95_lo_cm", "ci95_hi_cm", "vs_base_pct",
                       "true_mean_cm", "surface_mean_cm", "registration_mean_cm"]]), "",
          "## Orderings (paired bootstrap, primary metric)", "", md_table(checks), ""]
    for metric, p in piv.items():
        md += [f"## By category — {metric} (mean cm)", "", md_table(p.reset_index()), ""]
    md += ["## Networks (λ, σ, prototype spacing by leave-clips-out cross-validation on the training takes)", "",
           md_table(cv), "",
           "## Registration (§4.1) at the reference capture", "",
           "Distance between the HQ reference sampled through liplab's embedding and through the world's true "
           "correspondence (cm): the static error that every training target built through the embedding carries.",
           "", md_table(registration_table(ds, exp))]
    table = pd.concat([t.assign(section="all"), cat.assign(section="category")], ignore_index=True)
    return "\n".join(md), table, err
