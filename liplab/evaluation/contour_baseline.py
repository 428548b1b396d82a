"""The model-based "Contour" baseline of the paper's Table 1 (ARCHITECTURE §8).

The coarse tracker extended with 30 person-specific lip blendshapes and contour alignment terms:

* **Lip blendshapes.** From the subject's HQ training shapes (canonical, resampled in the tracker
  topology) 30 expressive shapes are chosen by farthest-point sampling on the mouth region
  (the paper's "30 user-selected" shapes; farthest-point sampling picks the most mutually
  different ones, starting from the shape farthest from the neutral) and transferred to the
  tracker's identity by deformation transfer (Sumner & Popović 2004: their deformation gradients
  relative to the HQ reference, applied to the tracker neutral ``C_0`` through the Poisson
  reconstruction of :class:`liplab.geometry.Reconstructor`). Each gives a difference blendshape.
* **Fitting.** Per frame, starting from the base tracker's pose and weights, the 75 generic and the
  30 personal weights (bounded to [0, 1]) are solved by linearized least squares on the 68 landmarks
  plus contour terms: the template's outer-contour iso-line points are pulled to the nearest ridge
  of ``B^O`` along the contour normal; the inner contour is an *occluding* contour, so its model
  points are re-picked as the current silhouette of the lips (the lip vertices whose normals are
  most perpendicular to the viewing ray, per angular sector) and pulled to ``B^I``: flip-flop
  iterations alternate picking and solving.

By default (the Table 1 "Contour" row, :data:`TABLE1_VARIANT`) the pose stays the base tracker's,
the generic weights stay the base tracker's and the inner-lip landmarks (60–67) are left to the
occluding-contour term. Closer to the paper's §6 description, each can be changed
(:data:`VARIANTS`, reported by the ``contour_variants`` protocol): ``pose="free"`` solves a rigid
update of the head pose (small rotation + translation, linearized, damped toward the base
tracker's pose) with the weights; ``fix_generic=False`` frees the 75 generic weights, regularized
toward the base tracker's (``stay``); ``inner_landmarks`` > 0 adds the inner-lip landmarks with that
weight. It uses monocular inputs only, plus the HQ *training* shapes for the personal blendshapes.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import lsq_linear
from scipy.spatial.transform import Rotation

from liplab.correction import SubjectContext, canonical_tracker, canonical_truth, face_mask, read_contour_maps
from liplab.errors import InputError
from liplab.features import contour_samples, search_contours
from liplab.geometry.mesh import vertex_normals
from liplab.geometry.poses import apply_pose, invert_pose
from liplab.log import progress

N_LIP_SHAPES = 30

#: weight of the generic weights' prior toward the base tracker's when they are free: the class default
#: (4) lets the L2 landmark terms pull the 75 weights far off (the base tracker fits them with a robust
#: loss); 100 was chosen on a *training* take (S1's last one, personal shapes from the other three,
#: quick profile: 0.75 cm with 4, 0.29 cm with 100, 0.23 cm with the weights fixed), never on a test take
GENERIC_STAY = 100.0

#: the baseline's variants (options of :class:`ContourBaseline`); ``frozen`` is the Table 1 row
VARIANTS = {
    "frozen": {},
    "generic_regularized": {"fix_generic": False, "stay": GENERIC_STAY},
    "pose_free": {"pose": "free"},
    "inner_landmarks": {"inner_landmarks": 1.0},
    "paper": {"pose": "free", "fix_generic": False, "stay": GENERIC_STAY, "inner_landmarks": 1.0},
}
VARIANT_LABELS = {
    "frozen": "pose frozen, generic weights fixed, no inner-lip landmarks (Table 1 row)",
    "generic_regularized": "generic weights free, regularized toward the base tracker's",
    "pose_free": "head pose free (damped toward the base tracker's)",
    "inner_landmarks": "inner-lip landmarks 60-67 used",
    "paper": "§6-like: pose free + generic regularized + inner-lip landmarks",
}
#: the variant the ``contour_baseline`` stage writes (``Corrected/contour_baseline``, Table 1's "Contour")
TABLE1_VARIANT = "frozen"


def farthest_point_selection(X: np.ndarray, k: int, origin: np.ndarray | None = None) -> np.ndarray:
    """Indices of k rows of X (n, d) by farthest-point sampling, first the farthest from ``origin``."""
    n = len(X)
    if n == 0:
        raise InputError("no training shapes to select lip blendshapes from")
    k = min(k, n)
    o = np.zeros(X.shape[1]) if origin is None else origin
    d = np.linalg.norm(X - o, axis=1)
    chosen = [int(np.argmax(d))]
    dmin = np.linalg.norm(X - X[chosen[0]], axis=1)
    for _ in range(k - 1):           # k = 30 picks, each vectorized over all shapes
        j = int(np.argmax(dmin))
        chosen.append(j)
        dmin = np.minimum(dmin, np.linalg.norm(X - X[j], axis=1))
    return np.array(chosen)


def personal_blendshapes(ctx: SubjectContext, train_takes: list, *, k: int = N_LIP_SHAPES) -> np.ndarray:
    """(k, V, 3) lip blendshapes of a subject (model space), from its HQ training shapes."""
    from liplab.geometry import Reconstructor, correction_layer

    m = ctx.model
    H = np.concatenate([canonical_truth(t, ctx) for t in train_takes])
    mouth = m.mouth_vertices
    # the HQ reference in model space (through the registration), as the expression's origin
    ref = apply_pose(invert_pose(ctx.model_to_world), ctx.H_ref_hat[None])[0]
    X = (H[:, mouth] - ref[mouth]).reshape(len(H), -1)
    idx = farthest_point_selection(X, k)
    fmask = face_mask(m)
    # deformation transfer: the HQ shape's gradients relative to the HQ reference, applied to C_0
    layers = correction_layer(np.broadcast_to(ref, H[idx].shape), H[idx], m.faces, fmask)
    rec = Reconstructor(ctx.C0, m.faces, fmask)
    X0 = rec.reconstruct(np.broadcast_to(ctx.C0, H[idx].shape).copy(), layers)
    # keep what the generic blendshapes cannot explain: each personal shape becomes a corrective on
    # top of its best generic approximation, so generic and personal weights do not double count
    # (fitted over the whole mesh: outside the mask the personal shape does not move, and a generic
    # shape that moves the chin there must not be compensated by the corrective)
    A = m.blendshapes.reshape(len(m.blendshapes), -1).T
    Q, R = np.linalg.qr(A)
    out = np.empty_like(X0)
    for j in range(len(X0)):          # 30 small bounded least-squares problems
        d = (X0[j] - ctx.C0).ravel()
        w = lsq_linear(R, Q.T @ d, bounds=(0.0, 1.0), method="bvls").x
        out[j] = (d - A @ w).reshape(-1, 3)
    return out


def _projection_jacobian(cam, Xw: np.ndarray) -> np.ndarray:
    """(N, 2, 3) derivative of pixel coordinates w.r.t. world points (distortion-free pinhole)."""
    Xc = cam.world_to_camera(Xw)
    x, y, z = Xc[:, 0], Xc[:, 1], Xc[:, 2]
    fx, fy = cam.K[0, 0], cam.K[1, 1]
    J = np.zeros((len(Xw), 2, 3))
    J[:, 0, 0] = fx / z
    J[:, 0, 2] = -fx * x / z ** 2
    J[:, 1, 1] = fy / z
    J[:, 1, 2] = -fy * y / z ** 2
    if abs(cam.K[0, 1]) > 0:
        J[:, 0, 1] += cam.K[0, 1] / z
        J[:, 0, 2] += -cam.K[0, 1] * y / z ** 2
    return J @ cam.R


class ContourBaseline:
    """Per-subject fitter of the extended model (generic + personal blendshapes, contour terms)."""

    def __init__(self, ctx: SubjectContext, lip_shapes: np.ndarray, *, iterations: int = 3,
                 contour_weight: float = 1.0, inner_weight: float | None = None, prior: float = 30.0,
                 stay: float = 4.0, temporal: float = 4.0, fix_generic: bool = True,
                 n_contour: int = 36, sectors: int = 24, pose: str = "frozen", pose_prior: float = 1.0,
                 inner_landmarks: float = 0.0):
        m = ctx.model
        self.ctx, self.m = ctx, m
        self.B = np.concatenate([m.blendshapes, lip_shapes], axis=0)          # (K, V, 3)
        self.K = len(self.B)
        # residuals are in percent of the inter-ocular distance, so the weights below do not depend
        # on the image resolution; priors: small personal weights, generic weights near the base
        # tracker's, and all weights near the previous frame's (temporal smoothness)
        self.iterations, self.cw, self.prior, self.stay, self.temporal = \
            iterations, contour_weight, prior, stay, temporal
        self.iw = contour_weight if inner_weight is None else inner_weight
        self.fix_generic = fix_generic
        if pose not in ("frozen", "free"):
            raise InputError(f"contour baseline: pose = {pose!r} must be frozen or free")
        # pose free: the update's rotation is in degrees and its translation in mm, so that
        # ``pose_prior`` = 1 weighs 1 degree or 1 mm away from the base pose like 1% of the
        # inter-ocular distance of landmark residual
        self.pose_free, self.pose_prior, self.inner_lm = pose == "free", pose_prior, float(inner_landmarks)
        angles = np.linspace(0, 360, n_contour, endpoint=False) + 360 / n_contour / 2
        self.samples = contour_samples(m.neutral, m.faces, m.contour_field, m.contour_level, m.mouth_vertices,
                                       angles_deg=angles)
        # candidate inner-contour vertices: the inner part of the lips (from the mouth opening to 40% of
        # the way to the outer contour), where the lips' occluding contour lies
        lipf = m.contour_field[m.lip_vertices]
        lo = lipf.min()
        self.inner_cand = np.flatnonzero(m.lip_vertices & (m.contour_field <= lo + 0.4 * (m.contour_level - lo)))
        c = m.neutral[self.inner_cand]
        centre = m.neutral[m.lip_vertices].mean(0)
        _, _, ax = np.linalg.svd(m.neutral[m.lip_vertices] - centre, full_matrices=False)
        ang = np.degrees(np.arctan2((c - centre) @ ax[1], (c - centre) @ ax[0])) % 360
        self.sector = np.minimum((ang / 360 * sectors).astype(int), sectors - 1)
        self.n_sectors = sectors

    def fit_take(self, take, frames=None) -> np.ndarray:
        """(F, V, 3) world meshes of the baseline on a tracked take with contour maps (``frames``: fit
        only these, in order; the others keep the base tracker's mesh)."""
        cam = take.read_camera("mono")
        C, poses, tracked = canonical_tracker(take)
        w_base = take.read_frame_data("Tracker/Coarse", "weights").astype(np.float64)
        lms = take.read_frame_data("Capture/Cameras/mono", "landmarks").astype(np.float64)
        inner, outer = read_contour_maps(take)
        out = apply_pose(poses, C)
        prev = None
        todo = range(len(C)) if frames is None else [int(f) for f in frames]
        last = None
        for f in progress(todo, desc=f"contour baseline {take.name}", total=len(todo)):
            if last is not None and f != last + 1:
                prev = None              # the temporal prior links consecutive frames only
            last = f
            if not tracked[f] or not np.isfinite(lms[f]).all():
                prev = None
                continue
            out[f], prev = self._fit_frame(cam, poses[f], w_base[f], lms[f], inner[f:f + 1], outer[f:f + 1], prev)
        return out

    def _pose_columns(self, J, P, t):
        """(n, 2, 6) pixel derivatives w.r.t. the pose update (rotation in degrees about the world origin
        applied after the pose, translation in mm), for world points P (n, 3) of a pose with translation t."""
        d = P - t
        skew = np.zeros((len(P), 3, 3))                     # d(omega x d)/d omega = -[d]x
        skew[:, 0, 1], skew[:, 0, 2] = d[:, 2], -d[:, 1]
        skew[:, 1, 0], skew[:, 1, 2] = -d[:, 2], d[:, 0]
        skew[:, 2, 0], skew[:, 2, 1] = d[:, 1], -d[:, 0]
        M = np.concatenate([skew * (np.pi / 180.0), np.broadcast_to(np.eye(3) * 0.1, (len(P), 3, 3))], axis=2)
        return J @ M

    def _fit_frame(self, cam, pose, w0, lm, inner, outer, prev=None):
        m, ctx = self.m, self.ctx
        x = np.concatenate([w0, np.zeros(self.K - len(w0))]) if prev is None else prev.copy()
        x_prev = x.copy()
        unit = 0.01 * np.linalg.norm(lm[36:42].mean(0) - lm[42:48].mean(0))   # 1% of the inter-ocular distance
        A3 = pose[:3, :3]
        t3 = pose[:3, 3]
        Bw = self.B @ A3.T                                                # blendshapes in world directions
        Bflat = None                       # Bw as (V, K*3), made when first needed (a copy of Bw: once per Bw)
        C0w = ctx.C0 @ A3.T + pose[:3, 3]
        tri = m.faces[m.landmark_tri]
        free = self.pose_free
        for _ in range(self.iterations):
            Vw = C0w + np.tensordot(x, Bw, 1)
            rows_A, rows_b, rows_P = [], [], []      # rows_P: the pose-update columns of each block (pose free)
            # landmarks
            Lw = np.einsum("lkc,lk->lc", Vw[tri], m.landmark_bary)
            JL = _projection_jacobian(cam, Lw)                              # (68, 2, 3)
            BL = np.einsum("klpc,lp->klc", Bw[:, tri], m.landmark_bary)    # (K, 68, 3)
            # the inner-lip landmarks (60-67) are left to the occluding-contour term unless the variant uses
            # them; the jaw line is noisy
            wl = np.ones(68)
            wl[60:68] = self.inner_lm
            wl[:17] = 0.5
            AL = (np.einsum("lij,klj->lik", JL, BL) * wl[:, None, None]).reshape(-1, self.K) / unit
            rL = ((lm - cam.project(Lw)) * wl[:, None]).reshape(-1) / unit
            rows_A.append(AL)
            rows_b.append(rL + AL @ x)
            if free:
                rows_P.append((self._pose_columns(JL, Lw, t3) * wl[:, None, None]).reshape(-1, 6) / unit)
            # outer contour: iso-line points pulled to the B^O ridge along the contour normal
            on, o2 = self.samples.points(Vw)
            p, q = cam.project(on), cam.project(o2)
            d = (q - p) / np.maximum(np.linalg.norm(q - p, axis=1, keepdims=True), 1e-9)
            iod = np.linalg.norm(lm[36:42].mean(0) - lm[42:48].mean(0))
            a, _, found = search_contours(p[None], d[None], outer, inner, np.array([0.12 * iod]))
            if found[0].any():
                W = self.samples.on[np.flatnonzero(found[0])]                       # sparse (n, V)
                Jo = _projection_jacobian(cam, on[found[0]])
                if Bflat is None:
                    Bflat = Bw.transpose(1, 0, 2).reshape(Bw.shape[1], -1)             # (V, K*3)
                Bo = (W @ Bflat).reshape(W.shape[0], self.K, 3).transpose(1, 0, 2)
                Ao = np.einsum("nij,knj->nik", Jo, Bo).reshape(-1, self.K) / unit
                tgt = p[found[0]] + a[0][found[0], None] * d[found[0]]
                ro = (tgt - p[found[0]]).reshape(-1) / unit
                rows_A.append(np.sqrt(self.cw) * Ao)
                rows_b.append(np.sqrt(self.cw) * (ro + Ao @ x))
                if free:
                    rows_P.append(np.sqrt(self.cw) * self._pose_columns(Jo, on[found[0]], t3).reshape(-1, 6) / unit)
            # inner contour: occluding contour, re-picked from the current shape (flip-flop)
            N = vertex_normals(Vw, self.m.faces)
            cand = self.inner_cand
            view = Vw[cand] - cam.center
            view /= np.linalg.norm(view, axis=1, keepdims=True)
            grazing = np.abs((N[cand] * view).sum(1))
            pick = []
            for s in range(self.n_sectors):           # a few dozen sectors, constant work each
                j = np.flatnonzero(self.sector == s)
                if j.size:
                    pick.append(cand[j[np.argmin(grazing[j])]])
            pick = np.array(pick)
            pp = cam.project(Vw[pick])
            centre = cam.project(Vw[m.lip_vertices].mean(0, keepdims=True))[0]
            din = centre - pp
            din /= np.maximum(np.linalg.norm(din, axis=1, keepdims=True), 1e-9)
            # search outward from the mouth centre side: use search_contours with d pointing out of the mouth
            a_i, _, found_i = search_contours(pp[None], -din[None], inner, inner, np.array([0.08 * iod]))
            if found_i[0].any():
                sel = pick[found_i[0]]
                Ji = _projection_jacobian(cam, Vw[sel])
                Ai = np.einsum("nij,knj->nik", Ji, Bw[:, sel]).reshape(-1, self.K) / unit
                ri = (a_i[0][found_i[0], None] * -din[found_i[0]]).reshape(-1) / unit
                rows_A.append(np.sqrt(self.iw) * Ai)
                rows_b.append(np.sqrt(self.iw) * (ri + Ai @ x))
                if free:
                    rows_P.append(np.sqrt(self.iw) * self._pose_columns(Ji, Vw[sel], t3).reshape(-1, 6) / unit)
            n_data = len(rows_A)
            # priors: small personal weights, generic weights near the base tracker's, temporal smoothness
            n0 = len(w0)
            pr = np.zeros((self.K - n0, self.K))
            pr[:, n0:] = np.eye(self.K - n0) * np.sqrt(self.prior)
            rows_A.append(pr)
            rows_b.append(np.zeros(self.K - n0))
            st = np.zeros((n0, self.K))
            st[:, :n0] = np.eye(n0) * np.sqrt(self.stay)
            rows_A.append(st)
            rows_b.append(np.sqrt(self.stay) * w0)
            rows_A.append(np.eye(self.K) * np.sqrt(self.temporal))
            rows_b.append(np.sqrt(self.temporal) * x_prev)
            A = np.concatenate(rows_A)
            b = np.concatenate(rows_b)
            if free:
                # the pose update (6 unbounded unknowns, damped toward the base tracker's pose)
                P = np.concatenate(rows_P + [np.zeros((len(r), 6)) for r in rows_b[n_data:]])
                back = np.concatenate([np.degrees(Rotation.from_matrix(pose[:3, :3] @ A3.T).as_rotvec()),
                                       10.0 * (pose[:3, 3] - t3)])
                A = np.concatenate([np.concatenate([A, P], axis=1),
                                    np.concatenate([np.zeros((6, self.K)), np.eye(6) * np.sqrt(self.pose_prior)], 1)])
                b = np.concatenate([b, np.sqrt(self.pose_prior) * back])
                lo = np.concatenate([np.zeros(self.K), np.full(6, -np.inf)])
                hi = np.concatenate([np.ones(self.K), np.full(6, np.inf)])
                if self.fix_generic:
                    b = b - A[:, :n0] @ w0
                    A, lo, hi = A[:, n0:], lo[n0:], hi[n0:]
                Q, R = np.linalg.qr(A)
                z = lsq_linear(R, Q.T @ b, bounds=(lo, hi), method="bvls").x
                x = np.concatenate([w0, z[:-6]]) if self.fix_generic else z[:-6]
                dR = Rotation.from_rotvec(np.radians(z[-6:-3])).as_matrix()
                A3, t3 = dR @ A3, t3 + 0.1 * z[-3:]
                Bw = self.B @ A3.T
                Bflat = None
                C0w = ctx.C0 @ A3.T + t3
                continue
            if self.fix_generic:
                # the generic weights stay the base tracker's: only the personal lip shapes move
                b = b - A[:, :n0] @ w0
                A = A[:, n0:]
                Q, R = np.linalg.qr(A)
                z = lsq_linear(R, Q.T @ b, bounds=(0.0, 1.0), method="bvls").x
                x = np.concatenate([w0, z])
                continue
            # min |A x - b|^2 = |R x - Q^T b|^2 + const: the bounded solve runs on the K x K factor
            Q, R = np.linalg.qr(A)
            x = lsq_linear(R, Q.T @ b, bounds=(0.0, 1.0), method="bvls").x
        return C0w + np.tensordot(x, Bw, 1), x


def fit_variant(sub, take_name: str, train_takes: list[str], model, variant: str, *, ctx=None, lip_shapes=None,
                frames=None) -> np.ndarray:
    """(F, V, 3) world meshes of one variant (:data:`VARIANTS`) of the baseline on one take, in memory.

    ``train_takes``: the subject's takes the personal blendshapes come from (never the fitted take);
    ``frames``: fit only these frames (the others keep the base tracker's mesh)."""
    from liplab.correction import load_subject_context

    if variant not in VARIANTS:
        raise InputError(f"unknown contour-baseline variant {variant!r}; use {', '.join(VARIANTS)}")
    if take_name in train_takes:
        raise InputError(f"{sub.name}/{take_name}: the personal blendshapes may not come from the fitted take")
    ctx = ctx or load_subject_context(sub, model)
    if lip_shapes is None:
        lip_shapes = personal_blendshapes(ctx, [sub.take(t) for t in train_takes])
    return ContourBaseline(ctx, lip_shapes, **VARIANTS[variant]).fit_take(sub.take(take_name), frames=frames)


def run_baseline(dataset, *, subjects: str | None = None, takes: str = "test_*", overwrite: bool = False) -> list[dict]:
    """`liplab baseline`: fit the Contour baseline on test takes; writes ``Corrected/contour_baseline``."""
    from liplab.correction import load_face_model, load_subject_context
    from liplab.dataset.select import select_takes

    ds, pairs = select_takes(dataset, subjects=subjects, takes=takes)
    model = load_face_model(ds.root)
    results, fitters = [], {}
    which = "Corrected/contour_baseline"
    for sub, name in pairs:
        tk = sub.take(name)
        if which in tk.meshes() and not overwrite:
            raise InputError(f"{sub.name}/{name} already has {which} (use --overwrite)")
        if sub.name not in fitters:
            train = [sub.take(t) for t in sub.takes() if t.startswith("train_")]
            if not train:
                results.append({"subject": sub.name, "take": name, "skipped": "no training takes (no personal shapes)"})
                fitters[sub.name] = None
                continue
            ctx = load_subject_context(sub, model)
            fitters[sub.name] = ContourBaseline(ctx, personal_blendshapes(ctx, train), **VARIANTS[TABLE1_VARIANT])
        fitter = fitters[sub.name]
        if fitter is None:
            continue
        V = fitter.fit_take(tk)
        tk.write_mesh(which, V.astype(np.float32), model.faces, overwrite=True)
        tk.write_attribute(which, "model", "contour_baseline")
        tk.save()
        results.append({"subject": sub.name, "take": name, "frames": len(V), "path": str(tk.path)})
    return results
