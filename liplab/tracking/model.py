"""The tracker's linear face model: ``V = neutral + identity_basis · alpha + blendshapes · w``.

A model file is a liplab model archive (:mod:`liplab.modelio`: ``.npz`` + JSON metadata, never
pickle) with ``kind = "tracker_model"`` and these arrays (V vertices, T triangles, K identity
directions, B blendshapes, L = 68 landmarks):

=================  ===========  ==================================================================
faces              (T, 3) int   triangles of the tracker topology
neutral            (V, 3)       neutral shape in *model space* (any units; ``meta["units"]``)
identity_basis     (K, V, 3)    identity directions, each one standard deviation of the population
blendshapes        (B, V, 3)    expression difference shapes (weights in [0, 1])
landmark_tri       (L,) int     triangle of each of the 68 iBUG landmarks
landmark_bary      (L, 3)       barycentric coordinates of each landmark in its triangle
mouth_vertices     (V,) bool    the mouth region (correction region, rigid alignment for metrics)
lip_vertices       (V,) bool    the lips (error metric region)
contour_field      (V,)         optional: scalar whose iso-line ``meta["contour_level"]`` is the
                                outer lip contour
u, t               (V,)         optional: parameters of the synthetic world (never used here)
=================  ===========  ==================================================================

Metadata: ``units`` ("mm", "cm" or "m", optionally followed by a comment; default "cm") gives the
unit of model space, from which the tracker's prior on the model→world scale follows (world is
cm); ``blendshape_names`` (B strings). The file format version is checked by
:func:`liplab.modelio.load_model`; :meth:`FaceModel.load` also checks ``kind``, every shape and
index range, and (optionally) a topology hash, so a model of another topology or version is a
one-line :class:`~liplab.errors.InputError`, never a silently wrong mesh.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np

from liplab.errors import InputError

__all__ = ["FaceModel", "N_LANDMARKS", "UNIT_TO_CM", "topology_hash"]

N_LANDMARKS = 68
MODEL_KIND = "tracker_model"
UNIT_TO_CM = {"mm": 0.1, "cm": 1.0, "m": 100.0}
_REQUIRED = ("faces", "neutral", "identity_basis", "blendshapes", "landmark_tri", "landmark_bary",
             "mouth_vertices", "lip_vertices")


def topology_hash(faces: np.ndarray, n_vertices: int) -> str:
    """Short stable hash (16 hex digits) of a triangle topology: vertex count + face indices."""
    h = hashlib.sha1(f"{int(n_vertices)}:".encode())
    h.update(np.ascontiguousarray(faces, dtype="<i8").tobytes())
    return h.hexdigest()[:16]


class FaceModel:
    """A linear face model (identity basis + expression blendshapes) with 68 embedded landmarks.

    Build with :meth:`load` (a model file) or :meth:`from_arrays`. Attributes are read-only numpy
    arrays (float64 geometry, int64 indices, bool masks); see the module docstring for shapes.
    """

    def __init__(self, arrays: dict[str, np.ndarray], meta: dict | None = None, *, source: str = "<arrays>"):
        meta = dict(meta or {})
        what = f"tracker model {source}"
        missing = [k for k in _REQUIRED if k not in arrays]
        if missing:
            raise InputError(f"{what} lacks array(s) {', '.join(missing)} (not a tracker model?)")
        try:
            neutral = np.asarray(arrays["neutral"], dtype=np.float64)
            ident = np.asarray(arrays["identity_basis"], dtype=np.float64)
            blend = np.asarray(arrays["blendshapes"], dtype=np.float64)
            bary = np.asarray(arrays["landmark_bary"], dtype=np.float64)
        except (TypeError, ValueError) as err:
            raise InputError(f"{what}: geometry arrays must be numeric ({err})") from None
        faces = np.asarray(arrays["faces"])
        ltri = np.asarray(arrays["landmark_tri"])
        if neutral.ndim != 2 or neutral.shape[1] != 3 or len(neutral) < 3:
            raise InputError(f"{what}: neutral must be (V, 3), got {neutral.shape}")
        V = len(neutral)
        if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0 or not np.issubdtype(faces.dtype, np.integer):
            raise InputError(f"{what}: faces must be an integer (T, 3) array, got {faces.dtype} {faces.shape}")
        if faces.min() < 0 or faces.max() >= V:
            raise InputError(f"{what}: face indices {faces.min()}..{faces.max()} are outside 0..{V - 1} "
                             f"(faces and neutral come from different topologies)")
        for name, arr in (("identity_basis", ident), ("blendshapes", blend)):
            if arr.ndim != 3 or arr.shape[1:] != (V, 3) or arr.shape[0] == 0:
                raise InputError(f"{what}: {name} must be (n, {V}, 3) for the {V}-vertex neutral, got {arr.shape}")
        T = len(faces)
        if ltri.shape != (N_LANDMARKS,) or not np.issubdtype(ltri.dtype, np.integer):
            raise InputError(f"{what}: landmark_tri must be {N_LANDMARKS} integer triangle ids, got {ltri.shape}")
        if ltri.min() < 0 or ltri.max() >= T:
            raise InputError(f"{what}: landmark_tri {ltri.min()}..{ltri.max()} outside the {T} triangles")
        if bary.shape != (N_LANDMARKS, 3) or np.abs(bary.sum(1) - 1).max() > 1e-4 or bary.min() < -1e-4:
            raise InputError(f"{what}: landmark_bary must be ({N_LANDMARKS}, 3) barycentric coordinates "
                             f"(non-negative, rows summing to 1)")
        for name in ("mouth_vertices", "lip_vertices"):
            m = np.asarray(arrays[name])
            if m.shape != (V,) or m.dtype != bool:
                raise InputError(f"{what}: {name} must be a ({V},) bool mask, got {m.dtype} {m.shape}")
            if m.sum() < 3:
                raise InputError(f"{what}: {name} selects fewer than 3 vertices")
        for name, arr in (("neutral", neutral), ("identity_basis", ident), ("blendshapes", blend),
                          ("landmark_bary", bary)):
            if not np.isfinite(arr).all():
                raise InputError(f"{what}: {name} has NaN or Inf values")
        kind = meta.get("kind", MODEL_KIND)
        if kind != MODEL_KIND:
            raise InputError(f"{what} is a {kind!r} model, not a {MODEL_KIND!r}")
        names = meta.get("blendshape_names")
        if names is not None and len(names) != len(blend):
            raise InputError(f"{what}: {len(names)} blendshape_names for {len(blend)} blendshapes")
        units = str(meta.get("units", "cm")).split()[0] if meta.get("units") else "cm"
        if units not in UNIT_TO_CM:
            raise InputError(f"{what}: unknown model units {meta.get('units')!r} (use mm, cm or m)")

        self.source = source
        self.meta = meta
        self.faces = np.ascontiguousarray(faces, dtype=np.int64)
        self.neutral = neutral
        self.identity_basis = ident
        self.blendshapes = blend
        self.landmark_tri = ltri.astype(np.int64)
        self.landmark_bary = bary
        self.mouth_vertices = np.asarray(arrays["mouth_vertices"], dtype=bool)
        self.lip_vertices = np.asarray(arrays["lip_vertices"], dtype=bool)
        self.contour_field = np.asarray(arrays["contour_field"], np.float64) if "contour_field" in arrays else None
        self.contour_level = meta.get("contour_level")
        self.units = units
        self.unit_scale = UNIT_TO_CM[units]
        self.blendshape_names = list(names) if names is not None else [f"bs{i:02d}" for i in range(len(blend))]
        self.topology_hash = topology_hash(self.faces, V)
        # Landmarks are linear in (alpha, w): precompute the landmark rows of every basis once.
        tri = self.faces[self.landmark_tri]                                      # (68, 3)
        self.landmark_neutral = np.einsum("lkc,lk->lc", neutral[tri], bary)      # (68, 3)
        self.landmark_identity = np.einsum("nlkc,lk->nlc", ident[:, tri], bary)  # (K, 68, 3)
        self.landmark_blend = np.einsum("nlkc,lk->nlc", blend[:, tri], bary)     # (B, 68, 3)
        # flattened (B, V*3) matrix for fast batched evaluation (one GEMM per take)
        self._blend_flat = blend.reshape(len(blend), -1)
        self._ident_flat = ident.reshape(len(ident), -1)
        for a in (self.faces, self.neutral, self.identity_basis, self.blendshapes, self.landmark_tri,
                  self.landmark_bary, self.mouth_vertices, self.lip_vertices, self.landmark_neutral,
                  self.landmark_identity, self.landmark_blend):
            a.flags.writeable = False

    # ------------------------------------------------------------------ construction
    @classmethod
    def load(cls, path: str | os.PathLike, *, expect_topology: str | None = None) -> "FaceModel":
        """Read a tracker model file; InputError on a wrong format version, kind, shapes or topology.

        ``expect_topology``: the :func:`topology_hash` the caller's data was made with (e.g. stored
        beside a subject's identity); a different model topology is refused.
        """
        from liplab.modelio import load_model

        arrays, meta = load_model(path)
        model = cls(arrays, meta, source=str(path))
        if expect_topology is not None and model.topology_hash != expect_topology:
            raise InputError(f"tracker model {path} has topology {model.topology_hash} but the data was made "
                             f"with topology {expect_topology}")
        return model

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], meta: dict | None = None) -> "FaceModel":
        return cls(arrays, meta)

    @classmethod
    def for_dataset(cls, root: str | os.PathLike) -> "FaceModel":
        """The model a dataset ships at ``<root>/tracker/model.npz``."""
        path = Path(root) / "tracker" / "model.npz"
        if not path.is_file():
            raise InputError(f"dataset {root} has no tracker model ({path}); pass a model file with --model")
        return cls.load(path)

    # ------------------------------------------------------------------ sizes
    @property
    def n_vertices(self) -> int:
        return self.neutral.shape[0]

    @property
    def n_identity(self) -> int:
        return self.identity_basis.shape[0]

    @property
    def n_blendshapes(self) -> int:
        return self.blendshapes.shape[0]

    # ------------------------------------------------------------------ evaluation
    def shape(self, alpha, w) -> np.ndarray:
        """Model-space vertices ``(..., V, 3)`` for identity ``alpha (K,)`` and weights ``w (..., B)``.

        ``alpha`` may also be batched ``(..., K)`` (broadcast against ``w``).
        """
        alpha = np.asarray(alpha, dtype=np.float64)
        w = np.asarray(w, dtype=np.float64)
        if alpha.shape[-1:] != (self.n_identity,):
            raise InputError(f"identity coefficients must have {self.n_identity} entries, got {alpha.shape}")
        if w.shape[-1:] != (self.n_blendshapes,):
            raise InputError(f"expression weights must have {self.n_blendshapes} entries, got {w.shape}")
        flat = alpha @ self._ident_flat + w @ self._blend_flat        # one GEMM for all frames
        return self.neutral + flat.reshape(flat.shape[:-1] + (self.n_vertices, 3))

    def stable_vertices(self, frac: float = 0.05) -> np.ndarray:
        """(V,) bool: skull-attached vertices — outside the mouth region and moved by no blendshape by
        more than ``frac`` of the largest blendshape motion (rigid alignments use them)."""
        motion = np.linalg.norm(self.blendshapes, axis=-1).max(axis=0)
        return (~self.mouth_vertices) & (motion <= frac * motion.max())

    def landmarks(self, V: np.ndarray) -> np.ndarray:
        """``(..., 68, 3)`` landmark positions on vertices ``V (..., V, 3)``."""
        V = np.asarray(V, dtype=np.float64)
        if V.shape[-2:] != (self.n_vertices, 3):
            raise InputError(f"vertices must be (..., {self.n_vertices}, 3), got {V.shape}")
        tri = self.faces[self.landmark_tri]
        return np.einsum("...lkc,lk->...lc", V[..., tri, :], self.landmark_bary)

    def landmark_base(self, alpha) -> np.ndarray:
        """(68, 3) neutral landmarks of identity ``alpha`` (model space)."""
        return self.landmark_neutral + np.tensordot(np.asarray(alpha, np.float64), self.landmark_identity, 1)

    def __repr__(self) -> str:
        return (f"FaceModel({self.source}, V={self.n_vertices}, T={len(self.faces)}, K={self.n_identity}, "
                f"B={self.n_blendshapes}, units={self.units}, topology={self.topology_hash})")
