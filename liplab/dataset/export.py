"""Export a take to one self-contained USD file for DCC tools (Maya, Houdini, Blender): ``liplab export``.

Layout of the exported stage (``/Take`` is the default prim)::

    /Take                          Xform, kind = assembly; liplab:format = "liplab-export",
                                   liplab:dataset/subject/take (strings)
    /Take/Geometry                 Xform, kind = component (value clips live here with --clips)
    /Take/Geometry/GroundTruth     Mesh: the truth (HQ capture topology)
    /Take/Geometry/Coarse          Mesh: the base tracker result (tracker topology)
    /Take/Geometry/Corrected_<m>   Mesh: the corrected output of model <m>
    /Take/Cameras/<cam>            Camera (focal length, apertures and offsets from the calibration)
    /Take/Plate                    Xform, kind = component (with --plate)
    /Take/Plate/Image              Mesh: textured image plane behind the face, filling the camera's view
    /Take/Plate/Looks/PlateMaterial    UsdPreviewSurface <- UsdUVTexture <- UsdPrimvarReader_float2 "st"

Every mesh has its topology authored once (``faceVertexCounts``/``faceVertexIndices``,
``subdivisionScheme = none``) and ``points``, ``extent`` and vertex ``normals`` (area-weighted)
time-sampled once per frame, ``primvars:st`` when the take has UVs, and a constant
``primvars:displayColor`` (truth grey, base orange, corrected blue). With an error map
(``error_map=True``), base and corrected meshes instead carry a per-vertex, time-sampled
``primvars:displayColor`` from the viridis colour map (decoded from sRGB to linear, as USD colours are
linear) and the raw error ``primvars:liplab:errorCm`` (float, cm); the colour range is in the
attribute ``liplab:errorRangeCm`` (float2, cm) of each coloured mesh and in the layer's
``customLayerData``. The error of a vertex is:

* ``correspondence``: the distance to its corresponding truth point, when the subject has a
  registration embedding (subject array group ``correspondence`` with ``tri`` (V,) and ``bary`` (V, 3):
  the triangle of the truth topology and the barycentric coordinates of every tracker vertex);
* ``surface``: otherwise the distance to the truth *surface* of the same frame (Open3D
  ``RaycastingScene.compute_distance``), which needs no correspondence. It is a lower bound of the
  correspondence error (sliding along the surface is free).

Stage metadata: ``metersPerUnit = 0.01`` (cm), ``upAxis = Y``, ``timeCodesPerSecond =
framesPerSecond`` = the take's fps, start/end time codes of the take (frame i is time code
``take.start + i``, as in the dataset), ``defaultPrim = Take``.

The plate (``plate=CAM``): a quad at a depth just behind the farthest exported vertex, whose corners
back-project the image corners through the camera (lens distortion is ignored), textured with the
camera's frames. The frames are copied next to the export into ``<stem>_plate/`` (packaged inside a
``.usdz``) and referenced by relative paths, so the export stays valid when moved with that folder.
USD has no image-sequence texture; the robust choice made here: the texture's ``inputs:file`` is
time-sampled (one image per frame) *and* its default value is the first frame. Viewers that evaluate
shader inputs per frame through Hydra can play the sequence (not verified here); importers that build
native materials read the default: Blender 5 (verified by tests/test_export_dcc.py) shows the first
frame as a still.

Value clips (``clips=N``): the time samples of ``/Take/Geometry`` are split into clip layers of N
frames, ``<stem>_clips/clip_0000.usdc`` ..., with a manifest ``<stem>_clips/manifest.usda``; the
export keeps topology, UVs and attribute declarations and the clip metadata (asset paths, active
clip per frame, identity times). Off by default.

Normals and extents are computed by worker threads a few blocks of frames ahead of the thread that
authors them, and the take's own point arrays are authored as they are (USD arrays share their
buffers): a 3,000-frame take of a 10,000-vertex mesh exports in about 3 CPU-seconds
(``liplab bench export``).

In Blender 5 (bpy 5.0.1, checked by tests/test_export_dcc.py) every mesh imports as an object with a
Mesh Sequence Cache modifier, the scene's frame range becomes the take's time codes, the root object
carries the 0.01 scale (1 cm = 0.01 m) and the Y-up to Z-up rotation, the UVs become the UV map "st",
``displayColor`` a colour attribute and ``liplab:errorCm`` a float attribute (both animated), and the
cameras get the 35 mm-equivalent focal length on a 36 mm sensor. Blender's importer ignores
``framesPerSecond`` (time code = frame number): set the scene's frame rate to the take's fps.

Writing is atomic, the USD file and its sidecar folders as one unit (:class:`liplab.io_utils.UnitWriter`):
sidecars are built in a hidden staging folder ``.<stem>.export-XXXX`` beside the output and renamed
into place under names the file being replaced does not reference (``<stem>_plate``, or
``<stem>_plate-2`` while an old ``<stem>_plate`` is still in use; the same for clips), the USD file is
written to a temporary file beside it and renamed last, after ``pxr.UsdValidation`` has passed on it;
the old sidecars are deleted after that rename. So at every moment, even after a kill, the USD file in
place references a complete set of sidecars, the old or the new. A failed export (bad input, an error,
Ctrl-C) leaves neither a partial file nor sidecars behind; what a killed one leaves is removed by the
next export to the same file or by ``liplab validate --fix``. Exports never write over a dataset's own
layers (dataset.usda, subject.usda, takes).
"""

from __future__ import annotations

import collections
import os
import shutil
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from liplab.errors import InputError, LiplabError
from liplab.io_utils import UnitWriter
from liplab.log import progress

WHAT_CHOICES = ("base", "corrected", "truth")
SUFFIXES = (".usd", ".usda", ".usdc", ".usdz")
ERROR_METRICS = ("auto", "correspondence", "surface")
COLORMAP = "viridis"
ROOT = "/Take"
GEOMETRY = "/Take/Geometry"
CAMERAS = "/Take/Cameras"
PLATE = "/Take/Plate"
CORRESPONDENCE_GROUP = "correspondence"
EXPORT_FORMAT = "liplab-export"  # /Take.liplab:format of an export (a take says "liplab-take")
EXPORT_VERSION = 1
# constant display colours (linear RGB) when no error map is authored
MESH_COLORS = {"GroundTruth": (0.6, 0.6, 0.6), "Coarse": (0.8, 0.35, 0.08), "Corrected": (0.1, 0.35, 0.8)}


