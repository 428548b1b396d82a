"""Triangle-mesh basics: validation, normals, areas, edges, adjacency, components, boundaries.

Conventions (libigl-like): ``V`` is a float array of vertex positions in cm, shape
``(n, 3)`` or batched over frames ``(B, n, 3)``; ``F`` is an int array of
counter-clockwise triangles, shape ``(T, 3)``. Functions are pure and vectorized
over triangles (and frames where it makes sense).
"""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import scipy.sparse as sp

from liplab.errors import InputError

__all__ = [
    "as_faces", "as_vertices", "check_mesh", "face_normals", "face_areas", "vertex_normals",
    "vertex_incidence", "NormalsKernel", "normals_block",
    "edges", "edge_lengths", "mean_edge_length", "vertex_adjacency", "connected_components",
    "boundary_edges", "boundary_vertices", "boundary_loops", "isolated_vertices",
    "duplicate_vertices", "nonmanifold_edges",
]


def _ids(ids: np.ndarray, k: int = 5) -> str:
    ids = np.asarray(ids).ravel()
    head = ", ".join(str(int(i)) for i in ids[:k])
    return head + (", ..." if ids.size > k else "")


def as_faces(F, *, name: str = "mesh", n: int | None = None) -> np.ndarray:
    """``F`` as a C-contiguous int64 ``(T, 3)`` array; InputError if malformed or out of range."""
    try:
        arr = np.asarray(F)
    except Exception as exc:  # ragged lists etc.
        raise InputError(f"{name}: faces are not an array ({exc})") from None
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise InputError(f"{name}: faces must have shape (T, 3) (triangles), got {arr.shape}")
    if arr.size and not np.issubdtype(arr.dtype, np.integer):
        if not np.issubdtype(arr.dtype, np.floating) or not np.all(np.isfinite(arr)) or np.any(arr != np.round(arr)):
            raise InputError(f"{name}: face indices must be integers, got dtype {arr.dtype}")
    arr = np.ascontiguousarray(arr, dtype=np.int64)
    if arr.size:
        bad = np.flatnonzero((arr < 0).any(axis=1) | ((arr >= n).any(axis=1) if n is not None else False))
        if bad.size:
            raise InputError(f"{name}: {bad.size} face(s) index vertices out of range [0, {n}) "
                             f"(first faces: {_ids(bad)})")
    return arr


def as_vertices(V, *, name: str = "mesh", batched: bool = True) -> np.ndarray:
    """``V`` as float64 ``(n, 3)`` (or ``(B, n, 3)`` when ``batched``); InputError on NaN/Inf or bad shape."""
    try:
        arr = np.asarray(V, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name}: vertices are not a numeric array ({exc})") from None
    ok_ndim = (2, 3) if batched else (2,)
    if arr.ndim not in ok_ndim or arr.shape[-1] != 3:
        want = "(n, 3) or (B, n, 3)" if batched else "(n, 3)"
        raise InputError(f"{name}: vertices must have shape {want}, got {arr.shape}")
    # Fast path: one pairwise sum propagates any NaN/Inf (a false alarm from overflow of huge
    # finite values only triggers the exact per-vertex check below).
    if not np.isfinite(arr.sum()) and not (finite := np.isfinite(arr).all(axis=-1)).all():
        bad = np.argwhere(~finite)
        where = (f"frame {bad[0, 0]}, vertex {bad[0, 1]}" if arr.ndim == 3 else f"vertex {bad[0, 0]}")
        raise InputError(f"{name}: {len(bad)} vertex position(s) are NaN or Inf (first: {where})")
    return arr


def face_normals(V, F, *, unit: bool = True) -> np.ndarray:
    """Per-face normals ``(..., T, 3)`` of ``V`` ``(..., n, 3)``.

    ``unit=False`` returns the raw cross product ``(v2-v1) x (v3-v1)`` (length = 2 x area).
    Zero-area faces get a zero normal, never NaN.
    """
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F)
    e1 = V[..., F[:, 1], :] - V[..., F[:, 0], :]
    e2 = V[..., F[:, 2], :] - V[..., F[:, 0], :]
    n = np.cross(e1, e2)
    if not unit:
        return n
    ln = np.linalg.norm(n, axis=-1, keepdims=True)
    return np.divide(n, ln, out=np.zeros_like(n), where=ln > 0)


def face_areas(V, F) -> np.ndarray:
    """Triangle areas in cm², ``(..., T)``."""
    return 0.5 * np.linalg.norm(face_normals(V, F, unit=False), axis=-1)


