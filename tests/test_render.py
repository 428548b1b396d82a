"""Renderer: ray-cast rasterization against analytic geometry, labels, shading, determinism, contours."""

from __future__ import annotations

import numpy as np
import pytest

from liplab.camera import PinholeCamera
from liplab.errors import InputError
from liplab.render.labels import LABELS
from liplab.render.lighting import Lighting, lighting_preset
from liplab.bench.scenes import demo_mouth_mesh
from liplab.colour import linear_to_srgb8, srgb8_to_linear
from liplab.geometry.mesh import vertex_normals
from liplab.render import DEFAULT_LABEL_ALBEDO, RenderMesh, build_scene, contours_from_labels, light_terms, rasterize, render, shade, vertex_ambient_occlusion


def _square(half=10.0, z=0.0, n=1):
    """Square in the plane z (facing +Z) of (2n)^2·2 triangles, uv = (x, y) mapped to [0, 1]."""
    xs = np.linspace(-half, half, 2 * n + 1)
    X, Y = np.meshgrid(xs, xs)
    V = np.stack([X.ravel(), Y.ravel(), np.full(X.size, z)], 1)
    m = 2 * n + 1
    i, j = np.meshgrid(np.arange(m - 1), np.arange(m - 1), indexing="ij")
    a = (i * m + j).ravel()
    F = np.concatenate([np.stack([a, a + 1, a + m + 1], 1), np.stack([a, a + m + 1, a + m], 1)])
    uv = (V[:, :2] + half) / (2 * half)
    return V, F, uv


def _uv_sphere(r=5.0, n_lat=90, n_lon=180):
    lat = np.linspace(0, np.pi, n_lat)
    lon = np.linspace(0, 2 * np.pi, n_lon, endpoint=False)
    LA, LO = np.meshgrid(lat, lon, indexing="ij")
    V = r * np.stack([np.sin(LA) * np.cos(LO), np.cos(LA), np.sin(LA) * np.sin(LO)], -1).reshape(-1, 3)
    a = np.arange(n_lat - 1)[:, None] * n_lon + np.arange(n_lon)[None, :]
    b = np.arange(n_lat - 1)[:, None] * n_lon + (np.arange(n_lon)[None, :] + 1) % n_lon
    F = np.concatenate([np.stack([a, a + n_lon, b], -1).reshape(-1, 3),
                        np.stack([b, a + n_lon, b + n_lon], -1).reshape(-1, 3)])
    return V, F


def _front_camera(dist=50.0, size=(160, 120), f=300.0, eye=None, target=(0, 0, 0)):
    eye = (0.0, 0.0, dist) if eye is None else eye
    return PinholeCamera.look_at(eye, target, fx=f, width=size[0], height=size[1])


def _plane_hit(cam, pix, z=0.0):
    o, d = cam.rays(pix)
    t = (z - o[..., 2]) / d[..., 2]
    return o + t[..., None] * d


def test_rasterize_plane_depth_position_uv_bary_match_analytic():
    V, F, uv = _square(10.0)
    mesh = RenderMesh(V, F, uv=uv)
    cam = _front_camera(eye=(3.0, 2.0, 40.0), target=(0.5, -0.5, 0.0))  # oblique: depth varies per pixel
    fr = rasterize(mesh, cam)
    assert fr.count > 1000
    rows, cols = np.nonzero(fr.mask)
    pix = np.stack([cols + 0.5, rows + 0.5], 1)
    X = _plane_hit(cam, pix)
    np.testing.assert_allclose(fr.position[rows, cols], X, atol=2e-4)
    np.testing.assert_allclose(fr.depth[rows, cols], cam.world_to_camera(X)[:, 2], rtol=1e-5)
    np.testing.assert_allclose(fr.uv[rows, cols], (X[:, :2] + 10) / 20, atol=2e-5)
    # barycentrics (weights of the 2nd and 3rd vertex) reproduce the hit point
    tri = F[fr.face_id[rows, cols]]
    b = fr.bary[rows, cols].astype(np.float64)
    P = (1 - b.sum(1))[:, None] * V[tri[:, 0]] + b[:, :1] * V[tri[:, 1]] + b[:, 1:] * V[tri[:, 2]]
    np.testing.assert_allclose(P, X, atol=2e-4)
    # ... and lie inside the reported triangle, so the triangle is the right one
    assert b.min() > -1e-5 and b.sum(1).max() < 1 + 1e-5
    # normals face the camera, background is marked
    np.testing.assert_allclose(fr.normal[rows, cols], np.tile([0, 0, 1.0], (len(rows), 1)), atol=1e-6)
    assert np.all(np.isinf(fr.depth[~fr.mask])) and np.all(fr.face_id[~fr.mask] == -1)


