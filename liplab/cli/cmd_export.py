"""`liplab export TAKE --out take.usd[a|c|z]`: one self-contained USD of a take for DCC tools."""

from __future__ import annotations

from pathlib import Path

NAME = "export"
HELP = "export a take's meshes, cameras and plate to one USD file (.usd/.usda/.usdc/.usdz) for DCC tools"
DESCRIPTION = """Export a take (DATASET/SUBJECT/TAKE or a take file .usdc) to one self-contained USD file.

Meshes (--what, default: all present): truth (GroundTruth), base (Coarse, the
tracker) and corrected (Corrected/<model>; --model picks one), as time-sampled
UsdGeom.Mesh prims under /Take/Geometry: topology once, points, extent and
vertex normals per frame, UVs (primvars:st) when the take has them. Cameras
under /Take/Cameras with the calibrated focal length and apertures.

--error-map colours base/corrected meshes by their per-vertex error against the
truth (viridis; primvars:displayColor, and the raw error in cm as
primvars:liplab:errorCm; the range is in liplab:errorRangeCm). The error is the
distance to the corresponding truth point when the subject has a registration
embedding (array group 'correspondence'), else the distance to the truth surface.

--plate adds the camera's frames as a textured image plane behind the face
(frames copied to <out>_plate/, or packaged in a .usdz). The texture file is
time-sampled; importers without texture animation (Blender) show the first frame.

--clips N splits the per-frame data into value clips of N frames
(<out>_clips/clip_*.usdc + manifest.usda).

--as blendshapes writes the corrected mesh (--model) as a UsdSkel rig instead:
the subject's tracker neutral as the skinned mesh, the tracker model's expression
blendshapes plus --correctives PCA corrective lip shapes (from the subject's
corrected training takes, else from the take itself) as UsdSkelBlendShapes, the
per-frame blendShapeWeights by bounded least squares (expression weights in
--bounds), the head pose on the root joint. The residual to the exact corrected
mesh is logged and stored per frame (liplab:residualMaxCm, liplab:residualMeanCm);
--keep-residual adds the exact mesh as a point-cache sublayer (<out>_residual/).
Blender ignores the frame rate: import with liplab/dataset/blender_import.py.

Stage: centimetres (metersPerUnit 0.01), Y up, fps and frame range of the take,
defaultPrim /Take. The file is validated with pxr.UsdValidation before it replaces
--out; a failed export leaves nothing behind."""


def add_arguments(p):
    p.add_argument("take", help="DATASET/SUBJECT/TAKE, with or without .usdc")
    p.add_argument("--out", type=Path, required=True, help="output file: .usd, .usda, .usdc or .usdz")
    p.add_argument("--as", dest="as_", choices=("meshes", "blendshapes"), default="meshes",
                   help="meshes: time-sampled meshes (default); blendshapes: the corrected mesh as a UsdSkel "
                        "blendshape rig")
    p.add_argument("--what", default=None, metavar="KINDS",
                   help="comma-separated subset of base,corrected,truth (default: every mesh present)")
    p.add_argument("--model", default=None, help="export only this model's corrected mesh")
    p.add_argument("--error-map", action="store_true",
                   help="colour base/corrected meshes by their per-vertex error vs the truth (cm)")
    p.add_argument("--error-metric", choices=("auto", "correspondence", "surface"), default=None,
                   help="per-vertex error: distance to the corresponding truth point, or to the truth "
                        "surface (auto: correspondence when the subject has one)")
    p.add_argument("--error-range", type=float, default=None, metavar="CM",
                   help="upper end of the colour range in cm (default: 99th percentile of the errors)")
    p.add_argument("--plate", nargs="?", const=True, default=None, metavar="CAM",
                   help="add the frames of camera CAM (default: mono) as an image plane behind the face")
    p.add_argument("--clips", type=int, default=None, metavar="N",
                   help="write the per-frame data as value clips of N frames each")
    p.add_argument("--no-normals", dest="normals", action="store_false", default=None,
                   help="do not author vertex normals")
    p.add_argument("--correctives", type=int, default=None, metavar="N",
                   help="--as blendshapes: number of corrective PCA lip shapes (default 8)")
    p.add_argument("--bounds", default=None, metavar="LO,HI",
                   help="--as blendshapes: bounds of the expression weights (default 0,1)")
    p.add_argument("--keep-residual", action="store_true", default=None,
                   help="--as blendshapes: add the exact corrected mesh as a point-cache sublayer")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output")
    p.add_argument("--no-validate", dest="validate", action="store_false",
                   help="skip pxr.UsdValidation of the written file")


MESH_ONLY = {"what": "--what", "error_map": "--error-map", "error_metric": "--error-metric",
             "error_range": "--error-range", "plate": "--plate", "clips": "--clips", "normals": "--no-normals"}
RIG_ONLY = {"correctives": "--correctives", "bounds": "--bounds", "keep_residual": "--keep-residual"}


