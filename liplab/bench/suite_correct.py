"""`liplab bench correct`: full correction at paper scale (features → layer → reconstructed mesh).

Paper scale: T = 10,000 mask triangles (V ≈ 10,000), N = 330 RBF prototypes, M = 53 features
(33 PCA coefficients + 20 contour distances measured in 640×480 likelihood maps), 100-frame
batches. The reference is a straightforward per-frame implementation: the same features frame by
frame, the RBF output by an explicit per-frame Gaussian design and product, per-triangle scipy
decoding, and an ``spsolve`` of the unfactorized Poisson system (timed on a few frames).

Besides the figures the suite reports where the time goes (features / RBF / decode / solve, each
on one thread) and the limits that bound them on this machine: the RBF product's FLOP rate
(measured: single-threaded sgemm, the same product) and the memory bandwidth that bounds the RBF
of a single frame (its 119 MB weight matrix is read once per call).
"""

from __future__ import annotations

import os
import time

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


def correct_stream(batches, features, predict, reconstruct):
    """Correct a sequence of frame batches, overlapping the RBF product of one batch with the
    features of the next and the reconstruction of the previous one (two threads).

    ``features(C) -> X``, ``predict(X) -> layer``, ``reconstruct(C, layer) -> mesh`` are called on
    exactly the batches the sequential loop ``[reconstruct(C, predict(features(C))) for C in
    batches]`` uses, so the results are bitwise identical to it; only the order in time changes.
    The RBF product (one BLAS call that releases the GIL) runs on a worker thread while the main
    thread runs the features and the reconstruction (whose kernels also release the GIL).
    """
    from concurrent.futures import ThreadPoolExecutor

    batches = list(batches)
    out = [None] * len(batches)
    if not batches:
        return out
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="liplab-rbf") as pool:
        fut = pool.submit(predict, features(batches[0]))
        for k, C in enumerate(batches):
            X_next = features(batches[k + 1]) if k + 1 < len(batches) else None
            layer = fut.result()
            if X_next is not None:
                fut = pool.submit(predict, X_next)
            out[k] = reconstruct(C, layer)
    return out


def _bandwidth(W: np.ndarray, threads: int) -> float:
    """Read bandwidth (bytes/s) of a one-row product with ``W`` (the single-frame RBF's access
    pattern: each weight read once), split over ``threads`` column blocks (the BLAS call releases the
    GIL). A probe only: its bits are not used."""
    x = np.ones((1, W.shape[0]), W.dtype)
    blocks = [np.ascontiguousarray(b) for b in np.array_split(W, threads, axis=1)]
    if threads == 1:
        t = best_time(lambda: x @ blocks[0], repeat=7)
    else:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(threads) as ex:
            t = best_time(lambda: list(ex.map(lambda b: x @ b, blocks)), repeat=7)
    return W.nbytes / t


def _cpu_time(fn, *, repeat: int = 5, number: int = 1) -> float:
    """Best CPU time (this process, all threads) in seconds of ``number`` calls of ``fn``. For the
    single-threaded stages it is the time the stage needs when it has a core: unlike wall time it
    does not grow when other jobs share the machine."""
    best = float("inf")
    for _ in range(repeat):
        c0 = time.process_time()
        for _ in range(number):
            fn()
        best = min(best, (time.process_time() - c0) / number)
    return best


