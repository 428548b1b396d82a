"""`liplab convert images|cameras`: frames per camera and calibrations, with the bad inputs of issue 2."""

from __future__ import annotations

import json

import numpy as np
import yaml

from liplab.camera import PinholeCamera
from liplab.dataset import Dataset
from liplab.dataset.images import read_image, write_image


def _images(folder, n=4, size=(32, 24), seed=0, suffix=".png"):
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    imgs = []
    for i in range(n):
        img = rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8)
        write_image(folder / f"img{i + 1}{suffix}", img)  # img1..imgN: natural order
        imgs.append(img)
    return imgs


def _video(path, n=6, size=(32, 24), fps=24):
    import cv2

    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, size)
    for i in range(n):
        w.write(np.full((size[1], size[0], 3), 20 * i, np.uint8))
    w.release()
    return path


def _take(ds, take="T1"):
    return Dataset.open(ds).subject("S1").take(take)


def _cam_json(path, name="mono", width=32, height=24, R=None, drop=None):
    cam = PinholeCamera.look_at([0, 0, 60], [0, 0, 0], fx=40, width=width, height=height, name=name)
    entry = {"K": cam.K.tolist(), "dist": [0.01, -0.02, 0, 0, 0.003], "R": (cam.R if R is None else R).tolist(),
             "t": cam.t.tolist(), "width": width, "height": height}
    if drop:
        entry.pop(drop)
    path.write_text(json.dumps({"cameras": {name: entry}}))
    return cam


def test_image_folder_to_take(cli, tmp_path):
    n = 12
    imgs = _images(tmp_path / "frames", n=n)
    ds = tmp_path / "ds"
    code, _, err = cli("convert", "images", tmp_path / "frames", "--camera", "mono", "--dataset", ds,
                       "--subject", "S1", "--take", "T1", "--fps", "25")
    assert code == 0, err
    assert "wrote 12 32x24 frames of camera mono" in err
    take = _take(ds)
    paths = take.assets("mono", "frame")
    assert len(paths) == n and take.num_frames == n and take.fps == 25
    assert all(p.is_relative_to(Dataset.open(ds).root) for p in paths)
    for img, p in zip(imgs, paths):  # natural order: img2 before img10
        assert np.array_equal(read_image(p), img)


def test_video_to_take_and_frame_count_mismatch(cli, tmp_path):
    ds = tmp_path / "ds"
    base = ["--dataset", ds, "--subject", "S1", "--take", "T1"]
    code, _, err = cli("convert", "images", _video(tmp_path / "v.avi", n=6), "--camera", "mono", *base)
    assert code == 0, err
    take = _take(ds)
    assert take.num_frames == 6 and take.fps == 24  # fps from the video
    assert read_image(take.assets("mono", "frame")[5]).shape == (24, 32, 3)
    # a second camera with a different frame count is refused and leaves nothing behind
    before = (ds / "S1" / "T1.usdc").read_bytes()
    _images(tmp_path / "side", n=4)
    code, _, err = cli("convert", "images", tmp_path / "side", "--camera", "side", *base, "--add")
    assert code == 2 and "has 4 frames but take T1 has 6" in err
    assert (ds / "S1" / "T1.usdc").read_bytes() == before
    assert not (ds / "S1" / "frames" / "side").exists()
    # meshes with another frame count than the frames
    from liplab.dataset.meshio import write_obj

    (tmp_path / "m").mkdir()
    for i in range(5):
        write_obj(tmp_path / "m" / f"f{i}.obj", np.eye(3) + i, [[0, 1, 2]])
    code, _, err = cli("convert", "meshes", tmp_path / "m", *base, "--add")
    assert code == 2 and "has 5 frames but take T1 has 6" in err
    assert (ds / "S1" / "T1.usdc").read_bytes() == before


def test_bad_image_inputs(cli, tmp_path):
    ds = tmp_path / "ds"
    base = ["--camera", "mono", "--dataset", ds, "--subject", "S1", "--take", "T1"]
    _images(tmp_path / "ok", n=3)
    assert cli("convert", "images", tmp_path / "ok", *base)[0] == 0
    before = (ds / "S1" / "T1.usdc").read_bytes()
    frames_before = sorted((ds / "S1" / "frames" / "mono").iterdir())

    _images(tmp_path / "mixed", n=3)
    write_image(tmp_path / "mixed" / "img4.png", np.zeros((30, 32, 3), np.uint8))
    (tmp_path / "empty").mkdir()
    _images(tmp_path / "broken", n=3)
    (tmp_path / "broken" / "img2.png").write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    (tmp_path / "bad.mp4").write_bytes(b"this is not a video" * 50)
    cases = {"mixed": "img4.png is 32x30 but img1.png is 32x24", "empty": "no image files",
             "broken": "img2.png is corrupt", "bad.mp4": "cannot be opened or decoded",
             "nothing": "not found"}
    for name, msg in cases.items():
        code, _, err = cli("convert", "images", tmp_path / name, *base, "--overwrite")
        assert code == 2 and msg in err, (name, err)
        assert (ds / "S1" / "T1.usdc").read_bytes() == before
        assert sorted((ds / "S1" / "frames" / "mono").iterdir()) == frames_before, name
    code, _, err = cli("convert", "images", tmp_path / "ok", *base)
    assert code == 2 and "already exists" in err


