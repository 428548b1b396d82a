"""Importing a subject's reference capture and a tracker model made outside liplab.

``liplab convert reference``: the subject's neutral HQ mesh (OBJ/PLY/NPZ, in the world coordinates of
its reference take's cameras) with its 68 3D landmarks -> ``<subject>/subject.usda`` ``/Subject/Reference``
(:meth:`liplab.dataset.Subject.write_reference`), with the lip and mouth vertex masks.

``liplab convert tracker-model``: a neutral mesh, its blendshape targets (an ARKit-style set: one mesh
per target, one topology) and optionally identity directions, with 68 landmark vertices ->
``<dataset>/tracker/model.npz`` in the :class:`liplab.face_model.FaceModel` format.

Masks and the contour field not given are derived from the landmarks (:mod:`liplab.dataset.regions`).
Every input is read and checked, and the model is built and loaded back through ``FaceModel``, before
anything is written; the one file written is replaced atomically.

File formats:

* meshes: OBJ (quads and n-gons are fan-triangulated; UVs kept), PLY, or NPZ with ``points`` (V, 3)
  (or (1, V, 3)), ``faces`` (T, 3) and optional ``uv``;
* landmarks (``--landmarks``): 68 vertex indices (0-based, the mesh file's vertex order) or 68 points
  (68, 3) in the mesh's units, in iBUG 68 order, as a text file (one landmark per line: ``i`` or
  ``x y z``; commas or spaces; ``#`` comments), ``.npy``, or ``.npz`` (array ``landmarks``); points
  are snapped to the surface for the tracker model (triangle + barycentrics);
* masks (``--lip-mask``, ``--mouth-mask``): vertex indices (text, one or more per line) or a (V,)
  bool array (``.npy``/``.npz``);
* contour field (``--contour-field``): (V,) floats (text or ``.npy``) whose iso-line
  ``--contour-level`` is the outer lip contour, increasing away from the mouth opening.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from liplab.dataset import regions as rg
from liplab.errors import InputError
from liplab.log import progress

IDENTITY_SCALE_STD = 0.05   # one standard deviation of the default identity basis: 5% scaling per axis
MESH_SUFFIXES = (".obj", ".ply", ".npz")


# ---------------------------------------------------------------------- reading inputs
def read_mesh(path: str | os.PathLike, what: str = "mesh") -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(points (V, 3) float64, faces (T, 3) int64, uv or None) of an OBJ, PLY or NPZ mesh file."""
    from liplab.dataset.meshio import read_mesh_file
    from liplab.dataset.take import check_faces

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{what} file not found: {path}")
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise InputError(f"{path}: unsupported {what} format {suffix!r} (use .obj, .ply or .npz)")
    if suffix == ".npz":
        from liplab.dataset.convert import load_npz

        arrays = load_npz(path, required=("points", "faces"))
        pts = np.asarray(arrays["points"])
        if pts.ndim == 3 and len(pts) == 1:
            pts = pts[0]
        if pts.ndim != 2 or pts.shape[1] != 3 or not np.issubdtype(pts.dtype, np.number):
            raise InputError(f"{path}: 'points' must be a numeric (V, 3) array, got {pts.dtype} {pts.shape}")
        pts = pts.astype(np.float64)
        faces, uv = arrays["faces"], arrays.get("uv")
    else:
        m = read_mesh_file(path)
        pts, faces, uv = np.asarray(m.points, np.float64), m.faces, m.uv
    if not np.isfinite(pts).all():
        raise InputError(f"{path}: vertex {int(np.flatnonzero(~np.isfinite(pts).all(1))[0])} has NaN or Inf coordinates")
    faces = check_faces(faces, len(pts), str(path)).astype(np.int64)
    return pts, faces, uv


