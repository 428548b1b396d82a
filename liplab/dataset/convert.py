"""Import users' capture data into a liplab dataset, and export take meshes back out.

Every import reads and checks *all* of its input before touching the dataset,
then writes one take file atomically. Rules for an existing take:

* new take name: a new take is created;
* existing take, ``add=True``: the data is added to it (data of the same kind
  that is already there, e.g. the same mesh or camera, needs ``overwrite``);
* existing take, ``overwrite=True`` without ``add``: the take is replaced by a
  new one holding only this data;
* otherwise: InputError, nothing is written.

Per-frame images go to a folder no take references yet (``frames/<cam>/<take>``,
or ``<take>-2``, ``-3``... when that exists); the take switches to them
atomically on save and the folder it referenced before is removed only
afterwards, so an interrupted conversion leaves the previous take and its
frames intact.

Concurrent conversions into one take are serialized by the take's writer lock
(:func:`writing_take`): each reads the take only once the other has written it,
so neither update is lost.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from liplab.dataset.take import ASSET_DIRS, Take, check_areas, mesh_path, pose_problem
from liplab.dataset.usd import Dataset, natural_key
from liplab.errors import InputError
from liplab.io_utils import atomic_path, check_writable_folder, path_lock
from liplab.log import log, progress

DEFAULT_FPS = 30.0
UNIT_SCALE = {"mm": 0.1, "cm": 1.0, "dm": 10.0, "m": 100.0}  # file unit -> cm (liplab's unit)
UNITS = tuple(UNIT_SCALE)


@dataclass
class Summary:
    """What a conversion wrote (printed by the CLI)."""

    take_path: Path | None = None
    lines: list[str] = field(default_factory=list)

    def add(self, line: str) -> None:
        self.lines.append(line)


# ---------------------------------------------------------------------- take selection
def open_dataset(root: str | os.PathLike, *, create: bool = True) -> Dataset:
    """Open the dataset at ``root``; create it when the folder is missing or empty and ``create``."""
    root = Path(root)
    if (root / "dataset.usda").is_file():
        return Dataset.open(root)
    if create and (not root.exists() or (root.is_dir() and not any(root.iterdir()))):
        log(f"creating dataset {root}")
        return Dataset.create(root)
    return Dataset.open(root)  # raises a clear InputError


def target_take(dataset: str | os.PathLike, subject: str, take: str, *, fps: float | None = None,
                start: int | None = None, add: bool = False, overwrite: bool = False,
                create: bool = True) -> tuple[Take | None, Take | None]:
    """(take to write into, previous take or None) following the module's rules.

    With ``create=False`` only the rules are checked (nothing is written; the first item is the existing
    take when adding, else None). Otherwise a missing dataset, subject or take is created.
    """
    from liplab.dataset._layer import check_file_name, check_take_name

    check_file_name(subject, "subject name")
    check_take_name(take)
    root = Path(dataset)
    if root.exists() and not (root / "dataset.usda").is_file() and (not root.is_dir() or any(root.iterdir())):
        Dataset.open(root)  # raises: not a liplab dataset
    path = root / subject / f"{take}.usdc"
    previous = None
    if path.exists():
        previous = Take.open(path)
        if add:
            if fps is not None and abs(previous.fps - fps) > 1e-9:
                raise InputError(f"take {take} has {previous.fps:g} fps; --fps {fps:g} disagrees")
            if start is not None and start != previous.start:
                raise InputError(f"take {take} starts at frame {previous.start}; --start {start} disagrees")
            return previous, previous
        if not overwrite:
            raise InputError(f"take {path} already exists (use --add to add data to it, or --overwrite to "
                             f"replace the whole take)")
    if not create:
        return None, previous
    ds = open_dataset(root)
    subj = ds.subject(subject) if subject in ds.subjects() else ds.add_subject(subject)
    new = subj.create_take(take, fps=DEFAULT_FPS if fps is None else fps, start=0 if start is None else start,
                           overwrite=True)
    return new, previous


@contextlib.contextmanager
def writing_take(dataset, subject: str, take: str):
    """Hold the take's writer lock (:func:`liplab.dataset.take.take_lock`) for a whole conversion: from
    reading the take (the rules, the frame counts) to renaming the new file into place. A second
    conversion into the same take waits and then adds to the first one's result; none is lost.

    A take that does not exist yet is not locked here (its creation is, in ``Take.save``): two
    conversions creating one take at once end with the second refused, nothing lost.
    """
    from liplab.dataset._layer import check_file_name, check_take_name

    check_file_name(subject, "subject name")
    check_take_name(take)
    path = Path(dataset) / subject / f"{take}.usdc"
    if not path.is_file():
        yield
        return
    with path_lock(path, on_wait=lambda: log(f"waiting for another liplab process writing {path}")):
        yield


def check_dataset_writable(dataset, subject: str, *extra: Path) -> None:
    """Before reading a large input: the folders this conversion will write to can be written (the
    nearest existing one of the subject folder, and of each of ``extra``)."""
    for target in (Path(dataset) / subject, *extra):
        folder = target
        while not folder.exists() and folder != folder.parent:
            folder = folder.parent
        if folder.is_dir():
            check_writable_folder(folder, "dataset folder")


def existing_take(dataset, subject: str, take: str, **rules) -> Take | None:
    """Check the take rules before reading a (possibly large) input, writing nothing: a refused
    conversion fails fast and leaves no trace. Returns the take that will be added to, if any."""
    return target_take(dataset, subject, take, create=False, **rules)[0]


def _check_frames(take: Take, frames: int, what: str, replacing: list[str] = ()) -> None:
    """Frame count of new data against the take's other series (before anything is written)."""
    from pxr import Sdf

    n = max((c for _, c in take._series(exclude=[Sdf.Path(p) for p in replacing])), default=0)
    if n and frames != n:
        raise InputError(f"{what} has {frames} frames but take {take.name} has {n}; frame counts must match")


