"""Temporal smoothing and the OOD fallback of the correction (issue 18 items 2 and 3): the filters
against scipy and their definitions, jitter reduction on a noisy sequence, the AUROC against
scikit-learn, the cross-validation reading training takes only, and `correct --smooth` /
`--ood-fallback` from the CLI on the session's tracked quick dataset."""

from __future__ import annotations

import numpy as np
import pytest

from liplab.correction import temporal
from liplab.errors import InputError


def test_savgol_matches_scipy_and_runs():
    from scipy.signal import savgol_filter

    rng = np.random.default_rng(0)
    X = rng.normal(size=(40, 5, 3))
    assert np.array_equal(temporal.savgol(X, 7, 2), savgol_filter(X, 7, 2, axis=0, mode="interp"))
    # a sequence shorter than the window uses the largest odd window that fits; too short: unchanged
    assert np.allclose(temporal.savgol(X[:6], 9, 2), savgol_filter(X[:6], 5, 2, axis=0, mode="interp"))
    assert np.array_equal(temporal.savgol(X[:3], 9, 2), X[:3])
    # a quadratic is reproduced exactly by an order-2 window
    t = np.arange(20.0)
    assert np.allclose(temporal.savgol(0.3 * t ** 2 - t, 9, 2), 0.3 * t ** 2 - t)
    # filtering over runs: frames outside the kept runs are untouched, each run filtered on its own
    keep = np.ones(40, bool)
    keep[[10, 11, 25]] = False
    sm = temporal.Smoother("savgol", window=5)
    Y = sm.apply(X, keep, 30.0)
    assert temporal.runs(keep) == [(0, 10), (12, 25), (26, 40)]
    assert np.array_equal(Y[~keep], X[~keep])
    assert np.allclose(Y[12:25], savgol_filter(X[12:25], 5, 2, axis=0, mode="interp"))


def test_one_euro_is_a_causal_adaptive_low_pass():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(50, 4))
    y = temporal.one_euro(x, 30.0, min_cutoff=2.0, beta=0.0)
    # beta = 0: a first-order exponential smoother with the cutoff's alpha
    a = 1.0 / (1.0 + 30.0 / (2 * np.pi * 2.0))
    ref = np.empty_like(x)
    ref[0] = x[0]
    for f in range(1, 50):
        ref[f] = a * x[f] + (1 - a) * ref[f - 1]
    assert np.allclose(y, ref)
    # causal: changing the future leaves the past unchanged
    x2 = x.copy()
    x2[30:] += 5
    assert np.array_equal(temporal.one_euro(x2, 30.0, 2.0, 0.5)[:30], temporal.one_euro(x, 30.0, 2.0, 0.5)[:30])
    # a larger beta follows a fast ramp more closely (less lag)
    ramp = np.linspace(0, 10, 60)[:, None]
    lag0 = np.abs(temporal.one_euro(ramp, 30.0, 1.0, 0.0) - ramp)[-10:].mean()
    lag1 = np.abs(temporal.one_euro(ramp, 30.0, 1.0, 1.0) - ramp)[-10:].mean()
    assert lag1 < 0.5 * lag0


@pytest.mark.parametrize("smoother", [temporal.Smoother("savgol", window=9, on="mesh"),
                                      temporal.Smoother("euro", min_cutoff=2.0, on="mesh")])
def test_smoothing_reduces_jitter_of_a_noisy_sequence(smoother):
    from liplab.evaluation.metrics import jitter

    rng = np.random.default_rng(2)
    t = np.arange(60) / 30.0
    base = rng.normal(size=(1, 30, 3))
    clean = base + 0.5 * np.sin(2 * np.pi * 0.5 * t)[:, None, None] * np.array([1.0, 0.3, 0.0])
    noisy = clean + rng.normal(scale=0.05, size=clean.shape)
    mask = np.ones(30, bool)
    out = smoother.apply(noisy, np.ones(60, bool), 30.0)
    assert jitter(out, mask) < 0.35 * jitter(noisy, mask)
    assert np.abs(out - clean).mean() < np.abs(noisy - clean).mean()


