"""Dense tracker↔HQ correspondence of a subject (paper §4.1): the stage `liplab correspond`.

Two registrations of the tracker onto the HQ reference capture, both from landmarks triangulated in
the reference capture's studio views (or given with the reference):

* ``model`` (default): the tracker's own linear model fitted to the HQ surface
  (:mod:`liplab.correction.model_registration`): identity, expression and pose, so the vertices keep
  their semantic places instead of sliding along the lips;
* ``nonrigid`` (the paper's): the tracked reference frame deformed onto the HQ surface
  (:func:`liplab.geometry.register`) by dense closest points and the two lip lines both meshes show
  (the vermilion border and the inner lip edge, :mod:`liplab.geometry.lip_lines`).

The embedding of every tracker vertex on the HQ surface is stored in the subject layer.
"""

from __future__ import annotations

import numpy as np

from liplab.correction.data import MONO, canonical_tracker
from liplab.errors import InputError
from liplab.tracking.model import FaceModel

INNER_LIP_LANDMARKS = np.arange(60, 68)     # iBUG 68: the inner lip contour


#: §4.1 settings, chosen on the *training* subjects' reference captures (embedding error against the
#: world's truth, evaluation only; `reports/ladder.md`, "Registration"): the detected landmarks are off by
#: ~0.1 cm, so they only seed a stiff registration that the dense closest points and the lip lines finish
REGISTRATION_STIFFNESS = (10.0, 3.0, 1.0)
REGISTRATION_LANDMARK_WEIGHT = 10.0
#: weights of the lip lines (per line point, relative to one dense closest-point constraint)
LIP_LINE_WEIGHTS = {"vermilion": 10.0, "inner": 5.0}
REGISTRATION_METHODS = ("model", "nonrigid")


def correspond_subject(subject, model: FaceModel, *, overwrite: bool = False, method: str = "model",
                       stiffness=REGISTRATION_STIFFNESS, landmark_weight: float = REGISTRATION_LANDMARK_WEIGHT,
                       lip_lines: dict | None = LIP_LINE_WEIGHTS) -> dict:
    """§4.1: register the tracker onto the HQ reference capture; store the embedding.

    Landmarks: the tracker's 68 landmark points on its tracked reference mesh and the 68
    landmarks of the subject's reference capture (back-projected detections on the HQ mesh).
    ``method``: ``model`` or ``nonrigid`` (see the module docstring); ``stiffness``,
    ``landmark_weight`` and ``lip_lines`` are settings of ``nonrigid``.
    """
    from liplab.geometry import register, resample

    if method not in REGISTRATION_METHODS:
        raise InputError(f"unknown registration method {method!r} (use {' or '.join(REGISTRATION_METHODS)})")
    if "correspondence" in subject.array_groups() and not overwrite:
        raise InputError(f"subject {subject.name} already has a correspondence (use --overwrite to recompute)")
    if not subject.has_reference():
        raise InputError(f"subject {subject.name} has no reference capture: cannot register tracker and HQ meshes")
    ref = subject.read_reference()
    if "reference" not in subject.takes():
        raise InputError(f"subject {subject.name} has no 'reference' take (tracked reference frame)")
    take = subject.take("reference")
    H_ref = ref["points"].astype(np.float64)
    lm3 = ref.get("landmarks")
    lm_info = {"landmarks": "reference capture"}
    if lm3 is None:
        lm3, lm_info = reference_landmarks(take, H_ref, ref["faces"])
    C_ref, poses, tracked = canonical_tracker(take)
    if not tracked[0]:
        raise InputError(f"subject {subject.name}: the reference frame is untracked")
    src = C_ref[0]
    hq_faces = ref["faces"].astype(np.int64)
    lm3 = np.asarray(lm3, np.float64)
    if method == "model":
        reg = _model_fit(subject, take, model, H_ref, hq_faces, lm3)
        lm_info["method"] = "model fit"
    else:
        curves = []
        if lip_lines:
            curves, lines_info = _lip_line_constraints(take, model, src, H_ref, hq_faces, lm3, lip_lines)
            lm_info.update(lines_info)
        reg = register(src, model.faces, H_ref, hq_faces, model.landmarks(src), lm3, stiffness=stiffness,
                       landmark_weight=landmark_weight, curves=curves)
        lm_info["method"] = "non-rigid ICP"
    s, R, t = reg.similarity
    M = np.eye(4)
    M[:3, :3] = s * R
    M[:3, 3] = t
    H_ref_hat = resample(H_ref, hq_faces, reg.embedding)
    subject.write_arrays("correspondence", {"tri": reg.embedding.tri.astype(np.int64),
                                            "bary": reg.embedding.bary.astype(np.float64),
                                            "model_to_world": M, "H_ref_hat": H_ref_hat, "hq_faces": hq_faces})
    info = {"landmark_error_cm": float(np.mean(reg.landmark_error)), "distance_cm": float(np.mean(reg.distance)),
            "dense_constraints": int(reg.n_constraints), **lm_info}
    return info