def _load_array(path: Path, what: str, keys: tuple[str, ...]) -> np.ndarray:
    """A numeric array from .npy, .npz (first of ``keys`` present, or the only array) or a text file."""
    suffix = path.suffix.lower()
    if suffix == ".npz":
        from liplab.dataset.convert import load_npz

        arrays = load_npz(path)
        key = next((k for k in keys if k in arrays), None)
        if key is None and len(arrays) == 1:
            key = next(iter(arrays))
        if key is None:
            raise InputError(f"{path}: no array {' or '.join(repr(k) for k in keys)} (has: {', '.join(arrays) or 'none'})")
        return np.asarray(arrays[key])
    if suffix == ".npy":
        try:
            return np.load(path, allow_pickle=False)
        except ValueError as err:
            raise InputError(f"{path} is not a numeric .npy array ({err}); liplab never loads pickles") from None
        except OSError as err:
            raise InputError(f"{path} is not a readable .npy file ({err})") from None
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise InputError(f"{path} is not a text file of numbers (binary data)") from None
    rows = []
    for n, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].replace(",", " ").strip()
        if not line:
            continue
        try:
            rows.append([float(tok) for tok in line.split()])
        except ValueError:
            raise InputError(f"{path}:{n}: {what}: not a line of numbers: {line[:60]!r}") from None
    if not rows:
        raise InputError(f"{path}: no {what} in the file (empty?)")
    widths = {len(r) for r in rows}
    if len(widths) == 1:
        arr = np.array(rows)
        return arr[:, 0] if arr.shape[1] == 1 else arr
    return np.array([v for r in rows for v in r])  # ragged: a flat list (indices spread over lines)


def read_landmarks(path: str | os.PathLike, n_vertices: int, scale: float) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(vertex indices (68,) or None, points (68, 3) in cm or None) from a landmark file."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"landmark file not found: {path}")
    arr = _load_array(path, "landmarks", ("landmarks", "landmark_vertices", "landmark_indices"))
    if not np.issubdtype(arr.dtype, np.number) or np.issubdtype(arr.dtype, np.complexfloating):
        raise InputError(f"{path}: landmarks must be numbers, got {arr.dtype}")
    if arr.shape == (rg.N_LANDMARKS, 4):  # surface points: 'triangle b0 b1 b2' per landmark
        return _surface_landmarks(path, arr), None
    if arr.shape == (rg.N_LANDMARKS, 3):
        if not np.isfinite(arr).all():
            raise InputError(f"{path}: landmark {int(np.flatnonzero(~np.isfinite(arr).all(1))[0])} has NaN or Inf")
        return None, arr.astype(np.float64) * scale
    flat = arr.reshape(-1)
    if arr.ndim <= 1 or (arr.ndim == 2 and 1 in arr.shape):
        if flat.size != rg.N_LANDMARKS:
            raise InputError(f"{path}: {flat.size} landmark vertex indices; liplab needs the {rg.N_LANDMARKS} iBUG "
                             f"landmarks (0-67 in order)")
        if not np.all(np.isfinite(flat)) or np.any(flat != np.round(flat)):
            raise InputError(f"{path}: landmark vertex indices must be whole numbers")
        idx = flat.astype(np.int64)
        if idx.min() < 0 or idx.max() >= n_vertices:
            bad = int(np.flatnonzero((idx < 0) | (idx >= n_vertices))[0])
            raise InputError(f"{path}: landmark {bad} is vertex {idx[bad]}, outside the mesh's 0..{n_vertices - 1} "
                             f"(indices are 0-based)")
        return idx, None
    raise InputError(f"{path}: landmarks must be {rg.N_LANDMARKS} vertex indices or {rg.N_LANDMARKS} points (68, 3), "
                     f"got shape {arr.shape}")


class SurfaceLandmarks:
    """68 landmarks as surface points of the mesh: triangle ids (68,) and barycentrics (68, 3)."""

    def __init__(self, tri: np.ndarray, bary: np.ndarray):
        self.tri, self.bary = tri, bary


