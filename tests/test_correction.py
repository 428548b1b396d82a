"""The correction core (§4.2, §5): features, layers, the model file, train/correct/evaluate from the CLI.

A tracked copy of the quick dataset (S1, S4 train; S5 never trained) is built once per session,
with *oracle* contour maps rasterized from the true contour polylines, so these tests exercise the
correction independent of the contour detector's quality.
"""

from __future__ import annotations


import numpy as np
import pytest

from liplab import features as ft
from liplab.correction import (CorrectionModel, canonical_tracker, canonical_truth, face_mask, load_face_model,
                               load_subject_context)
from liplab.errors import InputError

from conftest import oracle_maps  # noqa: F401  (test_kill_trials imports it from here)


def test_contour_samples_and_search():
    from liplab.synth import tracker_model as tm

    M = tm.build_tracker_model()
    cs = ft.contour_samples(M.neutral, M.faces, M.contour_field, M.contour_level, M.mouth_vertices)
    on, out = cs.points(M.neutral)
    assert on.shape == (10, 3)
    # upper-lip samples above lower-lip samples in the template (model y up after the tilt)
    assert on[:5, 1].mean() > on[5:, 1].mean()
    # the outside points are farther from the lip centroid than the contour points
    c = on.mean(0)
    assert (np.linalg.norm(out - c, axis=1) > np.linalg.norm(on - c, axis=1)).all()
    # search on synthetic maps: a ridge at x = 30.5 and an inner ridge at x = 24.5, searching along +x from 28
    H, W = 40, 60
    xx = np.arange(W) + 0.5
    outer = np.exp(-((xx - 30.5) ** 2) / 2)[None].repeat(H, 0)[None]
    inner = np.exp(-((xx - 24.5) ** 2) / 2)[None].repeat(H, 0)[None]
    p = np.array([[[28.0, 20.5]]])
    d = np.array([[[1.0, 0.0]]])
    a, b, found = ft.search_contours(p, d, outer, inner, np.array([8.0]))
    assert found[0, 0] and a[0, 0] == pytest.approx(2.5) and b[0, 0] == pytest.approx(6.0)


def test_pca_keeps_99_percent():
    from liplab.synth import tracker_model as tm

    M = tm.build_tracker_model()
    pca = ft.ShapePCA.fit(M.blendshapes, M.mouth_vertices, keep=0.99)
    assert pca.energy.sum() >= 0.99 and pca.energy[:-1].sum() < 0.99
    # a blendshape combination is reproduced by its PCA coefficients up to the dropped energy
    w = np.zeros(75)
    w[[3, 30, 50]] = [0.5, 1.0, 0.3]
    C = (M.neutral + np.tensordot(w, M.blendshapes, 1))[None]
    coef = pca.transform(C, M.neutral)
    rec = coef @ pca.components
    full = (C - M.neutral)[0, pca.vertices].ravel()
    assert np.linalg.norm(rec - full) < 0.15 * np.linalg.norm(full)


def test_layer_reproduces_truth_through_reconstruction(tracked):
    """Encoding F_Ĥ F_C^-1 (eq. 1) and reconstructing from C gives Ĥ back: exactly when C and Ĥ agree
    outside the mask (where vertices are pinned), and much closer on real tracker output."""
    from liplab.dataset import Dataset
    from liplab.evaluation.metrics import lip_error
    from liplab.geometry import Reconstructor, correction_layer

    ds = Dataset.open(tracked)
    model = load_face_model(tracked)
    sub = ds.subject("S1")
    ctx = load_subject_context(sub, model)
    tk = sub.take("test_01")
    C, _, _ = canonical_tracker(tk)
    H = canonical_truth(tk, ctx)
    fm = face_mask(model)
    rec = Reconstructor(ctx.C0, model.faces, fm)
    from liplab.geometry import erode_vertices

    inside = erode_vertices(model.faces, model.mouth_vertices, 1)   # every incident face is in the mask
    mix = H[:4].copy()
    mix[:, inside] = C[:4, inside]                                  # tracker mouth, true surroundings
    X = rec.reconstruct(mix, correction_layer(mix, H[:4], model.faces, fm))
    assert np.abs(X - H[:4]).max() < 1e-6 * np.abs(H).max()
    # real tracker output: the boundary stays the tracker's, the shape inside is corrected
    X = rec.reconstruct(C[:4], correction_layer(C[:4], H[:4], model.faces, fm))
    before = lip_error(C[:4], H[:4], model.mouth_vertices, model.lip_vertices).mean()
    after = lip_error(X, H[:4], model.mouth_vertices, model.lip_vertices).mean()
    assert after < 0.6 * before


