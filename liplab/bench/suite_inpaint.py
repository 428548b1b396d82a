"""`liplab bench inpaint`: geometry-guided tattoo inpainting of a 640×480 frame (issue 5, item 1).

Scene: the synthetic world's HQ face (default resolution, ~26k vertices) of the generic identity,
a reference capture (mouth slightly open, clean albedo) and six tattooed frames of different
expressions under slightly rotated studio lights, all seen by the 640×480 monocular studio camera.

Rows, each timed against a straightforward reference in the same run:

* per-frame inpainting (ray cast + texture lookup, ink detection, fill and composite) vs the plain
  OpenCV baseline (dark-pixel detection + ``cv2.inpaint`` Telea) on the same frame;
* the UV splat of the reference capture (``np.bincount``) vs ``np.add.at``;
* the membrane fill of the ink (sparse system over the unknown pixels only) vs a Laplacian over
  the whole lip region solved with ``scipy.sparse.linalg.spsolve``.
"""

from __future__ import annotations

import numpy as np

from liplab.bench import Row, Section, best_time

NAME = "inpaint"
HELP = "geometry-guided tattoo inpainting of a 640x480 frame vs the OpenCV Telea baseline and naive references"


EXPRESSIONS = (dict(jaw_open=0.2, smile_L=0.3, smile_R=0.25, protrude_lower=0.3), dict(jaw_open=0.0, press=0.4),
               dict(jaw_open=0.08, pucker=0.7), dict(jaw_open=0.05, roll_in_lower=0.6), dict(jaw_open=0.35),
               dict(jaw_open=0.02, smile_L=0.6, smile_R=0.6))


def scene(resolution: str = "default", size=(640, 480), expressions=EXPRESSIONS):
    """dict: the reference capture (``ref_image``, ``ref_points``), tattooed frames (``images``,
    ``points``, hidden ``cleans`` and ``labels``, one per expression), ``faces``, ``uv``,
    ``lip_vertices`` and the ``camera`` of the generic identity."""
    from liplab.synth import face as fm
    from liplab.synth.generate import FACE_TARGET, MOUTH_TARGET, lip_weight_texture
    from liplab.render.lighting import lighting_preset
    from liplab.render import DEFAULT_LABEL_ALBEDO, RenderMesh, render
    from liplab.synth.rig import SENSORS, studio_rig
    from liplab.synth.texture import apply_tattoo, skin_lip_albedo, tattoo_pattern

    rng = np.random.default_rng(5)
    hq = fm.hq_topology(resolution)
    ident = fm.Identity()
    weight, vermilion = lip_weight_texture((512, 1024) if resolution == "quick" else (1024, 2048))
    clean = skin_lip_albedo(weight, ident.skin_rgb, ident.lip_rgb, rng)
    tattoo = apply_tattoo(clean, tattoo_pattern(vermilion, rng))
    cam = studio_rig(MOUTH_TARGET, face_target=FACE_TARGET, distance=60.0, mono_size=size, mono_field_cm=20.0)["mono"]
    labels = hq.face_labels()
    spec = np.where(hq.s < fm.S_BORDER, 1.0, 0.12).astype(np.float32)
    ctrl = np.concatenate([fm.controls(jaw_open=0.12)[None]] + [fm.controls(**e)[None] for e in expressions])
    P = fm.evaluate(ident, ctrl, hq)
    out = []
    for i in range(len(P)):
        mesh = RenderMesh(V=P[i], F=hq.faces, uv=hq.corner_uv, face_labels=labels, specular=spec)
        out.append(render(mesh, clean if i == 0 else tattoo, cam, lighting_preset("studio", np.random.default_rng(i)),
                          clean_albedo_tex=clean, label_albedo=DEFAULT_LABEL_ALBEDO, rng=np.random.default_rng(i),
                          **SENSORS["studio"]))
    return dict(ref_image=out[0].image, ref_points=P[0], images=[r.image for r in out[1:]], points=P[1:],
                cleans=[r.clean for r in out[1:]], labels=[r.labels for r in out[1:]], faces=hq.faces,
                uv=hq.corner_uv, lip_vertices=hq.lip_vertices(), camera=cam)


