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

--workers N corrects one take per task on a local Dask cluster of N single-threaded
workers (--scheduler ADDRESS: an existing cluster); the results are identical."""


def add_arguments(p):
    p.add_argument("target", help="DATASET, DATASET/SUBJECT or DATASET/SUBJECT/TAKE")
    p.add_argument("--model", required=True, help="model file from `liplab train`")
    p.add_argument("--name", default=None, help="name of the corrected mesh (default: the model file's stem)")
    p.add_argument("--subjects", default=None, help="comma-separated subjects or patterns")
    p.add_argument("--takes", default=None, help="take names or patterns (default: all)")
    p.add_argument("--overwrite", action="store_true", help="replace existing corrected output of this name")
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

    _check_poses(args)
    report = run_correct(args.target, Selection.of(args.subjects, args.takes), executor=executor_of(args),
                         overwrite=args.overwrite, model_path=args.model, name=args.name)
    for r in report.info["results"]:
        log(f"{r['subject']}/{r['take']}: corrected {r['corrected']}/{r['frames']} frames "
            f"(mean OOD score {r['ood_mean']:.2f}); wrote {r['path']}")
    return 0
