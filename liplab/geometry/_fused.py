"""Compiled kernels of :class:`liplab.geometry.transfer.Reconstructor` (numba, imported lazily).

Why compiled: the per-triangle work of a reconstruction (decode ``G = exp(r) S``, map the frame's
two edges, scatter the area-weighted edge corrections to the triangle's vertices) is ~200 flops on
~100 bytes. As numpy passes it costs ~130 array sweeps per triangle-frame (1.3 ms per frame at
T = 10,000, measured); fused in one loop it runs at the flop rate (~0.1 ms per frame per core).

Determinism: every kernel works on one frame at a time and sums in a fixed (triangle, corner)
order, with no fast-math (no reassociation, no FMA contraction). A frame's output therefore does
not depend on which other frames share the call, on how a caller's thread pool splits the batch,
or on the thread count. The kernels release the GIL (``nogil``) so that Python threads run them
on several cores; they never start threads themselves (numba's ``parallel=True`` would bring a
threading layer that aborts on concurrent calls from two Python threads).
"""

from __future__ import annotations

import math

import numba
import numpy as np

_JIT = dict(nogil=True, cache=True, fastmath=False, error_model="numpy", boundscheck=False)

# Half-angle Rodrigues (see liplab.geometry.gradients._exp_soa): h = sin(th/2)/th, c = cos(th/2).
# Below th^2 = 1/16 both come from their Taylor series in u = th^2/4, truncated after u^5 (next
# terms below 1e-19 relative: exact to rounding), evaluated by Estrin's scheme: the decode is
# latency-bound, and Estrin's dependency chain is 3 multiply-adds deep instead of Horner's 6 (and
# no square root). Above th^2 = 1/16, sin and cos directly.
_SERIES_MAX_TH2 = 0.0625
_H = tuple(0.5 * (-1.0) ** k / math.factorial(2 * k + 1) for k in range(6))
_C = tuple((-1.0) ** k / math.factorial(2 * k) for k in range(6))
_H0, _H1, _H2, _H3, _H4, _H5 = _H
_C0, _C1, _C2, _C3, _C4, _C5 = _C


@numba.njit(**_JIT)
def _half_angle(th2):
    if th2 < _SERIES_MAX_TH2:
        u = 0.25 * th2
        u2 = u * u
        u4 = u2 * u2
        h = (_H0 + _H1 * u) + u2 * (_H2 + _H3 * u) + u4 * (_H4 + _H5 * u)
        c = (_C0 + _C1 * u) + u2 * (_C2 + _C3 * u) + u4 * (_C4 + _C5 * u)
        return h, c
    th = math.sqrt(th2)
    return math.sin(0.5 * th) / th, math.cos(0.5 * th)


