"""`liplab evaluate PROTOCOL --dataset DIR`: the paper's tables on a dataset."""

from __future__ import annotations

from pathlib import Path

NAME = "evaluate"
HELP = "run an evaluation protocol (table1, table2, table3, affine_vs_rbf, hyperparameters, outdoor, ladder, ...)"
DESCRIPTION = """Run an evaluation protocol shipped with liplab (evaluation/<name>.toml; `all`: every one) or
your own TOML on a dataset: trains the regressors it needs (cached under DATASET/models/),
corrects the test takes, and writes reports/<name>.md and reports/<name>.csv (plus per-frame
errors in reports/<name>_frames.csv). Errors are in cm; the primary metric is the true
correspondence where the dataset knows it, else the surface distance (README, "What the numbers
mean")."""


def add_arguments(p):
    p.add_argument("protocol", help="protocol name (evaluation/<name>.toml), a TOML path, or 'all'")
    p.add_argument("--dataset", required=True, help="dataset folder (tracked, with contours and correspondence)")
    p.add_argument("--reports", type=Path, default=Path("reports"), help="output folder (default: reports/)")
    p.add_argument("--retrain", action="store_true", help="retrain models even when a cached model matches")
    from liplab.parallel import add_arguments as add_parallel

    add_parallel(p)      # --workers N: one take per task, the λ/σ cross-validation as (fold, σ) tasks
    p.epilog = "shipped protocols:\n" + "\n".join(f"  {name:<17} {title}" for name, title in _shipped())


def _shipped() -> list[tuple[str, str]]:
    """(name, title) of the protocols liplab ships."""
    import sys

    from liplab.resources import protocol_dir

    if sys.version_info >= (3, 11):
        import tomllib
    else:  # pragma: no cover
        import tomli as tomllib

    return [(f.stem, tomllib.loads(f.read_text()).get("title", "")) for f in sorted(protocol_dir().glob("*.toml"))]


def run(args) -> int:
    from liplab.stages import executor_of, run_evaluate

    with executor_of(args) as executor:      # one cluster for every protocol (in-process by default)
        report = run_evaluate(args.dataset, executor=executor, protocols=[args.protocol], reports=args.reports,
                              retrain=args.retrain)
    for row in report.rows:
        print(row.detail)
    return 0
