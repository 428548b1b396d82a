"""`liplab bench render --quick` runs end to end and reports the split (figures are measured by the bench)."""


def test_bench_render_quick(cli, tmp_path):
    report = tmp_path / "performance.md"
    code, out, err = cli("bench", "render", "--quick", "--report", report)
    assert code == 0, err
    text = report.read_text()
    assert "<!-- bench:render -->" in text
    for what in ("render 640×480", "Open3D BVH build", "inside one render call: Open3D",
                 "everything else (numpy, OpenCV)", "Floor of this design"):
        assert what in text, what
