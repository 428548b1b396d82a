"""Robust features for lip shape correction (paper §5.1).

A frame's feature vector joins

* the **PCA shape vector**: PCA of the tracker's 75 expression blendshapes (displacements on the
  mouth region), keeping 99% of their energy; the canonical tracked shape ``C_f - C_0`` is
  projected onto it (the paper got 33 components), and
* **20 contour distances** measured in the inner and outer lip likelihood maps ``B^I``, ``B^O``:
  on the tracker template an iso-line of a scalar field marks the outer lip contour; 10 points
  on it are projected into the image with the tracked mesh; from each, the search follows the
  projected gradient of the iso-line field for the nearest maximum of ``B^O`` (the detected
  outer contour point), then continues into the mouth for the first maximum of ``B^I`` (the
  detected inner contour point). The features are, per sample point, the signed offset of the
  detected outer contour from the tracked one along the search line, and the distance between
  the detected outer and inner points (the visible lip thickness), both divided by the
  inter-ocular distance (so they do not depend on the distance to the camera).

Decisions where the paper is terse: the PCA is uncentred (the neutral is the natural origin of
blendshape displacements) and restricted to the mouth-region vertices; "10 distances on the outer
contour" are the signed outer offsets of the 10 samples (5 on each lip) relative to the tracked
contour, which is what makes them *relative* features.

Beyond the paper (its stated limitation): with ``rotation_compensation`` the detected points are
back-projected onto the tracked face mesh and the distances are measured in the tracker's model
space, with the tracked head rotation undone, so head rotation needs no extra training data.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from liplab.errors import InputError

FEATURE_SETS = ("pca", "distances", "combined")
N_SAMPLES = 10                       # contour sample points (5 upper lip, 5 lower lip)
# angular positions of the samples around the mouth (0 = subject's left corner, counter-clockwise
# seen from the front: upper lip first, then lower lip)
SAMPLE_ANGLES_DEG = np.array([30.0, 60.0, 90.0, 120.0, 150.0, 210.0, 240.0, 270.0, 300.0, 330.0])


# ------------------------------------------------------------------------------------------- PCA
@dataclass
class ShapePCA:
    """Uncentred PCA of blendshape displacements on a vertex subset.

    Attributes:
        vertices: (Vm,) indices of the vertices used.
        components: (K, 3 Vm) orthonormal rows.
        energy: (K,) fraction of the total energy explained by each component.
    """

    vertices: np.ndarray
    components: np.ndarray
    energy: np.ndarray

    @classmethod
    def fit(cls, blendshapes: np.ndarray, vertex_mask: np.ndarray, *, keep: float = 0.99) -> "ShapePCA":
        """Keep the smallest number of components that explain ``keep`` of the blendshapes' energy."""
        B = np.asarray(blendshapes, dtype=np.float64)
        idx = np.flatnonzero(np.asarray(vertex_mask, bool))
        if B.ndim != 3 or B.shape[2] != 3 or idx.size == 0:
            raise InputError(f"blendshapes must be (K, V, 3) and the vertex mask non-empty, got {B.shape}")
        D = B[:, idx, :].reshape(B.shape[0], -1)
        _, s, Vt = np.linalg.svd(D, full_matrices=False)
        e = s ** 2 / max(float((s ** 2).sum()), 1e-300)
        k = int(np.searchsorted(np.cumsum(e), keep) + 1)
        return cls(vertices=idx, components=Vt[:k], energy=e[:k])

    @property
    def n_components(self) -> int:
        return int(self.components.shape[0])

    def transform(self, C: np.ndarray, C0: np.ndarray) -> np.ndarray:
        """(F, K) coefficients of canonical shapes C (F, V, 3) relative to the neutral C0 (V, 3)."""
        C = np.asarray(C)
        # a flat gather of the mouth vertices' coordinates (vertex-major xyz, as the components)
        cols = (3 * self.vertices[:, None] + np.arange(3)).reshape(-1)
        d = C.reshape(len(C), -1).take(cols, axis=1) - np.asarray(C0).reshape(-1)[cols]
        return d @ self.components.T


