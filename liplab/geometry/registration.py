"""Dense correspondence between two face meshes (paper §4.1).

The tracker neutral (source) and the HQ neutral (target) have different topologies and live
in different coordinate systems; the only thing they share is the image, so matching
landmarks seed the registration:

1. similarity alignment of the source landmarks onto the target landmarks (Umeyama);
2. Laplacian surface deformation of the aligned source so its landmarks reach the target's
   (smooth displacement field: bi-Laplacian energy ``d^T L M^-1 L d``, plus landmark terms);
3. dense closest-point constraints (Open3D ``RaycastingScene.compute_closest_points``),
   rejecting pairs that are far, on the target border, or with incompatible normals;
4. a second Laplacian registration to those dense constraints (repeated for a few
   ICP-style rounds with decreasing stiffness);
5. the final embedding of every source vertex on the target surface (triangle id +
   barycentric coordinates, refined in float64), and triangle-to-triangle correspondences.

:func:`resample` then maps any target-topology frame ``H_f`` to the source topology
(``Ĥ_f``) through the embedding, vectorized over frames.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from liplab.errors import InputError, SolveError
from liplab.geometry.laplacian import cotangent_laplacian, mass_matrix
from liplab.geometry.mesh import (
    _edge_face_counts, as_faces, as_vertices, check_mesh, face_normals, isolated_vertices, mean_edge_length,
    vertex_normals,
)
from liplab.geometry.rigid import apply_transform, similarity_transform

__all__ = ["Embedding", "Registration", "register", "resample", "closest_points", "closest_point_on_triangles"]


@dataclass
class Embedding:
    """Points on a triangle mesh: triangle id ``tri (N,)`` and barycentric coordinates ``bary (N, 3)``.

    The point for row i is ``sum_k bary[i, k] * V[F[tri[i], k]]`` on any mesh with that topology.
    """

    tri: np.ndarray
    bary: np.ndarray

    def __post_init__(self):
        self.tri = np.asarray(self.tri, dtype=np.int64)
        self.bary = np.asarray(self.bary, dtype=np.float64)
        if self.tri.ndim != 1 or self.bary.shape != (len(self.tri), 3):
            raise InputError(f"embedding: tri must be (N,) and bary (N, 3), got {self.tri.shape} and {self.bary.shape}")

    def __len__(self) -> int:
        return len(self.tri)

    def points(self, V, F) -> np.ndarray:
        """Positions ``(..., N, 3)`` on ``V`` ``(..., n, 3)`` (same as :func:`resample`)."""
        return resample(V, F, self)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Plain arrays for ``np.savez`` (no pickle)."""
        return {"tri": self.tri, "bary": self.bary}

    @classmethod
    def from_arrays(cls, arrays) -> "Embedding":
        return cls(arrays["tri"], arrays["bary"])


@dataclass
class Registration:
    """Result of :func:`register` (all positions in the target's coordinates, cm).

    embedding: every source vertex on the target surface.
    deformed: ``(Ns, 3)`` the registered source mesh (before snapping onto the target).
    similarity: ``(s, R, t)`` source -> target alignment from the landmarks.
    source_to_target_tri: ``(Ts,)`` target triangle under each source triangle's centroid.
    target_to_source_tri: ``(Tt,)`` source triangle nearest each target triangle's centroid.
    distance: ``(Ns,)`` distance from each deformed source vertex to the target surface.
    landmark_error: ``(L,)`` distance between the registered source landmarks and the target ones.
    n_constraints: number of dense closest-point constraints used in the last round.
    """

    embedding: Embedding
    deformed: np.ndarray
    similarity: tuple
    source_to_target_tri: np.ndarray
    target_to_source_tri: np.ndarray
    distance: np.ndarray
    landmark_error: np.ndarray
    n_constraints: int
    info: dict = field(default_factory=dict)


# --------------------------------------------------------------------------- closest points