def _model_fit(subject, take, model: FaceModel, H_ref, hq_faces, lm3):
    """The tracker's model fitted to the HQ reference, started from its fit of the reference frame
    (a :class:`~liplab.correction.model_registration.ModelFit`: the same fields as a registration)."""
    from liplab.correction.data import tracker_identity
    from liplab.correction.model_registration import fit_model_to_surface

    alpha, _ = tracker_identity(subject)
    try:
        w0 = take.read_frame_data("Tracker/Coarse", "weights")[0].astype(np.float64)
    except InputError:      # a take adopted without weights: start from the neutral expression
        w0 = np.zeros(model.n_blendshapes)
    return fit_model_to_surface(model, H_ref, hq_faces, lm3, alpha0=alpha, weights0=w0)


def _lip_line_constraints(take, model: FaceModel, src, H_ref, hq_faces, lm3, weights: dict):
    """The lip lines of the tracker template and of the HQ reference as registration curves (§4.1):
    the tracker's vermilion iso-line ↔ the red-lip edge in the reference images, the tracker's mouth
    opening ↔ the lips' occluding contour seen from the tracking camera."""
    import scipy.sparse as sp

    from liplab.dataset.images import read_image
    from liplab.geometry import lip_lines as ll

    views = []
    for name in take.cameras():
        if "frame" in take.asset_kinds(name) and take.has_calibration(name):
            img = read_image(take.assets(name, "frame")[0]).astype(np.float64)
            views.append((take.read_camera(name), img / 255.0 if img.max() > 1.5 else img))
    if not views:
        raise InputError(f"take {take.name}: no calibrated images of the reference capture for its lip lines")
    colors, seen = ll.vertex_colors(H_ref, hq_faces, views)
    # the red lip: a small green share of the colour (independent of the shading's brightness)
    score = -colors[:, 1] / np.maximum(colors.sum(axis=1), 1e-9)
    front = take.read_camera(MONO) if MONO in take.cameras() else views[0][0]
    curves, info = [], {}
    mouth = model.mouth_vertices
    if weights.get("vermilion"):
        border = ll.vermilion_border(H_ref, hq_faces, score, seen, lm3[48:60], camera=front)
        _, rows = ll.iso_line(src, model.faces, model.contour_field, model.contour_level, mask=mouth)
        curves.append((rows, border, weights["vermilion"]))
        info["vermilion_points"] = int(len(border))
    if weights.get("inner"):
        from matplotlib.path import Path as Polygon

        loop = front.project(lm3[48:60])
        inside = Polygon(loop).contains_points(front.project(H_ref))
        inner = ll.silhouette_points(H_ref, hq_faces, front.center, inside)
        ring = ll.boundary_vertices(model.faces, model.n_vertices, mouth)
        rows = sp.csr_matrix((np.ones(len(ring)), (np.arange(len(ring)), ring)), shape=(len(ring), model.n_vertices))
        if len(inner):
            curves.append((rows, inner, weights["inner"]))
        info["inner_points"] = int(len(inner))
    return curves, info


def reference_landmarks(take, H_ref: np.ndarray, hq_faces: np.ndarray, *, tracking_camera: str = MONO):
    """(68, 3) landmarks of the reference capture, triangulated from the 2D detections of its studio
    views (every calibrated camera of the reference take with a ``landmarks`` series, except the
    tracking camera) and moved onto the HQ reference surface; and a dict describing them."""
    from liplab.camera import triangulate
    from liplab.geometry import closest_points

    cams, pix = [], []
    for name in take.cameras():
        if name == tracking_camera or "landmarks" not in take.frame_data(f"Capture/Cameras/{name}"):
            continue
        lm = take.read_frame_data(f"Capture/Cameras/{name}", "landmarks").astype(np.float64)
        if lm.ndim != 3 or lm.shape[1:] != (68, 2):
            raise InputError(f"take {take.name}: camera {name} landmarks have shape {lm.shape}, expected (F, 68, 2)")
        cams.append(take.read_camera(name))
        pix.append(lm[0])
    if len(cams) < 2:
        raise InputError(f"take {take.name}: the reference capture has no 3D landmarks and fewer than two studio "
                         f"views with detected landmarks to triangulate them from")
    pix = np.stack(pix)
    # the inner-lip landmarks (60-67) sit on the *visible* inner contour, which moves with the view
    # point: not one surface point, so they are not triangulated (the registration's lip lines and
    # closest points place the inner lip)
    pix[:, INNER_LIP_LANDMARKS] = np.nan
    X, rms = triangulate(cams, pix)
    lips_inner = np.zeros(68, bool)
    lips_inner[INNER_LIP_LANDMARKS] = True
    if not np.isfinite(X[~lips_inner]).all():
        bad = int(np.flatnonzero(~np.isfinite(X).all(axis=1))[0])
        raise InputError(f"take {take.name}: landmark {bad} is detected in fewer than two studio views")
    _, on_surface, dist = closest_points(H_ref, hq_faces, np.where(lips_inner[:, None], 0.0, X))
    on_surface[lips_inner] = np.nan
    return on_surface, {"landmarks": f"triangulated from {len(cams)} views",
                        "landmark_reprojection_px": float(np.nanmean(rms)),
                        "landmark_to_surface_cm": float(np.mean(dist[~lips_inner]))}


