"""Former home of the tracker's face model, now :mod:`liplab.face_model` (the dataset layer reads model files
too, and must not import the tracker). Kept only until liplab.correction imports it from there; do not use
it in new code.
"""

from liplab.face_model import N_LANDMARKS, UNIT_TO_CM, FaceModel, topology_hash  # noqa: F401
