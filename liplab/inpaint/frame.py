"""Geometry-guided inpainting of one tattooed frame (paper §3.2.1, second half).

For a frame with HQ geometry ``H_f`` and its camera (all steps vectorized over the lip pixels):

1. **Render** (:func:`prepare_frame`): ray cast ``H_f`` from the frame's camera (only the triangles
   whose projection reaches the lip region, so occlusion stays exact and the BVH small) and look up
   the reference texture at every lip pixel's UV: ``R``. ``D = frame − R`` (sRGB values) holds the
   shading change between the reference capture and this frame (pose, light: low frequency) plus
   the ink (high frequency, dark).
2. **Find the ink** (:func:`detect_ink`): in log space, the residual of ``log frame − log R`` against
   a robust shading estimate — the per-block median over ``block_cm`` blocks (0.35 cm, blind to
   marks covering less than half a block), interpolated bilinearly — gives a darkness and a
   loss-of-redness score in robust σ. Seeds are ≥ ``outlier_k`` σ darker *and* ≥ ``chroma_k`` σ
   less red (shading changes and creases darken but keep the lip's colour; dark ink does not);
   their neighbours ≥ ``rim_k`` σ darker join (hysteresis: the optics blur the mark's rim).
   Optionally an **ink map** in texture space (the tattoo is painted on the surface, so it sits at
   the same UVs in every frame; :class:`InkMap` accumulates the detections of many frames) adds the
   pixels whose UV is inked in most frames.
3. **Fill** (:func:`fill_frame`): inside the ink, ``E = R + membrane(D)`` — the membrane (Laplace)
   interpolation of the shading difference measured around each mark, i.e. Poisson-style cloning of
   the texture render, which equalizes the shading as the smoothest continuation of the difference
   from the mark's surroundings. The membrane does not cross surface discontinuities (silhouettes,
   closed lips in contact: a jump in depth or in texture coordinates). Where the texture's detail
   does not show in the frame around the mark (a highlight baked into the reference that moved, a
   lip seen under a very different angle) the fill leans toward the plain membrane of the frame
   (:func:`detail_match`, a local least-squares gain). Ink on a discontinuity band (mixed pixels)
   is filled along the band itself.
4. **Composite**: ``alpha = feather(lip region) · ink`` (``gate``), so un-inked lip pixels keep
   their own, correct, colour and noise. ``gate=False`` is the paper's literal composite: the whole
   lip region replaced by ``R + lowpass(D)``, the low-pass a normalized Gaussian
   (σ = ``shading_sigma_cm`` on the lips) over the pixels not flagged as ink, the mixed pixels kept.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np

from liplab.colour import linear_to_srgb, srgb8_table
from liplab.errors import InputError
from liplab.inpaint.texture import (LipTexture, atlas_for, occlusion_edges, push_pull, reference_samples, splat,
                                    uv_pixel_scale)


@dataclass(frozen=True)
class InpaintParams:
    """Tuning of the inpainting (defaults measured on the synthetic world, see reports/front_end.md).

    Attributes:
        gate: composite only over the detected ink (default); False replaces the whole lip region.
        outlier_k, chroma_k, rim_k: ink thresholds in robust σ (seed darkness, seed loss of redness,
            rim darkness).
        block_cm: block size of the robust shading estimate used for detection (cm on the lips).
        iterations: alternations of shading estimate and ink detection.
        prior_level, prior_k: a pixel whose UV is inked in more than ``prior_level`` of the frames
            (ink map) is ink when it is also ``prior_k`` σ darker than the shading estimate.
        detail_gain: weight of the texture's detail in the fill (0: plain membrane of the frame).
        detail_window_cm: window of the local gain of the texture's detail (:func:`detail_match`;
            0 turns it off).
        band_fill: fill ink on discontinuity bands along the band.
        feather_px: ramp of the composite mask from the lip region's boundary (pixels).
        shading_sigma_cm: σ of the Gaussian shading low-pass of the ``gate=False`` composite.
        texture_density: reference texels per image pixel on the best-viewed lip triangles.
        edge_tol_cm, uv_tol_texels: depth / texture-coordinate jump between neighbouring pixels that
            marks a surface discontinuity.
    """

    gate: bool = True
    outlier_k: float = 3.0
    chroma_k: float = 2.5
    rim_k: float = 1.5
    block_cm: float = 0.35
    iterations: int = 2
    prior_level: float = 0.5
    prior_k: float = 0.0
    detail_gain: float = 1.0
    detail_window_cm: float = 0.4
    band_fill: bool = True
    feather_px: float = 1.5
    shading_sigma_cm: float = 0.12
    texture_density: float = 1.0
    edge_tol_cm: float = 0.25
    uv_tol_texels: float = 4.0

    def __post_init__(self):
        for nm in ("outlier_k", "block_cm", "shading_sigma_cm", "texture_density", "edge_tol_cm", "uv_tol_texels"):
            v = getattr(self, nm)
            if not (np.isfinite(v) and v > 0):
                raise InputError(f"inpaint: {nm} must be positive, got {v}")
        for nm in ("chroma_k", "rim_k", "feather_px"):
            v = getattr(self, nm)
            if not (np.isfinite(v) and v >= 0):
                raise InputError(f"inpaint: {nm} must be >= 0, got {v}")
        if not (0 <= self.detail_gain <= 1 and 0 < self.prior_level < 1 and np.isfinite(self.prior_k)):
            raise InputError("inpaint: detail_gain must be in [0, 1] and prior_level in (0, 1)")
        if int(self.iterations) != self.iterations or self.iterations < 1:
            raise InputError(f"inpaint: iterations must be a positive integer, got {self.iterations}")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class FrameResult:
    """``image`` (H, W, 3) uint8 inpainted frame; ``alpha`` (H, W) float32 composite weights;
    ``render`` (H, W, 3) uint8: the fill ``E`` on the lip pixels, the frame elsewhere; ``lip`` (H, W)
    bool lip-region pixels; ``ink`` (H, W) float32 soft ink mask."""

    image: np.ndarray
    alpha: np.ndarray
    render: np.ndarray
    lip: np.ndarray
    ink: np.ndarray


# ------------------------------------------------------------------------------------ helpers
_LIN = srgb8_table(np.float64)      # sRGB code value -> linear (decoded in float64)
_LOG_LIN = np.log(np.maximum(_LIN, 1e-2)).astype(np.float32)


def _check_image(image: np.ndarray, camera, what: str) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise InputError(f"{what}: expected an RGB uint8 image, got {img.dtype} {img.shape}")
    if img.shape[:2] != (camera.height, camera.width):
        raise InputError(f"{what}: image is {img.shape[1]}x{img.shape[0]} but camera {camera.name} is "
                         f"{camera.width}x{camera.height}")
    return img


def lip_face_mask(faces: np.ndarray, lip_vertices: np.ndarray) -> np.ndarray:
    """(T,) bool: triangles whose three vertices are lip vertices (``lip_vertices`` (V,) bool)."""
    lip_vertices = np.asarray(lip_vertices)
    faces = np.asarray(faces)
    if lip_vertices.ndim != 1 or lip_vertices.dtype != bool or len(lip_vertices) <= faces.max():
        raise InputError(f"lip vertex mask must be a (V,) bool array covering the mesh's "
                         f"{int(faces.max()) + 1} vertices, got {lip_vertices.dtype} {lip_vertices.shape}")
    m = lip_vertices[faces].all(axis=1)
    if not m.any():
        raise InputError("the lip vertex mask selects no triangle")
    return m


@dataclass(frozen=True)
class LipMesh:
    """Topology shared by the reference capture and every frame: faces (T, 3) int64, per-corner UVs
    (T, 3, 2), the lip triangles (T,) bool and their vertices (n,)."""

    faces: np.ndarray
    uv: np.ndarray
    lip_faces: np.ndarray
    lip_vids: np.ndarray
    n_vertices: int

    @classmethod
    def build(cls, faces, uv, lip_vertices) -> "LipMesh":
        faces = np.asarray(faces)
        if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0 or not np.issubdtype(faces.dtype, np.integer):
            raise InputError(f"mesh faces must be a (T, 3) integer array, got {faces.dtype} {faces.shape}")
        faces = faces.astype(np.int64)
        uv = np.asarray(uv, np.float32)
        if uv.ndim == 2 and uv.shape[1] == 2 and len(uv) > faces.max():
            uv = uv[faces]
        if uv.shape != (len(faces), 3, 2):
            raise InputError(f"mesh uv must be (T, 3, 2) per corner or (V, 2) per vertex, got {uv.shape}")
        if not np.isfinite(uv).all():
            raise InputError("mesh uv has NaN or Inf values")
        lip = lip_face_mask(faces, lip_vertices)
        return cls(faces, uv, lip, np.flatnonzero(np.asarray(lip_vertices, bool)), len(lip_vertices))


def _project(points: np.ndarray, camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixel x, y and camera depth z of (V, 3) points (wide (3, V) products: fast)."""
    P = np.asarray(points, np.float64).T
    Xc = camera.R @ P + camera.t[:, None]
    z = Xc[2]
    K = camera.K
    with np.errstate(divide="ignore", invalid="ignore"):
        x = (K[0, 0] * Xc[0] + K[0, 1] * Xc[1]) / z + K[0, 2]
        y = K[1, 1] * Xc[1] / z + K[1, 2]
    return x, y, z


