"""Importing per-frame 2D annotations into a take: 68 landmarks (``convert landmarks``) and lip contour
labels (``convert labels``).

**Landmarks** go where the tracker and the contour stage read them: the per-frame array
``landmarks`` of ``/Take/Capture/Cameras/<cam>`` ((F, 68, 2) float32, pixels, x right, y down,
liplab's pixel centres at +0.5; NaN for a point or frame without a detection). Formats:

* CSV (OpenFace 2.x ``FeatureExtraction`` output, or any table with the same columns): columns
  ``x_0 .. x_67`` and ``y_0 .. y_67``, one row per frame; optional ``confidence`` (a frame below
  ``--min-confidence`` gets NaN), ``success`` (0 = NaN) and ``frame`` (must count up by one);
  spaces after the commas (OpenFace writes them) are ignored;
* iBUG ``.pts`` (the 300-W format: ``version: 1``, ``n_points: 68``, ``{``, 68 ``x y`` lines, ``}``):
  a folder with one file per frame, in natural order of the names;
* NPZ: ``landmarks`` (F, 68, 2) and optionally ``confidence`` (F,) per frame or (F, 68) per point.

Pixel centres (``--pixel-centre``): ``opencv`` (the first pixel's centre at 0: OpenCV, OpenFace,
dlib, most detectors; the default for CSV and NPZ), ``one-based`` (at 1: MATLAB and the iBUG 300-W
``.pts`` annotations; the default for ``.pts``), or ``liplab`` (at 0.5, as liplab stores them).

Checks: 68 points, one row per frame of the take, and every point inside the camera's image
(``[0, W] x [0, H]`` after conversion, give or take 5% of the image size: a detector may put an
eyebrow point just past the border; ``--outside nan`` drops points farther out instead of refusing).

**Labels** are lip contour polylines of some frames of one camera, stored as
``<subject>/labels/<take>.json`` for ``liplab contours train`` (:mod:`liplab.contours.run`)::

    {"camera": "mono", "image_size": [640, 480],
     "frames": {"12": {"outer": [[[x, y], [x, y], ...], ...],      # outer lip contour polylines
                       "inner": [[[x, y], ...], ...]},              # inner contour (mouth opening)
                "40": {...}}}

Frame keys are 0-based frame indices of the take; points are pixels in liplab's convention (or
``--pixel-centre opencv``); a polyline has at least 2 points, all inside the image; ``camera`` and
``image_size`` may be left out (then ``--camera`` and the camera's size are used) and must otherwise
match the take's camera.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from liplab.errors import InputError

N = 68
PIXEL_CENTRES = {"opencv": 0.5, "one-based": -0.5, "liplab": 0.0}   # added to get liplab's pixel coordinates
LANDMARK_FORMATS = ("csv", "pts", "npz")
OUTSIDE_TOLERANCE = 0.05   # landmarks may lie this fraction of the image size beyond its border
KEEP_TOLERANCE = 0.5       # ... and this much with --outside keep (kept as they are)
_PTS_NUM = re.compile(r"^n_points\s*:\s*(\d+)\s*$")


# ---------------------------------------------------------------------- the take and its camera
def _camera_size(take, camera: str) -> tuple[int, int]:
    """(width, height) of a take's camera: its calibration, else its first frame."""
    from liplab.dataset._layer import check_identifier

    check_identifier(camera, "camera name")
    if camera not in take.cameras():
        raise InputError(f"take {take.name} has no camera {camera!r} (has: {', '.join(take.cameras()) or 'none'}); "
                         f"import its frames or calibration first (liplab convert images / cameras)")
    if take.has_calibration(camera):
        cam = take.read_camera(camera)
        return cam.width, cam.height
    if "frame" in take.asset_kinds(camera):
        from liplab.dataset.images import read_image

        h, w = read_image(take.assets(camera, "frame")[0]).shape[:2]
        return w, h
    raise InputError(f"camera {camera} of take {take.name} has neither a calibration nor frames, so its image size is "
                     f"unknown: import them first (liplab convert images / cameras)")


def _open_take(dataset, subject: str, take: str):
    from liplab.dataset.dataset import Dataset

    t = Dataset.open(dataset).subject(subject).take(take)
    if t.num_frames == 0:
        raise InputError(f"take {subject}/{take} has no frames yet; import its frames first (liplab convert images)")
    return t


