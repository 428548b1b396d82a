"""Your own capture (issue 16): the importers of `liplab convert` against oracles and round trips."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from liplab.dataset import Dataset
from liplab.dataset.meshio import write_obj

W, H, F = 32, 24, 4   # the tiny take of tests/bad_inputs: 4 frames of a 32x24 camera "mono"


@pytest.fixture
def tiny(tmp_path, capsys):
    from bad_inputs.inputs import build_tiny
    from liplab.cli import main

    ds = build_tiny(lambda *a: (main([str(x) for x in a]), "", ""), tmp_path / "tiny")
    capsys.readouterr()  # the set-up's log is not the test's
    return ds


def _take(ds, take="T1", subject="S1"):
    return Dataset.open(ds).subject(subject).take(take)


def _landmarks(seed=0) -> np.ndarray:
    """(F, 68, 2) landmarks in liplab's convention, inside the 32x24 image; frame 2 has no face."""
    rng = np.random.default_rng(seed)
    lm = np.stack([rng.uniform(1, W - 1, (F, 68)), rng.uniform(1, H - 1, (F, 68))], axis=2).astype(np.float32)
    lm[2] = np.nan
    return lm


# ---------------------------------------------------------------------- landmarks
def test_landmarks_csv_pts_npz_round_trip(cli, tiny, tmp_path):
    import pandas as pd

    from liplab.tracking.landmarks import StoredLandmarks

    truth = _landmarks()
    common = ["--dataset", tiny, "--subject", "S1", "--take", "T1", "--camera", "mono"]
    # OpenFace CSV: OpenCV pixel centres (-0.5), a space after each comma, a low-confidence frame
    cv = truth.astype(np.float64) - 0.5
    cols = {"frame": np.arange(1, F + 1), "face_id": 0, "timestamp": np.arange(F) / 30,
            "confidence": [0.98, 0.97, 0.2, 0.99], "success": [1, 1, 0, 1]}
    cols.update({f"x_{i}": np.nan_to_num(cv[:, i, 0]) for i in range(68)})
    cols.update({f"y_{i}": np.nan_to_num(cv[:, i, 1]) for i in range(68)})
    pd.DataFrame(cols).to_csv(tmp_path / "of.csv", index=False, float_format="%.6f")
    (tmp_path / "of.csv").write_text((tmp_path / "of.csv").read_text().replace(",", ", "))
    code, _, err = cli("convert", "landmarks", tmp_path / "of.csv", *common)
    assert code == 0, err
    back = _take(tiny).read_frame_data("Capture/Cameras/mono", "landmarks")
    assert back.dtype == np.float32 and back.shape == (F, 68, 2)
    assert np.array_equal(np.isnan(back), np.isnan(truth)) and np.nanmax(np.abs(back - truth)) < 2e-6
    assert "1 frame(s) without landmarks (1 below --min-confidence 0.5 or failed)" in err
    # what the tracker reads is what was imported
    assert np.array_equal(StoredLandmarks().landmarks(_take(tiny), "mono"), back.astype(np.float64), equal_nan=True)
    # iBUG .pts folder (1-based pixel centres, +0.5); frame 2 must exist as a file: give it frame 1's points
    pts_truth = truth.copy()
    pts_truth[2] = truth[1]
    (tmp_path / "pts").mkdir()
    for f in range(F):
        body = "\n".join(f"{x + 0.5:.6f} {y + 0.5:.6f}" for x, y in pts_truth[f])
        (tmp_path / "pts" / f"img_{f + 1}.pts").write_text(f"version: 1\nn_points:  68\n{{\n{body}\n}}\n")
    code, _, err = cli("convert", "landmarks", tmp_path / "pts", *common)
    assert code == 2 and "already has landmarks for camera mono" in err
    assert cli("convert", "landmarks", tmp_path / "pts", *common, "--overwrite")[0] == 0
    back = _take(tiny).read_frame_data("Capture/Cameras/mono", "landmarks")
    assert np.abs(back - pts_truth).max() < 2e-6
    # NPZ in liplab's convention with per-point confidence: exact
    conf = np.ones((F, 68))
    conf[0, :5] = 0.1
    np.savez(tmp_path / "lm.npz", landmarks=np.nan_to_num(truth), confidence=conf)
    assert cli("convert", "landmarks", tmp_path / "lm.npz", *common, "--overwrite", "--pixel-centre", "liplab")[0] == 0
    back = _take(tiny).read_frame_data("Capture/Cameras/mono", "landmarks")
    want = np.nan_to_num(truth).copy()
    want[0, :5] = np.nan
    assert np.array_equal(back, want, equal_nan=True)