def test_rasterize_plane_coverage_matches_projection():
    V, F, uv = _square(5.0)
    cam = _front_camera(dist=50.0, f=300.0)
    fr = rasterize(RenderMesh(V, F, uv=uv), cam)
    # square of side 10 cm at 50 cm with f = 300 covers 60 x 60 pixel centres
    assert abs(fr.count - 60 * 60) <= 2 * 60
    x0, x1 = cam.project(np.array([[-5.0, 0, 0], [5.0, 0, 0]]))[:, 0]
    cols = np.nonzero(fr.mask.any(axis=0))[0]
    assert abs(cols.min() + 0.5 - x0) <= 1.0 and abs(cols.max() + 0.5 - x1) <= 1.0


def test_per_corner_uv_equals_per_vertex_uv():
    V, F, uv = _square(6.0, n=3)
    cam = _front_camera()
    a = rasterize(RenderMesh(V, F, uv=uv), cam)
    b = rasterize(RenderMesh(V, F, uv=uv[F]), cam)
    np.testing.assert_allclose(a.uv, b.uv, atol=1e-6)


def test_rasterize_sphere_depth_normals_silhouette():
    r, dist, f = 5.0, 40.0, 400.0
    V, F = _uv_sphere(r)
    cam = _front_camera(dist=dist, size=(200, 200), f=f)
    fr = rasterize(RenderMesh(V, F), cam)
    c = fr.depth[100, 100]
    assert abs(c - (dist - r)) < 0.01  # chord error of the tessellation is ~r·(1 - cos(π/180))
    rows, cols = np.nonzero(fr.mask)
    P = fr.position[rows, cols]
    np.testing.assert_allclose(np.linalg.norm(P, axis=1), r, atol=0.01)
    cosang = np.sum(fr.normal[rows, cols] * (P / np.linalg.norm(P, axis=1, keepdims=True)), axis=1)
    assert cosang.min() > 0.995  # interpolated vertex normals ≈ radial
    # silhouette: a sphere images as a disk of radius f·r / sqrt(d² - r²)
    R_px = f * r / np.sqrt(dist ** 2 - r ** 2)
    assert abs(fr.count - np.pi * R_px ** 2) / (np.pi * R_px ** 2) < 0.01


def test_render_mesh_normals_are_radial_and_match_the_geometry_home():
    V, F = _uv_sphere(3.0, 30, 60)
    n = RenderMesh(V=V, F=F).vertex_normals_t.T  # the renderer's structure-of-arrays fast path
    np.testing.assert_allclose(n, vertex_normals(V, F), atol=2e-6)  # geometry.mesh: the one home
    n = vertex_normals(V, F)
    inner = np.abs(V[:, 1]) < 2.9  # away from the poles
    cos = np.sum(n[inner] * V[inner] / 3.0, axis=1)
    assert cos.max() < -0.999  # this sphere's triangles wind clockwise seen from outside
    n_flipped = vertex_normals(V, F[:, ::-1])
    assert np.sum(n_flipped[inner] * V[inner] / 3.0, axis=1).min() > 0.999


def test_label_map_of_two_coloured_mesh():
    V, F, uv = _square(8.0, n=4)
    cen = V[F].mean(1)
    labels = np.where(cen[:, 0] < 0, LABELS["upper_lip"], LABELS["skin"]).astype(np.uint8)
    cam = _front_camera()
    fr = rasterize(RenderMesh(V, F, uv=uv, face_labels=labels), cam)
    rows, cols = np.nonzero(fr.mask)
    X = fr.position[rows, cols]
    lab = fr.labels[rows, cols]
    assert np.all(lab[X[:, 0] < -0.01] == LABELS["upper_lip"])
    assert np.all(lab[X[:, 0] > 0.01] == LABELS["skin"])
    assert np.all(fr.labels[~fr.mask] == LABELS["background"])