# ---------------------------------------------------------------------- meshes
def _one_writer(convert):
    """Run a conversion under its take's writer lock (:func:`writing_take`); then, when ``role`` or
    ``condition`` is given, record them in the dataset manifest (:mod:`liplab.dataset.manifest`).

    Both are checked before anything is read or written. The manifest is written after the take: a
    conversion killed in between leaves the take with its derived role (what a dataset without a
    manifest has), never a manifest naming a take that does not exist.
    """
    import functools

    from liplab.dataset import manifest as mf

    @functools.wraps(convert)
    def wrapper(source, *, dataset, subject: str, take: str, role: str | None = None,
                condition: str | None = None, **kwargs):
        if role is not None:
            mf.check_role(role)
        mf.check_condition(condition)
        with writing_take(dataset, subject, take):
            summary = convert(source, dataset=dataset, subject=subject, take=take, **kwargs)
        if role is not None or condition is not None:
            m = mf.update_take(Dataset.open(dataset), subject, take, role=role, condition=condition)
            e = m.takes[(subject, take)]
            summary.add(f"manifest: take {subject}/{take} has role {e.role}"
                        + (f", condition {e.condition}" if e.condition else "")
                        + f" ({Path(dataset) / 'dataset.usda'})")
        return summary

    return wrapper


@_one_writer
def convert_meshes(folder: str | os.PathLike, *, dataset, subject: str, take: str, which: str = "GroundTruth",
                   fps: float | None = None, start: int | None = None, add: bool = False,
                   overwrite: bool = False, units: str = "cm", triangulate: bool = True) -> Summary:
    """A folder of per-frame OBJ/PLY meshes of one topology -> mesh ``which`` of a take."""
    from liplab.dataset.meshio import read_mesh_sequence

    mesh_path(which)
    scale = _unit_scale(units)
    rules = dict(fps=fps, start=start, add=add, overwrite=overwrite)
    existing = existing_take(dataset, subject, take, **rules)
    if existing is not None:
        _refuse_existing_mesh(existing, which, overwrite)
    check_dataset_writable(dataset, subject)
    points, faces, uv, files = read_mesh_sequence(folder, triangulate=triangulate)
    if scale != 1.0:
        points *= np.float32(scale)
    from liplab.dataset.take import check_faces

    check_faces(faces, points.shape[1], str(folder), manifold=True)
    check_areas(points[0], faces, f"{folder} (frame 0, {files[0].name})")
    if existing is not None:
        _check_frames(existing, len(points), f"{folder}", replacing=_mesh_attrs(which))
    t, _ = target_take(dataset, subject, take, **rules)
    _drop_mesh(t, which)
    t.write_mesh(which, points, faces, uv=uv, overwrite=True)
    t.save()
    s = Summary(t.path)
    s.add(f"wrote {which}: {len(files)} frames x {points.shape[1]} vertices, {len(faces)} triangles "
          f"from {Path(folder)} into {t.path} ({t.fps:g} fps, frames {t.start}..{t.end})")
    return s


@_one_writer
def convert_npz(file: str | os.PathLike, *, dataset, subject: str, take: str, which: str = "GroundTruth",
                fps: float | None = None, start: int | None = None, add: bool = False,
                overwrite: bool = False, units: str = "cm") -> Summary:
    """NPZ with ``points`` (F, V, 3) and ``faces`` (T, 3) (optional ``uv``; for tracker meshes optional
    ``pose`` (F, 4, 4) and ``weights`` (F, K)) -> mesh ``which`` of a take."""
    mesh_path(which)
    scale = _unit_scale(units)
    rules = dict(fps=fps, start=start, add=add, overwrite=overwrite)
    existing = existing_take(dataset, subject, take, **rules)
    if existing is not None:
        _refuse_existing_mesh(existing, which, overwrite)
    check_dataset_writable(dataset, subject)
    arrays = load_npz(file, required=("points", "faces"))
    points = np.asarray(arrays["points"])
    if points.ndim != 3 or points.shape[-1] != 3:
        raise InputError(f"{file}: 'points' must have shape (frames, V, 3), got {points.shape}")
    if not np.issubdtype(points.dtype, np.number):
        raise InputError(f"{file}: 'points' must be numeric")
    if points.shape[0] == 0 or points.shape[1] == 0:
        raise InputError(f"{file}: 'points' has no frames or no vertices, shape {points.shape}")
    points = points.astype(np.float32) * np.float32(scale)
    if not np.isfinite(points).all():
        bad = int(np.flatnonzero(~np.isfinite(points).all(axis=(1, 2)))[0])
        raise InputError(f"{file}: frame {bad} has NaN or Inf coordinates")
    from liplab.dataset.take import check_faces

    faces = check_faces(arrays["faces"], points.shape[1], str(file), manifold=True)
    check_areas(points[0], faces, f"{file} (frame 0)")
    extra = _frame_arrays(file, arrays, len(points))
    if existing is not None:
        _check_frames(existing, len(points), f"{file}", replacing=_mesh_attrs(which))
    t, _ = target_take(dataset, subject, take, **rules)
    _drop_mesh(t, which)
    t.write_mesh(which, points, faces, uv=arrays.get("uv"), overwrite=True)
    s = Summary(t.path)
    s.add(f"wrote {which}: {points.shape[0]} frames x {points.shape[1]} vertices, {len(faces)} "
          f"triangles from {file} into {t.path}")
    for key, values in extra.items():
        prim = str(mesh_path(which))[len("/Take/"):]
        t.write_frame_data(prim, key, values)
        s.add(f"wrote {which} {key} {tuple(values.shape)}")
    t.save()
    return s


