"""Any tracker: adopt Coarse meshes that another tracker made (FLAME fits of DECA/EMOCA/SMIRK,
ARKit-style rigs, MediaPipe...), so that the correction runs on them.

liplab's own tracker writes, besides the mesh, the rigid pose of every frame and the subject's
identity; an imported mesh sequence (``liplab convert npz/meshes --as Coarse``) has neither. The
correction needs only what can be recovered from the meshes themselves, given the tracker model of
the same topology (``liplab convert tracker-model``):

* the subject's identity: a similarity of its reference take's mesh onto the model neutral on the
  stable vertices (skull-attached: outside the mouth, moved by no blendshape), then the identity
  coefficients by ridge least squares on the identity basis;
* each frame's pose: the similarity (Umeyama, scale included) of the frame's stable vertices onto
  the subject's neutral ``C_0`` — the inverse is the model→world pose the correction removes.

The expression features then come from the mesh itself (its canonical mouth region projected on
the PCA of the model's blendshapes, plus the contour distances): nothing of the other tracker's
internals is needed.
"""

from __future__ import annotations

import numpy as np

from liplab.errors import InputError
from liplab.face_model import FaceModel

IDENTITY_GROUP = "tracker"
COARSE = "Tracker/Coarse"
RIDGE = 1e-3            # identity coefficients: a small ridge keeps an under-determined basis stable


ADOPTED = "adopted (another tracker's mesh; pose estimated by liplab)"


def is_imported(take) -> bool:
    """A take whose Coarse mesh another tracker made: no liplab pose yet, or adopted before (its pose
    estimated by :func:`adopt_take`; a rerun of ``liplab track`` adopts it again, never re-tracks it)."""
    if "Coarse" not in take.meshes():
        return False
    if "pose" not in take.frame_data(COARSE):
        return True
    try:
        return str(take.read_attribute(COARSE, "source")) == ADOPTED
    except InputError:
        return False


def similarity_poses(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """(F, 4, 4) similarities mapping ``src`` (F, N, 3) onto ``dst`` (N, 3) in least squares
    (Umeyama 1991, proper rotation, one scale per frame), vectorized over frames."""
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    ms, md = src.mean(1, keepdims=True), dst.mean(0)
    Xs, Yd = src - ms, dst - md
    cov = np.einsum("nj,fni->fji", Yd, Xs) / src.shape[1]                  # Σ y xᵀ / N
    U, S, Vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.ones((len(src), 3))
    D[:, 2] = d
    R = U @ (D[:, :, None] * Vt)
    var = (Xs ** 2).sum(axis=(1, 2)) / src.shape[1]
    s = (S * D).sum(1) / np.maximum(var, 1e-300)
    M = np.tile(np.eye(4), (len(src), 1, 1))
    M[:, :3, :3] = s[:, None, None] * R
    M[:, :3, 3] = md - np.einsum("fij,fj->fi", M[:, :3, :3], ms[:, 0])
    return M


def adopt_identity(subject, model: FaceModel, *, take: str = "reference") -> np.ndarray:
    """Identity coefficients (K,) of a subject from its reference take's imported mesh (frame 0); written
    into the subject layer's "tracker" group, as liplab's own tracker does."""
    from liplab.geometry.poses import apply_pose

    if take not in subject.takes():
        raise InputError(f"subject {subject.name} has no {take!r} take: its identity cannot be adopted")
    tk = subject.take(take)
    if "Coarse" not in tk.meshes():
        raise InputError(f"take {subject.name}/{take} has no Coarse mesh to adopt")
    C = tk.read_mesh("Coarse", 0, 1).astype(np.float64)
    stable = model.stable_vertices()
    alpha = np.zeros(model.n_identity)
    B = model.identity_basis.reshape(model.n_identity, -1).T                # (3V, K)
    for _ in range(3):          # pose and identity depend on each other: alternate (converges in 2-3)
        C0 = model.shape(alpha, np.zeros(model.n_blendshapes))
        M = similarity_poses(C[:, stable], C0[stable])
        X = apply_pose(M, C)[0]
        r = (X - model.neutral).reshape(-1)
        alpha = np.linalg.solve(B.T @ B + RIDGE * np.eye(B.shape[1]), B.T @ r)
    scale = float(np.cbrt(abs(np.linalg.det(np.linalg.inv(M[0, :3, :3])))))
    # residual: RMS distance (model units) of the reference mesh to the fitted identity on the stable part
    fit = model.shape(alpha, np.zeros(model.n_blendshapes))
    residual = float(np.sqrt(((X - fit)[stable] ** 2).sum(-1).mean()))
    subject.write_arrays(IDENTITY_GROUP, {"alpha": alpha, "scale": np.asarray(scale), "residual": np.asarray(residual),
                                          "frames": np.asarray(1, np.int64)})
    return alpha


def blendshape_weights(model: FaceModel, X: np.ndarray, C0: np.ndarray) -> np.ndarray:
    """(F, B) float32 blendshape weights in [0, 1] of canonical meshes ``X`` (F, V, 3) over the subject's
    neutral ``C0``, by bounded least squares on every vertex (what the Contour baseline starts from; the
    correction's features come from the meshes, not from these weights)."""
    from scipy.optimize import lsq_linear

    A = np.asarray(model.blendshapes, np.float64).reshape(model.n_blendshapes, -1).T     # (3V, B)
    Q, R = np.linalg.qr(A)                   # ||A w - b|| = ||R w - Q^T b|| + const: a (B, B) problem per frame
    rhs = (np.asarray(X, np.float64) - C0).reshape(len(X), -1) @ Q
    out = np.empty((len(X), model.n_blendshapes), np.float32)
    for f in range(len(X)):
        out[f] = lsq_linear(R, rhs[f], bounds=(0.0, 1.0), method="bvls").x
    return out


def adopt_take(take, model: FaceModel, alpha: np.ndarray, *, overwrite: bool = False) -> int:
    """Estimate and write the model→world pose of every frame of an imported Coarse mesh, its blendshape
    weights when it has none (:func:`blendshape_weights`) and the tracked flags; returns the number of frames."""
    from liplab.geometry.poses import apply_pose, invert_pose

    if "pose" in take.frame_data(COARSE) and not overwrite:
        raise InputError(f"take {take.name} already has tracker poses (use --overwrite to re-estimate them)")
    C = take.read_mesh("Coarse").astype(np.float64)
    if C.shape[1] != model.n_vertices:
        raise InputError(f"take {take.name}: the Coarse mesh has {C.shape[1]} vertices but the tracker model has "
                         f"{model.n_vertices} (import the other tracker's model with `liplab convert tracker-model`)")
    stable = model.stable_vertices()
    C0 = model.shape(alpha, np.zeros(model.n_blendshapes))
    world_to_model = similarity_poses(C[:, stable], C0[stable])
    take.write_frame_data(COARSE, "pose", invert_pose(world_to_model))
    if "weights" not in take.frame_data(COARSE) or overwrite:
        take.write_frame_data(COARSE, "weights", blendshape_weights(model, apply_pose(world_to_model, C), C0))
    take.write_frame_data(COARSE, "tracked", np.ones(len(C), np.uint8))
    take.write_attribute(COARSE, "source", ADOPTED)
    take.save()
    return len(C)
