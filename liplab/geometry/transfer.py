"""Reconstruction of a mesh from a correction layer (paper §5.2, deformation transfer / Poisson).

Decided formulation (ARCHITECTURE §5.5): with the rest mesh the canonical neutral ``C_0``,
each triangle of frame f gets the target gradient

    T(t) = G(t) [F_Cf F_C0^-1](t)   inside the mask,    T(t) = [F_Cf F_C0^-1](t)   outside,

and the corrected mesh minimizes ``sum_t a_t |grad_C0 X(t) - T(t)|^2`` (gradients and areas
of ``C_0``) with the vertices outside the dilated mask pinned to ``C_f``. The normal
equations are ``L X = G^T M T`` with ``L`` the cotangent Laplacian of ``C_0``: it depends
on the template only, so it is factored once.

Only the tangential part of ``T`` enters the energy, and ``T grad phi_k`` expands in the
frame's own edges: ``T(t) grad phi_k = G(t) (alpha_k e1_f + beta_k e2_f)`` with rest-only
coefficients ``(alpha_k, beta_k)``. Since ``X = C_f`` solves the identity problem exactly,
the system is solved for the *displacement*

    L_ff (X - C_f)_free = D_f [(G - I) e1_f ; (G - I) e2_f]_mask,

so an identity layer returns ``C_f`` bit-for-bit, pinned vertices equal ``C_f`` exactly, and
rounding only touches the (small) correction. ``D`` is a sparse ``(V, 2 T_mask)`` matrix of
area-weighted coefficients; a batch of B frames is one sparse product and one multi-RHS
triangular solve.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from liplab.errors import InputError, SolveError
from liplab.geometry.gradients import (
    _check_layer, _exp_soa, deformation_gradients, encode, identity_layer,
)
from liplab.geometry.laplacian import cotangent_laplacian
from liplab.geometry.masks import as_mask, dilate_vertices, vertices_from_faces
from liplab.geometry.mesh import as_vertices, check_mesh, connected_components
from liplab.geometry.rigid import from_pose_matrix

__all__ = ["Reconstructor", "correction_layer"]


class _Factor:
    """Cholesky factor of an SPD sparse matrix: cholespy (CHOLMOD) if usable, else SuperLU."""

    def __init__(self, A: sp.csr_matrix):
        A = sp.csr_matrix(A)
        A.sum_duplicates()
        A.sort_indices()
        self.n = A.shape[0]
        self.backend = None
        try:
            import cholespy

            self._chol = cholespy.CholeskySolverD(
                self.n, A.indptr.astype(np.int32), A.indices.astype(np.int32),
                np.ascontiguousarray(A.data, dtype=np.float64), cholespy.MatrixType.CSR)
            self.backend = "cholespy"
        except ImportError:
            pass
        except ValueError as exc:  # "Matrix is not positive definite!"
            raise SolveError(f"reconstruction system is not positive definite ({exc}); "
                             "the template has degenerate triangles or an unpinned component") from None
        if self.backend is None:
            from scipy.sparse.linalg import splu

            try:
                self._lu = splu(A.tocsc(), permc_spec="MMD_AT_PLUS_A")
            except RuntimeError as exc:
                raise SolveError(f"reconstruction system is singular ({exc})") from None
            self.backend = "splu"

    def solve(self, b: np.ndarray) -> np.ndarray:
        b = np.ascontiguousarray(b, dtype=np.float64)
        if self.backend == "cholespy":
            x = np.empty_like(b)
            self._chol.solve(b, x)
            return x
        return self._lu.solve(b)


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
        or "float32": the per-triangle layer application (not the solve) runs in float32, about
        twice as fast for large batches; the *correction* then carries ~1e-7 relative rounding
        (~1e-8 cm on a face), identity layers still return the input exactly.

    Attributes: ``free`` / ``pinned`` (n,) bool, ``mask`` (T,) bool, ``n_mask`` (= T_mask),
    ``backend`` ("cholespy" or "splu").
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
        # D: (n_free, 2 T_m); column 2t + j multiplies edge j of mask triangle t.
        coef = _rest_coefficients(V0, self.Fm)                 # (T_m, 3, 2)
        Tm = self.n_mask
        remap = -np.ones(n, dtype=np.int64)
        remap[self.free_ids] = np.arange(self.free_ids.size)
        rows = remap[self.Fm]                                   # (T_m, 3); mask vertices are all free
        cols = 2 * np.arange(Tm)[:, None, None] + np.arange(2)[None, None, :]
        rows_b = np.broadcast_to(rows[:, :, None], (Tm, 3, 2))
        cols_b = np.broadcast_to(cols, (Tm, 3, 2))
        self._D = sp.csr_matrix((coef.ravel(), (rows_b.ravel(), cols_b.ravel())),
                                shape=(self.free_ids.size, 2 * Tm))
        self._Dw = self._D.astype(self._dtype)
        self._mask_vertex_ids = np.unique(self.Fm)
        local = -np.ones(n, dtype=np.int64)
        local[self._mask_vertex_ids] = np.arange(self._mask_vertex_ids.size)
        self._Fm_local = local[self.Fm]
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
        y = _check_layer(layer, "reconstruct")
        if y.ndim not in (2, 3) or y.shape[-2] != self.n_mask:
            raise InputError(f"reconstruct: layer must be ({self.n_mask}, 9) or (B, {self.n_mask}, 9) "
                             f"for the {self.n_mask} mask triangles, got {y.shape}")
        C3 = C[None] if C.ndim == 2 else C
        y3 = y[None] if y.ndim == 2 else y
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
        """
        C3, y3, A, B, single = self._frames(C, layer, pose)
        rhs = self._rhs(C3, y3, A, B)                              # (n_free, 3 * B), columns (xyz, frame)
        nf = rhs.shape[0]
        d = self._factor.solve(rhs).reshape(nf, 3, B)
        if not np.isfinite(d.sum()):
            raise SolveError("reconstruction produced non-finite vertices (layer values out of range?)")
        if A is not None:  # canonical displacement -> world: d_w = A d_c (A = s R per frame)
            Ab = np.broadcast_to(A, (B, 3, 3))
            d = np.stack([Ab[:, i, 0] * d[:, 0] + Ab[:, i, 1] * d[:, 1] + Ab[:, i, 2] * d[:, 2] for i in range(3)],
                         axis=1)
        X = np.array(np.broadcast_to(C3, (B, *C3.shape[1:])), dtype=np.float64, copy=True)
        X.transpose(1, 0, 2)[self.free_ids] += d.transpose(0, 2, 1)
        return X[0] if single else X

    # Elements (triangles x frames) per block of the layer application: small enough for the
    # temporaries to stay in cache, large enough to amortize numpy's per-call overhead.
    _BLOCK = 16384

    def _rhs(self, C3: np.ndarray, y3: np.ndarray, A, B: int) -> np.ndarray:
        """``D_f [(G - I) e]`` for every frame, ``(n_free, 3 B)`` with columns ordered (xyz, frame).

        Layout: every per-triangle scalar is a ``(triangles, B)`` array (frames innermost), so
        the vertex gathers, the layer transposition and the writes into the right-hand-side
        matrix all move contiguous runs of B values. Triangles are processed in cache-sized
        blocks (in threads for large batches: numpy releases the GIL in its element-wise
        loops); each block maps the two edges of its triangles through ``G = exp(r) S`` in
        structure-of-arrays form (no 3x3 matrices formed). One sparse product with ``D``
        at the end.
        """
        Tm = self.n_mask
        Fl = self._Fm_local
        mv = self._mask_vertex_ids
        # Mask-triangle vertices of every frame, (3, n_m, B); in the canonical frame if posed.
        Cm = C3[:, mv]
        if C3.shape[0] != B:
            Cm = np.broadcast_to(Cm, (B, *Cm.shape[1:]))
        Cm = Cm.transpose(2, 1, 0)
        if A is not None:
            Ainv = np.broadcast_to(np.linalg.inv(A), (B, 3, 3))      # world -> canonical (similarity)
            Cm = np.stack([Ainv[:, i, 0] * Cm[0] + Ainv[:, i, 1] * Cm[1] + Ainv[:, i, 2] * Cm[2]
                           for i in range(3)]).astype(self._dtype, copy=False)
        else:
            Cm = np.ascontiguousarray(Cm, dtype=self._dtype)
        M = np.empty((Tm, 2, 3, B), dtype=self._dtype)  # rows (t, j) match D's columns 2t + j
        yb_all = y3 if y3.shape[0] == B else np.broadcast_to(y3, (B, *y3.shape[1:]))
        tb = max(1, self._BLOCK // B)
        blocks = [(t0, min(Tm, t0 + tb)) for t0 in range(0, Tm, tb)]

        def work(block):
            t0, t1 = block
            f = Fl[t0:t1]
            P0 = Cm[:, f[:, 0]]
            E = (Cm[:, f[:, 1]] - P0, Cm[:, f[:, 2]] - P0)             # (3, tb, B) each
            ys = np.ascontiguousarray(yb_all[:, t0:t1].transpose(2, 1, 0), dtype=self._dtype)  # (9, tb, B)
            R = _exp_soa(ys[:3].reshape(3, -1)).reshape(9, t1 - t0, B)
            s00, s01, s02, s11, s12, s22 = ys[3:]
            for j, (ex, ey, ez) in enumerate(E):
                w0 = s00 * ex + s01 * ey + s02 * ez
                w1 = s01 * ex + s11 * ey + s12 * ez
                w2 = s02 * ex + s12 * ey + s22 * ez
                for c, ec in enumerate((ex, ey, ez)):
                    M[t0:t1, j, c] = R[3 * c] * w0 + R[3 * c + 1] * w1 + R[3 * c + 2] * w2 - ec

        if len(blocks) > 2 and B * Tm >= 8 * self._BLOCK and _n_threads() > 1:
            from concurrent.futures import ThreadPoolExecutor

            with ThreadPoolExecutor(max_workers=_n_threads()) as ex:
                list(ex.map(work, blocks))
        else:
            for blk in blocks:
                work(blk)
        return np.asarray(self._Dw @ M.reshape(2 * Tm, 3 * B), dtype=np.float64)


def _n_threads() -> int:
    import os

    n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(4, n))