def test_landmarks_refused(cli, tiny, tmp_path):
    common = ["--dataset", tiny, "--subject", "S1", "--take", "T1"]
    before = (tiny / "S1" / "T1.usdc").read_bytes()
    np.savez(tmp_path / "big.npz", landmarks=_landmarks() * 20)                 # a 640x480 video's landmarks
    np.savez(tmp_path / "short.npz", landmarks=_landmarks()[:3])
    np.savez(tmp_path / "49.npz", landmarks=_landmarks()[:, :49])
    cases = {"big.npz": "lies outside the 32x24 image of camera mono", "short.npz": "landmarks for 3 frames but take T1 has 4",
             "49.npz": "has 49 points per frame; liplab needs the 68"}
    for name, message in cases.items():
        code, _, err = cli("convert", "landmarks", tmp_path / name, *common)
        assert code == 2 and message in err and err.count("\n") == 1, (name, err)
        assert (tiny / "S1" / "T1.usdc").read_bytes() == before
    # --outside nan keeps the file, dropping the points
    code, _, err = cli("convert", "landmarks", tmp_path / "big.npz", *common, "--outside", "nan")
    assert code == 0 and "point(s) outside the image dropped" in err


# ---------------------------------------------------------------------- labels
def test_labels_round_trip_through_the_contour_stage(cli, tiny, tmp_path):
    from liplab.contours.run import read_labels

    doc = {"camera": "mono", "image_size": [W, H],
           "frames": {"0": {"outer": [[[4, 10], [16, 6], [28, 10]], [[4, 10], [16, 16], [28, 10]]],
                            "inner": [[[8, 11], [24, 11]]]},
                      "3": {"outer": [[[5.5, 9.5], [27.25, 9.75]]]}}}
    (tmp_path / "lab.json").write_text(json.dumps(doc))
    code, _, err = cli("convert", "labels", tmp_path / "lab.json", "--dataset", tiny, "--subject", "S1", "--take", "T1")
    assert code == 0, err
    labels, size = read_labels(Dataset.open(tiny).subject("S1"), "T1", "mono")
    assert size == (W, H) and sorted(labels) == [0, 3]
    assert np.array_equal(labels[0]["outer"][1], np.array([[4, 10], [16, 16], [28, 10]], float))
    assert labels[3]["inner"] == [] and np.array_equal(labels[3]["outer"][0], [[5.5, 9.5], [27.25, 9.75]])
    # OpenCV pixel centres move by +0.5; an existing label file needs --overwrite
    code, _, err = cli("convert", "labels", tmp_path / "lab.json", "--dataset", tiny, "--subject", "S1", "--take", "T1",
                       "--pixel-centre", "opencv")
    assert code == 2 and "already exists" in err
    assert cli("convert", "labels", tmp_path / "lab.json", "--dataset", tiny, "--subject", "S1", "--take", "T1",
               "--pixel-centre", "opencv", "--overwrite")[0] == 0
    labels, _ = read_labels(Dataset.open(tiny).subject("S1"), "T1", "mono")
    assert np.array_equal(labels[0]["inner"][0], [[8.5, 11.5], [24.5, 11.5]])
    bad = {"frames": {"7": {"outer": [[[1, 1], [2, 2]]]}}}, "outside take T1's frames 0..3"
    for doc, message in [bad, ({"frames": {"1": {"outer": [[[1, 1]]]}}}, "has 1 point(s); a polyline needs at least 2"),
                         ({"frames": {"1": {"outer": [[[1, 1], [40, 2]]]}}}, "lies outside the 32x24 image"),
                         ({"image_size": [64, 48], "frames": {"1": {"outer": [[[1, 1], [2, 2]]]}}},
                          "labels are for 64x48 images but camera mono of take T1 is 32x24"),
                         ({"frames": {"1": {"lips": [[[1, 1], [2, 2]]]}}}, "must map 'outer' and/or 'inner'")]:
        (tmp_path / "bad.json").write_text(json.dumps(doc))
        before = (tiny / "S1" / "labels" / "T1.json").read_bytes()
        code, _, err = cli("convert", "labels", tmp_path / "bad.json", "--dataset", tiny, "--subject", "S1", "--take",
                           "T1", "--overwrite")
        assert code == 2 and message in err and err.count("\n") == 1, err
        assert (tiny / "S1" / "labels" / "T1.json").read_bytes() == before


