"""The capture rig of the synthetic studio, the outdoor phone camera, sensor noise and contact sheets.

World: cm, +Y up, the subject faces +Z; "left"/"right" in camera names are the
*subject's* left (+X) and right (−X). The studio rig follows the paper (§3.1):
four cameras zoomed on the lips (a stereo pair from above and one from below)
and six framing the face (three stereo pairs: front, left, right), plus the
frontal monocular camera used for tracking. Names (stable, used in datasets):

====================  ================================================================
``lips_upper_a/b``    lip close-up pair from above (elevation +25°)
``lips_lower_a/b``    lip close-up pair from below (elevation −20°)
``face_front_a/b``    face pair, frontal
``face_left_a/b``     face pair on the subject's left (azimuth +40°)
``face_right_a/b``    face pair on the subject's right (azimuth −40°)
``mono``              frontal monocular tracking camera (default 640×480)
====================  ================================================================

In each stereo pair ``a`` is the left camera and ``b`` the right one as seen
from behind the cameras (``a`` has the smaller camera-x), both converge on the
target. All cameras are distortion-free.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from liplab.camera import PinholeCamera
from liplab.errors import InputError
from liplab.io_utils import atomic_path

STUDIO_CAMERAS: tuple[str, ...] = (
    "lips_upper_a", "lips_upper_b", "lips_lower_a", "lips_lower_b",
    "face_front_a", "face_front_b", "face_left_a", "face_left_b", "face_right_a", "face_right_b",
    "mono",
)
STEREO_PAIRS: tuple[tuple[str, str], ...] = tuple(
    (f"{p}_a", f"{p}_b") for p in ("lips_upper", "lips_lower", "face_front", "face_left", "face_right"))

# Sensor models (linear-light noise and optics blur in pixels) for shade(..., **SENSORS[kind]).
SENSORS: dict[str, dict[str, float]] = {
    "studio": dict(noise_sigma=0.004, shot_scale=0.0015, blur_sigma=0.5),
    "phone": dict(noise_sigma=0.012, shot_scale=0.008, blur_sigma=0.8),
}


def _check_target(target) -> np.ndarray:
    t = np.asarray(target, dtype=np.float64).reshape(-1)
    if t.size != 3 or not np.all(np.isfinite(t)):
        raise InputError(f"camera target must be 3 finite coordinates (cm), got {np.asarray(target).tolist()}")
    return t


def _check_size(size, what: str) -> tuple[int, int]:
    try:
        w, h = (int(s) for s in size)
    except (TypeError, ValueError):
        raise InputError(f"{what} must be (width, height), got {size!r}") from None
    if w < 8 or h < 8 or w > 16384 or h > 16384:
        raise InputError(f"{what} must be between 8 and 16384 pixels per side, got {w}x{h}")
    return w, h


def _direction(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """Unit vector from the target toward a camera; azimuth 0 = +Z (in front), +90 = +X (subject's left)."""
    az, el = np.deg2rad(azimuth_deg), np.deg2rad(elevation_deg)
    return np.array([np.cos(el) * np.sin(az), np.sin(el), np.cos(el) * np.cos(az)])


def _focal_for_field(field_cm: float, distance: float, pixels: int) -> float:
    """Focal length (px) so that ``field_cm`` at ``distance`` spans ``pixels``."""
    return pixels * distance / field_cm


def _stereo_pair(name: str, target, distance, azimuth, elevation, baseline, field_cm, size):
    w, h = size
    centre = target + distance * _direction(azimuth, elevation)
    mid = PinholeCamera.look_at(centre, target, fx=1.0, width=w, height=h)
    right = mid.R[0]  # camera x axis in world
    f = _focal_for_field(field_cm, distance, h)
    cams = {}
    for suffix, sign in (("a", -1.0), ("b", 1.0)):
        eye = centre + sign * 0.5 * baseline * right
        cams[f"{name}_{suffix}"] = PinholeCamera.look_at(eye, target, fx=f, width=w, height=h,
                                                         name=f"{name}_{suffix}")
    return cams


def studio_rig(target, *, distance: float = 60.0, mono_size=(640, 480), size=(640, 480),
               face_target=None, lips_field_cm: float = 9.0, face_field_cm: float = 30.0,
               mono_field_cm: float = 28.0) -> dict[str, PinholeCamera]:
    """The 10 studio cameras plus ``mono`` (see the module docstring for names and placement).

    Args:
        target: (3,) cm, the point the lip cameras (and by default all cameras) look at: the mouth.
        distance: cm from the target to every camera centre.
        mono_size: (width, height) of the monocular tracking camera.
        size: (width, height) of the ten studio cameras.
        face_target: (3,) cm, look-at point of the face pairs and ``mono`` (default ``target``).
        lips_field_cm, face_field_cm, mono_field_cm: vertical extent (cm) imaged at the target
            distance by the lip cameras, the face cameras and ``mono`` (sets their focal lengths).
    Returns:
        dict name → PinholeCamera, in the order of :data:`STUDIO_CAMERAS`.
    """
    target = _check_target(target)
    face_target = target if face_target is None else _check_target(face_target)
    size = _check_size(size, "studio camera size")
    mono_size = _check_size(mono_size, "mono camera size")
    for nm, val in (("distance", distance), ("lips_field_cm", lips_field_cm), ("face_field_cm", face_field_cm),
                    ("mono_field_cm", mono_field_cm)):
        if not (np.isfinite(val) and val > 0):
            raise InputError(f"studio_rig: {nm} must be positive, got {val}")
    d = float(distance)
    cams: dict[str, PinholeCamera] = {}
    # Lip close-ups converge ~8° per pair, face pairs ~12°: typical of passive multi-view face rigs.
    cams.update(_stereo_pair("lips_upper", target, d, 0.0, 25.0, 0.14 * d, lips_field_cm, size))
    cams.update(_stereo_pair("lips_lower", target, d, 0.0, -20.0, 0.14 * d, lips_field_cm, size))
    cams.update(_stereo_pair("face_front", face_target, d, 0.0, 0.0, 0.2 * d, face_field_cm, size))
    cams.update(_stereo_pair("face_left", face_target, d, 40.0, 5.0, 0.2 * d, face_field_cm, size))
    cams.update(_stereo_pair("face_right", face_target, d, -40.0, 5.0, 0.2 * d, face_field_cm, size))
    mw, mh = mono_size
    eye = face_target + d * _direction(0.0, 0.0)
    cams["mono"] = PinholeCamera.look_at(eye, face_target, fx=_focal_for_field(mono_field_cm, d, mh),
                                         width=mw, height=mh, name="mono")
    return {k: cams[k] for k in STUDIO_CAMERAS}


def phone_camera(target, rng: np.random.Generator, *, size=(480, 360), distance: float | None = None,
                 hfov_deg: float = 58.0, name: str = "phone") -> PinholeCamera:
    """A handheld phone camera filming the face outdoors.

    Wider field of view than the studio (``hfov_deg`` horizontal, ±5 % per draw), lower resolution,
    a principal point a little off-centre, and a handheld pose: distance 26–34 cm (unless given),
    azimuth ±10°, elevation −4…+8°, roll ±4°, aim off the target by up to ±1.5 cm.
    """
    target = _check_target(target)
    w, h = _check_size(size, "phone camera size")
    if rng is None:
        raise InputError("phone_camera needs a random generator (np.random.default_rng(seed))")
    if not (np.isfinite(hfov_deg) and 10 < hfov_deg < 150):
        raise InputError(f"phone_camera: hfov_deg = {hfov_deg} is outside (10, 150)")
    d = float(rng.uniform(26.0, 34.0)) if distance is None else float(distance)
    if not (np.isfinite(d) and d > 0):
        raise InputError(f"phone_camera: distance must be positive, got {distance}")
    az, el, roll = rng.uniform(-10, 10), rng.uniform(-4, 8), rng.uniform(-4, 4)
    aim = target + rng.uniform(-1.5, 1.5, 3) * np.array([1.0, 1.0, 0.3])
    hfov = np.deg2rad(hfov_deg) * rng.uniform(0.95, 1.05)
    fx = 0.5 * w / np.tan(0.5 * hfov)
    fy = fx * rng.uniform(0.998, 1.002)
    cx = 0.5 * w + rng.uniform(-0.02, 0.02) * w
    cy = 0.5 * h + rng.uniform(-0.02, 0.02) * h
    eye = target + d * _direction(az, el)
    cam = PinholeCamera.look_at(eye, aim, fx=fx, fy=fy, cx=cx, cy=cy, width=w, height=h, name=name)
    c, s = np.cos(np.deg2rad(roll)), np.sin(np.deg2rad(roll))
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])  # roll about the optical axis
    R = Rz @ cam.R
    return PinholeCamera(K=cam.K, R=R, t=-R @ eye, width=w, height=h, name=name)