def _given(args, options: dict) -> list[str]:
    return [flag for dest, flag in options.items() if getattr(args, dest, None) not in (None, False)]


def _take_path(spec: str) -> str:
    """The take file ``spec`` names, in the forms info and validate accept; export needs one take."""
    from liplab.dataset.select import resolve_target
    from liplab.errors import InputError

    kind, path = resolve_target(spec)
    if kind != "take":
        raise InputError(f"{spec} is a {'USD file' if kind == 'usd' else kind}: export writes one take "
                         f"(DATASET/SUBJECT/TAKE, with or without .usdc)")
    return str(path)


def run(args) -> int:
    from liplab.dataset.export import export_take, open_take
    from liplab.errors import InputError
    from liplab.log import log, warn

    args.take = _take_path(args.take)

    if args.as_ == "blendshapes":
        bad = _given(args, MESH_ONLY) + (["--no-normals"] if args.normals is False else [])
        if bad:
            raise InputError(f"{', '.join(dict.fromkeys(bad))} cannot be used with --as blendshapes (a rig of the "
                             f"corrected mesh)")
        return _run_blendshapes(args, open_take(args.take), log, warn)
    bad = _given(args, RIG_ONLY)
    if bad:
        raise InputError(f"{', '.join(bad)} can only be used with --as blendshapes")
    take = open_take(args.take)
    res = export_take(take, args.out, what=args.what, model=args.model, error_map=args.error_map,
                      error_metric=args.error_metric or "auto", error_range=args.error_range, plate=args.plate,
                      clips=args.clips, normals=args.normals is not False, overwrite=args.overwrite,
                      validate=args.validate)
    parts = [f"{', '.join(res.meshes)} x {res.frames} frames at {res.fps:g} fps "
             f"(time codes {res.start}..{res.start + res.frames - 1})",
             f"{len(res.cameras)} camera(s)"]
    if res.error_range_cm is not None:
        parts.append(f"error map ({res.error_metric}, 0..{res.error_range_cm[1]:g} cm)")
    if res.plate:
        parts.append(f"plate from {res.plate}")
    if res.clips:
        parts.append(f"{res.clips} value clip(s)")
    log(f"wrote {res.path} ({'; '.join(parts)}) in {res.seconds:.1f} s")
    if len(res.files) > 1 and res.path.suffix != ".usdz":
        folders = sorted({str(f.parent) for f in res.files[1:]})
        log(f"with {len(res.files) - 1} sidecar file(s) in {', '.join(folders)}")
    if args.validate:
        log(f"pxr.UsdValidation: no errors, {len(res.warnings)} warning(s)")
        for w in res.warnings:
            warn(w)
    print(res.path)
    return 0


def _run_blendshapes(args, take, log, warn) -> int:
    import numpy as np

    from liplab.dataset.skel import DEFAULT_CORRECTIVES, export_blendshapes

    res = export_blendshapes(take, args.out, model=args.model,
                             correctives=DEFAULT_CORRECTIVES if args.correctives is None else args.correctives,
                             bounds=args.bounds if args.bounds is not None else (0.0, 1.0),
                             keep_residual=bool(args.keep_residual), overwrite=args.overwrite, validate=args.validate)
    n_corr = len(res.shape_names) - res.expression_shapes
    src = (f"{len(res.corrective_takes)} corrected training take(s)" if res.corrective_source == "training"
           else "the take itself (no corrected training take)")
    log(f"wrote {res.path} (blendshape rig of {res.which}: {res.expression_shapes} expression + {n_corr} "
        f"corrective blend shapes ({res.correctives} PCA components of {src}), {res.frames} frames at "
        f"{res.fps:g} fps (time codes {res.start}..{res.start + res.frames - 1}); {len(res.cameras)} camera(s)) "
        f"in {res.seconds:.1f} s (weight solve {res.solve_seconds:.1f} s)")
    rmax, rmean = res.residual_max_cm, res.residual_mean_cm
    worst = int(np.argmax(rmax))
    log(f"residual to the exact {res.which} (cm, per frame; liplab:residualMaxCm / liplab:residualMeanCm): "
        f"max {rmax.max():.3g} (frame {worst}), mean {rmean.mean():.3g}, median of the per-frame max "
        f"{np.median(rmax):.3g}")
    if len(rmax) <= 24:
        log("per-frame max residual (cm): " + " ".join(f"{v:.3g}" for v in rmax))
    if res.solve_fallback:
        warn(f"{res.solve_fallback} frame(s) of the weight solve were finished by scipy.optimize.lsq_linear")
    if len(res.files) > 1 and res.path.suffix != ".usdz":
        log(f"with the residual point-cache layer {res.files[1]}")
    if args.validate:
        log(f"pxr.UsdValidation: no errors, {len(res.warnings)} warning(s)")
        for w in res.warnings:
            warn(w)
    print(res.path)
    return 0