# ---------------------------------------------------------------------- cameras
def _opencv_camera():
    import cv2

    K = np.array([[812.0, 0.0, 318.7], [0.0, 809.0, 242.1], [0.0, 0.0, 1.0]])   # OpenCV pixel centres
    rvec = np.array([[0.05], [-0.3], [0.02]])
    tvec = np.array([[12.0], [-30.0], [610.0]])                                  # mm
    return K, rvec, tvec, cv2


@pytest.mark.parametrize("suffix", [".yml", ".xml"])
def test_cameras_from_opencv_filestorage_project_like_cv2(cli, tmp_path, suffix):
    """cv2.FileStorage calibrations: K moves by +0.5 px (OpenCV -> liplab pixel centres), so liplab's
    projection is cv2.projectPoints' plus 0.5; t in mm becomes cm."""
    K, rvec, tvec, cv2 = _opencv_camera()
    path = tmp_path / f"calib{suffix}"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 640)
    fs.write("image_height", 480)
    fs.write("camera_matrix", K)
    fs.write("distortion_coefficients", np.zeros((1, 5)))
    fs.write("rvec", rvec)
    fs.write("tvec", tvec)
    fs.release()
    assert "!!opencv-matrix" in path.read_text() or "opencv-matrix" in path.read_text()
    base = ["--dataset", tmp_path / "ds", "--subject", "A", "--take", "t"]
    code, _, err = cli("convert", "cameras", path, *base, "--units", "mm", "--camera", "front")
    assert code == 0, err
    cam = _take(tmp_path / "ds", "t", "A").read_camera("front")
    X_cm = np.random.default_rng(1).uniform(-10, 10, (50, 3))
    want, _ = cv2.projectPoints(X_cm * 10.0, rvec, tvec, K, np.zeros(5))
    assert np.abs(cam.project(X_cm) - (want.reshape(-1, 2) + 0.5)).max() < 1e-9
    assert (cam.width, cam.height) == (640, 480) and np.allclose(cam.t, tvec.ravel() / 10)
    # --pixel-centre liplab keeps K exactly; dm scales t by 10
    code, _, err = cli("convert", "cameras", path, *base, "--add", "--overwrite", "--units", "dm", "--camera", "front",
                       "--pixel-centre", "liplab")
    assert code == 0, err
    cam = _take(tmp_path / "ds", "t", "A").read_camera("front")
    assert np.array_equal(cam.K, K) and np.allclose(cam.t, tvec.ravel() * 10)


