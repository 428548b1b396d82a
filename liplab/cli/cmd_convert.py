"""`liplab convert ...`: import capture data into a dataset take, or export a take's mesh."""

from __future__ import annotations

import argparse
from pathlib import Path

NAME = "convert"
HELP = "import meshes, images, cameras or NPZ arrays into a dataset take (or export a take's mesh)"
DESCRIPTION = """Import your capture data into a liplab dataset (OpenUSD), or export it back out.

  liplab convert meshes  DIR        --dataset D --subject S --take T --as GroundTruth|Coarse
  liplab convert images  DIR|VIDEO  --dataset D --subject S --take T --camera NAME
  liplab convert cameras FILE.json|yaml --dataset D --subject S --take T
  liplab convert npz     FILE.npz   --dataset D --subject S --take T --as GroundTruth|Coarse
  liplab convert export-mesh --dataset D --subject S --take T --which GroundTruth OUT(.npz|/folder)

A conversion reads and checks all of its input first, then writes one take file
atomically. A new take name creates a take (and the dataset and subject if
needed). An existing take is never modified unless you say how: --add adds the
data to it (replacing data of the same kind also needs --overwrite), --overwrite
alone replaces the whole take. Ctrl-C or kill during a conversion leaves the
previous take as it was. Units are centimetres (--units converts)."""

MESH_CHOICES = ["GroundTruth", "Coarse"]


def _take_options(p: argparse.ArgumentParser, *, fps: bool = True) -> None:
    g = p.add_argument_group("target take")
    g.add_argument("--dataset", required=True, type=Path, help="dataset folder (created if missing)")
    g.add_argument("--subject", required=True, help="subject name, e.g. S1 (added if missing)")
    g.add_argument("--take", required=True, help="take name, e.g. T01 (file <dataset>/<subject>/<take>.usdc)")
    if fps:
        g.add_argument("--fps", type=float, default=None, help="frame rate of a new take (default 30, or the "
                                                                  "video's)")
        g.add_argument("--start", type=int, default=None, help="first frame number of a new take (default 0)")
    g.add_argument("--add", action="store_true", help="add to an existing take instead of creating one")
    g.add_argument("--overwrite", action="store_true",
                   help="replace existing data (with --add: the same mesh/camera; without: the whole take)")


def _mesh_which(value: str) -> str:
    if value in MESH_CHOICES or value.startswith("Corrected/"):
        return value
    raise argparse.ArgumentTypeError("use GroundTruth, Coarse or Corrected/<model>")


