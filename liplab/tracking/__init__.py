"""Coarse monocular tracker (paper §3.2): a linear face model fitted to 68 landmarks per frame.

* :class:`FaceModel` (:mod:`liplab.face_model`) -- the tracker's linear model (identity basis + 75 blendshapes), from a
  model file (``<dataset>/tracker/model.npz`` or your own in the same format)
* :func:`fit_identity` -- identity coefficients and model→world scale of a subject
* :func:`track` -- per-frame rigid pose + expression weights in [0, 1] (Gauss-Newton, warm start)
* :mod:`.landmarks` -- pluggable landmark sources (stored/synthetic, dlib)
* :func:`track_dataset` -- identity per subject, every take tracked and written (``liplab track``)
* :func:`report` -- error against the synthetic truth (evaluation only;
  :func:`liplab.evaluation.metrics.lip_error`)
"""

from liplab.face_model import FaceModel
from liplab.tracking.fit import Identity, Track, TrackerSettings, fit_identity, track
from liplab.tracking.landmarks import DlibLandmarks, StoredLandmarks, get_source, register_source
from liplab.tracking.report import evaluate_dataset, report
from liplab.tracking.run import subject_identity, track_dataset, track_take, write_track

__all__ = ["FaceModel", "Identity", "Track", "TrackerSettings", "fit_identity", "track", "report",
           "evaluate_dataset", "DlibLandmarks", "StoredLandmarks", "get_source", "register_source",
           "subject_identity", "track_dataset", "track_take", "write_track"]
