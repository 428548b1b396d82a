"""Emulation of a 68-point facial landmark detector on the monocular camera.

Real detectors (iBUG 300-W convention) place most landmarks on fixed semantic points, with
noise, a slowly drifting per-landmark bias and frame-to-frame jitter. The inner-lip landmarks
(60-67) are different: a detector puts them on the *visible* inner lip contour, the occlusion
boundary between the lips and the mouth interior (or the line where the lips touch), not on fixed
surface points. When a lip rolls in, that contour moves toward the vermilion border and a
tracker that treats landmarks 60-67 as fixed surface points is misled: this is one of the
paper's reasons for the coarse tracker's lip errors.
"""

from __future__ import annotations

import numpy as np

from liplab.render.labels import INTERIOR_LABELS, LABELS

_UP, _LO, _SKIN = LABELS["upper_lip"], LABELS["lower_lip"], LABELS["skin"]


def _inner_point(labels: np.ndarray, x: float, y_start: float, direction: int, own: int) -> float | None:
    """Walk a pixel column from ``y_start`` (outer contour) toward the mouth until leaving lip/skin.

    Returns the y of the first pixel that is neither skin nor the walking lip (the visible inner
    contour), or None when the column leaves the image.
    """
    H, W = labels.shape
    col = int(np.clip(round(x), 0, W - 1))
    y = int(np.clip(round(y_start), 0, H - 1))
    seen_own = False
    while 0 <= y < H:
        lab = labels[y, col]
        if lab == own:
            seen_own = True
        elif lab != _SKIN or seen_own:
            if lab != _SKIN:
                return y - 0.5 * direction + 0.5
        y += direction
    return None


def inner_lip_landmarks(labels: np.ndarray, outer: np.ndarray) -> np.ndarray:
    """Visible inner-contour landmarks 60-67 (8, 2) from a label map and outer-lip landmarks 48-59.

    Args:
        labels: (H, W) uint8 label map of the frame (see :data:`LABELS`).
        outer: (12, 2) pixel positions of landmarks 48-59 (48 right corner ... 54 left corner).
    """
    c_r, c_l = outer[0], outer[6]          # 48, 54: mouth corners (image left / right)
    out = np.empty((8, 2))
    # the visible inner contour: upper-lip pixels with something other than upper lip or skin below
    # them, and lower-lip pixels with something other than lower lip or skin above them (the mouth
    # interior when open, the other lip where the lips touch)
    H, W = labels.shape
    x0 = int(max(0, np.floor(min(c_r[0], c_l[0]) - 4)))
    x1 = int(min(W, np.ceil(max(c_r[0], c_l[0]) + 5)))
    y0 = int(max(0, np.floor(outer[:, 1].min() - 4)))
    y1 = int(min(H, np.ceil(outer[:, 1].max() + 5)))
    box = labels[y0:y1, x0:x1]
    below = np.vstack([box[1:], np.full((1, box.shape[1]), _SKIN, box.dtype)])
    above = np.vstack([np.full((1, box.shape[1]), _SKIN, box.dtype), box[:-1]])
    up_edge = (box == _UP) & (below != _UP) & (below != _SKIN)
    lo_edge = (box == _LO) & (above != _LO) & (above != _SKIN)
    ys, xs = np.nonzero(up_edge | lo_edge)
    if xs.size >= 2 and xs.max() - xs.min() >= 0.25 * abs(c_l[0] - c_r[0]):
        for k, pick in ((0, xs.min()), (4, xs.max())):       # 60 inner right, 64 inner left corner
            sel = xs == pick
            out[k] = [x0 + pick + (0.0 if k == 0 else 1.0), y0 + ys[sel].mean() + 1.0]
    else:                                   # no visible inner contour (e.g. fully rolled-in lips)
        out[0] = c_r + 0.12 * (c_l - c_r)
        out[4] = c_l + 0.12 * (c_r - c_l)
    # 61, 62, 63 on the upper lip in the columns at 1/4, 1/2, 3/4 between the inner corners;
    # 67, 66, 65 on the lower lip in the same columns
    mid_upper = outer[3]        # 51: top centre
    mid_lower = outer[9]        # 57: bottom centre
    for k, frac in zip((1, 2, 3), (0.25, 0.5, 0.75)):
        x = out[0, 0] + frac * (out[4, 0] - out[0, 0])
        y_top = mid_upper[1] - 2
        y_bot = mid_lower[1] + 2
        yu = _inner_point(labels, x, y_top, +1, _UP)
        yl = _inner_point(labels, x, y_bot, -1, _LO)
        if yu is None:
            yu = 0.5 * (y_top + y_bot)
        if yl is None:
            yl = yu
        out[k] = [x, yu]
        out[8 - k] = [x, max(yl, yu)]
    return out


class LandmarkDetector:
    """Noisy 68-point detector emulation with per-landmark drift and jitter (deterministic by rng).

    Args:
        rng: seeded generator.
        n_frames: frames of the take (the drift is a smooth random curve over the take).
        sigma_px: i.i.d. per-frame jitter (pixels); the jaw line gets twice as much.
        drift_px: amplitude of the slow per-landmark bias.
        dropout: probability that the detector fails on a frame (all 68 landmarks NaN).
    """

    def __init__(self, rng: np.random.Generator, n_frames: int, *, sigma_px: float = 0.8, drift_px: float = 1.2,
                 dropout: float = 0.0, mean_bias: float = 0.0):
        from scipy.ndimage import gaussian_filter1d

        self.rng = rng
        self.sigma = np.full(68, sigma_px)
        self.sigma[:17] *= 2.0
        drift = gaussian_filter1d(rng.normal(0, 1, (n_frames + 40, 68, 2)), sigma=8.0, axis=0)[20:20 + n_frames]
        drift /= max(np.abs(drift).max(), 1e-9)
        self.drift = drift * drift_px
        self.dropout = dropout
        # Regression-based detectors are biased toward their mean shape on expressive faces: the
        # detected mouth (48-67) and jaw (0-16) landmarks sit a fraction of the way back toward where
        # they would be on the neutral face (a documented failure of cascaded-regression detectors).
        self.bias = np.zeros(68)
        self.bias[48:68] = mean_bias
        self.bias[0:17] = 0.5 * mean_bias

    def detect(self, frame: int, fixed_px: np.ndarray, labels: np.ndarray,
               neutral_px: np.ndarray | None = None) -> np.ndarray:
        """(68, 2) detected landmarks for one frame.

        Args:
            fixed_px: (68, 2) projections of the fixed semantic surface points (only 0-59 are used).
            labels: (H, W) label map of the frame (for the visible inner lip contour).
            neutral_px: (68, 2) the same landmarks on the subject's neutral face under the frame's head
                pose (for the mean-shape bias; the inner lip of the neutral is its closed contact line).
        """
        lm = np.array(fixed_px, dtype=np.float64)
        lm[60:68] = inner_lip_landmarks(labels, lm[48:60])
        if neutral_px is not None and self.bias.any():
            lm += self.bias[:, None] * (np.asarray(neutral_px, np.float64) - lm)
        lm = lm + self.drift[frame] + self.rng.normal(0, 1, (68, 2)) * self.sigma[:, None]
        if self.dropout > 0 and self.rng.random() < self.dropout:
            lm[:] = np.nan
        return lm
