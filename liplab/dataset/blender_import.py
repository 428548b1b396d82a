"""Import a ``liplab export`` USD file into Blender, plus the two things Blender's USD importer leaves out.

Runs inside Blender's Python (it needs only ``bpy``; liplab need not be installed there)::

    blender --python liplab/dataset/blender_import.py -- rig.usdc
    # or, from Blender's Python console / a script:  exec(open(".../blender_import.py").read());
    #                                                 import_liplab_usd("rig.usdc")

1. Frame rate: Blender 5's importer ignores the stage's ``timeCodesPerSecond`` (one time code = one
   frame, the scene keeps its rate, 24 fps by default). Every mesh of a liplab export carries the custom
   attribute ``liplab:framesPerSecond``, which Blender imports as a custom property of the mesh data;
   the scene rate is set from it (``fps`` and ``fps_base``, so 29.97 stays exact).
2. Weight ranges: Blender clamps a shape key's value to its slider range (0..1 by default). A rig
   exported with ``--bounds`` beyond [0, 1] stores them as ``liplab:expressionWeightBounds``; the
   slider ranges are widened to include them.

The two lines that matter, for a script of your own::

    bpy.ops.wm.usd_import(filepath=PATH)
    f = next(m["liplab:framesPerSecond"] for m in bpy.data.meshes if "liplab:framesPerSecond" in m); \
bpy.context.scene.render.fps, bpy.context.scene.render.fps_base = round(f), round(f) / f
"""

import sys

import bpy


def import_liplab_usd(path: str) -> float | None:
    """Import ``path``; set the scene's frame rate and the shape-key slider ranges. Returns the fps."""
    bpy.ops.wm.usd_import(filepath=str(path))
    meshes = [m for m in bpy.data.meshes if "liplab:framesPerSecond" in m]
    fps = None
    if meshes:
        fps = float(meshes[0]["liplab:framesPerSecond"])
        scene = bpy.context.scene
        scene.render.fps = max(1, round(fps))
        scene.render.fps_base = scene.render.fps / fps
    for m in meshes:
        if "liplab:expressionWeightBounds" not in m or m.shape_keys is None:
            continue
        lo, hi = (float(v) for v in m["liplab:expressionWeightBounds"])
        for kb in m.shape_keys.key_blocks[1:]:
            kb.slider_min = max(-10.0, min(kb.slider_min, lo))
            kb.slider_max = min(10.0, max(kb.slider_max, hi))
    return fps


if __name__ == "__main__":
    args = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    if len(args) != 1:
        raise SystemExit("usage: blender --python blender_import.py -- FILE.usd[a|c|z]")
    import_liplab_usd(args[0])
