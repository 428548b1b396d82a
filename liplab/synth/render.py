"""CPU renderer of the synthetic capture world: ray-cast rasterization, SH + key-light shading, labels, contours.

Pipeline for one frame (all deterministic given the ``rng``):

1. :func:`rasterize` casts one ray per pixel centre through an Open3D
   ``RaycastingScene`` (Embree BVH, rebuilt per call because the geometry changes
   every frame), only inside the bounding box of the projected vertices (and the
   caller's ROI), and keeps the hits *compactly* (one row per covered pixel);
   full-image views (``face_id``, ``depth``, ``normal`` …) are built on first access.
2. :func:`shade` computes, per covered pixel, linear radiance
   ``albedo · (E_sh(n)/π · (1 − s·AO) + key · max(0, n·l) · V) + w_spec · (Blinn–Phong key · V + env sheen)``
   where ``V`` is the soft key-light visibility (one jittered shadow ray per pixel
   toward a 3×3 interleaved set of points on the light's disk, de-interleaved by a 3×3
   box filter: nine samples' worth of penumbra for the price of one ray) and ``AO``
   is ambient occlusion per *vertex* (one stratified cosine ray of length
   ``lighting.ao_radius`` per vertex, smoothed over the one-ring, interpolated;
   camera-independent, so the views of a frame can share it). The mouth is dark for
   physical reasons (the lips shadow the key light and occlude the environment) plus
   a cheap proxy: interior, teeth and tongue fade with depth behind the lips.
   Then exposure, optional optics blur, sensor noise (linear light), sRGB, uint8.
3. :func:`contours_from_labels` extracts sub-pixel outer/inner lip contours from the
   label map.

Pixel convention (as :meth:`liplab.camera.PinholeCamera.project`): pixel ``(row i,
col j)`` has its centre at image coordinates ``(x, y) = (j + 0.5, i + 0.5)``.
Barycentrics follow Embree/Open3D: ``bary = (b1, b2)`` are the weights of the
triangle's second and third vertex, the first gets ``1 - b1 - b2``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from functools import cached_property

import cv2
import numpy as np

from liplab.camera import PinholeCamera
from liplab.errors import InputError
from liplab.synth.labels import INTERIOR_LABELS, LABELS, LIP_LABELS
from liplab.synth.lighting import Lighting, sh_irradiance_planar
from liplab.synth.texture import lowfreq_noise, sample_texture

# Label values come from liplab.synth.labels (one source of truth, no heavy imports); re-exported here.
LABEL_NAMES: dict[int, str] = {v: k for k, v in LABELS.items()}

# Convenience albedos (linear RGB) for parts without a meaningful UV texture; pass as label_albedo=.
DEFAULT_LABEL_ALBEDO: dict[int, tuple[float, float, float]] = {
    LABELS["mouth_interior"]: (0.12, 0.03, 0.03),
    LABELS["teeth"]: (0.70, 0.66, 0.56),
    LABELS["tongue"]: (0.48, 0.14, 0.14),
    LABELS["eye"]: (0.55, 0.52, 0.50),
}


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
            see :mod:`liplab.synth.texture`); default all zeros.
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


def vertex_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (N, 3) float32 of a mesh (V (N,3) cm, F (T,3)); 0 for isolated vertices."""
    Vt = _soa_vertices(V)
    Ft = np.ascontiguousarray(np.asarray(F, dtype=np.int64).T)
    return _vertex_normals_soa(Vt, Ft, _triangle_normals_soa(Vt, Ft)).T.copy()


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


# --------------------------------------------------------------------------------------------- shading
def _interleave_index(frags: Fragments) -> np.ndarray:
    """Stratum 0..8 of each hit: its position in the 3×3 pixel tile (interleaved sampling)."""
    return ((frags.rows % 3) * 3 + (frags.cols % 3)).astype(np.int64)


