"""4x4 pose matrices (similarity transforms) of meshes over frames: apply, invert, fit.

A pose ``M`` (..., 4, 4) maps points ``X`` (..., N, 3) (cm) to ``X @ M[:3, :3].T + M[:3, 3]``;
the tracker's model→world poses and the registration's similarity are such matrices.
"""

from __future__ import annotations

import numpy as np

from liplab.geometry.rigid import kabsch, to_pose_matrix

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
    """Rigid (F, 4, 4) poses mapping ``src`` (F, N, 3) onto ``dst`` (F, N, 3) in least squares: the 4x4 form
    of :func:`liplab.geometry.rigid.kabsch` (the one home of the fit; same bits as the copy that was here)."""
    return to_pose_matrix(1.0, *kabsch(src, dst))
