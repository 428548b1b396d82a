"""``liplab export --as blendshapes``: a take's corrected lips as a UsdSkel blendshape rig.

The rig reproduces the corrected mesh ``Corrected/<model>`` of one take (tracker topology) as

    world_f = J_f · (N + Σ_k w_fk · O_k)

* ``N``, the skinned mesh's rest points: the tracker's neutral for the subject (model neutral plus the
  subject's tracker identity ``/Subject/tracker`` alpha), in *rig space* = model space scaled to cm by the
  subject's model→world scale ``s0`` (the median scale of the take's poses; the liplab tracker's is
  constant);
* ``O_k``, ``UsdSkelBlendShape`` offsets (cm, rig space), authored sparsely (``pointIndices``):

  - the tracker model's expression blendshapes (``tracker/model.npz`` through
    :meth:`FaceModel.for_dataset`, 75 in the default model), named after its ``blendshape_names`` made
    valid identifiers (``jaw_open@0.33`` -> ``jaw_open_0_33``; the original in ``liplab:sourceName``);
  - corrective lip shapes ``lipCorrectiveNN_pos`` / ``_neg``: an uncentred PCA (SVD) of the
    corrected-minus-base offsets in rig space (pose removed), ``correctives`` components (default 8).
    Source: the subject's training takes (``kind = train``) that have ``Corrected/<model>``; when there
    are none, the exported take itself. The file says which: ``liplab:correctiveSource`` = ``training``
    | ``take`` and ``liplab:correctiveTakes`` (mesh prim and ``customLayerData``). Component j's
    coefficient c_j is bounded by [a⁻_j, a⁺_j] = 1.25 × the range of the source coefficients and
    authored as two shapes ``a⁺_j P_j`` and ``a⁻_j P_j`` with weights max(c, 0)/a⁺ and min(c, 0)/a⁻, so
    that every corrective weight is a plain 0..1 slider (Blender clamps shape-key values to their slider
    range, 0..1 by default);

* ``w_fk``, the per-frame ``blendShapeWeights`` of the ``SkelAnimation``: per frame, the bounded least
  squares fit, in rig space, of the corrected mesh with its pose removed,
  ``min ||A x − b_f||² + λ Σ_i ||A_i||² (x_i − x0_fi)²``, with the expression weights in ``bounds``
  (default [0, 1], as the tracker's), corrective coefficients in [a⁻, a⁺] and a small ridge (λ = 1e-4
  relative to each column's energy) toward the tracker's own weights (x0 = ``Tracker/Coarse
  liplab:weights``, 0 for the correctives). The ridge makes the solution unique and well conditioned:
  the tracker's blendshapes are linearly dependent (the ``@0.33``/``@0.67``/``@1.00`` levels of linear
  controls; rank 70 of 75 in the default model); it changes the residual by < 0.5 %. All frames are
  solved at once by a batched BVLS active-set method (:func:`bounded_lsq`; tests compare it with
  ``scipy.optimize.lsq_linear``);
* ``J_f``, the head pose: the take's ``Tracker/Coarse liplab:pose`` (model→world similarity) with the rig
  scale taken out, i.e. rigid (times ``s_f / s0``, 1 for the liplab tracker), on the skeleton's single
  root joint ``Head``: time-sampled ``translations`` / ``rotations`` / ``scales`` of the
  ``SkelAnimation``. Decision: a joint rather than the mesh's xform, so that the whole performance is one
  skeletal animation (what game engines' and DCC tools' skeletal importers read, and what a retargeting
  tool can edit), and the scale is baked into the rig so that the joint's half-precision ``scales`` are
  exactly 1.

The residual, per frame, is the distance of every vertex of the rig *as authored* (float32 offsets,
weights, quaternions; evaluated in float64) to the exact corrected mesh, in world cm. Its maximum and
mean per frame are the time-sampled ``liplab:residualMaxCm`` / ``liplab:residualMeanCm`` of the mesh
(overall: ``liplab:residualMaxCmOverall`` / ``liplab:residualMeanCmOverall`` and ``customLayerData``), and
are logged. ``keep_residual`` adds the exact corrected mesh as a point-cache layer on top: the sublayer
``<stem>_residual/residual.usdc`` (packaged inside a .usdz) holds
``/Take/Residual/Corrected_<model>_exact``, time-sampled points (world cm) and the per-vertex distance to
the rig (``primvars:liplab:residualCm``).

Layout of the exported stage (``/Take`` is the default prim)::

    /Take                              Xform, assembly; liplab:format = "liplab-export",
                                       liplab:exportAs = "blendshapes"
    /Take/Rig                          SkelRoot, component; extent time-sampled (the posed rig)
    /Take/Rig/Skeleton                 Skeleton: joint "Head", identity bind and rest transforms;
                                       skel:animationSource -> /Take/Rig/Animation
    /Take/Rig/Animation                SkelAnimation: Head translations/rotations/scales, blendShapes,
                                       blendShapeWeights (time-sampled)
    /Take/Rig/Corrected_<m>            Mesh (SkelBindingAPI): rest points N, skel:skeleton,
                                       skel:blendShapes, skel:blendShapeTargets; every point bound to
                                       joint 0 with weight 1 (constant primvars); residual attributes
    /Take/Rig/Corrected_<m>/<shape>    BlendShape: offsets, pointIndices, liplab:sourceName/shapeKind
    /Take/Cameras/<cam>                the take's calibrated cameras
    /Take/Residual/Corrected_<m>_exact (keep_residual; from the sublayer) the exact corrected mesh

Stage metadata as for ``liplab export``: cm, Y up, ``timeCodesPerSecond = framesPerSecond`` = fps, the
take's time codes. Written atomically (sidecar folder first, the file last) after ``pxr.UsdValidation``
has passed on it; bad input is refused before anything is written.

Blender 5 (bpy 5.0.1, checked by tests/test_export_dcc.py) imports the Skeleton as an armature with one
bone, the rig mesh with an Armature modifier and one shape key per blend shape, animated from
``blendShapeWeights``. Its importer ignores ``timeCodesPerSecond`` (one time code = one frame; the scene
keeps its rate) but imports a mesh's custom ``liplab:`` attributes as custom properties of the mesh
data, so the rate is in ``liplab:framesPerSecond``; ``liplab/dataset/blender_import.py`` (runs in
Blender, needs only bpy) imports a file and sets the scene's fps from it, and widens the shape keys'
slider ranges to ``liplab:expressionWeightBounds`` when those exceed [0, 1] (its docstring has the
two-line core for scripts of your own).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from liplab.dataset._layer import author_stage_metadata, open_stage, write_layer
from liplab.dataset.export_author import CAMERAS, define_export_root, export_prim_name
from liplab.dataset.export_select import read_series, select_meshes, take_label
from liplab.dataset.export_write import (check_not_dataset, check_out, check_sidecars, os_error, stage_sidecars,
                                         write_export)
from liplab.errors import InputError
from liplab.io_utils import UnitWriter

RIG = "/Take/Rig"
SKELETON = "/Take/Rig/Skeleton"
ANIMATION = "/Take/Rig/Animation"
RESIDUAL = "/Take/Residual"
JOINT = "Head"
EXPORT_AS = "blendshapes"
DEFAULT_CORRECTIVES = 8
MAX_CORRECTIVES = 64
RIDGE = 1e-4           # relative Tikhonov weight toward the tracker's weights (uniqueness, conditioning)
CORRECTIVE_MARGIN = 1.25  # corrective coefficient bounds: this times the range seen in the PCA source
BOUNDS_LIMIT = 10.0    # |bounds| limit: Blender's shape-key slider range is at most [-10, 10]
COARSE = "Tracker/Coarse"
RESIDUAL_COLOR = (0.1, 0.35, 0.8)
RIG_COLOR = (0.75, 0.45, 0.35)
CHUNK = 256            # frames per block (bounded memory)

@dataclass
class RigResult:
    """What :func:`export_blendshapes` wrote."""

    path: Path
    label: str
    which: str                      # "Corrected/<model>"
    frames: int
    fps: float
    start: int
    expression_shapes: int          # tracker blendshapes
    correctives: int                # PCA components (each one or two BlendShape prims)
    corrective_source: str          # "training" | "take"
    corrective_takes: list[str]
    shape_names: list[str]
    bounds: tuple[float, float]
    residual_max_cm: np.ndarray     # (F,)
    residual_mean_cm: np.ndarray    # (F,)
    cameras: list[str] = field(default_factory=list)
    files: list[Path] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    solve_seconds: float = 0.0
    solve_iterations: int = 0
    solve_fallback: int = 0         # frames the batched solver left to scipy.optimize.lsq_linear
    seconds: float = 0.0


# ---------------------------------------------------------------------- argument checks
def parse_bounds(spec) -> tuple[float, float]:
    """``"LO,HI"`` (or a pair) -> (lo, hi): the expression weights' bounds; InputError when unusable."""
    if isinstance(spec, str):
        parts = [p.strip() for p in spec.split(",")]
        if len(parts) != 2:
            raise InputError(f"--bounds must be LO,HI (two numbers), got {spec!r}")
        try:
            lo, hi = float(parts[0]), float(parts[1])
        except ValueError:
            raise InputError(f"--bounds must be LO,HI (two numbers), got {spec!r}") from None
    else:
        try:
            lo, hi = (float(v) for v in spec)
        except (TypeError, ValueError):
            raise InputError(f"bounds must be two numbers (lo, hi), got {spec!r}") from None
    if not (np.isfinite(lo) and np.isfinite(hi)):
        raise InputError(f"--bounds must be finite, got {lo:g},{hi:g}")
    if not lo < hi:
        raise InputError(f"--bounds: LO must be below HI, got {lo:g},{hi:g}")
    if lo > 0 or hi <= 0:
        raise InputError(f"--bounds must contain 0 (a weight of 0 is the shape switched off), got {lo:g},{hi:g}")
    if lo < -BOUNDS_LIMIT or hi > BOUNDS_LIMIT:
        raise InputError(f"--bounds must lie within [-{BOUNDS_LIMIT:g}, {BOUNDS_LIMIT:g}] (the widest shape-key "
                         f"slider range Blender allows), got {lo:g},{hi:g}")
    return lo, hi


