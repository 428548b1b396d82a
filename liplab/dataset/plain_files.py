"""A dataset as plain files (``liplab synth ... --export-files DIR``, ``liplab convert export-files``).

Writes what the main job needs from a dataset, in the formats the ``liplab convert`` importers read,
so that the README's "Your own capture" script rebuilds the dataset from ``DIR`` with ``liplab
convert`` alone (``tests/test_plain_files.py`` runs it and compares the reports)::

    DIR/manifest.toml                       roles, conditions, trainable subjects (convert manifest)
    DIR/truth/correspondence.npz            the world's true tracker->HQ correspondence, if known
                                            (evaluation only: the honest metric; convert correspondence)
    DIR/tracker/neutral.obj                 the tracker model (convert tracker-model), float64 exact:
    DIR/tracker/blendshapes/NNN_<name>.obj    one target per blendshape (neutral + displacement)
    DIR/tracker/identity/NN.obj               one target per identity direction
    DIR/tracker/landmarks.txt                 68 lines 'triangle b0 b1 b2' (surface points)
    DIR/tracker/{lip_mask,mouth_mask,contour_field,contour_level,units}.txt   (units: of the meshes, --units)
    DIR/subjects/<S>/reference.obj          the reference capture (convert reference), cm, with UVs;
    DIR/subjects/<S>/reference_{lip,mouth}_mask.txt   its masks; its 68 landmarks are triangulated from
                                              the reference take's studio views (--landmarks views), or
    DIR/subjects/<S>/reference_landmarks.txt  68 'x y z' lines when the dataset stores them
    DIR/subjects/<S>/takes/<T>/             one folder per take:
        cameras.yml                         OpenCV FileStorage, one mapping per camera (convert cameras;
                                              OpenCV pixel centres); studio cameras only where they
                                              have frames (the reference capture)
        frames/<cam>/NNNNN.png              frames of every camera that has any (convert images frames/:
                                              every camera in one call)
        tattooed                            empty file: the frames show lip tattoos (--tattooed)
        landmarks/<cam>.csv                 OpenFace-style x_0..x_67, y_0..y_67 (convert landmarks
                                              landmarks/: every camera in one call)
        meshes/NNNNN.ply                    the HQ mesh sequence (binary PLY, or OBJ), cm (convert meshes)
        labels.json                         lip contour labels (convert labels)
        categories.txt                      one category per frame (convert categories)

Numbers are written so that the import gives back the stored values: float32 with 9 significant
digits, float64 with 17; PNG frames are copied byte for byte. Only the synthetic world's
``truth/correspondence.npz`` of its secrets is exported (clean frames, label maps and true controls
are the synthetic world's own evaluation data, which a capture does not have).
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np

from liplab.errors import InputError
from liplab.log import log, progress

MONO = "mono"


def _txt(path: Path, rows, fmt: str) -> None:
    np.savetxt(path, np.asarray(rows), fmt=fmt)


def write_obj64(path: Path, points: np.ndarray, faces: np.ndarray) -> None:
    """An OBJ with float64 coordinates (17 significant digits: exact)."""
    with open(path, "w") as f:
        np.savetxt(f, np.asarray(points, np.float64), fmt="v %.17g %.17g %.17g")
        np.savetxt(f, np.asarray(faces, np.int64) + 1, fmt="f %d %d %d")


def write_opencv_cameras(path: Path, cameras: list) -> None:
    """Cameras as an OpenCV FileStorage YAML: one mapping per camera name (camera_matrix with OpenCV's
    pixel centres, distortion_coefficients, R, t, image_width, image_height)."""
    import cv2

    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    try:
        for c in cameras:
            K = np.array(c.K, np.float64).copy()
            K[0, 2] -= 0.5
            K[1, 2] -= 0.5
            fs.startWriteStruct(c.name, cv2.FileNode_MAP)
            fs.write("camera_matrix", K)
            fs.write("distortion_coefficients", np.asarray(c.dist, np.float64).reshape(1, -1))
            fs.write("R", np.asarray(c.R, np.float64))
            fs.write("t", np.asarray(c.t, np.float64).reshape(3, 1))
            fs.write("image_width", int(c.width))
            fs.write("image_height", int(c.height))
            fs.endWriteStruct()
    finally:
        fs.release()


def write_landmark_csv(path: Path, lm: np.ndarray) -> None:
    """(F, 68, 2) landmarks (liplab pixel centres) as an OpenFace-style CSV (OpenCV pixel centres);
    a frame without landmarks has success 0; a missing point is 'nan'."""
    lm = np.asarray(lm, np.float64) - 0.5
    F = len(lm)
    none = ~np.isfinite(lm).any(axis=(1, 2))
    head = ["frame", "success"] + [f"x_{i}" for i in range(68)] + [f"y_{i}" for i in range(68)]
    lines = [",".join(head)]
    for f in range(F):
        vals = np.concatenate([lm[f, :, 0], lm[f, :, 1]])
        if none[f]:
            vals = np.zeros_like(vals)
        lines.append(",".join([str(f + 1), "0" if none[f] else "1"] + [repr(float(v)) for v in vals]))
    path.write_text("\n".join(lines) + "\n")


def export_plain_files(dataset, out: str | os.PathLike, *, mesh_format: str = "ply", overwrite: bool = False) -> list[str]:
    """Write ``dataset`` (a :class:`liplab.dataset.Dataset` or its folder) as plain files under ``out``
    (the module's layout); returns summary lines. ``out`` must be missing or empty (``overwrite``: replaced)."""
    from liplab.dataset.dataset import Dataset
    from liplab.dataset.manifest import to_toml
    from liplab.dataset.meshio import write_obj, write_ply
    from liplab.face_model import FaceModel

    ds = dataset if isinstance(dataset, Dataset) else Dataset.open(dataset)
    out = Path(out)
    if mesh_format not in ("obj", "ply"):
        raise InputError(f"unknown mesh format {mesh_format!r}: use obj or ply")
    if out.exists():
        if not out.is_dir():
            raise InputError(f"{out} exists and is not a folder")
        if any(out.iterdir()):
            if not overwrite:
                raise InputError(f"output folder {out} is not empty (use --overwrite to replace it)")
            shutil.rmtree(out)
    model_path = ds.root / "tracker" / "model.npz"
    if not model_path.is_file():
        raise InputError(f"{ds.root} has no tracker model (tracker/model.npz) to export")
    model = FaceModel.load(model_path)
    out.mkdir(parents=True, exist_ok=True)
    lines = []

    # the manifest
    (out / "manifest.toml").write_text(to_toml(ds.manifest(), header=f"liplab dataset manifest of {ds.root}"))

    # the world's true correspondence (evaluation only)
    truth = ds.root / "truth" / "correspondence.npz"
    if truth.is_file():
        (out / "truth").mkdir()
        shutil.copyfile(truth, out / "truth" / "correspondence.npz")

    # the tracker model
    tdir = out / "tracker"
    (tdir / "blendshapes").mkdir(parents=True)
    (tdir / "identity").mkdir()
    V0 = np.asarray(model.neutral, np.float64)
    faces = np.asarray(model.faces, np.int64)
    write_obj64(tdir / "neutral.obj", V0, faces)
    for i, (name, d) in enumerate(zip(model.blendshape_names, np.asarray(model.blendshapes, np.float64))):
        safe = "".join(ch if ch.isalnum() or ch in "_-@." else "_" for ch in str(name))
        write_obj64(tdir / "blendshapes" / f"{i:03d}_{safe}.obj", V0 + d, faces)
    for i, d in enumerate(np.asarray(model.identity_basis, np.float64)):
        write_obj64(tdir / "identity" / f"{i:02d}.obj", V0 + d, faces)
    with open(tdir / "landmarks.txt", "w") as f:
        for t, b in zip(model.landmark_tri, model.landmark_bary):
            f.write(f"{int(t)} {float(b[0])!r} {float(b[1])!r} {float(b[2])!r}\n")
    _txt(tdir / "lip_mask.txt", np.flatnonzero(model.lip_vertices), "%d")
    _txt(tdir / "mouth_mask.txt", np.flatnonzero(model.mouth_vertices), "%d")
    _txt(tdir / "contour_field.txt", np.asarray(model.contour_field, np.float64), "%.17g")
    (tdir / "contour_level.txt").write_text(repr(float(model.contour_level)) + "\n")
    (tdir / "units.txt").write_text(f"{model.units}\n")     # the model's own units (the synthetic tracker's: mm)
    lines.append(f"tracker model: {model.n_vertices} vertices, {len(model.blendshape_names)} blendshapes, "
                 f"{len(model.identity_basis)} identity directions -> {tdir}")

    writer = write_obj if mesh_format == "obj" else write_ply
    n_takes = 0
    for sname in ds.subjects():
        sub = ds.subject(sname)
        sdir = out / "subjects" / sname
        sdir.mkdir(parents=True)
        if sub.has_reference():
            ref = sub.read_reference()
            write_obj(sdir / "reference.obj", ref["points"], ref["faces"], uv=ref.get("uv"),
                      comment=f"liplab subject {sname} reference capture (cm)")
            lip = ref.get("lip_vertices")
            if lip is not None:
                _txt(sdir / "reference_lip_mask.txt", np.flatnonzero(np.asarray(lip, bool)), "%d")
            if ref.get("mouth_mask") is not None:
                _txt(sdir / "reference_mouth_mask.txt", np.flatnonzero(np.asarray(ref["mouth_mask"], bool)), "%d")
            if ref.get("landmarks") is not None:
                _txt(sdir / "reference_landmarks.txt", np.asarray(ref["landmarks"], np.float64), "%.17g")
        for tname in progress(sub.takes(), desc=f"export {sname}", unit="take"):
            tk = sub.take(tname)
            tdir_ = sdir / "takes" / tname
            tdir_.mkdir(parents=True)
            n_takes += 1
            cams = [c for c in tk.cameras() if tk.has_calibration(c)]
            with_frames = [c for c in tk.cameras() if "frame" in tk.asset_kinds(c)]
            # studio cameras matter only where they have frames (the reference capture); the tracking
            # camera always
            keep = [c for c in cams if c in with_frames or c == MONO]
            if keep:
                write_opencv_cameras(tdir_ / "cameras.yml", [tk.read_camera(c) for c in keep])
            for c in with_frames:
                fdir = tdir_ / "frames" / c
                fdir.mkdir(parents=True)
                for i, p in enumerate(tk.assets(c, "frame")):
                    shutil.copyfile(p, fdir / f"{i:05d}.png")
            try:
                tattooed = bool(tk.read_attribute("", "tattooed"))
            except InputError:
                tattooed = False
            if tattooed:
                (tdir_ / "tattooed").write_text("")
            for c in tk.cameras():
                if "landmarks" in tk.frame_data(f"Capture/Cameras/{c}") and (c in with_frames or c in keep):
                    (tdir_ / "landmarks").mkdir(exist_ok=True)
                    write_landmark_csv(tdir_ / "landmarks" / f"{c}.csv",
                                       tk.read_frame_data(f"Capture/Cameras/{c}", "landmarks"))
            if "GroundTruth" in tk.meshes():
                mdir = tdir_ / "meshes"
                mdir.mkdir()
                pts = tk.read_mesh("GroundTruth")
                fc = tk.read_faces("GroundTruth")
                uv = tk.read_uv("GroundTruth")
                for i in range(len(pts)):
                    writer(mdir / f"{i:05d}.{mesh_format}", pts[i], fc, uv=uv)
            lab = sub.dir / "labels" / f"{tname}.json"
            if lab.is_file():
                doc = json.loads(lab.read_text())
                (tdir_ / "labels.json").write_text(json.dumps({k: doc[k] for k in ("camera", "image_size", "frames")
                                                               if k in doc}))
            cats = tk.categories()
            if cats:
                (tdir_ / "categories.txt").write_text("\n".join(cats) + "\n")
    lines.append(f"{len(ds.subjects())} subject(s), {n_takes} take(s) -> {out}"
                 + ("; truth/correspondence.npz (the honest metric)" if truth.is_file() else ""))
    for line in lines:
        log(line)
    return lines
