"""The tracker's section of ``reports/front_end.md``: lip-region error per frame category, frames/s.

Evaluation only (reads the synthetic world's truth). Takes that already carry a Coarse mesh are
evaluated as written; the others are tracked in memory with the default settings (nothing is
written), so the report can be regenerated on a fresh dataset.
"""

from __future__ import annotations

import os
import time

from liplab.errors import InputError
from liplab.evaluation.metrics import lip_error
from liplab.tracking.evaluate import load_correspondence, resample_truth

__all__ = ["evaluate_dataset", "summarize", "report", "HARD", "EASY"]

HARD = ("rolling", "pucker", "sticky")
EASY = ("neutral", "speech")
PAPER_BASE = "0.40 ± 0.14"


def _attr(take, prim, name, default=None):
    try:
        return take.read_attribute(prim, name)
    except InputError:
        return default


def evaluate_dataset(root: str | os.PathLike, *, model=None, settings=None, kinds: tuple[str, ...] | None = None,
                     camera: str = "mono"):
    """Per-frame tracker errors of every take with ground truth.

    Returns ``(frames, speed)``: a DataFrame with columns subject, take, kind, condition, frame,
    category, tracked, error_cm, source ("written" or "in-memory"), and a dict with the frames and
    solver seconds the frames/s figure is based on.
    """
    import pandas as pd

    from liplab.dataset import Dataset
    from liplab.tracking.fit import TrackerSettings
    from liplab.tracking.landmarks import StoredLandmarks
    from liplab.face_model import FaceModel
    from liplab.tracking.run import subject_identity, track_take

    ds = Dataset.open(root)
    model = model or FaceModel.for_dataset(ds.root)
    st = settings or TrackerSettings()
    tri, bary = load_correspondence(ds.root, model.n_vertices)
    source = StoredLandmarks()
    rows, frames_timed, seconds = [], 0, 0.0
    for sname in ds.subjects():
        subj = ds.subject(sname)
        ident = None
        for tname in subj.takes():
            take = subj.take(tname)
            kind = _attr(take, "", "kind", "take")
            if kinds is not None and kind not in kinds:
                continue
            if "GroundTruth" not in take.meshes():
                continue
            if "Coarse" in take.meshes():
                topo = _attr(take, "Tracker/Coarse", "modelTopology")
                if topo is not None and topo != model.topology_hash:
                    raise InputError(f"take {sname}/{tname}: Coarse mesh was tracked with model topology {topo}, "
                                     f"not {model.topology_hash}")
                C = take.read_mesh("Coarse")
                tracked = take.read_frame_data("Tracker/Coarse", "tracked").astype(bool)
                fps = _attr(take, "Tracker/Coarse", "framesPerSecond")
                if fps:
                    frames_timed += len(C)
                    seconds += len(C) / float(fps)
                how = "written"
            else:
                if ident is None:
                    ident, _ = subject_identity(subj, model, source, camera, st, write=False)
                tr, _ = track_take(take, model, ident, source, camera, st)
                C = tr.vertices(model, ident)
                tracked = tr.tracked
                frames_timed += len(C)
                seconds += tr.seconds
                how = "in-memory"
            H = take.read_mesh("GroundTruth")
            H_hat = resample_truth(H, take.read_faces("GroundTruth"), tri, bary)
            err = lip_error(C, H_hat, model.mouth_vertices, model.lip_vertices)
            cats = take.categories() or ["unlabelled"] * len(err)
            cond = _attr(take, "", "condition", "")
            for f in range(len(err)):
                rows.append({"subject": sname, "take": tname, "kind": kind, "condition": cond, "frame": f,
                             "category": cats[f], "tracked": bool(tracked[f]), "error_cm": float(err[f]),
                             "source": how})
    if not rows:
        raise InputError(f"dataset {ds.root}: no take with GroundTruth to evaluate the tracker on")
    return pd.DataFrame(rows), {"frames": frames_timed, "seconds": seconds}


