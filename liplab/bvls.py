"""Bounded-variable least squares, bit for bit ``scipy.optimize.lsq_linear(A, b, bounds, method="bvls").x``.

liplab solves many small bounded problems ``min |A x - b|²``, ``lb <= x <= ub`` (75 blendshape
weights per frame on a K x K triangular factor: the representational floor, the Contour baseline,
adopting tracked weights). SciPy's BVLS is a Python loop of ~50-75 iterations around one LAPACK
least-squares solve each, and on these problems most of its time is interpreter overhead
(the result object, per-iteration norms it only prints when verbose, an extra residual and gradient
per initialization step, ``np.linalg.lstsq``'s argument checks).

:func:`bvls` is the same algorithm (SciPy 1.11-1.17 ``scipy/optimize/_lsq/bvls.py``, entered the way
``lsq_linear`` enters it) with the same floating-point operations in the same order — the same
``lstsq`` (LAPACK ``gelsd``, through NumPy's own gufunc), matrix-vector products and comparisons —
and none of the bookkeeping. Every free set, every step and the returned ``x`` are therefore
identical to SciPy's, including on rank-deficient factors (the minimum-norm solves decide the path)
and when SciPy stops at its iteration limit. ``tests/test_bvls.py`` checks this bitwise against
the installed SciPy; ``liplab bench evaluation`` times both.
"""

from __future__ import annotations

import numpy as np

try:                       # the gufunc behind np.linalg.lstsq: the same LAPACK call without the checks
    from numpy.linalg import _umath_linalg as _ul

    _GUFUNC = _ul.lstsq
except (ImportError, AttributeError):  # pragma: no cover - other NumPy layouts: the public function
    _GUFUNC = None


_EPS = float(np.finfo(np.float64).eps)


def _lstsq(A: np.ndarray, b: np.ndarray, rcond: float | None) -> np.ndarray:
    """``np.linalg.lstsq(A, b, rcond)[0]`` for float64 2-D ``A`` and 1-D ``b`` (same LAPACK call)."""
    if rcond is None:                          # NumPy's default: eps * max(m, n) of this A
        rcond = _EPS * max(A.shape)
    if _GUFUNC is None:
        return np.linalg.lstsq(A, b, rcond=rcond)[0]
    x = _GUFUNC(A, b[:, None], rcond, signature="ddd->ddid")[0]
    return x[:, 0].copy()


def _kkt(g: np.ndarray, on_bound: np.ndarray) -> float:
    g_kkt = g * on_bound
    free = on_bound == 0
    g_kkt[free] = np.abs(g[free])
    return np.max(g_kkt)


def bvls(A, b, lb=0.0, ub=1.0, *, tol: float = 1e-10, max_iter: int | None = None) -> np.ndarray:
    """``scipy.optimize.lsq_linear(A, b, bounds=(lb, ub), method="bvls", tol=tol, max_iter=max_iter).x``.

    ``A`` (m, n) float64, ``b`` (m,), ``lb``/``ub`` scalars or (n,) with ``lb < ub``. Returns a new
    (n,) array. No argument checking beyond NumPy's own (the callers pass well-formed problems).
    """
    A = np.asarray(A, np.float64)
    b = np.asarray(b, np.float64)
    if A.ndim != 2 or b.shape != (A.shape[0],):
        raise ValueError(f"bvls: A must be (m, n) and b (m,), got {A.shape} and {b.shape}")
    n = A.shape[1]
    lb = np.broadcast_to(np.asarray(lb, np.float64), (n,)).copy()   # prepare_bounds: float arrays (n,)
    ub = np.broadcast_to(np.asarray(ub, np.float64), (n,)).copy()
    with np.errstate(invalid="ignore", over="ignore", divide="ignore", under="ignore"):
        # lsq_linear(method="bvls"): the unbounded solution, returned as is when it is feasible
        x_lsq = _lstsq(A, b, -1)
        if np.all((x_lsq >= lb) & (x_lsq <= ub)):
            return x_lsq
        return _bvls(A, b, x_lsq, lb, ub, tol, max_iter)


def _bvls(A, b, x_lsq, lb, ub, tol, max_iter, rcond=None):
    # scipy.optimize._lsq.bvls.bvls, operation for operation (minus what only verbose output used)
    n = A.shape[1]
    x = x_lsq.copy()
    on_bound = np.zeros(n)

    mask = x <= lb
    x[mask] = lb[mask]
    on_bound[mask] = -1

    mask = x >= ub
    x[mask] = ub[mask]
    on_bound[mask] = 1

    free_set = on_bound == 0
    active_set = ~free_set
    free_set, = np.nonzero(free_set)

    iteration = 0
    # initialization loop: least squares on the free variables until that solution is feasible
    while free_set.size > 0:
        iteration += 1
        A_free = A[:, free_set]
        b_free = b - A.dot(x * active_set)
        z = _lstsq(A_free, b_free, rcond)

        lbv = z < lb[free_set]
        ubv = z > ub[free_set]
        v = lbv | ubv

        if np.any(lbv):
            ind = free_set[lbv]
            x[ind] = lb[ind]
            active_set[ind] = True
            on_bound[ind] = -1

        if np.any(ubv):
            ind = free_set[ubv]
            x[ind] = ub[ind]
            active_set[ind] = True
            on_bound[ind] = 1

        ind = free_set[~v]
        x[ind] = z[~v]

        if np.any(v):
            free_set = free_set[~v]
        else:
            break
    # SciPy recomputes the residual, cost and gradient after every initialization step; only the
    # last ones are used, and they are a function of the final x alone
    r = A.dot(x) - b
    cost = 0.5 * np.dot(r, r)
    g = A.T.dot(r)

    if max_iter is None:
        max_iter = n
    max_iter += iteration

    termination_status = None
    optimality = _kkt(g, on_bound)
    for iteration in range(iteration, max_iter):      # BVLS loop A
        if optimality < tol:
            termination_status = 1
        if termination_status is not None:
            break

        move_to_free = np.argmax(g * on_bound)
        on_bound[move_to_free] = 0

        while True:                                    # BVLS loop B
            free_set = on_bound == 0
            active_set = ~free_set
            free_set, = np.nonzero(free_set)

            x_free = x[free_set]
            lb_free = lb[free_set]
            ub_free = ub[free_set]

            A_free = A[:, free_set]
            b_free = b - A.dot(x * active_set)
            z = _lstsq(A_free, b_free, rcond)

            lbv, = np.nonzero(z < lb_free)
            ubv, = np.nonzero(z > ub_free)
            v = np.hstack((lbv, ubv))

            if v.size > 0:
                alphas = np.hstack((lb_free[lbv] - x_free[lbv], ub_free[ubv] - x_free[ubv])) / (z[v] - x_free[v])
                i = np.argmin(alphas)
                i_free = v[i]
                alpha = alphas[i]

                x_free *= 1 - alpha
                x_free += alpha * z
                x[free_set] = x_free

                if i < lbv.size:
                    on_bound[free_set[i_free]] = -1
                else:
                    on_bound[free_set[i_free]] = 1
            else:
                x[free_set] = z
                break

        r = A.dot(x) - b
        cost_new = 0.5 * np.dot(r, r)
        cost_change = cost - cost_new
        if cost_change < tol * cost:
            termination_status = 2
        cost = cost_new

        g = A.T.dot(r)
        optimality = _kkt(g, on_bound)
    return x
