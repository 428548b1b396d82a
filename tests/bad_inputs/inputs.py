"""Input files of the bad-input corpus (cases.toml), made from a row's ``input`` table.

``make(spec, folder)`` writes the input a case names and returns its path. ``spec["make"]`` picks the
generator; the other keys are its parameters. Every generator starts from a valid input and breaks one
thing, so a case tests exactly the defect it names. ``build_tiny`` makes the small dataset most cases
run against, through the CLI as a user would. ``damage`` applies a row's ``damage`` to a fresh copy of
it (for validate/correct cases whose bad input is the dataset itself).
"""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np

F = 4                      # frames of the tiny dataset's take
GRID = (3, 4)              # vertices of its mesh: a 3 x 4 grid, 12 triangles
SIZE = (32, 24)            # its camera's image size
ROOT = Path(__file__).resolve().parents[2]


def grid_faces(rows: int = GRID[0], cols: int = GRID[1]) -> np.ndarray:
    """Proper manifold triangles of a rows x cols vertex grid."""
    faces = []
    for r in range(rows - 1):
        for c in range(cols - 1):
            a, b, d, e = r * cols + c, r * cols + c + 1, (r + 1) * cols + c, (r + 1) * cols + c + 1
            faces += [[a, b, e], [a, e, d]]
    return np.array(faces, np.int64)


def grid_points(frames: int = F, seed: int = 0) -> np.ndarray:
    rows, cols = GRID
    y, x = np.mgrid[0:rows, 0:cols].astype(np.float32)
    base = np.stack([x.ravel(), y.ravel(), np.zeros(rows * cols, np.float32)], axis=1)
    rng = np.random.default_rng(seed)
    return (base[None] + rng.normal(0, 0.05, (frames, len(base), 3))).astype(np.float32)


def similarity(frames: int = F, scale: float = 0.1) -> np.ndarray:
    m = np.tile(np.eye(4), (frames, 1, 1))
    m[:, :3, :3] *= scale
    m[:, :3, 3] = [0.0, 0.0, 50.0]
    return m


def camera_entry(**over) -> dict:
    e = {"K": [[40.0, 0, 16.0], [0, 40.0, 12.0], [0, 0, 1]], "dist": [0, 0, 0, 0, 0],
         "R": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "t": [0, 0, 60], "width": SIZE[0], "height": SIZE[1]}
    e.update(over)
    return e


def write_images(folder: Path, n: int = F, size=SIZE, sizes=None, seed: int = 0) -> Path:
    from liplab.dataset.images import write_image

    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    for i in range(n):
        w, h = sizes[i] if sizes else size
        write_image(folder / f"f{i:03d}.png", rng.integers(0, 256, (h, w, 3), dtype=np.uint8))
    return folder


# ---------------------------------------------------------------------- the tiny dataset
def build_tiny(run, root: Path) -> Path:
    """S1/T1: GroundTruth and Coarse (pose, weights) meshes of 4 frames, camera mono 32x24 with frames,
    made with ``liplab convert``; ``run(*argv)`` runs the CLI and returns (code, out, err)."""
    src = root / "src"
    src.mkdir(parents=True)
    ds = root / "ds"
    pts, faces = grid_points(), grid_faces()
    np.savez(src / "gt.npz", points=pts, faces=faces)
    np.savez(src / "coarse.npz", points=pts * 1.01, faces=faces, pose=similarity(),
             weights=np.zeros((F, 5), np.float32))
    (src / "cams.json").write_text(json.dumps({"cameras": {"mono": camera_entry()}}))
    write_images(src / "frames")
    common = ["--dataset", ds, "--subject", "S1", "--take", "T1"]
    for argv in (["convert", "npz", src / "gt.npz", *common, "--as", "GroundTruth"],
                 ["convert", "npz", src / "coarse.npz", *common, "--as", "Coarse", "--add"],
                 ["convert", "cameras", src / "cams.json", *common, "--add"],
                 ["convert", "images", src / "frames", *common, "--camera", "mono", "--add"]):
        code, out, err = run(*argv)
        assert code == 0, (argv, err)
    return ds


