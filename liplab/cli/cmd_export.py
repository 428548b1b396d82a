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

Stage: centimetres (metersPerUnit 0.01), Y up, fps and frame range of the take,
defaultPrim /Take. The file is validated with pxr.UsdValidation before it replaces
--out; a failed export leaves nothing behind."""


def add_arguments(p):
    p.add_argument("take", help="DATASET/SUBJECT/TAKE, or a take file (.usdc)")
    p.add_argument("--out", type=Path, required=True, help="output file: .usd, .usda, .usdc or .usdz")
    p.add_argument("--what", default=None, metavar="KINDS",
                   help="comma-separated subset of base,corrected,truth (default: every mesh present)")
    p.add_argument("--model", default=None, help="export only this model's corrected mesh")
    p.add_argument("--error-map", action="store_true",
                   help="colour base/corrected meshes by their per-vertex error vs the truth (cm)")
    p.add_argument("--error-metric", choices=("auto", "correspondence", "surface"), default="auto",
                   help="per-vertex error: distance to the corresponding truth point, or to the truth "
                        "surface (auto: correspondence when the subject has one)")
    p.add_argument("--error-range", type=float, default=None, metavar="CM",
                   help="upper end of the colour range in cm (default: 99th percentile of the errors)")
    p.add_argument("--plate", nargs="?", const=True, default=None, metavar="CAM",
                   help="add the frames of camera CAM (default: mono) as an image plane behind the face")
    p.add_argument("--clips", type=int, default=None, metavar="N",
                   help="write the per-frame data as value clips of N frames each")
    p.add_argument("--no-normals", dest="normals", action="store_false", help="do not author vertex normals")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output")
    p.add_argument("--no-validate", dest="validate", action="store_false",
                   help="skip pxr.UsdValidation of the written file")


def run(args) -> int:
    from liplab.dataset.export import export_take, open_take
    from liplab.log import log, warn

    take = open_take(args.take)
    res = export_take(take, args.out, what=args.what, model=args.model, error_map=args.error_map,
                      error_metric=args.error_metric, error_range=args.error_range, plate=args.plate,
                      clips=args.clips, normals=args.normals, overwrite=args.overwrite, validate=args.validate)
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