# --------------------------------------------------------------------------- contour samples
@dataclass
class ContourSamples:
    """Points on the template's outer-contour iso-line and a little outside it, as sparse weights.

    ``on @ V`` (N_SAMPLES, 3) are the contour points of a mesh with vertices V (same topology);
    ``out @ V`` the points on a slightly higher iso-value at the same angles: ``out - on`` follows the
    field's gradient (outward, away from the mouth opening).
    """

    on: sp.csr_matrix
    out: sp.csr_matrix
    normal: np.ndarray          # (3,) normal of the iso-line's plane in template space (toward the front)

    def points(self, V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(F, N, 3) on-contour and outside points for vertices (F, V, 3) or (V, 3)."""
        V = np.asarray(V, dtype=np.float64)
        single = V.ndim == 2
        Vb = V[None] if single else V
        # sparse (N, k) times (k, F*3) over the k vertices the weights touch: all frames in one
        # product, without reordering every vertex of every frame (same entries, same sums)
        nz = np.union1d(self.on.indices, self.out.indices)
        flat = Vb[:, nz, :].transpose(1, 0, 2).reshape(nz.size, -1)
        on = (self.on[:, nz] @ flat).reshape(-1, len(Vb), 3).transpose(1, 0, 2)
        out = (self.out[:, nz] @ flat).reshape(-1, len(Vb), 3).transpose(1, 0, 2)
        return (on[0], out[0]) if single else (on, out)


def _isoline_points(V, F, field, level):
    """Crossings of ``field == level`` on mesh edges: points (P, 3) and sparse weights (P, V)."""
    fv = field[F]                                                # (T, 3)
    rows, vals, pts = [], [], []
    for a, b in ((0, 1), (1, 2), (2, 0)):
        fa, fb = fv[:, a], fv[:, b]
        cross = (fa - level) * (fb - level) < 0
        t = (level - fa[cross]) / (fb[cross] - fa[cross])
        ia, ib = F[cross, a], F[cross, b]
        pts.append(V[ia] * (1 - t)[:, None] + V[ib] * t[:, None])
        rows.append(np.stack([ia, ib], 1))
        vals.append(np.stack([1 - t, t], 1))
    P = np.concatenate(pts)
    E = np.concatenate(rows)
    W = np.concatenate(vals)
    # every edge is seen from both of its triangles: keep one crossing per edge
    key = np.sort(E, axis=1)
    _, first = np.unique(key, axis=0, return_index=True)
    return P[first], E[first], W[first]


def contour_samples(neutral: np.ndarray, faces: np.ndarray, field: np.ndarray, level: float,
                    mouth_vertices: np.ndarray, *, outside: float = 0.06,
                    angles_deg: np.ndarray = SAMPLE_ANGLES_DEG) -> ContourSamples:
    """Sample the outer-contour iso-line of a tracker template at fixed angles around the mouth.

    The angles are measured in the plane of the iso-line (its two principal axes; the first is the
    mouth-width direction, oriented toward the subject's left = +x of the template, the second
    toward the nose), so the samples do not depend on the template's own coordinate frame.

    Args:
        neutral: (V, 3) template vertices; faces (T, 3).
        field: (V,) scalar field whose iso-line ``level`` is the outer lip contour (e.g. the lip
            profile parameter), increasing away from the mouth opening.
        mouth_vertices: (V,) bool, restricts the search to the mouth region.
        outside: offset of the second iso-line (field units) used for the search direction.
    """
    V = np.asarray(neutral, np.float64)
    F = np.asarray(faces)
    field = np.asarray(field, np.float64)
    inside = np.asarray(mouth_vertices, bool)
    Fm = F[inside[F].all(1)]
    if Fm.size == 0:
        raise InputError("contour samples: the mouth region has no faces")
    P0, E0, W0 = _isoline_points(V, Fm, field, level)
    P1, E1, W1 = _isoline_points(V, Fm, field, level + outside)
    if len(P0) < 2 * N_SAMPLES or len(P1) < 2 * N_SAMPLES:
        raise InputError(f"contour samples: the iso-line {level} of the contour field crosses only {len(P0)} "
                         f"mouth-region edges; check contour_field / contour_level of the tracker model")
    c = P0.mean(0)
    _, _, axes = np.linalg.svd(P0 - c, full_matrices=False)
    ax_w, ax_h = axes[0], axes[1]
    # orient: mouth width toward +x of the template, second axis toward the nose (+y)
    if ax_w[0] < 0:
        ax_w = -ax_w
    if ax_h[1] < 0:
        ax_h = -ax_h

    def angle(P):
        d = P - c
        return np.degrees(np.arctan2(d @ ax_h, d @ ax_w)) % 360.0

    def pick(P, E, W):
        ang = angle(P)
        rows, cols, vals = [], [], []
        for k, a in enumerate(angles_deg):   # 10 samples, a tiny loop over constants
            diff = (ang - a + 180) % 360 - 180
            lo = np.where(diff <= 0, diff, -np.inf)
            hi = np.where(diff > 0, diff, np.inf)
            i, j = int(np.argmax(lo)), int(np.argmin(hi))
            span = hi[j] - lo[i]
            t = 0.0 if not np.isfinite(span) or span == 0 else -lo[i] / span
            for idx, wgt in ((i, 1 - t), (j, t)):
                rows += [k, k]
                cols += list(E[idx])
                vals += list(W[idx] * wgt)
        M = sp.csr_matrix((vals, (rows, cols)), shape=(len(angles_deg), len(V)))
        M.sum_duplicates()
        return M

    normal = np.cross(ax_w, ax_h)
    return ContourSamples(on=pick(P0, E0, W0), out=pick(P1, E1, W1), normal=normal / np.linalg.norm(normal))


# -------------------------------------------------------------------------------- map search
def _bilinear(maps: np.ndarray, frame: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Sample maps (F, H, W) at float pixel coordinates (x right, y down; pixel centres at +0.5);
    samples outside the image read 0."""
    Fn, H, W = maps.shape
    xc, yc = x - 0.5, y - 0.5
    x0 = np.floor(xc).astype(np.int64)
    y0 = np.floor(yc).astype(np.int64)
    ax, ay = xc - x0, yc - y0
    flat = np.ascontiguousarray(maps).reshape(-1)
    base = frame * (H * W)
    out = np.zeros(x.shape, np.float64)
    for dx, dy, w in ((0, 0, (1 - ax) * (1 - ay)), (1, 0, ax * (1 - ay)), (0, 1, (1 - ax) * ay), (1, 1, ax * ay)):
        xi, yi = x0 + dx, y0 + dy
        ok = (xi >= 0) & (xi < W) & (yi >= 0) & (yi < H)
        # one flat gather with clipped indices, then zero outside: the same values as a masked
        # gather, several times faster than fancy indexing with three index arrays
        v = np.where(ok, flat.take(base + np.clip(yi, 0, H - 1) * W + np.clip(xi, 0, W - 1)), 0.0)
        out += w * v
    return out


def _peaks(profile: np.ndarray, threshold: float) -> np.ndarray:
    """Boolean local maxima (…, S) of sampled profiles above ``threshold``."""
    p = profile
    left = np.concatenate([np.full(p.shape[:-1] + (1,), -np.inf), p[..., :-1]], -1)
    right = np.concatenate([p[..., 1:], np.full(p.shape[:-1] + (1,), -np.inf)], -1)
    return (p >= left) & (p > right) & (p >= threshold)


def search_contours(p: np.ndarray, d: np.ndarray, outer: np.ndarray, inner: np.ndarray, reach: np.ndarray, *,
                    step: float = 0.5, threshold: float = 0.25, min_gap: float = 1.0):
    """Find the detected outer and inner contour along search lines.

    Each line is sampled every ``step`` pixels within ``reach`` of its start (bilinear in the
    maps); the outer point is the local maximum of B^O above ``threshold`` nearest to the start
    (ties toward the stronger one), the inner point the first local maximum of B^I above
    ``threshold`` met walking from the outer point into the mouth, at least ``min_gap`` and at most
    1.2 × reach away.

    Args:
        p: (F, N, 2) start points (tracked outer contour, pixels); d: (F, N, 2) unit directions
            pointing *out of* the mouth.
        outer, inner: (F, H, W) likelihood maps B^O, B^I in [0, 1].
        reach: (F,) search half-length in pixels.
    Returns:
        a (F, N) signed offset of the outer maximum from p along d (pixels; 0 where none found),
        b (F, N) distance from the outer maximum inward to the inner maximum (0 where none),
        found (F, N) bool (an outer maximum was found).
    """
    from liplab import _contour_search

    p = np.ascontiguousarray(p, dtype=np.float64)
    d = np.ascontiguousarray(d, dtype=np.float64)
    reach = np.ascontiguousarray(reach, dtype=np.float64)
    Fn, N, _ = p.shape
    a, b = np.zeros((Fn, N)), np.zeros((Fn, N))
    found = np.zeros((Fn, N), bool)
    if Fn:
        S = int(np.ceil(reach.max() / step))
        _contour_search.search(p, d, np.ascontiguousarray(outer), np.ascontiguousarray(inner), reach, S,
                               float(step), float(threshold), float(min_gap), a, b, found)
    return a, b, found


def search_contours_reference(p: np.ndarray, d: np.ndarray, outer: np.ndarray, inner: np.ndarray,
                              reach: np.ndarray, *, step: float = 0.5, threshold: float = 0.25, min_gap: float = 1.0):
    """:func:`search_contours` (same arguments and results) as numpy passes over all samples at once:
    the reference the compiled kernel (:mod:`liplab._contour_search`) is tested bitwise against."""
    Fn, N, _ = p.shape
    S = int(np.ceil(reach.max() / step))
    ts = np.arange(-S, S + 1) * step                                  # (2S+1,)
    tt = ts[None, None, :] * np.ones((Fn, N, 1))
    valid = np.abs(tt) <= reach[:, None, None]
    fr = np.broadcast_to(np.arange(Fn)[:, None, None], tt.shape)
    x = p[..., 0:1] + tt * d[..., 0:1]
    y = p[..., 1:2] + tt * d[..., 1:2]
    prof_o = np.where(valid, _bilinear(outer, fr, x, y), 0.0)
    pk = _peaks(prof_o, threshold) & valid
    # nearest maximum to the tracked point, ties toward the stronger one
    score = np.where(pk, -np.abs(tt) + 1e-3 * prof_o, -np.inf)
    j = np.argmax(score, axis=-1)
    found = np.isfinite(np.take_along_axis(score, j[..., None], -1)[..., 0])
    a = np.where(found, ts[j], 0.0)
    # continue from the outer point into the mouth (−d) for the first inner maximum
    tin = np.arange(0, 2 * S + 1) * step                                # distances inward
    ti = tin[None, None, :] * np.ones((Fn, N, 1))
    valid_i = (ti <= 1.2 * reach[:, None, None]) & (ti >= min_gap)
    xo = p[..., 0:1] + a[..., None] * d[..., 0:1] - ti * d[..., 0:1]
    yo = p[..., 1:2] + a[..., None] * d[..., 1:2] - ti * d[..., 1:2]
    fr2 = np.broadcast_to(np.arange(Fn)[:, None, None], ti.shape)
    prof_i = np.where(valid_i, _bilinear(inner, fr2, xo, yo), 0.0)
    pki = _peaks(prof_i, threshold) & valid_i
    first = np.where(pki.any(-1), np.argmax(pki, axis=-1), -1)
    b = np.where(first >= 0, tin[np.maximum(first, 0)], 0.0)
    return a, b, found


# ---------------------------------------------------------------------------------- features
def inter_ocular(landmarks: np.ndarray) -> np.ndarray:
    """Distance between the eye centres (means of landmarks 36-41 and 42-47), (...,)."""
    le = landmarks[..., 36:42, :].mean(-2)
    re = landmarks[..., 42:48, :].mean(-2)
    return np.linalg.norm(le - re, axis=-1)


def contour_distances(V_world: np.ndarray, camera, outer: np.ndarray, inner: np.ndarray, samples: ContourSamples,
                      landmark_points: np.ndarray, *, reach_iod: float = 0.25):
    """The 20 contour distances of §5.1 in the image (F, 20), plus the found flags (F, 10).

    Args:
        V_world: (F, V, 3) tracked meshes in world coordinates (cm).
        camera: the monocular :class:`~liplab.camera.PinholeCamera`.
        outer, inner: (F, H, W) likelihood maps.
        samples: :func:`contour_samples` of the tracker template.
        landmark_points: (F, 68, 3) the tracked mesh's landmark positions (world) for the
            inter-ocular distance.
    """
    on, out = samples.points(V_world)
    p = camera.project(on)
    q = camera.project(out)
    d = q - p
    d /= np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-9)
    iod = inter_ocular(camera.project(landmark_points))
    a, b, found = search_contours(p, d, outer, inner, reach_iod * iod)
    return np.concatenate([a, b], axis=1) / iod[:, None], found, (p, d, a, b)


