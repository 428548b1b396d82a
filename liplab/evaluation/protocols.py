"""The paper's evaluation protocols (``liplab/data/protocols/*.toml``), run by ``liplab evaluate
PROTOCOL --dataset DIR``: Table 1, Tables 2/3, affine vs RBF, hyperparameters, outdoor and unseen
subjects, the synthetic world and the front end. The diagnosis ladder and the beyond-paper studies
register themselves from their own modules (imported below).

Each protocol writes ``reports/<name>.md`` (tables rendered from the CSV, the command that made
them, the paper's published numbers beside ours where the paper has them) and ``reports/<name>.csv``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

from liplab.errors import InputError
from liplab.evaluation import ladder  # noqa: F401  (registers the ladder protocol)
from liplab.evaluation import temporal  # noqa: F401  (registers the temporal and ood protocols)
from liplab.evaluation import contour_variants  # noqa: F401  (registers the contour_variants protocol)
from liplab.evaluation import rotation  # noqa: F401  (registers the rotation protocol)
from liplab.evaluation import learning_curve  # noqa: F401  (registers the learning_curve protocol)
from liplab.evaluation.experiments import Experiment, ModelSpec, standard_specs, test_takes
from liplab.evaluation.registry import (METHOD_LABELS, PROTOCOLS, ProtocolSkipped, load_protocol,  # noqa: F401
                                        model_for, protocol, protocol_names)
from liplab.evaluation.tables import (category_checks, check_subjects, collect_errors, fmt, header, md_table,
                                      ordering_checks, shown, summary_table, take_errors)
from liplab.io_utils import atomic_write_text
from liplab.log import log

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


@protocol("table1", "test_subjects", "test_takes", "regressor", "features", "methods")
def run_table1(proto, ds, exp):
    from liplab.evaluation.experiments import train_subjects

    subjects = proto.get("test_subjects") or train_subjects(ds)
    check_subjects(ds, subjects, "test subjects")
    methods = proto.get("methods", ["base", "contour", "ps", "ms", "gr"])
    specs = standard_specs(ds, regressor=proto.get("regressor", "rbf"), feature_set=proto.get("features", "combined"))
    pairs = test_takes(ds, subjects, proto.get("test_takes"))
    err = collect_errors(exp, pairs, methods, specs)
    main = summary_table(err, methods)
    paper = proto.get("paper", {})
    main["paper_cm"] = [(fmt(*paper[m]) if m in paper else "") for m in main["method"]]
    main["label"] = [METHOD_LABELS.get(m, m) for m in main["method"]]
    cat = summary_table(err, methods, by="category")
    subj = summary_table(err, methods, by="subject")
    claims = [("ms", "<", "base"), ("ps", "<", "base"), ("gr", "<", "base"), ("ms", "<", "contour"),
              ("ps", "<", "contour"), ("gr", "<", "contour"), ("contour", "<=", "base"), ("gr", "within15%", "ms")]
    checks = ordering_checks(err, claims)
    surf = ordering_checks(err, [(m, "<", "base") for m in ("ms", "ps", "gr", "contour")], column="surface_cm")
    worse = category_checks(err, methods)
    shown = main[["label", "frames", "mean_cm", "std_cm", "ci95_lo_cm", "ci95_hi_cm", "true_mean_cm", "surface_mean_cm",
                  "registration_mean_cm", "paper_cm"]]
    md = ["## Tracking error (all test frames of " + ", ".join(subjects) + ")", "", md_table(shown), "",
          proto.get("paper_note", ""), "", "## Orderings (paired bootstrap over the same frames, 95%, primary metric)",
          "", md_table(checks), "", "## Orderings on the surface distance (correspondence-free)", "",
          md_table(surf), "", "## Categories made worse or better than Base (paired bootstrap, primary metric)", "",
          md_table(worse), "", "## By category (mean cm, primary metric)", "",
          md_table(cat.pivot(index="category", columns="method", values="mean_cm").reset_index().round(3)), "",
          "## By subject (mean cm, primary metric)", "",
          md_table(subj.pivot(index="subject", columns="method", values="mean_cm").reset_index().round(3))]
    table = pd.concat([main.assign(section="all"), cat.assign(section="category"), subj.assign(section="subject")],
                      ignore_index=True)
    return "\n".join(md), table, err


def _cv_rows(exp, spec: ModelSpec):
    cv = exp.cv_table(spec)
    if cv is None or len(cv) == 0:
        return None
    best = cv.loc[cv["val_error"].idxmin()]
    return {"model": spec.name, "regressor": spec.regressor, "features": spec.feature_set,
            "cv_rms": round(float(np.sqrt(best["val_error"])), 5),
            "cv_rms_std": round(float(0.5 * best.get("val_error_std", np.nan) / np.sqrt(best["val_error"])), 5),
            "sigma": float(best["sigma"]) if "sigma" in best else np.nan, "lam": float(best["lam"]),
            "prototype_stride": int(best["prototype_stride"]) if "prototype_stride" in best else np.nan,
            "folds": int(best.get("n_folds", 0))}


def run_features(proto, ds, exp, *, cv: bool):
    from liplab.evaluation.experiments import train_subjects

    subs = tuple(train_subjects(ds))
    fsets = proto.get("feature_sets", ["pca", "distances", "combined"])
    specs = {f: ModelSpec(f"ms_rbf_{f}", "rbf", f, subs) for f in fsets}
    paper = proto.get("paper", {})
    if cv:
        rows = [_cv_rows(exp, specs[f]) for f in fsets]
        t = pd.DataFrame([r for r in rows if r])
        t["paper"] = [fmt(*paper[f]) if f in paper else "" for f in t["features"]]
        md = ["## Cross-validation error of the correction layer (RMS over held-out clips, leave-clips-out)", "",
              md_table(t), "", proto.get("paper_note", "")]
        return "\n".join(md), t, None
    subjects = proto.get("test_subjects") or list(subs)
    check_subjects(ds, subjects, "test subjects")
    pairs = test_takes(ds, subjects, proto.get("test_takes"))
    err = take_errors(exp, [(s, tk, ["base"], {f: specs[f] for f in fsets}, {}) for s, tk in pairs], {})
    methods = ["base"] + fsets
    t = summary_table(err, methods)
    t["paper_cm"] = [fmt(*paper[m]) if m in paper else "" for m in t["method"]]
    checks = ordering_checks(err, [("combined", "<", "pca"), ("combined", "<", "distances")])
    md = ["## Tracking error by feature set (MS, RBF)", "", md_table(t), "", proto.get("paper_note", ""), "",
          "## Orderings (paired bootstrap)", "", md_table(checks)]
    return "\n".join(md), t, err


@protocol("affine_vs_rbf", "test_subjects", "test_takes", "features")
def run_affine_vs_rbf(proto, ds, exp):
    from liplab.evaluation.experiments import train_subjects

    subs = tuple(train_subjects(ds))
    f = proto.get("features", "combined")
    specs = {r: ModelSpec(f"ms_{r}_{f}", r, f, subs) for r in ("affine", "rbf")}
    rows = [_cv_rows(exp, specs[r]) for r in ("affine", "rbf")]
    cvt = pd.DataFrame([r for r in rows if r])
    subjects = proto.get("test_subjects") or list(subs)
    pairs = test_takes(ds, subjects, proto.get("test_takes"))
    err = take_errors(exp, [(s, tk, ["base"], {r: specs[r] for r in ("affine", "rbf")}, {}) for s, tk in pairs], {})
    t = summary_table(err, ["base", "affine", "rbf"])
    checks = ordering_checks(err, [("rbf", "<", "affine"), ("affine", "<", "base")])
    md = ["## Cross-validation error (RMS of the correction layer on held-out clips)", "", md_table(cvt), "",
          "## Tracking error on the test takes (MS)", "", md_table(t), "", "## Orderings", "", md_table(checks), "",
          proto.get("paper_note", "")]
    table = pd.concat([cvt.assign(section="cv"), t.assign(section="tracking")], ignore_index=True)
    return "\n".join(md), table, err


@protocol("hyperparameters", "features", "sigmas", "lambdas")
def run_hyperparameters(proto, ds, exp):
    from liplab.evaluation.experiments import train_subjects

    subs = tuple(train_subjects(ds))
    spec = ModelSpec(f"ms_rbf_{proto.get('features', 'combined')}", "rbf", proto.get("features", "combined"), subs)
    cv = exp.cv_table(spec).copy()
    cv["cv_rms"] = np.sqrt(cv["val_error"])
    best = cv.loc[cv["val_error"].idxmin()]
    md = []
    stride_note = ""
    if "prototype_stride" in cv.columns:
        per = cv.loc[cv.groupby("prototype_stride")["val_error"].idxmin()].sort_values("prototype_stride",
                                                                                       ascending=False)
        per = per.assign(prototypes_per_clip_frames=[f"every {int(k)}th" if k > 1 else "every" for k in
                                                     per["prototype_stride"]])
        md += ["## Prototype spacing (best λ, σ for each)", "",
               md_table(per[["prototype_stride", "prototypes_per_clip_frames", "sigma", "lam", "cv_rms"]].round(5)),
               ""]
        stride_note = f", prototypes every {int(best['prototype_stride'])} training frame(s)"
        grid = cv[cv["prototype_stride"] == best["prototype_stride"]]
    else:
        grid = cv
    piv = grid.pivot(index="lam", columns="sigma", values="cv_rms").round(5)
    md += [f"## λ/σ cross-validation grid (RBF, MS, {spec.feature_set} features{stride_note}): RMS layer error", "",
           md_table(piv.reset_index()), "",
           f"Best: σ = {best['sigma']:g}, λ = {best['lam']:g}{stride_note} (RMS {np.sqrt(best['val_error']):.5f}). "
           "σ is in units of the RMS per-feature distance between standardized feature vectors "
           "(φ = exp(-|p-f|² / (M σ²))); λ multiplies the squared weight norm of a sum over frames. "
           "The prototype spacing is cross-validated too: the paper's every-10th-frame rule was made for "
           "~3,300 training frames.", "",
           proto.get("paper_note", ""), "", "Figure: `hyperparameters.png`."]
    return "\n".join(md), cv, None


@protocol("outdoor", "outdoor_subjects", "unseen_subjects")
def run_outdoor(proto, ds, exp):
    from liplab.evaluation.experiments import train_subjects

    specs = standard_specs(ds)
    groups = []
    man = ds.manifest()
    # outdoor takes (another camera and light) of any subject; the test takes of held-out subjects
    outdoor = proto.get("outdoor_subjects") or ds.subjects()
    for s, t in man.takes_with("outdoor", [x for x in outdoor if x in ds.subjects()]):
        groups.append((s, t, "outdoor"))
    trained = set(train_subjects(ds))
    unseen = proto.get("unseen_subjects") or man.held_out_subjects()
    for s in unseen:
        if s in ds.subjects():
            if s in trained:
                raise InputError(f"protocol lists {s} as unseen but it has training takes")
            groups += [(s, t, "unseen studio") for _, t in man.takes_with("test", [s])]
    if not groups:
        raise ProtocolSkipped("the dataset has none of the protocol's outdoor or unseen-subject takes")
    err = take_errors(exp, [(s, tk, ["base", "ms", "gr"] + (["ps"] if f"ps:{s}" in specs else []), {},
                             {"group": f"{g}: {s}"}) for s, tk, g in groups], specs, write=True)
    t = summary_table(err, ["base", "ps", "ms", "gr"], by="group")
    checks = ordering_checks(err, [("gr", "<", "base"), ("ms", "<", "base")])
    md = ["## Outdoor takes (phone camera, other lighting, more head motion) and unseen subjects", "",
          md_table(t.pivot(index="group", columns="method", values="mean_cm").reset_index().round(3)), "",
          md_table(t), "", "## Orderings (all frames of these takes)", "", md_table(checks), "",
          proto.get("paper_note", "")]
    return "\n".join(md), t, err


@protocol("table2", "feature_sets")
def run_table2(proto, ds, exp):
    return run_features(proto, ds, exp, cv=True)


@protocol("table3", "feature_sets", "test_subjects", "test_takes")
def run_table3(proto, ds, exp):
    return run_features(proto, ds, exp, cv=False)


def _learning_curve_figure(table, path):
    from liplab.evaluation import figures

    return figures.learning_curve(table, path)


#: protocols that draw their figure from their own table when they run (``liplab evaluate`` too)
PROTOCOL_FIGURES = {"learning_curve": _learning_curve_figure}


def run(name_or_path: str, dataset, *, reports: Path = Path("reports"), exp: Experiment | None = None) -> Path:
    """Run one protocol; write reports/<name>.md and .csv (and <name>_frames.csv); return the .md path."""
    from liplab.dataset import Dataset

    proto = load_protocol(name_or_path)
    ds = dataset if hasattr(dataset, "root") else Dataset.open(dataset)
    exp = exp or Experiment(ds)
    t0 = time.perf_counter()
    reports = Path(reports)
    reports.mkdir(parents=True, exist_ok=True)
    name = proto["protocol"]
    try:
        body, table, err = PROTOCOLS[name].run(proto, ds, exp)
    except ProtocolSkipped as why:
        atomic_write_text(reports / f"{name}.md", header(proto, ds) + f"\n**Skipped on this dataset:** {why}\n")
        log(f"protocol {name} skipped: {why}; wrote {reports / (name + '.md')}")
        raise
    atomic_write_text(reports / f"{name}.csv", table.to_csv(index=False))
    if name in PROTOCOL_FIGURES:        # a figure drawn from the protocol's own table only
        PROTOCOL_FIGURES[name](table, reports / f"{name}.png")
    if err is not None:
        atomic_write_text(reports / f"{name}_frames.csv", err.to_csv(index=False))
    md = header(proto, ds, time.perf_counter() - t0, exp if err is not None else None) + "\n" + body + "\n\n" + \
        f"Data: `{name}.csv`" + (f", per-frame errors `{name}_frames.csv`" if err is not None else "") + ".\n"
    atomic_write_text(reports / f"{name}.md", md)
    log(f"wrote {reports / (name + '.md')} and {reports / (name + '.csv')}")
    return reports / f"{name}.md"


@protocol("synth", "max_frames")
def run_synth(proto, ds, exp):
    """The synthetic world: generation time per stage and the tracker's representational floor."""
    import json

    from liplab.synth import honesty
    from liplab.synth.performance import EASY_CATEGORIES, HARD_CATEGORIES
    from liplab.synth.recipe import parse_recipe

    if not ds.recipe_text:
        raise ProtocolSkipped(f"{ds.root} was not generated by `liplab synth` (no recipe): nothing to report")
    raw = tomllib.loads(ds.recipe_text)
    rec = parse_recipe(raw, ds.provenance.get("profile", "default"))
    log_path = ds.root / "generation_log.json"
    gen = json.loads(log_path.read_text()) if log_path.exists() else {}
    controls, cats, idents = {}, {}, {}
    for s in ds.subjects():
        if not rec.subjects[s].train:
            continue
        C, cc = [], []
        for t in ds.subject(s).takes():
            p = ds.root / s / "truth" / f"{t}.npz"
            if ds.manifest().takes.get((s, t)) is None or ds.manifest().role(s, t) != "train" or not p.exists():
                continue
            z = np.load(p, allow_pickle=False)
            C.append(z["controls"].astype(np.float64))
            cc += [str(c) for c in z["categories"]]
        if C:
            controls[s], cats[s], idents[s] = np.concatenate(C), cc, rec.subjects[s].identity
    floor = honesty.floor_table(idents, controls, cats, max_frames_per_category=int(proto.get("max_frames", 40)),
                                executor=getattr(exp, "executor", None))   # on a cluster: one task per group
    per_cat = floor.groupby("category").apply(
        lambda g: pd.Series({"frames": int(g["frames"].sum()),
                             "floor_cm": round(float(np.average(g["floor_cm"], weights=g["frames"])), 4),
                             "surface_floor_cm": round(float(np.average(g["surface_floor_cm"], weights=g["frames"])), 4),
                             "surface_floor_icp_cm": round(float(np.average(g["surface_floor_icp_cm"],
                                                                           weights=g["frames"])), 4)}),
        include_groups=False).reset_index()
    hard = per_cat[per_cat["category"].isin(HARD_CATEGORIES)]
    easy = per_cat[per_cat["category"].isin(EASY_CATEGORIES)]
    secs = gen.get("seconds", {})
    md = ["## Generation", "",
          f"{gen.get('frames', '?')} frames of {len(ds.subjects())} subjects in {gen.get('seconds_total', float('nan')):.0f} s "
          f"wall time ({gen.get('workers') or 1} worker(s)); summed stage times (s): "
          + ", ".join(f"{k} {v:.0f}" for k, v in secs.items()), "",
          "## The tracker's representational floor (best linear-model fit to the truth)", "",
          "Identity fitted once on the subject's neutral; 75 expression weights in [0, 1] per frame by bounded "
          "least squares on the mouth region. `floor_cm`: mean lip-region vertex distance of that fit to the truth "
          "(true correspondence); `surface_floor_cm`: the same fit's mean lip distance to the HQ surface (no "
          "correspondence: what of the floor is *shape*, not sliding); `surface_floor_icp_cm`: a lower bound of "
          "the surface floor — the weights refitted by ICP against the HQ surface, so sliding costs nothing. "
          f"Training subjects only (the world's difficulty is checked on training data, never on test takes); "
          f"up to {int(proto.get('max_frames', 40))} frames per subject and category (seeded subsample).", "",
          md_table(per_cat), "",
          f"Hard categories (rolling, pucker, sticky), frame-weighted: floor "
          f"{np.average(hard['floor_cm'], weights=hard['frames']):.3f} cm true correspondence, "
          f"{np.average(hard['surface_floor_cm'], weights=hard['frames']):.3f} cm surface "
          f"({np.average(hard['surface_floor_icp_cm'], weights=hard['frames']):.3f} cm with the ICP refit); "
          f"easy (neutral, speech): {np.average(easy['floor_cm'], weights=easy['frames']):.3f} cm true, "
          f"{np.average(easy['surface_floor_cm'], weights=easy['frames']):.3f} cm surface.", "",
          "## Per subject (cm)", "",
          md_table(floor.pivot(index="category", columns="subject", values="floor_cm").round(3).reset_index()), "",
          "Contact sheet: `contact_sheet.png`."]
    return "\n".join(md), floor, None




