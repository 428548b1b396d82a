"""Temporal filtering of the correction and the out-of-distribution fallback (issue 18).

The correction is predicted frame by frame (paper §5.2), so its layer can jitter where the tracker's
features do. Two optional post-processes, both pure functions on ``(F, ...)`` arrays:

* **smoothing** (``liplab correct --smooth``) — a centred Savitzky–Golay window
  (:func:`savgol`, :func:`scipy.signal.savgol_filter`) or a causal one-euro filter
  (:func:`one_euro`, Casiez et al. 2012), on the *features* before the regression, on the predicted
  *layer* after it, or on the corrected *mesh* (in the head's frame, before the pose is re-applied);
  applied to each contiguous run of corrected frames separately (untracked frames break a run).
  The layer multiplies the tracker's own gradients, so a layer that follows the tracker frame by
  frame partly cancels the tracker's jitter: filtering the layer or the features alone can *raise*
  the mesh's jitter (reports/temporal.md measures it);
* **OOD fallback** (``liplab correct --ood-fallback T``) — the layer is blended back toward the
  identity layer (Base: the tracker's own mesh) where the frame's OOD score ``s`` (distance to the
  nearest training prototype, :meth:`CorrectionModel.ood_score`) exceeds ``T``: the weight of the
  predicted layer is ``w = clip(((1 + RAMP) - s / T) / RAMP, 0, 1)``, 1 up to ``T`` and 0 from
  ``(1 + RAMP) T`` on (a ramp, so the fallback itself adds no jump).

:func:`temporal_cv` chooses both on the **training takes only**: out-of-fold layers of held-out clips
(the same clips of ``clip_frames`` consecutive frames as :class:`LayerSearchCV`, the model's own
hyperparameters refitted on the other folds), each candidate scored by the mean lip-region distance of
its corrected shapes to the training truth on the held-out frames (the truth through liplab's own
registration, as the training targets: no pipeline stage reads the world's true correspondence). ``liplab train`` stores the
choice in the model file; ``--smooth auto`` / ``--ood-fallback auto`` (the defaults) use it.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from liplab.errors import InputError

#: encode(I): the layer that leaves the tracker's mesh unchanged ([rotvec 0, S = I])
IDENTITY_LAYER = np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 1.0])
#: width of the fallback ramp, as a fraction of the threshold
RAMP = 0.5


# ------------------------------------------------------------------------------------------ filters
def savgol(X: np.ndarray, window: int, order: int = 2) -> np.ndarray:
    """Centred Savitzky–Golay smoothing of ``X`` (F, ...) along the frames (``mode="interp"``: the
    ends are fitted by the window's polynomial, no padding). A sequence shorter than the window uses
    the largest odd window that fits; one of ``order + 1`` frames or fewer is returned unchanged."""
    from scipy.signal import savgol_filter

    X = np.asarray(X, np.float64)
    n = len(X)
    w = min(int(window), n if n % 2 else n - 1)
    if w <= order or n <= order + 1:
        return X.copy()
    return savgol_filter(X, w, order, axis=0, mode="interp")


def _alpha(cutoff, dt):
    tau = 1.0 / (2 * np.pi * cutoff)
    return 1.0 / (1.0 + tau / dt)


def one_euro(X: np.ndarray, fps: float, min_cutoff: float = 1.0, beta: float = 0.0, d_cutoff: float = 1.0
             ) -> np.ndarray:
    """Causal one-euro filter (Casiez, Roussel & Vogel, CHI 2012) of ``X`` (F, ...) along the frames,
    element-wise: a first-order low-pass whose cutoff ``min_cutoff + beta |dx/dt|`` (Hz) rises with
    the (low-passed) speed, so slow motion is smoothed and fast motion lags little."""
    X = np.asarray(X, np.float64)
    out = np.empty_like(X)
    if len(X) == 0:
        return out
    dt = 1.0 / float(fps)
    out[0] = X[0]
    dx = np.zeros_like(X[0])
    a_d = _alpha(d_cutoff, dt)
    for f in range(1, len(X)):
        dx = a_d * (X[f] - out[f - 1]) / dt + (1 - a_d) * dx
        a = _alpha(min_cutoff + beta * np.abs(dx), dt)
        out[f] = a * X[f] + (1 - a) * out[f - 1]
    return out


def runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) of the contiguous True runs of ``mask``."""
    m = np.concatenate([[False], np.asarray(mask, bool), [False]])
    d = np.diff(m.astype(np.int8))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist()))


