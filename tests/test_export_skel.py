"""`liplab export --as blendshapes`: the corrected mesh as a UsdSkel blendshape rig (issue 18).

Fixture: a copy of the quick dataset with S1 tracked, registered, a PS model trained (PCA features: no
contour maps needed) and applied to every S1 take (``Corrected/ps``: training takes corrected too) and
once more to test_01 only (``Corrected/solo``: no corrected training take).

Oracles: the tracker model and the subject's identity for the rest shape and the expression offsets;
pxr's own UsdSkel evaluation (BlendShapeQuery + SkinningQuery) for what the file means; the take's exact
corrected points for the residual; ``scipy.optimize.lsq_linear`` for the weight solve; a full-rank
corrective basis of the take itself, which must reproduce the corrected mesh exactly (round trip).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from pxr import Sdf, Usd, UsdGeom, UsdSkel

from liplab.dataset import Dataset
from liplab.dataset import skel as sk
from liplab.dataset.validate import usd_validation_errors
from liplab.errors import InputError

TAKE = "S1/test_01"
TRAIN = ["S1/train_01_rolling", "S1/train_02_pucker", "S1/train_03_sticky", "S1/train_04_speech"]


def make_rigged(root: Path, quick: Path) -> Path:
    """Copy of the quick dataset: S1 tracked and corrected (models ``ps`` on every S1 take, ``solo`` on
    test_01 only)."""
    from liplab.cli import main

    shutil.copytree(quick, root)
    for argv in (["track", root, "--subjects", "S1"], ["correspond", root, "--subjects", "S1"],
                 ["train", root, "--subjects", "S1", "--features", "pca", "--out", root / "ps.npz"],
                 ["correct", root, "--subjects", "S1", "--model", root / "ps.npz"],
                 ["correct", root / "S1" / "test_01", "--model", root / "ps.npz", "--name", "solo"]):
        assert main([str(a) for a in argv]) == 0, argv
    return root


@pytest.fixture(scope="module")
def rigged(quick_dataset, tmp_path_factory):
    return make_rigged(tmp_path_factory.mktemp("skel") / "ds", quick_dataset)


def take_of(root: Path, label: str = TAKE):
    s, t = label.split("/")
    return Dataset.open(root).subject(s).take(t)


def fresh_stage(path) -> Usd.Stage:
    layer = Sdf.Layer.Find(str(path))
    if layer is not None:
        layer.Reload(force=True)
    return Usd.Stage.Open(str(path), Usd.Stage.LoadAll)


def usdskel_points(stage, t: float) -> np.ndarray:
    """(V, 3) world points of the rig mesh at time ``t``, evaluated by pxr.UsdSkel itself."""
    root = UsdSkel.Root(stage.GetPrimAtPath(sk.RIG))
    cache = UsdSkel.Cache()
    cache.Populate(root, Usd.PrimDefaultPredicate)
    (binding,) = cache.ComputeSkelBindings(root, Usd.PrimDefaultPredicate)
    skel_q = cache.GetSkelQuery(binding.GetSkeleton())
    (target,) = binding.GetSkinningTargets()
    bs_q = UsdSkel.BlendShapeQuery(UsdSkel.BindingAPI(target.GetPrim()))
    weights = skel_q.GetAnimQuery().ComputeBlendShapeWeights(t)
    mapper = target.GetBlendShapeMapper()
    if not mapper.IsIdentity():
        weights = mapper.Remap(weights)
    sub_w, bs_i, sub_i = bs_q.ComputeSubShapeWeights(weights)
    pts = UsdGeom.Mesh(target.GetPrim()).GetPointsAttr().Get(t)
    assert bs_q.ComputeDeformedPoints(sub_w, bs_i, sub_i, bs_q.ComputeBlendShapePointIndices(),
                                      bs_q.ComputeSubShapePointOffsets(), pts)
    assert target.ComputeSkinnedPoints(skel_q.ComputeSkinningTransforms(t), pts, t)
    l2w = np.array(UsdGeom.Xformable(skel_q.GetPrim()).ComputeLocalToWorldTransform(t))  # row vectors
    P = np.asarray(pts, np.float64)
    return P @ l2w[:3, :3] + l2w[3, :3]


def read_rig(stage, which="Corrected_ps") -> dict:
    """The rig as authored, in float64: rest, dense offsets, weights and joint transforms per frame."""
    mesh = stage.GetPrimAtPath(f"{sk.RIG}/{which}")
    binding = UsdSkel.BindingAPI(mesh)
    names = list(binding.GetBlendShapesAttr().Get())
    rest = np.asarray(UsdGeom.Mesh(mesh).GetPointsAttr().Get(), np.float64)
    offsets = np.zeros((len(names), len(rest), 3))
    for k, path in enumerate(binding.GetBlendShapeTargetsRel().GetTargets()):
        bs = UsdSkel.BlendShape(stage.GetPrimAtPath(path))
        assert path.name == names[k]
        offsets[k, np.asarray(bs.GetPointIndicesAttr().Get())] = np.asarray(bs.GetOffsetsAttr().Get())
    anim = UsdSkel.Animation(stage.GetPrimAtPath(sk.ANIMATION))
    assert list(anim.GetBlendShapesAttr().Get()) == names
    times = anim.GetBlendShapeWeightsAttr().GetTimeSamples()
    W = np.array([np.asarray(anim.GetBlendShapeWeightsAttr().Get(t), np.float64) for t in times])
    q = np.array([np.asarray(anim.GetRotationsAttr().Get(t), np.float64)[0] for t in times])
    tr = np.array([np.asarray(anim.GetTranslationsAttr().Get(t), np.float64)[0] for t in times])
    sc = np.array([np.asarray(anim.GetScalesAttr().Get(t), np.float64)[0] for t in times])
    J = np.zeros((len(times), 4, 4))
    J[:, :3, :3] = sk.quat_matrix(q) * sc[:, None, :]
    J[:, :3, 3], J[:, 3, 3] = tr, 1.0
    kinds = [stage.GetPrimAtPath(p).GetAttribute("liplab:shapeKind").Get()
             for p in binding.GetBlendShapeTargetsRel().GetTargets()]
    return {"names": names, "rest": rest, "offsets": offsets, "W": W, "J": J, "times": times, "kinds": kinds,
            "mesh": mesh}


def evaluate(rig: dict) -> np.ndarray:
    """(F, V, 3) world points: the weights applied to the shapes, then the joint."""
    Y = rig["rest"] + np.einsum("fs,svc->fvc", rig["W"], rig["offsets"])
    return sk.apply_transform(rig["J"], Y)


def assert_valid(path):
    errs = [e for e in usd_validation_errors(path) if e[0] == "error"]
    assert not errs, errs


# ---------------------------------------------------------------------- the stage
@pytest.fixture(scope="module")
def exported(rigged, tmp_path_factory):
    out = tmp_path_factory.mktemp("rig") / "rig.usdc"
    res = sk.export_blendshapes(take_of(rigged), out, model="ps")
    return res, fresh_stage(out)


def test_rig_structure(rigged, exported):
    from liplab.face_model import FaceModel

    res, stage = exported
    take = take_of(rigged)
    F = take.num_frames
    assert_valid(res.path)
    assert res.files == [res.path] and os.listdir(res.path.parent) == ["rig.usdc"]
    assert UsdGeom.GetStageMetersPerUnit(stage) == 0.01 and UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y
    assert stage.GetTimeCodesPerSecond() == stage.GetFramesPerSecond() == take.fps
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (take.start, take.start + F - 1)
    assert stage.GetDefaultPrim().GetPath() == Sdf.Path("/Take")
    assert stage.GetPrimAtPath("/Take").GetAttribute("liplab:exportAs").Get() == "blendshapes"
    root = stage.GetPrimAtPath(sk.RIG)
    assert root.IsA(UsdSkel.Root) and Usd.ModelAPI(root).GetKind() == "component"
    skel = UsdSkel.Skeleton(stage.GetPrimAtPath(sk.SKELETON))
    assert list(skel.GetJointsAttr().Get()) == ["Head"]
    assert UsdSkel.BindingAPI(skel.GetPrim()).GetAnimationSourceRel().GetTargets() == [Sdf.Path(sk.ANIMATION)]
    rig = read_rig(stage)
    mesh = rig["mesh"]
    assert mesh.HasAPI(UsdSkel.BindingAPI)
    binding = UsdSkel.BindingAPI(mesh)
    assert binding.GetSkeletonRel().GetTargets() == [skel.GetPath()]
    ji, jw = binding.GetJointIndicesPrimvar(), binding.GetJointWeightsPrimvar()
    assert ji.GetInterpolation() == jw.GetInterpolation() == UsdGeom.Tokens.constant
    assert list(ji.Get()) == [0] and list(jw.Get()) == [1.0]
    # shapes: the tracker's 75 expression blendshapes (in model order) then the correctives
    fm = FaceModel.for_dataset(rigged)
    E = fm.n_blendshapes
    assert rig["kinds"] == ["expression"] * E + ["corrective"] * (len(rig["names"]) - E)
    assert rig["names"][:3] == ["jaw_open_0_33", "jaw_open_0_67", "jaw_open_1_00"]
    assert all(n.startswith("lipCorrective") for n in rig["names"][E:]) and res.correctives == 8
    assert stage.GetPrimAtPath(f"{sk.RIG}/Corrected_ps/jaw_open_0_33").GetAttribute(
        "liplab:sourceName").Get() == "jaw_open@0.33"
    # rest = the subject's tracker neutral, expression offsets = the model's blendshapes, both scaled to cm
    alpha = take.subject.read_arrays("tracker")["alpha"]
    poses = take.read_frame_data("Tracker/Coarse", "pose")
    s0 = float(np.median(np.cbrt(np.linalg.det(poses[:, :3, :3]))))
    assert mesh.GetAttribute("liplab:rigScaleCmPerModelUnit").Get() == pytest.approx(s0, rel=1e-12)
    neutral = fm.neutral + np.einsum("k,kvc->vc", alpha, fm.identity_basis)
    assert np.abs(rig["rest"] - s0 * neutral).max() < 1e-5
    assert np.abs(rig["offsets"][:E] - s0 * fm.blendshapes).max() < 1e-6
    assert np.array_equal(np.asarray(UsdGeom.Mesh(mesh).GetFaceVertexIndicesAttr().Get()).reshape(-1, 3), fm.faces)
    # the corrective source: the four corrected training takes of S1
    assert res.corrective_source == "training" and res.corrective_takes == TRAIN
    assert mesh.GetAttribute("liplab:correctiveSource").Get() == "training"
    assert list(mesh.GetAttribute("liplab:correctiveTakes").Get()) == TRAIN
    assert stage.GetRootLayer().customLayerData["liplab:correctiveSource"] == "training"
    # weights: time-sampled per frame, every one within its bounds
    assert rig["times"] == [float(take.start + i) for i in range(F)]
    assert rig["W"].min() >= 0 and rig["W"].max() <= 1
    assert mesh.GetAttribute("liplab:framesPerSecond").Get() == take.fps


def test_pose_on_root_joint(rigged, exported):
    """The joint carries the tracked pose with the rig scale taken out: rig space -> world."""
    res, stage = exported
    take = take_of(rigged)
    rig = read_rig(stage)
    poses = take.read_frame_data("Tracker/Coarse", "pose")
    s0 = rig["mesh"].GetAttribute("liplab:rigScaleCmPerModelUnit").Get()
    assert s0 == pytest.approx(0.1)  # the tracker model is in mm
    want = poses.copy()
    want[:, :3, :3] /= s0
    assert np.abs(rig["J"] - want).max() < 1e-6  # float32 quaternions and translations
    anim = UsdSkel.Animation(stage.GetPrimAtPath(sk.ANIMATION))
    assert all(np.array_equal(np.asarray(anim.GetScalesAttr().Get(t)), [[1, 1, 1]]) for t in rig["times"])
    assert res.frames == len(rig["times"])


def test_usdskel_evaluation_and_residual(rigged, exported):
    """pxr.UsdSkel's own evaluation = the weights applied to the shapes, and the corrected mesh within the
    stored per-frame residual (which is exactly the distance to the corrected mesh)."""
    res, stage = exported
    take = take_of(rigged)
    R = take.read_mesh("Corrected/ps").astype(np.float64)
    rig = read_rig(stage)
    ours = evaluate(rig)
    mesh = rig["mesh"]
    rmax, rmean = mesh.GetAttribute("liplab:residualMaxCm"), mesh.GetAttribute("liplab:residualMeanCm")
    for i, t in enumerate(rig["times"]):
        pxr_pts = usdskel_points(stage, t)
        assert np.abs(pxr_pts - ours[i]).max() < 1e-5, i  # UsdSkel computes in float32
        d = np.linalg.norm(ours[i] - R[i], axis=1)
        assert rmax.Get(t) == pytest.approx(d.max(), abs=1e-6) and rmean.Get(t) == pytest.approx(d.mean(), abs=1e-7)
        assert np.linalg.norm(pxr_pts - R[i], axis=1).max() <= rmax.Get(t) + 1e-5
    assert np.allclose(res.residual_max_cm, [rmax.Get(t) for t in rig["times"]])
    data = stage.GetRootLayer().customLayerData
    assert data["liplab:residualMaxCm"] == pytest.approx(float(res.residual_max_cm.max()))
    # the rig is far closer to the corrected mesh than the tracker's base mesh is
    C = take.read_mesh("Coarse").astype(np.float64)
    base = np.linalg.norm(C - R, axis=-1)
    assert res.residual_mean_cm.mean() < 0.25 * base.mean()
    assert res.residual_max_cm.max() < 0.5 * base.max()


def lsq_oracle(rigged, stage, take, frames, which="Corrected/ps", bounds=(0.0, 1.0)):
    """Weights of ``frames`` by scipy.optimize.lsq_linear on the problem rebuilt from the file and the take:
    the authored expression offsets and one column per corrective component (its positive shape, or its
    negative one), the tracker's weights as the ridge prior."""
    from scipy.optimize import lsq_linear

    rig = read_rig(stage, which.replace("/", "_"))
    names, kinds, O = rig["names"], rig["kinds"], rig["offsets"]
    E = kinds.count("expression")
    cols, lo, hi, comp = [], [], [], []
    for k in range(E):
        cols.append(O[k]), lo.append(bounds[0]), hi.append(bounds[1])
    groups = {}
    for k in range(E, len(names)):
        groups.setdefault(names[k].rsplit("_", 1)[0], {})[names[k].rsplit("_", 1)[1]] = k
    for g in groups.values():  # variable u = c / |a| of the column's own shape; the other shape is -ratio x it
        k = g.get("pos", g.get("neg"))
        other = g.get("neg") if "pos" in g else None
        ratio = np.linalg.norm(O[other]) / np.linalg.norm(O[k]) if other is not None else 0.0
        cols.append(O[k]), lo.append(-ratio), hi.append(1.0), comp.append((k, other, ratio))
    A = np.stack([c.reshape(-1) for c in cols], axis=1)
    d = (A * A).sum(axis=0)
    lam = sk.RIDGE * d * (np.arange(A.shape[1]) < E)
    w_track = take.read_frame_data("Tracker/Coarse", "weights").astype(np.float64)
    R = take.read_mesh(which).astype(np.float64)
    X = sk.apply_transform(sk.invert_similarity(rig["J"]), R)
    out = {}
    for f in frames:
        x0 = np.r_[np.clip(w_track[f], *bounds), np.zeros(len(comp))]
        Aa = np.vstack([A, np.diag(np.sqrt(lam))])
        ba = np.r_[(X[f] - rig["rest"]).reshape(-1), np.sqrt(lam) * x0]
        r = lsq_linear(Aa, ba, bounds=(np.array(lo), np.array(hi)), method="bvls", tol=1e-14, max_iter=5000)
        assert r.success
        w = np.zeros(len(names))
        w[:E] = r.x[:E]
        for u, (k, other, ratio) in zip(r.x[E:], comp):
            if u >= 0:
                w[k] = u
            else:
                w[other] = -u / ratio
        out[f] = (w, r.x, A, ba[:A.shape[0]])
    return rig, out


