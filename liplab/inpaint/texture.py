"""Lip texture in UV space from the reference capture (paper §3.2.1, first half).

The un-tattooed reference capture is projected into its own image: every pixel the camera sees
on a lip triangle becomes a sample ``(uv, colour, weight)``, splatted bilinearly into a texture
atlas that covers only the UV box of the lip region, and the texels the camera did not see (the
inside of the lips, grazing parts) are filled by push-pull in texture space.

UV convention (as :mod:`liplab.render.texture` and USD ``primvars:st``): ``u`` to the right, ``v``
up; the atlas maps the box ``[u0, u1] × [v0, v1]`` onto its ``height × width`` texels, texel
``(row, col)`` centred at ``u = u0 + (col + 0.5) / width · (u1 − u0)``,
``v = v1 − (row + 0.5) / height · (v1 − v0)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from liplab.errors import InputError

MAX_TEXTURE_SIDE = 4096


@dataclass(frozen=True)
class UVAtlas:
    """A UV box ``[u0, u1] × [v0, v1]`` rasterized as a ``height × width`` texture."""

    u0: float
    v0: float
    u1: float
    v1: float
    width: int
    height: int

    def __post_init__(self):
        if not (self.u1 > self.u0 and self.v1 > self.v0):
            raise InputError(f"UV atlas box is empty: u {self.u0}..{self.u1}, v {self.v0}..{self.v1}")
        if not (1 <= self.width <= MAX_TEXTURE_SIDE and 1 <= self.height <= MAX_TEXTURE_SIDE):
            raise InputError(f"UV atlas size {self.width}x{self.height} outside 1..{MAX_TEXTURE_SIDE}")

    def to_unit(self, uv: np.ndarray) -> np.ndarray:
        """(..., 2) mesh UVs → (..., 2) UVs of the atlas texture in [0, 1] (for ``sample_texture``)."""
        uv = np.asarray(uv, np.float32)
        out = np.empty_like(uv)
        out[..., 0] = (uv[..., 0] - self.u0) / (self.u1 - self.u0)
        out[..., 1] = (uv[..., 1] - self.v0) / (self.v1 - self.v0)
        return out

    def texel(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Continuous texel coordinates (col, row) of mesh UVs (..., 2); integers are texel centres."""
        uv = np.asarray(uv, np.float32)
        col = (uv[..., 0] - self.u0) * (self.width / (self.u1 - self.u0)) - 0.5
        row = (self.v1 - uv[..., 1]) * (self.height / (self.v1 - self.v0)) - 0.5
        return col, row

    def to_dict(self) -> dict:
        return {"u0": self.u0, "v0": self.v0, "u1": self.u1, "v1": self.v1, "width": self.width,
                "height": self.height}


@dataclass
class LipTexture:
    """The reference lip texture: ``texture`` (height, width, 3) float32 linear RGB on ``atlas``;
    ``weight`` (height, width) the splatted sample weight per texel (0 where push-pull filled it)."""

    atlas: UVAtlas
    texture: np.ndarray
    weight: np.ndarray

    @property
    def coverage(self) -> float:
        """Fraction of texels observed in the reference image (weight > 0)."""
        return float((self.weight > 0).mean())


def uv_pixel_scale(pix: np.ndarray, uv: np.ndarray, *, percentile: float = 90.0) -> tuple[float, float]:
    """Image pixels per unit of u and of v of a set of triangles (robust high percentile).

    Args:
        pix: (T, 3, 2) projected corner positions, pixels.
        uv: (T, 3, 2) corner texture coordinates.
        percentile: of the per-triangle scales; a high one keeps the best-viewed parts sharp.
    Returns:
        (pixels per u, pixels per v), both > 0.
    """
    pix = np.asarray(pix, np.float64)
    uv = np.asarray(uv, np.float64)
    # Per triangle, the affine map uv -> pixel: [p1-p0, p2-p0] = J [uv1-uv0, uv2-uv0].
    P = np.stack([pix[:, 1] - pix[:, 0], pix[:, 2] - pix[:, 0]], axis=-1)   # (T, 2, 2) columns = edges
    U = np.stack([uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]], axis=-1)
    det = U[:, 0, 0] * U[:, 1, 1] - U[:, 0, 1] * U[:, 1, 0]
    ok = np.abs(det) > 1e-12
    if not ok.any():
        raise InputError("lip triangles have degenerate texture coordinates (zero UV area)")
    P, U, det = P[ok], U[ok], det[ok]
    Uinv = np.stack([np.stack([U[:, 1, 1], -U[:, 0, 1]], -1), np.stack([-U[:, 1, 0], U[:, 0, 0]], -1)], 1)
    J = P @ (Uinv / det[:, None, None])                                     # (T, 2, 2)
    su = np.sqrt(J[:, 0, 0] ** 2 + J[:, 1, 0] ** 2)
    sv = np.sqrt(J[:, 0, 1] ** 2 + J[:, 1, 1] ** 2)
    fin = np.isfinite(su) & np.isfinite(sv)
    su_p, sv_p = float(np.percentile(su[fin], percentile)), float(np.percentile(sv[fin], percentile))
    if not (su_p > 0 and sv_p > 0):
        raise InputError("lip triangles project to zero image area: is the camera looking at the lips?")
    return su_p, sv_p