def closest_point_on_triangles(P, A, B, C):
    """Closest points on triangles ``ABC`` to points ``P`` (all ``(N, 3)``), float64.

    Returns ``(points (N, 3), bary (N, 3))``. Projection onto the plane when it falls inside,
    otherwise the nearest point on the three edges. Degenerate triangles fall back to edges.
    """
    P, A, B, C = (np.asarray(x, dtype=np.float64) for x in (P, A, B, C))
    e1, e2, d = B - A, C - A, P - A
    g11 = np.einsum("ij,ij->i", e1, e1)
    g12 = np.einsum("ij,ij->i", e1, e2)
    g22 = np.einsum("ij,ij->i", e2, e2)
    r1 = np.einsum("ij,ij->i", d, e1)
    r2 = np.einsum("ij,ij->i", d, e2)
    det = g11 * g22 - g12 ** 2
    ok = det > 1e-14 * np.maximum(g11 * g22, 1e-300)
    sdet = np.where(ok, det, 1.0)
    v = np.where(ok, (g22 * r1 - g12 * r2) / sdet, -1.0)
    w = np.where(ok, (g11 * r2 - g12 * r1) / sdet, -1.0)
    u = 1.0 - v - w
    bary = np.stack([u, v, w], axis=1)
    inside = ok & (u >= 0) & (v >= 0) & (w >= 0)
    out = ~inside
    if out.any():
        idx = np.flatnonzero(out)
        best_d = np.full(idx.size, np.inf)
        best_b = np.zeros((idx.size, 3))
        corners = (A[idx], B[idx], C[idx])
        Pi = P[idx]
        for a, b in ((0, 1), (1, 2), (2, 0)):
            Q0, Q1 = corners[a], corners[b]
            e = Q1 - Q0
            ee = np.einsum("ij,ij->i", e, e)
            t = np.clip(np.einsum("ij,ij->i", Pi - Q0, e) / np.where(ee > 0, ee, 1.0), 0.0, 1.0)
            t = np.where(ee > 0, t, 0.0)
            q = Q0 + t[:, None] * e
            dist = np.einsum("ij,ij->i", Pi - q, Pi - q)
            better = dist < best_d
            best_d = np.where(better, dist, best_d)
            bb = np.zeros((idx.size, 3))
            bb[:, a] = 1.0 - t
            bb[:, b] = t
            best_b[better] = bb[better]
        bary[idx] = best_b
    pts = bary[:, :1] * A + bary[:, 1:2] * B + bary[:, 2:] * C
    return pts, bary


class _Scene:
    """Open3D raycasting scene of one mesh, queried in float32 around a local origin."""

    def __init__(self, V: np.ndarray, F: np.ndarray):
        import open3d as o3d

        self.V, self.F = V, F
        self.origin = V.mean(axis=0)
        self._o3d = o3d
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(V - self.origin, dtype=np.float32)),
                                 o3d.core.Tensor(np.ascontiguousarray(F, dtype=np.uint32)))

    def query(self, P: np.ndarray):
        """``(tri, bary, points, distance)`` of the closest surface points to ``P`` (float64 refined)."""
        o3d = self._o3d
        q = o3d.core.Tensor(np.ascontiguousarray(P - self.origin, dtype=np.float32))
        res = self.scene.compute_closest_points(q)
        tri = res["primitive_ids"].numpy().astype(np.int64)
        F = self.F[tri]
        pts, bary = closest_point_on_triangles(P, self.V[F[:, 0]], self.V[F[:, 1]], self.V[F[:, 2]])
        return tri, bary, pts, np.linalg.norm(P - pts, axis=1)


class SurfaceQuery:
    """:func:`closest_points` on one mesh ``(V, F)``, built once for many queries (e.g. ICP rounds).

    ``SurfaceQuery(V, F)(P)`` -> ``(Embedding, points (N, 3), distance (N,) cm)``.
    """

    def __init__(self, V, F):
        V = as_vertices(V, name="mesh", batched=False)
        self._scene = _Scene(V, as_faces(F, name="mesh", n=len(V)))

    def __call__(self, P):
        P = as_vertices(P, name="query points", batched=False)
        tri, bary, pts, dist = self._scene.query(P)
        return Embedding(tri, bary), pts, dist


