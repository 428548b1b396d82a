"""`liplab synth RECIPE --out DIR`: generate the synthetic capture world."""

from __future__ import annotations

from pathlib import Path

NAME = "synth"
HELP = "generate a synthetic capture dataset (studio, monocular camera, tracker) from a recipe"
DESCRIPTION = """Generate a dataset from a recipe (datasets/*.toml): subjects S1-S6 with lip
performances (rolling, pucker/kiss, sticky lips, compression, smiles, speech), the
HQ ground-truth meshes, a 10-camera studio rig plus the frontal monocular camera,
rendered frames (studio frames carry lip tattoos), detected 68-point landmarks, the
coarse tracker's linear model, and evaluation-only truth (clean frames, label maps,
true contours, controls, true correspondences).

Profiles: quick (tests, < 1 min), default (the main job), paper (about 3,300
training shapes of S1-S4). The dataset is built beside --out and moved into place
when complete; an existing dataset is only replaced with --overwrite."""


def add_arguments(p):
    p.add_argument("recipe", type=Path, help="recipe TOML, e.g. datasets/default.toml")
    p.add_argument("--out", type=Path, required=True, help="dataset folder to create, e.g. datasets/default")
    p.add_argument("--profile", default="default", help="size profile defined in the recipe (default: default)")
    p.add_argument("--subjects", default=None, help="comma-separated subset of subjects (default: all)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset at --out")
    p.add_argument("--export-files", type=Path, default=None, metavar="DIR",
                   help="also write the generated world as plain files (OBJ, PNG, OpenCV YAML, CSV, JSON, TOML) to "
                        "DIR, which the README's 'Your own capture' script imports with `liplab convert` alone")
    from liplab.parallel import add_arguments as parallel_arguments

    parallel_arguments(p)


def run(args) -> int:
    from liplab.stages import Selection, executor_of, run_synth

    report = run_synth(args.out, Selection.of(args.subjects), executor=executor_of(args), overwrite=args.overwrite,
                       recipe=args.recipe, profile=args.profile)
    prov = report.info["provenance"]
    secs = ", ".join(f"{k} {v:.1f} s" for k, v in prov["seconds"].items())
    print(f"{args.out}: {prov['frames']} frames of {len(prov['subjects'])} subjects in {prov['seconds_total']:.1f} s "
          f"({secs})")
    if args.export_files is not None:
        from liplab.dataset.plain_files import export_plain_files

        export_plain_files(args.out, args.export_files, overwrite=args.overwrite)
    return 0