def _frame_arrays(file, arrays: dict, F: int) -> dict[str, np.ndarray]:
    """The optional per-frame ``pose`` (F, 4, 4) similarity transforms and ``weights`` (F, K) of an NPZ,
    checked: a malformed pose would pass every later stage until the correction inverts it."""
    out = {}
    if "pose" in arrays:
        problem = pose_problem(arrays["pose"])
        if problem:
            raise InputError(f"{file}: 'pose' {problem}")
        pose = np.asarray(arrays["pose"], dtype=np.float64)  # float64 (F, 4, 4): stored as USD matrices
        if len(pose) != F:
            raise InputError(f"{file}: 'pose' has {len(pose)} frames but 'points' has {F}")
        out["pose"] = pose
    if "weights" in arrays:
        w = np.asarray(arrays["weights"])
        if w.ndim != 2 or not np.issubdtype(w.dtype, np.number) or np.issubdtype(w.dtype, np.complexfloating):
            raise InputError(f"{file}: 'weights' must be a numeric (frames, K) array, got {w.dtype} {w.shape}")
        if len(w) != F:
            raise InputError(f"{file}: 'weights' has {len(w)} frames but 'points' has {F}")
        if not np.isfinite(w).all():
            raise InputError(f"{file}: 'weights' frame {int(np.flatnonzero(~np.isfinite(w).all(axis=1))[0])} "
                             f"has NaN or Inf values")
        out["weights"] = w.astype(np.float32)
    return out


def load_npz(file: str | os.PathLike, required: tuple[str, ...] = ()) -> dict[str, np.ndarray]:
    from liplab.modelio import read_npz

    file = Path(file)
    arrays = read_npz(file, "NPZ file")
    missing = [k for k in required if k not in arrays]
    if missing:
        raise InputError(f"{file}: missing array(s) {', '.join(missing)} (has: {', '.join(arrays) or 'none'})")
    return arrays


def _mesh_attrs(which: str) -> list[str]:
    p = str(mesh_path(which))
    return [f"{p}.points", f"{p}.extent"]


def _drop_mesh(t: Take, which: str) -> None:
    """Remove a mesh being replaced with everything stored on it: the per-frame pose, weights, landmarks
    and tracking status of a previous tracker describe the old mesh, not the imported one (an imported
    Coarse mesh is then adopted by `liplab track`)."""
    if which in t.meshes():
        t.stage.RemovePrim(mesh_path(which))


def _refuse_existing_mesh(t: Take, which: str, overwrite: bool) -> None:
    if which in t.meshes() and not overwrite:
        raise InputError(f"take {t.name} already has a {which} mesh (use --overwrite to replace it)")


def _unit_scale(units: str) -> float:
    if units not in UNIT_SCALE:
        raise InputError(f"unknown units {units!r}: use {', '.join(UNITS)}")
    return UNIT_SCALE[units]


unit_scale = _unit_scale


# ---------------------------------------------------------------------- images
def list_images(folder: Path) -> list[Path]:
    from liplab.dataset.images import IMAGE_SUFFIXES

    files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES
             and not p.name.startswith(".")]
    if not files:
        raise InputError(f"no image files ({', '.join(IMAGE_SUFFIXES)}) in {folder}")
    return sorted(files, key=lambda p: natural_key(p.name))