@numba.njit(**_JIT)
def rhs_frames(C, cstep, y, ystep, Ainv, astep, posed, fv, fr, coef, round32, b0, b1, out, acc):
    """Right-hand sides of frames ``b0 .. b1-1`` into ``out[:, 3b:3b+3]``; returns False on a
    non-finite value.

    C (Bc, n, 3) float64 frames (world if ``posed``); y (By, T_m, 9) float32/64 layers; Ainv (Ba, 3, 3)
    world -> canonical linear maps (read only if ``posed``); ``cstep``/``ystep``/``astep`` are 0 to
    broadcast one C / layer / pose over the frames, else 1. fv (T_m, 3) vertex ids, fr (T_m, 3) the same
    vertices as indices of the free unknowns, coef (T_m, 3, 2) ``a_t (alpha_k, beta_k)``. out
    (n_free, 3 B) float64, columns (frame, xyz); acc (n_free, 3) float64 scratch of this call.
    ``round32`` rounds the mapped edge differences to float32 (precision="float32").
    """
    Tm = fv.shape[0]
    nf = out.shape[0]
    ok = True
    for b in range(b0, b1):
        cb, yb, ab = b * cstep, b * ystep, b * astep
        acc[:, :] = 0.0
        for t in range(Tm):
            i0, i1, i2 = fv[t, 0], fv[t, 1], fv[t, 2]
            e1x = C[cb, i1, 0] - C[cb, i0, 0]
            e1y = C[cb, i1, 1] - C[cb, i0, 1]
            e1z = C[cb, i1, 2] - C[cb, i0, 2]
            e2x = C[cb, i2, 0] - C[cb, i0, 0]
            e2y = C[cb, i2, 1] - C[cb, i0, 1]
            e2z = C[cb, i2, 2] - C[cb, i0, 2]
            if posed:  # the layer acts in the canonical frame: map the world edges there
                a = Ainv[ab]
                e1x, e1y, e1z = (a[0, 0] * e1x + a[0, 1] * e1y + a[0, 2] * e1z,
                                 a[1, 0] * e1x + a[1, 1] * e1y + a[1, 2] * e1z,
                                 a[2, 0] * e1x + a[2, 1] * e1y + a[2, 2] * e1z)
                e2x, e2y, e2z = (a[0, 0] * e2x + a[0, 1] * e2y + a[0, 2] * e2z,
                                 a[1, 0] * e2x + a[1, 1] * e2y + a[1, 2] * e2z,
                                 a[2, 0] * e2x + a[2, 1] * e2y + a[2, 2] * e2z)
            rx = np.float64(y[yb, t, 0])
            ry = np.float64(y[yb, t, 1])
            rz = np.float64(y[yb, t, 2])
            s00 = np.float64(y[yb, t, 3])
            s01 = np.float64(y[yb, t, 4])
            s02 = np.float64(y[yb, t, 5])
            s11 = np.float64(y[yb, t, 6])
            s12 = np.float64(y[yb, t, 7])
            s22 = np.float64(y[yb, t, 8])
            th2 = rx * rx + ry * ry + rz * rz
            h, c = _half_angle(th2)
            sa = 2.0 * h * c            # sin(th)/th
            sb = 2.0 * h * h            # (1 - cos th)/th^2
            cth = 1.0 - sb * th2        # cos th
            # R = cth I + sb r r^T + sa [r]x, applied to w = S e; the difference R w - e is the correction.
            w0 = s00 * e1x + s01 * e1y + s02 * e1z
            w1 = s01 * e1x + s11 * e1y + s12 * e1z
            w2 = s02 * e1x + s12 * e1y + s22 * e1z
            rw = sb * (rx * w0 + ry * w1 + rz * w2)
            m1x = cth * w0 + rw * rx + sa * (ry * w2 - rz * w1) - e1x
            m1y = cth * w1 + rw * ry + sa * (rz * w0 - rx * w2) - e1y
            m1z = cth * w2 + rw * rz + sa * (rx * w1 - ry * w0) - e1z
            w0 = s00 * e2x + s01 * e2y + s02 * e2z
            w1 = s01 * e2x + s11 * e2y + s12 * e2z
            w2 = s02 * e2x + s12 * e2y + s22 * e2z
            rw = sb * (rx * w0 + ry * w1 + rz * w2)
            m2x = cth * w0 + rw * rx + sa * (ry * w2 - rz * w1) - e2x
            m2y = cth * w1 + rw * ry + sa * (rz * w0 - rx * w2) - e2y
            m2z = cth * w2 + rw * rz + sa * (rx * w1 - ry * w0) - e2z
            if round32:
                m1x, m1y, m1z = np.float64(np.float32(m1x)), np.float64(np.float32(m1y)), np.float64(np.float32(m1z))
                m2x, m2y, m2z = np.float64(np.float32(m2x)), np.float64(np.float32(m2y)), np.float64(np.float32(m2z))
            for k in range(3):
                v = fr[t, k]
                ca, cb2 = coef[t, k, 0], coef[t, k, 1]
                acc[v, 0] += ca * m1x + cb2 * m2x
                acc[v, 1] += ca * m1y + cb2 * m2y
                acc[v, 2] += ca * m1z + cb2 * m2z
        s = 0.0
        for v in range(nf):
            for k in range(3):
                x = acc[v, k]
                s += x
                out[v, 3 * b + k] = x
        if not math.isfinite(s):
            ok = False
    return ok


