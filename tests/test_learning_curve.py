"""The learning-curve protocol: nested clip subsets, one model per size, the report and its figure."""

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from liplab.correction.data import TakeData
from liplab.errors import InputError
from liplab.evaluation.experiments import ModelSpec, subsample_clips


def _data(n, take="t"):
    X = np.arange(n, dtype=float)[:, None] * np.ones((1, 3))
    return TakeData("S1", take, X, X * 2, np.ones(n, bool), [f"c{i}" for i in range(n)])


@settings(max_examples=40, deadline=None)
@given(n=st.integers(1, 130), a=st.floats(0.01, 1.0), b=st.floats(0.01, 1.0))
def test_clip_subsets_are_nested_whole_and_in_order(n, a, b):
    lo, hi = sorted((a, b))
    small, = subsample_clips([_data(n)], lo)
    large, = subsample_clips([_data(n)], hi)
    rows_s, rows_l = small.X[:, 0].astype(int), large.X[:, 0].astype(int)
    assert set(rows_s) <= set(rows_l) and rows_s.size >= min(n, 1)
    assert np.all(np.diff(rows_l) > 0)                                  # time order kept
    clips = np.unique(rows_l // 10)                                      # whole segments only
    assert rows_l.size == sum(min(10, n - 10 * c) for c in clips)
    assert len(clips) == max(1, int(np.floor(hi * -(-n // 10) + 0.5)))
    assert np.array_equal(large.Y, large.X * 2) and large.categories == [f"c{i}" for i in rows_l]


def test_clip_subsets_are_seeded_by_take_and_full_is_identity():
    d = [_data(100, "a"), _data(100, "b")]
    one, two = subsample_clips(d, 0.4), subsample_clips(d, 0.4)
    assert all(np.array_equal(x.X, y.X) for x, y in zip(one, two))
    assert subsample_clips(d, 1.0) is d
    with pytest.raises(InputError, match="fraction"):
        subsample_clips(d, 0.0)


def test_full_data_spec_keeps_its_cache_key():
    a = ModelSpec("ms", "rbf", "combined", ("S1",))
    assert a.key("d", "c") == ModelSpec("ms", "rbf", "combined", ("S1",), fraction=1.0).key("d", "c")
    assert a.key("d", "c") != ModelSpec("ms", "rbf", "combined", ("S1",), fraction=0.5).key("d", "c")


def test_learning_curve_protocol(tracked, tmp_path, cli):
    from liplab.evaluation import figures

    proto = tmp_path / "lc.toml"
    proto.write_text('protocol = "learning_curve"\ntitle = "lc"\nfractions = [0.5, 1.0]\n'
                     'test_subjects = ["S1", "S4"]\n')
    code, _, err = cli("evaluate", proto, "--dataset", tracked, "--reports", tmp_path / "rep")
    assert code == 0, err
    t = pd.read_csv(tmp_path / "rep" / "learning_curve.csv")
    allrows = t[t.section == "all"].set_index("method")
    assert list(allrows.index) == ["base", "ms_50pct", "ms_100pct"]
    # the quick world's takes are shorter than one clip: half of them is still the whole take
    assert 0 < allrows.loc["ms_50pct", "train_frames"] <= allrows.loc["ms_100pct", "train_frames"]
    assert np.isfinite(allrows["mean_cm"]).all()
    md = (tmp_path / "rep" / "learning_curve.md").read_text()
    assert "ms_100pct" in md and "learning_curve.png" in md and "surface distance" in md
    assert (tmp_path / "rep" / "learning_curve.png").stat().st_size > 1000     # drawn by the protocol run
    png = figures.learning_curve(t, tmp_path / "lc.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    proto.write_text('protocol = "learning_curve"\nfractions = [0.331, 0.334, 1.0]\n')
    code, _, err = cli("evaluate", proto, "--dataset", tracked, "--reports", tmp_path / "rep3")
    assert code == 2 and "same percentage" in err
    proto.write_text('protocol = "learning_curve"\nfractions = [0.0, 1.0]\n')
    code, _, err = cli("evaluate", proto, "--dataset", tracked, "--reports", tmp_path / "rep2")
    assert code == 2 and "fractions" in err
