"""Film a known performance again with the head turned by a known angle (the head-rotation study).

:func:`film_take` renders given expression controls and head poses of a subject through one camera
(with its lighting, sensor and 68-point landmark detector emulation), exactly as
:func:`liplab.synth.generate.generate_take` films a take, and writes the take's frames, camera,
landmarks, categories and GroundTruth. :func:`head_rotation` is the extra rigid rotation of the head
(about the head centre, in face space: yaw about the face's vertical axis, pitch about its
left-right axis). Every random draw comes from the ``seed`` stream given: the same seed films the
same noise realization at every angle, so angles differ by the rotation only.

Used by the ``rotation`` evaluation protocol on a derived dataset of its own; nothing here touches
an existing dataset's takes.
"""

from __future__ import annotations

import numpy as np

from liplab.errors import InputError

#: face-space rotation axes (x: right-left, y: up, z: forward)
AXES = {"yaw": np.array([0.0, 1.0, 0.0]), "pitch": np.array([1.0, 0.0, 0.0])}


def head_rotation(axis: str, degrees: float) -> np.ndarray:
    """(4, 4) face-space rigid transform turning the head by ``degrees`` about ``axis`` through the
    head centre (compose as ``pose @ head_rotation(...)``)."""
    from scipy.spatial.transform import Rotation

    from liplab.synth import face as fm

    if axis not in AXES:
        raise InputError(f"unknown head rotation axis {axis!r}; use {', '.join(AXES)}")
    R = Rotation.from_rotvec(np.deg2rad(float(degrees)) * AXES[axis]).as_matrix()
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = fm.HEAD_CENTRE - R @ fm.HEAD_CENTRE
    return T


def outdoor_camera(recipe, seed: tuple, name: str = "mono"):
    """The phone camera of an outdoor-like take (as ``generate.cameras_for`` draws it for outdoor takes)."""
    from liplab.synth.generate import FACE_TARGET
    from liplab.synth.rig import phone_camera

    w, h = recipe.sizes["mono_size"]
    return phone_camera(FACE_TARGET, np.random.default_rng([recipe.seed, *seed]), size=(int(w * 0.75), int(h * 0.75)),
                        name=name)


def film_take(recipe_path: str, profile: str, subject: str, take, controls: np.ndarray, poses: np.ndarray,
              categories: list, camera, lighting: str, seed: tuple, *, condition: str = "outdoor") -> int:
    """Render ``controls`` (F, N_CONTROLS) with head ``poses`` (F, 4, 4) of ``subject`` through ``camera``
    into ``take`` (an empty take of a dataset): mono frames, camera, detected landmarks, categories,
    GroundTruth, attributes. Returns the number of frames."""
    from pathlib import Path

    from liplab.synth import face as fm
    from liplab.synth.generate import CHUNK, MONO, Timer, _textures, _world, _write_png, apply_pose, scene_mesh
    from liplab.synth.landmarks import LandmarkDetector
    from liplab.render.lighting import lighting_preset
    from liplab.render import DEFAULT_LABEL_ALBEDO, render
    from liplab.synth.rig import SENSORS

    world = _world(recipe_path, profile)
    rec = world.recipe
    if subject not in rec.subjects:
        raise InputError(f"the recipe has no subject {subject}")
    ident = rec.subjects[subject].identity
    clean_tex, _ = _textures(recipe_path, profile, subject)
    C = np.asarray(controls, np.float64)
    n = len(C)
    if poses.shape != (n, 4, 4):
        raise InputError(f"film_take: {len(poses)} poses for {n} frames")
    outdoor = condition == "outdoor"
    sensor = SENSORS["phone" if outdoor else "studio"]
    light = lighting_preset(lighting, np.random.default_rng([rec.seed, *seed, 3]))
    detector = LandmarkDetector(np.random.default_rng([rec.seed, *seed, 4]), n, sigma_px=3.0 if outdoor else 2.5,
                                drift_px=10.0, dropout=0.02 if outdoor else 0.0, mean_bias=0.3)
    render_rng = np.random.default_rng([rec.seed, *seed, 5])
    L3_neutral = fm.evaluate_points(ident, np.zeros((1, fm.N_CONTROLS)), world.landmark_params)[0]
    subject_dir = Path(take.path).parent
    H = np.empty((n, world.hq.n_vertices, 3), np.float32)
    landmarks = np.empty((n, 68, 2))
    paths = []
    timer = Timer()
    for start in range(0, n, CHUNK):                 # frames evaluated per batch (memory), as generate does
        sl = slice(start, min(n, start + CHUNK))
        P = fm.evaluate(ident, C[sl], world.hq)
        props = fm.props(ident, C[sl])
        L3 = apply_pose(poses[sl], fm.evaluate_points(ident, C[sl], world.landmark_params))
        H[sl] = apply_pose(poses[sl], P)
        for k in range(P.shape[0]):
            f = start + k
            mesh = scene_mesh(world, P[k], [(V[k], F, lab) for V, F, lab in props], poses[f])
            with timer.stage("render"):
                res = render(mesh, clean_tex, camera, light, label_albedo=DEFAULT_LABEL_ALBEDO, rng=render_rng,
                             **sensor)
            paths.append(_write_png(subject_dir / "frames" / MONO / f"{take.name}_{f:05d}.png", res.image))
            neutral_px = camera.project(apply_pose(poses[f], L3_neutral))
            landmarks[f] = detector.detect(f, camera.project(L3[k]), res.labels, neutral_px)
    take.write_mesh("GroundTruth", H, world.hq.faces, uv=world.hq.corner_uv)
    take.write_camera(camera)
    take.write_assets(MONO, "frame", paths)
    take.write_frame_data(f"Capture/Cameras/{MONO}", "landmarks", landmarks.astype(np.float32), allow_nan=True)
    take.set_categories([str(c) for c in categories])
    take.write_attribute("", "lighting", lighting)
    take.write_attribute("", "condition", condition)
    take.write_attribute("", "kind", "test")
    take.write_attribute("", "tattooed", False)
    take.save()
    return n