@numba.njit(**_JIT)
def add_displacements(C, cstep, d, A, astep, posed, free_ids, b0, b1, X):
    """``X[b] = C[b]`` with the solved displacement added at the free vertices (mapped to world by
    ``A[b]`` if ``posed``), frames ``b0 .. b1-1``. d (n_free, 3 B), columns (frame, xyz)."""
    n = X.shape[1]
    for b in range(b0, b1):
        cb, ab = b * cstep, b * astep
        for i in range(n):
            X[b, i, 0] = C[cb, i, 0]
            X[b, i, 1] = C[cb, i, 1]
            X[b, i, 2] = C[cb, i, 2]
        for j in range(free_ids.shape[0]):
            v = free_ids[j]
            dx, dy, dz = d[j, 3 * b], d[j, 3 * b + 1], d[j, 3 * b + 2]
            if posed:
                a = A[ab]
                dx, dy, dz = (a[0, 0] * dx + a[0, 1] * dy + a[0, 2] * dz,
                              a[1, 0] * dx + a[1, 1] * dy + a[1, 2] * dz,
                              a[2, 0] * dx + a[2, 1] * dy + a[2, 2] * dz)
            X[b, v, 0] += dx
            X[b, v, 1] += dy
            X[b, v, 2] += dz


# Right-hand-side columns per triangular-solve pass: one cache line per row, the row's 8 running
# sums in registers; a tail of at most 4 columns (one frame has 3) takes the 4-column variant,
# which costs half as much. Numba leaves LLVM's SLP vectorizer off, so this is scalar code
# (measured 2.8 ns per factor entry and 8-column pass; per column the same with 16 columns).
# Both variants do the same operations per column in the same order: a column's result does not
# depend on the variant.
LANES = 8


@numba.njit(**_JIT)
def _substitute8(Lp, Li, Lx, Up, Ui, Ux, inv_diag, w):
    """Forward then backward substitution on the 8 columns of w (n, 8), rows held in registers."""
    n = w.shape[0]
    for i in range(n):                      # forward: L y = P b
        a0, a1, a2, a3, a4, a5, a6, a7 = w[i, 0], w[i, 1], w[i, 2], w[i, 3], w[i, 4], w[i, 5], w[i, 6], w[i, 7]
        for p in range(Lp[i], Lp[i + 1]):
            j = Li[p]
            l = Lx[p]
            a0 -= l * w[j, 0]
            a1 -= l * w[j, 1]
            a2 -= l * w[j, 2]
            a3 -= l * w[j, 3]
            a4 -= l * w[j, 4]
            a5 -= l * w[j, 5]
            a6 -= l * w[j, 6]
            a7 -= l * w[j, 7]
        w[i, 0], w[i, 1], w[i, 2], w[i, 3], w[i, 4], w[i, 5], w[i, 6], w[i, 7] = a0, a1, a2, a3, a4, a5, a6, a7
    for i in range(n - 1, -1, -1):          # backward: U z = y
        a0, a1, a2, a3, a4, a5, a6, a7 = w[i, 0], w[i, 1], w[i, 2], w[i, 3], w[i, 4], w[i, 5], w[i, 6], w[i, 7]
        for p in range(Up[i], Up[i + 1]):
            j = Ui[p]
            u = Ux[p]
            a0 -= u * w[j, 0]
            a1 -= u * w[j, 1]
            a2 -= u * w[j, 2]
            a3 -= u * w[j, 3]
            a4 -= u * w[j, 4]
            a5 -= u * w[j, 5]
            a6 -= u * w[j, 6]
            a7 -= u * w[j, 7]
        d = inv_diag[i]
        w[i, 0], w[i, 1], w[i, 2], w[i, 3] = a0 * d, a1 * d, a2 * d, a3 * d
        w[i, 4], w[i, 5], w[i, 6], w[i, 7] = a4 * d, a5 * d, a6 * d, a7 * d