@dataclass
class ExportResult:
    """What :func:`export_take` wrote."""

    path: Path
    label: str  # "<subject>/<take>"
    meshes: list[str]  # liplab ``which`` strings, in stage order
    prims: list[str]  # their prim paths in the export
    frames: int
    fps: float
    start: int
    cameras: list[str]
    files: list[Path] = field(default_factory=list)  # every file written (the export first)
    plate: str | None = None
    clips: int = 0  # number of clip layers
    error_metric: str | None = None
    error_range_cm: tuple[float, float] | None = None
    warnings: list[str] = field(default_factory=list)  # UsdValidation warnings (errors abort the export)
    seconds: float = 0.0


# ---------------------------------------------------------------------- finding the take
def open_take(spec) -> "Take":  # noqa: F821 - liplab.dataset.take.Take
    """The take named by ``DATASET/SUBJECT/TAKE`` (folders) or a take file ``.../<take>.usdc``."""
    from liplab.dataset import Dataset, Take

    p = Path(spec)
    if p.suffix == ".usdc":
        if not p.is_file():
            raise InputError(f"take file not found: {p}")
        return Take.open(p)
    if len(p.parts) < 3:
        raise InputError(f"{spec}: expected DATASET/SUBJECT/TAKE or a take file (.usdc)")
    root = p.parent.parent
    if not (root / "dataset.usda").is_file():
        if p.with_suffix(".usdc").is_file():
            return Take.open(p.with_suffix(".usdc"))
        raise InputError(f"{spec}: {root} is not a liplab dataset (no dataset.usda); "
                         f"expected DATASET/SUBJECT/TAKE or a take file (.usdc)")
    return Dataset.open(root).subject(p.parent.name).take(p.name)


def _take_label(take) -> str:
    return f"{take.subject.name}/{take.name}" if take.subject is not None else take.name


def select_meshes(take, what=None, model: str | None = None) -> list[str]:
    """``which`` strings to export for ``what`` (subset of base, corrected, truth; None = all present).

    ``model`` narrows (and implies) the corrected meshes. InputError when a requested mesh is missing.
    """
    present = take.meshes()
    corrected = [w for w in present if w.startswith("Corrected/")]
    label = _take_label(take)
    have = ", ".join(present) or "no meshes"
    if isinstance(what, str):
        what = [w.strip() for w in what.split(",") if w.strip()]
    explicit = what is not None
    if what is None:
        what = list(WHAT_CHOICES)
    what = list(dict.fromkeys(what))
    for w in what:
        if w not in WHAT_CHOICES:
            raise InputError(f"unknown mesh kind {w!r} in --what: use {', '.join(WHAT_CHOICES)}")
    if model is not None:
        from liplab.dataset.take import mesh_path

        mesh_path(f"Corrected/{model}")  # checks the name
        if f"Corrected/{model}" not in corrected:
            models = ", ".join(w.split("/", 1)[1] for w in corrected) or "none"
            raise InputError(f"take {label} has no corrected mesh of model {model!r} (models: {models})")
        if "corrected" not in what:
            if explicit:
                raise InputError("--model selects a corrected mesh: add 'corrected' to --what")
            what.append("corrected")
    out = []
    for w in ("truth", "base", "corrected"):
        if w not in what:
            continue
        if w == "truth":
            found = ["GroundTruth"] if "GroundTruth" in present else []
        elif w == "base":
            found = ["Coarse"] if "Coarse" in present else []
        else:
            found = [f"Corrected/{model}"] if model is not None else corrected
        if not found and explicit:
            name = {"truth": "GroundTruth (truth)", "base": "Coarse (base tracker)",
                    "corrected": "Corrected/<model>"}[w]
            raise InputError(f"take {label} has no {name} mesh to export (it has: {have})")
        out += found
    if not out:
        raise InputError(f"take {label} has no mesh to export")
    return out


def export_prim_name(which: str) -> str:
    """Prim name of mesh ``which`` under /Take/Geometry ("Corrected/rbf" -> "Corrected_rbf")."""
    return which.replace("/", "_")


# ---------------------------------------------------------------------- numerics
def vertex_incidence(faces: np.ndarray, V: int):
    """(V, T) sparse float32 vertex-triangle incidence (1 where vertex v is a corner of triangle t)."""
    import scipy.sparse as sp

    T = len(faces)
    return sp.csr_matrix((np.ones(3 * T, np.float32), (faces.reshape(-1), np.repeat(np.arange(T), 3))),
                         shape=(V, T))


def _csr_matvecs():
    """scipy's in-place CSR x dense kernel (Y += A X), or None if this scipy lacks it."""
    try:
        from scipy.sparse._sparsetools import csr_matvecs
    except ImportError:  # pragma: no cover - private scipy API; fall back to A @ X
        return None
    return csr_matvecs


