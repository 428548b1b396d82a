"""`liplab bench render`: the synthetic world's renderer (issue 4, item 6).

Scene: :func:`liplab.bench.scenes.demo_mouth_mesh` (a 16 × 16 cm face patch with protruding lips and
a mouth pit, ~60k triangles), seen at 640 × 480 so that ~70k pixels are covered (a monocular
tracking view of a face), studio lighting, soft shadows, ambient occlusion, blur and sensor noise.

Reference, timed in the same run: the straightforward renderer one writes first with the same
Open3D ray caster — every pixel of the frame ray cast, array-of-structs numpy, brute-force soft
shadows (9 jittered shadow rays per pixel) and per-pixel ambient occlusion (4 random rays per pixel),
``standard_normal`` noise and a closed-form sRGB curve.
"""

from __future__ import annotations

import os
import threading
import time

import numpy as np

from liplab.bench import Row, Section, best_time

NAME = "render"
HELP = "rasterize + shade a 640x480 frame of a ~60k-triangle mesh vs a brute-force ray-cast renderer"


def _setup(quick: bool):
    from liplab.camera import PinholeCamera
    from liplab.render.lighting import lighting_preset
    from liplab.bench.scenes import demo_mouth_mesh
    from liplab.synth.texture import apply_tattoo, skin_lip_albedo, tattoo_pattern

    demo = demo_mouth_mesh(80 if quick else 174)
    rng = np.random.default_rng(0)
    alb = skin_lip_albedo(demo.lip_weight, (0.6, 0.42, 0.33), (0.55, 0.24, 0.22), rng)
    tat = apply_tattoo(alb, tattoo_pattern(demo.lip_weight, rng))
    cam = PinholeCamera.look_at((0, 3, 45), (0, 0, 5), fx=700, width=640, height=480, name="mono")
    return demo.mesh, alb, tat, cam, lighting_preset("studio")


def reference_render(mesh, albedo_tex, cam, lighting, rng) -> np.ndarray:
    """Straightforward full-frame ray-cast renderer (the baseline the suite compares against)."""
    import open3d as o3d

    from liplab.render.lighting import sh_irradiance
    from liplab.render.texture import sample_texture

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.V.astype(np.float32)), o3d.core.Tensor(mesh.F.astype(np.uint32)))
    o, d = cam.rays()
    rays = np.concatenate([o, d], axis=-1).reshape(-1, 6).astype(np.float32)
    ans = scene.cast_rays(o3d.core.Tensor(rays))
    t = ans["t_hit"].numpy()
    hit = np.isfinite(t)
    fid = ans["primitive_ids"].numpy()[hit].astype(np.int64)
    b = ans["primitive_uvs"].numpy()[hit]
    w = np.concatenate([1 - b.sum(1, keepdims=True), b], axis=1)           # (M, 3)
    tri = mesh.F[fid]
    fn = np.cross(mesh.V[mesh.F[:, 1]] - mesh.V[mesh.F[:, 0]], mesh.V[mesh.F[:, 2]] - mesh.V[mesh.F[:, 0]])
    vn = np.zeros_like(mesh.V)
    for k in range(3):
        np.add.at(vn, mesh.F[:, k], fn)
    vn /= np.linalg.norm(vn, axis=1, keepdims=True) + 1e-12
    n = np.einsum("mk,mkc->mc", w, vn[tri])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    pos = rays[hit, :3] + t[hit, None] * rays[hit, 3:]
    uv = np.einsum("mk,mkc->mc", w, mesh.uv[tri]) if mesh.uv.ndim == 2 else np.einsum("mk,mkc->mc", w, mesh.uv[fid])
    M = len(fid)
    # soft shadows: 9 jittered rays per pixel toward a disk light
    l = lighting.key_dir
    jit = rng.normal(size=(M, 9, 3)) * np.tan(lighting.shadow_softness) * 0.5
    dirs = l + jit
    dirs /= np.linalg.norm(dirs, axis=2, keepdims=True)
    org = np.repeat((pos + 1e-3 * n)[:, None], 9, axis=1)
    occ = scene.test_occlusions(o3d.core.Tensor(np.concatenate([org, dirs], -1).reshape(-1, 6).astype(np.float32)),
                                tnear=1e-3).numpy().reshape(M, 9)
    vis = 1 - occ.mean(1)
    # ambient occlusion: 4 random hemisphere rays per pixel
    r = rng.normal(size=(M, 4, 3))
    r /= np.linalg.norm(r, axis=2, keepdims=True)
    r *= np.sign(np.einsum("mkc,mc->mk", r, n))[..., None]
    org = np.repeat((pos + 1e-3 * n)[:, None], 4, axis=1)
    aoo = scene.test_occlusions(o3d.core.Tensor(np.concatenate([org, r], -1).reshape(-1, 6).astype(np.float32)),
                                tnear=1e-3, tfar=lighting.ao_radius).numpy().reshape(M, 4).mean(1)
    E = np.maximum(sh_irradiance(lighting.sh, n), 0) / np.pi * (1 - lighting.ambient_occlusion_strength * aoo)[:, None]
    diff = E + np.maximum(n @ l, 0)[:, None] * vis[:, None] * lighting.key_rgb
    rad = sample_texture(albedo_tex, uv) * diff * lighting.exposure
    img = np.broadcast_to(lighting.background_rgb, (cam.height * cam.width, 3)).copy()
    img[hit] = rad
    img = img.reshape(cam.height, cam.width, 3)
    img = img + rng.standard_normal(img.shape) * np.sqrt(0.002 * np.clip(img, 0, 1) + 0.004 ** 2)
    x = np.clip(img, 0, 1)
    s = np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)
    return np.round(s * 255).astype(np.uint8)


