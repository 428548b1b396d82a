"""Figures of the evaluation (matplotlib PNGs in reports/): error heat maps (Fig. 15 style), per-frame
error curves, the λ/σ cross-validation surface, side views of rolling and protrusion frames
(Fig. 11/13 style), and the contact sheet of the synthetic world."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from liplab.io_utils import atomic_path
from liplab.log import log


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight", format="png")
    _plt().close(fig)
    log(f"wrote {path}")
    return path


def error_heatmaps(exp, subject: str, take: str, frame: int, meshes: dict[str, np.ndarray], path: Path,
                   *, vmax: float | None = None) -> Path:
    """Per-vertex lip-region error (cm) of each method on one frame, drawn on the frontal projection."""
    from liplab.correction import truth_world
    from liplab.evaluation.metrics import vertex_error

    plt = _plt()
    tk = exp.ds.subject(subject).take(take)
    ctx = exp.contexts[subject]
    Hh = truth_world(tk, ctx)[frame:frame + 1]
    m = exp.model
    cam = tk.read_camera("mono")
    faces = m.faces[m.mouth_vertices[m.faces].all(1)]
    errs = {k: vertex_error(V[frame:frame + 1], Hh, m.mouth_vertices)[0] for k, V in meshes.items()}
    vmax = vmax or max(float(np.percentile(e[m.mouth_vertices], 99)) for e in errs.values())
    fig, axes = plt.subplots(1, len(meshes), figsize=(3.6 * len(meshes), 3.2))
    axes = np.atleast_1d(axes)
    for ax, (k, V) in zip(axes, meshes.items()):
        p = cam.project(V[frame])
        tpc = ax.tripcolor(p[:, 0], p[:, 1], faces, errs[k], shading="gouraud", cmap="magma", vmin=0, vmax=vmax)
        lip = m.lip_vertices
        ax.set_title(f"{k}: lip mean {errs[k][lip].mean():.3f} cm", fontsize=9)
        ax.set_aspect("equal")
        ax.invert_yaxis()
        ax.axis("off")
    cb = fig.colorbar(tpc, ax=list(axes), shrink=0.85)
    cb.set_label("per-vertex error (cm)")
    fig.suptitle(f"{subject}/{take} frame {frame} ({(tk.categories() or ['?'] * (frame + 1))[frame]})", fontsize=10)
    return _save(fig, path)


def error_curves(frames: pd.DataFrame, subject: str, take: str, methods: list[str], path: Path) -> Path:
    """Per-frame lip error of several methods over one test take, categories shaded."""
    plt = _plt()
    d = frames[(frames["subject"] == subject) & (frames["take"] == take)]
    fig, ax = plt.subplots(figsize=(9, 3.2))
    cats = d[d["method"] == methods[0]].sort_values("frame")["category"].to_numpy()
    palette = {"rolling": "#fde0dd", "pucker": "#e0ecf4", "sticky": "#e5f5e0", "speech": "#f2f2f2",
               "press": "#fff7bc", "smile": "#efedf5"}
    for i, c in enumerate(cats):
        if c in palette:
            ax.axvspan(i - 0.5, i + 0.5, color=palette[c], lw=0)
    for mth in methods:
        s = d[d["method"] == mth].sort_values("frame")
        ax.plot(s["frame"], s["error_cm"], label=mth, lw=1.4)
    ax.set_xlabel("frame")
    ax.set_ylabel("lip-region error (cm)")
    ax.set_title(f"{subject}/{take}: per-frame error (shading: rolling red, pucker blue, sticky green, speech grey)",
                 fontsize=9)
    ax.legend(fontsize=8, ncol=len(methods))
    return _save(fig, path)


def cv_surface(cv: pd.DataFrame, path: Path) -> Path:
    """λ/σ cross-validation surface (RMS layer error), log axes."""
    plt = _plt()
    if "prototype_stride" in cv.columns:      # the λ/σ slice at the selected prototype spacing
        cv = cv[cv["prototype_stride"] == cv.loc[cv["val_error"].idxmin(), "prototype_stride"]]
    piv = cv.pivot(index="lam", columns="sigma", values="val_error")
    Z = np.sqrt(piv.to_numpy())
    fig, ax = plt.subplots(figsize=(5, 4))
    im = ax.imshow(Z, origin="lower", cmap="viridis", aspect="auto")
    ax.set_xticks(range(len(piv.columns)), [f"{x:g}" for x in piv.columns])
    ax.set_yticks(range(len(piv.index)), [f"{x:g}" for x in piv.index])
    ax.set_xlabel("σ")
    ax.set_ylabel("λ")
    i, j = np.unravel_index(np.nanargmin(Z), Z.shape)
    ax.plot(j, i, "r*", ms=12)
    fig.colorbar(im, ax=ax).set_label("CV RMS layer error")
    ax.set_title("RBF network: cross-validation over λ and σ", fontsize=9)
    return _save(fig, path)


def side_views(exp, subject: str, take: str, frames_idx: list[int], meshes: dict[str, np.ndarray], path: Path) -> Path:
    """Side views (subject's right, Fig. 11/13 style) of the mouth region: each method and the truth."""
    from liplab.camera import PinholeCamera
    from liplab.correction import truth_world
    from liplab.evaluation.metrics import align
    from liplab.render import RenderMesh, rasterize

    plt = _plt()
    tk = exp.ds.subject(subject).take(take)
    ctx = exp.contexts[subject]
    Hh = truth_world(tk, ctx)
    m = exp.model
    F = m.faces[m.mouth_vertices[m.faces].all(1)]
    cols = list(meshes) + ["truth"]
    fig, axes = plt.subplots(len(frames_idx), len(cols), figsize=(2.6 * len(cols), 2.6 * len(frames_idx)),
                             squeeze=False)
    cats = tk.categories() or ["?"] * len(Hh)
    for r, f in enumerate(frames_idx):
        centre = Hh[f][m.lip_vertices].mean(0)
        cam = PinholeCamera.look_at(centre + np.array([-30.0, 0.0, 4.0]), centre, fx=2600, width=260, height=260)
        for c, k in enumerate(cols):
            V = Hh[f] if k == "truth" else align(meshes[k][f:f + 1], Hh[f:f + 1], m.mouth_vertices)[0]
            fr = rasterize(RenderMesh(V=V, F=F), cam)
            n = fr.normal
            img = np.clip(0.15 + 0.85 * np.abs(n @ np.array([-0.6, 0.3, 0.75])), 0, 1)
            img[fr.face_id < 0] = 1.0
            axes[r, c].imshow(img, cmap="gray", vmin=0, vmax=1)
            axes[r, c].axis("off")
            if r == 0:
                axes[r, c].set_title(k, fontsize=9)
        axes[r, 0].text(2, 14, f"frame {f} ({cats[f]})", fontsize=7, color="k")
    fig.suptitle(f"{subject}/{take}: side views of the mouth region (aligned on the mouth)", fontsize=9)
    return _save(fig, path)


def contact_sheet(ds, path: Path) -> Path:
    """A few frames of the synthetic world: studio tattooed and clean, rig views, outdoor."""
    from liplab.dataset.images import read_image
    from liplab.synth.rig import contact_sheet as sheet

    images, titles = [], []
    subs = ds.subjects()
    s1 = ds.subject(subs[0])
    ref = s1.take("reference")
    for cam in ("mono", "face_left_a", "lips_upper_a", "lips_lower_b"):
        if cam in ref.cameras() and "frame" in ref.asset_kinds(cam):
            images.append(read_image(ref.assets(cam, "frame")[0]))
            titles.append(f"{s1.name} reference, {cam}")
    for sname in subs[:4]:
        sub = ds.subject(sname)
        tk = [t for t in sub.takes() if t.startswith("train_") or t.startswith("test_")][0]
        take = sub.take(tk)
        cats = take.categories() or []
        f = next((i for i, c in enumerate(cats) if c in ("rolling", "pucker", "sticky")), len(cats) // 2)
        images.append(read_image(take.assets("mono", "frame")[f]))
        titles.append(f"{sname}/{tk} #{f} ({cats[f] if cats else ''}) tattooed")
        clean = sub.dir / "truth" / "clean" / "mono" / f"{tk}_{f:05d}.png"
        if clean.exists():
            images.append(read_image(clean))
            titles.append(f"{sname}/{tk} #{f} clean (hidden truth)")
    for sname in subs:
        sub = ds.subject(sname)
        for tk in sub.takes():
            if tk.startswith("outdoor_"):
                take = sub.take(tk)
                images.append(read_image(take.assets("mono", "frame")[len(take.assets('mono', 'frame')) // 2]))
                titles.append(f"{sname}/{tk} (phone, outdoor)")
    out = sheet(images, titles, path, cols=4)
    log(f"wrote {out}")
    return Path(out)


def smoothing_tradeoff(table: pd.DataFrame, path: Path) -> Path:
    """Error (primary metric) against jitter of every smoothing candidate, one panel per group
    (``temporal.csv``, section ``smoothing``); the cross-validated choice ringed."""
    plt = _plt()
    t = table[table["section"] == "smoothing"].copy()
    for c in ("error_cm", "jitter_cm_per_frame2"):
        t[c] = pd.to_numeric(t[c], errors="coerce")
    groups = list(dict.fromkeys(t["group"]))
    fig, axes = plt.subplots(1, len(groups), figsize=(4.8 * len(groups), 3.8), squeeze=False)
    for ax, g in zip(axes[0], groups):
        sub = t[t["group"] == g]
        for _, r in sub.iterrows():
            on = "mesh" if "@mesh" in r["smoother"] else ("features" if "@features" in r["smoother"] else "layer")
            mk = {"layer": "o", "features": "s", "mesh": "^"}[on] if r["smoother"] != "none" else "*"
            ax.scatter(r["jitter_cm_per_frame2"], r["error_cm"], marker=mk, s=120 if mk == "*" else 40,
                       color="k" if mk == "*" else None)
            if str(r.get("cv_chosen", "")).strip("*") == "yes":
                ax.scatter(r["jitter_cm_per_frame2"], r["error_cm"], s=260, facecolors="none", edgecolors="r")
            ax.annotate(r["smoother"], (r["jitter_cm_per_frame2"], r["error_cm"]), fontsize=6,
                        xytext=(3, 3), textcoords="offset points")
        ax.set_title(g, fontsize=9)
        ax.set_xlabel("jitter (cm/frame²)")
        ax.set_ylabel("error (cm, primary metric)")
    fig.suptitle("Smoothing: error vs jitter (★ raw Ours, ○ layer, □ features, △ mesh; red ring: CV choice)",
                 fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def ood_scatter(frames: pd.DataFrame, path: Path, threshold: float | None = None) -> Path:
    """Per frame: the OOD score against the gain (Base − Ours error), coloured by group
    (``ood_frames.csv``); the cross-validated fallback threshold as a vertical line."""
    plt = _plt()
    e = frames[frames["tracked"].astype(bool)]
    piv = e.pivot_table(index=["group", "subject", "take", "frame"], columns="method", values="error_cm")
    ood = e[e["method"] == "ours"].set_index(["group", "subject", "take", "frame"])["ood"]
    piv = piv.assign(ood=ood.reindex(piv.index), gain=piv["base"] - piv["ours"]).reset_index()
    fig, ax = plt.subplots(figsize=(5.5, 4))
    for g, sub in piv.groupby("group", sort=False):
        ax.scatter(sub["ood"], sub["gain"], s=10, label=g, alpha=0.7)
    ax.axhline(0, color="k", lw=0.8)
    if threshold is not None and np.isfinite(threshold):
        ax.axvline(threshold, color="r", ls="--", lw=0.8, label=f"fallback T = {threshold:.3g} (CV)")
    ax.set_xlabel("OOD score (MS model)")
    ax.set_ylabel("gain = Base − Ours error (cm)")
    ax.legend(fontsize=7)
    ax.set_title("Does the OOD score predict where the correction hurts?", fontsize=9)
    return _save(fig, path)


def rotation_curves(table: pd.DataFrame, path: Path) -> Path:
    """Error vs head angle (the ``rotation`` protocol's ``angle`` section): one panel per axis, a line per
    method (mean of the primary metric with its 95% bootstrap interval)."""
    plt = _plt()
    t = table[table["section"] == "angle"]
    axes = [a for a in ("yaw", "pitch") if a in set(t["axis"])] + sorted(set(t["axis"]) - {"yaw", "pitch"})
    labels = {"base": "Base (tracker)", "ms": "Ours (MS)", "ms_rc": "Ours (MS) + rotation compensation"}
    fig, axs = plt.subplots(1, len(axes), figsize=(5.2 * len(axes), 3.8), sharey=True, squeeze=False)
    for ax, name in zip(axs[0], axes):
        g = t[t["axis"] == name]
        for m in [m for m in labels if m in set(g["method"])]:
            r = g[g["method"] == m].sort_values("angle")
            ax.errorbar(r["angle"], r["mean_cm"], yerr=[r["mean_cm"] - r["ci95_lo_cm"], r["ci95_hi_cm"] - r["mean_cm"]],
                        marker="o", capsize=3, label=labels[m])
        ax.set_xlabel(f"head {name} (degrees)")
        ax.set_title(name)
        ax.grid(alpha=0.3)
    axs[0][0].set_ylabel("lip error (cm, true correspondence)")
    axs[0][-1].legend(fontsize=8)
    fig.suptitle("Error vs head rotation (outdoor-like re-filmed test frames)")
    return _save(fig, path)


def learning_curve(table: pd.DataFrame, path: Path) -> Path:
    """MS error (primary metric, 95% bootstrap interval) against the number of training frames, with
    Base as a horizontal band (the ``learning_curve`` protocol's ``all`` section)."""
    plt = _plt()
    t = table[table["section"] == "all"]
    base = t[t["method"] == "base"].iloc[0]
    r = t[t["method"] != "base"].sort_values("train_frames")
    fig, ax = plt.subplots(figsize=(5.6, 3.8))
    ax.axhspan(base["ci95_lo_cm"], base["ci95_hi_cm"], color="0.85")
    ax.axhline(base["mean_cm"], color="0.4", lw=1, label="Base (tracker)")
    ax.errorbar(r["train_frames"], r["mean_cm"], yerr=[r["mean_cm"] - r["ci95_lo_cm"], r["ci95_hi_cm"] - r["mean_cm"]],
                marker="o", capsize=3, label="Ours (MS)")
    for _, row in r.iterrows():
        ax.annotate(f"{row['fraction']:.0%}", (row["train_frames"], row["mean_cm"]), textcoords="offset points",
                    xytext=(4, 6), fontsize=8)
    ax.set_xlabel("training frames")
    ax.set_ylabel("lip error (cm, primary metric)")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.suptitle("Learning curve: MS error on the test takes vs training set size")
    return _save(fig, path)