class _NormalsKernel:
    """Vertex normals and extents of blocks of frames of one topology, without per-block allocations.

    Layout (3, V, C) per block of C frames: per coordinate, gathering the triangle corners is a row
    gather of C contiguous floats, the cross product runs on contiguous (T, C) arrays and the scatter to
    the vertices is a sparse (V, T) @ (T, C) product written in place. Every work array lives in a
    per-thread workspace: allocating them per block costs more in page faults than the arithmetic.
    """

    def __init__(self, faces: np.ndarray, V: int, block: int):
        faces = np.asarray(faces, dtype=np.int64)
        self.V, self.T, self.C = V, len(faces), block
        self.cols = tuple(np.ascontiguousarray(faces[:, k]) for k in range(3))
        self.A = vertex_incidence(faces, V)
        self._matvecs = _csr_matvecs()
        self._local = threading.local()

    def _ws(self) -> dict:
        ws = getattr(self._local, "ws", None)
        if ws is None:
            V, T, C = self.V, self.T, self.C
            ws = {"X": np.empty((3, V, C), np.float32), "g": np.empty((T, C), np.float32),
                  "a": np.empty((3, T, C), np.float32), "b": np.empty((3, T, C), np.float32),
                  "tmp": np.empty((T, C), np.float32), "n": np.empty((3, T, C), np.float32),
                  "vn": np.empty((3, V, C), np.float32), "L": np.empty((V, C), np.float32),
                  "Lt": np.empty((V, C), np.float32)}
            self._local.ws = ws
        return ws

    def run(self, views, normals_out: np.ndarray | None, extent_out: np.ndarray) -> None:
        """Frames ``views`` (n <= C arrays (V, 3)) -> ``extent_out`` (n, 2, 3) and ``normals_out`` (n, V, 3)."""
        ws = self._ws()
        n_frames = len(views)
        X = ws["X"]
        for c, v in enumerate(views):
            X[:, :, c] = v.T
        if n_frames < self.C:
            X[:, :, n_frames:] = 0.0
        Xv = X[:, :, :n_frames]
        extent_out[:, 0, :] = Xv.min(axis=1).T
        extent_out[:, 1, :] = Xv.max(axis=1).T
        if normals_out is None:
            return
        g, a, b, tmp, n, vn = ws["g"], ws["a"], ws["b"], ws["tmp"], ws["n"], ws["vn"]
        f0, f1, f2 = self.cols
        for k in range(3):
            np.take(X[k], f0, axis=0, out=g)
            np.take(X[k], f1, axis=0, out=a[k])
            a[k] -= g
            np.take(X[k], f2, axis=0, out=b[k])
            b[k] -= g
        # face normals, |n| = twice the area, so their sum at a vertex is area-weighted
        for k, (i, j) in enumerate(((1, 2), (2, 0), (0, 1))):
            np.multiply(a[i], b[j], out=n[k])
            np.multiply(a[j], b[i], out=tmp)
            n[k] -= tmp
        A = self.A
        for k in range(3):
            if self._matvecs is not None:
                vn[k].fill(0.0)
                self._matvecs(self.V, self.T, self.C, A.indptr, A.indices, A.data, n[k].reshape(-1),
                              vn[k].reshape(-1))
            else:  # pragma: no cover
                vn[k] = A @ n[k]
        L, Lt = ws["L"], ws["Lt"]
        np.multiply(vn[0], vn[0], out=L)
        for k in (1, 2):
            np.multiply(vn[k], vn[k], out=Lt)
            L += Lt
        np.sqrt(L, out=L)
        L[L == 0] = 1.0  # isolated vertices / fully degenerate rings keep a zero normal
        np.divide(1.0, L, out=L)
        for k in range(3):
            vn[k] *= L
            normals_out[:, :, k] = vn[k][:, :n_frames].T


def _normals_block(T: int) -> int:
    """Frames per block: ~320k triangle-frames keeps a block's work arrays in the cache."""
    return int(np.clip(320_000 // max(T, 1), 8, 128))


def vertex_normals(points: np.ndarray, faces: np.ndarray, *, workers: int = 2) -> np.ndarray:
    """(F, V, 3) float32 area-weighted unit vertex normals of (F, V, 3) cm points, (T, 3) faces.

    Frames are processed in blocks on ``workers`` threads (numpy and scipy release the GIL).
    """
    points = np.asarray(points, dtype=np.float32)
    if points.ndim == 2:
        return vertex_normals(points[None], faces, workers=workers)[0]
    F, V = points.shape[:2]
    C = _normals_block(len(faces))
    kernel = _NormalsKernel(faces, V, C)
    out = np.empty((F, V, 3), np.float32)
    ext = np.empty((F, 2, 3), np.float32)

    def job(a):
        kernel.run(points[a:a + C], out[a:a + C], ext[a:a + C])

    if workers <= 1 or F <= C:
        for a in range(0, F, C):
            job(a)
    else:
        with ThreadPoolExecutor(max_workers=workers) as pool:
            list(pool.map(job, range(0, F, C)))
    return out


def correspondence_error(points: np.ndarray, truth: np.ndarray, truth_faces: np.ndarray, tri: np.ndarray,
                         bary: np.ndarray) -> np.ndarray:
    """(F, V) cm distance of every vertex to its corresponding truth point.

    Args:
        points: (F, V, 3) mesh (tracker topology), cm.
        truth: (F, Vh, 3) truth points of the same frames, cm; truth_faces (Th, 3).
        tri: (V,) truth triangle of each vertex; bary: (V, 3) barycentric coordinates in it.
    """
    corners = truth_faces[tri]  # (V, 3)
    out = np.empty(points.shape[:2], np.float32)
    for a in range(0, len(points), 256):  # bounded memory: (256, V, 3, 3) at a time
        H = np.einsum("fvkc,vk->fvc", truth[a:a + 256][:, corners], bary)
        out[a:a + 256] = np.linalg.norm(points[a:a + 256] - H, axis=-1)
    return out


def surface_distance(points: np.ndarray, truth: np.ndarray, truth_faces: np.ndarray) -> np.ndarray:
    """(F, V) cm distance of every vertex of ``points`` (F, V, 3) to the truth surface of its frame."""
    import open3d as o3d

    tris = o3d.core.Tensor(np.ascontiguousarray(truth_faces, dtype=np.uint32))
    out = np.empty(points.shape[:2], np.float32)
    for f in progress(range(len(points)), desc="error map", total=len(points)):
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(truth[f], dtype=np.float32)), tris)
        q = o3d.core.Tensor(np.ascontiguousarray(points[f], dtype=np.float32))
        out[f] = scene.compute_distance(q).numpy()
    return out


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def error_colors(err: np.ndarray, vmax: float, cmap: str = COLORMAP) -> np.ndarray:
    """(..., 3) float32 *linear* RGB of errors ``err`` (cm) mapped over [0, vmax] by a matplotlib map.

    Same lookup as ``matplotlib.colormaps[cmap](err / vmax)`` (its 256-entry table, floor(x * 256)),
    then decoded from sRGB: USD colours are linear.
    """
    import matplotlib

    m = matplotlib.colormaps[cmap]
    lut = srgb_to_linear(m(np.arange(m.N))[:, :3]).astype(np.float32)
    x = np.asarray(err, dtype=np.float64) * (1.0 / vmax)
    idx = np.clip(np.floor(x * m.N), 0, m.N - 1).astype(np.intp)
    return lut[idx]


def auto_error_range(errors: list[np.ndarray]) -> float:
    """Upper end of the colour range (cm): the 99th percentile of all errors (at least 1e-4 cm), rounded
    up to 2 significant digits; 0.1 cm when every error is 0."""
    allv = np.concatenate([e.reshape(-1) for e in errors]) if errors else np.zeros(1)
    v = float(np.percentile(allv, 99.0)) if allv.size else 0.0
    if not np.isfinite(v) or v <= 0:
        return 0.1
    v = max(v, 1e-4)  # below a micrometre the colours would only show float noise
    mag = 10.0 ** (np.floor(np.log10(v)) - 1)
    return float(np.ceil(v / mag - 1e-9) * mag)


