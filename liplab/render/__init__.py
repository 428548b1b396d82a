"""The CPU renderer both the synthetic world (:mod:`liplab.synth`) and the method's inpainting
(:mod:`liplab.inpaint`) use: ray-cast rasterization, SH + key-light shading, label maps and contours.

- :mod:`liplab.render.raster` — :class:`RenderMesh`, :func:`rasterize` (Open3D/Embree ray casting,
  compact fragments);
- :mod:`liplab.render.shading` — ambient occlusion, soft shadows, :func:`shade`, :func:`render`;
- :mod:`liplab.render.contours` — sub-pixel lip contours from a label map;
- :mod:`liplab.render.lighting` — spherical-harmonics lighting and the lighting presets;
- :mod:`liplab.render.labels` — surface labels; :mod:`liplab.render.texture` — UV sampling.

Pipeline for one frame (all deterministic given the ``rng``):

1. :func:`rasterize` casts one ray per pixel centre through an Open3D
   ``RaycastingScene`` (Embree BVH, rebuilt per call because the geometry changes
   every frame), only inside the bounding box of the projected vertices (and the
   caller's ROI), and keeps the hits *compactly* (one row per covered pixel);
   full-image views (``face_id``, ``depth``, ``normal`` …) are built on first access.
2. :func:`shade` computes, per covered pixel, linear radiance
   ``albedo · (E_sh(n)/π · (1 − s·AO) + key · max(0, n·l) · V) + w_spec · (Blinn–Phong key · V + env sheen)``
   where ``V`` is the soft key-light visibility (one jittered shadow ray per pixel
   toward a 3×3 interleaved set of points on the light's disk, de-interleaved by a 3×3
   box filter: nine samples' worth of penumbra for the price of one ray) and ``AO``
   is ambient occlusion per *vertex* (one stratified cosine ray of length
   ``lighting.ao_radius`` per vertex, smoothed over the one-ring, interpolated;
   camera-independent, so the views of a frame can share it). The mouth is dark for
   physical reasons (the lips shadow the key light and occlude the environment) plus
   a cheap proxy: interior, teeth and tongue fade with depth behind the lips.
   Then exposure, optional optics blur, sensor noise (linear light), sRGB, uint8.
3. :func:`contours_from_labels` extracts sub-pixel outer/inner lip contours from the
   label map.

Pixel convention (as :meth:`liplab.camera.PinholeCamera.project`): pixel ``(row i,
col j)`` has its centre at image coordinates ``(x, y) = (j + 0.5, i + 0.5)``.
Barycentrics follow Embree/Open3D: ``bary = (b1, b2)`` are the weights of the
triangle's second and third vertex, the first gets ``1 - b1 - b2``.
"""

from liplab.render.contours import contours_from_labels
from liplab.render.labels import INTERIOR_LABELS, LABEL_NAMES, LABELS, LIP_LABELS
from liplab.render.raster import Fragments, RenderMesh, build_scene, projected_roi, rasterize
from liplab.render.shading import (DEFAULT_LABEL_ALBEDO, RenderResult, background_image, compose, light_terms, render,
                                   shade, vertex_ambient_occlusion)

__all__ = ["DEFAULT_LABEL_ALBEDO", "INTERIOR_LABELS", "LABELS", "LABEL_NAMES", "LIP_LABELS", "Fragments", "RenderMesh",
           "RenderResult", "background_image", "build_scene", "compose", "contours_from_labels", "light_terms",
           "projected_roi", "rasterize", "render", "shade", "vertex_ambient_occlusion"]