def add_arguments(p):
    sub = p.add_subparsers(dest="what", metavar="<what>")
    sub.required = True
    fmt = argparse.RawDescriptionHelpFormatter

    m = sub.add_parser("meshes", help="a folder of per-frame OBJ/PLY meshes (one topology) -> a take's mesh",
                       formatter_class=fmt, description="""Import a folder of per-frame OBJ or PLY meshes of one
topology (frame order: natural sort of the file names, so frame2 < frame10).
Polygons are fan-triangulated with a warning unless --no-triangulate.""")
    m.add_argument("folder", type=Path, help="folder of .obj or .ply files")
    m.add_argument("--as", dest="which", type=_mesh_which, default="GroundTruth",
                   help="which mesh: GroundTruth (multi-view capture), Coarse (tracker) or Corrected/<model>")
    m.add_argument("--units", choices=["cm", "mm", "m"], default="cm", help="units of the files (default cm)")
    m.add_argument("--no-triangulate", dest="triangulate", action="store_false",
                   help="refuse non-triangle faces instead of triangulating them")
    _take_options(m)

    i = sub.add_parser("images", help="a folder of images or a video file -> a camera's frames in a take",
                       formatter_class=fmt, description="""Import the frames of one camera from a folder of images
(natural sort of the names) or a video file (decoded with OpenCV). Frames are
stored as PNG under <subject>/frames/<camera>/<take>/ and referenced per frame
from the take.""")
    i.add_argument("source", type=Path, help="folder of images, or a video file")
    i.add_argument("--camera", required=True, help="camera name, e.g. mono or cam0")
    i.add_argument("--kind", choices=["frame", "frameInpainted"], default="frame",
                   help="store as the camera's frames (default) or its inpainted frames")
    _take_options(i)

    c = sub.add_parser("cameras", help="OpenCV camera parameters (JSON/YAML) -> a take's cameras",
                       formatter_class=fmt, description="""Import calibrated pinhole cameras. The file maps camera
names to OpenCV parameters:

  {"cameras": {"cam0": {"K": [[fx,0,cx],[0,fy,cy],[0,0,1]], "dist": [k1,k2,p1,p2,k3],
                        "R": [[...],[...],[...]], "t": [tx,ty,tz], "width": 1920, "height": 1080}}}

with x_cam = R X + t (world in cm unless --units or a top-level "units" key says
otherwise). "rvec" may replace R, "fx fy cx cy" may replace K, "image_size" may
replace width/height.""")
    c.add_argument("file", type=Path, help=".json, .yaml or .yml file")
    c.add_argument("--units", choices=["cm", "mm", "m"], default="cm", help="units of t (default cm)")
    _take_options(c)

    n = sub.add_parser("npz", help="NPZ arrays (points (F,V,3), faces (T,3)) -> a take's mesh",
                       formatter_class=fmt, description="""Import a mesh sequence from an NPZ file with 'points'
(frames, V, 3) and 'faces' (T, 3), optionally 'uv'; for tracker meshes also
'pose' (frames, 4, 4) and 'weights' (frames, K).""")
    n.add_argument("file", type=Path, help=".npz file")
    n.add_argument("--as", dest="which", type=_mesh_which, default="GroundTruth",
                   help="which mesh: GroundTruth, Coarse or Corrected/<model>")
    n.add_argument("--units", choices=["cm", "mm", "m"], default="cm", help="units of the points (default cm)")
    _take_options(n)

    e = sub.add_parser("export-mesh", help="a take's mesh -> NPZ or a folder of OBJ/PLY files",
                       formatter_class=fmt, description="""Export a take's mesh sequence: to an NPZ file (points,
faces, uv, fps, start) when OUT ends in .npz, else to a folder of per-frame OBJ
(or --format ply) files. Coordinates are float32 written exactly (cm).""")
    e.add_argument("out", type=Path, help="output .npz file or folder")
    e.add_argument("--dataset", required=True, type=Path, help="dataset folder")
    e.add_argument("--subject", required=True, help="subject name")
    e.add_argument("--take", required=True, help="take name")
    e.add_argument("--which", type=_mesh_which, default="GroundTruth", help="mesh to export (default GroundTruth)")
    e.add_argument("--format", choices=["npz", "obj", "ply"], default=None, help="default: from OUT")
    e.add_argument("--frames", default=None, metavar="A:B", help="frame range A..B-1 (0-based), default all")
    e.add_argument("--overwrite", action="store_true", help="replace an existing output")


def _frames(spec: str | None):
    from liplab.errors import InputError

    if not spec:
        return None, None
    try:
        a, b = spec.split(":")
        return (int(a) if a else None), (int(b) if b else None)
    except ValueError:
        raise InputError(f"--frames must look like A:B (e.g. 0:100), got {spec!r}") from None


def run(args) -> int:
    from liplab.dataset import convert
    from liplab.log import log

    common = dict(dataset=args.dataset, subject=args.subject, take=args.take)
    if args.what == "export-mesh":
        from liplab.dataset import Dataset

        take = Dataset.open(args.dataset).subject(args.subject).take(args.take)
        a, b = _frames(args.frames)
        summary = convert.export_mesh(take, args.which, args.out, fmt=args.format, start=a, stop=b,
                                      overwrite=args.overwrite)
    else:
        rules = dict(add=args.add, overwrite=args.overwrite, fps=args.fps, start=args.start)
        if args.what == "meshes":
            summary = convert.convert_meshes(args.folder, which=args.which, units=args.units,
                                             triangulate=args.triangulate, **common, **rules)
        elif args.what == "npz":
            summary = convert.convert_npz(args.file, which=args.which, units=args.units, **common, **rules)
        elif args.what == "images":
            summary = convert.convert_images(args.source, camera=args.camera, kind=args.kind, **common, **rules)
        else:
            summary = convert.convert_cameras(args.file, units=args.units, **common, **rules)
    for line in summary.lines:
        log(line)
    return 0
