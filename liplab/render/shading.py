"""Shading of rasterized fragments (see :mod:`liplab.render` for the model): SH environment +
key light with soft shadows, per-vertex ambient occlusion, a cheap mouth-interior proxy, exposure,
optics blur, sensor noise and sRGB (through :mod:`liplab.colour`).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from liplab.camera import PinholeCamera
from liplab.colour import linear_to_srgb8
from liplab.errors import InputError
from liplab.render.labels import INTERIOR_LABELS, LABEL_NAMES, LABELS, LIP_LABELS
from liplab.render.lighting import Lighting, sh_irradiance_planar
from liplab.render.sensor import sensor_noise
from liplab.render.raster import Fragments, RenderMesh, _nthreads, _occluded, build_scene, rasterize
from liplab.render.texture import lowfreq_noise, sample_texture

# Convenience albedos (linear RGB) for parts without a meaningful UV texture; pass as label_albedo=.
DEFAULT_LABEL_ALBEDO: dict[int, tuple[float, float, float]] = {
    LABELS["mouth_interior"]: (0.12, 0.03, 0.03),
    LABELS["teeth"]: (0.70, 0.66, 0.56),
    LABELS["tongue"]: (0.48, 0.14, 0.14),
    LABELS["eye"]: (0.55, 0.52, 0.50),
}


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
            unit signal (default ``noise_sigma / 2``); see :func:`liplab.render.sensor.sensor_noise`.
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