def _check_correctives(n) -> int:
    if isinstance(n, bool) or int(n) != n or not 0 <= int(n) <= MAX_CORRECTIVES:
        raise InputError(f"--correctives must be a whole number of shapes in 0..{MAX_CORRECTIVES}, got {n}")
    return int(n)


# ---------------------------------------------------------------------- numerics
def invert_similarity(M: np.ndarray) -> np.ndarray:
    """Inverse of (..., 4, 4) similarity (or any affine) transforms, column-vector convention."""
    A = M[..., :3, :3]
    Ai = np.linalg.inv(A)
    out = np.zeros_like(M)
    out[..., :3, :3] = Ai
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Ai, M[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def apply_transform(M: np.ndarray, X: np.ndarray) -> np.ndarray:
    """(F, 4, 4) transforms applied to (F, V, 3) points (column vectors)."""
    return np.matmul(X, np.swapaxes(M[:, :3, :3], 1, 2)) + M[:, None, :3, 3]  # batched GEMM, not einsum


def quat_matrix(q: np.ndarray) -> np.ndarray:
    """(F, 3, 3) rotation matrices of (F, 4) quaternions (x, y, z, w), as USD applies them (no
    renormalization; column-vector convention)."""
    q = np.asarray(q, np.float64)
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], 1)