# ---------------------------------------------------------------------- output files
def _check_out(out: Path, overwrite: bool) -> None:
    if out.suffix.lower() not in SUFFIXES:
        raise InputError(f"output {out} must end in {', '.join(SUFFIXES)}")
    if out.suffix != out.suffix.lower():
        raise InputError(f"output {out}: use a lower-case extension ({out.suffix.lower()})")
    folder = out.parent
    if not folder.is_dir():
        raise InputError(f"output folder does not exist: {folder}")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise InputError(f"output folder is not writable: {folder}")
    if out.is_dir():
        raise InputError(f"output {out} is a folder")
    if out.exists() and not overwrite:
        raise InputError(f"{out} already exists (use --overwrite to replace it)")


def _os_error(err: OSError, out: Path) -> InputError:
    reason = err.strerror or type(err).__name__
    where = err.filename or out
    return InputError(f"could not write {out}: {reason} ({where})")


# ---------------------------------------------------------------------- the export
def export_take(take, out, *, what=None, model: str | None = None, error_map: bool = False,
                error_metric: str = "auto", error_range: float | None = None, plate: str | bool | None = None,
                clips: int | None = None, normals: bool = True, overwrite: bool = False,
                validate: bool = True, workers: int = 2) -> ExportResult:
    """Write ``take`` (a :class:`~liplab.dataset.take.Take`) to ``out`` (.usd, .usda, .usdc or .usdz).

    Args:
        what: mesh kinds, a subset of ("base", "corrected", "truth") or a comma string; None = all present.
        model: export only this model's corrected mesh.
        error_map: colour base/corrected meshes by their per-vertex error against the truth (cm).
        error_metric: "auto" (correspondence when the subject has one, else surface), "correspondence"
            or "surface".
        error_range: upper end of the colour range in cm (default: 99th percentile of the errors).
        plate: camera name for the textured image plane, True for the default camera (``mono``, or the
            only camera with frames), None/False for none.
        clips: frames per value clip (None/0: no clips).
        normals: author time-sampled vertex normals.
        overwrite: replace an existing output (and its sidecar folders).
        validate: run ``pxr.UsdValidation`` on the written file before it replaces ``out``; an error aborts.
    """
    t_start = time.perf_counter()
    out = Path(out).absolute()
    _check_out(out, overwrite)
    if error_metric not in ERROR_METRICS:
        raise InputError(f"unknown error metric {error_metric!r}: use {', '.join(ERROR_METRICS)}")
    if clips is not None and clips != 0 and (int(clips) != clips or clips < 1):
        raise InputError(f"--clips must be a positive number of frames per clip, got {clips}")
    clips = int(clips or 0)
    if error_range is not None and not (np.isfinite(error_range) and error_range > 0):
        raise InputError(f"--error-range must be a positive number of cm, got {error_range}")
    label = _take_label(take)
    if out.resolve() == Path(take.path).resolve():
        raise InputError(f"refusing to export take {label} onto its own file {out}")
    if out.suffix == ".usdc" and (out.resolve().parent / "subject.usda").is_file():
        raise InputError(f"refusing to write {out.name} into the subject folder {out.parent}: a .usdc there is "
                         f"listed as a take of the dataset; export elsewhere")
    from liplab.dataset.usd import dataset_file

    owner = dataset_file(out)
    if owner:
        raise InputError(f"refusing to export onto {out}: it is {owner}; export elsewhere")
    F = take.num_frames
    if F == 0:
        raise InputError(f"take {label} has no frames")
    meshes = select_meshes(take, what, model)
    stem = out.stem
    is_usdz = out.suffix == ".usdz"
    kinds = []
    if clips:
        kinds.append("clips")
    plate_cam = _plate_camera(take, plate) if plate not in (None, False) else None
    if plate_cam is not None:
        kinds.append("plate")
    if not is_usdz and not overwrite:
        for kind in kinds:
            if (out.parent / f"{stem}_{kind}").exists():
                raise InputError(f"{out.parent / f'{stem}_{kind}'} already exists (use --overwrite to replace it)")

    # -------- data (everything is read and checked before anything is written)
    series = {w: _read_series(take, w, F, label) for w in meshes}
    errors, metric, vmax = {}, None, None
    if error_map:
        errors = _errors(take, meshes, series, error_metric, label)
        metric = "+".join(sorted({m for _, m in errors.values()}))
        vmax = float(error_range) if error_range is not None else \
            auto_error_range([e for e, _ in errors.values()])
    cams = [c for c in take.cameras() if take.has_calibration(c)]
    cam_objs = {c: take.read_camera(c) for c in cams}
    plate_files = take.assets(plate_cam, "frame") if plate_cam is not None else []
    missing = [i for i, f in enumerate(plate_files) if not f.is_file()]
    if missing:
        raise InputError(f"take {label}: {len(missing)} plate frame(s) of camera {plate_cam} are missing "
                         f"(first: frame {missing[0]}, {plate_files[missing[0]]})")

    result = ExportResult(path=out, label=label, meshes=meshes, prims=[f"{GEOMETRY}/{export_prim_name(w)}" for w in meshes],
                          frames=F, fps=take.fps, start=take.start, cameras=cams, plate=plate_cam,
                          error_metric=metric, error_range_cm=(0.0, vmax) if vmax is not None else None)
    try:
        with UnitWriter(out, "export", overwrite=overwrite) as unit:
            if is_usdz:  # packaged: the sidecars keep their plain names inside the archive
                sidecars = {k: (unit.dir / "new" / f"{stem}_{k}", f"{stem}_{k}") for k in kinds}
            else:  # beside the file: names the file being replaced does not use
                sidecars = {k: unit.sidecar(f"{stem}_{k}") for k in kinds}
            layer = _build_stage(take, series, errors, vmax, metric, cam_objs, normals, clips, sidecars, stem,
                                 plate_cam, plate_files, result, workers)
            files = _write(layer, out, unit, sidecars, is_usdz, validate, result)
            del layer
    except OSError as err:
        raise _os_error(err, out) from None
    result.files = files
    result.seconds = time.perf_counter() - t_start
    return result