def _surface_landmarks(path: Path, arr: np.ndarray) -> SurfaceLandmarks:
    if not np.isfinite(arr).all():
        raise InputError(f"{path}: landmark {int(np.flatnonzero(~np.isfinite(arr).all(1))[0])} has NaN or Inf")
    tri = arr[:, 0]
    if np.any(tri != np.round(tri)) or tri.min() < 0:
        raise InputError(f"{path}: 'triangle b0 b1 b2' landmarks need whole, 0-based triangle indices")
    bary = arr[:, 1:].astype(np.float64)
    if bary.min() < -1e-6 or np.abs(bary.sum(1) - 1).max() > 1e-6:
        raise InputError(f"{path}: barycentric coordinates must be >= 0 and sum to 1 (landmark "
                         f"{int(np.argmax(np.abs(bary.sum(1) - 1)))})")
    return SurfaceLandmarks(tri.astype(np.int64), bary)


def read_mask(path: str | os.PathLike | None, n_vertices: int, what: str) -> np.ndarray | None:
    """(V,) bool mask from vertex indices or a bool array; None when ``path`` is None."""
    if path is None:
        return None
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{what} file not found: {path}")
    arr = _load_array(path, what, ("mask", "vertices", what.replace(" ", "_")))
    if arr.dtype == bool:
        if arr.shape != (n_vertices,):
            raise InputError(f"{path}: the {what} is a bool array of shape {arr.shape}; the mesh has {n_vertices} vertices")
        return arr
    flat = arr.reshape(-1)
    if not np.issubdtype(flat.dtype, np.number) or np.any(flat != np.round(flat)):
        raise InputError(f"{path}: the {what} must be vertex indices (whole numbers) or a bool array")
    idx = flat.astype(np.int64)
    if idx.size == 0 or idx.min() < 0 or idx.max() >= n_vertices:
        raise InputError(f"{path}: {what} vertex indices must be in 0..{n_vertices - 1}")
    mask = np.zeros(n_vertices, bool)
    mask[idx] = True
    return mask


def surface_points(V: np.ndarray, F: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest surface points of ``P`` (N, 3) on the mesh: (triangle ids, barycentrics (N, 3), distances)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(V, np.float32)),
                        o3d.core.Tensor(np.ascontiguousarray(F, np.uint32)))
    res = scene.compute_closest_points(o3d.core.Tensor(np.ascontiguousarray(P, np.float32)))
    tri = res["primitive_ids"].numpy().astype(np.int64)
    uv = res["primitive_uvs"].numpy().astype(np.float64)
    bary = np.stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=1)
    bary = np.clip(bary, 0.0, None)
    bary /= bary.sum(1, keepdims=True)
    on = np.einsum("nkc,nk->nc", V[F[tri]], bary)
    return tri, bary, np.linalg.norm(on - P, axis=1)


def vertex_embedding(F: np.ndarray, idx: np.ndarray, what: str) -> tuple[np.ndarray, np.ndarray]:
    """(triangle ids, one-hot barycentrics) placing each landmark exactly on its vertex."""
    tri = np.empty(len(idx), np.int64)
    bary = np.zeros((len(idx), 3))
    first = {}
    for t, corners in enumerate(F):  # first triangle using each vertex (tiny loop over V, once)
        for k, v in enumerate(corners):
            first.setdefault(int(v), (t, k))
    for i, v in enumerate(idx):
        if int(v) not in first:
            raise InputError(f"{what}: landmark {i} is vertex {v}, which no face uses")
        tri[i], k = first[int(v)]
        bary[i, k] = 1.0
    return tri, bary