def handheld_track(camera: PinholeCamera, n_frames: int, rng: np.random.Generator, *,
                   rot_deg: float = 1.5, trans_cm: float = 0.8, smoothness: float = 8.0) -> list[PinholeCamera]:
    """Per-frame cameras shaking smoothly around ``camera`` (handheld footage).

    Rotation (degrees, about the camera centre) and translation (cm) offsets are smoothed noise with
    correlation length ``smoothness`` frames, zero mean and the given RMS amplitude per axis.
    """
    from scipy.ndimage import gaussian_filter1d

    n = int(n_frames)
    if n < 1:
        raise InputError(f"handheld_track: n_frames must be >= 1, got {n_frames}")
    noise = rng.standard_normal((n + 64, 6))
    sm = gaussian_filter1d(noise, max(smoothness, 1e-3), axis=0, mode="nearest")[32:32 + n]
    if n > 1:  # zero-mean, unit RMS per axis: the base camera is the average pose
        sm -= sm.mean(axis=0, keepdims=True)
        sm /= np.maximum(sm.std(axis=0, keepdims=True), 1e-9)
    out = []
    C = camera.center
    for i in range(n):
        rv = np.deg2rad(rot_deg) * sm[i, :3]
        ang = np.linalg.norm(rv)
        if ang > 0:
            k = rv / ang
            Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
            dR = np.eye(3) + np.sin(ang) * Kx + (1 - np.cos(ang)) * Kx @ Kx
        else:
            dR = np.eye(3)
        R = dR @ camera.R
        Ci = C + trans_cm * sm[i, 3:]
        out.append(PinholeCamera(K=camera.K, R=R, t=-R @ Ci, width=camera.width, height=camera.height,
                                 dist=camera.dist, name=camera.name))
    return out