def test_train_correct_cli_and_model_file(tracked, tmp_path, cli):
    model_path = tmp_path / "ms.npz"
    code, _, err = cli("train", tracked, "--subjects", "S1,S4", "--out", model_path)
    assert code == 0, err
    assert "trained rbf" in err and model_path.exists()
    code, _, err = cli("train", tracked, "--subjects", "S1,S4", "--out", model_path)
    assert code == 2 and "already exists" in err
    # correcting needs only monocular inputs: hide the truth, correct anyway
    code, _, err = cli("correct", f"{tracked}/S5/test_01", "--model", model_path)
    assert code == 0, err
    from liplab.dataset import Dataset

    tk = Dataset.open(tracked).subject("S5").take("test_01")
    assert "Corrected/ms" in tk.meshes()
    ood = tk.read_frame_data("Tracker/Corrected/ms", "ood")
    assert ood.shape == (tk.num_frames,) and np.isfinite(ood).all()
    code, _, err = cli("correct", f"{tracked}/S5/test_01", "--model", model_path)
    assert code == 2 and "--overwrite" in err
    # wrong feature set / topology / corrupt file
    with pytest.raises(InputError, match="feature_set"):
        CorrectionModel.load(model_path, feature_set="pca")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(model_path.read_bytes()[:1000])
    code, _, err = cli("correct", f"{tracked}/S5/test_01", "--model", bad, "--name", "x")
    assert code == 2 and "not a readable liplab model" in err


def test_correction_learns_its_targets_on_unseen_takes(tracked):
    """On unseen takes the model comes closer to what it was trained toward — the truth resampled
    through liplab's own registration (the registration-based metric). Whether that also brings the
    lips closer to the *true* correspondence is the ladder protocol's question (reports/ladder.md):
    on this small world it does not, so no such claim is asserted here."""
    from liplab.dataset import Dataset
    from liplab.evaluation.experiments import Experiment, ModelSpec, frame_errors

    ds = Dataset.open(tracked)
    exp = Experiment(ds, models_dir=tracked / "models")
    spec = ModelSpec("ms_test", "rbf", "combined", ("S1", "S4"))
    errs = []
    for s in ("S1", "S4"):
        tk = ds.subject(s).take("test_01")
        meshes = {"base": tk.read_mesh("Coarse").astype(np.float64), "ms": exp.corrected(spec, s, "test_01")}
        errs.append(frame_errors(exp, s, "test_01", meshes, surface=False))
    import pandas as pd

    e = pd.concat(errs)
    assert exp.primary_metric == "true" and np.allclose(e.error_cm, e.true_cm)
    base = e[e.method == "base"].registration_cm.mean()
    ms = e[e.method == "ms"].registration_cm.mean()
    assert ms < 0.9 * base, (base, ms)


