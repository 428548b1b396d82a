"""Tables every protocol shares: per-frame errors of methods on test takes (one task per take on
the experiment's executor), summaries with bootstrap intervals, paired orderings, per-category
verdicts, and the report header and metrics note.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from liplab.errors import InputError
from liplab.evaluation.experiments import METRIC_COLUMNS, METRIC_LABELS, Experiment, frame_errors
from liplab.evaluation.metrics import bootstrap_ci, paired_bootstrap
from liplab.evaluation.registry import model_for


def check_subjects(ds, subjects, what):
    missing = [s for s in subjects if s not in ds.subjects()]
    if missing:
        raise InputError(f"protocol names {what} {', '.join(missing)} that the dataset lacks "
                         f"(it has {', '.join(ds.subjects())})")


def fmt(m, s=None):
    return f"{m:.3f}" if s is None else f"{m:.3f} ± {s:.3f}"


def md_table(df: pd.DataFrame) -> str:
    cols = list(df.columns)
    lines = ["| " + " | ".join(str(c) for c in cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    for _, r in df.iterrows():
        lines.append("| " + " | ".join(str(r[c]) for c in cols) + " |")
    return "\n".join(lines)


def method_meshes(exp: Experiment, subject: str, take: str, methods: list[str], specs: dict, *,
                  write: bool = True) -> dict[str, np.ndarray]:
    """World meshes of each method on one test take (base = tracker, contour = model-based baseline)."""
    tk = exp.ds.subject(subject).take(take)
    out = {}
    for m in methods:
        if m == "base":
            out[m] = tk.read_mesh("Coarse").astype(np.float64)
        elif m == "contour":
            if "Corrected/contour_baseline" in tk.meshes():
                out[m] = tk.read_mesh("Corrected/contour_baseline").astype(np.float64)
        else:
            spec = model_for(m, subject, specs)
            if spec is not None:
                out[m] = exp.corrected(spec, subject, take, write=write)
    return out


def collect_errors(exp, pairs, methods, specs, *, surface=True) -> pd.DataFrame:
    """Per-frame errors of ``methods`` on the test takes ``pairs`` (corrected meshes written to the takes)."""
    return take_errors(exp, [(s, t, methods, {}, {}) for s, t in pairs], specs, surface=surface, write=True)


def summary_table(err: pd.DataFrame, methods, *, by: str | None = None, seed: int = 0) -> pd.DataFrame:
    """Mean ± std and bootstrap 95% interval of the primary metric (``error_cm``) per method (and
    group), beside the means of every metric (true correspondence, surface, registration-based)."""
    rows = []
    err = err[err["tracked"]]
    groups = [("all", err)] if by is None else [("all", err)] + list(err.groupby(by))
    for g, sub in groups:
        for m in methods:
            rows_m = sub[sub["method"] == m]
            v = rows_m["error_cm"].to_numpy()
            v = v[np.isfinite(v)]
            if v.size == 0:
                continue
            lo, hi = bootstrap_ci(v, seed=seed)
            row = {(by or "group"): g, "method": m, "frames": int(v.size), "mean_cm": round(float(v.mean()), 4),
                   "std_cm": round(float(v.std()), 4), "ci95_lo_cm": round(lo, 4), "ci95_hi_cm": round(hi, 4)}
            for metric, col in METRIC_COLUMNS.items():
                x = rows_m[col].to_numpy() if col in rows_m else np.array([np.nan])
                row[f"{metric}_mean_cm"] = round(float(np.nanmean(x)), 4) if np.isfinite(x).any() else np.nan
            rows.append(row)
    return pd.DataFrame(rows)


def ordering_checks(err: pd.DataFrame, claims: list[tuple[str, str, str]], *, column: str = "error_cm"
                    ) -> pd.DataFrame:
    """Paired bootstrap on the same frames for claims (a, relation, b): '<' or '<=' or 'within15%',
    on the primary metric (``error_cm``) or another per-frame error column."""
    err = err[err["tracked"]]
    piv = err.pivot_table(index=["subject", "take", "frame"], columns="method", values=column)
    rows = []
    for a, rel, b in claims:
        if a not in piv or b not in piv:
            rows.append({"claim": f"{a} {rel} {b}", "holds": "not evaluated (method missing)"})
            continue
        ab = piv[[a, b]].dropna()
        lo, hi, p = paired_bootstrap(ab[a].to_numpy(), ab[b].to_numpy())
        ma, mb = ab[a].mean(), ab[b].mean()
        if rel == "<":
            holds = hi < 0
        elif rel == "<=":
            holds = lo <= 0 and ma <= mb * 1.0 + 1e-12 or hi < 0
        else:  # within15%
            holds = abs(ma - mb) <= 0.15 * mb
        rows.append({"claim": f"{a} {rel} {b}", "mean_a_cm": round(ma, 4), "mean_b_cm": round(mb, 4),
                     "diff_ci95_lo_cm": round(lo, 4), "diff_ci95_hi_cm": round(hi, 4),
                     "holds": "yes" if holds else "no"})
    return pd.DataFrame(rows)


def category_checks(err: pd.DataFrame, methods, *, base: str = "base") -> pd.DataFrame:
    """Per category: each method's mean difference to ``base`` on the same frames (primary metric)
    with its paired-bootstrap 95% interval; 'worse' when the whole interval is above 0."""
    err = err[err["tracked"]]
    rows = []
    for cat, sub in err.groupby("category"):
        piv = sub.pivot_table(index=["subject", "take", "frame"], columns="method", values="error_cm")
        for m in methods:
            if m == base or m not in piv or base not in piv:
                continue
            ab = piv[[m, base]].dropna()
            if len(ab) < 2:
                continue
            lo, hi, _ = paired_bootstrap(ab[m].to_numpy(), ab[base].to_numpy())
            rows.append({"category": cat, "method": m, "frames": len(ab),
                         "diff_cm": round(float((ab[m] - ab[base]).mean()), 4), "ci95_lo_cm": round(lo, 4),
                         "ci95_hi_cm": round(hi, 4),
                         "verdict": "worse" if lo > 0 else ("better" if hi < 0 else "not different")})
    return pd.DataFrame(rows)


def shown(path) -> str:
    """``path`` relative to the working directory when it lies inside it (reports stay valid in a clone)."""
    try:
        return str(Path(path).resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def metrics_note(exp) -> str:
    """What each error column of a report is (which metric is primary on this dataset)."""
    primary = METRIC_LABELS[exp.primary_metric]
    why = ("the dataset knows the true correspondence (synthetic world): the only metric the method cannot have "
           "learned" if exp.primary_metric == "true" else
           "the dataset has no known correspondence, so the correspondence-free surface distance is primary")
    return (f"**Metrics.** Errors are mean lip-region distances in cm after a per-frame rigid alignment on the "
            f"mouth region. The primary metric is **{primary}** ({why}): `mean_cm`, the 95% bootstrap interval "
            f"and every ordering use it. `true_mean_cm`: against the truth resampled through the world's known "
            f"correspondence; `surface_mean_cm`: distance of the lip vertices to the HQ surface after rigid ICP "
            f"(no correspondence at all); `registration_mean_cm`: against the truth resampled through liplab's own "
            f"§4.1 registration — the training targets are built through the same embedding, so this metric "
            f"rewards learning the registration back; it is the paper's protocol and is shown only to compare "
            f"with the paper column.")


def header(proto, ds, seconds=None, exp=None):
    cmd = f"liplab evaluate {proto['protocol']} --dataset {shown(ds.root)}"
    lines = [f"# {proto['title']}", "", proto.get("description", "").strip(), "",
             f"Regenerate: `{cmd}` (or `make reproduce`). Dataset: `{ds.root.name}` "
             f"(profile {ds.provenance.get('profile', '?')}, seed {ds.provenance.get('seed', '?')})."]
    if seconds is not None:
        lines[-1] += f" Wall time {seconds:.0f} s."
    if exp is not None:
        lines += ["", metrics_note(exp)]
    return "\n".join(lines) + "\n"




# --------------------------------------------------------------------- per-take tasks (executor)
def take_errors_task(root: str, models_dir: str, subject: str, take: str, methods: list, specs: dict, extra: dict,
                     columns: dict, surface: bool, write: bool) -> pd.DataFrame:
    """Worker task: per-frame errors of one take (a small DataFrame), exactly as in-process.

    Meshes: :func:`method_meshes` of ``methods`` (writing corrected meshes into the take when
    ``write``), then ``extra`` (label -> ModelSpec, not written); ``columns`` are added as constants.
    Models come from the cache in ``models_dir`` (the coordinator trains them first).
    """
    from liplab.dataset import Dataset

    exp = Experiment(Dataset.open(root), models_dir=Path(models_dir))
    meshes = method_meshes(exp, subject, take, methods, specs, write=write)
    for label, spec in extra.items():
        meshes[label] = exp.corrected(spec, subject, take)
    e = frame_errors(exp, subject, take, meshes, surface=surface)
    for k, v in columns.items():
        e[k] = v
    return e


def _models_used(jobs, specs: dict) -> dict:
    """The ModelSpecs :func:`method_meshes` and the extra meshes of ``jobs`` will use (by name)."""
    used = {}
    for s, _t, methods, extra, _c in jobs:
        for spec in [model_for(m, s, specs) for m in methods] + list(extra.values()):
            if spec is not None:
                used[spec.name] = spec
    return used


def take_errors(exp, jobs, specs: dict, *, surface: bool = True, write: bool = False) -> pd.DataFrame:
    """Per-frame error table of ``jobs`` [(subject, take, methods, extra, columns)]: one
    :func:`take_errors_task` per take on the experiment's executor (in-process by default; the
    same table on a cluster).

    Every model the tasks need is trained (or loaded) here first, so the tasks only load them from
    the model cache and no two workers train the same model.
    """
    from liplab.parallel import Executor, Task

    ex = getattr(exp, "executor", None) or Executor()
    with ex:
        for spec in _models_used(jobs, specs).values():
            exp.get_model(spec)
        tasks = []
        for s, t, methods, extra, columns in jobs:
            n = exp.ds.subject(s).take(t).num_frames
            tasks.append(Task(take_errors_task, (str(exp.ds.root), str(Path(exp.models_dir).resolve()), s, t,
                                                 list(methods), dict(specs), dict(extra), dict(columns), surface,
                                                 write), f"{s}/{t} frames 0-{max(n - 1, 0)}"))
        return pd.concat(ex.run(tasks, desc="evaluate"), ignore_index=True)
