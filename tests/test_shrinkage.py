"""The generic regressor's shrinkage: the predicted layer moved only a share of the way from the
tracker ("no correction", the identity layer) to the regressor's prediction."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict

import numpy as np
import pytest

from liplab.correction import CorrectionModel, FeatureExtractor, collect, load_face_model, take_data
from liplab.correction.model import GENERIC_SHRINKAGE
from liplab.errors import InputError
from liplab.geometry.gradients import IDENTITY_LAYER, decode


@pytest.fixture(scope="module")
def fitted(tracked):
    from liplab.dataset import Dataset

    ds = Dataset.open(tracked)
    model = load_face_model(ds.root)
    fx = FeatureExtractor("combined").fit(model)
    sub = ds.subject("S1")
    contexts: dict = {}
    data = collect(ds, [(sub, t) for _, t in ds.manifest().takes_with("train", ["S1"])], fx, model, contexts=contexts)
    cm = CorrectionModel("rbf", "combined", sigma=1.0, lam=1.0, prototype_stride=2).fit(data, model, fx)
    td = take_data(sub.take("test_01"), contexts["S1"], fx, with_layer=False)
    return model, cm, td.X[td.valid]


def test_shrinkage_one_is_the_regressors_own_prediction_bitwise(fitted):
    _, cm, X = fitted
    assert cm.shrinkage == 1.0
    assert np.array_equal(cm.predict_layer(X), cm.reg_.predict(X).reshape(len(X), -1, 9))


@pytest.mark.parametrize("s", [0.25, GENERIC_SHRINKAGE, 0.999])
def test_shrunk_layer_lies_between_the_identity_and_the_prediction(fitted, s):
    _, cm, X = fitted
    full = cm.predict_layer(X).astype(np.float64)
    cm.set_params(shrinkage=s)
    try:
        shrunk = cm.predict_layer(X).astype(np.float64)
    finally:
        cm.set_params(shrinkage=1.0)
    assert shrunk.shape == full.shape
    assert np.allclose(shrunk, IDENTITY_LAYER + s * (full - IDENTITY_LAYER), rtol=0, atol=1e-6)
    # every triangle's decoded gradient is closer to the identity than the full prediction's (the
    # rotation is the same axis with a smaller angle, the stretch a convex blend toward I)
    I3 = np.eye(3)
    d_full = np.linalg.norm(decode(full) - I3, axis=(-2, -1))
    d_shrunk = np.linalg.norm(decode(shrunk) - I3, axis=(-2, -1))
    assert (d_shrunk <= d_full + 1e-6).all()


def test_shrinkage_survives_the_model_file_and_an_old_file_loads_as_one(fitted, tmp_path):
    from liplab.modelio import load_model, save_model

    model, cm, X = fitted
    cm.set_params(shrinkage=0.7)
    try:
        path = cm.save(tmp_path / "gr.npz")
        expect = cm.predict_layer(X)
    finally:
        cm.set_params(shrinkage=1.0)
    back = CorrectionModel.load(path, model=model)
    assert back.shrinkage == 0.7 and back.params_["shrinkage"] == 0.7
    assert np.array_equal(back.predict_layer(X), expect)
    arrays, meta = load_model(path)
    del meta["shrinkage"]                     # a model written before the setting existed
    save_model(tmp_path / "old.npz", arrays, meta)
    old = CorrectionModel.load(tmp_path / "old.npz", model=model)
    assert old.shrinkage == 1.0 and "shrinkage" not in old.params_
    for bad in ("half", 2.0, True):           # a damaged file: one clear error, not a crash or a silent blow-up
        save_model(tmp_path / "bad.npz", arrays, {**meta, "shrinkage": bad}, overwrite=True)
        with pytest.raises(InputError, match=r"bad\.npz: shrinkage must be"):
            CorrectionModel.load(tmp_path / "bad.npz", model=model)


@pytest.mark.parametrize("bad", [0.0, -0.5, 1.5, "half", None, True, np.float32(2.0)])
def test_bad_shrinkage_is_refused_before_any_work(fitted, bad):
    model, _, _ = fitted
    with pytest.raises(InputError, match="shrinkage"):
        CorrectionModel(shrinkage=bad).make_extractor(model)


def test_cli_train_shrinkage(tracked, tmp_path, cli):
    out = tmp_path / "gr.npz"
    code, _, err = cli("train", tracked, "--subjects", "S1,S4", "--centre", "subject", "--shrinkage", "0.7",
                       "--out", out)
    assert code == 0, err
    assert CorrectionModel.load(out).shrinkage == 0.7
    code, _, err = cli("train", tracked, "--subjects", "S1", "--shrinkage", "0", "--out", tmp_path / "x.npz")
    assert code == 2 and "shrinkage" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x.npz").exists()


def test_gr_specs_shrink_and_a_full_model_keeps_its_cache_key():
    from types import SimpleNamespace

    from liplab.evaluation import experiments as E

    class Manifest:
        def takes_with(self, role, subjects=None):
            return [(s, "train_01") for s in ("S1", "S2", "S3")] if role == "train" else []

        def trainable_subjects(self):
            return ["S1", "S2", "S3"]

    specs = E.standard_specs(SimpleNamespace(manifest=Manifest, root="x"))
    assert {k: v.shrinkage for k, v in specs.items()} == {
        "ms": 1.0, "ps:S1": 1.0, "ps:S2": 1.0, "ps:S3": 1.0, "gr:S1": GENERIC_SHRINKAGE, "gr:S2": GENERIC_SHRINKAGE,
        "gr:S3": GENERIC_SHRINKAGE, "gr:all": GENERIC_SHRINKAGE}
    ms = specs["ms"]
    legacy = {k: v for k, v in asdict(ms).items() if k not in ("fraction", "shrinkage")}
    expect = hashlib.sha256(json.dumps([legacy, "d", "c"], sort_keys=True).encode()).hexdigest()[:16]
    assert ms.key("d", "c") == expect
    assert specs["gr:S1"].key("d", "c") != E.ModelSpec(**{**asdict(specs["gr:S1"]), "shrinkage": 1.0}).key("d", "c")
