"""`liplab correspond DATASET`: dense tracker↔HQ correspondence per subject (paper §4.1)."""

from __future__ import annotations

NAME = "correspond"
HELP = "register the tracked reference frame onto the HQ reference capture (dense correspondence, §4.1)"
DESCRIPTION = """For each subject, the tracker is registered onto the HQ reference capture from the
68 reference landmarks and dense closest points, and the embedding of every tracker
vertex on the HQ reference surface is stored in the subject layer. Needs `liplab track`
to have tracked the subject's reference take.

--method model (default): the tracker's own linear model (identity, expression, pose)
  fitted to the HQ surface, started from its fit of the reference frame: vertices keep
  their semantic places on the lips (liplab/correction/model_registration.py).
--method nonrigid (the paper's): Laplacian surface deformation of the tracked reference
  mesh to the landmarks, then dense closest points and the two lip lines (vermilion
  border, inner lip edge) in rounds of decreasing stiffness."""


def add_arguments(p):
    p.add_argument("dataset", help="dataset folder (or DATASET/SUBJECT)")
    p.add_argument("--subjects", default=None, help="comma-separated subjects or patterns (default: all)")
    p.add_argument("--method", choices=("model", "nonrigid"), default="model",
                   help="registration: the tracker's model fitted to the HQ surface (default) or the paper's "
                        "non-rigid ICP")
    p.add_argument("--overwrite", action="store_true", help="recompute an existing correspondence")


def run(args) -> int:
    from liplab.log import log
    from liplab.stages import Selection, run_correspond

    report = run_correspond(args.dataset, Selection.of(args.subjects), overwrite=args.overwrite,
                            method=args.method)
    for name, info in report.info["subjects"].items():
        log(f"{name}: registered {report.info['vertices']} tracker vertices on the HQ reference "
            f"(landmark error {info['landmark_error_cm']:.3f} cm, mean surface distance {info['distance_cm']:.3f} cm, "
            f"{info['dense_constraints']} dense constraints; {info['method']}; landmarks {info['landmarks']})")
    return 0
