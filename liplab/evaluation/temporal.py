"""Temporal stability and the OOD score, measured (issue 18 items 2 and 3).

Two protocols on the same groups of takes with ground truth — **test** (test takes of the trained
subjects), **outdoor** (outdoor takes), **unseen** (test takes of subjects never trained on) — all
corrected by the MS model (for an unseen subject MS is its GR model):

* ``temporal`` (reports/temporal.md) — jitter, the mean frame-to-frame acceleration
  |x_{f+1} − 2x_f + x_{f−1}| (cm/frame²) of the lip vertices once each frame's rigid head motion is
  removed (Kabsch on the skull-attached vertices onto the subject's neutral), of Base, Ours and the
  truth (the HQ truth resampled through the world's known correspondence); then every smoothing
  candidate of :mod:`liplab.correction.temporal` on the test groups: its error (primary metric) and
  jitter beside its cross-validation score on the training clips, and the candidate that
  cross-validation chose (the default of ``liplab correct --smooth auto``).
* ``ood`` (reports/ood.md) — does the OOD score (distance to the nearest training prototype) predict
  the frames where the correction helps least or hurts? Per group: Spearman's ρ between the score and
  the gain (Base error − Ours error, primary metric), the AUROC of the score for "Ours is worse than
  Base", per category; then the fallback (``correct --ood-fallback``) at the threshold chosen by
  cross-validation on the training clips, and, for information only, at the other candidate thresholds.

Nothing is chosen on test takes: the smoother and the threshold come from
:func:`liplab.correction.temporal.temporal_cv` on the MS model's training takes; the test groups only
measure them.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from liplab.evaluation.registry import ProtocolSkipped, protocol
from liplab.evaluation.tables import md_table
from liplab.log import log

GROUPS = ("test", "outdoor", "unseen")
GROUP_LABELS = {"test": "test takes (trained subjects)", "outdoor": "outdoor takes", "unseen": "unseen subjects"}


def study_takes(ds, groups=GROUPS) -> list[tuple[str, str, str]]:
    """(group, subject, take) of the takes with ground truth in each group."""
    from liplab.evaluation.experiments import role_takes, train_subjects

    man = ds.manifest()
    trained = train_subjects(ds)
    out = []
    if "test" in groups:
        out += [("test", s, t) for s, t in role_takes(ds, "test", trained)]
    if "outdoor" in groups:
        out += [("outdoor", s, t) for s, t in role_takes(ds, "outdoor")]
    if "unseen" in groups:
        out += [("unseen", s, t) for s, t in role_takes(ds, "test", [x for x in man.held_out_subjects()
                                                                      if x in ds.subjects() and x not in trained])]
    return [(g, s, t) for g, s, t in out if "GroundTruth" in ds.subject(s).take(t).meshes()]


def ms_model(ds, exp):
    from liplab.evaluation.experiments import standard_specs

    spec = standard_specs(ds)["ms"]
    return spec, exp.get_model(spec)


def training_cv(ds, exp, spec, cm) -> dict:
    """The temporal cross-validation of the MS model on its training takes (cached on ``exp``)."""
    from liplab.correction import temporal

    cache = exp.__dict__.setdefault("_temporal_cv", {})
    if spec.name not in cache:
        data = [d for s in spec.subjects for d in exp.train_data(s, spec.feature_set, spec.rotation_compensation)]
        fps = float(np.median([ds.subject(d.subject).take(d.take).fps for d in data]))
        log(f"temporal cross-validation of {spec.name} on {len(data)} training takes")
        recs = {s: exp.reconstructor(exp.contexts[s], cm.face_mask_) for s in spec.subjects}
        ho = temporal.held_out(ds, data, cm, exp.model, exp.contexts, reconstructors=recs)
        cache[spec.name] = temporal.temporal_cv(ho, fps)
    return cache[spec.name]


def take_meshes(exp, spec, cm, subject: str, take: str, variants: dict) -> tuple[dict, np.ndarray, dict]:
    """World meshes of Base and of each variant label -> (Smoother or None, fallback T or None) on one
    take, the (F,) OOD score and the (F,) layer weights of each variant."""
    from liplab.correction import canonical_tracker, corrected_meshes
    from liplab.geometry.poses import apply_pose

    tk = exp.ds.subject(subject).take(take)
    td = exp.test_data(subject, take, spec.feature_set, spec.rotation_compensation, with_layer=False)
    C, poses, _ = canonical_tracker(tk)
    rec = exp.reconstructor(exp.contexts[subject], cm.face_mask_)
    meshes = {"base": tk.read_mesh("Coarse").astype(np.float64)}
    weights, ood = {}, None
    for label, (sm, fb) in variants.items():
        V, o, w = corrected_meshes(C, poses, td.X, td.valid, cm, rec, label=f"{label} {subject}/{take}", smooth=sm,
                                   fallback=fb, fps=tk.fps, return_weights=True)
        meshes[label], weights[label], ood = V, w, o
        if sm is not None and sm.on == "mesh":
            # the floor of a mesh smoother: the same filter on the tracker's own shapes, no correction
            meshes[f"base {label}"] = apply_pose(poses, sm.apply(C, td.valid, tk.fps))
    return meshes, ood, weights


def truth_mesh(exp, subject: str, take: str) -> np.ndarray | None:
    """The HQ truth at the tracker vertices (world): through the true correspondence when known,
    else through liplab's registration; None without either."""
    from liplab.geometry import Embedding, resample

    tk = exp.ds.subject(subject).take(take)
    H = tk.read_mesh("GroundTruth").astype(np.float64)
    F = tk.read_faces("GroundTruth").astype(np.int64)
    if exp.true_embedding is not None:
        return resample(H, F, exp.true_embedding)
    ctx = exp.contexts.get(subject)
    if ctx is not None and ctx.has_correspondence:
        return resample(H, F, Embedding(ctx.tri, ctx.bary))
    return None


