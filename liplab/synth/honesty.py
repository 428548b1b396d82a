"""Is the synthetic problem honest? The tracker's representational floor per frame category.

The floor is the best least-squares fit of the tracker's linear model (identity fitted once on
the subject's neutral, then 75 expression weights bounded to [0, 1] per frame) to the true HQ
mouth region resampled at the tracker's vertices through the *true* correspondence. No tracker
can do better than this from any cue, so the correction the paper learns must cover at least
this gap on the hard categories (rolling, pucker/kiss, sticky lips) while the easy ones
(neutral, speech) stay clearly below it.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
from scipy.optimize import lsq_linear

from liplab.synth import face as fm
from liplab.synth import tracker_model as tm


def representational_floor(ident: fm.Identity, controls: np.ndarray, model: tm.TrackerModel | None = None, *,
                           surface: bool = False, icp_iterations: int = 4):
    """Per-frame mean lip-region error (cm) of the best linear-model fit, (n_frames,).

    With ``surface``, also the surface floor: the fit is refined by ICP against the HQ surface of
    the frame (the expression weights chase the closest surface points, so sliding along the
    surface costs nothing) and the mean distance of its lip vertices to that surface is returned
    as a second (n_frames,) array. A linear model that only misses where material *slides* has a
    small surface floor; one that cannot follow the lips' *shape* has a large one.
    """
    model = model or tm.build_tracker_model()
    topo = fm.tracker_topology()
    A_id = model.identity_basis.reshape(len(model.identity_basis), -1).T
    A_bs = model.blendshapes.reshape(model.blendshapes.shape[0], -1).T
    rows = np.repeat(model.mouth_vertices, 3)
    H0 = tm.face_to_model(fm.evaluate(ident, np.zeros((1, fm.N_CONTROLS)), topo)[0])
    alpha = np.linalg.lstsq(A_id, (H0 - model.neutral).ravel(), rcond=None)[0]
    base = model.neutral + np.tensordot(alpha, model.identity_basis, 1)
    H = tm.face_to_model(fm.evaluate(ident, controls, topo))
    # min ||A w - b||² = ||R w - Q^T b||² + const: solve the bounded problem on the 75x75 factor
    Q, R = np.linalg.qr(A_bs[rows])
    B = (H - base[None]).reshape(len(controls), -1)[:, rows] @ Q
    errs = np.empty(len(controls))
    surf = np.full(len(controls), np.nan)
    hq = fm.hq_topology("quick") if surface else None
    for f in range(len(controls)):      # one small bounded least-squares problem per frame
        w = lsq_linear(R, B[f], bounds=(0.0, 1.0), method="bvls").x
        fit = base + (A_bs @ w).reshape(-1, 3)
        errs[f] = np.linalg.norm((fit - H[f])[model.lip_vertices], axis=1).mean() / tm.MODEL_SCALE
        if surface:
            surf[f] = _surface_fit(base, A_bs, rows, R, Q, w, fit, ident, controls[f], hq, model, icp_iterations)
    return (errs, surf) if surface else errs


def _surface_fit(base, A_bs, rows, R, Q, w, fit, ident, ctrl, hq, model, iterations) -> float:
    """Mean lip distance (cm) to the HQ surface of the linear fit refined by ICP on that surface."""
    import open3d as o3d

    Hq = tm.face_to_model(fm.evaluate(ident, ctrl[None], hq)[0])
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(Hq.astype(np.float32)), o3d.core.Tensor(hq.faces.astype(np.uint32)))
    mouth = model.mouth_vertices
    for _ in range(iterations):
        q = scene.compute_closest_points(o3d.core.Tensor(fit.astype(np.float32)))["points"].numpy().astype(np.float64)
        target = fit.copy()
        target[mouth] = q[mouth]
        w = lsq_linear(R, (target - base).ravel()[rows] @ Q, bounds=(0.0, 1.0), method="bvls").x
        fit = base + (A_bs @ w).reshape(-1, 3)
    d = scene.compute_distance(o3d.core.Tensor(fit[model.lip_vertices].astype(np.float32))).numpy()
    return float(d.mean()) / tm.MODEL_SCALE


def floor_table(subjects: dict[str, fm.Identity], controls: dict[str, np.ndarray], categories: dict[str, list[str]],
                *, max_frames_per_category: int = 40, seed: int = 0) -> pd.DataFrame:
    """Floor per subject and category: mean over (a seeded subsample of) the frames of that category."""
    rng = np.random.default_rng(seed)
    model = tm.build_tracker_model()
    rows = []
    for name, ident in subjects.items():
        C, cats = controls[name], np.array(categories[name])
        for cat in sorted(set(cats)):
            idx = np.flatnonzero(cats == cat)
            if len(idx) > max_frames_per_category:
                idx = np.sort(rng.choice(idx, max_frames_per_category, replace=False))
            e, es = representational_floor(ident, C[idx], model, surface=True, icp_iterations=0)
            _, ei = representational_floor(ident, C[idx], model, surface=True)
            rows.append({"subject": name, "category": cat, "frames": len(idx), "floor_cm": float(e.mean()),
                         "surface_floor_cm": float(es.mean()), "surface_floor_icp_cm": float(ei.mean())})
    return pd.DataFrame(rows)
