"""`liplab correct DATASET[/SUBJECT/TAKE] --model M`: apply a trained correction."""

from __future__ import annotations

NAME = "correct"
HELP = "correct tracked takes with a trained model (writes /Take/Tracker/Corrected/<name>)"
DESCRIPTION = """Correct takes from monocular inputs only (tracker output and contour maps; the
ground truth is never read): features -> RBF/affine regression of the correction
layer -> Poisson reconstruction -> the tracked pose re-applied. Writes the corrected
mesh, a per-frame out-of-distribution score (distance to the nearest training
prototype in standardized feature space) and a per-frame 'corrected' flag
(untracked frames keep the tracker's mesh).

--smooth filters the correction over time (a centred Savitzky-Golay window or a causal
one-euro filter, on the predicted layer or on the features); --ood-fallback T blends the
layer back toward the tracker's mesh (Base) where the OOD score exceeds T. Both default
to auto: the choice cross-validated on the model's training takes by `liplab train`
(stored in the model file; none when the file has none). reports/temporal.md and
reports/ood.md measure both.

--workers N corrects one take per task on a local Dask cluster of N single-threaded
workers (--scheduler ADDRESS: an existing cluster); the results are identical."""


def add_arguments(p):
    p.add_argument("target", help="DATASET, DATASET/SUBJECT or DATASET/SUBJECT/TAKE")
    p.add_argument("--model", required=True, help="model file from `liplab train`")
    p.add_argument("--name", default=None, help="name of the corrected mesh (default: the model file's stem)")
    p.add_argument("--subjects", default=None, help="comma-separated subjects or patterns")
    p.add_argument("--takes", default=None, help="take names or patterns (default: all)")
    p.add_argument("--overwrite", action="store_true", help="replace existing corrected output of this name")
    from liplab.correction.temporal import SMOOTH_HELP

    p.add_argument("--smooth", default="auto", help=f"temporal filter: {SMOOTH_HELP} (default auto: the model's "
                   "cross-validated choice)")
    p.add_argument("--ood-fallback", default="auto", metavar="T",
                   help="blend back to Base where the OOD score exceeds T: a number, none, or auto (default: "
                        "the threshold cross-validated on the model's training takes)")
    from liplab.parallel import add_arguments as add_parallel

    add_parallel(p)


def _check_poses(args) -> None:
    """Before any correction: every selected take's tracker poses are similarity transforms (the
    correction inverts them; a malformed one would only fail deep inside)."""
    from liplab.dataset.select import select_takes
    from liplab.dataset.take import pose_problem
    from liplab.errors import InputError

    _, pairs = select_takes(args.target, subjects=args.subjects, takes=args.takes)
    for sub, name in pairs:
        take = sub.take(name)
        if "pose" in take.frame_data("Tracker/Coarse"):
            problem = pose_problem(take.read_frame_data("Tracker/Coarse", "pose"))
            if problem:
                raise InputError(f"take {sub.name}/{name}: Tracker/Coarse pose {problem}")


def run(args) -> int:
    from liplab.log import log
    from liplab.stages import Selection, executor_of, run_correct

    from liplab.correction.temporal import parse_fallback, parse_smooth

    parse_smooth(args.smooth), parse_fallback(args.ood_fallback)     # one-line refusal, nothing read yet
    _check_poses(args)
    report = run_correct(args.target, Selection.of(args.subjects, args.takes), executor=executor_of(args),
                         overwrite=args.overwrite, model_path=args.model, name=args.name,
                         smooth=args.smooth, ood_fallback=args.ood_fallback)
    for r in report.info["results"]:
        log(f"{r['subject']}/{r['take']}: corrected {r['corrected']}/{r['frames']} frames "
            f"(mean OOD score {r['ood_mean']:.2f}; smooth {r['smooth']}, OOD fallback "
            f"{'none' if r['ood_fallback'] is None else format(r['ood_fallback'], 'g')}); wrote {r['path']}")
    return 0