def run(quick: bool = False) -> Section:
    from liplab.features import contour_distances
    from liplab.geometry import Reconstructor, _fused
    from liplab.geometry.masks import dilate_vertices, vertices_from_faces
    from liplab.geometry.transfer import _NO_POSE, _n_threads
    from liplab.regress import RBFNetwork

    load_before = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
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

    def predict(X):
        return reg.predict(X).reshape(len(X), T, 9)

    def correct(C):
        return rec.reconstruct(C, predict(features(C)))

    # a stream of K distinct 100-frame batches (the main job corrects takes batch by batch)
    K = 3 if quick else 6
    batches = [H + 1e-3 * k for k in range(K)]
    seq = [correct(C) for C in batches]
    stream_out = correct_stream(batches, features, predict, rec.reconstruct)
    stream_equal = all(np.array_equal(a, b) for a, b in zip(seq, stream_out))

    # Interleaved repeats (best of R each): the machine is shared, the best run is the least disturbed.
    R = 2 if quick else 8
    t_batch = t_stream = t_single = float("inf")
    for _ in range(R):
        t_batch = min(t_batch, best_time(lambda: correct(H), repeat=1))
        t_stream = min(t_stream, best_time(lambda: correct_stream(batches, features, predict, rec.reconstruct),
                                           repeat=1) / K)
        t_single = min(t_single, best_time(lambda: correct(H[:1]), repeat=3))

    # Split, every stage on one thread (CPU time per frame).
    X = features(H)
    Y = predict(X)
    C3 = np.ascontiguousarray(H)
    nf = rec.free_ids.size
    rhs = np.empty((nf, 3 * n))
    acc = np.empty((nf, 3))
    dec_args = (C3, 1, Y, 1, _NO_POSE, 0, False, rec.Fm, rec._Fm_free, rec._coef, False, 0, n, rhs, acc)
    _fused.rhs_frames(*dec_args)
    sol = np.empty_like(rhs)
    Xout = np.empty((n, len(V), 3))
    reps = 2 if quick else 5
    t_feat = _cpu_time(lambda: features(H), repeat=reps)
    t_rbf = _cpu_time(lambda: predict(X), repeat=reps)
    t_dec = _cpu_time(lambda: _fused.rhs_frames(*dec_args), repeat=reps)
    t_solve = _cpu_time(lambda: _fused.lu_solve(*rec._factor.arrays, rhs, sol), repeat=reps)
    t_add = _cpu_time(lambda: _fused.add_displacements(C3, 1, sol, _NO_POSE, 0, False, rec.free_ids, 0, n, Xout),
                      repeat=reps)
    t_rec = best_time(lambda: rec.reconstruct(H, Y), repeat=reps)
    # the contour search alone: compiled kernel vs its numpy formulation (the features' former cost)
    from liplab.features import inter_ocular, search_contours, search_contours_reference

    on, out = samples.points(H)
    p0, q0 = cam.project(on), cam.project(out)
    d0 = (q0 - p0) / np.maximum(np.linalg.norm(q0 - p0, axis=-1, keepdims=True), 1e-9)
    reach0 = 0.25 * inter_ocular(cam.project(landmarks))
    t_search = _cpu_time(lambda: search_contours(p0, d0, maps, maps, reach0), repeat=reps)
    t_search_ref = _cpu_time(lambda: search_contours_reference(p0, d0, maps, maps, reach0), repeat=2)
    search_equal = all(a.tobytes() == b.tobytes() for a, b in zip(search_contours(p0, d0, maps, maps, reach0),
                                                                   search_contours_reference(p0, d0, maps, maps,
                                                                                             reach0)))
    t_rbf1 = best_time(lambda: predict(X[:1]), repeat=reps)
    t_feat1 = best_time(lambda: features(H[:1]), repeat=reps)
    t_rec1 = best_time(lambda: rec.reconstruct(H[0], Y[0]), repeat=reps, number=3)
    cpu_frame = (t_feat + t_rbf + t_dec + t_solve + t_add) / n

    # Limits: the RBF product is 2 N D flops per frame, at the rate this machine's single-threaded
    # sgemm reaches on it; a single frame reads the whole N x D weight matrix once.
    rbf_flops = 2.0 * N * D
    gemm_rate = rbf_flops * n / t_rbf
    w_bytes = reg.weights_.nbytes
    bw1, bw2 = _bandwidth(reg.weights_, 1), _bandwidth(reg.weights_, 2)
    ncores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    limit_flop = ncores * gemm_rate / rbf_flops        # frames/s if every core ran the RBF at sgemm speed
    limit_cpu = ncores / cpu_frame                     # frames/s if the measured stages split perfectly
    dec_flops = 200.0 * T                              # ~200 flops per triangle (decode, 2 edges, scatter)
    solve_flops = 3 * 2.0 * (rec._factor.nnz - nf)     # 3 columns x 2 flops per factor entry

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
    # agreement with the reference: one frame, and the batched result on a few frames
    diff = float(np.abs(reference(H[0]) - correct(H[:1])[0]).max())
    Xb = seq[0]
    diff_b = max(float(np.abs(reference_reconstruct(V, F, mask, pinned, H[i], Y[i]) - Xb[i]).max())
                 for i in (0, n // 2, n - 1))
    load_after = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")

    fps, fps_stream = n / t_batch, n / t_stream
    ms = lambda t: t * 1e3 / n   # noqa: E731  (batch time -> ms per frame)
    sec = Section(NAME, f"Correction at paper scale (T = {T:,} mask triangles, N = {N} prototypes, M = {M}, "
                        f"{n}-frame batches)")
    sec.rows += [
        Row(f"full correction, stream of {n}-frame batches (RBF of one batch overlapped with features + "
            "reconstruction of its neighbours)", fps_stream, "frames/s", reference=1.0 / ref,
            target="≥ 1,000 frames/s", passed=None if quick else fps_stream >= 1000),
        Row(f"full correction, one {n}-frame batch (features → RBF → reconstruction)", fps, "frames/s",
            reference=1.0 / ref, target="≥ 1,000 frames/s", passed=None if quick else fps >= 1000),
        Row("full correction, one frame", t_single * 1e3, "ms/frame", reference=ref * 1e3, target="≤ 3 ms",
            passed=None if quick else t_single * 1e3 <= 3),
        Row("  split (CPU time, one thread each): features (33 PCA + 20 contour distances)", ms(t_feat),
            "ms/frame"),
        Row("    of which the contour search (compiled) vs its numpy formulation", ms(t_search), "ms/frame",
            reference=ms(t_search_ref)),
        Row(f"  split: RBF layer ({N} × {D:,} sgemm, 1 BLAS thread)", ms(t_rbf), "ms/frame"),
        Row("  split: decode + edge mapping + D product (fused kernel)", ms(t_dec), "ms/frame"),
        Row(f"  split: triangular solves ({nf:,} unknowns × 3 columns)", ms(t_solve), "ms/frame"),
        Row("  split: displacements added to the frame", ms(t_add), "ms/frame"),
        Row(f"  reconstruction as called, wall ({_n_threads()} threads over frame chunks)", ms(t_rec), "ms/frame"),
        Row("  one frame, wall: features", t_feat1 * 1e3, "ms"),
        Row("  one frame, wall: RBF (reads the whole weight matrix)", t_rbf1 * 1e3, "ms"),
        Row("  one frame, wall: reconstruction", t_rec1 * 1e3, "ms"),
    ]
    sec.notes += [
        f"Limits on this machine ({ncores} cores): the RBF product is {rbf_flops / 1e6:.1f} MFLOP per frame and "
        f"runs at {gemm_rate / 1e9:.0f} GFLOP/s on one core (measured, single-threaded sgemm: the practical "
        f"FLOP peak of a core) → FLOP limit {limit_flop:,.0f} frames/s for the RBF alone on {ncores} cores. "
        f"The other stages are not FLOP-bound (decode ≈ {dec_flops / 1e6:.1f} MFLOP/frame, solve "
        f"{solve_flops / 1e6:.1f} MFLOP/frame, scalar code; features: image lookups along the search lines): "
        f"with all stages at their one-thread speed the whole correction costs {cpu_frame * 1e3:.2f} ms CPU "
        f"per frame → {limit_cpu:,.0f} frames/s if split perfectly over {ncores} cores.",
        f"Single frame: the RBF reads its {w_bytes / 1e6:.0f} MB weight matrix once per call (bandwidth-bound): "
        f"{bw1 / 1e9:.1f} GB/s measured on one thread, {bw2 / 1e9:.1f} GB/s with the product split over two → "
        f"the RBF alone needs ≥ {w_bytes / bw1 * 1e3:.1f} ms per single frame on one core, "
        f"≥ {w_bytes / bw2 * 1e3:.1f} ms on two (the 3 ms target leaves < 2 ms for it).",
        "Features: 33 PCA coefficients + 20 contour distances searched in 640×480 likelihood maps (the search: "
        "one compiled pass per line, `liplab._contour_search`; bitwise identical to the numpy formulation "
        f"`search_contours_reference` here: {'yes' if search_equal else '**no**'}); layer: RBF "
        f"network prediction of {D:,} outputs; reconstruction: compiled per-frame kernels (decode, edge "
        "mapping and product with D fused; SuperLU's symmetric factor, 8-lane triangular solves) on frame "
        "chunks over the cores, pose-free canonical frames (the pose is a rigid product outside the timed loop).",
        f"Stream: {K} distinct batches, `correct_stream` (this suite) overlaps the RBF product of batch k "
        "(one BLAS call, GIL released) with the features of batch k+1 and the reconstruction of batch k-1; "
        f"its meshes are bitwise identical to the sequential loop: {'yes' if stream_equal else '**no**'}. "
        "The product's `correct_take` (liplab.correction) runs the stages one after the other.",
        f"Reference: per-frame features, explicit Gaussian design, per-triangle scipy decode and `spsolve` of the "
        f"unfactorized system, mean of {k} frames; max deviation from liplab {diff:.2e} cm (one frame), "
        f"{diff_b:.2e} cm (reconstruction of the batched layers, 3 frames of the batch, against `spsolve`).",
        f"Best of {R} interleaved runs (batch, stream, single frame); 1-minute load average {load_before:.2f} "
        f"before, {load_after:.2f} after (anything above ~0.5 means other processes shared the {ncores} cores "
        "and every figure above is pessimistic).",
        "Training with the λ/σ sweep at this scale: see the `regress` section (3,300 frames, 5 σ × 8 λ).",
        "The paper needed 5 s per frame for this step.",
    ]
    return sec
