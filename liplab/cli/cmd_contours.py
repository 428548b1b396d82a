"""`liplab contours train|detect|evaluate`: boosted lip-contour detectors (paper §3.2.2)."""

from __future__ import annotations

from pathlib import Path

NAME = "contours"
HELP = "train and run the boosted inner/outer lip-contour detectors (likelihood maps as EXR)"
DESCRIPTION = """Supervised lip-boundary detection (after Dollár, Tu & Belongie 2006): rich
per-pixel features of the mouth region (gradients, colour, filter bank, Haar-like
boxes, local histograms) and boosted depth-3 trees, one inner and one outer
detector per illumination condition (take attribute liplab:lighting).

  train     train from N labelled frames per condition (<subject>/labels/<take>.json)
            of the training takes; writes DIR/<condition>/{inner,outer}.npz and
            DIR/detectors.json (which frames were used).
  detect    write per frame an EXR with channels inner, outer (float32 in [0, 1],
            header: camera, frame, detector, condition, roi) to
            <subject>/contours/<camera>/<take>/ and register them as the take's
            contours assets. Uses each take's condition unless --condition is given.
  evaluate  boundary precision / recall / F (2 px, BSDS-style) on unseen labelled
            frames per condition, against Canny and against detectors of another
            condition applied without retraining.

Frames are the inpainted ones when a take has frameInpainted assets, else the raw
frames; the mouth region comes from the 68 landmarks."""


def add_arguments(p):
    from liplab.parallel import add_arguments as add_parallel

    sub = p.add_subparsers(dest="action", metavar="<action>")
    sub.required = True
    t = sub.add_parser("train", help="train inner+outer detectors per illumination condition")
    t.add_argument("dataset", type=Path, help="dataset folder")
    t.add_argument("--out", type=Path, required=True, help="folder for the detectors (DIR/detectors.json)")
    t.add_argument("--labels-per-condition", type=int, default=8, metavar="N",
                   help="labelled frames per condition (default: 8)")
    t.add_argument("--backend", choices=("hgb", "opencv"), default="hgb",
                   help="boosting backend: hgb (scikit-learn, default) or opencv (cv2.ml.Boost)")
    t.add_argument("--max-iter", type=int, default=None, help="boosting rounds (default: the detector's 120)")
    t.add_argument("--subjects", default=None, help="comma-separated subjects to take labels from (default: all)")
    t.add_argument("--camera", default="mono", help="camera (default: mono)")
    t.add_argument("--seed", type=int, default=0, help="sampling / backend seed (default: 0)")
    t.add_argument("--overwrite", action="store_true", help="replace existing detectors in --out")

    d = sub.add_parser("detect", help="write inner/outer likelihood maps (EXR) for the selected takes")
    d.add_argument("dataset", type=Path, help="dataset folder (or DATASET/SUBJECT[/TAKE])")
    d.add_argument("--models", type=Path, required=True, help="folder written by `liplab contours train`")
    d.add_argument("--subjects", default=None, help="comma-separated subjects or patterns (default: all)")
    d.add_argument("--takes", default=None, help="comma-separated takes or patterns (default: all)")
    d.add_argument("--condition", default=None,
                   help="use this condition's detectors for every take (default: each take's own)")
    d.add_argument("--camera", default="mono", help="camera (default: mono)")
    d.add_argument("--overwrite", action="store_true", help="replace existing contour maps")
    add_parallel(d)

    e = sub.add_parser("evaluate", help="boundary P/R/F of the detectors and of Canny on unseen frames")
    e.add_argument("dataset", type=Path, help="dataset folder")
    e.add_argument("--models", type=Path, required=True, help="folder written by `liplab contours train`")
    e.add_argument("--tol", type=float, default=2.0, help="matching tolerance in pixels (default: 2)")
    e.add_argument("--cross-condition", default="studio",
                   help="also apply this condition's detectors to the other conditions (default: studio; "
                        "'none' to skip)")
    e.add_argument("--max-frames", type=int, default=None, help="evaluate at most N frames per condition")
    e.add_argument("--camera", default="mono", help="camera (default: mono)")
    e.add_argument("--report", type=Path, default=None, help="also write the table (Markdown) and a CSV beside it")


def run(args) -> int:
    from liplab.errors import InputError

    if args.action == "train":
        from liplab.stages import Selection, run_contours_train

        if args.max_iter is not None and args.max_iter < 1:
            raise InputError("--max-iter must be >= 1")
        report = run_contours_train(args.dataset, Selection.of(args.subjects), overwrite=args.overwrite, out=args.out,
                                    labels_per_condition=args.labels_per_condition, backend=args.backend,
                                    camera=args.camera, max_iter=args.max_iter, seed=args.seed)
        conds = ", ".join(f"{c} ({len(e['frames'])} frames)" for c, e in report.info["conditions"].items())
        print(f"{args.dataset}: trained inner+outer contour detectors for {len(report.rows)} condition(s): "
              f"{conds} -> {args.out}")
        return 0
    if args.action == "detect":
        from liplab.stages import Selection, executor_of, run_contours_detect

        report = run_contours_detect(args.dataset, Selection.of(args.subjects, args.takes), executor=executor_of(args),
                                     overwrite=args.overwrite, models=args.models, camera=args.camera,
                                     condition=args.condition)
        if not report.rows:
            print(f"{args.dataset}: no take with camera {args.camera}")
            return 0
        ms = 1000 * sum(r.seconds for r in report.rows) / max(report.frames, 1)
        failed = report.info["no_landmarks"]
        extra = f"; {failed} frame(s) without landmarks got empty maps" if failed else ""
        print(f"{args.dataset}: wrote {report.frames} contour maps for {len(report.rows)} take(s) ({ms:.0f} ms/frame "
              f"incl. I/O){extra}")
        return 0
    from liplab.contours.run import evaluate_dataset, rows_markdown

    if args.max_frames is not None and args.max_frames < 1:
        raise InputError("--max-frames must be >= 1")
    cross = None if str(args.cross_condition).lower() == "none" else args.cross_condition
    rows = evaluate_dataset(args.dataset, args.models, camera=args.camera, tol_px=args.tol, cross_condition=cross,
                            max_frames=args.max_frames)
    cmd = f"liplab contours evaluate {args.dataset} --models {args.models}"
    text = rows_markdown(rows, tol_px=args.tol, command=cmd)
    print(text, end="")
    if args.report is not None:
        import csv
        import io

        from liplab.io_utils import atomic_write_text
        from liplab.log import log

        atomic_write_text(args.report, text)
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
        csv_path = args.report.with_suffix(".csv")
        atomic_write_text(csv_path, buf.getvalue())
        log(f"wrote {args.report} and {csv_path}")
    return 0