@dataclass(frozen=True)
class Smoother:
    """A temporal filter and what it filters: ``kind`` none | savgol | euro; ``on`` layer (the predicted
    layer), features (before the regression) or mesh (the corrected shape in the head's frame, before
    the tracked pose is re-applied)."""

    kind: str = "none"
    window: int = 0
    order: int = 2
    min_cutoff: float = 1.0
    beta: float = 0.0
    on: str = "layer"

    @property
    def active(self) -> bool:
        return self.kind != "none"

    def spec(self) -> str:
        """The ``--smooth`` text that parses back to this smoother."""
        if self.kind == "savgol":
            s = f"savgol:{self.window}:{self.order}"
        elif self.kind == "euro":
            s = f"euro:{self.min_cutoff:g}:{self.beta:g}"
        else:
            return "none"
        return s + ("" if self.on == "layer" else f"@{self.on}")

    def filter(self, A: np.ndarray, fps: float) -> np.ndarray:
        if self.kind == "savgol":
            return savgol(A, self.window, self.order)
        if self.kind == "euro":
            return one_euro(A, fps, self.min_cutoff, self.beta)
        return np.asarray(A, np.float64).copy()

    def apply(self, A: np.ndarray, keep: np.ndarray, fps: float) -> np.ndarray:
        """``A`` (F, ...) filtered over each contiguous run of ``keep`` frames (others unchanged)."""
        out = np.array(A, np.float64, copy=True)
        if not self.active:
            return out
        for a, b in runs(keep):
            out[a:b] = self.filter(out[a:b], fps)
        return out


SMOOTH_HELP = ("none | auto | savgol:WINDOW[:ORDER] | euro:MIN_CUTOFF_HZ[:BETA], optionally @layer (the "
               "predicted layer, default), @features or @mesh (the corrected shape, head pose removed)")


def parse_smooth(text) -> Smoother | str:
    """``--smooth`` value: ``"auto"`` or a :class:`Smoother`; InputError on anything else."""
    if isinstance(text, Smoother):
        return text
    t = str(text).strip().lower()
    if t in ("auto", "none", "off"):
        return "auto" if t == "auto" else Smoother()
    on = "layer"
    if "@" in t:
        t, on = t.split("@", 1)
        if on not in ("layer", "features", "mesh"):
            raise InputError(f"--smooth {text!r}: the filter target must be @layer, @features or @mesh")
    m = re.fullmatch(r"savgol:(\d+)(?::(\d+))?", t)
    if m:
        w, p = int(m.group(1)), int(m.group(2) or 2)
        if w < 3 or w % 2 == 0 or p >= w:
            raise InputError(f"--smooth {text!r}: the Savitzky–Golay window must be odd, >= 3 and larger than "
                             f"the order (e.g. savgol:7:2)")
        return Smoother("savgol", window=w, order=p, on=on)
    m = re.fullmatch(r"euro:([0-9.eE+-]+)(?::([0-9.eE+-]+))?", t)
    if m:
        try:
            mc, beta = float(m.group(1)), float(m.group(2) or 0.0)
        except ValueError:
            mc = beta = float("nan")
        if not (np.isfinite(mc) and mc > 0 and np.isfinite(beta) and beta >= 0):
            raise InputError(f"--smooth {text!r}: the one-euro filter needs MIN_CUTOFF_HZ > 0 and BETA >= 0")
        return Smoother("euro", min_cutoff=mc, beta=beta, on=on)
    raise InputError(f"--smooth {text!r} is not one of: {SMOOTH_HELP}")


def parse_fallback(text) -> float | None | str:
    """``--ood-fallback`` value: ``"auto"``, None (off) or a positive threshold; InputError otherwise."""
    if text is None:
        return None
    if isinstance(text, (int, float)) and not isinstance(text, bool):
        v = float(text)
    else:
        t = str(text).strip().lower()
        if t == "auto":
            return "auto"
        if t in ("none", "off", "inf"):
            return None
        try:
            v = float(t)
        except ValueError:
            raise InputError(f"--ood-fallback {text!r}: give a positive OOD threshold, auto or none") from None
    if not np.isfinite(v) or v <= 0:
        raise InputError(f"--ood-fallback {text!r}: the threshold must be a positive number (or auto / none)")
    return v


# ------------------------------------------------------------------------------------------ fallback
def fallback_weights(ood: np.ndarray, threshold: float | None) -> np.ndarray:
    """(F,) weight of the predicted layer: 1 up to ``threshold``, ramping to 0 at ``(1 + RAMP) threshold``
    (NaN scores and ``threshold`` None: 1)."""
    s = np.asarray(ood, np.float64)
    if threshold is None:
        return np.ones(s.shape)
    w = np.clip(((1 + RAMP) - s / float(threshold)) / RAMP, 0.0, 1.0)
    return np.where(np.isfinite(s), w, 1.0)


