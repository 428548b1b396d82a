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


def _csv(text):
    return [s for s in text.split(",") if s] if text else None


def add_arguments(p):
    p.add_argument("dataset", type=Path, help="dataset folder (holding dataset.usda)")
    p.add_argument("--subjects", default=None, help="comma-separated subjects (default: all)")
    p.add_argument("--takes", default=None, help="comma-separated take names (default: every tattooed take)")
    p.add_argument("--camera", default="mono", help="camera whose frames are inpainted (default: mono)")
    p.add_argument("--overwrite", action="store_true", help="replace existing inpainted assets")
    from liplab.parallel import add_arguments as add_parallel

    add_parallel(p)      # --workers N: one task per subject on a local Dask cluster


def run(args) -> int:
    from liplab.inpaint import inpaint_dataset

    from liplab.parallel import Executor

    summary = inpaint_dataset(args.dataset, subjects=_csv(args.subjects), takes=_csv(args.takes),
                              overwrite=args.overwrite, camera=args.camera,
                              executor=Executor(args.workers, args.scheduler))
    skipped = f"; skipped {len(summary.skipped)} takes that are not tattooed" if summary.skipped else ""
    if not summary.takes:
        print(f"{args.dataset}: no tattooed takes to inpaint{skipped}")
        return 0
    subjects = sorted({s for s, *_ in summary.takes})
    ms = 1000 * summary.seconds / max(summary.frames, 1)
    print(f"{args.dataset}: inpainted {summary.frames} frames of {len(summary.takes)} takes "
          f"({', '.join(subjects)}) in {summary.seconds:.1f} s ({ms:.0f} ms/frame){skipped}")
    return 0
