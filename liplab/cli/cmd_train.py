"""`liplab train DATASET`: learn the lip correction (paper §5)."""

from __future__ import annotations

NAME = "train"
HELP = "train a correction model (RBF network or affine) from tracked takes with ground truth"
DESCRIPTION = """Assemble training data from the chosen takes (canonical tracker shapes, resampled
HQ truth, the 9-scalar correction layer per mouth triangle, and the §5.1 features),
choose λ (and σ for the RBF network) by leave-clips-out cross-validation, fit, and
write the model as .npz + JSON metadata.

Examples:
  liplab train datasets/default --subjects S1,S2,S3,S4 --out models/ms.npz
  liplab train datasets/default --subjects S1 --regressor affine --features pca --out models/s1_affine.npz
  liplab train datasets/default --subjects S1,S2,S3 --centre subject --shrinkage 0.7 --out models/gr.npz"""


def add_arguments(p):
    p.add_argument("dataset", help="dataset folder")
    p.add_argument("--subjects", default=None, help="comma-separated subjects or patterns (default: all)")
    p.add_argument("--takes", default="train_*", help="take names or patterns (default: train_*)")
    p.add_argument("--regressor", choices=("rbf", "affine"), default="rbf")
    p.add_argument("--features", choices=("pca", "distances", "combined"), default="combined")
    p.add_argument("--rotation-compensation", action="store_true",
                   help="measure contour distances in model space with the head rotation undone (beyond the paper)")
    p.add_argument("--centre", choices=("none", "subject"), default="none",
                   help="subject: features minus each subject's feature centre (the median over its training "
                        "takes, or over all its takes when it has none; monocular inputs only) — for a model "
                        "applied to people it was not trained on (the GR regressor). Default none")
    p.add_argument("--shrinkage", type=float, default=1.0,
                   help="in (0, 1]: the predicted layer moved only this share of the way from the tracker to the "
                        "prediction (liplab's GR models use 0.7, chosen leave-one-subject-out on training takes, "
                        "for people the model was not trained on). Default 1 (the full prediction)")
    p.add_argument("--sigma", type=float, nargs="*", default=None, help="RBF width(s) to try (default: a grid)")
    p.add_argument("--lam", type=float, nargs="*", default=None, help="ridge λ value(s) to try (default: a grid)")
    p.add_argument("--prototype-stride", type=int, nargs="*", default=None,
                   help="RBF prototype spacing(s) in training frames to try (default: 10 5 2 1, those giving at "
                        "most 1,200 prototypes)")
    p.add_argument("--out", required=True, help="model file to write (.npz)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing model file")
    from liplab.parallel import add_arguments as add_parallel

    add_parallel(p)      # --workers N: the cross-validation's (fold, σ) pairs as tasks (the same table)


def run(args) -> int:
    from liplab.log import log
    from liplab.stages import Selection, executor_of, run_train

    with executor_of(args) as executor:      # one cluster for every stride's sweep
        report = run_train(args.dataset, Selection.of(args.subjects, args.takes), executor=executor,
                           overwrite=args.overwrite, out=args.out, regressor=args.regressor, feature_set=args.features,
                           rotation_compensation=args.rotation_compensation, centre=args.centre, shrinkage=args.shrinkage, sigma=args.sigma, lam=args.lam,
                           prototype_stride=args.prototype_stride)
    info = report.info
    params = ", ".join(f"{k} = {v:g}" for k, v in info["params"].items())
    log(f"trained {args.regressor} on {info['frames']} frames of {info['takes']} takes, {info['features']} features "
        f"({params}); wrote {args.out}")
    tc = info.get("temporal") or {}
    if "skipped" in tc:
        log(f"temporal cross-validation skipped: {tc['skipped']} (correct --smooth/--ood-fallback auto: none)")
    elif tc:
        fb = tc["ood_fallback"]
        log(f"temporal cross-validation on the training clips: smooth {tc['smooth']}, OOD fallback "
            f"{'none' if fb is None else format(fb, '.3g')} (the defaults of `liplab correct` with this model)")
    return 0