def test_weight_solve_matches_lsq_linear(rigged, exported):
    res, stage = exported
    take = take_of(rigged)
    frames = [0, 5, take.num_frames - 1]
    rig, oracle = lsq_oracle(rigged, stage, take, frames)
    for f in frames:
        w, x, A, b = oracle[f]
        # same weights (the problem is rebuilt from the float32 offsets: tiny differences)
        assert np.abs(rig["W"][f] - w).max() < 1e-5, f
        # and the same least-squares residual
        E = rig["kinds"].count("expression")
        ours = evaluate({**rig, "W": rig["W"][f:f + 1], "J": np.eye(4)[None]})[0].reshape(-1) - rig["rest"].reshape(-1)
        f_ours, f_oracle = np.sum((ours - b) ** 2), np.sum((A @ x - b) ** 2)
        assert f_ours == pytest.approx(f_oracle, rel=1e-6), f
        assert E == 75


def test_bounded_lsq_against_scipy():
    """The batched BVLS on its own: random rank-deficient problems, ridge, wide and tight boxes."""
    from scipy.optimize import lsq_linear

    rng = np.random.default_rng(3)
    for m, n, dep, bounds in ((200, 30, 4, (0.0, 1.0)), (400, 60, 8, (-0.5, 0.7)), (120, 12, 0, (-np.inf, 0.2))):
        A = rng.standard_normal((m, n)) * rng.uniform(0.1, 10, n)
        for j in range(dep):  # exact linear dependencies, as in the tracker's blendshapes
            A[:, n - 1 - j] = A[:, j] * (j + 1) / 3
        lam = 1e-4 * (A * A).sum(0)
        B = rng.standard_normal((16, m)) * 3
        x0 = rng.uniform(0, 0.2, (16, n))
        G = A.T @ A + np.diag(lam)
        H = B @ A + lam * x0
        lo, hi = np.full(n, bounds[0]), np.full(n, bounds[1])
        x, it, fallback = sk.bounded_lsq(G, H, lo, hi, start=x0)
        assert fallback == 0 and it < 200
        assert np.all(x >= lo) and np.all(x <= hi)
        for f in range(len(B)):
            Aa, ba = np.vstack([A, np.diag(np.sqrt(lam))]), np.r_[B[f], np.sqrt(lam) * x0[f]]
            ref = lsq_linear(Aa, ba, bounds=(lo, hi), method="bvls", tol=1e-14, max_iter=5000).x
            assert np.abs(x[f] - ref).max() < 1e-7 * (1 + np.abs(ref).max()), (m, n, f)


