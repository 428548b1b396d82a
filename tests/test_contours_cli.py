"""`liplab contours train|detect|evaluate` driven as a user would, on a tiny dataset built here."""

from __future__ import annotations

import json

import numpy as np
import pytest

from liplab.contours import synthetic

SIZE = (320, 240)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """One subject: a train take (4 frames) and a test take (2 frames, one without landmarks), studio light."""
    from liplab.camera import PinholeCamera
    from liplab.dataset import Dataset
    from liplab.dataset.images import write_image

    root = tmp_path_factory.mktemp("contours") / "ds"
    ds = Dataset.create(root)
    sub = ds.add_subject("S1")
    frames = synthetic.render_mouth_frames(6, seed=9, size=SIZE)
    cam = PinholeCamera.look_at([0, 1.5, 55], [0, 1.5, 0], fx=735.0, width=SIZE[0], height=SIZE[1], name="mono")
    (sub.dir / "labels").mkdir(parents=True, exist_ok=True)
    for name, kind, chunk in (("train_01", "train", frames[:4]), ("test_01", "test", frames[4:])):
        take = sub.create_take(name, fps=30)
        take.write_camera(cam)
        paths = []
        take.default_asset_dir("mono", "frame").mkdir(parents=True, exist_ok=True)
        for i, f in enumerate(chunk):
            paths.append(write_image(take.default_asset_path("mono", "frame", i), f.image))
        take.write_assets("mono", "frame", paths)
        lm = np.stack([f.landmarks for f in chunk]).astype(np.float32)
        if kind == "test":
            lm[1] = np.nan                       # a detector failure
        take.write_frame_data("Capture/Cameras/mono", "landmarks", lm, allow_nan=True)
        take.write_attribute("", "lighting", "studio")
        take.write_attribute("", "kind", kind)
        take.save()
        doc = {"camera": "mono", "image_size": list(SIZE),
               "frames": {str(i): {k: [p.tolist() for p in f.contours[k]] for k in ("outer", "inner")}
                          for i, f in enumerate(chunk)}}
        (sub.dir / "labels" / f"{name}.json").write_text(json.dumps(doc))
    return root


def test_train_detect_evaluate(cli, dataset, tmp_path):
    from liplab.dataset import Dataset
    from liplab.dataset.exr import read_exr

    models = tmp_path / "detectors"
    code, out, err = cli("contours", "train", dataset, "--out", models, "--labels-per-condition", "4",
                         "--max-iter", "30")
    assert code == 0, err
    assert "1 condition(s): studio (4 frames)" in out
    index = json.loads((models / "detectors.json").read_text())
    assert index["conditions"]["studio"]["frames"][0].startswith("S1/train_01/")
    assert (models / "studio" / "inner.npz").is_file() and (models / "studio" / "outer.npz").is_file()
    code, _, err = cli("contours", "train", dataset, "--out", models)
    assert code == 2 and "--overwrite" in err

    code, out, err = cli("contours", "detect", dataset, "--models", models)
    assert code == 0, err
    assert "wrote 6 contour maps for 2 take(s)" in out and "1 frame(s) without landmarks" in out
    take = Dataset.open(dataset).subject("S1").take("test_01")
    paths = take.assets("mono", "contours")
    assert len(paths) == 2
    chans, header = read_exr(paths[0])
    assert set(chans) == {"inner", "outer"} and chans["outer"].shape == (SIZE[1], SIZE[0])
    assert chans["outer"].dtype == np.float32 and 0 <= chans["outer"].min() and chans["outer"].max() <= 1
    assert header["camera"] == "mono" and header["frame"] == 0 and header["condition"] == "studio"
    assert "hgb" in header["detector"] and header["status"] == "ok"
    chans1, header1 = read_exr(paths[1])
    assert header1["status"] == "no-landmarks" and chans1["inner"].max() == 0
    code, _, err = cli("contours", "detect", dataset, "--models", models, "--takes", "test_01")
    assert code == 2 and "already has contour maps" in err
    code, _, err = cli("contours", "detect", dataset, "--models", models, "--takes", "test_01", "--overwrite")
    assert code == 0, err
    code, _, err = cli("contours", "detect", dataset, "--models", models, "--condition", "outdoor_sun",
                       "--overwrite")
    assert code == 2 and "outdoor_sun" in err and "studio" in err

    report = tmp_path / "contours.md"
    code, out, err = cli("contours", "evaluate", dataset, "--models", models, "--report", report)
    assert code == 0, err
    assert "| studio | retrained for this condition | 1 |" in out and "Canny" in out
    assert report.is_file() and report.with_suffix(".csv").is_file()


def test_bad_inputs(cli, dataset, tmp_path):
    code, _, err = cli("contours", "detect", dataset, "--models", tmp_path / "nothing")
    assert code == 2 and "no contour detectors" in err
    code, _, err = cli("contours", "train", dataset, "--out", tmp_path / "m", "--labels-per-condition", "0")
    assert code == 2 and "labels-per-condition" in err
    code, _, err = cli("contours", "train", tmp_path, "--out", tmp_path / "m")
    assert code == 2 and "dataset" in err.lower()


def test_labels_for_another_image_size_are_refused(dataset):
    from liplab.contours.run import labelled_frames
    from liplab.dataset import Dataset
    from liplab.errors import InputError

    sub = Dataset.open(dataset).subject("S1")
    frames = labelled_frames(sub, sub.take("train_01"), "mono")
    assert len(frames) == 4 and frames[0].load().shape == (SIZE[1], SIZE[0], 3)
    frames[0].label_size = (640, 480)
    with pytest.raises(InputError, match="640x480"):
        frames[0].load()
