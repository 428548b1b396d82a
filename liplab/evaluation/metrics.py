"""Lip-region error metrics in cm (paper §6), with bootstrap intervals and a temporal jitter measure.

(a) :func:`vertex_error`: per-vertex distance to the resampled truth Ĥ_f (tracker topology) after a
    per-frame rigid alignment on the mouth-region mask (so a global depth or pose error of the
    monocular tracker does not count, only the shape of the mouth);
(b) :func:`surface_error`: distance of the lip vertices to the raw HQ surface H_f after a rigid
    ICP alignment of the mouth region to that surface: independent of any correspondence.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from liplab.errors import InputError
from liplab.geometry.rigid import kabsch


def align(C: np.ndarray, H: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """C (F, V, 3) rigidly aligned per frame onto H (F, V, 3) using the vertices in ``mask``."""
    R, t = kabsch(C[:, mask], H[:, mask])
    return np.einsum("fij,fvj->fvi", R, C) + t[:, None]


def vertex_error(C: np.ndarray, H_hat: np.ndarray, mouth: np.ndarray) -> np.ndarray:
    """(F, V) per-vertex distance (cm) after per-frame rigid alignment on the mouth mask."""
    return np.linalg.norm(align(np.asarray(C, float), np.asarray(H_hat, float), mouth) - H_hat, axis=-1)


def lip_error(C: np.ndarray, H_hat: np.ndarray, mouth: np.ndarray, lip: np.ndarray) -> np.ndarray:
    """(F,) mean lip-region error (cm), metric (a): the paper's Table 1 "tracking error on the lip region".

    Args:
        C: (F, V, 3) meshes in the tracker topology (cm, any rigid frame), or (V, 3) for one frame.
        H_hat: (F, V, 3) truth at the tracker vertices (cm), same shape as ``C``.
        mouth: (V,) bool, vertices of the rigid alignment (C_f is Kabsch-aligned to Ĥ_f on them).
        lip: (V,) bool, vertices the error is averaged over.
    """
    C = np.asarray(C, np.float64)
    H_hat = np.asarray(H_hat, np.float64)
    mouth = np.asarray(mouth, bool)
    lip = np.asarray(lip, bool)
    if C.ndim == 2:
        C, H_hat = C[None], H_hat[None]
    if C.shape != H_hat.shape or C.ndim != 3 or C.shape[2] != 3:
        raise InputError(f"lip_error: C and H_hat must both be (F, V, 3), got {C.shape} and {H_hat.shape}")
    V = C.shape[1]
    if mouth.shape != (V,) or lip.shape != (V,):
        raise InputError(f"lip_error: masks must be ({V},) bool, got {mouth.shape} and {lip.shape}")
    if mouth.sum() < 3 or not lip.any():
        raise InputError("lip_error: the mouth mask needs at least 3 vertices and the lip mask at least 1")
    return vertex_error(C, H_hat, mouth)[:, lip].mean(axis=1)


def surface_error(C: np.ndarray, H: np.ndarray, H_faces: np.ndarray, mouth: np.ndarray, lip: np.ndarray,
                  *, iterations: int = 8) -> np.ndarray:
    """(F,) mean distance (cm) of lip vertices to the HQ surface after rigid ICP on the mouth region."""
    return surface_errors([C], H, H_faces, mouth, lip, iterations=iterations)[0]


def surface_errors(Cs: list[np.ndarray], H: np.ndarray, H_faces: np.ndarray, mouth: np.ndarray, lip: np.ndarray,
                   *, iterations: int = 8) -> np.ndarray:
    """(M, F) :func:`surface_error` of M methods' meshes (each (F, V, 3)) against the same HQ frames.

    One ray-casting scene (BVH) per HQ frame serves every method: each ICP iteration queries the
    mouth vertices of all methods at once, and the rigid fits are solved per method.
    """
    import open3d as o3d

    Cs = np.stack([np.asarray(C, np.float64) for C in Cs])          # (M, F, V, 3)
    M, F = Cs.shape[:2]
    out = np.empty((M, F))
    faces = o3d.core.Tensor(np.asarray(H_faces).astype(np.uint32))
    for f in range(F):      # one ray-casting scene per HQ frame (evaluation only)
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(H[f].astype(np.float32)), faces)
        X = Cs[:, f]                                                 # (M, V, 3)
        for _ in range(iterations):
            P = X[:, mouth]
            q = scene.compute_closest_points(o3d.core.Tensor(P.reshape(-1, 3).astype(np.float32)))["points"]
            R, t = kabsch(P, q.numpy().reshape(P.shape).astype(np.float64))
            X = np.einsum("mvj,mij->mvi", X, R) + t[:, None]
        d = scene.compute_distance(o3d.core.Tensor(X[:, lip].reshape(-1, 3).astype(np.float32))).numpy()
        out[:, f] = d.reshape(M, -1).mean(axis=1)
    return out


def jitter(X: np.ndarray, mask: np.ndarray) -> float:
    """Mean frame-to-frame acceleration |x_{f+1} - 2 x_f + x_{f-1}| (cm/frame²) of the masked vertices."""
    if len(X) < 3:
        return float("nan")
    acc = X[2:, mask] - 2 * X[1:-1, mask] + X[:-2, mask]
    return float(np.linalg.norm(acc, axis=-1).mean())


def bootstrap_ci(values: np.ndarray, *, n_boot: int = 2000, level: float = 0.95, seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean (seeded)."""
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    means = v[rng.integers(0, v.size, (n_boot, v.size))].mean(axis=1)
    lo, hi = np.quantile(means, [(1 - level) / 2, 1 - (1 - level) / 2])
    return float(lo), float(hi)


