"""Pluggable sources of the 68 iBUG landmarks the tracker fits to.

A source turns a take and a camera name into ``(F, 68, 2)`` float64 pixel positions (x right,
y down, pixel centres at +0.5 as in :class:`liplab.camera.PinholeCamera`); a frame where no face
was found is a row of NaN (the tracker marks it untracked).

* ``synthetic`` (alias ``stored``, the default): the landmarks stored in the take at
  ``/Take/Capture/Cameras/<cam>.liplab:landmarks`` — the synthetic world's detector emulation, or
  any detector's output a user imported.
* ``dlib``: dlib's HOG face detector + 68-point shape predictor run on the camera's frames. Needs
  the optional extra ``pip install -e '.[dlib]'`` (``dlib-bin`` and ``face-recognition-models``,
  which ships the predictor file).

Register another detector with :func:`register_source`.
"""

from __future__ import annotations

from typing import Callable, Protocol

import numpy as np

from liplab.errors import InputError
from liplab.face_model import N_LANDMARKS

__all__ = ["LandmarkSource", "StoredLandmarks", "DlibLandmarks", "get_source", "register_source", "source_names",
           "dlib_available"]


class LandmarkSource(Protocol):
    """What the tracker needs from a landmark detector."""

    name: str

    def landmarks(self, take, camera: str) -> np.ndarray:
        """(F, 68, 2) float64 pixel landmarks of every frame of ``take`` seen by ``camera`` (NaN rows: no face)."""


def _check(lm: np.ndarray, what: str) -> np.ndarray:
    lm = np.asarray(lm, dtype=np.float64)
    if lm.ndim != 3 or lm.shape[1:] != (N_LANDMARKS, 2):
        raise InputError(f"{what}: landmarks must have shape (frames, {N_LANDMARKS}, 2), got {lm.shape}")
    if np.isinf(lm).any():
        raise InputError(f"{what}: landmarks contain Inf values")
    return lm


class StoredLandmarks:
    """Landmarks stored in the take (``Capture/Cameras/<cam>`` per-frame array ``landmarks``)."""

    name = "synthetic"

    def __init__(self, attribute: str = "landmarks"):
        self.attribute = attribute

    def landmarks(self, take, camera: str) -> np.ndarray:
        prim = f"Capture/Cameras/{camera}"
        if self.attribute not in take.frame_data(prim):
            raise InputError(f"take {take.name} has no stored landmarks for camera {camera} "
                             f"(/Take/{prim}.liplab:{self.attribute}); detect them with --landmarks dlib")
        return _check(take.read_frame_data(prim, self.attribute), f"take {take.name} camera {camera}")


def dlib_available() -> bool:
    """True when the optional dlib extra (dlib + the 68-point predictor file) is installed."""
    try:
        import dlib  # noqa: F401
        import face_recognition_models  # noqa: F401
    except ImportError:
        return False
    return True


_DLIB_CACHE: dict[str, tuple] = {}


class DlibLandmarks:
    """dlib's frontal face detector and 68-point shape predictor (iBUG 300-W convention).

    Args:
        predictor: path of ``shape_predictor_68_face_landmarks.dat`` (default: the file shipped by
            ``face-recognition-models``).
        upsample: times the detector upsamples the image (finds smaller faces, slower).
    """

    name = "dlib"

    def __init__(self, predictor: str | None = None, upsample: int = 1):
        import warnings

        try:
            import dlib
        except ImportError:
            raise InputError("the dlib landmark detector needs the optional extra: pip install -e '.[dlib]' "
                             "(dlib-bin and face-recognition-models)") from None
        if predictor is None:
            try:
                with warnings.catch_warnings():    # the package imports pkg_resources (deprecated)
                    warnings.simplefilter("ignore")
                    import face_recognition_models
            except ImportError:
                raise InputError("dlib's 68-point predictor comes with face-recognition-models: "
                                 "pip install -e '.[dlib]'") from None
            predictor = face_recognition_models.pose_predictor_model_location()
        key = str(predictor)
        if key not in _DLIB_CACHE:     # loading the 100 MB predictor takes seconds: once per process
            try:
                _DLIB_CACHE[key] = (dlib.get_frontal_face_detector(), dlib.shape_predictor(key))
            except RuntimeError as err:
                raise InputError(f"cannot load the dlib shape predictor {predictor}: {err}") from None
        self._detector, self._predictor = _DLIB_CACHE[key]
        self.upsample = int(upsample)

    def detect(self, image: np.ndarray) -> np.ndarray:
        """(68, 2) landmarks of the largest face in an RGB/grey uint8 image; NaN when there is none."""
        import dlib

        img = np.ascontiguousarray(image)
        if img.dtype != np.uint8 or img.ndim not in (2, 3):
            raise InputError(f"dlib needs a uint8 (H, W) or (H, W, 3) image, got {img.dtype} {img.shape}")
        faces = self._detector(img, self.upsample)
        if len(faces) == 0:
            return np.full((N_LANDMARKS, 2), np.nan)
        box = max(faces, key=lambda r: r.width() * r.height())
        shape = self._predictor(img, dlib.rectangle(box.left(), box.top(), box.right(), box.bottom()))
        # dlib returns integer pixel indices; liplab's pixel centres sit at +0.5
        return np.array([[shape.part(i).x + 0.5, shape.part(i).y + 0.5] for i in range(N_LANDMARKS)], float)

    def landmarks(self, take, camera: str) -> np.ndarray:
        from liplab.dataset.images import read_image
        from liplab.log import progress

        if "frame" not in take.asset_kinds(camera):
            raise InputError(f"take {take.name}: camera {camera} has no frames to detect landmarks in")
        paths = take.assets(camera, "frame")
        out = np.empty((len(paths), N_LANDMARKS, 2))
        for f, p in enumerate(progress(paths, desc=f"dlib {take.name}", total=len(paths))):
            out[f] = self.detect(read_image(p))
        return out


_SOURCES: dict[str, Callable[..., LandmarkSource]] = {
    "synthetic": StoredLandmarks,
    "stored": StoredLandmarks,
    "dlib": DlibLandmarks,
}


def register_source(name: str, factory: Callable[..., LandmarkSource]) -> None:
    """Make ``factory(**options)`` available as landmark source ``name`` (e.g. ``--landmarks name``)."""
    _SOURCES[str(name)] = factory


def source_names() -> list[str]:
    return list(_SOURCES)


def get_source(name: str | LandmarkSource, **options) -> LandmarkSource:
    """The landmark source called ``name`` (an instance is returned as is)."""
    if not isinstance(name, str):
        return name
    if name not in _SOURCES:
        raise InputError(f"unknown landmark source {name!r}: use one of {', '.join(_SOURCES)}")
    return _SOURCES[name](**options)
