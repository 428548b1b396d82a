"""Ray-cast rasterization (see :mod:`liplab.render`): one ray per pixel centre through an Open3D
``RaycastingScene`` (Embree BVH, rebuilt per call because the geometry changes every frame), only
inside the bounding box of the projected vertices (and the caller's ROI); hits are kept compactly
(one row per covered pixel) and full-image views are built on first access.

Pixel convention (as :meth:`liplab.camera.PinholeCamera.project`): pixel ``(row i, col j)`` has its
centre at ``(x, y) = (j + 0.5, i + 0.5)``. Barycentrics follow Embree/Open3D: ``bary = (b1, b2)`` are
the weights of the triangle's second and third vertex, the first gets ``1 - b1 - b2``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from liplab.camera import PinholeCamera
from liplab.errors import InputError
from liplab.render.labels import LABELS


def _nthreads() -> int:
    # Open3D's "automatic" thread count oversubscribes small machines; use the cores we may run on,
    # or LIPLAB_NUM_THREADS when set (Dask workers of liplab.parallel run single-threaded).
    env = os.environ.get("LIPLAB_NUM_THREADS", "").strip()
    if env.isdigit() and int(env) >= 1:
        return int(env)
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)



# ----------------------------------------------------------------------------------------------- meshes
@dataclass(eq=False)
class RenderMesh:
    """A triangle mesh to render.

    Attributes:
        V: (N, 3) vertex positions, cm, world.
        F: (T, 3) int triangle vertex indices.
        uv: (N, 2) per-vertex or (T, 3, 2) per-corner texture coordinates in [0, 1] (u right, v up;
            see :mod:`liplab.render.texture`); default all zeros.
        face_labels: (T,) uint8 values of :data:`LABELS`; default all skin.
        specular: (N,) per-vertex specular weight in [0, 1] (lips ~1, skin ~0.1); default 0.1.
    """

    V: np.ndarray
    F: np.ndarray
    uv: np.ndarray | None = None
    face_labels: np.ndarray | None = None
    specular: np.ndarray | None = None

    def __post_init__(self):
        self.V = np.asarray(self.V, dtype=np.float64)
        if self.V.ndim != 2 or self.V.shape[1] != 3 or len(self.V) < 3:
            raise InputError(f"render mesh: V must be (N, 3) with N >= 3, got shape {self.V.shape}")
        if not np.all(np.isfinite(self.V)):
            raise InputError("render mesh: V has NaN or Inf entries")
        F = np.asarray(self.F)
        if F.ndim != 2 or F.shape[1] != 3 or len(F) == 0 or not np.issubdtype(F.dtype, np.integer):
            raise InputError(f"render mesh: F must be a non-empty (T, 3) integer array, got {F.dtype} {F.shape}")
        if F.min() < 0 or F.max() >= len(self.V):
            raise InputError(f"render mesh: F indexes vertices outside 0..{len(self.V) - 1}")
        self.F = F.astype(np.int64)
        N, T = len(self.V), len(self.F)
        if self.uv is None:
            self.uv = np.zeros((N, 2), np.float32)
        self.uv = np.asarray(self.uv, dtype=np.float32)
        if self.uv.shape not in ((N, 2), (T, 3, 2)) or not np.all(np.isfinite(self.uv)):
            raise InputError(f"render mesh: uv must be finite (N, 2) = ({N}, 2) or (T, 3, 2) = ({T}, 3, 2), "
                             f"got {self.uv.shape}")
        if self.face_labels is None:
            self.face_labels = np.full(T, LABELS["skin"], np.uint8)
        lab = np.asarray(self.face_labels)
        if lab.shape != (T,) or lab.min() < 0 or lab.max() > max(LABELS.values()):
            raise InputError(f"render mesh: face_labels must be ({T},) values of LABELS (0..{max(LABELS.values())})")
        self.face_labels = lab.astype(np.uint8)
        if self.specular is None:
            self.specular = np.full(N, 0.1, np.float32)
        self.specular = np.asarray(self.specular, dtype=np.float32)
        if self.specular.shape != (N,) or not np.all(np.isfinite(self.specular)) \
                or self.specular.min() < 0 or self.specular.max() > 1:
            raise InputError(f"render mesh: specular must be ({N},) values in [0, 1]")

    # Derived arrays are cached on the mesh (shared by every view of a frame): treat a RenderMesh as
    # immutable once rendered, make a new one for a new frame.
    @cached_property
    def F_t(self) -> np.ndarray:
        """(3, T) contiguous copy of F (channel-first, for the vectorized per-corner passes)."""
        return np.ascontiguousarray(self.F.T)

    @cached_property
    def V_t(self) -> np.ndarray:
        """(3, N) float32 channel-first vertices."""
        return _soa_vertices(self.V)

    @cached_property
    def tri_normals_t(self) -> np.ndarray:
        """(3, T) unnormalized triangle normals (length = 2 · area)."""
        return _triangle_normals_soa(self.V_t, self.F_t)

    @cached_property
    def vertex_normals_t(self) -> np.ndarray:
        """(3, N) unit area-weighted vertex normals."""
        return _vertex_normals_soa(self.V_t, self.F_t, self.tri_normals_t)


def _soa_vertices(V: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(V, dtype=np.float32).T)


def _triangle_normals_soa(Vt: np.ndarray, Ft: np.ndarray) -> np.ndarray:
    """Unnormalized triangle normals (3, T) (length = 2 · area) from channel-first V (3, N), F (3, T)."""
    p0 = np.take(Vt, Ft[0], axis=1)
    e1 = np.take(Vt, Ft[1], axis=1) - p0
    e2 = np.take(Vt, Ft[2], axis=1) - p0
    return np.stack([e1[1] * e2[2] - e1[2] * e2[1], e1[2] * e2[0] - e1[0] * e2[2], e1[0] * e2[1] - e1[1] * e2[0]])


def _vertex_normals_soa(Vt: np.ndarray, Ft: np.ndarray, tn: np.ndarray) -> np.ndarray:
    N = Vt.shape[1]
    idx = Ft.reshape(-1)  # all corners: corner-major, so weights are the triangle normals tiled 3x
    out = np.stack([np.bincount(idx, weights=np.tile(tn[k], 3), minlength=N) for k in range(3)])
    nrm = np.sqrt((out * out).sum(axis=0))
    return (out / np.where(nrm > 0, nrm, 1)).astype(np.float32)


# ------------------------------------------------------------------------------------------- fragments
@dataclass(eq=False)
class Fragments:
    """Per-pixel surface samples of a rasterized frame.

    Stored compactly, one column per covered pixel, channel-first (``(C, M)`` arrays: contiguous
    rows make the per-pixel arithmetic fast); ``pix`` = flat index ``row · width + col``. The
    full-image views below are built on first access and cached.

    Full-image views:
        face_id (H, W) int32, −1 on background; bary (H, W, 2) float32 (weights of the triangle's
        2nd and 3rd vertex); depth (H, W) float32 camera z in cm (inf on background); position
        (H, W, 3) world cm; normal (H, W, 3) unit shading normal (interpolated vertex normals, facing
        the camera); uv (H, W, 2); labels (H, W) uint8; mask (H, W) bool. Background is 0 unless noted.
    """

    width: int
    height: int
    roi: tuple[int, int, int, int]  # x0, y0, x1, y1 (end exclusive) of the pixels that were ray cast
    pix: np.ndarray                 # (M,) int64 flat pixel indices of the hits
    roi_pix: np.ndarray             # (M,) int64 flat indices of the hits inside the roi box
    fid: np.ndarray                 # (M,) int32 triangle ids
    bary_c: np.ndarray              # (2, M) float32
    depth_c: np.ndarray             # (M,) float32 camera z (cm)
    position_c: np.ndarray          # (3, M) float32 world (cm)
    normal_c: np.ndarray            # (3, M) float32 unit shading normals, toward the camera
    geo_normal_c: np.ndarray        # (3, M) float32 unit geometric normals, toward the camera
    view_c: np.ndarray              # (3, M) float32 unit ray directions (camera → surface)
    uv_c: np.ndarray                # (2, M) float32
    labels_c: np.ndarray            # (M,) uint8
    specular_c: np.ndarray          # (M,) float32
    scene: object = field(default=None, repr=False)  # the RaycastingScene (reused for shadow rays)
    eps: float = 1e-3               # cm, ray offset against self-intersection
    mesh: RenderMesh | None = field(default=None, repr=False)
    vnormals: np.ndarray | None = field(default=None, repr=False)  # (3, N) unit vertex normals of mesh

    @property
    def count(self) -> int:
        return int(len(self.pix))

    @cached_property
    def rows(self) -> np.ndarray:
        return (self.pix // self.width).astype(np.int32)

    @cached_property
    def cols(self) -> np.ndarray:
        return (self.pix % self.width).astype(np.int32)

    def _image(self, values: np.ndarray, fill, dtype, channels: int = 0) -> np.ndarray:
        HW = self.height * self.width
        if not channels:
            out = np.full(HW, fill, dtype=dtype)
            out[self.pix] = values
            return out.reshape(self.height, self.width)
        out = np.full((HW, channels), fill, dtype=dtype)
        for c in range(channels):
            out[self.pix, c] = values[c]
        return out.reshape(self.height, self.width, channels)

    @cached_property
    def mask(self) -> np.ndarray:
        return self._image(True, False, bool)

    @cached_property
    def face_id(self) -> np.ndarray:
        return self._image(self.fid, -1, np.int32)

    @cached_property
    def bary(self) -> np.ndarray:
        return self._image(self.bary_c, 0, np.float32, 2)

    @cached_property
    def depth(self) -> np.ndarray:
        return self._image(self.depth_c, np.inf, np.float32)

    @cached_property
    def position(self) -> np.ndarray:
        return self._image(self.position_c, 0, np.float32, 3)

    @cached_property
    def normal(self) -> np.ndarray:
        return self._image(self.normal_c, 0, np.float32, 3)

    @cached_property
    def uv(self) -> np.ndarray:
        return self._image(self.uv_c, 0, np.float32, 2)

    @cached_property
    def labels(self) -> np.ndarray:
        return self._image(self.labels_c, LABELS["background"], np.uint8)

    def image_of(self, values: np.ndarray, fill=0.0) -> np.ndarray:
        """Scatter per-hit ``values`` (M,) or (C, M) into an (H, W) or (H, W, C) float32 image."""
        values = np.asarray(values)
        if values.ndim == 1:
            return self._image(values, fill, np.float32)
        return self._image(values, fill, np.float32, values.shape[0])


def _check_camera(camera: PinholeCamera) -> None:
    if not isinstance(camera, PinholeCamera):
        raise InputError(f"renderer needs a PinholeCamera, got {type(camera).__name__}")
    if np.any(camera.dist != 0):
        raise InputError(f"camera {camera.name}: the renderer supports distortion-free cameras only")


def projected_roi(V: np.ndarray, camera: PinholeCamera, roi=None) -> tuple[int, int, int, int]:
    """Pixel box (x0, y0, x1, y1), end exclusive, that can contain the image of vertices ``V`` (N, 3),
    clipped to ``roi``. The whole image when some vertex is at or behind the camera plane (its
    projection is unbounded)."""
    return _projected_roi_t(_soa_vertices(V), camera, roi)


def _projected_roi_t(Vt: np.ndarray, camera: PinholeCamera, roi=None) -> tuple[int, int, int, int]:
    W, H = camera.width, camera.height
    # (3,3) @ (3,N): a wide product (a tall (N,3) @ (3,3) one is ~10x slower in OpenBLAS).
    Xc = camera.R.astype(np.float32) @ Vt + camera.t.astype(np.float32)[:, None]
    z = Xc[2]
    if np.all(z <= 0):
        x0 = y0 = x1 = y1 = 0
    elif np.any(z <= 1e-6):
        x0, y0, x1, y1 = 0, 0, W, H
    else:
        K = camera.K
        u = (K[0, 0] * Xc[0] + K[0, 1] * Xc[1]) / z + K[0, 2]
        v = K[1, 1] * Xc[1] / z + K[1, 2]
        x0, y0 = int(np.clip(np.floor(u.min()) - 1, 0, W)), int(np.clip(np.floor(v.min()) - 1, 0, H))
        x1, y1 = int(np.clip(np.ceil(u.max()) + 1, 0, W)), int(np.clip(np.ceil(v.max()) + 1, 0, H))
    if roi is not None:
        try:
            rx0, ry0, rx1, ry1 = (int(r) for r in roi)
        except (TypeError, ValueError):
            raise InputError(f"roi must be (x0, y0, x1, y1) pixels, got {roi!r}") from None
        if rx1 <= rx0 or ry1 <= ry0:
            raise InputError(f"roi {roi!r} is empty (need x0 < x1 and y0 < y1)")
        x0, y0 = max(x0, rx0, 0), max(y0, ry0, 0)
        x1, y1 = min(x1, rx1, W), min(y1, ry1, H)
    x1, y1 = max(x1, x0), max(y1, y0)
    return x0, y0, x1, y1


def _pixel_rays(camera: PinholeCamera, roi) -> np.ndarray:
    """(h·w, 6) float32 rays through the pixel centres of ``roi``, directions with camera z = 1.

    Not normalized on purpose: Open3D measures ``t_hit`` in units of the direction's length, so
    ``t_hit`` is the camera-z depth directly.
    """
    x0, y0, x1, y1 = roi
    Kinv = np.linalg.inv(camera.K)
    xs = np.arange(x0, x1, dtype=np.float64) + 0.5
    ys = np.arange(y0, y1, dtype=np.float64) + 0.5
    # d_cam = Kinv @ (x, y, 1): z = 1 for any upper-triangular K with K[2,2] = 1.
    dx = (Kinv[0, 0] * xs[None, :] + Kinv[0, 1] * ys[:, None] + Kinv[0, 2]).astype(np.float32).reshape(-1)
    dy = np.repeat((Kinv[1, 1] * ys + Kinv[1, 2]).astype(np.float32), len(xs))
    R = camera.R.astype(np.float32)
    rays = np.empty((dx.size, 6), np.float32)
    rays[:, :3] = camera.center.astype(np.float32)
    for k in range(3):  # world direction = R^T d_cam, column by column
        rays[:, 3 + k] = R[0, k] * dx + R[1, k] * dy + R[2, k]
    return rays


def build_scene(mesh: RenderMesh, nthreads: int | None = None):
    """An Open3D RaycastingScene holding ``mesh`` (the BVH is built lazily on the first query)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene(nthreads=_nthreads() if nthreads is None else nthreads)
    scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(mesh.V, dtype=np.float32)),
                        o3d.core.Tensor(np.ascontiguousarray(mesh.F, dtype=np.uint32)))
    return scene


