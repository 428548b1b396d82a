"""Issue 18 items 4 and 5: the head-rotation study (re-filmed takes with a known head turn) and the
Contour baseline's variants, on a tiny tracked copy of the quick dataset (S1, S4 train; S5 held out)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from liplab.errors import InputError


def test_head_rotation_turns_the_head_about_its_centre():
    from liplab.evaluation.rotation import rotation_angle_deg
    from liplab.synth import face as fm
    from liplab.synth.rotated import head_rotation

    for axis, fixed in (("yaw", [0.0, 1.0, 0.0]), ("pitch", [1.0, 0.0, 0.0])):
        T = head_rotation(axis, -30)
        assert rotation_angle_deg(T[:3, :3]) == pytest.approx(30.0)
        assert np.allclose(T[:3, :3] @ fixed, fixed)                     # the axis itself does not move
        assert np.allclose(T[:3, :3] @ fm.HEAD_CENTRE + T[:3, 3], fm.HEAD_CENTRE)
    assert rotation_angle_deg(2.0 * head_rotation("yaw", 20)[:3, :3]) == pytest.approx(20.0)   # similarities too
    with pytest.raises(InputError):
        head_rotation("roll", 10)


def test_sweep_shares_the_frontal_take():
    from liplab.evaluation.rotation import sweep

    assert sweep(["yaw", "pitch"], [-40, 0, 20]) == [
        ("rot_front", "none", 0), ("rot_yaw_m40", "yaw", -40), ("rot_yaw_p20", "yaw", 20),
        ("rot_pitch_m40", "pitch", -40), ("rot_pitch_p20", "pitch", 20)]


@pytest.fixture(scope="module")
def rot_ds(tracked, tmp_path_factory):
    """A copy of the session's tracked quick dataset (conftest: S1, S4 train, S5 held out; tracked,
    registered, oracle contour maps) with small contour detectors (S4's calibration takes give the
    outdoor ones)."""
    from liplab.stages import run_contours_train

    root = tmp_path_factory.mktemp("rotation") / "ds"
    shutil.copytree(tracked, root)
    run_contours_train(root, labels_per_condition=3, max_iter=10, overwrite=True)
    return root


def _listing(root: Path) -> dict:
    return {str(p.relative_to(root)): p.stat().st_mtime_ns for p in root.rglob("*")
            if p.is_file() and "models" not in p.relative_to(root).parts}


def test_rotated_takes_round_trip_the_known_angle(rot_ds):
    from liplab.dataset import Dataset
    from liplab.evaluation.experiments import Experiment
    from liplab.evaluation.rotation import _source, build_set, rotation_angle_deg

    ds = Dataset.open(rot_ds)
    exp = Experiment(ds)
    before = _listing(rot_ds)
    proto = {"frames": 3, "angles": [0, 20], "axes": ["yaw", "pitch"]}
    src = {"S1": ("test_01", _source(ds, "S1", "test_01", 3))}
    root = build_set(ds, exp, ["S1"], src, proto)
    assert _listing(rot_ds) == before                       # the dataset's own takes are untouched
    dds = Dataset.open(root)
    assert dds.subject("S1").takes() == ["rot_front", "rot_pitch_p20", "rot_yaw_p20"]
    front = dds.subject("S1").take("rot_front")
    idx, _, poses, _ = src["S1"][1]
    for name, axis in (("rot_yaw_p20", "yaw"), ("rot_pitch_p20", "pitch")):
        tk = dds.subject("S1").take(name)
        # the truth is the frontal truth turned by the known rotation about the head centre
        from liplab.synth.rotated import head_rotation

        M = poses @ head_rotation(axis, 20) @ np.linalg.inv(poses)
        H0 = front.read_mesh("GroundTruth").astype(np.float64)
        H1 = tk.read_mesh("GroundTruth").astype(np.float64)
        assert np.allclose(H1, H0 @ np.swapaxes(M[:, :3, :3], 1, 2) + M[:, None, :3, 3], atol=1e-3)
        # ... and the monocular tracker sees it: its pose turned by the known angle (within 6 degrees)
        ok = tk.read_frame_data("Tracker/Coarse", "tracked").astype(bool) & \
            front.read_frame_data("Tracker/Coarse", "tracked").astype(bool)
        assert ok.sum() >= 2
        P1 = tk.read_frame_data("Tracker/Coarse", "pose")[ok][:, :3, :3]
        P0 = front.read_frame_data("Tracker/Coarse", "pose")[ok][:, :3, :3]
        ang = rotation_angle_deg(P1 @ np.swapaxes(P0, 1, 2))
        assert np.all(np.abs(ang - 20.0) < 6.0), (name, ang)
        assert "contours" in tk.asset_kinds("mono")
    # a second call reuses the finished set
    stamp = (root / "complete.json").stat().st_mtime_ns
    assert build_set(ds, exp, ["S1"], src, proto) == root and (root / "complete.json").stat().st_mtime_ns == stamp
    assert [p.name for p in root.parent.iterdir() if p.is_dir()] == [root.name]     # one set kept


def test_contour_variants_differ_and_the_table1_variant_is_the_stage_default(rot_ds):
    from liplab.correction import load_face_model, load_subject_context
    from liplab.dataset import Dataset
    from liplab.evaluation.contour_baseline import ContourBaseline, TABLE1_VARIANT, fit_variant, personal_blendshapes

    ds = Dataset.open(rot_ds)
    model = load_face_model(rot_ds)
    sub = ds.subject("S1")
    train = [t for t in sub.takes() if t.startswith("train_")]
    ctx = load_subject_context(sub, model)
    shapes = personal_blendshapes(ctx, [sub.take(t) for t in train])
    frames = [0, 1, 2]
    got = {v: fit_variant(sub, "test_01", train, model, v, ctx=ctx, lip_shapes=shapes, frames=frames)
           for v in ("frozen", "pose_free", "inner_landmarks", "generic_regularized")}
    default = ContourBaseline(ctx, shapes).fit_take(sub.take("test_01"))
    assert TABLE1_VARIANT == "frozen"
    assert np.array_equal(got["frozen"][frames], default[frames])
    lips = model.lip_vertices
    for v in ("pose_free", "inner_landmarks", "generic_regularized"):
        d = np.linalg.norm(got[v][frames][:, lips] - got["frozen"][frames][:, lips], axis=-1).mean()
        assert d > 1e-4, v
    # frames not fitted keep the base tracker's mesh
    base = sub.take("test_01").read_mesh("Coarse").astype(np.float64)
    assert np.allclose(got["pose_free"][3:], base[3:], atol=1e-5)
    with pytest.raises(InputError):
        fit_variant(sub, train[0], train, model, "frozen", ctx=ctx, lip_shapes=shapes)
    with pytest.raises(InputError):
        fit_variant(sub, "test_01", train, model, "nope", ctx=ctx, lip_shapes=shapes)


def test_contour_variants_protocol_runs(rot_ds, tmp_path):
    from liplab.dataset import Dataset
    from liplab.evaluation.protocols import run

    toml = tmp_path / "cv.toml"
    toml.write_text('protocol = "contour_variants"\nvariants = ["frozen", "inner_landmarks"]\n'
                    'selection = true\nselection_frames = 2\ntest_subjects = ["S1"]\n')
    md = run(str(toml), Dataset.open(rot_ds), reports=tmp_path / "reports").read_text()
    assert "contour:inner_landmarks" in md and "Selection on training takes" in md
    import pandas as pd

    t = pd.read_csv(tmp_path / "reports" / "contour_variants.csv")
    assert {"test", "selection (training takes)"} <= set(t["section"])
    assert set(t.loc[t["section"] == "test", "method"]) == {"base", "contour:frozen", "contour:inner_landmarks"}
