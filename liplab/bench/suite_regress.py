"""`liplab bench regress`: RBF training with the λ/σ sweep, and prediction, at paper scale.

Paper scale: n = 3,300 training frames (N = 330 prototypes, every 10th frame),
M = 53 features, D = 9 × 10,000 = 90,000 outputs, plus 660 held-out frames
(clips not in the training set) for the sweep. Targets are float32.

liplab: :func:`liplab.regress.sweep_rbf` over 5 σ × 8 λ (one target Gram
matrix, one eigendecomposition per σ, closed form per λ), then the final
:class:`~liplab.regress.RBFNetwork` fit at the best grid point.
Reference: what one would write first — scikit-learn ``Ridge`` refitted on
the Gaussian design at every grid point and scored by predicting the
held-out frames. The reference is timed on a few grid points and
extrapolated to the full grid (stated in the notes).
"""

from __future__ import annotations

import os
import time

import numpy as np

from liplab.bench import Row, Section, best_time

NAME = "regress"
HELP = "RBF network: training with the λ/σ sweep, and prediction (paper scale)"

SIGMAS = (0.25, 0.5, 1.0, 2.0, 4.0)
LAMBDAS = tuple(10.0 ** np.arange(-3, 5))


def _synthetic(n_clips: int, clip_len: int, M: int, D: int, seed: int):
    """Smooth feature trajectories per clip and targets that depend nonlinearly on them (float32)."""
    rng = np.random.default_rng(seed)
    n = n_clips * clip_len
    steps = rng.standard_normal((n_clips, clip_len, M)) * 0.3
    X = np.cumsum(steps, axis=1).reshape(n, M) * rng.uniform(0.5, 2.0, M) + rng.standard_normal(M)
    groups = np.repeat(np.arange(n_clips), clip_len)
    A = rng.standard_normal((M, 48)) / np.sqrt(M)
    Z = np.tanh(X @ A).astype(np.float32)
    basis = rng.standard_normal((48, D), dtype=np.float32) * 0.05
    Y = Z @ basis
    Y += (rng.standard_normal((n, 8), dtype=np.float32) @ rng.standard_normal((8, D), dtype=np.float32)) * 0.002
    Y += 1.0  # a deformation-gradient-like offset: checks that centring keeps float32 accurate
    return X, Y, groups