def summarize(frames):
    """Table: per split (take kind) and category, plus hard/easy/all rows — frames, mean, std (cm)."""
    import pandas as pd

    df = frames[frames.tracked]
    out = []

    def add(split, cat, sub):
        if len(sub):
            out.append({"split": split, "category": cat, "frames": len(sub), "mean_cm": sub.error_cm.mean(),
                        "std_cm": sub.error_cm.std(ddof=0)})

    order = [k for k in ("test", "train", "outdoor", "reference") if k in set(df.kind)]
    order += sorted(set(df.kind) - set(order))
    for split in order:
        s = df[df.kind == split]
        for cat in sorted(set(s.category)):
            add(split, cat, s[s.category == cat])
        add(split, "hard (" + "/".join(HARD) + ")", s[s.category.isin(HARD)])
        add(split, "easy (" + "/".join(EASY) + ")", s[s.category.isin(EASY)])
        add(split, "all", s)
    return pd.DataFrame(out)


def report(dataset_root: str | os.PathLike, *, model=None, settings=None) -> tuple[str, "object"]:
    """(Markdown section, summary table) of the coarse tracker's error against the truth."""
    t0 = time.perf_counter()
    frames, speed = evaluate_dataset(dataset_root, model=model, settings=settings)
    table = summarize(frames)
    fps = speed["frames"] / speed["seconds"] if speed["seconds"] > 0 else float("nan")
    untracked = int((~frames.tracked).sum())

    def cell(split, cat):
        r = table[(table.split == split) & (table.category == cat)]
        return None if r.empty else r.iloc[0]

    lines = ["## Coarse monocular tracker", "",
             f"Dataset `{dataset_root}`; tracker error = mean distance over the tracker model's lip vertices "
             f"between C_f and the truth resampled at the tracker vertices (true correspondence), after a "
             f"per-frame rigid alignment on the mouth region; untracked frames ({untracked}) excluded. "
             f"Paper's base tracker: {PAPER_BASE} cm; the world's difficulty target (0.2–0.6 cm, larger on "
             f"{'/'.join(HARD)} than on {'/'.join(EASY)} frames) is checked on the *training* takes — the "
             f"world is never tuned on the test takes, whose error is reported for information.", ""]
    train_all = cell("train", "all")
    if train_all is not None:
        verdict = "within" if 0.2 <= train_all.mean_cm <= 0.6 else "**outside**"
        lines.append(f"- Training takes: **{train_all.mean_cm:.3f} ± {train_all.std_cm:.3f} cm** over "
                     f"{int(train_all.frames)} frames ({verdict} the 0.2–0.6 cm target).")
    test_all = cell("test", "all")
    if test_all is not None:
        lines.append(f"- Test takes: {test_all.mean_cm:.3f} ± {test_all.std_cm:.3f} cm over "
                     f"{int(test_all.frames)} frames.")
        per = frames[frames.tracked & (frames.kind == "test")].groupby("subject")["error_cm"].mean()
        if len(per) > 1:
            lines.append("- Test takes per subject (mean cm): " + ", ".join(f"{k} {v:.3f}" for k, v in per.items())
                         + ".")
    for split in ("test", "train"):
        h, e = cell(split, "hard (" + "/".join(HARD) + ")"), cell(split, "easy (" + "/".join(EASY) + ")")
        if h is not None and e is not None:
            lines.append(f"- {split.capitalize()} takes: hard frames {h.mean_cm:.3f} cm ({int(h.frames)}) vs easy "
                         f"frames {e.mean_cm:.3f} cm ({int(e.frames)}): ratio {h.mean_cm / e.mean_cm:.2f}.")
    lines.append(f"- Speed: {fps:.0f} frames/s (solver time over {speed['frames']} frames; "
                 f"`liplab bench tracking` compares it with a scipy least-squares reference).")
    lines += ["", "| split | category | frames | error (cm) mean ± std |", "|---|---|---:|---|"]
    for r in table.itertuples():
        lines.append(f"| {r.split} | {r.category} | {r.frames} | {r.mean_cm:.3f} ± {r.std_cm:.3f} |")
    lines.append("")
    lines.append(f"_Evaluated in {time.perf_counter() - t0:.1f} s; takes without a Coarse mesh were tracked in "
                 f"memory with the default settings._")
    return "\n".join(lines) + "\n", table
