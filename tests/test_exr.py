"""EXR contour maps: exact channel and header round trips, clear errors (liplab.dataset.exr)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from liplab.dataset.exr import read_exr, write_exr
from liplab.errors import InputError

header_values = st.one_of(st.text(min_size=0, max_size=20), st.integers(-2**62, 2**62),
                          st.floats(allow_nan=False, allow_infinity=True, width=64))


@settings(max_examples=30, deadline=None)
@given(h=st.integers(1, 40), w=st.integers(1, 40), seed=st.integers(0, 2**16),
       header=st.dictionaries(st.from_regex(r"[a-z][a-zA-Z0-9_]{0,12}", fullmatch=True), header_values,
                              max_size=5))
def test_exr_round_trip_exact(tmp_path_factory, h, w, seed, header):
    header = {k: v for k, v in header.items() if k not in ("channels", "compression", "type", "name", "version",
                                                             "tiles", "view", "lineOrder")}
    rng = np.random.default_rng(seed)
    inner = rng.random((h, w), dtype=np.float32)
    outer = (rng.standard_normal((h, w)) * 1e6).astype(np.float32)
    path = tmp_path_factory.mktemp("exr") / "m.exr"
    write_exr(path, {"inner": inner, "outer": outer}, header)
    chans, hdr = read_exr(path)
    assert set(chans) == {"inner", "outer"}
    assert chans["inner"].dtype == np.float32 and np.array_equal(chans["inner"], inner)
    assert np.array_equal(chans["outer"], outer)
    assert hdr == header
    assert all(type(hdr[k]) is type(v) for k, v in header.items())


def test_exr_metadata_example(tmp_path):
    m = np.linspace(0, 1, 12, dtype=np.float32).reshape(3, 4)
    header = {"camera": "mono", "frame": 12, "detector": "random-forest v2", "threshold": 0.1, "scale": 0.5,
              "flag": True, "big": 2**40}
    write_exr(tmp_path / "c.exr", {"inner": m, "outer": 1 - m}, header)
    chans, hdr = read_exr(tmp_path / "c.exr")
    assert hdr == header and hdr["threshold"] == 0.1 and type(hdr["flag"]) is bool
    assert np.array_equal(chans["outer"], 1 - m)


def test_exr_errors(tmp_path):
    m = np.zeros((4, 5), np.float32)
    with pytest.raises(InputError, match="float64"):
        write_exr(tmp_path / "a.exr", {"inner": np.zeros((4, 5))})
    with pytest.raises(InputError, match="dtype"):
        write_exr(tmp_path / "a.exr", {"inner": np.zeros((4, 5), np.int32)})
    with pytest.raises(InputError, match="other channels"):
        write_exr(tmp_path / "a.exr", {"inner": m, "outer": np.zeros((5, 4), np.float32)})
    with pytest.raises(InputError, match="must be str, int or float"):
        write_exr(tmp_path / "a.exr", {"inner": m}, {"x": [1, 2]})
    with pytest.raises(InputError, match="reserved"):
        write_exr(tmp_path / "a.exr", {"inner": m}, {"compression": "none"})
    assert not list(tmp_path.iterdir())  # nothing half-written
    with pytest.raises(InputError, match="not found"):
        read_exr(tmp_path / "missing.exr")
    write_exr(tmp_path / "ok.exr", {"inner": m}, {"frame": 1})
    data = (tmp_path / "ok.exr").read_bytes()
    (tmp_path / "trunc.exr").write_bytes(data[: len(data) // 2])
    (tmp_path / "junk.exr").write_bytes(b"not an exr file at all" * 10)
    for name in ("trunc.exr", "junk.exr"):
        with pytest.raises(InputError, match="corrupt"):
            read_exr(tmp_path / name)
    with pytest.raises(InputError, match="already exists"):
        write_exr(tmp_path / "ok.exr", {"inner": m + 1}, overwrite=False)
    assert np.array_equal(read_exr(tmp_path / "ok.exr")[0]["inner"], m)