@protocol("front_end", "detectors", "inpaint_step", "tolerance_px", "contour_frames")
def run_front_end(proto, ds, exp):
    """Inpainting quality, contour F-measures and the coarse tracker's error (reports/front_end.md)."""
    from liplab.contours.run import evaluate_dataset as contours_eval, rows_markdown
    from liplab.inpaint import report as inpaint_report
    from liplab.tracking import report as tracking_report

    models = ds.root / proto.get("detectors", "detectors")
    parts, tables = [], []
    ex = getattr(exp, "executor", None)      # on a cluster: one task per take / per condition
    if any((ds.root / s / "truth" / "clean").is_dir() for s in ds.subjects()):
        md_i, df_i = inpaint_report(ds.root, step=int(proto.get("inpaint_step", 1)), executor=ex)
        parts += [md_i]                        # (the section brings its own heading)
        tables.append(df_i.assign(section="inpainting"))
    else:   # a capture (or plain-file import) has no hidden un-tattooed frames to score the inpainting against
        parts += ["## Tattoo inpainting (§3.2.1)", "", "Not measured: the dataset has no hidden un-tattooed frames "
                  "(`<subject>/truth/clean/`, which only `liplab synth` writes).", ""]
    tol = float(proto.get("tolerance_px", 2.0))
    if (models / "detectors.json").exists():
        rows = contours_eval(ds.root, models, tol_px=tol, max_frames=proto.get("contour_frames"), executor=ex)
        parts += ["## Lip contours (§3.2.2)", "",
                  rows_markdown(rows, tol_px=tol, command=f"liplab contours evaluate {shown(ds.root)} --models {shown(models)}")]
        tables.append(pd.DataFrame(rows).assign(section="contours"))
    else:
        parts += ["## Lip contours (§3.2.2)", "", f"No trained detectors at {models}: run `liplab contours train`."]
    md_t, df_t = tracking_report(ds.root)
    parts += [md_t.replace("## Coarse monocular tracker", "## Coarse monocular tracker (§3.2)", 1)
              .replace(f"`{ds.root}`", f"`{shown(ds.root)}`")]
    tables.append(df_t.assign(section="tracking"))
    return "\n".join(parts), pd.concat(tables, ignore_index=True), None






