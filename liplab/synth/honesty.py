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
    errs, _, surf = floor_frames(ident, controls, model, surface=surface, icp_iterations=icp_iterations)
    return (errs, surf) if surface else errs


def floor_frames(ident: fm.Identity, controls: np.ndarray, model: tm.TrackerModel | None = None, *,
                 surface: bool = True, icp_iterations: int = 4) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(floor, surface floor of the fit before ICP, surface floor after ``icp_iterations``), each
    (n_frames,) cm: :func:`representational_floor` with ``icp_iterations=0`` and with
    ``icp_iterations`` in one pass (one HQ surface and one ray-casting scene per frame; the second
    and third are NaN without ``surface``). Each value is computed exactly as those two calls do."""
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
    surf0 = np.full(len(controls), np.nan)
    surf = np.full(len(controls), np.nan)
    hq = fm.hq_topology("quick") if surface else None
    for f in range(len(controls)):      # one small bounded least-squares problem per frame
        w = lsq_linear(R, B[f], bounds=(0.0, 1.0), method="bvls").x
        fit = base + (A_bs @ w).reshape(-1, 3)
        errs[f] = np.linalg.norm((fit - H[f])[model.lip_vertices], axis=1).mean() / tm.MODEL_SCALE
        if surface:
            surf0[f], surf[f] = _surface_fit(base, A_bs, rows, R, Q, w, fit, ident, controls[f], hq, model,
                                             icp_iterations)
    return errs, surf0, surf


def _surface_fit(base, A_bs, rows, R, Q, w, fit, ident, ctrl, hq, model, iterations) -> tuple[float, float]:
    """Mean lip distance (cm) to the HQ surface of the linear fit, before and after it is refined by
    ICP on that surface (``iterations`` refits of the weights to the mouth's closest points)."""
    import open3d as o3d

    Hq = tm.face_to_model(fm.evaluate(ident, ctrl[None], hq)[0])
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(Hq.astype(np.float32)), o3d.core.Tensor(hq.faces.astype(np.uint32)))
    mouth = model.mouth_vertices
    lip = model.lip_vertices

    def lip_distance(X):
        d = scene.compute_distance(o3d.core.Tensor(X[lip].astype(np.float32))).numpy()
        return float(d.mean()) / tm.MODEL_SCALE

    before = lip_distance(fit)
    if iterations == 0:
        return before, before
    for _ in range(iterations):
        # closest points of the mouth vertices only (each query is independent of the others)
        q = scene.compute_closest_points(o3d.core.Tensor(fit[mouth].astype(np.float32)))["points"].numpy()
        target = fit.copy()
        target[mouth] = q.astype(np.float64)
        w = lsq_linear(R, (target - base).ravel()[rows] @ Q, bounds=(0.0, 1.0), method="bvls").x
        fit = base + (A_bs @ w).reshape(-1, 3)
    return before, lip_distance(fit)


