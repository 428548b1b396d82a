"""`liplab export --as blendshapes` imported into Blender 5 (bpy) with liplab/dataset/blender_import.py:
armature + shape keys, the scene's frame rate, and at several frames the evaluated mesh = the file's weights
applied to its shapes (<= 1e-4 cm) = the corrected mesh within the reported residual.

Runs with ``pytest -m dcc`` (``make test-dcc`` builds the venv first); skipped with a clear message when
the Blender venv is absent (see tests/test_dataset_dcc.py, whose runner this reuses).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from test_dataset_dcc import requires_blender, run_in_blender
from test_export_skel import evaluate, fresh_stage, make_rigged, read_rig, take_of

from liplab.dataset import skel as sk

pytestmark = [pytest.mark.dcc, requires_blender]

HELPER = Path(sk.__file__).with_name("blender_import.py")

# argv: helper, usd file, output folder, frames (comma-separated). Imports once without the helper (to
# record what Blender does on its own), then again with it; dumps small things as JSON and, per frame, the
# evaluated local vertex coordinates and matrix_world of every mesh, plus the shape keys' own coordinates.
SCRIPT = r"""
import bpy, json, sys
import numpy as np
helper, path, out_dir, frames = sys.argv[-4:]
frames = [int(f) for f in frames.split(",")]
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.wm.usd_import(filepath=path)
plain_fps = bpy.context.scene.render.fps / bpy.context.scene.render.fps_base
bpy.ops.wm.read_factory_settings(use_empty=True)
ns = {"__name__": "liplab_blender_import"}
exec(compile(open(helper).read(), helper, "exec"), ns)
ns["import_liplab_usd"](path)
sc = bpy.context.scene
out = {"plain_fps": plain_fps, "fps": sc.render.fps / sc.render.fps_base, "frame_start": sc.frame_start,
       "frame_end": sc.frame_end, "objects": {}, "frames": {}}
for ob in bpy.data.objects:
    info = {"type": ob.type, "parent": ob.parent.name if ob.parent else None,
            "modifiers": [m.type for m in ob.modifiers]}
    if ob.type == "MESH":
        info["data"] = ob.data.name
        if ob.data.shape_keys:
            kbs = ob.data.shape_keys.key_blocks
            info["keys"] = [k.name for k in kbs]
            info["sliders"] = [[k.slider_min, k.slider_max] for k in kbs]
            info["relative"] = sorted({k.relative_key.name for k in kbs})
            co = np.zeros((len(kbs), len(ob.data.vertices) * 3), np.float32)
            for i, k in enumerate(kbs):
                k.data.foreach_get("co", co[i])
            np.save(f"{out_dir}/keys_{ob.name}.npy", co.reshape(len(kbs), -1, 3))
        for m in ob.modifiers:
            if m.type == "ARMATURE":
                info["armature"] = m.object.name if m.object else None
    out["objects"][ob.name] = info
for f in frames:
    sc.frame_set(f)
    dg = bpy.context.evaluated_depsgraph_get()
    rec = {}
    for ob in bpy.data.objects:
        if ob.type != "MESH":
            continue
        ev = ob.evaluated_get(dg)
        me = ev.to_mesh()
        co = np.zeros(len(me.vertices) * 3, np.float32)
        me.vertices.foreach_get("co", co)
        np.save(f"{out_dir}/co_{ob.name}_{f}.npy", co.reshape(-1, 3))
        r = {"matrix_world": [list(row) for row in ev.matrix_world]}
        if ob.data.shape_keys:
            r["values"] = [k.value for k in ob.data.shape_keys.key_blocks]
        rec[ob.name] = r
        ev.to_mesh_clear()
    out["frames"][str(f)] = rec
print("LIPLAB_JSON " + json.dumps(out))
"""

ZUP = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # USD Y-up -> Blender Z-up


@pytest.fixture(scope="module")
def rigged(quick_dataset, tmp_path_factory):
    return make_rigged(tmp_path_factory.mktemp("skel_dcc") / "ds", quick_dataset)


@pytest.mark.parametrize("bounds", [(0.0, 1.0), (-0.5, 1.5)])
def test_blender_imports_blendshape_rig(rigged, tmp_path, bounds):
    take = take_of(rigged)
    F = take.num_frames
    res = sk.export_blendshapes(take, tmp_path / "rig.usdc", model="ps", bounds=bounds, keep_residual=True)
    stage = fresh_stage(res.path)
    rig = read_rig(stage)
    want = evaluate(rig)  # the file's weights applied to the file's shapes, posed by the joint (world cm)
    R = take.read_mesh("Corrected/ps").astype(np.float64)
    frames = [take.start, take.start + F // 2, take.start + F - 1]
    dump = tmp_path / "dump"
    dump.mkdir()
    got = run_in_blender(SCRIPT, HELPER, res.path, dump, ",".join(map(str, frames)), tmp_path=tmp_path)

    # Blender ignores the stage's frame rate; the helper sets it from liplab:framesPerSecond
    assert got["plain_fps"] == 24.0 and got["fps"] == pytest.approx(take.fps)
    assert (got["frame_start"], got["frame_end"]) == (take.start, take.start + F - 1)
    objs = got["objects"]
    (name,) = [n for n, o in objs.items() if o["type"] == "MESH" and o.get("keys")]
    o = objs[name]
    assert objs["Skeleton"]["type"] == "ARMATURE"
    assert "ARMATURE" in o["modifiers"] and o["armature"] == "Skeleton"
    # one shape key per blend shape, relative to the basis, sliders covering the bounds
    assert o["keys"] == ["Basis"] + rig["names"] and o["relative"] == ["Basis"]
    lo, hi = min(bounds[0], 0.0), max(bounds[1], 1.0)
    assert all(s == pytest.approx([lo, hi]) for s in o["sliders"][1:])
    keys = np.load(dump / f"keys_{name}.npy").astype(np.float64)
    assert np.abs(keys[0] - rig["rest"]).max() < 1e-6
    assert np.abs((keys[1:] - keys[0]) - rig["offsets"]).max() < 1e-5  # the file's offsets (cm)
    for f in frames:
        i = f - take.start
        rec = got["frames"][str(f)][name]
        assert np.abs(np.array(rec["values"][1:]) - rig["W"][i]).max() < 1e-6  # the file's weights
        M = np.array(rec["matrix_world"], np.float64)
        assert np.allclose(M[:3, :3], 0.01 * ZUP, atol=1e-9) and np.allclose(M[:3, 3], 0, atol=1e-9)
        co = np.load(dump / f"co_{name}_{f}.npy").astype(np.float64)
        world_cm = (co @ M[:3, :3].T + M[:3, 3]) / 0.01 @ ZUP  # back to USD world, cm
        err = np.abs(world_cm - want[i]).max()
        assert err <= 1e-4, (f, err)  # weights applied to the shapes
        dist = np.linalg.norm(world_cm - R[i], axis=1).max()
        assert dist <= res.residual_max_cm[i] + 1e-4, (f, dist, res.residual_max_cm[i])
        # the residual layer's point cache: the exact corrected mesh
        exact = [n for n, ob in objs.items() if ob["type"] == "MESH" and "MESH_SEQUENCE_CACHE" in ob["modifiers"]]
        assert len(exact) == 1
        ce = np.load(dump / f"co_{exact[0]}_{f}.npy").astype(np.float64)
        assert np.abs(ce - R[i]).max() < 1e-5