# ---------------------------------------------------------------------- landmark readers
def _format_of(source: Path, fmt: str | None) -> str:
    if fmt is not None:
        if fmt not in LANDMARK_FORMATS:
            raise InputError(f"unknown landmark format {fmt!r}: use {', '.join(LANDMARK_FORMATS)}")
        return fmt
    if source.is_dir():
        return "pts"
    suffix = source.suffix.lower()
    if suffix in (".csv", ".txt", ".tsv"):
        return "csv"
    if suffix == ".npz":
        return "npz"
    if suffix == ".pts":
        raise InputError(f"{source}: a single .pts file holds one frame; give the folder of .pts files (one per frame)")
    raise InputError(f"{source}: unknown landmark file type (use a .csv, a .npz or a folder of .pts files, or --format)")


def read_csv(path: Path, min_confidence: float) -> tuple[np.ndarray, int]:
    """(F, 68, 2) landmarks from an OpenFace-style CSV (NaN for low-confidence / failed frames), and how
    many frames were dropped for their confidence or success flag."""
    import pandas as pd

    try:
        df = pd.read_csv(path, skipinitialspace=True, sep=None if path.suffix.lower() == ".tsv" else ",",
                         engine="python" if path.suffix.lower() == ".tsv" else "c")
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError, ValueError) as err:
        raise InputError(f"{path} is not a readable CSV table ({' '.join(str(err).split())[:120]})") from None
    df.columns = [str(c).strip() for c in df.columns]
    xs = sorted((c for c in df.columns if re.fullmatch(r"x_\d+", c)), key=lambda c: int(c[2:]))
    ys = sorted((c for c in df.columns if re.fullmatch(r"y_\d+", c)), key=lambda c: int(c[2:]))
    if not xs or not ys:
        raise InputError(f"{path}: no landmark columns x_0..x_67, y_0..y_67 (columns: {', '.join(df.columns[:8])}"
                         f"{' ...' if len(df.columns) > 8 else ''})")
    want_x, want_y = [f"x_{i}" for i in range(N)], [f"y_{i}" for i in range(N)]
    if len(xs) != N or len(ys) != N or xs != want_x or ys != want_y:
        n = max(len(xs), len(ys))
        missing = [c for c in want_x + want_y if c not in df.columns]
        raise InputError(f"{path}: {n} landmark columns (x_0..x_{n - 1}); liplab needs the {N} iBUG landmarks "
                         f"x_0..x_67, y_0..y_67" + (f" (missing {', '.join(missing[:4])})" if missing and n >= N else ""))
    if "face_id" in df.columns and df["face_id"].nunique() > 1:
        raise InputError(f"{path}: rows of several faces (face_id {', '.join(map(str, sorted(df['face_id'].unique())[:4]))}); "
                         f"keep the rows of one face")
    if len(df) == 0:
        raise InputError(f"{path}: no rows (frames)")
    if "frame" in df.columns:
        fr = pd.to_numeric(df["frame"], errors="coerce").to_numpy(np.float64)
        broken = np.isnan(fr)
        broken[1:] |= np.diff(fr) != 1
        if broken.any():
            bad = int(np.flatnonzero(broken)[0])
            raise InputError(f"{path}: the frame column must count up by one (data row {bad + 1} has frame "
                             f"{fr[bad]:g}); every frame of the take needs a row")
    try:
        x = df[want_x].apply(pd.to_numeric, errors="raise").to_numpy(np.float64)
        y = df[want_y].apply(pd.to_numeric, errors="raise").to_numpy(np.float64)
    except (ValueError, TypeError) as err:
        raise InputError(f"{path}: landmark columns must be numbers ({' '.join(str(err).split())[:80]})") from None
    lm = np.stack([x, y], axis=2)
    drop = np.zeros(len(df), bool)
    if "confidence" in df.columns:
        c = pd.to_numeric(df["confidence"], errors="coerce").to_numpy(np.float64)
        drop |= ~(c >= min_confidence)
    if "success" in df.columns:
        drop |= pd.to_numeric(df["success"], errors="coerce").to_numpy(np.float64) == 0
    lm[drop] = np.nan
    return lm, int(drop.sum())