def damage(ds: Path, kind: str) -> None:
    """Break a fresh copy of the tiny dataset the way ``kind`` says (as another tool, or a crash, would)."""
    from liplab.dataset import Dataset

    take = Dataset.open(ds).subject("S1").take("T1")
    faces = grid_faces()
    if kind == "repeated_vertex":
        bad = faces.copy()
        bad[0] = [0, 0, 5]
        take.write_mesh("GroundTruth", grid_points(), bad, overwrite=True)
    elif kind == "zero_area":
        pts = grid_points()
        pts[:, 5] = pts[:, 0]  # two corners of triangles of vertex 5 coincide with vertex 0
        take.write_mesh("GroundTruth", pts, faces, overwrite=True)
    elif kind == "nonmanifold":
        take.write_mesh("GroundTruth", grid_points(), np.vstack([faces, [[0, 5, 2]]]), overwrite=True)
    elif kind in ("zero_pose", "singular_pose"):
        pose = np.zeros((F, 4, 4)) if kind == "zero_pose" else similarity()
        if kind == "singular_pose":
            pose[:, 2, :3] = 0.0
        take.write_frame_data("Tracker/Coarse", "pose", pose)
    elif kind == "orphan_frames":
        write_images(ds / "S1" / "frames" / "mono" / "T1-2", n=2)
        return
    elif kind == "import_staging":
        write_images(ds / "S1" / "frames" / "mono" / ".T1.import-abc123", n=2)
        return
    elif kind == "export_staging":
        (ds / ".x.export-abc123" / "new").mkdir(parents=True)
        return
    elif kind == "syntax_dataset":
        (ds / "dataset.usda").write_text('#usda 1.0\n(\n    defaultPrim = "Dataset"\n)\n\ndef Xform "Dataset"\n{\n'
                                         '    string liplab:format = \n}\n')
        return
    elif kind == "syntax_subject":
        text = (ds / "S1" / "subject.usda").read_text()
        (ds / "S1" / "subject.usda").write_text(text.replace("{", "{{", 1))
        return
    else:
        raise ValueError(f"unknown damage {kind!r}")
    take.save()


# ---------------------------------------------------------------------- input files
def make(spec: dict, folder: Path) -> Path:
    spec = dict(spec)
    kind = spec.pop("make")
    return GENERATORS[kind](folder, **spec)


def _npz(folder: Path, name: str = "in.npz", points: str = "ok", faces: str = "ok", pose: str | None = None,
         weights: str | None = None, frames: int = F, drop: str | None = None) -> Path:
    pts = grid_points(frames)
    f = grid_faces()
    if points == "nan":
        pts[1, 3, 0] = np.nan
    elif points == "inf":
        pts[2, 0, 1] = np.inf
    elif points == "2d":
        pts = pts[0]
    elif points == "str":
        pts = np.full(pts.shape, "a")
    elif points == "empty":
        pts = np.zeros((0, 12, 3), np.float32)
    elif points == "collinear":
        pts[:] = np.arange(12, dtype=np.float32)[None, :, None] * [1.0, 2.0, 3.0]
    if faces == "oob":
        f[3, 1] = 12
    elif faces == "neg":
        f[0, 0] = -1
    elif faces == "quads":
        f = np.hstack([f, f[:, :1]])
    elif faces == "float":
        f = f + 0.5
    elif faces == "repeat":
        f[2] = [4, 4, 5]
    elif faces == "dup":
        f = np.vstack([f, f[:1]])
    elif faces == "nonmanifold":  # interior edge 0-5 gets a third triangle
        f = np.vstack([f, [[0, 5, 2]]])
    arrays = {"points": pts, "faces": f}
    if pose is not None:
        m = similarity(frames)
        if pose == "F3":
            m = np.zeros((frames, 3))
        elif pose == "zeros":
            m = np.zeros((frames, 4, 4))
        elif pose == "singular":
            m[:, 1, :3] = 0.0
        elif pose == "shear":
            m[:, 0, 1] = 0.05
        elif pose == "nan":
            m[1, 0, 3] = np.nan
        elif pose == "frames":
            m = similarity(frames - 1)
        elif pose == "mirror":
            m[:, 0, 0] *= -1
        arrays["pose"] = m
    if weights is not None:
        w = np.zeros((frames, 5), np.float32)
        if weights == "nan":
            w[0, 2] = np.nan
        elif weights == "1d":
            w = w[:, 0]
        arrays["weights"] = w
    if drop:
        arrays.pop(drop)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / name
    with open(path, "wb") as fh:  # a file handle: np.savez would append .npz to other names
        np.savez(fh, **arrays)
    return path


