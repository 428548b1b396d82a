"""`liplab inpaint DATASET`: geometry-guided tattoo inpainting of the tattooed frames (§3.2.1)."""

from __future__ import annotations

from pathlib import Path

NAME = "inpaint"
HELP = "remove the lip tattoos of the studio frames (geometry-guided inpainting, writes frameInpainted)"
DESCRIPTION = """Build each subject's un-tattooed lip texture from its reference capture, render
the lips of every tattooed frame from the frame's camera with its HQ mesh (GroundTruth) and
that texture, equalize the shading and composite the render over the ink.

Writes <subject>/frames_inpainted/<camera>/<take>/<frame>.png and registers them as the take's
frameInpainted assets. Only takes marked tattooed (liplab:tattooed) are processed. Existing
inpainted assets are only replaced with --overwrite. The quality against a synthetic dataset's
hidden clean frames is part of the front-end report (liplab.inpaint.report)."""


def add_arguments(p):
    p.add_argument("dataset", type=Path, help="dataset folder (holding dataset.usda)")
    p.add_argument("--subjects", default=None, help="comma-separated subjects (default: all)")
    p.add_argument("--takes", default=None, help="comma-separated take names (default: every tattooed take)")
    p.add_argument("--camera", default="mono", help="camera whose frames are inpainted (default: mono)")
    p.add_argument("--overwrite", action="store_true", help="replace existing inpainted assets")
    from liplab.parallel import add_arguments as add_parallel

    add_parallel(p)      # --workers N: one task per subject on a local Dask cluster


def run(args) -> int:
    from liplab.stages import Selection, executor_of, run_inpaint

    report = run_inpaint(args.dataset, Selection.of(args.subjects, args.takes), executor=executor_of(args),
                         overwrite=args.overwrite, camera=args.camera)
    skipped = f"; skipped {len(report.skipped)} takes that are not tattooed" if report.skipped else ""
    if not report.written:
        print(f"{args.dataset}: no tattooed takes to inpaint{skipped}")
        return 0
    subjects = sorted({r.subject for r in report.written})
    secs = report.info["seconds_inpainting"]
    ms = 1000 * secs / max(report.frames, 1)
    print(f"{args.dataset}: inpainted {report.frames} frames of {len(report.written)} takes "
          f"({', '.join(subjects)}) in {secs:.1f} s ({ms:.0f} ms/frame){skipped}")
    return 0