def _rasterize_lips(points: np.ndarray, mesh: LipMesh, camera, margin: int = 2):
    """Ray cast the triangles that can reach the lip region's pixel box.

    Returns (fragments, lip flag per hit (M,), roi (x0, y0, x1, y1), lip depth median cm); the
    fragments and flags are None when the lip region projects outside the image.
    """
    from liplab.render import RenderMesh, rasterize

    points = np.asarray(points, np.float64)
    if points.shape != (mesh.n_vertices, 3):
        raise InputError(f"mesh points must be ({mesh.n_vertices}, 3), got {points.shape}")
    if not np.isfinite(points).all():
        raise InputError("mesh has NaN or Inf vertices")
    x, y, z = _project(points, camera)
    zl = z[mesh.lip_vids]
    if np.any(zl <= 1e-6):
        raise InputError(f"camera {camera.name}: the lip region is (partly) behind the camera")
    xl, yl = x[mesh.lip_vids], y[mesh.lip_vids]
    x0 = max(int(np.floor(xl.min())) - margin, 0)
    y0 = max(int(np.floor(yl.min())) - margin, 0)
    x1 = min(int(np.ceil(xl.max())) + margin, camera.width)
    y1 = min(int(np.ceil(yl.max())) + margin, camera.height)
    if x1 <= x0 or y1 <= y0:
        return None, None, (x0, y0, max(x0, x1), max(y0, y1)), float(np.median(zl))   # lips out of view
    # A triangle can occlude the box only if its projected bounding box overlaps it (or it crosses the
    # camera plane): ray casting just those keeps occlusion exact and the BVH small.
    F = mesh.faces
    fx = [x[F[:, c]] for c in range(3)]
    fy = [y[F[:, c]] for c in range(3)]
    behind = (z[F[:, 0]] <= 1e-6) | (z[F[:, 1]] <= 1e-6) | (z[F[:, 2]] <= 1e-6)
    with np.errstate(invalid="ignore"):
        near = behind | ((np.maximum(np.maximum(fx[0], fx[1]), fx[2]) >= x0)
                         & (np.minimum(np.minimum(fx[0], fx[1]), fx[2]) <= x1)
                         & (np.maximum(np.maximum(fy[0], fy[1]), fy[2]) >= y0)
                         & (np.minimum(np.minimum(fy[0], fy[1]), fy[2]) <= y1))
    sel = np.flatnonzero(near)
    used = np.zeros(len(points), bool)
    used[F[sel].ravel()] = True
    vids = np.flatnonzero(used)
    remap = np.empty(len(points), np.int64)
    remap[vids] = np.arange(len(vids))
    sub = RenderMesh(V=points[vids], F=remap[F[sel]], uv=mesh.uv[sel])
    frags = rasterize(sub, camera, roi=(x0, y0, x1, y1))
    on_lip = np.take(mesh.lip_faces[sel], frags.fid)
    return frags, on_lip, (x0, y0, x1, y1), float(np.median(zl))


