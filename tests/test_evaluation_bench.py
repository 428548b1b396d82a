"""`liplab bench evaluation --quick` runs end to end: every fast path is checked equal to its reference inside."""


def test_bench_evaluation_quick(cli, tmp_path):
    report = tmp_path / "performance.md"
    code, out, err = cli("bench", "evaluation", "--quick", "--report", report)
    assert code == 0, err
    text = report.read_text()
    assert "<!-- bench:evaluation -->" in text
    for what in ("contour F-measure counts", "detector map (NMS + thinning)", "Canny map",
                 "representational floor per frame"):
        assert what in text, what
