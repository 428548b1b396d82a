"""`liplab export`: a take -> one self-contained USD for DCC tools (issue 8).

Oracles: the take's own arrays (points bit-exact, UVs, topology), normals from np.cross + np.add.at,
error maps from known offsets (correspondence) and brute-force point-to-triangle distances (surface),
the plate's corners projected back through the camera, pxr.UsdValidation on every export.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pxr import Sdf, Usd, UsdGeom, UsdShade, UsdUtils

from liplab.colour import srgb_to_linear
from liplab.dataset import Dataset
from liplab.dataset import export as ex
from liplab.dataset import export_author, export_write
from liplab.dataset.validate import usd_validation_errors
from liplab.errors import InputError
from liplab.geometry.mesh import normals_block, vertex_normals

ROOT = Path(__file__).resolve().parents[1]
from conftest import ensure_quick  # noqa: E402


def _quick() -> Path:
    return ensure_quick()


needs_quick = pytest.mark.usefixtures("quick_dataset")
START = 5  # a take that does not start at 0: time code = START + frame


def make_take(root: Path, *, coarse=True, corrected=True, correspondence=True, offsets=True, frames=6):
    """A dataset ``root`` with take S1/T1 built from datasets/quick/S1/test_01 (never written to).

    GroundTruth, UVs, the mono camera (+ one more) and its frames come from the quick take. Coarse and
    Corrected/rbf are the truth resampled into the tracker topology (the synthetic world's true
    embedding) plus known per-vertex offsets, so their correspondence error is exactly |offset|.
    Returns (take, info) with the arrays used.
    """
    QUICK = _quick()
    src = Dataset.open(QUICK).subject("S1").take("test_01")
    H = src.read_mesh("GroundTruth", 0, frames)
    hfaces = src.read_faces("GroundTruth")
    uv = src.read_uv("GroundTruth")
    model = np.load(QUICK / "tracker" / "model.npz")
    corr = np.load(QUICK / "truth" / "correspondence.npz")
    tri, bary = corr["tracker_tri_on_hq"], corr["tracker_bary_on_hq"]
    tfaces = model["faces"]
    Hhat = np.einsum("fvkc,vk->fvc", H.astype(np.float64)[:, hfaces[tri]], bary)
    rng = np.random.default_rng(7)
    V = len(tri)
    off_c = rng.standard_normal((frames, V, 3)) * (0.2 if offsets else 0.0)
    off_r = rng.standard_normal((frames, V, 3)) * (0.05 if offsets else 0.0)
    C = (Hhat + off_c).astype(np.float32)
    R = (Hhat + off_r).astype(np.float32)

    ds = Dataset.create(root)
    subj = ds.add_subject("S1")
    if correspondence:
        subj.write_arrays("correspondence", {"tri": tri.astype(np.int32), "bary": bary})
    take = subj.create_take("T1", fps=30, start=START)
    take.write_mesh("GroundTruth", H, hfaces, uv=uv)
    if coarse:
        take.write_mesh("Coarse", C, tfaces)
    if corrected:
        take.write_mesh("Corrected/rbf", R, tfaces)
    for cam in ("mono", "face_left_a"):
        take.write_camera(src.read_camera(cam))
    frames_dir = take.default_asset_dir("mono", "frame")
    frames_dir.mkdir(parents=True)
    paths = []
    for i, f in enumerate(src.assets("mono", "frame")[:frames]):
        dst = frames_dir / f"{i:06d}.png"
        shutil.copyfile(f, dst)
        paths.append(dst)
    take.write_assets("mono", "frame", paths)
    take.save()
    take = ds.subject("S1").take("T1")
    # errors as stored: float32 points minus the float64 resampled truth
    info = {"H": H, "hfaces": hfaces, "uv": uv, "tfaces": tfaces, "tri": tri, "bary": bary,
            "C": C, "R": R, "err_C": np.linalg.norm(C - Hhat, axis=-1), "err_R": np.linalg.norm(R - Hhat, axis=-1),
            "frames_src": paths}
    return take, info


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    return make_take(tmp_path_factory.mktemp("export") / "ds")


@pytest.fixture
def out_dir(tmp_path):
    d = tmp_path / "out"
    d.mkdir()
    return d


def fresh_stage(path) -> Usd.Stage:
    """A stage read from disk now (never a stale layer from the registry)."""
    layer = Sdf.Layer.Find(str(path))
    if layer is not None:
        layer.Reload(force=True)
    return Usd.Stage.Open(str(path), Usd.Stage.LoadAll)


def normals_oracle(p, faces):
    fn = np.cross(p[faces[:, 1]] - p[faces[:, 0]], p[faces[:, 2]] - p[faces[:, 0]]).astype(np.float64)
    vn = np.zeros(p.shape, np.float64)
    for k in range(3):
        np.add.at(vn, faces[:, k], fn)
    n = np.linalg.norm(vn, axis=1, keepdims=True)
    return vn / np.where(n == 0, 1, n)


def assert_valid(path):
    errs = [e for e in usd_validation_errors(path) if e[0] == "error"]
    assert not errs, errs


# ---------------------------------------------------------------------- the exported stage
def test_export_usdc_meshes_metadata_cameras(built, out_dir):
    take, info = built
    res = ex.export_take(take, out_dir / "take.usdc")
    assert res.meshes == ["GroundTruth", "Coarse", "Corrected/rbf"]
    assert res.files == [out_dir / "take.usdc"] and sorted(os.listdir(out_dir)) == ["take.usdc"]
    assert_valid(res.path)
    stage = fresh_stage(res.path)
    F = len(info["H"])
    assert UsdGeom.GetStageMetersPerUnit(stage) == 0.01 and UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y
    assert stage.GetTimeCodesPerSecond() == stage.GetFramesPerSecond() == 30
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (START, START + F - 1)
    assert stage.GetDefaultPrim().GetPath() == Sdf.Path("/Take")
    assert stage.GetPrimAtPath("/Take").GetAttribute("liplab:format").Get() == "liplab-export"
    assert Usd.ModelAPI(stage.GetPrimAtPath("/Take")).GetKind() == "assembly"
    assert Usd.ModelAPI(stage.GetPrimAtPath("/Take/Geometry")).GetKind() == "component"
    assert stage.GetPrimAtPath("/Take/Geometry").IsModel()
    # self-contained: no asset dependency at all without a plate
    layers, assets, unresolved = UsdUtils.ComputeAllDependencies(str(res.path))
    assert [Path(lay.realPath) for lay in layers] == [res.path] and not assets and not unresolved
    for which, faces, pts in (("GroundTruth", info["hfaces"], info["H"]), ("Coarse", info["tfaces"], info["C"]),
                              ("Corrected/rbf", info["tfaces"], info["R"])):
        mesh = UsdGeom.Mesh(stage.GetPrimAtPath(f"/Take/Geometry/{ex.export_prim_name(which)}"))
        assert mesh, which
        assert np.array_equal(np.asarray(mesh.GetFaceVertexIndicesAttr().Get()).reshape(-1, 3), faces)
        assert not mesh.GetFaceVertexIndicesAttr().ValueMightBeTimeVarying()
        assert mesh.GetSubdivisionSchemeAttr().Get() == "none"
        pa, ea, na = mesh.GetPointsAttr(), mesh.GetExtentAttr(), mesh.GetNormalsAttr()
        assert pa.GetTimeSamples() == [float(START + i) for i in range(F)]
        assert mesh.GetNormalsInterpolation() == UsdGeom.Tokens.vertex
        for i in range(F):
            t = START + i
            p = np.asarray(pa.Get(t))
            assert np.array_equal(p, pts[i]), (which, i)  # bit-exact float32
            assert np.array_equal(np.asarray(ea.Get(t)), np.stack([pts[i].min(0), pts[i].max(0)]))
            assert np.allclose(np.asarray(na.Get(t)), normals_oracle(pts[i], faces), atol=2e-5)
        assert mesh.GetPrim().GetAttribute("liplab:which").Get() == which
    gt = UsdGeom.PrimvarsAPI(stage.GetPrimAtPath("/Take/Geometry/GroundTruth")).GetPrimvar("st")
    assert gt.GetInterpolation() == UsdGeom.Tokens.faceVarying
    assert np.array_equal(np.asarray(gt.ComputeFlattened()).reshape(-1, 3, 2), info["uv"])
    assert not UsdGeom.PrimvarsAPI(stage.GetPrimAtPath("/Take/Geometry/Coarse")).GetPrimvar("st")
    # cameras: the calibration's focal length and apertures, and the same PinholeCamera back
    from liplab.dataset.cameras import camera_from_usd

    for name in ("mono", "face_left_a"):
        cam = take.read_camera(name)
        prim = stage.GetPrimAtPath(f"/Take/Cameras/{name}")
        uc = UsdGeom.Camera(prim)
        pitch = 36.0 / cam.width
        assert uc.GetFocalLengthAttr().Get() == pytest.approx(cam.K[0, 0] * pitch, rel=1e-6)
        assert uc.GetHorizontalApertureAttr().Get() == pytest.approx(36.0, rel=1e-6)
        assert uc.GetVerticalApertureAttr().Get() == pytest.approx(cam.height * pitch, rel=1e-6)
        back = camera_from_usd(prim)
        assert np.allclose(back.K, cam.K) and np.allclose(back.R, cam.R) and np.allclose(back.t, cam.t)


def test_formats_round_trip_and_validate(built, out_dir):
    take, info = built
    for name in ("take.usda", "take.usd", "take.usdz"):
        res = ex.export_take(take, out_dir / name, what="truth,base")
        assert res.meshes == ["GroundTruth", "Coarse"]
        assert_valid(res.path)
        stage = fresh_stage(res.path)
        pa = UsdGeom.Mesh(stage.GetPrimAtPath("/Take/Geometry/Coarse")).GetPointsAttr()
        assert all(np.array_equal(np.asarray(pa.Get(START + i)), info["C"][i]) for i in range(len(info["C"])))
        assert not stage.GetPrimAtPath("/Take/Geometry/Corrected_rbf")
    assert Sdf.FileFormat.FindByExtension("usda").CanRead(str(out_dir / "take.usda"))
    assert (out_dir / "take.usd").read_bytes()[:8] == b"PXR-USDC"  # .usd is written as crate
    assert Sdf.ZipFile.Open(str(out_dir / "take.usdz")).GetFileNames() == ["take.usdc"]
    assert sorted(os.listdir(out_dir)) == ["take.usd", "take.usda", "take.usdz"]


def test_value_clips(built, out_dir):
    take, info = built
    F = len(info["H"])
    res = ex.export_take(take, out_dir / "take.usdc", clips=4, what="truth,corrected")
    assert res.clips == 2
    clip_dir = out_dir / "take_clips"
    assert sorted(os.listdir(clip_dir)) == ["clip_0000.usdc", "clip_0001.usdc", "manifest.usda"]
    assert_valid(res.path)
    main = Sdf.Layer.OpenAsAnonymous(str(res.path))
    assert main.GetNumTimeSamplesForPath("/Take/Geometry/GroundTruth.points") == 0  # all in the clips
    stage = fresh_stage(res.path)
    clips = Usd.ClipsAPI(stage.GetPrimAtPath("/Take/Geometry"))
    assert [p.path for p in clips.GetClipAssetPaths()] == ["./take_clips/clip_0000.usdc", "./take_clips/clip_0001.usdc"]
    assert [tuple(a) for a in clips.GetClipActive()] == [(START, 0), (START + 4, 1)]
    for which, pts, faces in (("GroundTruth", info["H"], info["hfaces"]), ("Corrected_rbf", info["R"], info["tfaces"])):
        mesh = UsdGeom.Mesh(stage.GetPrimAtPath(f"/Take/Geometry/{which}"))
        assert mesh.GetPointsAttr().ValueMightBeTimeVarying()
        for i in range(F):
            assert np.array_equal(np.asarray(mesh.GetPointsAttr().Get(START + i)), pts[i]), (which, i)
            assert np.allclose(np.asarray(mesh.GetNormalsAttr().Get(START + i)), normals_oracle(pts[i], faces),
                               atol=2e-5)
    # a clip layer holds only its own frames
    c1 = Sdf.Layer.OpenAsAnonymous(str(clip_dir / "clip_0001.usdc"))
    assert list(c1.ListTimeSamplesForPath("/Take/Geometry/GroundTruth.points")) == [START + 4.0, START + 5.0]
    # usdz packages the clips; the composed animation is the same
    res = ex.export_take(take, out_dir / "take.usdz", clips=4, what="truth")
    assert_valid(res.path)
    names = Sdf.ZipFile.Open(str(res.path)).GetFileNames()
    assert names[0] == "take.usdc" and "take_clips/clip_0001.usdc" in names and "take_clips/manifest.usda" in names
    stage = fresh_stage(res.path)  # keep the stage alive while using its prims
    pa = UsdGeom.Mesh(stage.GetPrimAtPath("/Take/Geometry/GroundTruth")).GetPointsAttr()
    assert np.array_equal(np.asarray(pa.Get(START + F - 1)), info["H"][-1])
    assert sorted(os.listdir(out_dir)) == ["take.usdc", "take.usdz", "take_clips"]


# ---------------------------------------------------------------------- error maps
def test_error_map_correspondence(built, out_dir):
    take, info = built
    res = ex.export_take(take, out_dir / "err.usdc", error_map=True)
    assert res.error_metric == "correspondence"
    assert_valid(res.path)
    stage = fresh_stage(res.path)
    vmax = res.error_range_cm[1]
    assert list(stage.GetRootLayer().customLayerData["liplab:errorRangeCm"]) == pytest.approx([0.0, vmax])
    allerr = np.concatenate([info["err_C"].ravel(), info["err_R"].ravel()])
    assert np.percentile(allerr, 99) <= vmax <= 1.1 * np.percentile(allerr, 99)
    import matplotlib

    for which, err in (("Coarse", info["err_C"]), ("Corrected_rbf", info["err_R"])):
        prim = stage.GetPrimAtPath(f"/Take/Geometry/{which}")
        assert tuple(prim.GetAttribute("liplab:errorRangeCm").Get()) == pytest.approx((0.0, vmax))
        assert prim.GetAttribute("liplab:errorMetric").Get() == "correspondence"
        api = UsdGeom.PrimvarsAPI(prim)
        e_pv, c_pv = api.GetPrimvar("liplab:errorCm"), api.GetPrimvar("displayColor")
        assert e_pv.GetInterpolation() == c_pv.GetInterpolation() == UsdGeom.Tokens.vertex
        assert e_pv.GetAttr().GetName() == "primvars:liplab:errorCm"
        for i in range(len(err)):
            got = np.asarray(e_pv.Get(START + i))
            assert np.allclose(got, err[i], atol=1e-5), which
            ref = srgb_to_linear(matplotlib.colormaps["viridis"](got.astype(np.float64) / vmax)[:, :3])
            assert np.abs(np.asarray(c_pv.Get(START + i)) - ref).max() < 1e-6
    # the truth keeps a constant colour
    gt = UsdGeom.PrimvarsAPI(stage.GetPrimAtPath("/Take/Geometry/GroundTruth")).GetPrimvar("displayColor")
    assert gt.GetInterpolation() == UsdGeom.Tokens.constant and not gt.ValueMightBeTimeVarying()


def _point_triangle_distance(p, A, B, C):
    """Brute-force distance of point p (3,) to triangles (T, 3) each: closest point by regions (Ericson)."""
    ab, ac, ap = B - A, C - A, p - A
    d1, d2 = (ab * ap).sum(1), (ac * ap).sum(1)
    bp = p - B
    d3, d4 = (ab * bp).sum(1), (ac * bp).sum(1)
    cp = p - C
    d5, d6 = (ab * cp).sum(1), (ac * cp).sum(1)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = 1.0 / (va + vb + vc)
        v, w = vb * denom, vc * denom
        q = A + ab * v[:, None] + ac * w[:, None]  # interior
        t_ab = d1 / (d1 - d3)
        t_ac = d2 / (d2 - d6)
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
    q = np.where(((vc <= 0) & (d1 >= 0) & (d3 <= 0))[:, None], A + ab * t_ab[:, None], q)
    q = np.where(((vb <= 0) & (d2 >= 0) & (d6 <= 0))[:, None], A + ac * t_ac[:, None], q)
    q = np.where(((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0))[:, None], B + (C - B) * t_bc[:, None], q)
    q = np.where(((d6 >= 0) & (d5 <= d6))[:, None], C, q)
    q = np.where(((d3 >= 0) & (d4 <= d3))[:, None], B, q)
    q = np.where(((d1 <= 0) & (d2 <= 0))[:, None], A, q)
    return np.linalg.norm(q - p, axis=1).min()


def test_error_map_surface_distance(tmp_path, out_dir):
    take, info = make_take(tmp_path / "ds", correspondence=False, frames=2)
    # auto falls back to the surface distance without a registration embedding; asking for the
    # correspondence explicitly is a clear error
    with pytest.raises(InputError, match="no registration embedding"):
        ex.export_take(take, out_dir / "x.usdc", error_map=True, error_metric="correspondence")
    res = ex.export_take(take, out_dir / "err.usdc", error_map=True, what="base", error_range=0.5)
    assert res.error_metric == "surface" and res.error_range_cm == (0.0, 0.5)
    stage = fresh_stage(res.path)
    pv = UsdGeom.PrimvarsAPI(stage.GetPrimAtPath("/Take/Geometry/Coarse")).GetPrimvar("liplab:errorCm")
    rng = np.random.default_rng(1)
    H, hf = info["H"].astype(np.float64), info["hfaces"]
    for f in range(2):
        got = np.asarray(pv.Get(START + f))
        assert np.all(got <= info["err_C"][f] + 1e-4)  # a lower bound of the correspondence error
        for v in rng.choice(len(got), 25, replace=False):
            ref = _point_triangle_distance(info["C"][f, v].astype(np.float64), H[f, hf[:, 0]], H[f, hf[:, 1]],
                                           H[f, hf[:, 2]])
            assert got[v] == pytest.approx(ref, abs=2e-5)
    # points on the truth surface have (near) zero error
    take0, _ = make_take(tmp_path / "ds0", correspondence=False, frames=1, offsets=False, corrected=False)
    res = ex.export_take(take0, out_dir / "zero.usdc", error_map=True, error_metric="surface")
    stage = fresh_stage(res.path)
    pv = UsdGeom.PrimvarsAPI(stage.GetPrimAtPath("/Take/Geometry/Coarse")).GetPrimvar("liplab:errorCm")
    assert np.asarray(pv.Get(START)).max() < 1e-4


# ---------------------------------------------------------------------- the plate
def test_plate_behind_face_fills_camera(built, out_dir):
    take, info = built
    F = len(info["H"])
    res = ex.export_take(take, out_dir / "take.usda", plate=True)
    assert res.plate == "mono"
    assert_valid(res.path)
    stage = fresh_stage(res.path)
    cam = take.read_camera("mono")
    pts = np.asarray(UsdGeom.Mesh(stage.GetPrimAtPath("/Take/Plate/Image")).GetPointsAttr().Get(), np.float64)
    px = cam.project(pts)
    corners = np.array([[-0.5, cam.height - 0.5], [cam.width - 0.5, cam.height - 0.5], [cam.width - 0.5, -0.5],
                        [-0.5, -0.5]])
    assert np.allclose(px, corners, atol=1e-3)
    depth_plate = cam.world_to_camera(pts)[:, 2]
    depth_face = max(cam.world_to_camera(p.reshape(-1, 3).astype(np.float64))[:, 2].max()
                     for p in (info["H"], info["C"], info["R"]))
    assert np.all(depth_plate > depth_face)
    # texture: per-frame files (time samples) with the first frame as default, copied beside the export
    tex = UsdShade.Shader(stage.GetPrimAtPath("/Take/Plate/Looks/PlateMaterial/Frame"))
    file_attr = tex.GetInput("file").GetAttr()
    assert file_attr.GetTimeSamples() == [float(START + i) for i in range(F)]
    assert file_attr.Get().path == "./take_plate/000000.png"
    for i in (0, F - 1):
        ap = file_attr.Get(START + i)
        assert Path(ap.resolvedPath).read_bytes() == Path(info["frames_src"][i]).read_bytes()
        assert is_relative(ap.path)
    mat, _ = UsdShade.MaterialBindingAPI(stage.GetPrimAtPath("/Take/Plate/Image")).ComputeBoundMaterial()
    assert mat.GetPath() == Sdf.Path("/Take/Plate/Looks/PlateMaterial")
    assert sorted(os.listdir(out_dir / "take_plate")) == [f"{i:06d}.png" for i in range(F)]
    # the only dependencies are the copied plate frames, inside the output folder
    layers, assets, unresolved = UsdUtils.ComputeAllDependencies(str(res.path))
    assert not unresolved and all(Path(a).resolve().parent == (out_dir / "take_plate").resolve() for a in assets)
    # moving the export and its plate folder together keeps it valid
    moved = out_dir / "moved"
    moved.mkdir()
    shutil.move(str(out_dir / "take.usda"), moved)
    shutil.move(str(out_dir / "take_plate"), moved)
    assert_valid(moved / "take.usda")
    # usdz: the frames are inside the package
    res = ex.export_take(take, out_dir / "take.usdz", plate="mono", what="truth")
    assert_valid(res.path)
    names = Sdf.ZipFile.Open(str(res.path)).GetFileNames()
    assert names[0] == "take.usdc" and [n for n in names if n.startswith("take_plate/")] == \
        [f"take_plate/{i:06d}.png" for i in range(F)]
    assert not (out_dir / "take_plate").exists()


def is_relative(p: str) -> bool:
    return p.startswith("./") and ".." not in p


# ---------------------------------------------------------------------- selection and bad input
def test_select_meshes(built, tmp_path):
    take, _ = built
    assert ex.select_meshes(take) == ["GroundTruth", "Coarse", "Corrected/rbf"]
    assert ex.select_meshes(take, "corrected,truth") == ["GroundTruth", "Corrected/rbf"]
    assert ex.select_meshes(take, None, "rbf") == ["GroundTruth", "Coarse", "Corrected/rbf"]
    with pytest.raises(InputError, match="no corrected mesh of model 'affine'.*models: rbf"):
        ex.select_meshes(take, None, "affine")
    with pytest.raises(InputError, match="unknown mesh kind 'hq'"):
        ex.select_meshes(take, "hq")
    only_truth, _ = make_take(tmp_path / "ds", coarse=False, corrected=False, frames=1)
    assert ex.select_meshes(only_truth) == ["GroundTruth"]
    with pytest.raises(InputError, match=r"no Coarse \(base tracker\) mesh.*it has: GroundTruth"):
        ex.select_meshes(only_truth, "base")


def test_cli_export_and_bad_input(built, out_dir, cli, monkeypatch):
    take, _ = built
    spec = str(take.path.parent.parent / "S1" / "T1")  # DATASET/SUBJECT/TAKE
    code, out, err = cli("export", spec, "--out", out_dir / "a.usdc", "--what", "base,truth")
    assert code == 0, err
    assert out.strip() == str(out_dir / "a.usdc")
    assert "wrote" in err and "GroundTruth, Coarse x 6 frames at 30 fps" in err and "no errors" in err
    before = (out_dir / "a.usdc").read_bytes()

    def fails(*argv, match):
        code, out, err = cli("export", *argv)
        assert code == 2, (code, err)
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("liplab: error:") and match in lines[0], err
        assert "Traceback" not in err

    fails(spec, "--out", out_dir / "a.usdc", match="already exists (use --overwrite")
    assert (out_dir / "a.usdc").read_bytes() == before
    fails(spec, "--out", out_dir / "missing" / "a.usdc", match="output folder does not exist")
    fails(spec, "--out", out_dir / "a.abc", match="must end in .usd, .usda, .usdc, .usdz")
    fails(spec, "--out", out_dir / "b.usdc", "--model", "nope", match="no corrected mesh of model 'nope'")
    fails(str(take.path.parent.parent / "S1" / "T9"), "--out", out_dir / "b.usdc", match="no take 'T9'")
    fails(spec, "--out", out_dir / "b.usdc", "--clips", "0", "--what", "truth", "--error-map",
          match="add one of Coarse, Corrected/rbf to the export")
    fails(spec, "--out", out_dir / "b.usdc", "--clips", "-3", match="--clips must be a positive")
    fails(spec, "--out", out_dir / "b.usdc", "--plate", "face_left_a", match="has no calibrated frames")
    take_bytes = take.path.read_bytes()
    fails(spec, "--out", take.path, "--overwrite", match="onto its own file")
    fails(spec, "--out", take.path.parent / "exported.usdc", match="listed as a take")
    assert take.path.read_bytes() == take_bytes and not (take.path.parent / "exported.usdc").exists()
    # a take file path works too, --overwrite replaces
    code, _, err = cli("export", take.path, "--out", out_dir / "a.usdc", "--overwrite", "--what", "truth")
    assert code == 0, err
    assert (out_dir / "a.usdc").read_bytes() != before
    # no write permission (root ignores mode bits, so also simulate the check)
    ro = out_dir / "ro"
    ro.mkdir()
    if os.geteuid() != 0:
        ro.chmod(0o500)
        fails(spec, "--out", ro / "a.usdc", match="not writable")
        ro.chmod(0o700)
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda p, m, **kw: False if Path(p) == ro else real_access(p, m, **kw))
    fails(spec, "--out", ro / "a.usdc", match="output folder is not writable")
    monkeypatch.undo()
    assert sorted(os.listdir(out_dir)) == ["a.usdc", "ro"] and not os.listdir(ro)


def test_take_without_requested_mesh_cli(tmp_path, cli):
    take, _ = make_take(tmp_path / "ds", coarse=False, corrected=False, frames=1)
    out = tmp_path / "o.usdc"
    for what, match in (("base", "no Coarse (base tracker) mesh"), ("corrected", "no Corrected/<model> mesh")):
        code, _, err = cli("export", take.path, "--out", out, "--what", what)
        assert code == 2 and match in err and len(err.strip().splitlines()) == 1, err
    code, _, err = cli("export", take.path, "--out", out, "--error-map")
    assert code == 2 and "no base or corrected mesh to colour" in err
    assert not out.exists() and [p.name for p in tmp_path.iterdir()] == ["ds"]


@pytest.mark.parametrize("name,kw", [("f.usdc", {}), ("f.usdz", {"plate": True, "clips": 4}),
                                     ("f.usda", {"plate": True, "clips": 4})])
def test_failed_export_leaves_nothing(built, out_dir, monkeypatch, name, kw):
    take, _ = built
    # 1. a failure in the last step (validation of the written file) on a fresh output
    def boom(tmp, out):
        assert Path(tmp).exists() and Path(tmp).parent == out.parent
        raise InputError("simulated failure")

    monkeypatch.setattr(export_write, "_validate", boom)
    with pytest.raises(InputError, match="simulated"):
        ex.export_take(take, out_dir / name, what="truth", **kw)
    assert os.listdir(out_dir) == []
    # 2. the same failure while replacing a previous export: the old files stay as they were
    monkeypatch.undo()
    ex.export_take(take, out_dir / name, what="truth", **kw)
    snapshot = {p: p.read_bytes() for p in out_dir.rglob("*") if p.is_file()}
    monkeypatch.setattr(export_write, "_validate", boom)
    with pytest.raises(InputError, match="simulated"):
        ex.export_take(take, out_dir / name, what="truth,base", overwrite=True, **kw)
    assert {p: p.read_bytes() for p in out_dir.rglob("*") if p.is_file()} == snapshot
    # 3. Ctrl-C in the middle of authoring
    monkeypatch.undo()

    def interrupt(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(export_author, "_author_samples", interrupt)
    with pytest.raises(KeyboardInterrupt):
        ex.export_take(take, out_dir / name, overwrite=True, **kw)
    assert {p: p.read_bytes() for p in out_dir.rglob("*") if p.is_file()} == snapshot
    assert not [p for p in out_dir.iterdir() if p.name.startswith(".")]


def test_existing_sidecar_needs_overwrite(built, out_dir):
    take, _ = built
    (out_dir / "take_plate").mkdir()
    with pytest.raises(InputError, match="take_plate already exists"):
        ex.export_take(take, out_dir / "take.usdc", plate=True, what="truth")
    assert os.listdir(out_dir) == ["take_plate"]
    ex.export_take(take, out_dir / "take.usdc", plate=True, what="truth", overwrite=True)
    assert len(os.listdir(out_dir / "take_plate")) == 6


@pytest.mark.parametrize("workers,clips", [(1, None), (1, 7), (2, 7)])
def test_pipeline_blocks_many_frames(tmp_path, workers, clips):
    """Many small blocks (large T -> 8 frames per block), recycled buffers, blocks cut at clip ends."""
    from liplab.bench.suite_io import grid_sequence

    pts, faces = grid_sequence(40, 142)
    assert normals_block(len(faces)) == 8
    rng = np.random.default_rng(3)
    coarse = (pts * 1.5 + rng.normal(0, 0.01, pts.shape)).astype(np.float32)
    take = Dataset.create(tmp_path / "ds").add_subject("S1").create_take("T1", fps=24, start=-3)
    take.write_mesh("GroundTruth", pts, faces)
    take.write_mesh("Coarse", coarse, faces)
    take.save()
    res = ex.export_take(take, tmp_path / "o.usdc", clips=clips, workers=workers)
    stage = fresh_stage(res.path)
    for name, ref in (("GroundTruth", pts), ("Coarse", coarse)):
        mesh = UsdGeom.Mesh(stage.GetPrimAtPath(f"/Take/Geometry/{name}"))
        for i in range(len(ref)):
            t = -3 + i
            assert np.array_equal(np.asarray(mesh.GetPointsAttr().Get(t)), ref[i]), (name, i)
            assert np.array_equal(np.asarray(mesh.GetExtentAttr().Get(t)), np.stack([ref[i].min(0), ref[i].max(0)]))
            assert np.allclose(np.asarray(mesh.GetNormalsAttr().Get(t)), normals_oracle(ref[i], faces), atol=2e-5)


def test_nan_points_are_refused(tmp_path):
    take = Dataset.create(tmp_path / "ds").add_subject("S1").create_take("T1", fps=24)
    take.write_mesh("GroundTruth", np.zeros((3, 4, 3), np.float32) + np.arange(4)[:, None], [[0, 1, 2], [0, 2, 3]])
    take.save()
    # damage one frame behind the dataset layer's back, as a foreign tool could
    from pxr import Vt

    bad = np.zeros((4, 3), np.float32)
    bad[2, 1] = np.nan
    take.stage.GetAttributeAtPath("/Take/Capture/GroundTruth.points").Set(Vt.Vec3fArray.FromNumpy(bad), 1.0)
    with pytest.raises(InputError, match="GroundTruth frame 1 has NaN or Inf"):
        ex.export_take(take, tmp_path / "o.usdc")
    assert not (tmp_path / "o.usdc").exists() and [p.name for p in tmp_path.iterdir()] == ["ds"]


# ---------------------------------------------------------------------- numerics
@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 70), st.integers(4, 40))
def test_vertex_normals_match_oracle(seed, frames, V):
    rng = np.random.default_rng(seed)
    faces = rng.integers(0, V, (2 * V, 3))
    faces = faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])]
    if len(faces) == 0:
        faces = np.array([[0, 1, 2]])
    pts = (rng.standard_normal((frames, V, 3)) * 10).astype(np.float32)
    got = vertex_normals(pts, faces, dtype=np.float32, workers=2)
    for f in range(frames):
        ref = normals_oracle(pts[f], faces)
        ok = np.linalg.norm(ref, axis=1) > 0
        # nearly cancelling face normals make the direction ill-conditioned: compare where well defined
        fn = np.cross(pts[f][faces[:, 1]] - pts[f][faces[:, 0]], pts[f][faces[:, 2]] - pts[f][faces[:, 0]])
        mag = np.zeros(V)
        np.add.at(mag, faces.reshape(-1), np.repeat(np.linalg.norm(fn, axis=1), 3))
        vn = np.zeros((V, 3))
        for k in range(3):
            np.add.at(vn, faces[:, k], fn.astype(np.float64))
        good = ok & (np.linalg.norm(vn, axis=1) > 1e-3 * np.maximum(mag, 1e-30))
        assert np.allclose(got[f][good], ref[good], atol=1e-4)
        assert np.all(got[f][~ok] == 0)


@given(st.lists(st.floats(0, 100, allow_nan=False), min_size=1, max_size=50))
def test_auto_error_range_covers_99_percent(values):
    err = np.asarray(values)
    vmax = ex.auto_error_range([err])
    assert vmax > 0
    p99 = np.percentile(err, 99)
    if p99 > 0:
        assert p99 <= vmax <= 1.1 * max(p99, 1e-4)


def test_error_colors_are_viridis_linear():
    import matplotlib

    e = np.linspace(0, 2, 101)
    got = ex.error_colors(e, 1.0)
    ref = srgb_to_linear(matplotlib.colormaps["viridis"](np.clip(e, 0, 1))[:, :3])
    assert got.dtype == np.float32 and np.abs(got - ref).max() < 1e-6
    assert np.array_equal(got[50:], np.repeat(got[50:51], 51, axis=0))  # clipped above the range