def _landmarks_on(V, F, idx, pts, what: str, *, tolerance: float = 0.2):
    """(landmark points (68, 3), triangle ids, barycentrics, source text); points farther than
    ``tolerance`` x the mouth width from the surface are refused (wrong units or another mesh)."""
    if isinstance(idx, SurfaceLandmarks):
        if idx.tri.max() >= len(F):
            raise InputError(f"{what}: landmark {int(np.argmax(idx.tri))} is on triangle {int(idx.tri.max())}, outside "
                             f"the mesh's 0..{len(F) - 1}")
        P = np.einsum("lkc,lk->lc", V[F[idx.tri]], idx.bary)
        return P, idx.tri, idx.bary, "68 landmark surface points (triangle, barycentrics)"
    if idx is not None:
        tri, bary = vertex_embedding(F, idx, what)
        return V[idx], tri, bary, "68 landmark vertices"
    tri, bary, dist = surface_points(V, F, pts)
    w = float(np.linalg.norm(pts[54] - pts[48]))
    worst = int(np.argmax(dist))
    if w > 0 and dist[worst] > tolerance * w:
        raise InputError(f"{what}: landmark {worst} is {dist[worst]:.3g} cm from the mesh surface ({dist[worst] / w:.0%} of "
                         f"the mouth width); are the landmarks in the mesh's units (--units) and coordinates?")
    return pts, tri, bary, f"68 landmark points (at most {dist.max():.2g} cm off the surface)"


def _regions_for(V, F, L, lip, mouth, field, level, what: str):
    """The lip/mouth masks and contour field, given or derived (with the checks of a derived field)."""
    reg = rg.regions(V, L, lip=lip, mouth=mouth, what=what)
    derived = []
    if lip is None:
        derived.append("lip mask")
    if mouth is None:
        derived.append("mouth mask")
    if field is None:
        field, level = reg["field"], rg.CONTOUR_LEVEL
        derived.append("contour field")
        stray = rg.stray_contour(V, F, field, level, reg["mouth"], L)
        if stray:
            raise InputError(f"{what}: the outer-lip contour derived from the landmarks also crosses {stray} mouth-region "
                             f"edges away from the lips (a mouth bag wider than the lips?); give a mouth mask without "
                             f"them (--mouth-mask) or a contour field (--contour-field)")
    return reg["lip"], reg["mouth"], field, level, derived


# ---------------------------------------------------------------------- reference capture
def convert_reference(mesh, *, dataset, subject: str, landmarks=None, lip_mask=None, mouth_mask=None,
                      units: str = "cm", overwrite: bool = False):
    """Neutral HQ reference mesh + 68 3D landmarks -> the subject's reference capture."""
    from liplab.dataset._layer import check_file_name
    from liplab.dataset.convert import Summary, check_dataset_writable, open_dataset, unit_scale
    from liplab.dataset.take import check_areas
    from liplab.dataset.dataset import Dataset

    check_file_name(subject, "subject name")
    scale = unit_scale(units)
    root = Path(dataset)
    if (root / "dataset.usda").is_file():
        ds = Dataset.open(root)
        if subject in ds.subjects() and ds.subject(subject).has_reference() and not overwrite:
            raise InputError(f"subject {subject} already has a reference capture (use --overwrite to replace it)")
    elif root.exists() and (not root.is_dir() or any(root.iterdir())):
        Dataset.open(root)  # raises: not a liplab dataset
    check_dataset_writable(dataset, subject)
    mesh = Path(mesh)
    V, F, uv = read_mesh(mesh, "reference mesh")
    V = (V * scale).astype(np.float32).astype(np.float64)  # as stored: vertex landmarks coincide with vertices
    if landmarks is None:
        if mesh.suffix.lower() == ".npz":
            from liplab.dataset.convert import load_npz

            if "landmarks" in load_npz(mesh):
                landmarks = mesh
    if landmarks is None:
        raise InputError(f"{mesh}: a reference capture needs its 68 landmarks: pass --landmarks FILE (68 vertex indices "
                         f"or 68 'x y z' lines, iBUG order), or --landmarks views (triangulated from the reference "
                         f"take's studio views)")
    what = f"reference {mesh.name}"
    if str(landmarks) == VIEWS and not Path(landmarks).exists():
        return _reference_from_views(V, F, uv, mesh, dataset=dataset, subject=subject, lip_mask=lip_mask,
                                     mouth_mask=mouth_mask, what=what)
    idx, pts = read_landmarks(landmarks, len(V), scale)
    check_areas(V.astype(np.float32), F, what)
    L, _, _, lm_text = _landmarks_on(V, F, idx, pts, what)
    lip = read_mask(lip_mask, len(V), "lip mask")
    mouth = read_mask(mouth_mask, len(V), "mouth mask")
    lip, mouth, _, _, derived = _regions_for(V, F, L, lip, mouth, field=np.zeros(len(V)), level=0.0, what=what)
    extra = {"lip_vertices": lip}
    if idx is not None and not isinstance(idx, SurfaceLandmarks):
        extra["landmark_vertices"] = idx
    ds = open_dataset(dataset)
    subj = ds.subject(subject) if subject in ds.subjects() else ds.add_subject(subject)
    subj.write_reference(V.astype(np.float32), F.astype(np.int32), uv=uv, landmarks=L, mouth_mask=mouth, extra=extra)
    s = Summary(subj.dir / "subject.usda")
    s.add(f"wrote the reference capture of {subject}: {len(V)} vertices, {len(F)} triangles (cm), {lm_text}, "
          f"lip mask {int(lip.sum())} and mouth mask {int(mouth.sum())} vertices"
          + (f" ({', '.join(derived)} derived from the landmarks)" if derived else "")
          + f" from {mesh} into {subj.dir / 'subject.usda'} /Subject/Reference")
    return s


