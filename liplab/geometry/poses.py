"""4x4 pose matrices (similarity transforms) of meshes over frames: apply, invert, fit.

A pose ``M`` (..., 4, 4) maps points ``X`` (..., N, 3) (cm) to ``X @ M[:3, :3].T + M[:3, 3]``;
the tracker's model→world poses and the registration's similarity are such matrices.
"""

from __future__ import annotations

import numpy as np

__all__ = ["apply_pose", "invert_pose", "rigid_pose"]


def apply_pose(M: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Points ``X`` (..., N, 3) transformed by poses ``M`` (..., 4, 4) (broadcast over leading axes)."""
    return X @ np.swapaxes(M[..., :3, :3], -1, -2) + M[..., None, :3, 3]


def invert_pose(M: np.ndarray) -> np.ndarray:
    """Inverses of (..., 4, 4) similarity transforms (any invertible linear part)."""
    A = M[..., :3, :3]
    Ainv = np.linalg.inv(A)
    out = np.zeros_like(M)
    out[..., :3, :3] = Ainv
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Ainv, M[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def rigid_pose(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Rigid (F, 4, 4) poses mapping ``src`` (F, N, 3) onto ``dst`` (F, N, 3) in least squares (Kabsch)."""
    cs, cd = src.mean(1, keepdims=True), dst.mean(1, keepdims=True)
    H = np.einsum("fni,fnj->fij", src - cs, dst - cd)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.einsum("fij,fjk->fik", U, Vt)))
    D = np.tile(np.eye(3), (len(src), 1, 1))
    D[:, 2, 2] = d
    R = np.swapaxes(Vt, 1, 2) @ D @ np.swapaxes(U, 1, 2)
    M = np.tile(np.eye(4), (len(src), 1, 1))
    M[:, :3, :3] = R
    M[:, :3, 3] = cd[:, 0] - np.einsum("fij,fj->fi", R, cs[:, 0])
    return M
