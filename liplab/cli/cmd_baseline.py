"""`liplab baseline DATASET`: the model-based Contour baseline of Table 1."""

from __future__ import annotations

NAME = "baseline"
HELP = "fit the model-based Contour baseline (tracker + 30 personal lip blendshapes + contour terms)"
DESCRIPTION = """The paper's comparison method (Table 1, 'Contour'): the coarse tracker extended with
30 person-specific lip blendshapes (farthest-point selection from the subject's HQ
training shapes, transferred to the tracker identity by deformation transfer) and
outer/inner contour alignment terms (inner contour as an occluding contour, flip-flop
iterations). Writes /Take/Tracker/Corrected/contour_baseline on the chosen takes."""


def add_arguments(p):
    p.add_argument("dataset", help="dataset folder (tracked, with contour maps and correspondence)")
    p.add_argument("--subjects", default=None, help="comma-separated subjects or patterns")
    p.add_argument("--takes", default="test_*", help="take names or patterns (default: test_*)")
    p.add_argument("--overwrite", action="store_true", help="replace existing baseline output")


def run(args) -> int:
    from liplab.log import log
    from liplab.stages import Selection, run_baseline

    report = run_baseline(args.dataset, Selection.of(args.subjects, args.takes), overwrite=args.overwrite)
    for r in report.rows:
        if r.status == "skipped":
            log(f"{r.subject}/{r.take}: skipped ({r.detail})")
        else:
            log(f"{r.subject}/{r.take}: fitted {r.frames} frames; wrote {r.detail}")
    return 0
