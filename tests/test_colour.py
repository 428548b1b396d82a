"""liplab.colour: the sRGB transfer functions, bit for bit what their former copies computed."""

import numpy as np
import pytest

from liplab.colour import linear_to_srgb, linear_to_srgb8, srgb8_table, srgb8_to_linear, srgb_to_linear
from liplab.errors import InputError

CODES = np.arange(256, dtype=np.uint8)


def _old_decode(c):  # the IEC 61966-2-1 decode as every former copy wrote it
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def test_decode_keeps_the_precision_of_its_input():
    c64 = np.linspace(0.0, 1.1, 4001)
    assert srgb_to_linear(c64).dtype == np.float64 and np.array_equal(srgb_to_linear(c64), _old_decode(c64))
    c32 = c64.astype(np.float32)
    assert srgb_to_linear(c32).dtype == np.float32 and np.array_equal(srgb_to_linear(c32), _old_decode(c32))
    assert srgb_to_linear([0, 1]).dtype == np.float64  # ints and lists: float64


def test_tables_equal_the_formula_per_code():
    # float64 arithmetic rounded to float32 (the inpainting table) and float32 arithmetic (the renderer)
    assert np.array_equal(srgb8_table(np.float64), _old_decode(CODES / 255.0).astype(np.float32))
    assert np.array_equal(srgb8_table(np.float32), _old_decode(CODES.astype(np.float32) / 255.0))
    assert not np.array_equal(srgb8_table(np.float32), srgb8_table(np.float64))  # they do differ (last bits)
    assert srgb8_table().dtype == np.float32 and not srgb8_table().flags.writeable
    img = np.random.default_rng(0).integers(0, 256, (7, 5, 3)).astype(np.uint8)
    assert np.array_equal(srgb8_to_linear(img, precision=np.float64), srgb8_table(np.float64)[img])


def _renderers_former_encode(img):
    """The renderer's own sRGB encoder before it moved to liplab.colour (frozen here: datasets keep their bits)."""
    size = 16384
    x = np.arange(size) / (size - 1)
    s = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    lut = np.clip(np.round(s * 255), 0, 255).astype(np.uint8)
    tmp = np.multiply(np.asarray(img, np.float32), np.float32(size - 1))
    tmp += np.float32(0.5)
    np.clip(tmp, 0, size - 1, out=tmp)
    return np.take(lut, tmp.astype(np.uint16))


def _renderers_former_decode(img):
    s = np.asarray(img, np.float32) / 255.0
    return np.where(s <= 0.04045, s / 12.92, ((s + 0.055) / 1.055) ** 2.4).astype(np.float32)


def test_same_outputs_as_the_renderers_former_copies():
    """The renderer switched to this module without changing a pixel of a dataset."""
    from liplab.render import shading

    assert shading.linear_to_srgb8 is linear_to_srgb8
    rng = np.random.default_rng(1)
    img = rng.integers(0, 256, (32, 48, 3)).astype(np.uint8)
    assert np.array_equal(srgb8_to_linear(img), _renderers_former_decode(img))
    assert np.array_equal(srgb8_to_linear(CODES), _renderers_former_decode(CODES))
    lin = np.concatenate([rng.uniform(-0.2, 1.2, 20000), np.linspace(0, 1, 5001)]).astype(np.float32)
    assert np.array_equal(linear_to_srgb8(lin), _renderers_former_encode(lin))
    assert np.array_equal(linear_to_srgb8(lin.astype(np.float64)), _renderers_former_encode(lin.astype(np.float64)))


def test_encode_matches_the_former_float32_copy_and_inverts_the_decode():
    x = np.random.default_rng(2).uniform(-0.5, 1.5, 10000).astype(np.float32)
    xc = np.clip(x, 0.0, 1.0)
    old = np.where(xc <= 0.0031308, 12.92 * xc, 1.055 * np.power(xc, 1 / 2.4) - 0.055).astype(np.float32)
    got = linear_to_srgb(x)
    assert got.dtype == np.float32 and np.array_equal(got, old)
    c = np.linspace(0, 1, 1001)
    np.testing.assert_allclose(linear_to_srgb(srgb_to_linear(c)), c, atol=1e-12)
    # every 8-bit code survives decode and the 8-bit encode table
    assert np.array_equal(linear_to_srgb8(srgb8_to_linear(CODES)), CODES)
    assert np.array_equal(linear_to_srgb8(srgb8_to_linear(CODES, precision=np.float64)), CODES)
    # the table is within one code value of the formula, and clips
    ref = np.round(255 * linear_to_srgb(c))
    assert np.abs(linear_to_srgb8(c).astype(float) - ref).max() <= 1
    assert linear_to_srgb8(np.array([-1.0, 2.0])).tolist() == [0, 255]


def test_transfer_curve_is_continuous_and_monotonic():
    c = np.linspace(0, 1, 100001)
    lin = srgb_to_linear(c)
    assert lin[0] == 0 and lin[-1] == pytest.approx(1.0, abs=1e-15)
    assert np.all(np.diff(lin) > 0)
    knee = 0.04045
    assert srgb_to_linear(knee) == pytest.approx(srgb_to_linear(np.nextafter(knee, 1)), abs=1e-7)


def test_bad_input():
    with pytest.raises(InputError, match="uint8"):
        srgb8_to_linear(np.zeros(3, np.float32))
    with pytest.raises(InputError, match="float32 or float64"):
        srgb8_table(np.int32)
