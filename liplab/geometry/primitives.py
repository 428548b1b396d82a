"""Small procedural meshes for tests, benchmarks and examples (cm).

Not a modelling toolkit: regular grids over a rectangle, lifted by a height function,
with optional jitter and alternative triangulations, so two *different tessellations of
the same surface* can be made on demand (registration tests), and a ~10k-vertex patch
for the benchmarks.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

__all__ = ["grid_mesh", "face_like_height", "height_field_mesh", "sphere_patch"]


def grid_mesh(nx: int, ny: int, size=(1.0, 1.0), *, diagonal: str = "alternate"):
    """Triangulated ``nx x ny`` vertex grid over ``[0, sx] x [0, sy]`` in the z=0 plane.

    Returns ``(V (nx*ny, 3), F (2 (nx-1)(ny-1), 3), uv (nx*ny, 2))``; counter-clockwise
    faces (normal +z). ``diagonal``: "alternate" (checkerboard of diagonals, isotropic),
    "right" or "left" (all diagonals one way).
    """
    sx, sy = size
    u = np.linspace(0.0, sx, nx)
    v = np.linspace(0.0, sy, ny)
    U, W = np.meshgrid(u, v, indexing="xy")  # (ny, nx)
    uv = np.stack([U.ravel(), W.ravel()], axis=1)
    V = np.c_[uv, np.zeros(len(uv))]
    i, j = np.meshgrid(np.arange(nx - 1), np.arange(ny - 1), indexing="xy")
    i, j = i.ravel(), j.ravel()
    a = j * nx + i
    b = a + 1
    c = a + nx
    d = c + 1
    if diagonal == "alternate":
        flip = (i + j) % 2 == 1
    elif diagonal == "right":
        flip = np.zeros_like(i, dtype=bool)
    elif diagonal == "left":
        flip = np.ones_like(i, dtype=bool)
    else:
        raise ValueError(f"diagonal must be 'alternate', 'right' or 'left', got {diagonal!r}")
    t1 = np.where(flip[:, None], np.c_[a, b, c], np.c_[a, b, d])
    t2 = np.where(flip[:, None], np.c_[b, d, c], np.c_[a, d, c])
    F = np.concatenate([t1, t2]).astype(np.int64)
    return V, F, uv


def face_like_height(u, v, *, width: float = 12.0, height: float = 14.0) -> np.ndarray:
    """A smooth face-like relief (cm) over ``[0, width] x [0, height]``: cheek curvature, nose, mouth, brows."""
    x = (np.asarray(u) - width / 2) / (width / 2)
    y = (np.asarray(v) - height / 2) / (height / 2)
    z = 4.0 * (1.0 - 0.45 * x ** 2 - 0.25 * y ** 2)                           # head front
    z += 1.6 * np.exp(-((x / 0.16) ** 2 + ((y - 0.05) / 0.32) ** 2))             # nose ridge
    z += 0.5 * np.exp(-((x / 0.35) ** 2 + ((y + 0.42) / 0.10) ** 2))             # lips
    z -= 0.25 * np.exp(-((x / 0.40) ** 2 + ((y + 0.30) / 0.05) ** 2))            # mouth line
    z -= 0.5 * (np.exp(-(((x - 0.4) / 0.18) ** 2 + ((y - 0.3) / 0.12) ** 2))
                + np.exp(-(((x + 0.4) / 0.18) ** 2 + ((y - 0.3) / 0.12) ** 2)))  # eye sockets
    z += 0.3 * (np.exp(-(((x - 0.4) / 0.3) ** 2 + ((y - 0.55) / 0.08) ** 2))
                + np.exp(-(((x + 0.4) / 0.3) ** 2 + ((y - 0.55) / 0.08) ** 2)))  # brows
    return z


def height_field_mesh(nx: int, ny: int, size=(12.0, 14.0), height: Callable | None = None, *,
                      diagonal: str = "alternate", jitter: float = 0.0, seed: int = 0):
    """Grid mesh lifted by ``z = height(u, v)`` (default :func:`face_like_height`).

    ``jitter`` moves interior grid vertices in (u, v) by up to that fraction of the grid
    spacing (seeded), giving an irregular tessellation of the same surface. Returns
    ``(V, F, uv)``: the (u, v) of every vertex is the exact parametrization (truth for tests).
    """
    V, F, uv = grid_mesh(nx, ny, size, diagonal=diagonal)
    if jitter:
        rng = np.random.default_rng(seed)
        h = np.array([size[0] / (nx - 1), size[1] / (ny - 1)])
        interior = (uv[:, 0] > 0) & (uv[:, 0] < size[0]) & (uv[:, 1] > 0) & (uv[:, 1] < size[1])
        uv = uv.copy()
        uv[interior] += rng.uniform(-jitter, jitter, size=(interior.sum(), 2)) * h
    f = height or (lambda u, v: face_like_height(u, v, width=size[0], height=size[1]))
    V = np.c_[uv, f(uv[:, 0], uv[:, 1])]
    return V, F, uv


def sphere_patch(nx: int, ny: int, radius: float = 10.0, extent: float = 1.2):
    """A patch of a sphere (``extent`` radians across), ``(V, F, uv)``; uv are the angles."""
    V, F, uv = grid_mesh(nx, ny, (extent, extent))
    th = uv[:, 0] - extent / 2
    ph = uv[:, 1] - extent / 2
    V = radius * np.c_[np.sin(th) * np.cos(ph), np.sin(ph), np.cos(th) * np.cos(ph)]
    return V, F, uv
