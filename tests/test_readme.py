"""The README's commands, executed as written (slow: they run the quick job)."""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def readme_block(heading: str) -> list[str]:
    """The command lines of the first fenced code block after ``heading`` (comments stripped)."""
    text = (ROOT / "README.md").read_text()
    part = text[text.index(heading):]
    block = re.search(r"```\n(.*?)```", part, re.S).group(1)
    lines = []
    for line in block.splitlines():
        line = line.split("  #")[0].strip()
        if line and not line.startswith("#"):
            lines.append(line)
    return lines


def run_lines(lines: list[str], cwd: Path) -> None:
    env = {**os.environ, "LIPLAB_PROGRESS": "0",
           "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"}
    for line in lines:
        if line.startswith(". ") or line.startswith("source "):
            continue                      # the venv is already active in the test's interpreter
        res = subprocess.run(line, shell=True, cwd=cwd, env=env, capture_output=True, text=True, timeout=1800)
        assert res.returncode == 0, f"`{line}` failed ({res.returncode}): {res.stderr[-800:]}"


def test_readme_blocks_parse():
    tour = readme_block("## Five-minute tour")
    assert tour[0].startswith(". .venv/bin/activate") and any(x.startswith("liplab synth") for x in tour)
    assert all(shlex.split(x) for x in tour)


@pytest.mark.slow
def test_readme_tour_runs_as_written(tmp_path):
    (tmp_path / "datasets").mkdir()
    (tmp_path / "datasets" / "default.toml").write_text((ROOT / "datasets" / "default.toml").read_text())
    run_lines(readme_block("## Five-minute tour"), tmp_path)
    assert (tmp_path / "reports" / "quick" / "table1.md").is_file()
    assert (tmp_path / "s1_rig.usdc").is_file() and (tmp_path / "s1_test.usdc").is_file()
