"""The synthetic world's truth at the tracker's vertices (evaluation only; the tracker never reads it).

``Ĥ_f`` is the HQ ground truth resampled at the tracker's vertices through the *true* embedding
(``<root>/truth/correspondence.npz``); the error of a frame against it is
:func:`liplab.evaluation.metrics.lip_error` (the paper's Table 1 "tracking error in cm on the lip region").
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from liplab.errors import InputError

__all__ = ["resample_truth", "load_correspondence"]


def load_correspondence(root, n_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """(tri (V,), bary (V, 3)) true embedding of the tracker vertices on the HQ topology."""
    path = Path(root) / "truth" / "correspondence.npz"
    if not path.is_file():
        raise InputError(f"no truth correspondence at {path} (only synthetic datasets have one)")
    with np.load(path, allow_pickle=False) as z:
        tri, bary = z["tracker_tri_on_hq"], z["tracker_bary_on_hq"]
    if tri.shape != (n_vertices,) or bary.shape != (n_vertices, 3):
        raise InputError(f"{path} embeds {len(tri)} tracker vertices but the tracker model has {n_vertices} "
                         f"(model and dataset have different topologies)")
    return tri, bary


def resample_truth(H: np.ndarray, hq_faces: np.ndarray, tri: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """Ĥ_f = Σ bary · H_f[faces[tri]]: (F, Vhq, 3) HQ meshes → (F, V, 3) at the tracker vertices."""
    hq_faces = np.asarray(hq_faces)
    if tri.max() >= len(hq_faces):
        raise InputError(f"truth embedding refers to HQ triangle {tri.max()} but the mesh has {len(hq_faces)}")
    corners = np.asarray(H)[:, hq_faces[tri]]                    # (F, V, 3, 3)
    return np.einsum("fvkc,vk->fvc", corners, bary)
