"""`liplab bench geometry`: correction-layer encode/decode and reconstruction (issue 3 targets).

Paper scale: V ~ 10,000 tracker vertices, T = 10,000 mask triangles. References, timed in
the same run: ``scipy.linalg.polar`` + ``scipy.spatial.transform.Rotation`` per triangle
(encode/decode), and a per-frame ``scipy.sparse.linalg.spsolve`` of the unfactorized Poisson
system assembled from the gradient operator (reconstruction).
"""

from __future__ import annotations

import time

import numpy as np

from liplab.bench import Row, Section, best_time

NAME = "geometry"
HELP = "correction layer encode/decode, factor-once reconstruction vs scipy references"


# ------------------------------------------------------------------ shared test data

def bench_problem(nx: int = 100, ny: int = 100, n_mask: int = 10_000, frames: int = 100, seed: int = 0):
    """A face-like ``nx x ny`` height-field template, a mask of ``n_mask`` triangles around the
    mouth, ``frames`` smooth in-mask deformations ``H`` and random rigid poses.

    Returns dict with V, F, mask, pin_rings, H (B, n, 3) canonical, poses (B, 4, 4).
    """
    from scipy.spatial.transform import Rotation

    from liplab.geometry.masks import erode_vertices, vertices_from_faces
    from liplab.geometry.primitives import height_field_mesh
    from liplab.geometry.rigid import to_pose_matrix

    rng = np.random.default_rng(seed)
    V, F, _ = height_field_mesh(nx, ny, (12.0, 14.0))
    c = V[F].mean(axis=1)
    # mouth-centred elliptic distance; the n_mask nearest triangles form the mask
    r = np.hypot((c[:, 0] - 6.0) / 1.2, (c[:, 1] - 4.5) / 1.0)
    mask = np.zeros(len(F), dtype=bool)
    mask[np.argsort(r, kind="stable")[:min(n_mask, len(F))]] = True
    inner = erode_vertices(F, vertices_from_faces(F, mask, len(V)), 1)
    # smooth window vanishing outside the mask interior: exactness needs H = C off the mask
    rv = np.hypot((V[:, 0] - 6.0) / 1.2, (V[:, 1] - 4.5) / 1.0)
    rmax = rv[inner].max() if inner.any() else 1.0
    win = np.clip(1.0 - rv / (0.9 * rmax), 0.0, 1.0) ** 2 * inner
    H = np.empty((frames, len(V), 3))
    for b in range(frames):
        k = rng.normal(size=(3, 3))
        ph = rng.uniform(0, 2 * np.pi, 3)
        disp = np.stack([np.sin(V[:, :2] @ k[i, :2] / 3.0 + ph[i]) for i in range(3)], axis=1) * 0.4
        H[b] = V + disp * win[:, None]
    Rs = Rotation.random(frames, random_state=seed).as_matrix()
    poses = to_pose_matrix(np.ones(frames), Rs, rng.normal(size=(frames, 3)) * 5.0)
    return {"V": V, "F": F, "mask": mask, "pin_rings": 2, "H": H, "poses": poses}


def reference_encode(G: np.ndarray) -> np.ndarray:
    """Straightforward per-triangle encode: scipy.linalg.polar + Rotation.as_rotvec."""
    from scipy.linalg import polar
    from scipy.spatial.transform import Rotation

    out = np.empty((len(G), 9))
    for i, g in enumerate(G):
        u, p = polar(g)
        if np.linalg.det(u) < 0:  # scipy returns an improper u for reflections: make it proper
            w, v = np.linalg.eigh(p)
            u = u @ v @ np.diag([-1.0, 1.0, 1.0]) @ v.T
            p = u.T @ g
        out[i, :3] = Rotation.from_matrix(u).as_rotvec()
        out[i, 3:] = p[[0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2]]
    return out