def _box3_within(frags: Fragments, values: np.ndarray, tol_cm: float = 0.15) -> np.ndarray:
    """3×3 mean of per-hit ``values`` (M,) over covered neighbours on the same surface (de-interleaves the
    9 strata). Neighbours whose depth differs by more than ``tol_cm`` are left out, so a lit occluder
    does not bleed into the shadow it casts (nor the dark mouth into the lip edge)."""
    x0, y0, x1, y1 = frags.roi
    w, h = x1 - x0, y1 - y0
    wp = w + 2
    # padded ROI images; background depth is inf so it never passes the depth test
    zimg = np.full((h + 2) * wp, np.inf, np.float32)
    vimg = np.zeros((h + 2) * wp, np.float32)
    r = frags.roi_pix // w
    c = frags.roi_pix - r * w
    centre = (r + 1) * wp + (c + 1)
    z = frags.depth_c
    zimg[centre] = z
    vimg[centre] = values
    num = np.array(values, dtype=np.float32)  # one copy (astype(...).copy() made two)
    den = np.ones(len(values), np.float32)
    tol = np.float32(tol_cm)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if dy == 0 and dx == 0:
                continue
            nb = centre + (dy * wp + dx)
            ok = (np.abs(np.take(zimg, nb) - z) < tol).astype(np.float32)
            num += ok * np.take(vimg, nb)
            den += ok
    return num / den


