"""`liplab validate` and `liplab info`: clean data passes, each kind of damage is reported with exit 1."""

from __future__ import annotations

import json

import numpy as np
import pytest
from pxr import Sdf, Usd, UsdGeom, Vt

from liplab.camera import PinholeCamera
from liplab.dataset import Dataset
from liplab.dataset.exr import write_exr
from liplab.dataset.images import write_image


def _strip(T):
    """T triangles of a strip (proper, distinct, manifold): what validate accepts."""
    return np.array([[i, i + 1, i + 2] for i in range(T)])


def _dataset(tmp_path, F=4):
    ds = Dataset.create(tmp_path / "ds", recipe_text="name = 'unit'\n")
    subj = ds.add_subject("S1")
    rng = np.random.default_rng(0)
    subj.write_reference(rng.standard_normal((10, 3)), _strip(8), landmarks=rng.standard_normal((68, 3)))
    take = subj.create_take("T1", fps=30, start=10)
    take.write_mesh("GroundTruth", rng.standard_normal((F, 20, 3)).astype(np.float32), _strip(9))
    take.write_mesh("Coarse", rng.standard_normal((F, 12, 3)).astype(np.float32), _strip(5))
    take.write_frame_data("Tracker/Coarse", "weights", rng.random((F, 75)).astype(np.float32))
    take.write_camera(PinholeCamera.look_at([0, 0, 60], [0, 0, 0], fx=50, width=16, height=12, name="mono"))
    frames, contours = [], []
    for i in range(F):
        frames.append(write_image(_mk(take, "frame") / f"{i:06d}.png",
                                  rng.integers(0, 255, (12, 16, 3), dtype=np.uint8)))
        contours.append(write_exr(_mk(take, "contours") / f"{i:06d}.exr",
                                  {"inner": np.zeros((12, 16), np.float32), "outer": np.ones((12, 16), np.float32)},
                                  {"camera": "mono", "frame": i}))
    take.write_assets("mono", "frame", frames)
    take.write_assets("mono", "contours", contours)
    take.set_categories(["neutral"] * F)
    take.save()
    return ds, take.path


def _mk(take, kind):
    d = take.default_asset_dir("mono", kind)
    d.mkdir(parents=True, exist_ok=True)
    return d


def test_clean_dataset_validates_and_info(cli, tmp_path):
    ds, take_path = _dataset(tmp_path)
    code, out, err = cli("validate", ds.root)
    assert code == 0, out + err
    assert "validated 3 layer(s): 0 error(s), 0 warning(s)" in out
    code, out, _ = cli("info", ds.root)
    assert code == 0
    assert "subject S1 (trainable): 1 take(s); reference 10 vertices, 8 triangles, 68 landmarks" in out
    assert "take T1 [train]: 4 frames at 30 fps (time codes 10..13)" in out
    assert "mesh GroundTruth: 20 vertices, 9 triangles, 4 frames" in out
    assert "mesh Coarse: 12 vertices, 5 triangles, 4 frames  [weights]" in out
    assert "camera mono: 16x12, fx 50.0 px" in out and "frame x4, contours x4" in out
    assert "stages present: capture, frames, contours, track (missing: inpaint, correct)" in out
    code, out, _ = cli("info", take_path, "--json")
    d = json.loads(out)["take"]
    assert d["frames"] == 4 and d["meshes"]["Coarse"]["vertices"] == 12 and d["stages"]["contours"]
    assert cli("info", tmp_path / "nothing")[0] == 2


def _edit(path, fn):
    """Edit a take file in place with plain pxr (as another tool would)."""
    layer = Sdf.Layer.FindOrOpen(str(path))
    stage = Usd.Stage.Open(layer)
    fn(stage)
    layer.Save()
    del stage, layer


def _nan_points(stage):
    attr = UsdGeom.Mesh(stage.GetPrimAtPath("/Take/Capture/GroundTruth")).GetPointsAttr()
    p = np.asarray(attr.Get(12)).copy()
    p[3, 0] = np.nan
    attr.Set(Vt.Vec3fArray.FromNumpy(p), 12)