def read_pts_file(path: Path) -> np.ndarray:
    """(n, 2) points of one iBUG .pts file; InputError naming the line that breaks the format."""
    try:
        lines = [ln.strip() for ln in path.read_text(encoding="utf-8").splitlines()]
    except UnicodeDecodeError:
        raise InputError(f"{path} is not a text .pts file (binary data)") from None
    lines = [ln for ln in lines if ln and not ln.startswith("#")]
    n = None
    for ln in lines[:3]:
        m = _PTS_NUM.match(ln)
        if m:
            n = int(m.group(1))
    if n is None or "{" not in lines or "}" not in lines:
        raise InputError(f"{path} is not an iBUG .pts file (expected 'n_points: 68' and the points between {{ and }})")
    body = lines[lines.index("{") + 1:lines.index("}")]
    if n != N:
        raise InputError(f"{path}: n_points is {n}; liplab needs the {N} iBUG landmarks")
    if len(body) != n:
        raise InputError(f"{path}: n_points says {n} but {len(body)} point lines follow (truncated?)")
    try:
        pts = np.array([[float(v) for v in ln.split()] for ln in body])
    except ValueError:
        raise InputError(f"{path}: a point line is not two numbers") from None
    if pts.shape != (N, 2):
        raise InputError(f"{path}: point lines must hold 'x y' (got {pts.shape[1] if pts.ndim == 2 else '?'} values)")
    return pts


def read_pts_folder(folder: Path) -> np.ndarray:
    from liplab.dataset.meshio import natural_key

    files = sorted((p for p in folder.iterdir() if p.is_file() and p.suffix.lower() == ".pts"
                    and not p.name.startswith(".")), key=lambda p: natural_key(p.name))
    if not files:
        raise InputError(f"no .pts files in {folder}")
    return np.stack([read_pts_file(f) for f in files])


def read_npz(path: Path, min_confidence: float) -> tuple[np.ndarray, int]:
    from liplab.dataset.convert import load_npz

    arrays = load_npz(path, required=("landmarks",))
    lm = np.asarray(arrays["landmarks"])
    if not np.issubdtype(lm.dtype, np.number) or np.issubdtype(lm.dtype, np.complexfloating):
        raise InputError(f"{path}: 'landmarks' must be numeric, got {lm.dtype}")
    if lm.ndim != 3 or lm.shape[2] != 2:
        raise InputError(f"{path}: 'landmarks' must have shape (frames, 68, 2), got {lm.shape}")
    if lm.shape[1] != N:
        raise InputError(f"{path}: 'landmarks' has {lm.shape[1]} points per frame; liplab needs the {N} iBUG landmarks")
    lm = lm.astype(np.float64)
    if np.isinf(lm).any():
        raise InputError(f"{path}: 'landmarks' frame {int(np.flatnonzero(np.isinf(lm).any(axis=(1, 2)))[0])} has Inf "
                         f"values (NaN marks a missing point)")
    dropped = 0
    if "confidence" in arrays:
        c = np.asarray(arrays["confidence"], dtype=np.float64)
        if c.shape == (len(lm),):
            low = ~(c >= min_confidence)
            lm[low] = np.nan
            dropped = int(low.sum())
        elif c.shape == (len(lm), N):
            low = ~(c >= min_confidence)
            lm[low] = np.nan
            dropped = int(low.all(axis=1).sum())
        else:
            raise InputError(f"{path}: 'confidence' must be (frames,) or (frames, 68), got {c.shape}")
    return lm, dropped


# ---------------------------------------------------------------------- convert landmarks
def landmark_files(source: Path, camera: str | None) -> list[tuple[str, Path]] | None:
    """Without ``camera``, a folder of ``<camera>.csv`` files (one per camera of the take) as (camera, file)
    pairs; None when ``source`` is one camera's landmarks (a file, or a folder of .pts files). InputError for
    a folder that is neither, or both, and for ``camera`` given with a folder of CSV files."""
    from liplab.dataset.meshio import natural_key

    if not source.is_dir():
        return None
    entries = [p for p in source.iterdir() if not p.name.startswith(".")]
    csvs = sorted((p for p in entries if p.is_file() and p.suffix.lower() == ".csv"), key=lambda p: natural_key(p.name))
    pts = [p for p in entries if p.is_file() and p.suffix.lower() == ".pts"]
    if not csvs and not pts:
        raise InputError(f"no landmark files in {source}: give a folder of one <camera>.csv per camera, a folder of "
                         f"one camera's .pts files (one per frame), or a .csv/.npz file")
    if not csvs:
        return None  # a folder of one camera's .pts files
    names = ", ".join(p.name for p in csvs[:6]) + (f" and {len(csvs) - 6} more" if len(csvs) > 6 else "")
    if pts:
        raise InputError(f"{source} holds both .pts files and .csv files ({names}): give a folder of one camera's "
                         f".pts files, or a folder of one <camera>.csv per camera")
    if camera is not None:
        raise InputError(f"{source} holds one <camera>.csv per camera ({names}): leave out --camera to import them "
                         f"all, or give one camera's file (e.g. {csvs[0]})")
    return [(p.stem, p) for p in csvs]


