"""sRGB transfer functions (IEC 61966-2-1): code values and [0, 1] encodings to linear light and back.

Pure functions on arrays of any shape. Arithmetic follows the input's precision: float32 in, float32
arithmetic; anything else is computed in float64. That is deliberate: the renderer decodes its frames in
float32 and the inpainting tables are decoded in float64, and both must keep their exact bits (datasets are
compared bitwise). 8-bit code values go through 256-entry tables built by the same formula, so the table
lookups give exactly the formula's values.

The renderer (:mod:`liplab.render.shading`) encodes its frames with :func:`linear_to_srgb8` here; tests/test_colour.py
keeps a frozen copy of the renderer's former lookup table and checks the bits did not change.
"""

from __future__ import annotations

import functools

import numpy as np

from liplab.errors import InputError

__all__ = ["srgb_to_linear", "linear_to_srgb", "srgb8_table", "srgb8_to_linear", "linear_to_srgb8"]

# IEC 61966-2-1 constants: the linear segment below the knee, the 2.4 power law above it
_DECODE_KNEE = 0.04045
_ENCODE_KNEE = 0.0031308
_ENCODE_LUT_SIZE = 16384  # linear steps of linear_to_srgb8's table (2^14: within one code value)


def _float(x) -> np.ndarray:
    """``x`` as float32 if it already is, else float64 (the precision the arithmetic runs in)."""
    x = np.asarray(x)
    return x if x.dtype == np.float32 else x.astype(np.float64)


def srgb_to_linear(c) -> np.ndarray:
    """Linear values of sRGB-encoded values ``c`` in [0, 1] (any shape; float32 stays float32, else float64)."""
    c = _float(c)
    return np.where(c <= _DECODE_KNEE, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(x) -> np.ndarray:
    """sRGB encoding in [0, 1] of linear values ``x``, clipped to [0, 1] first (float32 stays float32, else float64)."""
    x = np.clip(_float(x), 0.0, 1.0)
    return np.where(x <= _ENCODE_KNEE, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


@functools.cache
def _srgb8_table(dtype: str) -> np.ndarray:
    codes = np.arange(256, dtype=dtype) / np.asarray(255.0, dtype)
    table = srgb_to_linear(codes).astype(np.float32)
    table.flags.writeable = False  # shared by every caller
    return table


def srgb8_table(precision=np.float32) -> np.ndarray:
    """(256,) float32 linear value of every 8-bit sRGB code, decoded in ``precision`` (float32 or float64)
    arithmetic and rounded to float32. Read-only (cached)."""
    dtype = np.dtype(precision)
    if dtype not in (np.float32, np.float64):
        raise InputError(f"srgb8_table: precision must be float32 or float64, got {dtype}")
    return _srgb8_table(dtype.name)


def srgb8_to_linear(img, *, precision=np.float32) -> np.ndarray:
    """uint8 sRGB codes (any shape) -> float32 linear values in [0, 1] by table lookup (exact: the table holds
    the formula's value of each code, decoded in ``precision`` arithmetic)."""
    img = np.asarray(img)
    if img.dtype != np.uint8:
        raise InputError(f"srgb8_to_linear: expected uint8 codes, got {img.dtype}")
    return np.take(srgb8_table(precision), img)


@functools.cache
def _encode8_table() -> np.ndarray:
    x = np.arange(_ENCODE_LUT_SIZE) / (_ENCODE_LUT_SIZE - 1)
    table = np.clip(np.round(linear_to_srgb(x) * 255), 0, 255).astype(np.uint8)
    table.flags.writeable = False
    return table


def linear_to_srgb8(img) -> np.ndarray:
    """Linear [0, 1] values (any shape) -> uint8 sRGB codes, clipped.

    A table of 2^14 linear steps, not the formula per pixel: within one code value of
    ``round(255 * linear_to_srgb(x))`` and ~7x faster (float32 passes in place, a uint16 index). The
    renderer's frames are encoded this way, so the table is part of the dataset's definition.
    """
    tmp = np.multiply(np.asarray(img, np.float32), np.float32(_ENCODE_LUT_SIZE - 1))
    tmp += np.float32(0.5)
    np.clip(tmp, 0, _ENCODE_LUT_SIZE - 1, out=tmp)
    return np.take(_encode8_table(), tmp.astype(np.uint16))
