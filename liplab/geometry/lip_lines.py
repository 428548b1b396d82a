"""Lip contour lines on meshes: the semantic curves that anchor the §4.1 registration.

Landmarks and closest points alone let the tracker's mesh slide along the HQ surface: across the
vermilion (the lip is rounded, so a thinner tracker lip projects onto the wrong part of it) and
around the mouth. Both meshes show the same two lip lines, and matching them removes most of
that slide:

* the **vermilion border** (outer lip contour): on the tracker, an iso-line of its template's
  contour field (:func:`iso_line`); on the HQ reference, the edge of the red lip in the
  reference capture's images (:func:`vertex_colors`, :func:`vermilion_border`);
* the **inner lip edge**: on the tracker, the boundary of its mouth opening
  (:func:`boundary_vertices`); on the HQ reference, the lips' occluding contour seen from the
  frontal camera (:func:`silhouette_points`).

Pure functions on ``(V, F)`` arrays (cm); images are ``(H, W, 3)`` float arrays in [0, 1].
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from liplab.errors import InputError

__all__ = ["iso_line", "boundary_vertices", "silhouette_points", "vertex_colors", "smooth_vertex_field",
           "vermilion_border", "edges"]


def edges(F: np.ndarray) -> np.ndarray:
    """(E, 2) unique undirected edges (sorted vertex pairs) of triangles ``F`` (T, 3)."""
    F = np.asarray(F, dtype=np.int64)
    E = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    return np.unique(np.sort(E, axis=1), axis=0)


def iso_line(V: np.ndarray, F: np.ndarray, field: np.ndarray, level: float, *, mask: np.ndarray | None = None):
    """Points where the per-vertex scalar ``field`` (n,) crosses ``level`` on the edges of ``(V, F)``.

    Returns ``(points (P, 3), rows (P, n) csr)``: each point is a linear combination of the two
    edge vertices (``rows @ V == points``), so it follows the mesh when it deforms. ``mask`` (n,)
    bool keeps edges whose two vertices are both in it.
    """
    field = np.asarray(field, dtype=np.float64)
    E = edges(F)
    a, b = E[:, 0], E[:, 1]
    fa, fb = field[a] - level, field[b] - level
    cross = (fa * fb < 0) & np.isfinite(fa) & np.isfinite(fb)
    if mask is not None:
        cross &= mask[a] & mask[b]
    a, b = a[cross], b[cross]
    t = fa[cross] / (fa[cross] - fb[cross])
    n = len(V)
    P = len(a)
    rows = sp.csr_matrix((np.r_[1 - t, t], (np.r_[np.arange(P), np.arange(P)], np.r_[a, b])), shape=(P, n))
    return rows @ np.asarray(V, np.float64), rows


def boundary_vertices(F: np.ndarray, n: int, mask: np.ndarray | None = None) -> np.ndarray:
    """Sorted ids of the vertices on boundary edges (edges of one triangle), optionally within ``mask``."""
    F = np.asarray(F, dtype=np.int64)
    E = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    uniq, counts = np.unique(E, axis=0, return_counts=True)
    ids = np.unique(uniq[counts == 1])
    ids = ids[ids < n]
    return ids[mask[ids]] if mask is not None else ids


def silhouette_points(V: np.ndarray, F: np.ndarray, eye: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Occluding contour of ``(V, F)`` seen from the point ``eye`` (3,), on edges within ``mask``.

    An edge is on the contour when one of its two triangles faces the eye and the other faces
    away; the contour point is placed on the edge where the interpolated facing changes sign.
    Returns (Q, 3) points.
    """
    V = np.asarray(V, np.float64)
    F = np.asarray(F, np.int64)
    from liplab.geometry.mesh import vertex_normals

    N = vertex_normals(V, F)
    facing = np.einsum("ij,ij->i", N, np.asarray(eye, np.float64) - V)
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    front = np.einsum("ij,ij->i", fn, np.asarray(eye, np.float64) - V[F].mean(axis=1)) > 0
    he = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    fid = np.tile(np.arange(len(F)), 3)
    order = np.lexsort((he[:, 1], he[:, 0]))
    hs = he[order]
    same = np.flatnonzero(np.all(hs[1:] == hs[:-1], axis=1))
    fa, fb = fid[order[same]], fid[order[same + 1]]
    e = hs[same][front[fa] != front[fb]]
    e = e[mask[e[:, 0]] & mask[e[:, 1]]]
    a, b = e[:, 0], e[:, 1]
    denom = facing[a] - facing[b]
    t = np.clip(np.divide(facing[a], denom, out=np.full(len(a), 0.5), where=np.abs(denom) > 1e-12), 0.0, 1.0)
    return (1 - t)[:, None] * V[a] + t[:, None] * V[b]


