"""`liplab reproduce`: the main job (= `make reproduce`)."""

from __future__ import annotations

from pathlib import Path

NAME = "reproduce"
HELP = "run the whole job: dataset, front end, correspondence, PS/MS/GR training, every table and figure"
DESCRIPTION = """Generate the default dataset if absent (datasets/<profile>), then run inpainting,
contour training and detection, tracking, correspondence, the Contour baseline, the
training of PS/MS/GR regressors and every evaluation protocol, and write reports/
(tables as Markdown + CSV, figures as PNG) plus reports/README.md (what each file
shows, the command that made it, the machine, the wall time per stage).

Finished stages are cached by a content key (parameters, code, upstream results): an
interrupted run resumes, and a change in code or seed reruns what it affects.

  liplab reproduce                      # default profile (the committed reports/)
  liplab reproduce --profile quick      # smoke run in about a minute
  liplab reproduce --dataset my/data    # the same on your converted dataset"""


def add_arguments(p):
    p.add_argument("--profile", default="default", help="size profile of the generated dataset (quick|default|paper)")
    p.add_argument("--dataset", type=Path, default=None,
                   help="run on an existing (e.g. converted) dataset instead of generating one")
    p.add_argument("--reports", type=Path, default=None,
                   help="output folder (default: reports/ for the default profile, reports/<profile>/ for another "
                        "profile, DATASET/reports/ with --dataset)")
    p.add_argument("--profiles-only", action="store_true",
                   help="run nothing: rewrite reports/profiles.md (every profile's reports under reports/ side by "
                        "side) from the folders' run.json")
    from liplab.parallel import add_arguments as parallel_arguments

    parallel_arguments(p)


def run(args) -> int:
    from liplab.errors import InputError
    from liplab.pipeline import profiles_top, reproduce, write_profiles

    if args.profiles_only:
        top = profiles_top(args.reports or Path("reports"))
        out = write_profiles(top) if top.is_dir() else None
        if out is None:
            raise InputError(f"{top}: fewer than two profiles' reports (README.md or run.json of a "
                             "`liplab reproduce` run) to put side by side")
        print(out)
        return 0

    if args.reports is not None:
        reports = args.reports
    elif args.dataset is not None:
        reports = args.dataset / "reports"          # your data's reports stay with your data
    else:
        reports = Path("reports") if args.profile == "default" else Path("reports") / args.profile
    readme = reproduce(dataset=args.dataset, profile=args.profile, reports=reports, workers=args.workers,
                       scheduler=args.scheduler)
    print(readme)
    return 0