# ------------------------------------------------------------------------------------ reference texture
def build_reference_texture(image: np.ndarray, points: np.ndarray, faces: np.ndarray, uv: np.ndarray,
                            lip_vertices: np.ndarray, camera, params: InpaintParams | None = None) -> LipTexture:
    """Un-tattooed lip texture from the reference capture (its image, HQ mesh and camera).

    The camera's lip pixels become samples weighted by ``cos²`` of the viewing angle (0 next to a
    silhouette or a UV jump, where the optics mix two surfaces), splatted bilinearly into an atlas
    over the lip triangles' UV box, sized so that one texel ≈ one image pixel on the best-viewed
    triangles (``texture_density``); unobserved texels are filled by push-pull.

    Args:
        image: (H, W, 3) uint8 sRGB reference frame of ``camera``.
        points: (V, 3) reference HQ mesh, cm, world; faces (T, 3); uv (T, 3, 2) per corner or (V, 2).
        lip_vertices: (V,) bool, the lip region (vermilion, visible mucosa and a skin margin).
        camera: the reference frame's :class:`~liplab.camera.PinholeCamera`.
    Returns:
        :class:`~liplab.inpaint.texture.LipTexture` in linear RGB.
    """
    params = params or InpaintParams()
    img = _check_image(image, camera, "reference capture")
    mesh = LipMesh.build(faces, uv, lip_vertices)
    x, y, _ = _project(points, camera)
    pix = np.stack([x, y], axis=-1)[mesh.faces[mesh.lip_faces]]
    su, sv = uv_pixel_scale(pix, mesh.uv[mesh.lip_faces])
    atlas = atlas_for(mesh.uv[mesh.lip_faces], su, sv, density=params.texture_density)
    frags, on_lip, _, _ = _rasterize_lips(points, mesh, camera)
    if frags is None:
        raise InputError(f"reference capture: the lips project outside the image of camera {camera.name}")
    keep, w = reference_samples(frags, on_lip, tol_cm=params.edge_tol_cm, uv_texel=atlas.texel(frags.uv_c.T),
                                tol_texels=params.uv_tol_texels)
    if len(keep) < 16:
        raise InputError(f"reference capture: camera {camera.name} sees only {len(keep)} usable lip pixels")
    colours = _LIN[img.reshape(-1, 3)[frags.pix[keep]]]
    acc, wsum = splat(atlas, frags.uv_c[:, keep].T, colours, w)
    return LipTexture(atlas=atlas, texture=push_pull(acc, wsum), weight=wsum.astype(np.float32))


