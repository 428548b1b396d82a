"""Lighting presets, spherical harmonics, albedo textures and lip tattoos."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from liplab.errors import InputError
from liplab.render.lighting import PRESETS, Lighting, fibonacci_sphere, lighting_preset, sh_from_radiance, sh_irradiance, sh_irradiance_planar
from liplab.render.texture import lowfreq_noise, sample_texture, uv_grid
from liplab.synth.texture import TATTOO_STYLES, apply_tattoo, skin_lip_albedo, tattoo_pattern


def test_presets_are_valid_and_perturbed_deterministically():
    assert set(PRESETS) >= {"studio", "studio_warm", "outdoor_sun", "outdoor_overcast", "indoor_mixed"}
    n = fibonacci_sphere(500)
    for name in PRESETS:
        L = lighting_preset(name)
        assert isinstance(L, Lighting) and L.name == name
        assert np.isclose(np.linalg.norm(L.key_dir), 1.0)
        E = L.irradiance(n)
        assert np.all(np.isfinite(E))
        # light comes from the front: a face looking at +Z gets more light than its back
        assert L.irradiance(np.array([0, 0, 1.0])).sum() > L.irradiance(np.array([0, 0, -1.0])).sum()
        a = lighting_preset(name, np.random.default_rng(5))
        b = lighting_preset(name, np.random.default_rng(5))
        c = lighting_preset(name, np.random.default_rng(6))
        assert np.array_equal(a.sh, b.sh) and np.array_equal(a.key_dir, b.key_dir)
        assert not np.array_equal(a.key_dir, c.key_dir)
        assert np.degrees(np.arccos(np.clip(a.key_dir @ L.key_dir, -1, 1))) < 8.0  # "slightly" perturbed
    with pytest.raises(InputError, match="studio_warm"):  # the message lists the valid names
        lighting_preset("disco")


def test_sh_projection_of_constant_radiance_is_pi_times_radiance():
    rgb = np.array([0.2, 0.3, 0.5])
    sh = sh_from_radiance(lambda d: np.broadcast_to(rgb, (len(d), 3)))
    n = fibonacci_sphere(200)
    np.testing.assert_allclose(sh_irradiance(sh, n), np.broadcast_to(np.pi * rgb, (200, 3)), rtol=1e-3)


def test_sh_irradiance_of_a_lobe_peaks_toward_it_and_planar_form_agrees():
    d0 = np.array([0.3, 0.5, 0.8]) / np.linalg.norm([0.3, 0.5, 0.8])
    sh = sh_from_radiance(lambda d: np.maximum(d @ d0, 0)[:, None] ** 4 * np.ones(3))
    n = fibonacci_sphere(2000)
    E = sh_irradiance(sh, n)[:, 0]
    assert n[np.argmax(E)] @ d0 > 0.98
    planar = sh_irradiance_planar(sh, np.ascontiguousarray(n.T.astype(np.float32)))
    np.testing.assert_allclose(planar.T, sh_irradiance(sh, n), rtol=1e-4, atol=1e-5)


def test_lighting_validation():
    with pytest.raises(InputError, match="sh"):
        Lighting(sh=np.zeros((4, 3)), key_dir=(0, 0, 1), key_rgb=(1, 1, 1))
    with pytest.raises(InputError, match="no length"):
        Lighting(sh=np.zeros((9, 3)), key_dir=(0, 0, 0), key_rgb=(1, 1, 1))
    with pytest.raises(InputError, match="ambient_occlusion_strength"):
        Lighting(sh=np.zeros((9, 3)), key_dir=(0, 0, 1), key_rgb=(1, 1, 1), ambient_occlusion_strength=2)
    L = Lighting(sh=np.zeros((9, 3)), key_dir=(0, 0, 3), key_rgb=(1, 1, 1))
    assert np.allclose(L.key_dir, [0, 0, 1])


def test_uv_grid_and_bilinear_sampling_convention():
    tex = np.random.default_rng(0).uniform(size=(6, 8, 3)).astype(np.float32)
    g = uv_grid(6, 8)
    assert g.shape == (6, 8, 2) and np.isclose(g[0, 0, 1], 1 - 0.5 / 6)  # row 0 is the top (v up)
    np.testing.assert_allclose(sample_texture(tex, g.reshape(-1, 2)).reshape(6, 8, 3), tex, atol=1e-6)
    mid = sample_texture(tex, np.array([[(g[0, 0, 0] + g[0, 1, 0]) / 2, g[0, 0, 1]]]))
    np.testing.assert_allclose(mid[0], (tex[0, 0] + tex[0, 1]) / 2, atol=1e-6)
    assert sample_texture(tex, np.zeros((0, 2))).shape == (0, 3)
    # many lookups (more than OpenCV's 32767-per-side limit of a remap map)
    uv = np.random.default_rng(1).uniform(size=(70000, 2)).astype(np.float32)
    assert sample_texture(tex, uv).shape == (70000, 3)


def _lip_band(H=256, W=256):
    g = uv_grid(H, W)
    d = np.abs(g[..., 1] - 0.5)
    return np.clip((0.12 - d) / 0.02 + 0.5, 0, 1).astype(np.float32)  # band |v - 0.5| < 0.12


def test_skin_lip_albedo_colours_variation_and_contrast():
    w = _lip_band()
    skin, lip = np.array([0.6, 0.42, 0.33]), np.array([0.55, 0.22, 0.2])
    a = skin_lip_albedo(w, skin, lip, np.random.default_rng(0))
    b = skin_lip_albedo(w, skin, lip, np.random.default_rng(0))
    assert a.dtype == np.float32 and a.shape == (256, 256, 3) and np.array_equal(a, b)
    assert a.min() >= 0.005 and a.max() <= 0.95
    on_lip, on_skin = w > 0.99, w < 0.01
    np.testing.assert_allclose(a[on_lip].mean(0), lip, rtol=0.12)
    np.testing.assert_allclose(a[on_skin].mean(0), skin, rtol=0.08)
    # blood-flow-like variation along the lip: low-frequency, clearly present
    row = a[128, :, 0]
    assert row.std() > 0.01
    # no contrast: lips take the skin colour (only texture noise remains)
    c = skin_lip_albedo(w, skin, lip, np.random.default_rng(0), lip_contrast=0.0, lip_variation=0.0)
    np.testing.assert_allclose(c[on_lip].mean(0), skin, rtol=0.08)
    with pytest.raises(InputError, match="lip_rgb"):
        skin_lip_albedo(w, skin, (2.0, 0, 0), np.random.default_rng(0))
    with pytest.raises(InputError, match="lip weight"):
        skin_lip_albedo(np.zeros(10), skin, lip, np.random.default_rng(0))


@pytest.mark.parametrize("style", TATTOO_STYLES)
def test_tattoo_only_on_the_vermilion(style):
    w = _lip_band()
    alpha = tattoo_pattern(w, np.random.default_rng(2), style=style)
    assert alpha.shape == w.shape and alpha.min() >= 0 and alpha.max() <= 1
    assert alpha[w < 0.6].max() == 0
    cover = alpha[w > 0.99].mean()
    assert 0.05 < cover < 0.7
    same = tattoo_pattern(w, np.random.default_rng(2), style=style)
    assert np.array_equal(alpha, same)


def test_apply_tattoo_and_errors():
    w = _lip_band(64, 64)
    alb = np.full((64, 64, 3), 0.5, np.float32)
    a0 = apply_tattoo(alb, np.zeros((64, 64)))
    assert np.array_equal(a0, alb)
    a1 = apply_tattoo(alb, np.ones((64, 64)), ink_rgb=(0.1, 0.1, 0.1))
    assert np.allclose(a1, 0.1)
    with pytest.raises(InputError, match="style"):
        tattoo_pattern(w, np.random.default_rng(0), style="flowers")
    with pytest.raises(InputError, match="match"):
        apply_tattoo(alb, np.zeros((8, 8)))


@settings(max_examples=25, deadline=None)
@given(h=st.integers(4, 80), w=st.integers(4, 80), scale=st.floats(1.0, 60.0), seed=st.integers(0, 2 ** 31))
def test_lowfreq_noise_shape_and_normalization(h, w, scale, seed):
    n = lowfreq_noise((h, w), np.random.default_rng(seed), scale)
    assert n.shape == (h, w) and n.dtype == np.float32 and np.all(np.isfinite(n))
    assert abs(float(n.mean())) < 1e-4
    assert np.isclose(n.std(), 1.0, atol=1e-3) or n.std() == 0
