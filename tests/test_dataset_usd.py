"""Dataset / Subject / Take: round trips, schema, errors (liplab.dataset)."""

from __future__ import annotations

import os

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pxr import Sdf, Usd, UsdGeom

from liplab.dataset import MESH_PATHS, Dataset, Take
from liplab.errors import InputError


def _seq(F=4, V=12, T=10, seed=0):
    rng = np.random.default_rng(seed)
    return (rng.standard_normal((F, V, 3)) * 5).astype(np.float32), rng.integers(0, V, (T, 3))


@pytest.fixture
def ds(tmp_path):
    return Dataset.create(tmp_path / "ds", recipe_text="[world]\nseed = 1\n", provenance={"by": "test", "n": 2})


# ---------------------------------------------------------------------- dataset / subject
def test_dataset_create_open_and_metadata(ds, tmp_path):
    assert ds.subjects() == []
    s10, s2 = ds.add_subject("S10"), ds.add_subject("S2")
    assert ds.add_subject("S2").dir == s2.dir  # idempotent
    again = Dataset.open(tmp_path / "ds")
    assert again.subjects() == ["S2", "S10"]  # natural order
    assert again.recipe_text == "[world]\nseed = 1\n"
    assert again.provenance == {"by": "test", "n": 2}
    assert again.root == (tmp_path / "ds").resolve()
    assert s10.dir == again.root / "S10" and (s10.dir / "subject.usda").is_file()
    stage = Usd.Stage.Open(str(tmp_path / "ds" / "dataset.usda"))
    assert UsdGeom.GetStageMetersPerUnit(stage) == 0.01 and UsdGeom.GetStageUpAxis(stage) == "Y"
    assert stage.GetDefaultPrim().GetName() == "Dataset"
    with pytest.raises(InputError, match="no subject 'S3'"):
        again.subject("S3")


def test_dataset_open_errors(tmp_path):
    with pytest.raises(InputError, match="not found"):
        Dataset.open(tmp_path / "missing")
    (tmp_path / "plain").mkdir()
    with pytest.raises(InputError, match="not a liplab dataset"):
        Dataset.open(tmp_path / "plain")
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "dataset.usda").write_text("#usda 1.0\n( this is not valid\n")
    with pytest.raises(InputError, match="corrupt"):
        Dataset.open(tmp_path / "bad")
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "dataset.usda").write_text('#usda 1.0\ndef "Something" {}\n')
    with pytest.raises(InputError, match="not a liplab dataset"):
        Dataset.open(tmp_path / "other")


def test_dataset_create_refuses_to_clobber(tmp_path, ds):
    ds.add_subject("S1")
    with pytest.raises(InputError, match="already exists"):
        Dataset.create(ds.root)
    assert Dataset.open(ds.root).subjects() == ["S1"]
    fresh = Dataset.create(ds.root, overwrite=True)
    assert fresh.subjects() == [] and not (ds.root / "S1").exists()
    user = tmp_path / "user_data"
    user.mkdir()
    (user / "keep.txt").write_text("precious")
    with pytest.raises(InputError, match="not a liplab dataset"):
        Dataset.create(user, overwrite=True)
    assert (user / "keep.txt").read_text() == "precious"


def test_bad_names(ds):
    for bad in ("", "../x", "a/b", ".hidden"):
        with pytest.raises(InputError):
            ds.add_subject(bad)
    subj = ds.add_subject("S1")
    with pytest.raises(InputError):
        subj.create_take("../T1", fps=30)


