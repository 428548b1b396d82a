"""liplab.tracking: the model file, the solvers against scipy oracles, tracking, NaN frames, lip_error."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from liplab.errors import InputError
from liplab.evaluation.metrics import lip_error
from liplab.tracking import FaceModel, TrackerSettings, fit_identity, track
from liplab.geometry.gradients import rotation_exp
from liplab.tracking.fit import _FrameSolver, _pnp, box_qp, prepare_landmarks, robust_loss


@pytest.fixture(scope="module")
def seq():
    """(model, identity, camera, landmarks, weights, poses) of a smooth 40-frame take made by the model."""
    from liplab.bench.suite_tracking import synthetic_sequence

    return synthetic_sequence(40, seed=11)


@pytest.fixture(scope="module")
def model_arrays():
    from liplab.synth import tracker_model as tm

    built = tm.build_tracker_model()
    return built.to_arrays(), {"kind": "tracker_model", "units": "mm (model space)",
                               "blendshape_names": built.blendshape_names, "contour_level": built.contour_level}


def true_meshes(model, ident, W, poses):
    M = model.shape(ident.alpha, W)
    return np.einsum("fij,fvj->fvi", poses[:, :3, :3], M) + poses[:, None, :3, 3]


# ---------------------------------------------------------------------- the model file
def test_model_file_round_trip_and_evaluation(tmp_path, model_arrays):
    from liplab.modelio import save_model

    arrays, meta = model_arrays
    path = save_model(tmp_path / "model.npz", arrays, meta)
    m = FaceModel.load(path)
    assert (m.n_vertices, m.n_identity, m.n_blendshapes) == (arrays["neutral"].shape[0], 10, 75)
    assert m.unit_scale == 0.1 and m.units == "mm"
    rng = np.random.default_rng(0)
    alpha, w = rng.normal(size=10), rng.uniform(size=(3, 75))
    V = m.shape(alpha, w)
    want = (arrays["neutral"] + np.tensordot(alpha, arrays["identity_basis"], 1)
            + np.tensordot(w, arrays["blendshapes"], (1, 0)))
    np.testing.assert_allclose(V, want, atol=1e-9)
    # landmarks on the mesh == the precomputed linear landmark operators
    np.testing.assert_allclose(m.landmarks(V), m.landmark_base(alpha) + np.tensordot(w, m.landmark_blend, 1),
                               atol=1e-9)
    assert FaceModel.load(path, expect_topology=m.topology_hash).topology_hash == m.topology_hash


def test_model_file_refusals(tmp_path, model_arrays, monkeypatch):
    import liplab.modelio as mio

    arrays, meta = model_arrays
    with monkeypatch.context() as mp:     # a file written by a future format version
        mp.setattr(mio, "FORMAT_VERSION", 99)
        mio.save_model(tmp_path / "v99.npz", arrays, meta)
    with pytest.raises(InputError, match="format version 99"):
        FaceModel.load(tmp_path / "v99.npz")
    good = mio.save_model(tmp_path / "good.npz", arrays, meta)
    with pytest.raises(InputError, match="topology"):
        FaceModel.load(good, expect_topology="0123456789abcdef")
    bad_faces = {**arrays, "faces": arrays["faces"] + 5}
    with pytest.raises(InputError, match="outside"):
        FaceModel(bad_faces, meta)
    other_topology = {**arrays, "blendshapes": arrays["blendshapes"][:, :-3]}
    with pytest.raises(InputError, match="blendshapes must be"):
        FaceModel(other_topology, meta)
    with pytest.raises(InputError, match="lacks"):
        FaceModel({k: v for k, v in arrays.items() if k != "landmark_bary"}, meta)
    with pytest.raises(InputError, match="not a 'tracker_model'"):
        FaceModel(arrays, {**meta, "kind": "rbf"})
    with pytest.raises(InputError, match="units"):
        FaceModel(arrays, {**meta, "units": "furlong"})
    m = FaceModel(arrays, meta)
    with pytest.raises(InputError, match="75 entries"):
        m.shape(np.zeros(10), np.zeros(74))


# ---------------------------------------------------------------------- numerics against oracles
@settings(max_examples=40, deadline=None)
@given(n=st.integers(2, 12), seed=st.integers(0, 10_000))
def test_box_qp_matches_scipy_bounded_least_squares(n, seed):
    from scipy.optimize import lsq_linear

    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n + 3, n))
    b = rng.normal(size=n + 3) * 3
    lo = -rng.uniform(0, 1, n)
    hi = rng.uniform(0, 1, n)
    lo[rng.random(n) < 0.2] = -np.inf
    H, g = A.T @ A, -A.T @ b
    x = box_qp(H, g, lo, hi)
    ref = lsq_linear(A, b, bounds=(lo, hi), method="bvls", tol=1e-12).x
    f = lambda z: 0.5 * z @ H @ z + g @ z  # noqa: E731
    assert np.all(x >= lo - 1e-12) and np.all(x <= hi + 1e-12)
    assert f(x) <= f(ref) + 1e-8 * (1 + abs(f(ref)))


@given(st.lists(st.floats(-3, 3), min_size=3, max_size=3))
def test_rotation_exp_matches_scipy(v):
    from scipy.spatial.transform import Rotation

    v = np.array(v)  # the tracker's steps use the Rodrigues arithmetic
    np.testing.assert_allclose(rotation_exp(v, method="rodrigues"), Rotation.from_rotvec(v).as_matrix(), atol=1e-12)


def test_robust_losses_are_quadratic_near_zero_and_weights_match_gradient():
    rng = np.random.default_rng(2)
    r = rng.normal(size=(68, 2)) * 3
    for kind in ("l2", "huber", "cauchy"):
        rho, w = robust_loss(r, kind, 1.5)
        small, _ = robust_loss(r * 1e-4, kind, 1.5)
        assert small == pytest.approx(((r * 1e-4) ** 2).sum(), rel=1e-6)
        # IRLS weight = rho'(x) / (2x): compare with a finite difference of the per-landmark loss
        eps = 1e-6
        rho2, _ = robust_loss(r * (1 + eps), kind, 1.5)
        x2 = (r * r).sum(1)
        assert (rho2 - rho) / eps == pytest.approx(float((2 * w * x2).sum()), rel=1e-4)
    with pytest.raises(InputError, match="robust loss"):
        robust_loss(r, "tukey", 1.0)


def test_frame_solver_reaches_the_scipy_least_squares_optimum(seq):
    from scipy.optimize import least_squares

    model, ident, cam, lm, W, _ = seq
    st_l2 = replace(TrackerSettings(), robust="l2")
    prep = prepare_landmarks(lm[:1], cam, st_l2)
    fs = _FrameSolver(model, ident, st_l2)
    R0, t0 = _pnp(ident.scale * fs.Lb, prep.obs[0], prep.conf[0], prep.K2, prep.c2)
    B = model.n_blendshapes
    _, _, _, E, _ = fs.solve(R0, t0, np.zeros(B), np.zeros(B), prep.obs[0], prep.conf[0], prep.K2, prep.c2, 40, 0.0)

    def fun(p):
        r, _, _ = fs.residual(rotation_exp(p[:3]) @ R0, p[3:6], p[6:], prep.obs[0], prep.conf[0], prep.K2, prep.c2)
        return np.concatenate([r.ravel(), np.sqrt(st_l2.weight_prior) * p[6:]])

    lo = np.concatenate([np.full(6, -np.inf), np.zeros(B)])
    hi = np.concatenate([np.full(6, np.inf), np.ones(B)])
    sol = least_squares(fun, np.concatenate([np.zeros(3), t0, np.full(B, 1e-6)]), bounds=(lo, hi),
                        x_scale="jac", ftol=1e-12, xtol=1e-12, gtol=1e-12)
    assert E <= float(sol.fun @ sol.fun) * (1 + 1e-5)


# ---------------------------------------------------------------------- tracking
def test_track_recovers_a_sequence_the_model_can_represent(seq):
    model, ident, cam, lm, W, poses = seq
    tr = track(model, ident, lm, cam)
    assert tr.tracked.all() and tr.n_untracked == 0
    assert tr.weights.min() >= 0 and tr.weights.max() <= 1
    C = tr.vertices(model, ident)
    err = lip_error(C, true_meshes(model, ident, W, poses), model.mouth_vertices, model.lip_vertices)
    assert err.max() < 0.1 and err.mean() < 0.05          # cm; 0.8 px landmark noise
    # the pose is a similarity with the fixed scale
    s = np.cbrt(np.linalg.det(tr.pose[:, :3, :3]))
    np.testing.assert_allclose(s, ident.scale, rtol=1e-9)
    # world placement, not just shape: vertices within a few mm of the truth before any alignment
    assert np.abs(C - true_meshes(model, ident, W, poses)).mean() < 0.5


def test_nan_frames_are_untracked_and_hold_the_previous_shape(seq):
    model, ident, cam, lm, W, _ = seq
    lm = lm.copy()
    lm[[0, 7, 8]] = np.nan                     # detector failures (leading and inside)
    lm[12, :40] = np.nan                       # too few landmarks left
    lm[15, 50:68] = np.nan                     # the face is there, the mouth is not (occluded)
    tr = track(model, ident, lm, cam)
    assert tr.n_untracked == 5
    assert list(np.flatnonzero(~tr.tracked)) == [0, 7, 8, 12, 15]
    assert tr.reasons[7] == "no face detected" and tr.reasons[12] == "only 28 landmarks"
    assert tr.reasons[15] == "mouth not visible (only 2 mouth landmarks)"
    C = tr.vertices(model, ident)
    assert np.isfinite(C).all()
    np.testing.assert_array_equal(C[0], C[1])      # leading: the first tracked frame
    np.testing.assert_array_equal(C[7], C[6])
    np.testing.assert_array_equal(C[8], C[6])
    np.testing.assert_array_equal(C[12], C[11])
    np.testing.assert_array_equal(C[15], C[14])
    assert np.isnan(tr.residual[7]) and np.isfinite(tr.residual[6])


def test_no_face_in_any_frame_is_a_clear_error(seq):
    model, ident, cam, lm, _, _ = seq
    with pytest.raises(InputError, match="no frame could be tracked"):
        track(model, ident, np.full((5, 68, 2), np.nan), cam, what="take X")
    with pytest.raises(InputError, match=r"\(frames, 68, 2\)"):
        track(model, ident, lm[:, :60], cam)


def test_fit_identity_recovers_scale_and_landmarks(seq):
    model, ident, cam, _, _, poses = seq
    # the subject's neutral (no expression) seen once, as a reference capture would be
    X = model.landmark_base(ident.alpha) @ poses[0, :3, :3].T + poses[0, :3, 3]
    neutral = cam.project(X) + np.random.default_rng(3).normal(0, 0.5, (68, 2))
    fitted = fit_identity(model, [(neutral, cam)])
    assert fitted.scale == pytest.approx(ident.scale, rel=0.03)
    assert fitted.residual < 1.0          # median landmark distance, percent of the inter-ocular distance
    assert fitted.weights.max() < 0.5     # the prior keeps a neutral neutral
    assert fitted.frames == 1 and fitted.alpha.shape == (10,)
    with pytest.raises(InputError, match="no frame with at least"):
        fit_identity(model, [(np.full((68, 2), np.nan), cam)])


def test_identity_from_several_frames_matches_one(seq):
    model, ident, cam, lm, _, _ = seq
    one = fit_identity(model, [(lm[0], cam)])
    three = fit_identity(model, [(lm[0], cam), (lm[10], cam), (lm[20], cam)])
    assert three.frames == 3 and three.weights.shape == (3, 75)
    M1, M3 = model.shape(one.alpha, np.zeros(75)), model.shape(three.alpha, np.zeros(75))
    # neutral shapes agree to a few millimetres (model space is mm)
    assert np.abs(M1 - M3)[model.mouth_vertices].mean() < 2.0


# ---------------------------------------------------------------------- lip_error
def _random_rotation(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    from scipy.spatial.transform import Rotation

    return Rotation.from_quat(q).as_matrix()


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_lip_error_is_rigid_invariant_and_matches_a_per_frame_oracle(seed):
    from liplab.geometry import rigid_transform

    rng = np.random.default_rng(seed)
    F, V = 3, 40
    H = rng.normal(size=(F, V, 3))
    mouth = np.zeros(V, bool)
    mouth[:25] = True
    lip = np.zeros(V, bool)
    lip[5:15] = True
    C = H + rng.normal(scale=0.1, size=H.shape)
    e = lip_error(C, H, mouth, lip)
    moved = np.stack([C[f] @ _random_rotation(rng).T + rng.normal(size=3) * 10 for f in range(F)])
    np.testing.assert_allclose(lip_error(moved, H, mouth, lip), e, atol=1e-9)
    for f in range(F):
        R, t = rigid_transform(C[f][mouth], H[f][mouth])
        want = np.linalg.norm((C[f][lip] @ R.T + t) - H[f][lip], axis=1).mean()
        assert e[f] == pytest.approx(want, abs=1e-9)
    assert np.allclose(lip_error(moved, moved, mouth, lip), 0, atol=1e-9)


def test_lip_error_refuses_mismatched_shapes():
    with pytest.raises(InputError, match="both be"):
        lip_error(np.zeros((2, 5, 3)), np.zeros((2, 6, 3)), np.ones(5, bool), np.ones(5, bool))
    with pytest.raises(InputError, match="masks"):
        lip_error(np.zeros((2, 5, 3)), np.zeros((2, 5, 3)), np.ones(4, bool), np.ones(5, bool))

