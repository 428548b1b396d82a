"""`liplab bench contours`: boosted lip-contour detection on the mouth region of a 640×480 frame.

A frame's detection = the per-pixel features of the mouth ROI (~200×130 px, from the lip
landmarks) computed once + the inner and the outer detector (both maps). Detectors are trained
on synthetic renders made here (:mod:`liplab.contours.synthetic`), so the suite needs no dataset.

liplab: :func:`liplab.contours.detect` — the boosted trees compiled to arrays and evaluated
vectorized over the ROI's pixels, with the soft cascade. Reference: the same features followed by
each backend's own predictor on every ROI pixel (scikit-learn ``predict_proba`` for the "hgb"
backend, ``cv2.ml.Boost.predict`` for "opencv") — what one writes first. Both run single-threaded
(one OpenMP thread for scikit-learn: on a loaded 2-core machine its spinning threads are many
times slower). The notes give the F-measures of both backends and of Canny on the suite's own
unseen test renders (accuracy on the dataset: ``liplab contours evaluate``).
"""

from __future__ import annotations

import os

import numpy as np

from liplab.bench import Row, Section, best_time

NAME = "contours"
HELP = "lip-contour detection (features + inner + outer detector) on the mouth ROI of a 640x480 frame"


def run(quick: bool) -> Section:
    import cv2
    from threadpoolctl import threadpool_limits

    from liplab.contours import synthetic
    from liplab.contours.detector import ContourDetector, detect
    from liplab.contours.evaluate import boundary_prf_dataset, canny_baseline
    from liplab.contours.features import feature_planes

    load_before = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    n_train, n_test = (4, 3) if quick else (8, 8)
    frames = synthetic.render_mouth_frames(n_train + n_test, seed=2016, size=(640, 480))
    train, test = frames[:n_train], frames[n_train:]
    dets, fit_s = {}, {}
    for backend in ("hgb", "opencv"):
        dets[backend] = {}
        for kind in ("inner", "outer"):
            d = ContourDetector(kind, backend=backend, seed=0).fit(
                [f.image for f in train], [f.contours[kind] for f in train], [f.roi for f in train])
            dets[backend][kind] = d
            fit_s[backend, kind] = d.fit_seconds_
    # time the largest mouth region of the test frames (an open mouth: ~200×130 px at 640×480)
    f0 = max(test, key=lambda f: (f.roi[2] - f.roi[0]) * (f.roi[3] - f.roi[1]))
    x0, y0, x1, y1 = f0.roi
    roi_txt = f"{x1 - x0}×{y1 - y0} px"
    rep = 5 if quick else 20

    t_feat = best_time(lambda: feature_planes(f0.image, f0.roi), repeat=rep)
    planes = feature_planes(f0.image, f0.roi)
    M = planes.shape[0]
    X = planes.reshape(M, -1)
    rows_major = np.ascontiguousarray(X.T)
    times = {}
    for backend in ("hgb", "opencv"):
        pair = dets[backend]
        times[backend, "detect"] = best_time(lambda: detect(f0.image, f0.roi, pair), repeat=rep)
        times[backend, "trees"] = best_time(lambda: [d.score_planes(planes) for d in pair.values()], repeat=rep)

    def native_hgb():
        with threadpool_limits(limits=1, user_api="openmp"):
            for d in dets["hgb"].values():
                d.native_.predict_proba(rows_major)

    def native_boost():
        for d in dets["opencv"].values():
            d.native_.predict(rows_major, None, cv2.ml.STAT_MODEL_RAW_OUTPUT | cv2.ml.DTREES_PREDICT_SUM)

    ref_rep = 2 if quick else 3
    t_native = {"hgb": best_time(native_hgb, repeat=ref_rep), "opencv": best_time(native_boost, repeat=ref_rep)}

    # accuracy on the suite's own unseen renders (context for the speed figures)
    acc = {}
    for backend in ("hgb", "opencv"):
        maps = [detect(f.image, f.roi, dets[backend]) for f in test]
        for kind in ("outer", "inner"):
            acc[backend, kind] = boundary_prf_dataset([m[kind] for m in maps], [f.contours[kind] for f in test],
                                                      [f.roi for f in test])["f"]
    canny = [canny_baseline(f.image, f.roi) for f in test]
    for kind in ("outer", "inner"):
        acc["canny", kind] = boundary_prf_dataset(canny, [f.contours[kind] for f in test], [f.roi for f in test],
                                                  thin=False)["f"]

    fps = {b: 1.0 / times[b, "detect"] for b in ("hgb", "opencv")}
    ref_fps = {b: 1.0 / (t_feat + t_native[b]) for b in ("hgb", "opencv")}
    trees = {b: dets[b]["outer"].forest_.n_trees for b in ("hgb", "opencv")}
    rows = [
        Row(f"detection, default backend hgb: features + inner + outer maps, mouth ROI {roi_txt} of 640×480",
            fps["hgb"], "frames/s", reference=ref_fps["hgb"], target="≥ 30 frames/s", passed=fps["hgb"] >= 30),
        Row("  of which: per-pixel features (computed once per frame)", t_feat * 1e3, "ms"),
        Row(f"  of which: 2 boosted detectors ({trees['hgb']} depth-3 trees each) vs scikit-learn predict_proba",
            times["hgb", "trees"] * 1e3, "ms", reference=t_native["hgb"] * 1e3),
        Row(f"detection, backend opencv (cv2.ml.Boost, {trees['opencv']} trees each)", fps["opencv"], "frames/s",
            reference=ref_fps["opencv"], target="≥ 30 frames/s", passed=fps["opencv"] >= 30),
        Row("  of which: 2 boosted detectors vs cv2.ml.Boost.predict", times["opencv", "trees"] * 1e3, "ms",
            reference=t_native["opencv"] * 1e3),
        Row("training one detector, hgb (mean of inner/outer)",
            0.5 * (fit_s["hgb", "inner"] + fit_s["hgb", "outer"]), "s"),
        Row("training one detector, opencv (mean of inner/outer)",
            0.5 * (fit_s["opencv", "inner"] + fit_s["opencv", "outer"]), "s"),
    ]
    surv = {k: float((d.score_planes(planes) > 0).mean()) for k, d in dets["hgb"].items()}
    notes = [
        f"{n_train} training and {n_test} unseen test renders (640×480, studio light, generic identity, random "
        f"expressions); {M} features per pixel; {planes.shape[1] * planes.shape[2]:,} ROI pixels.",
        "Reference = the same features followed by each backend's own predictor on every ROI pixel "
        "(scikit-learn predict_proba with one OpenMP thread; cv2.ml.Boost.predict).",
        f"Soft cascade: after 6 and 24 trees, {100 * surv['outer']:.0f} % (outer) and {100 * surv['inner']:.0f} % "
        f"(inner) of the ROI pixels survive to the full ensemble.",
        "F-measure (2 px, ODS) on the unseen renders — outer / inner: "
        f"hgb {acc['hgb', 'outer']:.3f} / {acc['hgb', 'inner']:.3f}, "
        f"opencv {acc['opencv', 'outer']:.3f} / {acc['opencv', 'inner']:.3f}, "
        f"Canny {acc['canny', 'outer']:.3f} / {acc['canny', 'inner']:.3f}.",
        f"1-minute load average when the suite started: {load_before:.2f} (anything above ~0.5 means other "
        f"processes shared the 2 cores and every figure above is pessimistic).",
    ]
    return Section(suite=NAME, title="Lip-contour detection (boosted edge learning)", rows=rows, notes=notes)