def test_cameras_ros_camera_info_and_bad_filestorage(cli, tmp_path):
    import yaml

    K, _, _, _ = _opencv_camera()
    (tmp_path / "ros.yaml").write_text(yaml.safe_dump({
        "image_width": 640, "image_height": 480, "camera_name": "phone",
        "camera_matrix": {"rows": 3, "cols": 3, "data": K.ravel().tolist()},
        "distortion_coefficients": {"rows": 1, "cols": 5, "data": [0.1, -0.05, 0, 0, 0]}}))
    base = ["--dataset", tmp_path / "ds", "--subject", "A", "--take", "t"]
    code, _, err = cli("convert", "cameras", tmp_path / "ros.yaml", *base)
    assert code == 0, err
    cam = _take(tmp_path / "ds", "t", "A").read_camera("phone")
    assert np.allclose(cam.K[:2, 2], K[:2, 2] + 0.5) and np.allclose(cam.R, np.eye(3)) and cam.dist[0] == 0.1
    (tmp_path / "bad.yml").write_text("%YAML:1.0\ncamera_matrix: !!opencv-matrix\n   rows: 3\n   cols: [3\n")
    (tmp_path / "bad.xml").write_text('<?xml version="1.0"?><opencv_storage><K type_id="opencv-matrix"><rows>3')
    for name in ("bad.yml", "bad.xml"):
        code, _, err = cli("convert", "cameras", tmp_path / name, "--dataset", tmp_path / "ds2", "--subject", "A",
                           "--take", "t")
        assert code == 2 and "is not a readable OpenCV FileStorage file" in err and err.count("\n") == 1, err
        assert not (tmp_path / "ds2").exists()


# ---------------------------------------------------------------------- export-mesh keeps UVs
@pytest.mark.parametrize("fmt", ["obj", "ply"])
def test_export_mesh_keeps_uvs(cli, tmp_path, fmt):
    from bad_inputs.inputs import grid_faces, grid_points

    pts, faces = grid_points(), grid_faces()
    rng = np.random.default_rng(3)
    for kind, uv in (("corner", rng.random((len(faces), 3, 2)).astype(np.float32)),
                     ("vertex", rng.random((pts.shape[1], 2)).astype(np.float32))):
        ds = tmp_path / f"ds_{kind}"
        np.savez(tmp_path / "m.npz", points=pts, faces=faces, uv=uv)
        assert cli("convert", "npz", tmp_path / "m.npz", "--dataset", ds, "--subject", "S", "--take", "T")[0] == 0
        out = tmp_path / f"out_{kind}_{fmt}"
        code, _, err = cli("convert", "export-mesh", out, "--dataset", ds, "--subject", "S", "--take", "T",
                           "--format", fmt)
        assert code == 0 and "with UVs" in err, err
        assert cli("convert", "meshes", out, "--dataset", ds, "--subject", "S", "--take", "back")[0] == 0
        back = _take(ds, "back", "S")
        want = uv if uv.ndim == 3 else uv[faces]
        assert np.array_equal(back.read_uv("GroundTruth"), want)
        assert np.array_equal(back.read_mesh("GroundTruth"), pts) and np.array_equal(back.read_faces("GroundTruth"), faces)


# ---------------------------------------------------------------------- reference capture
def _reference_files(quick_dataset, tmp_path, *, indices: bool = False):
    """S1's synthetic reference as a user would have it: an OBJ in mm with UVs, landmarks as a text file."""
    ref = Dataset.open(quick_dataset).subject("S1").read_reference()
    L = np.load(quick_dataset / "S1" / "truth" / "reference.npz")["landmarks3d"][0]
    write_obj(tmp_path / "neutral.obj", ref["points"] * 10, ref["faces"], uv=ref["uv"])
    if indices:
        from scipy.spatial import cKDTree

        idx = cKDTree(ref["points"]).query(L)[1]
        np.savetxt(tmp_path / "lm.txt", idx, fmt="%d", header="68 iBUG landmark vertices (0-based)")
    else:
        np.savetxt(tmp_path / "lm.txt", L * 10, header="68 iBUG landmarks, x y z in mm")
    return ref, L


