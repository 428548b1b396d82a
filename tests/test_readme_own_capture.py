"""The README's first "Your own capture" example, run as written (issue 16: every command of the section is
exercised by a test): an artist-made head in mm with quad OBJ frames and UVs, an ARKit-style blendshape rig, an
OpenCV calibration, videos and OpenFace landmarks, built here as small files of exactly those kinds, then the
block's `liplab convert` and `liplab info` commands in bash, stopping before `liplab reproduce` (the main job on
imported data runs in the slow plain-files round trip, tests/test_plain_files.py)."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
W, H = 320, 240
FRAMES = {"reference": 2, "take1": 6}
# ARKit-style target names -> the synthetic rig's blendshapes (weight 1)
ARKIT = {"jawOpen": "jaw_open@1.00", "mouthSmileLeft": "smile_L@1.00", "mouthSmileRight": "smile_R@1.00",
         "mouthPucker": "pucker@1.00", "mouthFunnel": "funnel@1.00", "mouthRollLower": "roll_in_lower@1.00"}


def readme_capture_block() -> str:
    """The shell block of the README's "Your own capture" worked example, up to `liplab reproduce`."""
    text = (ROOT / "README.md").read_text()
    part = text[text.index("## Your own capture"):]
    block = re.search(r"```\n(.*?)```", part, re.S).group(1)
    lines = block.splitlines()
    stop = next(i for i, ln in enumerate(lines) if ln.startswith("liplab reproduce"))
    assert all(not ln.startswith("liplab ") for ln in lines[stop + 1:]), "commands after reproduce are not run"
    return "\n".join(lines[:stop]) + "\n"


def quad_layout(faces: np.ndarray) -> list[list[tuple[int, int]]]:
    """Polygons as a modelling tool would store this triangle mesh: pairs of triangles (a, b, c), (a, c, d)
    sharing the edge a-c merged into the quad a b c d (which liplab fan-triangulates back into the same two
    triangles), the rest left as triangles. Each polygon is a list of (triangle, corner) pairs."""
    edge = {}
    for f, tri in enumerate(faces.tolist()):
        for k in range(3):
            edge[(tri[k], tri[(k + 1) % 3])] = (f, k)
    used = np.zeros(len(faces), bool)
    out = []
    for f, tri in enumerate(faces.tolist()):
        if used[f]:
            continue
        used[f] = True
        for r in range(3):                                      # (a, b, c) = tri rotated by r
            a, c = tri[r], tri[(r + 2) % 3]
            g, k = edge.get((a, c), (None, None))                # the neighbour (a, c, d) across c -> a
            if g is not None and not used[g]:
                used[g] = True
                out.append([(f, r), (f, (r + 1) % 3), (f, (r + 2) % 3), (g, (k + 2) % 3)])
                break
        else:
            out.append([(f, 0), (f, 1), (f, 2)])
    return out


