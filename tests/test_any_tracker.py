"""Any tracker: a Coarse mesh sequence made by another tracker (no liplab pose, weights or identity)
is adopted — identity and poses estimated from the meshes — and corrected like liplab's own.

The "other tracker" here is liplab's tracker with its pose, weights, flags and identity deleted
(the meshes are exactly what it tracked), so the adopted path can be compared with the native one.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

SUBJECTS = ("S1", "S5")


def strip_tracker_internals(root: Path) -> None:
    """Leave only the Coarse meshes: what `liplab convert npz --as Coarse` of another tracker gives."""
    from pxr import Sdf

    from liplab.dataset import Dataset

    ds = Dataset.open(root)
    for s in ds.subjects():
        sub = ds.subject(s)
        for t in sub.takes():
            layer = Sdf.Layer.FindOrOpen(str(sub.take(t).path))
            prim = layer.GetPrimAtPath("/Take/Tracker/Coarse")
            for name in [p.name for p in prim.properties if p.name.startswith("liplab:")]:
                prim.RemoveProperty(prim.properties[name])
            layer.Save()
        slayer = Sdf.Layer.FindOrOpen(str(sub.dir / "subject.usda"))
        del slayer.GetPrimAtPath("/Subject").nameChildren["tracker"]
        slayer.Save()


@pytest.fixture(scope="module")
def native_and_adopted(quick_dataset, tmp_path_factory):
    from liplab.bench.suite_parallel import copy_subjects
    from liplab.stages import run_track

    base = tmp_path_factory.mktemp("anytracker")
    native = copy_subjects(Path(quick_dataset), base / "native", SUBJECTS)
    assert not run_track(native).failed
    adopted = base / "adopted"
    import shutil

    shutil.copytree(native, adopted)
    strip_tracker_internals(adopted)
    return native, adopted


def test_adopted_poses_match_the_trackers_own(native_and_adopted):
    from liplab.dataset import Dataset
    from liplab.stages import run_track
    from liplab.tracking.adopt import is_imported

    native, adopted = native_and_adopted
    ds = Dataset.open(adopted)
    assert all(is_imported(ds.subject(s).take(t)) for s in ds.subjects() for t in ds.subject(s).takes())
    report = run_track(adopted)
    assert len(report.written) == sum(len(ds.subject(s).takes()) for s in ds.subjects())
    assert all("adopted" in r.detail for r in report.rows)
    a = Dataset.open(adopted).subject("S1").take("test_01").read_frame_data("Tracker/Coarse", "pose")
    n = Dataset.open(native).subject("S1").take("test_01").read_frame_data("Tracker/Coarse", "pose")
    # same meshes: the pose differs only by how the identity was estimated (landmarks vs the mesh)
    rot = np.einsum("fij,fkj->fik", a[:, :3, :3] / np.cbrt(np.linalg.det(a[:, :3, :3]))[:, None, None],
                    n[:, :3, :3] / np.cbrt(np.linalg.det(n[:, :3, :3]))[:, None, None])
    ang = np.degrees(np.arccos(np.clip((np.trace(rot, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert ang.max() < 2.0


def test_adopted_takes_are_corrected(native_and_adopted, tmp_path):
    """correspond → train (PCA features: no contour maps needed) → correct on the adopted dataset;
    the corrected meshes come close to the native path's."""
    from liplab.dataset import Dataset
    from liplab.stages import Selection, run_correct, run_correspond, run_train, run_track

    results = {}
    for key, root in zip(("native", "adopted"), native_and_adopted):
        if key == "adopted":
            run_track(root, overwrite=True)
        run_correspond(root, overwrite=True)
        model = tmp_path / f"{key}.npz"
        run_train(root, Selection.of("S1", "train_*"), out=model, feature_set="pca")
        rep = run_correct(root, Selection.of(takes="test_*"), model_path=model, name="m", overwrite=True)
        assert len(rep.written) == 2
        results[key] = Dataset.open(root).subject("S5").take("test_01").read_mesh("Corrected/m")
    d = np.linalg.norm(results["native"] - results["adopted"], axis=-1)
    assert np.isfinite(d).all() and d.mean() < 0.05, d.mean()