def _read_landmarks(t, source: Path, camera: str, fmt: str, pixel_centre: str, min_confidence: float, outside: str,
                    overwrite: bool) -> tuple[np.ndarray, dict]:
    """The (F, 68, 2) float32 landmarks of ``camera`` from ``source``, checked against take ``t`` (nothing
    written), and what the summary says about them."""
    W, H = _camera_size(t, camera)
    prim = f"Capture/Cameras/{camera}"
    if "landmarks" in t.frame_data(prim) and not overwrite:
        raise InputError(f"take {t.name} already has landmarks for camera {camera} (use --overwrite to replace them)")
    if fmt == "csv":
        lm, dropped = read_csv(source, min_confidence)
    elif fmt == "npz":
        lm, dropped = read_npz(source, min_confidence)
    else:
        if not source.is_dir():
            raise InputError(f"{source}: .pts landmarks come as a folder of files, one per frame")
        lm, dropped = read_pts_folder(source), 0
    F = t.num_frames
    if len(lm) != F:
        raise InputError(f"{source} has landmarks for {len(lm)} frames but take {t.name} has {F}; one row (file) per "
                         f"frame")
    lm = lm + PIXEL_CENTRES[pixel_centre]
    # A detector may place a point a little past the border (an eyebrow at the top of a tight frame);
    # points farther out than OUTSIDE_TOLERANCE of the image mean another image size or camera.
    # --outside keep: a face partly out of the frame, whose detector extrapolates the hidden points; still
    # refused past KEEP_TOLERANCE (another image size)
    tol = KEEP_TOLERANCE if outside == "keep" else OUTSIDE_TOLERANCE
    mx, my = tol * W, tol * H
    out = ~((lm[..., 0] >= -mx) & (lm[..., 0] <= W + mx) & (lm[..., 1] >= -my) & (lm[..., 1] <= H + my)) \
        & np.isfinite(lm).all(-1)
    if out.any():
        f, i = (int(v) for v in np.argwhere(out)[0])
        if outside in ("error", "keep"):
            raise InputError(f"{source}: frame {f} landmark {i} at ({lm[f, i, 0]:.1f}, {lm[f, i, 1]:.1f}) px lies outside "
                             f"the {W}x{H} image of camera {camera} ({int(out.sum())} such points; wrong camera, image "
                             f"size or --pixel-centre? --outside nan drops them)")
        lm[out] = np.nan
    lm[~np.isfinite(lm).all(-1)] = np.nan
    return lm.astype(np.float32), dict(W=W, H=H, F=F, dropped=dropped, outside=int(out.sum()),
                                       empty=int(np.isnan(lm).all(axis=(1, 2)).sum()))


