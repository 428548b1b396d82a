"""liplab.geometry: the numerical core (paper §4, §5.2; ARCHITECTURE §5).

Pure functions and small classes on numpy arrays (cm), no file I/O:

* :mod:`.mesh` -- validation (:func:`check_mesh`), normals, areas, edges, adjacency, components, boundaries
* :mod:`.masks` -- mouth-region vertex/face masks, dilation by rings, mask boundaries
* :mod:`.gradients` -- triangle frames, deformation gradients, polar / rotation log-exp, 9-scalar
  ``encode`` / ``decode``
* :mod:`.laplacian` -- cotangent Laplacian (PSD), gradient operator, masses
* :mod:`.transfer` -- :class:`Reconstructor` (factor once, reconstruct frames from a layer),
  :func:`correction_layer`
* :mod:`.rigid` -- Umeyama similarity / rigid alignment, 4x4 poses
* :mod:`.registration` -- landmark-driven Laplacian registration, :class:`Embedding`, :func:`resample`
* :mod:`.primitives` -- procedural test meshes
"""

from liplab.geometry._malloc import tune_malloc
from liplab.geometry.gradients import (
    IDENTITY_LAYER, decode, deformation_gradients, encode, identity_layer, polar, rotation_exp, rotation_log,
    triangle_frames,
)
from liplab.geometry.laplacian import cotangent_laplacian, face_area_weights, gradient_operator, mass_matrix
from liplab.geometry.masks import (
    dilate_faces, dilate_vertices, erode_vertices, faces_from_vertices, mask_boundary, vertices_from_faces,
)
from liplab.geometry.mesh import (
    boundary_loops, boundary_vertices, check_mesh, connected_components, edges, face_areas, face_normals,
    mean_edge_length, vertex_adjacency, vertex_normals,
)
from liplab.geometry.registration import Embedding, Registration, SurfaceQuery, closest_points, register, resample
from liplab.geometry.rigid import (
    apply_pose, apply_transform, from_pose_matrix, invert_pose, rigid_transform, similarity_transform,
    to_pose_matrix,
)
from liplab.geometry.transfer import Reconstructor, correction_layer

tune_malloc()  # see _malloc: numpy temporaries otherwise page-fault on every allocation

__all__ = [
    "IDENTITY_LAYER", "decode", "deformation_gradients", "encode", "identity_layer", "polar", "rotation_exp",
    "rotation_log", "triangle_frames", "cotangent_laplacian", "face_area_weights", "gradient_operator",
    "mass_matrix", "dilate_faces", "dilate_vertices", "erode_vertices", "faces_from_vertices", "mask_boundary",
    "vertices_from_faces", "boundary_loops", "boundary_vertices", "check_mesh", "connected_components", "edges",
    "face_areas", "face_normals", "mean_edge_length", "vertex_adjacency", "vertex_normals", "Embedding",
    "Registration", "SurfaceQuery", "closest_points", "register", "resample", "apply_pose", "apply_transform",
    "from_pose_matrix", "invert_pose", "rigid_transform", "similarity_transform", "to_pose_matrix",
    "Reconstructor", "correction_layer",
]