def take_jitter(exp, subject: str, meshes: dict) -> dict:
    """Jitter (cm/frame², lip vertices, head motion removed) of each mesh sequence; and its frame count."""
    from liplab.correction import stable_vertices
    from liplab.evaluation.metrics import jitter, rigid_free

    m = exp.model
    C0 = exp.contexts[subject].C0
    stable = stable_vertices(m)
    return {k: jitter(rigid_free(V, C0, stable), m.lip_vertices) for k, V in meshes.items()}


def _weighted(df: pd.DataFrame, by: list, value: str, weight: str) -> pd.DataFrame:
    g = df.assign(_w=df[value] * df[weight]).groupby(by, sort=False)
    return (g["_w"].sum() / g[weight].sum()).rename(value).reset_index()


def _paired(err: pd.DataFrame, a: str, b: str, group: str | None) -> dict:
    """Mean of a − b (primary metric) over the same tracked frames, 95% paired-bootstrap interval."""
    from liplab.evaluation.metrics import paired_bootstrap

    e = err[err["tracked"]] if group is None else err[err["tracked"] & (err["group"] == group)]
    piv = e.pivot_table(index=["subject", "take", "frame"], columns="method", values="error_cm")
    if a not in piv or b not in piv:
        return {"diff_cm": np.nan, "ci95_lo_cm": np.nan, "ci95_hi_cm": np.nan}
    ab = piv[[a, b]].dropna()
    lo, hi, _ = paired_bootstrap(ab[a].to_numpy(), ab[b].to_numpy())
    return {"diff_cm": round(float((ab[a] - ab[b]).mean()), 4), "ci95_lo_cm": round(lo, 4),
            "ci95_hi_cm": round(hi, 4)}


def _verdict(d: dict) -> str:
    if not np.isfinite(d["ci95_lo_cm"]):
        return "—"
    return "lower" if d["ci95_hi_cm"] < 0 else ("higher" if d["ci95_lo_cm"] > 0 else "not different")


def _cv_table_md(cv: dict, kind: str) -> str:
    t = cv["table"]
    t = t[t["kind"] == kind].drop(columns=["kind"]).copy()
    t["cv_cm"] = t["cv_cm"].round(5)
    for c in ("threshold", "blended_frac"):
        if c in t:
            t[c] = t[c].round(3)
    t = t.dropna(axis=1, how="all")
    t["chosen"] = ["**yes**" if c else "" for c in t["chosen"]]
    return md_table(t)