def test_roi_restricts_rays_and_matches_full_render():
    V, F, uv = _square(8.0, n=2)
    mesh = RenderMesh(V, F, uv=uv)
    cam = _front_camera()
    full = rasterize(mesh, cam)
    part = rasterize(mesh, cam, roi=(60, 40, 100, 70))
    assert part.roi == (60, 40, 100, 70)
    inside = np.zeros_like(full.mask)
    inside[40:70, 60:100] = True
    assert np.array_equal(part.mask, full.mask & inside)
    np.testing.assert_array_equal(part.depth[inside], full.depth[inside])
    with pytest.raises(InputError, match="roi"):
        rasterize(mesh, cam, roi=(10, 10, 5, 20))


def test_mesh_behind_camera_renders_background():
    V, F, uv = _square(5.0, z=80.0)  # camera at z = 50 looking toward -z
    mesh = RenderMesh(V, F, uv=uv)
    cam = _front_camera()
    fr = rasterize(mesh, cam)
    assert fr.count == 0 and not fr.mask.any()
    L = lighting_preset("studio")
    img = shade(fr, mesh, np.full((4, 4, 3), 0.5, np.float32), L, cam, background=(0.2, 0.2, 0.2))
    assert img.shape == (120, 160, 3) and len(np.unique(img)) == 1


def _quiet_lighting(**kw):
    base = dict(sh=np.zeros((9, 3)), key_dir=(0, 0, 1), key_rgb=(0.5, 0.5, 0.5), shadow_softness=0.05,
                spec_strength=0.0, env_spec_strength=0.0, ambient_occlusion_strength=0.0,
                background_rgb=(0, 0, 0))
    base.update(kw)
    return Lighting(**base)


def test_lambert_shading_of_a_plane_is_albedo_times_key_cosine():
    V, F, uv = _square(10.0)
    mesh = RenderMesh(V, F, uv=uv, specular=np.zeros(len(V)))
    cam = _front_camera()
    l = np.array([0.0, 0.6, 0.8])
    L = _quiet_lighting(key_dir=l, key_rgb=(0.5, 0.4, 0.3))
    fr = rasterize(mesh, cam)
    img = shade(fr, mesh, np.full((8, 8, 3), 0.5, np.float32), L, cam, ao=False)
    expect = linear_to_srgb8(0.5 * np.array([0.5, 0.4, 0.3], np.float32) * 0.8)
    rows, cols = np.nonzero(fr.mask)
    assert np.all(np.abs(img[rows, cols].astype(int) - expect.astype(int)) <= 1)


def test_cast_shadow_of_an_occluder_and_soft_penumbra():
    # A ground plane at z = 0 and a small square floating at z = 2 between it and a frontal key light.
    Vg, Fg, uvg = _square(10.0, n=8)
    Vo, Fo, uvo = _square(2.0, z=2.0)
    V = np.concatenate([Vg, Vo])
    F = np.concatenate([Fg, Fo + len(Vg)])
    uv = np.concatenate([uvg, uvo])
    mesh = RenderMesh(V, F, uv=uv, specular=np.zeros(len(V)))
    cam = _front_camera(eye=(0.0, -30.0, 40.0), size=(200, 160), f=250)  # sees the plane under the square
    L = _quiet_lighting(key_dir=(0, 0, 1), shadow_softness=0.15)
    fr = rasterize(mesh, cam)
    terms = light_terms(fr, L, ao=False, rng=np.random.default_rng(0))
    vis = fr.image_of(terms["visibility"], fill=np.nan)
    P = fr.position
    on_ground = fr.mask & (np.abs(P[..., 2]) < 1e-3)
    r = np.maximum(np.abs(P[..., 0]), np.abs(P[..., 1]))
    umbra = on_ground & (r < 1.3)       # penumbra half-width at 2 cm height: 2·tan(0.15) ≈ 0.3 cm
    lit = on_ground & (r > 3.0)
    # the ground right under the square is hidden from the camera by the square itself; what the
    # camera sees of the umbra still has to be dark
    assert umbra.sum() > 20 and lit.sum() > 1000
    assert np.nanmax(vis[umbra]) < 0.05 and np.nanmin(vis[lit]) > 0.95
    pen = on_ground & (r > 1.9) & (r < 2.1)
    assert pen.sum() > 10 and 0.2 < np.nanmean(vis[pen]) < 0.8
    # shading honours it; without shadows the ground is uniform
    img = shade(fr, mesh, np.full((4, 4, 3), 0.5, np.float32), L, cam, ao=False)
    assert img[umbra].mean() < 0.2 * img[lit].mean()
    flat = shade(fr, mesh, np.full((4, 4, 3), 0.5, np.float32), L, cam, ao=False, shadows=False)
    assert np.ptp(flat[on_ground].astype(int)) <= 1


