"""Region masks on a template mesh: vertex/face selections, dilation by rings, boundaries.

The mouth-region mask of the paper is a set of tracker triangles; the reconstruction
pins every vertex outside that set dilated by a few rings. Masks are boolean arrays
(``(n,)`` over vertices, ``(T,)`` over faces); functions also accept index arrays.
"""

from __future__ import annotations

import numpy as np

from liplab.errors import InputError
from liplab.geometry.mesh import boundary_edges, vertex_adjacency

__all__ = ["as_mask", "faces_from_vertices", "vertices_from_faces", "dilate_vertices", "dilate_faces",
           "erode_vertices", "mask_boundary", "mask_boundary_edges"]


def as_mask(mask, size: int, *, name: str = "mask") -> np.ndarray:
    """Boolean ``(size,)`` from a boolean mask or an array of indices."""
    m = np.asarray(mask)
    if m.dtype == bool:
        if m.shape != (size,):
            raise InputError(f"{name}: boolean mask must have shape ({size},), got {m.shape}")
        return m.copy()
    if m.size == 0:
        return np.zeros(size, dtype=bool)
    if not np.issubdtype(m.dtype, np.integer) or m.ndim != 1:
        raise InputError(f"{name}: must be a boolean mask or a 1-D array of indices, got {m.dtype} {m.shape}")
    if m.min() < 0 or m.max() >= size:
        raise InputError(f"{name}: indices out of range [0, {size})")
    out = np.zeros(size, dtype=bool)
    out[m] = True
    return out


def faces_from_vertices(F, vmask, mode: str = "all") -> np.ndarray:
    """Faces ``(T,)`` bool whose corners are all (``mode="all"``) / any (``"any"``) in ``vmask``."""
    F = np.asarray(F)
    n = int(F.max()) + 1 if len(F) else 0
    vm = np.asarray(vmask)
    vm = as_mask(vm, max(n, len(vm)) if vm.dtype == bool else n, name="vertex mask")
    inside = vm[F]
    if mode == "all":
        return inside.all(axis=1)
    if mode == "any":
        return inside.any(axis=1)
    raise InputError(f"faces_from_vertices: mode must be 'all' or 'any', got {mode!r}")


def vertices_from_faces(F, fmask, n: int) -> np.ndarray:
    """Vertices ``(n,)`` bool used by at least one face in ``fmask``."""
    F = np.asarray(F)
    fm = as_mask(fmask, len(F), name="face mask")
    out = np.zeros(int(n), dtype=bool)
    out[F[fm].ravel()] = True
    return out


def dilate_vertices(F, vmask, rings: int, n: int | None = None) -> np.ndarray:
    """Grow a vertex mask by ``rings`` edge-rings (``rings=0`` returns a copy)."""
    if int(rings) < 0:
        raise InputError(f"dilation rings must be >= 0, got {rings}")
    F = np.asarray(F)
    vm = np.asarray(vmask)
    n = (len(vm) if vm.dtype == bool else int(F.max()) + 1) if n is None else int(n)
    m = as_mask(vm, n, name="vertex mask")
    if rings == 0:
        return m
    A = vertex_adjacency(F, n)
    for _ in range(int(rings)):
        grown = m | (A @ m.astype(np.int8) > 0)
        if np.array_equal(grown, m):
            break
        m = grown
    return m


def erode_vertices(F, vmask, rings: int, n: int | None = None) -> np.ndarray:
    """Shrink a vertex mask by ``rings`` edge-rings (complement of dilating the complement)."""
    vm = np.asarray(vmask)
    F = np.asarray(F)
    n = (len(vm) if vm.dtype == bool else int(F.max()) + 1) if n is None else int(n)
    m = as_mask(vm, n, name="vertex mask")
    return ~dilate_vertices(F, ~m, rings, n)


def dilate_faces(F, fmask, rings: int) -> np.ndarray:
    """Grow a face mask by ``rings`` vertex-rings: faces touching the dilated vertex set."""
    F = np.asarray(F)
    n = int(F.max()) + 1
    vm = vertices_from_faces(F, fmask, n)
    if rings > 1:
        vm = dilate_vertices(F, vm, rings - 1, n)
    if rings == 0:
        return as_mask(fmask, len(F), name="face mask")
    return faces_from_vertices(F, vm, mode="any")


def mask_boundary_edges(F, fmask) -> np.ndarray:
    """Directed boundary edges ``(Eb, 2)`` of the sub-mesh ``F[fmask]`` (mesh borders included)."""
    F = np.asarray(F)
    fm = as_mask(fmask, len(F), name="face mask")
    return boundary_edges(F[fm])


def mask_boundary(F, fmask, n: int | None = None) -> np.ndarray:
    """Vertices ``(n,)`` bool on the boundary of the face region ``fmask``.

    A vertex is on the boundary when it lies on an edge used by exactly one face of the
    region: the seam to the unmasked faces and any part of the mesh border inside the mask.
    """
    F = np.asarray(F)
    n = int(F.max()) + 1 if n is None else int(n)
    out = np.zeros(n, dtype=bool)
    out[mask_boundary_edges(F, fmask).ravel()] = True
    return out