def _floor_reference(ident: fm.Identity, controls: np.ndarray, model: tm.TrackerModel,
                     icp_iterations: int = 4) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`floor_frames` as first written: two full passes (without, then with the ICP refit), the
    closest points queried for every model vertex. The oracle of the tests and the reference of
    ``liplab bench evaluation``."""
    import open3d as o3d

    topo = fm.tracker_topology()
    A_id = model.identity_basis.reshape(len(model.identity_basis), -1).T
    A_bs = model.blendshapes.reshape(model.blendshapes.shape[0], -1).T
    rows = np.repeat(model.mouth_vertices, 3)
    hq = fm.hq_topology("quick")
    out = []
    for iterations in (0, icp_iterations):
        H0 = tm.face_to_model(fm.evaluate(ident, np.zeros((1, fm.N_CONTROLS)), topo)[0])
        alpha = np.linalg.lstsq(A_id, (H0 - model.neutral).ravel(), rcond=None)[0]
        base = model.neutral + np.tensordot(alpha, model.identity_basis, 1)
        H = tm.face_to_model(fm.evaluate(ident, controls, topo))
        Q, R = np.linalg.qr(A_bs[rows])
        B = (H - base[None]).reshape(len(controls), -1)[:, rows] @ Q
        errs, surf = np.empty(len(controls)), np.empty(len(controls))
        for f in range(len(controls)):
            w = lsq_linear(R, B[f], bounds=(0.0, 1.0), method="bvls").x
            fit = base + (A_bs @ w).reshape(-1, 3)
            errs[f] = np.linalg.norm((fit - H[f])[model.lip_vertices], axis=1).mean() / tm.MODEL_SCALE
            Hq = tm.face_to_model(fm.evaluate(ident, controls[f][None], hq)[0])
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(o3d.core.Tensor(Hq.astype(np.float32)), o3d.core.Tensor(hq.faces.astype(np.uint32)))
            for _ in range(iterations):
                q = scene.compute_closest_points(o3d.core.Tensor(fit.astype(np.float32)))["points"].numpy()
                target = fit.copy()
                target[model.mouth_vertices] = q.astype(np.float64)[model.mouth_vertices]
                w = lsq_linear(R, (target - base).ravel()[rows] @ Q, bounds=(0.0, 1.0), method="bvls").x
                fit = base + (A_bs @ w).reshape(-1, 3)
            d = scene.compute_distance(o3d.core.Tensor(fit[model.lip_vertices].astype(np.float32))).numpy()
            surf[f] = float(d.mean()) / tm.MODEL_SCALE
        out.append((errs, surf))
    return out[0][0], out[0][1], out[1][1]


def floor_groups(subjects: dict[str, fm.Identity], controls: dict[str, np.ndarray],
                 categories: dict[str, list[str]], *, max_frames_per_category: int = 40,
                 seed: int = 0) -> list[tuple[str, str, np.ndarray]]:
    """The (subject, category, frame indices) groups of :func:`floor_table`, in its order, with the
    seeded subsample of each category drawn here (before any work is dispatched)."""
    rng = np.random.default_rng(seed)
    out = []
    for name in subjects:
        cats = np.array(categories[name])
        for cat in sorted(set(cats)):
            idx = np.flatnonzero(cats == cat)
            if len(idx) > max_frames_per_category:
                idx = np.sort(rng.choice(idx, max_frames_per_category, replace=False))
            out.append((name, cat, idx))
    return out


_MODEL: list = []


def _floor_task(ident: fm.Identity, controls: np.ndarray) -> dict:
    """Worker task: the three floors of one group's frames (means); the tracker model is built once
    per process."""
    if not _MODEL:
        _MODEL.append(tm.build_tracker_model())
    e, es, ei = floor_frames(ident, controls, _MODEL[0], surface=True)
    return {"frames": len(controls), "floor_cm": float(e.mean()), "surface_floor_cm": float(es.mean()),
            "surface_floor_icp_cm": float(ei.mean())}


def floor_table(subjects: dict[str, fm.Identity], controls: dict[str, np.ndarray], categories: dict[str, list[str]],
                *, max_frames_per_category: int = 40, seed: int = 0, executor=None) -> pd.DataFrame:
    """Floor per subject and category: mean over (a seeded subsample of) the frames of that category.

    ``executor`` (:class:`liplab.parallel.Executor`): one task per (subject, category), largest
    first; the subsamples are drawn before dispatch, so the table is the same for any worker count.
    """
    from liplab.parallel import Executor, Task

    groups = floor_groups(subjects, controls, categories, max_frames_per_category=max_frames_per_category,
                          seed=seed)
    order = sorted(range(len(groups)), key=lambda i: -len(groups[i][2]))      # long tasks first
    tasks = [Task(_floor_task, (subjects[groups[i][0]], controls[groups[i][0]][groups[i][2]]),
                  f"floor {groups[i][0]}/{groups[i][1]}") for i in order]
    res = (executor or Executor()).run(tasks, desc="representational floor")
    by_group = dict(zip(order, res))
    return pd.DataFrame([{"subject": name, "category": cat, **by_group[i]} for i, (name, cat, _) in enumerate(groups)])