def joint_samples(poses: np.ndarray, s0: float):
    """Joint animation of ``poses`` (F, 4, 4) model→world similarities for a rig scaled by ``s0``.

    Returns (translations (F, 3) float32, rotations (F, 4) float32 (x, y, z, w), scales (F, 3) float16,
    J (F, 4, 4) float64: the rig→world transforms those authored values describe).
    """
    from scipy.spatial.transform import Rotation

    A = poses[:, :3, :3]
    s = np.cbrt(np.linalg.det(A))
    R = A / s[:, None, None]
    q = Rotation.from_matrix(R).as_quat().astype(np.float32)
    q *= np.where(q[:, 3:4] < 0, -1, 1).astype(np.float32)  # real part >= 0: no sign flips between frames
    t = poses[:, :3, 3].astype(np.float32)
    sc = np.repeat((s / s0)[:, None], 3, axis=1).astype(np.float16)
    J = np.zeros((len(poses), 4, 4))
    J[:, :3, :3] = quat_matrix(q) * sc.astype(np.float64)[:, None, :]
    J[:, :3, 3] = t
    J[:, 3, 3] = 1.0
    return t, q, sc, J


def bounded_lsq(G: np.ndarray, H: np.ndarray, lo: np.ndarray, hi: np.ndarray, *, start: np.ndarray | None = None,
                tol: float = 1e-10, max_iter: int = 400) -> tuple[np.ndarray, int, int]:
    """Minimize ``½ xᵀGx − h_fᵀx`` subject to ``lo <= x <= hi`` for every row ``h_f`` of ``H`` at once.

    That is the bounded least squares ``min ||A x − b_f||²`` with ``G = AᵀA`` (symmetric positive
    definite) and ``h_f = Aᵀ b_f``: the Stark & Parker BVLS active-set method (the method of
    ``scipy.optimize.lsq_linear(method="bvls")``), run on all frames in lock step. Per iteration and
    frame: minimize over the free variables with the others held at their bounds; if that leaves the
    box, step to the first bound met and fix that variable; else check the KKT conditions and free every
    variable whose gradient points into the box (only the worst one when freeing several would push one
    of them out). Free-set systems of equal size are solved as one batched ``np.linalg.solve``.
    Variables are scaled to a unit diagonal first. Frames not finished after ``max_iter`` iterations are
    solved by ``scipy.optimize.lsq_linear`` (same problem, Cholesky-reduced).

    Args:
        start: (F, n) feasible-ish starting points (clipped to the box), e.g. the tracker's weights.

    Returns (x (F, n), iterations, frames finished by the scipy fallback).
    """
    G = np.asarray(G, np.float64)
    H = np.atleast_2d(np.asarray(H, np.float64))
    F, n = H.shape
    d = np.sqrt(np.diag(G))
    if not np.all(d > 0):
        raise ValueError("bounded_lsq: G has a zero column")
    lo, hi = np.broadcast_to(np.asarray(lo, np.float64), (n,)), np.broadcast_to(np.asarray(hi, np.float64), (n,))
    if np.any(lo > hi):
        raise ValueError("bounded_lsq: lo > hi")
    Gs = G / d[:, None] / d[None, :]
    Hs = H / d
    los, his = lo * d, hi * d
    locked = los == his
    x0 = np.linalg.solve(G, H.T).T if start is None else np.broadcast_to(np.asarray(start, np.float64), (F, n))
    x = np.clip(x0 * d, los, his)
    st = np.where(x <= los, -1, np.where(x >= his, 1, 0)).astype(np.int8)  # -1/+1: held at lo/hi, 0: free
    st[:, locked] = -1
    thr = tol * (1.0 + np.abs(Hs).max(axis=1))
    todo = np.ones(F, bool)
    released = np.zeros((F, n), bool)  # variables freed by the last release, and their status before it
    before = st.copy()
    it = 0

    def violations(rows):
        g = x[rows] @ Gs - Hs[rows]
        v = np.where(st[rows] == -1, -g, np.where(st[rows] == 1, g, 0.0))
        v[:, locked] = -np.inf
        return v

    while todo.any() and it < max_iter:
        it += 1
        idx = np.flatnonzero(todo)
        xs, free = x[idx], st[idx] == 0
        rhs = Hs[idx] - np.where(free, 0.0, xs) @ Gs
        z = xs.copy()
        nf = free.sum(axis=1)
        order = np.argsort(~free, axis=1, kind="stable")  # free variables first
        for m in np.unique(nf[nf > 0]):
            rows = np.flatnonzero(nf == m)
            fi = order[rows, :m]
            A = Gs[fi[:, :, None], fi[:, None, :]]
            z[rows[:, None], fi] = np.linalg.solve(A, np.take_along_axis(rhs[rows], fi, axis=1)[:, :, None])[:, :, 0]
        dz = z - xs
        # freeing several variables pushed one of them out of the box: free only the worst one
        rel, bef = released[idx], before[idx]
        wrong = (rel.sum(axis=1) > 1) & (rel & (((bef == -1) & (dz < 0)) | ((bef == 1) & (dz > 0)))).any(axis=1)
        released[idx] = False
        if wrong.any():
            k = idx[wrong]
            st[k] = before[k]
            j = np.argmax(violations(k), axis=1)
            st[k, j] = 0
            keep = ~wrong
            idx, xs, free, z, dz = idx[keep], xs[keep], free[keep], z[keep], dz[keep]
        out_lo, out_hi = free & (z < los), free & (z > his)
        infeasible = (out_lo | out_hi).any(axis=1)
        if infeasible.any():  # step towards z up to the first bound met; hold that variable there
            k = np.flatnonzero(infeasible)
            with np.errstate(divide="ignore", invalid="ignore"):
                a = np.where(out_lo[k], (los - xs[k]) / dz[k], np.where(out_hi[k], (his - xs[k]) / dz[k], np.inf))
            j = np.argmin(a, axis=1)
            r = np.arange(len(k))
            xn = xs[k] + np.clip(a[r, j], 0.0, 1.0)[:, None] * dz[k]
            hit_lo, hit_hi = out_lo[k] & (xn <= los), out_hi[k] & (xn >= his)
            hit_lo[r, j] |= out_lo[k][r, j]
            hit_hi[r, j] |= out_hi[k][r, j]
            x[idx[k]] = np.where(hit_lo, los, np.where(hit_hi, his, xn))
            sn = st[idx[k]]
            sn[hit_lo], sn[hit_hi] = -1, 1
            st[idx[k]] = sn
        if (~infeasible).any():  # minimum on the free set: done, or free the variables that want in
            k = np.flatnonzero(~infeasible)
            rows = idx[k]
            x[rows] = z[k]
            v = violations(rows) > thr[rows][:, None]
            go = v.any(axis=1)
            todo[rows[~go]] = False
            rows, v = rows[go], v[go]
            before[rows] = st[rows]
            released[rows] = v
            st[rows] = np.where(v, 0, st[rows])
    x /= d
    left = np.flatnonzero(todo)
    if left.size:  # pragma: no cover - a safety net; not reached on the test data
        from scipy.optimize import lsq_linear

        L = np.linalg.cholesky(G)
        for f in left:
            x[f] = lsq_linear(L.T, np.linalg.solve(L, H[f]), bounds=(lo, hi), method="bvls", tol=1e-13).x
    return x, it, int(left.size)


