"""`liplab convert ...`: import capture data into a dataset take, or export a take's mesh."""

from __future__ import annotations

import argparse
from pathlib import Path

NAME = "convert"
HELP = "import your capture (meshes, images, cameras, landmarks, reference, tracker model, labels, manifest)"
DESCRIPTION = """Import your capture data into a liplab dataset (OpenUSD), or export it back out.

  liplab convert meshes   DIR        --dataset D --subject S --take T --as GroundTruth|Coarse
  liplab convert images   DIR|VIDEO  --dataset D --subject S --take T --camera NAME
  liplab convert images   DIR/       --dataset D --subject S --take T     (DIR/<camera>/: every camera)
  liplab convert cameras  FILE.json|yaml|xml --dataset D --subject S --take T
  liplab convert npz      FILE.npz   --dataset D --subject S --take T --as GroundTruth|Coarse
  liplab convert landmarks FILE.csv|DIR.pts|FILE.npz --dataset D --subject S --take T --camera NAME
  liplab convert landmarks DIR/      --dataset D --subject S --take T     (DIR/<camera>.csv: every camera)
  liplab convert labels   FILE.json  --dataset D --subject S --take T
  liplab convert reference MESH --landmarks FILE --dataset D --subject S
  liplab convert tracker-model NEUTRAL --blendshapes DIR|NPZ --landmarks FILE --dataset D
  liplab convert categories FILE.txt --dataset D --subject S --take T
  liplab convert correspondence FILE.npz --dataset D
  liplab convert manifest [FILE.toml] --dataset D
  liplab convert export-files OUT --dataset D
  liplab convert export-mesh --dataset D --subject S --take T --which GroundTruth OUT(.npz|/folder)

A conversion reads and checks all of its input first, then writes one file
atomically. A new take name creates a take (and the dataset and subject if
needed). An existing take is never modified unless you say how: --add adds the
data to it (replacing data of the same kind also needs --overwrite), --overwrite
alone replaces the whole take. Ctrl-C or kill during a conversion leaves the
previous take as it was. Units are centimetres (--units converts from mm, dm, m).
--role and --condition on the converters that create takes record what the take
is for in the dataset manifest (dataset.usda). `liplab info D` says what each
stage still needs. Each command's --help has the file format and an example."""

MESH_CHOICES = ["GroundTruth", "Coarse"]


ROLES = ("reference", "train", "test", "outdoor", "calibration")
UNITS = ("mm", "cm", "dm", "m")


def _units(p, what: str) -> None:
    p.add_argument("--units", choices=UNITS, default="cm", help=f"units of {what} (default cm; liplab stores cm)")


def _role_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("dataset manifest")
    g.add_argument("--role", choices=ROLES, default=None,
                   help="what the take is for: reference (the subject's neutral reference capture), train (learned "
                        "from), test (evaluated on), outdoor (unseen conditions, evaluated), calibration (labelled, "
                        "trains the contour detectors of its condition, never evaluated). Default: kept, or derived "
                        "from the take name (reference, train_*, test_*, outdoor_*, calib_*; else train)")
    g.add_argument("--condition", default=None, metavar="LIGHTING",
                   help="the take's lighting condition, e.g. studio or outdoor_sun (picks the contour detectors)")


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


def _existing_take(p: argparse.ArgumentParser, overwrite_help: str) -> None:
    g = p.add_argument_group("target take (must exist)")
    g.add_argument("--dataset", required=True, type=Path, help="dataset folder")
    g.add_argument("--subject", required=True, help="subject name")
    g.add_argument("--take", required=True, help="take name")
    g.add_argument("--overwrite", action="store_true", help=overwrite_help)


