"""liplab.modelio: .npz + JSON model files — exact round trips, atomic writes, clear refusals."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest

from liplab import __version__
from liplab.errors import InputError
from liplab.modelio import FORMAT_VERSION, META_KEY, load_model, save_model
from liplab.regress import AffineRegressor, RBFNetwork


def sample_arrays():
    rng = np.random.default_rng(0)
    return {"weights": rng.standard_normal((33, 90)).astype(np.float32),
            "mean": rng.standard_normal(7),
            "mask": np.array([3, 1, 4, 1, 5], dtype=np.int64),
            "flags": np.array([True, False]),
            "sigma": np.array(0.1),
            "feature_names": np.array(["pca_0", "dist_12"]),
            "regressor/bias": rng.standard_normal(90)}


META = {"feature_set": "combined", "topology_hash": "ab12cd", "lam": 0.1, "subjects": ["S1", "S2"],
        "nested": {"n_frames": 3300, "ok": True}}


def test_round_trip_is_exact(tmp_path):
    path = save_model(tmp_path / "m.npz", sample_arrays(), META)
    arrays, meta = load_model(path)
    want = sample_arrays()
    assert set(arrays) == set(want)
    for k, v in want.items():
        assert arrays[k].dtype == v.dtype and arrays[k].shape == v.shape
        np.testing.assert_array_equal(arrays[k], v)
    assert {k: meta[k] for k in META} == META
    assert meta["format_version"] == FORMAT_VERSION and meta["liplab_version"] == __version__
    # a plain numpy reader needs no pickle either
    with np.load(path, allow_pickle=False) as z:
        assert json.loads(str(z[META_KEY][()]))["feature_set"] == "combined"


def test_numpy_scalars_in_meta_and_path_without_suffix(tmp_path):
    path = save_model(tmp_path / "model.bin", {"a": np.arange(3)}, {"n": np.int64(5), "x": np.float32(0.5)})
    assert path.exists() and not (tmp_path / "model.bin.npz").exists()
    _, meta = load_model(path)
    assert meta["n"] == 5 and meta["x"] == 0.5


def test_regressors_survive_the_file(tmp_path):
    rng = np.random.default_rng(1)
    X, Y = rng.standard_normal((80, 5)), rng.standard_normal((80, 12)).astype(np.float32)
    rbf = RBFNetwork(sigma=0.7, lam=0.2, prototype_stride=4).fit(X, Y)
    aff = AffineRegressor(lam=2.0).fit(X, Y)
    save_model(tmp_path / "m.npz", {**rbf.to_arrays("rbf/"), **aff.to_arrays("affine/")}, {"feature_set": "pca"})
    arrays, _ = load_model(tmp_path / "m.npz", expect={"feature_set": "pca"})
    np.testing.assert_array_equal(RBFNetwork.from_arrays(arrays, "rbf/").predict(X), rbf.predict(X))
    np.testing.assert_array_equal(AffineRegressor.from_arrays(arrays, "affine/").predict(X), aff.predict(X))


def test_overwrite_and_atomicity(tmp_path):
    path = tmp_path / "m.npz"
    save_model(path, {"a": np.arange(3)}, {"v": 1})
    with pytest.raises(InputError, match="already exists"):
        save_model(path, {"a": np.arange(4)}, {"v": 2})
    # a failing write leaves the old model intact and no temporary files behind
    with pytest.raises(InputError, match="dtype object"):
        save_model(path, {"a": np.array([{}, 1], dtype=object)}, {"v": 3}, overwrite=True)
    with pytest.raises(TypeError):
        save_model(path, {"a": np.arange(4)}, {"v": object()}, overwrite=True)
    with pytest.raises(InputError, match="not valid JSON"):
        save_model(path, {"a": np.arange(4)}, {"v": float("nan")}, overwrite=True)
    with pytest.raises(InputError, match="reserved"):
        save_model(path, {META_KEY: np.arange(2)}, {}, overwrite=True)
    arrays, meta = load_model(path)
    assert meta["v"] == 1 and list(arrays["a"]) == [0, 1, 2]
    save_model(path, {"a": np.arange(5)}, {"v": 4}, overwrite=True)
    assert load_model(path)[1]["v"] == 4
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.npz"]
    with pytest.raises(InputError, match="does not exist"):
        save_model(tmp_path / "nope" / "m.npz", {"a": np.arange(2)}, {})


def _one_line(err) -> str:
    assert "\n" not in str(err.value)
    return str(err.value)


def test_missing_and_corrupt_files(tmp_path):
    with pytest.raises(InputError, match="not found"):
        load_model(tmp_path / "absent.npz")
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip at all" * 10)
    with pytest.raises(InputError) as err:
        load_model(junk)
    assert "junk.npz" in _one_line(err)
    good = save_model(tmp_path / "good.npz", {"a": np.arange(1000.0)}, {})
    truncated = tmp_path / "trunc.npz"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(InputError) as err:
        load_model(truncated)
    _one_line(err)
    npy = tmp_path / "one.npy"
    np.save(npy, np.arange(3))
    with pytest.raises(InputError, match="single .npy"):
        load_model(npy)
    plain = tmp_path / "plain.npz"
    np.savez(plain, a=np.arange(3))
    with pytest.raises(InputError, match="no liplab model metadata"):
        load_model(plain)
    pickled = tmp_path / "pickled.npz"
    np.savez(pickled, **{META_KEY: np.array("{}"), "obj": np.array([{"x": 1}], dtype=object)})
    with pytest.raises(InputError) as err:
        load_model(pickled)
    _one_line(err)


def _rewrite_meta(path, **changes):
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays[META_KEY][()]))
    meta.update(changes)
    arrays[META_KEY] = np.array(json.dumps(meta))
    with zipfile.ZipFile(path, "w"):
        pass
    np.savez(path, **arrays)


def test_version_and_expectation_mismatches(tmp_path):
    path = save_model(tmp_path / "m.npz", {"a": np.arange(3)}, META)
    load_model(path, expect={"topology_hash": "ab12cd", "subjects": ("S1", "S2"), "nested": META["nested"]})
    with pytest.raises(InputError) as err:
        load_model(path, expect={"topology_hash": "ffff00"})
    msg = _one_line(err)
    assert "topology_hash" in msg and "'ab12cd'" in msg and "'ffff00'" in msg
    with pytest.raises(InputError, match="feature_set is 'combined' but 'pca' is expected"):
        load_model(path, expect={"feature_set": "pca"})
    with pytest.raises(InputError, match="has no 'mask_hash'"):
        load_model(path, expect={"mask_hash": "x"})
    _rewrite_meta(path, format_version=FORMAT_VERSION + 1)
    with pytest.raises(InputError) as err:
        load_model(path)
    assert f"version {FORMAT_VERSION + 1}" in _one_line(err)
    _rewrite_meta(path, format_version=FORMAT_VERSION, format="something-else")
    with pytest.raises(InputError, match="not a liplab model file"):
        load_model(path)
    _rewrite_meta(path, format="liplab-model", liplab_version="0.0.1")
    assert load_model(path)[1]["liplab_version"] == "0.0.1"  # informative unless expected
    with pytest.raises(InputError, match="liplab_version is '0.0.1'"):
        load_model(path, expect={"liplab_version": __version__})