def corrective_basis(offsets: np.ndarray, k: int):
    """Uncentred PCA of (n, V, 3) offsets: (P (k', V, 3) unit components, coefficients (n, k')).

    ``k' <= k`` drops components with a singular value below 1e-6 of the first. Each component's sign
    makes its mean coefficient non-negative.
    """
    n = len(offsets)
    X = offsets.reshape(n, -1)
    if k == 0 or n == 0 or not np.any(X):
        return np.zeros((0,) + offsets.shape[1:]), np.zeros((n, 0))
    _, S, Vt = np.linalg.svd(X, full_matrices=False)
    keep = int(min(k, np.count_nonzero(S > 1e-6 * S[0])))
    P = Vt[:keep]
    C = X @ P.T
    sign = np.where(C.mean(axis=0) < 0, -1.0, 1.0)
    return (P * sign[:, None]).reshape((keep,) + offsets.shape[1:]), C * sign


def valid_shape_names(names: list[str]) -> list[str]:
    """Blend shape names made valid, unique USD identifiers (``jaw_open@0.33`` -> ``jaw_open_0_33``)."""
    from pxr import Tf

    out, seen = [], set()
    for nm in names:
        base = Tf.MakeValidIdentifier(str(nm)) or "shape"
        cand, i = base, 1
        while cand in seen:
            cand, i = f"{base}_{i}", i + 1
        seen.add(cand)
        out.append(cand)
    return out


# ---------------------------------------------------------------------- reading the take
def choose_model(take, model: str | None) -> str:
    """``Corrected/<model>`` to export: ``model``, or the take's only corrected model."""
    label = take_label(take)
    corrected = [w for w in take.meshes() if w.startswith("Corrected/")]
    if not corrected:
        raise InputError(f"take {label} has no corrected mesh to export as blendshapes (run `liplab correct` first)")
    if model is None:
        if len(corrected) > 1:
            models = ", ".join(w.split("/", 1)[1] for w in corrected)
            raise InputError(f"take {label} has several corrected models ({models}): choose one with --model")
        return corrected[0]
    return select_meshes(take, ["corrected"], model)[0]


def _poses(take, label: str, F: int) -> np.ndarray:
    if "Coarse" not in take.meshes():
        raise InputError(f"take {label} has no tracker output Tracker/Coarse (run `liplab track` first)")
    try:
        P = take.read_frame_data(COARSE, "pose").astype(np.float64)
    except InputError:
        raise InputError(f"take {label}: Tracker/Coarse has no per-frame pose (liplab:pose); "
                         f"re-run `liplab track`") from None
    if P.shape != (F, 4, 4):
        raise InputError(f"take {label}: Tracker/Coarse pose has {len(P)} frames, the take has {F}")
    if not np.isfinite(P).all():
        raise InputError(f"take {label}: Tracker/Coarse pose has NaN or Inf values")
    A = P[:, :3, :3]
    det = np.linalg.det(A)
    if np.any(det <= 0):
        raise InputError(f"take {label}: pose of frame {int(np.flatnonzero(det <= 0)[0])} is not a proper similarity")
    s = np.cbrt(det)
    R = A / s[:, None, None]
    err = np.abs(np.einsum("fij,fkj->fik", R, R) - np.eye(3)).max(axis=(1, 2))
    if np.any(err > 1e-5) or np.abs(P[:, 3] - [0, 0, 0, 1]).max() > 1e-9:
        raise InputError(f"take {label}: pose of frame {int(np.argmax(err))} is not a similarity transform")
    return P


def _canonical(take, which: str, poses: np.ndarray) -> np.ndarray:
    """(F, V, 3) float64 model-space points of mesh ``which`` (pose removed)."""
    return apply_transform(invert_similarity(poses), take.read_mesh(which).astype(np.float64))