def test_reference_round_trip(ds):
    subj = ds.add_subject("S1")
    pts, faces = _seq(1, 30, 40)
    rng = np.random.default_rng(1)
    lm = rng.standard_normal((68, 3))
    mask = rng.random(40) > 0.5
    uv = rng.random((30, 2)).astype(np.float32)
    subj.write_reference(pts[0], faces, uv=uv, landmarks=lm, mouth_mask=mask,
                         extra={"neutral_blend": rng.standard_normal((5, 30)).astype(np.float32)})
    ref = ds.subject("S1").read_reference()
    assert np.array_equal(ref["points"], pts[0]) and ref["points"].dtype == np.float32
    assert np.array_equal(ref["faces"], faces) and ref["faces"].dtype == np.int32
    assert np.array_equal(ref["uv"], uv)
    assert np.array_equal(ref["landmarks"], lm) and ref["landmarks"].dtype == np.float64
    assert np.array_equal(ref["mouth_mask"], mask) and ref["mouth_mask"].dtype == bool
    assert ref["neutral_blend"].shape == (5, 30)
    # a second subject object reads what the first wrote (no stale cache)
    subj.write_reference(pts[0] + 1, faces)
    ref2 = Dataset.open(ds.root).subject("S1").read_reference()
    assert np.array_equal(ref2["points"], pts[0] + 1) and ref2["landmarks"] is None
    with pytest.raises(InputError, match="NaN"):
        subj.write_reference(np.full((3, 3), np.nan), [[0, 1, 2]])
    with pytest.raises(InputError, match="no reference"):
        ds.add_subject("S2").read_reference()


DTYPES = ["float16", "float32", "float64", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32",
          "uint64", "bool"]


@settings(max_examples=25, deadline=None)
@given(dtype=st.sampled_from(DTYPES), shape=st.lists(st.integers(0, 4), min_size=0, max_size=3),
       seed=st.integers(0, 2**16))
def test_subject_arrays_round_trip_exact(tmp_path_factory, dtype, shape, seed):
    ds = Dataset.create(tmp_path_factory.mktemp("arr") / "ds")
    subj = ds.add_subject("S1")
    rng = np.random.default_rng(seed)
    arr = (rng.standard_normal(shape) * 100).astype(dtype)
    subj.write_arrays("tracker", {"identity": arr, "scalar": np.float64(seed)})
    got = Dataset.open(ds.root).subject("S1").read_arrays("tracker")
    assert got["identity"].dtype == arr.dtype and got["identity"].shape == arr.shape
    assert np.array_equal(got["identity"], arr)
    assert got["scalar"] == seed


def test_subject_arrays_errors(ds):
    subj = ds.add_subject("S1")
    with pytest.raises(InputError, match="no array group"):
        subj.read_arrays("nothing")
    with pytest.raises(InputError, match="not a valid name"):
        subj.write_arrays("bad-name", {"a": np.zeros(2)})
    with pytest.raises(InputError, match="dtype"):
        subj.write_arrays("g", {"a": np.zeros(2, dtype=complex)})
    subj.write_arrays("g", {"a": np.arange(3), "b": np.ones((2, 2))})
    subj.write_arrays("g", {"c": np.arange(2)})  # replaces the group
    assert set(subj.read_arrays("g")) == {"c"} and subj.array_groups() == ["g"]


