"""liplab.geometry.rigid.kabsch: batched rigid fits against an independent oracle, and the exact bits its
callers were computed with."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from liplab.errors import InputError
from liplab.geometry.rigid import kabsch, rigid_transform, to_pose_matrix


def _pairs(seed, F=6, k=40, noise=0.01):
    rng = np.random.default_rng(seed)
    R = Rotation.random(F, random_state=seed).as_matrix()
    t = rng.normal(0, 5, (F, 3))
    src = rng.normal(0, 2, (F, k, 3))
    dst = np.einsum("fij,fkj->fki", R, src) + t[:, None] + rng.normal(0, noise, (F, k, 3))
    return src, dst, R, t


@pytest.mark.parametrize("seed", range(5))
def test_kabsch_recovers_rigid_motions_and_agrees_with_scipy(seed):
    src, dst, R_true, t_true = _pairs(seed, noise=0.0)
    R, t = kabsch(src, dst)
    np.testing.assert_allclose(R, R_true, atol=1e-12)
    np.testing.assert_allclose(t, t_true, atol=1e-11)
    src, dst, _, _ = _pairs(seed)
    R, t = kabsch(src, dst)
    assert np.allclose(np.linalg.det(R), 1.0) and np.allclose(R @ np.swapaxes(R, 1, 2), np.eye(3), atol=1e-12)
    for f in range(len(src)):  # the least-squares rotation of the centred sets (Wahba's problem)
        a, b = dst[f] - dst[f].mean(0), src[f] - src[f].mean(0)
        rot, _ = Rotation.align_vectors(a, b)
        np.testing.assert_allclose(R[f], rot.as_matrix(), atol=1e-10)
        R1, t1 = kabsch(src[f], dst[f])  # one pair, unbatched
        assert R1.shape == (3, 3) and np.array_equal(R1, R[f]) and np.array_equal(t1, t[f])
        np.testing.assert_allclose(R[f], rigid_transform(src[f], dst[f])[0], atol=1e-10)


def test_mirrored_points_still_give_a_rotation():
    src, _, _, _ = _pairs(7)
    R, _ = kabsch(src, src * [-1.0, 1.0, 1.0])
    np.testing.assert_allclose(np.linalg.det(R), 1.0)


def _former_copy(src, dst):
    """The correction's former private Kabsch (now geometry.poses.rigid_pose), verbatim: the arithmetic the
    training targets, the evaluation tables and the committed datasets were computed with."""
    cs, cd = src.mean(1, keepdims=True), dst.mean(1, keepdims=True)
    H = np.einsum("fni,fnj->fij", src - cs, dst - cd)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.einsum("fij,fjk->fik", U, Vt)))
    D = np.tile(np.eye(3), (len(src), 1, 1))
    D[:, 2, 2] = d
    R = np.swapaxes(Vt, 1, 2) @ D @ np.swapaxes(U, 1, 2)
    M = np.tile(np.eye(4), (len(src), 1, 1))
    M[:, :3, :3] = R
    M[:, :3, 3] = cd[:, 0] - np.einsum("fij,fj->fi", R, cs[:, 0])
    return M


def test_same_bits_as_the_former_copies():
    """Merging the copies changed no result: kabsch (and its 4x4 form rigid_pose) returns exactly what the
    correction's and the metrics' copies returned."""
    from liplab.geometry.poses import rigid_pose

    for seed in range(5):
        src, dst, _, _ = _pairs(11 + seed, F=20, k=300)
        ref = np.broadcast_to(dst[0], src.shape)  # the correction's call: one reference for every frame
        for b in (dst, ref):
            want = _former_copy(src, b)
            assert np.array_equal(to_pose_matrix(1.0, *kabsch(src, b)), want)
            assert np.array_equal(rigid_pose(src, b), want)


def test_bad_input():
    with pytest.raises(InputError, match="both be"):
        kabsch(np.zeros((2, 5, 3)), np.zeros((2, 6, 3)))
    with pytest.raises(InputError, match="at least 3"):
        kabsch(np.zeros((2, 2, 3)), np.zeros((2, 2, 3)))
    bad = np.ones((1, 4, 3))
    bad[0, 1, 2] = np.nan
    with pytest.raises(InputError, match="NaN"):
        kabsch(bad, np.ones((1, 4, 3)))