# ---------------------------------------------------------------------- corrective source, round trip
def test_correctives_from_the_take_itself_round_trip(rigged, tmp_path):
    """Without corrected training takes the correctives come from the take; a full-rank basis (as many
    components as frames) reproduces the corrected mesh exactly."""
    take = take_of(rigged)
    F = take.num_frames
    res = sk.export_blendshapes(take, tmp_path / "solo.usda", model="solo", correctives=sk.MAX_CORRECTIVES)
    assert res.corrective_source == "take" and res.corrective_takes == [TAKE] and res.correctives == F
    stage = fresh_stage(res.path)
    mesh = stage.GetPrimAtPath(f"{sk.RIG}/Corrected_solo")
    assert mesh.GetAttribute("liplab:correctiveSource").Get() == "take"
    assert stage.GetRootLayer().customLayerData["liplab:correctiveTakes"] == [TAKE]
    R = take.read_mesh("Corrected/solo").astype(np.float64)
    ours = evaluate(read_rig(stage, "Corrected_solo"))
    assert np.linalg.norm(ours - R, axis=-1).max() < 2e-5  # float32 offsets and weights
    assert res.residual_max_cm.max() < 2e-5
    # fewer components: a real residual, reported, and still far below the base tracker's error
    few = sk.export_blendshapes(take, tmp_path / "few.usdc", model="solo", correctives=2)
    C = take.read_mesh("Coarse").astype(np.float64)
    assert few.correctives == 2
    assert 2e-5 < few.residual_mean_cm.mean() < np.linalg.norm(C - R, axis=-1).mean()
    # and no correctives at all: the expression shapes alone
    none = sk.export_blendshapes(take, tmp_path / "none.usdc", model="solo", correctives=0)
    assert none.correctives == 0 and len(none.shape_names) == 75
    assert none.residual_mean_cm.mean() > few.residual_mean_cm.mean()
    assert_valid(none.path)