def _bytes(folder: Path, name: str = "in.npz", content: str = "random", size: int = 512) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / name
    if content == "random":
        data = np.random.default_rng(7).integers(0, 256, size, dtype=np.uint8).tobytes()
    elif content == "empty":
        data = b""
    elif content == "pickle":
        data = pickle.dumps({"points": [1, 2, 3]})
    elif content == "npy":
        import io

        buf = io.BytesIO()
        np.save(buf, np.arange(6.0))
        data = buf.getvalue()
    elif content == "truncated_npz":
        src = _npz(folder, name="full.npz")
        data = src.read_bytes()[: src.stat().st_size // 2]
        src.unlink()
    elif content == "object_npz":
        import io

        buf = io.BytesIO()
        np.savez(buf, points=np.array([{"x": 1}], dtype=object), faces=grid_faces())
        data = buf.getvalue()
    else:
        raise ValueError(content)
    path.write_bytes(data)
    return path


def _text(folder: Path, name: str, text: str) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text, encoding="utf-8")
    return path


def _cameras(folder: Path, name: str = "cams.json", **over) -> Path:
    return _text(folder, name, json.dumps({"cameras": {"mono": camera_entry(**over)}}))


def _images(folder: Path, name: str = "frames", n: int = F, width: int = SIZE[0], height: int = SIZE[1],
            mismatch: bool = False, corrupt: bool = False, empty: bool = False) -> Path:
    target = folder / name
    if empty:
        target.mkdir(parents=True)
        return target
    sizes = [(width, height)] * n
    if mismatch:
        sizes[-1] = (width + 2, height)
    write_images(target, n=n, sizes=sizes)
    if corrupt:
        victim = sorted(target.iterdir())[1]
        victim.write_bytes(victim.read_bytes()[:40])
    return target


def _objs(folder: Path, name: str = "objs", frames: int = F, variant: str = "ok") -> Path:
    from liplab.dataset.meshio import write_obj

    target = folder / name
    target.mkdir(parents=True)
    pts, faces = grid_points(frames), grid_faces()
    for i in range(frames):
        p, f = pts[i], faces
        if variant == "nan" and i == 1:
            p = p.copy()
            p[2, 2] = np.nan
        elif variant == "topology" and i == 2:
            f = faces[:, [0, 2, 1]]
        elif variant == "vertices" and i == 3:
            p = p[:-1]
            f = faces[(faces < len(p)).all(axis=1)]
        elif variant == "repeat":
            f = faces.copy()
            f[1] = [3, 3, 4]
        write_obj(target / f"frame{i}.obj", p, f)
    if variant == "truncated":
        victim = target / "frame1.obj"
        victim.write_text(victim.read_text()[:60] + "\nv 1.0 2.0\n")
    elif variant == "binary":
        (target / "frame1.obj").write_bytes(b"\x00\x01\x02" * 50)
    return target


def _recipe(folder: Path, name: str = "recipe.toml", replace: list | None = None, append: str = "") -> Path:
    """datasets/default.toml with ``replace`` = [[old, new], ...] applied (each must match) and text appended."""
    text = (ROOT / "datasets" / "default.toml").read_text()
    for old, new in replace or []:
        assert old in text, f"recipe has no {old!r}"
        text = text.replace(old, new, 1)
    return _text(folder, name, text + append)


def _model(folder: Path, name: str = "model.npz", drop_array: str | None = None, drop_meta: str | None = None,
           regressor: str = "rbf") -> Path:
    """A liplab correction model file complete but for ``drop_array`` / ``drop_meta`` (its numbers are
    placeholders: the file is refused before they would be used)."""
    from liplab.modelio import save_model

    arrays = {"face_mask": np.ones(12, bool), "fx_pca_vertices": np.zeros(3), "fx_pca_components": np.zeros((2, 3)),
              "fx_pca_energy": np.zeros(2), "fx_on": np.zeros((2, 2)), "fx_out": np.zeros((2, 2)),
              "fx_normal": np.zeros((2, 2))}
    meta = {"kind": "liplab-correction", "regressor": regressor, "feature_set": "combined",
            "rotation_compensation": False, "prototype_stride": 10, "pca_keep": 0.99, "reach_iod": 0.1,
            "params": {}, "topology_hash": "x", "n_train": 1, "train_groups": 1}
    arrays.pop(drop_array, None)
    meta.pop(drop_meta, None)
    folder.mkdir(parents=True, exist_ok=True)
    return save_model(folder / name, arrays, meta)


def _folder(folder: Path, name: str = "dir.npz", files: int = 0) -> Path:
    target = folder / name
    target.mkdir(parents=True)
    for i in range(files):
        (target / f"keep{i}.txt").write_text("user data\n")
    return target


def _file(folder: Path, name: str = "file.txt", text: str = "not a folder\n") -> Path:
    return _text(folder, name, text)


