"""Small labelled mouth renders for the contour detector's tests and benchmark (not the dataset generator).

The dataset generator (``liplab synth``) renders whole takes; the detector's unit tests and
``liplab bench contours`` only need a handful of frames with true contours, so this module
renders them directly from the face model (:mod:`liplab.synth.face`), the renderer
(:mod:`liplab.render`) and the lighting presets, ray casting only a box around the mouth.
The truth (contour polylines from the label map, landmarks 48-67 from the face parametrization)
is what the dataset stores too.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from liplab.errors import InputError

# Expression families the frames are drawn from: closed (the inner contour is the line where the
# lips touch), open, smiles, pucker, rolled lips. Values are (low, high) ranges of controls.
_FAMILIES = (
    {"jaw_open": (0.0, 0.04)},
    {"jaw_open": (0.15, 0.55)},
    {"jaw_open": (0.05, 0.3), "smile_L": (0.2, 0.7), "smile_R": (0.2, 0.7)},
    {"pucker": (0.3, 0.8), "funnel": (0.0, 0.4), "jaw_open": (0.0, 0.2)},
    {"roll_in_upper": (0.2, 0.6), "roll_in_lower": (0.2, 0.6), "jaw_open": (0.0, 0.25)},
    {"stretch_L": (0.2, 0.6), "stretch_R": (0.2, 0.6), "jaw_open": (0.1, 0.35)},
)


@dataclass
class MouthFrame:
    """One rendered frame: ``image`` (H, W, 3) uint8 RGB, true ``contours`` {"outer"/"inner": [(n, 2) xy]},
    ``landmarks`` (68, 2) px (only 48-67 meaningful here, the rest NaN), ``roi`` the mouth ROI."""

    image: np.ndarray
    contours: dict
    landmarks: np.ndarray
    roi: tuple[int, int, int, int]
    lighting: str


def _lip_weight_texture(size: int = 256) -> np.ndarray:
    """(size, size) lip weight in the face model's (u, t) texture space: 1 on the vermilion/mucosa, 0 on skin."""
    from liplab.synth import face as fm
    from liplab.render.texture import uv_grid

    t = uv_grid(size, size)[..., 1]
    border = fm.S_BORDER * fm.T_MOUTH
    # ~0.4 mm soft vermilion border (1 mm of lip height is ~0.014 in t)
    return (0.5 * (1.0 - np.tanh((t - border) / 0.006))).astype(np.float32)


def render_mouth_frames(n: int, *, seed: int = 0, lighting: str = "studio", size=(640, 480),
                        identity=None, sensor: str = "studio", pad_px: int = 32) -> list[MouthFrame]:
    """Render ``n`` frames of random mouth expressions seen by a frontal camera (640×480 by default).

    The camera is ``PinholeCamera.look_at([0, 1.5, 55], [0, 1.5, 0], fx = 1470 · width / 640)``, so the
    mouth ROI is ~200×130 px at 640×480. Only the mouth ROI plus ``pad_px`` is ray cast (the rest of the
    image is the lighting's background). Deterministic in ``seed``. About 0.3 s per frame.
    """
    from liplab.camera import PinholeCamera
    from liplab.contours.detector import mouth_roi
    from liplab.synth import face as fm
    from liplab.render.labels import LABELS
    from liplab.synth.landmarks import inner_lip_landmarks
    from liplab.render.lighting import lighting_preset
    from liplab.render import DEFAULT_LABEL_ALBEDO, RenderMesh, contours_from_labels, render
    from liplab.synth.rig import SENSORS
    from liplab.synth.texture import skin_lip_albedo

    if n < 1:
        raise InputError(f"render_mouth_frames: n must be >= 1, got {n}")
    W, H = (int(s) for s in size)
    ident = fm.GENERIC if identity is None else identity
    rng = np.random.default_rng(seed)
    topo = fm.hq_topology("quick")
    labels_face = topo.face_labels()
    spec_face = np.where(topo.s < fm.S_BORDER, 1.0, 0.1)
    weight = _lip_weight_texture()
    cam = PinholeCamera.look_at([0, 1.5, 55], [0, 1.5, 0], fx=1470.0 * W / 640, width=W, height=H)
    lm_params = fm.landmark_params(ident)
    frames = []
    for _ in range(n):
        fam = _FAMILIES[rng.integers(len(_FAMILIES))]
        ctrl = fm.controls(**{k: rng.uniform(lo, hi) for k, (lo, hi) in fam.items()})[None]
        V = fm.evaluate(ident, ctrl, topo)[0]
        parts_V, parts_F, parts_lab, parts_uv, parts_spec = [V], [topo.faces], [labels_face], [topo.corner_uv], \
            [spec_face]
        offset = len(V)
        for Vp, Fp, name in fm.props(ident, ctrl):
            parts_V.append(Vp[0])
            parts_F.append(Fp + offset)
            offset += Vp.shape[1]
            parts_lab.append(np.full(len(Fp), LABELS[name], np.uint8))
            parts_uv.append(np.zeros((len(Fp), 3, 2), np.float32))
            parts_spec.append(np.full(Vp.shape[1], 0.3))
        mesh = RenderMesh(V=np.concatenate(parts_V), F=np.concatenate(parts_F), uv=np.concatenate(parts_uv),
                          face_labels=np.concatenate(parts_lab),
                          specular=np.concatenate(parts_spec).astype(np.float32))
        light = lighting_preset(lighting, rng)
        albedo = skin_lip_albedo(weight, ident.skin_rgb, ident.lip_rgb, rng, lip_contrast=ident.lip_contrast)
        lm = np.full((68, 2), np.nan)
        lm[48:68] = cam.project(fm.evaluate_points(ident, ctrl, lm_params[48:68])[0])
        roi = mouth_roi(lm, (W, H))
        box = (max(roi[0] - pad_px, 0), max(roi[1] - pad_px, 0), min(roi[2] + pad_px, W), min(roi[3] + pad_px, H))
        res = render(mesh, albedo, cam, light, roi=box, label_albedo=DEFAULT_LABEL_ALBEDO, rng=rng,
                     **SENSORS[sensor])
        # A landmark detector puts 60-67 on the visible inner contour, not on the neutral's lip edge.
        lm[60:68] = inner_lip_landmarks(res.labels, lm[48:60])
        frames.append(MouthFrame(image=res.image, contours=contours_from_labels(res.labels), landmarks=lm,
                                 roi=roi, lighting=lighting))
    return frames