def test_wider_bounds(rigged, tmp_path):
    take = take_of(rigged)
    res = sk.export_blendshapes(take, tmp_path / "wide.usdc", model="ps", bounds="-0.5,1.5")
    stage = fresh_stage(res.path)
    rig = read_rig(stage)
    E = 75
    assert rig["W"][:, :E].min() >= -0.5 and rig["W"][:, :E].max() <= 1.5
    assert rig["W"][:, :E].min() < 0 or rig["W"][:, :E].max() > 1  # the box is used
    assert tuple(rig["mesh"].GetAttribute("liplab:expressionWeightBounds").Get()) == (-0.5, 1.5)
    narrow = sk.export_blendshapes(take, tmp_path / "narrow.usdc", model="ps")
    assert res.residual_mean_cm.mean() <= narrow.residual_mean_cm.mean() + 1e-9


# ---------------------------------------------------------------------- the residual layer
def test_keep_residual_point_cache_layer(rigged, tmp_path):
    take = take_of(rigged)
    R = take.read_mesh("Corrected/ps")
    res = sk.export_blendshapes(take, tmp_path / "rig.usda", model="ps", keep_residual=True)
    layer_file = tmp_path / "rig_residual" / "residual.usdc"
    assert res.files == [res.path, layer_file]
    assert sorted(os.listdir(tmp_path)) == ["rig.usda", "rig_residual"]
    assert_valid(res.path)
    stage = fresh_stage(res.path)
    assert list(stage.GetRootLayer().subLayerPaths) == ["./rig_residual/residual.usdc"]
    exact = UsdGeom.Mesh(stage.GetPrimAtPath("/Take/Residual/Corrected_ps_exact"))
    err = UsdGeom.PrimvarsAPI(exact).GetPrimvar("liplab:residualCm")
    rig = read_rig(stage)
    ours = evaluate(rig)
    for i, t in enumerate(rig["times"]):
        assert np.array_equal(np.asarray(exact.GetPointsAttr().Get(t)), R[i])  # the take's points, bit-exact
        assert np.allclose(np.asarray(err.Get(t)), np.linalg.norm(ours[i] - R[i], axis=1), atol=1e-6)
    # muting the layer leaves the rig alone
    stage.MuteLayer(str(layer_file))
    assert not stage.GetPrimAtPath("/Take/Residual/Corrected_ps_exact")
    assert stage.GetPrimAtPath(f"{sk.RIG}/Corrected_ps")
    # usdz: packaged inside
    res = sk.export_blendshapes(take, tmp_path / "rig.usdz", model="ps", keep_residual=True, overwrite=True)
    assert Sdf.ZipFile.Open(str(res.path)).GetFileNames() == ["rig.usdc", "rig_residual/residual.usdc"]
    assert_valid(res.path)
    stage = fresh_stage(res.path)
    pts = UsdGeom.Mesh(stage.GetPrimAtPath("/Take/Residual/Corrected_ps_exact")).GetPointsAttr()
    assert np.array_equal(np.asarray(pts.Get(rig["times"][-1])), R[-1])