def blend_to_base(layer: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Layers (F, T, 9) blended toward the identity layer: ``w y + (1 - w) encode(I)``."""
    w = np.asarray(w, np.float64).reshape(-1, *([1] * (np.ndim(layer) - 1)))
    return w * np.asarray(layer, np.float64) + (1 - w) * IDENTITY_LAYER


# ------------------------------------------------------------------------------------------ the CV
#: the smoothing candidates of :func:`temporal_cv` (none first: it wins ties)
CANDIDATES = (Smoother(), Smoother("savgol", window=5), Smoother("savgol", window=5, on="features"),
              Smoother("euro", min_cutoff=4.0), Smoother("savgol", window=5, on="mesh"),
              Smoother("savgol", window=9, on="mesh"), Smoother("euro", min_cutoff=2.0, on="mesh"),
              Smoother("euro", min_cutoff=4.0, on="mesh"))
#: fallback thresholds tried: these quantiles of the held-out OOD scores (None = no fallback)
FALLBACK_QUANTILES = (None, 0.99, 0.95, 0.9, 0.75)


@dataclass
class HeldOut:
    """Out-of-fold data of the training takes: per take its data, the fold of each frame, its canonical
    tracker shapes and truth (through liplab's registration: what training sees), the fold models and
    a reconstructor per subject."""

    data: list
    folds: list          # per take: (F,) fold index (-1: not valid)
    models: list         # per fold: a CorrectionModel fitted on the other folds
    C: list              # per take: (F, V, 3) canonical tracker shapes
    H: list              # per take: (F, V, 3) canonical truth (registration)
    scale: list          # per take: (F,) cm per canonical unit (the tracked pose's scale)
    reconstructors: dict  # subject -> Reconstructor
    mouth: np.ndarray
    lip: np.ndarray


def held_out(ds, data: list, cm, model, contexts: dict, n_folds: int = 5, reconstructors: dict | None = None
             ) -> HeldOut:
    """Refit ``cm``'s configuration (same hyperparameters, same feature extractor) ``n_folds`` times,
    each time holding out a fold of whole clips of the training takes ``data``; with each take's
    canonical tracker shapes and truth (``contexts``: the subjects' contexts, with their registration)."""
    import dataclasses

    from sklearn.base import clone

    from liplab.correction.data import canonical_tracker, canonical_truth

    clip = int(cm.clip_frames)
    groups = sorted({f"{d.subject}/{d.take}/{i // clip}" for d in data for i in np.flatnonzero(d.valid)})
    if len(groups) < 2:
        raise InputError("the temporal cross-validation needs at least two training clips")
    k = min(int(n_folds), len(groups))
    fold_of = {g: i % k for i, g in enumerate(groups)}
    folds, Cs, Hs, scales = [], [], [], []
    for d in data:
        f = np.full(len(d.X), -1)
        for i in np.flatnonzero(d.valid):
            f[i] = fold_of[f"{d.subject}/{d.take}/{i // clip}"]
        folds.append(f)
        tk = ds.subject(d.subject).take(d.take)
        C, poses, _ = canonical_tracker(tk)
        Cs.append(C)
        scales.append(np.cbrt(np.abs(np.linalg.det(poses[:, :3, :3]))))
        Hs.append(canonical_truth(tk, contexts[d.subject]))
    models = []
    for j in range(k):
        train = [dataclasses.replace(d, valid=d.valid & (f != j) & (f >= 0)) for d, f in zip(data, folds)]
        models.append(clone(cm).fit([d for d in train if d.valid.any()], model, cm.extractor_))
    from liplab.geometry import Reconstructor

    recs = dict(reconstructors or {})
    for d in data:
        if d.subject not in recs:
            ctx = contexts[d.subject]
            recs[d.subject] = Reconstructor(ctx.C0, ctx.model.faces, cm.face_mask_)
    return HeldOut(data, folds, models, Cs, Hs, scales, recs, np.asarray(model.mouth_vertices, bool),
                   np.asarray(model.lip_vertices, bool))


def lip_distance(V: np.ndarray, H: np.ndarray, mouth: np.ndarray, lip: np.ndarray) -> np.ndarray:
    """(F,) mean lip-vertex distance of V to H after a per-frame rigid fit on the mouth vertices."""
    from liplab.geometry.rigid import kabsch

    R, t = kabsch(V[:, mouth], H[:, mouth])
    A = np.einsum("fij,fvj->fvi", R, V[:, lip]) + t[:, None]
    return np.linalg.norm(A - H[:, lip], axis=-1).mean(axis=1)


def _run_meshes(ho: HeldOut, t: int, j: int, sm: Smoother, fps: float, fallback=None, quantile_T=None):
    """Canonical corrected shapes of take ``t``'s frames of fold ``j`` (each contiguous run filtered
    separately), and their OOD scores."""
    d, keep, m = ho.data[t], ho.folds[t] == j, ho.models[j]
    rec = ho.reconstructors[d.subject]
    X = sm.apply(d.X, keep, fps) if sm.on == "features" else d.X
    L = np.zeros((len(X), *m.predict_layer(d.X[keep][:1]).shape[1:]))
    L[keep] = m.predict_layer(X[keep])
    if sm.on == "layer":
        L = sm.apply(L, keep, fps)
    ood = m.ood_score(d.X[keep])
    y = L[keep]
    if fallback is not None:
        y = blend_to_base(y, fallback_weights(ood, fallback))
    V = np.array(ho.C[t], np.float64, copy=True)
    V[keep] = rec.reconstruct(ho.C[t][keep], y)
    if sm.on == "mesh":
        V = sm.apply(V, keep, fps)
    return V[keep], ood


def _score(ho: HeldOut, sm: Smoother, fps: float, fallback=None) -> tuple[float, np.ndarray]:
    errs, oods = [], []
    for t in range(len(ho.data)):
        for j in range(len(ho.models)):
            keep = ho.folds[t] == j
            if keep.any():
                V, ood = _run_meshes(ho, t, j, sm, fps, fallback)
                errs.append(lip_distance(V, ho.H[t][keep], ho.mouth, ho.lip) * ho.scale[t][keep])
                oods.append(ood)
    return float(np.concatenate(errs).mean()), np.concatenate(oods)


def temporal_cv(ho: HeldOut, fps: float, *, candidates=CANDIDATES, quantiles=FALLBACK_QUANTILES) -> dict:
    """Choose the smoother and the OOD fallback threshold on the held-out training clips ``ho``.

    Every candidate corrects each held-out run (contiguous frames of one fold in one take) with its
    fold's model; the score is the mean lip-region distance (cm: canonical units times the tracked
    pose's scale; rigid fit on the mouth region) of the
    corrected shapes to the training truth (through liplab's registration, as the training targets)
    over all held-out frames. The fallback thresholds (quantiles of the held-out OOD scores) are scored
    the same way, without smoothing (the two are chosen independently). Returns ``{"smooth": spec, "ood_fallback": T or None, "table":
    DataFrame, "frames", "folds"}``."""
    import pandas as pd  # here, not at the top: `liplab --help` (every command) imports this module for SMOOTH_HELP

    rows, ood_all, raw = [], None, None
    for sm in candidates:
        e, ood_all = _score(ho, sm, fps)
        raw = e if not sm.active else raw
        rows.append({"kind": "smooth", "candidate": sm.spec(), "cv_cm": e})
    if raw is None:
        raw, ood_all = _score(ho, Smoother(), fps)
    table = pd.DataFrame(rows)
    best_i = int(np.argmin(table["cv_cm"].to_numpy()))        # first minimum: none wins ties
    best = candidates[best_i]
    frows = []
    for q in quantiles:
        T = None if q is None else float(np.quantile(ood_all, q))
        e = raw if T is None else _score(ho, Smoother(), fps, T)[0]
        frows.append({"kind": "ood_fallback", "candidate": "none" if q is None else f"q{round(100 * q)}",
                      "threshold": np.nan if T is None else T,
                      "blended_frac": 0.0 if T is None else float((ood_all > T).mean()), "cv_cm": e})
    ft = pd.DataFrame(frows)
    fb = int(np.argmin(ft["cv_cm"].to_numpy()))
    T = None if quantiles[fb] is None else float(ft["threshold"].iloc[fb])
    table["chosen"] = [i == best_i for i in range(len(table))]
    ft["chosen"] = [i == fb for i in range(len(ft))]
    return {"smooth": best.spec(), "ood_fallback": T, "table": pd.concat([table, ft], ignore_index=True),
            "frames": int(len(ood_all)), "folds": len(ho.models)}


def choose(ds, data: list, cm, model, contexts: dict, fps: float, n_folds: int = 5) -> dict:
    """:func:`held_out` + :func:`temporal_cv` on the training takes ``data``; JSON-able (the table as
    records) for the model file's ``temporal`` entry."""
    res = temporal_cv(held_out(ds, data, cm, model, contexts, n_folds), fps)
    tab = res["table"].astype(object).where(res["table"].notna(), None)
    return {**res, "table": tab.to_dict("records"), "fps": float(fps)}
