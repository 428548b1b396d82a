"""A liplab dataset: the ``dataset.usda`` root layer and its subjects.

::

    <root>/dataset.usda          /Dataset: liplab:subjects, liplab:recipe (text), liplab:provenance (JSON)
    <root>/<S>/subject.usda      one subject (:mod:`liplab.dataset.subject`)
    <root>/<S>/<take>.usdc       one take (:mod:`liplab.dataset.take`)

The root layer is text (``.usda``), rewritten atomically on every change, under the dataset folder's lock.
This module also tells a take file opened by path alone which subject it belongs to
(:func:`find_take_context`).
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

from pxr import Sdf, Usd, UsdGeom, Vt

from liplab.dataset._layer import (CachedLayer, author_stage_metadata, check_file_name, export_layer, folder_lock,
                                   open_layer, open_stage)
from liplab.dataset._values import read_static, resolve_asset, write_static
from liplab.dataset.meshio import natural_key
from liplab.dataset.subject import FORMAT_VERSION, SUBJECT_FORMAT, Subject, create_subject_layer
from liplab.dataset.take import TAKE_FORMAT, Take
from liplab.errors import InputError

__all__ = ["Dataset", "DATASET_FORMAT", "dataset_file", "find_take_context"]

DATASET_FORMAT = "liplab-dataset"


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
        if fmt == TAKE_FORMAT:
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


class Dataset:
    """A liplab dataset folder. Use :meth:`create` or :meth:`open`."""

    def __init__(self, root: Path, layer: Sdf.Layer):
        self.root = Path(root).resolve()
        self._file = CachedLayer(self.root / "dataset.usda", "dataset layer")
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
        create_subject_layer(self.root / name, name)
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


def find_take_context(path: Path):
    """(subject, dataset root) of a take file found inside a liplab dataset (its folder a subject folder of
    the dataset one level up, or the dataset folder itself), else (None, the take's folder)."""
    folder = Path(path).absolute().parent
    for cand in (folder.parent, folder):
        if (cand / "dataset.usda").is_file():
            try:
                ds = Dataset.open(cand)
            except InputError:
                break
            subj = ds.subject(folder.name) if folder.name in ds.subjects() else None
            return subj, ds.root
    return None, folder


# Take.open(path) finds the subject of a take file through this lookup: the take module cannot import this
# one (this one imports it), so the lookup is installed here, when this module is loaded -- which importing
# any liplab.dataset module does (the package __init__ imports it).
Take.find_context = staticmethod(find_take_context)
