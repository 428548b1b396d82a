"""Datasets and subjects: the ``dataset.usda`` root layer and per-subject ``subject.usda`` layers.

::

    <root>/dataset.usda          /Dataset: liplab:subjects, liplab:recipe (text), liplab:provenance (JSON)
    <root>/<S>/subject.usda      /Subject/Reference: neutral un-tattooed reference mesh (static points),
                                 liplab:landmarks, liplab:mouthMask, extra arrays;
                                 /Subject/<group>: generic numeric arrays (tracker identity, embedding...)
    <root>/<S>/<take>.usdc       one take (:mod:`liplab.dataset.take`)

Both small layers are text (``.usda``), rewritten atomically on every change.
Generic arrays keep their exact dtype and shape (customData), so they
round-trip bit-for-bit.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
from pxr import Sdf, Usd, UsdGeom, Vt

from liplab.dataset._layer import (author_stage_metadata, check_file_name, check_identifier, check_take_name,
                                   export_layer, folder_lock, open_layer, open_stage)
from liplab.dataset.meshio import natural_key
from liplab.dataset.take import Take, _write_uv, check_faces, read_static, resolve_asset, write_static
from liplab.errors import InputError

DATASET_FORMAT = "liplab-dataset"
SUBJECT_FORMAT = "liplab-subject"
FORMAT_VERSION = 1
_REFERENCE_KEYS = {"landmarks": "liplab:landmarks", "mouth_mask": "liplab:mouthMask"}




def dataset_file(path: str | os.PathLike) -> str | None:
    """What ``path`` is to a liplab dataset when writing another file there would destroy it: "the
    dataset layer of D", "the subject layer of S", "a take of D" or "a liplab take file"; None otherwise.

    Symlinks are followed. An existing USD file is also recognized by its content (the liplab:format of
    its /Dataset, /Subject or /Take), wherever it lies.
    """
    p = Path(path).resolve()
    folder = p.parent
    if p.name == "dataset.usda" and (p.exists() or any((folder / n / "subject.usda").is_file()
                                                       for n in _child_names(folder))):
        return f"the dataset layer of {folder}"
    if p.name == "subject.usda" and (p.exists() or (folder.parent / "dataset.usda").is_file()):
        return f"the subject layer of {folder}"
    if p.suffix == ".usdc" and (folder / "subject.usda").is_file():
        return f"a take of the subject folder {folder}"
    if p.is_file() and p.suffix in (".usd", ".usda", ".usdc"):
        fmt = _layer_format(p)
        if fmt in (DATASET_FORMAT, SUBJECT_FORMAT):
            return f"a liplab {fmt[len('liplab-'):]} layer"
        if fmt == "liplab-take":
            return "a liplab take file"
    return None


def _child_names(folder: Path) -> list[str]:
    try:
        return [c.name for c in folder.iterdir() if c.is_dir()]
    except OSError:
        return []


def _layer_format(path: Path) -> str | None:
    """liplab:format of the root prim of a USD file (None when unreadable or absent)."""
    try:
        layer = open_layer(path)
    except InputError:
        return None
    for prim in ("/Dataset", "/Subject", "/Take"):
        attr = layer.GetAttributeAtPath(f"{prim}.liplab:format")
        if attr is not None and isinstance(attr.default, str):
            return attr.default
    return None


class _CachedLayer:
    """A layer file read fresh whenever it changed on disk (keyed on inode, size and mtime)."""

    def __init__(self, path: Path, what: str):
        self.path = path
        self.what = what
        self._layer = None
        self._key = None

    def _stat_key(self):
        st = self.path.stat()
        return (st.st_ino, st.st_size, st.st_mtime_ns)

    def get(self) -> Sdf.Layer:
        key = self._stat_key() if self.path.exists() else None
        if self._layer is None or key != self._key:
            self._layer = open_layer(self.path, self.what)
            self._key = key
        return self._layer

    def save(self, layer: Sdf.Layer) -> None:
        try:
            export_layer(layer, self.path, overwrite=True)
        except BaseException:
            self._layer = None
            raise
        self._layer = layer
        self._key = self._stat_key()

    def invalidate(self) -> None:
        self._layer = None


class Dataset:
    """A liplab dataset folder. Use :meth:`create` or :meth:`open`."""

    def __init__(self, root: Path, layer: Sdf.Layer):
        self.root = Path(root).resolve()
        self._file = _CachedLayer(self.root / "dataset.usda", "dataset layer")
        self._file._layer, self._file._key = layer, self._file._stat_key()
        self._subjects: dict[str, Subject] = {}

    @classmethod
    def create(cls, root: str | os.PathLike, *, recipe_text: str | None = None, provenance: dict | None = None,
               overwrite: bool = False) -> "Dataset":
        """Create an empty dataset at ``root``.

        ``overwrite`` replaces an existing liplab dataset there (its folder is removed); a non-empty
        folder that is not a liplab dataset is never touched.
        """
        root = Path(root)
        if root.exists() and not root.is_dir():
            raise InputError(f"dataset root {root} exists and is not a folder")
        if root.is_dir() and any(root.iterdir()):
            if not (root / "dataset.usda").is_file():
                raise InputError(f"{root} is not empty and is not a liplab dataset; refusing to write there")
            if not overwrite:
                raise InputError(f"dataset {root} already exists (use --overwrite to replace it)")
            # Move the old dataset aside first: a crash mid-delete never leaves a half-deleted dataset
            # under the final name.
            trash = Path(tempfile.mkdtemp(prefix=f".{root.name}.old-", dir=root.parent))
            os.replace(root, trash / root.name)
            shutil.rmtree(trash, ignore_errors=True)
        root.mkdir(parents=True, exist_ok=True)
        if provenance is not None and not isinstance(provenance, dict):
            raise InputError("dataset provenance must be a dict")
        layer = Sdf.Layer.CreateAnonymous("dataset.usda")
        stage = open_stage(layer)
        prim = UsdGeom.Xform.Define(stage, "/Dataset").GetPrim()
        prim.CreateAttribute("liplab:format", Sdf.ValueTypeNames.String).Set(DATASET_FORMAT)
        prim.CreateAttribute("liplab:version", Sdf.ValueTypeNames.Int).Set(FORMAT_VERSION)
        prim.CreateAttribute("liplab:subjects", Sdf.ValueTypeNames.StringArray).Set(Vt.StringArray([]))
        if recipe_text is not None:
            prim.CreateAttribute("liplab:recipe", Sdf.ValueTypeNames.String).Set(str(recipe_text))
        write_static(prim, "liplab:provenance", dict(provenance or {}), "dataset provenance")
        author_stage_metadata(stage, "Dataset")
        export_layer(layer, root / "dataset.usda", overwrite=True)
        return cls.open(root)

    @classmethod
    def open(cls, root: str | os.PathLike) -> "Dataset":
        """Open the dataset at ``root`` (the folder, or its dataset.usda)."""
        root = Path(root)
        if root.name == "dataset.usda" and root.is_file():
            root = root.parent
        if not root.exists():
            raise InputError(f"dataset not found: {root}")
        if not root.is_dir():
            raise InputError(f"{root} is not a dataset folder")
        path = root / "dataset.usda"
        if not path.is_file():
            raise InputError(f"{root} is not a liplab dataset (no dataset.usda)")
        layer = open_layer(path, "dataset layer")
        spec = layer.GetPrimAtPath("/Dataset")
        fmt = layer.GetAttributeAtPath("/Dataset.liplab:format")
        if spec is None or fmt is None or fmt.default != DATASET_FORMAT:
            raise InputError(f"{path} is not a liplab dataset layer (no /Dataset with liplab:format)")
        return cls(root, layer)

    # ------------------------------------------------------------------ metadata
    def _stage(self) -> Usd.Stage:
        return open_stage(self._file.get())

    @property
    def recipe_text(self) -> str | None:
        stage = self._stage()  # keep the stage alive while using its objects
        attr = stage.GetAttributeAtPath("/Dataset.liplab:recipe")
        return attr.Get() if attr and attr.HasAuthoredValue() else None

    @property
    def provenance(self) -> dict:
        stage = self._stage()  # keep the stage alive while using its objects
        attr = stage.GetAttributeAtPath("/Dataset.liplab:provenance")
        return read_static(attr) if attr and attr.HasAuthoredValue() else {}

    def set_provenance(self, provenance: dict) -> None:
        with folder_lock(self.root):
            stage = self._stage()
            write_static(stage.GetPrimAtPath("/Dataset"), "liplab:provenance", dict(provenance),
                         "dataset provenance")
            self._file.save(stage.GetRootLayer())

    def resolve_asset(self, path_str: str, relative_to: Path) -> Path:
        """Absolute path of ``path_str`` (relative to ``relative_to``); InputError if it escapes the root."""
        return resolve_asset(path_str, Path(relative_to), self.root)

    # ------------------------------------------------------------------ subjects
    def subjects(self) -> list[str]:
        stage = self._stage()  # keep the stage alive while using its objects
        attr = stage.GetAttributeAtPath("/Dataset.liplab:subjects")
        return [str(s) for s in attr.Get()] if attr and attr.Get() is not None else []

    def subject(self, name: str) -> "Subject":
        if name not in self.subjects():
            have = ", ".join(self.subjects()) or "none"
            raise InputError(f"dataset {self.root} has no subject {name!r} (has: {have})")
        if name not in self._subjects:
            self._subjects[name] = Subject(self, name)
        return self._subjects[name]

    def add_subject(self, name: str) -> "Subject":
        """Add subject ``name`` (folder + subject.usda); returns the existing one if already there."""
        check_file_name(name, "subject name")
        folder = self.root / name
        folder.mkdir(exist_ok=True)
        if not (folder / "subject.usda").is_file():
            layer = Sdf.Layer.CreateAnonymous("subject.usda")
            stage = open_stage(layer)
            prim = UsdGeom.Xform.Define(stage, "/Subject").GetPrim()
            prim.CreateAttribute("liplab:format", Sdf.ValueTypeNames.String).Set(SUBJECT_FORMAT)
            prim.CreateAttribute("liplab:version", Sdf.ValueTypeNames.Int).Set(FORMAT_VERSION)
            prim.CreateAttribute("liplab:name", Sdf.ValueTypeNames.String).Set(name)
            author_stage_metadata(stage, "Subject")
            export_layer(layer, folder / "subject.usda", overwrite=False)
        with folder_lock(self.root):  # parallel add_subject calls must not lose each other's update
            names = self.subjects()
            if name not in names:
                stage = self._stage()
                names = sorted(names + [name], key=natural_key)
                stage.GetAttributeAtPath("/Dataset.liplab:subjects").Set(Vt.StringArray(names))
                self._file.save(stage.GetRootLayer())
        return self.subject(name)

    def takes(self) -> list[tuple[str, str]]:
        """(subject, take) pairs of the whole dataset."""
        return [(s, t) for s in self.subjects() for t in self.subject(s).takes()]

    # ------------------------------------------------------------------ manifest (liplab.dataset.manifest)
    def manifest(self):
        """The dataset's :class:`~liplab.dataset.manifest.Manifest`: subjects (trainable or held out) and
        every take's role and condition; derived from the takes where nothing is stored."""
        from liplab.dataset import manifest

        return manifest.derive(self, manifest.read_stored(self))

    def set_manifest(self, manifest) -> None:
        """Store ``manifest`` in ``dataset.usda`` (checked against the dataset first; atomic)."""
        from liplab.dataset import manifest as mf

        mf.write(self, manifest)

    def __repr__(self) -> str:
        return f"Dataset({self.root}, subjects={self.subjects()})"


