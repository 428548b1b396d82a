"""Mesh validation, topology helpers, masks and the cotangent Laplacian."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from liplab.errors import InputError
from liplab.geometry import (
    boundary_loops, boundary_vertices, check_mesh, connected_components, cotangent_laplacian, dilate_vertices,
    edges, face_area_weights, face_areas, face_normals, faces_from_vertices, gradient_operator, mask_boundary,
    mass_matrix, vertex_adjacency, vertex_normals, vertices_from_faces,
)
from liplab.geometry.masks import dilate_faces, erode_vertices
from liplab.geometry.primitives import grid_mesh, height_field_mesh, sphere_patch


@pytest.fixture
def grid():
    V, F, _ = grid_mesh(5, 4, (4.0, 3.0))
    return V, F


def test_valid_meshes_pass():
    for V, F, _ in (grid_mesh(6, 5), height_field_mesh(20, 22, jitter=0.3), sphere_patch(10, 10)):
        check_mesh(V, F)
        check_mesh(np.stack([V, V + 1.0]), F)  # batched frames


@pytest.mark.parametrize("mutate,match", [
    (lambda V, F: (np.where(np.arange(len(V))[:, None] == 3, np.nan, V), F), "NaN or Inf.*vertex 3"),
    (lambda V, F: (V, np.vstack([F, [[0, 1, 99]]])), "out of range"),
    (lambda V, F: (V, np.vstack([F, [[0, 0, 1]]])), "repeat a vertex"),
    (lambda V, F: (V, F.astype(float) + 0.5), "integers"),
    (lambda V, F: (V, F[:, :2]), r"\(T, 3\)"),
    (lambda V, F: (V[:, :2], F), r"\(n, 3\)"),
    (lambda V, F: (V, np.zeros((0, 3), int)), "no faces"),
])
def test_bad_meshes_are_clear_errors(grid, mutate, match):
    V, F = mutate(*grid)
    with pytest.raises(InputError, match=match):
        check_mesh(V, F, name="test mesh")


def test_zero_area_faces_reported_with_count_and_ids(grid):
    V, F = grid
    V = V.copy()
    a, b, c = F[7]
    V[c] = 0.5 * (V[a] + V[b])  # face 7 collapses onto its edge ab
    bad = np.flatnonzero(face_areas(V, F) < 1e-12)
    assert bad.size
    with pytest.raises(InputError, match=rf"{bad.size} degenerate \(zero-area\) face\(s\).*{bad[0]}"):
        check_mesh(V, F)


def test_duplicate_nonmanifold_orientation_isolated_components(grid):
    V, F = grid
    # duplicated vertex: an unwelded copy of vertex 7 used by one face
    V2 = np.vstack([V, V[7]])
    F2 = F.copy()
    F2[F2[:, 0] == 7, 0] = len(V)
    with pytest.raises(InputError, match="duplicated"):
        check_mesh(V2, F2)
    check_mesh(V2, F2, allow_duplicates=True, check_orientation=False)
    # non-manifold edge: a third face on an interior edge
    Vn = np.vstack([V, [[1.0, 1.0, 2.0]]])
    e = edges(F)[~np.isin(edges(F), np.flatnonzero(boundary_vertices(F, len(V)))).any(axis=1)][0]
    Fn = np.vstack([F, [[e[0], e[1], len(V)]]])
    with pytest.raises(InputError, match="non-manifold"):
        check_mesh(Vn, Fn)
    # one face flipped
    Ff = F.copy()
    Ff[3] = Ff[3, ::-1]
    with pytest.raises(InputError, match="opposite orientation"):
        check_mesh(V, Ff)
    # isolated vertex: allowed by default, an error on request
    Vi = np.vstack([V, [[9.0, 9.0, 9.0]]])
    check_mesh(Vi, F)
    with pytest.raises(InputError, match="isolated"):
        check_mesh(Vi, F, allow_isolated=False)
    # two components
    V2c = np.vstack([V, V + [10.0, 0, 0]])
    F2c = np.vstack([F, F + len(V)])
    check_mesh(V2c, F2c)
    with pytest.raises(InputError, match="2 connected components"):
        check_mesh(V2c, F2c, allow_components=False)
    assert len(np.unique(connected_components(F2c, len(V2c)))) == 2


def test_normals_areas_edges_adjacency(grid):
    V, F = grid
    np.testing.assert_allclose(face_normals(V, F), np.broadcast_to([0, 0, 1.0], (len(F), 3)))
    np.testing.assert_allclose(face_areas(V, F).sum(), 12.0)
    np.testing.assert_allclose(vertex_normals(V, F), np.broadcast_to([0, 0, 1.0], V.shape))
    Vb = np.stack([V, -V])
    assert vertex_normals(Vb, F).shape == (2, len(V), 3)
    E = edges(F)
    nx, ny = 5, 4
    assert len(E) == (nx - 1) * ny + nx * (ny - 1) + (nx - 1) * (ny - 1)
    A = vertex_adjacency(F, len(V))
    assert (A != A.T).nnz == 0 and A.diagonal().sum() == 0


def test_float32_vertex_normals_fast_path():
    """The export's path: float32 arithmetic, the same bits whatever the thread count or block split, and
    the float64 normals to float32 accuracy."""
    from liplab.geometry.mesh import NormalsKernel, normals_block

    V0, F, _ = sphere_patch(40, 40)
    rng = np.random.default_rng(4)
    pts = (V0[None] * rng.uniform(0.5, 2, (150, 1, 1)) + rng.normal(0, 0.05, (150, *V0.shape))).astype(np.float32)
    one = vertex_normals(pts, F, dtype=np.float32, workers=1)
    assert one.dtype == np.float32 and one.shape == pts.shape
    assert normals_block(len(F)) < len(pts)  # several blocks
    assert np.array_equal(vertex_normals(pts, F, dtype=np.float32, workers=3), one)
    assert np.array_equal(vertex_normals(pts[37], F, dtype=np.float32), one[37])  # alone, in a block of one
    assert np.array_equal(vertex_normals(pts[5:17], F, dtype=np.float32, workers=2), one[5:17])
    np.testing.assert_allclose(one, vertex_normals(pts.astype(np.float64), F), atol=2e-6)
    # the kernel's extents are the per-frame bounding boxes
    k = NormalsKernel(F, len(V0), 8)
    ext = np.empty((5, 2, 3), np.float32)
    k.run(list(pts[:5]), None, ext)
    assert np.array_equal(ext, np.stack([pts[:5].min(1), pts[:5].max(1)], axis=1))
    # an isolated vertex keeps a zero normal in both precisions
    Vi = np.vstack([V0, [[0.0, 0.0, 9.0]]])
    assert not vertex_normals(Vi.astype(np.float32), F, dtype=np.float32)[-1].any()
    assert not vertex_normals(Vi, F)[-1].any()
    with pytest.raises(InputError, match="float64 or float32"):
        vertex_normals(V0, F, dtype=np.int32)


def test_boundary(grid):
    V, F = grid
    b = boundary_vertices(F, len(V))
    assert b.sum() == 2 * 5 + 2 * 4 - 4
    loops = boundary_loops(F)
    assert len(loops) == 1 and len(loops[0]) == b.sum()
    # counter-clockwise faces -> boundary loop runs counter-clockwise: positive signed area
    P = V[loops[0], :2]
    assert 0.5 * np.sum(P[:, 0] * np.roll(P[:, 1], -1) - np.roll(P[:, 0], -1) * P[:, 1]) > 0


def test_masks(grid):
    V, F = grid
    n = len(V)
    vm = np.zeros(n, bool)
    vm[[6, 7, 8, 11, 12, 13]] = True
    fa = faces_from_vertices(F, vm, "all")
    fany = faces_from_vertices(F, vm, "any")
    assert fa.sum() > 0 and (fany >= fa).all() and fany.sum() > fa.sum()
    assert (vertices_from_faces(F, fa, n) <= vm).all()
    d1 = dilate_vertices(F, vm, 1)
    A = vertex_adjacency(F, n)
    np.testing.assert_array_equal(d1, vm | (A @ vm.astype(int) > 0))
    assert dilate_vertices(F, vm, 50).all()
    np.testing.assert_array_equal(dilate_vertices(F, vm, 0), vm)
    assert (erode_vertices(F, d1, 1) >= vm).all()
    mb = mask_boundary(F, fa, n)
    assert mb.any() and (mb <= vertices_from_faces(F, fa, n)).all()
    assert dilate_faces(F, fa, 1).sum() > fa.sum()
    np.testing.assert_array_equal(faces_from_vertices(F, np.flatnonzero(vm), "all"), fa)  # index form
    with pytest.raises(InputError):
        dilate_vertices(F, vm, -1)
    with pytest.raises(InputError):
        faces_from_vertices(F, vm, "most")


# ------------------------------------------------------------------ Laplacian

def _loop_cotan_laplacian(V, F):
    """Independent reference: per-triangle loop, angles from arccos (not the dot/cross formula)."""
    n = len(V)
    L = np.zeros((n, n))
    for tri in F:
        for k in range(3):
            i, j, o = tri[(k + 1) % 3], tri[(k + 2) % 3], tri[k]
            a, b = V[i] - V[o], V[j] - V[o]
            ang = np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))
            w = 0.5 / np.tan(ang)
            L[i, j] -= w
            L[j, i] -= w
            L[i, i] += w
            L[j, j] += w
    return L


def test_cotangent_laplacian_matches_loop_reference():
    V, F, _ = height_field_mesh(7, 8, (3.0, 4.0), jitter=0.35, seed=3)
    L = cotangent_laplacian(V, F)
    np.testing.assert_allclose(L.toarray(), _loop_cotan_laplacian(V, F), atol=1e-12)
    assert sp.isspmatrix_csr(L) or isinstance(L, sp.csr_array)


def test_laplacian_is_grad_t_m_grad_and_psd():
    V, F, _ = sphere_patch(9, 8)
    Gr = gradient_operator(V, F)
    a = face_area_weights(V, F)
    L = cotangent_laplacian(V, F)
    np.testing.assert_allclose(L.toarray(), (Gr.T @ sp.diags(np.tile(a, 3)) @ Gr).toarray(), atol=1e-12)
    np.testing.assert_allclose(np.asarray(L.sum(axis=1)).ravel(), 0.0, atol=1e-12)
    assert np.linalg.eigvalsh(L.toarray()).min() > -1e-10


def test_gradient_of_linear_function_is_exact_and_laplacian_linear_precision():
    V, F, _ = height_field_mesh(9, 9, (4.0, 4.0), height=lambda u, v: 0.0 * u, jitter=0.3, seed=1)
    f = 2.0 * V[:, 0] - 3.0 * V[:, 1] + 0.5
    g = (gradient_operator(V, F) @ f).reshape(3, -1).T
    np.testing.assert_allclose(g, np.broadcast_to([2.0, -3.0, 0.0], g.shape), atol=1e-12)
    interior = ~boundary_vertices(F, len(V))
    np.testing.assert_allclose((cotangent_laplacian(V, F) @ f)[interior], 0.0, atol=1e-12)


def test_mass_matrices_sum_to_area():
    V, F, _ = height_field_mesh(10, 12, jitter=0.3)
    total = face_areas(V, F).sum()
    for kind in ("barycentric", "voronoi"):
        m = mass_matrix(V, F, kind).diagonal()
        assert (m > 0).all()
        np.testing.assert_allclose(m.sum(), total, rtol=1e-12)