VIEWS = "views"


def _reference_from_views(V, F, uv, mesh, *, dataset, subject, lip_mask, mouth_mask, what):
    """A reference capture whose 68 landmarks are triangulated later, by `liplab correspond`, from the 2D
    landmarks of the reference take's calibrated studio views (as a multi-view studio captures them):
    the lip and mouth masks cannot be derived then and must be given."""
    from liplab.dataset.convert import Summary, open_dataset
    from liplab.dataset.take import check_areas

    if lip_mask is None or mouth_mask is None:
        raise InputError(f"{mesh}: --landmarks views needs --lip-mask and --mouth-mask (without 3D landmarks there "
                         f"is nothing to derive them from)")
    check_areas(V.astype(np.float32), F, what)
    lip = read_mask(lip_mask, len(V), "lip mask")
    mouth = read_mask(mouth_mask, len(V), "mouth mask")
    ds = open_dataset(dataset)
    subj = ds.subject(subject) if subject in ds.subjects() else ds.add_subject(subject)
    subj.write_reference(V.astype(np.float32), F.astype(np.int32), uv=uv, landmarks=None, mouth_mask=mouth,
                         extra={"lip_vertices": lip})
    s = Summary(subj.dir / "subject.usda")
    s.add(f"wrote the reference capture of {subject}: {len(V)} vertices, {len(F)} triangles (cm), lip mask "
          f"{int(lip.sum())} and mouth mask {int(mouth.sum())} vertices, 68 landmarks to be triangulated from the "
          f"reference take's studio views (liplab correspond) from {mesh} into {subj.dir / 'subject.usda'}")
    return s