# ---------------------------------------------------------------------- takes: meshes
def test_take_mesh_round_trip_and_schema(ds):
    subj = ds.add_subject("S1")
    take = subj.create_take("T1", fps=25, start=100)
    assert not (subj.dir / "T1.usdc").exists()  # appears on save
    pts, faces = _seq(6, 20, 15)
    uv = np.random.default_rng(2).random((15, 3, 2)).astype(np.float32)
    take.write_mesh("GroundTruth", pts, faces, uv=uv)
    take.write_mesh("Coarse", pts[:, :10] * 2, faces % 10)
    take.write_mesh("Corrected/rbf_ps", pts[:, :10], faces % 10)
    take.save()
    t = subj.take("T1")
    assert (t.fps, t.start, t.num_frames, t.end) == (25.0, 100, 6, 105)
    assert t.meshes() == ["GroundTruth", "Coarse", "Corrected/rbf_ps"]
    got = t.read_mesh("GroundTruth")
    assert got.dtype == np.float32 and np.array_equal(got, pts)
    assert np.array_equal(t.read_mesh("GroundTruth", 2, 5), pts[2:5])
    assert np.array_equal(t.read_mesh("Coarse", start=4), pts[4:, :10] * 2)
    assert t.read_faces("GroundTruth").dtype == np.int32 and np.array_equal(t.read_faces("GroundTruth"), faces)
    assert np.array_equal(t.read_uv("GroundTruth"), uv) and t.read_uv("Coarse") is None

    # the file itself, read with plain pxr: schema paths, metadata, time codes = start + i, extent
    stage = Usd.Stage.Open(str(subj.dir / "T1.usdc"))
    assert UsdGeom.GetStageMetersPerUnit(stage) == 0.01 and UsdGeom.GetStageUpAxis(stage) == "Y"
    assert stage.GetTimeCodesPerSecond() == stage.GetFramesPerSecond() == 25
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (100, 105)
    assert stage.GetDefaultPrim().GetPath() == Sdf.Path("/Take")
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(MESH_PATHS["GroundTruth"]))
    assert mesh and UsdGeom.Mesh(stage.GetPrimAtPath("/Take/Tracker/Coarse"))
    assert mesh.GetPointsAttr().GetTimeSamples() == [100.0 + i for i in range(6)]
    assert np.array_equal(np.asarray(mesh.GetPointsAttr().Get(103)), pts[3])
    assert list(mesh.GetFaceVertexCountsAttr().Get()) == [3] * 15
    assert mesh.GetSubdivisionSchemeAttr().Get() == "none"
    ext = np.asarray(mesh.GetExtentAttr().Get(102))
    assert np.allclose(ext, [pts[2].min(0), pts[2].max(0)])


@settings(max_examples=15, deadline=None)
@given(F=st.integers(1, 7), V=st.integers(3, 40), start=st.integers(-5, 50), seed=st.integers(0, 1000))
def test_take_mesh_property_round_trip(tmp_path_factory, F, V, start, seed):
    rng = np.random.default_rng(seed)
    pts = (rng.standard_normal((F, V, 3)) * 10 ** rng.uniform(-3, 3)).astype(np.float32)
    faces = rng.integers(0, V, (2 * V, 3))
    path = tmp_path_factory.mktemp("t") / "T.usdc"
    take = Take.create(path, fps=30, start=start)
    take.write_mesh("GroundTruth", pts, faces)
    take.save()
    t = Take.open(path)
    a, b = sorted(rng.integers(0, F + 1, 2))
    if a == b:
        a, b = 0, F
    assert np.array_equal(t.read_mesh("GroundTruth", a, b), pts[a:b])
    assert np.array_equal(t.read_faces("GroundTruth"), faces)


def test_take_mesh_errors(ds):
    take = ds.add_subject("S1").create_take("T1", fps=30)
    pts, faces = _seq(4, 12, 10)
    bad = pts.copy()
    bad[2, 5, 1] = np.nan
    with pytest.raises(InputError, match="frame 2 has NaN"):
        take.write_mesh("GroundTruth", bad, faces)
    with pytest.raises(InputError, match="face indices"):
        take.write_mesh("GroundTruth", pts, faces + 12)
    with pytest.raises(InputError, match=r"\(T, 3\)"):
        take.write_mesh("GroundTruth", pts, np.zeros((4, 4), int))
    with pytest.raises(InputError, match="unknown mesh"):
        take.write_mesh("Nope", pts, faces)
    with pytest.raises(InputError, match="shape"):
        take.write_mesh("GroundTruth", pts[0], faces)
    take.write_mesh("GroundTruth", pts, faces)
    with pytest.raises(InputError, match="already exists"):
        take.write_mesh("GroundTruth", pts, faces)
    take.write_mesh("GroundTruth", pts * 2, faces, overwrite=True)
    with pytest.raises(InputError, match="has 3 frames but the take has 4"):
        take.write_mesh("Coarse", pts[:3], faces)
    with pytest.raises(InputError, match="frames 2..5 are outside"):
        take.read_mesh("GroundTruth", 2, 6)
    with pytest.raises(InputError, match="no Coarse mesh"):
        take.read_mesh("Coarse")
    assert np.array_equal(take.read_mesh("GroundTruth"), pts * 2)


