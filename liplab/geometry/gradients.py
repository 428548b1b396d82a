"""Deformation gradients and the 9-scalar correction layer (paper §4.2, ARCHITECTURE §5).

A triangle frame is ``F(t) = [v2-v1, v3-v1, n/sqrt(|n|)]`` (Sumner & Popović's fourth
vertex, scaled so the frame has the units of an edge); the deformation gradient of a
triangle from a rest mesh to a deformed mesh is ``G = F_def F_rest^-1``. The layer encodes
each ``G`` as 9 scalars: polar decomposition ``G = Q S`` (``Q`` a proper rotation, ``S``
symmetric), ``Q`` as its rotation vector (matrix log, 3 scalars) and the 6 unique entries
of ``S``: ``[rx, ry, rz, S00, S01, S02, S11, S12, S22]``. The identity encodes as
``[0,0,0, 1,0,0, 1,0, 1]`` (:data:`IDENTITY_LAYER`), so an all-identity layer means "no
correction".

Everything is vectorized over any leading axes (frames, triangles). Internally the 3x3
batches are processed "structure of arrays" (9 rows of N scalars), which keeps numpy's
element-wise kernels on contiguous memory: that is what makes encode/decode run at several
million triangles per second without compiled code.
"""

from __future__ import annotations

import numpy as np

from liplab.errors import InputError

__all__ = ["IDENTITY_LAYER", "identity_layer", "triangle_frames", "frame_inverses", "deformation_gradients",
           "polar", "rotation_log", "rotation_exp", "encode", "decode", "apply_layer"]

IDENTITY_LAYER = np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 1.0])
"""The 9 scalars of the identity gradient ("no correction")."""

# Relative threshold on sin^2 of a triangle's smallest angle proxy |n|^2 / (|e1|^2 |e2|^2) below
# which a rest frame is treated as degenerate (pseudo-inverse instead of inverse).
_DEGENERATE_SIN2 = 1e-14
# Polar: matrices whose normalized determinant det(G) / (|G|_F / sqrt 3)^3 is below this (reflected,
# singular or very ill-conditioned) go straight to the SVD fallback; Newton handles the rest.
_NEWTON_MIN_NDET = 1e-6
_NEWTON_MAX_ITER = 30
_NEWTON_TOL = 1e-15

_I = np.arange(3)
_TRANSPOSE = np.array([j * 3 + i for i in _I for j in _I])   # row-major 3x3 -> its transpose
_SYM_TO_FULL = np.array([0, 1, 2, 1, 3, 4, 2, 4, 5])         # 6 unique entries -> 9
_FULL_TO_SYM = np.array([0, 1, 2, 4, 5, 8])


def identity_layer(*shape: int) -> np.ndarray:
    """An all-identity layer of shape ``(*shape, 9)`` (e.g. ``identity_layer(B, T)``)."""
    return np.broadcast_to(IDENTITY_LAYER, (*shape, 9)).copy()


# --------------------------------------------------------------------------- frames and gradients

def triangle_frames(V, F) -> np.ndarray:
    """Triangle frames ``(..., T, 3, 3)``: columns ``[v2-v1, v3-v1, n/sqrt(|n|)]``.

    ``V`` is ``(n, 3)`` or batched ``(B, n, 3)`` (cm); ``n = (v2-v1) x (v3-v1)``. A zero-area
    triangle gets a zero third column (never NaN).
    """
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F)
    v1 = V[..., F[:, 0], :]
    e1 = V[..., F[:, 1], :] - v1
    e2 = V[..., F[:, 2], :] - v1
    n = np.cross(e1, e2)
    ln = np.sqrt(np.linalg.norm(n, axis=-1, keepdims=True))
    m = np.divide(n, ln, out=np.zeros_like(n), where=ln > 0)
    return np.stack([e1, e2, m], axis=-1)