def vertex_colors(V: np.ndarray, F: np.ndarray, views, *, min_facing: float = 0.3, tolerance: float = 0.02):
    """Colour of every vertex averaged over the views that see it.

    Args:
        views: list of ``(camera, image)``: a :class:`liplab.camera.PinholeCamera` and its
            (H, W, 3) float image in [0, 1] (pixel centres at +0.5, liplab's convention).
        min_facing: skip a view where the cosine between the vertex normal and the direction to the
            camera is below this (grazing views smear the colour across the lip edge).
        tolerance: a vertex is visible when the ray from the camera hits the mesh within this many
            cm of it (ray casting on the mesh itself).
    Returns:
        colors (n, 3) (facing-weighted mean; 0 where unseen) and weight (n,) (0 where unseen).
    """
    import open3d as o3d

    from liplab.geometry.mesh import vertex_normals

    V = np.asarray(V, np.float64)
    F = np.asarray(F, np.int64)
    N = vertex_normals(V, F)
    origin = V.mean(axis=0)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor((V - origin).astype(np.float32)), o3d.core.Tensor(F.astype(np.uint32)))
    acc = np.zeros((len(V), 3))
    wsum = np.zeros(len(V))
    for cam, img in views:
        img = np.asarray(img, np.float64)
        if img.ndim != 3 or img.shape[2] < 3:
            raise InputError(f"vertex_colors: camera {cam.name} image must be (H, W, 3), got {img.shape}")
        d = V - cam.center
        dist = np.linalg.norm(d, axis=1)
        d /= dist[:, None]
        facing = -np.einsum("ij,ij->i", N, d)
        rays = np.concatenate([np.broadcast_to(cam.center - origin, V.shape), d], axis=1).astype(np.float32)
        hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        px = cam.project(V) - 0.5
        H, W = img.shape[:2]
        ok = (np.abs(hit - dist) < tolerance) & (facing > min_facing) & (px[:, 0] >= 0) & (px[:, 1] >= 0) \
            & (px[:, 0] < W - 1) & (px[:, 1] < H - 1)
        x, y = px[ok, 0], px[ok, 1]
        x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
        fx, fy = (x - x0)[:, None], (y - y0)[:, None]
        col = (img[y0, x0, :3] * (1 - fx) * (1 - fy) + img[y0, x0 + 1, :3] * fx * (1 - fy)
               + img[y0 + 1, x0, :3] * (1 - fx) * fy + img[y0 + 1, x0 + 1, :3] * fx * fy)
        acc[ok] += col * facing[ok, None]
        wsum[ok] += facing[ok]
    colors = np.divide(acc, wsum[:, None], out=np.zeros_like(acc), where=wsum[:, None] > 0)
    return colors, wsum


def smooth_vertex_field(F: np.ndarray, values: np.ndarray, weight: np.ndarray, iterations: int = 3) -> np.ndarray:
    """Weighted one-ring averaging of a per-vertex scalar ``values`` (n,), ``iterations`` times
    (vertices of zero weight take their neighbours' value and do not contribute)."""
    n = len(values)
    E = edges(F)
    A = sp.coo_matrix((np.ones(len(E)), (E[:, 0], E[:, 1])), shape=(n, n))
    A = (A + A.T + sp.eye(n)).tocsr()
    w = np.asarray(weight, np.float64)
    x = np.where(w > 0, np.asarray(values, np.float64), 0.0)
    for _ in range(iterations):
        num, den = A @ (x * w), A @ w
        x = np.divide(num, den, out=np.zeros(n), where=den > 0)
        w = (den > 0).astype(np.float64)
    return x


