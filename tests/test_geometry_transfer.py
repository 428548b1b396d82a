"""Reconstruction from a correction layer (deformation transfer) and rigid/similarity transforms."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from liplab.bench.suite_geometry import bench_problem, reference_reconstruct
from liplab.errors import InputError, SolveError
from liplab.geometry import (
    Reconstructor, apply_pose, apply_transform, correction_layer, encode, from_pose_matrix, invert_pose,
    rigid_transform, similarity_transform, to_pose_matrix,
)
from liplab.geometry.primitives import grid_mesh, height_field_mesh


@pytest.fixture(scope="module")
def big():
    """Paper-scale template (10k vertices, 10k mask triangles) and 6 posed frames."""
    P = bench_problem(100, 100, n_mask=10_000, frames=6, seed=3)
    P["rec"] = Reconstructor(P["V"], P["F"], P["mask"], pin_rings=P["pin_rings"])
    return P


def test_exactness_on_10k_mesh_with_pose_removed_and_reapplied(big):
    V, H, poses, rec = big["V"], big["H"], big["poses"], big["rec"]
    assert len(V) == 10_000 and rec.n_mask == 10_000
    C_world = apply_pose(poses, np.broadcast_to(V, H.shape))      # tracker: neutral, rigidly posed
    layer = rec.correction_layer(np.broadcast_to(V, H.shape), H)  # canonical frames
    X = rec.reconstruct(C_world, layer, pose=poses)
    truth = apply_pose(poses, H)
    rms = np.sqrt(np.mean(np.sum((X - truth) ** 2, axis=-1)))
    assert rms < 1e-5, rms
    assert rms < 1e-9  # float64 throughout: in practice ~1e-15
    # pinned vertices are the input frame, bit for bit
    np.testing.assert_array_equal(X[:, rec.pinned], C_world[:, rec.pinned])
    # batched == frame by frame
    for b in (0, 5):
        np.testing.assert_allclose(rec.reconstruct(C_world[b], layer[b], pose=poses[b]), X[b], atol=1e-12)


def test_identity_layer_reproduces_input_exactly(big):
    rec = big["rec"]
    C = big["H"][:2] + 1.0
    np.testing.assert_array_equal(rec.reconstruct(C, rec.identity_layer(2)), C)
    np.testing.assert_array_equal(rec.reconstruct(C[0], rec.identity_layer()), C[0])
    np.testing.assert_array_equal(rec.reconstruct(C[0], rec.identity_layer(), pose=big["poses"][0]), C[0])


def _small_problem(seed=0):
    V, F, _ = height_field_mesh(18, 20, (6.0, 7.0), jitter=0.3, seed=seed)
    c = V[F].mean(axis=1)
    mask = np.hypot(c[:, 0] - 3.0, c[:, 1] - 3.5) < 2.0
    return V, F, mask


def test_matches_independent_spsolve_reference_for_arbitrary_layers():
    V, F, mask = _small_problem()
    rec = Reconstructor(V, F, mask, pin_rings=1)
    rng = np.random.default_rng(0)
    C = V + 0.05 * rng.normal(size=V.shape)                     # a tracker frame, not the neutral
    layer = encode(Rotation.from_rotvec(0.4 * rng.normal(size=(rec.n_mask, 3))).as_matrix()
                   @ (np.eye(3) + 0.2 * rng.normal(size=(rec.n_mask, 3, 3))))
    X = rec.reconstruct(C, layer)
    ref = reference_reconstruct(V, F, mask, rec.pinned, C, layer)
    np.testing.assert_allclose(X, ref, atol=1e-10)
    assert np.abs(X - C).max() > 1e-2  # the layer really changed the mesh


def test_several_components_and_isolated_vertices():
    V1, F1, _ = grid_mesh(8, 8, (3.0, 3.0))
    V = np.vstack([V1, V1 + [5.0, 0, 0], [[20.0, 20.0, 20.0]]])   # two patches + an isolated vertex
    F = np.vstack([F1, F1 + len(V1)])
    mask = np.zeros(len(F), bool)
    c = V[F].mean(axis=1)
    mask[np.hypot(c[:, 0] - 1.5, c[:, 1] - 1.5) < 0.8] = True        # only in the first patch
    rec = Reconstructor(V, F, mask, pin_rings=1)
    assert rec.pinned[-1] and rec.pinned[len(V1):].all()
    layer = encode(np.broadcast_to(1.1 * np.eye(3), (rec.n_mask, 3, 3)))
    X = rec.reconstruct(V, layer)
    np.testing.assert_array_equal(X[len(V1):], V[len(V1):])
    assert np.isfinite(X).all()
    # mask on both patches, the second covered entirely by the dilated mask: unpinned component
    mask2 = mask.copy()
    mask2[len(F1):] = True
    with pytest.raises(SolveError, match=r"connected component 1 .*no pinned vertex"):
        Reconstructor(V, F, mask2, pin_rings=1)


def test_mask_covering_everything_or_nothing():
    V, F, mask = _small_problem()
    with pytest.raises(SolveError, match="no pinned vertex"):
        Reconstructor(V, F, np.ones(len(F), bool))
    with pytest.raises(InputError, match="face mask is empty"):
        Reconstructor(V, F, np.zeros(len(F), bool))
    with pytest.raises(InputError, match="shape"):
        Reconstructor(V, F, mask[:-1])


def test_bad_frames_and_layers_are_clear_errors():
    V, F, mask = _small_problem()
    rec = Reconstructor(V, F, mask)
    good = rec.identity_layer()
    bad = good.copy()
    bad[3, 4] = np.nan
    with pytest.raises(InputError, match="NaN or Inf"):
        rec.reconstruct(V, bad)
    with pytest.raises(InputError, match="mask triangles"):
        rec.reconstruct(V, good[:-1])
    with pytest.raises(InputError, match="vertices"):
        rec.reconstruct(V[:-1], good)
    Vn = V.copy()
    Vn[0, 0] = np.inf
    with pytest.raises(InputError, match="NaN or Inf"):
        rec.reconstruct(Vn, good)
    with pytest.raises(InputError, match="counts must match"):
        rec.reconstruct(np.stack([V, V, V]), np.stack([good, good]))
    with pytest.raises(InputError):
        rec.reconstruct(V, good, pose=np.diag([1.0, 1.0, -1.0, 1.0]))  # reflection is not a pose
    Vd = V.copy()
    Vd[F[0, 2]] = 0.5 * (Vd[F[0, 0]] + Vd[F[0, 1]])
    with pytest.raises(InputError, match="zero-area"):
        Reconstructor(Vd, F, mask)


def test_correction_layer_degenerate_frame_is_finite_and_flagged():
    V, F, mask = _small_problem()
    C = V.copy()
    f = F[mask][0]
    C[f[2]] = 0.5 * (C[f[0]] + C[f[1]])   # tracker frame with one collapsed triangle
    y, deg = correction_layer(C, V, F, mask, return_degenerate=True)
    assert np.isfinite(y).all() and deg[0] and deg.sum() >= 1


# ------------------------------------------------------------------ rigid

def test_similarity_recovers_known_transform_with_weights_and_noise():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(68, 3)) * 5
    R = Rotation.random(random_state=3).as_matrix()
    Y = apply_transform(X, 1.7, R, [1.0, -2.0, 3.0])
    s, R2, t = similarity_transform(X, Y)
    np.testing.assert_allclose([s], [1.7], rtol=1e-12)
    np.testing.assert_allclose(R2, R, atol=1e-12)
    np.testing.assert_allclose(t, [1.0, -2.0, 3.0], atol=1e-12)
    Yn = Y.copy()
    Yn[:5] += 100.0                                   # outliers, weighted out
    w = np.ones(68)
    w[:5] = 0
    s, R2, t = similarity_transform(X, Yn, w)
    np.testing.assert_allclose(R2, R, atol=1e-12)
    R3, _ = rigid_transform(X, apply_transform(X, 1.0, R, 0.0))
    np.testing.assert_allclose(R3, R, atol=1e-12)
    # mirrored data still gives a proper rotation
    _, Rm, _ = similarity_transform(X, X * [-1.0, 1, 1])
    np.testing.assert_allclose(np.linalg.det(Rm), 1.0)


def test_similarity_needs_three_noncollinear_points():
    with pytest.raises(InputError, match="at least 3"):
        similarity_transform(np.zeros((2, 3)), np.zeros((2, 3)))
    line = np.outer(np.arange(5.0), [1.0, 2.0, 3.0])
    with pytest.raises(InputError, match="collinear"):
        similarity_transform(line, line)


def test_pose_matrices_round_trip():
    R = Rotation.random(4, random_state=1).as_matrix()
    M = to_pose_matrix(np.array([1.0, 2.0, 0.5, 1.0]), R, np.arange(12.0).reshape(4, 3))
    s, R2, t = from_pose_matrix(M)
    np.testing.assert_allclose(R2, R, atol=1e-12)
    np.testing.assert_allclose(invert_pose(M) @ M, np.broadcast_to(np.eye(4), (4, 4, 4)), atol=1e-12)
    P = np.random.default_rng(2).normal(size=(4, 10, 3))
    np.testing.assert_allclose(apply_pose(invert_pose(M), apply_pose(M, P)), P, atol=1e-12)


def test_float32_layer_application_is_close_and_identity_exact(big):
    V, F, mask, H = big["V"], big["F"], big["mask"], big["H"][:3]
    rec32 = Reconstructor(V, F, mask, precision="float32")
    layer = rec32.correction_layer(np.broadcast_to(V, H.shape), H)
    X = rec32.reconstruct(np.broadcast_to(V, H.shape), layer)
    assert np.sqrt(np.mean(np.sum((X - H) ** 2, axis=-1))) < 1e-6
    np.testing.assert_array_equal(rec32.reconstruct(V, rec32.identity_layer()), V)
    with pytest.raises(InputError, match="precision"):
        Reconstructor(V, F, mask, precision="float16")


def test_batched_result_is_bitwise_independent_of_threads_and_batch_split(big, monkeypatch):
    """Each frame's reconstruction depends on that frame only: thread count, chunking, batch size."""
    V, H, poses, rec = big["V"], big["H"], big["poses"], big["rec"]
    C_world = apply_pose(poses, np.broadcast_to(V, H.shape))
    layer = rec.correction_layer(np.broadcast_to(V, H.shape), H)
    for lay in (layer, layer.astype(np.float32)):            # the RBF network predicts float32
        outs = []
        for n in ("1", "2", "3", "4"):
            monkeypatch.setenv("LIPLAB_NUM_THREADS", n)
            outs.append(rec.reconstruct(C_world, lay, pose=poses))
        split = np.concatenate([rec.reconstruct(C_world[:1], lay[:1], pose=poses[:1]),
                                rec.reconstruct(C_world[1:4], lay[1:4], pose=poses[1:4]),
                                rec.reconstruct(C_world[4:], lay[4:], pose=poses[4:])])
        single = np.stack([rec.reconstruct(C_world[b], lay[b], pose=poses[b]) for b in range(len(H))])
        for X in outs[1:] + [split, single]:
            np.testing.assert_array_equal(X, outs[0])
    # canonical frames, one layer broadcast over the batch
    monkeypatch.setenv("LIPLAB_NUM_THREADS", "2")
    X = rec.reconstruct(H, layer[0])
    monkeypatch.setenv("LIPLAB_NUM_THREADS", "1")
    np.testing.assert_array_equal(X, np.stack([rec.reconstruct(h, layer[0]) for h in H]))


def test_factor_solve_matches_sparse_solve_for_any_grouping(big):
    from scipy.sparse.linalg import spsolve

    from liplab.geometry.laplacian import cotangent_laplacian

    rec = big["rec"]
    L = cotangent_laplacian(rec.V_rest, rec.F, rec.n_vertices)
    Lff = L[rec.free_ids][:, rec.free_ids].tocsc()
    b = np.random.default_rng(4).normal(size=(rec.free_ids.size, 11))
    x = rec._factor.solve(b)
    np.testing.assert_allclose(x, spsolve(Lff, b), rtol=0, atol=1e-10 * np.abs(x).max())
    for cols in ([0], [3, 4, 5], list(range(1, 10))):        # a column's solution ignores the others
        np.testing.assert_array_equal(rec._factor.solve(b[:, cols]), x[:, cols])
