"""`liplab validate PATH`: liplab's checks plus OpenUSD's validators; non-zero exit on any error."""

from __future__ import annotations

from pathlib import Path

NAME = "validate"
HELP = "check a dataset, subject or take (liplab checks + pxr.UsdValidation); exit 1 on errors"
DESCRIPTION = """Validate a dataset (DATASET), a subject (DATASET/SUBJECT), a take
(DATASET/SUBJECT/TAKE, with or without .usdc) or any USD layer.

liplab's checks: stage metadata (cm, Y up, fps, frame range, default prim),
triangle topology and index ranges, finite points, one frame count for every
series, cameras, asset paths inside the dataset root and present on disk, image
sizes against the cameras, proper manifold triangles, tracker poses, and what
interrupted writers left behind (temporary files, staging folders, per-frame
folders no take references), which --fix removes (never what a running liplab
process holds). Then every validator registered with pxr.UsdValidation.
Exit status: 0 clean, 1 errors found (or warnings with --strict), 2 the path
could not be read."""


def add_arguments(p):
    p.add_argument("path", type=Path, help="DATASET, DATASET/SUBJECT, DATASET/SUBJECT/TAKE[.usdc] or a USD layer")
    p.add_argument("--strict", action="store_true", help="treat warnings as errors")
    p.add_argument("--quick", action="store_true", help="skip reading every frame's points (NaN/Inf check)")
    p.add_argument("--no-usd-validators", dest="usd_validators", action="store_false",
                   help="run only liplab's own checks")
    p.add_argument("--fix", action="store_true",
                   help="remove what interrupted writers left (temporary files, staging folders, orphaned "
                        "per-frame folders); finish or undo interrupted exports")


def run(args) -> int:
    from liplab.dataset.validate import validate_path

    report = validate_path(args.path, usd_validators=args.usd_validators, deep=not args.quick, fix=args.fix)
    for path in report.fixed:
        print(f"fixed: removed {path}")
    for issue in report.issues:
        print(issue)
    n_err, n_warn = len(report.errors), len(report.warnings)
    print(f"validated {len(report.checked)} layer(s): {n_err} error(s), {n_warn} warning(s)")
    if n_err or (args.strict and n_warn):
        return 1
    return 0