def _face_model(take, label):
    from liplab.face_model import FaceModel

    if take.subject is None:
        raise InputError(f"take {label} is not inside a liplab dataset: the blendshape rig needs the dataset's "
                         f"tracker model (tracker/model.npz) and the subject's tracker identity")
    return FaceModel.for_dataset(take.subject.dataset.root)


def _identity(take, model, label) -> np.ndarray:
    subj = take.subject
    if "tracker" not in subj.array_groups():
        raise InputError(f"subject {subj.name} has no tracker identity (run `liplab track` first)")
    alpha = np.asarray(subj.read_arrays("tracker").get("alpha"), np.float64).reshape(-1)
    if alpha.shape != (model.n_identity,) or not np.isfinite(alpha).all():
        raise InputError(f"subject {subj.name}: tracker identity has {alpha.size} coefficients, the tracker model "
                         f"{model.source} has {model.n_identity}")
    return alpha


def _check_topology(take, which, model, label) -> None:
    for w in ("Coarse", which):
        faces = take.read_faces(w)
        if faces.shape != model.faces.shape or not np.array_equal(faces, model.faces):
            raise InputError(f"take {label}: {w} is not in the topology of the tracker model {model.source} "
                             f"({len(faces)} vs {len(model.faces)} triangles)")
    try:
        topo = take.read_attribute(COARSE, "modelTopology")
    except InputError:
        topo = None
    if topo is not None and str(topo) != model.topology_hash:
        raise InputError(f"take {label} was tracked with tracker model topology {topo}, the dataset's model "
                         f"{model.source} has {model.topology_hash}")


def _offsets(take, which: str) -> np.ndarray:
    """(F, V, 3) corrected-minus-base offsets of ``take`` in model space (pose removed)."""
    P = _poses(take, take_label(take), take.num_frames)
    return _canonical(take, which, P) - _canonical(take, "Coarse", P)


def corrective_sources(take, which: str) -> list:
    """The subject's training takes (``kind = train``) with ``which`` and tracker output, natural order."""
    subj = take.subject
    out = []
    for name in subj.takes():
        t = take if name == take.name else subj.take(name)
        try:
            kind = t.read_attribute("", "kind")
        except InputError:
            kind = None
        if kind == "train" and which in t.meshes() and "Coarse" in t.meshes():
            out.append(t)
    return out


# ---------------------------------------------------------------------- the export
@dataclass
class _Rig:
    names: list[str]
    source_names: list[str]
    kinds: list[str]
    offsets: np.ndarray     # (S, V, 3) float32, authored
    rest: np.ndarray        # (V, 3) float32, authored
    weights: np.ndarray     # (F, S) float32, authored
    t: np.ndarray
    q: np.ndarray
    sc: np.ndarray
    J: np.ndarray           # (F, 4, 4) float64, from the authored values
    world: np.ndarray       # (F, V, 3) float32 rig evaluation (world cm)
    residual: np.ndarray    # (F, V) float32 cm
    s0: float


def solve_rig(N, B, P, a_neg, a_pos, X, x0, bounds, *, ridge: float = RIDGE):
    """Per-frame bounded least squares of rig-space targets ``X`` (F, V, 3) over the shapes.

    ``N`` (V, 3) rest, ``B`` (E, V, 3) expression offsets, ``P`` (K, V, 3) unit corrective directions with
    coefficient bounds ``[a_neg, a_pos]``; ``x0`` (F, E + K) ridge prior. Returns (x (F, E + K), iterations,
    frames solved by the scipy fallback, lo, hi).
    """
    E, K = len(B), len(P)
    A = np.concatenate([B.reshape(E, N.size), P.reshape(K, N.size)]).T  # (3V, n)
    G = A.T @ A
    dg = np.diag(G).copy()
    lo = np.r_[np.full(E, bounds[0]), a_neg]
    hi = np.r_[np.full(E, bounds[1]), a_pos]
    lam = ridge * dg * (np.arange(E + K) < E)  # on the expression weights only
    Gr = G + np.diag(lam)
    F = len(X)
    Hm = np.empty((F, E + K))
    flatN = N.reshape(-1)
    for a in range(0, F, CHUNK):
        b = X[a:a + CHUNK].reshape(len(X[a:a + CHUNK]), -1) - flatN
        Hm[a:a + CHUNK] = b @ A
    x0 = np.clip(x0, lo, hi)
    Hm += lam * x0
    # start: the tracker's weights and the correctives' projection of what they leave
    start = x0.copy()
    if K:
        Pf = P.reshape(K, -1)
        for a in range(0, F, CHUNK):
            r = X[a:a + CHUNK].reshape(len(X[a:a + CHUNK]), -1) - flatN - x0[a:a + CHUNK, :E] @ B.reshape(E, -1)
            start[a:a + CHUNK, E:] = r @ Pf.T / np.einsum("kj,kj->k", Pf, Pf)
    x, it, fallback = bounded_lsq(Gr, Hm, lo, hi, start=np.clip(start, lo, hi))
    return np.clip(x, lo, hi), it, fallback, lo, hi


