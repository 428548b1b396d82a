"""Geometry-guided inpainting of lip tattoos (paper §3.2.1): ``liplab inpaint DATASET``.

The studio frames carry temporary lip tattoos (texture for multi-view stereo) that would bias the
monocular contour detector and tracker. From the un-tattooed reference capture a lip texture is
built in UV space (:func:`build_reference_texture`); each tattooed frame is then rendered from its
own camera with its HQ mesh H_f and that texture, the ink is found against the shading-equalized
render, and filled with the render plus the membrane-interpolated shading difference
(:func:`inpaint_frame`). :func:`inpaint_dataset` writes the ``frameInpainted`` assets; :func:`report`
measures the quality against the synthetic world's hidden clean frames, next to the raw frame and
an OpenCV Telea baseline.

>>> summary = inpaint_dataset("datasets/default")          # every tattooed take
>>> markdown, table = report("datasets/default")
"""

from liplab.inpaint.frame import (FrameData, FrameResult, InkMap, InpaintParams, LipMesh, build_reference_texture,
                                  detect_ink, fill_frame, inpaint_frame, lip_face_mask, prepare_frame)
from liplab.inpaint.run import Summary, inpaint_dataset, inpaint_take, load_reference
from liplab.inpaint.texture import LipTexture, UVAtlas, push_pull, splat


def report(dataset_root, *, step: int = 1, camera: str = "mono", executor=None):
    """Markdown section for reports/front_end.md and its table; see :func:`liplab.inpaint.evaluate.report`."""
    from liplab.inpaint.evaluate import report as _report

    return _report(dataset_root, step=step, camera=camera, executor=executor)


__all__ = ["FrameData", "FrameResult", "InkMap", "InpaintParams", "LipMesh", "LipTexture", "Summary", "UVAtlas",
           "build_reference_texture", "detect_ink", "fill_frame", "inpaint_dataset", "inpaint_frame", "inpaint_take",
           "lip_face_mask", "load_reference", "prepare_frame", "push_pull", "report", "splat"]
