"""Model-based registration of the tracker onto the HQ reference capture (paper §4.1, decided here).

The paper registers the tracked reference mesh onto the HQ reference by landmarks and a non-rigid
ICP. A free surface deformation cannot tell where material *slides* along the surface: on the lips
it lets the tracker's vertices drift around the mouth by 1-4 HQ columns (0.05-0.11 cm against the
synthetic world's truth), and every training target carries that static error
(`reports/ladder.md`, rung ``target_est``). The tracker's own linear model knows how its vertices
move with identity and expression, so fitting *the model* to the HQ surface keeps its vertices at
their semantic places. The fit: similarity ``(s, R, t)``, identity ``alpha`` and expression weights
``w`` (bounded 0..1) minimising

    sum_v m_v c_v [ (n_v . (x_v - p_v))^2 + point_weight |x_v - p_v|^2 ]  dense closest points p_v
  + landmark_weight sum_l |x_l - L_l|^2                                    68 reference landmarks
  + N [ damping |theta - theta_prev|^2 + prior_k |w|^2 ]                   trust region, expression prior

(``m_v`` 1 for a pair that is used, ``c_v`` = ``mouth_weight`` on the mouth region, else 1)
in model space, alternating closest points, one bounded linear least-squares solve
(:func:`scipy.optimize.lsq_linear`) and a weighted Umeyama similarity. The expression prior is
annealed from strong to weak (a continuation: the identity settles first, then the expression), so
the reference's slight mouth opening is fitted without the 75 redundant blendshapes sliding the lips.
The tracker vertices' embedding is their closest point on the HQ surface.

Settings were chosen on the *training* subjects' reference captures (S1-S4 of the default world),
against the world's true correspondence (evaluation only): mean lip-vertex embedding error
0.083 cm (non-rigid ICP with lip lines) -> 0.025 cm (this fit with the face weighted evenly, 100
iterations, prior 3 -> 0.3) -> 0.0127 cm (S1 0.009, S2 0.015, S3 0.015, S4 0.012: the mouth
weighted 8x, so the rest of the face's misfit no longer drags the lips along the surface; 150
iterations annealing the prior to 0.03, so the expression finishes the mouth's shape). Of the
variants tried, the fit's own residual on the lips ranked them as the truth did (multi-start from
the neutral expression, weaker or annealed landmarks: no better).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from liplab.errors import InputError

#: fit settings (see the module docstring for how they were chosen)
ITERATIONS = 150
EXPRESSION_PRIOR = (3.0, 0.03)      # start, end of the geometric annealing
DAMPING = 0.3
POINT_WEIGHT = 0.1
LANDMARK_WEIGHT = 1.0
NORMAL_THRESHOLD = 0.7
MAX_DISTANCE_CM = 0.5
MOUTH_WEIGHT = 8.0


@dataclass
class ModelFit:
    """Result of :func:`fit_model_to_surface`.

    alpha (K,), weights (B,): the model coefficients; similarity: ``(s, R, t)`` model -> world;
    vertices (V, 3): the fitted model mesh in world space (cm); embedding: closest points of
    ``vertices`` on the target surface; distance (V,): their distances (cm); landmark_error (L,):
    distances of the model's landmarks to the given ones (cm, known landmarks only);
    n_constraints: dense closest-point pairs used in the last iteration.
    """

    alpha: np.ndarray
    weights: np.ndarray
    similarity: tuple
    vertices: np.ndarray
    embedding: object
    distance: np.ndarray
    landmark_error: np.ndarray
    n_constraints: int


def fit_model_to_surface(model, V, F, landmarks, *, alpha0=None, weights0=None, similarity0=None,
                         iterations: int = ITERATIONS, expression_prior=EXPRESSION_PRIOR,
                         damping: float = DAMPING, point_weight: float = POINT_WEIGHT,
                         landmark_weight: float = LANDMARK_WEIGHT, normal_threshold: float = NORMAL_THRESHOLD,
                         max_distance: float = MAX_DISTANCE_CM, mouth_weight: float = MOUTH_WEIGHT) -> ModelFit:
    """Fit the tracker's linear model to a target surface (see the module docstring).

    model: :class:`liplab.face_model.FaceModel`; V (N, 3) cm, F (T, 3): the target mesh (world);
    landmarks (68, 3): target landmarks in world space (rows of NaN are not used);
    alpha0 (K,), weights0 (B,): the start (default zeros); similarity0 ``(s, R, t)``: the start pose
    (default: the similarity of the model's landmarks on the start shape to ``landmarks``).
    """
    from scipy.optimize import lsq_linear

    from liplab.geometry import SurfaceQuery, face_normals, similarity_transform, vertex_normals

    K, B = model.n_identity, model.n_blendshapes
    L = np.asarray(landmarks, np.float64)
    if L.shape != (68, 3):
        raise InputError(f"model registration needs (68, 3) target landmarks, got {L.shape}")
    known = np.isfinite(L).all(axis=1)
    if known.sum() < 3:
        raise InputError(f"model registration needs at least 3 known landmarks, got {int(known.sum())}")
    theta = np.zeros(K + B)
    if alpha0 is not None:
        theta[:K] = np.asarray(alpha0, np.float64)
    if weights0 is not None:
        theta[K:] = np.clip(np.asarray(weights0, np.float64), 0.0, 1.0)
    # (V, 3, K + B): how every model vertex moves with each coefficient
    J = np.concatenate([model.identity_basis.reshape(K, -1), model.blendshapes.reshape(B, -1)]).T
    J = J.reshape(model.n_vertices, 3, K + B)
    ltri = model.faces[model.landmark_tri[known]]
    lbar = model.landmark_bary[known]
    JL = np.einsum("lk,lkcp->lcp", lbar, J[ltri]).reshape(-1, K + B)
    L0 = np.einsum("lk,lkc->lc", lbar, model.neutral[ltri])

    def shape(th):
        return model.neutral + J @ th

    if similarity0 is None:
        s, R, t = similarity_transform(model.landmarks(shape(theta))[known], L[known])
    else:
        s, R, t = similarity0
    query = SurfaceQuery(V, F)
    target_normals = face_normals(V, F)
    lower = np.r_[np.full(K, -np.inf), np.zeros(B)]
    upper = np.r_[np.full(K, np.inf), np.ones(B)]
    p0, p1 = expression_prior
    # the data terms are measured in mm whatever units the model is stored in, so that the fit does
    # not depend on them (its priors and trust region were chosen against residuals in mm)
    to_mm = float(getattr(model, "unit_scale", 1.0)) * 10.0
    region = np.where(np.asarray(model.mouth_vertices, bool), float(mouth_weight), 1.0)
    n_used = 0
    for it in range(iterations):
        Xm = shape(theta)
        Xw = s * Xm @ R.T + t
        emb, P, dist = query(Xw)
        n = target_normals[emb.tri]
        ok = (dist < max_distance) & (np.einsum("ij,ij->i", vertex_normals(Xw, model.faces), n) > normal_threshold)
        n_used = int(ok.sum())
        if n_used < 3:
            raise InputError("model registration: fewer than 3 tracker vertices find the HQ surface "
                             "(are the landmarks of the reference capture right?)")
        sw = np.sqrt(ok * region) * to_mm
        Pm = (P - t) @ R / s                  # targets and normals in model space
        nm = n @ R
        rows = [np.einsum("vc,vck->vk", nm, J) * sw[:, None],
                (J * (np.sqrt(point_weight) * sw)[:, None, None]).reshape(-1, K + B),
                (landmark_weight * to_mm) * JL]
        rhs = [np.einsum("vc,vc->v", nm, Pm - model.neutral) * sw,
               ((Pm - model.neutral) * (np.sqrt(point_weight) * sw)[:, None]).ravel(),
               (landmark_weight * to_mm) * (((L[known] - t) @ R / s) - L0).ravel()]
        scale = np.sqrt(float(n_used))           # the prior and the trust region are unitless
        prior = p0 * (p1 / p0) ** (it / max(iterations - 1, 1))
        rows.append(np.diag(np.r_[np.full(K, damping), np.full(B, damping + prior)] * scale))
        rhs.append(damping * scale * theta)
        A, b = np.vstack(rows), np.concatenate(rhs)
        # the same bounded problem on its (K+B)-row square root: min |Ax - b| = min |Rx - Q'b| + const
        Rq = np.linalg.cholesky(A.T @ A).T
        theta = lsq_linear(Rq, np.linalg.solve(Rq.T, A.T @ b), bounds=(lower, upper)).x
        s, R, t = similarity_transform(shape(theta)[ok], P[ok], weights=ok[ok].astype(np.float64))
    Xw = s * shape(theta) @ R.T + t
    emb, P, dist = query(Xw)
    lm_err = np.linalg.norm(model.landmarks(Xw)[known] - L[known], axis=1)
    return ModelFit(alpha=theta[:K], weights=theta[K:], similarity=(s, R, t), vertices=Xw, embedding=emb,
                    distance=dist, landmark_error=lm_err, n_constraints=n_used)
