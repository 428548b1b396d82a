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


def representational_floor(ident: fm.Identity, controls: np.ndarray, model: tm.TrackerModel | None = None,
                           ) -> np.ndarray:
    """Per-frame mean lip-region error (cm) of the best linear-model fit, (n_frames,)."""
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
    for f in range(len(controls)):      # one small bounded least-squares problem per frame
        w = lsq_linear(R, B[f], bounds=(0.0, 1.0), method="bvls").x
        fit = base + (A_bs @ w).reshape(-1, 3)
        errs[f] = np.linalg.norm((fit - H[f])[model.lip_vertices], axis=1).mean() / tm.MODEL_SCALE
    return errs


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
            e = representational_floor(ident, C[idx], model)
            rows.append({"subject": name, "category": cat, "frames": len(idx), "floor_cm": float(e.mean())})
    return pd.DataFrame(rows)