def _extra_frame(stage):
    attr = stage.GetAttributeAtPath("/Take/Tracker/Coarse.liplab:weights")
    attr.Set(attr.Get(13), 14)


def _escape(stage):
    stage.GetAttributeAtPath("/Take/Capture/Cameras/mono.liplab:frame").Set(Sdf.AssetPath("../../../outside.png"), 11)


def _units(stage):
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)


def _quads(stage):
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/Take/Tracker/Coarse"))
    mesh.GetFaceVertexCountsAttr().Set(Vt.IntArray([4, 4, 4, 3]))


def _index(stage):
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/Take/Tracker/Coarse"))
    idx = list(mesh.GetFaceVertexIndicesAttr().Get())
    idx[0] = 99
    mesh.GetFaceVertexIndicesAttr().Set(Vt.IntArray(idx))


def _lens(stage):
    UsdGeom.Camera(stage.GetPrimAtPath("/Take/Capture/Cameras/mono")).GetFocalLengthAttr().Set(5.0)


@pytest.mark.parametrize("damage,expected", [
    (_nan_points, "GroundTruth: frame 2 has NaN or Inf points"),
    (_extra_frame, "liplab:weights has 5 frames, the take has 4 (its other series)"),
    (_escape, "escape the dataset root"),
    (_units, "metersPerUnit is 1.0, expected 0.01"),
    (_quads, "Coarse: 3 faces are not triangles"),
    (_index, "face indices 1..99 outside 0..11"),
    (_lens, "USD lens attributes disagree with liplab:K"),
])
def test_damaged_take_is_reported(cli, tmp_path, damage, expected):
    ds, take_path = _dataset(tmp_path)
    _edit(take_path, damage)
    code, out, _ = cli("validate", ds.root)
    assert code == 1, out
    assert expected in out, out


def test_missing_assets_and_wrong_sizes(cli, tmp_path):
    ds, take_path = _dataset(tmp_path)
    frames = sorted((ds.root / "S1" / "frames" / "mono" / "T1").iterdir())
    frames[1].unlink()
    write_image(frames[-1], np.zeros((20, 16, 3), np.uint8))
    contour = sorted((ds.root / "S1" / "contours" / "mono" / "T1").iterdir())[0]
    contour.write_bytes(b"broken")
    code, out, _ = cli("validate", take_path)
    assert code == 1
    assert "camera mono frame: 1 file(s) missing (first: frame 1" in out
    assert "000003.png is 16x20, camera is 16x12" in out
    assert "contours" in out and "corrupt" in out


def test_corrupt_and_foreign_files(cli, tmp_path):
    ds, take_path = _dataset(tmp_path)
    data = take_path.read_bytes()
    take_path.write_bytes(data[:200])
    code, out, _ = cli("validate", ds.root)
    assert code == 1 and "T1.usdc" in out and "corrupt" in out
    # a foreign layer: OpenUSD's own validators (pxr.UsdValidation) report missing stage metadata
    foreign = tmp_path / "foreign.usda"
    foreign.write_text('#usda 1.0\ndef Xform "World" {\n def Mesh "m" {}\n}\n')
    code, out, _ = cli("validate", foreign)
    assert code == 1
    assert "[usdGeomValidators:StageMetadataChecker.MissingUpAxisMetadata]" in out
    assert "[usdValidation:StageMetadataChecker.MissingDefaultPrim]" in out
    assert cli("validate", tmp_path / "none")[0] == 2


def test_dataset_level_checks(cli, tmp_path):
    ds, _ = _dataset(tmp_path)
    (ds.root / "S9").mkdir()
    (ds.root / "S9" / "subject.usda").write_text((ds.root / "S1" / "subject.usda").read_text())
    (ds.root / "S1" / ".T1.abc.tmp.usdc").write_bytes(b"x")
    code, out, _ = cli("validate", ds.root)
    assert code == 0 and "S9: subject folder is not listed" in out and "leftover temporary file" in out
    assert cli("validate", ds.root, "--strict")[0] == 1
    # a listed subject whose folder vanished
    (ds.root / "S1" / "subject.usda").unlink()
    code, out, _ = cli("validate", ds.root)
    assert code == 1 and "subject S1 is listed but" in out