def _study(proto, ds, exp):
    """What both studies start from: the (group, subject, take) triples, the MS model (spec and
    fitted CorrectionModel) and its temporal cross-validation on the training clips."""
    pairs = study_takes(ds, proto.get("groups", GROUPS))
    if not pairs:
        raise ProtocolSkipped("the dataset has no test, outdoor or unseen-subject take with ground truth")
    spec, cm = ms_model(ds, exp)
    cv = training_cv(ds, exp, spec, cm)
    return pairs, spec, cm, cv


# ----------------------------------------------------------------------------------------- temporal
@protocol("temporal", "groups")
def run_temporal(proto, ds, exp):
    from liplab.correction import temporal
    from liplab.evaluation.experiments import frame_errors

    pairs, spec, cm, cv = _study(proto, ds, exp)
    chosen = temporal.parse_smooth(cv["smooth"])
    variants = {"ours": (None, None)}
    for sm in temporal.CANDIDATES:
        if sm.active:
            variants[f"smooth {sm.spec()}"] = (sm, None)
    cv_label = "ours" if not chosen.active else f"smooth {chosen.spec()}"
    frames, jit = [], []
    for g, s, t in pairs:
        meshes, _, _ = take_meshes(exp, spec, cm, s, t, variants)
        e = frame_errors(exp, s, t, meshes, surface=False)
        frames.append(e.assign(group=g))
        H = truth_mesh(exp, s, t)
        js = take_jitter(exp, s, {**meshes, **({"truth": H} if H is not None else {})})
        n = max(len(meshes["base"]) - 2, 0)
        jit += [{"group": g, "subject": s, "take": t, "method": k, "jitter": v, "n": n} for k, v in js.items()]
    err = pd.concat(frames, ignore_index=True)
    J = pd.DataFrame(jit)
    J = J[np.isfinite(J["jitter"]) & (J["n"] > 0)]
    groups = [g for g in GROUPS if g in set(err["group"])]
    jg = pd.concat([_weighted(J, ["group", "method"], "jitter", "n"),
                    _weighted(J, ["method"], "jitter", "n").assign(group="all")], ignore_index=True)
    E = err[err["tracked"]]
    eg = pd.concat([E.groupby(["group", "method"], sort=False)["error_cm"].mean().reset_index(),
                    E.groupby("method", sort=False)["error_cm"].mean().reset_index().assign(group="all")],
                   ignore_index=True)
    fr = pd.concat([E[E["method"] == "base"].groupby("group").size().rename("frames").reset_index(),
                    pd.DataFrame([{"group": "all", "frames": int((E["method"] == "base").sum())}])])
    tab = jg.merge(eg, on=["group", "method"], how="left").merge(fr, on="group", how="left")
    tab["jitter_cm_per_frame2"] = tab["jitter"].round(5)
    tab["error_cm"] = tab["error_cm"].round(4)

    # (1) jitter of Base, Ours, Ours with the CV choice, truth
    rows1 = []
    for g in groups + ["all"]:
        for m, label in (("base", "Base (tracker)"), ("ours", "Ours (MS)"),
                         (cv_label, f"Ours + CV smoothing ({chosen.spec()})"),
                         (f"base {cv_label}", f"Base + the same smoothing ({chosen.spec()}; no correction)"),
                         ("truth", "truth")):
            r = tab[(tab["group"] == g) & (tab["method"] == m)]
            if len(r) and not (m == cv_label and m == "ours" and label.startswith("Ours +")):
                rows1.append({"group": GROUP_LABELS.get(g, g), "method": label, "frames": int(r["frames"].iloc[0]),
                              "jitter_cm_per_frame2": r["jitter_cm_per_frame2"].iloc[0],
                              "error_cm": "—" if m == "truth" else r["error_cm"].iloc[0]})
    t1 = pd.DataFrame(rows1)

    # (2) smoothing: each candidate's CV score (training) and its effect on the test groups
    cvt = cv["table"][cv["table"]["kind"] == "smooth"].set_index("candidate")
    rows2 = []
    for g in groups + ["all"]:
        gsel = None if g == "all" else g
        j_ours = tab[(tab["group"] == g) & (tab["method"] == "ours")]["jitter"].iloc[0]
        for label in variants:
            sm_spec = "none" if label == "ours" else label.split(" ", 1)[1]
            r = tab[(tab["group"] == g) & (tab["method"] == label)]
            d = _paired(err, label, "ours", gsel) if label != "ours" else {"diff_cm": 0.0, "ci95_lo_cm": np.nan,
                                                                            "ci95_hi_cm": np.nan}
            rows2.append({"group": GROUP_LABELS.get(g, g), "smoother": sm_spec,
                          "cv_cm_train": round(float(cvt.loc[sm_spec, "cv_cm"]), 5),
                          "cv_chosen": "**yes**" if bool(cvt.loc[sm_spec, "chosen"]) else "",
                          "error_cm": r["error_cm"].iloc[0], "error_vs_raw_cm": d["diff_cm"],
                          "ci95": "" if label == "ours" else f"[{d['ci95_lo_cm']}, {d['ci95_hi_cm']}]",
                          "error_verdict": "" if label == "ours" else _verdict(d),
                          "jitter_cm_per_frame2": r["jitter_cm_per_frame2"].iloc[0],
                          "jitter_vs_raw_pct": round(100 * (r["jitter"].iloc[0] - j_ours) / j_ours, 1)})
    t2 = pd.DataFrame(rows2)
    allrow = lambda m: tab[(tab["group"] == "all") & (tab["method"] == m)].iloc[0]  # noqa: E731
    truth_note = ""
    if (tab["method"] == "truth").any():
        jt, jo, jb = allrow("truth")["jitter"], allrow("ours")["jitter"], allrow("base")["jitter"]
        truth_note = (f"Over all frames, Ours jitters {jo / jt:.2f}× as much as the truth and Base "
                      f"{jb / jt:.2f}× (jitter ratios to the truth's own motion).")
    dc = _paired(err, cv_label, "ours", None) if cv_label != "ours" else None
    cv_note = (f"Cross-validation on the training clips chose **{chosen.spec()}**"
               + ("" if dc is None else f": on all test-group frames its error differs from raw Ours by "
                  f"{dc['diff_cm']:+.4f} cm (95% [{dc['ci95_lo_cm']}, {dc['ci95_hi_cm']}], {_verdict(dc)}), "
                  f"its jitter by {100 * (allrow(cv_label)['jitter'] - allrow('ours')['jitter']) / allrow('ours')['jitter']:+.1f}%")
               + ". This is the default of `liplab correct --smooth auto` for a model trained this way.")
    if cv_label != "ours" and chosen.on == "mesh":
        # the floor that explains a smoothing gain: the same filter on the tracker's shapes, no correction
        db = _paired(err, cv_label, f"base {cv_label}", None)
        dbb = _paired(err, f"base {cv_label}", "base", None)
        cv_note += (f" The same filter on Base alone (no correction) changes Base's error by {dbb['diff_cm']:+.4f} cm "
                    f"(95% [{dbb['ci95_lo_cm']}, {dbb['ci95_hi_cm']}], {_verdict(dbb)}); smoothed Ours against "
                    f"smoothed Base: {db['diff_cm']:+.4f} cm (95% [{db['ci95_lo_cm']}, {db['ci95_hi_cm']}], "
                    f"{_verdict(db)}) — what the correction adds once both are filtered.")
    md = ["## Jitter (mean |x_{f+1} − 2x_f + x_{f−1}| of the lip vertices, cm/frame², head motion removed)", "",
          "Each frame's rigid motion is removed first (Kabsch on the skull-attached vertices onto the subject's "
          "neutral), the same way for every row, so the jitter is that of the mouth's shape. `truth`: the HQ "
          "truth resampled at the tracker vertices through the world's known correspondence (its own motion: "
          "speech is not still). `error_cm`: primary metric, mean over the tracked frames. MS model (for unseen "
          "subjects MS is the GR model).", "", md_table(t1), "", truth_note, "",
          "## Smoothing: effect on error and jitter (test groups), chosen on training clips", "",
          "`cv_cm_train`: mean lip-region distance (cm) of the corrected shapes of held-out training clips to "
          "the training truth (5 folds of whole clips, the model's hyperparameters refitted on the other folds; "
          "truth through liplab's registration, like the training targets) — the only column any choice is "
          "made on. "
          "`error_vs_raw_cm`: paired mean difference to raw Ours on the same frames (negative = better), "
          "95% bootstrap interval; `jitter_vs_raw_pct`: relative change of jitter. `savgol:W:P` centred "
          "Savitzky–Golay window of W frames, order P; `euro:F:B` causal one-euro filter (min cutoff F Hz, "
          "β B); `@features`: the features are filtered, `@mesh`: the corrected shape (head pose removed), else "
          "the predicted layer.", "", md_table(t2), "",
          cv_note, "", f"Cross-validation: {cv['frames']} held-out training frames in {cv['folds']} folds.", "",
          "Figure: `smoothing.png` (error against jitter per candidate and group)."]
    table = pd.concat([t1.assign(section="jitter"), t2.assign(section="smoothing"),
                       J.assign(section="jitter_per_take")], ignore_index=True)
    return "\n".join(md), table, err


