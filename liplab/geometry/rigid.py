"""Rigid and similarity transforms: Umeyama alignment, batched Kabsch fits, application, 4x4 pose matrices.

A transform is ``x -> s R x + t`` (``s`` scalar scale, ``R`` proper rotation ``(3, 3)``,
``t`` ``(3,)`` in cm). The matching 4x4 pose matrix is ``[[s R, t], [0, 1]]`` acting on
column vectors, so ``world = M @ [x, 1]``. Poses can be batched: ``(B, 4, 4)``.

Two fits: :func:`similarity_transform` (one weighted point set, optional scale, refuses degenerate
input: registration) and :func:`kabsch` (many unweighted point sets at once, no Python loop: per-frame
alignments of whole sequences). ``to_pose_matrix(1.0, *kabsch(src, dst))`` is the 4x4 form.
"""

from __future__ import annotations

import numpy as np

from liplab.errors import InputError

__all__ = ["similarity_transform", "rigid_transform", "kabsch", "apply_transform", "to_pose_matrix",
           "from_pose_matrix", "invert_pose", "apply_pose"]


def similarity_transform(src, dst, weights=None, *, scale: bool = True):
    """Least-squares ``(s, R, t)`` with ``dst ≈ s R src + t`` (Umeyama 1991), ``R`` proper.

    ``src``, ``dst``: ``(k, 3)`` corresponding points; ``weights``: ``(k,)`` non-negative.
    ``scale=False`` fixes ``s = 1`` (rigid). Needs at least 3 non-collinear weighted points:
    otherwise InputError (the rotation is undetermined).
    """
    X = np.asarray(src, dtype=np.float64)
    Y = np.asarray(dst, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != 3 or X.shape != Y.shape:
        raise InputError(f"similarity_transform: src and dst must both be (k, 3), got {X.shape} and {Y.shape}")
    if not (np.isfinite(X).all() and np.isfinite(Y).all()):
        raise InputError("similarity_transform: points contain NaN or Inf")
    k = len(X)
    w = np.ones(k) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
    if w.shape != (k,) or not np.isfinite(w).all() or (w < 0).any():
        raise InputError(f"similarity_transform: weights must be {k} finite non-negative numbers")
    if (w > 0).sum() < 3:
        raise InputError(f"similarity_transform: needs at least 3 corresponding points, got {(w > 0).sum()}")
    w = w / w.sum()
    mx = w @ X
    my = w @ Y
    Xc, Yc = X - mx, Y - my
    cov = (Yc * w[:, None]).T @ Xc  # sum w y x^T
    U, sig, Vt = np.linalg.svd(cov)
    var_x = float(w @ np.sum(Xc ** 2, axis=1))
    spread = np.linalg.svd(Xc * np.sqrt(w)[:, None], compute_uv=False)
    if var_x <= 0 or spread[1] <= 1e-9 * spread[0]:
        raise InputError("similarity_transform: the source points are collinear (or coincide); "
                         "the rotation is undetermined")
    d = np.sign(np.linalg.det(U) * np.linalg.det(Vt)) or 1.0
    D = np.array([1.0, 1.0, d])
    R = (U * D) @ Vt
    s = float((sig * D).sum() / var_x) if scale else 1.0
    if scale and s <= 0:
        raise InputError("similarity_transform: degenerate correspondence (non-positive scale)")
    t = my - s * R @ mx
    return s, R, t


def rigid_transform(src, dst, weights=None):
    """Least-squares rigid ``(R, t)`` with ``dst ≈ R src + t`` (Kabsch), ``R`` proper."""
    _, R, t = similarity_transform(src, dst, weights, scale=False)
    return R, t


def kabsch(src, dst) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rigid fits ``dst_f ≈ R_f src_f + t_f`` of F pairs of point sets at once (Kabsch).

    ``src``, ``dst``: ``(F, k, 3)`` corresponding points (cm), or ``(k, 3)`` for one pair; ``k >= 3``.
    Returns ``R`` ``(F, 3, 3)`` proper rotations and ``t`` ``(F, 3)`` cm (``(3, 3)``, ``(3,)`` for one
    pair). One batched SVD of the cross-covariances, no loop over frames. Unweighted and unchecked for
    degeneracy (collinear points give *a* proper rotation): use :func:`similarity_transform` for that.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.ndim == 2 and dst.ndim == 2:
        R, t = kabsch(src[None], dst[None])
        return R[0], t[0]
    if src.ndim != 3 or src.shape[-1] != 3 or src.shape != dst.shape:
        raise InputError(f"kabsch: src and dst must both be (F, k, 3) or (k, 3), got {src.shape} and {dst.shape}")
    if src.shape[1] < 3:
        raise InputError(f"kabsch: needs at least 3 corresponding points per set, got {src.shape[1]}")
    if not (np.isfinite(src).all() and np.isfinite(dst).all()):
        raise InputError("kabsch: points contain NaN or Inf")
    # This exact sequence of operations is what the evaluation tables and the correction's training targets
    # were computed with: keep it, or they change in the last bits.
    cs, cd = src.mean(1, keepdims=True), dst.mean(1, keepdims=True)
    H = np.einsum("fni,fnj->fij", src - cs, dst - cd)               # sum of (x - mx)(y - my)^T
    U, _, Vt = np.linalg.svd(H)
    D = np.tile(np.eye(3), (len(src), 1, 1))
    D[:, 2, 2] = np.sign(np.linalg.det(np.swapaxes(Vt, 1, 2) @ np.swapaxes(U, 1, 2)))  # -1: reflection -> rotation
    R = np.swapaxes(Vt, 1, 2) @ D @ np.swapaxes(U, 1, 2)
    t = cd[:, 0] - np.einsum("fij,fj->fi", R, cs[:, 0])
    return R, t


def apply_transform(V, s, R, t) -> np.ndarray:
    """``s R v + t`` for points ``(..., 3)``."""
    V = np.asarray(V, dtype=np.float64)
    return s * (V @ np.asarray(R, dtype=np.float64).T) + np.asarray(t, dtype=np.float64)


def to_pose_matrix(s, R, t) -> np.ndarray:
    """4x4 pose ``[[s R, t], [0, 1]]``; batched if ``R`` is ``(B, 3, 3)``."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    s = np.asarray(s, dtype=np.float64)
    lead = R.shape[:-2]
    M = np.zeros((*lead, 4, 4))
    M[..., :3, :3] = s[..., None, None] * R if s.ndim else s * R
    M[..., :3, 3] = t
    M[..., 3, 3] = 1.0
    return M


def from_pose_matrix(M):
    """``(s, R, t)`` from a 4x4 similarity pose (batched ``(B, 4, 4)`` gives arrays).

    InputError if the upper 3x3 block is not a positive scale times a proper rotation
    (within 1e-6 relative).
    """
    M = np.asarray(M, dtype=np.float64)
    if M.shape[-2:] != (4, 4):
        raise InputError(f"pose matrix must be (..., 4, 4), got {M.shape}")
    if not np.isfinite(M).all():
        raise InputError("pose matrix contains NaN or Inf")
    A = M[..., :3, :3]
    det = np.linalg.det(A)
    if np.any(det <= 0):
        raise InputError("pose matrix has a non-positive determinant (reflection or singular)")
    s = np.cbrt(det)
    R = A / s[..., None, None]
    err = np.abs(R @ np.swapaxes(R, -1, -2) - np.eye(3)).max()
    if err > 1e-6:
        raise InputError(f"pose matrix is not a similarity (rotation error {err:.2g}); shear is not supported")
    return (float(s) if s.ndim == 0 else s), R, M[..., :3, 3].copy()


def invert_pose(M) -> np.ndarray:
    """Inverse of 4x4 similarity pose(s), exact (no general matrix inverse)."""
    s, R, t = from_pose_matrix(M)
    s = np.asarray(s)
    Rt = np.swapaxes(R, -1, -2)
    inv_s = 1.0 / s
    tinv = -np.einsum("...ij,...j->...i", Rt, t) * (inv_s[..., None] if inv_s.ndim else inv_s)
    return to_pose_matrix(inv_s, Rt, tinv)


def apply_pose(M, V) -> np.ndarray:
    """Apply pose(s) ``(4, 4)`` or ``(B, 4, 4)`` to points ``(n, 3)`` or ``(B, n, 3)``."""
    M = np.asarray(M, dtype=np.float64)
    V = np.asarray(V, dtype=np.float64)
    if M.shape[-2:] != (4, 4):
        raise InputError(f"pose matrix must be (..., 4, 4), got {M.shape}")
    A = M[..., :3, :3]
    t = M[..., :3, 3]
    if M.ndim == 3:
        if V.ndim == 2:
            V = np.broadcast_to(V, (M.shape[0], *V.shape))
        if V.shape[0] != M.shape[0]:
            raise InputError(f"{M.shape[0]} poses for {V.shape[0]} frames")
        return V @ np.swapaxes(A, -1, -2) + t[:, None, :]
    return V @ A.T + t