def vertex_normals(V, F, *, dtype=np.float64, workers: int = 1) -> np.ndarray:
    """Area-weighted unit vertex normals ``(..., n, 3)`` of ``V`` ``(..., n, 3)`` (cm); isolated vertices (and
    vertices whose face normals cancel exactly) get a zero normal.

    ``dtype=np.float64`` (default): float64 arithmetic, every frame in one sparse product.
    ``dtype=np.float32``: the fast path for long sequences (an export's thousands of frames), float32
    arithmetic by :class:`NormalsKernel`, blocks of frames on ``workers`` threads (numpy and scipy release
    the GIL). Its result does not depend on ``workers``: a frame's normals are computed by the same
    operations in whichever block and thread it lands.
    """
    dtype = np.dtype(dtype)
    if dtype == np.float32:
        return _vertex_normals_f32(V, F, workers)
    if dtype != np.float64:
        raise InputError(f"vertex_normals: dtype must be float64 or float32, got {dtype}")
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F)
    fn = face_normals(V, F, unit=False)  # length 2A: area weighting for free
    n = V.shape[-2]
    # Scatter with one sparse product (vertex x face incidence) instead of np.add.at: far faster.
    inc = vertex_incidence(F, n)
    if fn.ndim == 2:
        vn = inc @ fn
    else:
        B, T = fn.shape[:2]
        vn = (inc @ fn.transpose(1, 0, 2).reshape(T, B * 3)).reshape(n, B, 3).transpose(1, 0, 2)
    ln = np.linalg.norm(vn, axis=-1, keepdims=True)
    return np.divide(vn, ln, out=np.zeros_like(vn), where=ln > 0)


def _vertex_normals_f32(V, F, workers: int) -> np.ndarray:
    points = np.asarray(V, dtype=np.float32)
    if points.ndim == 2:
        return _vertex_normals_f32(points[None], F, workers)[0]
    if points.ndim != 3 or points.shape[-1] != 3:
        raise InputError(f"vertex_normals: vertices must have shape (n, 3) or (B, n, 3), got {points.shape}")
    faces = np.asarray(F, dtype=np.int64)
    B, n = points.shape[:2]
    C = normals_block(len(faces))
    kernel = NormalsKernel(faces, n, C)
    out = np.empty((B, n, 3), np.float32)
    ext = np.empty((B, 2, 3), np.float32)

    def job(a):
        kernel.run(points[a:a + C], out[a:a + C], ext[a:a + C])

    if workers <= 1 or B <= C:
        for a in range(0, B, C):
            job(a)
    else:
        with ThreadPoolExecutor(max_workers=workers) as pool:
            list(pool.map(job, range(0, B, C)))
    return out


def vertex_incidence(F, n: int, dtype=np.float64) -> sp.csr_matrix:
    """Vertex-face incidence matrix ``(n, T)``: 1 where vertex v is a corner of face t (2 if it is twice)."""
    F = np.asarray(F)
    T = len(F)
    return sp.csr_matrix((np.ones(3 * T, dtype), (F.reshape(-1), np.repeat(np.arange(T), 3))), shape=(n, T))


def _csr_matvecs():
    """scipy's in-place CSR x dense kernel (Y += A X), or None if this scipy lacks it."""
    try:
        from scipy.sparse._sparsetools import csr_matvecs
    except ImportError:  # pragma: no cover - private scipy API; fall back to A @ X
        return None
    return csr_matvecs