def export_blendshapes(take, out, *, model: str | None = None, correctives: int = DEFAULT_CORRECTIVES,
                       bounds=(0.0, 1.0), keep_residual: bool = False, overwrite: bool = False,
                       validate: bool = True) -> RigResult:
    """Write the corrected mesh of ``take`` as a UsdSkel blendshape rig to ``out`` (.usd/.usda/.usdc/.usdz).

    Args:
        model: the corrected model (``Corrected/<model>``); default: the take's only one.
        correctives: number of corrective PCA components (0..64; fewer when the offsets have lower rank).
        bounds: (lo, hi) of the expression weights, or ``"LO,HI"``; must contain 0, within [-10, 10].
        keep_residual: add the point-cache sublayer with the exact corrected mesh.
        overwrite: replace an existing output (and its residual folder).
        validate: ``pxr.UsdValidation`` before the file replaces ``out``; an error aborts.
    """
    t_start = time.perf_counter()
    out = Path(out).absolute()
    check_out(out, overwrite)
    bounds = parse_bounds(bounds)
    correctives = _check_correctives(correctives)
    label = take_label(take)
    check_not_dataset(out, take, label)
    F = take.num_frames
    if F == 0:
        raise InputError(f"take {label} has no frames")
    which = choose_model(take, model)
    stem = out.stem
    sidecar_kinds = ["residual"] if keep_residual else []  # the residual folder: a sidecar of the rig file
    check_sidecars(out, sidecar_kinds, overwrite)

    # -------- data (read and checked before anything is written)
    fm = _face_model(take, label)
    alpha = _identity(take, fm, label)
    _check_topology(take, which, fm, label)
    poses = _poses(take, label, F)
    series = read_series(take, which, F, label)  # the exact corrected points, as the take stores them
    R_world = series.points()
    if not np.isfinite(R_world).all():
        raise InputError(f"take {label}: {which} has NaN or Inf coordinates")
    try:
        w_track = take.read_frame_data(COARSE, "weights").astype(np.float64).reshape(F, -1)
    except InputError:
        w_track = np.zeros((F, fm.n_blendshapes))
    if w_track.shape[1] != fm.n_blendshapes:
        raise InputError(f"take {label}: Tracker/Coarse has {w_track.shape[1]} weights per frame, the tracker model "
                         f"has {fm.n_blendshapes} blendshapes")
    N_model = fm.shape(alpha, np.zeros(fm.n_blendshapes))
    C_model = _canonical(take, "Coarse", poses)
    dev = np.abs(C_model - fm.shape(alpha, w_track)).max() * np.cbrt(np.linalg.det(poses[:, :3, :3])).max()
    if dev > 1e-3:
        raise InputError(f"take {label}: Tracker/Coarse differs from the tracker model with the subject's identity and "
                         f"the tracked weights by {dev:.3g} cm: the model or identity changed since `liplab track`")
    # corrective source: corrected training takes of the subject, else the take itself
    sources = corrective_sources(take, which)
    src = "training" if sources else "take"
    if not sources:
        sources = [take]
    D = np.concatenate([_offsets(t, which) for t in sources])
    s = np.cbrt(np.linalg.det(poses[:, :3, :3]))
    s0 = float(np.median(s))
    cams = [c for c in take.cameras() if take.has_calibration(c)]
    cam_objs = {c: take.read_camera(c) for c in cams}

    # -------- the rig and the weight solve
    t_solve = time.perf_counter()
    rest = (s0 * N_model).astype(np.float32)
    Bexp = s0 * fm.blendshapes
    P, Csrc = corrective_basis(s0 * D, correctives)
    K = len(P)
    a_pos = CORRECTIVE_MARGIN * np.maximum(Csrc.max(axis=0), 0.0) if K else np.zeros(0)
    a_neg = CORRECTIVE_MARGIN * np.minimum(Csrc.min(axis=0), 0.0) if K else np.zeros(0)
    t_j, q_j, sc_j, J = joint_samples(poses, s0)
    X = apply_transform(invert_similarity(J), R_world.astype(np.float64))  # targets in rig space
    E = fm.n_blendshapes
    x0 = np.concatenate([w_track, np.zeros((F, K))], axis=1)
    x, iters, fallback, _, _ = solve_rig(rest.astype(np.float64), Bexp, P, a_neg, a_pos, X, x0, bounds)
    # authored shapes: expressions, then per component a positive and/or a negative corrective
    names = valid_shape_names(fm.blendshape_names)
    source_names = list(fm.blendshape_names)
    kinds = ["expression"] * E
    offs = [Bexp]
    cols = [x[:, :E]]
    for j in range(K):
        for sign, a in (("pos", a_pos[j]), ("neg", a_neg[j])):
            if a == 0:
                continue
            names.append(f"lipCorrective{j:02d}_{sign}")
            source_names.append(f"{src} PCA component {j} x {a:.6g}")
            kinds.append("corrective")
            offs.append((a * P[j])[None])
            c = x[:, E + j]
            cols.append((np.maximum(c, 0.0) / a if a > 0 else np.minimum(c, 0.0) / a)[:, None])
    names = valid_shape_names(names)
    offsets = np.concatenate(offs).astype(np.float32)
    weights = np.clip(np.concatenate(cols, axis=1), min(bounds[0], 0.0), max(bounds[1], 1.0)).astype(np.float32)
    # evaluation of the rig as authored, residual to the exact corrected mesh (world cm)
    world = np.empty_like(R_world)
    residual = np.empty((F, fm.n_vertices), np.float32)
    O = offsets.reshape(len(offsets), -1).astype(np.float64)
    for a in range(0, F, CHUNK):
        b = min(F, a + CHUNK)
        Y = (rest.reshape(-1).astype(np.float64) + weights[a:b].astype(np.float64) @ O).reshape(b - a, -1, 3)
        Wd = apply_transform(J[a:b], Y)
        world[a:b] = Wd
        residual[a:b] = np.linalg.norm(Wd - R_world[a:b], axis=-1)
    solve_seconds = time.perf_counter() - t_solve
    rig = _Rig(names=names, source_names=source_names, kinds=kinds, offsets=offsets, rest=rest, weights=weights,
               t=t_j, q=q_j, sc=sc_j, J=J, world=world, residual=residual, s0=s0)
    result = RigResult(path=out, label=label, which=which, frames=F, fps=take.fps, start=take.start,
                       expression_shapes=E, correctives=K, corrective_source=src,
                       corrective_takes=[take_label(t) for t in sources], shape_names=names, bounds=bounds,
                       residual_max_cm=residual.max(axis=1), residual_mean_cm=residual.mean(axis=1), cameras=cams,
                       solve_seconds=solve_seconds, solve_iterations=iters, solve_fallback=fallback)

    try:
        with UnitWriter(out, "export", overwrite=overwrite) as unit:
            sidecars = stage_sidecars(unit, out, sidecar_kinds)
            layer = _build_stage(take, which, fm, rig, result, cam_objs, stem,
                                 f"./{sidecars['residual'][1]}/residual.usdc" if keep_residual else None)
            if keep_residual:
                _write_residual_layer(take, which, fm, series, rig, result, sidecars["residual"][0])
            files = write_export(layer, out, unit, sidecars, validate=validate, result=result)
            del layer
    except OSError as err:
        raise os_error(err, out) from None
    result.files = files
    result.seconds = time.perf_counter() - t_start
    return result


