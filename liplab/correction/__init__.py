"""The correction (paper §4–§5): data, model, the correspondence and the train/correct stages.

* :mod:`liplab.correction.data` — per subject and per take: canonical shapes, truth, layers, features;
* :mod:`liplab.correction.correspond` — the §4.1 dense correspondence stage;
* :mod:`liplab.correction.model` — :class:`FeatureExtractor`, :class:`CorrectionModel`, :class:`LayerSearchCV`;
* :mod:`liplab.correction.stage` — `liplab train` and `liplab correct`.
"""

from typing import TYPE_CHECKING

from liplab._lazy import lazy_exports

if TYPE_CHECKING:  # what the lazy names below resolve to, for type checkers and the code keys' import closure
    from liplab.correction.correspond import correspond_subject, reference_landmarks  # noqa: F401
    from liplab.correction.data import (MONO, SubjectContext, TakeData, canonical_tracker,  # noqa: F401
                                        canonical_truth, centre_takes, collect, correction_targets, face_mask,
                                        feature_centre,
                                        load_face_model, raw_features,
                                        load_subject_context, neutral_shape, read_contour_maps, stable_vertices,
                                        take_data, tracker_identity, truth_world)
    from liplab.correction.model import MODEL_KIND, CorrectionModel, FeatureExtractor, LayerSearchCV  # noqa: F401
    from liplab.correction.stage import (correct, correct_take, correct_take_task, corrected_meshes,  # noqa: F401
                                         make_reconstructor, train, write_corrected)

# Lazy (PEP 562): `liplab --help` and the light commands read help texts from submodules
# (e.g. ``liplab.correction.temporal``) without paying for scikit-learn and the solvers.
_EXPORTS = {
    "correspond": ("correspond_subject", "reference_landmarks"),
    "data": ("MONO", "SubjectContext", "TakeData", "canonical_tracker", "canonical_truth", "centre_takes", "collect",
             "correction_targets", "face_mask", "feature_centre", "load_face_model", "load_subject_context", "neutral_shape",
             "raw_features", "read_contour_maps", "stable_vertices", "take_data", "tracker_identity", "truth_world"),
    "model": ("MODEL_KIND", "CorrectionModel", "FeatureExtractor", "LayerSearchCV"),
    "stage": ("correct", "correct_take", "correct_take_task", "corrected_meshes", "make_reconstructor", "train",
              "write_corrected"),
}
_HOME = {name: mod for mod, names in _EXPORTS.items() for name in names}
__all__ = sorted(_HOME)

__getattr__, __dir__ = lazy_exports(__name__, globals(), _HOME)
