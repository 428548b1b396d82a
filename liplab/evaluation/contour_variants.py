"""Variants of the model-based Contour baseline (`liplab evaluate contour_variants`; issue 18 item 5).

The paper's §6 baseline is "the base tracker extended with person-specific lip blendshapes and
explicit contour alignment constraints". Table 1's "Contour" row (:data:`TABLE1_VARIANT`) keeps the
head pose and the 75 generic weights of the base tracker and leaves the inner-lip landmarks to the
occluding-contour term. This protocol fits every variant of :data:`VARIANTS` (pose free, generic
weights free but regularized, inner-lip landmarks used, and all three together) on the same test
frames and reports each in all three metrics beside Base, so the comparison with the paper's
"Contour" row can be judged.

Which variant Table 1 uses is not chosen here on the test takes: a **selection** section fits every
variant on the last training take of each training subject, with the personal blendshapes built
from the subject's *other* training takes (leave-take-out), and names the best one there. Table 1
keeps :data:`TABLE1_VARIANT` unless that selection says otherwise (and the report says which).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from liplab.errors import InputError
from liplab.evaluation.contour_baseline import (TABLE1_VARIANT, VARIANT_LABELS, VARIANTS, ContourBaseline,
                                                personal_blendshapes)
from liplab.evaluation.registry import ProtocolSkipped, protocol
from liplab.evaluation.tables import check_subjects, md_table, ordering_checks, summary_table
from liplab.log import log


def method_name(variant: str) -> str:
    return f"contour:{variant}"


def _as_stored(V: np.ndarray) -> np.ndarray:
    """The precision the baseline stage stores its meshes in (float32), read back as Table 1 reads it."""
    return np.asarray(V, np.float32).astype(np.float64)


def _has_maps(tk) -> bool:
    return "contours" in tk.asset_kinds("mono") and "Coarse" in tk.meshes()


def variant_meshes(ctx, shapes, tk, variants, *, stored: bool = True, frames=None) -> dict:
    """World meshes of each variant on one take (``stored``: the Table 1 variant is read from the
    ``contour_baseline`` stage's mesh when the take has it)."""
    out = {}
    for v in variants:
        if stored and v == TABLE1_VARIANT and frames is None and "Corrected/contour_baseline" in tk.meshes():
            out[method_name(v)] = tk.read_mesh("Corrected/contour_baseline").astype(np.float64)
        else:
            out[method_name(v)] = _as_stored(ContourBaseline(ctx, shapes, **VARIANTS[v]).fit_take(tk, frames=frames))
    return out


def variants_task(root: str, models_dir: str, subject: str, take: str, train_takes: list, variants: list,
                  n_frames: int, surface: bool) -> pd.DataFrame:
    """Worker task: per-frame errors of Base and the variants on one take (the personal blendshapes from
    ``train_takes``; ``n_frames`` > 0: only the take's first frames are fitted and reported)."""
    from pathlib import Path

    from liplab.correction import load_subject_context
    from liplab.dataset import Dataset
    from liplab.evaluation.experiments import Experiment, frame_errors

    ds = Dataset.open(root)
    exp = Experiment(ds, models_dir=Path(models_dir))
    sub = ds.subject(subject)
    ctx = exp.contexts[subject] = load_subject_context(sub, exp.model)
    shapes = personal_blendshapes(ctx, [sub.take(t) for t in train_takes])
    tk = sub.take(take)
    frames = list(range(min(int(n_frames), tk.num_frames))) if n_frames else None
    meshes = {"base": tk.read_mesh("Coarse").astype(np.float64)}
    meshes.update(variant_meshes(ctx, shapes, tk, variants, stored=frames is None, frames=frames))
    e = frame_errors(exp, subject, take, meshes, surface=surface)
    return e if frames is None else e[e["frame"] < len(frames)].reset_index(drop=True)


def _run_tasks(exp, jobs, desc: str) -> pd.DataFrame:
    """One :func:`variants_task` per job on the experiment's executor (in-process by default)."""
    from pathlib import Path

    from liplab.parallel import Executor, Task

    ex = getattr(exp, "executor", None) or Executor()
    with ex:
        tasks = [Task(variants_task, (str(exp.ds.root), str(Path(exp.models_dir).resolve()), *job), f"{job[0]}/{job[1]}")
                 for job in jobs]
        out = ex.run(tasks, desc=desc) if tasks else []
    return pd.concat(out, ignore_index=True) if out else pd.DataFrame()


def selection_errors(ds, exp, subjects, variants, n_frames: int) -> pd.DataFrame:
    """Per-frame errors of the variants on each subject's last training take, the personal shapes built
    from its other training takes (what a choice of variant may look at: never a test take)."""
    from liplab.evaluation.experiments import role_takes

    jobs = []
    for s in subjects:
        train = [t for _, t in role_takes(ds, "train", [s])]
        if len(train) >= 2 and _has_maps(ds.subject(s).take(train[-1])):
            jobs.append((s, train[-1], train[:-1], list(variants), max(int(n_frames), 1), False))
    return _run_tasks(exp, jobs, "contour variants (training takes)")


@protocol("contour_variants", "test_subjects", "test_takes", "takes_per_subject", "variants", "selection",
          "selection_frames")
def run_contour_variants(proto, ds, exp):
    from liplab.evaluation.experiments import role_takes, test_takes, train_subjects

    subs = train_subjects(ds)
    subjects = proto.get("test_subjects") or subs
    check_subjects(ds, subjects, "test subjects")
    variants = list(proto.get("variants", list(VARIANTS)))
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        raise InputError(f"contour_variants: unknown variant(s) {', '.join(unknown)}; use {', '.join(VARIANTS)}")
    jobs = []
    for s in subjects:
        sub = ds.subject(s)
        train = [t for _, t in role_takes(ds, "train", [s])]
        pairs = [p for p in test_takes(ds, [s], proto.get("test_takes")) if _has_maps(sub.take(p[1]))]
        if proto.get("takes_per_subject"):
            pairs = pairs[:int(proto["takes_per_subject"])]
        if train:
            jobs += [(s, t, train, variants, 0, True) for _, t in pairs]
    log(f"contour_variants: {len(variants)} variant(s) on {len(jobs)} test take(s)")
    frames = [_run_tasks(exp, jobs, "contour variants")] if jobs else []
    if not frames:
        raise ProtocolSkipped("no test take of a subject with training takes has contour maps and a tracker mesh")
    err = pd.concat(frames, ignore_index=True)
    methods = ["base"] + [method_name(v) for v in variants]
    t = summary_table(err, methods)
    base = float(t.loc[t["method"] == "base", "mean_cm"].iloc[0])
    t["vs_base_pct"] = [round(100 * (base - v) / base, 1) for v in t["mean_cm"]]
    t.insert(1, "variant", ["Base (tracker)"] + [VARIANT_LABELS[v] for v in variants])
    t.insert(2, "table1", ["" if m == "base" else ("yes" if m == method_name(TABLE1_VARIANT) else "")
                           for m in t["method"]])
    claims = [(method_name(v), "<", "base") for v in variants]
    claims += [(method_name(v), "<", method_name(TABLE1_VARIANT)) for v in variants if v != TABLE1_VARIANT
               and TABLE1_VARIANT in variants]
    checks = ordering_checks(err, claims)
    surf = ordering_checks(err, [(method_name(v), "<", "base") for v in variants], column="surface_cm")
    cat = summary_table(err, methods, by="category")
    md = ["## Contour baseline variants on the test frames of " + ", ".join(sorted(set(err["subject"]))), "",
          md_table(t[["method", "variant", "table1", "frames", "mean_cm", "ci95_lo_cm", "ci95_hi_cm", "vs_base_pct",
                      "true_mean_cm", "surface_mean_cm", "registration_mean_cm"]]), "",
          f"Test takes: {', '.join(sorted(set(err['take'])))} (the first "
          f"{proto.get('takes_per_subject') or 'all'} test take(s) of each subject). "
          f"Table 1's \"Contour\" row is the `{TABLE1_VARIANT}` variant (the `contour_baseline` stage's "
          "`Corrected/contour_baseline` mesh, read here as Table 1 reads it); the other variants are fitted here "
          "with the same personal blendshapes (all of the subject's training takes).", "",
          "## Orderings (paired bootstrap, primary metric)", "", md_table(checks), "",
          "## Orderings on the surface distance (correspondence-free)", "", md_table(surf), "",
          "## By category (mean cm, primary metric)", "",
          md_table(cat.pivot(index="category", columns="method", values="mean_cm")[methods].reset_index().round(3)),
          ""]
    tables = [t.assign(section="test"), cat.assign(section="category")]
    sel_err = None
    if proto.get("selection", True):
        sel_err = selection_errors(ds, exp, subs, variants, int(proto.get("selection_frames", 20)))
        if len(sel_err):
            st = summary_table(sel_err, methods)
            best = st[st["method"] != "base"].sort_values("mean_cm").iloc[0]
            t1 = st[st["method"] == method_name(TABLE1_VARIANT)]
            sc = ordering_checks(sel_err, [(str(best["method"]), "<", method_name(TABLE1_VARIANT))]) \
                if best["method"] != method_name(TABLE1_VARIANT) and len(t1) else None
            clearly = sc is not None and sc["holds"].iloc[0] == "yes"
            verdict = (f"Best on the training takes: `{best['method']}` ({best['mean_cm']:.4f} cm). "
                       + (f"It is better than Table 1's `{TABLE1_VARIANT}` with 95% confidence on these frames; "
                          f"Table 1 still uses `{TABLE1_VARIANT}` (the stage's default, `contour_baseline.TABLE1_VARIANT`, is "
                          "not switched by a run's numbers: switching it is a code change, to be made on this "
                          "evidence from the default profile)." if clearly else
                          f"Table 1's `{TABLE1_VARIANT}` is not clearly beaten there, so Table 1 keeps it."))
            md += ["## Selection on training takes (leave-take-out; what a choice of variant may look at)", "",
                   f"Each training subject's last training take, up to its first "
                   f"{int(proto.get('selection_frames', 20))} frames, with the personal blendshapes built from the "
                   "subject's other training takes.", "",
                   md_table(st[["method", "frames", "mean_cm", "ci95_lo_cm", "ci95_hi_cm", "true_mean_cm",
                                "registration_mean_cm"]]), ""]
            if sc is not None:
                md += [md_table(sc), ""]
            md += [verdict, ""]
            tables.append(st.assign(section="selection (training takes)"))
    md.append(proto.get("paper_note", ""))
    return "\n".join(md), pd.concat(tables, ignore_index=True), err