def test_ambient_occlusion_in_a_groove_and_none_on_a_plane():
    Vg, Fg, uvg = _square(10.0, n=8)
    mesh = RenderMesh(Vg, Fg, uv=uvg)
    L = _quiet_lighting(ambient_occlusion_strength=1.0, ao_radius=2.0)
    occ = vertex_ambient_occlusion(mesh, L, rng=np.random.default_rng(0))
    assert occ.shape == (len(Vg),) and occ.max() == 0.0
    # a box-shaped pit: its floor sees the walls
    demo = demo_mouth_mesh(80, open_cm=0.6)
    occ = vertex_ambient_occlusion(demo.mesh, L, rng=np.random.default_rng(0))
    V = demo.mesh.V
    pit = (np.abs(V[:, 0]) < 1.5) & (np.abs(V[:, 1]) < 0.3)
    far = np.hypot(V[:, 0], V[:, 1]) > 6
    assert occ[pit].mean() > 0.4 and occ[far].mean() < 0.02


def test_demo_mouth_interior_is_dark_and_lips_glossy():
    demo = demo_mouth_mesh(120)
    cam = PinholeCamera.look_at((0, 2, 40), (0, 0, 5), fx=1800, width=200, height=150)
    L = lighting_preset("studio")
    res = render(demo.mesh, np.full((16, 16, 3), 0.45, np.float32), cam, L, label_albedo=DEFAULT_LABEL_ALBEDO)
    lum = srgb8_to_linear(res.image).mean(axis=2)
    skin = lum[res.labels == LABELS["skin"]].mean()
    interior = lum[res.labels == LABELS["mouth_interior"]].mean()
    assert interior < 0.35 * skin


def test_render_is_deterministic_and_seed_dependent():
    demo = demo_mouth_mesh(90)
    cam = PinholeCamera.look_at((0, 2, 40), (0, 0, 5), fx=900, width=160, height=120)
    tex = np.random.default_rng(3).uniform(0.2, 0.8, (32, 32, 3)).astype(np.float32)
    kw = dict(noise_sigma=0.01, blur_sigma=0.6, label_albedo=DEFAULT_LABEL_ALBEDO)
    L = lighting_preset("outdoor_sun", np.random.default_rng(1))
    a = render(demo.mesh, tex, cam, L, rng=np.random.default_rng(7), **kw)
    b = render(demo.mesh, tex, cam, L, rng=np.random.default_rng(7), **kw)
    c = render(demo.mesh, tex, cam, L, rng=np.random.default_rng(8), **kw)
    assert a.image.dtype == np.uint8 and a.image.shape == (120, 160, 3)
    assert a.image.tobytes() == b.image.tobytes()
    assert a.labels.tobytes() == b.labels.tobytes() and a.depth.tobytes() == b.depth.tobytes()
    assert a.image.tobytes() != c.image.tobytes()