# ---------------------------------------------------------------------- CLI and bad input
def test_cli_blendshapes(rigged, tmp_path, cli):
    spec = rigged / "S1" / "test_01"
    code, out, err = cli("export", spec, "--as", "blendshapes", "--model", "ps", "--out", tmp_path / "r.usdc")
    assert code == 0, err
    assert out.strip() == str(tmp_path / "r.usdc")
    import re

    assert re.search(r"blendshape rig of Corrected/ps: 75 expression \+ 1[0-6] corrective blend shapes", err), err
    assert "8 PCA components of 4 corrected training take(s)" in err
    assert "residual to the exact Corrected/ps" in err and "per-frame max residual (cm):" in err
    assert "pxr.UsdValidation: no errors" in err
    res = sk.export_blendshapes(take_of(rigged), tmp_path / "same.usdc", model="ps")
    assert f"max {res.residual_max_cm.max():.3g} (frame {int(np.argmax(res.residual_max_cm))})" in err
    code, out, err = cli("export", spec, "--as", "blendshapes", "--model", "solo", "--out", tmp_path / "s.usdc",
                         "--correctives", "3", "--bounds", "0,1", "--keep-residual")
    assert code == 0, err
    assert "3 PCA components of the take itself (no corrected training take)" in err
    assert (tmp_path / "s_residual" / "residual.usdc").is_file()


