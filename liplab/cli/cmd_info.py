"""`liplab info PATH`: what a dataset, subject or take contains, and what each stage still needs."""

from __future__ import annotations

from pathlib import Path

NAME = "info"
HELP = "show subjects, takes and their roles, frames, cameras, and what each pipeline stage still needs"
DESCRIPTION = """Describe a dataset (DATASET), a subject (DATASET/SUBJECT) or a take
(DATASET/SUBJECT/TAKE, with or without .usdc): subjects (trainable or held out),
takes with their role and condition from the dataset manifest, frame counts and
rates, mesh topologies, cameras (size, focal length, position) with their
per-frame assets, and which stages have produced data. For a dataset it ends
with the pipeline: for each stage, what is missing (which subjects or takes)
and the command that supplies it. --json prints the same as JSON.

  liplab info datasets/quick
  liplab info datasets/quick/S1/test_01"""


def add_arguments(p):
    p.add_argument("path", type=Path, help="DATASET, DATASET/SUBJECT or DATASET/SUBJECT/TAKE[.usdc]")
    p.add_argument("--camera", default="mono", help="the tracking camera the pipeline checks (default: mono)")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")


def run(args) -> int:
    import json

    from liplab.dataset.inspect import describe, format_description

    d = describe(args.path, camera=args.camera)
    if args.json:
        print(json.dumps(d, indent=2, sort_keys=False, default=str))
    else:
        print(format_description(d), end="")
    return 0