def closest_points(V, F, P):
    """Closest points on mesh ``(V, F)`` to query points ``P (N, 3)``: ``(Embedding, points, distance)``."""
    return SurfaceQuery(V, F)(P)


def resample(target_frames, target_F, embedding: Embedding) -> np.ndarray:
    """Positions ``(..., N, 3)`` of the embedded points on target-topology frames ``(..., Vt, 3)``.

    ``Ĥ_f = resample(H_f, F_H, registration.embedding)``: one gather and a weighted sum,
    vectorized over any leading frame axes.
    """
    H = np.asarray(target_frames, dtype=np.float64)
    F = np.asarray(target_F)
    if H.ndim < 2 or H.shape[-1] != 3:
        raise InputError(f"resample: frames must be (..., Vt, 3), got {H.shape}")
    if len(embedding.tri) and (embedding.tri.min() < 0 or embedding.tri.max() >= len(F)):
        raise InputError(f"resample: embedding references triangles outside the {len(F)} target faces")
    if F.size and F.max() >= H.shape[-2]:
        raise InputError(f"resample: target faces index {F.max() + 1} vertices, frames have {H.shape[-2]}")
    corners = F[embedding.tri]                      # (N, 3)
    b = embedding.bary
    return (H[..., corners[:, 0], :] * b[:, 0:1] + H[..., corners[:, 1], :] * b[:, 1:2]
            + H[..., corners[:, 2], :] * b[:, 2:3])


# --------------------------------------------------------------------------- registration