def vermilion_border(V: np.ndarray, F: np.ndarray, lip_score: np.ndarray, seen: np.ndarray,
                     outer_landmarks: np.ndarray, *, camera=None, reach: float = 0.35) -> np.ndarray:
    """Points of the vermilion border on the HQ mesh: the outer edge of the red lip.

    ``lip_score`` (n,) is high on the lips (e.g. minus the green share of the colour), ``seen`` (n,)
    > 0 where it was observed. ``outer_landmarks`` (12, 3): landmarks 48-59, a closed loop around
    the lips on the border within the detector's error. The lip level is the median score of the
    seen vertices inside the loop (seen from the front: through ``camera``, a frontal
    :class:`~liplab.camera.PinholeCamera`, or along world z), the skin level that of a band just
    outside it; the lip region is the vertices above the halfway level, with holes filled (every
    non-lip part not connected to the skin far outside the loop — highlights, the mouth opening);
    the border is where the score crosses the level on the edges between the lip region and the
    skin, within ``reach`` cm of the loop. Returns (P, 3).
    """
    from matplotlib.path import Path as Polygon
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    V = np.asarray(V, np.float64)
    n = len(V)
    loop = np.asarray(outer_landmarks, np.float64)
    seg = np.linspace(0, 1, 16, endpoint=False)
    dense = (loop[:, None] * (1 - seg)[None, :, None] + np.roll(loop, -1, axis=0)[:, None] * seg[None, :, None])
    dist, _ = cKDTree(dense.reshape(-1, 3)).query(V)
    flat = (lambda X: camera.project(X)) if camera is not None else (lambda X: X[:, :2])  # noqa: E731
    inside = Polygon(flat(loop)).contains_points(flat(V))
    near = (dist < reach) & (seen > 0)
    lip_level = np.median(lip_score[near & inside]) if np.any(near & inside) else np.nan
    skin_level = np.median(lip_score[near & ~inside]) if np.any(near & ~inside) else np.nan
    if not (np.isfinite(lip_level) and np.isfinite(skin_level)) or lip_level <= skin_level:
        raise InputError("vermilion border: the reference images show no colour difference between the lips and "
                         "the skin around the outer-lip landmarks")
    level = 0.5 * (lip_level + skin_level)
    lip = (lip_score > level) & (seen > 0)
    region = inside | (dist < 2 * reach)           # the lips and a skin band around them
    # skin = the non-lip part of the region connected to its outer rim; everything else is lip
    E = edges(F)
    # (unseen vertices carry no colour: they never connect the mouth opening to the skin)
    # and the mouth opening, well inside the loop, is never skin (it touches the skin at the corners)
    nonlip = region & ~lip & (seen > 0) & ~(inside & (dist > 0.4 * reach))
    keep = nonlip[E[:, 0]] & nonlip[E[:, 1]]
    G = sp.coo_matrix((np.ones(int(keep.sum())), (E[keep, 0], E[keep, 1])), shape=(n, n))
    _, comp = connected_components(G, directed=False)
    rim = nonlip & ~inside & (dist > 1.5 * reach)
    skin = np.isin(comp, np.unique(comp[rim])) & nonlip
    mask = region & (near | inside)
    a, b = E[:, 0], E[:, 1]
    cross = mask[a] & mask[b] & (seen[a] > 0) & (seen[b] > 0) & (skin[a] != skin[b])
    a, b = a[cross], b[cross]
    fa, fb = lip_score[a] - level, lip_score[b] - level
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.clip(np.where(fa != fb, fa / (fa - fb), 0.5), 0.0, 1.0)
    return (1 - t)[:, None] * V[a] + t[:, None] * V[b]
