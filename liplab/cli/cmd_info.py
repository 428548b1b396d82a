"""`liplab info PATH`: what a dataset, subject or take contains."""

from __future__ import annotations

from pathlib import Path

NAME = "info"
HELP = "show subjects, takes, frame counts, topologies, cameras and stages present"
DESCRIPTION = """Describe a dataset folder, a subject folder or a take file (.usdc):
subjects, takes, frame counts and rates, mesh topologies, cameras (size, focal
length, position) with their per-frame assets, and which pipeline stages have
produced data. --json prints the same as JSON."""


def add_arguments(p):
    p.add_argument("path", type=Path, help="dataset folder, subject folder or take file")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")


def run(args) -> int:
    import json

    from liplab.dataset.inspect import describe, format_description

    d = describe(args.path)
    if args.json:
        print(json.dumps(d, indent=2, sort_keys=False, default=str))
    else:
        print(format_description(d), end="")
    return 0
