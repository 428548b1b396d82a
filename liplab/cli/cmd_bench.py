"""`liplab bench SUITE`: measure a stage against a reference implementation."""

from __future__ import annotations

from pathlib import Path

NAME = "bench"
HELP = "measure performance of a stage and update reports/performance.md"
DESCRIPTION = """Run a benchmark suite and write its section of reports/performance.md.

Each suite times liplab's implementation and a straightforward reference
implementation in the same process and reports the speed-up ratio, next to the
target from the issue tracker. Use `--quick` for a smaller smoke run (not
written to the report unless --report is given)."""


def add_arguments(p):
    from liplab.bench import suite_names

    p.add_argument("suite", choices=suite_names() + ["all"], help="which suite to run")
    p.add_argument("--quick", action="store_true", help="small sizes, for a smoke run")
    p.add_argument("--report", type=Path, default=None,
                   help="Markdown report to update (default: reports/performance.md; --quick runs write nothing "
                        "unless this is given)")


def run(args) -> int:
    from liplab.bench import suites, write_section
    from liplab.log import log

    chosen = sorted(suites()) if args.suite == "all" else [args.suite]
    report = args.report
    if report is None and not args.quick:
        report = Path("reports") / "performance.md"
    for name in chosen:
        section = suites()[name].run(quick=args.quick)
        print(section.markdown())
        if report is not None:
            write_section(section, report)
            log(f"wrote section '{name}' of {report}")
    return 0