def test_clean_image_shares_light_and_noise():
    demo = demo_mouth_mesh(90)
    cam = PinholeCamera.look_at((0, 2, 40), (0, 0, 5), fx=1500, width=160, height=120)
    tex = np.full((64, 64, 3), 0.5, np.float32)
    inked = tex.copy()
    inked[30:34, :] = 0.05  # a band of "ink" across the middle of the uv square: v in [0.47, 0.53]
    L = lighting_preset("studio")
    res = render(demo.mesh, inked, cam, L, clean_albedo_tex=tex, rng=np.random.default_rng(0), noise_sigma=0.01)
    same = render(demo.mesh, tex, cam, L, rng=np.random.default_rng(0), noise_sigma=0.01)
    assert res.clean.tobytes() == same.image.tobytes()
    diff = np.abs(res.image.astype(int) - res.clean.astype(int)).max(axis=2)
    v = res.fragments.uv[..., 1]
    outside = res.fragments.mask & ((v < 0.45) | (v > 0.55))
    assert diff[outside].max() == 0 and diff.max() > 50


def test_shared_scene_and_vertex_ao_give_the_same_image():
    demo = demo_mouth_mesh(90)
    cam = PinholeCamera.look_at((0, 2, 40), (0, 0, 5), fx=900, width=120, height=90)
    tex = np.full((8, 8, 3), 0.5, np.float32)
    L = lighting_preset("studio")
    scene = build_scene(demo.mesh)
    vao = vertex_ambient_occlusion(demo.mesh, L, scene=scene, rng=np.random.default_rng(0))
    a = render(demo.mesh, tex, cam, L, scene=scene, vertex_ao=vao)
    b = render(demo.mesh, tex, cam, L, scene=scene, vertex_ao=vao)
    assert a.image.tobytes() == b.image.tobytes()
    c = render(demo.mesh, tex, cam, L)  # own AO (visible vertices only): close, not bitwise
    assert np.abs(a.image.astype(int) - c.image.astype(int)).mean() < 2.0


def test_srgb_round_trip():
    codes = np.arange(256)
    lin = srgb8_to_linear(codes.astype(np.uint8))
    assert np.array_equal(linear_to_srgb8(lin), codes)  # every code survives linear and back
    x = np.random.default_rng(0).uniform(0, 1, 10000).astype(np.float32)
    ref = np.where(x <= 0.0031308, 12.92 * x, 1.055 * x.astype(np.float64) ** (1 / 2.4) - 0.055) * 255
    assert np.abs(linear_to_srgb8(x).astype(float) - ref).max() <= 0.5 + 0.1
    assert linear_to_srgb8(np.array([-1.0, 2.0], np.float32)).tolist() == [0, 255]


def test_bad_inputs_are_one_line_errors():
    V, F, uv = _square(5.0)
    with pytest.raises(InputError, match="F indexes"):
        RenderMesh(V, F + 100)
    with pytest.raises(InputError, match="NaN"):
        RenderMesh(np.where(V == V.max(), np.nan, V), F)
    with pytest.raises(InputError, match="uv"):
        RenderMesh(V, F, uv=np.zeros((3, 2)))
    with pytest.raises(InputError, match="face_labels"):
        RenderMesh(V, F, face_labels=np.full(len(F), 99))
    with pytest.raises(InputError, match="specular"):
        RenderMesh(V, F, specular=np.full(len(V), 2.0))
    mesh = RenderMesh(V, F, uv=uv)
    cam = _front_camera()
    bent = PinholeCamera(cam.K, cam.R, cam.t, cam.width, cam.height, dist=[0.1, 0, 0, 0, 0])
    with pytest.raises(InputError, match="distortion"):
        rasterize(mesh, bent)
    fr = rasterize(mesh, cam)
    L = lighting_preset("studio")
    with pytest.raises(InputError, match="label_albedo"):
        shade(fr, mesh, np.zeros((4, 4, 3), np.float32), L, cam, label_albedo={42: (1, 1, 1)})
    with pytest.raises(InputError, match="albedo texture"):
        shade(fr, mesh, np.zeros((4, 4), np.float32), L, cam)
    with pytest.raises(InputError, match="noise_sigma"):
        shade(fr, mesh, np.zeros((4, 4, 3), np.float32), L, cam, noise_sigma=-1)


