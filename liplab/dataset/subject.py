"""One subject of a dataset: the ``<root>/<S>/subject.usda`` layer and the subject's takes.

::

    <root>/<S>/subject.usda      /Subject/Reference: neutral un-tattooed reference mesh (static points),
                                 liplab:landmarks, liplab:mouthMask, extra arrays;
                                 /Subject/<group>: generic numeric arrays (tracker identity, embedding...)
    <root>/<S>/<take>.usdc       one take (:mod:`liplab.dataset.take`)

The layer is text (``.usda``), rewritten atomically on every change, under the subject folder's lock.
Generic arrays keep their exact dtype and shape (customData), so they round-trip bit-for-bit.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from pxr import Sdf, Usd, UsdGeom, Vt

from liplab.dataset._layer import (CachedLayer, author_stage_metadata, check_identifier, check_take_name, export_layer,
                                   folder_lock, open_stage)
from liplab.dataset._values import check_faces, read_static, write_static, write_uv
from liplab.dataset.meshio import natural_key
from liplab.dataset.take import Take
from liplab.errors import InputError

__all__ = ["Subject", "SUBJECT_FORMAT", "FORMAT_VERSION", "create_subject_layer"]

SUBJECT_FORMAT = "liplab-subject"
FORMAT_VERSION = 1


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

    def __init__(self, dataset: "Dataset", name: str):  # noqa: F821 - liplab.dataset.dataset.Dataset
        self.dataset = dataset
        self.name = name
        self.dir = dataset.root / name
        self._file = CachedLayer(self.dir / "subject.usda", f"subject layer of {name}")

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
            write_uv(mesh, uv, len(pts), len(faces), what)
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


def create_subject_layer(folder: Path, name: str) -> None:
    """Create the subject folder ``folder`` and its empty ``subject.usda`` unless it exists."""
    folder = Path(folder)
    folder.mkdir(exist_ok=True)
    if (folder / "subject.usda").is_file():
        return
    layer = Sdf.Layer.CreateAnonymous("subject.usda")
    stage = open_stage(layer)
    prim = UsdGeom.Xform.Define(stage, "/Subject").GetPrim()
    prim.CreateAttribute("liplab:format", Sdf.ValueTypeNames.String).Set(SUBJECT_FORMAT)
    prim.CreateAttribute("liplab:version", Sdf.ValueTypeNames.Int).Set(FORMAT_VERSION)
    prim.CreateAttribute("liplab:name", Sdf.ValueTypeNames.String).Set(name)
    author_stage_metadata(stage, "Subject")
    export_layer(layer, folder / "subject.usda", overwrite=False)