def _naive_laplace(k, h, w, known, values):
    """Reference membrane fill: the graph Laplacian of the whole region, rows of known pixels replaced
    by identity rows, one ``spsolve`` per channel."""
    import scipy.sparse as sp
    from scipy.sparse.linalg import spsolve

    M = len(k)
    pos = np.full(h * w, -1)
    pos[k] = np.arange(M)
    A = sp.lil_matrix((M, M))
    for i in range(M):
        if known[i]:
            A[i, i] = 1.0
            continue
        r, c = divmod(int(k[i]), w)
        nbs = [pos[rr * w + cc] for rr, cc in ((r - 1, c), (r + 1, c), (r, c - 1), (r, c + 1))
               if 0 <= rr < h and 0 <= cc < w and pos[rr * w + cc] >= 0]
        A[i, i] = len(nbs) or 1.0
        for j in nbs:
            A[i, j] = -1.0
    A = A.tocsc()
    b = np.where(known[:, None], values, 0.0)
    return np.stack([spsolve(A, b[:, c]) for c in range(values.shape[1])], axis=1)


def run(quick: bool) -> Section:
    from liplab.inpaint.baseline import telea_inpaint
    from liplab.inpaint.evaluate import masked_psnr
    from liplab.inpaint.frame import (InpaintParams, LipMesh, build_reference_texture, detect_ink, fill_frame,
                                      harmonic_fill, prepare_frame)
    from liplab.inpaint.texture import splat

    s = scene("quick" if quick else "default")
    cam = s["camera"]
    params = InpaintParams()
    repeat = 2 if quick else 5
    tex = build_reference_texture(s["ref_image"], s["ref_points"], s["faces"], s["uv"], s["lip_vertices"], cam, params)
    mesh = LipMesh.build(s["faces"], s["uv"], s["lip_vertices"])

    n_frames = len(s["images"])

    def ours():
        return [fill_frame(fd, detect_ink(fd, params), params) for fd in
                (prepare_frame(s["images"][i], s["points"][i], mesh, cam, tex, params) for i in range(n_frames))]

    results = ours()
    t_ours = best_time(ours, repeat=repeat) / n_frames
    fds = [prepare_frame(s["images"][i], s["points"][i], mesh, cam, tex, params) for i in range(n_frames)]
    inks = [detect_ink(fd, params) for fd in fds]
    t_prep = best_time(lambda: [prepare_frame(s["images"][i], s["points"][i], mesh, cam, tex, params)
                                for i in range(n_frames)], repeat=repeat) / n_frames
    t_det = best_time(lambda: [detect_ink(fd, params) for fd in fds], repeat=repeat) / n_frames
    t_fill = best_time(lambda: [fill_frame(fd, ink, params) for fd, ink in zip(fds, inks)], repeat=repeat) / n_frames

    def telea_all():
        out = []
        for i in range(n_frames):
            zl = float(np.median((s["points"][i] @ cam.R.T + cam.t)[s["lip_vertices"], 2]))
            out.append(telea_inpaint(s["images"][i], results[i].lip, window_px=int(round(0.6 * cam.K[1, 1] / zl)),
                                     darkness=0.15, dilate_px=0)[0])
        return out

    t_tel = best_time(telea_all, repeat=repeat) / n_frames
    tel = telea_all()
    psnr = {"raw": [], "telea": [], "ours": []}
    for i in range(n_frames):
        mask = np.isin(s["labels"][i], (2, 3))
        for m, im in (("raw", s["images"][i]), ("telea", tel[i]), ("ours", results[i].image)):
            psnr[m].append(masked_psnr(s["cleans"][i], im, mask))
    p_raw, p_tel, p_ours = (float(np.mean(psnr[m])) for m in ("raw", "telea", "ours"))
    fd, ink = fds[0], inks[0]

    # UV splat: bincount vs np.add.at on the same samples
    rng = np.random.default_rng(0)
    n = 200_000 if not quick else 50_000
    uv = rng.uniform([tex.atlas.u0, tex.atlas.v0], [tex.atlas.u1, tex.atlas.v1], (n, 2))
    vals = rng.uniform(size=(n, 3))

    def naive_splat():
        acc = np.zeros((tex.atlas.height, tex.atlas.width, 3))
        wsum = np.zeros((tex.atlas.height, tex.atlas.width))
        col, row = tex.atlas.texel(uv)
        c0, r0 = np.floor(col).astype(int), np.floor(row).astype(int)
        for dr, dc in ((0, 0), (0, 1), (1, 0), (1, 1)):
            bw = (1 - np.abs(row - (r0 + dr))) * (1 - np.abs(col - (c0 + dc)))
            rr, cc = r0 + dr, c0 + dc
            ok = (rr >= 0) & (rr < tex.atlas.height) & (cc >= 0) & (cc < tex.atlas.width)
            np.add.at(wsum, (rr[ok], cc[ok]), bw[ok])
            np.add.at(acc, (rr[ok], cc[ok]), bw[ok, None] * vals[ok])
        return acc, wsum

    t_splat = best_time(lambda: splat(tex.atlas, uv, vals), repeat=repeat)
    t_splat_ref = best_time(naive_splat, repeat=max(2, repeat // 2))
    a1, w1 = splat(tex.atlas, uv, vals)
    a2, w2 = naive_splat()
    splat_ok = bool(np.allclose(w1, w2) and np.allclose(a1, a2))

    # membrane fill of this frame's ink vs the naive whole-region system
    ink_d = fd.grow(ink > 0)
    known = ~ink_d
    D = fd.Fs - fd.Rs
    t_harm = best_time(lambda: harmonic_fill(fd.k, fd.h, fd.w, known, np.where(known[:, None], D, 0.0)),
                       repeat=repeat)
    t_harm_ref = best_time(lambda: _naive_laplace(fd.k, fd.h, fd.w, known, D), repeat=1)
    h1 = harmonic_fill(fd.k, fd.h, fd.w, known, np.where(known[:, None], D, 0.0))
    h2 = _naive_laplace(fd.k, fd.h, fd.w, known, D)
    harm_ok = bool(np.abs(h1 - h2).max() < 1e-4)

    size = f"{cam.width}×{cam.height}"
    sec = Section(NAME, "Tattoo inpainting (§3.2.1)")
    sec.rows = [
        Row(f"inpaint a {size} frame (ray cast, detect, fill; reference: Telea baseline)", 1000 * t_ours, "ms",
            1000 * t_tel, "< 100 ms (well under)", 1000 * t_ours < 100),
        Row("  of which ray cast + texture lookup", 1000 * t_prep, "ms"),
        Row("  of which ink detection", 1000 * t_det, "ms"),
        Row("  of which fill + composite", 1000 * t_fill, "ms"),
        Row(f"UV splat of {n:,} samples (bincount vs np.add.at)", 1000 * t_splat, "ms", 1000 * t_splat_ref,
            "identical result", splat_ok),
        Row(f"membrane fill of {int((~known).sum()):,} ink pixels (vs whole-region spsolve)", 1000 * t_harm, "ms",
            1000 * t_harm_ref, "identical result", harm_ok),
    ]
    sec.notes = [
        f"Per-frame times are means over {n_frames} expressions (open, pressed, pucker, rolled, wide open, "
        f"smile); lip region {np.mean([f.count for f in fds]):,.0f} pixels on average; reference texture "
        f"{tex.atlas.width}×{tex.atlas.height} texels ({100 * tex.coverage:.0f}% observed). The reference "
        f"column of the first row is the OpenCV Telea baseline on the same frames (cheaper, much worse).",
        f"Quality on these frames (mean PSNR in the true lip mask): tattooed {p_raw:.1f} dB, Telea {p_tel:.1f} dB, "
        f"ours {p_ours:.1f} dB (frames detected on their own, without a take's texture-space ink map).",
        "PNG decoding/encoding of the frames (≈ 10 + 30 ms at 640×480 with OpenCV) is not included; "
        "`liplab inpaint` overlaps it with the computation in a thread.",
    ]
    return sec
