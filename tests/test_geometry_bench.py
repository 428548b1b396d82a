"""`liplab bench geometry --quick` runs end to end (figures are measured by the bench, not here)."""


def test_bench_geometry_quick(cli, tmp_path):
    report = tmp_path / "performance.md"
    code, out, err = cli("bench", "geometry", "--quick", "--report", report)
    assert code == 0, err
    text = report.read_text()
    assert "<!-- bench:geometry -->" in text
    for what in ("encode + decode", "decode alone", "one reconstruction", "batched reconstruction"):
        assert what in out
    assert "Exactness" in text