def run(quick: bool) -> Section:
    from liplab.render import build_scene, compose, contours_from_labels, light_terms, rasterize, render, vertex_ambient_occlusion
    from liplab.render.shading import _albedo
    from liplab.synth.rig import SENSORS, studio_rig

    mesh, alb, tat, cam, L = _setup(quick)
    repeat = 2 if quick else 7
    sensor = SENSORS["studio"]

    def ours():
        return render(mesh, tat, cam, L, rng=np.random.default_rng(1), **sensor)

    res = ours()
    t_ours = best_time(ours, repeat=repeat)
    t_ref = best_time(lambda: reference_render(mesh, tat, cam, L, np.random.default_rng(1)), repeat=max(2, repeat // 2))
    t_clean = best_time(lambda: render(mesh, tat, cam, L, rng=np.random.default_rng(1), clean_albedo_tex=alb,
                                       **sensor), repeat=repeat)

    # stage breakdown (build is forced by a one-ray query)
    import open3d as o3d

    import liplab.render.raster as R

    one = o3d.core.Tensor(np.array([[0, 0, 100, 0, 0, -1]], np.float32))

    def build():
        s = build_scene(mesh)
        s.cast_rays(one)
        return s

    t_build = best_time(build, repeat=repeat)

    def build1():
        s = build_scene(mesh, 1)
        s.cast_rays(one, nthreads=1)

    t_build1 = best_time(build1, repeat=repeat)
    scene = build()
    t_rast = best_time(lambda: rasterize(mesh, cam, scene=scene), repeat=repeat)
    frags = rasterize(mesh, cam, scene=scene)
    t_light = best_time(lambda: light_terms(frags, L, rng=np.random.default_rng(0)), repeat=repeat)
    terms = light_terms(frags, L, rng=np.random.default_rng(0))
    t_comp = best_time(lambda: compose(frags, _albedo(frags, tat, None), terms, L, rng=np.random.default_rng(0),
                                       **sensor), repeat=repeat)
    t_cont = best_time(lambda: contours_from_labels(res.labels), repeat=repeat)

    # Where a frame's time goes: the Open3D calls (BVH build, primary rays, shadow and AO occlusion
    # rays), timed inside the renderer itself, versus everything else (numpy). Best of `repeat` frames.
    calls = {"cast": [], "occluded": []}
    orig_cast, orig_occ = R._cast, R._occluded

    def timed(name, fn):
        def wrapper(*a, **k):
            t0 = time.perf_counter()
            out = fn(*a, **k)
            calls[name].append(time.perf_counter() - t0)
            return out
        return wrapper

    best = None
    try:
        R._cast, R._occluded = timed("cast", orig_cast), timed("occluded", orig_occ)
        for _ in range(repeat):
            for v in calls.values():
                v.clear()
            t0 = time.perf_counter()
            ours()
            total = time.perf_counter() - t0
            o3d_t = sum(calls["cast"]) + sum(calls["occluded"])   # the first cast includes the BVH build
            if best is None or total < best[0]:
                best = (total, o3d_t, calls["cast"][0], list(calls["occluded"]))
    finally:
        R._cast, R._occluded = orig_cast, orig_occ
    f_total, f_o3d, f_cast, f_occ = best

    # CPU time of a frame (all threads of the process): what a single-threaded Dask worker of the main
    # job pays per frame, and insensitive to other jobs on the machine.
    cpu = float("inf")
    for _ in range(repeat):
        c0 = time.process_time()
        ours()
        cpu = min(cpu, time.process_time() - c0)

    # Does Open3D release the GIL while it builds? A pure-Python thread records how long it was stalled.
    stamps, stop = [], threading.Event()

    def ticker():
        while not stop.is_set():
            stamps.append(time.perf_counter())

    th = threading.Thread(target=ticker, daemon=True)
    th.start()
    time.sleep(0.02)
    t0 = time.perf_counter()
    build()
    t1 = time.perf_counter()
    time.sleep(0.01)
    stop.set()
    th.join()
    st = np.array(stamps)
    inside = st[(st > t0) & (st < t1)]
    gil_gap = float(np.diff(np.concatenate([[t0], inside, [t1]])).max())
    numpy_t = f_total - f_o3d

    # one frame seen by the 11 studio cameras, sharing the BVH and the per-vertex AO
    rig = studio_rig((0.0, 0.0, 5.0), distance=60.0)

    def views():
        s = build_scene(mesh)
        vao = vertex_ambient_occlusion(mesh, L, scene=s, rng=np.random.default_rng(0))
        return [render(mesh, tat, c, L, scene=s, vertex_ao=vao, rng=np.random.default_rng(i), **sensor).image
                for i, c in enumerate(rig.values())]

    t_views = best_time(views, repeat=max(1, repeat // 3))

    T = len(mesh.F)
    hits = res.fragments.count
    ncores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    floor = f_o3d + numpy_t / ncores
    sec = Section(NAME, "Renderer (synthetic capture world)")
    sec.rows += [
        Row(f"render 640×480, {T:,} tris, {hits:,} px covered (shadows+AO+noise)", t_ours * 1e3, "ms",
            t_ref * 1e3, "≤ 60 ms", t_ours * 1e3 <= 60),
        Row("same + clean (un-tattooed) image from the same light and noise", t_clean * 1e3, "ms"),
        Row("  of which: Open3D BVH build (per frame)", t_build * 1e3, "ms"),
        Row("  of which: primary rays + fragment attributes", t_rast * 1e3, "ms"),
        Row("  of which: shadow rays, vertex AO, SH + specular", t_light * 1e3, "ms"),
        Row("  of which: albedo, blur, noise, sRGB", t_comp * 1e3, "ms"),
        Row("  inside one render call: Open3D (build + primary cast, shadow + AO occlusion casts)", f_o3d * 1e3,
            "ms"),
        Row("    of which the first cast (BVH build + primary rays)", f_cast * 1e3, "ms"),
        Row("    of which the occlusion casts (shadows, AO)", sum(f_occ) * 1e3, "ms"),
        Row("  inside one render call: everything else (numpy, OpenCV)", numpy_t * 1e3, "ms"),
        Row("  CPU time of one render call (all threads)", cpu * 1e3, "ms"),
        Row("contours_from_labels (outer + inner)", t_cont * 1e3, "ms"),
        Row("one frame in all 11 studio views (shared BVH + AO)", t_views * 1e3, "ms"),
    ]
    sec.notes += [
        "Reference: full-frame rays, AoS numpy, 9 shadow rays + 4 AO rays per pixel, same Open3D ray caster.",
        f"Floor of this design, measured: the Open3D calls of a frame take {f_o3d * 1e3:.1f} ms (the BVH build "
        f"alone {t_build * 1e3:.1f} ms with {R._nthreads()} threads, {t_build1 * 1e3:.1f} ms with 1: Open3D "
        "builds single-threaded) and hold the GIL — a pure-Python thread was stalled for "
        f"{gil_gap * 1e3:.1f} ms of a {(t1 - t0) * 1e3:.1f} ms build — so no other work of the process "
        f"overlaps them. The rest of the frame is {numpy_t * 1e3:.1f} ms of numpy/OpenCV: even split "
        f"perfectly over {ncores} cores the frame would take ≥ {floor * 1e3:.0f} ms. Open3D 0.20's "
        "RaycastingScene exposes no refit, build quality or scene flags, so the per-frame rebuild (the "
        "geometry changes every frame) is not avoidable through it; a refitting BVH needs another Embree "
        "binding, whose hits would have to be proven bitwise identical (edge ties resolve by traversal "
        "order) before the dataset could use it.",
        "Between the views of one frame the BVH is shared via `scene=`.",
        f"Timings are best-of-N wall clock on a shared {ncores}-core machine (1-minute load average {load:.2f} at "
        "the end of the suite); other jobs running at the same time inflate them.",
    ]
    return sec