def test_reference_round_trip(cli, quick_dataset, tmp_path):
    ref, L = _reference_files(quick_dataset, tmp_path)
    ds = tmp_path / "ds"
    code, _, err = cli("convert", "reference", tmp_path / "neutral.obj", "--landmarks", tmp_path / "lm.txt",
                       "--dataset", ds, "--subject", "A", "--units", "mm")
    assert code == 0, err
    back = Dataset.open(ds).subject("A").read_reference()
    assert np.abs(back["points"] - ref["points"]).max() < 1e-5 and np.array_equal(back["faces"], ref["faces"])
    assert np.array_equal(back["uv"], ref["uv"])
    assert np.abs(back["landmarks"] - L).max() < 1e-6
    lip, mouth = back["lip_vertices"].astype(bool), back["mouth_mask"].astype(bool)
    true_lip = ref["lip_vertices"].astype(bool)
    assert (lip & true_lip).sum() / true_lip.sum() > 0.98 and lip.sum() < 2 * true_lip.sum()
    assert lip[mouth].sum() == lip.sum()                                   # the lips are in the mouth region
    code, _, err = cli("convert", "reference", tmp_path / "neutral.obj", "--landmarks", tmp_path / "lm.txt",
                       "--dataset", ds, "--subject", "A", "--units", "mm")
    assert code == 2 and "already has a reference capture" in err
    # landmarks as vertex indices: stored too, the positions are those vertices
    _reference_files(quick_dataset, tmp_path, indices=True)
    assert cli("convert", "reference", tmp_path / "neutral.obj", "--landmarks", tmp_path / "lm.txt", "--dataset", ds,
               "--subject", "A", "--units", "mm", "--overwrite")[0] == 0
    back = Dataset.open(ds).subject("A").read_reference()
    assert np.array_equal(back["landmarks"], back["points"][back["landmark_vertices"]].astype(np.float64))
    # landmarks in the wrong units are refused (and nothing is written)
    before = (ds / "A" / "subject.usda").read_bytes()
    np.savetxt(tmp_path / "lm_cm.txt", L)
    code, _, err = cli("convert", "reference", tmp_path / "neutral.obj", "--landmarks", tmp_path / "lm_cm.txt",
                       "--dataset", ds, "--subject", "A", "--units", "mm", "--overwrite")
    assert code == 2 and "from the mesh surface" in err and "--units" in err
    assert (ds / "A" / "subject.usda").read_bytes() == before


# ---------------------------------------------------------------------- tracker model
def test_tracker_model_from_obj_targets_and_npz(cli, quick_dataset, tmp_path):
    from liplab.dataset.regions import face_frame
    from liplab.features import contour_samples
    from liplab.face_model import FaceModel

    m = FaceModel.load(quick_dataset / "tracker" / "model.npz")            # model space: mm
    rig = tmp_path / "rig"
    (rig / "shapes").mkdir(parents=True)
    write_obj(rig / "neutral.obj", m.neutral, m.faces)
    pick = list(range(0, m.n_blendshapes, 4))
    for i in pick:
        write_obj(rig / "shapes" / f"s{i:02d}_{m.blendshape_names[i].replace('@', '_')}.obj",
                  m.neutral + m.blendshapes[i], m.faces)
    np.savetxt(rig / "landmarks.txt", m.landmark_neutral)                  # points, snapped to the surface
    ds = tmp_path / "ds"
    Dataset.create(ds)
    code, _, err = cli("convert", "tracker-model", rig / "neutral.obj", "--blendshapes", rig / "shapes", "--landmarks",
                       rig / "landmarks.txt", "--dataset", ds, "--units", "mm")
    assert code == 0, err
    got = FaceModel.load(ds / "tracker" / "model.npz")
    assert got.units == "cm" and got.n_blendshapes == len(pick) and got.n_identity == 3
    assert np.abs(got.neutral - m.neutral * 0.1).max() < 1e-5
    assert np.abs(got.blendshapes - m.blendshapes[pick] * 0.1).max() < 1e-5
    assert np.abs(got.landmarks(got.neutral) - m.landmark_neutral * 0.1).max() < 1e-5
    assert got.topology_hash == m.topology_hash
    # derived masks and contour against the synthetic world's own
    jac = (got.lip_vertices & m.lip_vertices).sum() / (got.lip_vertices | m.lip_vertices).sum()
    assert jac > 0.9, jac
    assert (got.mouth_vertices & m.mouth_vertices).sum() / (got.mouth_vertices | m.mouth_vertices).sum() > 0.85
    ours = contour_samples(got.neutral, got.faces, got.contour_field, got.contour_level, got.mouth_vertices)
    true = contour_samples(got.neutral, got.faces, m.contour_field, m.contour_level, m.mouth_vertices)
    w = face_frame(got.landmark_neutral).width
    assert (np.linalg.norm((ours.on - true.on) @ got.neutral, axis=1) / w).max() < 0.05
    # an NPZ of displacements with the identity basis: exact
    np.savez(rig / "bs.npz", blendshapes=m.blendshapes, names=np.array(m.blendshape_names))
    np.savez(rig / "id.npz", identity_basis=m.identity_basis)
    idx = m.faces[m.landmark_tri, np.argmax(m.landmark_bary, axis=1)]
    np.savetxt(rig / "lm_idx.txt", idx, fmt="%d")
    code, _, err = cli("convert", "tracker-model", rig / "neutral.obj", "--blendshapes", rig / "bs.npz", "--identity",
                       rig / "id.npz", "--landmarks", rig / "lm_idx.txt", "--out", tmp_path / "m2.npz")
    assert code == 0, err
    got = FaceModel.load(tmp_path / "m2.npz")
    assert np.array_equal(got.blendshapes, m.blendshapes) and np.array_equal(got.identity_basis, m.identity_basis)
    assert got.blendshape_names == m.blendshape_names
    assert np.array_equal(got.landmarks(got.neutral), got.neutral[idx])


