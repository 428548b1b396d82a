"""Per-pixel features for supervised lip-boundary learning (in the spirit of Dollár, Tu & Belongie 2006).

Dollár et al. describe each pixel by a large, redundant set of cheap responses computed over the
patch around it (gradients at several scales and orientations, colour, filter banks, Haar-like
box differences, local histograms) and let boosting pick the few that separate boundary pixels
from the rest. :func:`pixel_features` computes such a set for every pixel of a region of interest
(the mouth), fully vectorized: every feature is an OpenCV filter, an integral-image box sum or an
elementwise expression over the whole ROI, never a loop over pixels.

Feature groups (all on the ROI plus a margin, so ROI-border pixels see real image context):

* **colour**: CIE L*, a*, b* (a* is the lip-vs-skin redness axis), HSV saturation, the red
  chromaticity R/(R+G+B), and L*, a* normalized by the ROI's median and robust spread (invariant to
  the exposure and colour cast of an illumination condition);
* **gradients** of normalized L* and a* at σ = 1, 2, 4 px: signed x/y derivatives (the sign says on
  which side the darker/redder region lies, which tells the inner from the outer contour) and the
  magnitude; the orientation of the L* gradient as (cos 2θ, sin 2θ) (continuous, polarity-free);
* **filter bank**: Laplacian of Gaussian of L* and a* at σ = 1, 2, 4, and the Hessian of L*
  (second derivatives xx, yy, xy: oriented ridge/valley detectors, e.g. the dark line where closed
  lips touch) at σ = 1.5, 3;
* **Haar-like box features**: mean above minus mean below and mean left minus mean right of the
  pixel in boxes of half-size 2, 4, 8 px; and the box means above and below at 4, 8, 16 px
  (context: skin above / lip below vs lip above / mouth interior below);
* **local histograms**: χ² distance between the histograms of normalized L* and a* (6 bins) on the
  two sides of the pixel, at 4 orientations (0°, 45°, 90°, 135°) from quadrant box counts of the
  bin-indicator images (the two half-discs of Martin et al.'s Pb gradient, approximated by box
  quadrants so that one box count per bin serves all four orientations).

Box sums are O(1) per pixel: ``cv2.boxFilter`` running sums (what an integral image gives with
four lookups, without materializing the four shifted lookups in numpy: 3× faster here); each box
at an offset is a shifted *view* of one filtered image.

The configuration (:class:`FeatureConfig`) is stored with a trained detector; applying a detector
to features of another configuration is refused.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from functools import lru_cache

import cv2
import numpy as np

from liplab.errors import InputError

__all__ = ["FeatureConfig", "DEFAULT_CONFIG", "pixel_features", "feature_planes", "feature_names", "check_roi"]

FEATURE_VERSION = 1


@dataclass(frozen=True)
class FeatureConfig:
    """Scales of the feature set (pixels). Frozen and hashable; ``key()`` identifies it in model files."""

    grad_sigmas: tuple = (1.0, 2.0, 4.0)
    hessian_sigmas: tuple = (1.5, 3.0)
    haar_sizes: tuple = (2, 4, 8)
    context_sizes: tuple = (4, 8, 16)
    hist_bins: int = 6
    hist_radius: int = 5
    version: int = FEATURE_VERSION

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> "FeatureConfig":
        try:
            return cls(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items()})
        except TypeError as err:
            raise InputError(f"unknown contour feature configuration {d!r} ({err})") from None

    def key(self) -> str:
        """Short stable hash of the configuration (and the feature code version)."""
        text = json.dumps(self.to_dict(), sort_keys=True)
        return hashlib.sha1(text.encode()).hexdigest()[:12]

    @property
    def pad(self) -> int:
        """Margin (px) of image context needed around the ROI."""
        return int(max(np.ceil(3 * max(self.grad_sigmas + self.hessian_sigmas)) + 2,
                       max(self.context_sizes) + 1, max(self.haar_sizes) + 1, self.hist_radius + 1))


DEFAULT_CONFIG = FeatureConfig()


def check_roi(roi, image_size) -> tuple[int, int, int, int]:
    """Validate an ROI (x0, y0, x1, y1) (end exclusive, px) against ``image_size`` (W, H); return ints."""
    W, H = image_size
    if roi is None:
        return 0, 0, int(W), int(H)
    try:
        x0, y0, x1, y1 = (int(round(float(v))) for v in roi)
    except (TypeError, ValueError):
        raise InputError(f"ROI must be (x0, y0, x1, y1) pixels, got {roi!r}") from None
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, int(W)), min(y1, int(H))
    if x1 - x0 < 4 or y1 - y0 < 4:
        raise InputError(f"ROI {tuple(roi)} leaves less than 4x4 pixels inside the {W}x{H} image")
    return x0, y0, x1, y1


def _check_image(image) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise InputError(f"contour features need an (H, W, 3) uint8 RGB image, got {img.dtype} {img.shape}")
    return img


def _robust_norm(ch: np.ndarray, inner: tuple[slice, slice], floor: float) -> np.ndarray:
    """(ch − median) / robust spread, statistics over the ROI part ``inner`` only (illumination invariance)."""
    sample = ch[inner][::2, ::2]
    q25, med, q75 = np.percentile(sample, [25, 50, 75])
    scale = max((q75 - q25) / 1.349, floor)
    return ((ch - np.float32(med)) * np.float32(1.0 / scale)).astype(np.float32)


class _Planes:
    """Collects feature planes (cropped to the ROI) into a preallocated (M, h, w) float32 array."""

    def __init__(self, out: np.ndarray | None, pad_y: int, pad_x: int, h: int, w: int):
        self.out, self.names, self.k = out, [], 0
        self.sl = (slice(pad_y, pad_y + h), slice(pad_x, pad_x + w))

    def add(self, name: str, plane: np.ndarray, cropped: bool = False) -> None:
        if self.out is not None:
            self.out[self.k] = plane if cropped else plane[self.sl]
        self.names.append(name)
        self.k += 1


def _box_view(filtered: np.ndarray, kh: int, kw: int, r0: int, c0: int, p: int, h: int, w: int) -> np.ndarray:
    """View of a box-filtered padded image giving, for ROI pixel (i, j), the box rows [i+r0, i+r0+kh) ×
    cols [j+c0, j+c0+kw) (``filtered`` = cv2.boxFilter with ksize (kw, kh) and the default centred anchor)."""
    y, x = p + r0 + kh // 2, p + c0 + kw // 2
    return filtered[y:y + h, x:x + w]


def _compute(img: np.ndarray, roi, cfg: FeatureConfig, out: np.ndarray | None) -> _Planes:
    H, W = img.shape[:2]
    x0, y0, x1, y1 = roi
    h, w = y1 - y0, x1 - x0
    p = cfg.pad
    # Padded crop: real image where available, mirrored beyond the image border.
    xa, ya, xb, yb = max(x0 - p, 0), max(y0 - p, 0), min(x1 + p, W), min(y1 + p, H)
    crop = img[ya:yb, xa:xb]
    crop = cv2.copyMakeBorder(crop, p - (y0 - ya), p - (yb - y1), p - (x0 - xa), p - (xb - x1),
                              cv2.BORDER_REFLECT_101)
    planes = _Planes(out, p, p, h, w)
    inner = planes.sl

    rgb = crop.astype(np.float32) * np.float32(1.0 / 255.0)
    rgb = cv2.GaussianBlur(rgb, (0, 0), 0.7)  # sensor noise: every feature below sees a lightly denoised image
    lab = cv2.cvtColor(rgb, cv2.COLOR_RGB2Lab)
    L, A, B = lab[..., 0], lab[..., 1], lab[..., 2]
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
    rchrom = rgb[..., 0] / (rgb.sum(axis=2) + np.float32(1e-3))
    Ln = _robust_norm(L, inner, 1.0)
    An = _robust_norm(A, inner, 0.5)

    # ---- colour
    planes.add("L", L)
    planes.add("a", A)
    planes.add("b", B)
    planes.add("sat", hsv[..., 1])
    planes.add("rchrom", rchrom)
    planes.add("Ln", Ln)
    planes.add("an", An)

    # ---- gradients and LoG at several scales
    smoothed = {}
    for cname, ch in (("L", Ln), ("a", An)):
        for s in cfg.grad_sigmas:
            g = cv2.GaussianBlur(ch, (0, 0), s, borderType=cv2.BORDER_REFLECT_101)
            smoothed[cname, s] = g
            gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3, scale=0.125)
            gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)
            gx, gy = gx[inner], gy[inner]
            mag2 = gx * gx + gy * gy
            planes.add(f"{cname}_dx_s{s:g}", gx, True)
            planes.add(f"{cname}_dy_s{s:g}", gy, True)
            planes.add(f"{cname}_gmag_s{s:g}", np.sqrt(mag2), True)
            if cname == "L":
                inv = 1.0 / (mag2 + np.float32(1e-4))
                planes.add(f"L_cos2t_s{s:g}", (gx * gx - gy * gy) * inv, True)
                planes.add(f"L_sin2t_s{s:g}", 2 * gx * gy * inv, True)
            lap = cv2.Laplacian(g, cv2.CV_32F, ksize=1)
            planes.add(f"{cname}_log_s{s:g}", lap[inner] * np.float32(s * s), True)

    # ---- Hessian of L (oriented second derivatives)
    for s in cfg.hessian_sigmas:
        g = cv2.GaussianBlur(Ln, (0, 0), s, borderType=cv2.BORDER_REFLECT_101)
        s2 = np.float32(s * s)
        planes.add(f"L_dxx_s{s:g}", cv2.Sobel(g, cv2.CV_32F, 2, 0, ksize=3, scale=0.25)[inner] * s2, True)
        planes.add(f"L_dyy_s{s:g}", cv2.Sobel(g, cv2.CV_32F, 0, 2, ksize=3, scale=0.25)[inner] * s2, True)
        planes.add(f"L_dxy_s{s:g}", cv2.Sobel(g, cv2.CV_32F, 1, 1, ksize=3, scale=0.25)[inner] * s2, True)

    # ---- Haar-like box features and box context. Box sums are running sums (cv2.boxFilter, the
    # O(1)-per-pixel equivalent of integral-image lookups); each box is a shifted view of one filtered image.
    def box(ch, kh, kw):
        return cv2.boxFilter(ch, cv2.CV_32F, (kw, kh), normalize=True, borderType=cv2.BORDER_REFLECT_101)

    for cname, ch in (("L", Ln), ("a", An)):
        for r in cfg.haar_sizes:
            hbox = box(ch, r, 2 * r + 1)     # r tall, 2r+1 wide
            vbox = box(ch, 2 * r + 1, r)
            up = _box_view(hbox, r, 2 * r + 1, -r, -r, p, h, w)
            dn = _box_view(hbox, r, 2 * r + 1, 1, -r, p, h, w)
            lt = _box_view(vbox, 2 * r + 1, r, -r, -r, p, h, w)
            rt = _box_view(vbox, 2 * r + 1, r, -r, 1, p, h, w)
            planes.add(f"{cname}_haar_ud_{r}", up - dn, True)
            planes.add(f"{cname}_haar_lr_{r}", lt - rt, True)
        for r in cfg.context_sizes:
            kw = 2 * (r // 2) + 1
            cbox = box(ch, r, kw)
            planes.add(f"{cname}_above_{r}", _box_view(cbox, r, kw, -r, -(r // 2), p, h, w), True)
            planes.add(f"{cname}_below_{r}", _box_view(cbox, r, kw, 1, -(r // 2), p, h, w), True)

    # ---- local histogram differences (χ² between the two sides of the pixel, 4 orientations).
    # One r×r box count per bin gives the four quadrants around the pixel as shifted views.
    r = cfg.hist_radius
    nb = cfg.hist_bins
    edges = np.linspace(-1.5, 1.5, nb - 1).astype(np.float32)
    for cname, ch in (("L", smoothed["L", cfg.grad_sigmas[0]]), ("a", smoothed["a", cfg.grad_sigmas[0]])):
        idx = np.searchsorted(edges, ch).astype(np.uint8)  # bin index per padded pixel
        quads = np.empty((4, nb, h, w), np.float32)
        for b in range(nb):
            cnt = cv2.boxFilter((idx == b).view(np.uint8), cv2.CV_32F, (r, r), normalize=False,
                                borderType=cv2.BORDER_REFLECT_101)
            quads[0, b] = _box_view(cnt, r, r, -r, -r, p, h, w)   # upper left
            quads[1, b] = _box_view(cnt, r, r, -r, 1, p, h, w)    # upper right
            quads[2, b] = _box_view(cnt, r, r, 1, -r, p, h, w)    # lower left
            quads[3, b] = _box_view(cnt, r, r, 1, 1, p, h, w)     # lower right
        ul, ur, ll, lr = quads
        # (the diagonal pairs are views into quads and are overwritten in place: they come last)
        for oname, g, hh, n in (("0", ul + ur, ll + lr, 2 * r * r), ("90", ul + ll, ur + lr, 2 * r * r),
                                ("45", ul, lr, r * r), ("135", ur, ll, r * r)):
            tot = g + hh
            np.subtract(g, hh, out=g)
            np.multiply(g, g, out=g)
            np.maximum(tot, 1.0, out=tot)
            np.divide(g, tot, out=g)
            planes.add(f"{cname}_hist_chi2_{oname}", g.sum(axis=0) * np.float32(0.5 / n), True)
    return planes


@lru_cache(maxsize=16)
def _names(cfg: FeatureConfig) -> tuple[str, ...]:
    dummy = np.zeros((4 * cfg.pad, 4 * cfg.pad, 3), np.uint8)
    return tuple(_compute(dummy, (0, 0, 8, 8), cfg, None).names)


def feature_names(config: FeatureConfig = DEFAULT_CONFIG) -> list[str]:
    """Names of the M features, in the order of the last axis of :func:`pixel_features`."""
    return list(_names(config))


def feature_planes(image: np.ndarray, roi=None, config: FeatureConfig = DEFAULT_CONFIG) -> np.ndarray:
    """Feature-major (M, h, w) float32 C-contiguous planes for the ROI (see :func:`pixel_features`)."""
    img = _check_image(image)
    H, W = img.shape[:2]
    x0, y0, x1, y1 = check_roi(roi, (W, H))
    out = np.empty((len(_names(config)), y1 - y0, x1 - x0), np.float32)
    planes = _compute(img, (x0, y0, x1, y1), config, out)
    assert planes.k == out.shape[0]
    return out


def pixel_features(image: np.ndarray, roi=None, config: FeatureConfig = DEFAULT_CONFIG) -> np.ndarray:
    """Rich per-pixel features of the region of interest.

    Args:
        image: (H, W, 3) uint8 RGB.
        roi: (x0, y0, x1, y1) pixel box (end exclusive; clipped to the image) or None (whole image).
        config: feature scales (:class:`FeatureConfig`).
    Returns:
        (h, w, M) float32, h = y1 − y0, w = x1 − x0; feature k is named ``feature_names(config)[k]``.
        A view of feature-major storage (:func:`feature_planes`), so ``features[..., k]`` is strided.
    """
    return np.moveaxis(feature_planes(image, roi, config), 0, -1)