def normals_block(T: int) -> int:
    """Frames per block of :class:`NormalsKernel` for ``T`` faces: ~320k triangle-frames keeps a block's work
    arrays in the cache."""
    return int(np.clip(320_000 // max(T, 1), 8, 128))


class NormalsKernel:
    """float32 vertex normals and extents of blocks of frames of one topology, without per-block allocations.

    Layout (3, V, C) per block of C frames: per coordinate, gathering the triangle corners is a row
    gather of C contiguous floats, the cross product runs on contiguous (T, C) arrays and the scatter to
    the vertices is a sparse (V, T) @ (T, C) product written in place. Every work array lives in a
    per-thread workspace: allocating them per block costs more in page faults than the arithmetic.
    Every operation is per frame (column): a frame's result does not depend on the block it is in.
    """

    def __init__(self, faces: np.ndarray, V: int, block: int):
        faces = np.asarray(faces, dtype=np.int64)
        self.V, self.T, self.C = V, len(faces), block
        self.cols = tuple(np.ascontiguousarray(faces[:, k]) for k in range(3))
        self.A = vertex_incidence(faces, V, np.float32)
        self._matvecs = _csr_matvecs()
        self._local = threading.local()

    def _ws(self) -> dict:
        ws = getattr(self._local, "ws", None)
        if ws is None:
            V, T, C = self.V, self.T, self.C
            ws = {"X": np.empty((3, V, C), np.float32), "g": np.empty((T, C), np.float32),
                  "a": np.empty((3, T, C), np.float32), "b": np.empty((3, T, C), np.float32),
                  "tmp": np.empty((T, C), np.float32), "n": np.empty((3, T, C), np.float32),
                  "vn": np.empty((3, V, C), np.float32), "L": np.empty((V, C), np.float32),
                  "Lt": np.empty((V, C), np.float32)}
            self._local.ws = ws
        return ws

    def run(self, views, normals_out: np.ndarray | None, extent_out: np.ndarray) -> None:
        """Frames ``views`` (n <= C arrays (V, 3)) -> ``extent_out`` (n, 2, 3) and ``normals_out`` (n, V, 3)."""
        ws = self._ws()
        n_frames = len(views)
        X = ws["X"]
        for c, v in enumerate(views):
            X[:, :, c] = v.T
        if n_frames < self.C:
            X[:, :, n_frames:] = 0.0
        Xv = X[:, :, :n_frames]
        extent_out[:, 0, :] = Xv.min(axis=1).T
        extent_out[:, 1, :] = Xv.max(axis=1).T
        if normals_out is None:
            return
        g, a, b, tmp, n, vn = ws["g"], ws["a"], ws["b"], ws["tmp"], ws["n"], ws["vn"]
        f0, f1, f2 = self.cols
        for k in range(3):
            np.take(X[k], f0, axis=0, out=g)
            np.take(X[k], f1, axis=0, out=a[k])
            a[k] -= g
            np.take(X[k], f2, axis=0, out=b[k])
            b[k] -= g
        # face normals, |n| = twice the area, so their sum at a vertex is area-weighted
        for k, (i, j) in enumerate(((1, 2), (2, 0), (0, 1))):
            np.multiply(a[i], b[j], out=n[k])
            np.multiply(a[j], b[i], out=tmp)
            n[k] -= tmp
        A = self.A
        for k in range(3):
            if self._matvecs is not None:
                vn[k].fill(0.0)
                self._matvecs(self.V, self.T, self.C, A.indptr, A.indices, A.data, n[k].reshape(-1),
                              vn[k].reshape(-1))
            else:  # pragma: no cover
                vn[k] = A @ n[k]
        L, Lt = ws["L"], ws["Lt"]
        np.multiply(vn[0], vn[0], out=L)
        for k in (1, 2):
            np.multiply(vn[k], vn[k], out=Lt)
            L += Lt
        np.sqrt(L, out=L)
        L[L == 0] = 1.0  # isolated vertices / fully degenerate rings keep a zero normal
        np.divide(1.0, L, out=L)
        for k in range(3):
            vn[k] *= L
            normals_out[:, :, k] = vn[k][:, :n_frames].T


def _half_edges(F: np.ndarray) -> np.ndarray:
    """Directed edges ``(3T, 2)``: (v1,v2), (v2,v3), (v3,v1) for every face, face-major order."""
    F = np.asarray(F)
    return np.stack([F, np.roll(F, -1, axis=1)], axis=-1).reshape(-1, 2)


def edges(F) -> np.ndarray:
    """Unique undirected edges ``(E, 2)``, each with ``i < j``, sorted lexicographically."""
    he = np.sort(_half_edges(F), axis=1)
    return np.unique(he, axis=0) if len(he) else np.zeros((0, 2), dtype=np.int64)


def edge_lengths(V, F) -> np.ndarray:
    """Lengths ``(..., E)`` of the unique edges of ``F`` (order of :func:`edges`)."""
    V = np.asarray(V, dtype=np.float64)
    E = edges(F)
    return np.linalg.norm(V[..., E[:, 1], :] - V[..., E[:, 0], :], axis=-1)


def mean_edge_length(V, F) -> float:
    """Mean length of the unique edges of one mesh (cm)."""
    el = edge_lengths(np.asarray(V)[-1] if np.ndim(V) == 3 else V, F)
    return float(el.mean()) if el.size else 0.0


def vertex_adjacency(F, n: int | None = None) -> sp.csr_matrix:
    """Symmetric 0/1 vertex adjacency ``(n, n)`` (no self loops)."""
    F = np.asarray(F)
    n = int(F.max()) + 1 if n is None else int(n)
    E = edges(F)
    A = sp.coo_matrix((np.ones(2 * len(E), dtype=np.int8), (np.r_[E[:, 0], E[:, 1]], np.r_[E[:, 1], E[:, 0]])),
                      shape=(n, n))
    return A.tocsr()


def connected_components(F, n: int | None = None) -> np.ndarray:
    """Component label per vertex ``(n,)``, 0..k-1; isolated vertices get their own label."""
    from scipy.sparse.csgraph import connected_components as _cc

    _, labels = _cc(vertex_adjacency(F, n), directed=False)
    return labels


def _edge_face_counts(F: np.ndarray):
    """Unique undirected edges, how many faces use each, and how many use each direction."""
    he = _half_edges(F)
    key = np.sort(he, axis=1)
    uniq, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    forward = he[:, 0] < he[:, 1]
    n_fwd = np.bincount(inv.ravel(), weights=forward, minlength=len(uniq))
    return uniq, inv.ravel(), counts, n_fwd


def boundary_edges(F) -> np.ndarray:
    """Directed boundary edges ``(Eb, 2)`` (used by exactly one face), oriented as in that face."""
    F = np.asarray(F)
    if len(F) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    he = _half_edges(F)
    _, inv, counts, _ = _edge_face_counts(F)
    return he[counts[inv] == 1]


def boundary_vertices(F, n: int | None = None) -> np.ndarray:
    """Boolean ``(n,)``: vertex lies on a boundary edge."""
    F = np.asarray(F)
    n = (int(F.max()) + 1 if len(F) else 0) if n is None else int(n)
    out = np.zeros(n, dtype=bool)
    out[boundary_edges(F).ravel()] = True
    return out


def boundary_loops(F) -> list[np.ndarray]:
    """Boundary loops as ordered vertex-id arrays (following face orientation), longest first.

    Requires an edge-manifold boundary (each boundary vertex on exactly two boundary
    edges); otherwise InputError naming a vertex where the boundary branches.
    """
    be = boundary_edges(F)
    if len(be) == 0:
        return []
    nxt = {}
    for a, b in be.tolist():
        if a in nxt:
            raise InputError(f"mesh boundary branches at vertex {a} (non-manifold vertex); "
                             "boundary loops are undefined")
        nxt[a] = b
    loops, seen = [], set()
    for start in nxt:
        if start in seen:
            continue
        loop, v = [], start
        while v not in seen:
            seen.add(v)
            loop.append(v)
            if v not in nxt:
                raise InputError(f"mesh boundary is open at vertex {v}; boundary loops are undefined")
            v = nxt[v]
        loops.append(np.asarray(loop, dtype=np.int64))
    loops.sort(key=len, reverse=True)
    return loops


def isolated_vertices(F, n: int) -> np.ndarray:
    """Boolean ``(n,)``: vertex used by no face."""
    used = np.zeros(int(n), dtype=bool)
    used[np.asarray(F).ravel()] = True
    return ~used


def duplicate_vertices(V, F=None, *, tol: float = 1e-9) -> np.ndarray:
    """Pairs ``(k, 2)`` of distinct vertices closer than ``tol`` x bounding-box diagonal.

    With ``F`` given only vertices used by faces are considered (an unused copy is
    reported as an isolated vertex instead). Exact-grid hashing: O(n log n).
    """
    V = np.asarray(V, dtype=np.float64)
    ids = np.arange(len(V)) if F is None else np.flatnonzero(~isolated_vertices(F, len(V)))
    if len(ids) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    P = V[ids]
    diag = float(np.linalg.norm(P.max(0) - P.min(0))) or 1.0
    h = tol * diag
    # Quantize to cells of size h; duplicates fall in the same or a neighbouring cell. Checking the
    # 8 cell offsets (0/1 per axis of a half-shifted grid) would be exhaustive; two grids offset by
    # h/2 catch every pair within h/2 and that is what "duplicate" needs.
    pairs = []
    for shift in (0.0, 0.5):
        q = np.floor(P / h + shift).astype(np.int64)
        _, inv, cnt = np.unique(q, axis=0, return_inverse=True, return_counts=True)
        inv = inv.ravel()
        dup_cells = np.flatnonzero(cnt > 1)
        if dup_cells.size == 0:
            continue
        members = np.flatnonzero(np.isin(inv, dup_cells))
        order = members[np.argsort(inv[members], kind="stable")]
        cells = inv[order]
        first = np.r_[True, cells[1:] != cells[:-1]]
        starts = np.flatnonzero(first)
        for s, e in zip(starts, np.r_[starts[1:], len(order)]):
            grp = ids[order[s:e]]
            for j in grp[1:]:
                pairs.append((grp[0], j))
    if not pairs:
        return np.zeros((0, 2), dtype=np.int64)
    return np.unique(np.sort(np.asarray(pairs, dtype=np.int64), axis=1), axis=0)


def nonmanifold_edges(F) -> tuple[np.ndarray, np.ndarray]:
    """``(edges used by more than two faces, edges used twice in the same direction)``, each ``(k, 2)``."""
    F = np.asarray(F)
    if len(F) == 0:
        z = np.zeros((0, 2), dtype=np.int64)
        return z, z
    uniq, _, counts, n_fwd = _edge_face_counts(F)
    over = uniq[counts > 2]
    flipped = uniq[(counts == 2) & (n_fwd != 1)]
    return over, flipped


def check_mesh(V, F, *, name: str = "mesh", area_tol: float = 1e-12, allow_isolated: bool = True,
               allow_components: bool = True, allow_duplicates: bool = False,
               allow_nonmanifold: bool = False, check_orientation: bool = True,
               duplicate_tol: float = 1e-9) -> None:
    """Validate a triangle mesh; raise :class:`InputError` naming the first problem found.

    Checks, in order: shapes and dtypes; NaN/Inf positions (``V`` may be ``(B, n, 3)``: every
    frame is checked, the first frame is used for the geometric checks); face indices in
    range; faces repeating a vertex; zero-area faces (area <= ``area_tol`` x mean squared edge
    length: count and first ids reported); edges shared by more than two faces
    (``allow_nonmanifold``); neighbouring faces with opposite orientation
    (``check_orientation``); coincident vertices used by faces (``allow_duplicates``, within
    ``duplicate_tol`` x bbox diagonal); isolated vertices (``allow_isolated``, allowed by
    default: they are carried through unchanged by every liplab solver); several connected
    components (``allow_components``, allowed by default: solvers handle each component).
    """
    V = as_vertices(V, name=name)
    n = V.shape[-2]
    F = as_faces(F, name=name, n=n)
    if len(F) == 0:
        raise InputError(f"{name}: has no faces")
    rep = np.flatnonzero((F[:, 0] == F[:, 1]) | (F[:, 1] == F[:, 2]) | (F[:, 0] == F[:, 2]))
    if rep.size:
        raise InputError(f"{name}: {rep.size} degenerate face(s) repeat a vertex index (first faces: {_ids(rep)})")
    V0 = V[0] if V.ndim == 3 else V
    el = edge_lengths(V0, F)
    scale2 = float(np.mean(el ** 2))
    if scale2 <= 0:
        raise InputError(f"{name}: all vertices used by faces coincide (zero-size mesh)")
    areas = face_areas(V, F)  # every frame of a batch
    tiny = np.argwhere(np.atleast_2d(areas) <= area_tol * scale2)
    if len(tiny):
        frames = np.atleast_2d(areas).shape[0]
        fids = np.unique(tiny[:, 1])
        where = f" (first in frame {tiny[0, 0]})" if frames > 1 else ""
        raise InputError(f"{name}: {fids.size} degenerate (zero-area) face(s){where}, first faces: {_ids(fids)}")
    over, flipped = nonmanifold_edges(F)
    if len(over) and not allow_nonmanifold:
        raise InputError(f"{name}: {len(over)} non-manifold edge(s) shared by more than two faces "
                         f"(first edge: vertices {over[0, 0]}-{over[0, 1]})")
    if len(flipped) and check_orientation and not allow_nonmanifold:
        raise InputError(f"{name}: {len(flipped)} edge(s) between faces of opposite orientation "
                         f"(first edge: vertices {flipped[0, 0]}-{flipped[0, 1]}); orient the faces consistently")
    if not allow_duplicates:
        dup = duplicate_vertices(V0, F, tol=duplicate_tol)
        if len(dup):
            raise InputError(f"{name}: {len(dup)} pair(s) of duplicated (coincident) vertices "
                             f"(first pair: {dup[0, 0]} and {dup[0, 1]}); weld them first")
    if not allow_isolated:
        iso = np.flatnonzero(isolated_vertices(F, n))
        if iso.size:
            raise InputError(f"{name}: {iso.size} isolated vertex/vertices used by no face (first: {_ids(iso)})")
    if not allow_components:
        labels = connected_components(F, n)
        used = ~isolated_vertices(F, n)
        k = np.unique(labels[used]).size
        if k > 1:
            raise InputError(f"{name}: has {k} connected components, expected one")