# ------------------------------------------------------------------------------------ per-frame stages
@dataclass
class FrameData:
    """A frame's lip pixels after :func:`prepare_frame` (M lip pixels, box ``roi`` of h × w).

    ``k`` flat index in the box, ``pix`` flat index in the image, ``rows``/``cols`` box coordinates,
    ``edge`` next to a surface discontinuity, ``uv`` (M, 2), ``coords`` (M, 3) texel column, row and
    depth (cm), ``R`` (M, 3) linear texture render, ``Rs``/``Fs`` (M, 3) sRGB values of render and
    frame, ``weight`` (M,) how squarely the camera sees the pixel (cos²)."""

    image: np.ndarray
    roi: tuple[int, int, int, int]
    h: int
    w: int
    k: np.ndarray
    pix: np.ndarray
    rows: np.ndarray
    cols: np.ndarray
    edge: np.ndarray
    uv: np.ndarray
    coords: np.ndarray
    R: np.ndarray
    Rs: np.ndarray
    Fs: np.ndarray
    weight: np.ndarray
    px_per_cm: float

    @property
    def count(self) -> int:
        return int(len(self.k))

    def grow(self, mask: np.ndarray) -> np.ndarray:
        """One-pixel (3×3) dilation of a per-pixel mask, within the lip pixels."""
        im = np.zeros(self.h * self.w, np.uint8)
        im[self.k] = mask
        return cv2.dilate(im.reshape(self.h, self.w), np.ones((3, 3), np.uint8)).reshape(-1)[self.k].astype(bool)


def prepare_frame(image: np.ndarray, points: np.ndarray, mesh: LipMesh, camera, texture: LipTexture,
                  params: InpaintParams | None = None) -> FrameData:
    """Ray cast the frame's mesh, sample the reference texture at the lip pixels (step 1)."""
    from liplab.render.texture import sample_texture

    params = params or InpaintParams()
    img = _check_image(image, camera, "frame")
    frags, on_lip, roi, zl = _rasterize_lips(points, mesh, camera)
    x0, y0, x1, y1 = roi
    h, w = max(y1 - y0, 1), max(x1 - x0, 1)
    if frags is None:             # the lips are out of view: nothing to inpaint in this frame
        e = np.zeros(0, np.int64)
        z3 = np.zeros((0, 3), np.float32)
        return FrameData(img, roi, h, w, e, e, e, e, np.zeros(0, bool), np.zeros((0, 2), np.float32), z3, z3, z3,
                         z3, np.zeros(0, np.float32), float(camera.K[1, 1]) / max(zl, 1e-6))
    hit = np.flatnonzero(on_lip)
    tc_all, tr_all = texture.atlas.texel(frags.uv_c.T)
    edge = occlusion_edges(frags, tol_cm=params.edge_tol_cm, uv_texel=(tc_all, tr_all),
                           tol_texels=params.uv_tol_texels)[hit]
    rows = (frags.rows[hit] - y0).astype(np.int64)
    cols = (frags.cols[hit] - x0).astype(np.int64)
    uv = np.ascontiguousarray(frags.uv_c[:, hit].T)
    R = sample_texture(texture.texture, texture.atlas.to_unit(uv))
    Rs = linear_to_srgb(np.asarray(R, np.float32))  # encoded in float32 arithmetic
    pix = frags.pix[hit]
    cosv = np.clip(-(frags.geo_normal_c[:, hit] * frags.view_c[:, hit]).sum(axis=0), 0.0, 1.0) ** 2
    return FrameData(image=img, roi=roi, h=h, w=w, k=rows * w + cols, pix=pix, rows=rows, cols=cols, edge=edge,
                     uv=uv, coords=np.stack([tc_all[hit], tr_all[hit], frags.depth_c[hit]], axis=1),
                     R=R, Rs=Rs, Fs=img.reshape(-1, 3)[pix].astype(np.float32) * np.float32(1 / 255),
                     weight=cosv.astype(np.float32), px_per_cm=float(camera.K[1, 1]) / max(zl, 1e-6))