def test_bad_input(rigged, tmp_path, cli):
    spec = rigged / "S1" / "test_01"
    out_dir = tmp_path / "out"
    out_dir.mkdir()

    def fails(*argv, match):
        code, out, err = cli("export", *argv)
        assert code == 2, (code, err)
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("liplab: error:") and match in lines[0], err
        assert os.listdir(out_dir) == [], os.listdir(out_dir)  # nothing written

    rig = ("--as", "blendshapes", "--out", out_dir / "r.usdc")
    fails(spec, *rig, match="several corrected models (ps, solo): choose one with --model")
    fails(spec, *rig, "--model", "nope", match="has no corrected mesh of model 'nope' (models: ps, solo)")
    fails(rigged / "S4" / "test_01", *rig, match="has no corrected mesh to export as blendshapes")
    fails(spec, *rig, "--model", "ps", "--bounds", "1,0", match="LO must be below HI")
    fails(spec, *rig, "--model", "ps", "--bounds", "0.2,1", match="must contain 0")
    fails(spec, *rig, "--model", "ps", "--bounds=-20,1", match="within [-10, 10]")
    fails(spec, *rig, "--model", "ps", "--bounds", "0,x", match="LO,HI (two numbers)")
    fails(spec, *rig, "--model", "ps", "--bounds", "0,nan", match="must be finite")
    fails(spec, *rig, "--model", "ps", "--correctives", "-1", match="--correctives must be a whole number")
    fails(spec, *rig, "--model", "ps", "--correctives", "65", match="in 0..64")
    fails(spec, *rig, "--model", "ps", "--plate", match="--plate cannot be used with --as blendshapes")
    fails(spec, *rig, "--model", "ps", "--what", "base", "--error-map", match="--what, --error-map cannot be used")
    fails(spec, "--out", out_dir / "r.usdc", "--keep-residual", match="--keep-residual can only be used with")
    fails(spec, *rig[:2], "--model", "ps", "--out", out_dir / "r.obj", match="must end in")
    # an existing output is kept on refusal
    (out_dir / "r.usdc").write_bytes(b"keep")
    code, _, err = cli("export", spec, *rig, "--model", "ps")
    assert code == 2 and "already exists" in err and (out_dir / "r.usdc").read_bytes() == b"keep"