def camera_folders(source: Path, camera: str | None) -> list[tuple[str, Path]]:
    """The (camera, images) pairs an image import reads: ``source`` itself for ``camera`` (a video or a
    folder of images), or, without ``camera``, every sub-folder of ``source`` (one per camera, named
    after it: ``frames/<camera>/*.png``). InputError for a folder that is neither, or both."""
    from liplab.dataset.images import IMAGE_SUFFIXES

    if source.is_file():
        if camera is None:
            raise InputError(f"{source} is a video: give --camera NAME (the camera that filmed it)")
        return [(camera, source)]
    entries = [p for p in source.iterdir() if not p.name.startswith(".")]
    images = [p for p in entries if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES]
    dirs = sorted((p for p in entries if p.is_dir()), key=lambda p: natural_key(p.name))
    if camera is not None:
        if images or not dirs:
            return [(camera, source)]  # a folder of images (any sub-folders are not frames)
        raise InputError(f"{source} holds one sub-folder per camera ({_names(dirs)}): leave out --camera to import "
                         f"them all, or give one camera's folder (e.g. {dirs[0]})")
    if images and dirs:
        raise InputError(f"{source} holds both image files and sub-folders ({_names(dirs)}): give a folder of one "
                         f"camera's images with --camera, or a folder of one sub-folder of images per camera")
    if images:
        raise InputError(f"{source} is a folder of images: give --camera NAME (or a folder of one sub-folder per "
                         f"camera, each named after its camera)")
    if not dirs:
        raise InputError(f"no image files ({', '.join(IMAGE_SUFFIXES)}) or camera sub-folders in {source}")
    return [(d.name, d) for d in dirs]


def _names(paths, n: int = 6) -> str:
    names = [p.name for p in paths]
    return ", ".join(names[:n]) + (f" and {len(names) - n} more" if len(names) > n else "")


@_one_writer
def convert_images(source: str | os.PathLike, *, camera: str | None, dataset, subject: str, take: str,
                   kind: str = "frame", fps: float | None = None, start: int | None = None, add: bool = False,
                   overwrite: bool = False, tattooed: bool = False) -> Summary:
    """A folder of images or a video file -> per-frame ``kind`` assets of ``camera`` in a take; or, with
    ``camera`` None, a folder of one sub-folder of images per camera -> every camera at once
    (:func:`camera_folders`; the same take and frames as one import per camera).

    Frames are stored as PNG in a fresh folder ``<subject>/frames/<camera>/<take>[-N]``; PNG inputs are
    copied byte for byte once decoded and checked. They are imported into staging folders and switched
    to with the take as one unit (:mod:`liplab.dataset.assets`), all cameras in one take save: a refused
    camera or a kill leaves the take and its old frames as they were, and only debris that the next
    import of the take (or ``liplab validate --fix``) removes.
    """
    from liplab.dataset._layer import check_identifier

    if camera is not None:
        check_identifier(camera, "camera name")
    if kind not in ("frame", "frameInpainted"):
        raise InputError(f"images can be imported as 'frame' or 'frameInpainted', not {kind!r}")
    source = Path(source)
    if not source.exists():
        raise InputError(f"image folder or video not found: {source}")
    sources = camera_folders(source, camera)
    for cam, _ in sources:
        check_identifier(cam, "camera name" if camera is not None else f"camera folder {source / cam}: camera name")
    video_fps = None
    if source.is_file():
        video_fps = _video_fps(source)
    rules = dict(fps=fps if fps is not None else (None if add else video_fps), start=start, add=add,
                 overwrite=overwrite)
    existing = existing_take(dataset, subject, take, **rules)
    replacing = [f"/Take/Capture/Cameras/{cam}.liplab:{kind}" for cam, _ in sources]
    if existing is not None and not overwrite:
        for cam, _ in sources:
            if kind in existing.asset_kinds(cam):
                raise InputError(f"take {take} already has {kind} assets for camera {cam} (use --overwrite)")
    files = {cam: list_images(path) for cam, path in sources if path.is_dir()}
    if len(files) > 1:
        (first, n0), *rest = ((cam, len(f)) for cam, f in files.items())
        for cam, n in rest:
            if n != n0:
                raise InputError(f"camera {cam} has {n} images ({source / cam}) but camera {first} has {n0}; every "
                                 f"camera of a take needs the same frame count")
    if existing is not None and files:
        n = len(next(iter(files.values())))
        what = f"{source} ({n} images)" if camera is not None else f"{source} ({len(files)} cameras x {n} images)"
        _check_frames(existing, n, what, replacing=replacing)
    check_dataset_writable(dataset, subject, *(Path(dataset) / subject / ASSET_DIRS[kind] / cam for cam, _ in sources))
    t, _ = target_take(dataset, subject, take, **rules)
    from liplab.dataset import assets

    staged, sizes = [], {}
    with contextlib.ExitStack() as stack:
        for cam, path in sources:
            folder = stack.enter_context(assets.staging(t, cam, kind))
            if cam in files:
                paths, size = _import_image_folder(files[cam], folder)
            else:
                paths, size = _import_video(path, folder)
                _check_frames(t, len(paths), f"{path} ({len(paths)} video frames)", replacing=replacing)
            if t.has_calibration(cam):
                c = t.read_camera(cam)
                if (c.width, c.height) != size:
                    raise InputError(f"{path}: images are {size[0]}x{size[1]} but camera {cam} is calibrated "
                                     f"for {c.width}x{c.height}")
            staged.append((cam, folder, [p.name for p in paths]))
            sizes[cam] = (len(paths), size)
        mark = (lambda tk: tk.write_attribute("", "tattooed", True)) if tattooed else None
        outs, removed = assets.install_many(t, kind, staged, before_save=mark)
    s = Summary(t.path)
    for (cam, _, _), out_dir in zip(staged, outs):
        n, size = sizes[cam]
        s.add(f"wrote {n} {size[0]}x{size[1]} frames of camera {cam} to {out_dir} and their paths "
              f"({kind}) into {t.path}")
    if removed:
        s.add(f"removed {len(removed)} folder(s) of frames the take no longer references")
    if tattooed:
        s.add(f"take {take} marked tattooed: `liplab inpaint` removes the lip tattoos from its frames")
    return s


