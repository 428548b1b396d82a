"""`liplab convert images DIR` / `liplab convert landmarks DIR` without --camera: every camera of a take in one
call (DIR/<camera>/*.png, DIR/<camera>.csv), the same dataset as one call per camera (issue 16: the README's
plain-files script makes one call per take instead of one per camera). The bad inputs of these forms are rows of
tests/bad_inputs/cases.toml; the all-or-nothing cases that need a take with several cameras are here."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np
import pytest

from liplab.dataset import Dataset
from liplab.dataset.images import write_image

F = 4
CAMERAS = {"cam0": (32, 24), "cam1": (40, 30), "cam10": (32, 24), "mono": (24, 16)}   # natural order cam1 < cam10


def _files(root: Path) -> dict:
    """{relative path: sha256} of every file under ``root`` (hidden files too)."""
    out = {}
    for dirpath, _, names in os.walk(root):
        for n in names:
            p = Path(dirpath) / n
            out[str(p.relative_to(root))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


@pytest.fixture
def capture(tmp_path):
    """frames/<camera>/ (F PNGs each, JPEG for cam1: re-encoded on import), landmarks/<camera>.csv, cameras.json."""
    rng = np.random.default_rng(4)
    src = tmp_path / "capture"
    cams = {}
    for cam, (w, h) in CAMERAS.items():
        folder = src / "frames" / cam
        folder.mkdir(parents=True)
        for i in range(F):
            write_image(folder / f"f{i + 1}.{'jpg' if cam == 'cam1' else 'png'}",
                        rng.integers(0, 256, (h, w, 3), dtype=np.uint8))
        lm = np.stack([rng.uniform(0, w - 1, (F, 68)), rng.uniform(0, h - 1, (F, 68))], axis=2)
        lm[1, 3] = np.nan if cam == "mono" else lm[1, 3]
        cols = [f"x_{i}" for i in range(68)] + [f"y_{i}" for i in range(68)]
        rows = ["frame,confidence," + ",".join(cols)]
        for f in range(F):
            conf = 0.1 if (cam == "cam0" and f == 2) else 0.98
            vals = np.concatenate([lm[f, :, 0], lm[f, :, 1]])
            rows.append(f"{f + 1}, {conf}, " + ", ".join("" if np.isnan(v) else f"{v:.4f}" for v in vals))
        (src / "landmarks").mkdir(exist_ok=True)
        (src / "landmarks" / f"{cam}.csv").write_text("\n".join(rows) + "\n")
        cams[cam] = {"K": [[30.0, 0, w / 2], [0, 30.0, h / 2], [0, 0, 1]], "dist": [0, 0, 0, 0, 0],
                     "R": np.eye(3).tolist(), "t": [0, 0, 50], "width": w, "height": h}
    del cams["cam10"]                                               # one camera without a calibration
    (src / "cameras.json").write_text(json.dumps({"cameras": cams}))
    return src


def _take_args(ds):
    return ["--dataset", ds, "--subject", "S1", "--take", "train_01"]


def _read_back(ds: Path) -> dict:
    """What the take holds, read through the dataset API."""
    t = Dataset.open(ds).subject("S1").take("train_01")
    out = {"fps": t.fps, "start": t.start, "frames": t.num_frames, "cameras": sorted(t.cameras()),
           "tattooed": bool(t.read_attribute("", "tattooed")), "manifest": Dataset.open(ds).manifest()}
    for cam in t.cameras():
        out[cam] = {"assets": t.asset_strings(cam, "frame") if "frame" in t.asset_kinds(cam) else None,
                    "calibrated": t.has_calibration(cam)}
        if "landmarks" in t.frame_data(f"Capture/Cameras/{cam}"):
            out[cam]["landmarks"] = t.read_frame_data(f"Capture/Cameras/{cam}", "landmarks")
    return out


def _same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        if isinstance(a[k], dict) and "landmarks" in a[k]:
            x, y = a[k].pop("landmarks"), b[k].pop("landmarks")
            assert x.dtype == y.dtype and np.array_equal(x, y, equal_nan=True), k
        assert a[k] == b[k], k


def test_one_call_per_take_equals_one_call_per_camera(cli, capture, tmp_path):
    per_cam, one = tmp_path / "per_camera", tmp_path / "one_call"
    for ds in (per_cam, one):
        code, _, err = cli("convert", "cameras", capture / "cameras.json", *_take_args(ds), "--add")
        assert code == 0, err
    logs = []
    for cam in sorted(CAMERAS, key=lambda c: (len(c), c)):         # cam0 cam1 mono cam10: the order differs
        code, _, err = cli("convert", "images", capture / "frames" / cam, *_take_args(per_cam), "--camera", cam,
                           "--add", "--tattooed", "--role", "train", "--condition", "studio")
        assert code == 0, err
        logs.append(err)
    code, _, err_one = cli("convert", "images", capture / "frames", *_take_args(one), "--add", "--tattooed",
                           "--role", "train", "--condition", "studio")
    assert code == 0, err_one
    for cam in CAMERAS:   # one summary line per camera, as the per-camera calls print them
        line = next(ln for ln in "".join(logs).splitlines() if f"of camera {cam} to" in ln)
        assert line.replace(str(per_cam), str(one)) in err_one
    for cam in sorted(CAMERAS):
        code, _, err = cli("convert", "landmarks", capture / "landmarks" / f"{cam}.csv", *_take_args(per_cam),
                           "--camera", cam)
        assert code == 0, err
    code, _, err = cli("convert", "landmarks", capture / "landmarks", *_take_args(one))
    assert code == 0, err
    assert err.count("wrote 68 landmarks x 4 frames of camera") == len(CAMERAS)
    assert "1 frame(s) without landmarks (1 below --min-confidence 0.5 or failed)" in err   # cam0's frame 2
    # every file of the two datasets byte for byte (frames, take layer, dataset.usda), and the take read back
    assert _files(one / "S1" / "frames") == _files(per_cam / "S1" / "frames")
    assert _files(one) == _files(per_cam)
    a, b = _read_back(per_cam), _read_back(one)
    assert a["frames"] == F and a["tattooed"] and len(a["cameras"]) == 4 and a["cam10"]["calibrated"] is False
    _same(a, b)


def test_a_refused_camera_writes_nothing(cli, capture, tmp_path):
    """All or nothing: a camera refused after others were read (and their frames staged) leaves the take and
    its folders as they were."""
    ds = tmp_path / "ds"
    cams = json.loads((capture / "cameras.json").read_text())
    cams["cameras"] = {"mono": dict(cams["cameras"]["mono"], width=26)}
    (tmp_path / "mono26.json").write_text(json.dumps(cams))
    for argv in (["cameras", capture / "cameras.json"], ["cameras", tmp_path / "mono26.json", "--overwrite"],
                 ["images", capture / "frames" / "cam0", "--camera", "cam0"]):
        code, _, err = cli("convert", *argv, *_take_args(ds), "--add")
        assert code == 0, err
    before = _files(ds)
    # mono's images (24x16) do not match its calibration: cam0 (replaced), cam1 and cam10 were staged before it
    code, _, err = cli("convert", "images", capture / "frames", *_take_args(ds), "--add", "--overwrite")
    assert code == 2 and "images are 24x16 but camera mono is calibrated for 26x16" in err and err.count("\n") == 1
    assert _files(ds) == before                                     # no staging folder, no new camera folder
    # landmarks: cam0 and cam1 (calibrated) are fine, cam10 is not a camera of the take (no frames, no calibration)
    code, _, err = cli("convert", "landmarks", capture / "landmarks", *_take_args(ds))
    assert code == 2 and "take train_01 has no camera 'cam10'" in err and err.count("\n") == 1
    assert _files(ds) == before
    # ... and without cam10, mono's file is a row short
    (capture / "landmarks" / "cam10.csv").unlink()
    lines = (capture / "landmarks" / "mono.csv").read_text().splitlines()
    (capture / "landmarks" / "mono.csv").write_text("\n".join(lines[:-1]) + "\n")
    code, _, err = cli("convert", "landmarks", capture / "landmarks", *_take_args(ds))
    assert code == 2 and "mono.csv has landmarks for 3 frames but take train_01 has 4" in err
    assert _files(ds) == before
    code, _, err = cli("convert", "landmarks", capture / "landmarks", *_take_args(ds), "--format", "pts")
    assert code == 2 and "is a folder of <camera>.csv files; --format pts does not apply" in err