def test_create_take_existing_and_atomic_replace(ds):
    subj = ds.add_subject("S1")
    pts, faces = _seq()
    t = subj.create_take("T1", fps=30)
    t.write_mesh("GroundTruth", pts, faces)
    t.save()
    before = (subj.dir / "T1.usdc").read_bytes()
    with pytest.raises(InputError, match="already exists"):
        subj.create_take("T1", fps=30)
    t2 = subj.create_take("T1", fps=24, overwrite=True)
    assert (subj.dir / "T1.usdc").read_bytes() == before  # untouched until save
    t2.write_mesh("GroundTruth", pts[:2] + 1, faces)
    t2.save()
    fresh = subj.take("T1")  # the replaced file is read fresh (no stale layer cache)
    assert fresh.fps == 24 and fresh.num_frames == 2
    assert np.array_equal(fresh.read_mesh("GroundTruth"), pts[:2] + 1)
    assert subj.takes() == ["T1"]
    assert not [p for p in subj.dir.iterdir() if ".tmp" in p.name]


def test_take_open_errors(tmp_path, ds):
    with pytest.raises(InputError, match="not found"):
        Take.open(tmp_path / "nope.usdc")
    junk = tmp_path / "junk.usdc"
    junk.write_bytes(os.urandom(2000))
    with pytest.raises(InputError, match="corrupt"):
        Take.open(junk)
    subj = ds.add_subject("S1")
    t = subj.create_take("T1", fps=30)
    t.write_mesh("GroundTruth", *_seq(40, 300, 200))
    t.save()
    data = (subj.dir / "T1.usdc").read_bytes()
    trunc = tmp_path / "trunc.usdc"
    trunc.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError):
        Take.open(trunc).read_mesh("GroundTruth")
    other = tmp_path / "other.usda"
    other.write_text('#usda 1.0\ndef Xform "World" {}\n')
    with pytest.raises(InputError, match="not a liplab take"):
        Take.open(other)


# ---------------------------------------------------------------------- takes: generic data
def test_frame_data_round_trip(ds):
    take = ds.add_subject("S1").create_take("T1", fps=30, start=3)
    rng = np.random.default_rng(3)
    F = 5
    pose = np.tile(np.eye(4), (F, 1, 1))
    pose[:, :3, 3] = rng.standard_normal((F, 3))
    weights = rng.random((F, 75)).astype(np.float32)
    lms = rng.random((F, 68, 2)) * 640
    ids = rng.integers(0, 9, F).astype(np.int16)
    flags = rng.random((F, 3)) > 0.5
    take.write_frame_data("Tracker/Coarse", "pose", pose)
    take.write_frame_data("Tracker/Coarse", "weights", weights)
    take.write_frame_data("Capture/Cameras/mono", "landmarks", lms)
    take.write_frame_data("Capture/Cameras/mono", "ids", ids)
    take.write_frame_data("Capture/Cameras/mono", "flags", flags)
    take.save()
    t = Take.open(take.path)
    for prim, name, arr in [("Tracker/Coarse", "pose", pose), ("Tracker/Coarse", "weights", weights),
                            ("Capture/Cameras/mono", "landmarks", lms), ("Capture/Cameras/mono", "ids", ids),
                            ("Capture/Cameras/mono", "flags", flags)]:
        got = t.read_frame_data(prim, name)
        assert got.dtype == arr.dtype and got.shape == arr.shape and np.array_equal(got, arr), name
    assert t.num_frames == F
    # poses are real USD matrices (row-vector convention): the translation is where USD expects it
    attr = t.stage.GetAttributeAtPath("/Take/Tracker/Coarse.liplab:pose")
    assert np.allclose(list(attr.Get(4).ExtractTranslation()), pose[1, :3, 3])
    with pytest.raises(InputError, match="NaN"):
        t.write_frame_data("Tracker/Coarse", "weights", np.full((F, 2), np.nan))
    with pytest.raises(InputError, match="frames"):
        t.write_frame_data("Tracker/Coarse", "weights", weights[:3])
    with pytest.raises(InputError, match="no per-frame data"):
        t.read_frame_data("Tracker/Coarse", "missing")