# ------------------------------------------------------------------------------------------ contours
def _disk_labels(H=200, W=240, c=(120.3, 97.6), r_out=60.0, r_in=35.0):
    yy, xx = np.mgrid[0:H, 0:W] + 0.5  # pixel centres
    d = np.hypot(xx - c[0], yy - c[1])
    lab = np.full((H, W), LABELS["skin"], np.uint8)
    lab[d < r_out] = LABELS["upper_lip"]
    lab[(d < r_out) & (yy > c[1])] = LABELS["lower_lip"]
    lab[d < r_in] = LABELS["mouth_interior"]
    return lab


def test_contours_of_disk_in_disk_within_half_a_pixel():
    c, r_out, r_in = (120.3, 97.6), 60.0, 35.0
    cont = contours_from_labels(_disk_labels(c=c, r_out=r_out, r_in=r_in))
    assert len(cont["outer"]) == 1
    outer = cont["outer"][0]
    assert outer.dtype == np.float32 and outer.shape[1] == 2
    e = np.abs(np.hypot(outer[:, 0] - c[0], outer[:, 1] - c[1]) - r_out)
    assert e.max() < 0.5 and e.mean() < 0.15
    assert np.allclose(outer[0], outer[-1])  # closed
    # inner: the interior circle plus the upper/lower lip boundary (two horizontal segments)
    circ = [p for p in cont["inner"] if np.ptp(p[:, 1]) > 10]
    segs = [p for p in cont["inner"] if np.ptp(p[:, 1]) <= 10]
    pts = np.concatenate(circ)
    e = np.abs(np.hypot(pts[:, 0] - c[0], pts[:, 1] - c[1]) - r_in)
    assert e.max() < 0.5 and e.mean() < 0.15
    # lip/interior boundary covers the whole circle except at the two lip junctions
    assert len(pts) > 0.8 * 2 * np.pi * r_in
    assert len(segs) == 2
    for s in segs:
        assert np.abs(s[:, 1] - c[1]).max() < 0.5  # the lips meet at y = c_y
        assert np.ptp(s[:, 0]) > 15


def test_contours_of_closed_lips_and_empty_maps():
    H, W = 120, 200
    yy, xx = np.mgrid[0:H, 0:W] + 0.5
    ell = ((xx - 100) / 70) ** 2 + ((yy - 60) / 30) ** 2 < 1
    lab = np.full((H, W), LABELS["skin"], np.uint8)
    lab[ell & (yy < 60.0)] = LABELS["upper_lip"]
    lab[ell & (yy >= 60.0)] = LABELS["lower_lip"]
    cont = contours_from_labels(lab)
    assert len(cont["outer"]) == 1
    (seam,) = cont["inner"]
    assert np.abs(seam[:, 1] - 60.0).max() < 0.5 and np.ptp(seam[:, 0]) > 120
    assert contours_from_labels(np.zeros((10, 10), np.uint8)) == {"outer": [], "inner": []}
    with pytest.raises(InputError):
        contours_from_labels(np.zeros((4, 4, 3), np.uint8))


def test_contours_of_a_rendered_mouth_follow_the_label_boundaries():
    demo = demo_mouth_mesh(120)
    cam = PinholeCamera.look_at((0, 0, 45), (0, 0, 5), fx=1400, width=240, height=160)
    fr = rasterize(demo.mesh, cam)
    cont = contours_from_labels(fr.labels)
    assert cont["outer"] and cont["inner"]
    # the outer contour sits on the vermilion border of the demo geometry: |y| ≈ gap + t(x)
    pts = np.concatenate(cont["outer"])
    X = fr.position[np.clip(pts[:, 1].astype(int), 0, 159), np.clip(pts[:, 0].astype(int), 0, 239)]
    assert np.all(np.abs(X[:, 0]) < demo.half_width * 1.1)


def test_single_triangle_mesh():
    V = np.array([[-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [0.0, 1.0, 0.0]])
    fr = rasterize(RenderMesh(V, np.array([[0, 1, 2]])), _front_camera())
    assert abs(fr.count - 2.0 * 6.0 ** 2) <= 8 and set(np.unique(fr.face_id)) == {-1, 0}  # 2 cm² at 6 px/cm