def frame_inverses(frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverses ``(..., T, 3, 3)`` of triangle frames and a ``(..., T)`` degenerate flag.

    Uses the closed form ``F^-1 = [(e2 x m); (m x e1); (e1 x e2)] / det`` with ``det = |n|^1.5``.
    Degenerate frames (zero-area or needle triangles) get the Moore-Penrose pseudo-inverse
    instead, so one bad triangle never poisons a batch (``np.linalg.inv`` fails wholesale).
    """
    Fr = np.asarray(frames, dtype=np.float64)
    e1, e2, m = Fr[..., :, 0], Fr[..., :, 1], Fr[..., :, 2]
    n = np.cross(e1, e2)
    nn = np.einsum("...i,...i->...", n, n)
    scale = np.einsum("...i,...i->...", e1, e1) * np.einsum("...i,...i->...", e2, e2)
    degenerate = ~(nn > _DEGENERATE_SIN2 * scale) | ~(scale > 0)
    det = np.einsum("...i,...i->...", m, n)
    safe = np.where(degenerate, 1.0, det)[..., None]
    inv = np.stack([np.cross(e2, m), np.cross(m, e1), n], axis=-2) / safe[..., None]
    if degenerate.any():
        inv[degenerate] = np.linalg.pinv(Fr[degenerate])
    return inv, degenerate


def deformation_gradients(V_rest, V_def, F, *, return_degenerate: bool = False):
    """Per-triangle deformation gradients ``G = F_def F_rest^-1``, shape ``(..., T, 3, 3)``.

    ``V_rest`` and ``V_def`` are ``(n, 3)`` or ``(B, n, 3)`` and broadcast against each other
    (one rest mesh for many deformed frames, or frame-by-frame rests). Degenerate rest
    triangles use a pseudo-inverse; ``return_degenerate=True`` also returns their ``(..., T)``
    boolean flag so callers can report or exclude them.
    """
    Fr = triangle_frames(V_rest, F)
    Fd = triangle_frames(V_def, F)
    inv, degenerate = frame_inverses(Fr)
    G = Fd @ inv
    if return_degenerate:
        return G, degenerate
    return G


# --------------------------------------------------------------------------- SoA kernels (9 x N)

def _to_soa(A: np.ndarray) -> np.ndarray:
    """``(..., 3, 3)`` -> contiguous ``(9, N)``."""
    return np.ascontiguousarray(A.reshape(-1, 9).T)


def _from_soa(x: np.ndarray, lead: tuple) -> np.ndarray:
    return np.ascontiguousarray(x.T).reshape(*lead, 3, 3)


def _cofactors(x):
    """Cofactor rows of a 3x3 batch given as 9 rows (signs included): X^-T = C / det."""
    a, b, c, d, e, f, g, h, i = x
    return [e * i - f * h, f * g - d * i, d * h - e * g,
            c * h - b * i, a * i - c * g, b * g - a * h,
            b * f - c * e, c * d - a * f, a * e - b * d]


def _polar_svd(g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Robust polar (proper rotation + symmetric) of a ``(9, k)`` batch via SVD."""
    A = np.ascontiguousarray(g.T).reshape(-1, 3, 3)
    U, sig, Vt = np.linalg.svd(A)
    d = np.sign(np.linalg.det(U) * np.linalg.det(Vt))
    d[d == 0] = 1.0
    U[:, :, 2] *= d[:, None]  # flip the least singular direction: nearest *proper* rotation
    sig = sig.copy()
    sig[:, 2] *= d
    Q = U @ Vt
    S = np.einsum("nki,nk,nkj->nij", Vt, sig, Vt)
    return Q.reshape(-1, 9).T, S.reshape(-1, 9).T


def _polar_soa(g: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Polar decomposition of a ``(9, N)`` batch: returns ``(q (9, N), s (6, N), used_fallback)``.

    Scaled Newton iteration ``X <- (gX + X^-T / g) / 2`` with determinant scaling
    ``g = det(X)^(-1/3)`` (Higham 1986), quadratically convergent to the orthogonal polar
    factor, which is a *proper* rotation whenever det G > 0. After the first step every
    singular value of the iterate is >= 1 (``(a + 1/a)/2 >= 1``), so ``det(X) - 1`` bounds the
    distance to convergence at no extra cost; once it is below 1e-8 one more plain step
    lands within rounding (quadratic convergence) and the column retires. Reflected
    (det <= 0), singular or very ill-conditioned matrices, and any column that fails to
    converge, go to the SVD fallback, which returns the nearest proper rotation and a
    symmetric (possibly indefinite) S with G = Q S.
    """
    N = g.shape[1]
    q = np.empty_like(g)
    c = _cofactors(g)
    det = g[0] * c[0] + g[1] * c[1] + g[2] * c[2]
    fro = np.sqrt(np.einsum("in,in->n", g, g))
    ndet = det / np.maximum((fro * (1.0 / np.sqrt(3.0))) ** 3, 1e-300)
    fallback = ~(ndet > _NEWTON_MIN_NDET)
    if fallback.any():
        active = np.flatnonzero(~fallback)
        x = [gk[active] for gk in g]
        c = [ck[active] for ck in c]
        det = det[active]
    else:
        active = None  # all columns, no gathers
        x = list(g)
    for it in range(_NEWTON_MAX_ITER):
        n_act = N if active is None else active.size
        if n_act == 0:
            break
        if it > 0:
            c = _cofactors(x)
            det = x[0] * c[0] + x[1] * c[1] + x[2] * c[2]
            near = det - 1.0 <= 1e-8
            if near.all():  # one plain Newton step from here is converged to rounding
                inv = 0.5 / det
                x = [0.5 * xk + inv * ck for xk, ck in zip(x, c)]
                if active is None:
                    q[:] = x
                else:
                    q[:, active] = x
                active = np.zeros(0, dtype=np.int64)
                break
            gam = np.where(near, 1.0, 1.0 / np.cbrt(det))
        else:
            near = None
            gam = 1.0 / np.cbrt(det)
        h = 0.5 * gam
        hc = 0.5 / (gam * det)
        x = [h * xk + hc * ck for xk, ck in zip(x, c)]
        if near is not None and near.sum() * 2 > n_act:
            # Most columns are done: retire the converged ones (their step was a plain one) and
            # iterate on the stragglers only.
            if active is None:
                active = np.arange(N)
            q[:, active[near]] = [xk[near] for xk in x]
            keep = ~near
            active = active[keep]
            x = [xk[keep] for xk in x]
    if active is not None and active.size:  # did not converge: hand over to SVD
        fallback[active] = True
    s = np.empty((6, N))
    ok = ~fallback
    all_ok = bool(ok.all())
    qo, go = (q, g) if all_ok else (q[:, ok], g[:, ok])

    def qtg(i, j):  # (Q^T G)_ij = sum_k Q_ki G_kj
        return qo[i] * go[j] + qo[3 + i] * go[3 + j] + qo[6 + i] * go[6 + j]

    if qo.shape[1]:
        # S = Q^T G, symmetrized (it is symmetric up to rounding); only the 6 unique entries.
        rows = [qtg(0, 0), 0.5 * (qtg(0, 1) + qtg(1, 0)), 0.5 * (qtg(0, 2) + qtg(2, 0)),
                qtg(1, 1), 0.5 * (qtg(1, 2) + qtg(2, 1)), qtg(2, 2)]
        if all_ok:
            s[:] = rows
        else:
            s[:, ok] = rows
    if fallback.any():
        qf, sf = _polar_svd(g[:, fallback])
        q[:, fallback] = qf
        s[:, fallback] = 0.5 * (sf + sf[_TRANSPOSE])[_FULL_TO_SYM]
    return q, s, fallback


def _log_soa(q) -> np.ndarray:
    """Rotation vectors ``(3, N)`` of rotation matrices given as 9 rows (Shepperd's method).

    With ``q = (w, x, y, z)`` the unit quaternion, ``K = 4 q q^T`` is linear in the matrix
    entries and its column j is ``4 q_j q``. The w-column is used wherever its pivot
    ``1 + trace = 4 w^2`` is not small (angles up to ~150 degrees); elsewhere, near pi, the
    column of the largest pivot (Shepperd), so every angle up to and including pi is accurate
    (the trace formula of the matrix log is singular there).
    """
    q0, q1, q2, q3, q4, q5, q6, q7, q8 = q
    tr = q0 + q4 + q8
    w = 1.0 + tr
    vx, vy, vz = q7 - q5, q2 - q6, q3 - q1
    hard = np.flatnonzero(w < 0.25)   # max pivot >= 1 always (pivots sum to 4): loss <= 4x
    if hard.size:
        h = [qk[hard] for qk in q]
        t = tr[hard]
        d0, d1, d2, d3 = 1.0 + t, 1.0 + 2.0 * h[0] - t, 1.0 + 2.0 * h[4] - t, 1.0 + 2.0 * h[8] - t
        k01, k02, k03 = h[7] - h[5], h[2] - h[6], h[3] - h[1]
        k12, k13, k23 = h[1] + h[3], h[2] + h[6], h[5] + h[7]
        j = np.argmax(np.stack([d0, d1, d2, d3]), axis=0)
        w[hard] = np.choose(j, [d0, k01, k02, k03])
        vx[hard] = np.choose(j, [k01, d1, k12, k13])
        vy[hard] = np.choose(j, [k02, k12, d2, k23])
        vz[hard] = np.choose(j, [k03, k13, k23, d3])
        # Fix the sign so w >= 0 (angle in [0, pi]); the common scale drops out below.
        flip = hard[w[hard] < 0]
        w[flip], vx[flip], vy[flip], vz[flip] = -w[flip], -vx[flip], -vy[flip], -vz[flip]
    sv = np.sqrt(vx * vx + vy * vy + vz * vz)
    # angle = 2 atan2(|v|, w); rotvec = angle v/|v|. For tiny |v|, atan2(s, w)/s -> 1/w (error O(s^2)).
    small = sv <= 1e-8 * w
    f = 2.0 * np.where(small, 1.0 / np.where(small, w, 1.0), np.arctan2(sv, w) / np.where(small, 1.0, sv))
    return np.stack([vx * f, vy * f, vz * f])


# Taylor coefficients of sin(x)/x in u = x^2: sum_k (-1)^k u^k / (2k+1)!, k = 0..10. On x <= 1.25
# (rotation angles <= 2.5 rad) the truncation error is below 1e-18: exact to rounding, and cheaper
# than numpy's float64 sin/cos (which are not vectorized in every build).
_SINC_COEF = [(-1.0) ** k / float(np.prod(np.arange(1, 2 * k + 2))) for k in range(11)]
_EXP_SERIES_MAX_TH2 = 2.5 ** 2


def _exp_soa(r) -> np.ndarray:
    """Rotation matrices ``(9, N)`` from rotation vectors ``(3, N)`` (Rodrigues).

    Half-angle form: with ``h = sin(th/2)/th`` and ``c = cos(th/2)``, ``sin(th)/th = 2hc`` and
    ``(1 - cos th)/th^2 = 2h^2`` (no cancellation at any angle, ``h -> 1/2`` at 0). ``h`` comes
    from a power series in ``th^2`` and ``c = sqrt(1 - h^2 th^2)`` for angles up to 2.5 rad (no
    square root of ``th^2``, no special case at 0); larger angles use ``sin``/``cos`` directly.
    """
    x, y, z = r
    th2 = x * x + y * y + z * z
    u = 0.25 * th2
    h = np.full_like(th2, _SINC_COEF[-1])
    for ck in _SINC_COEF[-2::-1]:
        h *= u
        h += ck
    h *= 0.5
    s2 = h * h * th2                          # sin^2(th/2)
    c = np.sqrt(np.maximum(1.0 - s2, 0.0))
    big = np.flatnonzero(th2 > _EXP_SERIES_MAX_TH2)
    if big.size:
        thb = np.sqrt(th2[big])
        sb, cb = np.sin(0.5 * thb), np.cos(0.5 * thb)
        h[big] = sb / thb
        c[big] = cb
        s2[big] = sb * sb
    a = 2.0 * h * c
    b = 2.0 * h * h
    cth = 1.0 - 2.0 * s2
    bx, by, bz = b * x, b * y, b * z
    ax, ay, az = a * x, a * y, a * z
    bxy, bxz, byz = bx * y, bx * z, by * z
    R = np.empty((9, th2.shape[0]), dtype=th2.dtype)
    R[0] = cth + bx * x
    R[1] = bxy - az
    R[2] = bxz + ay
    R[3] = bxy + az
    R[4] = cth + by * y
    R[5] = byz - ax
    R[6] = bxz - ay
    R[7] = byz + ax
    R[8] = cth + bz * z
    return R


def _mul_soa(A, B) -> np.ndarray:
    """Matrix product of two 3x3 batches given as 9 rows each; returns ``(9, N)``."""
    out = np.empty((9, len(A[0])))
    for i in range(3):
        a0, a1, a2 = A[3 * i], A[3 * i + 1], A[3 * i + 2]
        for j in range(3):
            out[3 * i + j] = a0 * B[j] + a1 * B[3 + j] + a2 * B[6 + j]
    return out


def _decode_soa(y: np.ndarray) -> np.ndarray:
    """``(9, N)`` layer rows -> ``(9, N)`` gradients."""
    s00, s01, s02, s11, s12, s22 = y[3:]
    return _mul_soa(_exp_soa(y[:3]), [s00, s01, s02, s01, s11, s12, s02, s12, s22])


# --------------------------------------------------------------------------- public API

def polar(G, *, return_fallback: bool = False):
    """Polar decomposition ``G = Q S`` of ``(..., 3, 3)`` matrices: ``Q`` proper rotation, ``S`` symmetric.

    For det G > 0 this is the classical polar decomposition (S positive definite, agrees with
    ``scipy.linalg.polar``). For reflected matrices (det G < 0) ``Q`` is the nearest proper
    rotation and ``S = Q^T G`` is symmetric with one negative eigenvalue; singular matrices
    also decompose exactly (``G == Q @ S``). ``return_fallback=True`` additionally returns
    the ``(...)`` flag of matrices that needed the SVD path.
    """
    G = np.asarray(G, dtype=np.float64)
    if G.shape[-2:] != (3, 3):
        raise InputError(f"polar: expected (..., 3, 3) matrices, got {G.shape}")
    if not np.isfinite(G).all():
        raise InputError(f"polar: {int((~np.isfinite(G)).reshape(-1, 9).any(1).sum())} matrices contain NaN or Inf")
    lead = G.shape[:-2]
    if G.size == 0:
        Q, S = np.zeros_like(G), np.zeros_like(G)
        fb = np.zeros(lead, dtype=bool)
    else:
        q, s, fb = _polar_soa(_to_soa(G))
        Q, S, fb = _from_soa(q, lead), _from_soa(s[_SYM_TO_FULL], lead), fb.reshape(lead)
    return (Q, S, fb) if return_fallback else (Q, S)


def rotation_log(Q) -> np.ndarray:
    """Rotation vectors ``(..., 3)`` (axis x angle, angle in [0, pi]) of rotations ``(..., 3, 3)``.

    At exactly pi both ``r`` and ``-r`` are valid; either may be returned.
    """
    Q = np.asarray(Q, dtype=np.float64)
    if Q.shape[-2:] != (3, 3):
        raise InputError(f"rotation_log: expected (..., 3, 3) matrices, got {Q.shape}")
    if not np.isfinite(Q).all():
        raise InputError("rotation_log: matrices contain NaN or Inf")
    lead = Q.shape[:-2]
    if Q.size == 0:
        return np.zeros((*lead, 3))
    return np.ascontiguousarray(_log_soa(_to_soa(Q)).T).reshape(*lead, 3)


def rotation_exp(r, *, method: str = "series") -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` from rotation vectors ``(..., 3)`` (axis x angle, radians).

    ``method="series"`` (default): the half-angle form with a power series (:func:`_exp_soa`, the kernel
    :func:`decode` uses): vectorized, no cancellation at any angle. ``method="rodrigues"``: the textbook
    ``I + sin(th)/th K + (1 - cos th)/th^2 K^2`` (second-order Taylor below 1e-8 rad), one vector at a
    time: the arithmetic the tracker's Gauss-Newton steps have always used, kept so that tracked poses
    stay bitwise identical. The two agree to a few units in the last place (1e-15).
    """
    r = np.asarray(r, dtype=np.float64)
    if r.shape[-1:] != (3,):
        raise InputError(f"rotation_exp: expected (..., 3) rotation vectors, got {r.shape}")
    if not np.isfinite(r).all():
        raise InputError("rotation_exp: rotation vectors contain NaN or Inf")
    lead = r.shape[:-1]
    if r.size == 0:
        return np.zeros((*lead, 3, 3))
    if method == "series":
        return _from_soa(_exp_soa(np.ascontiguousarray(r.reshape(-1, 3).T)), lead)
    if method == "rodrigues":
        if r.ndim == 1:
            return _rodrigues(r)
        return np.stack([_rodrigues(v) for v in r.reshape(-1, 3)]).reshape(*lead, 3, 3)
    raise InputError(f"rotation_exp: unknown method {method!r}: use series or rodrigues")


def _rodrigues(theta: np.ndarray) -> np.ndarray:
    """(3, 3) rotation of one rotation vector (3,): Rodrigues' formula, exactly these operations (see
    :func:`rotation_exp`; Python-float ``th ** 2`` is not always numpy's ``th * th`` in the last bit)."""
    th = float(np.sqrt(theta @ theta))
    Kx = np.array([[0.0, -theta[2], theta[1]], [theta[2], 0.0, -theta[0]], [-theta[1], theta[0], 0.0]])
    if th < 1e-8:
        return np.eye(3) + Kx + 0.5 * Kx @ Kx
    return np.eye(3) + (np.sin(th) / th) * Kx + ((1 - np.cos(th)) / th ** 2) * (Kx @ Kx)


def encode(G) -> np.ndarray:
    """9-scalar encoding ``(..., 9)`` of gradients ``(..., 3, 3)``: ``[rotvec(3), S00,S01,S02,S11,S12,S22]``.

    ``decode(encode(G)) == G`` to rounding for every non-singular G (reflections included,
    via the indefinite-S convention of :func:`polar`).
    """
    G = np.asarray(G, dtype=np.float64)
    if G.shape[-2:] != (3, 3):
        raise InputError(f"encode: expected (..., 3, 3) gradients, got {G.shape}")
    if not np.isfinite(G).all():
        raise InputError(f"encode: {int((~np.isfinite(G)).reshape(-1, 9).any(1).sum())} gradients contain NaN or Inf")
    lead = G.shape[:-2]
    if G.size == 0:
        return np.zeros((*lead, 9))
    q, s, _ = _polar_soa(_to_soa(G))
    y = np.empty((9, q.shape[1]))
    y[:3] = _log_soa(q)
    y[3:] = s
    return np.ascontiguousarray(y.T).reshape(*lead, 9)


def _check_layer(y, what: str = "decode") -> np.ndarray:
    y = np.asarray(y, dtype=np.float64)
    if y.shape[-1:] != (9,):
        raise InputError(f"{what}: a correction layer must have shape (..., 9), got {y.shape}")
    if not np.isfinite(y.sum()) and not np.isfinite(y).all():   # sum: cheap NaN/Inf screen
        bad = np.argwhere(~np.isfinite(y).all(axis=-1))
        raise InputError(f"{what}: layer has {len(bad)} triangle(s) with NaN or Inf (first at index {tuple(bad[0])})")
    return y


def decode(y) -> np.ndarray:
    """Gradients ``(..., 3, 3)`` from 9-scalar layers ``(..., 9)``: ``G = exp(rotvec) S``."""
    y = _check_layer(y)
    lead = y.shape[:-1]
    if y.size == 0:
        return np.zeros((*lead, 3, 3))
    return _from_soa(_decode_soa(np.ascontiguousarray(y.reshape(-1, 9).T)), lead)


def apply_layer(y, vectors) -> np.ndarray:
    """``decode(y) @ v`` for vectors ``(..., k, 3)`` per layer entry ``(..., 9)``, without forming G.

    Used by the reconstruction to map each triangle's edge vectors through its correction
    gradient; ``y`` has shape ``(..., 9)`` and ``vectors`` shape ``(..., k, 3)`` with the same
    leading shape.
    """
    y = _check_layer(y, "apply_layer")
    v = np.asarray(vectors, dtype=np.float64)
    lead = y.shape[:-1]
    k = v.shape[-2]
    ys = np.ascontiguousarray(y.reshape(-1, 9).T)
    R = _exp_soa(ys[:3]).reshape(3, 3, -1)
    S = ys[3:][_SYM_TO_FULL].reshape(3, 3, -1)
    vs = np.ascontiguousarray(v.reshape(-1, k, 3).transpose(2, 1, 0))  # (3, k, N)
    # w = S v, then R w (vectors broadcast over k)
    w = S[:, 0, None] * vs[0, None] + S[:, 1, None] * vs[1, None] + S[:, 2, None] * vs[2, None]
    u = R[:, 0, None] * w[0, None] + R[:, 1, None] * w[1, None] + R[:, 2, None] * w[2, None]
    return np.ascontiguousarray(u.transpose(2, 1, 0)).reshape(*lead, k, 3)