# ---------------------------------------------------------------------- tracker model
def _shape_set(source: Path, V0: np.ndarray, F0: np.ndarray, scale: float, what: str,
               npz_keys: tuple[str, str]) -> tuple[np.ndarray, list[str]]:
    """(displacements (B, V, 3) in cm, names) of a folder of target meshes (one topology, the neutral's)
    or an NPZ holding absolute targets (``npz_keys[0]``) or displacements (``npz_keys[1]``)."""
    from liplab.dataset.meshio import list_mesh_files, read_mesh_file

    if not source.exists():
        raise InputError(f"{what} not found: {source}")
    if source.is_file():
        if source.suffix.lower() != ".npz":
            raise InputError(f"{source}: {what} must be a folder of OBJ/PLY meshes or an NPZ file")
        from liplab.dataset.convert import load_npz

        arrays = load_npz(source)
        key = next((k for k in npz_keys if k in arrays), None)
        if key is None:
            raise InputError(f"{source}: no array {npz_keys[0]!r} (target shapes) or {npz_keys[1]!r} (displacements) "
                             f"(has: {', '.join(arrays) or 'none'})")
        arr = np.asarray(arrays[key])
        if arr.ndim != 3 or arr.shape[1:] != V0.shape or not np.issubdtype(arr.dtype, np.number):
            raise InputError(f"{source}: {key!r} must be (n, {len(V0)}, 3) for the {len(V0)}-vertex neutral, got "
                             f"{arr.dtype} {arr.shape}; every shape must share the neutral's topology")
        if not np.isfinite(arr).all():
            raise InputError(f"{source}: {key!r} shape {int(np.flatnonzero(~np.isfinite(arr).all(axis=(1, 2)))[0])} "
                             f"has NaN or Inf values")
        D = arr.astype(np.float64) * scale
        if key == npz_keys[0]:
            D = D - V0[None]
        names = [str(n) for n in arrays["names"]] if "names" in arrays else [f"{npz_keys[0]}{i:02d}" for i in range(len(D))]
        if len(names) != len(D):
            raise InputError(f"{source}: {len(names)} names for {len(D)} shapes")
        return D, names
    files = list_mesh_files(source)
    D = np.empty((len(files), *V0.shape))
    names = []
    for i, f in enumerate(progress(files, desc=f"read {what}", unit="mesh")):
        m = read_mesh_file(f, with_uv=False)
        if len(m.points) != len(V0):
            raise InputError(f"{f} has {len(m.points)} vertices but the neutral has {len(V0)}: every {what[:-1]} must "
                             f"share the neutral's topology (mixed topologies in {source})")
        if m.faces.shape != F0.shape or not np.array_equal(m.faces, F0):
            raise InputError(f"{f} has other faces than the neutral: every {what[:-1]} must share the neutral's "
                             f"topology (mixed topologies in {source})")
        if not np.isfinite(m.points).all():
            raise InputError(f"{f} has NaN or Inf vertex coordinates")
        D[i] = np.asarray(m.points, np.float64) * scale - V0
        names.append(f.stem)
    if len(set(names)) != len(names):
        raise InputError(f"{source}: two {what} have the same name")
    return D, names


def default_identity(V0: np.ndarray, L: np.ndarray) -> np.ndarray:
    """(3, V, 3) identity basis: scaling along the face frame's x (width), y (height) and z (depth) about
    the landmarks' centre, each one standard deviation = :data:`IDENTITY_SCALE_STD` (5%).

    The tracker fits identity coefficients with a unit Gaussian prior on top of the model->world scale;
    for one artist-made head (the subject's own), small anisotropic scalings are what is left to adapt."""
    fr = rg.face_frame(L)
    c = L.mean(0)
    local = (V0 - c) @ fr.axes.T
    return np.stack([IDENTITY_SCALE_STD * local[:, [k]] * fr.axes[k][None] for k in range(3)])