def test_replacing_frames_switches_folders_atomically(cli, tmp_path):
    ds = tmp_path / "ds"
    base = ["--camera", "mono", "--dataset", ds, "--subject", "S1", "--take", "T1"]
    _images(tmp_path / "a", n=3, seed=1)
    new = _images(tmp_path / "b", n=3, seed=2)
    assert cli("convert", "images", tmp_path / "a", *base)[0] == 0
    old_dir = _take(ds).assets("mono", "frame")[0].parent
    code, _, err = cli("convert", "images", tmp_path / "b", *base, "--add")
    assert code == 2 and "already has frame assets" in err
    code, _, err = cli("convert", "images", tmp_path / "b", *base, "--add", "--overwrite")
    assert code == 0, err
    paths = _take(ds).assets("mono", "frame")
    assert paths[0].parent != old_dir and not old_dir.exists()  # new folder, old one removed after the switch
    assert np.array_equal(read_image(paths[2]), new[2])


def test_cameras_json_yaml_round_trip(cli, tmp_path):
    ds = tmp_path / "ds"
    base = ["--dataset", ds, "--subject", "S1", "--take", "T1"]
    _images(tmp_path / "f", n=3)
    assert cli("convert", "images", tmp_path / "f", "--camera", "mono", *base)[0] == 0
    cam = _cam_json(tmp_path / "cams.json")
    # K in liplab's own pixel convention comes back exactly (the default, opencv, is tested in test_capture_cameras)
    code, _, err = cli("convert", "cameras", tmp_path / "cams.json", *base, "--add", "--pixel-centre", "liplab")
    assert code == 0, err
    back = _take(ds).read_camera("mono")
    for a, b in ((back.K, cam.K), (back.R, cam.R), (back.t, cam.t)):
        assert np.abs(a - b).max() < 1e-9
    assert np.allclose(back.dist, [0.01, -0.02, 0, 0, 0.003])
    # YAML with rvec, fx/fy/cx/cy and metres
    import cv2

    rvec = cv2.Rodrigues(cam.R)[0].ravel().tolist()
    (tmp_path / "cams.yaml").write_text(yaml.safe_dump({"units": "m", "cameras": [
        {"name": "side", "fx": 40.0, "fy": 41.0, "cx": 16.0, "cy": 12.0, "rvec": rvec, "t": [0.0, 0.0, 0.6],
         "image_size": [32, 24]}]}))
    code, _, err = cli("convert", "cameras", tmp_path / "cams.yaml", *base, "--add", "--pixel-centre", "liplab")
    assert code == 0, err
    side = _take(ds).read_camera("side")
    assert np.allclose(side.t, [0, 0, 60]) and side.K[1, 1] == 41.0 and np.abs(side.R - cam.R).max() < 1e-9
    code, _, err = cli("convert", "cameras", tmp_path / "cams.json", *base, "--add")
    assert code == 2 and "already has a calibrated camera mono" in err


def test_bad_camera_files(cli, tmp_path):
    ds = tmp_path / "ds"
    base = ["--dataset", ds, "--subject", "S1", "--take", "T1"]
    _images(tmp_path / "f", n=3)
    assert cli("convert", "images", tmp_path / "f", "--camera", "mono", *base)[0] == 0
    before = (ds / "S1" / "T1.usdc").read_bytes()
    _cam_json(tmp_path / "nok.json", drop="K")
    _cam_json(tmp_path / "nor.json", R=np.array([[1, 0.1, 0], [0, 1, 0], [0, 0, 1]]))
    _cam_json(tmp_path / "size.json", width=64, height=48)
    (tmp_path / "syntax.json").write_text("{cameras: ")
    (tmp_path / "syntax.yaml").write_text("cameras: [unclosed\n")
    cases = {"nok.json": "missing key 'K'", "nor.json": "R is not a proper rotation",
             "size.json": "camera mono is 64x48 but its frames are 32x24", "syntax.json": "not valid JSON",
             "syntax.yaml": "not valid YAML", "missing.json": "not found"}
    for name, msg in cases.items():
        code, _, err = cli("convert", "cameras", tmp_path / name, *base, "--add")
        assert code == 2 and msg in err, (name, err)
        assert err.count("\n") == 1 and (ds / "S1" / "T1.usdc").read_bytes() == before
    # images that do not match an existing calibration
    assert cli("convert", "cameras", tmp_path / "size.json", *["--dataset", ds, "--subject", "S1", "--take",
                                                                 "T2"])[0] == 0
    code, _, err = cli("convert", "images", tmp_path / "f", "--camera", "mono", "--dataset", ds, "--subject",
                       "S1", "--take", "T2", "--add")
    assert code == 2 and "calibrated for 64x48" in err


def test_replacing_frames_never_deletes_other_takes_frames(cli, tmp_path):
    ds = tmp_path / "ds"
    _images(tmp_path / "a", n=3, seed=1)
    for take in ("T1", "T2"):
        assert cli("convert", "images", tmp_path / "a", "--camera", "mono", "--dataset", ds, "--subject", "S1",
                   "--take", take)[0] == 0
    # a third take written through the API with frames directly in frames/mono/ (ARCHITECTURE's layout)
    subj = Dataset.open(ds).subject("S1")
    t3 = subj.create_take("T3", fps=30)
    flat = [write_image(subj.dir / "frames" / "mono" / f"{i:06d}.png", np.zeros((24, 32, 3), np.uint8))
            for i in range(3)]
    t3.write_assets("mono", "frame", flat)
    t3.save()
    for args in (["--overwrite"], ["--add", "--overwrite"]):
        code, _, err = cli("convert", "images", tmp_path / "a", "--camera", "mono", "--dataset", ds, "--subject",
                           "S1", "--take", "T1", *args)
        assert code == 0, err
    for take in ("T2", "T3"):
        assert all(p.is_file() for p in _take(ds, take).assets("mono", "frame")), take
    assert all(p.is_file() for p in _take(ds, "T1").assets("mono", "frame"))
    assert sorted(p.name for p in (subj.dir / "frames" / "mono").iterdir() if p.is_dir()) == ["T1", "T2"]