def detect_ink(fd: FrameData, params: InpaintParams | None = None, texture: LipTexture | None = None,
               ink_map: np.ndarray | None = None) -> np.ndarray:
    """(M,) float32 soft ink mask of the lip pixels (step 2); ``ink_map`` (atlas-shaped, fraction of
    frames inked per texel, see :class:`InkMap`) needs the ``texture`` for its atlas."""
    params = params or InpaintParams()
    M = fd.count
    if M == 0:
        return np.zeros(0, np.float32)
    Fl = _LOG_LIN[fd.image.reshape(-1, 3)[fd.pix]]
    Dl = Fl - np.log(np.maximum(fd.R, 1e-2))
    feats = np.stack([Dl.mean(axis=1), Dl[:, 0] - Dl[:, 2]], axis=1)   # log luminance, log(R/B)
    block = max(2, int(round(params.block_cm * fd.px_per_cm)))
    usable = ~fd.edge
    ink_d = np.zeros(M, bool)
    for _ in range(params.iterations):
        good = usable & ~ink_d
        if not good.any():
            good = np.ones(M, bool)
        res = feats - block_quantile(fd.rows, fd.cols, feats, good, block, 0.5)
        med = np.median(res[good], axis=0)
        scale = np.maximum(np.median(np.abs(res[good] - med), axis=0) * 1.4826, 1e-3)
        zd = (med[0] - res[:, 0]) / scale[0]                             # darker, in robust σ
        zc = (med[1] - res[:, 1]) / scale[1]                             # less red, in robust σ
        # A mixed pixel at a discontinuity is dark and off-colour by itself: it never seeds ink but
        # joins a mark that reaches it.
        seed = (zd > params.outlier_k) & (zc > params.chroma_k) & ~fd.edge
        ink = (zd > params.rim_k) & fd.grow(seed)
        ink_d = fd.grow(ink)
    soft = ink * np.clip(zd - params.rim_k, 0.0, 1.0)
    if ink_map is not None:
        if texture is None:
            raise InputError("detect_ink: an ink map needs the texture whose atlas it lives on")
        from liplab.render.texture import sample_texture

        prior = sample_texture(ink_map, texture.atlas.to_unit(fd.uv))
        soft = np.maximum(soft, ((prior > params.prior_level) & (zd > params.prior_k)).astype(np.float32))
    return soft.astype(np.float32)


