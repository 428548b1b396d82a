"""The learning curve (beyond the paper): MS error on the test takes against the number of training
frames.

MS is trained on a share of every training take — 25, 50, 75 and 100% of its 10-frame segments, a
seeded choice of whole segments in which a smaller share's are a subset of a larger one's
(:func:`liplab.evaluation.experiments.subsample_clips`) — with its own λ/σ cross-validation at each
size, and corrected test takes are measured in every metric. It answers whether more capture
sessions would still pay: a curve still falling at 100% says yes. The 100% point is the MS model of
Table 1 (the same cached model).
"""

from __future__ import annotations

import pandas as pd

from liplab.errors import InputError
from liplab.evaluation.experiments import ModelSpec, standard_specs, test_takes, train_subjects
from liplab.evaluation.registry import protocol
from liplab.evaluation.tables import check_subjects, md_table, ordering_checks, summary_table, take_errors


def _label(fraction: float) -> str:
    return f"ms_{round(100 * fraction)}pct"


@protocol("learning_curve", "fractions", "test_subjects", "test_takes")
def run_learning_curve(proto, ds, exp):
    fractions = sorted({float(f) for f in proto.get("fractions", [0.25, 0.5, 0.75, 1.0])})
    if not fractions or fractions[0] <= 0 or fractions[-1] > 1:
        raise InputError(f"learning_curve: fractions must lie in (0, 1], got {fractions}")
    ms = standard_specs(ds)["ms"]
    specs = {_label(f): (ms if f == 1.0 else ModelSpec(f"{ms.name}_frac{round(100 * f)}", ms.regressor,
                                                       ms.feature_set, ms.subjects, fraction=f))
             for f in fractions}
    if len(specs) < len(fractions):
        raise InputError(f"learning_curve: fractions {fractions} name the same percentage twice")
    subjects = proto.get("test_subjects") or train_subjects(ds)
    check_subjects(ds, subjects, "test subjects")
    pairs = test_takes(ds, subjects, proto.get("test_takes"))
    err = take_errors(exp, [(s, tk, ["base"], specs, {}) for s, tk in pairs], {})
    methods = ["base"] + list(specs)
    t = summary_table(err, methods)
    frac = {m: f for m, f in zip(specs, fractions)}
    t.insert(1, "fraction", [frac.get(m, float("nan")) for m in t["method"]])
    t.insert(2, "train_frames", [exp.get_model(specs[m]).n_train_ if m in specs else 0 for m in t["method"]])
    t.insert(3, "vs_base_pct", [round(100 * (1 - v / float(t.loc[t["method"] == "base", "mean_cm"].iloc[0])), 1)
                                for v in t["mean_cm"]])
    lo, hi = _label(fractions[0]), _label(fractions[-1])
    claims = [(m, "<", "base") for m in specs] + ([(hi, "<", lo)] if lo != hi else [])
    checks = ordering_checks(err, claims)
    surf = ordering_checks(err, claims, column="surface_cm")
    cat = summary_table(err, methods, by="category")
    md = ["## MS error against the number of training frames (all test frames of " + ", ".join(subjects) + ")", "",
          md_table(t[["method", "fraction", "train_frames", "frames", "mean_cm", "ci95_lo_cm", "ci95_hi_cm",
                      "vs_base_pct", "true_mean_cm", "surface_mean_cm", "registration_mean_cm"]]), "",
          "`fraction`: share of every training take's 10-frame segments; `train_frames`: the frames the network "
          "was trained on (its λ, σ and prototype spacing cross-validated at that size); the Base row has no "
          "training. Figure: `learning_curve.png`.", "",
          "## Orderings (paired bootstrap, primary metric)", "", md_table(checks), "",
          "## Orderings on the surface distance (correspondence-free)", "", md_table(surf), "",
          "## By category (mean cm, primary metric)", "",
          md_table(cat.pivot(index="category", columns="method", values="mean_cm")[methods].reset_index().round(4))]
    table = pd.concat([t.assign(section="all"), cat.assign(section="category")], ignore_index=True)
    return "\n".join(md), table, err