class _Series:
    """One mesh of the take: topology, UVs and its per-frame points as the take's own USD arrays.

    The arrays (``vt``) are passed to the export unchanged: VtArrays share their buffers, so authoring
    them costs no copy (and no page faults) at all; ``views`` are zero-copy read-only numpy views.
    """

    def __init__(self, which, faces, uv, vt, label):
        self.which, self.faces, self.uv, self.vt = which, faces, uv, vt
        self.views = [np.asarray(v) for v in vt]
        self.V = len(self.views[0])
        bad = next((i for i, v in enumerate(self.views) if v.shape != (self.V, 3)), None)
        if bad is not None:
            raise InputError(f"take {label}: {which} frame {bad} has {len(self.views[bad])} vertices, "
                             f"frame 0 has {self.V}")
        if faces.max() >= self.V:
            raise InputError(f"take {label}: {which} faces index vertex {faces.max()}, it has {self.V}")

    def points(self) -> np.ndarray:
        """(F, V, 3) float32 copy of every frame."""
        return np.stack(self.views)


def _read_series(take, which: str, F: int, label: str) -> _Series:
    from pxr import Usd

    from liplab.dataset.take import mesh_path

    faces, uv = take.read_faces(which), take.read_uv(which)
    attr = take.stage.GetAttributeAtPath(mesh_path(which).AppendProperty("points"))
    times = attr.GetTimeSamples() if attr else []
    if [float(take.start + i) for i in range(F)] != list(times):
        raise InputError(f"take {label}: {which} is not sampled once per frame at time codes "
                         f"{take.start}..{take.start + F - 1} ({len(times)} samples)")
    return _Series(which, faces, uv, [attr.Get(Usd.TimeCode(t)) for t in times], label)


def _plate_camera(take, plate) -> str:
    with_frames = [c for c in take.cameras() if "frame" in take.asset_kinds(c) and take.has_calibration(c)]
    label = _take_label(take)
    if plate is True or plate == "":
        if "mono" in with_frames:
            return "mono"
        if len(with_frames) == 1:
            return with_frames[0]
        if not with_frames:
            raise InputError(f"take {label} has no calibrated camera with frames for --plate")
        raise InputError(f"take {label}: several cameras have frames ({', '.join(with_frames)}); "
                         f"name one with --plate CAM")
    if plate not in take.cameras():
        raise InputError(f"take {label} has no camera {plate!r} for --plate (has: {', '.join(take.cameras())})")
    if plate not in with_frames:
        raise InputError(f"take {label}: camera {plate} has no calibrated frames for --plate")
    return plate


def _errors(take, meshes, series, error_metric, label) -> dict:
    """{which: ((F, V) error in cm, metric)} for the base/corrected meshes among ``meshes``."""
    targets = [w for w in meshes if w != "GroundTruth"]
    if "GroundTruth" not in take.meshes():
        raise InputError(f"take {label} has no GroundTruth mesh: an error map needs the truth")
    if not targets:
        others = [w for w in take.meshes() if w != "GroundTruth"]
        if others:
            raise InputError(f"--error-map colours base or corrected meshes by their error: add one of "
                             f"{', '.join(others)} to the export (--what)")
        raise InputError(f"take {label} has no base or corrected mesh to colour with --error-map "
                         f"(it has: {', '.join(take.meshes())})")
    truth = series["GroundTruth"].points() if "GroundTruth" in series else take.read_mesh("GroundTruth")
    tfaces = series["GroundTruth"].faces if "GroundTruth" in series else take.read_faces("GroundTruth")
    if truth.shape[0] != take.num_frames:
        raise InputError(f"take {label}: GroundTruth has {truth.shape[0]} frames, the take has {take.num_frames}")
    corr = _correspondence(take, tfaces, error_metric == "correspondence", label) \
        if error_metric != "surface" else None
    out = {}
    for w in targets:
        pts = series[w].points()
        if corr is not None and len(corr[0]) == pts.shape[1]:
            out[w] = (correspondence_error(pts, truth, tfaces, *corr), "correspondence")
        elif error_metric == "correspondence":
            raise InputError(f"take {label}: the subject's correspondence has {len(corr[0])} vertices, "
                             f"{w} has {pts.shape[1]}")
        else:
            out[w] = (surface_distance(pts, truth, tfaces), "surface")
    return out


def _correspondence(take, truth_faces, required: bool, label):
    """(tri, bary) of the subject's registration embedding, or None when absent (InputError if required)."""
    subj = take.subject
    if subj is None or CORRESPONDENCE_GROUP not in subj.array_groups():
        if required:
            raise InputError(f"take {label}: the subject has no registration embedding (array group "
                             f"'{CORRESPONDENCE_GROUP}'); use --error-metric surface")
        return None
    arrays = subj.read_arrays(CORRESPONDENCE_GROUP)
    if "tri" not in arrays or "bary" not in arrays:
        if required:
            raise InputError(f"subject {subj.name}: array group '{CORRESPONDENCE_GROUP}' lacks tri/bary")
        return None
    tri = np.asarray(arrays["tri"]).astype(np.int64).reshape(-1)
    bary = np.asarray(arrays["bary"], dtype=np.float64)
    if bary.shape != (len(tri), 3) or (len(tri) and (tri.min() < 0 or tri.max() >= len(truth_faces))):
        raise InputError(f"subject {subj.name}: correspondence tri/bary do not match the truth topology "
                         f"({len(truth_faces)} triangles)")
    return tri, bary