def paired_bootstrap(a: np.ndarray, b: np.ndarray, *, n_boot: int = 2000, seed: int = 0) -> tuple[float, float, float]:
    """Mean of a - b over the same frames with its 95% bootstrap interval, and P(mean(a - b) >= 0)."""
    d = np.asarray(a, float) - np.asarray(b, float)
    d = d[np.isfinite(d)]
    rng = np.random.default_rng(seed)
    means = d[rng.integers(0, d.size, (n_boot, d.size))].mean(axis=1)
    lo, hi = np.quantile(means, [0.025, 0.975])
    return float(lo), float(hi), float((means >= 0).mean())


def summarize(errors: dict[str, np.ndarray], categories: list[str] | np.ndarray | None = None, *,
              seed: int = 0) -> pd.DataFrame:
    """Table of mean ± std and 95% bootstrap CI per method (columns) and category (rows; 'all' first)."""
    rows = []
    cats = np.asarray(categories) if categories is not None else None
    groups = ["all"] + (sorted(set(cats.tolist())) if cats is not None else [])
    for g in groups:
        for method, e in errors.items():
            e = np.asarray(e, float)
            sel = np.ones(len(e), bool) if g == "all" else (cats == g)
            v = e[sel & np.isfinite(e)]
            if v.size == 0:
                continue
            lo, hi = bootstrap_ci(v, seed=seed)
            rows.append({"category": g, "method": method, "frames": int(v.size), "mean_cm": float(v.mean()),
                         "std_cm": float(v.std()), "ci_lo_cm": lo, "ci_hi_cm": hi})
    return pd.DataFrame(rows)


def rigid_free(X: np.ndarray, template: np.ndarray, stable: np.ndarray) -> np.ndarray:
    """X (F, V, 3) with each frame's rigid motion removed: Kabsch-aligned on the ``stable`` (skull)
    vertices onto one fixed ``template`` (V, 3), so what moves afterwards is the face, not the head."""
    X = np.asarray(X, np.float64)
    T = np.broadcast_to(np.asarray(template, np.float64)[stable], X[:, stable].shape)
    R, t = kabsch(X[:, stable], T)
    return np.einsum("fij,fvj->fvi", R, X) + t[:, None]


def auroc(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the ROC curve of ``scores`` for the positive ``labels`` (Mann–Whitney U with average
    ranks for ties); NaN when one class is empty."""
    from scipy.stats import rankdata

    s = np.asarray(scores, np.float64)
    y = np.asarray(labels, bool)
    ok = np.isfinite(s)
    s, y = s[ok], y[ok]
    n1, n0 = int(y.sum()), int((~y).sum())
    if n1 == 0 or n0 == 0:
        return float("nan")
    r = rankdata(s)
    return float((r[y].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))
