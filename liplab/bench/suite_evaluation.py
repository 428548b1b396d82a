"""`liplab bench evaluation`: the evaluation protocols' hot spots, each against the code it replaced.

* **Contour F-measure** (front_end, contour_variants): the BSDS-style boundary counts of one mouth
  ROI over the 53 thresholds of the sweep — NMS, thinning, bipartite matching at 2 px. liplab:
  :func:`liplab.contours.evaluate.boundary_counts` (compiled exact thinning on the set pixels,
  pixel-grid augmenting paths, thresholds that keep the same pixels computed once). Reference:
  ``_boundary_counts_reference`` (``skimage.morphology.thin`` + k-d tree + scipy's Hopcroft–Karp at
  every threshold), the code before. Maps: the boosted detectors' outputs and the Canny baseline on
  synthetic renders (:mod:`liplab.contours.synthetic`, no dataset needed).
* **Representational floor** (synth protocol): per frame, the bounded fit, its HQ surface distance
  and the ICP refit. liplab: :func:`liplab.synth.honesty.floor_frames` (one pass). Reference:
  ``_floor_reference`` (the two passes of before, closest points for every model vertex).

Every liplab figure is checked to be identical to its reference's result (the counts; the floors bit
for bit) before it is reported. All single-threaded, in this process.

Not here: the surface metric's closest points (Open3D's Embree point queries, ~3 µs per point), the
largest remaining cost of the protocols; see the notes of the section.
"""

from __future__ import annotations

import os

import numpy as np

from liplab.bench import Row, Section, best_time

NAME = "evaluation"
HELP = "evaluation hot spots (contour F-measure counts, bounded least squares, representational floor) vs their old code"


def _contour_maps(quick: bool):
    from liplab.contours import synthetic
    from liplab.contours.detector import ContourDetector, detect
    from liplab.contours.evaluate import canny_baseline

    n_train, n_test = (3, 2) if quick else (6, 6)
    frames = synthetic.render_mouth_frames(n_train + n_test, seed=2016, size=(640, 480))
    train, test = frames[:n_train], frames[n_train:]
    dets = {k: ContourDetector(k, backend="hgb", seed=0).fit([f.image for f in train], [f.contours[k] for f in train],
                                                             [f.roi for f in train]) for k in ("inner", "outer")}
    cases = []          # (map, polylines, roi, thin)
    for f in test:
        m = detect(f.image, f.roi, dets)
        c = canny_baseline(f.image, f.roi)
        for k in ("outer", "inner"):
            cases += [(m[k], f.contours[k], f.roi, True), (c, f.contours[k], f.roi, False)]
    return cases


def _floor_problem(quick: bool):
    from liplab.synth import face as fm
    from liplab.synth import performance as pf
    from liplab.synth import tracker_model as tm

    C, _ = pf.performance(["rolling", "speech", "pucker"], 30, np.random.default_rng(7))
    n = 2 if quick else 6
    C = C[np.linspace(0, len(C) - 1, n).astype(int)]
    ident = fm.Identity(name="bench", upper_fullness=0.45, lower_height=1.1)
    return ident, C, tm.build_tracker_model()


def run(quick: bool) -> Section:
    from threadpoolctl import threadpool_limits

    from liplab.contours.evaluate import _boundary_counts_reference, boundary_counts
    from liplab.synth.honesty import _floor_reference, floor_frames

    load_before = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    rows, notes = [], []
    with threadpool_limits(limits=1):
        # ---------------------------------------------------------------- contour F-measure counts
        cases = _contour_maps(quick)
        for thin in (True, False):              # identical counts first (and the kernels compiled)
            for m, poly, roi, t in cases:
                if t is thin:
                    a, b = boundary_counts(m, poly, roi=roi, thin=t), _boundary_counts_reference(m, poly, roi=roi, thin=t)
                    assert all(np.array_equal(a[k], b[k]) for k in a), "boundary counts differ from the reference"
        rep = 2 if quick else 3
        for thin, what in ((True, "detector map (NMS + thinning)"), (False, "Canny map (no thinning)")):
            sel = [c for c in cases if c[3] is thin]
            t_new = best_time(lambda: [boundary_counts(m, p, roi=r, thin=t) for m, p, r, t in sel], repeat=rep)
            t_ref = best_time(lambda: [_boundary_counts_reference(m, p, roi=r, thin=t) for m, p, r, t in sel],
                              repeat=rep)
            rows.append(Row(f"contour F-measure counts, one mouth ROI × 53 thresholds, {what}",
                            1e3 * t_new / len(sel), "ms", reference=1e3 * t_ref / len(sel)))
        # ---------------------------------------------------------------- representational floor
        ident, C, model = _floor_problem(quick)
        got = floor_frames(ident, C, model)
        ref = _floor_reference(ident, C, model)
        assert all(np.array_equal(a, b) for a, b in zip(got, ref)), "floor differs from the reference"
        t_new = best_time(lambda: floor_frames(ident, C, model), repeat=1 if quick else 2)
        t_ref = best_time(lambda: _floor_reference(ident, C, model), repeat=1 if quick else 2)
        rows.append(Row("representational floor per frame (fit, surface floor, 4 ICP refits)", 1e3 * t_new / len(C),
                        "ms", reference=1e3 * t_ref / len(C)))
    notes += [
        f"Contours: {len(cases) // 4} unseen 640×480 renders × (outer, inner) × (detector, Canny); the counts "
        "(predicted, true, matched pixels per threshold) are checked equal to the reference's before timing.",
        f"Floor: {len(C)} frames (rolling, speech, pucker) of a synthetic identity; the three floors are checked "
        "bit-identical to the reference's. Per subject and category the synth protocol also runs one task per "
        "group on the executor (not timed here).",
        "Surface metric (not sped up): its closest points are Open3D's Embree point queries, ~3 µs per point at "
        "0.07-0.2 cm from a surface of 0.2 cm triangles; a float32 replica of Open3D's closest-point arithmetic "
        "matched it bit for bit on 913,920 ICP queries, but a grid search still needs ~10 exact triangle tests "
        "and 50-100 box tests per query (~1.9 µs) and Embree's order decides exact ties (0.4-1.3 % of the "
        "queries), so it was not worth replacing.",
        f"1-minute load average when the suite started: {load_before:.2f} (anything above ~0.5 means other "
        "processes shared the 2 cores and every figure above is pessimistic).",
    ]
    return Section(suite=NAME, title="Evaluation hot spots (protocols stage)", rows=rows, notes=notes)
