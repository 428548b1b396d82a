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
    from liplab.correction import correspond_subject, load_face_model
    from liplab.dataset.select import select_takes
    from liplab.log import log

    ds, pairs = select_takes(args.dataset, subjects=args.subjects, takes="reference")
    model = load_face_model(ds.root)
    for sub, _ in pairs:
        info = correspond_subject(sub, model, overwrite=args.overwrite)
        log(f"{sub.name}: registered {len(model.neutral)} tracker vertices on the HQ reference "
            f"(landmark error {info['landmark_error_cm']:.3f} cm, mean surface distance {info['distance_cm']:.3f} cm, "
            f"{info['dense_constraints']} dense constraints); wrote {sub.dir / 'subject.usda'}")
    return 0