def _landmark_rows(lm, V, F, scene, tol: float, what: str):
    """Landmarks as a sparse ``(L, n)`` barycentric selection and their positions on the mesh."""
    lm = np.asarray(lm)
    n = len(V)
    if lm.ndim == 1 and (np.issubdtype(lm.dtype, np.integer) or lm.dtype == object):
        ids = lm.astype(np.int64)
        if ids.size and (ids.min() < 0 or ids.max() >= n):
            bad = int(np.flatnonzero((ids < 0) | (ids >= n))[0])
            raise InputError(f"{what} landmark {bad} is vertex {ids[bad]}, outside the {n} vertices of the mesh")
        rows = sp.csr_matrix((np.ones(ids.size), (np.arange(ids.size), ids)), shape=(ids.size, n))
        return rows, V[ids]
    P = np.asarray(lm, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise InputError(f"{what} landmarks must be (L,) vertex ids or (L, 3) points, got shape {P.shape}")
    if not np.isfinite(P).all():
        bad = int(np.flatnonzero(~np.isfinite(P).all(axis=1))[0])
        raise InputError(f"{what} landmark {bad} is NaN or Inf")
    tri, bary, pts, dist = scene.query(P)
    far = np.flatnonzero(dist > tol)
    if far.size:
        raise InputError(f"{what} landmark {far[0]} lies {dist[far[0]]:.3g} cm from the {what} mesh "
                         f"(tolerance {tol:.3g} cm): landmarks must be on the surface")
    cols = F[tri]
    rows = sp.csr_matrix((bary.ravel(), (np.repeat(np.arange(len(P)), 3), cols.ravel())), shape=(len(P), n))
    return rows, pts


def _solve_spd(A: sp.spmatrix, b: np.ndarray, what: str) -> np.ndarray:
    from liplab.geometry.transfer import _Factor

    x = _Factor(A.tocsr()).solve(b)
    if not np.isfinite(x).all():
        raise SolveError(f"registration: {what} solve produced non-finite values")
    return x


def smoothness_energy(V, F, kind: str = "hessian") -> sp.csr_matrix:
    """Quadratic smoothness energy ``d^T K d`` of a displacement field on mesh ``(V, F)``, ``(n, n)``.

    ``kind="hessian"``: squared jumps of the per-face gradient of ``d`` across interior edges,
    ``sum_e |e|^2 / (A_t + A_t') |grad d(t) - grad d(t')|^2`` -- a discrete Hessian (thin-plate)
    energy: affine fields cost (almost, on a curved surface) nothing, so landmark interpolation
    has no bias at the mesh border. ``kind="bilaplacian"``: ``L^T M^-1 L`` (Neumann boundary
    rows: biased near the border). Both are scaled by the mean vertex area (dimensionless).
    """
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F)
    n = len(V)
    m = mass_matrix(V, F, "barycentric", n).diagonal()
    used = m > 0
    mbar = float(np.mean(m[used])) if used.any() else 1.0
    if kind == "bilaplacian":
        Lc = cotangent_laplacian(V, F, n)
        return (Lc.T @ sp.diags(mbar / np.where(used, m, 1.0)) @ Lc).tocsr()
    if kind != "hessian":
        raise InputError(f"smoothness must be 'hessian' or 'bilaplacian', got {kind!r}")
    from liplab.geometry.laplacian import face_area_weights, gradient_operator

    T = len(F)
    Gr = gradient_operator(V, F, n)
    A = face_area_weights(V, F)
    he = np.stack([F, np.roll(F, -1, axis=1)], axis=-1).reshape(-1, 2)
    key = np.sort(he, axis=1)
    order = np.lexsort((key[:, 1], key[:, 0]))
    ks = key[order]
    same = np.all(ks[1:] == ks[:-1], axis=1)
    # interior edge = two consecutive equal keys (non-manifold edges were rejected by check_mesh)
    i0 = np.flatnonzero(same)
    fa, fb = order[i0] // 3, order[i0 + 1] // 3
    ev = V[ks[i0, 1]] - V[ks[i0, 0]]
    w = np.einsum("ij,ij->i", ev, ev) / (A[fa] + A[fb])
    E = len(i0)
    D = sp.csr_matrix((np.r_[np.ones(E), -np.ones(E)], (np.r_[np.arange(E), np.arange(E)], np.r_[fa, fb])),
                      shape=(E, T))
    K = None
    for k in range(3):
        DG = D @ Gr[k * T:(k + 1) * T]
        term = DG.T @ sp.diags(w) @ DG
        K = term if K is None else K + term
    return (mbar * K).tocsr()