def convert_landmarks(source, *, dataset, subject: str, take: str, camera: str | None = None, fmt: str | None = None,
                      pixel_centre: str | None = None, min_confidence: float = 0.5, outside: str = "error",
                      overwrite: bool = False):
    """2D landmarks of every frame of a take's camera -> ``Capture/Cameras/<cam>`` ``landmarks``
    (``camera`` None: ``mono``); or, with ``camera`` None and a folder of ``<camera>.csv`` files, every
    camera's at once (:func:`landmark_files`; all checked first, one take save: all or nothing)."""
    from liplab.dataset.convert import Summary, writing_take

    source = Path(source)
    if not source.exists():
        raise InputError(f"landmark file or folder not found: {source}")
    files = landmark_files(source, camera)
    if files is not None:
        if fmt not in (None, "csv"):
            raise InputError(f"{source} is a folder of <camera>.csv files; --format {fmt} does not apply")
        fmt = "csv"
    else:
        fmt = _format_of(source, fmt)
        files = [(camera or "mono", source)]
    if pixel_centre is None:
        pixel_centre = "one-based" if fmt == "pts" else "opencv"
    if pixel_centre not in PIXEL_CENTRES:
        raise InputError(f"unknown pixel centre convention {pixel_centre!r}: use {', '.join(PIXEL_CENTRES)}")
    if outside not in ("error", "nan", "keep"):
        raise InputError(f"--outside must be error, nan or keep, got {outside!r}")
    if not np.isfinite(min_confidence):
        raise InputError("--min-confidence must be a number")
    with writing_take(dataset, subject, take):
        t = _open_take(dataset, subject, take)
        read = [(cam, src, *_read_landmarks(t, src, cam, fmt, pixel_centre, min_confidence, outside, overwrite))
                for cam, src in files]
        for cam, _, lm, _ in read:
            t.write_frame_data(f"Capture/Cameras/{cam}", "landmarks", lm, allow_nan=True)
        t.save()
    s = Summary(t.path)
    shift = PIXEL_CENTRES[pixel_centre]
    for cam, src, lm, info in read:
        s.add(f"wrote {N} landmarks x {info['F']} frames of camera {cam} ({info['W']}x{info['H']}) from {src} into "
              f"{t.path} /Take/Capture/Cameras/{cam}.liplab:landmarks (pixel centres {pixel_centre}"
              + (f", {shift:+g} px" if shift else "") + ")")
        if info["empty"] or info["outside"]:
            s.add(f"{info['empty']} frame(s) without landmarks ({info['dropped']} below --min-confidence "
                  f"{min_confidence:g} or failed)"
                  + (f", {info['outside']} point(s) outside the image dropped" if info["outside"] else ""))
    return s


# ---------------------------------------------------------------------- convert labels
def _polylines(value, where: str, W: int, H: int, shift: float) -> list:
    if not isinstance(value, list):
        raise InputError(f"{where}: expected a list of polylines [[[x, y], ...], ...]")
    out = []
    for k, line in enumerate(value):
        try:
            arr = np.asarray(line, dtype=np.float64)
        except (TypeError, ValueError):
            raise InputError(f"{where} polyline {k}: points must be [x, y] pairs of numbers") from None
        if arr.ndim != 2 or arr.shape[1] != 2:
            raise InputError(f"{where} polyline {k}: points must be [x, y] pairs, got shape {arr.shape}")
        if len(arr) < 2:
            raise InputError(f"{where} polyline {k} has {len(arr)} point(s); a polyline needs at least 2")
        if not np.isfinite(arr).all():
            raise InputError(f"{where} polyline {k} has NaN or Inf coordinates")
        arr = arr + shift
        bad = ~((arr[:, 0] >= 0) & (arr[:, 0] <= W) & (arr[:, 1] >= 0) & (arr[:, 1] <= H))
        if bad.any():
            j = int(np.flatnonzero(bad)[0])
            raise InputError(f"{where} polyline {k} point {j} ({arr[j, 0]:.1f}, {arr[j, 1]:.1f}) lies outside the "
                             f"{W}x{H} image")
        out.append(arr.tolist())
    return out


