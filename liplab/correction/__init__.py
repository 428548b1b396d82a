"""The correction (paper §4–§5): data, model, the correspondence and the train/correct stages.

* :mod:`liplab.correction.data` — per subject and per take: canonical shapes, truth, layers, features;
* :mod:`liplab.correction.correspond` — the §4.1 dense correspondence stage;
* :mod:`liplab.correction.model` — :class:`FeatureExtractor`, :class:`CorrectionModel`, :class:`LayerSearchCV`;
* :mod:`liplab.correction.stage` — `liplab train` and `liplab correct`.
"""

from liplab.correction.correspond import correspond_subject, reference_landmarks  # noqa: F401
from liplab.correction.data import (MONO, SubjectContext, TakeData, canonical_tracker, canonical_truth,  # noqa: F401
                                    collect, face_mask, load_face_model, load_subject_context, neutral_shape,
                                    read_contour_maps, stable_vertices, take_data, tracker_identity, truth_world)
from liplab.correction.model import MODEL_KIND, CorrectionModel, FeatureExtractor, LayerSearchCV  # noqa: F401
from liplab.correction.stage import (correct, correct_take, correct_take_task, corrected_meshes,  # noqa: F401
                                     make_reconstructor, train, write_corrected)