def atlas_for(uv: np.ndarray, px_per_u: float, px_per_v: float, *, density: float = 1.0,
              margin_texels: int = 2) -> UVAtlas:
    """Atlas over the UV box of corner UVs ``uv`` (T, 3, 2) with ``density`` texels per image pixel."""
    flat = np.asarray(uv, np.float64).reshape(-1, 2)
    lo, hi = flat.min(axis=0), flat.max(axis=0)
    w = max(4, int(np.ceil((hi[0] - lo[0]) * px_per_u * density)))
    h = max(4, int(np.ceil((hi[1] - lo[1]) * px_per_v * density)))
    w, h = min(w, MAX_TEXTURE_SIDE - 2 * margin_texels), min(h, MAX_TEXTURE_SIDE - 2 * margin_texels)
    du, dv = (hi[0] - lo[0]) / w, (hi[1] - lo[1]) / h
    m = margin_texels
    return UVAtlas(float(lo[0] - m * du), float(lo[1] - m * dv), float(hi[0] + m * du), float(hi[1] + m * dv),
                   w + 2 * m, h + 2 * m)


def splat(atlas: UVAtlas, uv: np.ndarray, values: np.ndarray, weights: np.ndarray | None = None
          ) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear splat of samples into the atlas: weighted sums and total weights per texel.

    Args:
        atlas: target texture layout.
        uv: (M, 2) sample texture coordinates.
        values: (M, C) sample values.
        weights: (M,) non-negative sample weights (default 1).
    Returns:
        acc (height, width, C) float64 sums of weight · value, wsum (height, width) float64 weights.
        ``acc / wsum`` is the splatted texture where ``wsum > 0``.
    """
    uv = np.asarray(uv, np.float32).reshape(-1, 2)
    values = np.asarray(values, np.float64)
    if values.ndim == 1:
        values = values[:, None]
    M, C = values.shape
    if len(uv) != M:
        raise InputError(f"splat: {len(uv)} UVs but {M} values")
    w = np.ones(M) if weights is None else np.asarray(weights, np.float64).reshape(-1)
    Wt, Ht = atlas.width, atlas.height
    col, row = atlas.texel(uv)
    c0, r0 = np.floor(col).astype(np.int64), np.floor(row).astype(np.int64)
    fc, fr = col - c0, row - r0
    idx, wts = [], []
    for dr, dc, bw in ((0, 0, (1 - fr) * (1 - fc)), (0, 1, (1 - fr) * fc), (1, 0, fr * (1 - fc)), (1, 1, fr * fc)):
        rr, cc = r0 + dr, c0 + dc
        ok = (rr >= 0) & (rr < Ht) & (cc >= 0) & (cc < Wt)
        idx.append(np.where(ok, rr * Wt + cc, 0))
        wts.append(np.where(ok, bw * w, 0.0))
    idx = np.concatenate(idx)
    wts = np.concatenate(wts)
    n = Ht * Wt
    wsum = np.bincount(idx, weights=wts, minlength=n)
    acc = np.stack([np.bincount(idx, weights=wts * np.tile(values[:, c], 4), minlength=n) for c in range(C)],
                   axis=-1)
    return acc.reshape(Ht, Wt, C), wsum.reshape(Ht, Wt)


def push_pull(acc: np.ndarray, wsum: np.ndarray, *, full_weight: float = 0.5) -> np.ndarray:
    """Fill a sparsely splatted texture by push-pull (Gortler et al. 1996), in texture space.

    Push: 2×2 sums of (weighted colour, weight) build a pyramid until one texel holds everything.
    Pull: from the coarsest level down, each texel keeps its own average with confidence
    ``min(1, w / full_weight)`` and takes the rest from the bilinear upsampling of the coarser
    level. Observed texels change little, holes get smooth colours from their surroundings.

    Args:
        acc: (H, W, C) sums of weight · value; wsum: (H, W) sums of weights (>= 0).
        full_weight: sample weight at which a texel counts as fully observed.
    Returns:
        (H, W, C) float32 filled texture. InputError when no texel has weight.
    """
    import cv2

    acc = np.asarray(acc, np.float64)
    wsum = np.asarray(wsum, np.float64)
    if wsum.max(initial=0.0) <= 0:
        raise InputError("push-pull: no texel was observed (empty texture)")
    levels = [(acc, wsum)]
    while max(levels[-1][1].shape) > 1:
        a, w = levels[-1]
        H, W = w.shape
        ph, pw = H % 2, W % 2
        if ph or pw:
            a = np.pad(a, ((0, ph), (0, pw), (0, 0)))
            w = np.pad(w, ((0, ph), (0, pw)))
        a2 = a[0::2, 0::2] + a[1::2, 0::2] + a[0::2, 1::2] + a[1::2, 1::2]
        w2 = w[0::2, 0::2] + w[1::2, 0::2] + w[0::2, 1::2] + w[1::2, 1::2]
        levels.append((a2, w2))
    a, w = levels[-1]
    col = a / np.maximum(w, 1e-300)[..., None]
    for a, w in reversed(levels[:-1]):
        H, W = w.shape
        # coarse texel k covers fine texels 2k, 2k+1: upsample with matching centres
        up = cv2.resize(col.astype(np.float32), (2 * col.shape[1], 2 * col.shape[0]),
                        interpolation=cv2.INTER_LINEAR).astype(np.float64)[:H, :W]
        if up.ndim == 2:
            up = up[..., None]
        own = a / np.maximum(w, 1e-300)[..., None]
        conf = np.clip(w / full_weight, 0.0, 1.0)[..., None]
        col = conf * own + (1 - conf) * up
    return col.astype(np.float32)


def occlusion_edges(frags, *, tol_cm: float, uv_texel: tuple[np.ndarray, np.ndarray] | None = None,
                    tol_texels: float = 4.0) -> np.ndarray:
    """(M,) bool per hit of ``frags``: a surface discontinuity next to the pixel, where optics blur
    mixes two surfaces and neither the texture nor a smooth shading estimate describe the pixel.

    A 4-neighbour pixel is background, lies more than ``tol_cm`` deeper/shallower (a silhouette), or
    (with ``uv_texel`` = per-hit continuous texel (col, row)) maps more than ``tol_texels`` away in
    texture space (two surfaces in contact, e.g. closed lips, or a UV seam).
    """
    H, W = frags.height, frags.width
    r, c = frags.rows.astype(np.int64) + 1, frags.cols.astype(np.int64) + 1
    z = np.full((H + 2, W + 2), np.inf, np.float32)
    z[r, c] = frags.depth_c
    zc = frags.depth_c
    edge = np.zeros(frags.count, bool)
    if uv_texel is not None:
        tc = np.full((H + 2, W + 2), np.nan, np.float32)
        tr = np.full((H + 2, W + 2), np.nan, np.float32)
        tc[r, c], tr[r, c] = uv_texel
        cc, rr = uv_texel
    for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)):
        nz = z[r + dr, c + dc]
        edge |= ~(np.abs(nz - zc) < tol_cm)   # inf (background) fails the test too
        if uv_texel is not None:
            jump = np.maximum(np.abs(tc[r + dr, c + dc] - cc), np.abs(tr[r + dr, c + dc] - rr))
            edge |= jump > tol_texels          # NaN (no texel) compares False: only the depth test
    return edge


def reference_samples(frags, on_lip: np.ndarray, *, tol_cm: float, uv_texel=None, tol_texels: float = 4.0):
    """Keep the hits of ``frags`` on lip faces (``on_lip`` (M,) bool per hit); weight them by how
    squarely the camera sees them.

    Returns (keep index (K,), weights (K,)): weight ``cos²θ`` (θ between view ray and surface
    normal), 0 next to surface discontinuities (:func:`occlusion_edges`), whose colours blur into the occluded surface.
    """
    cos = -(frags.geo_normal_c * frags.view_c).sum(axis=0)
    w = np.clip(cos, 0.0, 1.0) ** 2
    w[occlusion_edges(frags, tol_cm=tol_cm, uv_texel=uv_texel, tol_texels=tol_texels)] = 0.0
    keep = np.flatnonzero(on_lip & (w > 1e-3))
    return keep, w[keep]
