"""Model-based §4.1 registration: the tracker's model fitted to a surface recovers a shape the model
can make, and its embedding puts every vertex back on itself."""

from __future__ import annotations

import numpy as np
import pytest

from liplab.correction.model_registration import fit_model_to_surface
from liplab.errors import InputError
from liplab.face_model import FaceModel
from liplab.geometry import rotation_exp
from liplab.synth.tracker_model import build_tracker_model


@pytest.fixture(scope="module")
def model():
    tm = build_tracker_model()
    return FaceModel.from_arrays(tm.to_arrays(), {"units": "mm", "contour_level": 0.55})


def _target(model, rng):
    alpha = rng.normal(0, 0.6, model.n_identity)
    w = np.zeros(model.n_blendshapes)
    w[rng.choice(model.n_blendshapes, 4, replace=False)] = rng.uniform(0.1, 0.5, 4)
    s, R, t = 0.1, rotation_exp(np.array([0.05, -0.1, 0.02])), np.array([0.3, -0.2, 5.0])
    return model.shape(alpha, w), (s, R, t)


@pytest.mark.parametrize("prior, iterations, tol", [((1e-9, 1e-9), 300, 0.005), (None, None, 0.015)])
def test_fit_recovers_a_model_shape_and_embeds_vertices_on_themselves(model, prior, iterations, tol):
    """Without the expression prior the fit converges onto the shape (300 rounds of the trust region
    leave < 0.005 cm, 500 leave 0.0004); the default annealed prior biases the weights toward 0, by
    < 0.015 cm in the default 150 rounds."""
    from liplab.geometry import resample

    rng = np.random.default_rng(3)
    X, (s, R, t) = _target(model, rng)
    V = s * X @ R.T + t                                   # the target surface: the model's own mesh (cm)
    L = model.landmarks(V)
    # start: the generic neutral, a pose 2 degrees and 1 mm off
    start = (s * 1.02, rotation_exp(np.array([0.0, 0.035, 0.0])) @ R, t + 0.1)
    kw = {} if prior is None else {"expression_prior": prior, "iterations": iterations}
    fit = fit_model_to_surface(model, V, model.faces, L, similarity0=start, **kw)
    err = np.linalg.norm(fit.vertices - V, axis=1)
    assert err[model.mouth_vertices].mean() < tol, err[model.mouth_vertices].mean()
    # the embedding: vertex i lands next to vertex i of the target
    moved = np.linalg.norm(resample(V, model.faces, fit.embedding) - V, axis=1)
    assert moved[model.lip_vertices].mean() < tol
    assert fit.landmark_error.mean() < tol
    assert fit.n_constraints > 0.9 * model.n_vertices


def test_fit_bad_landmarks(model):
    V = model.neutral * 0.1
    with pytest.raises(InputError, match=r"\(68, 3\)"):
        fit_model_to_surface(model, V, model.faces, np.zeros((10, 3)))
    L = np.full((68, 3), np.nan)
    with pytest.raises(InputError, match="at least 3 known landmarks"):
        fit_model_to_surface(model, V, model.faces, L)


def test_unknown_registration_method_is_an_input_error(tmp_path):
    from liplab.correction import correspond_subject

    with pytest.raises(InputError, match="unknown registration method"):
        correspond_subject(None, None, method="magic")


def test_fit_does_not_depend_on_the_models_units(model):
    """The same model stored in cm instead of mm gives the same fit (the data terms are in mm)."""
    rng = np.random.default_rng(5)
    X, (s, R, t) = _target(model, rng)
    V = s * X @ R.T + t
    arrays = {k: getattr(model, k) for k in ("faces", "neutral", "identity_basis", "blendshapes", "landmark_tri",
                                             "landmark_bary", "mouth_vertices", "lip_vertices")}
    cm = FaceModel.from_arrays({**arrays, **{k: arrays[k] * 0.1 for k in ("neutral", "identity_basis", "blendshapes")}},
                               {"units": "cm"})
    kw = dict(iterations=30)
    a = fit_model_to_surface(model, V, model.faces, model.landmarks(V), **kw)
    b = fit_model_to_surface(cm, V, cm.faces, cm.landmarks(V), **kw)
    assert np.abs(a.vertices - b.vertices).max() < 1e-6
    assert np.abs(a.alpha - b.alpha).max() < 1e-6 and np.abs(a.weights - b.weights).max() < 1e-6
