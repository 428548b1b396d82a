"""`liplab correspond DATASET`: dense tracker↔HQ correspondence per subject (paper §4.1)."""

from __future__ import annotations

NAME = "correspond"
HELP = "register the tracked reference frame onto the HQ reference capture (dense correspondence, §4.1)"
DESCRIPTION = """For each subject: similarity alignment on the 68 landmarks, Laplacian surface
deformation of the tracked reference mesh to the landmarks, dense closest-point
constraints, a second Laplacian registration, and the embedding of every tracker
vertex on the HQ reference surface (stored in the subject layer). Needs `liplab track`
to have tracked the subject's reference take."""


def add_arguments(p):
    p.add_argument("dataset", help="dataset folder (or DATASET/SUBJECT)")
    p.add_argument("--subjects", default=None, help="comma-separated subjects or patterns (default: all)")
    p.add_argument("--overwrite", action="store_true", help="recompute an existing correspondence")


def run(args) -> int:
    from liplab.log import log
    from liplab.stages import Selection, run_correspond

    report = run_correspond(args.dataset, Selection.of(args.subjects), overwrite=args.overwrite)
    for name, info in report.info["subjects"].items():
        log(f"{name}: registered {report.info['vertices']} tracker vertices on the HQ reference "
            f"(landmark error {info['landmark_error_cm']:.3f} cm, mean surface distance {info['distance_cm']:.3f} cm, "
            f"{info['dense_constraints']} dense constraints; landmarks {info['landmarks']})")
    return 0