def _build_stage(take, series, errors, vmax, metric, cam_objs, normals, clips, sidecars, stem, plate_cam,
                 plate_files, result, workers):
    """The export's root layer; the clip layers and plate frames go to the staged sidecar folders
    ``sidecars[kind] = (folder to fill, final name)``, referenced by their final names."""
    from pxr import Kind, Sdf, Usd, UsdGeom, Vt

    from liplab.dataset._layer import author_stage_metadata
    from liplab.dataset.cameras import camera_to_usd

    F, start = result.frames, result.start
    layer = Sdf.Layer.CreateAnonymous(f"{stem}.usdc")
    stage = Usd.Stage.Open(layer, Usd.Stage.LoadAll)
    root = UsdGeom.Xform.Define(stage, ROOT).GetPrim()
    Usd.ModelAPI(root).SetKind(Kind.Tokens.assembly)
    geom = UsdGeom.Xform.Define(stage, GEOMETRY).GetPrim()
    Usd.ModelAPI(geom).SetKind(Kind.Tokens.component)
    if take.subject is not None:
        root.CreateAttribute("liplab:dataset", Sdf.ValueTypeNames.String).Set(take.subject.dataset.root.name)
        root.CreateAttribute("liplab:subject", Sdf.ValueTypeNames.String).Set(take.subject.name)
    root.CreateAttribute("liplab:take", Sdf.ValueTypeNames.String).Set(take.name)
    root.CreateAttribute("liplab:format", Sdf.ValueTypeNames.String).Set(EXPORT_FORMAT)
    root.CreateAttribute("liplab:version", Sdf.ValueTypeNames.Int).Set(EXPORT_VERSION)
    author_stage_metadata(stage, "Take", fps=take.fps, start=start, end=start + F - 1)
    custom = {"liplab:exporter": "liplab export", "liplab:take": _take_label(take)}
    if vmax is not None:
        custom.update({"liplab:errorRangeCm": Vt.FloatArray([0.0, vmax]), "liplab:errorColormap": COLORMAP,
                       "liplab:errorMetric": metric})
    layer.customLayerData = custom

    # ---- static mesh data in the main layer; time-sampled attributes declared here, values per chunk
    decls = {}
    for which, s in series.items():
        path = f"{GEOMETRY}/{export_prim_name(which)}"
        mesh = UsdGeom.Mesh.Define(stage, path)
        prim = mesh.GetPrim()
        faces = s.faces
        mesh.CreateSubdivisionSchemeAttr().Set(UsdGeom.Tokens.none)
        mesh.CreateOrientationAttr().Set(UsdGeom.Tokens.rightHanded)
        mesh.CreateFaceVertexCountsAttr().Set(Vt.IntArray.FromNumpy(np.full(len(faces), 3, np.int32)))
        mesh.CreateFaceVertexIndicesAttr().Set(Vt.IntArray.FromNumpy(np.ascontiguousarray(faces.reshape(-1))))
        prim.CreateAttribute("liplab:which", Sdf.ValueTypeNames.String).Set(which)
        pv_api = UsdGeom.PrimvarsAPI(mesh)
        uv = s.uv
        if uv is not None:
            interp = UsdGeom.Tokens.faceVarying if uv.ndim == 3 else UsdGeom.Tokens.vertex
            pv_api.CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, interp).Set(
                Vt.Vec2fArray.FromNumpy(np.ascontiguousarray(uv.reshape(-1, 2), dtype=np.float32)))
        attrs = {"points": mesh.CreatePointsAttr(), "extent": mesh.CreateExtentAttr()}
        if normals:
            attrs["normals"] = mesh.CreateNormalsAttr()
            mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
        color = pv_api.CreatePrimvar("displayColor", Sdf.ValueTypeNames.Color3fArray)
        if which in errors:
            color.SetInterpolation(UsdGeom.Tokens.vertex)
            attrs["primvars:displayColor"] = color.GetAttr()
            err_pv = pv_api.CreatePrimvar("liplab:errorCm", Sdf.ValueTypeNames.FloatArray, UsdGeom.Tokens.vertex)
            attrs["primvars:liplab:errorCm"] = err_pv.GetAttr()
            prim.CreateAttribute("liplab:errorRangeCm", Sdf.ValueTypeNames.Float2).Set((0.0, vmax))
            prim.CreateAttribute("liplab:errorColormap", Sdf.ValueTypeNames.String).Set(COLORMAP)
            prim.CreateAttribute("liplab:errorMetric", Sdf.ValueTypeNames.String).Set(errors[which][1])
        else:
            color.SetInterpolation(UsdGeom.Tokens.constant)
            color.Set(Vt.Vec3fArray([MESH_COLORS[which.split("/")[0]]]))
        decls[which] = {name: (a.GetName(), a.GetTypeName()) for name, a in attrs.items()}

    # ---- per-frame values: main layer, or one clip layer per chunk of `clips` frames
    chunk = clips if clips else F
    clip_dir, clip_name = sidecars.get("clips", (None, None))
    clip_paths = []
    if clips:
        clip_dir.mkdir()
    pool = ThreadPoolExecutor(max_workers=max(1, workers))
    try:
        # extents and normals are computed by the workers, block by block, while this thread authors
        pipe = _Pipeline(pool, series, chunk, normals, result.label, lookahead=2 * max(1, workers) + 2)
        for k, a in enumerate(range(0, F, chunk)):
            b = min(F, a + chunk)
            if clips:
                clip_layer = Sdf.Layer.CreateAnonymous(f"clip_{k:04d}.usdc")
                target = Usd.Stage.Open(clip_layer, Usd.Stage.LoadAll)
            else:
                target = stage
            for which, s in series.items():
                path = f"{GEOMETRY}/{export_prim_name(which)}"
                prim = target.GetPrimAtPath(path) if not clips else target.OverridePrim(path)
                for a2, ext, nrm in pipe.blocks(which, b):
                    b2 = a2 + len(ext)
                    values = {"points": s.vt[a2:b2], "extent": ext}
                    if nrm is not None:
                        values["normals"] = nrm
                    if which in errors:
                        err = errors[which][0][a2:b2]
                        values["primvars:displayColor"] = error_colors(err, vmax)
                        values["primvars:liplab:errorCm"] = np.ascontiguousarray(err, np.float32)
                    _author_samples(prim, decls[which], values, start + a2)
            if clips:
                name = f"clip_{k:04d}.usdc"
                _export_layer(target.GetRootLayer(), clip_dir / name)
                clip_paths.append(f"./{clip_name}/{name}")
                del target, prim
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    if clips:
        _write_manifest(clip_dir, clip_paths)
        result.clips = len(clip_paths)

    # ---- cameras and plate
    if cam_objs:
        UsdGeom.Xform.Define(stage, CAMERAS)
        for name, cam in cam_objs.items():
            camera_to_usd(stage, f"{CAMERAS}/{name}", cam)
    if plate_cam is not None:
        plate_dir, plate_name = sidecars["plate"]
        _author_plate(stage, cam_objs[plate_cam], series, plate_files, plate_dir, f"./{plate_name}", start)
    layer = stage.GetRootLayer()
    del stage, geom, root
    if clips:
        _author_clip_metadata(layer, clip_paths, chunk, start, F, clip_name)
    return layer


