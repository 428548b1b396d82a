"""Compiled kernel of :func:`liplab.features.search_contours` (numba, imported lazily).

Why compiled: the search samples every line at 2S+1 points (S ≈ 100 at 640×480) in two maps, and
as numpy passes each bilinear sample costs ~15 sweeps over the (F, N, 2S+1) sample arrays (four
masked gathers and their index arithmetic): ~0.5 ms per frame, most of the features' time. Walking
each line in one loop reads only the samples it needs.

Exactness: the kernel evaluates the same expressions as the numpy formulation in
:func:`liplab.features.search_contours_reference`, in the same order, with no fast-math (no
reassociation, no FMA contraction): its offsets, thicknesses and found flags are bitwise identical
(tested). It releases the GIL and starts no threads.
"""

from __future__ import annotations

import math

import numba
import numpy as np

_JIT = dict(nogil=True, cache=True, fastmath=False, error_model="numpy", boundscheck=False)


@numba.njit(**_JIT)
def _bilinear(maps, f, x, y):
    """maps[f] at pixel coordinates (x, y), pixel centres at +0.5, 0 outside; the numpy reference's
    four weighted corners summed in its order."""
    H, W = maps.shape[1], maps.shape[2]
    xc = x - 0.5
    yc = y - 0.5
    fx0 = math.floor(xc)
    fy0 = math.floor(yc)
    x0 = np.int64(fx0)
    y0 = np.int64(fy0)
    ax = xc - np.float64(x0)
    ay = yc - np.float64(y0)
    out = 0.0
    for c in range(4):
        dx = c & 1
        dy = c >> 1
        if c == 0:
            w = (1 - ax) * (1 - ay)
        elif c == 1:
            w = ax * (1 - ay)
        elif c == 2:
            w = (1 - ax) * ay
        else:
            w = ax * ay
        xi = x0 + dx
        yi = y0 + dy
        v = 0.0
        if xi >= 0 and xi < W and yi >= 0 and yi < H:
            v = np.float64(maps[f, yi, xi])
        out += w * v
    return out


@numba.njit(**_JIT)
def search(p, d, outer, inner, reach, S, step, threshold, min_gap, a, b, found):
    """Fill a, b (F, N) float64 and found (F, N) bool; see :func:`liplab.features.search_contours`."""
    Fn, N = p.shape[0], p.shape[1]
    n = 2 * S + 1
    prof = np.empty(n)
    for f in range(Fn):
        r = reach[f]
        r_in = 1.2 * r
        for i in range(N):
            px, py = p[f, i, 0], p[f, i, 1]
            dx, dy = d[f, i, 0], d[f, i, 1]
            # outer profile along the line, t = (k - S) step, zero outside the reach
            for k in range(n):
                t = np.float64(k - S) * step
                if abs(t) <= r:
                    prof[k] = _bilinear(outer, f, px + t * dx, py + t * dy)
                else:
                    prof[k] = 0.0
            # the nearest local maximum above threshold (first of equal scores)
            best = -np.inf
            j = 0
            for k in range(n):
                t = np.float64(k - S) * step
                if not abs(t) <= r:
                    continue
                c = prof[k]
                left = prof[k - 1] if k > 0 else -np.inf
                right = prof[k + 1] if k < n - 1 else -np.inf
                if c >= left and c > right and c >= threshold:
                    score = -abs(t) + 1e-3 * c
                    if score > best:
                        best = score
                        j = k
            ok = math.isfinite(best)
            av = np.float64(j - S) * step if ok else 0.0
            found[f, i] = ok
            a[f, i] = av
            # from the outer point into the mouth (-d): the first inner maximum
            ox = px + av * dx
            oy = py + av * dy
            for k in range(n):
                ti = np.float64(k) * step
                if ti <= r_in and ti >= min_gap:
                    prof[k] = _bilinear(inner, f, ox - ti * dx, oy - ti * dy)
                else:
                    prof[k] = 0.0
            bv = 0.0
            for k in range(n):
                ti = np.float64(k) * step
                if not (ti <= r_in and ti >= min_gap):
                    continue
                c = prof[k]
                left = prof[k - 1] if k > 0 else -np.inf
                right = prof[k + 1] if k < n - 1 else -np.inf
                if c >= left and c > right and c >= threshold:
                    bv = ti
                    break
            b[f, i] = bv
