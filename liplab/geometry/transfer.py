"""Reconstruction of a mesh from a correction layer (paper §5.2, deformation transfer / Poisson).

Decided formulation (ARCHITECTURE §5.5): with the rest mesh the canonical neutral ``C_0``,
each triangle of frame f gets the target gradient

    T(t) = G(t) [F_Cf F_C0^-1](t)   inside the mask,    T(t) = [F_Cf F_C0^-1](t)   outside,

and the corrected mesh minimizes ``sum_t a_t |grad_C0 X(t) - T(t)|^2`` (gradients and areas
of ``C_0``) with the vertices outside the dilated mask pinned to ``C_f``. The normal
equations are ``L X = G^T M T`` with ``L`` the cotangent Laplacian of ``C_0``: it depends
on the template only, so it is factored once (SuperLU, symmetric mode).

Only the tangential part of ``T`` enters the energy, and ``T grad phi_k`` expands in the
frame's own edges: ``T(t) grad phi_k = G(t) (alpha_k e1_f + beta_k e2_f)`` with rest-only
coefficients ``(alpha_k, beta_k)``. Since ``X = C_f`` solves the identity problem exactly,
the system is solved for the *displacement*

    L_ff (X - C_f)_free = D_f [(G - I) e1_f ; (G - I) e2_f]_mask,

so an identity layer returns ``C_f`` bit-for-bit, pinned vertices equal ``C_f`` exactly, and
rounding only touches the (small) correction. ``D`` holds the area-weighted rest coefficients;
the decode of ``G``, the edge mapping and the product with ``D`` are one fused compiled pass per
frame (:mod:`liplab.geometry._fused`), and a batch of B frames is one multi-right-hand-side
(3 B columns) solve.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from liplab.errors import InputError, SolveError
from liplab.geometry.gradients import (
    _check_layer, deformation_gradients, encode, identity_layer,
)
from liplab.geometry.laplacian import cotangent_laplacian
from liplab.geometry.masks import as_mask, dilate_vertices, vertices_from_faces
from liplab.geometry.mesh import as_vertices, check_mesh, connected_components
from liplab.geometry.rigid import from_pose_matrix

__all__ = ["Reconstructor", "correction_layer"]


class _Factor:
    """Sparse factor of an SPD matrix for the compiled solves of :mod:`liplab.geometry._fused`.

    SuperLU in symmetric mode (``MMD_AT_PLUS_A`` ordering, no pivoting: ``P A P^T = L U``, one
    permutation; for an SPD matrix this is the Cholesky factor up to the diagonal scaling). The
    factor is kept as plain CSR arrays because the triangular solves run in liplab's own kernel:
    it releases the GIL, so frame chunks solve on several cores (cholespy's solve holds it,
    measured), and each right-hand side goes through the same operations however the right-hand
    sides are grouped, which makes a frame's result independent of its batch (CHOLMOD's BLAS-3
    solve changes the last bits with the number of columns, measured). On one core the solve of
    3 x 100 frames takes ~21 ms (cholespy: ~25 ms).
    """

    backend = "splu"

    def __init__(self, A: sp.csr_matrix):
        from scipy.sparse.linalg import splu

        A = sp.csc_matrix(A)
        A.sum_duplicates()
        A.sort_indices()
        self.n = A.shape[0]
        try:
            lu = splu(A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                      options=dict(SymmetricMode=True))
        except RuntimeError as exc:
            raise SolveError(f"reconstruction system is singular ({exc})") from None
        if not np.array_equal(lu.perm_r, lu.perm_c):  # pragma: no cover - SymmetricMode, no pivoting
            raise SolveError("reconstruction system: the symmetric factorization pivoted (not SPD?)")
        U = lu.U.tocsc()
        diag = U.diagonal()
        if not (np.all(np.isfinite(diag)) and np.all(diag > 0)):
            raise SolveError("reconstruction system is not positive definite; the template has degenerate "
                             "triangles or an unpinned component")
        Ls = sp.tril(lu.L, k=-1, format="csr")    # row-oriented substitution
        Us = sp.triu(U, k=1, format="csr")
        Ls.sort_indices()
        Us.sort_indices()
        i32 = lambda a: np.ascontiguousarray(a, dtype=np.int32)   # noqa: E731
        f64 = lambda a: np.ascontiguousarray(a, dtype=np.float64)  # noqa: E731
        self.arrays = (i32(Ls.indptr), i32(Ls.indices), f64(Ls.data), i32(Us.indptr), i32(Us.indices),
                       f64(Us.data), f64(1.0 / diag), np.ascontiguousarray(lu.perm_r, dtype=np.int64))
        self.nnz = int(Ls.nnz + Us.nnz + self.n)

    def solve(self, b: np.ndarray) -> np.ndarray:
        """``A^-1 b`` for b (n,) or (n, k) (single-threaded; the reconstruction calls the kernel per chunk)."""
        from liplab.geometry import _fused

        b = np.asarray(b, dtype=np.float64)
        b2 = np.ascontiguousarray(b.reshape(self.n, -1))
        x = np.empty_like(b2)
        _fused.lu_solve(*self.arrays, b2, x)
        return x.reshape(b.shape)


def _rest_coefficients(V0: np.ndarray, Fm: np.ndarray) -> np.ndarray:
    """Per mask triangle and corner k, ``a_t (alpha_k, beta_k)``: ``(T_m, 3, 2)``.

    ``grad phi_k`` in the rest triangle's edge basis: with Gram matrix ``Gm = E^T E`` of the rest
    edges ``E = [e1 e2]`` and ``E^T grad phi_k = b_k`` (``b_0 = (-1,-1), b_1 = (1,0), b_2 = (0,1)``),
    the coefficients are ``Gm^-1 b_k``.
    """
    e1 = V0[Fm[:, 1]] - V0[Fm[:, 0]]
    e2 = V0[Fm[:, 2]] - V0[Fm[:, 0]]
    g11 = np.einsum("ij,ij->i", e1, e1)
    g12 = np.einsum("ij,ij->i", e1, e2)
    g22 = np.einsum("ij,ij->i", e2, e2)
    det = g11 * g22 - g12 ** 2          # = |n|^2 = 4 a^2
    area = 0.5 * np.sqrt(det)
    s = area / det
    c1 = np.stack([g22 * s, -g12 * s], axis=1)
    c2 = np.stack([-g12 * s, g11 * s], axis=1)
    return np.stack([-(c1 + c2), c1, c2], axis=1)


def correction_layer(C, H, F, face_mask=None, *, return_degenerate: bool = False):
    """Correction layer ``encode(F_H F_C^-1)`` per masked triangle, ``(..., T_mask, 9)`` (paper eq. 1).

    ``C``: tracker frame(s) in the canonical frame, ``(n, 3)`` or ``(B, n, 3)``; ``H``: the
    resampled HQ shape(s) in tracker topology, same shape. Triangles degenerate in ``C`` use a
    pseudo-inverse; ``return_degenerate=True`` also returns their ``(..., T_mask)`` flag.
    """
    F = np.asarray(F)
    C = as_vertices(C, name="tracker frame C")
    H = as_vertices(H, name="HQ frame H")
    if C.shape[-2] != H.shape[-2]:
        raise InputError(f"C has {C.shape[-2]} vertices but H has {H.shape[-2]}: resample H to the tracker topology first")
    Fm = F if face_mask is None else F[as_mask(face_mask, len(F), name="face mask")]
    G, deg = deformation_gradients(C, H, Fm, return_degenerate=True)
    y = encode(G)
    return (y, deg) if return_degenerate else y


class Reconstructor:
    """Factor-once reconstruction of corrected meshes from correction layers.

    Parameters
    ----------
    V_rest : (n, 3) canonical neutral ``C_0`` of the tracker template (cm).
    F : (T, 3) template faces.
    face_mask : (T,) bool (or face indices): the correction region (mouth mask).
    pin_rings : vertices farther than ``pin_rings`` edge-rings from the masked faces are pinned
        to the input frame; must leave at least one pinned vertex in every connected component
        that has free vertices (else :class:`SolveError` naming the component).

    precision : "float64" (default: reconstruction agrees with a float64 reference to ~1e-13 cm)
        or "float32": the mapped edge corrections are rounded to float32 before the solve (the
        compiled layer application runs at the same speed in both precisions; the option is kept
        for callers that ask for float32 behaviour): the *correction* then carries ~1e-7 relative
        rounding (~1e-8 cm on a face), identity layers still return the input exactly.

    Attributes: ``free`` / ``pinned`` (n,) bool, ``mask`` (T,) bool, ``n_mask`` (= T_mask),
    ``backend`` ("splu": SuperLU's symmetric factor, solved by liplab's compiled kernel).
    """

    def __init__(self, V_rest, F, face_mask, *, pin_rings: int = 2, precision: str = "float64"):
        check_mesh(V_rest, F, name="reconstruction template")
        V0 = as_vertices(V_rest, name="reconstruction template", batched=False)
        F = np.ascontiguousarray(F, dtype=np.int64)
        n, T = len(V0), len(F)
        mask = as_mask(face_mask, T, name="face mask")
        if not mask.any():
            raise InputError("face mask is empty: no triangle to correct")
        if precision not in ("float64", "float32"):
            raise InputError(f"precision must be 'float64' or 'float32', got {precision!r}")
        self._dtype = np.dtype(precision)
        if int(pin_rings) < 0:
            raise InputError(f"pin_rings must be >= 0, got {pin_rings}")
        self.V_rest, self.F, self.mask = V0, F, mask
        self.n_vertices, self.n_mask = n, int(mask.sum())
        self.pin_rings = int(pin_rings)
        self.face_ids = np.flatnonzero(mask)
        self.Fm = F[mask]
        free = dilate_vertices(F, vertices_from_faces(F, mask, n), self.pin_rings, n)
        self.free, self.pinned = free, ~free
        self.free_ids = np.flatnonzero(free)
        labels = connected_components(F, n)
        bad = np.setdiff1d(np.unique(labels[free]), np.unique(labels[~free]))
        if bad.size:
            k = int(bad[0])
            members = np.flatnonzero(labels == k)
            raise SolveError(
                f"reconstruction: connected component {k} ({members.size} vertices, e.g. vertex {members[0]}) "
                f"has no pinned vertex: the face mask dilated by {self.pin_rings} ring(s) covers it entirely; "
                "shrink the mask or pin_rings")
        L = cotangent_laplacian(V0, F, n)
        Lff = L[self.free_ids][:, self.free_ids].tocsr()
        self._factor = _Factor(Lff)
        self.backend = self._factor.backend
        # Per mask triangle: its vertices as indices of the free unknowns (mask vertices are all
        # free) and the area-weighted rest coefficients of its two edges at each corner.
        self._coef = np.ascontiguousarray(_rest_coefficients(V0, self.Fm))      # (T_m, 3, 2)
        remap = -np.ones(n, dtype=np.int64)
        remap[self.free_ids] = np.arange(self.free_ids.size)
        self._Fm_free = np.ascontiguousarray(remap[self.Fm])                   # (T_m, 3)
        self._round32 = self._dtype == np.float32
        self._check_factor(Lff)

    def _check_factor(self, Lff) -> None:
        """One solve on a smooth right-hand side: catches a numerically broken factorization."""
        x = self.V_rest[self.free_ids]
        b = Lff @ x
        y = self._factor.solve(b)
        err = np.abs(y - x).max() / max(np.abs(x).max(), 1e-30)
        if not np.isfinite(err) or err > 1e-6:
            raise SolveError(f"reconstruction system is ill-conditioned (self-test error {err:.2g}); "
                             "check the template for near-degenerate triangles")

    # ---------------------------------------------------------------- helpers

    def identity_layer(self, batch: int | None = None) -> np.ndarray:
        """An all-identity layer ``(T_mask, 9)`` (or ``(batch, T_mask, 9)``): reproduces the input."""
        return identity_layer(self.n_mask) if batch is None else identity_layer(batch, self.n_mask)

    def correction_layer(self, C, H, *, return_degenerate: bool = False):
        """``encode(F_H F_C^-1)`` on the mask faces (paper eq. 1), ``(..., T_mask, 9)``; canonical frames."""
        return correction_layer(C, H, self.F, self.mask, return_degenerate=return_degenerate)

    def _frames(self, C, layer, pose):
        C = as_vertices(C, name="frame C")
        if C.shape[-2] != self.n_vertices:
            raise InputError(f"frame C has {C.shape[-2]} vertices, the template has {self.n_vertices}")
        y = np.asarray(layer)
        if y.dtype not in (np.float32, np.float64):
            y = _check_layer(y, "reconstruct")
        if y.shape[-1:] != (9,):
            raise InputError(f"reconstruct: a correction layer must have shape (..., 9), got {y.shape}")
        if y.ndim not in (2, 3) or y.shape[-2] != self.n_mask:
            raise InputError(f"reconstruct: layer must be ({self.n_mask}, 9) or (B, {self.n_mask}, 9) "
                             f"for the {self.n_mask} mask triangles, got {y.shape}")
        # C-contiguous for the compiled kernels (a broadcast view would compile a strided variant)
        C3 = np.ascontiguousarray(C[None] if C.ndim == 2 else C)
        y3 = np.ascontiguousarray(y[None] if y.ndim == 2 else y)
        A = None
        if pose is not None:
            P = np.asarray(pose, dtype=np.float64)
            if P.shape[-2:] != (4, 4) or P.ndim not in (2, 3):
                raise InputError(f"reconstruct: pose must be (4, 4) or (B, 4, 4), got {P.shape}")
            from_pose_matrix(P)  # validates: similarity, finite
            A = P[None, :3, :3] if P.ndim == 2 else P[:, :3, :3]
        counts = {C3.shape[0], y3.shape[0]} | ({A.shape[0]} if A is not None else set())
        B = max(counts)
        if not counts <= {1, B}:
            raise InputError(f"reconstruct: {C3.shape[0]} frames, {y3.shape[0]} layers"
                             + (f", {A.shape[0]} poses" if A is not None else "") + ": counts must match")
        single = C.ndim == 2 and y.ndim == 2 and (A is None or np.ndim(pose) == 2)
        return C3, y3, A, B, single

    def reconstruct(self, C, layer, *, pose=None) -> np.ndarray:
        """Corrected mesh(es) from frame(s) ``C`` and layer(s) ``(T_mask, 9)`` / ``(B, T_mask, 9)``.

        ``C`` is ``(n, 3)`` or ``(B, n, 3)`` in the canonical frame, or in world space when
        ``pose`` (``(4, 4)`` or ``(B, 4, 4)``, canonical -> world, see :mod:`liplab.geometry.rigid`)
        is given: the layer is applied in the canonical frame and the result is in world space.
        (Implementation: the edges are mapped to the canonical frame and the solved displacement
        back, which is exactly "remove pose, reconstruct, re-apply pose" but never round-trips
        the pinned vertices.) Returns the shape of ``C`` (batched if any input is). Vertices
        outside the dilated mask equal ``C`` exactly; an identity layer returns ``C``.

        A batch runs as contiguous frame chunks, one per core, each through compiled kernels
        (:mod:`liplab.geometry._fused`): a fused pass per frame (decode, edge mapping, product with
        ``D``), multi-right-hand-side triangular solves of a few frames at a time, the displacements
        added. Each frame's output depends on that frame's inputs only: not on the other frames of
        the batch, the thread count or the chunking (bitwise; tested).
        """
        from liplab.geometry import _fused

        C3, y3, A, B, single = self._frames(C, layer, pose)
        posed = A is not None
        A3 = np.ascontiguousarray(A, dtype=np.float64) if posed else _NO_POSE
        Ainv = np.ascontiguousarray(np.linalg.inv(A3)) if posed else _NO_POSE   # world -> canonical (similarity)
        cstep, ystep, astep = int(C3.shape[0] != 1), int(y3.shape[0] != 1), int(A3.shape[0] != 1)
        X = np.empty((B, self.n_vertices, 3))

        def run(ch):
            return _fused.reconstruct_frames(C3, cstep, y3, ystep, Ainv, A3, astep, posed, self.Fm, self._Fm_free,
                                             self._coef, self._round32, *self._factor.arrays, self.free_ids,
                                             ch[0], ch[1], self._GROUP, X)

        if not all(_map(run, _chunks(B))):
            _check_layer(y3, "reconstruct")                           # InputError naming a NaN/Inf triangle
            raise SolveError("reconstruction produced non-finite vertices (layer values out of range?)")
        return X[0] if single else X

    # Frames per group inside a chunk (right-hand sides, solve, displacements): 3 x 8 columns are
    # three full solve passes of 8 lanes; the group's arrays stay in the L2/L3 cache.
    _GROUP = 8


# one 3x3 placeholder for "no pose" (the kernels read it only when posed)
_NO_POSE = np.eye(3)[None]
_POOL = None


def _n_threads() -> int:
    """Threads for the per-frame kernels: ``LIPLAB_NUM_THREADS`` if set (Dask workers set 1), else
    the cores this process may run on (at most 4)."""
    import os

    env = os.environ.get("LIPLAB_NUM_THREADS", "").strip()
    if env.isdigit() and int(env) >= 1:
        return int(env)
    n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(4, n))


def _chunks(B: int) -> list[tuple[int, int]]:
    """Contiguous frame ranges, one per thread (results do not depend on the split)."""
    k = max(1, min(_n_threads(), B))
    edges = np.linspace(0, B, k + 1).round().astype(int)
    return [(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:]) if b > a]


def _map(fn, chunks):
    """``map(fn, chunks)``, on a shared thread pool when there is more than one chunk (the kernels
    release the GIL). The pool is remade in a forked child (its threads do not survive a fork)."""
    global _POOL
    if len(chunks) == 1:
        return [fn(chunks[0])]
    import os
    from concurrent.futures import ThreadPoolExecutor

    if _POOL is None or _POOL[0] != os.getpid() or _POOL[1]._max_workers < len(chunks):
        _POOL = (os.getpid(), ThreadPoolExecutor(max_workers=len(chunks), thread_name_prefix="liplab-reconstruct"))
    return list(_POOL[1].map(fn, chunks))
