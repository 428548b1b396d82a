"""`liplab bench tracking`: the coarse tracker's per-frame fit (pose + 75 weights to 68 landmarks).

Data: the synthetic world's tracker model (built in-process, deterministic), a random identity,
a smooth random performance (a few blendshapes active at a time, head motion) seen by a
640x480 camera at 60 cm, landmarks projected with 0.8 px noise.

liplab: :func:`liplab.tracking.track` (box-constrained Gauss-Newton on all 81 unknowns, warm
started, one 81x81 bounded QP per step). Reference: what one writes first — per frame,
``scipy.optimize.least_squares`` (trf, bounds on the weights, ``x_scale="jac"`` — the default
scaling does not converge within 100 evaluations here —, finite-difference Jacobian) on the
same energy (rotation vector + translation + weights, priors as extra residuals), warm-started
from the previous frame. Both use the plain L2 landmark loss so they minimize the same energy
(agreement reported); liplab's default robust (Cauchy) loss is timed separately. The reference is
timed on the first frames and its rate extrapolated.
"""

from __future__ import annotations

import time

import numpy as np

from liplab.bench import Row, Section

NAME = "tracking"
HELP = "coarse tracker: frames/s of the per-frame pose + expression fit vs scipy least_squares"


def synthetic_sequence(n_frames: int, seed: int = 5):
    """(model, identity, camera, landmarks (F, 68, 2), true weights (F, B), true poses) of a smooth take."""
    from scipy.ndimage import gaussian_filter1d

    from liplab.camera import PinholeCamera
    from liplab.synth import tracker_model as tm
    from liplab.geometry.gradients import rotation_exp
    from liplab.tracking.fit import Identity
    from liplab.face_model import FaceModel

    rng = np.random.default_rng(seed)
    built = tm.build_tracker_model()
    arrays = built.to_arrays()
    model = FaceModel(arrays, {"kind": "tracker_model", "units": "mm", "blendshape_names": built.blendshape_names},
                      source="synthetic tracker model")
    ident = Identity(alpha=rng.normal(0, 0.7, model.n_identity), scale=tm.MODEL_SCALE ** -1)
    cam = PinholeCamera.look_at([0, 1.2, 60], [0, 1.2, 0], fx=1440, width=640, height=480, name="mono")
    B = model.n_blendshapes
    W = np.zeros((n_frames, B))
    for _ in range(max(4, n_frames // 15)):           # smooth bumps of a few blendshapes
        k, c, width, amp = rng.integers(B), rng.integers(n_frames), rng.uniform(5, 25), rng.uniform(0.3, 1.0)
        W[:, k] += amp * np.exp(-0.5 * ((np.arange(n_frames) - c) / width) ** 2)
    W = np.clip(W, 0, 1)
    rot = gaussian_filter1d(rng.normal(0, 1, (n_frames, 3)), 10, axis=0)
    rot *= np.deg2rad(4.0) / max(np.abs(rot).max(), 1e-9)
    trans = gaussian_filter1d(rng.normal(0, 1, (n_frames, 3)), 10, axis=0)
    trans *= 0.8 / max(np.abs(trans).max(), 1e-9)
    Lb = model.landmark_base(ident.alpha)
    lm = np.empty((n_frames, 68, 2))
    poses = np.empty((n_frames, 4, 4))
    for f in range(n_frames):
        R = rotation_exp(rot[f]) @ tm.R_MODEL
        t = tm.MODEL_ORIGIN + trans[f]
        L = Lb + np.tensordot(W[f], model.landmark_blend, 1)
        X = ident.scale * L @ R.T + t
        lm[f] = cam.project(X) + rng.normal(0, 0.8, (68, 2))
        poses[f] = np.eye(4)
        poses[f, :3, :3], poses[f, :3, 3] = ident.scale * R, t
    return model, ident, cam, lm, W, poses


def reference_track(model, ident, cam, landmarks, settings, n_frames: int):
    """scipy least_squares per frame on the same energy; returns (weights, R, t, energies) for n_frames."""
    from scipy.optimize import least_squares

    from liplab.geometry.gradients import rotation_exp
    from liplab.tracking.fit import _FrameSolver, _pnp, prepare_landmarks

    prep = prepare_landmarks(landmarks[:n_frames], cam, settings)
    fs = _FrameSolver(model, ident, settings)
    B = model.n_blendshapes
    R0, t0 = _pnp(ident.scale * fs.Lb, prep.obs[0], prep.conf[0], prep.K2, prep.c2)
    w_prev = np.zeros(B)
    x = np.concatenate([np.zeros(3), t0, np.zeros(B)])
    R_base = R0
    out_w, out_R, out_t, energies = [], [], [], []
    for f in range(n_frames):
        lam_t = 0.0 if f == 0 else settings.temporal
        obs, conf = prep.obs[f], prep.conf[f]

        def fun(p, obs=obs, conf=conf, R_base=R_base, w_prev=w_prev, lam_t=lam_t):
            r, _, _ = fs.residual(rotation_exp(p[:3]) @ R_base, p[3:6], p[6:], obs, conf, prep.K2, prep.c2)
            return np.concatenate([r.ravel(), np.sqrt(settings.weight_prior) * p[6:],
                                   np.sqrt(lam_t) * (p[6:] - w_prev)])

        lo = np.concatenate([np.full(6, -np.inf), np.zeros(B)])
        hi = np.concatenate([np.full(6, np.inf), np.ones(B)])
        x0 = np.clip(x, lo + 1e-12, hi - 1e-12)
        x0[:3] = 0.0
        sol = least_squares(fun, x0, bounds=(lo, hi), method="trf", x_scale="jac")
        R = rotation_exp(sol.x[:3]) @ R_base
        t, w = sol.x[3:6], sol.x[6:]
        energies.append(float(sol.fun @ sol.fun))      # = liplab's energy (same residuals, squared)
        out_w.append(w)
        out_R.append(R)
        out_t.append(t)
        R_base, w_prev, x = R, w, np.concatenate([np.zeros(3), t, w])
    return np.array(out_w), np.array(out_R), np.array(out_t), np.array(energies)


def run(quick: bool) -> Section:
    from dataclasses import replace

    from liplab.evaluation.metrics import lip_error
    from liplab.tracking.fit import TrackerSettings, _FrameSolver, prepare_landmarks, track

    n_frames = 300 if quick else 1200
    n_ref = 20 if quick else 60
    model, ident, cam, lm, W_true, poses_true = synthetic_sequence(n_frames)
    st_l2 = replace(TrackerSettings(), robust="l2")
    st_def = TrackerSettings()

    track(model, ident, lm[:10], cam, st_l2)                    # warm-up (imports, caches)
    runs_l2 = [track(model, ident, lm, cam, st_l2) for _ in range(2 if quick else 3)]
    tr_l2 = min(runs_l2, key=lambda r: r.seconds)
    runs_def = [track(model, ident, lm, cam, st_def) for _ in range(2 if quick else 3)]
    tr_def = min(runs_def, key=lambda r: r.seconds)
    fps_l2 = n_frames / tr_l2.seconds
    fps_def = n_frames / tr_def.seconds

    from threadpoolctl import threadpool_limits

    with threadpool_limits(1, "blas"):       # as liplab: threads only slow these small problems down
        t0 = time.perf_counter()
        W_ref, R_ref, t_ref, E_ref = reference_track(model, ident, cam, lm, st_l2, n_ref)
        fps_ref = n_ref / (time.perf_counter() - t0)

    # same energy at both solutions (liplab's own energy function on the reference's result)
    prep = prepare_landmarks(lm[:n_ref], cam, st_l2)
    fs = _FrameSolver(model, ident, st_l2)
    E_ours = []
    for f in range(n_ref):
        Rc = cam.R @ (tr_l2.pose[f, :3, :3] / ident.scale)
        tc = cam.R @ tr_l2.pose[f, :3, 3] + cam.t
        r, _, _ = fs.residual(Rc, tc, tr_l2.weights[f], prep.obs[f], prep.conf[f], prep.K2, prep.c2)
        w_prev = tr_l2.weights[f - 1] if f else tr_l2.weights[f]
        E_ours.append(fs.energy(r, tr_l2.weights[f], w_prev, 0.0 if f == 0 else st_l2.temporal))
    E_ours = np.array(E_ours)
    rel = float(np.median((E_ours - E_ref) / E_ref))

    # accuracy against the generating truth (the model can represent it exactly)
    M_true = model.shape(ident.alpha, W_true)
    C_true = np.einsum("fij,fvj->fvi", poses_true[:, :3, :3], M_true) + poses_true[:, None, :3, 3]
    err_l2 = float(lip_error(tr_l2.vertices(model, ident), C_true, model.mouth_vertices, model.lip_vertices).mean())
    err_def = float(lip_error(tr_def.vertices(model, ident), C_true, model.mouth_vertices,
                              model.lip_vertices).mean())

    sec = Section(NAME, "Coarse tracker (per-frame pose + 75 blendshape weights)")
    sec.rows.append(Row("tracking, L2 landmark loss (same energy as the reference)", fps_l2, "frames/s",
                        reference=fps_ref, target="≥ 100 frames/s", passed=fps_l2 >= 100))
    sec.rows.append(Row("tracking, default settings (Cauchy landmark loss)", fps_def, "frames/s",
                        target="≥ 100 frames/s", passed=fps_def >= 100))
    sec.notes += [
        f"{n_frames} frames, 68 landmarks, 640x480 camera, 0.8 px landmark noise; the model is the synthetic "
        f"world's tracker model (V = {model.n_vertices}, 75 blendshapes, 10 identity directions).",
        f"Reference: scipy.optimize.least_squares (trf, bounded, x_scale='jac', finite-difference Jacobian) per "
        f"frame, warm started, timed on the first {n_ref} frames.",
        f"Energy at liplab's solution vs the reference's (median relative difference over {n_ref} frames): "
        f"{rel:+.2e} (negative: liplab's is lower).",
        f"Mean lip-region error against the generating shapes: {err_l2:.3f} cm (L2), {err_def:.3f} cm "
        f"(default) — the noise floor of 0.8 px landmarks, not the tracker's error on real lips.",
    ]
    return sec