def convert_labels(file, *, dataset, subject: str, take: str, camera: str | None = None,
                   pixel_centre: str = "liplab", overwrite: bool = False):
    """Lip contour polylines (JSON, the schema of the module docstring) -> ``<subject>/labels/<take>.json``."""
    from liplab.dataset.convert import Summary, writing_take
    from liplab.io_utils import atomic_write_text

    file = Path(file)
    if pixel_centre not in ("liplab", "opencv"):
        raise InputError(f"unknown pixel centre convention {pixel_centre!r}: use liplab or opencv")
    if not file.is_file():
        raise InputError(f"label file not found: {file}")
    try:
        doc = json.loads(file.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise InputError(f"{file} is not a UTF-8 JSON file") from None
    except json.JSONDecodeError as err:
        raise InputError(f"{file} is not valid JSON ({err})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("frames"), dict):
        raise InputError(f"{file}: expected {{\"camera\": ..., \"image_size\": [W, H], \"frames\": {{\"<frame>\": "
                         f"{{\"outer\": [...], \"inner\": [...]}}}}}}")
    unknown = set(doc) - {"camera", "image_size", "frames", "take", "note", "source"}
    if unknown:
        raise InputError(f"{file}: unknown key(s) {', '.join(sorted(unknown))}")
    cam = doc.get("camera", camera or "mono")
    if camera is not None and cam != camera:
        raise InputError(f"{file} labels camera {cam!r} but --camera is {camera!r}")
    with writing_take(dataset, subject, take):
        t = _open_take(dataset, subject, take)
        W, H = _camera_size(t, cam)
        if "image_size" in doc:
            size = doc["image_size"]
            if not (isinstance(size, list) and len(size) == 2 and all(isinstance(v, int) for v in size)):
                raise InputError(f"{file}: image_size must be [width, height] in pixels, got {size!r}")
            if tuple(size) != (W, H):
                raise InputError(f"{file}: labels are for {size[0]}x{size[1]} images but camera {cam} of take {take} is "
                                 f"{W}x{H}")
        out_path = t.path.parent / "labels" / f"{take}.json"
        if out_path.exists() and not overwrite:
            raise InputError(f"{out_path} already exists (use --overwrite to replace the labels of take {take})")
        F = t.num_frames
        frames, n_lines = {}, 0
        shift = 0.5 if pixel_centre == "opencv" else 0.0
        for key, val in doc["frames"].items():
            try:
                f = int(key)
            except ValueError:
                raise InputError(f"{file}: frame key {key!r} is not a frame index (0-based integer)") from None
            if str(f) != str(key).strip() or not 0 <= f < F:
                raise InputError(f"{file}: frame {key!r} is outside take {take}'s frames 0..{F - 1}")
            if not isinstance(val, dict) or not set(val) <= {"outer", "inner"} or not val:
                raise InputError(f"{file}: frame {key} must map 'outer' and/or 'inner' to polylines")
            frames[str(f)] = {k: _polylines(v, f"{file}: frame {key} {k}", W, H, shift) for k, v in val.items()}
            n_lines += sum(len(v) for v in frames[str(f)].values())
        if not n_lines:
            raise InputError(f"{file}: no polylines (labels need at least one frame with an outer or inner contour)")
        out_doc = {"camera": cam, "image_size": [W, H], "take": take, "source": str(file),
                   "note": "lip contour polylines (pixels, x right, y down, pixel centres at +0.5)",
                   "frames": dict(sorted(frames.items(), key=lambda kv: int(kv[0])))}
        out_path.parent.mkdir(exist_ok=True)
        atomic_write_text(out_path, json.dumps(out_doc))
    s = Summary(out_path)
    s.add(f"wrote {n_lines} contour polyline(s) on {len(frames)} frame(s) of camera {cam} ({W}x{H}) of take {take} from "
          f"{file} to {out_path}" + (" (pixel centres moved +0.5 px from OpenCV's)" if shift else ""))
    return s


# ---------------------------------------------------------------------- per-frame categories
def convert_categories(file, *, dataset, subject: str, take: str, overwrite: bool = False):
    """One category label per frame (a text file, one line per frame; e.g. neutral, rolling, pucker) ->
    the take's ``liplab:categories`` (the reports' per-category rows)."""
    from liplab.dataset.convert import Summary, writing_take

    file = Path(file)
    if not file.is_file():
        raise InputError(f"category file not found: {file}")
    labels = [line.strip() for line in file.read_text(errors="replace").splitlines() if line.strip()]
    bad = next((c for c in labels if not re.match(r"^[A-Za-z0-9_.-]+$", c)), None)
    if bad is not None:
        raise InputError(f"{file}: category {bad[:40]!r} is not a word (letters, digits, '_', '-', '.')")
    with writing_take(dataset, subject, take):
        t = _open_take(dataset, subject, take)
        if len(labels) != t.num_frames:
            raise InputError(f"{file}: {len(labels)} categories but take {take} has {t.num_frames} frames (one line "
                             f"per frame)")
        if t.categories() is not None and not overwrite:
            raise InputError(f"take {take} already has frame categories (use --overwrite to replace them)")
        t.set_categories(labels)
        t.save()
    s = Summary(t.path)
    s.add(f"wrote {len(labels)} frame categories ({', '.join(sorted(set(labels)))}) from {file} into {t.path}")
    return s