def test_experiment_caches_give_what_a_fresh_computation_gives(tracked, tmp_path):
    """Correcting a take computes its features only; asking for the layer later adds exactly the
    layer a fresh experiment computes. A model read back from the cache (its key read first, without
    the arrays) corrects exactly as the trained one and is not rewritten; a key that differs is not served."""
    from liplab.dataset import Dataset
    from liplab.evaluation import experiments as E
    from liplab.io_utils import file_identity
    from liplab.modelio import model_meta

    ds = Dataset.open(tracked)
    models = tmp_path / "models"
    spec = E.ModelSpec("ms_cache_test", "rbf", "combined", ("S1", "S4"))
    exp = E.Experiment(ds, models_dir=models)
    V = exp.corrected(spec, "S4", "test_01")
    td = exp._test_data[("S4", "test_01", "combined", False, "none")]
    assert td.Y is None                                   # correcting needs no truth layer
    with_y = exp.test_data("S4", "test_01", "combined")
    fresh = E.Experiment(ds, models_dir=models).test_data("S4", "test_01", "combined")
    assert with_y.Y is not None and np.array_equal(with_y.Y, fresh.Y) and np.array_equal(with_y.X, fresh.X)
    path = models / f"{spec.name}.npz"
    assert model_meta(path)["cache_key"] == spec.key(exp.ds_key, exp.code_key)
    assert model_meta(tmp_path / "missing.npz") is None
    (tmp_path / "not_a_model.npz").write_bytes(b"PK\x03\x04 truncated")
    assert model_meta(tmp_path / "not_a_model.npz") is None
    before = file_identity(path)
    exp2 = E.Experiment(Dataset.open(tracked), models_dir=models)
    assert np.array_equal(exp2.corrected(spec, "S4", "test_01"), V)
    assert file_identity(path) == before                                  # read back, not retrained
    other = E.ModelSpec("ms_cache_test", "rbf", "combined", ("S1", "S4"), fraction=0.5)   # same file, other key
    assert E._cached_model(path, other.key(exp.ds_key, exp.code_key), exp.model) is None


def test_evaluate_protocol_and_bad_subjects(tracked, tmp_path, cli):
    proto = tmp_path / "mini.toml"
    proto.write_text('protocol = "table1"\ntitle = "mini"\ntest_subjects = ["S1", "S4"]\nmethods = ["base", "ms"]\n')
    code, out, err = cli("evaluate", proto, "--dataset", tracked, "--reports", tmp_path / "rep")
    assert code == 0, err
    md = (tmp_path / "rep" / "table1.md").read_text()
    assert "Base (tracker)" in md and "Ours (MS)" in md and (tmp_path / "rep" / "table1.csv").exists()
    proto.write_text('protocol = "table1"\ntitle = "mini"\ntest_subjects = ["S9"]\n')
    code, _, err = cli("evaluate", proto, "--dataset", tracked, "--reports", tmp_path / "rep2")
    assert code == 2 and "S9" in err
    code, _, err = cli("evaluate", "table99", "--dataset", tracked)
    assert code == 2 and "not found" in err


def test_model_cache_is_rebuilt_when_upstream_results_change(tracked, tmp_path, capsys):
    """The protocols' model cache is keyed by recipe and code; the pipeline also tells it which
    upstream results it was trained on, and a change (e.g. tracking rerun) retrains the models."""
    from liplab.stages import run_evaluate

    proto = tmp_path / "mini.toml"
    proto.write_text('protocol = "table1"\ntitle = "mini"\ntest_subjects = ["S1"]\nmethods = ["base", "ms"]\n')
    model = tracked / "models" / "ms_rbf_combined.npz"

    def run(key):
        run_evaluate(tracked, protocols=[str(proto)], reports=tmp_path / "rep", inputs_key=key)
        return model.stat().st_mtime_ns

    first = run("upstream-a")
    assert (tracked / "models" / "inputs_key.txt").read_text().strip() == "upstream-a"
    capsys.readouterr()
    assert run("upstream-a") == first                        # same upstream: the cached model is reused
    assert "retraining" not in capsys.readouterr().err
    assert run("upstream-b") != first                        # upstream changed: retrained
    assert "retraining" in capsys.readouterr().err
