"""Subject-centred features (the GR regressor's): each subject's features minus its feature centre,
the median of its raw features over its centre takes — monocular inputs only, never a truth."""

from __future__ import annotations

import numpy as np
import pytest

from liplab.correction import (CorrectionModel, FeatureExtractor, centre_takes, collect, feature_centre,
                               load_face_model, load_subject_context, raw_features, take_data)
from liplab.errors import InputError


@pytest.fixture(scope="module")
def parts(tracked):
    from liplab.dataset import Dataset

    ds = Dataset.open(tracked)
    model = load_face_model(ds.root)
    fx = FeatureExtractor("combined", centre="subject").fit(model)
    return ds, model, fx


def test_centre_takes_are_training_takes_else_all_but_reference(parts):
    ds, _, _ = parts
    man = ds.manifest()
    assert centre_takes(ds.subject("S1")) == [t for _, t in man.takes_with("train", ["S1"])]
    s5 = centre_takes(ds.subject("S5"))            # never trained on: every take but the reference capture
    assert s5 and "reference" not in s5 and all(man.role("S5", t) not in ("reference", "calibration") for t in s5)
    assert not man.takes_with("train", ["S5"])


def test_centre_is_the_median_of_raw_training_features(parts):
    ds, model, fx = parts
    sub = ds.subject("S1")
    ctx = load_subject_context(sub, model)
    rows = []
    for t in centre_takes(sub):
        X, ok = raw_features(sub.take(t), ctx, fx)
        rows.append(X[ok])
    expect = np.median(np.concatenate(rows), axis=0)
    c = feature_centre(sub, ctx, fx)
    assert c.shape == (fx.n_features,) and np.array_equal(c, expect)
    td = take_data(sub.take("test_01"), ctx, fx, with_layer=False)
    X, ok = raw_features(sub.take("test_01"), ctx, fx)
    assert np.array_equal(td.valid, ok)
    assert np.allclose(td.X[ok], X[ok] - c, rtol=0, atol=1e-12)
    # the centre reads no truth: the same with every test take's GroundTruth hidden is shown by
    # tests/test_no_truth_at_test_time.py for the whole correction; here it is built from features only
    assert fx.centre_key in ctx.centres


def test_one_subject_model_is_unchanged_by_centring(parts):
    """A constant shift of every feature is undone by the RBF network's standardization: a
    person-specific model predicts the same layer with or without centring."""
    ds, model, fx = parts
    sub = ds.subject("S1")
    names = [t for _, t in ds.manifest().takes_with("train", ["S1"])]
    layers = []
    for centre in ("none", "subject"):
        fxc = FeatureExtractor("combined", centre=centre).fit(model)
        contexts: dict = {}
        data = collect(ds, [(sub, t) for t in names], fxc, model, contexts=contexts)
        cm = CorrectionModel("rbf", "combined", sigma=1.0, lam=1.0, prototype_stride=2, centre=centre)
        cm.fit(data, model, fxc)
        td = take_data(sub.take("test_01"), contexts["S1"], fxc, with_layer=False)
        layers.append(cm.predict_layer(td.X[td.valid]))
    assert np.allclose(layers[0], layers[1], rtol=0, atol=1e-4), np.abs(layers[0] - layers[1]).max()


def test_centre_mismatch_and_bad_value_are_refused(parts):
    _, model, fx = parts
    with pytest.raises(InputError, match="centring"):
        FeatureExtractor("combined", centre="take")
    with pytest.raises(InputError, match="centring"):
        CorrectionModel(centre="mean").make_extractor(model)
    with pytest.raises(InputError, match="centres"):
        CorrectionModel(centre="none").fit([], model, fx)


def test_train_centre_cli_round_trip(tracked, tmp_path, cli):
    model_path = tmp_path / "gr.npz"
    code, _, err = cli("train", tracked, "--subjects", "S1,S4", "--centre", "subject", "--out", model_path)
    assert code == 0, err
    cm = CorrectionModel.load(model_path)
    assert cm.centre == "subject" and cm.extractor_.centre == "subject" and cm.meta_["centre"] == "subject"
    code, _, err = cli("correct", f"{tracked}/S5/test_01", "--model", model_path, "--name", "gr_centred")
    assert code == 0, err
    from liplab.dataset import Dataset

    tk = Dataset.open(tracked).subject("S5").take("test_01")
    assert "Corrected/gr_centred" in tk.meshes()
    assert np.isfinite(tk.read_mesh("Corrected/gr_centred")).all()
    code, _, err = cli("train", tracked, "--centre", "take", "--out", tmp_path / "x.npz")
    assert code == 2 and "--centre" in err and not (tmp_path / "x.npz").exists()


def test_gr_of_a_subject_never_trained_on_is_the_centred_all_subject_model():
    from liplab.evaluation.experiments import ModelSpec
    from liplab.evaluation.registry import model_for

    ms = ModelSpec("ms", subjects=("S1", "S2"))
    gr_all = ModelSpec("gr_all", subjects=("S1", "S2"), centre="subject")
    gr1 = ModelSpec("gr_noS1", subjects=("S2",), centre="subject")
    specs = {"ms": ms, "gr:S1": gr1, "gr:all": gr_all}
    assert model_for("gr", "S1", specs) is gr1
    assert model_for("gr", "S5", specs) is gr_all
    assert model_for("gr", "S2", {"ms": ms}) is None
    assert model_for("gr", "S5", {"ms": ms}) is ms
