"""A take imports into Blender correctly: units (1 cm = 0.01 m), up axis, frame range, per-frame positions.

Needs Blender's ``bpy`` module, which lives in its own venv (Python 3.11, numpy<2):

    python3.11 -m venv .venv-blender && .venv-blender/bin/pip install bpy 'numpy<2'

Run with ``pytest -m dcc``; skipped when that venv is absent (``LIPLAB_BLENDER_PYTHON`` may point to
another interpreter with bpy).
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from liplab.camera import PinholeCamera
from liplab.dataset import Dataset

pytestmark = pytest.mark.dcc

BLENDER_PY = Path(os.environ.get("LIPLAB_BLENDER_PYTHON",
                                 Path(__file__).resolve().parents[1] / ".venv-blender" / "bin" / "python"))

IMPORT_SCRIPT = r"""
import bpy, json, sys
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.wm.usd_import(filepath=sys.argv[1])
sc = bpy.context.scene
out = {"frame_start": sc.frame_start, "frame_end": sc.frame_end, "meshes": {}, "cameras": {}}
for f in range(sc.frame_start, sc.frame_end + 1):
    sc.frame_set(f)
    dg = bpy.context.evaluated_depsgraph_get()
    for ob in bpy.data.objects:
        ev = ob.evaluated_get(dg)
        if ob.type == "MESH":
            me = ev.to_mesh()
            out["meshes"].setdefault(ob.name, {})[str(f)] = [list(ev.matrix_world @ v.co) for v in me.vertices]
            ev.to_mesh_clear()
        elif ob.type == "CAMERA":
            out["cameras"][ob.name] = {"location": list(ev.matrix_world.translation), "lens": ob.data.lens,
                                       "sensor_width": ob.data.sensor_width}
print("LIPLAB_JSON " + json.dumps(out))
"""


def _blender_available() -> bool:
    return BLENDER_PY.is_file()


# Shared by every DCC test (tests/test_export_dcc.py too): skip with a clear message without the venv.
requires_blender = pytest.mark.skipif(
    not _blender_available(),
    reason=f"Blender bpy venv not found at {BLENDER_PY} (run `make test-dcc`, or: python3.11 -m venv "
           f".venv-blender && .venv-blender/bin/pip install bpy 'numpy<2')")


def run_in_blender(script: str, *args, tmp_path: Path, timeout: float = 300) -> dict:
    """Run ``script`` with Blender's Python and ``args``; it must print one line ``LIPLAB_JSON <json>``."""
    path = tmp_path / "blender_script.py"
    path.write_text(script)
    proc = subprocess.run([str(BLENDER_PY), str(path), *map(str, args)], capture_output=True, text=True,
                          timeout=timeout)
    line = next((ln for ln in proc.stdout.splitlines() if ln.startswith("LIPLAB_JSON ")), None)
    assert proc.returncode == 0 and line, proc.stdout[-2000:] + proc.stderr[-2000:]
    return json.loads(line[len("LIPLAB_JSON "):])


@requires_blender
def test_blender_imports_take(tmp_path):
    ds = Dataset.create(tmp_path / "ds")
    take = ds.add_subject("S1").create_take("T1", fps=25, start=5)
    rng = np.random.default_rng(0)
    base = (rng.standard_normal((30, 3)) * 8).astype(np.float32)
    pts = np.stack([base + np.float32(i) * np.array([1, 2, 3], np.float32) for i in range(4)])
    faces = rng.integers(0, 30, (20, 3))
    take.write_mesh("GroundTruth", pts, faces)
    cam = PinholeCamera.look_at([5, 10, 60], [0, 0, 0], fx=1000, width=640, height=480, name="mono")
    take.write_camera(cam)
    take.save()
    got = run_in_blender(IMPORT_SCRIPT, take.path, tmp_path=tmp_path)
    assert (got["frame_start"], got["frame_end"]) == (5, 8)

    def to_blender(p):  # Y-up centimetres -> Blender's Z-up metres
        p = np.asarray(p, dtype=np.float64)
        return 0.01 * np.stack([p[..., 0], -p[..., 2], p[..., 1]], axis=-1)

    frames = got["meshes"]["GroundTruth"]
    for i in range(4):
        assert np.allclose(np.array(frames[str(5 + i)]), to_blender(pts[i]), atol=1e-6), f"frame {i}"
    mono = got["cameras"]["mono"]
    assert np.allclose(mono["location"], to_blender(cam.center), atol=1e-6)
    assert mono["lens"] == pytest.approx(1000 * 36 / 640, rel=1e-5) and mono["sensor_width"] == pytest.approx(36)