def _tangent_frames(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Orthonormal tangents (b1, b2), each (3, M), of unit normals (3, M) (Duff et al. 2017, branch-free)."""
    x, y, z = n[0], n[1], n[2]
    s = np.where(z >= 0, 1.0, -1.0).astype(n.dtype)
    a = -1.0 / (s + z)
    b = x * y * a
    b1 = np.stack([1 + s * x * x * a, s * b, -s * x])
    b2 = np.stack([b, s + y * y * a, -y])
    return b1, b2


def _ring_smooth(F_t: np.ndarray, values: np.ndarray, weights: np.ndarray, passes: int) -> np.ndarray:
    """Weighted mean over each vertex and its mesh neighbours (an edge counts once per adjacent
    triangle), ``passes`` times; vertices with weight 0 contribute nothing and, if no neighbour has
    weight, read 0. Two bincounts over the triangle corners per pass, no adjacency matrix."""
    N = len(values)
    f0, f1, f2 = F_t
    idx = F_t.reshape(-1)

    def ring_sum(x):
        return x + np.bincount(idx, weights=np.concatenate([x[f1] + x[f2], x[f0] + x[f2], x[f0] + x[f1]]),
                               minlength=N)

    v = np.asarray(values, np.float64) * weights
    w = np.asarray(weights, np.float64)
    for _ in range(passes):
        sw = ring_sum(w)
        has = sw > 0
        v = np.where(has, ring_sum(v) / np.where(has, sw, 1.0), 0.0)
        w = has.astype(np.float64)
        v = v * w
    return v


def vertex_ambient_occlusion(mesh: RenderMesh, lighting: Lighting, *, scene=None,
                             rng: np.random.Generator | None = None, vertices: np.ndarray | None = None,
                             vnormals: np.ndarray | None = None, nthreads: int | None = None) -> np.ndarray:
    """Ambient occlusion per vertex, (N,) float32 in [0, 1] (fraction of the cosine-weighted hemisphere
    blocked within ``lighting.ao_radius``); camera-independent, so one call serves every view of a frame.

    One ray per vertex with a direction from a 9-point stratified cosine pattern (rotated by ``rng``),
    then one pass of neighbour averaging over the mesh (~7 rays' worth of estimate per vertex).
    Only ``vertices`` (indices; default all) are cast; the others read 0 unless reached by smoothing.
    """
    rng = np.random.default_rng(0) if rng is None else rng
    return _vertex_ao(mesh, lighting, scene, float(rng.uniform(0, 2 * np.pi)), vertices, vnormals,
                      _nthreads() if nthreads is None else int(nthreads))


def _vertex_ao(mesh, lighting, scene, theta, vertices, vnormals, nt) -> np.ndarray:
    N = len(mesh.V)
    scene = build_scene(mesh, nt) if scene is None else scene
    Vt = mesh.V_t
    if vnormals is None:
        vnormals = mesh.vertex_normals_t
    vid = np.arange(N) if vertices is None else np.asarray(vertices, np.int64)
    occ_v = np.zeros(N)
    weight = np.zeros(N)
    if len(vid):
        n = np.take(vnormals, vid, axis=1)
        ok = (n * n).sum(axis=0) > 0.5  # isolated vertices have no normal
        k9 = np.arange(9)
        r = np.sqrt((k9 + 0.5) / 9)
        ang = k9 * (np.pi * (3 - np.sqrt(5))) + theta
        loc = np.stack([r * np.cos(ang), r * np.sin(ang), np.sqrt(1 - r * r)]).astype(np.float32)
        strata = (vid * 4) % 9  # neighbouring ids (±1) fall in different strata
        b1, b2 = _tangent_frames(np.where(ok, n, np.float32([[0], [0], [1]])))
        lx, ly, lz = (np.take(loc[i], strata) for i in range(3))
        diag = float(np.linalg.norm(Vt.max(axis=1) - Vt.min(axis=1)))
        eps = max(1e-4 * diag, 1e-5)
        rays = np.empty((len(vid), 6), np.float32)
        for k in range(3):
            rays[:, k] = np.take(Vt[k], vid) + eps * n[k]
            rays[:, 3 + k] = lx * b1[k] + ly * b2[k] + lz * n[k]
        occ = _occluded(scene, rays, eps, lighting.ao_radius, nt)
        occ_v[vid] = occ
        weight[vid] = ok
    return np.clip(_ring_smooth(mesh.F_t, occ_v, weight, 1), 0, 1).astype(np.float32)


def light_terms(frags: Fragments, lighting: Lighting, *, shadows: bool = True, ao: bool = True,
                rng: np.random.Generator | None = None, nthreads: int | None = None,
                vertex_ao: np.ndarray | None = None, interior_falloff: float | None = 1.0
                ) -> dict[str, np.ndarray]:
    """Per-hit lighting, channel-first: ``diffuse`` (3, M) multiplies the albedo, ``specular`` (3, M) is
    added; also the key-light ``visibility`` (M,) and ambient ``occlusion`` (M,) in [0, 1].

    Key-light shadows are cast per pixel; ambient occlusion is per vertex (interpolated), from
    ``vertex_ao`` when given (see :func:`vertex_ambient_occlusion`, shareable between views), else
    computed for the vertices of the visible triangles. Mouth interior, teeth and tongue are further
    darkened by ``exp(-d / interior_falloff)`` with ``d`` (cm) their depth behind the median depth of
    the visible lip pixels: the cheap stand-in for the light a real oral cavity swallows (None or 0
    disables it). Uses two numbers from ``rng``.
    """
    if not isinstance(lighting, Lighting):
        raise InputError(f"shade needs a Lighting, got {type(lighting).__name__}")
    rng = np.random.default_rng(0) if rng is None else rng
    nt = _nthreads() if nthreads is None else int(nthreads)
    M = frags.count
    n = frags.normal_c
    gn = frags.geo_normal_c
    l = lighting.key_dir.astype(np.float32)
    ndl = l[0] * n[0] + l[1] * n[1] + l[2] * n[2]
    theta_shadow, theta_ao = rng.uniform(0, 2 * np.pi, 2)
    strata = _interleave_index(frags) if M else np.zeros(0, np.int64)
    golden = np.pi * (3 - np.sqrt(5))
    k9 = np.arange(9)
    origin = frags.position_c + np.float32(frags.eps) * gn

    vis = np.ones(M, np.float32)
    if shadows and M and lighting.key_rgb.max() > 0:
        # Nine points on the light's disk (Vogel spiral, rotated per frame), one per stratum.
        rad = np.tan(lighting.shadow_softness) * np.sqrt((k9 + 0.5) / 9)
        ang = k9 * golden + theta_shadow
        l64 = lighting.key_dir[:, None]
        t1, t2 = _tangent_frames(l64)
        dirs = l64 + t1 * (rad * np.cos(ang)) + t2 * (rad * np.sin(ang))  # (3, 9)
        dirs = (dirs / np.sqrt((dirs * dirs).sum(axis=0))).astype(np.float32)
        gdl = l[0] * gn[0] + l[1] * gn[1] + l[2] * gn[2]
        cand = np.flatnonzero((gdl > -0.05) & (ndl > -0.05))  # the rest is self-shadowed anyway
        vis[:] = 0.0
        if len(cand):
            rays = np.empty((len(cand), 6), np.float32)
            sc = np.take(strata, cand)
            for k in range(3):
                rays[:, k] = np.take(origin[k], cand)
                rays[:, 3 + k] = np.take(dirs[k], sc)
            occ = _occluded(frags.scene, rays, frags.eps, np.inf, nt)
            vis[cand] = 1.0 - occ.astype(np.float32)
        vis = _box3_within(frags, vis)

    occl = np.zeros(M, np.float32)
    if ao and M and lighting.ambient_occlusion_strength > 0:
        mesh = frags.mesh
        if vertex_ao is None:
            used = np.zeros(len(mesh.F), bool)
            used[frags.fid] = True
            ut = np.flatnonzero(used)
            vmask = np.zeros(len(mesh.V), bool)
            for k in range(3):
                vmask[np.take(mesh.F_t[k], ut)] = True
            vertex_ao = _vertex_ao(mesh, lighting, frags.scene, theta_ao, np.flatnonzero(vmask), frags.vnormals, nt)
        vertex_ao = np.asarray(vertex_ao, np.float32)
        if vertex_ao.shape != (len(mesh.V),):
            raise InputError(f"vertex_ao must have one value per vertex ({len(mesh.V)}), got {vertex_ao.shape}")
        w1, w2 = frags.bary_c
        tri = mesh.F_t
        occl = ((1 - w1 - w2) * np.take(vertex_ao, np.take(tri[0], frags.fid))
                + w1 * np.take(vertex_ao, np.take(tri[1], frags.fid))
                + w2 * np.take(vertex_ao, np.take(tri[2], frags.fid))).astype(np.float32, copy=False)
    ao_term = 1.0 - np.float32(lighting.ambient_occlusion_strength) * occl

    inv_pi = np.float32(1 / np.pi)
    E = np.maximum(sh_irradiance_planar(lighting.sh, n), 0)
    key = lighting.key_rgb.astype(np.float32)
    kv = np.maximum(ndl, 0) * vis
    aw = ao_term * inv_pi
    diffuse = np.stack([E[c] * aw + kv * key[c] for c in range(3)])

    spec = np.zeros((3, M), np.float32)
    ws = frags.specular_c
    sel = np.flatnonzero(ws > 1e-3) if M else np.zeros(0, np.int64)
    if len(sel) and (lighting.spec_strength > 0 or lighting.env_spec_strength > 0):
        ns = np.take(n, sel, axis=1)
        v = -np.take(frags.view_c, sel, axis=1)  # toward the camera
        h = l[:, None] + v
        h /= np.maximum(np.sqrt((h * h).sum(axis=0)), 1e-12)
        ndh = np.maximum((ns * h).sum(axis=0), 0)
        ndl_s = np.take(ndl, sel)
        # (n·h)^p only where it can matter (> 1e-4): the power is the costly part.
        blinn = np.zeros(len(sel), np.float32)
        p = np.float32(lighting.spec_power)
        live = np.flatnonzero((ndl_s > 0) & (ndh > np.float32(1e-4) ** (1 / p)))
        if len(live):
            blinn[live] = np.exp(p * np.log(np.take(ndh, live)))
        blinn *= np.float32(lighting.spec_strength) * np.take(vis, sel)
        wsel = np.take(ws, sel)
        for c in range(3):
            spec[c, sel] = wsel * blinn * key[c]
        # Broad environment sheen, only on glossy surfaces (lips, mucosa, teeth: weight >= 0.3).
        g = np.flatnonzero(wsel >= 0.3)
        if len(g) and lighting.env_spec_strength > 0:
            ng, vg = np.take(ns, g, axis=1), np.take(v, g, axis=1)
            ndv = (ng * vg).sum(axis=0)
            refl = 2 * ndv * ng - vg
            env = np.maximum(sh_irradiance_planar(lighting.sh, refl), 0)
            # Schlick-like rise toward grazing angles keeps the sheen on the lip edges.
            fres = 0.3 + 0.7 * (1 - np.clip(ndv, 0, 1)) ** 5
            sg = np.take(sel, g)
            envw = (np.float32(lighting.env_spec_strength) * inv_pi * np.take(wsel, g) * fres
                    * np.take(ao_term, sg))
            for c in range(3):
                spec[c, sg] += envw * env[c]
    if interior_falloff and M:
        if not (np.isfinite(interior_falloff) and interior_falloff > 0):
            raise InputError(f"interior_falloff must be a positive length in cm, got {interior_falloff}")
        lab = frags.labels_c
        inside = np.flatnonzero(np.isin(lab, INTERIOR_LABELS))
        lips = np.isin(lab, LIP_LABELS)
        if len(inside) and lips.any():
            z_lips = float(np.median(frags.depth_c[lips]))
            dark = np.exp(-np.maximum(np.take(frags.depth_c, inside) - z_lips, 0) / np.float32(interior_falloff))
            diffuse[:, inside] *= dark
            spec[:, inside] *= dark
    return {"diffuse": diffuse.astype(np.float32, copy=False), "specular": spec, "visibility": vis,
            "occlusion": occl}


def _albedo(frags: Fragments, albedo_tex: np.ndarray, label_albedo) -> np.ndarray:
    """(3, M) float32 per-hit albedo."""
    tex = np.asarray(albedo_tex)
    if tex.ndim != 3 or tex.shape[2] != 3 or min(tex.shape[:2]) < 1:
        raise InputError(f"albedo texture must be (Ht, Wt, 3) linear RGB, got shape {tex.shape}")
    a = sample_texture(tex, frags.uv_c.T) if frags.count else np.zeros((0, 3), np.float32)
    a = np.ascontiguousarray(a.T)
    if label_albedo:
        for lab, rgb in label_albedo.items():
            rgb = np.asarray(rgb, np.float32).reshape(-1)
            if int(lab) not in LABEL_NAMES or rgb.size != 3 or not np.all(np.isfinite(rgb)):
                raise InputError(f"label_albedo: entry {lab!r}: {rgb.tolist()} must map a label of LABELS "
                                 f"to 3 linear RGB values")
            sel = np.flatnonzero(frags.labels_c == int(lab))
            if len(sel):
                a[:, sel] = rgb[:, None]
    return a


_SRGB_LUT_SIZE = 16384
_SRGB_LUT = None


def linear_to_srgb8(img: np.ndarray) -> np.ndarray:
    """Linear [0, 1] float → sRGB uint8 (table lookup, 2^14 linear steps: exact to 1 code value)."""
    global _SRGB_LUT
    if _SRGB_LUT is None:
        x = np.arange(_SRGB_LUT_SIZE) / (_SRGB_LUT_SIZE - 1)
        s = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
        _SRGB_LUT = np.clip(np.round(s * 255), 0, 255).astype(np.uint8)
    # In-place float32 passes and a uint16 index: ~7x faster than the obvious clip/astype(int) chain.
    tmp = np.multiply(np.asarray(img, np.float32), np.float32(_SRGB_LUT_SIZE - 1))
    tmp += np.float32(0.5)
    np.clip(tmp, 0, _SRGB_LUT_SIZE - 1, out=tmp)
    return np.take(_SRGB_LUT, tmp.astype(np.uint16))


def srgb8_to_linear(img: np.ndarray) -> np.ndarray:
    """sRGB uint8 → linear float32 in [0, 1]."""
    s = np.asarray(img, np.float32) / 255.0
    return np.where(s <= 0.04045, s / 12.92, ((s + 0.055) / 1.055) ** 2.4).astype(np.float32)


def background_image(lighting: Lighting, width: int, height: int, rng: np.random.Generator) -> np.ndarray:
    """(H, W, 3) float32 linear background: the lighting's colour, a soft vertical falloff and, when
    ``lighting.background_variation > 0``, low-frequency clutter (outdoor scenes). Smooth, so it is
    computed at 1/8 resolution and upsampled."""
    h, w = max(2, -(-height // 8)), max(2, -(-width // 8))
    ramp = np.linspace(1.08, 0.92, h, dtype=np.float32)[:, None, None]
    small = np.ascontiguousarray(np.broadcast_to(ramp * lighting.background_rgb.astype(np.float32), (h, w, 3)))
    var = lighting.background_variation
    if var > 0:
        n1 = lowfreq_noise((h, w), rng, max(h, w) / 5)[..., None]
        n2 = lowfreq_noise((h, w), rng, max(h, w) / 12)[..., None]
        tint = np.float32([0.5, -0.1, -0.4])  # mild warm/cool shifts: clutter, not confetti
        small *= np.clip(1 + var * n1 + (0.5 * var) * n2 * tint, 0.05, 3.0)
    return cv2.resize(small, (width, height), interpolation=cv2.INTER_LINEAR)


def compose(frags: Fragments, albedo: np.ndarray, terms: dict[str, np.ndarray], lighting: Lighting, *,
            rng: np.random.Generator, noise_sigma: float = 0.0, shot_scale: float | None = None,
            blur_sigma: float = 0.0, background=None, linear: bool = False) -> np.ndarray:
    """Combine per-hit albedo (3, M) and :func:`light_terms` into the final image: (H, W, 3) uint8 sRGB,
    or with ``linear`` the float32 linear image after exposure and blur, before noise."""
    from liplab.synth.rig import sensor_noise

    for nm, val in (("noise_sigma", noise_sigma), ("blur_sigma", blur_sigma),
                    ("shot_scale", 0.0 if shot_scale is None else shot_scale)):
        if not (np.isfinite(val) and 0 <= val <= 50):
            raise InputError(f"shade: {nm} = {val} must be in [0, 50]")
    W, H = frags.width, frags.height
    if background is None:
        img = background_image(lighting, W, H, rng)
    else:
        bg = np.asarray(background, np.float32)
        if bg.shape not in ((3,), (H, W, 3)) or not np.all(np.isfinite(bg)) or bg.min() < 0:
            raise InputError(f"shade: background must be (3,) or ({H}, {W}, 3) non-negative linear RGB, "
                             f"got {bg.shape}")
        img = np.array(np.broadcast_to(bg, (H, W, 3)), dtype=np.float32)
    flat = img.reshape(-1, 3)
    if frags.count:
        ex = np.float32(lighting.exposure)
        diff, spec = terms["diffuse"], terms["specular"]
        for c in range(3):  # strided per-channel scatter: far cheaper than assigning (M, 3) rows
            flat[:, c][frags.pix] = (albedo[c] * diff[c] + spec[c]) * ex
    if blur_sigma > 0:
        # Only the rendered box (plus the kernel's reach) can change: the background is already smooth.
        m = int(np.ceil(4 * blur_sigma)) + 1
        x0, y0, x1, y1 = frags.roi
        xa, ya, xb, yb = max(x0 - m, 0), max(y0 - m, 0), min(x1 + m, W), min(y1 + m, H)
        if frags.count == 0 or background is not None:
            xa, ya, xb, yb = 0, 0, W, H
        img[ya:yb, xa:xb] = cv2.GaussianBlur(img[ya:yb, xa:xb], (0, 0), float(blur_sigma),
                                             borderType=cv2.BORDER_REFLECT)
    if linear:
        return img
    if noise_sigma > 0 or (shot_scale or 0) > 0:
        shot = 0.5 * noise_sigma if shot_scale is None else shot_scale
        img = sensor_noise(img, rng, read_sigma=noise_sigma, shot_scale=shot)
    return linear_to_srgb8(img)


def shade(frags: Fragments, mesh: RenderMesh, albedo_tex: np.ndarray, lighting: Lighting,
          camera: PinholeCamera | None = None, *, label_albedo: dict | None = None, shadows: bool = True,
          ao: bool = True, rng: np.random.Generator | None = None, noise_sigma: float = 0.0,
          shot_scale: float | None = None, blur_sigma: float = 0.0, background=None,
          vertex_ao: np.ndarray | None = None, interior_falloff: float | None = 1.0) -> np.ndarray:
    """Shade rasterized fragments into an (H, W, 3) uint8 sRGB image.

    Args:
        frags: from :func:`rasterize` of the same ``mesh``.
        mesh: the mesh (kept in the signature for symmetry; fragments already carry its attributes).
        albedo_tex: (Ht, Wt, 3) float linear RGB texture, looked up bilinearly at the fragments' UVs.
        lighting: a :class:`Lighting`.
        camera: unused (fragments carry the view rays); accepted for API symmetry.
        label_albedo: {label: (r, g, b)} constant linear albedo overriding the texture on those labels
            (e.g. :data:`DEFAULT_LABEL_ALBEDO` for interior, teeth and tongue).
        shadows: soft key-light shadows (shadow rays); ``ao``: ambient occlusion (AO rays).
        rng: random generator (sampling-pattern rotation, background clutter, noise); default seed 0.
        noise_sigma: read-noise σ in linear units (0 = no noise); ``shot_scale``: shot-noise variance per
            unit signal (default ``noise_sigma / 2``); see :func:`liplab.synth.rig.sensor_noise`.
        blur_sigma: Gaussian optics blur in pixels, applied in linear light before noise.
        background: None (from the lighting), (3,) or (H, W, 3) linear RGB.
        vertex_ao: optional per-vertex occlusion from :func:`vertex_ambient_occlusion` (share it between
            the views of one frame); ``interior_falloff``: see :func:`light_terms`.
    """
    del mesh, camera
    rng = np.random.default_rng(0) if rng is None else rng
    terms = light_terms(frags, lighting, shadows=shadows, ao=ao, rng=rng, vertex_ao=vertex_ao,
                        interior_falloff=interior_falloff)
    alb = _albedo(frags, albedo_tex, label_albedo)
    return compose(frags, alb, terms, lighting, rng=rng, noise_sigma=noise_sigma, shot_scale=shot_scale,
                   blur_sigma=blur_sigma, background=background)


@dataclass
class RenderResult:
    """One rendered view: ``image`` (H, W, 3) uint8 sRGB, ``labels`` (H, W) uint8, ``depth`` (H, W) float32
    cm (inf on background), the ``fragments``, and ``clean`` (the same frame rendered with the clean
    albedo — same light, same noise — or None)."""

    image: np.ndarray
    labels: np.ndarray
    depth: np.ndarray
    fragments: Fragments
    clean: np.ndarray | None = None


def render(mesh: RenderMesh, albedo_tex: np.ndarray, camera: PinholeCamera, lighting: Lighting, *,
           roi=None, clean_albedo_tex: np.ndarray | None = None, label_albedo: dict | None = None,
           shadows: bool = True, ao: bool = True, rng: np.random.Generator | None = None,
           noise_sigma: float = 0.0, shot_scale: float | None = None, blur_sigma: float = 0.0,
           background=None, scene=None, vertex_ao: np.ndarray | None = None,
           interior_falloff: float | None = 1.0) -> RenderResult:
    """Rasterize and shade one view (see :func:`rasterize` and :func:`shade` for the arguments).

    With ``clean_albedo_tex`` (e.g. the un-tattooed texture) the frame is shaded a second time from
    the same fragments, lighting terms and noise realization: ``result.clean`` differs from
    ``result.image`` only where the albedos differ (hidden ground truth for tattoo inpainting).
    ``scene`` (:func:`build_scene` of ``mesh``) and ``vertex_ao`` (:func:`vertex_ambient_occlusion`)
    let several views of one frame share the BVH build and the occlusion rays.
    """
    rng = np.random.default_rng(0) if rng is None else rng
    frags = rasterize(mesh, camera, roi=roi, scene=scene)
    terms = light_terms(frags, lighting, shadows=shadows, ao=ao, rng=rng, vertex_ao=vertex_ao,
                        interior_falloff=interior_falloff)
    kw = dict(noise_sigma=noise_sigma, shot_scale=shot_scale, blur_sigma=blur_sigma, background=background)
    state = rng.bit_generator.state
    image = compose(frags, _albedo(frags, albedo_tex, label_albedo), terms, lighting, rng=rng, **kw)
    clean = None
    if clean_albedo_tex is not None:
        after = rng.bit_generator.state
        rng.bit_generator.state = state
        clean = compose(frags, _albedo(frags, clean_albedo_tex, label_albedo), terms, lighting, rng=rng, **kw)
        rng.bit_generator.state = after
    return RenderResult(image=image, labels=frags.labels, depth=frags.depth, fragments=frags, clean=clean)


# -------------------------------------------------------------------------------------------- contours
def _boundary(a: np.ndarray, b: np.ndarray, sigma: float, min_length: float, offset) -> list[np.ndarray]:
    """Sub-pixel polylines where smoothed indicator ``a`` meets smoothed indicator ``b``."""
    from skimage.measure import find_contours

    if not a.any() or not b.any():
        return []
    sa = cv2.GaussianBlur(a.astype(np.float32), (0, 0), sigma, borderType=cv2.BORDER_REPLICATE)
    sb = cv2.GaussianBlur(b.astype(np.float32), (0, 0), sigma, borderType=cv2.BORDER_REPLICATE)
    tot = sa + sb
    # Only where the two classes together dominate: away from T-junctions with a third class.
    valid = tot > 0.6
    if not valid.any():
        return []
    f = np.where(valid, sa / np.maximum(tot, 1e-6), 0.0).astype(np.float64)
    out = []
    for c in find_contours(f, 0.5, mask=valid):
        if len(c) < 2:
            continue
        seg = np.diff(c, axis=0)
        if np.sqrt((seg ** 2).sum(axis=1)).sum() < min_length:
            continue
        # (row, col) → pixel (x, y); pixel centres are at +0.5.
        out.append(np.stack([c[:, 1] + offset[0] + 0.5, c[:, 0] + offset[1] + 0.5], axis=1).astype(np.float32))
    return out


def contours_from_labels(labels: np.ndarray, *, sigma: float = 0.8, min_length: float = 4.0,
                         lip_background_is_outer: bool = False) -> dict[str, list[np.ndarray]]:
    """Sub-pixel lip contours of a label map.

    Args:
        labels: (H, W) uint8 map of :data:`LABELS` (one sample per pixel centre).
        sigma: Gaussian smoothing (px) of the class indicators before the 0.5 iso-line is traced.
        min_length: polylines shorter than this (px) are dropped.
        lip_background_is_outer: also count lip/background boundaries (profile silhouettes) as outer.
    Returns:
        ``{"outer": [...], "inner": [...]}``, lists of ordered (n, 2) float32 pixel-xy polylines
        (closed ones repeat their first point). ``outer``: lip (upper ∪ lower) against skin.
        ``inner``: lip against mouth interior/teeth/tongue, plus the upper-lip/lower-lip boundary where
        the lips touch.
    """
    lab = np.asarray(labels)
    if lab.ndim != 2:
        raise InputError(f"contours_from_labels: labels must be (H, W), got shape {lab.shape}")
    if not (np.isfinite(sigma) and sigma > 0):
        raise InputError(f"contours_from_labels: sigma must be positive, got {sigma}")
    upper = lab == LABELS["upper_lip"]
    lower = lab == LABELS["lower_lip"]
    lip = upper | lower
    result: dict[str, list[np.ndarray]] = {"outer": [], "inner": []}
    if not lip.any():
        return result
    # Work in the lip's bounding box (+ margin for the smoothing): cost independent of the image size.
    rr, cc = np.nonzero(lip)
    pad = int(np.ceil(4 * sigma)) + 2
    r0, r1 = max(rr.min() - pad, 0), min(rr.max() + pad + 1, lab.shape[0])
    c0, c1 = max(cc.min() - pad, 0), min(cc.max() + pad + 1, lab.shape[1])
    sub = lab[r0:r1, c0:c1]
    off = (c0, r0)
    lip_s, up_s, lo_s = lip[r0:r1, c0:c1], upper[r0:r1, c0:c1], lower[r0:r1, c0:c1]
    skin = sub == LABELS["skin"]
    if lip_background_is_outer:
        skin = skin | (sub == LABELS["background"])
    interior = np.isin(sub, INTERIOR_LABELS)
    result["outer"] = _boundary(lip_s, skin, sigma, min_length, off)
    result["inner"] = (_boundary(lip_s, interior, sigma, min_length, off)
                       + _boundary(up_s, lo_s, sigma, min_length, off))
    return result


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

    from liplab.synth.texture import uv_grid

    g = uv_grid(tex_size, tex_size) * (2 * half) - half
    _, tin, tup, tlo, _ = geometry(g[..., 0], g[..., 1])
    w = (tup | tlo | tin).astype(np.float32)
    w = cv2.GaussianBlur(w, (0, 0), 0.05 / (2 * half) * tex_size * 2)  # ~1 mm soft vermilion border
    return DemoMouth(mesh=mesh, lip_weight=w, half_width=a, open_cm=open_cm)
