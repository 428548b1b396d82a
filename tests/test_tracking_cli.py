"""`liplab track` driven as a user would, on a small dataset made by the tracker model itself."""

from __future__ import annotations

import numpy as np
import pytest

from liplab.dataset import Dataset

N_FRAMES = 10


@pytest.fixture(scope="module")
def world():
    """Model arrays/meta plus a take the model can represent exactly (landmarks, truth meshes)."""
    from liplab.bench.suite_tracking import synthetic_sequence
    from liplab.synth import tracker_model as tm

    built = tm.build_tracker_model()
    meta = {"kind": "tracker_model", "units": "mm (model space)", "blendshape_names": built.blendshape_names}
    model, ident, cam, lm, W, poses = synthetic_sequence(N_FRAMES, seed=4)
    M = model.shape(ident.alpha, W)
    H = np.einsum("fij,fvj->fvi", poses[:, :3, :3], M) + poses[:, None, :3, 3]
    X0 = model.landmark_base(ident.alpha) @ poses[0, :3, :3].T + poses[0, :3, 3]
    H0 = model.shape(ident.alpha, np.zeros(75)) @ poses[0, :3, :3].T + poses[0, :3, 3]
    return dict(arrays=built.to_arrays(), meta=meta, model=model, cam=cam, lm=lm, H=H, ref_lm=cam.project(X0)[None],
                H0=H0[None])


def make_dataset(root, world, *, reference=True, nan_frames=(), extra_takes=(), truth=True):
    from liplab.modelio import save_model

    ds = Dataset.create(root)
    (ds.root / "tracker").mkdir()
    save_model(ds.root / "tracker" / "model.npz", world["arrays"], world["meta"])
    faces = world["model"].faces
    subj = ds.add_subject("S1")
    takes = [("t1", world["lm"], world["H"], "test")]
    if reference:
        takes.append(("reference", world["ref_lm"], world["H0"], "reference"))
    for name in extra_takes:      # a take in which no face was ever found
        takes.append((name, np.full_like(world["lm"], np.nan), world["H"], "test"))
    for name, lm, H, kind in takes:
        lm = lm.astype(np.float32).copy()
        if name == "t1":
            lm[list(nan_frames)] = np.nan
        tk = subj.create_take(name, fps=30)
        tk.write_camera(world["cam"])
        tk.write_frame_data("Capture/Cameras/mono", "landmarks", lm, allow_nan=True)
        if truth:
            tk.write_mesh("GroundTruth", H.astype(np.float32), faces)
        tk.set_categories(["rolling" if i % 2 else "neutral" for i in range(len(lm))])
        tk.write_attribute("", "kind", kind)
        tk.save()
    if truth:   # the "HQ" topology is the tracker's own: each vertex sits on a corner of one of its faces
        V = len(world["arrays"]["neutral"])
        tri = np.zeros(V, np.int64)
        corner = np.zeros(V, np.int64)
        for k in range(3):
            tri[faces[:, k]] = np.arange(len(faces))
        for k in range(3):
            hit = faces[tri, k] == np.arange(V)
            corner[hit] = k
        bary = np.zeros((V, 3))
        bary[np.arange(V), corner] = 1.0
        (ds.root / "truth").mkdir()
        np.savez(ds.root / "truth" / "correspondence.npz", tracker_tri_on_hq=tri, tracker_bary_on_hq=bary)
    return ds.root


def test_track_writes_coarse_mesh_pose_weights_and_flags(tmp_path, cli, world):
    root = make_dataset(tmp_path / "ds", world, nan_frames=(3,))
    code, out, err = cli("track", root)
    assert code == 0, err
    assert "tracked 2 take(s)" in out and "1 untracked" in out
    assert "/Subject/tracker" in err and "t1.usdc: /Take/Tracker/Coarse" in err
    assert "1 untracked frame(s) hold the previous shape (frames 3: no face detected)" in err

    subj = Dataset.open(root).subject("S1")
    ident = subj.read_arrays("tracker")
    assert ident["alpha"].shape == (10,) and ident["scale"] == pytest.approx(0.1, rel=0.05)
    tk = subj.take("t1")
    C = tk.read_mesh("Coarse")
    assert C.shape == (N_FRAMES, len(world["arrays"]["neutral"]), 3)
    np.testing.assert_array_equal(tk.read_faces("Coarse"), world["arrays"]["faces"])
    pose = tk.read_frame_data("Tracker/Coarse", "pose")
    weights = tk.read_frame_data("Tracker/Coarse", "weights")
    tracked = tk.read_frame_data("Tracker/Coarse", "tracked")
    assert pose.shape == (N_FRAMES, 4, 4) and pose.dtype == np.float64
    assert weights.shape == (N_FRAMES, 75) and weights.dtype == np.float32
    assert weights.min() >= 0 and weights.max() <= 1
    assert tracked.dtype == bool and list(np.flatnonzero(~tracked)) == [3]
    np.testing.assert_array_equal(C[3], C[2])
    # C_f is the pose applied to the model shape (world cm) and lies on the truth
    M = world["model"].shape(ident["alpha"], weights.astype(np.float64))
    np.testing.assert_allclose(np.einsum("fij,fvj->fvi", pose[:, :3, :3], M) + pose[:, None, :3, 3], C, atol=1e-3)
    good = tracked
    assert np.abs(C[good] - world["H"][good]).mean() < 0.5
    assert tk.read_attribute("Tracker/Coarse", "untracked") == 1
    assert tk.read_attribute("Tracker/Coarse", "landmarkSource") == "synthetic"


