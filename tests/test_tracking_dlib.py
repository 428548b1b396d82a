"""The real-landmark path on a real photograph: dlib's 68-point detector -> tracker -> a written mesh.

Needs the optional extra (`pip install -e '.[dlib]'`); skipped with a message when it is absent.
There is no truth for the photograph: the test checks that the path runs end to end and writes a
tracked, finite mesh whose landmarks fit the detected ones.
"""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from liplab.tracking.landmarks import dlib_available

pytestmark = pytest.mark.skipif(not dlib_available(),
                                reason="optional dlib extra not installed (pip install -e '.[dlib]')")


def photo_dataset(root, img):
    from liplab.camera import PinholeCamera
    from liplab.dataset import Dataset
    from liplab.dataset.images import write_image
    from liplab.modelio import save_model
    from liplab.synth import tracker_model as tm

    ds = Dataset.create(root)
    subj = ds.add_subject("P1")
    H, W = img.shape[:2]
    # an uncalibrated photo: a guessed pinhole (focal length 1.2 x width, centred), 60 cm away
    cam = PinholeCamera.look_at([0, 0, 60], [0, 0, 0], fx=1.2 * W, width=W, height=H, name="mono")
    for name in ("reference", "photo"):
        tk = subj.create_take(name, fps=30)
        p = tk.default_asset_path("mono", "frame", 0)
        p.parent.mkdir(parents=True, exist_ok=True)
        write_image(p, img)
        tk.write_camera(cam)
        tk.write_assets("mono", "frame", [p])
        tk.save()
    built = tm.build_tracker_model()
    (ds.root / "tracker").mkdir()
    save_model(ds.root / "tracker" / "model.npz", built.to_arrays(),
               {"kind": "tracker_model", "units": "mm", "blendshape_names": built.blendshape_names})
    return ds.root


def test_dlib_on_a_real_photograph_writes_a_tracked_mesh(tmp_path, cli):
    from skimage import data

    from liplab.dataset import Dataset
    from liplab.tracking import DlibLandmarks

    img = data.astronaut()
    lm = DlibLandmarks().detect(img)
    assert np.isfinite(lm).all() and lm.shape == (68, 2)
    # the landmarks sit on the face: eyes above the mouth, inside the image
    assert lm[36:48, 1].mean() < lm[48:68, 1].mean()
    assert (lm >= 0).all() and (lm[:, 0] < img.shape[1]).all() and (lm[:, 1] < img.shape[0]).all()

    root = photo_dataset(tmp_path / "photo", img)
    code, out, err = cli("track", root, "--landmarks", "dlib")
    assert code == 0, err
    assert "tracked 2 take(s)" in out and "landmarks from dlib" in out
    tk = Dataset.open(root).subject("P1").take("photo")
    C = tk.read_mesh("Coarse")
    assert C.shape[0] == 1 and np.isfinite(C).all()
    assert tk.read_frame_data("Tracker/Coarse", "tracked").all()
    assert tk.read_attribute("Tracker/Coarse", "landmarkSource") == "dlib"
    np.testing.assert_allclose(tk.read_frame_data("Tracker/Coarse", "landmarks")[0], lm, atol=1e-3)
    # the model's landmarks fit the detected ones (median within 10% of the inter-ocular distance)
    assert tk.read_frame_data("Tracker/Coarse", "residual")[0] < 10.0


def test_dlib_frame_without_a_face_is_untracked(tmp_path, cli):
    from skimage import data

    from liplab.dataset import Dataset
    from liplab.dataset.images import write_image

    img = data.astronaut()
    root = photo_dataset(tmp_path / "photo", img)
    tk = Dataset.open(root).subject("P1").take("photo")
    blank = tk.assets("mono", "frame")[0]
    write_image(blank, np.full_like(img, 127))             # the face has gone: a grey frame
    code, out, err = cli("track", root, "--landmarks", "dlib")
    assert code == 2
    assert "P1/photo" in err and "no face detected" in err
    assert "Coarse" in Dataset.open(root).subject("P1").take("reference").meshes()
    shutil.rmtree(root)
