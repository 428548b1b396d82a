"""Lighting environments for the synthetic renderer.

A :class:`Lighting` is a distant environment in two parts:

* an **order-2 spherical-harmonics irradiance** ``sh`` (9 × RGB, linear) for
  everything soft (sky, softboxes, fill, bounce); the diffuse radiance of a
  surface with albedo ``a`` and normal ``n`` is ``a / π · E(n)``,
  ``E(n) = Σ_i sh[i] · Y_i(n)`` (real SH basis of :func:`sh_basis`); it is
  attenuated by ambient occlusion;
* one directional **key light** (``key_dir`` points *toward* the light, world
  coordinates) adding ``a · key_rgb · max(0, n·l) · visibility`` (so ``key_rgb``
  is the radiance of a white surface facing the light, i.e. its irradiance / π);
  it casts a soft shadow of angular radius ``shadow_softness`` and makes the
  Blinn–Phong highlights on the lips.

Presets (:data:`PRESETS`) are defined as a handful of environment components
(sky dome, ground bounce, softbox lobes) projected onto SH numerically, so a
random perturbation can move lights before projection (no SH rotation needed).
World: cm, +Y up, the subject faces +Z (the subject's left is +X).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from liplab.errors import InputError

# Cosine-lobe convolution factors (Ramamoorthi & Hanrahan 2001): irradiance = A_l · radiance coefficients.
_A = np.array([np.pi] + [2 * np.pi / 3] * 3 + [np.pi / 4] * 5)


def sh_basis(n: np.ndarray) -> np.ndarray:
    """Real SH basis up to order 2 at unit directions ``n`` (..., 3) → (..., 9).

    Order: Y00, Y1-1 (y), Y10 (z), Y11 (x), Y2-2 (xy), Y2-1 (yz), Y20 (3z²-1), Y21 (xz), Y22 (x²-y²).
    """
    n = np.asarray(n)
    x, y, z = n[..., 0], n[..., 1], n[..., 2]
    dt = n.dtype if n.dtype in (np.float32, np.float64) else np.float64
    out = np.empty(n.shape[:-1] + (9,), dtype=dt)
    out[..., 0] = 0.282095
    out[..., 1] = 0.488603 * y
    out[..., 2] = 0.488603 * z
    out[..., 3] = 0.488603 * x
    out[..., 4] = 1.092548 * x * y
    out[..., 5] = 1.092548 * y * z
    out[..., 6] = 0.315392 * (3 * z * z - 1)
    out[..., 7] = 1.092548 * x * z
    out[..., 8] = 0.546274 * (x * x - y * y)
    return out


def sh_irradiance(sh: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Irradiance E(n) (..., 3) of SH irradiance coefficients ``sh`` (9, 3) at unit normals ``n`` (..., 3)."""
    B = sh_basis(n)
    return B @ np.asarray(sh, dtype=B.dtype)


