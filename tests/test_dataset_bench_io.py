"""Smoke test of `liplab bench io --quick` (the figures themselves come from the full benchmark run)."""

from __future__ import annotations


def test_bench_io_quick(cli, tmp_path):
    report = tmp_path / "perf.md"
    code, out, err = cli("bench", "io", "--quick", "--report", report)
    assert code == 0, err
    text = report.read_text()
    assert "<!-- bench:io -->" in text and "read take fully" in text and "Open3D" in text
    assert "read back bit-exact: yes" in text
    # the quick run is a smoke run: it reports a speed-up but does not claim the targets
    row = next(ln for ln in out.splitlines() if ln.startswith("| read take fully"))
    assert "×" in row