def fill_frame(fd: FrameData, ink: np.ndarray, params: InpaintParams | None = None) -> FrameResult:
    """Fill the ink and composite (steps 3 and 4); see the module documentation."""
    params = params or InpaintParams()
    img = fd.image
    H, W = img.shape[:2]
    out = img.copy()
    if fd.count == 0:
        z = np.zeros((H, W), np.float32)
        return FrameResult(out, z, img.copy(), np.zeros((H, W), bool), z.copy())
    inked = ink > 0
    ink_d = fd.grow(inked)
    known = ~(ink_d | fd.edge)
    D = fd.Fs - fd.Rs
    tol = np.array([params.uv_tol_texels, params.uv_tol_texels, params.edge_tol_cm])
    both = harmonic_fill(fd.k, fd.h, fd.w, known, np.where(known[:, None], np.concatenate([D, fd.Fs], 1), 0.0),
                         fd.coords, tol)
    L, PF = both[:, :3], both[:, 3:]
    if not params.gate:
        wt = (~(ink_d | fd.edge)).astype(np.float32)
        L = _normalized_gauss(fd, D, wt, max(0.75, params.shading_sigma_cm * fd.px_per_cm))
        PF = fd.Rs + L
    g = params.detail_gain
    if params.gate and params.detail_window_cm > 0:
        g = g * detail_match(fd, known, params.detail_window_cm)[:, None]
    E = g * (fd.Rs + L) + (1.0 - g) * PF          # = membrane(F) + g · (R − membrane(R)) when gated
    band_ink = fd.edge & ink_d
    if params.gate and params.band_fill and band_ink.any():
        # Ink on a discontinuity band mixes two surfaces and a crease's own shading, which neither side
        # predicts; the band is a thin curve whose look is consistent along it: fill along the band.
        bi = np.flatnonzero(fd.edge)
        Eb = harmonic_fill(fd.k[bi], fd.h, fd.w, ~ink_d[bi], np.where(ink_d[bi, None], E[bi], fd.Fs[bi]),
                           fd.coords[bi], tol, keep_floating=True)
        E[bi[ink_d[bi]]] = Eb[ink_d[bi]]

    region = np.zeros(fd.h * fd.w, np.uint8)
    region[fd.k] = 1
    if params.feather_px > 0:
        dist = cv2.distanceTransform(np.pad(region.reshape(fd.h, fd.w), 1), cv2.DIST_L2, 3)[1:-1, 1:-1]
        alpha = np.clip((dist.reshape(-1)[fd.k] - 0.5) / params.feather_px, 0.0, 1.0)
    else:
        alpha = np.ones(fd.count, np.float32)
    alpha = alpha * (ink if params.gate else ~fd.edge)
    blended = alpha[:, None] * E + (1 - alpha[:, None]) * fd.Fs
    out.reshape(-1, 3)[fd.pix] = np.clip(np.rint(blended * 255), 0, 255).astype(np.uint8)
    render = img.copy()
    render.reshape(-1, 3)[fd.pix] = np.clip(np.rint(E * 255), 0, 255).astype(np.uint8)

    def full(v, dtype=np.float32):
        a = np.zeros(H * W, dtype)
        a[fd.pix] = v
        return a.reshape(H, W)

    return FrameResult(out, full(alpha), render, full(True, bool), full(ink))


def inpaint_frame(image: np.ndarray, points: np.ndarray, faces: np.ndarray, uv: np.ndarray,
                  lip_vertices: np.ndarray, camera, texture: LipTexture, params: InpaintParams | None = None,
                  ink_map: np.ndarray | None = None, mesh: LipMesh | None = None) -> FrameResult:
    """Inpaint the lip tattoo of one frame from its HQ geometry and the reference texture.

    Args:
        image: (H, W, 3) uint8 sRGB frame of ``camera`` (InputError if its size differs).
        points: (V, 3) the frame's HQ mesh H_f, cm, world; faces (T, 3); uv (T, 3, 2) or (V, 2).
        lip_vertices: (V,) bool lip region (as for :func:`build_reference_texture`).
        camera: the frame's camera; texture: from :func:`build_reference_texture`.
        ink_map: optional texture-space ink map (:class:`InkMap`) on the texture's atlas.
        mesh: a prebuilt :class:`LipMesh` of (faces, uv, lip_vertices) (saves their checks per frame).
    Returns:
        :class:`FrameResult`; pixels outside the lip region are the input's, bit for bit.
    """
    params = params or InpaintParams()
    mesh = mesh or LipMesh.build(faces, uv, lip_vertices)
    fd = prepare_frame(image, points, mesh, camera, texture, params)
    return fill_frame(fd, detect_ink(fd, params, texture, ink_map), params)


class InkMap:
    """Texture-space ink map: the weighted fraction of frames in which each texel was detected as ink.

    The tattoo is painted on the lips, so the same texels are inked in every frame, while the
    detector's mistakes (shading it could not explain, creases, highlights) move with pose and light:
    accumulating over a take's frames separates the two. ``add`` splats a frame's soft detection
    with its view weights (0 on discontinuities); ``map()`` is the ratio (0 where a texel was never
    seen with enough weight).
    """

    def __init__(self, texture: LipTexture, *, min_weight: float = 0.5):
        self.texture = texture
        self.min_weight = float(min_weight)
        shape = texture.weight.shape
        self.acc = np.zeros(shape + (1,))
        self.wsum = np.zeros(shape)
        self.frames = 0

    def add(self, fd: FrameData, ink: np.ndarray) -> None:
        w = fd.weight * ~fd.edge
        a, ws = splat(self.texture.atlas, fd.uv, np.asarray(ink, np.float64)[:, None], w)
        self.acc += a
        self.wsum += ws
        self.frames += 1

    def map(self) -> np.ndarray:
        m = self.acc[..., 0] / np.maximum(self.wsum, 1e-12)
        m[self.wsum < self.min_weight] = 0.0
        return m.astype(np.float32)