def run(quick: bool) -> Section:
    from sklearn.linear_model import Ridge

    from liplab.regress import RBFNetwork, _gaussian_design, _standardization, best_params, sweep_rbf

    load_before = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    if quick:
        n_clips_tr, n_clips_va, clip_len, M, D = 10, 2, 100, 53, 9_000
    else:
        n_clips_tr, n_clips_va, clip_len, M, D = 33, 6, 100, 53, 90_000
    X, Y, groups = _synthetic(n_clips_tr + n_clips_va, clip_len, M, D, seed=6)
    n_tr = n_clips_tr * clip_len
    X_tr, Y_tr, X_va, Y_va = X[:n_tr], Y[:n_tr], X[n_tr:], Y[n_tr:]
    del Y
    n_grid = len(SIGMAS) * len(LAMBDAS)

    # ---- liplab: sweep + final fit
    t0 = time.perf_counter()
    df = sweep_rbf(X_tr, Y_tr, X_va, Y_va, SIGMAS, LAMBDAS, prototype_stride=10)
    t_sweep = time.perf_counter() - t0
    best = best_params(df)
    t1 = time.perf_counter()
    net = RBFNetwork(sigma=best["sigma"], lam=best["lam"], prototype_stride=10).fit(X_tr, Y_tr)
    t_fit = time.perf_counter() - t1
    t_train = t_sweep + t_fit
    N = net.prototypes_.shape[0]

    # ---- reference: sklearn Ridge refit + held-out prediction per grid point
    mean, scale = _standardization(X_tr, True)
    Xs_tr, Xs_va = (X_tr - mean) / scale, (X_va - mean) / scale
    P = Xs_tr[::10]
    ref_points = [(SIGMAS[2], LAMBDAS[3])] if quick else [(SIGMAS[2], LAMBDAS[3]), (SIGMAS[3], LAMBDAS[5])]
    ref_times, ref_errs = [], []
    for sigma, lam in ref_points:
        t0 = time.perf_counter()
        Ptr = _gaussian_design(Xs_tr, P, sigma).astype(np.float32)
        Pva = _gaussian_design(Xs_va, P, sigma).astype(np.float32)
        model = Ridge(alpha=lam, fit_intercept=True).fit(Ptr, Y_tr)
        err = float(np.mean((model.predict(Pva) - Y_va) ** 2, dtype=np.float64))
        ref_times.append(time.perf_counter() - t0)
        ref_errs.append(err)
        del model
    t_ref_point = float(np.mean(ref_times))
    t_ref_train = t_ref_point * (n_grid + 1)  # every grid point, plus the final fit
    # agreement of the closed-form sweep with the explicit refits
    rel = max(abs(float(df[(df.sigma == s) & (df.lam == lam)].val_error.iloc[0]) - e) / e
              for (s, lam), e in zip(ref_points, ref_errs))

    # ---- prediction
    X100 = X_va[:100]
    t_pred100 = best_time(lambda: net.predict(X100), repeat=5)
    x1 = X_va[:1]
    t_pred1 = best_time(lambda: net.predict(x1), repeat=20)
    Wf = net.weights_
    bf = net.bias_.astype(np.float32)

    def ref_predict(Xq):  # per-frame loop, float64 maths as one would write it first
        out = []
        for f in Xq:
            phi = np.exp(-np.sum(((f - mean) / scale - net.prototypes_) ** 2, axis=1) / (M * net.sigma ** 2))
            out.append(phi @ Wf.astype(np.float64) + bf)
        return np.array(out)

    n_ref_pred = 5
    t_ref_pred = best_time(lambda: ref_predict(X100[:n_ref_pred]), repeat=1) / n_ref_pred

    rows = [
        Row(f"training: sweep {len(SIGMAS)} σ × {len(LAMBDAS)} λ + final fit (n={n_tr}, N={N}, M={M}, D={D:,})",
            t_train, "s", reference=t_ref_train, target="≤ 30 s" if not quick else "",
            passed=(t_train <= 30.0) if not quick else None),
        Row("  of which: the sweep (all 40 grid points)", t_sweep, "s",
            reference=t_ref_point * n_grid),
        Row("  of which: the final fit", t_fit, "s", reference=t_ref_point),
        Row("predict, batch of 100 frames", 100 / t_pred100, "frames/s", reference=1.0 / t_ref_pred,
            target="≥ 200 frames/s (whole correction)" if not quick else "",
            passed=(100 / t_pred100 >= 200) if not quick else None),
        Row("predict, single frame", t_pred1 * 1e3, "ms", reference=t_ref_pred * 1e3,
            target="≤ 20 ms (whole correction)" if not quick else "",
            passed=(t_pred1 * 1e3 <= 20) if not quick else None),
    ]
    notes = [
        f"Synthetic data: {n_clips_tr} training clips + {n_clips_va} held-out clips of {clip_len} frames; "
        f"float32 targets with a constant offset of 1 (like deformation-gradient entries).",
        f"Reference = scikit-learn Ridge (float32) refitted on the Gaussian design at each grid point and scored on "
        f"the held-out clips; timed on {len(ref_points)} grid point(s) (mean {t_ref_point:.2f} s) and "
        f"extrapolated ×{n_grid} for the sweep, +1 for the final fit.",
        f"Closed-form sweep vs those explicit refits: max relative difference of the validation error {rel:.1e}. "
        f"Best grid point σ = {best['sigma']:g}, λ = {best['lam']:g}.",
        f"Reference prediction: a per-frame loop with float64 weights, timed on {n_ref_pred} frames.",
        f"1-minute load average when the suite started: {load_before:.2f} (anything above ~0.5 means other "
        f"processes shared the 2 cores and every figure above is pessimistic).",
    ]
    return Section(suite=NAME, title="Regression (RBF network, λ/σ sweep)", rows=rows, notes=notes)