def register(source_V, source_F, target_V, target_F, source_landmarks, target_landmarks, *,
             stiffness=(1.0, 0.3, 0.1), landmark_weight: float = 100.0, data_weight: float = 1.0,
             max_distance: float | None = None, normal_threshold: float = 0.3,
             landmark_tolerance: float | None = None, min_landmarks: int = 3,
             smoothness: str = "hessian", curves=(), curve_reach: float | None = None) -> Registration:
    """Register a source mesh onto a target mesh from matching landmarks (paper §4.1).

    Parameters
    ----------
    source_V, source_F : source mesh (e.g. tracker neutral C_0), ``(Ns, 3)``, ``(Ts, 3)``.
    target_V, target_F : target mesh (e.g. HQ neutral H_0), ``(Nt, 3)``, ``(Tt, 3)``.
    source_landmarks : ``(L,)`` source vertex ids or ``(L, 3)`` points on the source surface.
    target_landmarks : ``(L, 3)`` matching points on the target surface (rows of NaN: not used).
    stiffness : smoothness weight of each dense round (decreasing: ICP-style annealing). The
        first, landmark-only deformation uses ``stiffness[0]``. Weights are relative to the
        landmark and data terms, which are normalized per constraint.
    landmark_weight, data_weight : weights of landmark and dense closest-point constraints.
    max_distance : reject dense pairs farther than this (cm; default 4 x target mean edge length).
    normal_threshold : reject pairs whose normals' dot product is below this.
    landmark_tolerance : landmark points farther than this from their mesh are an error
        (cm; default max(2 x mean edge length, 1% of the bounding-box diagonal)).
    curves : matching lines of the two meshes, ``[(rows, points, weight), ...]``: ``rows`` (P, Ns)
        sparse, points of a source line as combinations of source vertices (e.g.
        :func:`liplab.geometry.lip_lines.iso_line`); ``points`` (Q, 3) samples of the same line on the
        target. In every dense round each source line point is pulled (``weight`` per point,
        relative to a dense constraint) to its nearest target line sample within ``curve_reach``
        (cm; default 8 x target mean edge length): the lines slide along each other, not across.

    Raises InputError for invalid meshes, fewer than ``min_landmarks`` (>= 3) landmarks,
    collinear landmarks, mismatched counts or landmarks off their surface; SolveError if a
    solve fails.
    """
    check_mesh(source_V, source_F, name="registration source")
    check_mesh(target_V, target_F, name="registration target")
    Vs = as_vertices(source_V, name="registration source", batched=False)
    Vt = as_vertices(target_V, name="registration target", batched=False)
    Fs = as_faces(source_F, name="registration source", n=len(Vs))
    Ft = as_faces(target_F, name="registration target", n=len(Vt))
    tl = np.asarray(target_landmarks, dtype=np.float64) if np.ndim(target_landmarks) == 2 else None
    if tl is None or tl.shape[1] != 3:
        raise InputError(f"target landmarks must be (L, 3) points, got shape {np.shape(target_landmarks)}")
    if len(source_landmarks) != len(tl):
        raise InputError(f"{len(source_landmarks)} source landmarks but {len(tl)} target landmarks")
    # a target landmark given as NaN is not used (e.g. a landmark that is no fixed surface point)
    known = np.isfinite(tl).all(axis=1)
    if not known.all():
        tl = tl[known]
        source_landmarks = np.asarray(source_landmarks)[known]
    L = len(tl)
    if L < max(3, min_landmarks):
        raise InputError(f"registration needs at least {max(3, min_landmarks)} landmarks, got {L}")
    h_s, h_t = mean_edge_length(Vs, Fs), mean_edge_length(Vt, Ft)
    scene_t = _Scene(Vt, Ft)
    tol_t = landmark_tolerance if landmark_tolerance is not None else max(
        2 * h_t, 0.01 * float(np.linalg.norm(Vt.max(0) - Vt.min(0))))
    tol_s = landmark_tolerance if landmark_tolerance is not None else max(
        2 * h_s, 0.01 * float(np.linalg.norm(Vs.max(0) - Vs.min(0))))
    Bs, src_lm = _landmark_rows(source_landmarks, Vs, Fs, _Scene(Vs, Fs) if np.ndim(source_landmarks) == 2 else None,
                                tol_s, "source")
    _, tgt_lm = _landmark_rows(tl, Vt, Ft, scene_t, tol_t, "target")
    tgt_lm = tl  # constrain to the given points (they are on the surface within tolerance)

    # 1. similarity alignment on the landmarks
    s, R, t = similarity_transform(src_lm, tgt_lm)
    X0 = apply_transform(Vs, s, R, t)
    n = len(X0)

    # Smoothness energy on the displacement: bi-Laplacian of the aligned source, normalized so
    # the weights are scale-free (per-vertex units of the constraint terms).
    iso = isolated_vertices(Fs, n)
    K = smoothness_energy(X0, Fs, kind=smoothness)
    # Isolated vertices have no smoothness coupling: tie them to their aligned position.
    reg = sp.diags(np.where(iso, 1.0, 1e-9))
    Lmk = Bs.tocsr()

    from scipy.spatial import cKDTree

    curve_sets = []
    for rows_c, pts_c, w_c in curves:
        rows_c = sp.csr_matrix(rows_c)
        pts_c = np.asarray(pts_c, np.float64)
        if rows_c.shape[1] != n or pts_c.ndim != 2 or pts_c.shape[1] != 3 or len(pts_c) == 0:
            raise InputError(f"registration curve: rows must be (P, {n}) and points (Q, 3) with Q > 0, got "
                             f"{rows_c.shape} and {pts_c.shape}")
        curve_sets.append((rows_c, cKDTree(pts_c), pts_c, float(w_c)))
    reach = 8.0 * h_t if curve_reach is None else float(curve_reach)

    def curve_terms(X):
        """(A, b) of the line constraints at the current source positions (nearest target samples)."""
        A = sp.csr_matrix((n, n))
        b = np.zeros((n, 3))
        for rows_c, tree, pts_c, w_c in curve_sets:
            P = rows_c @ X
            dist, j = tree.query(P)
            keep = sp.diags((dist <= reach).astype(np.float64) * w_c)
            A = A + rows_c.T @ keep @ rows_c
            b = b + rows_c.T @ (keep @ (pts_c[j] - P))
        return A, b

    def solve(X, stiff, rows=None, targets=None, weights=None):
        A = stiff * K + reg + landmark_weight * (Lmk.T @ Lmk)
        b = landmark_weight * (Lmk.T @ (tgt_lm - Lmk @ X))
        if curve_sets and rows is not None:
            Ac, bc = curve_terms(X)
            A, b = A + Ac, b + bc
        if rows is not None:
            A = A + sp.diags(data_weight * weights)
            bd = np.zeros((n, 3))
            bd[rows] = data_weight * weights[rows][:, None] * (targets[rows] - X[rows])
            b = b + bd
        d = _solve_spd(A, b, "Laplacian registration")
        return X + d

    # 2. Laplacian deformation to the landmarks only
    X = solve(X0, stiffness[0])

    # 3-4. dense closest-point constraints, Laplacian registration, a few rounds
    max_d = 4.0 * h_t if max_distance is None else float(max_distance)
    # border_local[t, k]: local edge (corner k, corner k+1) of target triangle t is on the border
    _, inv, counts, _ = _edge_face_counts(Ft)
    border_local = (counts[inv] == 1).reshape(-1, 3)
    on_border_tri = border_local.any(axis=1)
    tn = face_normals(Vt, Ft)
    n_used = 0
    for stiff in stiffness:
        tri, bary, pts, dist = scene_t.query(X)
        vn = vertex_normals(X, Fs)
        ok = dist <= max_d
        ok &= np.einsum("ij,ij->i", vn, tn[tri]) >= normal_threshold
        # A foot point on the target border means the source hangs over the edge: no constraint.
        if on_border_tri.any():
            bt = on_border_tri[tri]
            if bt.any():
                # local edge k = (corner k, corner k+1) has the opposite barycentric coordinate k+2
                opp = bary[:, [2, 0, 1]]
                on_edge = (border_local[tri] & (opp < 1e-9)).any(axis=1)
                ok &= ~on_edge
        ok &= ~iso
        n_used = int(ok.sum())
        if n_used < 3:
            raise SolveError(f"registration: only {n_used} dense closest-point constraints survived the "
                             f"distance ({max_d:.3g} cm) and normal tests; check the landmarks / initial alignment")
        w = ok.astype(np.float64)
        targets = np.zeros((n, 3))
        targets[ok] = pts[ok]
        X = solve(X, stiff, rows=np.flatnonzero(ok), targets=targets, weights=w)

    # 5. final embedding and triangle correspondences
    tri, bary, pts, dist = scene_t.query(X)
    cent_s = X[Fs].mean(axis=1)
    s2t = scene_t.query(cent_s)[0]
    t2s = _Scene(X, Fs).query(Vt[Ft].mean(axis=1))[0]
    lm_err = np.linalg.norm(Lmk @ pts - tgt_lm, axis=1)
    return Registration(embedding=Embedding(tri, bary), deformed=X, similarity=(s, R, t),
                        source_to_target_tri=s2t, target_to_source_tri=t2s, distance=dist,
                        landmark_error=lm_err, n_constraints=n_used,
                        info={"source_mean_edge": h_s, "target_mean_edge": h_t, "max_distance": max_d})