# ------------------------------------------------------------------------------------ numerics
def detail_match(fd: FrameData, known: np.ndarray, window_cm: float) -> np.ndarray:
    """(M,) local gain in [0, 1] of the texture render's detail in the frame, around each pixel.

    Least-squares slope of the frame's high-pass on the render's high-pass (grey values, un-inked
    pixels, Gaussian window of ``window_cm``): ~1 where the reference texture's detail shows in the
    frame, ~0 where it does not (a highlight baked into the texture that moved, a lip seen under a
    very different angle, texels the reference never saw) — there the fill is the plain membrane.
    The render's noise enters the denominator only, so the slope shrinks where the detail is noise.
    """
    wt = known.astype(np.float32)
    YF = fd.Fs.mean(axis=1, keepdims=True)
    YR = fd.Rs.mean(axis=1, keepdims=True)
    s1 = max(0.75, 0.12 * fd.px_per_cm)
    hp = np.concatenate([YF, YR], axis=1) - _normalized_gauss(fd, np.concatenate([YF, YR], axis=1), wt, s1)
    s2 = max(1.0, window_cm * fd.px_per_cm)
    m = _normalized_gauss(fd, np.stack([hp[:, 0] * hp[:, 1], hp[:, 1] ** 2], axis=1), wt, s2)
    return np.clip(m[:, 0] / (m[:, 1] + (1.0 / 255) ** 2), 0.0, 1.0).astype(np.float32)


def _normalized_gauss(fd: FrameData, values: np.ndarray, weights: np.ndarray, sigma_px: float) -> np.ndarray:
    """Normalized Gaussian convolution of per-pixel ``values`` (M, C) with ``weights`` (M,) in the box."""
    C = values.shape[1]
    num = np.zeros((fd.h * fd.w, C + 1), np.float32)
    num[fd.k, :C] = values * weights[:, None]
    num[fd.k, C] = weights
    sm = cv2.GaussianBlur(num.reshape(fd.h, fd.w, C + 1), (0, 0), float(sigma_px),
                          borderType=cv2.BORDER_CONSTANT).reshape(-1, C + 1)[fd.k]
    return sm[:, :C] / np.maximum(sm[:, C:], 1e-6)


def harmonic_fill(k: np.ndarray, h: int, w: int, known: np.ndarray, values: np.ndarray,
                  coords: np.ndarray | None = None, tol: np.ndarray | None = None,
                  keep_floating: bool = False) -> np.ndarray:
    """Membrane (Laplace) interpolation of per-pixel values into the unknown pixels of a region.

    Args:
        k: (M,) flat indices ``row · w + col`` of the region's pixels in an ``h × w`` box.
        known: (M,) bool, pixels whose value is kept; values: (M, C) (only known rows are read).
        coords, tol: optional (M, K) per-pixel coordinates and (K,) tolerances: 4-neighbours whose
            coordinates differ by more than ``tol`` in any column are not connected (texel position
            and depth: the membrane does not cross a silhouette or the contact line of closed lips).
        keep_floating: unknowns with no path to a known pixel keep their input values (default: the
            mean of the known values).
    Returns:
        (M, C) float32: known rows unchanged, unknown rows solving the discrete Laplace equation
        (Dirichlet at known pixels, free at the region boundary). Only the unknowns enter the sparse
        system (a few thousand for a frame's ink).
    """
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components
    from scipy.sparse.linalg import splu

    k = np.asarray(k, np.int64)
    known = np.asarray(known, bool)
    values = np.asarray(values, np.float64)
    out = values.copy()
    unk = np.flatnonzero(~known)
    if len(unk) == 0:
        return out.astype(np.float32)
    if not known.any():
        if not keep_floating:
            out[:] = 0.0
        return out.astype(np.float32)
    pos = np.full(h * w, -1, np.int64)
    pos[k] = np.arange(len(k))
    uidx = np.full(len(k), -1, np.int64)
    uidx[unk] = np.arange(len(unk))
    ku = k[unk]
    cu = ku % w
    n = len(unk)
    deg = np.zeros(n)
    rhs = np.zeros((n, values.shape[1]))
    has_known = np.zeros(n, bool)
    rows_, cols_ = [], []
    for off, ok in ((1, cu < w - 1), (-1, cu > 0), (w, ku + w < h * w), (-w, ku - w >= 0)):
        nb = np.where(ok, pos[np.clip(ku + off, 0, h * w - 1)], -1)
        valid = nb >= 0
        if coords is not None:
            valid &= (np.abs(coords[np.maximum(nb, 0)] - coords[unk]) <= tol).all(axis=1)
        deg += valid
        kn = valid & known[np.maximum(nb, 0)]
        rhs[kn] += values[nb[kn]]
        has_known |= kn
        un = valid & ~known[np.maximum(nb, 0)]
        rows_.append(np.flatnonzero(un))
        cols_.append(uidx[nb[un]])
    r_, c_ = np.concatenate(rows_), np.concatenate(cols_)
    A = sp.csr_matrix((np.ones(len(r_)), (r_, c_)), shape=(n, n))
    ncomp, lab = connected_components(A, directed=False)
    touches = np.bincount(lab, weights=has_known, minlength=ncomp) > 0
    floating = ~touches[lab]
    # Unknown sets with no known neighbour would make the system singular: tie them to the known mean.
    rhs[floating] += values[known].mean(axis=0)
    Luu = (sp.diags(np.maximum(deg + floating, 1e-12)) - A).tocsc()
    sol = splu(Luu, permc_spec="MMD_AT_PLUS_A").solve(np.ascontiguousarray(rhs))
    if keep_floating:
        sol[floating] = values[unk[floating]]
    out[unk] = sol
    return out.astype(np.float32)


