"""Camera sensor noise in linear light (shot + read noise), shared by every renderer user."""

from __future__ import annotations

import numpy as np

from liplab.errors import InputError

_GAUSS_LUT = None


def _gauss_lut() -> np.ndarray:
    """256 equiprobable standard-normal quantiles, rescaled to unit variance."""
    global _GAUSS_LUT
    if _GAUSS_LUT is None:
        from scipy.special import ndtri

        q = ndtri((np.arange(256) + 0.5) / 256)
        _GAUSS_LUT = (q / q.std()).astype(np.float32)
    return _GAUSS_LUT


def sensor_noise(img_float: np.ndarray, rng: np.random.Generator, *, read_sigma: float,
                 shot_scale: float) -> np.ndarray:
    """Add sensor noise to a linear image in [0, 1] (any shape), return float32 clipped to [0, 1].

    Variance per value ``x`` is ``shot_scale · x + read_sigma²`` (Poisson shot noise in the Gaussian
    limit plus read noise); the phone profile in :data:`SENSORS` is ~3× stronger than the studio's.
    The unit normal variates are 256-level quantized (one random byte each, mapped through the normal
    quantiles): indistinguishable after 8-bit quantization and ~8× cheaper than ``standard_normal``.
    """
    if rng is None:
        raise InputError("sensor_noise needs a random generator (np.random.default_rng(seed))")
    if not (np.isfinite(read_sigma) and read_sigma >= 0 and np.isfinite(shot_scale) and shot_scale >= 0):
        raise InputError(f"sensor_noise: read_sigma ({read_sigma}) and shot_scale ({shot_scale}) must be >= 0")
    x = np.asarray(img_float, dtype=np.float32)
    z = np.take(_gauss_lut(), np.frombuffer(rng.bytes(x.size), np.uint8)).reshape(x.shape)
    sd = np.maximum(x, 0)  # in-place float32 passes after this one: every pixel of every frame
    sd *= np.float32(shot_scale)
    sd += np.float32(read_sigma) ** 2
    np.sqrt(sd, out=sd)
    sd *= z
    sd += x
    return np.clip(sd, 0.0, 1.0, out=sd)
