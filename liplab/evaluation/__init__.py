"""Evaluation (paper §6): metrics, the Contour baseline, protocols, figures, the main job."""
