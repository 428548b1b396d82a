"""`liplab bench correct`: full correction at paper scale (features → layer → reconstructed mesh).

Paper scale: T = 10,000 mask triangles (V ≈ 10,000), N = 330 RBF prototypes, M = 53 features
(33 PCA coefficients + 20 contour distances measured in 640×480 likelihood maps). The reference
is a straightforward per-frame implementation: the same features frame by frame, the RBF output
by an explicit per-frame Gaussian design and product, per-triangle scipy decoding, and an
``spsolve`` of the unfactorized Poisson system (timed on a few frames).
"""

from __future__ import annotations

import numpy as np

from liplab.bench import Row, Section, best_time

NAME = "correct"
HELP = "full correction: features, RBF layer, reconstruction (paper scale)"


def _problem(quick: bool):
    from liplab.bench.suite_geometry import bench_problem
    from liplab.camera import PinholeCamera
    from liplab.features import ContourSamples, ShapePCA
    import scipy.sparse as sp

    n = 40 if quick else 100
    prob = bench_problem(nx=50 if quick else 100, ny=50 if quick else 100, n_mask=2_000 if quick else 10_000, frames=n)
    V, F, mask = prob["V"], prob["F"], prob["mask"]
    rng = np.random.default_rng(1)
    nV = len(V)
    mv = np.zeros(nV, bool)
    mv[F[mask].ravel()] = True
    # a PCA basis of 33 smooth "blendshapes" on the mask vertices, and 10 contour samples
    B = rng.normal(size=(75, nV, 3)) * mv[None, :, None] * 0.1
    pca = ShapePCA.fit(B, mv, keep=0.99)
    pca.components = pca.components[:33]
    pca.energy = pca.energy[:33]
    ids = np.flatnonzero(mv)[rng.choice(mv.sum(), 20, replace=False)]
    on = sp.csr_matrix((np.ones(10), (np.arange(10), ids[:10])), shape=(10, nV))
    out = sp.csr_matrix((np.ones(10), (np.arange(10), ids[10:])), shape=(10, nV))
    samples = ContourSamples(on=on, out=out, normal=np.array([0.0, 0.0, 1.0]))
    cam = PinholeCamera.look_at([6.0, 4.5, 40.0], [6.0, 4.5, 0.0], fx=1400, width=640, height=480)
    maps = rng.random((n, 480, 640)).astype(np.float32)
    return prob, pca, samples, cam, maps


def run(quick: bool = False) -> Section:
    from liplab.features import contour_distances
    from liplab.geometry import Reconstructor, deformation_gradients
    from liplab.geometry.masks import dilate_vertices, vertices_from_faces
    from liplab.regress import RBFNetwork

    prob, pca, samples, cam, maps = _problem(quick)
    V, F, mask, H = prob["V"], prob["F"], prob["mask"], prob["H"]
    n = len(H)
    T = int(mask.sum())
    rng = np.random.default_rng(2)
    N, M, D = (100 if quick else 330), 53, 9 * T
    Xtr = rng.normal(size=(N * 10, M))
    Ytr = (np.tile(np.array([0, 0, 0, 1, 0, 0, 1, 0, 1], np.float32), T)[None]
           + 0.01 * rng.normal(size=(N * 10, D)).astype(np.float32))
    reg = RBFNetwork(sigma=1.0, lam=0.1, prototype_stride=10).fit(Xtr, Ytr)
    rec = Reconstructor(V, F, mask)
    lm = np.tile([6.0, 6.0, 0.0], (68, 1))
    lm[36:42] = [3.0, 8.0, 0.0]          # eyes 6 cm apart (the inter-ocular distance normalizes distances)
    lm[42:48] = [9.0, 8.0, 0.0]
    landmarks = np.tile(lm, (n, 1, 1))

    def features(C):
        Xp = pca.transform(C, V)
        Xd, _, _ = contour_distances(C, cam, maps[:len(C)], maps[:len(C)], samples, landmarks[:len(C)])
        return np.concatenate([Xp, Xd], axis=1)

    def correct(C):
        X = features(C)
        layer = reg.predict(X).reshape(len(C), T, 9)
        return rec.reconstruct(C, layer)

    batched = best_time(lambda: correct(H), repeat=2)
    single = best_time(lambda: correct(H[:1]), repeat=5)

    # straightforward reference: frame by frame, explicit design, per-triangle decode, spsolve
    from liplab.bench.suite_geometry import reference_reconstruct

    pinned = ~dilate_vertices(F, vertices_from_faces(F, mask, len(V)), prob["pin_rings"])
    Xs_mean, Xs_scale = reg.mean_, reg.scale_

    def reference(Cf):
        x = features(Cf[None])[0]
        z = (x - Xs_mean) / Xs_scale
        phi = np.exp(-((reg.prototypes_ - z) ** 2).sum(1) / (M * reg.sigma ** 2))
        y = (phi @ reg.weights_ + reg.bias_).reshape(T, 9)
        return reference_reconstruct(V, F, mask, pinned, Cf, y)

    k = 2 if quick else 3
    ref = best_time(lambda: [reference(H[i]) for i in range(k)], repeat=1) / k
    # agreement with the reference on one frame
    diff = float(np.abs(reference(H[0]) - correct(H[:1])[0]).max())
    fps = n / batched
    return Section(NAME, f"Correction at paper scale (T = {T:,} mask triangles, N = {N} prototypes, M = {M}, "
                         f"{n} frames)", rows=[
        Row("full correction, batched", fps, "frames/s", reference=1.0 / ref, target="≥ 200 frames/s",
            passed=None if quick else fps >= 200),
        Row("full correction, one frame", single * 1e3, "ms/frame", reference=ref * 1e3, target="≤ 20 ms",
            passed=None if quick else single * 1e3 <= 20),
    ], notes=[
        "Features: 33 PCA coefficients + 20 contour distances searched in 640×480 likelihood maps; layer: RBF "
        f"network prediction of {D:,} outputs; reconstruction: prefactored Poisson solve with pose-free canonical "
        "frames (the pose is a rigid product outside the timed loop).",
        f"Reference: per-frame features, explicit Gaussian design, per-triangle scipy decode and `spsolve` of the "
        f"unfactorized system, mean of {k} frames; max deviation from liplab {diff:.2e} cm.",
        "Training with the λ/σ sweep at this scale: see the `regress` section (3,300 frames, 5 σ × 8 λ).",
        "The paper needed 5 s per frame for this step.",
    ])
