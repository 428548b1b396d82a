"""Fitting the linear face model to 68 image landmarks: identity once per subject, then every frame.

Camera model: a world point X (cm) maps to camera coordinates ``x = R_c X + t_c`` and to pixels by
``K`` (OpenCV convention, :class:`liplab.camera.PinholeCamera`; lens distortion is removed from
the observed landmarks first). The model→world pose is a similarity ``X = s R M + t`` of the
model-space shape ``M = neutral + identity_basis·alpha + blendshapes·w``; the solver works with
the equivalent model→*camera* pose ``x = s R' M + t'`` (``R' = R_c R``, ``t' = R_c t + t_c``).

Energy of one frame (residuals in percent of the inter-ocular distance, so the weights below do
not depend on the image resolution)::

    E(R', t', w) = Σ_l ρ(√c_l ||π(s R' L_l(w) + t') - p_l|| / d)
                   + λ_prior ||w||²  +  λ_temporal ||w - w_prev||²,     0 ≤ w ≤ 1

with ``L_l(w)`` the landmark l of the model (linear in w), ``p_l`` the detected landmark, ``c_l``
a per-landmark confidence (jaw line lower: its landmarks slide along the silhouette), ``d`` =
inter-ocular distance / 100 and ρ a robust loss (:func:`robust_loss`; Cauchy by default: a
detector's gross outliers — e.g. inner-lip landmarks collapsed onto the mouth centre — must not
drag the mouth). Minimized by a box-constrained Gauss-Newton (IRLS for ρ) on all 6 + 75 unknowns
jointly (the projection is nonlinear in the pose, the landmarks are linear in w), warm-started
from the previous frame: each step solves one small bounded quadratic program
(:func:`box_qp`, projected Newton); a step is accepted only if E decreases (Levenberg damping on
the pose otherwise). Identity: the same energy summed over a few frames with the
identity coefficients ``alpha`` (Gaussian prior, the basis is in units of one standard deviation)
and ``log s`` (prior around the model's unit conversion) shared, and one pose and weight vector
per frame.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from liplab.errors import InputError, SolveError
from liplab.face_model import N_LANDMARKS, FaceModel
from liplab.geometry.gradients import rotation_exp

__all__ = ["TrackerSettings", "Identity", "Track", "box_qp", "damped_gauss_newton", "fit_identity", "track",
           "prepare_landmarks", "robust_loss", "pose_world"]

JAW = np.arange(0, 17)
MOUTH = np.arange(48, 68)
EYE_CORNERS = (36, 45)      # outer eye corners (iBUG 68): the inter-ocular distance


@dataclass
class TrackerSettings:
    """Tracker hyper-parameters (energy weights in units of (percent of the inter-ocular distance)²).

    ``weight_prior``, ``robust`` and ``robust_scale`` were chosen on the synthetic world's *training*
    takes (default profile; mean error over categories), never on its test takes. ``robust_scale``
    suits a precise detector (the emulation: ~0.5% IOD noise); a real detector's errors are several
    percent of the IOD: use a larger ``robust_scale`` there (e.g. 4-6, ``liplab track --robust-scale``).
    """

    weight_prior: float = 10.0       # λ_prior: ridge of the expression weights toward 0
    temporal: float = 4.0            # λ_temporal: weights toward the previous frame's
    identity_prior: float = 1.0      # Gaussian prior on alpha (basis = one std)
    scale_sigma: float = 0.05        # std of log(scale / model unit conversion)
    jaw_weight: float = 0.25         # confidence of the jaw-line landmarks 0-16 (others 1)
    iterations: int = 3              # Gauss-Newton steps per frame (warm start)
    first_iterations: int = 25       # steps for the first frame of a take / after a gap
    identity_iterations: int = 40    # steps of the joint identity fit
    min_landmarks: int = 34          # fewer finite landmarks in a frame: untracked
    min_mouth_landmarks: int = 10    # fewer of the 20 mouth landmarks (48-67): untracked (mouth not seen)
    max_residual: float = 10.0       # median landmark distance above this (percent of IOD): untracked
    robust: str = "cauchy"           # landmark loss: l2, huber or cauchy (outlier landmarks)
    robust_scale: float = 1.5        # where the robust loss leaves the quadratic (percent of IOD)

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class Identity:
    """A subject's identity in the tracker model: ``alpha`` (K,) and the model→world ``scale``."""

    alpha: np.ndarray
    scale: float
    residual: float = float("nan")   # median landmark distance of the identity fit (percent of IOD)
    frames: int = 0                  # frames it was fitted on
    weights: np.ndarray | None = None   # (n, B) expression weights of those frames
    poses: np.ndarray | None = None     # (n, 4, 4) model→camera similarity of those frames


