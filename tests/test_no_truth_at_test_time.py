"""No truth at test time: the test-time stages give bitwise the same results when the test takes'
truth is deleted (issue: honest metrics, item 6).

Two copies of a small dataset (S1 trains, S5 is only tested) run the whole pipeline — inpainting,
contour detectors, tracking, correspondence, training, correction. In the second copy every
test and outdoor take has lost its GroundTruth mesh and its contour labels, and the world's
truth folders are gone, before anything runs. Corrected meshes, OOD scores, tracking and contour
maps of the test takes must be bitwise identical.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

SUBJECTS = ("S1", "S5")


def strip_test_truth(root: Path) -> list[str]:
    """Delete what a real test video would not have; returns the stripped takes."""
    from pxr import Sdf

    from liplab.dataset import Dataset

    ds = Dataset.open(root)
    stripped = []
    for s in ds.subjects():
        sub = ds.subject(s)
        for t in sub.takes():
            tk = sub.take(t)
            if str(tk.read_attribute("", "kind")) not in ("test", "outdoor"):
                continue
            layer = Sdf.Layer.FindOrOpen(str(tk.path))
            with Sdf.ChangeBlock():
                parent = layer.GetPrimAtPath("/Take/Capture")
                del parent.nameChildren["GroundTruth"]
            layer.Save()
            (sub.dir / "labels" / f"{t}.json").unlink()
            stripped.append(f"{s}/{t}")
        shutil.rmtree(sub.dir / "truth", ignore_errors=True)
    shutil.rmtree(Path(root) / "truth", ignore_errors=True)
    return stripped


def run_pipeline(root: Path) -> None:
    from liplab.contours.run import detect_dataset, train_dataset
    from liplab.correction import correct, correspond_subject, load_face_model, train
    from liplab.dataset import Dataset
    from liplab.inpaint.run import inpaint_dataset
    from liplab.tracking.run import track_dataset

    inpaint_dataset(root)
    train_dataset(root, root / "detectors", max_iter=10)
    detect_dataset(root, root / "detectors")
    assert not track_dataset(root).failed
    ds = Dataset.open(root)
    model = load_face_model(root)
    for s in ds.subjects():
        correspond_subject(ds.subject(s), model)
    (root / "models").mkdir()
    train(root, subjects="S1", takes="train_*", out=root / "models" / "m.npz")
    correct(root, model_path=root / "models" / "m.npz", takes="test_*", name="m")


def outputs_of(root: Path) -> dict:
    from liplab.dataset import Dataset
    from liplab.dataset.exr import read_exr

    ds = Dataset.open(root)
    out = {}
    for s in ds.subjects():
        for t in ds.subject(s).takes():
            tk = ds.subject(s).take(t)
            if not t.startswith(("test_", "outdoor_")):
                continue
            out[f"{s}/{t}/coarse"] = tk.read_mesh("Coarse")
            out[f"{s}/{t}/pose"] = tk.read_frame_data("Tracker/Coarse", "pose")
            out[f"{s}/{t}/maps"] = np.stack([read_exr(p)[0]["outer"] for p in tk.assets("mono", "contours")])
            if "Corrected/m" in tk.meshes():
                out[f"{s}/{t}/corrected"] = tk.read_mesh("Corrected/m")
                out[f"{s}/{t}/ood"] = tk.read_frame_data("Tracker/Corrected/m", "ood")
    return out


def test_test_time_stages_never_need_the_truth(quick_dataset, tmp_path):
    from liplab.bench.suite_parallel import copy_subjects

    full = copy_subjects(Path(quick_dataset), tmp_path / "full", SUBJECTS)
    blind = copy_subjects(Path(quick_dataset), tmp_path / "blind", SUBJECTS)
    stripped = strip_test_truth(blind)
    assert any(t.startswith("S5/test_") for t in stripped) and any(t.startswith("S1/test_") for t in stripped)
    run_pipeline(full)
    run_pipeline(blind)
    a, b = outputs_of(full), outputs_of(blind)
    assert a.keys() == b.keys() and any(k.endswith("corrected") for k in a)
    for k in a:
        assert a[k].tobytes() == b[k].tobytes(), f"{k} differs when the test truth is hidden"