def _toml_example() -> str:
    from liplab.dataset.manifest import TOML_EXAMPLE

    return "\n".join("  " + line for line in TOML_EXAMPLE.splitlines()) + "\n"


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
Polygons are fan-triangulated with a warning unless --no-triangulate; texture
coordinates (vt) are kept.

  liplab convert meshes scans/take1/ --dataset mydata --subject A --take take1 --as GroundTruth --units mm --role train""")
    m.add_argument("folder", type=Path, help="folder of .obj or .ply files")
    m.add_argument("--as", dest="which", type=_mesh_which, default="GroundTruth",
                   help="which mesh: GroundTruth (multi-view capture), Coarse (tracker) or Corrected/<model>")
    _units(m, "the files")
    m.add_argument("--no-triangulate", dest="triangulate", action="store_false",
                   help="refuse non-triangle faces instead of triangulating them")
    _take_options(m)
    _role_options(m)

    i = sub.add_parser("images", help="a folder of images or a video file -> a camera's frames in a take "
                                      "(or a folder of camera folders -> every camera's)",
                       formatter_class=fmt, description="""Import the frames of one camera from a folder of images
(natural sort of the names) or a video file (decoded with OpenCV), named by
--camera. Frames are stored as PNG under <subject>/frames/<camera>/<take>/ and
referenced per frame from the take.