@dataclass
class Track:
    """Result of tracking one take. Untracked frames repeat the nearest earlier tracked frame
    (the first tracked frame for leading ones) in ``pose`` and ``weights``; mask them with ``tracked``."""

    pose: np.ndarray          # (F, 4, 4) float64 model→world similarity [[sR, t], [0, 1]] (cm)
    weights: np.ndarray       # (F, B) float64 in [0, 1]
    tracked: np.ndarray       # (F,) bool
    residual: np.ndarray      # (F,) median landmark distance (percent of IOD), NaN when untracked
    reasons: dict = field(default_factory=dict)   # frame -> why it is untracked
    seconds: float = 0.0      # solver wall time

    @property
    def n_untracked(self) -> int:
        return int((~self.tracked).sum())

    def vertices(self, model: FaceModel, identity: Identity) -> np.ndarray:
        """(F, V, 3) float64 world-space meshes C_f (cm)."""
        M = model.shape(identity.alpha, self.weights)                        # (F, V, 3) model space
        A = self.pose[:, :3, :3]
        return np.einsum("fij,fvj->fvi", A, M) + self.pose[:, None, :3, 3]


# ---------------------------------------------------------------------- small numerics
def _spd_solve(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Solve A x = b for symmetric positive definite A (LAPACK posv: half the overhead of np.linalg.solve)."""
    from scipy.linalg import lapack

    _, x, info = lapack.dposv(A, b)
    if info != 0:   # not numerically SPD (should not happen: the priors make H definite)
        return np.linalg.lstsq(A, b, rcond=None)[0]
    return x


def box_qp(H: np.ndarray, g: np.ndarray, lo: np.ndarray, hi: np.ndarray, *, max_iter: int = 60,
           tol: float = 1e-10) -> np.ndarray:
    """Minimize ``½ xᵀHx + gᵀx`` subject to ``lo ≤ x ≤ hi`` (``H`` symmetric positive definite).

    Projected Newton (Bertsekas 1982): Newton steps on the variables not held at a bound by their
    gradient, an Armijo search along the projection arc. ``lo``/``hi`` may be ±inf; 0 must be
    feasible (it is the start). Converges in a few iterations once the active set settles.
    """
    n = len(g)
    x = np.zeros(n)
    scale = tol * (1.0 + np.abs(g).max())
    Hx = np.zeros(n)
    fx = 0.0
    for _ in range(max_iter):
        grad = Hx + g
        pg = x - np.minimum(np.maximum(x - grad, lo), hi)
        pmax = np.abs(pg).max()
        if pmax <= scale:
            break
        eps = min(1e-9, pmax)
        free = ~(((x <= lo + eps) & (grad > 0)) | ((x >= hi - eps) & (grad < 0)))
        if free.all():
            d = -_spd_solve(H, grad)
        else:
            d = np.zeros(n)
            if free.any():
                d[free] = -_spd_solve(H[free][:, free], grad[free])
        step = 1.0
        while True:
            xn = np.minimum(np.maximum(x + step * d, lo), hi)
            Hxn = H @ xn
            fn = 0.5 * (xn @ Hxn) + g @ xn
            if fn <= fx + 1e-4 * (grad @ (xn - x)) or step < 1e-8:
                break
            step *= 0.5
        if np.abs(xn - x).max() <= 1e-15:
            break
        x, Hx, fx = xn, Hxn, fn
    return x


def damped_gauss_newton(state, E: float, linearize, propose, *, iterations: int, tries: int, damped: int,
                        stop: float, qp_iter: int = 60):
    """The box-constrained, Levenberg-damped Gauss-Newton loop of both tracker fits (per frame, identity).

    Per iteration: ``linearize(state) -> (H, g, lo, hi)``, the Gauss-Newton normal matrix and gradient at
    ``state`` and the box of the step (``lo <= d <= hi``); the step ``d`` minimizes ``½ dᵀ H_μ d + gᵀ d`` in
    the box (:func:`box_qp`), with ``H_μ`` = H with the diagonal of its first ``damped`` unknowns scaled by
    ``1 + μ`` (plus 1e-9). ``propose(state, d) -> (new state, its energy)``, or ``(None, None)`` when the step
    leaves the model's domain (the face behind the camera). A step is accepted if the energy does not rise
    (1e-12 relative slack); otherwise μ grows tenfold (at least to 1e-3) and the step is retried, up to
    ``tries`` times, after which the loop ends. After an accepted step μ shrinks to 0.3 μ (at least 1e-6);
    the loop ends after ``iterations`` steps or a step that lowers the energy by at most ``stop`` x E.
    Returns ``(state, E)``.
    """
    mu = 1e-4
    for _ in range(iterations):
        H, g, lo, hi = linearize(state)
        accepted = False
        for _try in range(tries):
            Hd = H.copy()
            Hd[np.diag_indices(damped)] *= 1.0 + mu
            Hd[np.diag_indices(damped)] += 1e-9
            d = box_qp(Hd, g, lo, hi, max_iter=qp_iter)
            new, E_new = propose(state, d)
            if new is not None and E_new <= E * (1 + 1e-12):
                accepted = True
                break
            mu = max(mu * 10.0, 1e-3)
        if not accepted:
            break
        small = E - E_new <= stop * E
        state, E = new, E_new
        mu = max(mu * 0.3, 1e-6)
        if small:
            break
    return state, E


def _skew_cross(Q: np.ndarray, J: np.ndarray) -> np.ndarray:
    """d(projection)/d(rotation vector) rows: ``Q × J[:, a]`` for (L, 3) Q and (L, 2, 3) J → (L, 2, 3)."""
    q0, q1, q2 = Q[:, None, 0], Q[:, None, 1], Q[:, None, 2]
    j0, j1, j2 = J[:, :, 0], J[:, :, 1], J[:, :, 2]
    return np.stack([q1 * j2 - q2 * j1, q2 * j0 - q0 * j2, q0 * j1 - q1 * j0], axis=2)


# ---------------------------------------------------------------------- landmarks in
@dataclass
class PreparedLandmarks:
    """Landmarks of a take ready for the solver (distortion removed, confidences, normalization)."""

    obs: np.ndarray       # (F, 68, 2) undistorted pixels (NaN rows replaced by 0)
    conf: np.ndarray      # (F, 68) sqrt-confidence / d (0 for missing landmarks)
    usable: np.ndarray    # (F,) bool: enough finite landmarks
    iod: float            # inter-ocular distance (pixels) used for the normalization
    K2: np.ndarray        # (2, 2) intrinsics
    c2: np.ndarray        # (2,) principal point


def prepare_landmarks(landmarks: np.ndarray, camera, settings: TrackerSettings, *, what: str = "landmarks",
                      iod: float | None = None) -> PreparedLandmarks:
    """Check (F, 68, 2) pixel landmarks, undistort them and compute per-landmark residual weights."""
    lm = np.asarray(landmarks, dtype=np.float64)
    if lm.ndim != 3 or lm.shape[1:] != (N_LANDMARKS, 2):
        raise InputError(f"{what}: landmarks must have shape (frames, {N_LANDMARKS}, 2), got {lm.shape}")
    finite = np.isfinite(lm).all(axis=2)                                  # (F, 68)
    usable = ((finite.sum(axis=1) >= settings.min_landmarks)
              & (finite[:, MOUTH].sum(axis=1) >= settings.min_mouth_landmarks))
    if np.any(camera.dist != 0) and finite.any():
        import cv2

        pts = lm[finite].reshape(-1, 1, 2)
        und = cv2.undistortPoints(pts, camera.K, camera.dist, P=camera.K).reshape(-1, 2)
        lm = lm.copy()
        lm[finite] = und
    if iod is None:
        a, b = EYE_CORNERS
        ok = usable & finite[:, a] & finite[:, b]
        if ok.any():
            iod = float(np.median(np.linalg.norm(lm[ok, a] - lm[ok, b], axis=1)))
        elif usable.any():   # no eye corners: 0.45 of the landmark box diagonal approximates it
            boxes = [np.ptp(lm[f][finite[f]], axis=0) for f in np.flatnonzero(usable)]
            iod = float(0.45 * np.median(np.linalg.norm(boxes, axis=1)))
        else:
            iod = 100.0
    if not np.isfinite(iod) or iod <= 1e-6:
        raise InputError(f"{what}: degenerate landmarks (inter-ocular distance {iod} px)")
    c = np.ones(N_LANDMARKS)
    c[JAW] = settings.jaw_weight
    conf = np.where(finite, np.sqrt(c)[None] / (iod / 100.0), 0.0)
    obs = np.where(finite[..., None], lm, 0.0)
    return PreparedLandmarks(obs=obs, conf=conf, usable=usable, iod=iod, K2=camera.K[:2, :2].copy(),
                             c2=camera.K[:2, 2].copy())


# ---------------------------------------------------------------------- per-frame core
class _FrameSolver:
    """Precomputed pieces shared by all frames of a take (identity fixed)."""

    def __init__(self, model: FaceModel, identity: Identity, settings: TrackerSettings):
        self.Lb = model.landmark_base(identity.alpha)                       # (68, 3)
        self.B3 = np.ascontiguousarray(np.transpose(model.landmark_blend, (1, 2, 0)))  # (68, 3, B)
        self.B3flat = self.B3.reshape(-1, self.B3.shape[2])                 # (204, B)
        self.s = float(identity.scale)
        self.nb = model.n_blendshapes
        self.settings = settings

    def residual(self, R, t, w, obs, conf, K2, c2):
        Lm = self.Lb + (self.B3flat @ w).reshape(-1, 3)
        Q = self.s * (Lm @ R.T)
        P = Q + t
        z = P[:, 2]
        if np.any(z <= 1e-6):
            return None, Q, P
        n = P[:, :2] / z[:, None]
        r = ((n @ K2.T + c2) - obs) * conf[:, None]
        return r, Q, P

    def energy(self, r, w, w_prev, lam_t):
        st = self.settings
        dw = w - w_prev
        rho, _ = robust_loss(r, st.robust, st.robust_scale)
        return float(rho + st.weight_prior * (w @ w) + lam_t * (dw @ dw))

    def solve(self, R, t, w, w_prev, obs, conf, K2, c2, n_iter: int, lam_t: float):
        """Gauss-Newton with box constraints from (R, t, w); returns (R, t, w, energy, residual)."""
        st = self.settings
        nb = self.nb
        lam_p = st.weight_prior
        r, Q, P = self.residual(R, t, w, obs, conf, K2, c2)
        if r is None:
            raise SolveError("landmark fit: the face is behind the camera")
        E = self.energy(r, w, w_prev, lam_t)
        n = 6 + nb
        lo = np.full(n, -np.inf)
        hi = np.full(n, np.inf)
        reg = np.zeros(n)
        reg[6:] = lam_p + lam_t

        def linearize(state):
            R, t, w, r, Q, P = state
            iz = 1.0 / P[:, 2]
            Dn = np.zeros((len(P), 2, 3))
            Dn[:, 0, 0] = iz
            Dn[:, 1, 1] = iz
            Dn[:, :, 2] = -P[:, :2] * (iz * iz)[:, None]
            Jp = np.einsum("ab,lbc->lac", K2, Dn) * conf[:, None, None]       # (L, 2, 3)
            Jrot = _skew_cross(Q, Jp)                                         # (L, 2, 3)
            SRB = self.s * np.einsum("ij,ljb->lib", R, self.B3)               # (L, 3, B)
            Jw = np.einsum("lai,lib->lab", Jp, SRB)                           # (L, 2, B)
            # IRLS: the robust loss as per-landmark weights on the Gauss-Newton rows
            _, omega = robust_loss(r, st.robust, st.robust_scale)
            sq = np.sqrt(omega)[:, None, None]
            J = (np.concatenate([Jrot, Jp, Jw], axis=2) * sq).reshape(-1, n)
            rf = (r * sq[:, :, 0]).reshape(-1)
            H = J.T @ J
            g = J.T @ rf
            g[6:] += lam_p * w + lam_t * (w - w_prev)
            H[np.diag_indices(n)] += reg
            lo[6:] = -w
            hi[6:] = 1.0 - w
            return H, g, lo, hi

        def propose(state, d):
            R, t, w = state[:3]
            R_new = rotation_exp(d[:3], method="rodrigues") @ R
            t_new = t + d[3:6]
            w_new = np.clip(w + d[6:], 0.0, 1.0)
            r_new, Q_new, P_new = self.residual(R_new, t_new, w_new, obs, conf, K2, c2)
            if r_new is None:
                return None, None
            return (R_new, t_new, w_new, r_new, Q_new, P_new), self.energy(r_new, w_new, w_prev, lam_t)

        # Levenberg damping on the pose only: the weights have their priors
        (R, t, w, r, Q, P), E = damped_gauss_newton((R, t, w, r, Q, P), E, linearize, propose, iterations=n_iter,
                                                    tries=6, damped=6, stop=1e-9)
        residual = _landmark_residual(r, conf, self.settings)
        return R, t, w, E, residual


def robust_loss(r: np.ndarray, kind: str, k: float) -> tuple[float, np.ndarray]:
    """Σ_l ρ(|r_l|) and the IRLS weights ρ'(x)/(2x) for (L, 2) landmark residuals.

    ``kind``: "l2" (ρ = x²), "huber" (x² up to ``k``, then linear) or "cauchy" (k² log(1 + x²/k²)),
    all with ρ(x) ≈ x² for small x, so the priors' weights mean the same for every loss.
    """
    x2 = np.einsum("la,la->l", r, r)
    if kind == "l2":
        return float(x2.sum()), np.ones(len(r))
    if kind == "huber":
        x = np.sqrt(x2)
        big = x > k
        rho = np.where(big, 2 * k * x - k * k, x2)
        return float(rho.sum()), np.where(big, k / np.maximum(x, 1e-300), 1.0)
    if kind == "cauchy":
        q = x2 / (k * k)
        return float((k * k * np.log1p(q)).sum()), 1.0 / (1.0 + q)
    raise InputError(f"unknown robust loss {kind!r}: use l2, huber or cauchy")


def _landmark_residual(r: np.ndarray, conf: np.ndarray, settings: TrackerSettings) -> float:
    """Median landmark distance in percent of the IOD (unweighted by the per-landmark confidences).

    The median, not the RMS: a few landmarks that the model places differently from the detector
    (a real face's jaw line on a lower-face model) must not mark a good fit as failed.
    """
    used = conf > 0
    if not used.any():
        return float("nan")
    c = np.ones(N_LANDMARKS)
    c[JAW] = settings.jaw_weight
    d = np.linalg.norm(r[used], axis=1) / np.sqrt(c[used])
    return float(np.median(d))


def _pnp(points3: np.ndarray, obs: np.ndarray, conf: np.ndarray, K2: np.ndarray, c2: np.ndarray):
    """Initial rigid pose (R, t) of 3D points in camera space from their pixels (cv2 SQPnP)."""
    import cv2

    ok = conf > 0
    if ok.sum() < 6:
        return None
    K = np.eye(3)
    K[:2, :2] = K2
    K[:2, 2] = c2
    try:
        good, rvec, tvec = cv2.solvePnP(points3[ok].astype(np.float64), obs[ok].astype(np.float64), K, None,
                                        flags=cv2.SOLVEPNP_SQPNP)
    except cv2.error:
        return None
    if not good:
        return None
    R, _ = cv2.Rodrigues(rvec)
    t = tvec.reshape(3)
    if np.any((points3 @ R.T + t)[:, 2] <= 0):
        return None
    return R, t


# ---------------------------------------------------------------------- identity
def fit_identity(model: FaceModel, frames: list[tuple[np.ndarray, object]], settings: TrackerSettings | None = None,
                 *, what: str = "identity") -> Identity:
    """Identity ``alpha`` and scale from one or more frames of one subject.

    Args:
        frames: ``[(landmarks (68, 2) pixels, PinholeCamera), ...]``, e.g. the reference capture and
            optionally the first frames of the subject's takes. Frames with too few landmarks are
            skipped; none left is an InputError.
    Returns:
        :class:`Identity` (scale = model→world cm per model unit).
    """
    return _fit_identity(model, frames, settings or TrackerSettings(), what)


def _fit_identity(model: FaceModel, frames, st: TrackerSettings, what: str) -> Identity:
    K, nb, L = model.n_identity, model.n_blendshapes, N_LANDMARKS
    prepared = []
    for i, (lm, cam) in enumerate(frames):
        p = prepare_landmarks(np.asarray(lm, float)[None], cam, st, what=f"{what} frame {i}")
        if p.usable[0]:
            prepared.append(p)
    if not prepared:
        raise InputError(f"{what}: no frame with at least {st.min_landmarks} finite landmarks to fit the "
                         f"identity on (no visible face in the reference capture?)")
    n = len(prepared)
    s0 = model.unit_scale
    logs0 = np.log(s0)
    alpha = np.zeros(K)
    logs = logs0
    poses = []
    for i, p in enumerate(prepared):
        init = _pnp(s0 * model.landmark_neutral, p.obs[0], p.conf[0], p.K2, p.c2)
        if init is None:
            raise SolveError(f"{what} frame {i}: cannot find an initial head pose from the landmarks")
        poses.append(init)
    R = [P[0] for P in poses]
    t = [P[1] for P in poses]
    W = [np.zeros(nb) for _ in range(n)]
    Lid3 = np.transpose(model.landmark_identity, (1, 2, 0))          # (68, 3, K)
    B3 = np.ascontiguousarray(np.transpose(model.landmark_blend, (1, 2, 0)))   # (68, 3, B)
    nf = 6 + nb
    nvar = K + 1 + n * nf
    lam_s = 1.0 / st.scale_sigma ** 2

    def residuals(alpha, logs, R, t, W):
        s = np.exp(logs)
        Lb = model.landmark_base(alpha)
        out = []
        for i, p in enumerate(prepared):
            Lm = Lb + B3 @ W[i]
            Q = s * (Lm @ R[i].T)
            P = Q + t[i]
            if np.any(P[:, 2] <= 1e-6):
                return None
            nrm = P[:, :2] / P[:, 2:3]
            out.append((((nrm @ p.K2.T + p.c2) - p.obs[0]) * p.conf[0][:, None], Q, P))
        return out

    def energy(res, alpha, logs, W):
        e = sum(robust_loss(r, st.robust, st.robust_scale)[0] for r, _, _ in res)
        e += st.identity_prior * float(alpha @ alpha) + lam_s * (logs - logs0) ** 2
        e += st.weight_prior * sum(float(w @ w) for w in W)
        return e

    res = residuals(alpha, logs, R, t, W)
    if res is None:
        raise SolveError(f"{what}: initial pose puts the face behind the camera")
    E = energy(res, alpha, logs, W)
    lo = np.full(nvar, -np.inf)
    hi = np.full(nvar, np.inf)

    def linearize(state):
        alpha, logs, R, t, W, res = state
        s = np.exp(logs)
        J = np.zeros((n * 2 * L, nvar))
        rr = np.zeros(n * 2 * L)
        for i, (p, (r, Q, P)) in enumerate(zip(prepared, res)):
            iz = 1.0 / P[:, 2]
            Dn = np.zeros((L, 2, 3))
            Dn[:, 0, 0] = iz
            Dn[:, 1, 1] = iz
            Dn[:, :, 2] = -P[:, :2] * (iz * iz)[:, None]
            _, omega = robust_loss(r, st.robust, st.robust_scale)      # IRLS weights
            sq = np.sqrt(omega)
            Jp = np.einsum("ab,lbc->lac", p.K2, Dn) * (p.conf[0] * sq)[:, None, None]
            rows = slice(i * 2 * L, (i + 1) * 2 * L)
            J[rows, :K] = np.einsum("lai,lik->lak", Jp, s * np.einsum("ij,ljk->lik", R[i], Lid3)).reshape(-1, K)
            J[rows, K] = np.einsum("lai,li->la", Jp, Q).reshape(-1)
            c0 = K + 1 + i * nf
            J[rows, c0:c0 + 3] = _skew_cross(Q, Jp).reshape(-1, 3)
            J[rows, c0 + 3:c0 + 6] = Jp.reshape(-1, 3)
            J[rows, c0 + 6:c0 + nf] = np.einsum("lai,lib->lab", Jp, s * np.einsum("ij,ljb->lib", R[i], B3)
                                                ).reshape(-1, nb)
            rr[rows] = (r * sq[:, None]).reshape(-1)
        H = J.T @ J
        g = J.T @ rr
        H[np.diag_indices(K)] += st.identity_prior
        g[:K] += st.identity_prior * alpha
        H[K, K] += lam_s
        g[K] += lam_s * (logs - logs0)
        for i in range(n):
            c0 = K + 1 + i * nf + 6
            idx = np.arange(c0, c0 + nb)
            H[idx, idx] += st.weight_prior
            g[c0:c0 + nb] += st.weight_prior * W[i]
            lo[c0:c0 + nb] = -W[i]
            hi[c0:c0 + nb] = 1.0 - W[i]
        return H, g, lo, hi

    def propose(state, d):
        alpha, logs, R, t, W, _ = state
        a_new, ls_new = alpha + d[:K], logs + d[K]
        R_new, t_new, W_new = [], [], []
        for i in range(n):
            c0 = K + 1 + i * nf
            R_new.append(rotation_exp(d[c0:c0 + 3], method="rodrigues") @ R[i])
            t_new.append(t[i] + d[c0 + 3:c0 + 6])
            W_new.append(np.clip(W[i] + d[c0 + 6:c0 + nf], 0, 1))
        res_new = residuals(a_new, ls_new, R_new, t_new, W_new)
        if res_new is None:
            return None, None
        return (a_new, ls_new, R_new, t_new, W_new, res_new), energy(res_new, a_new, ls_new, W_new)

    # damping on every unknown (identity, scale and all frames' poses and weights)
    (alpha, logs, R, t, W, res), E = damped_gauss_newton((alpha, logs, R, t, W, res), E, linearize, propose,
                                                         iterations=st.identity_iterations, tries=8, damped=nvar,
                                                         stop=1e-10, qp_iter=100)
    residual = float(np.median([_landmark_residual(r, p.conf[0], st) for (r, _, _), p in zip(res, prepared)]))
    s = float(np.exp(logs))
    cam_poses = np.stack([_similarity(s, R[i], t[i]) for i in range(n)])
    return Identity(alpha=alpha, scale=s, residual=residual, frames=n, weights=np.stack(W), poses=cam_poses)


def _similarity(s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    M = np.eye(4)
    M[:3, :3] = s * R
    M[:3, 3] = t
    return M


def pose_world(camera, s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(4, 4) model→world similarity from the model→camera pose ``x = s R M + t``."""
    Rc, tc = camera.R, camera.t
    return _similarity(s, Rc.T @ R, Rc.T @ (t - tc))


# ---------------------------------------------------------------------- per-take tracking
def track(model: FaceModel, identity: Identity, landmarks: np.ndarray, camera,
          settings: TrackerSettings | None = None, *, what: str = "take") -> Track:
    """Track every frame of a take: rigid pose + expression weights, identity and scale fixed.

    Args:
        landmarks: (F, 68, 2) pixels of ``camera``; a frame whose landmarks are NaN (the detector
            found no face), that has fewer than ``settings.min_landmarks`` finite ones, or fewer
            than ``settings.min_mouth_landmarks`` of the 20 mouth landmarks (the mouth is not seen:
            its shape would be a guess) is marked untracked and keeps the previous frame's shape. A frame whose fit leaves a median landmark
            distance above ``settings.max_residual`` (percent of the inter-ocular distance) is retried
            from a fresh initial pose and marked untracked if it still fails.
    Raises:
        InputError when no frame at all can be tracked (nothing sensible to write).
    """
    import time

    st = settings or TrackerSettings()
    prep = prepare_landmarks(landmarks, camera, st, what=what)
    F = prep.obs.shape[0]
    nb = model.n_blendshapes
    fs = _FrameSolver(model, identity, st)
    base3 = identity.scale * fs.Lb
    pose = np.zeros((F, 4, 4))
    weights = np.zeros((F, nb))
    tracked = np.zeros(F, bool)
    residual = np.full(F, np.nan)
    reasons: dict[int, str] = {}
    t0 = time.perf_counter()
    # (BLAS runs on one thread in every liplab process: threads only spin on these ~100x80 problems)
    _track_loop(fs, prep, st, base3, camera, identity, pose, weights, tracked, residual, reasons)
    seconds = time.perf_counter() - t0
    if not tracked.any():
        why = sorted(set(reasons.values()))
        raise InputError(f"{what}: no frame could be tracked ({'; '.join(why)[:120]}); nothing written")
    # hold: untracked frames repeat the previous tracked frame (the first tracked one for leading frames)
    idx = np.where(tracked, np.arange(F), -1)
    idx = np.maximum.accumulate(idx)
    idx[idx < 0] = np.flatnonzero(tracked)[0]
    pose, weights = pose[idx], weights[idx]
    return Track(pose=pose, weights=weights, tracked=tracked, residual=residual, reasons=reasons, seconds=seconds)


def _track_loop(fs, prep, st, base3, camera, identity, pose, weights, tracked, residual, reasons) -> None:
    F = prep.obs.shape[0]
    nb = weights.shape[1]
    state = None            # (R, t, w) of the last tracked frame
    gap = True
    for f in range(F):
        if not prep.usable[f]:
            n_ok = int((prep.conf[f] > 0).sum())
            n_mouth = int((prep.conf[f, MOUTH] > 0).sum())
            reasons[f] = ("no face detected" if n_ok == 0 else f"only {n_ok} landmarks" if n_ok < st.min_landmarks
                          else f"mouth not visible (only {n_mouth} mouth landmarks)")
            gap = True
            continue
        obs, conf = prep.obs[f], prep.conf[f]
        result = None
        for attempt in range(2):
            if state is None or attempt == 1:
                init = _pnp(base3, obs, conf, prep.K2, prep.c2)
                if init is None:
                    break
                R, t = init
                w = np.zeros(nb) if state is None else state[2]
                w_prev = w
                n_iter, lam_t = st.first_iterations, (0.0 if state is None else st.temporal)
            else:
                R, t, w = state
                w_prev = w
                n_iter = st.first_iterations if gap else st.iterations
                lam_t = st.temporal
            try:
                R, t, w, _, r = fs.solve(R, t, w, w_prev, obs, conf, prep.K2, prep.c2, n_iter, lam_t)
            except SolveError:
                continue
            result = (R, t, w, r)
            if r <= st.max_residual:
                break
        if result is None or result[3] > st.max_residual:
            reasons[f] = ("no initial pose" if result is None
                          else f"landmark residual {result[3]:.1f}% of the inter-ocular distance")
            gap = True
            continue
        R, t, w, r = result
        state = (R, t, w)
        gap = False
        tracked[f] = True
        residual[f] = r
        pose[f] = pose_world(camera, identity.scale, R, t)
        weights[f] = w
