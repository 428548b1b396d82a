"""Semantic labels of the synthetic world's surfaces (render label maps, contour truth)."""

LABELS = {"background": 0, "skin": 1, "upper_lip": 2, "lower_lip": 3, "mouth_interior": 4, "teeth": 5,
          "tongue": 6, "eye": 7}
LIP_LABELS = (LABELS["upper_lip"], LABELS["lower_lip"])
INTERIOR_LABELS = (LABELS["mouth_interior"], LABELS["teeth"], LABELS["tongue"])
LABEL_NAMES: dict[int, str] = {v: k for k, v in LABELS.items()}