def test_tracker_model_refuses_mixed_topologies(cli, quick_dataset, tmp_path):
    from liplab.face_model import FaceModel

    m = FaceModel.load(quick_dataset / "tracker" / "model.npz")
    rig = tmp_path / "rig"
    (rig / "shapes").mkdir(parents=True)
    write_obj(rig / "neutral.obj", m.neutral, m.faces)
    np.savetxt(rig / "lm.txt", m.landmark_neutral)
    write_obj(rig / "shapes" / "a.obj", m.neutral + m.blendshapes[0], m.faces)
    write_obj(rig / "shapes" / "b.obj", (m.neutral + m.blendshapes[1])[:-1], m.faces[(m.faces < m.n_vertices - 1).all(1)])
    ds = tmp_path / "ds"
    Dataset.create(ds)
    before = sorted(p.name for p in ds.iterdir())
    code, _, err = cli("convert", "tracker-model", rig / "neutral.obj", "--blendshapes", rig / "shapes", "--landmarks",
                       rig / "lm.txt", "--dataset", ds, "--units", "mm")
    assert code == 2 and "b.obj has 3135 vertices but the neutral has 3136" in err and "mixed topologies" in err
    assert err.count("\n") == 1 and sorted(p.name for p in ds.iterdir()) == before


# ---------------------------------------------------------------------- end to end
def test_own_capture_end_to_end(cli, quick_dataset, tmp_path):
    """A user's capture from files only (frames, an OpenCV calibration, OpenFace landmarks, an OBJ
    reference with landmarks, an OBJ rig, a manifest): `liplab track` and `liplab correspond` run."""
    import cv2
    import pandas as pd

    from liplab.face_model import FaceModel

    src = Dataset.open(quick_dataset).subject("S1")
    _reference_files(quick_dataset, tmp_path)
    m = FaceModel.load(quick_dataset / "tracker" / "model.npz")
    rig = tmp_path / "rig"
    (rig / "shapes").mkdir(parents=True)
    write_obj(rig / "neutral.obj", m.neutral, m.faces)
    for i in range(0, m.n_blendshapes, 3):
        write_obj(rig / "shapes" / f"{m.blendshape_names[i].replace('@', '_')}.obj", m.neutral + m.blendshapes[i], m.faces)
    np.savetxt(rig / "landmarks.txt", m.landmark_neutral)
    ds = tmp_path / "mydata"
    for take in ("reference", "test_01"):
        t = src.take(take)
        frames = tmp_path / f"frames_{take}"
        frames.mkdir()
        for p in t.assets("mono", "frame"):
            shutil.copy(p, frames / p.name)
        cam = t.read_camera("mono")
        fs = cv2.FileStorage(str(tmp_path / "calib.yml"), cv2.FILE_STORAGE_WRITE)
        K = cam.K.copy()
        K[:2, 2] -= 0.5                                   # as OpenCV's calibration would write it
        fs.write("image_width", cam.width)
        fs.write("image_height", cam.height)
        fs.write("camera_matrix", K)
        fs.write("R", cam.R)
        fs.write("t", cam.t * 10)                         # mm
        fs.release()
        lm = t.read_frame_data("Capture/Cameras/mono", "landmarks").astype(np.float64) - 0.5
        cols = {f"x_{i}": lm[:, i, 0] for i in range(68)} | {f"y_{i}": lm[:, i, 1] for i in range(68)}
        pd.DataFrame({"frame": np.arange(1, len(lm) + 1), "confidence": 0.95, **cols}).to_csv(tmp_path / "of.csv", index=False)
        common = ["--dataset", ds, "--subject", "A", "--take", take]
        for argv in (["images", frames, "--camera", "mono", *common],
                     ["cameras", tmp_path / "calib.yml", "--camera", "mono", "--units", "mm", "--add", *common],
                     ["landmarks", tmp_path / "of.csv", "--camera", "mono", *common]):
            code, _, err = cli("convert", *argv)
            assert code == 0, (argv, err)
    code, out, _ = cli("info", ds)
    assert "tracker model      MISSING" in out and "-> liplab convert tracker-model" in out
    assert "reference capture  MISSING" in out and "--subject A" in out
    (tmp_path / "m.toml").write_text('[subjects.A]\ntrain = false\n[subjects.A.takes]\n'
                                     'reference = { role = "reference", condition = "studio" }\n'
                                     'test_01 = { role = "test", condition = "studio" }\n')
    for argv in (["manifest", tmp_path / "m.toml", "--dataset", ds],
                 ["reference", tmp_path / "neutral.obj", "--landmarks", tmp_path / "lm.txt", "--dataset", ds,
                  "--subject", "A", "--units", "mm"],
                 ["tracker-model", rig / "neutral.obj", "--blendshapes", rig / "shapes", "--landmarks",
                  rig / "landmarks.txt", "--dataset", ds, "--units", "mm"]):
        code, _, err = cli("convert", *argv)
        assert code == 0, (argv, err)
    code, out, _ = cli("info", ds)
    for stage in ("tracker model", "reference capture", "reference take", "frames", "calibration", "landmarks"):
        assert any(line.split()[:len(stage.split()) + 1] == stage.split() + ["ok"] for line in out.splitlines()), (stage, out)
    assert "subject A (held out)" in out and "take test_01 [test, studio]" in out
    code, _, err = cli("track", ds)
    assert code == 0, err
    code, _, err = cli("correspond", ds)
    assert code == 0 and "registered 3136 tracker vertices on the HQ reference" in err, err
    code, out, _ = cli("info", ds)
    assert "track              ok" in out and "correspond         ok" in out