# ---------------------------------------------------------------------- authoring
def _build_stage(take, which, fm, rig: _Rig, result: RigResult, cam_objs, stem, residual_sublayer=None):
    from pxr import Gf, Kind, Sdf, Usd, UsdGeom, UsdSkel, Vt

    from liplab.dataset.cameras import camera_to_usd

    F, start = result.frames, result.start
    times = [Usd.TimeCode(start + i) for i in range(F)]
    layer = Sdf.Layer.CreateAnonymous(f"{stem}.usdc")
    stage = open_stage(layer)
    root = define_export_root(stage, take)
    root.CreateAttribute("liplab:exportAs", Sdf.ValueTypeNames.String).Set(EXPORT_AS)
    author_stage_metadata(stage, "Take", fps=take.fps, start=start, end=start + F - 1)
    rmax, rmean = result.residual_max_cm, result.residual_mean_cm
    layer.customLayerData = {
        "liplab:exporter": "liplab export --as blendshapes", "liplab:take": result.label,
        "liplab:which": which, "liplab:correctiveSource": result.corrective_source,
        "liplab:correctiveTakes": Vt.StringArray(result.corrective_takes),
        "liplab:residualMaxCm": float(rmax.max()), "liplab:residualMeanCm": float(rmean.mean()),
        "liplab:expressionWeightBounds": Vt.FloatArray(list(result.bounds)), "liplab:ridge": RIDGE}

    if True:  # prims and static values (Usd API: outside a change block)
        skel_root = UsdSkel.Root.Define(stage, RIG)
        Usd.ModelAPI(skel_root.GetPrim()).SetKind(Kind.Tokens.component)
        skel = UsdSkel.Skeleton.Define(stage, SKELETON)
        skel.CreateJointsAttr().Set(Vt.TokenArray([JOINT]))
        skel.CreateJointNamesAttr().Set(Vt.TokenArray([JOINT]))
        ident = Vt.Matrix4dArray([Gf.Matrix4d(1.0)])
        skel.CreateBindTransformsAttr().Set(ident)
        skel.CreateRestTransformsAttr().Set(ident)
        anim = UsdSkel.Animation.Define(stage, ANIMATION)
        anim.CreateJointsAttr().Set(Vt.TokenArray([JOINT]))
        anim.CreateBlendShapesAttr().Set(Vt.TokenArray(rig.names))
        UsdSkel.BindingAPI.Apply(skel.GetPrim()).CreateAnimationSourceRel().SetTargets([anim.GetPath()])

        mesh_path = f"{RIG}/{export_prim_name(which)}"
        mesh = UsdGeom.Mesh.Define(stage, mesh_path)
        prim = mesh.GetPrim()
        faces = fm.faces.astype(np.int32)
        mesh.CreateSubdivisionSchemeAttr().Set(UsdGeom.Tokens.none)
        mesh.CreateOrientationAttr().Set(UsdGeom.Tokens.rightHanded)
        mesh.CreateFaceVertexCountsAttr().Set(Vt.IntArray.FromNumpy(np.full(len(faces), 3, np.int32)))
        mesh.CreateFaceVertexIndicesAttr().Set(Vt.IntArray.FromNumpy(np.ascontiguousarray(faces.reshape(-1))))
        mesh.CreatePointsAttr().Set(Vt.Vec3fArray.FromNumpy(rig.rest))
        mesh.CreateExtentAttr().Set(Vt.Vec3fArray.FromNumpy(np.stack([rig.rest.min(0), rig.rest.max(0)])))
        UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("displayColor", Sdf.ValueTypeNames.Color3fArray,
                                                UsdGeom.Tokens.constant).Set(Vt.Vec3fArray([RIG_COLOR]))
        binding = UsdSkel.BindingAPI.Apply(prim)
        binding.CreateSkeletonRel().SetTargets([skel.GetPath()])
        binding.CreateJointIndicesPrimvar(True, 1).Set(Vt.IntArray([0]))
        binding.CreateJointWeightsPrimvar(True, 1).Set(Vt.FloatArray([1.0]))
        binding.CreateGeomBindTransformAttr().Set(Gf.Matrix4d(1.0))
        binding.CreateBlendShapesAttr().Set(Vt.TokenArray(rig.names))
        targets = []
        for k, name in enumerate(rig.names):
            bs = UsdSkel.BlendShape.Define(stage, f"{mesh_path}/{name}")
            o = rig.offsets[k]
            idx = np.flatnonzero(np.any(o != 0, axis=1)).astype(np.int32)
            bs.CreateOffsetsAttr().Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(o[idx])))
            bs.CreatePointIndicesAttr().Set(Vt.IntArray.FromNumpy(idx))
            bs.GetPrim().CreateAttribute("liplab:sourceName", Sdf.ValueTypeNames.String).Set(rig.source_names[k])
            bs.GetPrim().CreateAttribute("liplab:shapeKind", Sdf.ValueTypeNames.String).Set(rig.kinds[k])
            targets.append(bs.GetPath())
        binding.CreateBlendShapeTargetsRel().SetTargets(targets)
        for name, typ, value in (
                ("liplab:which", Sdf.ValueTypeNames.String, which),
                ("liplab:correctiveSource", Sdf.ValueTypeNames.String, result.corrective_source),
                ("liplab:correctiveTakes", Sdf.ValueTypeNames.StringArray, Vt.StringArray(result.corrective_takes)),
                ("liplab:correctives", Sdf.ValueTypeNames.Int, result.correctives),
                ("liplab:rigScaleCmPerModelUnit", Sdf.ValueTypeNames.Double, rig.s0),
                ("liplab:framesPerSecond", Sdf.ValueTypeNames.Double, float(take.fps)),
                ("liplab:expressionWeightBounds", Sdf.ValueTypeNames.Float2, Gf.Vec2f(*result.bounds)),
                ("liplab:residualMaxCmOverall", Sdf.ValueTypeNames.Float, float(rmax.max())),
                ("liplab:residualMeanCmOverall", Sdf.ValueTypeNames.Float, float(rmean.mean()))):
            prim.CreateAttribute(name, typ).Set(value)
        res_max = prim.CreateAttribute("liplab:residualMaxCm", Sdf.ValueTypeNames.Float)
        res_mean = prim.CreateAttribute("liplab:residualMeanCm", Sdf.ValueTypeNames.Float)

        tr, rot, scl = anim.CreateTranslationsAttr(), anim.CreateRotationsAttr(), anim.CreateScalesAttr()
        bsw = anim.CreateBlendShapeWeightsAttr()
        ext = skel_root.CreateExtentAttr()
        lo_w, hi_w = rig.world.min(axis=1), rig.world.max(axis=1)
    with Sdf.ChangeBlock():  # time samples only: no per-sample change processing
        for i, tc in enumerate(times):
            tr.Set(Vt.Vec3fArray.FromNumpy(rig.t[i:i + 1]), tc)
            rot.Set(Vt.QuatfArray.FromNumpy(rig.q[i:i + 1]), tc)
            scl.Set(Vt.Vec3hArray.FromNumpy(rig.sc[i:i + 1]), tc)
            bsw.Set(Vt.FloatArray.FromNumpy(rig.weights[i]), tc)
            ext.Set(Vt.Vec3fArray.FromNumpy(np.stack([lo_w[i], hi_w[i]])), tc)
            res_max.Set(float(rmax[i]), tc)
            res_mean.Set(float(rmean[i]), tc)

    if cam_objs:
        UsdGeom.Xform.Define(stage, CAMERAS)
        for name, cam in cam_objs.items():
            camera_to_usd(stage, f"{CAMERAS}/{name}", cam)
    layer = stage.GetRootLayer()
    del stage, skel_root, skel, anim, mesh, prim, binding
    if residual_sublayer:  # after the stage is gone: nothing tries to open it beside the anonymous layer
        layer.subLayerPaths.append(residual_sublayer)
    return layer