def _import_image_folder(files: list[Path], out_dir: Path) -> tuple[list[Path], tuple[int, int]]:
    from liplab.dataset.images import read_image, write_image

    paths, size = [], None
    for i, f in enumerate(progress(files, desc="import images", unit="image")):
        img = read_image(f)
        this = (img.shape[1], img.shape[0])
        if size is None:
            size = this
        elif this != size:
            raise InputError(f"{f} is {this[0]}x{this[1]} but {files[0].name} is {size[0]}x{size[1]}; "
                             f"all frames of a camera must have one size")
        dst = out_dir / f"{i:06d}.png"
        if f.suffix.lower() == ".png":
            shutil.copyfile(f, dst)
        else:
            write_image(dst, img)
        paths.append(dst)
    return paths, size


def _video_fps(source: Path) -> float | None:
    import cv2

    cap = cv2.VideoCapture(str(source))
    try:
        if not cap.isOpened():
            raise InputError(f"video {source} cannot be opened or decoded")
        fps = cap.get(cv2.CAP_PROP_FPS)
    finally:
        cap.release()
    return float(fps) if fps and np.isfinite(fps) and 0 < fps < 1000 else None


def _import_video(source: Path, out_dir: Path) -> tuple[list[Path], tuple[int, int]]:
    import cv2

    from liplab.dataset.images import write_image

    cap = cv2.VideoCapture(str(source))
    if not cap.isOpened():
        raise InputError(f"video {source} cannot be opened or decoded")
    total = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) or None
    paths, size = [], None
    try:
        bar = progress(iter(int, 1), desc="decode video", total=total)
        for _ in bar:
            ok, bgr = cap.read()
            if not ok:
                break
            this = (bgr.shape[1], bgr.shape[0])
            if size is None:
                size = this
            elif this != size:
                raise InputError(f"{source}: frame {len(paths)} is {this[0]}x{this[1]}, earlier frames {size}")
            dst = out_dir / f"{len(paths):06d}.png"
            write_image(dst, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
            paths.append(dst)
    finally:
        cap.release()
    if not paths:
        raise InputError(f"video {source} has no decodable frames")
    if total and len(paths) < total - 1:
        raise InputError(f"video {source}: decoding stopped at frame {len(paths)} of {total} (corrupt video?)")
    return paths, size


# ---------------------------------------------------------------------- cameras
PIXEL_CENTRES = ("opencv", "liplab")
# Aliases of each camera parameter: liplab's own JSON/YAML names first, then OpenCV's calibration
# samples (calibration.cpp writes camera_matrix / distortion_coefficients / image_width), stereo and
# ROS camera_info spellings.
CAMERA_KEYS = {
    "K": ("K", "camera_matrix", "cameraMatrix", "intrinsics", "M"),
    "dist": ("dist", "distortion_coefficients", "dist_coeffs", "distCoeffs", "D"),
    "R": ("R", "rotation_matrix"),
    "rvec": ("rvec", "rotation_vector"),
    "t": ("t", "tvec", "T", "translation", "translation_vector"),
    "width": ("width", "image_width"),
    "height": ("height", "image_height"),
    "image_size": ("image_size", "imageSize"),
}


def _numbers(value, what: str) -> np.ndarray:
    """``value`` (a number, nested lists of numbers, or an OpenCV/ROS matrix ``{rows, cols, data}``) as
    float64; InputError naming ``what`` otherwise."""
    if isinstance(value, dict) and "data" in value:  # ROS camera_info / FileStorage matrix as plain YAML
        data = _numbers(value["data"], what).reshape(-1)
        rows, cols = value.get("rows"), value.get("cols")
        if isinstance(rows, int) and isinstance(cols, int):
            if rows * cols != data.size:
                raise InputError(f"{what}: {rows}x{cols} matrix with {data.size} values")
            return data.reshape(rows, cols)
        return data
    if isinstance(value, np.ndarray):
        return value.astype(np.float64)

    def bad(v) -> bool:
        return isinstance(v, (str, bytes, bool, dict)) or v is None

    flat = value if isinstance(value, (list, tuple)) else [value]
    stack = list(flat)
    while stack:
        v = stack.pop()
        if isinstance(v, (list, tuple)):
            stack.extend(v)
        elif bad(v):
            raise InputError(f"{what} must be numeric, got {v!r}"[:200])
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{what} must be a number or a (nested) list of numbers of one shape") from None


def is_opencv_storage(file: Path) -> bool:
    """An OpenCV ``cv2.FileStorage`` file (``%YAML:1.0`` / ``%YAML 1.2`` header with ``!!opencv-``
    tags, or ``<opencv_storage>`` XML), which plain YAML parsers refuse."""
    try:
        head = file.read_bytes()[:4096].decode("utf-8", errors="replace")
    except OSError:
        return False
    return (head.lstrip().startswith("%YAML") or "!!opencv-" in head or "<opencv_storage>" in head
            or file.suffix.lower() == ".xml")


def read_opencv_storage(file: Path) -> dict:
    """The content of a ``cv2.FileStorage`` YAML/XML file as plain Python (matrices as numpy arrays),
    read by OpenCV itself. OpenCV's own log line about an unreadable file is silenced: the user gets
    liplab's one-line error instead."""
    import cv2

    def value(node):
        if node.isMap():
            keys = node.keys()
            if {"rows", "cols", "data"} <= set(keys):
                m = node.mat()
                if m is None:
                    raise InputError(f"{file}: matrix {keys} cannot be read")
                return np.asarray(m, dtype=np.float64)
            return {k: value(node.getNode(k)) for k in keys}
        if node.isSeq():
            return [value(node.at(i)) for i in range(node.size())]
        if node.isInt():
            return int(node.real())
        if node.isReal():
            return float(node.real())
        if node.isString():
            return node.string()
        return None

    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    try:
        try:
            fs = cv2.FileStorage(str(file), cv2.FILE_STORAGE_READ)
        except Exception as err:  # noqa: BLE001 - cv2.error (parse errors come wrapped in a SystemError)
            cause = err.__cause__ if err.__cause__ is not None else err
            msg = " ".join(str(cause).split())
            msg = msg.split("error: ", 1)[-1] if "error: " in msg else msg
            raise InputError(f"{file} is not a readable OpenCV FileStorage file ({msg[:160]})") from None
        if not fs.isOpened():
            raise InputError(f"{file} is not a readable OpenCV FileStorage file (OpenCV cannot open it)")
        try:
            root = fs.root()
            data = value(root) if root.isMap() else None
        finally:
            fs.release()
    finally:
        cv2.utils.logging.setLogLevel(level)
    if not isinstance(data, dict) or not data:
        raise InputError(f"{file}: the OpenCV FileStorage file holds no camera parameters")
    return data


def _camera_entries(data: dict, file: Path, camera: str | None) -> list[dict]:
    """The per-camera parameter mappings of a camera file's content (see :func:`read_camera_file`)."""
    def is_camera(d) -> bool:
        return isinstance(d, dict) and any(k in d for k in CAMERA_KEYS["K"] + ("fx",))

    if "cameras" in data:
        entries = data["cameras"]
    elif is_camera(data):  # one camera at the top level (OpenCV's calibration sample, ROS camera_info)
        entries = [dict(data)]
        if camera is not None:
            entries[0]["name"] = camera
        elif "name" not in data:
            entries[0]["name"] = str(data.get("camera_name") or "mono")
    else:
        entries = {k: v for k, v in data.items() if k not in ("units", "pixel_centre")}
    if isinstance(entries, dict):
        entries = [dict(v, name=v.get("name", k)) if isinstance(v, dict) else {"name": k, "_bad": True}
                   for k, v in entries.items()]
    if not isinstance(entries, list) or not entries:
        raise InputError(f"{file}: no cameras found")
    return entries


def read_camera_file(file: str | os.PathLike, *, units: str = "cm", pixel_centre: str | None = None,
                     camera: str | None = None, info: dict | None = None) -> list:
    """Cameras from a JSON, YAML or OpenCV FileStorage (YAML/XML) file (K, dist, R or rvec, t, image size).

    Accepted layouts: ``{"cameras": {name: {...}}}``, ``{"cameras": [{"name": ..., ...}]}``, a top-level
    ``{name: {...}}``, or one camera at the top level (OpenCV's ``camera_matrix``,
    ``distortion_coefficients``, ``image_width``, ``image_height``; named ``camera`` or ``mono``).
    Parameter names and their aliases: :data:`CAMERA_KEYS`; ``K`` may be given as ``fx, fy, cx, cy``;
    missing ``R``/``t`` put the camera at the world origin (x_cam = X). An optional top-level ``units``
    (mm, cm, dm, m) scales ``t`` (default: ``units`` argument).

    Pixel centres: OpenCV puts the centre of the first pixel at (0, 0), liplab at (0.5, 0.5)
    (:class:`liplab.camera.PinholeCamera`, the renderer and the landmark sources all use +0.5). With
    ``pixel_centre = "opencv"`` (the default for every camera file, which normally comes from an OpenCV
    calibration) the principal point is moved by +0.5 px on import, so a point projects onto the same
    image content in both conventions. ``pixel_centre`` (argument, else a top-level ``pixel_centre`` key
    of the file) ``"liplab"`` imports K as it is. ``info`` (a dict) receives the convention applied.
    """
    from liplab.camera import PinholeCamera

    file = Path(file)
    if not file.is_file():
        raise InputError(f"camera file not found: {file}")
    suffix = file.suffix.lower()
    if suffix not in (".json", ".yaml", ".yml", ".xml"):
        raise InputError(f"{file}: camera files must be .json, .yaml, .yml or .xml (OpenCV FileStorage)")
    if suffix != ".json" and is_opencv_storage(file):
        data = read_opencv_storage(file)
    else:
        text = file.read_text(errors="replace")
        try:
            if suffix == ".json":
                data = json.loads(text)
            else:
                import yaml

                data = yaml.safe_load(text)
        except Exception as err:  # noqa: BLE001 - json/yaml syntax errors
            raise InputError(f"{file} is not valid {suffix[1:].upper()} ({' '.join(str(err).split())[:120]})") from None
    if not isinstance(data, dict):
        raise InputError(f"{file}: expected a mapping of cameras")
    units = str(data.get("units", units))
    scale = _unit_scale(units)
    centre = pixel_centre if pixel_centre is not None else str(data.get("pixel_centre", "opencv"))
    if centre not in PIXEL_CENTRES:
        raise InputError(f"{file}: unknown pixel centre convention {centre!r}: use opencv or liplab")
    shift = 0.5 if centre == "opencv" else 0.0
    if info is not None:
        info["pixel_centre"] = centre
    entries = _camera_entries(data, file, camera)
    cams = []
    for i, e in enumerate(entries):
        if not isinstance(e, dict) or e.get("_bad"):
            raise InputError(f"{file}: camera #{i + 1} is not a mapping of parameters")
        name = str(e.get("name", f"cam{i}"))
        where = f"{file}: camera {name}"

        def find(param, _e=e):
            return next((k for k in CAMERA_KEYS[param] if k in _e), None)

        def get(key, shape=None, _e=e, _where=where):
            if key not in _e:
                raise InputError(f"{_where}: missing key {key!r}")
            arr = _numbers(_e[key], f"{_where}: {key!r}")
            if shape is not None:
                if arr.size != int(np.prod(shape)):
                    raise InputError(f"{_where}: {key!r} must have {int(np.prod(shape))} values, got {arr.size}")
                arr = arr.reshape(shape)
            return arr

        if find("K"):
            K = get(find("K"), (3, 3))
        elif all(k in e for k in ("fx", "fy", "cx", "cy")):
            fx, fy, cx, cy = (get(k, (1,))[0] for k in ("fx", "fy", "cx", "cy"))
            K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
        else:
            raise InputError(f"{where}: missing key 'K' (or camera_matrix, or fx, fy, cx, cy)")
        K = K.copy()
        K[0, 2] += shift
        K[1, 2] += shift
        if find("R"):
            R = get(find("R"), (3, 3))
        elif find("rvec"):
            import cv2

            rvec = get(find("rvec"), (3,))
            if not np.isfinite(rvec).all():
                raise InputError(f"{where}: 'rvec' has NaN or Inf values")
            R = cv2.Rodrigues(rvec)[0]
        elif find("t"):
            raise InputError(f"{where}: has a translation but no rotation (add 'R' or 'rvec')")
        else:
            R = np.eye(3)
        t = get(find("t"), (3,)) * scale if find("t") else np.zeros(3)
        if find("image_size"):
            width, height = get(find("image_size"), (2,))
        elif find("width") and find("height"):
            width, height = get(find("width"), (1,))[0], get(find("height"), (1,))[0]
        else:
            raise InputError(f"{where}: missing key 'width'/'height' (or image_width/image_height, image_size)")
        for key, v in (("width", width), ("height", height)):
            if not np.isfinite(v) or v != int(v) or not 0 < v <= 1_000_000:
                raise InputError(f"{where}: {key} must be a positive whole number of pixels, got {v:g}")
        dist = get(find("dist")) if find("dist") else np.zeros(5)
        try:
            cams.append(PinholeCamera(K=K, R=R, t=t, width=int(width), height=int(height), dist=dist.reshape(-1),
                                      name=name))
        except InputError as err:
            raise InputError(f"{file}: {err}") from None
    names = [c.name for c in cams]
    if len(set(names)) != len(names):
        raise InputError(f"{file}: duplicate camera names {names}")
    return cams


@_one_writer
def convert_cameras(file: str | os.PathLike, *, dataset, subject: str, take: str, fps: float | None = None,
                    start: int | None = None, add: bool = False, overwrite: bool = False,
                    units: str = "cm", pixel_centre: str | None = None, camera: str | None = None) -> Summary:
    """A JSON/YAML/OpenCV FileStorage camera file -> calibrated cameras of a take (:func:`read_camera_file`)."""
    from liplab.dataset._layer import check_identifier

    if pixel_centre is not None and pixel_centre not in PIXEL_CENTRES:
        raise InputError(f"unknown pixel centre convention {pixel_centre!r}: use opencv or liplab")
    if camera is not None:
        check_identifier(camera, "camera name")
    rules = dict(fps=fps, start=start, add=add, overwrite=overwrite)
    existing_take(dataset, subject, take, **rules)
    info: dict = {}
    cams = read_camera_file(file, units=units, pixel_centre=pixel_centre, camera=camera, info=info)
    for c in cams:
        check_identifier(c.name, "camera name")
    t, previous = target_take(dataset, subject, take, **rules)
    for c in cams:
        if t.has_calibration(c.name) and not overwrite:
            raise InputError(f"take {t.name} already has a calibrated camera {c.name} (use --overwrite)")
        if c.name in t.cameras() and "frame" in t.asset_kinds(c.name):
            from liplab.dataset.images import read_image

            first = t.assets(c.name, "frame")[0]
            if first.is_file():
                h, w = read_image(first).shape[:2]
                if (w, h) != (c.width, c.height):
                    raise InputError(f"{file}: camera {c.name} is {c.width}x{c.height} but its frames are {w}x{h}")
    for c in cams:
        t.write_camera(c)
    t.save()
    s = Summary(t.path)
    how = ("principal points moved by +0.5 px from OpenCV's pixel centres to liplab's"
           if info["pixel_centre"] == "opencv" else "K as given: pixel centres already at +0.5 (liplab)")
    s.add(f"wrote {len(cams)} camera(s) {', '.join(c.name for c in cams)} from {file} into {t.path} ({how})")
    return s


# ---------------------------------------------------------------------- export
def export_mesh(take: Take, which: str, out: str | os.PathLike, *, fmt: str | None = None,
                start: int | None = None, stop: int | None = None, overwrite: bool = False) -> Summary:
    """A take's mesh -> NPZ (``points``, ``faces``, ``uv``, ``fps``, ``start``) or a folder of OBJ/PLY files."""
    from liplab.dataset.meshio import write_obj, write_ply

    out = Path(out)
    if fmt is None:
        fmt = "npz" if out.suffix.lower() == ".npz" else "obj"
    if fmt not in ("npz", "obj", "ply"):
        raise InputError(f"unknown export format {fmt!r}: use npz, obj or ply")
    points = take.read_mesh(which, start, stop)
    faces = take.read_faces(which)
    first = 0 if start is None else int(start)
    s = Summary(out)
    if fmt == "npz":
        if out.suffix.lower() != ".npz":
            raise InputError(f"NPZ export needs a .npz file name, got {out}")
        if not out.parent.is_dir():
            raise InputError(f"output folder does not exist: {out.parent}")
        arrays = {"points": points, "faces": faces, "fps": np.float64(take.fps),
                  "start": np.int64(take.start + first)}
        uv = take.read_uv(which)
        if uv is not None:
            arrays["uv"] = uv
        with atomic_path(out, overwrite=overwrite) as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, **arrays)
        s.add(f"wrote {which} of take {take.name}: {len(points)} frames x {points.shape[1]} vertices to {out}")
        return s
    if out.exists() and not out.is_dir():
        raise InputError(f"{out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise InputError(f"output folder {out} is not empty (use --overwrite to replace its files)")
    out.mkdir(parents=True, exist_ok=True)
    writer = write_obj if fmt == "obj" else write_ply
    prefix = which.replace("/", "_")
    uv = take.read_uv(which)  # kept: an artist's head comes back with its texture layout
    for i in progress(range(len(points)), desc=f"write {fmt.upper()}", total=len(points)):
        frame = first + i
        writer(out / f"{prefix}_{frame:06d}.{fmt}", points[i], faces, uv=uv,
               comment=f"liplab take {take.name} {which} frame {frame} (cm)")
    s.add(f"wrote {which} of take {take.name}: {len(points)} {fmt.upper()} files ({points.shape[1]} vertices"
          f"{', with UVs' if uv is not None else ''}) to {out}")
    return s


# ---------------------------------------------------------------------- the true correspondence
def convert_correspondence(file: str | os.PathLike, *, dataset, overwrite: bool = False) -> Summary:
    """A known tracker->HQ correspondence (NPZ ``tracker_tri_on_hq`` (V,) HQ triangle ids and
    ``tracker_bary_on_hq`` (V, 3) barycentrics, the tracker model's vertex order) -> the dataset's
    ``truth/correspondence.npz``: the true-correspondence metric (evaluation only; a synthetic world
    knows it, a real capture does not)."""
    from liplab.face_model import FaceModel

    ds = Dataset.open(dataset)
    out = Path(ds.root) / "truth" / "correspondence.npz"
    if out.exists() and not overwrite:
        raise InputError(f"{out} already exists (use --overwrite to replace it)")
    arrays = load_npz(file, required=("tracker_tri_on_hq", "tracker_bary_on_hq"))
    tri, bary = np.asarray(arrays["tracker_tri_on_hq"]), np.asarray(arrays["tracker_bary_on_hq"])
    model_path = Path(ds.root) / "tracker" / "model.npz"
    if not model_path.is_file():
        raise InputError(f"{ds.root} has no tracker model yet (convert tracker-model first): the correspondence "
                         f"embeds its vertices")
    n = FaceModel.load(model_path).n_vertices
    if tri.shape != (n,) or bary.shape != (n, 3) or not np.issubdtype(tri.dtype, np.integer):
        raise InputError(f"{file}: the correspondence must embed the tracker model's {n} vertices: "
                         f"tracker_tri_on_hq (V,) integers and tracker_bary_on_hq (V, 3), got {tri.dtype} {tri.shape} "
                         f"and {bary.shape}")
    if not np.isfinite(bary).all() or tri.min() < 0 or np.abs(bary.sum(1) - 1).max() > 1e-6:
        raise InputError(f"{file}: tracker_bary_on_hq must be finite barycentrics summing to 1 and triangle ids >= 0")
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out, overwrite=True) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **{k: np.asarray(v) for k, v in arrays.items()})
    s = Summary(out)
    s.add(f"wrote the true correspondence of the {n} tracker vertices from {file} to {out} (evaluation only)")
    return s
