"""Performance benchmarks (`liplab bench <suite>`), reported in reports/performance.md.

A suite is a module ``liplab/bench/suite_<name>.py`` defining ``NAME``, ``HELP``
and ``run(quick: bool) -> Section``. Each suite measures liplab's code against a
straightforward reference implementation *in the same process*, so ratios are
meaningful on any machine. Running a suite replaces its own section of
``reports/performance.md`` (other suites' sections are kept).
"""

from __future__ import annotations

import datetime as _dt
import importlib
import platform
import pkgutil
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from liplab.io_utils import atomic_write_text


@dataclass
class Row:
    """One measured quantity: liplab's figure, the reference's, and the target."""

    what: str
    liplab: float
    unit: str
    reference: float | None = None
    target: str = ""
    passed: bool | None = None

    @property
    def ratio(self) -> float | None:
        if self.reference is None or self.reference == 0 or self.liplab == 0:
            return None
        # Ratios are "times better": throughput units go up, time units go down.
        if self.unit.endswith("/s"):
            return self.liplab / self.reference
        return self.reference / self.liplab


@dataclass
class Section:
    suite: str
    title: str
    rows: list[Row] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def markdown(self) -> str:
        stamp = _dt.datetime.now().strftime("%Y-%m-%d %H:%M")
        lines = [f"## {self.title}", "",
                 f"Regenerate: `liplab bench {self.suite}` · measured {stamp} on "
                 f"{platform.machine()}, {_cpu_count()} cores, Python {platform.python_version()}", "",
                 "| measurement | liplab | reference | speed-up | target | met |",
                 "|---|---:|---:|---:|---|:-:|"]
        for r in self.rows:
            ref = "" if r.reference is None else f"{_fmt(r.reference)} {r.unit}"
            ratio = "" if r.ratio is None else f"{r.ratio:.1f}×"
            met = "" if r.passed is None else ("yes" if r.passed else "**no**")
            lines.append(f"| {r.what} | {_fmt(r.liplab)} {r.unit} | {ref} | {ratio} | {r.target} | {met} |")
        if self.notes:
            lines.append("")
            lines.extend(f"- {n}" for n in self.notes)
        return "\n".join(lines) + "\n"


def _fmt(x: float) -> str:
    if x == 0:
        return "0"
    if abs(x) >= 100:
        return f"{x:,.0f}"
    if abs(x) >= 1:
        return f"{x:.2f}"
    return f"{x:.3g}"


def _cpu_count() -> int:
    import os

    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def best_time(fn: Callable[[], object], *, repeat: int = 3, number: int = 1) -> float:
    """Best wall time in seconds of ``number`` calls of ``fn``, over ``repeat`` runs."""
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        best = min(best, (time.perf_counter() - t0) / number)
    return best


def suite_names() -> list[str]:
    """The suites' names, from their module names (``suite_<name>``) without importing them: the CLI's
    parser lists them for every command."""
    return sorted(info.name[len("suite_"):] for info in pkgutil.iter_modules(__path__) if info.name.startswith("suite_"))


def suites() -> dict[str, object]:
    found = {}
    for name in suite_names():
        mod = importlib.import_module(f"{__name__}.suite_{name}")
        if mod.NAME != name:
            raise RuntimeError(f"benchmark module suite_{name} names itself {mod.NAME!r}; NAME must be {name!r}")
        found[name] = mod
    return found


HEADER = ("# Performance\n\nEvery figure below is measured by `liplab bench <suite>` on the machine named in its "
          "section, against a straightforward reference implementation run in the same process. "
          "Each suite rewrites only its own section.\n\n")


def write_section(section: Section, report: Path) -> Path:
    """Replace (or add) ``section`` in the Markdown report, atomically."""
    text = report.read_text() if report.exists() else HEADER
    marker_begin = f"<!-- bench:{section.suite} -->"
    marker_end = f"<!-- /bench:{section.suite} -->"
    block = f"{marker_begin}\n{section.markdown()}{marker_end}\n"
    pattern = re.compile(re.escape(marker_begin) + r".*?" + re.escape(marker_end) + r"\n?", re.S)
    if pattern.search(text):
        text = pattern.sub(lambda _m: block, text)
    else:
        text = text.rstrip("\n") + "\n\n" + block
    report.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(report, text)
    return report
