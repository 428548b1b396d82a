"""The coarse tracker's linear face model, built the way production trackers build theirs.

A *different*, coarser tessellation of the parameter domain (staggered rings, no mucosa: the
lips end at the inner lip edge), evaluated on the generic (mean) identity, in the tracker's own
model coordinate system (millimetres, origin near the nose, tilted), with

* an identity basis: derivatives of the neutral shape with respect to the identity parameters
  (scaled to one standard deviation of the population), and
* 75 linear expression blendshapes: difference shapes of 25 expression controls at three
  activation levels (1/3, 2/3, 1), all on the generic identity.

The blendshapes are not person-specific and the model is linear, so it cannot represent rolling
lips (a rotation of the cross-section), sticky lips (a contact phenomenon; no control at all),
the interaction of lip thickness with expressions, or compression bulges exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from liplab.synth import face as fm

# population spread of the identity parameters (cm or unitless), used to scale the identity basis
IDENTITY_STD = {"upper_height": 0.15, "lower_height": 0.18, "upper_fullness": 0.08, "lower_fullness": 0.08,
                "mouth_half_width": 0.22, "cupid_bow": 0.06, "philtrum": 0.05, "chin": 0.15,
                "face_width": 0.06, "nose": 0.12}
LEVELS = (1 / 3, 2 / 3, 1.0)
# The tracker's mouth-region mask (the correction layer's region and the metric's alignment region):
# the mouth region of the parameter domain plus the surrounding skin out to ~3 cm beyond the lips
# (chin top, nasolabial area), like the paper's Fig. 7. A tighter mask pins the layer's boundary
# where the coarse tracker is still wrong and caps what any correction can achieve.
CORRECTION_T = fm.T_MOUTH + 0.25 * (1 - fm.T_MOUTH)
TRACKED_CONTROLS = tuple(c for c in fm.CONTROLS if c != "sticky")   # 25 controls -> 75 blendshapes

# model coordinates: X_model = MODEL_SCALE * R_MODEL^T (X_face - MODEL_ORIGIN)  (mm, own origin/orientation)
MODEL_SCALE = 10.0
MODEL_ORIGIN = np.array([0.0, 3.7, 2.4])
_ax, _ay = np.deg2rad(9.0), np.deg2rad(-4.0)
R_MODEL = (np.array([[1, 0, 0], [0, np.cos(_ax), -np.sin(_ax)], [0, np.sin(_ax), np.cos(_ax)]])
           @ np.array([[np.cos(_ay), 0, np.sin(_ay)], [0, 1, 0], [-np.sin(_ay), 0, np.cos(_ay)]]))


def face_to_model(X: np.ndarray) -> np.ndarray:
    """Face space (cm) → tracker model space (mm, rotated, shifted). X: (..., 3)."""
    return MODEL_SCALE * (X - MODEL_ORIGIN) @ R_MODEL


def model_to_face(Y: np.ndarray) -> np.ndarray:
    """Inverse of :func:`face_to_model`."""
    return (Y / MODEL_SCALE) @ R_MODEL.T + MODEL_ORIGIN


@dataclass
class TrackerModel:
    """Linear model ``V = neutral + identity_basis · alpha + blendshapes · w`` in model space (mm).

    Attributes:
        faces: (T, 3) tracker triangles.
        neutral: (V, 3) generic neutral.
        identity_basis: (K, V, 3) one-standard-deviation identity directions.
        blendshapes: (75, V, 3) expression difference shapes.
        blendshape_names: 75 names "<control>@<level>".
        landmark_tri, landmark_bary: (68,), (68, 3) embedding of the 68 landmarks on the mesh.
        mouth_vertices, lip_vertices: (V,) bool masks (correction region, metric region).
        contour_field: (V,) scalar whose iso-line ``contour_level`` is the outer lip contour.
        u, t: (V,) parameters (the synthetic world's truth; not used by the pipeline).
    """

    faces: np.ndarray
    neutral: np.ndarray
    identity_basis: np.ndarray
    blendshapes: np.ndarray
    blendshape_names: list
    landmark_tri: np.ndarray
    landmark_bary: np.ndarray
    mouth_vertices: np.ndarray
    lip_vertices: np.ndarray
    contour_field: np.ndarray
    contour_level: float
    u: np.ndarray
    t: np.ndarray

    @property
    def n_vertices(self) -> int:
        return self.neutral.shape[0]

    def shape(self, alpha: np.ndarray, w: np.ndarray) -> np.ndarray:
        """Model-space vertices (..., V, 3) for identity coefficients (..., K) and weights (..., 75)."""
        return (self.neutral + np.tensordot(alpha, self.identity_basis, axes=(-1, 0))
                + np.tensordot(w, self.blendshapes, axes=(-1, 0)))

    def landmarks(self, V: np.ndarray) -> np.ndarray:
        """(..., 68, 3) landmark positions on vertices V (..., V, 3)."""
        tri = self.faces[self.landmark_tri]                         # (68, 3)
        return np.einsum("...lkc,lk->...lc", V[..., tri, :], self.landmark_bary)

    def to_arrays(self) -> dict:
        return {k: np.asarray(getattr(self, k)) for k in
                ("faces", "neutral", "identity_basis", "blendshapes", "landmark_tri", "landmark_bary",
                 "mouth_vertices", "lip_vertices", "contour_field", "u", "t")}


def embed_params(topo: fm.Topology, params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Triangle ids and barycentrics of (u, t) parameter points on a topology's parameter-domain mesh."""
    F = topo.faces
    u3 = topo.u[F]
    t3 = topo.t[F]
    u3 = np.where(u3 - u3[:, :1] > 0.5, u3 - 1.0, np.where(u3 - u3[:, :1] < -0.5, u3 + 1.0, u3))
    tris, barys = np.zeros(len(params), np.int64), np.zeros((len(params), 3))
    for k, (pu, pt) in enumerate(params):      # 68 points x all triangles, vectorized over triangles
        best = None
        for shift in (0.0, 1.0, -1.0):
            a = np.stack([u3[:, 0], t3[:, 0]], -1)
            e1 = np.stack([u3[:, 1] - u3[:, 0], t3[:, 1] - t3[:, 0]], -1)
            e2 = np.stack([u3[:, 2] - u3[:, 0], t3[:, 2] - t3[:, 0]], -1)
            d = np.array([pu + shift, pt]) - a
            det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
            with np.errstate(divide="ignore", invalid="ignore"):
                l1 = (d[:, 0] * e2[:, 1] - d[:, 1] * e2[:, 0]) / det
                l2 = (e1[:, 0] * d[:, 1] - e1[:, 1] * d[:, 0]) / det
            l0 = 1 - l1 - l2
            worst = np.minimum(np.minimum(l0, l1), l2)
            worst[~np.isfinite(worst)] = -np.inf
            i = int(np.argmax(worst))
            if best is None or worst[i] > best[0]:
                best = (worst[i], i, np.array([l0[i], l1[i], l2[i]]))
        _, tris[k], b = best
        b = np.clip(b, 0, None)
        barys[k] = b / b.sum()
    return tris, barys


def build_tracker_model() -> TrackerModel:
    """Build the tracker's linear model on the generic identity (deterministic, ~0.2 s)."""
    topo = fm.tracker_topology()
    zero = np.zeros((1, fm.N_CONTROLS))
    neutral_face = fm.evaluate(fm.GENERIC, zero, topo)[0]
    neutral = face_to_model(neutral_face)
    # identity basis: central differences of the neutral w.r.t. each identity parameter
    basis = []
    for name in fm.SHAPE_PARAMS:
        step = IDENTITY_STD[name]
        plus = fm.Identity(**{**fm.GENERIC.to_dict(), name: getattr(fm.GENERIC, name) + 0.5 * step})
        minus = fm.Identity(**{**fm.GENERIC.to_dict(), name: getattr(fm.GENERIC, name) - 0.5 * step})
        diff = fm.evaluate(plus, zero, topo)[0] - fm.evaluate(minus, zero, topo)[0]
        basis.append(MODEL_SCALE * diff @ R_MODEL)
    # expression blendshapes: difference shapes of each control at three levels
    names, ctrl = [], []
    for c in TRACKED_CONTROLS:
        for a in LEVELS:
            names.append(f"{c}@{a:.2f}")
            ctrl.append(fm.controls(**{c: a}))
    expr = fm.evaluate(fm.GENERIC, np.array(ctrl), topo)
    blend = MODEL_SCALE * (expr - neutral_face[None]) @ R_MODEL
    tri, bary = embed_params(topo, fm.landmark_params())
    return TrackerModel(
        faces=topo.faces, neutral=neutral, identity_basis=np.array(basis), blendshapes=blend,
        blendshape_names=names, landmark_tri=tri, landmark_bary=bary,
        mouth_vertices=topo.t <= CORRECTION_T + 1e-9, lip_vertices=topo.lip_vertices(),
        contour_field=topo.s, contour_level=fm.S_BORDER, u=topo.u, t=topo.t)
