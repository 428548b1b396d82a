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
``customLayerData``. The error of a vertex is its distance to the corresponding truth point (with a
registration embedding) or to the truth surface (:mod:`liplab.dataset.export_select`).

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

The export is three steps, one module each: :mod:`~liplab.dataset.export_select` reads and checks everything
that is exported (meshes, plate camera, points, error maps) before anything is written;
:mod:`~liplab.dataset.export_author` builds the stage in memory (normals and extents by worker threads a few
blocks of frames ahead of the authoring thread: a 3,000-frame take of a 10,000-vertex mesh exports in about
3 CPU-seconds, ``liplab bench export``); :mod:`~liplab.dataset.export_write` writes it.

In Blender 5 (bpy 5.0.1, checked by tests/test_export_dcc.py) every mesh imports as an object with a
Mesh Sequence Cache modifier, the scene's frame range becomes the take's time codes, the root object
carries the 0.01 scale (1 cm = 0.01 m) and the Y-up to Z-up rotation, the UVs become the UV map "st",
``displayColor`` a colour attribute and ``liplab:errorCm`` a float attribute (both animated), and the
cameras get the 35 mm-equivalent focal length on a 36 mm sensor. Blender's importer ignores
``framesPerSecond`` (time code = frame number): set the scene's frame rate to the take's fps.

Writing is atomic, the USD file and its sidecar folders as one unit (:class:`liplab.io_utils.UnitWriter`,
details in :mod:`liplab.dataset.export_write`): at every moment, even after a kill, the USD file in place
references a complete set of sidecars, the old or the new; a failed export leaves nothing behind. Exports
never write over a dataset's own layers (dataset.usda, subject.usda, takes).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from liplab.dataset.export_author import EXPORT_FORMAT, EXPORT_VERSION, GEOMETRY, build_stage, export_prim_name
from liplab.dataset.export_select import (ERROR_METRICS, WHAT_CHOICES, auto_error_range, correspondence_error,
                                          error_colors, error_maps, open_take, plate_camera, read_series,
                                          select_meshes, surface_distance, take_label)
from liplab.dataset.export_write import (SUFFIXES, check_not_dataset, check_out, check_sidecars, os_error,
                                         stage_sidecars, write_export)
from liplab.errors import InputError
from liplab.io_utils import UnitWriter

__all__ = ["ExportResult", "export_take", "open_take", "select_meshes", "export_prim_name", "error_colors",
           "auto_error_range", "correspondence_error", "surface_distance", "WHAT_CHOICES", "ERROR_METRICS", "SUFFIXES",
           "EXPORT_FORMAT", "EXPORT_VERSION"]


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
    check_out(out, overwrite)
    if error_metric not in ERROR_METRICS:
        raise InputError(f"unknown error metric {error_metric!r}: use {', '.join(ERROR_METRICS)}")
    if clips is not None and clips != 0 and (int(clips) != clips or clips < 1):
        raise InputError(f"--clips must be a positive number of frames per clip, got {clips}")
    clips = int(clips or 0)
    if error_range is not None and not (np.isfinite(error_range) and error_range > 0):
        raise InputError(f"--error-range must be a positive number of cm, got {error_range}")
    label = take_label(take)
    check_not_dataset(out, take, label)
    F = take.num_frames
    if F == 0:
        raise InputError(f"take {label} has no frames")
    meshes = select_meshes(take, what, model)
    kinds = []
    if clips:
        kinds.append("clips")
    plate_cam = plate_camera(take, plate) if plate not in (None, False) else None
    if plate_cam is not None:
        kinds.append("plate")
    check_sidecars(out, kinds, overwrite)

    # -------- data (everything is read and checked before anything is written)
    series = {w: read_series(take, w, F, label) for w in meshes}
    errors, metric, vmax = {}, None, None
    if error_map:
        errors = error_maps(take, meshes, series, error_metric, label)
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

    result = ExportResult(path=out, label=label, meshes=meshes,
                          prims=[f"{GEOMETRY}/{export_prim_name(w)}" for w in meshes], frames=F, fps=take.fps,
                          start=take.start, cameras=cams, plate=plate_cam, error_metric=metric,
                          error_range_cm=(0.0, vmax) if vmax is not None else None)
    try:
        with UnitWriter(out, "export", overwrite=overwrite) as unit:
            sidecars = stage_sidecars(unit, out, kinds)
            layer = build_stage(take, series, errors, vmax, metric, cam_objs, normals, clips, sidecars, out.stem,
                                plate_cam, plate_files, result, workers)
            files = write_export(layer, out, unit, sidecars, validate=validate, result=result)
            del layer
    except OSError as err:
        raise os_error(err, out) from None
    result.files = files
    result.seconds = time.perf_counter() - t_start
    return result