def test_attributes_and_categories(ds):
    take = ds.add_subject("S1").create_take("T1", fps=30)
    take.write_mesh("GroundTruth", *_seq(3))
    values = {"detector": "rf-v1", "threshold": 0.125, "count": 7, "flag": True,
              "params": {"sigma": 0.1, "names": ["a", "b"]}, "matrix": np.arange(6, dtype=np.int64).reshape(2, 3)}
    for k, v in values.items():
        take.write_attribute("Tracker/Coarse", k, v)
    take.set_categories(["neutral", "rolling", "rolling"])
    with pytest.raises(InputError, match="2 category labels for 3 frames"):
        take.set_categories(["a", "b"])
    take.save()
    t = Take.open(take.path)
    for k, v in values.items():
        got = t.read_attribute("Tracker/Coarse", k)
        if isinstance(v, np.ndarray):
            assert got.dtype == v.dtype and np.array_equal(got, v)
        else:
            assert got == v and type(got) is type(v), k
    assert t.categories() == ["neutral", "rolling", "rolling"]
    with pytest.raises(InputError, match="no attribute"):
        t.read_attribute("", "nothing")
    with pytest.raises(InputError, match="cannot store"):
        t.write_attribute("", "x", object())


# ---------------------------------------------------------------------- takes: assets
def test_assets_relative_and_inside_root(ds, tmp_path):
    subj = ds.add_subject("S1")
    take = subj.create_take("T1", fps=30)
    d = take.default_asset_dir("mono", "frame")
    assert d == subj.dir / "frames" / "mono" / "T1"
    d.mkdir(parents=True)
    files = [d / f"{i:06d}.png" for i in range(3)]
    take.write_assets("mono", "frame", files)
    contours = [take.default_asset_path("mono", "contours", i) for i in range(3)]
    take.write_assets("mono", "contours", contours)
    take.save()
    t = subj.take("T1")
    assert t.cameras() == ["mono"] and t.asset_kinds("mono") == ["frame", "contours"]
    assert t.asset_strings("mono", "frame")[0] == "./frames/mono/T1/000000.png"
    assert t.assets("mono", "frame") == [f.resolve() for f in files]
    assert t.assets("mono", "contours")[2].name == "000002.exr"
    assert not t.has_calibration("mono")
    with pytest.raises(InputError, match="no calibration"):
        t.read_camera("mono")
    with pytest.raises(InputError, match="outside the dataset root"):
        t.write_assets("mono", "frame", [tmp_path / "elsewhere.png"] * 3)
    with pytest.raises(InputError, match="unknown asset kind"):
        t.write_assets("mono", "depth", files)
    with pytest.raises(InputError, match="has 2 frames"):
        t.write_assets("mono", "frameInpainted", files[:2])
    # a hand-edited take whose asset path escapes the root is refused on read
    attr = t.stage.GetAttributeAtPath("/Take/Capture/Cameras/mono.liplab:frame")
    attr.Set(Sdf.AssetPath("../../../etc/passwd"), 1)
    with pytest.raises(InputError, match="escapes the dataset root"):
        t.assets("mono", "frame")
    with pytest.raises(InputError, match="escapes"):
        ds.resolve_asset("../../x.png", subj.dir)
    assert ds.resolve_asset("./frames/a.png", subj.dir) == (subj.dir / "frames" / "a.png").resolve()


def test_take_open_finds_dataset_context(ds):
    subj = ds.add_subject("S1")
    take = subj.create_take("T1", fps=30)
    take.write_mesh("GroundTruth", *_seq())
    take.save()
    t = Take.open(subj.dir / "T1.usdc")
    assert t.subject is not None and t.subject.name == "S1" and t.root == ds.root
    assert t.name == "T1" and "frames=4" in repr(t)
