"""Scenes for the benchmarks and the renderer's tests (not the face model)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from liplab.render.labels import LABELS
from liplab.render.raster import RenderMesh


# --------------------------------------------------------------------------------- a mesh for testing
@dataclass
class DemoMouth:
    """A renderer test fixture (not the face model): mesh, (Ht, Wt) lip weight texture, mouth geometry."""

    mesh: RenderMesh
    lip_weight: np.ndarray
    half_width: float
    open_cm: float


def demo_mouth_mesh(n_side: int = 174, *, open_cm: float = 0.45, tex_size: int = 512) -> DemoMouth:
    """A height-field patch (16 × 16 cm, facing +Z, mouth centred at the origin, surface near z = 5) with
    protruding upper and lower lips around a deep mouth opening, upper teeth, labels, UVs (u = x, v = y)
    and a lip weight texture. ``n_side`` = 174 gives ~60k triangles. For tests, benchmarks and visual checks.
    """
    a = 2.6  # half mouth width
    half = 8.0

    def geometry(x, y):
        s = np.clip(1 - (x / a) ** 2, 0, 1)
        gap = open_cm * np.sqrt(s)                     # half opening
        t_up = 0.85 * np.sqrt(np.clip(1 - (x / (a * 1.05)) ** 2, 0, 1)) + 0.05
        t_lo = 0.95 * np.sqrt(np.clip(1 - (x / (a * 1.05)) ** 2, 0, 1)) + 0.05
        inside = (np.abs(y) < gap) & (np.abs(x) < a)
        up = (y >= gap) & (y < gap + t_up) & (np.abs(x) < a * 1.05)
        lo = (y <= -gap) & (y > -gap - t_lo) & (np.abs(x) < a * 1.05)
        z = 5.0 - 0.03 * x ** 2 - 0.02 * y ** 2
        su = np.clip((y - gap) / t_up, 0, 1)
        sl = np.clip((-y - gap) / t_lo, 0, 1)
        bump_u = np.where(up, np.sin(np.pi * np.sqrt(su)) * 0.55 * np.sqrt(s), 0)
        bump_l = np.where(lo, np.sin(np.pi * np.sqrt(sl)) * 0.45 * np.sqrt(s), 0)
        z = z + bump_u + bump_l
        z = np.where(inside, z - 3.0, z)
        teeth = inside & (y > gap - 0.35) & (np.abs(x) < 0.7 * a)
        z = np.where(teeth, z + 2.0, z)
        return z, inside, up, lo, teeth

    xs = np.linspace(-half, half, n_side)
    X, Y = np.meshgrid(xs, xs)
    Z, *_ = geometry(X, Y)
    V = np.stack([X, Y, Z], axis=-1).reshape(-1, 3)
    i = np.arange(n_side - 1)
    I, J = np.meshgrid(i, i, indexing="ij")
    v00 = (I * n_side + J).reshape(-1)
    v01, v10, v11 = v00 + 1, v00 + n_side, v00 + n_side + 1
    # Counter-clockwise seen from +Z: normals toward the camera in front of the face.
    F = np.concatenate([np.stack([v00, v01, v11], 1), np.stack([v00, v11, v10], 1)])
    cen = V[F].mean(axis=1)
    _, inside, up, lo, teeth = geometry(cen[:, 0], cen[:, 1])
    lab = np.full(len(F), LABELS["skin"], np.uint8)
    lab[up] = LABELS["upper_lip"]
    lab[lo] = LABELS["lower_lip"]
    lab[inside] = LABELS["mouth_interior"]
    lab[teeth] = LABELS["teeth"]
    uv = ((V[:, :2] + half) / (2 * half)).astype(np.float32)
    vx, vy = V[:, 0], V[:, 1]
    _, vin, vup, vlo, _ = geometry(vx, vy)
    spec = np.where(vup | vlo | vin, 1.0, 0.1).astype(np.float32)
    mesh = RenderMesh(V=V, F=F, uv=uv, face_labels=lab, specular=spec)

    from liplab.render.texture import uv_grid

    g = uv_grid(tex_size, tex_size) * (2 * half) - half
    _, tin, tup, tlo, _ = geometry(g[..., 0], g[..., 1])
    w = (tup | tlo | tin).astype(np.float32)
    w = cv2.GaussianBlur(w, (0, 0), 0.05 / (2 * half) * tex_size * 2)  # ~1 mm soft vermilion border
    return DemoMouth(mesh=mesh, lip_weight=w, half_width=a, open_cm=open_cm)