def _write_residual_layer(take, which, fm, series, rig: _Rig, result: RigResult, folder: Path) -> None:
    """The point-cache layer: the exact corrected mesh and its distance to the rig, per frame."""
    from pxr import Sdf, Usd, UsdGeom, Vt


    folder.mkdir()
    F, start = result.frames, result.start
    layer = Sdf.Layer.CreateAnonymous("residual.usdc")
    stage = open_stage(layer)
    UsdGeom.Xform.Define(stage, RESIDUAL)
    author_stage_metadata(stage, "Take", fps=take.fps, start=start, end=start + F - 1)
    path = f"{RESIDUAL}/{export_prim_name(which)}_exact"
    mesh = UsdGeom.Mesh.Define(stage, path)
    faces = fm.faces.astype(np.int32)
    if True:
        mesh.CreateSubdivisionSchemeAttr().Set(UsdGeom.Tokens.none)
        mesh.CreateOrientationAttr().Set(UsdGeom.Tokens.rightHanded)
        mesh.CreateFaceVertexCountsAttr().Set(Vt.IntArray.FromNumpy(np.full(len(faces), 3, np.int32)))
        mesh.CreateFaceVertexIndicesAttr().Set(Vt.IntArray.FromNumpy(np.ascontiguousarray(faces.reshape(-1))))
        mesh.GetPrim().CreateAttribute("liplab:which", Sdf.ValueTypeNames.String).Set(which)
        pv = UsdGeom.PrimvarsAPI(mesh)
        pv.CreatePrimvar("displayColor", Sdf.ValueTypeNames.Color3fArray,
                         UsdGeom.Tokens.constant).Set(Vt.Vec3fArray([RESIDUAL_COLOR]))
        err = pv.CreatePrimvar("liplab:residualCm", Sdf.ValueTypeNames.FloatArray, UsdGeom.Tokens.vertex)
        pts, ext = mesh.CreatePointsAttr(), mesh.CreateExtentAttr()
    with Sdf.ChangeBlock():
        for i in range(F):
            tc = Usd.TimeCode(start + i)
            pts.Set(series.vt[i], tc)  # the take's own arrays: exact, no copy
            v = series.views[i]
            ext.Set(Vt.Vec3fArray.FromNumpy(np.stack([v.min(0), v.max(0)])), tc)
            err.Set(Vt.FloatArray.FromNumpy(rig.residual[i]), tc)
    layer = stage.GetRootLayer()
    del stage
    write_layer(layer, folder / "residual.usdc")  # inside the staging folder: installed with the rig