def test_track_refuses_to_overwrite_without_the_flag(tmp_path, cli, world):
    root = make_dataset(tmp_path / "ds", world)
    assert cli("track", root, "--takes", "t1")[0] == 0
    before = (root / "S1" / "t1.usdc").read_bytes()
    code, _, err = cli("track", root)
    assert code == 2 and "already have a Coarse tracker mesh" in err and "--overwrite" in err
    assert (root / "S1" / "t1.usdc").read_bytes() == before
    assert "Coarse" not in Dataset.open(root).subject("S1").take("reference").meshes()   # nothing written
    alpha = Dataset.open(root).subject("S1").read_arrays("tracker")["alpha"]
    code, _, err = cli("track", root, "--overwrite")
    assert code == 0, err
    # same inputs: the stored identity is reused, so every take is tracked with the same one
    assert "/Subject/tracker identity" not in err
    np.testing.assert_array_equal(Dataset.open(root).subject("S1").read_arrays("tracker")["alpha"], alpha)
    code, _, err = cli("track", root, "--overwrite", "--identity-frames", "2")
    assert code == 0 and "fitted on 3 frame(s)" in err


def test_track_without_reference_capture_is_a_clear_error(tmp_path, cli, world):
    root = make_dataset(tmp_path / "ds", world, reference=False, truth=False)
    code, _, err = cli("track", root)
    assert code == 2
    assert "subject S1 has no reference capture" in err and "Traceback" not in err
    assert "Coarse" not in Dataset.open(root).subject("S1").take("t1").meshes()


def test_take_without_any_face_is_reported_and_the_others_written(tmp_path, cli, world):
    root = make_dataset(tmp_path / "ds", world, extra_takes=("empty",), truth=False)
    code, out, err = cli("track", root)
    assert code == 2
    assert "S1/empty" in err and "no frame could be tracked" in err and "no face detected" in err
    subj = Dataset.open(root).subject("S1")
    assert "Coarse" in subj.take("t1").meshes() and "Coarse" not in subj.take("empty").meshes()


def test_bad_selection_and_model_files(tmp_path, cli, world):
    import liplab.modelio as mio

    root = make_dataset(tmp_path / "ds", world, truth=False)
    code, _, err = cli("track", root, "--subjects", "S9")
    assert code == 2 and "no subject" in err and "S9" in err
    code, _, err = cli("track", root, "--takes", "nope")
    assert code == 2 and "nope" in err
    code, _, err = cli("track", root, "--landmarks", "magic")
    assert code == 2 and "unknown landmark source" in err
    other = dict(world["arrays"])
    other["neutral"] = other["neutral"][:-1]
    mio.save_model(tmp_path / "other.npz", other, world["meta"])
    code, _, err = cli("track", root, "--model", tmp_path / "other.npz")
    assert code == 2 and "tracker model" in err
    code, _, err = cli("track", root, "--model", tmp_path / "missing.npz")
    assert code == 2 and "not found" in err


def test_report_on_a_dataset_with_truth(tmp_path, cli, world):
    from liplab.tracking import TrackerSettings, report

    root = make_dataset(tmp_path / "ds", world, nan_frames=(5,))
    # a weak prior: this take activates blendshapes that barely move the landmarks (the default
    # ridge, chosen on the synthetic world's training takes, shrinks them by design)
    st = TrackerSettings(weight_prior=0.1)
    md, table = report(root, settings=st)
    assert md.startswith("## Coarse monocular tracker")
    assert "frames/s" in md and "| test | all |" in md
    row = table[(table.split == "test") & (table.category == "all")].iloc[0]
    assert row.frames == N_FRAMES - 1                     # the untracked frame is excluded
    # 68 landmarks do not determine all 75 weights, nor the lip depth of the identity: a few mm remain
    assert row.mean_cm < 0.2
    # the table is the per-frame lip_error of what the tracker writes
    from liplab.evaluation.metrics import lip_error

    assert Dataset.open(root).subject("S1").take("t1").meshes() == ["GroundTruth"]   # report writes nothing
    assert cli("track", root)[0] == 0
    tk = Dataset.open(root).subject("S1").take("t1")
    m = world["model"]
    err = lip_error(tk.read_mesh("Coarse"), world["H"], m.mouth_vertices, m.lip_vertices)
    tracked = tk.read_frame_data("Tracker/Coarse", "tracked")
    _, written = report(root, settings=st)
    assert written[(written.split == "test") & (written.category == "all")].iloc[0].mean_cm == pytest.approx(
        err[tracked].mean(), rel=1e-5)
    assert set(table.columns) == {"split", "category", "frames", "mean_cm", "std_cm"}