def sh_irradiance_planar(sh: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Like :func:`sh_irradiance` for channel-first normals ``n`` (3, M) → (3, M) float32.

    Written as 1-D array arithmetic: numpy's matmul of a tall (M, 9) by (9, 3) matrix is an order of
    magnitude slower than these few contiguous passes.
    """
    sh = np.asarray(sh, dtype=np.float32)
    x, y, z = n[0], n[1], n[2]
    mono = (None, 0.488603 * y, 0.488603 * z, 0.488603 * x, 1.092548 * (x * y), 1.092548 * (y * z),
            0.315392 * (3 * (z * z) - 1), 1.092548 * (x * z), 0.546274 * (x * x - y * y))
    out = np.empty((3,) + x.shape, np.float32)
    for c in range(3):
        acc = np.full(x.shape, np.float32(0.282095 * sh[0, c]), np.float32)
        for i in range(1, 9):
            acc += np.float32(sh[i, c]) * mono[i]
        out[c] = acc
    return out


def fibonacci_sphere(n: int) -> np.ndarray:
    """(n, 3) nearly uniform unit directions (deterministic Fibonacci lattice)."""
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    r = np.sqrt(np.maximum(0.0, 1 - z * z))
    phi = np.pi * (3 - np.sqrt(5)) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)


_DIRS = fibonacci_sphere(4096)
_BASIS = sh_basis(_DIRS)


def sh_from_radiance(radiance_fn) -> np.ndarray:
    """Project a distant radiance function ``L(dirs (N,3)) -> (N,3)`` to SH *irradiance* coefficients (9, 3)."""
    L = np.asarray(radiance_fn(_DIRS), dtype=np.float64)
    coeffs = (4 * np.pi / len(_DIRS)) * (_BASIS.T @ L)  # radiance coefficients
    return coeffs * _A[:, None]


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64).reshape(3)
    nv = np.linalg.norm(v)
    if not np.isfinite(nv) or nv < 1e-12:
        raise InputError(f"lighting: direction {v.tolist()} has no length")
    return v / nv


@dataclass
class Lighting:
    """A lighting environment (see the module docstring for the shading model).

    Attributes:
        sh: (9, 3) SH irradiance coefficients, linear RGB (ambient/fill, excluding the key light).
        key_dir: (3,) unit vector toward the key light (world).
        key_rgb: (3,) key-light radiance of a white surface facing it (irradiance / π, linear RGB).
        shadow_softness: angular radius of the key light in radians (0 = hard shadow).
        spec_strength: peak Blinn–Phong highlight of the key, relative to ``key_rgb``, for specular weight 1.
        spec_power: Blinn–Phong exponent.
        env_spec_strength: weight of a broad environment reflection (SH irradiance sampled in the
            mirror direction) on specular surfaces — the sheen of wet lips under soft light.
        ambient_occlusion_strength: in [0, 1], how much occlusion darkens the SH term.
        ao_radius: cm, distance within which geometry occludes (ambient-occlusion rays' length).
        exposure: linear multiplier applied before the sensor.
        background_rgb: (3,) linear background colour.
        background_variation: relative amplitude of low-frequency background clutter (0 = flat).
        name: preset name.
    """

    sh: np.ndarray
    key_dir: np.ndarray
    key_rgb: np.ndarray
    shadow_softness: float = 0.1
    spec_strength: float = 0.4
    spec_power: float = 40.0
    env_spec_strength: float = 0.1
    ambient_occlusion_strength: float = 0.8
    ao_radius: float = 1.5
    exposure: float = 1.0
    background_rgb: np.ndarray = field(default_factory=lambda: np.array([0.05, 0.05, 0.05]))
    background_variation: float = 0.0
    name: str = "custom"

    def __post_init__(self):
        self.sh = np.asarray(self.sh, dtype=np.float64)
        if self.sh.shape != (9, 3):
            raise InputError(f"lighting {self.name}: sh must have shape (9, 3), got {self.sh.shape}")
        self.key_dir = _unit(self.key_dir)
        self.key_rgb = np.asarray(self.key_rgb, dtype=np.float64).reshape(3)
        self.background_rgb = np.asarray(self.background_rgb, dtype=np.float64).reshape(3)
        for nm in ("sh", "key_rgb", "background_rgb"):
            if not np.all(np.isfinite(getattr(self, nm))):
                raise InputError(f"lighting {self.name}: {nm} has NaN or Inf entries")
        if np.any(self.key_rgb < 0) or np.any(self.background_rgb < 0):
            raise InputError(f"lighting {self.name}: key_rgb and background_rgb must be non-negative")
        scalars = dict(shadow_softness=(0, 1.0), spec_strength=(0, 100), spec_power=(1, 1e4),
                       env_spec_strength=(0, 100), ambient_occlusion_strength=(0, 1), ao_radius=(1e-3, 100),
                       exposure=(1e-6, 1e6), background_variation=(0, 1))
        for nm, (lo, hi) in scalars.items():
            val = float(getattr(self, nm))
            if not (np.isfinite(val) and lo <= val <= hi):
                raise InputError(f"lighting {self.name}: {nm} = {val} is outside [{lo}, {hi}]")
            setattr(self, nm, val)

    def irradiance(self, n: np.ndarray) -> np.ndarray:
        """SH (ambient) irradiance at unit normals ``n`` (..., 3) → (..., 3)."""
        return sh_irradiance(self.sh, n)


# ---------------------------------------------------------------------------------------------- presets
# Each preset: key light + environment components. Components:
#   ("uniform", rgb)                       constant radiance
#   ("sky", rgb, up_exponent)              rgb · max(0, ω·up)^k
#   ("ground", rgb)                        rgb · max(0, -ω·up)
#   ("lobe", rgb, dir, exponent)           rgb · max(0, ω·d)^k  (softbox, window)
_PRESET_SPECS: dict[str, dict] = {
    "studio": dict(
        key_dir=(-0.35, 0.45, 1.0), key_rgb=(0.75, 0.75, 0.75), shadow_softness=0.15,
        env=[("uniform", (0.06, 0.06, 0.06)), ("lobe", (0.30, 0.30, 0.30), (0.6, 0.25, 1.0), 3.0),
             ("lobe", (0.12, 0.12, 0.12), (0.0, 1.0, 0.3), 2.0), ("ground", (0.03, 0.03, 0.03))],
        spec_strength=0.45, spec_power=40.0, env_spec_strength=0.12, ao=0.8, ao_radius=1.5,
        exposure=1.0, background=(0.045, 0.045, 0.05), background_variation=0.02),
    "studio_warm": dict(
        key_dir=(0.3, 0.5, 1.0), key_rgb=(0.80, 0.68, 0.54), shadow_softness=0.12,
        env=[("uniform", (0.06, 0.05, 0.04)), ("lobe", (0.28, 0.24, 0.19), (-0.6, 0.2, 1.0), 3.0),
             ("lobe", (0.10, 0.09, 0.08), (0.0, 1.0, 0.3), 2.0), ("ground", (0.03, 0.025, 0.02))],
        spec_strength=0.45, spec_power=35.0, env_spec_strength=0.12, ao=0.8, ao_radius=1.5,
        exposure=1.05, background=(0.07, 0.055, 0.045), background_variation=0.03),
    "outdoor_sun": dict(
        key_dir=(0.55, 0.75, 0.6), key_rgb=(1.35, 1.25, 1.10), shadow_softness=0.02,
        env=[("sky", (0.30, 0.38, 0.55), 0.6), ("ground", (0.14, 0.13, 0.10)),
             ("uniform", (0.03, 0.03, 0.035))],
        spec_strength=0.7, spec_power=60.0, env_spec_strength=0.15, ao=0.7, ao_radius=2.0,
        exposure=0.75, background=(0.30, 0.36, 0.32), background_variation=0.35),
    "outdoor_overcast": dict(
        key_dir=(0.1, 1.0, 0.35), key_rgb=(0.22, 0.22, 0.23), shadow_softness=0.35,
        env=[("sky", (0.62, 0.64, 0.68), 0.5), ("ground", (0.12, 0.12, 0.11)),
             ("uniform", (0.04, 0.04, 0.045))],
        spec_strength=0.25, spec_power=15.0, env_spec_strength=0.2, ao=0.9, ao_radius=2.5,
        exposure=1.0, background=(0.40, 0.42, 0.44), background_variation=0.3),
    "indoor_mixed": dict(
        key_dir=(0.9, 0.35, 0.5), key_rgb=(0.85, 0.62, 0.38), shadow_softness=0.08,
        env=[("lobe", (0.30, 0.36, 0.46), (-1.0, 0.2, 0.6), 2.0), ("sky", (0.10, 0.09, 0.08), 1.0),
             ("uniform", (0.05, 0.045, 0.04)), ("ground", (0.05, 0.04, 0.03))],
        spec_strength=0.4, spec_power=30.0, env_spec_strength=0.1, ao=0.85, ao_radius=1.8,
        exposure=1.0, background=(0.14, 0.11, 0.09), background_variation=0.25),
}

PRESETS: tuple[str, ...] = tuple(_PRESET_SPECS)


def _small_rotation(rng: np.random.Generator, max_deg: float) -> np.ndarray:
    """Random rotation matrix with angle up to ``max_deg`` degrees (axis uniform)."""
    axis = _unit(rng.normal(size=3))
    ang = np.deg2rad(max_deg) * rng.uniform(-1, 1)
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(ang) * Kx + (1 - np.cos(ang)) * Kx @ Kx


def _env_radiance(components, up=np.array([0.0, 1.0, 0.0])):
    def fn(d):
        L = np.zeros((len(d), 3))
        for comp in components:
            kind, rgb = comp[0], np.asarray(comp[1], float)
            if kind == "uniform":
                L += rgb
            elif kind == "sky":
                L += rgb * np.maximum(0.0, d @ up)[:, None] ** comp[2]
            elif kind == "ground":
                L += rgb * np.maximum(0.0, -(d @ up))[:, None]
            elif kind == "lobe":
                L += rgb * np.maximum(0.0, d @ _unit(comp[2]))[:, None] ** comp[3]
            else:  # pragma: no cover - specs are internal
                raise ValueError(kind)
        return L
    return fn


def lighting_preset(name: str, rng: np.random.Generator | None = None) -> Lighting:
    """A named lighting environment, slightly perturbed by ``rng`` (exact preset when ``rng`` is None).

    Names: ``studio``, ``studio_warm``, ``outdoor_sun``, ``outdoor_overcast``, ``indoor_mixed``.
    The perturbation rotates every light by a few degrees, scales intensities by ±10 % and tints
    them by a few percent, so no two takes share exactly the same light.
    """
    if name not in _PRESET_SPECS:
        raise InputError(f"unknown lighting preset {name!r}; valid presets: {', '.join(PRESETS)}")
    spec = _PRESET_SPECS[name]
    key_dir = _unit(spec["key_dir"])
    key_rgb = np.asarray(spec["key_rgb"], float)
    env = [tuple(c) for c in spec["env"]]
    softness = spec["shadow_softness"]
    bg = np.asarray(spec["background"], float)
    if rng is not None:
        Rk = _small_rotation(rng, 6.0)
        key_dir = Rk @ key_dir
        key_rgb = key_rgb * rng.uniform(0.9, 1.1) * (1 + rng.normal(0, 0.03, 3))
        new_env = []
        for comp in env:
            scale = rng.uniform(0.9, 1.1) * (1 + rng.normal(0, 0.03, 3))
            rgb = np.asarray(comp[1], float) * scale
            if comp[0] == "lobe":
                new_env.append((comp[0], rgb, _small_rotation(rng, 8.0) @ _unit(comp[2]), comp[3]))
            else:
                new_env.append((comp[0], rgb) + tuple(comp[2:]))
        env = new_env
        softness = softness * rng.uniform(0.85, 1.15)
        bg = bg * rng.uniform(0.85, 1.15, 3)
    sh = sh_from_radiance(_env_radiance(env))
    return Lighting(sh=sh, key_dir=key_dir, key_rgb=np.maximum(key_rgb, 0), shadow_softness=softness,
                    spec_strength=spec["spec_strength"], spec_power=spec["spec_power"],
                    env_spec_strength=spec["env_spec_strength"], ambient_occlusion_strength=spec["ao"],
                    ao_radius=spec["ao_radius"], exposure=spec["exposure"], background_rgb=bg,
                    background_variation=spec["background_variation"], name=name)