def test_parse_smooth_and_fallback():
    assert temporal.parse_smooth("auto") == "auto"
    assert not temporal.parse_smooth("none").active
    for spec in ("savgol:7:2", "savgol:5:2@features", "euro:2:0.5@mesh", "savgol:9:3@mesh"):
        assert temporal.parse_smooth(spec).spec() == spec
    assert temporal.parse_smooth("savgol:7").spec() == "savgol:7:2"
    for bad in ("savgol:4", "savgol:5:5", "savgol", "euro:0", "euro:-1", "gauss:3", "savgol:5@head", ""):
        with pytest.raises(InputError):
            temporal.parse_smooth(bad)
    assert temporal.parse_fallback("auto") == "auto" and temporal.parse_fallback("none") is None
    assert temporal.parse_fallback("1.5") == 1.5
    for bad in ("0", "-2", "x", "nan"):
        with pytest.raises(InputError):
            temporal.parse_fallback(bad)


def test_fallback_weights_and_blend():
    w = temporal.fallback_weights(np.array([0.5, 1.0, 1.25, 1.5, 3.0, np.nan]), 1.0)
    assert np.allclose(w, [1, 1, 0.5, 0, 0, 1])
    assert np.array_equal(temporal.fallback_weights(np.array([9.0]), None), [1.0])
    y = np.random.default_rng(3).normal(size=(3, 4, 9))
    b = temporal.blend_to_base(y, np.array([1.0, 0.0, 0.5]))
    assert np.allclose(b[0], y[0]) and np.allclose(b[1], temporal.IDENTITY_LAYER)
    assert np.allclose(b[2], 0.5 * (y[2] + temporal.IDENTITY_LAYER))
    # the identity layer is encode(I)
    from liplab.geometry.gradients import encode

    assert np.allclose(encode(np.eye(3)), temporal.IDENTITY_LAYER)


def test_auroc_and_ood_stats_against_sklearn_and_scipy():
    from scipy.stats import spearmanr
    from sklearn.metrics import roc_auc_score

    from liplab.evaluation.metrics import auroc
    from liplab.evaluation.temporal import ood_stats

    rng = np.random.default_rng(4)
    s = np.round(rng.normal(size=200), 1)            # ties
    y = rng.random(200) < 1 / (1 + np.exp(-2 * s))
    assert auroc(s, y) == pytest.approx(roc_auc_score(y, s), abs=1e-12)
    assert np.isnan(auroc(s, np.zeros(200, bool)))
    gain = -s + rng.normal(scale=0.5, size=200)
    st = ood_stats(s, gain)
    assert st["spearman_rho"] == pytest.approx(spearmanr(s, gain)[0], abs=1e-3)
    assert st["auroc_worse"] == pytest.approx(roc_auc_score(gain < 0, s), abs=1e-3)


# ------------------------------------------------------------------------------------- on a dataset
@pytest.fixture(scope="module")
def model_s1(tracked, tmp_path_factory, cli):
    """An S1 model (fixed λ/σ: no grid search) trained from the CLI, with its temporal CV."""
    out = tmp_path_factory.mktemp("temporal") / "s1.npz"
    code, _, err = cli("train", tracked, "--subjects", "S1", "--sigma", "1", "--lam", "0.1", "--out", out)
    assert code == 0, err
    assert "temporal cross-validation" in err
    return out


@pytest.fixture(scope="module")
def cli(request):
    """The CLI fixture for module-scoped use (output captured by pytest)."""
    from liplab.cli import main

    def _run(*argv):
        import contextlib
        import io

        buf = io.StringIO()
        with contextlib.redirect_stderr(buf):
            try:
                code = main([str(a) for a in argv])
            except SystemExit as exc:
                code = exc.code if isinstance(exc.code, int) else 2
        return code, "", buf.getvalue()

    return _run