def _locked_subject(method):
    """Run a Subject write method under an exclusive lock of the subject folder."""
    import functools

    @functools.wraps(method)
    def wrapper(self, *args, **kwargs):
        with folder_lock(self.dir):
            return method(self, *args, **kwargs)

    return wrapper


class Subject:
    """One subject folder of a dataset: reference capture, generic arrays and takes."""

    def __init__(self, dataset: Dataset, name: str):
        self.dataset = dataset
        self.name = name
        self.dir = dataset.root / name
        self._file = _CachedLayer(self.dir / "subject.usda", f"subject layer of {name}")

    def _stage(self) -> Usd.Stage:
        layer = self._file.get()
        if layer.GetPrimAtPath("/Subject") is None:
            raise InputError(f"{self._file.path} is not a liplab subject layer (no /Subject prim)")
        return open_stage(layer)

    # ------------------------------------------------------------------ takes
    def takes(self) -> list[str]:
        """Names of the take files (``<take>.usdc``) in the subject folder, naturally sorted."""
        if not self.dir.is_dir():
            return []
        names = [p.stem for p in self.dir.glob("*.usdc") if not p.name.startswith(".")]
        return sorted(names, key=natural_key)

    def take_path(self, name: str) -> Path:
        check_take_name(name)
        return self.dir / f"{name}.usdc"

    def take(self, name: str) -> Take:
        path = self.take_path(name)
        if not path.is_file():
            have = ", ".join(self.takes()) or "none"
            raise InputError(f"subject {self.name} has no take {name!r} (has: {have})")
        return Take.open(path, subject=self, root=self.dataset.root)

    def create_take(self, name: str, *, fps: float, start: int = 0, overwrite: bool = False) -> Take:
        """New in-memory take; the file ``<subject>/<name>.usdc`` appears on ``save()``."""
        path = self.take_path(name)
        self.dir.mkdir(exist_ok=True)
        return Take.create(path, fps=fps, start=start, overwrite=overwrite, subject=self,
                           root=self.dataset.root)

    # ------------------------------------------------------------------ reference capture
    @_locked_subject
    def write_reference(self, points, faces, *, uv=None, landmarks=None, mouth_mask=None,
                        extra: dict[str, np.ndarray] | None = None) -> None:
        """Neutral reference mesh (static points, cm) with landmarks, mouth mask and extra arrays."""
        what = f"subject {self.name} reference"
        points = np.asarray(points)
        if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
            raise InputError(f"{what}: points must have shape (V, 3), got {points.shape}")
        pts = np.ascontiguousarray(points, dtype=np.float32)
        if not np.isfinite(pts).all():
            raise InputError(f"{what}: points have NaN or Inf coordinates")
        faces = check_faces(faces, len(pts), what)
        stage = self._stage()
        if stage.GetPrimAtPath("/Subject/Reference"):
            stage.RemovePrim("/Subject/Reference")
        mesh = UsdGeom.Mesh.Define(stage, "/Subject/Reference")
        mesh.CreateSubdivisionSchemeAttr().Set(UsdGeom.Tokens.none)
        mesh.CreateFaceVertexCountsAttr().Set(Vt.IntArray.FromNumpy(np.full(len(faces), 3, np.int32)))
        mesh.CreateFaceVertexIndicesAttr().Set(Vt.IntArray.FromNumpy(faces.reshape(-1)))
        mesh.CreatePointsAttr().Set(Vt.Vec3fArray.FromNumpy(pts))
        mesh.CreateExtentAttr().Set(Vt.Vec3fArray.FromNumpy(np.stack([pts.min(0), pts.max(0)])))
        if uv is not None:
            _write_uv(mesh, uv, len(pts), len(faces), what)
        prim = mesh.GetPrim()
        if landmarks is not None:
            lm = np.asarray(landmarks)
            if lm.ndim != 2 or lm.shape[1] != 3 or not np.isfinite(lm).all():
                raise InputError(f"{what}: landmarks must be a finite (L, 3) array, got {lm.shape}")
            _write_array(prim, "liplab:landmarks", lm, what)
        if mouth_mask is not None:
            _write_array(prim, "liplab:mouthMask", np.asarray(mouth_mask), what)
        for key, arr in (extra or {}).items():
            check_identifier(key, "array name")
            if key in ("points", "faces", "uv", "landmarks", "mouth_mask", "mouthMask"):
                raise InputError(f"{what}: extra array name {key!r} is reserved")
            _write_array(prim, f"liplab:{key}", np.asarray(arr), what)
        self._file.save(stage.GetRootLayer())

    def has_reference(self) -> bool:
        stage = self._stage()
        return bool(stage.GetPrimAtPath("/Subject/Reference"))

    def read_reference(self) -> dict:
        """dict with points (V,3) float32, faces (T,3) int32, uv, landmarks, mouth_mask (None if absent),
        plus every extra array."""
        stage = self._stage()
        mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/Subject/Reference"))
        if not mesh:
            raise InputError(f"subject {self.name} has no reference capture (subject.usda /Subject/Reference)")
        counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get())
        if np.any(counts != 3):
            raise InputError(f"subject {self.name}: reference mesh is not triangulated")
        out = {
            "points": np.asarray(mesh.GetPointsAttr().Get(), dtype=np.float32),
            "faces": np.asarray(mesh.GetFaceVertexIndicesAttr().Get(), dtype=np.int32).reshape(-1, 3),
            "uv": None, "landmarks": None, "mouth_mask": None,
        }
        pv = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("st")
        if pv and pv.HasAuthoredValue():
            st = np.asarray(pv.ComputeFlattened(), dtype=np.float32)
            out["uv"] = st.reshape(-1, 3, 2) if pv.GetInterpolation() == UsdGeom.Tokens.faceVarying else st
        for attr in mesh.GetPrim().GetAttributes():
            name = attr.GetName()
            if not name.startswith("liplab:"):
                continue
            key = {"liplab:landmarks": "landmarks", "liplab:mouthMask": "mouth_mask"}.get(name, name[7:])
            out[key] = read_static(attr)
        return out

    # ------------------------------------------------------------------ generic arrays
    def array_groups(self) -> list[str]:
        stage = self._stage()  # keep the stage alive while using its objects
        prim = stage.GetPrimAtPath("/Subject")
        return [c.GetName() for c in prim.GetChildren() if c.GetName() != "Reference"]

    @_locked_subject
    def write_arrays(self, group: str, arrays: dict[str, np.ndarray]) -> None:
        """Store numeric arrays under /Subject/<group> (replacing the group); dtype and shape are exact."""
        check_identifier(group, "array group")
        if group == "Reference":
            raise InputError("array group 'Reference' is reserved for the reference capture")
        if not arrays:
            raise InputError(f"subject {self.name}: no arrays given for group {group}")
        stage = self._stage()
        path = f"/Subject/{group}"
        if stage.GetPrimAtPath(path):
            stage.RemovePrim(path)
        prim = UsdGeom.Scope.Define(stage, path).GetPrim()
        for key, arr in arrays.items():
            check_identifier(key, "array name")
            _write_array(prim, f"liplab:{key}", np.asarray(arr), f"subject {self.name} {group}/{key}")
        self._file.save(stage.GetRootLayer())

    def read_arrays(self, group: str) -> dict[str, np.ndarray]:
        check_identifier(group, "array group")
        stage = self._stage()  # keep the stage alive while using its objects
        prim = stage.GetPrimAtPath(f"/Subject/{group}")
        if not prim:
            raise InputError(f"subject {self.name} has no array group {group!r}")
        return {a.GetName()[7:]: read_static(a) for a in prim.GetAttributes() if a.GetName().startswith("liplab:")}

    def __repr__(self) -> str:
        return f"Subject({self.name}, takes={self.takes()})"


def _write_array(prim: Usd.Prim, aname: str, arr: np.ndarray, what: str) -> None:
    if not isinstance(arr, np.ndarray) or arr.dtype == object:
        raise InputError(f"{what}: {aname} must be a numeric array")
    if np.issubdtype(arr.dtype, np.floating) and not np.isfinite(arr).all():
        raise InputError(f"{what}: {aname} has NaN or Inf values")
    write_static(prim, aname, arr, what)
