"""`liplab track DATASET`: the coarse monocular tracker (paper §3.2)."""

from __future__ import annotations

from pathlib import Path

NAME = "track"
HELP = "fit the coarse tracker (pose, identity, 75 blendshape weights) to the 68 landmarks of every frame"
DESCRIPTION = """Coarse monocular tracker. Per subject, the identity (10 coefficients with a
Gaussian prior, and the model->world scale) is fitted once to the landmarks of
the reference capture (take 'reference'; required) and stored in the subject
layer (/Subject/tracker; refitted only when its inputs change). Per frame, the
rigid pose and 75 expression weights in [0, 1] (ridge prior toward 0, temporal
smoothness toward the previous frame) are fitted to the 68 landmarks of the
monocular camera by a box-constrained Gauss-Newton with a robust landmark loss,
warm-started from the previous frame.

Writes into each take: /Take/Tracker/Coarse (mesh C_f in world cm, tracker
topology), per-frame pose (model->world similarity), weights, tracked flags.
A frame without landmarks (no face or no mouth found) is marked untracked and
keeps the previous frame's shape; a take with no trackable frame is reported
and not written (exit status 2, the other takes are written).

Landmark sources: synthetic (default; the landmarks stored in the take, e.g. the
synthetic detector emulation or landmarks you imported) or dlib (detect them in
the camera's frames; needs `pip install -e '.[dlib]'`).

--workers N runs the identities (one task per subject) and then the takes (one task
per take) on a local Dask cluster of N single-threaded workers (--scheduler ADDRESS:
an existing cluster); the results are identical to the in-process run."""


def add_arguments(p):
    p.add_argument("dataset", type=Path, help="dataset folder")
    p.add_argument("--subjects", default=None, help="comma-separated subjects (default: all)")
    p.add_argument("--takes", default=None, help="comma-separated take names (default: all, incl. the reference)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace existing Coarse meshes")
    p.add_argument("--landmarks", default="synthetic", help="landmark source: synthetic (stored) or dlib")
    p.add_argument("--camera", default="mono", help="monocular camera name (default: mono)")
    p.add_argument("--model", type=Path, default=None,
                   help="tracker model file (default: DATASET/tracker/model.npz)")
    p.add_argument("--robust-scale", type=float, default=None, metavar="PCT",
                   help="landmark distance (percent of the inter-ocular distance) beyond which a landmark counts "
                        "as an outlier (default 1.5, for precise detectors; use 4-6 for dlib on real footage)")
    p.add_argument("--identity-frames", type=int, default=0, metavar="N",
                   help="also fit the identity to the first N frames of every take (default: 0)")
    from liplab.parallel import add_arguments as add_parallel

    add_parallel(p)


def run(args) -> int:
    import sys

    from liplab.errors import InputError
    from liplab.log import log

    from liplab.tracking.fit import TrackerSettings

    if args.identity_frames < 0:
        raise InputError("--identity-frames must be >= 0")
    settings = TrackerSettings()
    if args.robust_scale is not None:
        if not args.robust_scale > 0:
            raise InputError("--robust-scale must be a positive number")
        settings.robust_scale = float(args.robust_scale)
    from liplab.stages import Selection, executor_of, run_track

    report = run_track(args.dataset, Selection.of(args.subjects, args.takes), executor=executor_of(args),
                       overwrite=args.overwrite, landmarks=args.landmarks, camera=args.camera, model=args.model,
                       settings=settings, identity_frames=args.identity_frames)
    for line in report.info["lines"]:
        log(line)
    print(f"{args.dataset}: tracked {len(report.written)} take(s), {report.frames} frames "
          f"({report.info['untracked']} untracked) with landmarks from {args.landmarks}")
    if report.failed:
        for r in report.failed:
            print(f"liplab: error: {r.detail}", file=sys.stderr)
        return 2
    return 0