class _Pipeline:
    """Extents (and normals) of every exported mesh, block by block, computed by a thread pool a few
    blocks ahead of the thread that authors them.

    Blocks are submitted in exactly the order they are authored (clip by clip, mesh by mesh), at most
    ``lookahead`` at a time, and normal buffers are recycled once authored: memory stays bounded and a
    3,000-frame take does not fault in a fresh gigabyte for its normals.
    """

    def __init__(self, pool, series: dict, chunk: int, normals: bool, label: str, lookahead: int):
        self.pool, self.series, self.normals, self.label = pool, series, normals, label
        self.kernels = {w: _NormalsKernel(s.faces, s.V, _normals_block(len(s.faces))) for w, s in series.items()}
        F = len(next(iter(series.values())).views)
        self.order = collections.deque(
            (w, a, min(a + self.kernels[w].C, c0 + chunk, F))  # blocks never straddle a clip boundary
            for c0 in range(0, F, chunk) for w in series
            for a in range(c0, min(c0 + chunk, F), self.kernels[w].C))
        self.free = {w: [] for w in series}
        self.pending = collections.deque()
        for _ in range(max(1, lookahead)):
            self._submit()

    def _submit(self) -> None:
        if not self.order:
            return
        w, a, b = self.order.popleft()
        buf = None
        if self.normals:
            k = self.kernels[w]
            buf = self.free[w].pop() if self.free[w] else np.empty((k.C, k.V, 3), np.float32)
        self.pending.append((w, a, buf, self.pool.submit(self._run, w, a, b, buf)))

    def _run(self, which: str, a: int, b: int, buf):
        views = self.series[which].views[a:b]
        for i, v in enumerate(views):  # the take's own arrays: refuse NaN/Inf instead of exporting them
            if not np.isfinite(v).all():
                raise InputError(f"take {self.label}: {which} frame {a + i} has NaN or Inf coordinates")
        ext = np.empty((b - a, 2, 3), np.float32)
        nrm = buf[:b - a] if buf is not None else None
        self.kernels[which].run(views, nrm, ext)
        return ext, nrm

    def blocks(self, which: str, stop: int):
        """Yield (first frame, extent, normals) of ``which``'s next blocks that start before ``stop``."""
        while self.pending and self.pending[0][0] == which and self.pending[0][1] < stop:
            w, a, buf, fut = self.pending.popleft()
            ext, nrm = fut.result()  # re-raises a worker's error
            self._submit()
            yield a, ext, nrm
            if buf is not None:  # authored (copied into USD arrays): reuse the buffer
                self.free[w].append(buf)


def _author_samples(prim, decl, values, t0) -> None:
    """Time samples ``t0 + i`` of every attribute in ``values`` ((n, ...) arrays) on ``prim``."""
    from pxr import Sdf, Usd, Vt

    with Sdf.ChangeBlock():  # no per-sample change notification
        for key, arr in values.items():
            name, type_name = decl[key]
            attr = prim.GetAttribute(name)
            if not attr:  # clip layer: an over with the same attribute name and type
                attr = prim.CreateAttribute(name, type_name, custom=False)
            if isinstance(arr, list):  # USD arrays already (the take's points): shared, not copied
                for i, v in enumerate(arr):
                    attr.Set(v, Usd.TimeCode(t0 + i))
                continue
            conv = Vt.FloatArray.FromNumpy if arr.ndim == 2 else Vt.Vec3fArray.FromNumpy
            for i in range(len(arr)):
                attr.Set(conv(arr[i]), Usd.TimeCode(t0 + i))


def _write_manifest(clip_dir: Path, clip_paths: list[str]) -> None:
    """``manifest.usda``: the attributes the clips provide (declarations only, no values)."""
    from pxr import Sdf, Usd, UsdGeom

    layers = [Sdf.Layer.OpenAsAnonymous(str(clip_dir / Path(p).name)) for p in clip_paths]
    manifest = Usd.ClipsAPI.GenerateClipManifestFromLayers(layers, Sdf.Path(GEOMETRY))
    man_stage = Usd.Stage.Open(manifest)
    UsdGeom.SetStageMetersPerUnit(man_stage, 0.01)
    UsdGeom.SetStageUpAxis(man_stage, UsdGeom.Tokens.y)
    _export_layer(manifest, clip_dir / "manifest.usda")


def _author_clip_metadata(layer, clip_paths, chunk, start, F, folder: str) -> None:
    """``clips`` metadata on /Take/Geometry, authored on the layer itself: authoring it through a live
    stage would make USD try (and fail, loudly) to open the clips relative to the anonymous layer."""
    from pxr import Sdf, Vt

    t0, t1 = float(start), float(start + F - 1)
    layer.GetPrimAtPath(GEOMETRY).SetInfo("clips", {"default": {
        "assetPaths": Sdf.AssetPathArray([Sdf.AssetPath(p) for p in clip_paths]),
        "primPath": GEOMETRY,
        "active": Vt.Vec2dArray([(float(start + k * chunk), float(k)) for k in range(len(clip_paths))]),
        "times": Vt.Vec2dArray([(t0, t0), (t1, t1)]),  # clip time = stage time
        "manifestAssetPath": Sdf.AssetPath(f"./{folder}/manifest.usda"),
    }})


def _export_layer(layer, path: Path) -> None:
    from pxr import Tf

    try:
        ok = layer.Export(str(path))
    except Tf.ErrorException as err:
        raise InputError(f"could not write {path}: {' '.join(str(err).split())[:200]}") from None
    if not ok:
        raise InputError(f"could not write {path}")