def block_quantile(rows: np.ndarray, cols: np.ndarray, values: np.ndarray, use: np.ndarray, block: int,
                   q: float = 0.5) -> np.ndarray:
    """Robust smooth estimate of per-pixel values: the ``q``-quantile per ``block × block`` pixel block
    (over the pixels with ``use``), interpolated bilinearly between block centres.

    A median ignores marks covering less than half a block whatever their contrast, and follows a
    large region whose values all change (a moved highlight, a shadowed rolled lip): this is what
    separates small dark ink from a shading change. Empty blocks take the Gaussian-weighted average
    of their neighbours.

    Args:
        rows, cols: (M,) pixel coordinates (>= 0) in a box; values: (M, C); use: (M,) bool.
    Returns:
        (M, C) float32 estimate at every pixel (also the unused ones).
    """
    rows = np.asarray(rows, np.int64)
    cols = np.asarray(cols, np.int64)
    values = np.asarray(values, np.float32)
    M, C = values.shape
    sel = np.flatnonzero(use)
    if len(sel) == 0:
        return np.zeros((M, C), np.float32)
    b = max(1, int(block))
    nbr, nbc = int(rows.max()) // b + 1, int(cols.max()) // b + 1
    bid = (rows // b) * nbc + cols // b
    bs = bid[sel]
    counts = np.bincount(bs, minlength=nbr * nbc)
    starts = np.cumsum(counts) - counts
    have = counts > 0
    pick = starts[have] + (q * (counts[have] - 1)).astype(np.int64)
    grid = np.zeros((nbr * nbc, C), np.float32)
    for c in range(C):
        # one float sort by (block, value): the value is squeezed into [0, 0.5) below the block id
        v = values[sel, c].astype(np.float64)
        lo, span = v.min(), max(float(v.max() - v.min()), 1e-12)
        order = np.argsort(bs + 0.5 * (v - lo) / span, kind="stable")
        grid[have, c] = values[sel[order[pick]], c]
    g = grid.reshape(nbr, nbc, C)
    if not have.all():  # empty blocks: normalized Gaussian of their neighbours, widened until covered
        wgt = have.reshape(nbr, nbc).astype(np.float32)
        num, den, s = g * wgt[..., None], wgt, 1.0
        while True:
            nn = cv2.GaussianBlur(num, (0, 0), s, borderType=cv2.BORDER_CONSTANT).reshape(nbr, nbc, C)
            dd = cv2.GaussianBlur(den, (0, 0), s, borderType=cv2.BORDER_CONSTANT)
            if (dd > 1e-6).all() or s > 4 * max(nbr, nbc):
                break
            s *= 2
        g = np.where(wgt[..., None] > 0, g, nn / np.maximum(dd, 1e-12)[..., None])
    fr = (rows + 0.5) / b - 0.5
    fc = (cols + 0.5) / b - 0.5
    r0 = np.clip(np.floor(fr).astype(np.int64), 0, nbr - 1)
    c0 = np.clip(np.floor(fc).astype(np.int64), 0, nbc - 1)
    r1, c1 = np.minimum(r0 + 1, nbr - 1), np.minimum(c0 + 1, nbc - 1)
    ar = np.clip(fr - r0, 0, 1)[:, None].astype(np.float32)
    ac = np.clip(fc - c0, 0, 1)[:, None].astype(np.float32)
    return ((1 - ar) * ((1 - ac) * g[r0, c0] + ac * g[r0, c1]) + ar * ((1 - ac) * g[r1, c0] + ac * g[r1, c1]))