def _cast(scene, rays: np.ndarray, nthreads: int):
    import open3d as o3d

    return scene.cast_rays(o3d.core.Tensor(rays), nthreads=nthreads)


def _occluded(scene, rays: np.ndarray, tnear: float, tfar: float, nthreads: int) -> np.ndarray:
    import open3d as o3d

    if len(rays) == 0:
        return np.zeros(0, bool)
    return scene.test_occlusions(o3d.core.Tensor(rays), tnear=tnear, tfar=tfar, nthreads=nthreads).numpy()


def _empty_fragments(W, H, box, scene, eps, mesh=None) -> Fragments:
    i64, f32 = np.zeros(0, np.int64), np.zeros(0, np.float32)
    return Fragments(W, H, box, i64, i64.copy(), np.zeros(0, np.int32), np.zeros((2, 0), np.float32), f32,
                     np.zeros((3, 0), np.float32), np.zeros((3, 0), np.float32), np.zeros((3, 0), np.float32),
                     np.zeros((3, 0), np.float32), np.zeros((2, 0), np.float32), np.zeros(0, np.uint8), f32.copy(),
                     scene, eps, mesh)


def rasterize(mesh: RenderMesh, camera: PinholeCamera, *, roi=None, nthreads: int | None = None,
              scene=None) -> Fragments:
    """Ray-cast ``mesh`` through every pixel centre of ``camera`` (inside the mesh's projected box ∩ ``roi``).

    Args:
        mesh: the triangles to render.
        camera: a distortion-free :class:`PinholeCamera`.
        roi: optional (x0, y0, x1, y1) pixel box, end exclusive; pixels outside stay background.
        nthreads: Open3D threads (default: the cores available).
        scene: a :func:`build_scene` of this very mesh, to share one BVH build among several cameras
            of the same frame (the build is most of the cost of a small view).
    Returns:
        :class:`Fragments` (compact hits plus lazily built full-image views).
    """
    _check_camera(camera)
    nt = _nthreads() if nthreads is None else int(nthreads)
    Vt = mesh.V_t
    box = _projected_roi_t(Vt, camera, roi)
    x0, y0, x1, y1 = box
    W, H = camera.width, camera.height
    diag = float(np.linalg.norm(Vt.max(axis=1) - Vt.min(axis=1)))
    eps = max(1e-4 * diag, 1e-5)
    scene = build_scene(mesh, nt) if scene is None else scene
    if x1 <= x0 or y1 <= y0:
        return _empty_fragments(W, H, box, scene, eps, mesh)
    rays = _pixel_rays(camera, box)
    ans = _cast(scene, rays, nt)
    t = ans["t_hit"].numpy()
    hit = np.flatnonzero(np.isfinite(t))
    if len(hit) == 0:
        return _empty_fragments(W, H, box, scene, eps, mesh)
    bw = x1 - x0
    pix = (hit // bw + y0) * W + (hit % bw + x0)
    depth = np.take(t, hit)
    fid = np.take(ans["primitive_ids"].numpy(), hit).astype(np.int64)
    bary = np.ascontiguousarray(np.take(ans["primitive_uvs"].numpy(), hit, axis=0).T)
    d = np.ascontiguousarray(np.take(rays[:, 3:], hit, axis=0).T)  # (3, M), camera z = 1
    origin = rays[0, :3]
    pos = origin[:, None] + depth[None, :] * d
    view = d / np.sqrt((d * d).sum(axis=0))

    Ft = mesh.F_t
    tn = mesh.tri_normals_t
    vn = mesh.vertex_normals_t
    w1, w2 = bary[0], bary[1]
    w0 = 1.0 - w1 - w2
    corners = [np.take(Ft[k], fid) for k in range(3)]  # (M,) vertex ids of each corner

    def interp(attr):  # per-vertex (N,) → per-hit (M,)
        return w0 * np.take(attr, corners[0]) + w1 * np.take(attr, corners[1]) + w2 * np.take(attr, corners[2])

    nrm = np.stack([interp(vn[c]) for c in range(3)])
    gn = np.take(tn, fid, axis=1)  # a copy: the cached normals stay untouched
    gn /= np.maximum(np.sqrt((gn * gn).sum(axis=0)), 1e-30)
    # Two-sided: make the geometric normal face the camera, and the shading normal agree with it.
    gsign = np.where((gn * view).sum(axis=0) > 0, -1.0, 1.0).astype(np.float32)
    gn *= gsign
    nsign = np.where((nrm * gn).sum(axis=0) < 0, -1.0, 1.0).astype(np.float32)
    nl = np.sqrt((nrm * nrm).sum(axis=0))
    nrm = np.where(nl > 1e-8, nrm * (nsign / np.maximum(nl, 1e-8)), gn)
    if mesh.uv.ndim == 2:
        uv = np.stack([interp(np.ascontiguousarray(mesh.uv[:, c])) for c in range(2)])
    else:
        cu = np.take(mesh.uv, fid, axis=0)  # (M, 3, 2)
        uv = np.stack([w0 * cu[:, 0, c] + w1 * cu[:, 1, c] + w2 * cu[:, 2, c] for c in range(2)])
    spec = interp(mesh.specular)
    # copy=False: these are fresh arrays of the right dtype already; a second copy of each is ~0.3 ms.
    f32, i64 = np.float32, np.int64
    return Fragments(W, H, box, pix.astype(i64, copy=False), hit.astype(i64, copy=False), fid.astype(np.int32),
                     bary, depth.astype(f32, copy=False), pos.astype(f32, copy=False), nrm.astype(f32, copy=False),
                     gn.astype(f32, copy=False), view.astype(f32, copy=False), uv.astype(f32, copy=False),
                     np.take(mesh.face_labels, fid), spec.astype(f32, copy=False), scene, eps, mesh, vn)