def _author_plate(stage, cam, series, files, folder: Path, rel: str, start: int) -> None:
    """Image plane filling ``cam``'s view just behind the farthest exported vertex, textured per frame."""
    from pxr import Kind, Sdf, Usd, UsdGeom, UsdShade, Vt

    folder.mkdir()
    names = []
    for i, src in enumerate(progress(files, desc="plate frames", total=len(files))):
        name = f"{i:06d}{src.suffix.lower()}"
        shutil.copyfile(src, folder / name)
        names.append(f"{rel}/{name}")
    # depth of the plane: beyond every exported vertex of every frame (in the camera's z), plus 2 cm
    zmax = max(float((v @ cam.R[2].astype(np.float32)).max()) + cam.t[2]
               for s in series.values() for v in s.views)
    depth = max(zmax, 1.0) + 2.0
    W, H = cam.width, cam.height
    px = np.array([[-0.5, H - 0.5], [W - 0.5, H - 0.5], [W - 0.5, -0.5], [-0.5, -0.5]])  # BL BR TR TL
    rays = np.c_[px, np.ones(4)] @ np.linalg.inv(cam.K).T
    corners = (depth * rays - cam.t) @ cam.R  # camera -> world: R^T (x - t)
    st = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]], np.float32)
    # BL -> BR -> TR -> TL is counter-clockwise as seen from the camera (image y points down)
    plate = UsdGeom.Xform.Define(stage, PLATE).GetPrim()
    Usd.ModelAPI(plate).SetKind(Kind.Tokens.component)
    plate.CreateAttribute("liplab:camera", Sdf.ValueTypeNames.String).Set(cam.name)
    plate.CreateAttribute("liplab:depthCm", Sdf.ValueTypeNames.Double).Set(depth)
    mesh = UsdGeom.Mesh.Define(stage, f"{PLATE}/Image")
    mesh.CreateSubdivisionSchemeAttr().Set(UsdGeom.Tokens.none)
    mesh.CreateDoubleSidedAttr().Set(True)
    mesh.CreateFaceVertexCountsAttr().Set(Vt.IntArray([4]))
    mesh.CreateFaceVertexIndicesAttr().Set(Vt.IntArray([0, 1, 2, 3]))
    pts = corners.astype(np.float32)
    mesh.CreatePointsAttr().Set(Vt.Vec3fArray.FromNumpy(pts))
    mesh.CreateExtentAttr().Set(Vt.Vec3fArray.FromNumpy(np.stack([pts.min(0), pts.max(0)])))
    UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                            UsdGeom.Tokens.vertex).Set(Vt.Vec2fArray.FromNumpy(st))
    UsdGeom.Scope.Define(stage, f"{PLATE}/Looks")
    mat = UsdShade.Material.Define(stage, f"{PLATE}/Looks/PlateMaterial")
    surf = UsdShade.Shader.Define(stage, f"{PLATE}/Looks/PlateMaterial/Surface")
    surf.CreateIdAttr("UsdPreviewSurface")
    surf.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(1.0)
    surf.CreateInput("metallic", Sdf.ValueTypeNames.Float).Set(0.0)
    reader = UsdShade.Shader.Define(stage, f"{PLATE}/Looks/PlateMaterial/StReader")
    reader.CreateIdAttr("UsdPrimvarReader_float2")
    reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set("st")
    tex = UsdShade.Shader.Define(stage, f"{PLATE}/Looks/PlateMaterial/Frame")
    tex.CreateIdAttr("UsdUVTexture")
    file_in = tex.CreateInput("file", Sdf.ValueTypeNames.Asset)
    file_in.Set(Sdf.AssetPath(names[0]))  # default: the first frame, for importers that read no samples
    with Sdf.ChangeBlock():
        for i, n in enumerate(names):
            file_in.Set(Sdf.AssetPath(n), Usd.TimeCode(start + i))
    tex.CreateInput("sourceColorSpace", Sdf.ValueTypeNames.Token).Set("sRGB")
    tex.CreateInput("wrapS", Sdf.ValueTypeNames.Token).Set("clamp")
    tex.CreateInput("wrapT", Sdf.ValueTypeNames.Token).Set("clamp")
    tex.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(
        reader.ConnectableAPI(), "result")
    rgb = tex.CreateOutput("rgb", Sdf.ValueTypeNames.Float3)
    surf.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(rgb)
    mat.CreateSurfaceOutput().ConnectToSource(surf.ConnectableAPI(), "surface")
    binding = UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim())
    binding.Bind(mat)


def _write(layer, out: Path, unit, sidecars: dict, is_usdz, validate, result) -> list[Path]:
    """Write the root layer and install the sidecars as one unit (:class:`liplab.io_utils.UnitWriter`):
    validated before the rename that commits it; old sidecar folders of ``out`` go after the commit."""
    if is_usdz:
        from pxr import Sdf

        inner = unit.dir / f"{out.stem}.usdc"
        _export_layer(layer, inner)

        def write_package(tmp: Path) -> None:
            writer = Sdf.ZipFileWriter.CreateNew(str(tmp))
            writer.AddFile(str(inner), inner.name)  # the root layer must come first
            for folder, name in sidecars.values():
                for f in sorted(folder.rglob("*")):
                    if f.is_file():
                        writer.AddFile(str(f), f"{name}/{f.relative_to(folder).as_posix()}")
            if not writer.Save():
                raise InputError(f"could not write the package {out}")
            del writer
            if validate:
                result.warnings = _validate(tmp, out)

        unit.commit(write_package)
        return [out]

    def write_layer(tmp: Path) -> None:
        _export_layer(layer, tmp)
        if validate:
            result.warnings = _validate(tmp, out)

    unit.commit(write_layer, remove=old_sidecars(out) if unit.overwrite else [])
    files = []
    for _, name in sidecars.values():
        files += sorted(f for f in (out.parent / name).rglob("*") if f.is_file())
    return [out] + files


def old_sidecars(out: Path) -> list[str]:
    """Sidecar folders an earlier export to ``out`` may have written: ``<stem>_plate`` / ``<stem>_clips`` /
    ``<stem>_residual`` (``--as blendshapes --keep-residual``),
    or ``-2``, ``-3``... versions of them (a re-export writes beside the old set, see UnitWriter)."""
    import re

    pat = re.compile(rf"^{re.escape(out.stem)}_(plate|clips|residual)(-\d+)?$")
    return sorted(p.name for p in out.parent.iterdir() if pat.match(p.name) and p.is_dir())


def _validate(tmp: Path, out: Path) -> list[str]:
    """UsdValidation on the written (temporary) file: errors raise, warnings are returned."""
    from liplab.dataset.validate import usd_validation_errors

    found = usd_validation_errors(tmp)
    errs = [f"[{name}] {msg}" for sev, name, msg in found if sev == "error"]
    if errs:
        raise LiplabError(f"export {out.name} failed USD validation ({len(errs)} error(s)); first: {errs[0]}")
    return [f"[{name}] {msg}" for sev, name, msg in found if sev != "error"]
