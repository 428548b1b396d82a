"""Deformation gradients, polar decomposition, rotation log/exp and the 9-scalar layer."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from liplab.errors import InputError
from liplab.geometry import (
    IDENTITY_LAYER, decode, deformation_gradients, encode, identity_layer, polar, rotation_exp, rotation_log,
    triangle_frames,
)
from liplab.geometry.gradients import apply_layer

finite = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)


def _unit(v):
    v = np.asarray(v, dtype=float)
    n = np.linalg.norm(v)
    return v / n if n > 1e-6 else np.array([1.0, 0.0, 0.0])


def test_triangle_frames_fourth_vertex():
    V = np.array([[0.0, 0, 0], [2, 0, 0], [0, 3, 0]])
    Fr = triangle_frames(V, np.array([[0, 1, 2]]))[0]
    np.testing.assert_allclose(Fr[:, 0], [2, 0, 0])
    np.testing.assert_allclose(Fr[:, 1], [0, 3, 0])
    # n = e1 x e2 = (0, 0, 6); third column n / sqrt(|n|)
    np.testing.assert_allclose(Fr[:, 2], [0, 0, 6 / np.sqrt(6)])


def test_deformation_gradient_of_affine_map_is_the_map():
    rng = np.random.default_rng(0)
    V = rng.normal(size=(30, 3))
    F = np.array([[i, i + 1, i + 2] for i in range(0, 27, 3)])
    A = Rotation.random(random_state=1).as_matrix() @ np.diag([1.2, 0.9, 1.0])
    # the fourth vertex of an affine image is only the affine image of the fourth vertex for
    # conformal maps: use a similarity so G must equal it exactly
    S = 1.7 * Rotation.random(random_state=2).as_matrix()
    G = deformation_gradients(V, V @ S.T + 3.0, F)
    np.testing.assert_allclose(G, np.broadcast_to(S, G.shape), atol=1e-12)
    # tangential action of a general affine map is reproduced on the triangle edges
    G = deformation_gradients(V, V @ A.T, F)
    e1 = V[F[:, 1]] - V[F[:, 0]]
    np.testing.assert_allclose(np.einsum("tij,tj->ti", G, e1), e1 @ A.T, atol=1e-12)


def test_deformation_gradients_batched_and_degenerate_flagged():
    rng = np.random.default_rng(1)
    V = rng.normal(size=(6, 3))
    F = np.array([[0, 1, 2], [3, 4, 5]])
    V[5] = V[3] + 2.0 * (V[4] - V[3])  # triangle 1 collinear in the rest pose
    D = rng.normal(size=(4, 6, 3))
    G, deg = deformation_gradients(V, D, F, return_degenerate=True)
    assert G.shape == (4, 2, 3, 3) and deg.tolist() == [False, True]
    assert np.isfinite(G).all()
    for b in range(4):
        np.testing.assert_allclose(G[b], deformation_gradients(V, D[b], F), atol=1e-12)


@st.composite
def matrices(draw):
    """Random 3x3 gradients: rotation x stretch, including near-singular and reflected ones."""
    axis = _unit([draw(finite), draw(finite), draw(finite)])
    kind = draw(st.sampled_from(["any", "near_pi", "small"]))
    if kind == "near_pi":
        angle = np.pi - draw(st.floats(0.0, 1e-6))
    elif kind == "small":
        angle = draw(st.floats(0.0, 1e-7))
    else:
        angle = draw(st.floats(0.0, np.pi))
    R = Rotation.from_rotvec(axis * angle).as_matrix()
    U = Rotation.random(random_state=draw(st.integers(0, 2**31 - 1))).as_matrix()
    sig = np.array([draw(st.floats(0.05, 3.0)), draw(st.floats(0.05, 3.0)), draw(st.floats(1e-7, 3.0))])
    return R @ U @ np.diag(sig) @ U.T


@settings(max_examples=150, deadline=None)
@given(matrices())
def test_polar_matches_scipy(G):
    Q, S, fb = polar(G[None], return_fallback=True)
    u, p = scipy.linalg.polar(G)
    np.testing.assert_allclose(Q[0], u, atol=1e-8 * max(1.0, np.linalg.cond(G) * 1e-7))
    np.testing.assert_allclose(S[0], p, atol=1e-9 * np.abs(p).max() + 1e-12)
    np.testing.assert_allclose(np.linalg.det(Q[0]), 1.0, atol=1e-12)
    np.testing.assert_allclose(Q[0] @ S[0], G, atol=1e-12 * max(1.0, np.abs(G).max()))


@settings(max_examples=150, deadline=None)
@given(matrices())
def test_encode_decode_round_trip(G):
    y = encode(G)
    assert y.shape == (9,)
    np.testing.assert_allclose(decode(y), G, atol=2e-12 * max(1.0, np.abs(G).max()))


@settings(max_examples=200, deadline=None)
@given(st.tuples(finite, finite, finite), st.sampled_from(["any", "near_pi", "zero", "tiny"]),
       st.floats(0.0, 1.0))
def test_rotation_log_matches_scipy(axis, kind, t):
    axis = _unit(axis)
    angle = {"any": t * np.pi, "near_pi": np.pi - t * 1e-6, "zero": 0.0, "tiny": t * 1e-9}[kind]
    R = Rotation.from_rotvec(axis * angle).as_matrix()
    r = rotation_log(R)
    ref = Rotation.from_matrix(R).as_rotvec()
    if np.pi - np.linalg.norm(ref) < 1e-5:
        # near pi, r and -r describe (almost) the same rotation: compare the rotation and the angle
        np.testing.assert_allclose(np.linalg.norm(r), np.linalg.norm(ref), atol=1e-9)
        np.testing.assert_allclose(rotation_exp(r), R, atol=1e-12)
        assert min(np.abs(r - ref).max(), np.abs(r + ref).max()) < 1e-6
    else:
        np.testing.assert_allclose(r, ref, atol=1e-12)
    np.testing.assert_allclose(rotation_exp(r), R, atol=1e-12)


def test_rotation_exp_matches_scipy_all_angles():
    rng = np.random.default_rng(3)
    ax = rng.normal(size=(4000, 3))
    ax /= np.linalg.norm(ax, axis=1, keepdims=True)
    ang = np.concatenate([rng.uniform(0, 1e-6, 1000), rng.uniform(0, np.pi, 1000),
                          np.pi - rng.uniform(0, 1e-6, 1000), rng.uniform(np.pi, 7.0, 1000)])
    r = ax * ang[:, None]
    np.testing.assert_allclose(rotation_exp(r), Rotation.from_rotvec(r).as_matrix(), atol=2e-15 * 8)
    np.testing.assert_array_equal(rotation_exp(np.zeros(3)), np.eye(3))
    # the tracker's Rodrigues arithmetic: the same map to within a few units in the last place
    rod = rotation_exp(r, method="rodrigues")
    np.testing.assert_allclose(rod, Rotation.from_rotvec(r).as_matrix(), atol=2e-15 * 8)
    assert np.abs(rod - rotation_exp(r)).max() <= 2e-15
    assert np.array_equal(rotation_exp(r[7], method="rodrigues"), rod[7]) and rod.shape == (4000, 3, 3)
    np.testing.assert_array_equal(rotation_exp(np.zeros(3), method="rodrigues"), np.eye(3))
    with pytest.raises(InputError, match="unknown method"):
        rotation_exp(r, method="cayley")


def test_reflections_give_proper_rotations_and_exact_products():
    rng = np.random.default_rng(4)
    G = Rotation.random(50, random_state=5).as_matrix() @ np.diag([1.0, 1.0, -0.5])  # det < 0
    Q, S, fb = polar(G, return_fallback=True)
    assert fb.all()
    np.testing.assert_allclose(np.linalg.det(Q), 1.0, atol=1e-12)
    np.testing.assert_allclose(S, np.swapaxes(S, 1, 2), atol=1e-14)
    np.testing.assert_allclose(Q @ S, G, atol=1e-12)
    np.testing.assert_allclose(decode(encode(G)), G, atol=1e-12)
    # singular (flattened triangle) also decomposes exactly
    Z = rng.normal(size=(3, 3))
    Z[:, 2] = Z[:, 0] + Z[:, 1]
    np.testing.assert_allclose(decode(encode(Z)), Z, atol=1e-12)


def test_batched_shapes_and_identity():
    G = np.broadcast_to(np.eye(3), (4, 5, 3, 3))
    y = encode(G)
    assert y.shape == (4, 5, 9)
    np.testing.assert_array_equal(y, identity_layer(4, 5))
    np.testing.assert_array_equal(IDENTITY_LAYER, [0, 0, 0, 1, 0, 0, 1, 0, 1])
    np.testing.assert_array_equal(decode(y), G)
    assert encode(np.zeros((0, 3, 3))).shape == (0, 9)


def test_layer_is_linear_interpolable_between_close_gradients():
    """Averaging two layers gives a gradient between them (the regressor relies on it)."""
    R1 = Rotation.from_rotvec([0, 0, 0.2]).as_matrix()
    R2 = Rotation.from_rotvec([0, 0, 0.6]).as_matrix()
    mid = decode(0.5 * (encode(R1) + encode(R2)))
    np.testing.assert_allclose(mid, Rotation.from_rotvec([0, 0, 0.4]).as_matrix(), atol=1e-12)


def test_apply_layer_equals_decode_times_vectors():
    rng = np.random.default_rng(6)
    G = rng.normal(size=(7, 3, 3)) + 2 * np.eye(3)
    y = encode(G)
    v = rng.normal(size=(7, 2, 3))
    np.testing.assert_allclose(apply_layer(y, v), np.einsum("tij,tkj->tki", decode(y), v), atol=1e-12)


def test_vectorized_polar_agrees_with_scipy_in_bulk():
    rng = np.random.default_rng(7)
    G = Rotation.random(3000, random_state=8).as_matrix() @ (np.eye(3) + 0.3 * rng.normal(size=(3000, 3, 3)))
    G = G[np.linalg.det(G) > 0]
    Q, S = polar(G)
    for i in range(0, len(G), 97):
        u, p = scipy.linalg.polar(G[i])
        np.testing.assert_allclose(Q[i], u, atol=1e-9)
        np.testing.assert_allclose(S[i], p, atol=1e-9)


@pytest.mark.parametrize("fn,arg", [
    (encode, np.full((2, 3, 3), np.nan)), (decode, np.array([np.inf] + [0.0] * 8)),
    (polar, np.full((3, 3), np.nan)), (rotation_log, np.full((3, 3), np.inf)),
    (rotation_exp, np.array([np.nan, 0, 0])), (encode, np.zeros((2, 2))), (decode, np.zeros(8)),
])
def test_bad_input_is_a_clear_error(fn, arg):
    with pytest.raises(InputError):
        fn(arg)
