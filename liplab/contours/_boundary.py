"""Compiled kernels of the boundary evaluation (:mod:`liplab.contours.evaluate`; numba, imported lazily).

Both are exact equivalents of what the evaluation used before (and still keeps as references,
``evaluate._thin_reference`` / ``evaluate._match_count_reference``; tests compare them):

* :func:`thin` is ``skimage.morphology.thin`` (the two-subiteration parallel thinning of Guo & Hall
  with skimage's own lookup tables), run on the list of set pixels instead of correlating the whole
  image twice per iteration: each subiteration decides the deletions of all set pixels from the
  image as it was when the subiteration started, then deletes them — the same parallel update,
  so the same result, at a cost proportional to the number of set pixels.
* :func:`match_count` is the size of a maximum-cardinality matching of the tolerance graph
  (predicted pixel – true pixel, distance ≤ tol), which is unique whatever algorithm finds it: here
  a greedy initial matching and Kuhn's augmenting paths, in passes that share one visited mark per
  pass (a pass that augments nothing searched every free vertex on an unchanged matching, so by
  Berge's theorem the matching is maximum). The graph comes from a pixel grid of true-pixel
  indices and the integer offsets within the tolerance, not from a k-d tree.
"""

from __future__ import annotations

import numba
import numpy as np

_JIT = dict(nogil=True, cache=True, fastmath=False, error_model="numpy", boundscheck=False)

# skimage.morphology._skeletonize.G123_LUT / G123P_LUT (the deletion tables of the two subiterations,
# indexed by the 8-neighbourhood code): the set entries, copied so that the evaluation does not import
# skimage.morphology (seconds per process); tests check them against skimage's.
_G123 = (14, 20, 22, 28, 30, 52, 54, 56, 60, 62, 80, 84, 86, 88, 92, 94, 112, 116, 118, 120, 124, 126, 193,
         208, 209, 212, 216, 217, 220, 224, 225, 240, 241, 244, 248, 249, 252)
_G123P = (5, 7, 13, 14, 15, 28, 29, 30, 31, 65, 67, 69, 71, 77, 79, 97, 99, 101, 103, 131, 133, 135, 141, 143,
          157, 159, 193, 195, 197, 199, 205, 207, 224, 225, 227, 229, 231)


def thin_luts() -> tuple[np.ndarray, np.ndarray]:
    """The two (256,) bool deletion tables of :func:`thin`."""
    out = []
    for idx in (_G123, _G123P):
        lut = np.zeros(256, np.bool_)
        lut[list(idx)] = True
        out.append(lut)
    return out[0], out[1]


@numba.njit(**_JIT)
def thin(skel, lut1, lut2):
    """Thin ``skel`` ((h, w) uint8 in {0, 1} whose border rows and columns are 0) in place, exactly
    as ``skimage.morphology.thin`` (lookup tables ``G123_LUT``, ``G123P_LUT``); returns the number
    of set pixels left."""
    h, w = skel.shape
    n = 0
    for i in range(1, h - 1):
        for j in range(1, w - 1):
            if skel[i, j]:
                n += 1
    ys = np.empty(n, np.int64)
    xs = np.empty(n, np.int64)
    k = 0
    for i in range(1, h - 1):
        for j in range(1, w - 1):
            if skel[i, j]:
                ys[k] = i
                xs[k] = j
                k += 1
    dele = np.empty(n, np.bool_)
    n_old = -1
    while n != n_old:
        n_old = n
        for sub in range(2):
            lut = lut1 if sub == 0 else lut2
            # skimage: N = correlate(skel, [[8, 4, 2], [16, 0, 1], [32, 64, 128]], mode="constant")
            for k in range(n):
                i = ys[k]
                j = xs[k]
                c = (8 * skel[i - 1, j - 1] + 4 * skel[i - 1, j] + 2 * skel[i - 1, j + 1]
                     + 16 * skel[i, j - 1] + skel[i, j + 1]
                     + 32 * skel[i + 1, j - 1] + 64 * skel[i + 1, j] + 128 * skel[i + 1, j + 1])
                dele[k] = lut[c]
            m = 0
            for k in range(n):
                if dele[k]:
                    skel[ys[k], xs[k]] = 0
                else:
                    ys[m] = ys[k]
                    xs[m] = xs[k]
                    m += 1
            n = m
    return n


@numba.njit(**_JIT)
def match_count(pred, gidx, n_gt, offsets):
    """Maximum-cardinality matching between the set pixels of ``pred`` ((h, w) uint8) and the true
    pixels (``gidx`` (h, w) int64: index 0..n_gt-1 of the true pixel there, -1 elsewhere), with an
    edge for every pixel offset in ``offsets`` ((k, 2) int64 dy, dx); returns the matched count."""
    h, w = pred.shape
    n_l = 0
    for i in range(h):
        for j in range(w):
            if pred[i, j]:
                n_l += 1
    if n_l == 0 or n_gt == 0:
        return 0
    indptr = np.zeros(n_l + 1, np.int64)
    indices = np.empty(n_l * offsets.shape[0], np.int64)
    e = 0
    u = 0
    for i in range(h):
        for j in range(w):
            if pred[i, j]:
                for o in range(offsets.shape[0]):
                    y = i + offsets[o, 0]
                    x = j + offsets[o, 1]
                    if 0 <= y < h and 0 <= x < w and gidx[y, x] >= 0:
                        indices[e] = gidx[y, x]
                        e += 1
                u += 1
                indptr[u] = e
    match_l = np.full(n_l, -1, np.int64)
    match_r = np.full(n_gt, -1, np.int64)
    matched = 0
    for u in range(n_l):                       # greedy start
        for e in range(indptr[u], indptr[u + 1]):
            v = indices[e]
            if match_r[v] < 0:
                match_r[v] = u
                match_l[u] = v
                matched += 1
                break
    if matched == n_l or matched == n_gt:
        return matched
    seen = np.zeros(n_gt, np.int64)            # pass stamp of the right vertices visited
    stack_u = np.empty(n_l + 1, np.int64)
    stack_e = np.empty(n_l + 1, np.int64)
    stamp = 0
    while True:
        stamp += 1
        grew = False
        for root in range(n_l):
            if match_l[root] >= 0:
                continue
            sp = 0
            stack_u[0] = root
            stack_e[0] = indptr[root]
            while sp >= 0:
                u = stack_u[sp]
                e = stack_e[sp]
                if e == indptr[u + 1]:
                    sp -= 1
                    continue
                stack_e[sp] = e + 1
                v = indices[e]
                if seen[v] == stamp:
                    continue
                seen[v] = stamp
                if match_r[v] < 0:             # augmenting path root .. v: flip it
                    for k in range(sp, -1, -1):
                        uk = stack_u[k]
                        vk = indices[stack_e[k] - 1]
                        match_l[uk] = vk
                        match_r[vk] = uk
                    matched += 1
                    grew = True
                    break
                sp += 1                        # continue through v's partner (reached only via v)
                stack_u[sp] = match_r[v]
                stack_e[sp] = indptr[match_r[v]]
            if matched == n_gt:
                return matched
        if not grew:
            return matched
