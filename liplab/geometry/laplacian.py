"""Discrete differential operators on triangle meshes: gradient, cotangent Laplacian, masses.

Sign convention: :func:`cotangent_laplacian` returns the *positive semi-definite* stiffness
matrix ``L = G^T M G`` (``G`` the per-face gradient operator, ``M`` the face-area weights),
with ``L_ij = -(cot a_ij + cot b_ij) / 2`` off the diagonal and rows summing to zero. libigl's
``cotmatrix`` is ``-L``. Minimizing ``sum_t a_t |grad X(t) - T(t)|^2`` leads to ``L X = G^T M T``.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from liplab.errors import InputError

__all__ = ["cotangents", "cotangent_laplacian", "gradient_operator", "face_area_weights", "mass_matrix",
           "uniform_laplacian"]


def _corners(V, F):
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F)
    if V.ndim != 2 or V.shape[1] != 3:
        raise InputError(f"expected vertices of shape (n, 3), got {V.shape}")
    return V, F, V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]


def cotangents(V, F) -> np.ndarray:
    """Cotangent of each corner angle ``(T, 3)``: column k is the angle at ``F[:, k]``.

    Zero-area faces give +-inf-free results: their cotangents are set to 0 (they carry no
    area, so they must not couple their vertices).
    """
    V, F, a, b, c = _corners(V, F)
    out = np.zeros((len(F), 3))
    for k, (p, u, w) in enumerate(((a, b, c), (b, c, a), (c, a, b))):
        e1, e2 = u - p, w - p
        dot = np.einsum("ij,ij->i", e1, e2)
        cr = np.linalg.norm(np.cross(e1, e2), axis=1)
        np.divide(dot, cr, out=out[:, k], where=cr > 0)
    return out


def cotangent_laplacian(V, F, n: int | None = None) -> sp.csr_matrix:
    """Cotangent Laplacian ``(n, n)`` (PSD convention, see module doc), CSR, float64.

    ``L_ij = -(cot a_ij + cot b_ij) / 2`` for every edge ij (a, b the angles opposite it),
    ``L_ii = -sum_j L_ij``. Equals ``gradient_operator(V, F).T @ diag(face_area_weights) @
    gradient_operator(V, F)`` exactly (tested).
    """
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F)
    n = len(V) if n is None else int(n)
    cot = cotangents(V, F)
    # The angle at corner k is opposite the edge (k+1, k+2).
    i = np.r_[F[:, 1], F[:, 2], F[:, 0]]
    j = np.r_[F[:, 2], F[:, 0], F[:, 1]]
    w = 0.5 * np.r_[cot[:, 0], cot[:, 1], cot[:, 2]]
    rows = np.r_[i, j, i, j]
    cols = np.r_[j, i, i, j]
    vals = np.r_[-w, -w, w, w]
    return sp.coo_matrix((vals, (rows, cols)), shape=(n, n)).tocsr()


def face_area_weights(V, F) -> np.ndarray:
    """Triangle areas ``(T,)`` in cm² (the per-face weights ``M`` of the gradient energy)."""
    V, F, a, b, c = _corners(V, F)
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def gradient_operator(V, F, n: int | None = None) -> sp.csr_matrix:
    """Per-face gradient of piecewise-linear functions, ``(3T, n)`` sparse.

    Row layout as libigl's ``grad``: rows ``[0, T)`` are the x components of all faces, then
    y, then z. ``grad phi_k = n_hat x e_k / (2A)`` with ``e_k`` the edge opposite corner k
    (counter-clockwise). Zero-area faces get zero rows.
    """
    V, F, a, b, c = _corners(V, F)
    n = len(V) if n is None else int(n)
    T = len(F)
    nrm = np.cross(b - a, c - a)
    dbl = np.linalg.norm(nrm, axis=1)  # 2A
    nhat = np.divide(nrm, dbl[:, None], out=np.zeros_like(nrm), where=dbl[:, None] > 0)
    inv2a = np.divide(1.0, dbl, out=np.zeros_like(dbl), where=dbl > 0)
    grads = [np.cross(nhat, e) * inv2a[:, None] for e in (c - b, a - c, b - a)]  # (T, 3) each
    rows, cols, vals = [], [], []
    t = np.arange(T)
    for k in range(3):
        for d in range(3):
            rows.append(d * T + t)
            cols.append(F[:, k])
            vals.append(grads[k][:, d])
    return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(3 * T, n))


def mass_matrix(V, F, kind: str = "barycentric", n: int | None = None) -> sp.dia_matrix:
    """Lumped vertex mass (area) matrix ``(n, n)``, diagonal, cm².

    ``kind="barycentric"``: a third of each incident face's area. ``kind="voronoi"``: mixed
    Voronoi areas (Meyer et al. 2003), with the obtuse-triangle rule.
    """
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F)
    n = len(V) if n is None else int(n)
    A = face_area_weights(V, F)
    if kind == "barycentric":
        m = np.bincount(F.ravel(), weights=np.repeat(A / 3.0, 3), minlength=n)
    elif kind == "voronoi":
        cot = cotangents(V, F)
        P = V[F]
        m = np.zeros(n)
        l2 = np.stack([np.sum((P[:, (k + 2) % 3] - P[:, (k + 1) % 3]) ** 2, axis=1) for k in range(3)], axis=1)
        obtuse = cot < 0
        any_obt = obtuse.any(axis=1)
        for k in range(3):
            # Voronoi area at corner k: (|P_k P_k+1|^2 cot(angle k+2) + |P_k P_k+2|^2 cot(angle k+1)) / 8;
            # l2[:, m] is the squared length of the edge opposite corner m
            vor = (l2[:, (k + 2) % 3] * cot[:, (k + 2) % 3] + l2[:, (k + 1) % 3] * cot[:, (k + 1) % 3]) / 8.0
            ak = np.where(any_obt, np.where(obtuse[:, k], A / 2.0, A / 4.0), vor)
            m += np.bincount(F[:, k], weights=ak, minlength=n)
    else:
        raise InputError(f"mass_matrix: kind must be 'barycentric' or 'voronoi', got {kind!r}")
    return sp.diags(m)


def uniform_laplacian(F, n: int) -> sp.csr_matrix:
    """Graph Laplacian ``D - A`` (PSD) of the mesh's edge graph."""
    from liplab.geometry.mesh import vertex_adjacency

    A = vertex_adjacency(F, n).astype(np.float64)
    return (sp.diags(np.asarray(A.sum(axis=1)).ravel()) - A).tocsr()
