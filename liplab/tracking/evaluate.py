"""Tracker error against the synthetic world's truth (evaluation only; the tracker never reads it).

``Ĥ_f`` is the HQ ground truth resampled at the tracker's vertices through the *true* embedding
(``<root>/truth/correspondence.npz``); the error of a frame is the mean distance over the model's
lip vertices after a rigid (Kabsch) alignment of ``C_f`` to ``Ĥ_f`` on the mouth region, as in
the paper's Table 1 ("tracking error in cm on the lip region").
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from liplab.errors import InputError

__all__ = ["lip_error", "kabsch_batch", "resample_truth", "load_correspondence"]


def kabsch_batch(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame least-squares rigid transforms ``dst ≈ R src + t`` for (F, k, 3) point sets.

    Returns R (F, 3, 3) proper rotations and t (F, 3). Batched SVD, no Python loop over frames.
    """
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    ms, md = src.mean(1, keepdims=True), dst.mean(1, keepdims=True)
    cov = np.einsum("fki,fkj->fij", dst - md, src - ms)            # Σ y xᵀ
    U, _, Vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(U @ Vt))
    d[d == 0] = 1.0
    D = np.ones((len(src), 3))
    D[:, 2] = d
    R = np.einsum("fij,fj,fjk->fik", U, D, Vt)
    t = md[:, 0] - np.einsum("fij,fj->fi", R, ms[:, 0])
    return R, t


def lip_error(C: np.ndarray, H_hat: np.ndarray, mouth: np.ndarray, lip: np.ndarray) -> np.ndarray:
    """(F,) mean lip-region error (cm) of tracker meshes against resampled truth.

    Args:
        C: (F, V, 3) tracker meshes (cm, any rigid frame).
        H_hat: (F, V, 3) truth at the tracker vertices (cm).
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
    R, t = kabsch_batch(C[:, mouth], H_hat[:, mouth])
    aligned = np.einsum("fij,fvj->fvi", R, C[:, lip]) + t[:, None]
    return np.linalg.norm(aligned - H_hat[:, lip], axis=2).mean(axis=1)


def load_correspondence(root, n_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """(tri (V,), bary (V, 3)) true embedding of the tracker vertices on the HQ topology."""
    path = Path(root) / "truth" / "correspondence.npz"
    if not path.is_file():
        raise InputError(f"no truth correspondence at {path} (only synthetic datasets have one)")
    with np.load(path, allow_pickle=False) as z:
        tri, bary = z["tracker_tri_on_hq"], z["tracker_bary_on_hq"]
    if tri.shape != (n_vertices,) or bary.shape != (n_vertices, 3):
        raise InputError(f"{path} embeds {len(tri)} tracker vertices but the tracker model has {n_vertices} "
                         f"(model and dataset have different topologies)")
    return tri, bary


def resample_truth(H: np.ndarray, hq_faces: np.ndarray, tri: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """Ĥ_f = Σ bary · H_f[faces[tri]]: (F, Vhq, 3) HQ meshes → (F, V, 3) at the tracker vertices."""
    hq_faces = np.asarray(hq_faces)
    if tri.max() >= len(hq_faces):
        raise InputError(f"truth embedding refers to HQ triangle {tri.max()} but the mesh has {len(hq_faces)}")
    corners = np.asarray(H)[:, hq_faces[tri]]                    # (F, V, 3, 3)
    return np.einsum("fvkc,vk->fvc", corners, bary)
