"""Boosted lip-contour detection (paper §3.2.2): features, detectors, BSDS-style evaluation.

>>> from liplab.contours import ContourDetector, mouth_roi, detect, boundary_prf
>>> roi = mouth_roi(landmarks_68, (W, H))
>>> outer = ContourDetector("outer").fit(images, outer_polylines, rois)
>>> B = outer.predict(image, roi)                      # (H, W) float32 likelihood in [0, 1]
>>> boundary_prf(B, true_outer_polylines, tol_px=2.0, roi=roi)["f"]

Submodules: :mod:`~liplab.contours.features` (per-pixel feature planes),
:mod:`~liplab.contours.forest` (compiled boosted trees), :mod:`~liplab.contours.detector`,
:mod:`~liplab.contours.evaluate` (precision/recall/F, Canny baseline),
:mod:`~liplab.contours.run` (dataset-level train/detect/evaluate behind `liplab contours`),
:mod:`~liplab.contours.synthetic` (small labelled renders for tests and benchmarks).
"""

from liplab.contours.detector import BACKENDS, KINDS, ContourDetector, detect, mouth_roi
from liplab.contours.evaluate import boundary_prf, boundary_prf_dataset, canny_baseline
from liplab.contours.features import DEFAULT_CONFIG, FeatureConfig, feature_names, pixel_features

__all__ = ["BACKENDS", "KINDS", "ContourDetector", "detect", "mouth_roi", "boundary_prf", "boundary_prf_dataset",
           "canny_baseline", "DEFAULT_CONFIG", "FeatureConfig", "feature_names", "pixel_features"]