def test_regions_need_ibug_order(quick_dataset):
    """Landmarks in another order (eyes below the mouth) cannot define the face frame: refused in one line."""
    from liplab.dataset import regions as rg
    from liplab.errors import InputError
    from liplab.face_model import FaceModel

    m = FaceModel.load(quick_dataset / "tracker" / "model.npz")
    L = m.landmark_neutral.copy()
    flipped = L.copy()
    flipped[36:48], flipped[48:60] = L[48:60], L[36:48]
    with pytest.raises(InputError, match="iBUG 68 order"):
        rg.regions(m.neutral, flipped)
    with pytest.raises(InputError, match=r"expected 68 3D landmarks \(68, 3\), got shape \(67, 3\)"):
        rg.regions(m.neutral, L[:67])


def test_readme_capture_commands_parse():
    """Every command of the README's "Your own capture" example is a valid command line."""
    import re
    import shlex
    from pathlib import Path

    from liplab.cli import build_parser

    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    part = text[text.index("## Your own capture"):]
    block = re.search(r"```\n(.*?)```", part, re.S).group(1)
    lines = [ln.split("  #")[0].strip() for ln in block.splitlines()]
    lines = [ln for ln in lines if ln.startswith("liplab ")]
    assert len(lines) >= 10 and any("convert tracker-model" in ln for ln in lines)
    parser = build_parser()
    for line in lines:
        parser.parse_args(shlex.split(line)[1:])     # argparse exits (a test failure) on a bad line