def _video(folder: Path, name: str = "clip.mp4") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / name
    path.write_bytes(b"\x00\x00\x00\x18ftypmp42" + b"\x00" * 100)  # a header and nothing decodable
    return path


def _landmarks(folder: Path, name: str = "lm.npz", points: int = 68, frames: int = F, scale: float = 1.0,
               fmt: str = "npz") -> Path:
    """2D landmarks of the tiny take (inside its 32x24 image unless ``scale`` > 1) as NPZ, CSV or a folder
    of iBUG .pts files, with ``points`` per frame and ``frames`` rows."""
    rng = np.random.default_rng(5)
    lm = np.stack([rng.uniform(1, SIZE[0] - 1, (frames, points)), rng.uniform(1, SIZE[1] - 1, (frames, points))],
                  axis=2) * scale
    folder.mkdir(parents=True, exist_ok=True)
    if fmt == "npz":
        path = folder / name
        with open(path, "wb") as fh:
            np.savez(fh, landmarks=lm)
        return path
    if fmt == "csv":
        header = ",".join([f"x_{i}" for i in range(points)] + [f"y_{i}" for i in range(points)])
        rows = [",".join(f"{v:.3f}" for v in np.concatenate([f[:, 0], f[:, 1]])) for f in lm]
        return _text(folder, name, header + "\n" + "\n".join(rows) + "\n")
    target = folder / name
    target.mkdir()
    for i, f in enumerate(lm):
        body = "\n".join(f"{x:.3f} {y:.3f}" for x, y in f)
        (target / f"{i:03d}.pts").write_text(f"version: 1\nn_points: {points}\n{{\n{body}\n}}\n")
    return target


def _rig(folder: Path, name: str = "rig", variant: str = "ok", landmarks: bool | str = True) -> Path:
    """A folder with neutral.obj (the tiny grid), shapes/ (two targets; ``variant = "mixed"``: the second has
    one vertex fewer) and landmarks.txt (68 vertex indices; ``"range"``: 0..67, past the 12 vertices)
    unless ``landmarks`` is false."""
    from liplab.dataset.meshio import write_obj

    target = folder / name
    (target / "shapes").mkdir(parents=True)
    pts, faces = grid_points(2), grid_faces()
    write_obj(target / "neutral.obj", pts[0], faces)
    write_obj(target / "shapes" / "a.obj", pts[1], faces)
    if variant == "mixed":
        keep = faces[(faces < 11).all(axis=1)]
        write_obj(target / "shapes" / "b.obj", pts[1][:11], keep)
    else:
        write_obj(target / "shapes" / "b.obj", pts[1] * 1.01, faces)
    if landmarks:
        n = 68 if landmarks == "range" else 12
        (target / "landmarks.txt").write_text("\n".join(str(i % n) for i in range(68)) + "\n")
    return target


def _camera_folders(folder: Path, name: str = "frames", cameras: tuple = ("cam2", "cam3"), counts: tuple = (),
                    big: str = "", loose: bool = False) -> Path:
    """A folder of one image folder per camera (``cameras``, ``counts`` images each, default F; camera ``big``'s
    images 40x30), plus an image file at the top when ``loose`` (mixed contents)."""
    target = folder / name
    target.mkdir(parents=True)
    for i, cam in enumerate(cameras):
        n = counts[i] if i < len(counts) else F
        write_images(target / cam, n=n, size=(40, 30) if cam == big else SIZE, seed=i)
    if loose:
        write_images(target, n=1, seed=9)
    return target


def _landmark_folder(folder: Path, name: str = "landmarks", cameras: tuple = ("mono",), frames: tuple = (),
                     pts: bool = False) -> Path:
    """A folder of one ``<camera>.csv`` per camera (``frames`` rows each, default F), plus a .pts file when
    ``pts`` (mixed contents)."""
    target = folder / name
    target.mkdir(parents=True)
    for i, cam in enumerate(cameras):
        _landmarks(target, name=f"{cam}.csv", fmt="csv", frames=frames[i] if i < len(frames) else F)
    if pts:
        (target / "000.pts").write_text("version: 1\nn_points: 68\n{\n}\n")
    return target


GENERATORS = {"npz": _npz, "bytes": _bytes, "text": _text, "cameras": _cameras, "images": _images,
              "objs": _objs, "recipe": _recipe, "model": _model, "folder": _folder, "file": _file,
              "video": _video, "landmarks": _landmarks, "rig": _rig,
              "camera_folders": _camera_folders, "landmark_folder": _landmark_folder}
