"""`liplab export` output imported into Blender 5 (bpy): mesh sequence caches, frame range, cm scale,
per-frame vertex positions within 1e-5 cm, cameras, error-map attributes and the plate texture.

Runs with ``pytest -m dcc`` (``make test-dcc`` builds the venv first); skipped with a clear message when
the Blender venv is absent (see tests/test_dataset_dcc.py, whose runner this reuses).
"""

from __future__ import annotations

import numpy as np
import pytest
from test_dataset_dcc import requires_blender, run_in_blender
from test_export import START, make_take

from liplab.dataset import export as ex

pytestmark = [pytest.mark.dcc, requires_blender]

# Dumps, per frame, each mesh's *local* vertex coordinates (float32, exact) and its matrix_world, so the
# test can compose them in float64: Blender's own float32 matrix product would add ~1e-6 cm of rounding.
EXPORT_IMPORT_SCRIPT = r"""
import bpy, json, sys
import numpy as np
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.wm.usd_import(filepath=sys.argv[1])
sc = bpy.context.scene
out = {"frame_start": sc.frame_start, "frame_end": sc.frame_end, "fps": sc.render.fps / sc.render.fps_base,
       "objects": {}, "frames": {}, "images": [], "cache_files": [cf.filepath for cf in bpy.data.cache_files]}
for ob in bpy.data.objects:
    info = {"type": ob.type, "parent": ob.parent.name if ob.parent else None,
            "modifiers": [m.type for m in ob.modifiers]}
    if ob.type == "MESH":
        info["attributes"] = {a.name: [a.domain, a.data_type] for a in ob.data.attributes}
        info["uv_layers"] = [u.name for u in ob.data.uv_layers]
        info["materials"] = [s.material.name for s in ob.material_slots if s.material]
        for m in ob.modifiers:
            if m.type == "MESH_SEQUENCE_CACHE":
                info["cache_object_path"] = m.object_path
    if ob.type == "CAMERA":
        c = ob.data
        info.update(lens=c.lens, sensor_width=c.sensor_width, sensor_fit=c.sensor_fit, shift_x=c.shift_x,
                    shift_y=c.shift_y, clip_end=c.clip_end, matrix_world=[list(r) for r in ob.matrix_world])
    out["objects"][ob.name] = info
for mat in bpy.data.materials:
    for n in (mat.node_tree.nodes if mat.node_tree else []):
        if n.type == "TEX_IMAGE" and n.image:
            out["images"].append({"material": mat.name, "filepath": n.image.filepath, "source": n.image.source,
                                  "packed": n.image.packed_file is not None, "size": list(n.image.size)})
for f in range(sc.frame_start, sc.frame_end + 1):
    sc.frame_set(f)
    dg = bpy.context.evaluated_depsgraph_get()
    frame = {}
    for ob in bpy.data.objects:
        if ob.type != "MESH":
            continue
        ev = ob.evaluated_get(dg)
        me = ev.to_mesh()
        co = np.zeros(len(me.vertices) * 3, np.float32)
        me.vertices.foreach_get("co", co)
        rec = {"co": co.tolist(), "matrix_world": [list(r) for r in ev.matrix_world]}
        a = me.attributes.get("liplab:errorCm")
        if a is not None:
            buf = np.zeros(len(a.data), np.float32)
            a.data.foreach_get("value", buf)
            rec["errorCm"] = buf.tolist()
        frame[ob.name] = rec
        ev.to_mesh_clear()
    out["frames"][str(f)] = frame
print("LIPLAB_JSON " + json.dumps(out))
"""

# USD Y-up -> Blender Z-up: (x, y, z) -> (x, -z, y), and 1 cm = 0.01 m
ZUP = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    return make_take(tmp_path_factory.mktemp("dcc") / "ds", frames=4)


@pytest.mark.parametrize("name,kw", [
    ("take.usdc", {"error_map": True, "plate": True}),
    ("clips.usdc", {"clips": 3, "plate": True}),
    ("take.usdz", {"error_map": True, "plate": True, "clips": 2}),
])
def test_blender_imports_export(built, tmp_path, name, kw):
    take, info = built
    res = ex.export_take(take, tmp_path / name, **kw)
    got = run_in_blender(EXPORT_IMPORT_SCRIPT, res.path, tmp_path=tmp_path)
    F = len(info["H"])
    assert (got["frame_start"], got["frame_end"]) == (START, START + F - 1)  # the take's frame range
    expected = {"GroundTruth": info["H"], "Coarse": info["C"], "Corrected_rbf": info["R"]}
    objs = got["objects"]
    for obj_name, pts in expected.items():
        o = objs[obj_name]
        assert o["type"] == "MESH" and "MESH_SEQUENCE_CACHE" in o["modifiers"], o  # animated as a cache
        assert o["cache_object_path"] == f"/Take/Geometry/{obj_name}"
        for i in range(F):
            rec = got["frames"][str(START + i)][obj_name]
            M = np.array(rec["matrix_world"], dtype=np.float64)
            # scale: 1 cm = 0.01 m (and Y up -> Z up), a pure similarity on the import root
            assert np.allclose(M[:3, :3], 0.01 * ZUP, atol=1e-9) and np.allclose(M[:3, 3], 0, atol=1e-9)
            co = np.array(rec["co"], dtype=np.float64).reshape(-1, 3)
            world_m = co @ M[:3, :3].T + M[:3, 3]
            want_m = 0.01 * (pts[i].astype(np.float64) @ ZUP.T)
            err_cm = np.abs(world_m - want_m).max() * 100.0
            assert err_cm <= 1e-5, (obj_name, i, err_cm)  # per-frame positions within 1e-5 cm
        assert "st" in o["uv_layers"] if obj_name == "GroundTruth" else True
    # cameras: 35 mm-equivalent focal length on a 36 mm filmback, at the calibrated centre
    for cam_name in ("mono", "face_left_a"):
        cam = take.read_camera(cam_name)
        o = objs[cam_name]
        assert o["type"] == "CAMERA"
        assert o["lens"] == pytest.approx(cam.K[0, 0] * 36.0 / cam.width, rel=1e-5)
        assert o["sensor_width"] == pytest.approx(36.0)
        loc = np.array(o["matrix_world"])[:3, 3]
        assert np.allclose(loc, 0.01 * (ZUP @ cam.center), atol=1e-6)
    if kw.get("error_map"):
        for obj_name, err in (("Coarse", info["err_C"]), ("Corrected_rbf", info["err_R"])):
            assert objs[obj_name]["attributes"]["liplab:errorCm"] == ["POINT", "FLOAT"]
            assert objs[obj_name]["attributes"]["displayColor"] == ["POINT", "FLOAT_COLOR"]
            for i in range(F):
                assert np.allclose(got["frames"][str(START + i)][obj_name]["errorCm"], err[i], atol=1e-5)
    # the plate: a textured plane; Blender reads the texture's default value, i.e. the first frame
    assert objs["Image"]["type"] == "MESH" and objs["Image"]["materials"] == ["PlateMaterial"]
    (img,) = [i for i in got["images"] if i["material"] == "PlateMaterial"]
    assert img["filepath"].endswith("000000.png") and img["size"] == [320, 240]
    if name.endswith(".usdz"):
        assert img["packed"]
