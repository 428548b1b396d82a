"""Lip and mouth vertex masks and the outer-lip contour field of a face mesh, from its 68 landmarks.

Used by ``liplab convert reference`` and ``liplab convert tracker-model`` when the user gives no masks
of their own. Everything is measured in the mesh's *face frame*, built from the landmarks (iBUG 68
order) so that the mesh's own coordinate system (units, orientation, origin) does not matter:

* ``x``: from the centre of the right eye (36-41) to the centre of the left eye (42-47);
* ``y``: up, from the mouth centre (48-67) toward the eyes, made orthogonal to ``x``;
* ``z = x × y``: forward, out of the face; the origin is the centre of the outer lip loop (48-59).

Sizes are fractions of the mouth width ``w`` (distance of the mouth corners 48 and 54), so the rules
hold in mm, cm or any model units. The defaults reproduce the synthetic world's own masks from its
landmarks (tracker model: lip mask Jaccard 0.96, mouth mask 0.92; HQ reference: every lip vertex
found, plus some mucosa), which ``tests/test_capture_import.py`` checks:

* **lip mask**: vertices whose front view (``x, y``) lies inside the outer-lip landmark loop 48-59
  grown outward by ``lip_margin · w`` (default 0.10: the vermilion border's skin rim), and that lie
  within ``lip_depth · w`` (default 0.20) of a lip landmark (48-67) in 3D, which keeps the teeth,
  tongue and the back of a mouth bag out;
* **mouth mask** (the correction region): vertices within ``mouth_radius · w`` (default 0.6, about
  3 cm on an adult: chin top, nasolabial folds) of a lip vertex;
* **contour field**: ``r / r_outer(θ)`` in the front view, polar coordinates about the loop's centre,
  where ``r_outer(θ)`` is where the ray at angle ``θ`` leaves the outer-lip loop: 0 at the mouth
  centre, 1 (:data:`CONTOUR_LEVEL`) on the outer lip contour, growing outward across the skin. A
  mouth bag that reaches beyond the lips in the front view would cross 1 too: :func:`stray_contour`
  counts such crossings inside the mouth mask, and the importers refuse a derived field that has them
  (give a mouth mask without the bag, or a contour field of your own).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from liplab.errors import InputError

N_LANDMARKS = 68
OUTER_LIP = np.arange(48, 60)
INNER_LIP = np.arange(60, 68)
LIPS = np.arange(48, 68)
RIGHT_EYE = np.arange(36, 42)
LEFT_EYE = np.arange(42, 48)
CONTOUR_LEVEL = 1.0
LIP_MARGIN = 0.10
LIP_DEPTH = 0.20
MOUTH_RADIUS = 0.6
STRAY_REACH = 0.35


@dataclass
class FaceFrame:
    """The landmark-defined frame of a face: ``origin`` (3,), rows of ``axes`` = x, y, z; ``width`` = w."""

    origin: np.ndarray
    axes: np.ndarray
    width: float

    def local(self, X: np.ndarray) -> np.ndarray:
        """(..., 3) points in the face frame (x right-to-left eye, y up, z forward)."""
        return (np.asarray(X, np.float64) - self.origin) @ self.axes.T


def check_landmarks(L: np.ndarray, what: str) -> np.ndarray:
    L = np.asarray(L, dtype=np.float64)
    if L.shape != (N_LANDMARKS, 3):
        raise InputError(f"{what}: expected {N_LANDMARKS} 3D landmarks (68, 3), got shape {L.shape}")
    if not np.isfinite(L).all():
        raise InputError(f"{what}: landmarks have NaN or Inf coordinates")
    return L


def face_frame(L: np.ndarray, what: str = "landmarks") -> FaceFrame:
    """The face frame of 68 3D landmarks; InputError when they cannot define one (e.g. not iBUG order)."""
    L = check_landmarks(L, what)
    eyes = L[LEFT_EYE].mean(0) - L[RIGHT_EYE].mean(0)
    w = float(np.linalg.norm(L[54] - L[48]))
    iod = float(np.linalg.norm(eyes))
    if w <= 0 or iod <= 0:
        raise InputError(f"{what}: the mouth corners (48, 54) or the eye centres coincide; are they in iBUG 68 order?")
    x = eyes / iod
    up = 0.5 * (L[LEFT_EYE].mean(0) + L[RIGHT_EYE].mean(0)) - L[LIPS].mean(0)
    y = up - (up @ x) * x
    if np.linalg.norm(y) < 0.2 * np.linalg.norm(up) or np.linalg.norm(up) <= 0:
        raise InputError(f"{what}: the eyes are not above the mouth; are the landmarks in iBUG 68 order?")
    y /= np.linalg.norm(y)
    z = np.cross(x, y)
    origin = L[OUTER_LIP].mean(0)
    fr = FaceFrame(origin=origin, axes=np.stack([x, y, z]), width=w)
    # a face in iBUG order: the chin (8) below the mouth, the nose tip (30) in front of the eyes
    chin, nose = fr.local(L[8]), fr.local(L[30])
    eyes_z = fr.local(0.5 * (L[LEFT_EYE].mean(0) + L[RIGHT_EYE].mean(0)))[2]
    if chin[1] >= 0 or nose[2] <= eyes_z:
        raise InputError(f"{what}: the chin (8) is not below the mouth or the nose tip (30) not in front of the eyes; "
                         f"are the landmarks in iBUG 68 order (right eye 36-41 on the image's left)?")
    return fr


def _ray_exit(loop: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Distance from the origin at which rays of unit ``directions`` (N, 2) last cross the closed
    polygon ``loop`` (M, 2) (NaN when a ray misses it)."""
    a = loop
    b = np.roll(loop, -1, axis=0)
    e = b - a                                             # (M, 2)
    d = directions[:, None, :]                            # (N, 1, 2)
    # solve t d = a + s e  for t >= 0, 0 <= s <= 1  (2x2 per ray and edge, Cramer's rule)
    den = d[..., 0] * (-e[None, :, 1]) - d[..., 1] * (-e[None, :, 0])
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (a[None, :, 0] * (-e[None, :, 1]) - a[None, :, 1] * (-e[None, :, 0])) / den
        s = (d[..., 0] * a[None, :, 1] - d[..., 1] * a[None, :, 0]) / den
    ok = (np.abs(den) > 1e-12) & (t >= 0) & (s >= -1e-9) & (s <= 1 + 1e-9)
    t = np.where(ok, t, -np.inf)
    out = t.max(axis=1)
    return np.where(np.isfinite(out), out, np.nan)