def test_bad_take_data(rigged, tmp_path, monkeypatch):
    """A tracker model that does not match the tracked take, a take without tracker pose, no identity."""
    from liplab.face_model import FaceModel

    take = take_of(rigged)
    fm = FaceModel.for_dataset(rigged)
    arrays = {k: getattr(fm, k) for k in ("faces", "neutral", "identity_basis", "blendshapes", "landmark_tri",
                                         "landmark_bary", "mouth_vertices", "lip_vertices")}
    arrays["blendshapes"] = fm.blendshapes * 1.1  # another model of the same topology
    other = FaceModel(arrays, {**fm.meta})
    monkeypatch.setattr(FaceModel, "for_dataset", classmethod(lambda cls, root: other))
    with pytest.raises(InputError, match="differs from the tracker model"):
        sk.export_blendshapes(take, tmp_path / "x.usdc", model="ps")
    monkeypatch.undo()
    with pytest.raises(InputError, match="--bounds must contain 0"):
        sk.export_blendshapes(take, tmp_path / "x.usdc", model="ps", bounds=(0.5, 1.0))
    with pytest.raises(InputError, match="bounds must be two numbers"):
        sk.export_blendshapes(take, tmp_path / "x.usdc", model="ps", bounds=(0.5,))
    # a corrected take that lost its tracker pose
    copy = tmp_path / "ds"
    shutil.copytree(rigged, copy, ignore=shutil.ignore_patterns("S4", "S5"))
    t = take_of(copy)
    t.stage.GetPrimAtPath("/Take/Tracker/Coarse").RemoveProperty("liplab:pose")
    t.save()
    with pytest.raises(InputError, match="no per-frame pose"):
        sk.export_blendshapes(take_of(copy), tmp_path / "x.usdc", model="ps")
    assert not (tmp_path / "x.usdc").exists()
