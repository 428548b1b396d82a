"""liplab.bvls.bvls is scipy.optimize.lsq_linear(method="bvls") bit for bit (the same path, the same x)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import lsq_linear

from liplab.bvls import bvls


def _problem(seed, m, n, rank_drop, scale, bounded):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(m, n))
    k = min(rank_drop, n // 2)
    if k:                                           # dependent and near-null columns, as in the blendshape factors
        A[:, :k] = A[:, k:2 * k] @ rng.normal(size=(k, k))
        A[:, -1] *= 1e-14
    if m >= n and rng.random() < 0.5:               # the K x K triangular factor the callers solve on
        A = np.linalg.qr(A)[1]
    b = rng.normal(size=A.shape[0]) * scale
    if bounded:                                     # per-variable bounds, some infinite (the Contour baseline's pose)
        lb = rng.uniform(-1.0, 0.0, n)
        ub = lb + rng.uniform(0.1, 2.0, n)
        free = rng.random(n) < 0.2
        lb[free], ub[free] = -np.inf, np.inf
    else:
        lb, ub = 0.0, 1.0
    return A, b, lb, ub


@settings(max_examples=120, deadline=None)
@given(seed=st.integers(0, 10 ** 6), m=st.integers(1, 40), n=st.integers(1, 40), rank_drop=st.integers(0, 4),
       scale=st.sampled_from([0.1, 1.0, 10.0, 100.0]), bounded=st.booleans())
def test_bvls_equals_scipy_bitwise(seed, m, n, rank_drop, scale, bounded):
    A, b, lb, ub = _problem(seed, m, n, rank_drop, scale, bounded)
    ref = lsq_linear(A, b, bounds=(lb, ub), method="bvls").x
    got = bvls(A, b, lb, ub)
    assert np.array_equal(got, ref), np.abs(got - ref).max()


def test_bvls_on_blendshape_fits_at_every_exit():
    """The floor's problem: 75 tracker blendshapes (5 without effect on the mouth: a rank-deficient
    factor) fitted to hard frames; SciPy returns feasible unbounded solutions (status 3), converges
    (1) and stops at its iteration limit (0) -- bvls follows it to the bit in every case."""
    from liplab.synth import face as fm
    from liplab.synth import performance as pf
    from liplab.synth import tracker_model as tm

    model = tm.build_tracker_model()
    A_bs = model.blendshapes.reshape(model.blendshapes.shape[0], -1).T
    rows = np.repeat(model.mouth_vertices, 3)
    Q, R = np.linalg.qr(A_bs[rows])
    C, _ = pf.performance(["rolling", "sticky", "pucker"], 30, np.random.default_rng(3))
    H = tm.face_to_model(fm.evaluate(fm.GENERIC, C, fm.tracker_topology()))
    B = (H - model.neutral[None]).reshape(len(C), -1)[:, rows] @ Q
    status = set()
    for b in B:
        res = lsq_linear(R, b, bounds=(0.0, 1.0), method="bvls")
        status.add(int(res.status))
        assert np.array_equal(bvls(R, b), res.x)
        assert np.array_equal(bvls(R, b, max_iter=2), lsq_linear(R, b, bounds=(0.0, 1.0), method="bvls", max_iter=2).x)
    assert {0, 1, 3} <= status