def lip_mask(V: np.ndarray, L: np.ndarray, *, margin: float = LIP_MARGIN, depth: float = LIP_DEPTH) -> np.ndarray:
    """(V,) bool: the lip vertices by the module's rule."""
    from matplotlib.path import Path as Polygon
    from scipy.spatial import cKDTree

    fr = face_frame(L)
    P = fr.local(V)
    loop = fr.local(L[OUTER_LIP])[:, :2]
    rad = np.linalg.norm(loop, axis=1, keepdims=True)
    grown = loop * (1.0 + margin * fr.width / np.maximum(rad, 1e-12))
    inside = Polygon(grown).contains_points(P[:, :2])
    near = cKDTree(np.asarray(L, np.float64)[LIPS]).query(np.asarray(V, np.float64))[0] <= depth * fr.width
    return inside & near


def mouth_mask(V: np.ndarray, L: np.ndarray, lip: np.ndarray, *, radius: float = MOUTH_RADIUS) -> np.ndarray:
    """(V,) bool: vertices within ``radius · w`` of a lip vertex (the lips included)."""
    from scipy.spatial import cKDTree

    fr = face_frame(L)
    V = np.asarray(V, np.float64)
    if not lip.any():
        raise InputError("mouth mask: the lip mask is empty")
    d = cKDTree(V[lip]).query(V)[0]
    return d <= radius * fr.width


def contour_field(V: np.ndarray, L: np.ndarray) -> np.ndarray:
    """(V,) float64 field whose iso-line :data:`CONTOUR_LEVEL` is the outer lip contour (module rule)."""
    fr = face_frame(L)
    P = fr.local(V)
    loop = fr.local(L[OUTER_LIP])[:, :2]
    r = np.linalg.norm(P[:, :2], axis=1)
    dirs = P[:, :2] / np.maximum(r, 1e-12)[:, None]
    dirs[r < 1e-12] = (1.0, 0.0)
    r_out = _ray_exit(loop, dirs)
    # the origin (the loop's centroid) lies inside any sane loop, so every ray leaves it; a ray that does
    # not (a self-intersecting loop) falls back to the loop's mean radius
    r_out = np.where(np.isfinite(r_out) & (r_out > 0), r_out, np.linalg.norm(loop, axis=1).mean())
    return r / r_out


def stray_contour(V: np.ndarray, faces: np.ndarray, field: np.ndarray, level: float, mouth: np.ndarray,
                  L: np.ndarray, *, reach: float = STRAY_REACH) -> int:
    """How many crossings of the iso-line ``level`` on mouth-region edges lie farther than ``reach · w``
    from every outer-lip landmark: a derived contour that would also run across, e.g., a mouth bag
    wider than the lips (0 for a clean contour)."""
    from scipy.spatial import cKDTree

    from liplab.features import _isoline_points

    fr = face_frame(L)
    F = np.asarray(faces)
    Fm = F[np.asarray(mouth, bool)[F].all(1)]
    if len(Fm) == 0:
        return 0
    P, _, _ = _isoline_points(np.asarray(V, np.float64), Fm, np.asarray(field, np.float64), level)
    if len(P) == 0:
        return 0
    # distance to the outer-lip polyline, sampled densely (10 points per landmark segment)
    loop = np.asarray(L, np.float64)[OUTER_LIP]
    seg = np.linspace(0, 1, 10, endpoint=False)[:, None, None]
    dense = (loop[None] * (1 - seg) + np.roll(loop, -1, axis=0)[None] * seg).reshape(-1, 3)
    return int((cKDTree(dense).query(P)[0] > reach * fr.width).sum())


def regions(V: np.ndarray, L: np.ndarray, *, lip: np.ndarray | None = None, mouth: np.ndarray | None = None,
            what: str = "mesh") -> dict:
    """Lip mask, mouth mask and contour field of vertices ``V`` with landmarks ``L`` (68, 3); given masks
    are kept (checked). InputError when a mask comes out (or is given) with fewer than 3 vertices."""
    V = np.asarray(V, np.float64)
    L = check_landmarks(L, what)
    out = {}
    out["lip"] = lip_mask(V, L) if lip is None else lip
    out["mouth"] = mouth_mask(V, L, out["lip"]) if mouth is None else mouth
    for name in ("lip", "mouth"):
        m = out[name]
        if m.shape != (len(V),) or m.dtype != bool:
            raise InputError(f"{what}: the {name} mask must be ({len(V)},) bool, got {m.dtype} {m.shape}")
        if m.sum() < 3:
            raise InputError(f"{what}: the {name} mask selects {int(m.sum())} vertices (< 3); do the 68 landmarks lie "
                             f"on this mesh's lips, in iBUG order?")
    if not (out["lip"] <= out["mouth"]).all():
        out["mouth"] = out["mouth"] | out["lip"]
    out["field"] = contour_field(V, L)
    return out