def write_quad_obj(path: Path, points: np.ndarray, faces: np.ndarray, corner_uv: np.ndarray, layout) -> None:
    """An OBJ as a modelling tool writes it: vertices in mm, one `vt` per triangle corner, the polygons of
    :func:`quad_layout` (mostly quads)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as f:
        f.write("# exported by an artist's tool (mm)\n")
        np.savetxt(f, points, fmt="v %.6f %.6f %.6f")
        np.savetxt(f, corner_uv.reshape(-1, 2), fmt="vt %.6f %.6f")
        f.write("".join("f " + " ".join(f"{faces[t, c] + 1}/{3 * t + c + 1}" for t, c in poly) + "\n"
                        for poly in layout))


def build_capture(root: Path) -> dict:
    """The files of the README example under ``root``: rig/, scans/, video/, calib/, openface/, labels/ and
    mydata.toml. The head is the synthetic world's generic face (quick HQ tessellation) in mm, the rig its
    tracker model with six ARKit-named targets."""
    import cv2

    from liplab.camera import PinholeCamera
    from liplab.synth import face as fm
    from liplab.synth.tracker_model import build_tracker_model

    # the rig: neutral + targets of one topology, 68 landmark vertex ids (model space: mm)
    m = build_tracker_model()
    tuv, tl = fm.tracker_topology().corner_uv, quad_layout(m.faces)
    write_quad_obj(root / "rig" / "neutral.obj", m.neutral, m.faces, tuv, tl)
    for name, shape in ARKIT.items():
        write_quad_obj(root / "rig" / "arkit" / f"{name}.obj", m.neutral + m.blendshapes[m.blendshape_names.index(shape)],
                       m.faces, tuv, tl)
    ids = m.faces[m.landmark_tri, np.argmax(m.landmark_bary, axis=1)]
    np.savetxt(root / "rig" / "landmarks.txt", ids, fmt="%d", header="68 iBUG landmark vertex ids (0-based)")
    # the subject: neutral scan with 68 landmarks, and take1's scans (world = face space, in mm)
    hq = fm.hq_topology("quick")
    hl = quad_layout(hq.faces)
    params = fm.landmark_params()
    zero = np.zeros((1, fm.N_CONTROLS))
    write_quad_obj(root / "scans" / "A_neutral.obj", fm.evaluate(fm.GENERIC, zero, hq)[0] * 10, hq.faces, hq.corner_uv, hl)
    np.savetxt(root / "scans" / "A_landmarks.txt", fm.evaluate_points(fm.GENERIC, zero, params)[0] * 10,
               fmt="%.6f", header="68 iBUG landmarks, x y z (mm)")
    cam = PinholeCamera.look_at([0.0, 1.5, 45.0], [0.0, 1.5, 0.0], fx=420.0, width=W, height=H, name="mono")
    rng = np.random.default_rng(16)
    for take, n in FRAMES.items():
        jaw = np.linspace(0, 0.6, n) if take == "take1" else np.zeros(n)
        ctrl = np.array([fm.controls(jaw_open=a, smile_L=a / 2) for a in jaw])
        if take == "take1":
            X = fm.evaluate(fm.GENERIC, ctrl, hq) * 10
            for f in range(n):
                write_quad_obj(root / "scans" / "take1" / f"frame{f + 1}.obj", X[f], hq.faces, hq.corner_uv, hl)
        (root / "video").mkdir(exist_ok=True)
        video = cv2.VideoWriter(str(root / "video" / ("ref.mp4" if take == "reference" else f"{take}.mp4")),
                                cv2.VideoWriter_fourcc(*"mp4v"), 30, (W, H))
        for _ in range(n):
            video.write(cv2.GaussianBlur(rng.integers(0, 256, (H, W, 3), dtype=np.uint8), (0, 0), 3))
        video.release()
        if take != "take1":
            continue
        # OpenFace landmarks: the 68 points projected, OpenCV pixel centres (liplab's minus 0.5)
        lm = np.stack([cam.project(p) for p in fm.evaluate_points(fm.GENERIC, ctrl, params)]) - 0.5
        assert (lm >= 0).all() and (lm[..., 0] < W).all() and (lm[..., 1] < H).all()
        head = "frame, face_id, timestamp, confidence, success, " + ", ".join(
            [f"x_{i}" for i in range(68)] + [f"y_{i}" for i in range(68)])
        rows = [f"{f + 1}, 0, {f / 30:.3f}, 0.98, 1, " + ", ".join(f"{v:.3f}" for v in np.r_[lm[f, :, 0], lm[f, :, 1]])
                for f in range(n)]
        (root / "openface").mkdir()
        (root / "openface" / "take1.csv").write_text(head + "\n" + "\n".join(rows) + "\n")
        # lip contours of two frames (liplab pixel centres): the outer and inner lip landmark loops
        frames = {str(f): {"outer": [(lm[f, list(range(48, 60)) + [48]] + 0.5).tolist()],
                           "inner": [(lm[f, list(range(60, 68)) + [60]] + 0.5).tolist()]} for f in (0, n - 1)}
        (root / "labels").mkdir()
        (root / "labels" / "take1.json").write_text(json.dumps({"camera": "mono", "image_size": [W, H],
                                                                "frames": frames}))
    # the OpenCV calibration (cv2.FileStorage, OpenCV pixel centres, t in mm)
    (root / "calib").mkdir()
    fs = cv2.FileStorage(str(root / "calib" / "mono.yml"), cv2.FILE_STORAGE_WRITE)
    K = cam.K.copy()
    K[:2, 2] -= 0.5
    fs.write("image_width", W)
    fs.write("image_height", H)
    fs.write("camera_matrix", K)
    fs.write("distortion_coefficients", np.zeros((5, 1)))
    fs.write("R", cam.R)
    fs.write("t", cam.t.reshape(3, 1) * 10)
    fs.release()
    (root / "mydata.toml").write_text('[subjects.A]\ntrain = true\n[subjects.A.takes]\n'
                                      'reference = { role = "reference", condition = "studio" }\n'
                                      'take1 = { role = "train", condition = "studio" }\n')
    return {"model": m, "camera": cam, "quads": sum(len(p) == 4 for p in tl), "hq": hq}


def test_readme_own_capture_block_runs_as_written(tmp_path):
    from liplab.dataset import Dataset
    from liplab.face_model import FaceModel

    block = readme_capture_block()
    commands = [ln.split()[1] + (" " + ln.split()[2] if ln.split()[1] == "convert" else "")
                for ln in block.splitlines() if ln.startswith("liplab ")]
    assert {c.split()[-1] for c in commands if c.startswith("convert")} == {
        "tracker-model", "reference", "images", "cameras", "landmarks", "meshes", "labels", "manifest"}, commands
    assert "info" in commands
    built = build_capture(tmp_path)
    assert built["quads"] > 1000                                   # mostly quads, as a modeller's head
    env = {**os.environ, "LIPLAB_PROGRESS": "0",
           "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"}
    res = subprocess.run(["bash", "-e", "-o", "pipefail", "-c", block], cwd=tmp_path, env=env, capture_output=True,
                         text=True, timeout=600)
    assert res.returncode == 0, f"the README block failed ({res.returncode}): {res.stderr[-2000:]}"
    assert "polygons per mesh were fan-triangulated" in res.stderr
    # what the commands imported
    ds = Dataset.open(tmp_path / "mydata")
    got = FaceModel.load(tmp_path / "mydata" / "tracker" / "model.npz")
    m = built["model"]
    assert got.units == "cm" and got.n_blendshapes == len(ARKIT) and len(got.faces) == len(m.faces)
    assert np.abs(got.neutral - m.neutral * 0.1).max() < 1e-6 and sorted(got.blendshape_names) == sorted(ARKIT)
    jaw = got.blendshapes[got.blendshape_names.index("jawOpen")]
    assert np.abs(jaw - m.blendshapes[m.blendshape_names.index(ARKIT["jawOpen"])] * 0.1).max() < 1e-6
    sub = ds.subject("A")
    ref = sub.read_reference()
    assert len(ref["points"]) == built["hq"].u.size and ref["uv"] is not None and ref["lip_vertices"].any()
    take = sub.take("take1")
    assert take.num_frames == FRAMES["take1"] and take.fps == 30 and sub.take("reference").num_frames == 2
    assert take.has_calibration("mono") and len(take.assets("mono", "frame")) == FRAMES["take1"]
    cam = take.read_camera("mono")
    assert np.abs(cam.K - built["camera"].K).max() < 1e-9 and np.abs(cam.t - built["camera"].t).max() < 1e-9
    lm = take.read_frame_data("Capture/Cameras/mono", "landmarks")
    assert lm.shape == (FRAMES["take1"], 68, 2) and np.isfinite(lm).all()
    gt = take.read_mesh("GroundTruth")
    assert gt.shape == (FRAMES["take1"], built["hq"].u.size, 3) and take.read_uv("GroundTruth") is not None
    assert (sub.dir / "labels" / "take1.json").is_file()
    man = ds.manifest()
    assert man.role("A", "reference") == "reference" and man.role("A", "take1") == "train"
    assert "take take1 [train, studio]" in res.stdout and "reference capture  ok" in res.stdout, res.stdout