Without --camera, SOURCE is a folder of one sub-folder of images per camera,
each named after its camera (frames/mono/*.png, frames/cam0/*.png, ...): every
camera is imported in one go, the same as one import per camera. All cameras
must have the same number of images (and that of the take); everything is
checked before the take is written, and a refused camera writes nothing.

  liplab convert images video/take1.mp4 --dataset mydata --subject A --take take1 --camera mono --add
  liplab convert images capture/take1/frames/ --dataset mydata --subject A --take take1 --add""")
    i.add_argument("source", type=Path, help="folder of images, a video file, or (without --camera) a folder of "
                                            "one image folder per camera")
    i.add_argument("--camera", default=None,
                   help="camera name, e.g. mono or cam0; required for a video or a folder of images, left out for "
                        "a folder of camera folders (each sub-folder's name is its camera)")
    i.add_argument("--kind", choices=["frame", "frameInpainted"], default="frame",
                   help="store as the camera's frames (default) or its inpainted frames")
    i.add_argument("--tattooed", action="store_true",
                   help="the frames show lip tattoos (studio training takes, §3.2.1): marks the take for `liplab "
                        "inpaint`, which removes them before contour detection")
    _take_options(i)
    _role_options(i)

    c = sub.add_parser("cameras", help="camera calibrations (JSON/YAML, OpenCV FileStorage YAML/XML) -> a take's cameras",
                       formatter_class=fmt, description="""Import calibrated pinhole cameras (OpenCV model: x_cam = R X + t, pixels
= K (x/z, y/z) with lens distortion dist).

liplab's JSON/YAML layout maps camera names to parameters:

  {"cameras": {"cam0": {"K": [[fx,0,cx],[0,fy,cy],[0,0,1]], "dist": [k1,k2,p1,p2,k3],
                        "R": [[...],[...],[...]], "t": [tx,ty,tz], "width": 1920, "height": 1080}}}

"rvec" may replace R, "fx fy cx cy" may replace K, "image_size" may replace
width/height; an optional top-level "units" and "pixel_centre" apply to the file.

OpenCV cv2.FileStorage files (.yaml/.yml with %YAML and !!opencv-matrix, or .xml),
as written by OpenCV's calibration sample, are read with OpenCV itself: one camera
at the top level with camera_matrix (or K), distortion_coefficients (or dist),
R or rvec, t or tvec, image_width and image_height (named by --camera, default
mono), or one such mapping per camera name. Without R/t the camera sits at the
world origin. ROS camera_info YAML ({rows, cols, data} matrices) works too.

Pixel centres: OpenCV puts the centre of the first pixel at (0, 0), liplab at
(0.5, 0.5). --pixel-centre opencv (the default for every camera file) moves
cx and cy by +0.5 px on import, so a 3D point lands on the same image content;
--pixel-centre liplab takes K as it is (e.g. a file liplab wrote).

  liplab convert cameras calib.yml --dataset mydata --subject A --take take1 --camera mono --add --units mm""")
    c.add_argument("file", type=Path, help=".json, .yaml, .yml or .xml file")
    _units(c, "t")
    c.add_argument("--pixel-centre", choices=("opencv", "liplab"), default=None,
                   help="pixel centre convention of K (default: the file's pixel_centre key, else opencv)")
    c.add_argument("--camera", default=None, help="name of the camera of a single-camera file (default: the file's "
                                                 "name/camera_name, else mono)")
    _take_options(c)
    _role_options(c)

    n = sub.add_parser("npz", help="NPZ arrays (points (F,V,3), faces (T,3)) -> a take's mesh",
                       formatter_class=fmt, description="""Import a mesh sequence from an NPZ file with 'points'
(frames, V, 3) and 'faces' (T, 3), optionally 'uv'; for tracker meshes also
'pose' (frames, 4, 4) and 'weights' (frames, K).

  liplab convert npz tracker.npz --dataset mydata --subject A --take take1 --as Coarse --add""")
    n.add_argument("file", type=Path, help=".npz file")
    n.add_argument("--as", dest="which", type=_mesh_which, default="GroundTruth",
                   help="which mesh: GroundTruth, Coarse or Corrected/<model>")
    _units(n, "the points")
    _take_options(n)
    _role_options(n)

    e = sub.add_parser("export-mesh", help="a take's mesh -> NPZ or a folder of OBJ/PLY files",
                       formatter_class=fmt, description="""Export a take's mesh sequence: to an NPZ file (points,
faces, uv, fps, start) when OUT ends in .npz, else to a folder of per-frame OBJ
(or --format ply) files. Coordinates are float32 written exactly (cm); the
mesh's texture coordinates are kept (OBJ vt, PLY s/t or MeshLab's texcoord).

  liplab convert export-mesh --dataset mydata --subject A --take take1 --which GroundTruth out/""")
    e.add_argument("out", type=Path, help="output .npz file or folder")
    e.add_argument("--dataset", required=True, type=Path, help="dataset folder")
    e.add_argument("--subject", required=True, help="subject name")
    e.add_argument("--take", required=True, help="take name")
    e.add_argument("--which", type=_mesh_which, default="GroundTruth", help="mesh to export (default GroundTruth)")
    e.add_argument("--format", choices=["npz", "obj", "ply"], default=None, help="default: from OUT")
    e.add_argument("--frames", default=None, metavar="A:B", help="frame range A..B-1 (0-based), default all")
    e.add_argument("--overwrite", action="store_true", help="replace an existing output")

    lm = sub.add_parser("landmarks", help="68 2D landmarks per frame (OpenFace CSV, iBUG .pts folder, NPZ) -> a take's camera",
                        formatter_class=fmt, description="""Import the 68 iBUG landmarks of every frame of one camera of a take (the
tracker fits to them; the contour stage finds the mouth with them). The take must
have its frames (or calibration) for this camera: the image size is checked.

Formats (--format, default from the name):
  csv   OpenFace-style table: columns x_0..x_67, y_0..y_67, one row per frame;
        optional confidence (rows below --min-confidence get no landmarks),
        success (0 = none) and frame (must count up by one)
  pts   a folder of iBUG 300-W .pts files, one per frame (natural order of names):
          version: 1
          n_points: 68
          {
          x y      (68 lines)
          }
  npz   'landmarks' (frames, 68, 2), optional 'confidence' (frames,) or (frames, 68)

Several cameras at once: without --camera, SOURCE may be a folder of one CSV
per camera, named after it (landmarks/mono.csv, landmarks/cam0.csv, ...); every
file is read and checked before the take is written once (all or nothing), the
same as one import per camera.

Pixel centres: opencv (first pixel's centre at 0; OpenFace, dlib; default for
csv and npz), one-based (at 1; MATLAB, the 300-W .pts; default for pts) or
liplab (at 0.5, as stored). Points must lie inside the image, give or take 5%
of its size (--outside nan drops the ones farther out). Missing points are NaN.

  liplab convert landmarks openface/take1.csv --dataset mydata --subject A --take take1 --camera mono
  liplab convert landmarks capture/take1/landmarks/ --dataset mydata --subject A --take take1""")
    lm.add_argument("source", type=Path, help=".csv file, folder of .pts files, .npz file, or (without --camera) a "
                                             "folder of one <camera>.csv per camera")
    lm.add_argument("--camera", default=None,
                    help="camera the landmarks were detected in (default: mono; left out for a folder of "
                         "<camera>.csv files: each file's name is its camera)")
    lm.add_argument("--format", choices=("csv", "pts", "npz"), default=None, help="default: from the file name")
    lm.add_argument("--pixel-centre", choices=("opencv", "one-based", "liplab"), default=None,
                    help="pixel centre convention of the file (default: opencv for csv/npz, one-based for pts)")
    lm.add_argument("--min-confidence", type=float, default=0.5,
                    help="frames (or points) with a lower confidence get no landmarks (default 0.5)")
    lm.add_argument("--outside", choices=("error", "nan", "keep"), default="error",
                    help="points more than 5%% of the image size outside it: refuse the file (default), drop the "
                         "points (nan), or keep them as they are (keep: a face partly out of the frame whose "
                         "detector extrapolates the hidden points; points more than 50%% out are still refused)")
    _existing_take(lm, "replace the camera's landmarks")

    lb = sub.add_parser("labels", help="lip contour polylines (JSON) of some frames -> <subject>/labels/<take>.json",
                        formatter_class=fmt, description="""Import lip contour labels: the inner and outer lip contours of a few frames
of a take, as polylines, from which `liplab contours train` learns the contour
detectors of the take's condition (train and calibration takes). Schema:

  {"camera": "mono", "image_size": [640, 480],
   "frames": {"12": {"outer": [[[x, y], [x, y], ...]],
                     "inner": [[[x, y], ...]]},
              "40": {...}}}

Frame keys are 0-based frame indices of the take; x right, y down in pixels,
pixel centres at 0.5 (liplab; --pixel-centre opencv converts). Polylines need
at least 2 points, all inside the image; "camera" and "image_size" may be left
out and must otherwise match the take. Written to <subject>/labels/<take>.json.

  liplab convert labels labels/take1.json --dataset mydata --subject A --take take1""")
    lb.add_argument("file", type=Path, help=".json file")
    lb.add_argument("--camera", default=None, help="camera (default: the file's, else mono)")
    lb.add_argument("--pixel-centre", choices=("liplab", "opencv"), default="liplab",
                    help="pixel centre convention of the points (default liplab)")
    _existing_take(lb, "replace the take's labels")

    r = sub.add_parser("reference", help="the neutral HQ mesh with 68 3D landmarks -> the subject's reference capture",
                       formatter_class=fmt, description="""Import a subject's reference capture: the neutral high-quality mesh
(mouth slightly open, no tattoo; OBJ, PLY or NPZ 'points'/'faces'/'uv', in the
world coordinates of the subject's reference take's cameras) and its 68 iBUG
landmarks, written to <subject>/subject.usda /Subject/Reference.

--landmarks: 68 vertex indices (0-based, the file's vertex order; one per line)
or 68 'x y z' lines (the mesh's units), or a .npy / .npz ('landmarks') array.

--lip-mask / --mouth-mask: vertex indices (text) or (V,) bool arrays (.npy/.npz).
When not given they are computed from the landmarks, in the face frame they
define (x: right to left eye, y: up, z: forward; w = mouth width 48-54): lips =
vertices inside the outer-lip loop 48-59 grown by 0.10 w seen from the front and
within 0.20 w of a lip landmark (48-67); mouth = within 0.6 w of a lip vertex.

  liplab convert reference scans/A_neutral.obj --landmarks scans/A_landmarks.txt --dataset mydata --subject A --units mm""")
    r.add_argument("mesh", type=Path, help=".obj, .ply or .npz neutral mesh")
    r.add_argument("--landmarks", type=Path, default=None,
                   help="68 landmarks: vertex indices, x y z points or 'triangle b0 b1 b2' lines; or 'views': "
                        "triangulated by `liplab correspond` from the 2D landmarks of the reference take's studio "
                        "views (then --lip-mask and --mouth-mask are required)")
    r.add_argument("--lip-mask", type=Path, default=None, help="lip vertices (default: from the landmarks)")
    r.add_argument("--mouth-mask", type=Path, default=None, help="mouth-region vertices (default: from the landmarks)")
    _units(r, "the mesh and landmark points")
    r.add_argument("--dataset", required=True, type=Path, help="dataset folder (created if missing)")
    r.add_argument("--subject", required=True, help="subject name (added if missing)")
    r.add_argument("--overwrite", action="store_true", help="replace the subject's reference capture")

    tm = sub.add_parser("tracker-model", help="neutral + blendshape meshes + 68 landmarks -> tracker/model.npz",
                        formatter_class=fmt, description="""Build the monocular tracker's linear face model from a rigged head:
V = neutral + identity_basis . alpha + blendshapes . w (weights 0..1), written to
DATASET/tracker/model.npz (or --out) in liplab's FaceModel format (cm).

--blendshapes: a folder of target meshes (OBJ/PLY, e.g. ARKit's 52: jawOpen.obj,
mouthPucker.obj ...; each the full face with one target at weight 1; names from
the file names) or an NPZ with 'targets' (B, V, 3) absolute shapes or
'blendshapes' (B, V, 3) displacements (optional 'names'). Every shape must have
the neutral's topology (same vertex count and faces), else nothing is written.
--identity: identity directions, the same way (each one standard deviation of
the population; NPZ 'identity_basis' = displacements). Default: three 5%
scalings of the head's width, height and depth (in the landmarks' face frame).
--landmarks: 68 vertex indices (0-based) or 68 points snapped to the surface.

Masks and the outer-lip contour field come from the landmarks unless given:
lips and mouth as for `convert reference`; contour field = r / r_outer(angle)
seen from the front about the outer-lip loop's centre (1 on the outer lip contour
48-59, 0 at the mouth centre, growing across the skin), level 1. A derived
contour that also crosses the mouth region away from the lips is refused.

  liplab convert tracker-model rig/neutral.obj --blendshapes rig/arkit/ --landmarks rig/landmarks.txt --dataset mydata --units mm""")
    tm.add_argument("neutral", type=Path, help="neutral mesh (.obj, .ply, .npz)")
    tm.add_argument("--blendshapes", type=Path, default=None, help="folder of target meshes or .npz")
    tm.add_argument("--landmarks", type=Path, default=None,
                    help="68 landmark vertex indices, points, or 'triangle b0 b1 b2' surface points (exact)")
    tm.add_argument("--identity", type=Path, default=None, help="folder of identity target meshes or .npz")
    tm.add_argument("--lip-mask", type=Path, default=None, help="lip vertices (default: from the landmarks)")
    tm.add_argument("--mouth-mask", type=Path, default=None, help="mouth-region vertices (default: from the landmarks)")
    tm.add_argument("--contour-field", type=Path, default=None, help="(V,) field of the outer lip contour (text/.npy)")
    tm.add_argument("--contour-level", type=float, default=None, help="its value on the outer lip contour")
    _units(tm, "the meshes")
    tm.add_argument("--dataset", type=Path, default=None, help="dataset folder: writes DATASET/tracker/model.npz")
    tm.add_argument("--out", type=Path, default=None, help="model file to write instead (.npz)")
    tm.add_argument("--overwrite", action="store_true", help="replace an existing model file")

    ct = sub.add_parser("categories", help="one category label per frame (text) -> the take's frame categories",
                        formatter_class=fmt, description="""Import what each frame of a take shows, one word per line and per frame
(e.g. neutral, rolling, pucker, sticky, speech, other): the reports' per-category
rows (Table 1 "By category") group the frames by it.

  liplab convert categories take1_categories.txt --dataset mydata --subject A --take take1""")
    ct.add_argument("file", type=Path, help="text file, one category per line")
    _existing_take(ct, "replace the take's categories")

    co = sub.add_parser("correspondence", help="a known tracker->HQ correspondence (NPZ) -> truth/correspondence.npz",
                        formatter_class=fmt, description="""Import the true correspondence of the tracker model's vertices on the HQ
meshes, when it is known (a synthetic world, or a capture registered by other means):
NPZ with 'tracker_tri_on_hq' (V,) HQ triangle ids and 'tracker_bary_on_hq' (V, 3)
barycentric coordinates, in the tracker model's vertex order. Written to
DATASET/truth/correspondence.npz and read only by the evaluation: Table 1's
true-correspondence metric (true_cm). Without it the reports' primary metric is
the surface distance. Import the tracker model first.

  liplab convert correspondence truth/correspondence.npz --dataset mydata""")
    co.add_argument("file", type=Path, help=".npz file")
    co.add_argument("--dataset", required=True, type=Path, help="dataset folder")
    co.add_argument("--overwrite", action="store_true", help="replace an existing truth/correspondence.npz")

    ex = sub.add_parser("export-files", help="a whole dataset -> plain files the convert commands read back",
                        formatter_class=fmt, description="""Write a dataset as plain files: OBJ/PLY mesh sequences, PNG frames,
OpenCV FileStorage calibrations, OpenFace-style landmark CSVs, label JSON, frame
categories, the tracker model as blendshape OBJs, the reference captures, the
true correspondence (if the dataset knows it) and a manifest TOML. The README's
"Your own capture" script builds a dataset from them with `liplab convert` alone
(layout: liplab/dataset/plain_files.py).

  liplab convert export-files plain/ --dataset datasets/quick""")
    ex.add_argument("out", type=Path, help="output folder (missing or empty)")
    ex.add_argument("--dataset", required=True, type=Path, help="dataset folder")
    ex.add_argument("--mesh-format", choices=("obj", "ply"), default="ply",
                    help="HQ mesh files: binary PLY (default; float32 exact and small) or OBJ (9 digits, exact)")
    ex.add_argument("--overwrite", action="store_true", help="replace a non-empty output folder")

    mf = sub.add_parser("manifest", help="the dataset manifest (subjects trainable or held out, take roles) from TOML",
                        formatter_class=fmt, description="""Declare which subjects may be trained on and what every take is for
(its role and lighting condition). Stored in DATASET/dataset.usda; stages choose
takes by role, not by name. Without FILE, prints the current manifest as TOML
(edit it and import it back). A TOML file:

""" + _toml_example() + """
Roles: reference, train, test, outdoor, calibration. A subject without 'train'
is trainable when it has a train take; a take not in the manifest keeps its
role (or the one derived from its name: reference, train_*, test_*, outdoor_*,
calib_*; else train). The file is merged into the stored manifest (--replace:
replaces it). Every subject and take it names must exist.

  liplab convert manifest --dataset mydata > mydata.toml
  liplab convert manifest mydata.toml --dataset mydata""")
    mf.add_argument("file", type=Path, nargs="?", default=None, help="manifest .toml (omit to print the current one)")
    mf.add_argument("--dataset", required=True, type=Path, help="dataset folder")
    mf.add_argument("--replace", action="store_true", help="replace the stored manifest instead of merging into it")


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

    if args.what == "manifest":
        return _run_manifest(args)
    if args.what == "export-files":
        from liplab.dataset.plain_files import export_plain_files

        export_plain_files(args.dataset, args.out, mesh_format=args.mesh_format, overwrite=args.overwrite)
        return 0
    if args.what == "categories":
        from liplab.dataset.annotations import convert_categories

        summary = convert_categories(args.file, dataset=args.dataset, subject=args.subject, take=args.take,
                                     overwrite=args.overwrite)
    elif args.what == "correspondence":
        summary = convert.convert_correspondence(args.file, dataset=args.dataset, overwrite=args.overwrite)
    elif args.what == "reference":
        from liplab.dataset.face_import import convert_reference

        summary = convert_reference(args.mesh, dataset=args.dataset, subject=args.subject, landmarks=args.landmarks,
                                    lip_mask=args.lip_mask, mouth_mask=args.mouth_mask, units=args.units,
                                    overwrite=args.overwrite)
    elif args.what == "tracker-model":
        from liplab.dataset.face_import import convert_tracker_model

        summary = convert_tracker_model(args.neutral, blendshapes=args.blendshapes, landmarks=args.landmarks,
                                        dataset=args.dataset, out=args.out, identity=args.identity,
                                        lip_mask=args.lip_mask, mouth_mask=args.mouth_mask,
                                        contour_field=args.contour_field, contour_level=args.contour_level,
                                        units=args.units, overwrite=args.overwrite)
    elif args.what == "landmarks":
        from liplab.dataset.annotations import convert_landmarks

        summary = convert_landmarks(args.source, dataset=args.dataset, subject=args.subject, take=args.take,
                                    camera=args.camera, fmt=args.format, pixel_centre=args.pixel_centre,
                                    min_confidence=args.min_confidence, outside=args.outside, overwrite=args.overwrite)
    elif args.what == "labels":
        from liplab.dataset.annotations import convert_labels

        summary = convert_labels(args.file, dataset=args.dataset, subject=args.subject, take=args.take,
                                 camera=args.camera, pixel_centre=args.pixel_centre, overwrite=args.overwrite)
    elif args.what == "export-mesh":
        from liplab.dataset import Dataset

        take = Dataset.open(args.dataset).subject(args.subject).take(args.take)
        a, b = _frames(args.frames)
        summary = convert.export_mesh(take, args.which, args.out, fmt=args.format, start=a, stop=b,
                                      overwrite=args.overwrite)
    else:
        common = dict(dataset=args.dataset, subject=args.subject, take=args.take)
        rules = dict(add=args.add, overwrite=args.overwrite, fps=args.fps, start=args.start, role=args.role,
                     condition=args.condition)
        if args.what == "meshes":
            summary = convert.convert_meshes(args.folder, which=args.which, units=args.units,
                                             triangulate=args.triangulate, **common, **rules)
        elif args.what == "npz":
            summary = convert.convert_npz(args.file, which=args.which, units=args.units, **common, **rules)
        elif args.what == "images":
            summary = convert.convert_images(args.source, camera=args.camera, kind=args.kind, tattooed=args.tattooed,
                                             **common, **rules)
        else:
            summary = convert.convert_cameras(args.file, units=args.units, pixel_centre=args.pixel_centre,
                                              camera=args.camera, **common, **rules)
    for line in summary.lines:
        log(line)
    return 0


def _run_manifest(args) -> int:
    from liplab.dataset import Dataset
    from liplab.dataset import manifest as mf
    from liplab.log import log

    ds = Dataset.open(args.dataset)
    if args.file is None:
        stored = mf.read_stored(ds) is not None
        print(mf.to_toml(ds.manifest(), header=f"liplab dataset manifest of {ds.root} "
                                                f"({'stored' if stored else 'derived: no manifest stored yet'})"), end="")
        return 0
    before, after = mf.import_toml(args.file, ds, replace=args.replace)
    changed = [k for k, e in after.takes.items() if before.takes.get(k) != e]
    subj = [s for s, e in after.subjects.items() if before.subjects.get(s) != e]
    log(f"wrote the manifest from {args.file} into {ds.root / 'dataset.usda'}: {len(after.subjects)} subject(s) "
        f"(trainable: {', '.join(after.trainable_subjects()) or 'none'}), {len(after.takes)} take(s); "
        f"{len(changed)} take(s) and {len(subj)} subject(s) changed")
    for s, t in changed[:20]:
        e = after.takes[(s, t)]
        log(f"  {s}/{t}: {e.role}" + (f", {e.condition}" if e.condition else ""))
    return 0