def contact_sheet(images: list[np.ndarray], titles: list[str], path, *, cols: int = 4,
                  tile_inches: float = 3.2, dpi: int = 110, overwrite: bool = True) -> Path:
    """Write a grid of images with titles as a PNG (matplotlib, atomic); return the path."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    images = list(images)
    titles = list(titles)
    if not images:
        raise InputError("contact_sheet: no images given")
    if len(titles) != len(images):
        raise InputError(f"contact_sheet: {len(images)} images but {len(titles)} titles")
    if cols < 1:
        raise InputError(f"contact_sheet: cols must be >= 1, got {cols}")
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise InputError(f"contact_sheet: {path} must end in .png")
    cols = min(cols, len(images))
    rows = int(np.ceil(len(images) / cols))
    aspects = [im.shape[0] / max(im.shape[1], 1) for im in images]
    fig = Figure(figsize=(tile_inches * cols, tile_inches * max(aspects) * rows + 0.3 * rows))
    for i, (im, title) in enumerate(zip(images, titles)):
        im = np.asarray(im)
        if im.ndim not in (2, 3) or (im.ndim == 3 and im.shape[2] not in (3, 4)):
            raise InputError(f"contact_sheet: image {i} ({title}) has shape {im.shape}, expected (H,W) or (H,W,3)")
        ax = fig.add_subplot(rows, cols, i + 1)
        ax.imshow(im, cmap="gray" if im.ndim == 2 else None, interpolation="nearest")
        ax.set_title(str(title), fontsize=8)
        ax.set_axis_off()
    fig.tight_layout()
    with atomic_path(path, overwrite=overwrite) as tmp:
        fig.savefig(os.fspath(tmp), dpi=dpi, format="png")
    return path