def rotation_compensated_distances(V_world: np.ndarray, poses: np.ndarray, camera, samples: ContourSamples,
                                   search, iod_model: np.ndarray) -> np.ndarray:
    """The contour distances measured in the tracker's model space, with the head rotation undone.

    Each detected point (from the image search of :func:`contour_distances`) is back-projected onto
    the plane through its tracked 3D contour point whose normal is the template's mouth-plane normal
    rotated by the tracked pose, then mapped to model space with the inverse pose; offsets and lip
    thicknesses are measured there and divided by the model-space inter-ocular distance ``iod_model``
    (F,). A head turned away from the camera no longer shortens the distances.
    """
    p, d, a, b = search
    Fn, N, _ = p.shape
    on, _ = samples.points(V_world)                                   # (F, N, 3) tracked contour points
    R = poses[:, :3, :3]
    n = np.einsum("fij,j->fi", R, samples.normal)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    pts2 = np.stack([p, p + a[..., None] * d, p + (a - b)[..., None] * d], axis=2)   # (F, N, 3, 2)
    homog = np.concatenate([pts2, np.ones(pts2.shape[:-1] + (1,))], -1)
    dirs = homog @ np.linalg.inv(camera.K).T @ camera.R                              # world ray directions
    o = camera.center
    # ray o + s dirs meets the plane (X - on) . n = 0
    num = np.einsum("fnc,fc->fn", on - o, n)[..., None]
    den = np.einsum("fnkc,fc->fnk", dirs, n)
    X = o + dirs * (num / np.where(np.abs(den) < 1e-12, 1e-12, den))[..., None]
    # world -> model space: X = s R_m Y + t  =>  Y = R_m^T (X - t) / s
    sR = poses[:, :3, :3]
    Y = np.einsum("fnkc,fcd->fnkd", X - poses[:, None, None, :3, 3], np.linalg.inv(sR).transpose(0, 2, 1))
    P0, Po, Pi = Y[:, :, 0], Y[:, :, 1], Y[:, :, 2]
    offs = np.sign(a) * np.linalg.norm(Po - P0, axis=-1)
    thick = np.linalg.norm(Po - Pi, axis=-1)
    return np.concatenate([offs, thick], axis=1) / iod_model[:, None]
