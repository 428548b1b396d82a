"""Lip lines on meshes (liplab.geometry.lip_lines): iso-lines, boundaries, occluding contours,
vertex colours from calibrated views, and the colour border of a region."""

from __future__ import annotations

import numpy as np
import pytest

from liplab.camera import PinholeCamera
from liplab.errors import InputError
from liplab.geometry import lip_lines as ll


def grid(n=41, size=4.0, z=0.0):
    """(V, F) of a flat n x n grid in the plane z, centred at the origin (cm)."""
    x = np.linspace(-size / 2, size / 2, n)
    X, Y = np.meshgrid(x, x)
    V = np.stack([X.ravel(), Y.ravel(), np.full(X.size, z)], axis=1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    F = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])
    return V, F


def sphere(n_lat=40, n_lon=80, r=2.0):
    lat = np.linspace(0, np.pi, n_lat)
    lon = np.linspace(0, 2 * np.pi, n_lon, endpoint=False)
    LA, LO = np.meshgrid(lat[1:-1], lon, indexing="ij")
    V = np.stack([np.sin(LA) * np.cos(LO), np.cos(LA), np.sin(LA) * np.sin(LO)], -1).reshape(-1, 3)
    V = np.vstack([[0, 1, 0], V, [0, -1, 0]]) * r
    F = []
    m = n_lat - 2
    for j in range(n_lon):
        j2 = (j + 1) % n_lon
        F.append([0, 1 + j2, 1 + j])
        for i in range(m - 1):
            a, b = 1 + i * n_lon + j, 1 + i * n_lon + j2
            c, d = a + n_lon, b + n_lon
            F += [[a, b, d], [a, d, c]]
        F.append([1 + (m - 1) * n_lon + j, 1 + (m - 1) * n_lon + j2, len(V) - 1])
    return V, np.array(F)


def test_iso_line_points_lie_on_the_level_and_follow_the_mesh():
    V, F = grid()
    field = V[:, 0] + 0.3 * V[:, 1]
    P, rows = ll.iso_line(V, F, field, 0.37)
    assert len(P) > 20
    assert np.abs(P[:, 0] + 0.3 * P[:, 1] - 0.37).max() < 1e-12      # linear field: exact on every edge
    V2 = V * 2.0 + 1.0
    assert np.allclose(rows @ V2, P * 2.0 + 1.0)


def test_boundary_vertices_of_a_grid():
    V, F = grid(n=11)
    b = ll.boundary_vertices(F, len(V))
    assert len(b) == 4 * 10
    inner = np.abs(V[:, 0]) < 1.0
    assert set(ll.boundary_vertices(F, len(V), inner)) <= set(np.flatnonzero(inner))


def test_silhouette_of_a_sphere_is_its_rim():
    V, F = sphere()
    eye = np.array([0.0, 0.0, 1000.0])
    P = ll.silhouette_points(V, F, eye, np.ones(len(V), bool))
    assert len(P) > 40
    # seen from far along +z, the rim is the circle z = 0 (within the edge length of the sphere)
    assert np.abs(P[:, 2]).max() < 2.0 * np.pi * 2.0 / 80


def test_vertex_colors_from_a_view_and_the_colour_border():
    V, F = grid(n=61, size=6.0)
    cam = PinholeCamera.look_at(np.array([0.0, 0.0, 50.0]), np.zeros(3), fx=800.0, width=400, height=400)
    # image: a red disk of radius 1.5 cm on the plane, skin-coloured elsewhere
    u, v = np.meshgrid(np.arange(400) + 0.5, np.arange(400) + 0.5)
    o, d = cam.rays(np.stack([u, v], -1))
    hit = o + d * (-o[..., 2:3] / d[..., 2:3])
    inside = np.hypot(hit[..., 0], hit[..., 1]) < 1.5
    img = np.where(inside[..., None], [0.6, 0.25, 0.24], [0.6, 0.42, 0.32])
    col, seen = ll.vertex_colors(V, F, [(cam, img)], min_facing=0.1)
    assert (seen > 0).mean() > 0.9
    score = -col[:, 1] / np.maximum(col.sum(axis=1), 1e-9)
    ang = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    loop = np.stack([1.55 * np.cos(ang), 1.55 * np.sin(ang), np.zeros(12)], 1)   # "landmarks", slightly off
    border = ll.vermilion_border(V, F, score, seen, loop, camera=cam)
    r = np.hypot(border[:, 0], border[:, 1])
    assert len(border) > 30 and np.abs(r - 1.5).max() < 0.1        # grid spacing 0.1 cm
    with pytest.raises(InputError, match="no colour difference"):
        ll.vermilion_border(V, F, np.zeros(len(V)), seen, loop, camera=cam)