# ---------------------------------------------------------------------------------------------- ood
def ood_stats(ood: np.ndarray, gain: np.ndarray) -> dict:
    """Spearman's ρ of the OOD score with the gain (Base − Ours error) and the AUROC of the score for
    "Ours is worse than Base" (gain < 0)."""
    from scipy.stats import spearmanr

    from liplab.evaluation.metrics import auroc

    ok = np.isfinite(ood) & np.isfinite(gain)
    o, g = ood[ok], gain[ok]
    rho, p = spearmanr(o, g) if len(o) > 2 and np.ptp(o) > 0 and np.ptp(g) > 0 else (np.nan, np.nan)
    return {"frames": int(ok.sum()), "worse_frac": round(float((g < 0).mean()), 3) if len(g) else np.nan,
            "mean_ood": round(float(o.mean()), 3) if len(o) else np.nan,
            "mean_gain_cm": round(float(g.mean()), 4) if len(g) else np.nan,
            "spearman_rho": round(float(rho), 3), "spearman_p": float(f"{p:.2g}") if np.isfinite(p) else np.nan,
            "auroc_worse": round(auroc(o, g < 0), 3)}


@protocol("ood", "groups")
def run_ood(proto, ds, exp):
    from liplab.evaluation.experiments import frame_errors

    pairs, spec, cm, cv = _study(proto, ds, exp)
    from liplab.correction import temporal

    sm = temporal.parse_smooth(cv["smooth"])
    fbt = cv["table"][cv["table"]["kind"] == "ood_fallback"]
    T_cv = cv["ood_fallback"]
    variants = {"ours": (None, None)}
    sweep = {}
    for _, r in fbt.iterrows():
        if r["candidate"] != "none":
            label = f"fallback {r['candidate']}"
            variants[label] = (None, float(r["threshold"]))
            sweep[label] = r
    frames = []
    for g, s, t in pairs:
        meshes, ood, weights = take_meshes(exp, spec, cm, s, t, variants)
        e = frame_errors(exp, s, t, meshes, surface=False).assign(group=g)
        e["ood"] = np.tile(ood, len(meshes))
        e["weight"] = np.concatenate([np.ones(len(ood))] + [weights[k] for k in meshes if k != "base"])
        frames.append(e)
    err = pd.concat(frames, ignore_index=True)
    E = err[err["tracked"]]
    piv = E.pivot_table(index=["group", "subject", "take", "frame", "category"], columns="method",
                        values="error_cm").reset_index()
    oods = E[E["method"] == "ours"].set_index(["group", "subject", "take", "frame"])["ood"]
    piv["ood"] = oods.reindex(pd.MultiIndex.from_frame(piv[["group", "subject", "take", "frame"]])).to_numpy()
    piv["gain_cm"] = piv["base"] - piv["ours"]
    groups = [g for g in GROUPS if g in set(piv["group"])]

    rows = [{"group": GROUP_LABELS[g], **ood_stats(piv.loc[piv["group"] == g, "ood"].to_numpy(),
                                                     piv.loc[piv["group"] == g, "gain_cm"].to_numpy())} for g in groups]
    rows.append({"group": "all", **ood_stats(piv["ood"].to_numpy(), piv["gain_cm"].to_numpy())})
    t1 = pd.DataFrame(rows)
    cats = pd.DataFrame([{"category": c, **ood_stats(sub["ood"].to_numpy(), sub["gain_cm"].to_numpy())}
                         for c, sub in piv.groupby("category")]).sort_values("mean_ood", ascending=False)
    # fallback at the CV threshold (and the other candidate thresholds, for information)
    rows3 = []
    for g in groups + ["all"]:
        gsel = None if g == "all" else g
        sub = E if gsel is None else E[E["group"] == gsel]
        ours = sub.loc[sub["method"] == "ours", "error_cm"].mean()
        rows3.append({"group": GROUP_LABELS.get(g, g), "fallback": "none (raw Ours)", "threshold": "",
                      "cv_cm_train": round(float(fbt.loc[fbt["candidate"] == "none", "cv_cm"].iloc[0]), 5),
                      "cv_chosen": "**yes**" if T_cv is None else "", "blended_frac": 0.0,
                      "error_cm": round(float(ours), 4), "error_vs_raw_cm": 0.0, "ci95": "", "verdict": ""})
        for label, r in sweep.items():
            ss = sub[sub["method"] == label]
            d = _paired(err, label, "ours", gsel)
            rows3.append({"group": GROUP_LABELS.get(g, g), "fallback": f"T at training {r['candidate']}",
                          "threshold": round(float(r["threshold"]), 3), "cv_cm_train": round(float(r["cv_cm"]), 5),
                          "cv_chosen": "**yes**" if bool(r["chosen"]) else "",
                          "blended_frac": round(float((ss["weight"] < 1).mean()), 3),
                          "error_cm": round(float(ss["error_cm"].mean()), 4), "error_vs_raw_cm": d["diff_cm"],
                          "ci95": f"[{d['ci95_lo_cm']}, {d['ci95_hi_cm']}]", "verdict": _verdict(d)})
    t3 = pd.DataFrame(rows3)
    a = t1[t1["group"] == "all"].iloc[0]
    read = (f"Over all {int(a['frames'])} frames, the correction made {100 * a['worse_frac']:.0f}% of them worse than "
            f"Base. Spearman's ρ(OOD score, gain) = {a['spearman_rho']} (negative = the score rises where the "
            f"correction helps less); AUROC of the score for \"worse than Base\" = {a['auroc_worse']} "
            f"(0.5 = no better than chance).")
    fb_note = ("Cross-validation on the training clips chose **no fallback**: `correct --ood-fallback auto` "
               "leaves the correction as it is." if T_cv is None else
               f"Cross-validation on the training clips chose **T = {T_cv:.3g}** (the default of `liplab correct "
               f"--ood-fallback auto` for a model trained this way).")
    md = ["## Does the OOD score predict where the correction helps least or hurts?", "",
          "Per frame: the MS model's OOD score (RMS standardized distance of the frame's features to the nearest "
          "training prototype, unsmoothed) and the gain = Base error − Ours error (primary metric; negative: the "
          "correction made the frame worse). `spearman_rho`: rank correlation of score and gain; `auroc_worse`: "
          "AUROC of the score as a detector of gain < 0.", "", md_table(t1), "", read, "",
          "## By category (all groups; highest mean OOD first)", "", md_table(cats), "",
          "## Fallback to Base above an OOD threshold (`correct --ood-fallback T`)", "",
          f"The layer's weight ramps from 1 at T to 0 at {1 + temporal.RAMP:g} T. Candidate thresholds are "
          "quantiles of the held-out OOD scores of the training clips; `cv_cm_train` (lip-region error of the "
          "held-out training clips against the training truth, without smoothing: the threshold is chosen "
          "independently of the smoother) is the only column any choice is made on — "
          "the test columns of the other thresholds are shown for information, not used. `error_vs_raw_cm`: "
          "paired difference to raw Ours on the same frames, 95% bootstrap interval.", "",
          md_table(t3), "", fb_note + f" (The smoother chosen beside it: {sm.spec()}; this table applies the "
          "fallback alone.)", "", "Figure: `ood.png` (OOD score against gain per frame)."]
    table = pd.concat([t1.assign(section="groups"), cats.assign(section="categories"),
                       t3.assign(section="fallback")], ignore_index=True)
    return "\n".join(md), table, err