@numba.njit(**_JIT)
def _substitute4(Lp, Li, Lx, Up, Ui, Ux, inv_diag, w):
    """Forward then backward substitution on the 4 columns of w (n, 4), rows held in registers."""
    n = w.shape[0]
    for i in range(n):                      # forward: L y = P b
        a0, a1, a2, a3 = w[i, 0], w[i, 1], w[i, 2], w[i, 3]
        for p in range(Lp[i], Lp[i + 1]):
            j = Li[p]
            l = Lx[p]
            a0 -= l * w[j, 0]
            a1 -= l * w[j, 1]
            a2 -= l * w[j, 2]
            a3 -= l * w[j, 3]
        w[i, 0], w[i, 1], w[i, 2], w[i, 3] = a0, a1, a2, a3
    for i in range(n - 1, -1, -1):          # backward: U z = y
        a0, a1, a2, a3 = w[i, 0], w[i, 1], w[i, 2], w[i, 3]
        for p in range(Up[i], Up[i + 1]):
            j = Ui[p]
            u = Ux[p]
            a0 -= u * w[j, 0]
            a1 -= u * w[j, 1]
            a2 -= u * w[j, 2]
            a3 -= u * w[j, 3]
        d = inv_diag[i]
        w[i, 0], w[i, 1], w[i, 2], w[i, 3] = a0 * d, a1 * d, a2 * d, a3 * d


@numba.njit(**_JIT)
def lu_solve(Lp, Li, Lx, Up, Ui, Ux, inv_diag, perm, b, x):
    """``x = A^-1 b`` for b, x (n, m) (any m; x may be b) from a symmetric-mode LU, ``P A P^T = L U``.

    L: strictly lower part of the unit lower factor, CSR (Lp, Li, Lx); U: strictly upper part of
    the upper factor, CSR; inv_diag = 1 / diag(U); perm: P as ``(P b)[perm[i]] = b[i]``. Row-oriented
    substitution on blocks of :data:`LANES` (or 4) columns. Each column goes through the same
    operations in the same order whatever m is, however the columns are grouped and whatever the
    other columns hold (lanes never mix; zero padding), so a right-hand side's solution does not
    depend on the others.
    """
    n, m = b.shape
    w8 = np.empty((n, LANES))
    w4 = np.empty((n, 4))
    c0 = 0
    while c0 < m:
        k = min(LANES, m - c0)
        w = w4 if k <= 4 else w8
        w[:, :] = 0.0
        for i in range(n):
            for q in range(k):
                w[perm[i], q] = b[i, c0 + q]
        if k <= 4:
            _substitute4(Lp, Li, Lx, Up, Ui, Ux, inv_diag, w)
        else:
            _substitute8(Lp, Li, Lx, Up, Ui, Ux, inv_diag, w)
        for i in range(n):                  # x = P^T z
            for q in range(k):
                x[i, c0 + q] = w[perm[i], q]
        c0 += k


@numba.njit(**_JIT)
def reconstruct_frames(C, cstep, y, ystep, Ainv, A, astep, posed, fv, fr, coef, round32,
                       Lp, Li, Lx, Up, Ui, Ux, inv_diag, perm, free_ids, b0, b1, group, X):
    """Corrected frames ``b0 .. b1-1`` into ``X``: right-hand sides (:func:`rhs_frames`), the solve
    (:func:`lu_solve`) and the displacements (:func:`add_displacements`), ``group`` frames per solve
    (cache-sized). Returns False if a right-hand side or a displacement is not finite."""
    nf = free_ids.shape[0]
    ok = True
    acc = np.empty((nf, 3))
    for g0 in range(b0, b1, group):
        g1 = min(b1, g0 + group)
        rhs = np.empty((nf, 3 * (g1 - g0)))
        # frames g0..g1-1 as columns 0.. of rhs: pass shifted views of the per-frame inputs
        ok &= rhs_frames(C[g0 * cstep:], cstep, y[g0 * ystep:], ystep, Ainv[g0 * astep:], astep, posed,
                         fv, fr, coef, round32, 0, g1 - g0, rhs, acc)
        lu_solve(Lp, Li, Lx, Up, Ui, Ux, inv_diag, perm, rhs, rhs)  # in place: b is read block by block first
        s = 0.0
        for i in range(nf):
            for q in range(rhs.shape[1]):
                s += rhs[i, q]
        if not math.isfinite(s):
            ok = False
        add_displacements(C[g0 * cstep:], cstep, rhs, A[g0 * astep:], astep, posed, free_ids, 0, g1 - g0,
                          X[g0:])
    return ok