def convert_tracker_model(neutral, *, blendshapes=None, landmarks=None, dataset=None, out=None, identity=None,
                          lip_mask=None, mouth_mask=None, contour_field=None, contour_level: float | None = None,
                          units: str = "cm", overwrite: bool = False):
    """Neutral + blendshape targets (+ identity directions) + 68 landmarks -> a tracker model file."""
    from liplab.dataset.convert import Summary, unit_scale
    from liplab.features import contour_samples
    from liplab.io_utils import check_writable_folder
    from liplab.modelio import save_model
    from liplab.face_model import MODEL_KIND, FaceModel

    scale = unit_scale(units)
    if out is None:
        if dataset is None:
            raise InputError("give --dataset (the model goes to DATASET/tracker/model.npz) or --out FILE.npz")
        root = Path(dataset)
        if not (root / "dataset.usda").is_file() and root.exists() and (not root.is_dir() or any(root.iterdir())):
            from liplab.dataset.dataset import Dataset

            Dataset.open(dataset)  # the one-line reason it is not a dataset (a missing one is created)
        out = Path(dataset) / "tracker" / "model.npz"
    out = Path(out)
    if out.suffix != ".npz":
        raise InputError(f"the tracker model file must end in .npz, got {out}")
    if out.is_dir():
        raise InputError(f"tracker model {out} is a folder, expected a file name")
    if out.exists() and not overwrite:
        raise InputError(f"{out} already exists (use --overwrite to replace it)")
    folder = out.parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    check_writable_folder(folder, "output folder")
    neutral = Path(neutral)
    V0, F0, _ = read_mesh(neutral, "neutral mesh")
    V0 = V0 * scale
    if blendshapes is None:
        raise InputError("a tracker model needs its blendshapes: --blendshapes FOLDER (one OBJ/PLY per target) or NPZ")
    if landmarks is None:
        raise InputError("a tracker model needs its 68 landmarks: --landmarks FILE (68 vertex indices or 68 'x y z' lines)")
    idx, pts = read_landmarks(landmarks, len(V0), scale)
    what = f"tracker model from {neutral.name}"
    L, tri, bary, lm_text = _landmarks_on(V0, F0, idx, pts, what)   # before reading the (large) shape set
    B, names = _shape_set(Path(blendshapes), V0, F0, scale, "blendshapes", ("targets", "blendshapes"))
    if identity is not None:
        K, _ = _shape_set(Path(identity), V0, F0, scale, "identity shapes", ("identity_targets", "identity_basis"))
        id_text = f"{len(K)} identity directions from {identity}"
    else:
        K = default_identity(V0, L)
        id_text = "3 identity directions (5% scalings of width, height, depth)"
    lip = read_mask(lip_mask, len(V0), "lip mask")
    mouth = read_mask(mouth_mask, len(V0), "mouth mask")
    field = None
    if contour_field is not None:
        field = _load_array(Path(contour_field), "contour field", ("contour_field", "field")).astype(np.float64).reshape(-1)
        if field.shape != (len(V0),) or not np.isfinite(field).all():
            raise InputError(f"{contour_field}: the contour field must be {len(V0)} finite values, one per vertex")
        if contour_level is None:
            raise InputError("--contour-field needs --contour-level (the value of the field on the outer lip contour)")
    lip, mouth, field, level, derived = _regions_for(V0, F0, L, lip, mouth, field, contour_level, what)
    arrays = {"faces": F0, "neutral": V0, "identity_basis": K, "blendshapes": B, "landmark_tri": tri,
              "landmark_bary": bary, "mouth_vertices": mouth, "lip_vertices": lip, "contour_field": field}
    meta = {"kind": MODEL_KIND, "units": "cm", "blendshape_names": names, "contour_level": float(level),
            "n_blendshapes": len(names), "source": {"neutral": str(neutral), "blendshapes": str(blendshapes),
                                                   "identity": str(identity) if identity else "default scalings",
                                                   "landmarks": str(landmarks), "units": units,
                                                   "derived": derived}}
    model = FaceModel(arrays, meta, source=what)           # every check of a model file, before writing
    contour_samples(model.neutral, model.faces, model.contour_field, model.contour_level, model.mouth_vertices)
    if dataset is not None and not (Path(dataset) / "dataset.usda").is_file():
        from liplab.dataset.convert import open_dataset

        open_dataset(dataset)
    out.parent.mkdir(parents=True, exist_ok=True)
    save_model(out, arrays, meta, overwrite=overwrite)
    FaceModel.load(out)
    s = Summary(out)
    s.add(f"wrote tracker model {out}: {len(V0)} vertices, {len(F0)} triangles (cm), {len(names)} blendshapes, {id_text}, "
          f"{lm_text}, lip mask {int(lip.sum())} / mouth mask {int(mouth.sum())} vertices"
          + (f" ({', '.join(derived)} derived from the landmarks)" if derived else "")
          + f"; topology {model.topology_hash}")
    s.add(f"blendshapes (weights 0..1): {', '.join(names[:8])}" + (f" and {len(names) - 8} more" if len(names) > 8 else ""))
    return s