def test_cv_reads_training_takes_only(tracked, model_s1, monkeypatch):
    """The stored choice came from S1's training clips; rerunning the CV records every truth it reads."""
    from liplab.correction import CorrectionModel, collect, data as cdata, load_face_model
    from liplab.dataset import Dataset
    from liplab.modelio import load_model

    _, meta = load_model(model_s1)
    tc = meta["temporal"]
    assert set(t["kind"] for t in tc["table"]) == {"smooth", "ood_fallback"}
    assert sum(t["chosen"] for t in tc["table"]) == 2
    assert isinstance(temporal.parse_smooth(tc["smooth"]), temporal.Smoother)
    read = []
    orig = cdata.canonical_truth
    monkeypatch.setattr(cdata, "canonical_truth", lambda take, ctx: read.append(take.name) or orig(take, ctx))
    ds = Dataset.open(tracked)
    model = load_face_model(tracked)
    cm = CorrectionModel.load(model_s1, model=model)
    sub = ds.subject("S1")
    pairs = [(sub, t) for _, t in ds.manifest().takes_with("train", ["S1"])]
    contexts = {}
    data = collect(ds, pairs, cm.extractor_, model, contexts=contexts)
    read.clear()
    res = temporal.choose(ds, data, cm, model, contexts, 30.0)
    assert read and set(read) <= {t for _, t in pairs}
    assert all(ds.manifest().role("S1", t) == "train" for t in read)
    assert res["smooth"] == tc["smooth"] and res["ood_fallback"] == tc["ood_fallback"]


def test_correct_cli_smooth_and_fallback(tracked, model_s1, cli):
    from liplab.correction import load_face_model, stable_vertices
    from liplab.dataset import Dataset
    from liplab.evaluation.metrics import jitter, rigid_free
    from liplab.modelio import load_model

    tgt = f"{tracked}/S5/test_01"
    for name, extra in (("raw", ["--smooth", "none", "--ood-fallback", "none"]),
                        ("sg", ["--smooth", "savgol:5@mesh", "--ood-fallback", "none"]),
                        ("fb", ["--smooth", "none", "--ood-fallback", "1e-9"]),
                        ("auto", [])):
        code, _, err = cli("correct", tgt, "--model", model_s1, "--name", name, *extra)
        assert code == 0, err
    tk = Dataset.open(tracked).subject("S5").take("test_01")
    model = load_face_model(tracked)
    V = {n: tk.read_mesh(f"Corrected/{n}").astype(np.float64) for n in ("raw", "sg", "fb", "auto")}
    base = tk.read_mesh("Coarse").astype(np.float64)
    ref = base[0]
    st = stable_vertices(model)
    jit = {n: jitter(rigid_free(v, ref, st), model.lip_vertices) for n, v in V.items()}
    assert jit["sg"] < 0.8 * jit["raw"], jit
    # a threshold below every score: every frame falls back to Base (float32 storage)
    assert np.abs(V["fb"] - base).max() < 1e-4
    assert not np.allclose(V["raw"], base, atol=1e-3)
    # auto = the model's cross-validated choice, recorded on the output
    tc = load_model(model_s1)[1]["temporal"]
    assert tk.read_attribute("Tracker/Corrected/auto", "smooth") == tc["smooth"]
    fb = tc["ood_fallback"]
    assert tk.read_attribute("Tracker/Corrected/auto", "oodFallback") == ("none" if fb is None else f"{fb:g}")
    assert tk.read_attribute("Tracker/Corrected/sg", "smooth") == "savgol:5:2@mesh"


@pytest.mark.parametrize("flag,value,word", [("--smooth", "savgol:4", "odd"), ("--smooth", "blur", "--smooth"),
                                             ("--ood-fallback", "-1", "positive")])
def test_bad_temporal_flags_refused_in_one_line(flag, value, word, tmp_path, capsys):
    from liplab.cli import main

    code = main(["correct", str(tmp_path / "nowhere"), "--model", str(tmp_path / "m.npz"), flag, value])
    err = capsys.readouterr().err
    assert code == 2 and word in err and len(err.strip().splitlines()) == 1, err