def reference_decode(y: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    out = np.empty((len(y), 3, 3))
    for i, row in enumerate(y):
        S = row[3:][[0, 1, 2, 1, 3, 4, 2, 4, 5]].reshape(3, 3)
        out[i] = Rotation.from_rotvec(row[:3]).as_matrix() @ S
    return out


def reference_reconstruct(V0, F, mask, pinned, C, layer):
    """Straightforward Poisson reconstruction of one canonical frame: assemble ``G^T M G`` and
    ``G^T M t`` from the gradient operator and full target gradients, ``spsolve`` each time."""
    import scipy.sparse as sp
    from scipy.sparse.linalg import spsolve

    from liplab.geometry.gradients import deformation_gradients
    from liplab.geometry.laplacian import face_area_weights, gradient_operator

    Gr = gradient_operator(V0, F)
    a = face_area_weights(V0, F)
    Mw = sp.diags(np.tile(a, 3))
    L = (Gr.T @ Mw @ Gr).tocsr()
    Tg = deformation_gradients(V0, C, F)               # F_C F_C0^-1
    Tg[mask] = reference_decode(layer) @ Tg[mask]      # G F_C F_C0^-1 inside the mask
    free = ~pinned
    X = np.array(C, dtype=np.float64)
    Lff = L[free][:, free].tocsc()
    Lfp = L[free][:, pinned]
    for c in range(3):
        t = np.concatenate([Tg[:, c, 0], Tg[:, c, 1], Tg[:, c, 2]])
        rhs = (Gr.T @ (Mw @ t))[free] - Lfp @ C[pinned, c]
        X[free, c] = spsolve(Lff, rhs)
    return X


# ------------------------------------------------------------------ suite

def run(quick: bool) -> Section:
    from liplab.geometry.gradients import decode, deformation_gradients, encode
    from liplab.geometry.rigid import apply_pose
    from liplab.geometry.transfer import Reconstructor

    if quick:
        P = bench_problem(40, 40, n_mask=1_500, frames=10)
        n_ref_tri, n_ref_frames, repeat = 300, 2, 2
    else:
        P = bench_problem(100, 100, n_mask=10_000, frames=100)
        n_ref_tri, n_ref_frames, repeat = 2_000, 3, 5
    V, F, mask, H, poses = P["V"], P["F"], P["mask"], P["H"], P["poses"]
    B, Tm = len(H), int(mask.sum())
    sec = Section(NAME, f"Geometry core: correction layer and reconstruction (V = {len(V):,}, "
                        f"T_mask = {Tm:,}, {B} frames)")

    # encode / decode on one frame's mask triangles
    G = deformation_gradients(V, H[0], F[mask])
    y = encode(G)
    t_enc_dec = best_time(lambda: decode(encode(G)), repeat=repeat)
    t_dec = best_time(lambda: decode(y), repeat=repeat)
    sub = slice(0, n_ref_tri)
    t_ref_enc_dec = best_time(lambda: reference_decode(reference_encode(G[sub])), repeat=1) * (Tm / n_ref_tri)
    t_ref_dec = best_time(lambda: reference_decode(y[sub]), repeat=1) * (Tm / n_ref_tri)
    sec.rows.append(Row("encode + decode (mask triangles of one frame)", Tm / t_enc_dec / 1e6, "M tri/s",
                        Tm / t_ref_enc_dec / 1e6, "≥ 2 M tri/s", Tm / t_enc_dec >= 2e6))
    sec.rows.append(Row("decode alone", Tm / t_dec / 1e6, "M tri/s", Tm / t_ref_dec / 1e6, "≥ 5 M tri/s",
                        Tm / t_dec >= 5e6))

    # reconstruction
    t0 = time.perf_counter()
    rec = Reconstructor(V, F, mask, pin_rings=P["pin_rings"])
    t_factor = time.perf_counter() - t0
    C_canon = np.broadcast_to(V, H.shape)
    layers = rec.correction_layer(C_canon, H)           # (B, Tm, 9)
    C_world = apply_pose(poses, C_canon)
    t_one = best_time(lambda: rec.reconstruct(C_world[0], layers[0], pose=poses[0]), repeat=max(repeat, 5), number=3)
    t_batch = best_time(lambda: rec.reconstruct(C_world, layers, pose=poses), repeat=repeat)
    rec32 = Reconstructor(V, F, mask, pin_rings=P["pin_rings"], precision="float32")
    t_batch32 = best_time(lambda: rec32.reconstruct(C_world, layers, pose=poses), repeat=repeat)
    t_ref_one = best_time(lambda: reference_reconstruct(V, F, mask, rec.pinned, C_canon[0], layers[0]), repeat=1,
                          number=n_ref_frames) 
    sec.rows.append(Row("one reconstruction after factorization", t_one * 1e3, "ms/frame", t_ref_one * 1e3,
                        "≤ 5 ms/frame", t_one <= 5e-3))
    sec.rows.append(Row(f"batched reconstruction of {B} frames", B / t_batch, "frames/s", 1.0 / t_ref_one,
                        "≥ 500 frames/s", B / t_batch >= 500))
    sec.rows.append(Row(f"batched reconstruction of {B} frames, precision='float32'", B / t_batch32, "frames/s",
                        1.0 / t_ref_one, "≥ 500 frames/s", B / t_batch32 >= 500))
    t_layer = best_time(lambda: rec.correction_layer(C_canon, H), repeat=max(1, repeat // 2))
    sec.rows.append(Row(f"correction layer of {B} frames (gradients + encode)", B / t_layer, "frames/s"))

    # exactness: encode against the neutral, reconstruct, pose removed and re-applied
    X = rec.reconstruct(C_world, layers, pose=poses)
    Hw = apply_pose(poses, H)
    rms = float(np.sqrt(np.mean(np.sum((X - Hw) ** 2, axis=-1))))
    X32 = rec32.reconstruct(C_world, layers, pose=poses)
    rms32 = float(np.sqrt(np.mean(np.sum((X32 - Hw) ** 2, axis=-1))))
    ref_x = reference_reconstruct(V, F, mask, rec.pinned, C_canon[0], layers[0])
    dev = float(np.abs(ref_x - rec.reconstruct(C_canon[0], layers[0])).max())
    sec.notes += [
        f"Factorization ({rec.backend}, {int(rec.free.sum()):,} free vertices, pin_rings = {rec.pin_rings}): "
        f"{t_factor * 1e3:.0f} ms, once per template and mask.",
        f"Exactness: layers encoded from {B} smooth in-mask deformations against the posed neutral and "
        f"reconstructed with pose removal/re-application: vertex RMS error {rms:.2e} cm (float32 "
        f"layer application: {rms32:.2e} cm; target ≤ 1e-5 cm); "
        f"max deviation from the spsolve reference {dev:.2e} cm.",
        f"References: per-triangle `scipy.linalg.polar` + `Rotation` timed on {n_ref_tri:,} triangles and "
        f"scaled; `spsolve` of the unfactorized system per frame (mean of {n_ref_frames}). The batched "
        "row's reference is the same per-frame spsolve.",
        "Best of several runs; the machine may be shared with other jobs, which only makes figures worse.",
    ]
    return sec
