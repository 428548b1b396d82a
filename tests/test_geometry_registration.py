"""Dense correspondence (§4.1) against a known answer, resampling, and bad landmarks."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from liplab.errors import InputError
from liplab.geometry import Embedding, apply_transform, closest_points, mean_edge_length, register, resample
from liplab.geometry.primitives import height_field_mesh

SIZE = (12.0, 14.0)


def make_pair(seed: int, amp: float = 0.3, n_landmarks: int = 68):
    """Two tessellations of one face-like surface; the source under a known similarity plus a
    smooth deformation. Returns source, target, landmark ids, and the true target point of
    every source vertex (same surface parameter on the target mesh)."""
    Vt, Ft, uvt = height_field_mesh(80, 92, SIZE, diagonal="alternate", jitter=0.3, seed=seed + 1)
    Vs0, Fs, uvs = height_field_mesh(40, 46, SIZE, diagonal="right", jitter=0.3, seed=seed + 2)
    # truth: locate each source (u, v) in the target's flat parameter triangulation
    emb, _, _ = closest_points(np.c_[uvt, np.zeros(len(uvt))], Ft, np.c_[uvs, np.zeros(len(uvs))])
    truth = resample(Vt, Ft, emb)
    rng = np.random.default_rng(seed)
    x = (Vs0 - Vs0.mean(axis=0)) / 7.0
    k = rng.normal(size=(3, 3))
    ph = rng.uniform(0, 2 * np.pi, 3)
    disp = np.stack([np.sin(x @ k[i] + ph[i]) for i in range(3)], axis=1) * amp
    R = Rotation.from_euler("xyz", [20, -30, 10], degrees=True).as_matrix()
    Vs = apply_transform(Vs0 + disp, 1.7, R, np.array([5.0, -3.0, 20.0]))
    interior = np.flatnonzero((uvs[:, 0] > 0.5) & (uvs[:, 0] < SIZE[0] - 0.5)
                              & (uvs[:, 1] > 0.5) & (uvs[:, 1] < SIZE[1] - 0.5))
    sel = [interior[0]]
    d = np.full(len(interior), np.inf)
    for _ in range(n_landmarks - 1):  # farthest-point spread, like 68 facial landmarks
        d = np.minimum(d, np.linalg.norm(uvs[interior] - uvs[sel[-1]], axis=1))
        sel.append(interior[np.argmax(d)])
    return Vs, Fs, Vt, Ft, np.array(sel), truth


@pytest.mark.parametrize("seed", [0, 1])
def test_embedding_error_below_2_percent_of_target_edge(seed):
    Vs, Fs, Vt, Ft, lm, truth = make_pair(seed)
    reg = register(Vs, Fs, Vt, Ft, lm, truth[lm])
    err = np.linalg.norm(reg.embedding.points(Vt, Ft) - truth, axis=1)
    rel = err.mean() / mean_edge_length(Vt, Ft)
    assert rel < 0.02, f"mean embedding error {rel:.2%} of the target mean edge length"
    s, R, t = reg.similarity
    np.testing.assert_allclose(s, 1.0 / 1.7, rtol=0.05)
    assert reg.landmark_error.max() < 0.05 * mean_edge_length(Vt, Ft)
    assert reg.source_to_target_tri.shape == (len(Fs),) and reg.target_to_source_tri.shape == (len(Ft),)
    # triangle correspondence: the target triangle under each source centroid is near it
    cs = resample(Vt, Ft, reg.embedding)[Fs].mean(axis=1)
    ct = Vt[Ft[reg.source_to_target_tri]].mean(axis=1)
    assert np.median(np.linalg.norm(cs - ct, axis=1)) < 2 * mean_edge_length(Vt, Ft)


def test_landmarks_given_as_points_work_too():
    Vs, Fs, Vt, Ft, lm, truth = make_pair(2)
    reg = register(Vs, Fs, Vt, Ft, Vs[lm], truth[lm])
    err = np.linalg.norm(reg.embedding.points(Vt, Ft) - truth, axis=1)
    assert err.mean() / mean_edge_length(Vt, Ft) < 0.02


def test_resample_is_vectorized_over_frames():
    rng = np.random.default_rng(0)
    Vt, Ft, _ = height_field_mesh(10, 10, (3.0, 3.0))
    tri = rng.integers(0, len(Ft), 50)
    bary = rng.dirichlet(np.ones(3), 50)
    emb = Embedding(tri, bary)
    H = Vt + rng.normal(size=(7, 4) + Vt.shape)           # (7, 4) frames
    out = resample(H, Ft, emb)
    assert out.shape == (7, 4, 50, 3)
    i = 13
    ref = sum(bary[i, k] * H[2, 1, Ft[tri[i], k]] for k in range(3))
    np.testing.assert_allclose(out[2, 1, i], ref, atol=1e-12)
    e2 = Embedding.from_arrays(emb.to_arrays())
    np.testing.assert_array_equal(e2.tri, emb.tri)
    with pytest.raises(InputError):
        resample(H, Ft[:3], emb)


def test_closest_points_on_flat_mesh_are_exact():
    V, F, _ = height_field_mesh(6, 6, (5.0, 5.0), height=lambda u, v: 0.0 * u)
    P = np.array([[1.3, 2.7, 0.5], [-1.0, 2.0, 0.0], [2.0, 2.0, -3.0]])
    emb, pts, dist = closest_points(V, F, P)
    np.testing.assert_allclose(pts, [[1.3, 2.7, 0.0], [0.0, 2.0, 0.0], [2.0, 2.0, 0.0]], atol=1e-12)
    np.testing.assert_allclose(dist, [0.5, 1.0, 3.0], atol=1e-12)
    np.testing.assert_allclose(emb.bary.sum(axis=1), 1.0)


def test_bad_landmarks_are_clear_errors():
    Vs, Fs, Vt, Ft, lm, truth = make_pair(0)
    with pytest.raises(InputError, match="at least 3 landmarks"):
        register(Vs, Fs, Vt, Ft, lm[:2], truth[lm[:2]])
    with pytest.raises(InputError, match="68 source landmarks but 67"):
        register(Vs, Fs, Vt, Ft, lm, truth[lm[:-1]])
    far = truth[lm].copy()
    far[5] += [0.0, 0.0, 10.0]
    with pytest.raises(InputError, match="target landmark 5 lies"):
        register(Vs, Fs, Vt, Ft, lm, far)
    bad_ids = lm.copy()
    bad_ids[3] = len(Vs) + 4
    with pytest.raises(InputError, match="source landmark 3"):
        register(Vs, Fs, Vt, Ft, bad_ids, truth[lm])
    nan = truth[lm].copy()
    nan[0, 0] = np.nan                      # a target landmark given as NaN is left out ...
    assert len(register(Vs, Fs, Vt, Ft, lm, nan).landmark_error) == len(lm) - 1
    nan[2:] = np.nan                        # ... but at least 3 must remain
    with pytest.raises(InputError, match="at least 3 landmarks"):
        register(Vs, Fs, Vt, Ft, lm, nan)
    line = lm[:5]
    with pytest.raises(InputError):
        register(Vs, Fs, Vt, Ft, line, np.outer(np.arange(5.0), [1, 0, 0]) + truth[lm[0]])
    Vbad = Vt.copy()
    Vbad[10] = np.nan
    with pytest.raises(InputError, match="registration target"):
        register(Vs, Fs, Vbad, Ft, lm, truth[lm])
