"""Metric (b): lip-vertex distance to the raw HQ surface after rigid ICP (liplab.evaluation.metrics)."""

from __future__ import annotations

import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation

from liplab.evaluation.metrics import surface_error, surface_errors


def _sphere(radius=2.0, resolution=60):
    m = o3d.geometry.TriangleMesh.create_sphere(radius=radius, resolution=resolution)
    return np.asarray(m.vertices), np.asarray(m.triangles)


def test_scaled_sphere_distance_is_the_radius_gap_and_batches_agree():
    V, F = _sphere()
    H = np.stack([V, V * 1.0])                       # two HQ frames
    mouth = np.arange(len(V))
    lip = np.arange(0, len(V), 3)
    # a 10% larger sphere, moved rigidly: ICP undoes the motion, the 0.2 cm radius gap remains
    R = Rotation.from_rotvec([0.02, -0.01, 0.03]).as_matrix()
    big = (1.1 * V) @ R.T + [0.05, 0.0, -0.03]
    C1 = np.stack([big, 1.1 * V])
    e = surface_error(C1, H, F, mouth, lip)
    assert np.allclose(e, 0.2, rtol=0.03), e
    # points on the surface itself: zero
    C2 = np.stack([V, V])
    assert np.all(surface_error(C2, H, F, mouth, lip) < 1e-4)
    # the batched form gives each method the result it gets alone
    both = surface_errors([C1, C2], H, F, mouth, lip)
    assert both.shape == (2, 2)
    assert np.allclose(both[0], e, atol=1e-6) and np.allclose(both[1], surface_error(C2, H, F, mouth, lip), atol=1e-6)
